"""The columnar reading of a recording (issue #19) against the per-batch one it replaced: the
same columns, dtypes and order, for a recording with duplicates, batches out of order and
without ground truth; the MCAP records read without the mcap library equal the library's."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from device.sim.runner import simulate
from ground_station.recording import columns, reader
from ground_station.recording.quarantine import Skipped
from ground_station.recording.reader import batches_from_run, iter_messages, load
from ground_station.recording.recorder import McapSink
from shared import protocol
from shared.config import SubjectConfig, default_course
from shared.errors import NegdampError

KEY = "negdamp/exo1/telemetry"


@pytest.fixture(scope="module")
def batches() -> list[protocol.TelemetryBatch]:
    log = simulate(
        SubjectConfig(subject_id="c", height_m=1.73, mass_kg=65.8),
        default_course(),
        beta=2.0,
        duration_s=12.0,
    )
    return batches_from_run(log)


def _write(path: Path, batches: list[protocol.TelemetryBatch]) -> None:
    sink = McapSink(path, {})
    for i, b in enumerate(batches):
        sink.write(KEY, protocol.TELEMETRY.encode(b), 1_000 + i, i)
    sink.close()


def _assert_same(new: dict[str, np.ndarray], old: dict[str, np.ndarray]) -> None:
    assert list(new) == list(old)
    for name, column in old.items():
        assert new[name].dtype == column.dtype, name
        assert np.array_equal(new[name], column), name


def _shuffled(bs: list[protocol.TelemetryBatch]) -> list[protocol.TelemetryBatch]:
    """Out of order, a replayed stretch twice (a changed copy last: the last one wins), a short
    batch (a loop stopping mid-batch) and more than one chunk of the builder."""
    changed = msgspec.structs.replace(bs[5], beta=[9.0] * len(bs[5]))
    short = msgspec.structs.replace(
        bs[-1],
        tick0=bs[-1].tick0 + 10,
        **{f: getattr(bs[-1], f)[:3] for f in protocol.SAMPLE_FIELDS},
        truth=protocol.Truth(**{f: getattr(bs[-1].truth, f)[:3] for f in protocol.TRUTH_FIELDS}),
    )
    return [*bs[600:], *bs[:600], *bs[:20], changed, short]


def test_the_columnar_decoder_equals_the_per_sample_path(
    batches: list[protocol.TelemetryBatch], tmp_path: Path
) -> None:
    mixed = _shuffled(batches)
    assert len(mixed) > columns.CHUNK_BATCHES
    path = tmp_path / "r.mcap"
    _write(path, mixed)
    new = load(path)["exo1"].arrays
    _assert_same(new, columns.columns(mixed))
    assert new["beta"][50] == 9.0  # the later copy of a tick0
    assert np.all(np.diff(new["tick"]) == 1)
    # Through the reader's own reference path too (the one a ragged batch falls back to).
    _assert_same(new, reader._load(path, Skipped(), None, None, columnar=False)["exo1"].arrays)


def test_without_ground_truth_in_one_batch_no_truth_column_is_made(
    batches: list[protocol.TelemetryBatch],
) -> None:
    bs = [*batches[:100], msgspec.structs.replace(batches[100], truth=None), *batches[101:]]
    builder = columns.Columnar()
    for b in bs:
        builder.add(b)
    out = builder.finish()
    _assert_same(out, columns.columns(bs))
    assert "terrain" not in out


def test_a_ragged_batch_of_an_older_recording_is_skipped_and_counted(
    batches: list[protocol.TelemetryBatch], tmp_path: Path
) -> None:
    """A batch whose columns differ in length no longer decodes (the station indexed past the
    short column); one in the telemetry channel of a recording made before (as the recorder then
    wrote it) is skipped and counted by the reader, where its columns were once misaligned."""
    ragged = msgspec.to_builtins(batches[3])
    ragged["q_left"] = ragged["q_left"][:4]
    path = tmp_path / "ragged.mcap"
    sink = McapSink(path, {})
    for i, b in enumerate(batches[:50]):
        data = msgspec.json.encode(ragged) if i == 3 else protocol.TELEMETRY.encode(b)
        sink.write(KEY, data, 1_000 + i, i, verdict=None)  # None: written to its own channel
    sink.close()
    skipped = Skipped()
    got = load(path, skipped)["exo1"].arrays
    assert skipped.by_key() == {KEY: {"schema": 1}}
    _assert_same(got, columns.columns([*batches[:3], *batches[4:50]]))


def test_records_read_without_the_library_equal_the_librarys(
    batches: list[protocol.TelemetryBatch], tmp_path: Path
) -> None:
    path = tmp_path / "r.mcap"
    _write(path, batches)
    ours = [(m.topic, m.log_time_ns, m.publish_time_ns, m.data) for m in iter_messages(path)]
    with path.open("rb") as f:
        theirs = [
            (ch.topic, m.log_time, m.publish_time, m.data)
            for _, ch, m in make_reader(f).iter_messages(log_time_order=False)
        ]
    assert ours == theirs
    assert len(ours) == len(batches)


def test_flipped_bytes_in_a_compressed_chunk_are_a_corrupt_file_not_a_crash(
    batches: list[protocol.TelemetryBatch], tmp_path: Path
) -> None:
    """A finished recording with damaged bytes inside a zstd chunk raised zstandard's own error
    out of every reader (a traceback from analyze, replay and recover). Now reading names the
    file and where it is corrupt; recover keeps what came before the damage."""
    from ground_station.recording.recover import recover  # noqa: PLC0415

    path = tmp_path / "r.mcap"
    _write(path, batches)
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 3] = bytes(255 - b for b in data[middle : middle + 3])
    path.write_bytes(bytes(data))
    with pytest.raises(NegdampError, match=r"r\.mcap: corrupt at byte \d+"):
        load(path)
    n, stop = recover(path, tmp_path / "kept.mcap")
    assert 0 < n < len(batches)
    assert stop is not None
    assert len(load(tmp_path / "kept.mcap")["exo1"].arrays["t_s"]) == 10 * n


def _plain_mcap(
    path: Path, batches: list[protocol.TelemetryBatch], compression: str, **writer: bool
) -> None:
    """A recording as another tool may write it: the mcap library's writer, LZ4 or no chunk
    compression (negdamp's own are zstd), or a summary without its channels."""
    from mcap.writer import CompressionType, Writer  # noqa: PLC0415

    codec = protocol.CODECS["telemetry"]
    with path.open("wb") as f:
        w = Writer(f, chunk_size=4096, compression=CompressionType[compression], **writer)
        w.start()
        schema = json.dumps(codec.json_schema()).encode()
        sid = w.register_schema(f"negdamp.{codec.kind.__name__}", "jsonschema", schema)
        ch = w.register_channel(KEY, "json", sid)
        for i, b in enumerate(batches):
            w.add_message(ch, 1_000 + i, protocol.TELEMETRY.encode(b), i)
        w.finish()


def _damage(path: Path, how: str, batches: list[protocol.TelemetryBatch]) -> None:
    """One flaw of each kind that once escaped every reader as a traceback."""
    if how in ("lz4_chunk", "lz4_short"):
        _plain_mcap(path, batches, "LZ4")
    elif how == "channel_id":
        _plain_mcap(path, batches, "NONE")
    else:
        _write(path, batches)
    data = bytearray(path.read_bytes())
    if how in ("compression_name", "records_length"):
        at = data.index(b"\x04\x00\x00\x00zstd")  # the first chunk's compression string
        if how == "compression_name":
            data[at + 4] = 0x9B  # not UTF-8: UnicodeDecodeError
        else:  # OverflowError, or an attempt to allocate it (MemoryError)
            data[at + 8 : at + 16] = struct.pack("<Q", 0xFFFF_FFFF_FFFF_FFF0)
    elif how == "lz4_chunk":
        at = data.index(b"\x03\x00\x00\x00lz4") + 7 + 8  # past the name and the records length
        data[at : at + 3] = bytes(255 - b for b in data[at : at + 3])  # lz4's RuntimeError
    elif how == "lz4_short":  # the records length 8 short: lz4's "Frame incomplete" RuntimeError
        at = data.index(b"\x03\x00\x00\x00lz4") + 7
        (length,) = struct.unpack_from("<Q", data, at)
        struct.pack_into("<Q", data, at, length - 8)
    elif how == "zstd_frame_header":  # the second chunk's: a content size zstd tries to allocate
        at = data.index(b"\x04\x00\x00\x00zstd", data.index(b"\x04\x00\x00\x00zstd") + 1)
        frame = at + 8 + 8
        assert data[frame : frame + 4] == b"\x28\xb5\x2f\xfd"
        data[frame + 4] = 0xE0  # an 8-byte content size, a single segment …
        struct.pack_into("<Q", data, frame + 5, 1 << 59)  # … of 2⁵⁹ bytes: MemoryError
    elif how == "channel_id":  # the first message's, one the summary does not have: KeyError
        at = data.index(protocol.TELEMETRY.encode(batches[0])) - 22
        data[at : at + 2] = struct.pack("<H", 0x3456)
    else:  # cut short inside the header, before the footer's size (OSError from the seek)
        data = data[:20]
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("how", "read", "kept"),
    [
        ("compression_name", None, 0),
        # The chunk index still says where the chunk is, and a zstd frame ends by itself: read
        # whole; recover, reading in order, trusts the length and stops at the file's end.
        ("records_length", 200, 1),
        ("lz4_chunk", None, 0),
        ("lz4_short", None, 0),
        # The recorder's first chunk holds its first message alone (flushed at once).
        ("zstd_frame_header", None, 1),
        ("channel_id", None, 199),
        ("cut_at_20_bytes", 0, 0),
    ],
)
def test_a_damaged_recording_is_a_clear_error_of_every_reader_not_a_traceback(
    how: str,
    read: int | None,
    kept: int,
    batches: list[protocol.TelemetryBatch],
    tmp_path: Path,
) -> None:
    """Flipped bytes raised UnicodeDecodeError, OverflowError, lz4's RuntimeError or KeyError
    out of analyze, replay and recover, and a file cut within its first 36 bytes an OSError.
    Now reading names the file and the byte (or reads what there is), and recover keeps what it
    could read (the damage here is in the first chunk, or in one message's header) or says there
    was nothing."""
    from ground_station.recording.recover import recover  # noqa: PLC0415

    path = tmp_path / "r.mcap"
    _damage(path, how, batches[:200])
    if read is None:
        with pytest.raises(NegdampError, match=r"r\.mcap: corrupt at byte \d+: .+"):
            load(path)
    else:
        got = load(path)
        assert (len(got["exo1"].arrays["t_s"]) if got else 0) == 10 * read
    out = tmp_path / "kept.mcap"
    if kept == 0:
        with pytest.raises(NegdampError, match="nothing to recover"):
            recover(path, out)
        assert not out.exists()
    else:
        n, _ = recover(path, out)
        assert n == kept
        assert len(load(out)["exo1"].arrays["t_s"]) == 10 * kept


@pytest.mark.parametrize("left_out", ["channels", "schemas", "both"])
def test_a_finished_recording_whose_summary_leaves_out_its_channels_is_read_whole(
    batches: list[protocol.TelemetryBatch], tmp_path: Path, left_out: str
) -> None:
    """The mcap library's writer can leave the channels or the schemas out of the summary; the
    seeking read then met messages of undeclared channels or schemas (KeyError, later "corrupt").
    They are in the data section: such a file is read in order, whole."""
    path = tmp_path / "r.mcap"
    repeat = {
        "repeat_channels": left_out == "schemas",
        "repeat_schemas": left_out == "channels",
    }
    _plain_mcap(path, batches[:200], "ZSTD", **repeat)
    assert len(load(path)["exo1"].arrays["t_s"]) == 2000


@pytest.mark.parametrize("error", [RuntimeError("a bug"), MemoryError()])
def test_an_error_that_is_not_the_file_s_is_not_called_damage(
    batches: list[protocol.TelemetryBatch],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    error: Exception,
) -> None:
    """Only what decompressing a chunk raises counts as the file's damage: a RuntimeError or a
    MemoryError from anywhere else (a bug, this machine short of memory) goes on up, on a
    finished file and on a cut-short one alike, rather than "corrupt" or a silent end."""

    def fail(topic: str) -> None:
        raise error

    path = tmp_path / "r.mcap"
    _write(path, batches[:50])
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-200])
    monkeypatch.setattr(reader.protocol, "kind_of", fail)
    for p in (path, cut):
        with pytest.raises(type(error)):
            load(p)

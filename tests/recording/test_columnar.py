"""The columnar reading of a recording (issue #19) against the per-batch one it replaced: the
same columns, dtypes and order, for a recording with duplicates, batches out of order and
without ground truth; the MCAP records read without the mcap library equal the library's."""

from __future__ import annotations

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

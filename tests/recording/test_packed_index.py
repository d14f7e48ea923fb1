"""The recorder's MCAP chunk index is kept packed while the file is open
(ground_station/recording/packed_index.py): the file must be byte for byte what the mcap library
writes with its own list, and an open recording's index must take a fraction of the memory."""

from __future__ import annotations

import io
import tempfile
import tracemalloc
from pathlib import Path
from typing import IO, cast

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from device.sim.runner import simulate
from ground_station.recording.packed_index import (
    PackedChunkIndexes,
    chunk_indexes,
    packed_writer,
)
from ground_station.recording.reader import batches_from_run, iter_messages
from ground_station.recording.recorder import FLUSH_INTERVAL_S, McapSink
from shared import protocol
from shared.config import DEFAULT_SUBJECT, default_course


def _write(w: Writer, chunks: int) -> None:
    w.start(profile="", library="test")
    a = w.register_schema(name="a", encoding="jsonschema", data=b"{}")
    ch = [w.register_channel(f"t/{i}", message_encoding="json", schema_id=a) for i in range(3)]
    for k in range(chunks):
        for i, c in enumerate(ch[: 1 + k % 3]):  # chunks of one, two and three channels
            w.add_message(c, log_time=1_000 * k + i, data=b'{"k": %d}' % k, publish_time=k)
        w.flush()
    w.finish()


def test_the_file_is_byte_for_byte_the_librarys_own(tmp_path: Path) -> None:
    plain, packed, spilled = io.BytesIO(), io.BytesIO(), io.BytesIO()
    _write(Writer(plain, chunk_size=1 << 20, compression=CompressionType.ZSTD), 200)
    _write(packed_writer(packed, chunk_size=1 << 20), 200)
    # 200 chunks of ~130 bytes: more than one spill buffer, so records cross its writes.
    _write(packed_writer(spilled, chunk_size=1 << 20, spill_dir=tmp_path), 700)
    assert packed.getvalue() == plain.getvalue()
    plain = io.BytesIO()
    _write(Writer(plain, chunk_size=1 << 20, compression=CompressionType.ZSTD), 700)
    assert spilled.getvalue() == plain.getvalue()
    assert list(tmp_path.iterdir()) == []  # the spill file had no name, and is gone
    packed.seek(0)
    summary = make_reader(packed).get_summary()
    assert summary is not None
    assert len(summary.chunk_indexes) == 200
    assert [len(ci.message_index_offsets) for ci in summary.chunk_indexes[:3]] == [1, 2, 3]


class _Discard(io.RawIOBase):
    """A stream that keeps nothing (so the traced heap is the writer's own), but counts."""

    def __init__(self) -> None:
        self.pos = 0

    def writable(self) -> bool:
        return True

    def write(self, b: object) -> int:
        n = memoryview(b).nbytes  # type: ignore[arg-type]
        self.pos += n
        return n

    def tell(self) -> int:
        return self.pos


def test_an_open_recording_keeps_a_fraction_of_the_librarys_index_in_memory() -> None:
    """Per chunk: the library's ChunkIndex objects against the packed records (traced heap)."""

    def traced(w: Writer, chunks: int) -> int:
        w.start(profile="", library="test")
        a = w.register_schema(name="a", encoding="jsonschema", data=b"{}")
        ch = [w.register_channel(f"t/{i}", message_encoding="json", schema_id=a) for i in range(4)]
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]
            for k in range(chunks):
                for c in ch:
                    w.add_message(c, log_time=10**12 + k, data=b"{}", publish_time=10**12 + k)
                w.flush()
            return tracemalloc.get_traced_memory()[0] - before
        finally:
            tracemalloc.stop()

    n = 2_000
    plain = traced(Writer(cast(IO[bytes], _Discard()), chunk_size=1 << 20), n) / n
    packed = traced(packed_writer(cast(IO[bytes], _Discard()), chunk_size=1 << 20), n) / n
    assert packed < 200, f"{packed:.0f} bytes a chunk"
    assert packed < plain / 3, f"packed {packed:.0f} against the library's {plain:.0f} a chunk"
    with tempfile.TemporaryDirectory() as d:
        w = packed_writer(cast(IO[bytes], _Discard()), chunk_size=1 << 20, spill_dir=Path(d))
        spilled = traced(w, n) / n
        chunk_indexes(w).close()
    # On disk, what stays in memory is at most the spill buffer (64 KB), however many chunks:
    # the in-memory index of these 2 000 holds ~230 KB.
    assert spilled * n < 80 * 1024, f"spilled: {spilled * n / 1024:.0f} KB in memory"


def test_the_recorder_writes_through_the_packed_index(tmp_path: Path) -> None:
    log = simulate(DEFAULT_SUBJECT, default_course(), beta=2.0, seed=1, duration_s=3.0)
    batches = batches_from_run(log)
    now = [0.0]
    path = tmp_path / "s.mcap"
    sink = McapSink(path, {}, clock=lambda: now[0])
    index = chunk_indexes(sink._w)
    assert isinstance(index, PackedChunkIndexes)
    for b in batches:
        now[0] += 0.02
        sink.write("negdamp/exo1/telemetry", protocol.TELEMETRY.encode(b), 1, 0)
    # The index waits on disk in a file with no name: the folder shows the recording alone.
    assert [p.name for p in tmp_path.iterdir()] == ["s.mcap"]
    sink.close()
    assert [p.name for p in tmp_path.iterdir()] == ["s.mcap"]
    # A chunk closed at every flush (3 s of batches at 0.5 s), the first at once.
    assert len(index) == sink.chunks == round(3.0 / FLUSH_INTERVAL_S) + 1
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert len(summary.chunk_indexes) == len(index)
    assert sum(1 for _ in iter_messages(path)) == len(batches)

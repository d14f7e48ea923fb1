"""The MCAP writer's chunk index, kept packed in memory while a recording is open.

The mcap library's ``Writer`` keeps one ``ChunkIndex`` object per chunk written until the file is
finished, because the summary section at the end of the file lists them all. As Python objects
(a dataclass with its ``__dict__``, eight integers, a dict of message-index offsets) they take
about 650 bytes each; the recorder closes a chunk every 0.5 s (``recorder.FLUSH_INTERVAL_S``),
so a recording open all day grew the station by ~4.7 MB an hour for them alone
(docs/benchmarks.md, "Station memory"). :class:`PackedChunkIndexes` takes their place: each
record is serialised as it is appended, exactly as the summary will hold it (~110 bytes), and
iterating hands back records that write those bytes verbatim, so the file is byte for byte the
one the library's own list would give (tests/recording/test_packed_index.py).

Packed, they still grew by ~130 bytes a chunk, ~0.95 MB an hour, as long as the file was open. A
recording on disk therefore keeps them on disk too: :func:`packed_writer` with ``spill_dir``
writes each record to an unnamed temporary file there (it vanishes with the process, whatever
ends it) and reads them back, in order, only when the summary is written. Memory then stays flat
however long the recording runs (docs/benchmarks.md, "A lab day").
"""

from __future__ import annotations

import io
import struct
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from mcap.data_stream import RecordBuilder
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer

from shared.errors import NegdampError

_SLOT = "_Writer__chunk_indices"
"""Where ``mcap.writer.Writer`` (mcap 1.6, pinned in pyproject.toml) keeps its chunk indexes: a
list it only appends to (per chunk) and iterates once (in ``finish``)."""


class _Packed:
    """One chunk-index record, already serialised; what ``Writer.finish`` calls ``write`` on."""

    __slots__ = ("_data",)

    def __init__(self, data: memoryview) -> None:
        self._data = data

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self._data)


_HEADER = struct.Struct("<BQ")
"""An MCAP record's opcode and content length: what a record starts with."""
_SPILL_BUFFER = 64 * 1024
"""Bytes of records kept in memory before they are written to the spill file."""


class PackedChunkIndexes:
    """Stands in for the writer's ``list[ChunkIndex]``: ``append`` and iteration only.

    ``spill``: the file the serialised records go to (an unnamed temporary file beside the
    recording); by default a buffer in memory. Iterating reads them back in order and may be
    done once (``Writer.finish`` does it once); then the spill file is closed."""

    def __init__(self, spill: IO[bytes] | None = None) -> None:
        self._spill: IO[bytes] = io.BytesIO() if spill is None else spill
        self._pending = bytearray()
        self._n = 0

    def append(self, index: ChunkIndex) -> None:
        rb = RecordBuilder()
        index.write(rb)
        self._pending += rb.end()
        self._n += 1
        if len(self._pending) >= _SPILL_BUFFER:
            self._write_pending()

    def _write_pending(self) -> None:
        self._spill.write(self._pending)
        self._pending.clear()

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[_Packed]:
        self._write_pending()
        spill = self._spill
        spill.seek(0)
        for _ in range(self._n):  # TemporaryFile and BytesIO both read through a buffer
            header = spill.read(_HEADER.size)
            _, length = _HEADER.unpack(header)
            yield _Packed(memoryview(header + spill.read(length)))
        spill.close()

    def close(self) -> None:
        """Let go of the spill file (a recording that is abandoned rather than finished)."""
        self._spill.close()


def packed_writer(
    stream: IO[bytes],
    *,
    chunk_size: int,
    compression: CompressionType = CompressionType.ZSTD,
    spill_dir: Path | None = None,
) -> Writer:
    """An mcap ``Writer`` whose chunk index is a :class:`PackedChunkIndexes`, kept in an unnamed
    temporary file in ``spill_dir`` when one is given (else in memory)."""
    w = Writer(stream, chunk_size=chunk_size, compression=compression)
    current = getattr(w, _SLOT, None)
    if not isinstance(current, list) or current:
        # A release of mcap that keeps its index elsewhere: refuse rather than write a file
        # whose summary would lack the chunks (pyproject.toml pins the version this fits).
        raise NegdampError(
            "this mcap release keeps its chunk index where negdamp does not expect it; "
            "install the version pinned in pyproject.toml"
        )
    # Closed by PackedChunkIndexes once read back, or by its close(): it outlives this call.
    spill = None if spill_dir is None else tempfile.TemporaryFile(dir=spill_dir)  # noqa: SIM115
    setattr(w, _SLOT, PackedChunkIndexes(spill))
    return w


def chunk_indexes(w: Writer) -> PackedChunkIndexes:
    """The packed chunk index of a writer made by :func:`packed_writer`."""
    index = getattr(w, _SLOT, None)
    if not isinstance(index, PackedChunkIndexes):
        raise TypeError("not a writer made by packed_writer()")
    return index

"""Recovering a truncated recording (a crash, a power cut): every complete message of the
unfinished file is copied into a fresh, indexed MCAP file."""

from __future__ import annotations

from pathlib import Path
from typing import IO, cast

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from ground_station.recording.reader import CORRUPT, READ_CAP, BoundedReads, corrupt, why
from ground_station.recording.recorder import CHUNK_BYTES
from shared.errors import NegdampError, check_file

MAGIC = b"\x89MCAP0\r\n"


def _check_paths(src: Path, dst: Path) -> None:
    """Refuse what cannot be recovered before writing anything (issue #17: an empty file "kept
    0 messages", a 5-byte one raised struct.error, a missing output folder FileNotFoundError)."""
    check_file(src)
    if src.resolve() == dst.resolve():
        raise NegdampError("recover writes a new file: -o must differ from the input")
    with src.open("rb") as f:
        head = f.read(len(MAGIC))
    if not head:
        raise NegdampError(f"{src}: empty file, nothing to recover")
    if len(head) < len(MAGIC) and MAGIC.startswith(head):
        raise NegdampError(f"{src}: ends inside the MCAP magic ({len(head)} bytes): nothing to "
                           "recover")  # fmt: skip
    if head != MAGIC:
        raise NegdampError(f"{src}: not an MCAP file (no MCAP magic at byte 0)")
    if not dst.parent.is_dir():
        raise NegdampError(f"-o {dst}: no folder {dst.parent} to write into")


def _copy(fin: IO[bytes], w: Writer) -> tuple[int, str | None]:
    """Every complete record of ``fin`` into ``w``; (messages, why the input ended early)."""
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    n = 0
    try:
        stream = cast("IO[bytes]", BoundedReads(fin))
        records = StreamReader(stream, emit_chunks=False, record_size_limit=READ_CAP).records
        for rec in records:
            if isinstance(rec, Schema):
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.schema_id in schemas:
                channels[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schemas[rec.schema_id], rec.metadata
                )
            elif isinstance(rec, Message) and rec.channel_id in channels:
                w.add_message(channels[rec.channel_id], rec.log_time, rec.data,
                              rec.publish_time, rec.sequence)  # fmt: skip
                n += 1
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, rec.metadata)
    except (*CORRUPT, ValueError, OSError, RuntimeError, MemoryError) as exc:
        # struct.error: the file ends inside a record's fixed-size field.
        if isinstance(exc, (RuntimeError, MemoryError)) and not corrupt(exc):
            raise
        text = why(exc)
        return n, text if text == type(exc).__name__ else f"{type(exc).__name__}: {text}"
    return n, None


def recover(src: Path, dst: Path) -> tuple[int, str | None]:
    """Copy every complete message of ``src`` into a fresh ``dst``; (messages, where it ended).
    Nothing to recover (no complete message) is an error, and no ``dst`` is left behind."""
    _check_paths(src, dst)
    try:
        fout = dst.open("wb")
    except OSError as exc:
        raise NegdampError(f"-o {dst}: {exc.strerror}") from None
    with src.open("rb") as fin, fout:
        w = Writer(fout, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        w.start(profile="", library="negdamp recover")
        n, stop = _copy(fin, w)
        w.finish()
    if n == 0:
        dst.unlink()
        raise NegdampError(
            f"{src}: nothing to recover: no complete message in it"
            + (f" (it ends: {stop})" if stop else "")
        )
    return n, stop

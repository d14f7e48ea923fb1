"""Reading negdamp recordings (MCAP) back: messages by topic, telemetry as arrays.

Errors name the file and the topic or byte offset: a file that is not MCAP, a corrupt one, a
channel whose schema is not one of ours. A truncated file is read up to where it ends. Messages
that do not decode (quarantined by the recorder, or raw in an older recording) are skipped and
counted by key and reason (``quarantine.Skipped``), never a reason to refuse the file.
"""

from __future__ import annotations

import io
import logging
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Final, cast

import msgspec
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import McapReader, NonSeekingReader, make_reader
from mcap.stream_reader import get_chunk_data_stream
from mcap.summary import Summary
from zstandard import ZstdError

from ground_station.recording import quarantine
from ground_station.recording.columns import Columnar, RaggedError, columns
from ground_station.recording.quarantine import Skipped
from shared import protocol
from shared.collector import paused_gc
from shared.errors import NegdampError

if TYPE_CHECKING:  # the simulator (numba, its plant) only for writing recordings from a run
    from device.sim.runner import RunLog

log = logging.getLogger("negdamp.recording")


@dataclass(slots=True)
class Recorded:
    """One message as recorded."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass
class DeviceRecording:
    device_id: str
    arrays: dict[str, np.ndarray]
    """Telemetry columns over the whole recording, in tick order (``tick``, ``t_s``, …)."""
    windows: list[protocol.TunerWindow] = field(default_factory=list)
    statuses: list[protocol.Status] = field(default_factory=list)
    skipped: dict[str, dict[str, int]] = field(default_factory=dict)
    """Messages on this device's keys that were quarantined or did not decode: by key, by
    reason (issue #17: counted and reported, never a reason to refuse the session)."""

    @property
    def has_truth(self) -> bool:
        return "terrain" in self.arrays


CORRUPT: Final = (
    McapError,
    EOFError,
    struct.error,
    ZstdError,
    UnicodeDecodeError,
    KeyError,
    OverflowError,
)
"""What reading a damaged MCAP file raises: cut short, or a record or compressed chunk that does
not parse (flipped bytes). A finished file's is a clear error naming where; an unfinished
(crashed) file ends there, with what came before kept. Beyond the library's own errors, flipped
bytes were measured to raise (docs/reliability.md, "damaged recording"): UnicodeDecodeError from
a record's string, KeyError from a message whose channel id the file does not declare,
OverflowError from an offset or length that is not one, and what decompressing a damaged chunk
raises (:func:`corrupt`). A length beyond the file's end, or beyond :data:`READ_CAP`, is read
short (:class:`BoundedReads`) rather than allocated."""


_DECOMPRESS: Final = get_chunk_data_stream.__code__
"""mcap's chunk decompression (mcap 1.6, pinned): what it raises is the chunk's bytes' doing."""


def corrupt(exc: BaseException) -> bool:
    """Whether reading raised ``exc`` because the file is damaged: one of :data:`CORRUPT`, or a
    RuntimeError or MemoryError raised while a chunk was decompressed. ``lz4.frame`` raises a bare
    RuntimeError for a damaged frame (recordings of other tools may use LZ4), and zstd allocates
    what a frame header declares (one flipped bit there: 7·10¹⁷ bytes). Raised anywhere else,
    they are not the file's and go on up."""
    if isinstance(exc, CORRUPT):
        return True
    if type(exc) not in (RuntimeError, MemoryError):
        return False
    tb = exc.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code is _DECOMPRESS:
            return True
        tb = tb.tb_next
    return False


READ_CAP: Final = 1 << 28
"""The largest read: no record of a recording is larger (the recorder's chunks are 1 MiB; the
in-order read refuses a larger record)."""


class BoundedReads:
    """The recording's file, with reads clipped to what is left of it and to :data:`READ_CAP`: a
    damaged chunk length (2⁴⁰ bytes, say) becomes a short read, which the reader reports as a
    file cut short, instead of an attempt to allocate it (MemoryError) or to hold the rest of a
    day's file in memory."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self._size = os.fstat(f.fileno()).st_size

    def read(self, n: int | None = -1) -> bytes:
        if n is None or n < 0:
            return self._f.read()
        return self._f.read(min(n, READ_CAP, max(0, self._size - self._f.tell())))

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()

    def seekable(self) -> bool:
        return True


def iter_messages(path: Path, skipped: Skipped | None = None) -> Iterator[Recorded]:
    """Every negdamp message, in file order; a truncated file yields what it holds, then stops.
    Quarantined messages are not yielded: counted in ``skipped`` by their key and reason."""
    try:
        f = path.open("rb")
    except OSError as exc:
        raise NegdampError(f"{path}: {exc.strerror}") from None
    with f:
        head = f.read(8)
        if head[:5] != b"\x89MCAP":
            raise NegdampError(f"{path}: not an MCAP file (no MCAP magic at byte 0)")
        f.seek(0)
        bounded = cast("IO[bytes]", BoundedReads(f))
        try:
            reader: McapReader = make_reader(bounded)
            summary = reader.get_summary()
        except (*CORRUPT, ValueError, OSError):
            # No summary to trust (struct.error: cut inside a fixed-size field; OSError: a file
            # shorter than the footer, whose end cannot be sought back from): read raw.
            summary = None
        f.seek(0)
        if summary is None or (summary.chunk_indexes and not _declares_all(summary)):
            # Unfinished (crashed): read the records in order. So too a finished file whose
            # summary does not repeat its channels or schemas (other tools' writers may leave
            # them out): they are in the data section, ahead of their messages.
            reader = NonSeekingReader(bounded, record_size_limit=READ_CAP)
        try:
            for schema, channel, msg in reader.iter_messages(log_time_order=False):
                if channel.topic == quarantine.TOPIC:
                    _count_quarantined(msg.data, skipped)
                    continue
                if schema is None or protocol.kind_of(channel.topic) is None:
                    raise NegdampError(
                        f"{path}: topic {channel.topic!r} has schema "
                        f"{getattr(schema, 'name', None)!r}, not a negdamp message"
                    )
                yield Recorded(channel.topic, msg.log_time, msg.publish_time, msg.data)
        except OSError as exc:
            raise NegdampError(f"{path}: cannot be read: {exc.strerror or exc}") from None
        except Exception as exc:
            if not corrupt(exc):
                raise
            if summary is not None:
                raise NegdampError(f"{path}: corrupt at byte {f.tell()}: {why(exc)}") from None
            # A truncated file ends here; what came before is kept.


def _declares_all(summary: Summary) -> bool:
    """Whether the summary holds every channel, and every channel's schema."""
    return bool(summary.channels) and all(
        c.schema_id == 0 or c.schema_id in summary.schemas for c in summary.channels.values()
    )


def why(exc: BaseException) -> str:
    """What was wrong, in a line: a KeyError's text is only the key."""
    if isinstance(exc, KeyError):
        return f"a record names id {exc}, which the file does not declare"
    return str(exc) or type(exc).__name__


def _count_quarantined(data: bytes, skipped: Skipped | None) -> None:
    if skipped is None:
        return
    try:
        q = quarantine.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError):
        skipped.add(quarantine.TOPIC, "unreadable_quarantine_record")
        return
    skipped.add(q.key, q.reason)


def in_range(
    path: Path,
    start_s: float | None = None,
    end_s: float | None = None,
    skipped: Skipped | None = None,
) -> Iterator[tuple[float, Recorded]]:
    """The recording's messages with their receive time relative to the first, within
    ``[start_s, end_s]`` seconds."""
    t0_log: int | None = None
    for m in iter_messages(path, skipped):
        if t0_log is None:
            t0_log = m.log_time_ns
        rel = (m.log_time_ns - t0_log) * 1e-9
        if start_s is not None and rel < start_s:
            continue
        if end_s is not None and rel > end_s:
            break
        yield rel, m


def iter_decoded(
    path: Path,
    skipped: Skipped,
    start_s: float | None = None,
    end_s: float | None = None,
) -> Iterator[tuple[float, Recorded, Any]]:
    """``(receive time s, message as recorded, decoded message)`` for every message that
    decodes; those that do not (a recording made before the quarantine channel) are counted in
    ``skipped`` by key and reason, never a reason to refuse the file."""
    for rel, m in in_range(path, start_s, end_s, skipped):
        kind = protocol.kind_of(m.topic)
        assert kind is not None  # iter_messages yields negdamp topics only
        try:
            msg = protocol.CODECS[kind].decode(m.data)
        except protocol.Rejected as exc:
            skipped.add(m.topic, str(exc.reason))
            continue
        yield rel, m, msg


def load(
    path: Path,
    skipped: Skipped | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
) -> dict[str, DeviceRecording]:
    """Telemetry, tuner windows and statuses of every device in a recording (within
    ``[start_s, end_s]`` s of its first message); what was skipped is counted in ``skipped``
    and in each device's ``skipped``."""
    quiet = skipped is not None  # the caller reports what was skipped
    skipped = skipped if skipped is not None else Skipped()
    seen = Skipped()
    # The collector is paused while the messages become arrays: every decoded batch is ~30
    # tracked lists and structs, and generation-2 collections rescanning them cost more than
    # the decoding itself (2.1 s against 0.8 s for a 10-minute recording; bench/recording.py).
    with paused_gc():
        try:
            out = _load(path, seen, start_s, end_s, columnar=True)
        except RaggedError:  # a batch the vectorised builder leaves to the per-batch one
            seen = Skipped()
            out = _load(path, seen, start_s, end_s, columnar=False)
    skipped.counts.update(seen.counts)
    for dev, rec in out.items():
        rec.skipped = seen.by_key(dev)
    if seen.total and not quiet:
        log.warning("%s: %s", path, seen.describe())
    return out


def _load(
    path: Path, skipped: Skipped, start_s: float | None, end_s: float | None, *, columnar: bool
) -> dict[str, DeviceRecording]:
    """:func:`load`'s reading: telemetry through :class:`columns.Columnar` (``columnar``) or
    through :func:`columns.columns`, batch by batch (the reference; a ragged batch)."""
    builders: dict[str, Columnar] = {}
    batches: dict[str, list[protocol.TelemetryBatch]] = {}
    out: dict[str, DeviceRecording] = {}
    for _, m, msg in iter_decoded(path, skipped, start_s, end_s):
        dev = m.topic.split("/")[1]
        rec = out.get(dev)
        if rec is None:
            rec = out[dev] = DeviceRecording(dev, {})
        if isinstance(msg, protocol.TelemetryBatch):
            if columnar:
                builder = builders.get(dev)
                if builder is None:
                    builder = builders[dev] = Columnar()
                builder.add(msg)
            else:
                batches.setdefault(dev, []).append(msg)
        elif isinstance(msg, protocol.TunerWindow):
            rec.windows.append(msg)
        elif isinstance(msg, protocol.Status):
            rec.statuses.append(msg)
    for dev, builder in builders.items():
        out[dev].arrays = builder.finish()
    for dev, bs in batches.items():
        out[dev].arrays = columns(bs)
    return out


_CONSTANT = {"beta_cmd_seq": 1, "fault": 0, "state": int(protocol.DeviceState.ASSISTING)}
"""Telemetry fields a simulated run does not log: as a device assisting under one β command."""


def _per_tick(source: Any, name: str, sl: slice) -> list[Any]:
    """Field ``name`` of ticks ``sl`` from a log with legs on axis 1: ``q_left`` is ``q[:, 0]``,
    ``human_power_right_w`` is ``human_power_w[:, 1]``, ``beta`` is ``beta``."""
    for leg, side in enumerate(("_left", "_right")):
        if side in name:
            column: list[Any] = getattr(source, name.replace(side, "", 1))[sl, leg].tolist()
            return column
    whole: list[Any] = getattr(source, name)[sl].tolist()
    return whole


def batches_from_run(
    log: RunLog, device_id: str = "exo1", batch: int = 10
) -> list[protocol.TelemetryBatch]:
    """A simulated run as the telemetry batches a device would have sent (with ground truth):
    for writing recordings without running the two processes (benchmarks, tests)."""
    out = []
    for seq, k in enumerate(range(0, log.n - batch + 1, batch), start=1):
        sl = slice(k, k + batch)
        samples: dict[str, Any] = {
            name: [_CONSTANT[name]] * batch if name in _CONSTANT else _per_tick(log, name, sl)
            for name in protocol.SAMPLE_FIELDS
        }
        truth = {name: _per_tick(log.truth, name, sl) for name in protocol.TRUTH_FIELDS}
        out.append(
            protocol.TelemetryBatch(
                seq=seq,
                t_mono_s=1000.0 + k / log.fs_hz,
                device_id=device_id,
                tick0=k,
                **samples,
                truth=protocol.Truth(**truth),
            )
        )
    return out

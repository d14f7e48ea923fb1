"""Crash-safe MCAP recording of everything under ``negdamp/**`` (docs/architecture.md#wire).

One channel per key (the key is the topic), JSON messages with their JSON Schema embedded, so
Foxglove and the ``mcap`` CLI read them. log time = when we received it, publish time = the
sender's monotonic time (``t_mono_s``). Session metadata (devices, subject, configuration,
software version) is MCAP metadata.

Crash safety: the chunk in progress is closed and the file flushed to the kernel every
:data:`FLUSH_INTERVAL_S` (and when the traffic pauses), so a SIGKILL loses at most that much; a
chunk left open until it fills (the mcap library's default 1 MiB) loses everything.
Closing chunks by time rather than by a small size also bounds what the writer keeps in memory
until the file closes: one chunk-index entry per chunk, two a second instead of the ~10 a second
of 16 KiB chunks (docs/benchmarks.md, "Station memory"). ``negdamp recover`` turns what a crash
left into an indexed file.

Hostile or broken traffic: a message that does not decode with its key's codec goes to the
quarantine channel (``quarantine``), so every other channel holds only messages valid against its
schema, and no reader refuses the session for them (issue #17).

The recorder runs off the telemetry path: its own Zenoh subscriber feeds a ring channel that its own
thread drains, so a slow disk can only make it drop (counted), never slow the tuning.
"""

from __future__ import annotations

import collections
import datetime as dt
import enum
import hashlib
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, cast

import msgspec
import zenoh
from mcap.writer import Writer

from ground_station.recording import quarantine
from ground_station.recording.packed_index import chunk_indexes, packed_writer
from shared import keys, protocol
from shared.errors import NegdampError
from shared.transport import CachedHeads, advanced_subscriber

log = logging.getLogger("negdamp.recorder")

CHUNK_BYTES = 1024 * 1024
"""A chunk's cap (uncompressed); chunks close by time first (:data:`FLUSH_INTERVAL_S`: ~80 KiB of
500 Hz telemetry), by size only in a burst such as a cache recovery."""
FLUSH_INTERVAL_S = 0.5
VERSION = "0.1.0"

_RECOVERED = ("/telemetry", "/events")
POLL_S = 0.1
"""How long the writer thread sleeps when its queue is empty. Each wake-up finds the processor's
caches cold, so messages written in batches of a tenth of a second cost far less than one at a
time: at 0.01 s the recorder process took 4.1–4.2 % of a core beside a 500 Hz device, at 0.1 s
2.8–3.0 % (its writer thread 2.3–2.4 → 1.05–1.1 %; docs/benchmarks.md, "Recording"). The file is
flushed every :data:`FLUSH_INTERVAL_S` all the same."""
SEEN_WINDOW = 4096
JOIN_HOLD_S = 1.5
"""How long a device's telemetry is held when the recorder joins it running (its first batch
does not start at tick 0), for its cached head to arrive: the head is fetched when the device's
publisher is seen and again 1 s later (:class:`~shared.transport.CachedHeads`)."""
QUEUE_SAMPLES = 200_000
"""Bound on what waits to be written (about a minute of everything); beyond it the oldest go,
counted (``Recorder.overflowed``) and said at the end."""


class Unchecked(enum.Enum):
    UNCHECKED = enum.auto()


UNCHECKED = Unchecked.UNCHECKED
"""``McapSink.write`` decodes the message itself."""


class McapSink:
    """The MCAP file itself: schemas and channels registered on first use."""

    def __init__(
        self,
        path: Path,
        metadata: dict[str, str],
        *,
        chunk_bytes: int = CHUNK_BYTES,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._f: IO[bytes] = path.open("wb")
        except OSError as exc:
            raise NegdampError(f"cannot record to {path}: {exc.strerror}") from None
        # The chunk index waits for the summary in a temporary file beside the recording: an
        # open recording's memory does not grow with its length.
        self._w: Writer = packed_writer(self._f, chunk_size=chunk_bytes, spill_dir=path.parent)
        self._w.start(profile="", library=f"negdamp {VERSION}")
        self._w.add_metadata("session", metadata)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        """One channel per key (the quarantine's apart)."""
        self._quarantine: int | None = None
        self.max_channels = quarantine.MAX_CHANNELS
        self.messages = 0
        self.quarantined = quarantine.Skipped()
        """Messages written to the quarantine channel (of ``messages``), by key and reason."""
        self._clock = clock
        # The first flush is due at once: header and metadata reach the disk with the first
        # message (or the recorder's first idle moment), and a disk that refuses them is reported
        # as every later write error is (Recorder.error), not by the constructor.
        self._last_flush = clock() - FLUSH_INTERVAL_S

    def _channel(self, key: str, kind: str) -> int:
        ch = self._channels.get(key)
        if ch is None:
            sid = self._schemas.get(kind)
            if sid is None:
                codec = protocol.CODECS[kind]
                sid = self._w.register_schema(
                    name=f"negdamp.{codec.kind.__name__}",
                    encoding="jsonschema",
                    data=json.dumps(codec.json_schema()).encode(),
                )
                self._schemas[kind] = sid
            ch = self._w.register_channel(topic=key, message_encoding="json", schema_id=sid)
            self._channels[key] = ch
        return ch

    def _quarantine_channel(self) -> int:
        """The quarantine's channel, opened on first use whatever :attr:`max_channels` says."""
        if self._quarantine is None:
            sid = self._w.register_schema(
                name=quarantine.SCHEMA_NAME, encoding="jsonschema", data=quarantine.schema_json()
            )
            self._quarantine = self._w.register_channel(
                topic=quarantine.TOPIC, message_encoding="json", schema_id=sid
            )
        return self._quarantine

    def no_room_for(self, key: str) -> tuple[str, str] | None:
        """The quarantine verdict for a message that decodes on ``key`` when ``key`` has no
        channel and the recording has :attr:`max_channels` already; None while there is room."""
        if key in self._channels or len(self._channels) < self.max_channels:
            return None
        return (quarantine.TOO_MANY_KEYS, f"the recording has its {self.max_channels} channels")

    def write(
        self,
        key: str,
        payload: bytes,
        log_time_ns: int,
        publish_time_ns: int,
        verdict: tuple[str, str] | Unchecked | None = UNCHECKED,
    ) -> bool:
        """Record one message: on its key's channel if it decodes there, else quarantined
        (``quarantine``: every channel's messages then match its schema). ``verdict``: the
        caller's ``quarantine.verdict`` of it, if it has one. True if it went to its own
        channel."""
        bad = quarantine.verdict(key, payload) if isinstance(verdict, Unchecked) else verdict
        if bad is None:
            bad = self.no_room_for(key)
        if bad is None:
            kind = protocol.kind_of(key)
            assert kind is not None  # verdict() decoded it with this kind's codec
            channel, data = self._channel(key, kind), payload
        else:
            channel, data = self._quarantine_channel(), quarantine.record(key, payload, *bad)
            self.quarantined.add(key, bad[0])
        self._w.add_message(
            channel_id=channel,
            log_time=log_time_ns,
            data=data,
            publish_time=publish_time_ns,
            sequence=self.messages,
        )
        self.messages += 1
        self.flush_due()
        return bad is None

    @property
    def chunks(self) -> int:
        """Chunks written so far (each an entry of the packed chunk index kept until close)."""
        return len(chunk_indexes(self._w))

    def flush_due(self) -> None:
        """Close the chunk in progress and hand the file to the kernel if
        :data:`FLUSH_INTERVAL_S` has passed since the last time (a chunk with no messages is
        not written)."""
        now = self._clock()
        if now - self._last_flush >= FLUSH_INTERVAL_S:
            self._w.flush()
            self._last_flush = now

    def close(self) -> None:
        try:
            self._w.finish()
        finally:
            chunk_indexes(self._w).close()  # the spill file, even when finishing failed
            self._f.close()


def _publish_time_ns(payload: bytes, msg: msgspec.Struct | None = None) -> int:
    """The sender's ``t_mono_s`` in ns: from ``msg``, the payload decoded, when given (its
    ``protocol.Time`` is in range), else found in the bytes without decoding them."""
    t_msg = getattr(msg, "t_mono_s", None)
    if isinstance(t_msg, float):
        return int(t_msg * 1e9)
    i = payload.rfind(b'"t_mono_s":')
    if i < 0:
        return 0
    j = i + 11
    k = j
    while k < len(payload) and payload[k : k + 1] in b"0123456789.eE+-":
        k += 1
    try:
        t = float(payload[j:k])
    except ValueError:
        return 0
    # Only a time a message may carry (``protocol.Time``): a hostile 1e999 (inf) or -5 would
    # not fit MCAP's unsigned 64-bit field and stop the writer.
    return int(t * 1e9) if 0.0 <= t <= 1e10 else 0


def steady_wall_ns() -> Callable[[], int]:
    """Wall-clock time that never jumps: the wall clock read once, advanced by the monotonic
    clock. MCAP log times are durations to replay and ``--start/--end``; an NTP step or a user
    setting the clock mid-session must not tear the recording apart (tests/faults)."""
    wall0, mono0 = time.time_ns(), time.monotonic_ns()
    return lambda: wall0 + (time.monotonic_ns() - mono0)


class _Seen:
    """The last :data:`SEEN_WINDOW` payloads of one key, by digest: a sample that comes both live
    (or through recovery) and in a cache fetch is written once. Equal bytes on one key are one
    message (each carries its sender's ``seq`` and ``t_mono_s``); the window spans the device's
    whole cache (1 000 telemetry batches) and what arrives while it is fetched."""

    def __init__(self) -> None:
        self._order: collections.deque[bytes] = collections.deque()
        self._set: set[bytes] = set()

    def first(self, payload: bytes) -> bool:
        """True the first time these bytes are seen (within the window)."""
        d = hashlib.blake2b(payload, digest_size=16).digest()
        if d in self._set:
            return False
        self._set.add(d)
        self._order.append(d)
        if len(self._order) > SEEN_WINDOW:
            self._set.discard(self._order.popleft())
        return True


@dataclass
class _Joining:
    """One device's telemetry while the recorder joins it: held from its first batch until the
    batches held run from tick 0 without a hole or :data:`JOIN_HOLD_S` has passed, then written
    in tick order (:meth:`Recorder._release`)."""

    until_ns: int
    held: list[tuple[int, bytes, protocol.TelemetryBatch]] = field(default_factory=list)
    """(received_ns, payload, batch) in arrival order."""
    covered: int = 0
    """Ticks 0 … ``covered`` − 1 are held without a hole."""
    ahead: dict[int, int] = field(default_factory=dict)
    """Held batches beyond a hole: first tick → end."""
    end: int = 0
    """The end of the latest batch held."""

    def hold(self, received_ns: int, payload: bytes, batch: protocol.TelemetryBatch) -> None:
        """Keep one batch; what runs on from tick 0 is followed as it comes, so a whole cached
        head (1 000 batches) costs a dictionary step a batch, not a sort."""
        self.held.append((received_ns, payload, batch))
        tick0 = batch.tick0
        stop = tick0 + len(batch)
        self.end = max(self.end, stop)
        if tick0 > self.covered:
            self.ahead[tick0] = max(stop, self.ahead.get(tick0, 0))
            return
        self.covered = max(self.covered, stop)
        while (nxt := self.ahead.pop(self.covered, None)) is not None:
            self.covered = max(self.covered, nxt)

    def complete(self) -> bool:
        """The held batches run from tick 0 to the latest without a hole."""
        return self.covered >= self.end


class Recorder:
    """Subscribes to ``negdamp/**`` and records it from its own thread."""

    def __init__(
        self,
        session: zenoh.Session,
        path: Path,
        metadata: dict[str, str],
        *,
        clock_ns: Callable[[], int] | None = None,
    ) -> None:
        self.sink = McapSink(path, metadata)
        self.clock_ns = clock_ns or steady_wall_ns()
        # One queue in arrival order for every subscriber (a replay depends on commands and
        # telemetry keeping their order). The callbacks only stamp and append.
        self._queue: collections.deque[tuple[int, zenoh.Sample]] = collections.deque(
            maxlen=QUEUE_SAMPLES
        )
        self._sub = session.declare_subscriber(keys.ALL, self._on_plain)
        # Telemetry and events through Zenoh's advanced subscriber: what an outage held up is
        # recovered from the device's cache and recorded too (the plain subscriber never sees
        # recovered samples; it records everything else).
        self._recovering = [
            advanced_subscriber(session, keys.ALL_TELEMETRY, self._on_sample),
            advanced_subscriber(session, keys.ALL_EVENTS, self._on_sample),
        ]
        # And each device's whole cache when its publisher is seen: a recorder joining a
        # running device gets the head its advanced subscriber may miss (CachedHeads says why);
        # what comes twice is written once (_Seen).
        self._heads = [
            CachedHeads(session, keys.ALL_TELEMETRY, self._on_sample),
            CachedHeads(session, keys.ALL_EVENTS, self._on_sample),
        ]
        self._seen: dict[str, _Seen] = {}
        self._joining: dict[str, _Joining] = {}
        self._joined: set[str] = set()
        """Telemetry keys written as they come: their head is in the file."""
        self.duplicates = 0
        """Samples that came twice (live and from a cache) and were written once."""
        self._stop = threading.Event()
        self.error: str | None = None
        self.dropped = 0
        self.overflowed = 0
        """Received but pushed out of the full queue before they were written (a flood beyond
        what the disk keeps up with): not in the file."""
        self._thread = threading.Thread(target=self._run, name="negdamp-recorder", daemon=True)
        self._thread.start()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        q = self._queue
        if len(q) >= QUEUE_SAMPLES:  # (a racy count at worst: Zenoh's threads, no lock)
            self.overflowed += 1  # the append pushes the oldest out
        q.append((self.clock_ns(), sample))

    def _on_plain(self, sample: zenoh.Sample) -> None:
        if not str(sample.key_expr).endswith(_RECOVERED):  # those come through the others
            self._on_sample(sample)

    def _write(self, received_ns: int, sample: zenoh.Sample) -> None:
        if self.error is not None:
            self.dropped += 1
            return
        payload = sample.payload.to_bytes()
        key = str(sample.key_expr)
        msg, bad = quarantine.check(key, payload)
        if bad is None:  # a key beyond the file's channels: quarantined, no state kept for it
            bad = self.sink.no_room_for(key)
        if bad is None and key.endswith("/telemetry") and key not in self._joined:
            self._hold(key, received_ns, payload, msg)
            return
        self._record(key, payload, received_ns, msg, bad)

    def _record(
        self,
        key: str,
        payload: bytes,
        received_ns: int,
        msg: msgspec.Struct | None,
        bad: tuple[str, str] | None,
    ) -> None:
        # Only valid messages are deduplicated: a peer's repeated garbage is kept, every copy.
        if (
            bad is None
            and key.endswith(_RECOVERED)
            and not self._seen.setdefault(key, _Seen()).first(payload)
        ):
            self.duplicates += 1
            return
        self._put(key, payload, received_ns, msg, bad)

    def _put(
        self,
        key: str,
        payload: bytes,
        received_ns: int,
        msg: msgspec.Struct | None,
        bad: tuple[str, str] | None,
    ) -> None:
        """Write one message to the file (counted as dropped once recording has stopped)."""
        if self.error is not None:
            self.dropped += 1
            return
        try:
            self.sink.write(key, payload, received_ns, _publish_time_ns(payload, msg), bad)
        except OSError as exc:  # disk full, device gone: stop recording, keep tuning
            self._stopped(exc)

    def _hold(self, key: str, received_ns: int, payload: bytes, msg: msgspec.Struct | None) -> None:
        """A device's telemetry before its head is in the file. A device heard from its first
        tick is written as it comes. One joined running is held until its cached head has come
        (or :data:`JOIN_HOLD_S`), so that the file holds the session in tick order: the head can
        arrive after the first live batch (:class:`~shared.transport.CachedHeads`)."""
        msg = cast(protocol.TelemetryBatch, msg)  # what the telemetry key's codec decodes
        j = self._joining.get(key)
        if j is None:
            if msg.tick0 == 0:
                self._joined.add(key)
                self._record(key, payload, received_ns, msg, None)
                return
            j = self._joining[key] = _Joining(received_ns + int(JOIN_HOLD_S * 1e9))
        j.hold(received_ns, payload, msg)
        if received_ns >= j.until_ns or j.complete():
            self._release(key)

    def _release(self, key: str) -> None:
        """Write a joined device's held telemetry in tick order, each batch once. The batches
        take the arrival times of the group in that order (a cached head fetched after the first
        live batch is written at the join, where it belongs in the session), so the file read in
        log-time order is in tick order too."""
        j = self._joining.pop(key)
        self._joined.add(key)
        seen = self._seen.setdefault(key, _Seen())
        unique = []
        for h in sorted(j.held, key=lambda h: (h[2].tick0, h[0])):
            if seen.first(h[1]):
                unique.append(h)
            else:
                self.duplicates += 1
        for (_, payload, msg), t_ns in zip(unique, sorted(h[0] for h in unique), strict=True):
            self._put(key, payload, t_ns, msg, None)

    def _release_due(self, now_ns: int, everything: bool = False) -> None:
        for key in [k for k, j in self._joining.items() if everything or now_ns >= j.until_ns]:
            self._release(key)

    def _flush_due(self) -> None:
        if self.error is None:
            try:
                self.sink.flush_due()
            except OSError as exc:
                self._stopped(exc)

    def _stopped(self, exc: OSError) -> None:
        """A write to the file failed: recording stops (what follows is counted as dropped),
        tuning goes on, and the error is logged and kept for the summary."""
        self.error = f"recording to {self.sink.path} stopped: {exc.strerror or exc}"
        log.error("%s", self.error)

    def _run(self) -> None:
        q = self._queue
        while True:
            stopping = self._stop.is_set()  # after the flag, one last full drain
            if not q:
                if stopping:
                    self._release_due(0, everything=True)
                    return
                self._release_due(self.clock_ns())
                self._flush_due()  # what came before a pause reaches the disk too
                time.sleep(POLL_S)
                continue
            while q:
                self._write(*q.popleft())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10.0)
        self._sub.undeclare()
        for head in self._heads:
            head.undeclare()
        for sub in self._recovering:
            sub.undeclare()
        try:
            self.sink.close()
        except OSError as exc:
            self.error = self.error or f"closing {self.sink.path}: {exc.strerror or exc}"


def session_metadata(role: str) -> dict[str, str]:
    return {
        "software": f"negdamp {VERSION}",
        "recorder": role,
        "started_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }

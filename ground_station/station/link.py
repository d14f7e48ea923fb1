"""The ground station on Zenoh (docs/architecture.md#shape, #tuner): what it hears goes, decoded,
into the station's
core (:class:`~ground_station.station.core.StationCore`: windows, scoring, the tuner, β); what the
core decides goes out on the wire, to ``windows.jsonl`` and to the live view.

Zenoh delivers into ring channels (never blocking Zenoh's threads); the station's own thread polls
them, so tuning, publishing and recording never run inside a Zenoh callback. Payloads that do not
decode are counted here (``rejected``), by reason, and never reach the core.

Tuning, telemetry comes through Zenoh's advanced subscriber: after an outage it recovers what the
device's publisher cached (in order, each batch once), and reports what could not be recovered
to the miss listener. A station that joins a running device also fetches the device's whole cache
(:class:`~shared.transport.CachedHeads`, as the recorder does): the advanced subscriber's own
history is sometimes lost to a start-up race (docs/reliability.md's known limit). Until that head
has joined the live stream, the device's batches are held (:class:`_Joining`) and then handed
to the core in order, each once. Observing, commands and telemetry come through one subscriber,
in the order sent, and the station holds no liveliness token (devices must not rely on an
observer).

When a device first appears its configuration (``negdamp/<id>/config``) is asked for, for its
loop rate (the core uses the samples' own clock until it answers, or when nothing does: a
replayed recording).
"""

from __future__ import annotations

import collections
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, TypeVar

import msgspec
import numpy as np
import zenoh

from ground_station.station.core import DeviceTrack, StationCore
from ground_station.station.windowing import Window
from ground_station.viewer.live import LiveView
from shared import keys, protocol
from shared.config import StationConfig
from shared.errors import NegdampError
from shared.protocol import Reason, Rejected, worth_logging
from shared.transport import CachedHeads, advanced_subscriber

log = logging.getLogger("negdamp.ground")

T = TypeVar("T", bound=msgspec.Struct)

CONFIG_TIMEOUT_S = 10.0
"""How long a device's configuration query stays open."""


HEAD_WAIT_S = 2.0
"""How long a device joined late has its batches held for its cached head (its first batch not
seq 1): the cache answers within milliseconds on loopback; past this, what came is handed on in
order and a head that comes later is dropped (the core takes each device's batches in order)."""


@dataclass
class _Joining:
    """One device's telemetry while a station that joined it late waits for the device's cached
    head: live batches and the head's, by ``seq`` (a batch that comes both ways is one)."""

    since: float
    batches: dict[int, protocol.TelemetryBatch] = field(default_factory=dict)
    head: bool = False
    """A batch of the cache has come."""
    live: bool = False
    """A batch has come live (or from the advanced subscriber's history)."""

    def ready(self, now: float) -> bool:
        """The head has come and joins the live batches without a hole (its replies come one by
        one: a part of it is not enough), or the wait is over."""
        if now - self.since > HEAD_WAIT_S:
            return True
        whole = max(self.batches) - min(self.batches) + 1 == len(self.batches)
        return self.head and self.live and whole


class _Controller(msgspec.Struct):
    loop_hz: Annotated[float, msgspec.Meta(ge=50.0, le=5000.0)]  # ControllerConfig's bounds


class _Device(msgspec.Struct):
    controller: _Controller


class _ConfigReply(msgspec.Struct):
    """What the station reads of a device's configuration reply (device/cli.py writes it)."""

    device: _Device


class Station:
    """One ground station serving one or many devices over a Zenoh session."""

    def __init__(
        self,
        cfg: StationConfig,
        session: zenoh.Session,
        *,
        study_dir: Path,
        out_dir: Path | None,
        clock: Callable[[], float] = time.monotonic,
        keep_telemetry: bool = True,
        observe: bool = False,
        viewer: LiveView | None = None,
    ) -> None:
        self.cfg = cfg
        self.session = session
        self.out_dir = out_dir
        self.viewer = viewer
        """Rerun: handed every accepted message; it only enqueues (ground_station.viewer.live)."""
        self.core = StationCore(
            cfg, self, study_dir=study_dir, clock=clock, keep_telemetry=keep_telemetry,
            observe=observe, background_sync=True,
        )  # fmt: skip
        self.rejected: dict[str, int] = {}
        self.errors = 0
        """Messages whose handling raised (:meth:`_handle`): dropped, counted, logged."""
        self.unrecovered: dict[str, int] = {}
        """Telemetry batches Zenoh could not recover (beyond the device's cache), per device."""
        self._clock = clock
        self._asked: dict[str, float] = {}
        """Devices whose configuration was asked for: when, last."""
        self._answered: set[str] = set()
        """Devices whose configuration has come."""
        self._heads: collections.deque[zenoh.Sample] = collections.deque()
        """Samples of the devices' cached heads, appended by Zenoh's threads, drained by
        :meth:`poll`."""
        self._joining: dict[str, _Joining] = {}
        self._joined: set[str] = set()
        """Devices whose batches go to the core as they come (from seq 1, or head settled)."""
        self._configs: collections.deque[tuple[str, bytes]] = collections.deque()
        """Configuration replies, appended by Zenoh's threads, drained by :meth:`poll`."""
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._window_pubs: dict[str, zenoh.Publisher] = {}
        """Per device this station commands: its tuner windows go on the wire too."""
        self._subscribe(observe)
        self._windows_file = None
        self._events_file = None
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            self._windows_file = (out_dir / "windows.jsonl").open("ab")
            self._events_file = (out_dir / "events.jsonl").open("ab")

    def _subscribe(self, observe: bool) -> None:
        s = self.session
        self._miss_listener: Any = None
        self._telemetry: Any
        if observe:
            self._telemetry = s.declare_subscriber(keys.ALL, zenoh.handlers.RingChannel(20000))
        else:
            self._telemetry = advanced_subscriber(
                s, keys.ALL_TELEMETRY, zenoh.handlers.RingChannel(20000)
            )
            self._miss_listener = self._telemetry.sample_miss_listener(self._on_miss)
        self._head_fetch = (
            None if observe else CachedHeads(s, keys.ALL_TELEMETRY, self._heads.append)
        )
        self._status = s.declare_subscriber(keys.ALL_STATUS, zenoh.handlers.RingChannel(1000))
        # Events too come from the device's advanced publisher: what an outage held up (the
        # device's own "link_lost") is recovered from its cache and logged.
        self._events = advanced_subscriber(s, keys.ALL_EVENTS, zenoh.handlers.RingChannel(1000))
        self._alive = s.liveliness().declare_subscriber(
            keys.ALL_DEVICES_ALIVE, zenoh.handlers.RingChannel(1000), history=True
        )
        # An observer is not a station the devices may rely on: it holds no liveliness token.
        self._token = (
            None
            if observe
            else s.liveliness().declare_token(
                keys.station_alive(self.cfg.station_id, self.core.epoch)
            )
        )

    @property
    def tracks(self) -> dict[str, DeviceTrack]:
        return self.core.tracks

    # --- what the core sends (its Outbox) ----------------------------------------------------

    def beta(self, device_id: str, cmd: protocol.BetaCommand, after_s: float | None) -> None:
        pub = self._pubs.get(device_id)
        if pub is None:
            pub = self._pubs[device_id] = self.session.declare_publisher(
                keys.cmd_beta(device_id), congestion_control=zenoh.CongestionControl.BLOCK
            )
            self._window_pubs[device_id] = self.session.declare_publisher(
                keys.tuner_window(device_id)
            )
        pub.put(protocol.BETA_COMMAND.encode(cmd))

    def window(self, rec: protocol.TunerWindow, window: Window) -> None:
        payload = protocol.TUNER_WINDOW.encode(rec)
        pub = self._window_pubs.get(rec.device_id)
        if pub is not None:
            pub.put(payload)
        if self.viewer is not None:
            self.viewer.window(rec)
        if self._windows_file is not None:
            self._windows_file.write(payload + b"\n")
            self._windows_file.flush()

    # --- what Zenoh delivers -----------------------------------------------------------------

    def _on_miss(self, miss: Any) -> None:  # a Zenoh thread: count only
        key = str(getattr(miss.source, "zid", miss.source))
        self.unrecovered[key] = self.unrecovered.get(key, 0) + int(miss.nb)

    def _reject(self, reason: Reason, what: str = "", detail: object = "") -> None:
        """Count a refused message by reason; log it if it is worth it, per reason
        (:func:`~shared.protocol.worth_logging`: a flood must not flood the log)."""
        n = self.rejected.get(reason.value, 0) + 1
        self.rejected[reason.value] = n
        if worth_logging(n):
            log.warning(
                "%s rejected (%s, %d so far)%s%s",
                what or "message",
                reason.value,
                n,
                ": " if detail else "",
                detail,
            )

    def _device(self, sample: zenoh.Sample) -> str | None:
        """The device a sample's key names, if this station serves it."""
        dev = keys.device_of(str(sample.key_expr))
        return dev if dev is not None and self.core.wants(dev) else None

    def _seen(self, device_id: str) -> None:
        """A device appeared: ask for its configuration (its loop rate); again every
        ``CONFIG_TIMEOUT_S`` until it has come (a device flooded with queries answers only so
        many a second)."""
        if device_id in self._answered:
            return
        now = self._clock()
        last = self._asked.get(device_id)
        if last is not None and now - last < CONFIG_TIMEOUT_S:
            return
        self._asked[device_id] = now

        def reply(r: zenoh.Reply) -> None:  # a Zenoh thread: append only
            if r.ok is not None:
                self._configs.append((device_id, r.ok.payload.to_bytes()))

        self.session.get(keys.config(device_id), reply, timeout=CONFIG_TIMEOUT_S)

    def on_config(self, device_id: str, payload: bytes) -> None:
        self._answered.add(device_id)
        try:
            reply = msgspec.json.decode(payload, type=_ConfigReply)
        except (msgspec.ValidationError, msgspec.DecodeError) as exc:
            self._reject(Reason.SCHEMA)
            log.warning("configuration of %s not understood: %s", device_id, exc)
            return
        self.core.device_config(device_id, reply.device.controller.loop_hz)

    def on_telemetry(self, sample: zenoh.Sample, head: bool = False) -> None:
        """A telemetry sample, live (or recovered) or, ``head``, of a device's cached head."""
        key = str(sample.key_expr)
        if not key.endswith("/telemetry"):  # observing: one subscriber for everything
            if key.endswith("/cmd/beta"):
                self.on_command(sample)
            return
        dev = self._device(sample)
        if dev is None or (head and dev in self._joined):  # had it, or too late: not decoded
            return
        try:
            b = protocol.TELEMETRY.decode(sample.payload.to_bytes())
        except Rejected as exc:
            self._reject(exc.reason, f"telemetry from {dev}", exc.detail)
            return
        if b.device_id != dev:
            self._reject(Reason.WRONG_DEVICE, f"telemetry on {dev}'s key", f"names {b.device_id}")
            return
        if dev in self._joined or self.core.observe:
            self._deliver(dev, b)
        elif not head and b.seq == 1 and dev not in self._joining:
            self._joined.add(dev)  # its very first batch: nothing came before it
            self._deliver(dev, b)
        else:
            j = self._joining.setdefault(dev, _Joining(self.core.clock()))
            j.batches.setdefault(b.seq, b)
            j.head |= head
            j.live |= not head

    def _deliver(self, dev: str, b: protocol.TelemetryBatch) -> None:
        if self.viewer is not None:
            self.viewer.telemetry(b)
        self.core.telemetry(b)
        self._seen(dev)

    def _release_joined(self) -> None:
        """Hand on, in order, the batches of each device whose head has joined (or waited)."""
        now = self.core.clock()
        for dev, j in list(self._joining.items()):
            if j.ready(now):
                del self._joining[dev]
                self._joined.add(dev)
                for seq in sorted(j.batches):
                    self._deliver(dev, j.batches[seq])

    def _decode(self, sample: zenoh.Sample, codec: protocol.Codec[T]) -> tuple[str, T] | None:
        """(device, message) of a served device's sample; None if not served or rejected (a
        message that names another device than its key does is ``wrong_device``)."""
        dev = self._device(sample)
        if dev is None:
            return None
        what = f"{codec.kind.__name__} on {dev}'s key"
        try:
            msg = codec.decode(sample.payload.to_bytes())
        except Rejected as exc:
            self._reject(exc.reason, what, exc.detail)
            return None
        named = getattr(msg, "device_id", dev)
        if named != dev:
            self._reject(Reason.WRONG_DEVICE, what, f"names {named!r}")
            return None
        return dev, msg

    def on_status(self, sample: zenoh.Sample) -> None:
        got = self._decode(sample, protocol.STATUS)
        if got is None:
            return
        dev, st = got
        self.core.status(dev, st)
        if self.viewer is not None:
            self.viewer.status(st)
        self._seen(dev)

    def on_event(self, sample: zenoh.Sample) -> None:
        got = self._decode(sample, protocol.EVENT)
        if got is None:
            return
        ev = got[1]
        log.info("%s %s: %s", ev.device_id, ev.code, ev.message)
        if self.viewer is not None:
            self.viewer.event(ev)
        if self._events_file is not None:
            self._events_file.write(sample.payload.to_bytes() + b"\n")
            self._events_file.flush()

    def on_alive(self, sample: zenoh.Sample) -> None:
        dev = self._device(sample)
        if dev is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        self.core.track(dev)  # (a new device's first β goes out before the note)
        if self.viewer is not None:
            self.viewer.note(
                dev,
                "info" if alive else "warn",
                "device alive" if alive else "device lost (liveliness)",
            )
        self.core.alive(dev, alive)
        self._seen(dev)

    def on_command(self, sample: zenoh.Sample) -> None:
        """Observing: a β command seen on the wire."""
        got = self._decode(sample, protocol.BETA_COMMAND)
        if got is not None:
            self.core.command(*got)

    def _handle(self, handler: Callable[..., None], *args: Any) -> None:
        """One message to its handler. A message that still makes one raise (a case no check
        foresaw) is dropped, counted (``errors`` in the summary) and logged with its traceback
        (as :func:`~shared.protocol.worth_logging` says): it costs the session
        nothing else. A :class:`NegdampError` is the station's, not the message's, and ends it."""
        try:
            handler(*args)
        except NegdampError:
            raise  # not this message's fault (a study that cannot be opened): the station's end
        except Exception:
            self.errors += 1
            if worth_logging(self.errors):
                log.exception("a message could not be handled (%d so far); dropped", self.errors)

    def poll(self) -> int:
        """Handle everything queued; returns how many messages were handled."""
        n = 0
        while self._configs:
            self.on_config(*self._configs.popleft())
        while self._heads:
            self._handle(self.on_telemetry, self._heads.popleft(), True)
            n += 1
        for sub, handler in (
            (self._alive, self.on_alive),
            (self._telemetry, self.on_telemetry),
            (self._status, self.on_status),
            (self._events, self.on_event),
        ):
            while (s := sub.try_recv()) is not None:
                self._handle(handler, s)
                n += 1
        if self._joining:
            self._release_joined()
        return n

    def status_line(self, tr: DeviceTrack) -> str:
        return self.core.status_line(tr)

    # --- ending ---------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        return {
            "station_id": self.cfg.station_id,
            "rejected": self.rejected,
            "errors": self.errors,
            "devices_refused": self.core.devices_refused,
            "unrecovered_batches": self.unrecovered,
            "devices": {dev: self.core.device_summary(tr) for dev, tr in self.tracks.items()},
        }

    def save_telemetry(self) -> list[Path]:
        """Write what was received per device as ``telemetry_<device>.npz`` (the run summary's
        input; recordings proper are MCAP, with the recording issue)."""
        paths: list[Path] = []
        if self.out_dir is None:
            return paths
        for dev, arrays in self.core.telemetry_arrays().items():
            p = self.out_dir / f"telemetry_{dev}.npz"
            np.savez_compressed(p, **arrays)  # type: ignore[arg-type]
            paths.append(p)
        return paths

    def close(self) -> None:
        if self._miss_listener is not None:
            self._miss_listener.undeclare()
        if self._head_fetch is not None:
            self._head_fetch.undeclare()
        for sub in (self._telemetry, self._status, self._events, self._alive):
            sub.undeclare()
        for pub in (*self._pubs.values(), *self._window_pubs.values()):
            pub.undeclare()
        if self._token is not None:
            self._token.undeclare()
        self.core.close()
        for f in (self._windows_file, self._events_file):
            if f is not None:
                f.close()


def print_status(station: Station, stream: Any = sys.stderr) -> None:
    for tr in station.tracks.values():
        print(station.status_line(tr), file=stream, flush=True)

"""The ground station's logic, without transport (docs/architecture.md#shape, #tuner): fed decoded
telemetry, status,
commands and liveliness with the clock, it keeps one :class:`DeviceTrack` per device and hands
what is to be published to an :class:`Outbox` — as the device's
:class:`~device.runtime.DeviceCore` hands its messages to a link. The live station
(:mod:`ground_station.station.link`) feeds it from Zenoh; the offline tuner evaluation
(:mod:`ground_station.offline.tune_eval`) from the simulator, unpaced; the tests directly.

Per device it keeps sequence continuity, the current trial and its window, and, only when no
recording is written (``keep_telemetry``), the telemetry it received: a recording is the record,
and a session of hours must not grow the station's memory.

Windows are attributed to a trial by the β the device *reports it applied*, not by wall time:
after publishing a β the station waits until the device's telemetry shows that β applied under
that command's sequence number, lets ``settle_s`` pass (the ramp and the person's response are not
scored), then collects ``window_s`` of samples with that β. A window that sees a telemetry gap, a
fault, a state other than assisting, a different β, or almost no hip motion (standing) is failed,
never scored as a number (paper §II-B; docs/architecture.md#tuner).

Tuning or observing is decided once, when a device is first seen: a tuning station gives its
track a :class:`~ground_station.tuner.tuner.Tuner`, and a track with a tuner commands (asks,
publishes β, re-sends it, judges lateness); a track without one (``observe``) follows the β
commands seen on the wire (a replay, another station) and scores the windows they lead to,
exactly as a tuning station would, commanding nothing.

The loop rate is the device's, never assumed (:class:`LoopRate`): the ``loop_hz`` of its
configuration (``negdamp/<id>/config``, which the link asks for when the device appears), or,
until that answers or when nothing does (a replayed recording), the median spacing of its
samples' own clock.
"""

from __future__ import annotations

import collections
import logging
import math
import statistics
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import msgspec
import numpy as np

from ground_station.recording import columns
from ground_station.station.syncer import JournalSyncer
from ground_station.station.windowing import STAGGER_S, Context, Feed, Window
from ground_station.tuner.tuner import Tuner
from shared import protocol
from shared.config import LOOP_HZ_RANGE, StationConfig
from shared.errors import NegdampError
from shared.protocol import worth_logging

log = logging.getLogger("negdamp.ground")

TOKEN_GRACE_S = 3.0
"""How long a device's status may leave this station's session out of the sessions it sees
before the station says, loudly, that its liveliness token is not reaching the device (denied by
access control, e.g. a station id its configuration does not carry): the device's watchdog cannot
see this station and it refuses its commands. A token reaches a connected device in milliseconds;
3 s is several status periods and covers a reconnect."""
LATE_S = 0.5
"""A batch this late was held up (live ones take ~1 ms): counted in ``late_batches``, kept out of
the latency figures (which are the link's, not a recovery's)."""
OFFSET_MEMORY_S = 60.0
"""How long the fastest batch stays the yardstick of lateness (:meth:`StationCore._held`):
longer than the device's cache of 20 s, so a batch recovered after any outage it can recover
from is measured against the batches before the outage."""
OUTAGE_LATENESS_S = 2.0
"""A batch this late was held up by an outage: the window it falls in is failed. Less is a slow
or lossy link, not an outage: TCP's retransmission stalls at 10 % loss reach ~1.3 s
(tests/faults/test_link_quality.py), and the window's samples are all there, with its β."""
RESEND_S = 1.0
UNAPPLIED_S = 5.0
"""A β command the device has not shown applied for this long is reported, once per device: the
station's publications are not reaching it, or it refuses them."""
"""While waiting for the device to apply a β, re-send the command this often."""
STAGES = ("close", "score", "tell", "ask", "publish", "journal", "deliver", "report")
"""The β round trip's stages (issue #19; docs/benchmarks.md, "β round trip by stage"), each
from the end of the one before:
``close``: the window's last sample on the device → the station finds the window full (the
device's batching, the link, the station's queue); ``score``: its features and objective
(paper §II-B); ``tell``: the tuner told; ``ask``: the next β asked; ``publish``: the command
encoded and handed to Zenoh; ``journal``: publication → the study durable (its one fsync,
:meth:`~ground_station.tuner.tuner.Tuner.sync`: beside the command's flight, not before it; the
live station's on a thread of its own, :mod:`ground_station.station.syncer`);
``deliver``: publication → the device tick that applied it (transport, then the wait for the
device's next tick: its command drain runs once per tick); ``report``: that tick → the station
receives the batch showing it (the device's batching, the link). ``close``, ``deliver`` and
``report`` compare the device's monotonic clock with the station's: one host only (the demo, the
bench), as ``apply_ms``."""
ROUND_TRIP_STAGES = ("tell", "ask", "publish", "deliver", "report")
"""The stages that make up ``round_trip_ms`` (from the station's end of a window to the
telemetry showing the next β), window by window: their sum is the round trip exactly (one
clock's consecutive readings). ``journal`` runs beside ``deliver``; ``close`` and ``score`` come
before the round trip's start."""


RATE_SPACINGS = 1000
"""Sample spacings the loop-rate estimate is the median of (2 s at 500 Hz)."""
FIELDS = (
    "t_s",
    "q_left",
    "q_right",
    "tau_applied_left",
    "tau_applied_right",
    "beta",
    "beta_cmd_seq",
    "state",
    "fault",
)
"""The telemetry columns kept in memory (``keep_telemetry``) and saved per device: a subset of
:data:`shared.protocol.SAMPLE_FIELDS`, what the run summary reads (an hour without a recording
must stay within memory)."""


KEEP_BATCHES = 180_000
"""Per-batch figures kept per device (telemetry latency): an hour at 50 batches/s, 1.4 MB. A
longer session's figures are those of its last hour, so that an 8-hour lab day needs no more
memory than its first hour (issue #19; docs/benchmarks.md, "Station memory")."""
KEEP_WINDOWS = 1800
"""Per-window figures kept per device (round trip, its stages, tuner time): an hour of 2 s
windows, as :data:`KEEP_BATCHES`."""


class Recent:
    """The last ``cap`` values appended, 8 bytes each (an ``array``, then a ring over it once
    full): session figures in bounded memory."""

    __slots__ = ("_a", "_next", "cap", "total")

    def __init__(self, cap: int) -> None:
        self.cap = cap
        self._a: array[float] = array("d")
        self._next = 0
        self.total = 0
        """Values ever appended (those beyond ``cap`` are forgotten)."""

    def append(self, x: float) -> None:
        self.total += 1
        if len(self._a) < self.cap:
            self._a.append(x)
            return
        self._a[self._next] = x
        self._next = (self._next + 1) % self.cap

    def values(self) -> array[float]:
        """The kept values, oldest first."""
        return self._a[self._next :] + self._a[: self._next]

    def __len__(self) -> int:
        return len(self._a)

    def __getitem__(self, i: int) -> float:
        """The ``i``-th kept value, oldest first (negative: from the latest)."""
        n = len(self._a)
        if not -n <= i < n:
            raise IndexError(i)
        return self._a[(self._next + i) % n]


def _recent(cap: int) -> Callable[[], Recent]:
    return lambda: Recent(cap)


class Outbox(Protocol):
    """Where the core's messages go (the link publishes them; tests and tune_eval keep them)."""

    def beta(self, device_id: str, cmd: protocol.BetaCommand, after_s: float | None) -> None:
        """Publish a β command now (the tuner's journal is synced right after it returns).
        ``after_s``: the device time of the sample that ended the previous window (None for a
        device's first β, a re-send, or a window ended by the link), when the β was decided."""

    def window(self, rec: protocol.TunerWindow, window: Window) -> None:
        """A window ended (scored or failed); ``window`` is its samples."""


@dataclass
class LoopRate:
    """The device's loop rate: its configuration's ``loop_hz`` when known, else estimated from
    its samples' clock (``t_s`` of consecutive ticks)."""

    configured: float | None = None
    spacings: list[float] = field(default_factory=list)
    _last: tuple[int, float] | None = None
    _estimate: float | None = None

    def add(self, b: protocol.TelemetryBatch) -> None:
        if self.configured is not None or len(self.spacings) >= RATE_SPACINGS:
            return
        t = b.t_s
        if self._last is not None and self._last[0] + 1 == b.tick0 and t:
            self.spacings.append(t[0] - self._last[1])
        self.spacings.extend(t[i + 1] - t[i] for i in range(len(t) - 1))
        if t:
            self._last = (b.tick0 + len(t) - 1, t[-1])
        positive = [s for s in self.spacings if s > 0.0]
        # The median spacing is the loop period within microseconds (a late tick makes one long
        # and the next short); rounded to whole Hz, the configured rates' resolution. Only a rate
        # a device can be configured to run at counts (LOOP_HZ_RANGE): clocks that say
        # 0 Hz or 10¹⁵ Hz (a broken or hostile sender) leave the rate unknown, and the windows
        # wait for the device's configuration, rather than make windows of 1 sample or none.
        hz = 1.0 / statistics.median(positive) if positive else math.inf
        self._estimate = float(round(hz)) if LOOP_HZ_RANGE[0] <= hz <= LOOP_HZ_RANGE[1] else None

    @property
    def hz(self) -> float | None:
        return self.configured if self.configured is not None else self._estimate


@dataclass(frozen=True, slots=True)
class _Flight:
    """A β decided at a window's end, on the station's clock: its stages so far."""

    cmd_seq: int
    ended: float
    told: float
    asked: float
    published: float


@dataclass
class DeviceTrack:
    device_id: str
    tuner: Tuner | None
    """None when observing: the track follows the commands seen on the wire."""
    last_seq: int = 0
    samples: int = 0
    batches: int = 0
    gaps: int = 0
    missing_batches: int = 0
    latencies_s: Recent = field(default_factory=_recent(KEEP_BATCHES))
    """Per batch, arrival − device time (the last :data:`KEEP_BATCHES`)."""
    round_trips_s: Recent = field(default_factory=_recent(KEEP_WINDOWS))
    """Window end → the telemetry showing the new β applied arrives here."""
    apply_delays_s: Recent = field(default_factory=_recent(KEEP_WINDOWS))
    """Window end → the device tick that applied it (device clock; same host only)."""
    first_apply_s: float | None = None
    """The first trial's publication → applied (excluded from the statistics above)."""
    tuner_ms: Recent = field(default_factory=_recent(KEEP_WINDOWS))
    """Tell + ask + publish per window."""
    stages_s: dict[str, Recent] = field(
        default_factory=lambda: {s: Recent(KEEP_WINDOWS) for s in STAGES}
    )
    """Per stage (:data:`STAGES`), its duration each time it ran: the round trip's stages
    (:data:`ROUND_TRIP_STAGES`) once per round trip, in the order of ``round_trips_s``."""
    flight: _Flight | None = None
    """The β command in flight: when its window ended and the station's stages after it."""
    window: Window | None = None
    last_context: Context | None = None
    """Gait features of the last scored window: the context of the next proposal."""
    windows_scored: int = 0
    windows_failed: int = 0
    failed_reasons: dict[str, int] = field(default_factory=dict)
    last_objective: float | None = None
    last_status: protocol.Status | None = None
    alive: bool = True
    lost_at: float | None = None
    store: columns.Store = field(default_factory=dict)
    window_count: int = 0
    late_batches: int = 0
    """Batches that arrived more than LATE_S after the fastest (held up, or recovered)."""
    offsets: collections.deque[tuple[float, float]] = field(default_factory=collections.deque)
    """(arrival, station clock − device clock) of the batches of the last
    :data:`OFFSET_MEMORY_S` that no later one undercuts: the first is their least, latency + the
    clocks' difference (a sliding minimum; a device restarted from seq 1 starts it again)."""
    last_offset: float | None = None
    """The offset of the device's latest batch."""
    rate: LoopRate = field(default_factory=LoopRate)
    unseen_since: float | None = None
    """Since when the device's status has not listed this station's session (None: it does)."""
    token_unseen: bool = False
    unapplied_warned: bool = False
    """A β command went unapplied for UNAPPLIED_S (reported once)."""
    """The device has not seen this station's liveliness token for over TOKEN_GRACE_S."""

    @property
    def commands(self) -> bool:
        """This station commands the device (tuning), rather than following (observing)."""
        return self.tuner is not None


def _percentiles(values_s: Any, prefix: str, *, peak: bool) -> dict[str, float | None]:
    ms = np.asarray(values_s.values() if isinstance(values_s, Recent) else values_s) * 1e3
    pre = f"{prefix}_" if prefix else ""
    out = {
        f"{pre}p50": float(np.percentile(ms, 50)) if ms.size else None,
        f"{pre}p99": float(np.percentile(ms, 99)) if ms.size else None,
    }
    if peak:
        out[f"{pre}max"] = float(ms.max()) if ms.size else None
    return out


def _per_window(tr: DeviceTrack) -> dict[str, list[float]]:
    """The round trip and its stages, window by window (µs resolution: their sum is the round
    trip within 3 µs)."""
    out = {"round_trip": [round(x * 1e3, 3) for x in tr.round_trips_s.values()]}
    out.update({s: [round(x * 1e3, 3) for x in tr.stages_s[s].values()] for s in ROUND_TRIP_STAGES})
    return out


class StationCore:
    """One ground station's logic, serving one or many devices."""

    def __init__(
        self,
        cfg: StationConfig,
        outbox: Outbox,
        *,
        study_dir: Path,
        clock: Callable[[], float] = time.monotonic,
        keep_telemetry: bool = True,
        observe: bool = False,
        open_tuner: Callable[[str], Tuner] | None = None,
        background_sync: bool = False,
    ) -> None:
        """``open_tuner(device_id)``: the tuner of a newly seen device (default: the station's
        study for (device, ``cfg.user_id``) with ``cfg.tuner``); unused when ``observe``.
        ``background_sync``: each window's journal fsync on a thread of its own
        (:class:`~ground_station.station.syncer.JournalSyncer`, the live station), not on the
        caller's (the offline evaluation, unpaced, and the tests of the core)."""
        self.cfg = cfg
        self.outbox = outbox
        self.study_dir = study_dir
        self.clock = clock
        self.keep = keep_telemetry
        self.observe = observe
        self._open_tuner = open_tuner or self._station_tuner
        # This session's id, in its liveliness token and in every command it sends: a device
        # accepts commands only from the sessions whose tokens it sees (docs/architecture.md#wire).
        self.epoch = time.time_ns() // 1000
        self.cmd_seq = 0
        self.tracks: dict[str, DeviceTrack] = {}
        self.devices_refused = 0
        """Messages of new devices ignored because ``max_devices`` are followed already."""
        self.syncer = JournalSyncer(clock) if background_sync and not observe else None

    # --- devices ---------------------------------------------------------------------------

    def wants(self, device_id: str) -> bool:
        """This station serves the device: named by ``devices``, and followed already or with
        room for it (``max_devices``; a new id beyond is refused, counted and logged)."""
        if device_id in self.tracks:
            return True
        if self.cfg.devices not in ("*", device_id):
            return False
        if len(self.tracks) < self.cfg.max_devices:
            return True
        self.devices_refused += 1
        n = self.devices_refused
        if worth_logging(n):
            log.warning(
                "device %s ignored: this station follows %d devices already (max_devices; %d "
                "messages of unknown devices ignored so far)",
                device_id,
                len(self.tracks),
                n,
            )
        return False

    def _station_tuner(self, device_id: str) -> Tuner:
        # Synced right after each β is published (_next_trial).
        tuner = Tuner(self.study_dir, device_id, self.cfg.user_id, self.cfg.tuner, defer_sync=True)
        if not tuner.repaired.clean:
            log.warning("study %s repaired on resume: %s", tuner.study_name, tuner.repaired)
        return tuner

    def _tuner_of(self, device_id: str) -> Tuner:
        """The device's study, opened; one that cannot be (a corrupt journal, a study another
        station holds, settings it refuses) ends the station with its reason, rather than fail
        every message of the device and tune nothing."""
        try:
            return self._open_tuner(device_id)
        except (ValueError, RuntimeError, OSError) as exc:
            raise NegdampError(f"the study of device {device_id} cannot be opened: {exc}") from exc

    def track(self, device_id: str) -> DeviceTrack:
        """The device's track, made when it is first seen: the one place where observing and
        tuning part (a tuner, and the first trial's β, or neither)."""
        tr = self.tracks.get(device_id)
        if tr is None:
            tuner = None if self.observe else self._tuner_of(device_id)
            tr = DeviceTrack(device_id=device_id, tuner=tuner)
            self.tracks[device_id] = tr
            if tr.commands:
                self._next_trial(tr)
                assert tr.window is not None
                tcfg = self.cfg.tuner
                tr.window.extra_settle_s = (
                    (len(self.tracks) - 1) * STAGGER_S % (tcfg.settle_s + tcfg.window_s)
                )
        return tr

    def device_config(self, device_id: str, loop_hz: float) -> None:
        """The device's configured loop rate (its ``device.controller.loop_hz``)."""
        self.track(device_id).rate.configured = float(loop_hz)

    def _next_trial(
        self,
        tr: DeviceTrack,
        origin: float | None = None,
        after_s: float | None = None,
        told: float | None = None,
    ) -> float:
        """Ask for the next β, publish it, then make the study durable (one fsync, after the β
        is on its way): returns when it was published (``perf_counter``). ``origin``, ``told``:
        when the window before ended and when the tuner was told (the round trip's stages)."""
        assert tr.tuner is not None, "an observing station asks no tuner"
        prop = tr.tuner.ask(tr.last_context)
        self.cmd_seq += 1
        now = self.clock()
        tr.window = Window(
            prop.trial_number,
            prop.beta,
            self.cmd_seq,
            now,
            now,
            origin if origin is not None else now,
            follows_window=origin is not None,
        )
        self._publish_beta(tr, after_s)
        published = time.perf_counter()
        sent = self.clock()
        if origin is not None and told is not None:
            tr.flight = _Flight(self.cmd_seq, origin, told, now, sent)
        if self.syncer is not None:
            self._synced()  # once a window, not per batch: the stages only need to be there
            self.syncer.submit(tr.device_id, tr.tuner, sent)
        else:
            tr.tuner.sync()
            tr.stages_s["journal"].append(self.clock() - sent)
        return published

    def _synced(self) -> None:
        """The journal stages of the fsyncs the syncer has done since the last call."""
        if self.syncer is not None:
            for device_id, seconds in self.syncer.finished():
                self.tracks[device_id].stages_s["journal"].append(seconds)

    def _publish_beta(self, tr: DeviceTrack, after_s: float | None = None) -> None:
        w = tr.window
        assert w is not None
        msg = protocol.BetaCommand(
            seq=w.cmd_seq, t_mono_s=self.clock(), epoch=self.epoch, beta=w.beta, trial=w.trial
        )
        self.outbox.beta(tr.device_id, msg, after_s)

    # --- a window ends -----------------------------------------------------------------------

    def _finish(
        self,
        tr: DeviceTrack,
        *,
        objective: float | None,
        rom: float | None = None,
        jerk: float | None = None,
        reason: str = "",
        context: Context | None = None,
        at_s: float | None = None,
    ) -> None:
        """The open window ends (``at_s``: at that sample, device time): tell or fail it, ask
        and publish the next β (tuning), and hand on its record."""
        w = tr.window
        assert w is not None
        ended = self.clock()
        t_tune = time.perf_counter()
        state = self._conclude(tr, w, objective, reason, context)
        if tr.commands:
            published = self._next_trial(tr, origin=ended, after_s=at_s, told=self.clock())
            tr.tuner_ms.append((published - t_tune) * 1e3)
        else:
            tr.window = None  # until the next command is seen
        tr.window_count += 1
        rec = protocol.TunerWindow(
            seq=tr.window_count,
            t_mono_s=self.clock(),
            device_id=tr.device_id,
            station_id=self.cfg.station_id,
            window=tr.window_count,
            trial=w.trial,
            t_start_s=w.t[0] if w.t else w.applied_t,
            t_end_s=w.t[-1] if w.t else w.applied_t,
            beta=w.beta,
            rom_rad=rom,
            jerk_rad_s3=jerk,
            objective=objective,
            state=state,
            reason=reason,
            next_beta=tr.window.beta if tr.window else None,
            terrain=w.dominant_terrain(),
        )
        self.outbox.window(rec, w)

    def _conclude(
        self,
        tr: DeviceTrack,
        w: Window,
        objective: float | None,
        reason: str,
        context: Context | None,
    ) -> str:
        """Tell the tuner (tuning) and count: the window's state, ``scored`` or ``failed``."""
        if objective is not None:
            if tr.tuner is not None:
                tr.tuner.tell(w.trial, objective, context)
            tr.windows_scored += 1
            tr.last_objective = objective
            tr.last_context = context
            return "scored"
        if tr.tuner is not None:
            tr.tuner.fail(w.trial, reason)
        tr.windows_failed += 1
        tr.failed_reasons[reason] = tr.failed_reasons.get(reason, 0) + 1
        return "failed"

    def _score(self, tr: DeviceTrack, fs_hz: float, at_s: float, at_mono_s: float) -> None:
        """Score the full window, whose last sample is at device time ``at_s`` (``at_mono_s`` on
        the device's monotonic clock)."""
        w = tr.window
        assert w is not None
        full = self.clock()
        sc = w.score(self.cfg.tuner, fs_hz, self.cfg.min_rom_rad)
        tr.stages_s["close"].append(full - at_mono_s)
        tr.stages_s["score"].append(self.clock() - full)
        self._finish(
            tr,
            objective=sc.objective,
            rom=sc.rom_rad,
            jerk=sc.jerk_rad_s3,
            reason=sc.reason,
            context=sc.context,
            at_s=at_s,
        )

    # --- telemetry ---------------------------------------------------------------------------

    def telemetry(self, b: protocol.TelemetryBatch) -> None:
        """One decoded batch of a wanted device (the link has checked it is that device's)."""
        now = self.clock()
        tr = self.track(b.device_id)
        gap = tr.last_seq and b.seq != tr.last_seq + 1
        # Lateness against the fastest arrival so far: the two monotonic clocks need not be
        # comparable (other hosts), only steady. Held up (LATE_S): counted, kept out of the
        # latency figures. Recovered after an outage (OUTAGE_LATENESS_S, in order): complete for
        # the recording, but the window spanning the outage fails (paper §II-B: one uninterrupted
        # window per trial). Observing (a replay) judges nothing.
        offset = now - b.t_mono_s
        held = self._held(tr, b, now, offset)
        late = tr.commands and held > LATE_S
        if late:
            tr.late_batches += 1
        if gap:
            tr.gaps += 1
            tr.missing_batches += max(0, b.seq - tr.last_seq - 1)
        tr.last_seq = b.seq
        tr.batches += 1
        tr.samples += len(b)
        if not late:
            tr.latencies_s.append(offset)
        tr.rate.add(b)
        if self.keep:
            self._store(tr, b)
        self._advance_window(tr, b, now, bool(gap), late and held > OUTAGE_LATENESS_S)

    @staticmethod
    def _held(tr: DeviceTrack, b: protocol.TelemetryBatch, now: float, offset: float) -> float:
        """How much later than the fastest batch of the last :data:`OFFSET_MEMORY_S` this one
        came. Over a window, not all time: one batch whose clock claims the far future (a
        forgery, or a device host's clock that stepped) would otherwise make every later batch
        look held up for the rest of the session, each window failed as an outage."""
        q = tr.offsets
        if b.seq == 1 and tr.last_seq:  # the device restarted: its clock may have too
            q.clear()
            tr.last_offset = None
        # A batch counts toward the least only with the one before it (the larger of the two):
        # one batch alone that claims to be early sets nothing, a real step (a clock that
        # stepped, a host resumed) is taken up with its second batch.
        pair = math.inf if tr.last_offset is None else max(offset, tr.last_offset)
        tr.last_offset = offset
        while q and q[-1][1] >= pair:
            q.pop()
        q.append((now, pair))
        while q[0][0] < now - OFFSET_MEMORY_S:
            q.popleft()
        return max(0.0, offset - q[0][1])  # (0 until a pair has set a least)

    def _store(self, tr: DeviceTrack, b: protocol.TelemetryBatch) -> None:
        columns.append(tr.store, b, FIELDS, ("terrain",), {"terrain": np.int8})

    def _advance_window(
        self,
        tr: DeviceTrack,
        b: protocol.TelemetryBatch,
        now: float,
        gap: bool,
        outage: bool,
    ) -> None:
        w = tr.window
        if w is None:
            return
        if (gap or outage) and w.phase != "wait":
            self._finish(tr, objective=None, reason="telemetry gap" if gap else "telemetry outage")
            return
        self._feed(tr, b, now)
        w = tr.window
        if tr.commands and w is not None and w.phase == "wait" and now - w.resent_at > RESEND_S:
            w.resent_at = now
            self._publish_beta(tr)
            if now - w.published_at > UNAPPLIED_S and not tr.unapplied_warned:
                tr.unapplied_warned = True
                st = tr.last_status
                log.error(
                    "%s has not applied β command %d for %.0f s (re-sent every %.0f s; the "
                    "device's rejections: %s): are this station's commands denied by access "
                    "control, or refused by the device?",
                    tr.device_id,
                    w.cmd_seq,
                    now - w.published_at,
                    RESEND_S,
                    st.commands_rejected if st is not None else "no status seen",
                )

    def _feed(self, tr: DeviceTrack, b: protocol.TelemetryBatch, now: float) -> None:
        """The batch's samples into the window open at each: a collecting window takes a run of
        samples at once (:meth:`Window.collect_batch`), anything else goes one by one."""
        fs = tr.rate.hz
        tcfg = self.cfg.tuner
        terrain = b.truth.terrain if b.truth is not None else None
        n = len(b)
        i = 0
        while i < n:
            w = tr.window
            if w is None:  # observing, and the next command has not been seen yet
                return
            if fs is not None and (k := w.collect_batch(tcfg, fs, b, i, terrain)):
                i += k
                if w.full(tcfg, fs):
                    t = b.t_s[i - 1]
                    self._score(tr, fs, t, _device_time(b, t))
                continue
            j, i = i, i + 1
            t = b.t_s[j]
            ev = w.feed(
                tcfg,
                fs,
                t,
                b.beta[j],
                b.beta_cmd_seq[j],
                b.state[j],
                b.fault[j],
                b.q_left[j],
                b.q_right[j],
                b.dq_filt_left[j],
                b.dq_filt_right[j],
                b.flags[j],
                None if terrain is None else terrain[j],
            )
            if ev is Feed.APPLIED:
                applied_at = _device_time(b, t)
                if w.follows_window:
                    tr.round_trips_s.append(now - w.origin)
                    tr.apply_delays_s.append(applied_at - w.origin)
                    self._seen_applied(tr, w.cmd_seq, applied_at, now)
                else:
                    tr.first_apply_s = applied_at - w.origin
            elif ev is Feed.FAILED:
                self._finish(tr, objective=None, reason=w.fail_reason, at_s=t)
                return
            elif ev is Feed.FULL:
                assert fs is not None  # a window is full only at a known rate
                self._score(tr, fs, t, _device_time(b, t))

    @staticmethod
    def _seen_applied(tr: DeviceTrack, cmd_seq: int, applied_at: float, now: float) -> None:
        """The round trip of command ``cmd_seq`` ends (its β applied at device time
        ``applied_at``, seen at ``now``): its stages, which add up to it."""
        f = tr.flight
        if f is None or f.cmd_seq != cmd_seq:
            return
        tr.flight = None
        for stage, s in zip(
            ROUND_TRIP_STAGES,
            (f.told - f.ended, f.asked - f.told, f.published - f.asked,
             applied_at - f.published, now - applied_at),
            strict=True,
        ):  # fmt: skip
            tr.stages_s[stage].append(s)

    # --- status, commands, liveliness ---------------------------------------------------------

    def status(self, device_id: str, st: protocol.Status) -> None:
        tr = self.track(device_id)
        tr.last_status = st
        if tr.commands:  # only a tuning station holds a liveliness token
            self._check_token_seen(tr, st)

    def _check_token_seen(self, tr: DeviceTrack, st: protocol.Status) -> None:
        """Say so, loudly, when the device does not see this station's session (its status
        lists the sessions it sees), and again when it does once more."""
        if self.epoch in st.station_epochs:
            if tr.token_unseen:
                log.warning("%s sees this station's liveliness token again", tr.device_id)
            tr.unseen_since, tr.token_unseen = None, False
            return
        now = self.clock()
        if tr.unseen_since is None:
            tr.unseen_since = now
        elif not tr.token_unseen and now - tr.unseen_since > TOKEN_GRACE_S:
            tr.token_unseen = True
            log.error(
                "%s has not seen this station's liveliness token (station %s, session %d) for "
                "%.0f s while connected: it refuses this station's commands and its watchdog "
                "cannot see the station. Is the token denied by access control (a station id "
                "the deployment's configuration does not carry)?",
                tr.device_id,
                self.cfg.station_id,
                self.epoch,
                now - tr.unseen_since,
            )

    def alive(self, device_id: str, alive: bool) -> DeviceTrack:
        """The device's liveliness token appeared (True) or went (False)."""
        tr = self.track(device_id)
        tr.alive, tr.lost_at = (True, None) if alive else (False, self.clock())
        if not alive:
            w = tr.window
            if w is not None and w.phase != "wait":
                # The open window can never complete: fail it now (the next trial waits).
                self._finish(tr, objective=None, reason="device lost")
        return tr

    def command(self, device_id: str, cmd: protocol.BetaCommand) -> None:
        """Observing: a β command seen on the wire opens the next trial's window."""
        tr = self.track(device_id)
        w = tr.window
        if w is not None and w.cmd_seq == cmd.seq:
            return  # a re-sent command
        now = self.clock()
        tr.window = Window(cmd.trial, cmd.beta, cmd.seq, now, now, now)

    # --- reporting ---------------------------------------------------------------------------

    def status_line(self, tr: DeviceTrack) -> str:
        st = tr.last_status
        rate = f"{st.loop.rate_hz:6.1f} Hz" if st else "   — Hz"
        late = f"late {100.0 * st.loop.late_ticks / max(1, st.loop.ticks):.2f}%" if st else "late —"
        beta = f"β {st.beta_applied:.2f}" if st else "β —"
        f = f"f {tr.last_objective:.4f}" if tr.last_objective is not None else "f —"
        drops = st.telemetry_dropped if st else 0
        alive = "" if tr.alive else "  LOST"
        if tr.token_unseen:
            alive += "  STATION TOKEN NOT SEEN BY DEVICE"
        return (
            f"{tr.device_id}: {rate}  {late}  {beta}  {f}  windows {tr.windows_scored} "
            f"scored/{tr.windows_failed} failed  gaps {tr.gaps}  drops {drops}{alive}"
        )

    def device_summary(self, tr: DeviceTrack) -> dict[str, Any]:
        self._synced()
        best = tr.tuner.best() if tr.tuner else None
        return {
            "samples_received": tr.samples,
            "batches_received": tr.batches,
            "late_batches": tr.late_batches,
            "gaps": tr.gaps,
            "missing_batches": tr.missing_batches,
            "windows_scored": tr.windows_scored,
            "windows_failed": tr.windows_failed,
            "failed_reasons": tr.failed_reasons,
            "station_token_seen": None if not tr.commands else not tr.token_unseen,
            "trials": tr.tuner.n_trials if tr.tuner else None,
            "study": tr.tuner.study_name if tr.tuner else None,
            **_percentiles(tr.latencies_s, "latency_ms", peak=False),
            **_percentiles(tr.round_trips_s, "round_trip_ms", peak=True),
            **_percentiles(tr.apply_delays_s, "apply_ms", peak=True),
            "first_apply_ms": None if tr.first_apply_s is None else tr.first_apply_s * 1e3,
            "stages_ms": {s: _percentiles(v, "", peak=True) for s, v in tr.stages_s.items()},
            "round_trip_windows_ms": _per_window(tr),
            "tuner_ms": [round(x, 2) for x in tr.tuner_ms.values()],
            "apply_ms": [round(x * 1e3, 2) for x in tr.apply_delays_s.values()],
            "best": msgspec.to_builtins(best) if best else None,
            "last_status": msgspec.to_builtins(tr.last_status) if tr.last_status else None,
        }

    def telemetry_arrays(self) -> dict[str, dict[str, np.ndarray]]:
        """What was kept per device (``keep_telemetry``), one array per column."""
        return {dev: columns.concatenate(tr.store) for dev, tr in self.tracks.items() if tr.store}

    def close(self) -> None:
        if self.syncer is not None:
            self.syncer.close()  # the syncs handed over are done before the tuners close
            self._synced()
        for tr in self.tracks.values():
            if tr.tuner is not None:
                tr.tuner.close()


def _device_time(b: protocol.TelemetryBatch, t: float) -> float:
    """The time of the batch's sample at ``t`` on the device's monotonic clock (the batch was made
    at its last sample): comparable with the station's on one host only."""
    return b.t_mono_s - (b.t_s[-1] - t)

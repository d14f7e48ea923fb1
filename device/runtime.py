"""The device process (docs/architecture.md#safety): the 500 Hz loop, its state machine, β intake
and watchdog.

Per tick, in this order, with bounded work and no waiting on anything but the loop timer:

1. read the backend; 2. validate every queued would-be stop and up to ``COMMANDS_PER_TICK``
other queued commands; 3. run the link watchdog; 4. choose the β target (state, mode, fallback)
and slew the applied β toward it; 5. the control law (:func:`device.controller.step`); 6. write
the torques; 7. append the sample to the telemetry batch, hand full batches and periodic status
to the link. Then, in the slack before the next deadline (:func:`run_loop`), the backend's
deferred work and the link's drain of what the network delivered into those queues
(:meth:`Link.drain`), which the next tick validates.

The tick is written for a cold CPU: between two ticks 2 ms apart the host evicts the caches, and
then every Python call and every attribute looked up through a type costs far more than the
arithmetic (docs/benchmarks.md, per-tick work). So the steady tick makes few calls: the watchdog and
β target have a fast path for the usual case (link fine, no fallback) that falls back to
:meth:`DeviceCore.link_ok` and :meth:`DeviceCore.beta_target`, which define them; the simulator's
ground truth is gathered per batch, not per tick.

States: IDLE (transparent), ASSISTING, STOPPING (torque slews to zero, then IDLE), FAULT (zero
torque until ``clear_fault``). The stop command always works: it is honoured in every state.

Watchdog and fallback (``DeviceConfig.fallback``): the link is lost when no ground station's
liveliness token is alive (after one was seen), or — in adaptive mode — when no β command has
arrived for ``command_timeout_s``. Then ``hold_then_min`` keeps the last β for
``fallback_hold_s`` and ramps to β_min; ``transparent`` drops assistance (torque slews to zero);
``hold`` keeps the last β. When the link returns, the next accepted command ends the fallback.
"""

from __future__ import annotations

import collections
import gc
import math
import resource
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from device.backends.base import Backend
from device.controller import Measurement, Output, Params, State, clear_fault, step
from device.controller import Mode as LawMode
from device.timing import Clock, LoopTimer, TimingStats
from shared import protocol
from shared.collector import paused_gc
from shared.config import DeviceConfig, Fallback
from shared.protocol import DeviceFlag, DeviceState, Mode, Reason, Rejected

COMMANDS_PER_TICK = 16
RECEIVE_PER_TICK = 2048
"""Delivered commands a link drains into its queues in one tick's slack at most (:meth:`Link.drain`;
its time bound, ``IDLE_MARGIN_S`` before the next deadline, usually comes first: ~1 µs a sample)."""
PRIORITY_QUEUE = 64
"""Mode commands that decode (a stop among them) a link holds between ticks (:attr:`Link.priority`),
in a queue of their own that the loop drains whole every tick before the others: a flood of β or
of junk never delays or pushes out a stop. The link stops taking mode commands while it is full
(they wait, in order, in the network's channel), so none already in it is ever dropped."""
_ASSIST = int(LawMode.ASSIST)
_TRANSPARENT = int(LawMode.TRANSPARENT)
_BETA_RAMP = int(DeviceFlag.BETA_RAMP)
OVERRUN_EVENT_S = 0.005
"""A wake-up this late is reported as an event (the first ``MAX_OVERRUN_EVENTS`` of a run)."""
MAX_OVERRUN_EVENTS = 50
IDLE_MARGIN_S = 0.001
"""No step of a backend's deferred work (:meth:`Backend.idle`, a few hundred µs at most) starts
later than this before the next deadline: the loop's sleep-then-spin keeps its time."""
WORK_BIN_US = 0.1
"""Resolution of the whole-run per-tick work histogram (:meth:`DeviceCore.run_work_us`)."""
WORK_BINS = 20_000
"""Bins of that histogram: 0–2 ms; longer ticks count in the last bin."""
WORK_KEPT = 20_000
"""Per-tick work samples kept as a list (the status reports the latest 2000); beyond this the
oldest half is folded into the histogram."""


class Link(Protocol):
    """What the loop needs from the network: :class:`device.link.ZenohLink`, or
    :class:`device.memory_link.MemoryLink` in tests and benchmarks."""

    overflow: int
    too_large: int
    dropped: int
    commands: collections.deque[tuple[str, bytes]]
    """Raw ``(kind, payload)`` commands put here by :meth:`drain`, oldest first; the loop takes
    at most ``COMMANDS_PER_TICK`` a tick."""
    priority: collections.deque[bytes]
    """Raw mode commands (a ``stop`` among them), at most ``PRIORITY_QUEUE``, drained whole every
    tick before :attr:`commands`: a flood of anything else never holds up, or pushes out, a
    ``stop``."""
    rejected: dict[str, int]
    """Commands the link refused itself (they did not decode), by :class:`Reason` value: the
    status counts them with the loop's own rejections."""
    station_alive: bool | None
    """True while a ground station's liveliness token is alive; None before any was seen."""
    station_epochs: frozenset[int]
    """Epochs of the ground-station sessions whose liveliness tokens are alive: a command is
    accepted only with one of these (:func:`shared.keys.station_alive`)."""

    def drain(self, until: float, now: Callable[[], float]) -> None:
        """Move commands the network has delivered into :attr:`priority` and :attr:`commands`,
        counting what they cannot take (``overflow``, ``too_large``): at most
        ``RECEIVE_PER_TICK``, none once ``now()`` reaches ``until``; called by the loop once per
        tick, in its slack, on its own thread (no other thread does Python work per command)."""
        ...

    def settle(self) -> None:
        """Count what :meth:`drain` has taken but not yet counted (its reasons, for junk), so
        that the last status counts everything; called once, at shutdown."""
        ...

    def send(
        self, kind: str, msg: protocol.TelemetryBatch | protocol.Status | protocol.Event
    ) -> bool: ...


@dataclass
class Counters:
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    batches: int = 0
    events: int = 0

    def reject(self, reason: Reason) -> None:
        self.rejected[reason.value] = self.rejected.get(reason.value, 0) + 1


Row = tuple[float, Measurement, Output, int, int, int]
"""One tick of the telemetry batch being filled: (t, measurement, output, β command seq, flags,
state). Transposed into columns when the batch is handed over (cheaper per tick than appending to
a dozen lists)."""


class DeviceCore:
    """The loop body; the loop itself (:func:`run`) only adds the timer."""

    def __init__(self, cfg: DeviceConfig, backend: Backend, link: Link, t0: float) -> None:
        self.cfg = cfg
        self.backend = backend
        self.link = link
        self.params = Params.from_config(cfg.controller)
        self.dt = 1.0 / cfg.controller.loop_hz
        self.law = State()
        self.state = DeviceState.IDLE if cfg.start_mode == "transparent" else DeviceState.ASSISTING
        self.mode = Mode(cfg.start_mode)
        self.beta_applied = 0.0
        self.beta_cmd = cfg.beta_initial
        self._last_seq: dict[tuple[int, str], int] = {}
        """The last accepted command's seq per (session epoch, kind): a command is fresh when its
        session is live and its seq is newer than that session's last of its kind."""
        self.cmd_seq = 0
        self._rows_cmd_seq = 0
        """The command seq of the batch being filled: a new one is sent at once (below)."""
        self.last_cmd_t: float | None = None
        self.t0 = t0
        self.link_lost_at: float | None = None
        self.stop_at: float | None = None
        self.counters = Counters()
        self.tick = 0
        self.info = backend.metadata()
        self._with_truth = self.info.simulated
        self._rows: list[Row] = []
        self._flushed_m: Measurement | None = None
        """The measurement of the last tick flushed (what :meth:`warm` uses after a flush)."""
        self._tick0 = 0
        self._status_every = max(1, round(cfg.controller.loop_hz / cfg.status_hz))
        self._event_seq = 0
        self._status_seq = 0
        self._batch_seq = 0
        self.work_us: list[float] = []
        """Per-tick work of the latest ticks (µs); :func:`run_loop` appends, :meth:`fold_work`
        bounds it."""
        self._work_hist = np.zeros(WORK_BINS, dtype=np.int64)
        self._state_code = int(self.state)
        self._beta_step = cfg.beta_slew_per_s * self.dt
        self._batch_size = cfg.telemetry_batch
        self._commands = link.commands
        self._priority = link.priority
        self._timeout = cfg.command_timeout_s
        self._beta_fixed = cfg.controller.beta_fixed
        self._cmd_since = t0
        """``last_cmd_t``, or the start before any command: the command timeout counts from it."""
        self._assisting = False
        self._watch_commands = False
        self._fixed = False
        self.fault_reason: str | None = None
        """The backend's reason for the latched fault (``Status.fault_reason``)."""
        self._refresh()

    # --- commands ---------------------------------------------------------------------------

    def _accept_beta(self, payload: bytes, now: float) -> None:
        try:
            cmd = protocol.BETA_COMMAND.decode(payload)
            c = self.cfg.controller
            if not c.beta_min <= cmd.beta <= c.beta_max:
                raise Rejected(
                    Reason.OUT_OF_RANGE, f"β = {cmd.beta} outside [{c.beta_min}, {c.beta_max}]"
                )
            self._check_fresh("beta", cmd.epoch, cmd.seq)
            if self.mode is not Mode.ADAPTIVE:
                raise Rejected(Reason.NOT_ACCEPTED, f"β commands are ignored in {self.mode} mode")
        except Rejected as exc:
            self.counters.reject(exc.reason)
            return
        self._fresh("beta", cmd.epoch, cmd.seq)
        self.cmd_seq = cmd.seq
        self.beta_cmd = cmd.beta
        self.last_cmd_t = self._cmd_since = now
        self.link_lost_at = None
        self.counters.accepted += 1

    def _check_fresh(self, kind: str, epoch: int, seq: int) -> None:
        """Raise :class:`Rejected` (stale) unless the command comes from a live station session
        and is newer than that session's last accepted command of its kind. Tied to liveliness,
        no single message can lock a station out: an invented epoch belongs to no live session,
        and a replay of an ended session's command finds its session gone."""
        if epoch not in self.link.station_epochs:
            raise Rejected(Reason.STALE, f"epoch {epoch} is no live ground-station session's")
        last = self._last_seq.get((epoch, kind), 0)
        if seq <= last:
            raise Rejected(Reason.STALE, f"{kind} seq {seq} ≤ {last}, its session's last")

    def _fresh(self, kind: str, epoch: int, seq: int) -> None:
        """Record an accepted command's seq; forget the sessions that have ended."""
        last = self._last_seq
        last[(epoch, kind)] = seq
        if len(last) > 16:
            live = self.link.station_epochs
            for key in [k for k in last if k[0] not in live]:
                del last[key]

    def _accept_mode(self, payload: bytes, now: float) -> None:
        try:
            cmd = protocol.MODE_COMMAND.decode(payload)
            self._check_fresh("mode", cmd.epoch, cmd.seq)
        except Rejected as exc:
            self.counters.reject(exc.reason)
            return
        self._fresh("mode", cmd.epoch, cmd.seq)
        self.counters.accepted += 1
        m = cmd.mode
        if m is Mode.STOP:
            self.stop(now, "stop command")
            return
        if m is Mode.CLEAR_FAULT:
            if self.state is DeviceState.FAULT:
                self.law = clear_fault(self.law)
                self.fault_reason = None
                self._set_state(DeviceState.IDLE, now, "fault cleared")
            return
        self.mode = m
        if m is Mode.TRANSPARENT:
            self._set_state(DeviceState.IDLE, now, "transparent mode")
        elif self.state is DeviceState.IDLE:
            self._set_state(DeviceState.ASSISTING, now, f"{m} assistance")
        if m is Mode.ADAPTIVE:
            self.last_cmd_t = self._cmd_since = now  # the command timeout counts from here
        self._refresh()

    def _enter_fault(self, bits: int, now: float) -> None:
        """FAULT, its event naming the controller's bits and the backend's reason, if it gives
        one (:meth:`Backend.fault_cause`), which the status carries while the fault is latched."""
        cause = self.backend.fault_cause()
        if cause:
            self.fault_reason = cause[: protocol.FAULT_REASON_CHARS]
        why = f"controller fault bits {bits}" + (f": {cause}" if cause else "")
        self._set_state(DeviceState.FAULT, now, why)

    def stop(self, now: float, why: str) -> None:
        """Stop assisting: always honoured; a fault stays a fault (already zero torque)."""
        if self.state is not DeviceState.FAULT:
            self._set_state(DeviceState.STOPPING, now, why)
            self.stop_at = now

    def _set_state(self, new: DeviceState, now: float, why: str) -> None:
        if new is not self.state:
            old = self.state
            self.state = new
            self._state_code = int(new)
            self._refresh()
            level = "error" if new is DeviceState.FAULT else "info"
            self.event(level, "state", f"{old.name.lower()} → {new.name.lower()}: {why}", now)

    def event(self, level: str, code: str, message: str, now: float) -> None:
        self._event_seq += 1
        self.counters.events += 1
        self.link.send(
            "events",
            protocol.Event(
                seq=self._event_seq,
                t_mono_s=now,
                device_id=self.cfg.device_id,
                level=level,
                code=code,
                message=message[:2000],
            ),
        )

    def _refresh(self) -> None:
        """The state and mode as the tick's fast path reads them (after every change of either)."""
        self._assisting = self.state is DeviceState.ASSISTING
        self._watch_commands = self._assisting and self.mode is Mode.ADAPTIVE
        self._fixed = self.mode is Mode.FIXED

    # --- watchdog and β target -----------------------------------------------------------------

    def link_ok(self, now: float) -> bool:
        """A station not known to be gone and, when assisting adaptively, a β command (or the
        start of adaptive mode) within ``command_timeout_s``."""
        if self.link.station_alive is False:
            return False
        return not self._watch_commands or now - self._cmd_since <= self._timeout

    def beta_target(self, now: float, ok: bool) -> tuple[float, int]:
        """Target β and device flags for this tick."""
        if self.state is not DeviceState.ASSISTING:
            return 0.0, 0
        if self.mode is Mode.FIXED:
            return self.cfg.controller.beta_fixed, 0
        if ok:
            return self.beta_cmd, 0
        if self.link_lost_at is None:
            self.link_lost_at = now
            self.event("warn", "link_lost", f"fallback {self.cfg.fallback.value}", now)
        flags = int(DeviceFlag.FALLBACK | DeviceFlag.LINK_LOST)
        fb = self.cfg.fallback
        if fb is Fallback.TRANSPARENT:
            return 0.0, flags
        if fb is Fallback.HOLD_THEN_MIN and now - self.link_lost_at >= self.cfg.fallback_hold_s:
            return self.cfg.controller.beta_min, flags
        return self.beta_cmd, flags

    # --- one tick ---------------------------------------------------------------------------

    # long: the device's tick, flat on purpose (docs/architecture.md#the-device): every call costs
    # on a cold CPU; the rare paths (fallback, link loss) are functions of their own.
    def step(self, now: float) -> None:  # noqa: PLR0912, PLR0915
        m = self.backend.read()
        urgent = self._priority
        if urgent:
            for _ in range(len(urgent)):  # bounded: the deque's maxlen
                self._accept_mode(urgent.popleft(), now)
        cmds = self._commands
        if cmds:
            for _ in range(min(len(cmds), COMMANDS_PER_TICK)):
                kind, payload = cmds.popleft()
                if kind == "beta":
                    self._accept_beta(payload, now)
                else:
                    self._accept_mode(payload, now)
        # Watchdog and β target. The fast path is the usual case of link_ok() and beta_target():
        # no fallback running, a station not known to be gone, a β command recent enough if one
        # is awaited. Anything else takes those two methods, which define the behaviour.
        if (
            self.link_lost_at is None
            and self.link.station_alive is not False
            and (not self._watch_commands or now - self._cmd_since <= self._timeout)
        ):
            dflags = 0
            if not self._assisting:
                target = 0.0
            elif self._fixed:
                target = self._beta_fixed
            else:
                target = self.beta_cmd
        else:
            ok = self.link_ok(now)
            target, dflags = self.beta_target(now, ok)
            if self.link_lost_at is not None and ok:
                self.link_lost_at = None
                self.event("info", "link_restored", "link watchdog satisfied again", now)
        # Slew the applied β toward its target (DeviceConfig.beta_slew_per_s); the call only
        # while a ramp runs, so the steady tick makes none.
        b = self.beta_applied
        if b != target:
            b = slew_beta(b, target, self._beta_step)
            dflags |= _BETA_RAMP
            self.beta_applied = b
            if b == target:  # the ramp ends: this tick's batch goes out at once (below)
                self._rows_cmd_seq = -1
        law_mode = _ASSIST if self._assisting and b > 0.0 else _TRANSPARENT
        self.law, out = step(self.params, self.law, m, b, self.dt, law_mode)
        tau_left, tau_right, _, _, _, _, flags, fault = out
        self.backend.write(tau_left, tau_right)
        if fault and self.state is not DeviceState.FAULT:
            self._enter_fault(fault, now)
        if self.stop_at is not None and self.state is DeviceState.STOPPING:
            quiet = abs(tau_left) < 1e-6 and abs(tau_right) < 1e-6
            if quiet or now - self.stop_at > self.cfg.stop_ramp_s:
                self._set_state(DeviceState.IDLE, now, "stopped")
                self.stop_at = None
        # Telemetry: one row per tick; full batches go to the link.
        rows = self._rows
        if not rows:
            self._tick0 = self.tick
        rows.append((now - self.t0, m, out, self.cmd_seq, flags | dflags, self._state_code))
        self.tick += 1
        # The tick that takes up a new β command, and the tick its ramp reaches the β, go out at
        # once, in a shorter batch: the station, which waits for the commanded β itself, sees
        # it applied a tick later rather than up to a batch later (the largest stage of the β
        # round trip, docs/benchmarks.md). The steady tick pays nothing for it.
        if len(rows) >= self._batch_size or self.cmd_seq != self._rows_cmd_seq:
            self._rows_cmd_seq = self.cmd_seq
            self.flush(now)

    def warm(self) -> None:
        """Run the control law on the latest tick's measurement and discard the result: called
        by the loop timer in its spin before the deadline (``LoopTimer(before_spin=...)``), so
        the tick finds the law's code and data in the CPU's caches. Nothing changes: the law is
        a pure function, and the backend is not touched (a hardware read may have effects)."""
        rows = self._rows
        m = rows[-1][1] if rows else self._flushed_m
        if m is not None:
            step(self.params, self.law, m, self.beta_applied, self.dt, _ASSIST)

    def flush(self, now: float) -> None:
        """Hand the current batch to the link (dropped and counted if the link is backed up)."""
        rows = self._rows
        if not rows:
            return
        self._rows = []
        self._flushed_m = rows[-1][1]
        tick0 = self._tick0
        self._batch_seq += 1
        truth = self.backend.truth_columns(tick0, len(rows)) if self._with_truth else None
        # Rows to columns by transposing in C (zip), not by reading fields one by one.
        t_s, ms, outs, cmd_seq, flags, state = zip(*rows, strict=True)
        q_l, q_r, dq_l, dq_r, _, tau_a_l, tau_a_r = zip(*ms, strict=True)
        tau_l, tau_r, dqf_l, dqf_r, stance, beta, _, fault = zip(*outs, strict=True)
        msg = protocol.TelemetryBatch(
            seq=self._batch_seq,
            t_mono_s=now,
            device_id=self.cfg.device_id,
            tick0=tick0,
            t_s=list(t_s),
            q_left=list(q_l),
            q_right=list(q_r),
            dq_raw_left=list(dq_l),
            dq_raw_right=list(dq_r),
            dq_filt_left=list(dqf_l),
            dq_filt_right=list(dqf_r),
            stance=list(stance),
            tau_cmd_left=list(tau_l),
            tau_cmd_right=list(tau_r),
            tau_applied_left=list(tau_a_l),
            tau_applied_right=list(tau_a_r),
            beta=list(beta),
            beta_cmd_seq=list(cmd_seq),
            flags=list(flags),
            fault=list(fault),
            state=list(state),
            truth=truth,
        )
        if self.link.send("telemetry", msg):
            self.counters.batches += 1

    def fold_work(self, keep: int = WORK_KEPT // 2) -> None:
        """Move all but the latest ``keep`` work samples into the whole-run histogram."""
        n = max(0, len(self.work_us) - keep)
        self._work_hist += _work_histogram(self.work_us[:n])
        del self.work_us[:n]

    def run_work_us(self, q: float) -> float:
        """The ``q``-th percentile (0–100) of the per-tick work over the whole run, µs (to
        ``WORK_BIN_US``): the summary's figure, where the status gives the latest 2000 ticks."""
        cum = np.cumsum(self._work_hist + _work_histogram(self.work_us))
        if cum[-1] == 0:
            return 0.0
        i = int(np.searchsorted(cum, q / 100.0 * cum[-1]))
        return (min(i, WORK_BINS - 1) + 0.5) * WORK_BIN_US

    def status(self, now: float, st: TimingStats, cpu_pct: float) -> protocol.Status:
        """The status message: ``st`` is the loop timer's statistics (one snapshot serves every
        device of a fleet, :func:`run_loop`)."""
        work = sorted(self.work_us[-2000:]) or [0.0]
        self._status_seq += 1
        rejected = dict(self.counters.rejected)
        for reason, n in self.link.rejected.items():
            rejected[reason] = rejected.get(reason, 0) + n
        if self.link.overflow:
            rejected["overflow"] = self.link.overflow
        if self.link.too_large:
            rejected[Reason.TOO_LARGE.value] = (
                rejected.get(Reason.TOO_LARGE.value, 0) + self.link.too_large
            )
        since = self.last_cmd_t
        return protocol.Status(
            seq=self._status_seq,
            t_mono_s=now,
            device_id=self.cfg.device_id,
            state=self.state.name.lower(),
            mode=self.mode.value,
            backend=self.info.kind,
            subject_id=self.info.subject_id,
            loop=protocol.LoopStats(
                ticks=st.ticks,
                late_ticks=st.late_ticks,
                missed_deadlines=st.missed_deadlines,
                rate_hz=st.mean_rate_hz,
                max_lateness_ms=st.max_lateness_s * 1e3,
                period_err_p50_ms=st.period_error_p50_s * 1e3,
                period_err_p99_ms=st.period_error_p99_s * 1e3,
                work_p50_us=work[len(work) // 2],
                work_p99_us=work[min(len(work) - 1, int(0.99 * len(work)))],
                cpu_pct=cpu_pct,
            ),
            beta_applied=self.beta_applied,
            beta_target=self.beta_cmd,
            beta_cmd_seq=self.cmd_seq,
            commands_accepted=self.counters.accepted,
            commands_rejected=rejected,
            telemetry_sent=self.counters.batches,
            telemetry_dropped=self.link.dropped,
            link_ok=self.link_lost_at is None,
            station_alive=bool(self.link.station_alive),
            station_epochs=sorted(self.link.station_epochs)[:64],
            command_age_s=None if since is None else now - since,
            fallback=self.cfg.fallback.value if self.link_lost_at is not None else None,
            fault=self.law.fault,
            fault_reason=self.fault_reason if self.law.fault else None,
        )


def slew_beta(current: float, target: float, max_step: float) -> float:
    """One tick of the applied β's slew: ``target`` if it is within ``max_step`` of ``current``,
    else ``max_step`` toward it, ``max_step`` being ``DeviceConfig.beta_slew_per_s · dt`` (dt =
    1 / loop_hz, as :class:`DeviceCore` computes it). Pure, so that an offline evaluation that
    mimics the device applies β exactly as it does."""
    if abs(target - current) <= max_step:
        return target
    return current + math.copysign(max_step, target - current)


def _work_histogram(work_us: Sequence[float]) -> np.ndarray[tuple[int], np.dtype[np.int64]]:
    """Counts of ``work_us`` in the bins of the whole-run histogram (the last takes the rest)."""
    bins = np.minimum(
        (np.asarray(work_us, dtype=np.float64) / WORK_BIN_US).astype(np.int64), WORK_BINS - 1
    )
    return np.bincount(bins, minlength=WORK_BINS)


def cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class _CpuMeter:
    """The process's CPU use between successive calls, % of one core."""

    def __init__(self) -> None:
        self._cpu, self._wall, self._pct = cpu_seconds(), time.monotonic(), 0.0

    def percent(self) -> float:
        cpu, wall = cpu_seconds(), time.monotonic()
        if wall > self._wall:
            self._pct = 100.0 * (cpu - self._cpu) / (wall - self._wall)
        self._cpu, self._wall = cpu, wall
        return self._pct


def run_loop(
    cores: Sequence[DeviceCore],
    timer: LoopTimer,
    clock: Clock,
    *,
    duration_s: float | None,
    should_stop: threading.Event,
) -> None:
    """The loop: wait for the deadline, do one tick, measure the work; status at ``status_hz``.

    ``cores`` is one device, or several (a simulated fleet in one process): each tick steps every
    one of them in turn on the same deadline. The loop ends after ``duration_s`` of ticks, or
    when ``should_stop`` is set (signals).
    """
    first = cores[0]
    n = None if duration_s is None else round(duration_s * first.cfg.controller.loop_hz)
    stop = should_stop.is_set
    # No full garbage collections in the loop: a gen-2 pass over every object of the process
    # stalled it for ~80 ms. Startup objects are frozen out of the collector's sight, automatic
    # collection is off, and collections run right after a tick with the status message (a
    # fraction of a millisecond, inside the tick's slack).
    gc.collect()
    gc.freeze()
    with paused_gc():
        _loop(list(cores), timer, clock, n, stop)
    for c in cores:
        c.flush(clock.now())


def _loop(
    cores: list[DeviceCore],
    timer: LoopTimer,
    clock: Clock,
    n: int | None,
    stop: Callable[[], bool],
) -> None:
    first = cores[0]
    perf_counter = time.perf_counter
    cpu = _CpuMeter()
    cpu_pct = 0.0
    overruns = 0
    status_every = first._status_every
    # Status messages at status_hz: the first device's on the tick that ends each period (with
    # the period's one snapshot of the loop's timing and CPU, and a young-generation collection),
    # a fleet's others spread over the period, at most ceil(N / status_every) a tick. All N on
    # one tick (each a sort of its work samples and a struct) ran that tick ~12 ms late at N = 32:
    # 6 % late ticks (docs/benchmarks.md, the fleet runs).
    due: list[list[DeviceCore]] = [[] for _ in range(status_every)]
    for i, c in enumerate(cores):
        due[(i * status_every // len(cores)) % status_every].append(c)
    stats = timer.stats()
    # In the tick's slack, on this thread, outside the timed work, up to IDLE_MARGIN_S before the
    # next deadline: a step of deferred backend work (the simulator's next chunk of intent), then
    # the links' drain of what the network delivered (the one place commands enter the queues the
    # next tick validates). A fleet's backends and links take turns in going first.
    idle = [c.backend.idle for c in cores if c.backend.has_idle_work]
    drains = [c.link.drain for c in cores]
    n_idle, n_links, turn = len(idle), len(drains), 0
    read_clock = clock.now
    while not stop() and (n is None or first.tick < n):
        late = timer.wait()
        t = clock.now()
        if late > OVERRUN_EVENT_S and overruns < MAX_OVERRUN_EVENTS:
            overruns += 1
            for c in cores:
                c.event("warn", "overrun", f"tick {c.tick} woke {late * 1e3:.1f} ms late", t)
        for c in cores:
            # The work is timed on the CPU's own clock, not the loop's (which may be a fake one):
            # perf_counter is a C call, so only the tick itself is inside the measurement.
            now = clock.now()
            w0 = perf_counter()
            c.step(now)
            work = c.work_us
            work.append((perf_counter() - w0) * 1e6)
            if len(work) > WORK_KEPT:
                c.fold_work()
        phase = first.tick % status_every
        if phase == 0:
            stats, cpu_pct = timer.stats(), cpu.percent()
            # Young generations every period; everything every ~10 s (cheap once frozen).
            gc.collect(2 if first.tick % (50 * status_every) == 0 else 1)
        for c in due[phase]:
            c.link.send("status", c.status(t, stats, cpu_pct))
        until = timer.next_deadline - IDLE_MARGIN_S
        if n_idle:
            for j in range(n_idle):
                if read_clock() >= until:
                    break
                idle[(turn + j) % n_idle]()
        for j in range(n_links):
            drains[(turn + j) % n_links](until, read_clock)
        turn += 1


def shutdown(cores: Sequence[DeviceCore], timer: LoopTimer, clock: Clock, ticks: int = 25) -> None:
    """Zero torque out: keep ticking while stopping so the torque slews to zero (50 ms at the
    default limits), then command exact zeros and close the backends."""
    for c in cores:
        c.stop(clock.now(), "shutdown")
    for _ in range(ticks):
        timer.wait()
        for c in cores:
            c.step(clock.now())
    for c in cores:
        c.backend.write(0.0, 0.0)
        c.backend.close()
        c.flush(clock.now())

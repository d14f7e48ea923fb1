"""One loop timer for the 500 Hz device loop: absolute deadlines, an injectable clock, overrun
accounting (DESIGN §8), so the loop keeps its rate through load and network faults (DESIGN §7).

Why not ``time.sleep(period)``: every sleep wakes late by the OS's timer latency (on the
development VM p50 0.2–0.4 ms, p99 ~2 ms), and a relative sleep adds that lateness to every period,
so 500 Hz drifts to ~430 Hz. :class:`LoopTimer` instead waits for ``deadline_k = t0 + k·period``:
a late wake-up shortens the next wait, the mean rate stays at the nominal rate and each tick's
lateness is measured against its own deadline. It sleeps until ``spin_s`` before the deadline and
then busy-waits on the clock, which absorbs the median sleep overshoot at the cost of some CPU.

Everything reads time through a :class:`Clock`, so the timing tests run on :class:`FakeClock`
(simulated time, injectable lateness) and never on real sleeps (DESIGN §8).
:func:`naive_sleep_loop` is the relative-sleep baseline and :func:`run_cyclictest` measures the
machine's own timer latency with Debian's ``cyclictest`` (package ``rt-tests``): the floor to
compare a loop against, in the same run.

Only the standard library and numpy: this module runs on the device (DESIGN §1).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

__all__ = [
    "CPU_LATENCY_QOS",
    "Clock",
    "CpuLatencyRequest",
    "CyclictestError",
    "CyclictestResult",
    "FakeClock",
    "LoopTimer",
    "MonotonicClock",
    "TimingStats",
    "naive_sleep_loop",
    "parse_cyclictest",
    "run_cyclictest",
]


class Clock(Protocol):
    """Where a loop reads time and sleeps: the real one on the device, a fake one in tests."""

    def now(self) -> float:
        """Monotonic time in seconds (arbitrary origin; never wall-clock time)."""
        ...

    def sleep(self, seconds: float) -> None:
        """Block for about ``seconds`` (may wake late, never early); ``seconds <= 0`` returns."""
        ...


class MonotonicClock:
    """The real clock: ``time.monotonic`` and ``time.sleep``.

    ``time.monotonic`` is CLOCK_MONOTONIC on Linux (1 ns resolution, system-wide, never stepped by
    NTP), the same time base as the ``device monotonic time`` stamped on messages (DESIGN §6).
    Intervals are never measured with ``time.time()`` (DESIGN §8: no mixed clocks).
    """

    def now(self) -> float:
        """Seconds on CLOCK_MONOTONIC."""
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        """``time.sleep``, skipped for non-positive durations (it raises on negative ones)."""
        if seconds > 0.0:
            time.sleep(seconds)


class FakeClock:
    """Simulated time for tests: nothing here depends on the real machine's timing.

    ``now()`` returns the simulated time; ``sleep(s)`` advances it by ``s`` plus the lateness
    model's answer (``lateness(s)``, seconds of extra delay, e.g. a late wake-up every 100th
    call); ``advance(dt)`` simulates work. ``poll_s`` is what one ``now()`` call costs in
    simulated time (default 0: a pure clock); a non-zero value lets a busy-wait make progress, as
    it does on a real clock. ``now_calls`` and ``sleep_calls`` count the calls.
    """

    def __init__(
        self,
        start: float = 0.0,
        *,
        lateness: Callable[[float], float] | None = None,
        poll_s: float = 0.0,
    ) -> None:
        if poll_s < 0.0:
            raise ValueError(f"poll_s must be >= 0, got {poll_s}")
        self._t = float(start)
        self._lateness = lateness
        self._poll_s = poll_s
        self.now_calls = 0
        self.sleep_calls = 0

    @property
    def time(self) -> float:
        """The simulated time, read without counting as (or costing) a ``now()`` call."""
        return self._t

    def now(self) -> float:
        """The simulated time; then ``poll_s`` passes (the cost of this read)."""
        self.now_calls += 1
        t = self._t
        self._t = t + self._poll_s
        return t

    def sleep(self, seconds: float) -> None:
        """Advance by ``max(seconds, 0)`` plus the lateness model's extra delay."""
        self.sleep_calls += 1
        requested = max(seconds, 0.0)
        extra = self._lateness(requested) if self._lateness is not None else 0.0
        if extra < 0.0:
            raise ValueError(f"a lateness model must not wake early, got {extra}")
        self._t += requested + extra

    def advance(self, dt: float) -> None:
        """Simulated work: time passes without sleeping."""
        if dt < 0.0:
            raise ValueError(f"time cannot go backwards, got advance({dt})")
        self._t += dt


@dataclass(frozen=True)
class TimingStats:
    """How well a loop kept its schedule since the last reset.

    Counts and the maximum lateness are running totals; the percentiles cover the last
    ``window_ticks`` ticks. Lateness is a wake-up's delay after the time it asked for (its deadline
    for :class:`LoopTimer`, the end of its sleep for :func:`naive_sleep_loop`); period error is
    ``|actual period − nominal period|``. With no ticks every float is 0.0.
    """

    ticks: int
    """Wake-ups recorded."""
    late_ticks: int
    """Wake-ups later than ``late_threshold_s`` (default 1 ms)."""
    missed_deadlines: int
    """Deadlines skipped, not served, after overruns longer than ``max_catchup_periods``."""
    max_lateness_s: float
    lateness_p50_s: float
    lateness_p99_s: float
    mean_rate_hz: float
    """``ticks / elapsed_s``: the rate the loop really ran at (drift shows here)."""
    period_error_p50_s: float
    period_error_p99_s: float
    period_error_max_s: float
    elapsed_s: float
    """From the start (or reset) to the last wake-up."""
    window_ticks: int
    """How many recent ticks the percentiles cover."""

    @property
    def late_fraction(self) -> float:
        """``late_ticks / ticks`` (0.0 with no ticks)."""
        return self.late_ticks / self.ticks if self.ticks else 0.0


class _TickRecorder:
    """Running totals plus a bounded ring of recent periods and latenesses.

    One ``record`` per tick does no allocation (two preallocated numpy rings), so it belongs in
    the 500 Hz path (DESIGN §7: nothing heavy there); the numpy percentiles run only in ``stats``.
    """

    def __init__(self, period_s: float, late_threshold_s: float, window: int) -> None:
        self._period_s = period_s
        self._late_threshold_s = late_threshold_s
        self._period_err = np.zeros(window, dtype=np.float64)
        self._lateness = np.zeros(window, dtype=np.float64)
        self.restart(None)

    def restart(self, start: float | None) -> None:
        """Forget everything; periods are measured from ``start`` (or from the first record)."""
        self._start = start
        self._last = start
        self._ticks = 0
        self._late = 0
        self._missed = 0
        self._max_lateness = 0.0
        self._filled = 0
        self._i = 0

    def reset(self) -> None:
        """Forget everything; the next period is measured from the last wake-up."""
        self.restart(self._last)

    @property
    def started(self) -> bool:
        return self._start is not None

    def record(self, wake: float, lateness: float, missed: int = 0) -> None:
        if self._last is None:
            self._start = self._last = wake
        i = self._i
        self._period_err[i] = abs((wake - self._last) - self._period_s)
        self._lateness[i] = lateness
        self._i = i + 1 if i + 1 < self._period_err.size else 0
        if self._filled < self._period_err.size:
            self._filled += 1
        self._last = wake
        self._ticks += 1
        self._missed += missed
        if lateness > self._late_threshold_s:
            self._late += 1
        self._max_lateness = max(self._max_lateness, lateness)

    def stats(self) -> TimingStats:
        n = self._filled
        elapsed = (
            self._last - self._start if self._last is not None and self._start is not None else 0.0
        )
        if n:
            err = self._period_err[:n]
            err_p50, err_p99 = (float(v) for v in np.percentile(err, [50.0, 99.0]))
            err_max = float(err.max())
            late_p50, late_p99 = (float(v) for v in np.percentile(self._lateness[:n], [50.0, 99.0]))
        else:
            err_p50 = err_p99 = err_max = late_p50 = late_p99 = 0.0
        return TimingStats(
            ticks=self._ticks,
            late_ticks=self._late,
            missed_deadlines=self._missed,
            max_lateness_s=self._max_lateness,
            lateness_p50_s=late_p50,
            lateness_p99_s=late_p99,
            mean_rate_hz=self._ticks / elapsed if elapsed > 0.0 else 0.0,
            period_error_p50_s=err_p50,
            period_error_p99_s=err_p99,
            period_error_max_s=err_max,
            elapsed_s=elapsed,
            window_ticks=n,
        )


class LoopTimer:
    """One loop timer with absolute deadlines: ``deadline_k = t0 + k·period`` (DESIGN §8).

    ``t0`` is the clock's time at the first :meth:`wait`, which then returns at ``t0 + period``.
    Each wait sleeps until ``spin_s`` before the deadline, then spins (busy-waits on
    ``clock.now()``) up to it: ``time.sleep`` overshoots by a few tenths of a millisecond, the spin
    takes that out for ``spin_s/period`` of a core. A clock that does not advance between two
    reads (a pure fake clock, a coarse clock) cannot be spun on: the rest is slept instead.

    Overruns (DESIGN §7: the loop keeps its rate): a wake-up that is late by up to
    ``max_catchup_periods`` periods keeps the absolute schedule, so the next waits are shorter (or
    zero) until the loop is back on its deadlines and the mean rate holds. Later than that, it does
    not burst through the missed ticks: those deadlines are skipped (counted in
    ``missed_deadlines``; :attr:`tick` jumps past them so ``tick·period`` still tracks time) and
    the schedule is re-anchored on this wake-up, the next deadline one period after it.

    ``before_spin`` is called once per wait, after the sleep, when at least half the spin is
    left: a few microseconds of work that readies the caches for the tick (the device runs its
    control law once on the previous measurement and discards the result), in time the spin
    would otherwise burn.

    Not thread-safe: one timer per loop, used only from the loop's thread. In CPython that thread
    should not share the interpreter with CPU-bound threads: after a sleep it needs the GIL back,
    which another busy thread may hold for up to ``sys.getswitchinterval()`` (5 ms by default).
    """

    def __init__(
        self,
        period_s: float,
        *,
        clock: Clock | None = None,
        spin_s: float = 0.0002,
        late_threshold_s: float = 0.001,
        max_catchup_periods: int = 5,
        window: int = 5000,
        before_spin: Callable[[], None] | None = None,
    ) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s must be finite and > 0, got {period_s}")
        if not (math.isfinite(spin_s) and spin_s >= 0.0):
            raise ValueError(f"spin_s must be finite and >= 0, got {spin_s}")
        if not late_threshold_s >= 0.0:
            raise ValueError(f"late_threshold_s must be >= 0, got {late_threshold_s}")
        if max_catchup_periods < 1:
            raise ValueError(f"max_catchup_periods must be >= 1, got {max_catchup_periods}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._period_s = period_s
        self._clock: Clock = clock if clock is not None else MonotonicClock()
        self._spin_s = spin_s
        self._max_catchup_s = max_catchup_periods * period_s
        self._tick = 0
        self._anchor_t: float | None = None
        self._anchor_tick = 0
        self._rec = _TickRecorder(period_s, late_threshold_s, window)
        self._before_spin = before_spin

    @property
    def period_s(self) -> float:
        """The nominal period."""
        return self._period_s

    @property
    def tick(self) -> int:
        """Index of the deadline the last :meth:`wait` served (0 before the first wait).

        It grows by one per wait, and by the skipped deadlines after a long overrun.
        """
        return self._tick

    @property
    def next_deadline(self) -> float:
        """The clock time the next :meth:`wait` waits for (+inf before the first wait)."""
        if self._anchor_t is None:
            return math.inf
        return self._anchor_t + (self._tick + 1 - self._anchor_tick) * self._period_s

    def wait(self) -> float:
        """Block until the next deadline; return this wake-up's lateness (s, >= 0) behind it."""
        clock = self._clock
        if self._anchor_t is None:
            t0 = clock.now()
            self._anchor_t = t0
            self._anchor_tick = self._tick
            if not self._rec.started:
                self._rec.restart(t0)
        deadline = self._anchor_t + (self._tick + 1 - self._anchor_tick) * self._period_s
        now = self._sleep_until(deadline)
        # A spin on a real clock stops within one read of the deadline; rounding can put a fake
        # clock a few ulp short of it. Either is on time.
        lateness = max(now - deadline, 0.0)
        tick = self._tick + 1
        missed = 0
        if lateness > self._max_catchup_s:
            # Deadlines in (deadline, now] were not served; the 1e-9 keeps one that falls exactly on
            # `now` from being lost to rounding.
            missed = int(lateness / self._period_s + 1e-9)
            tick += missed
            self._anchor_t = now
            self._anchor_tick = tick
        self._tick = tick
        self._rec.record(now, lateness, missed)
        return lateness

    def _sleep_until(self, deadline: float) -> float:
        clock = self._clock
        now = clock.now()
        remaining = deadline - now
        if remaining > self._spin_s:
            clock.sleep(remaining - self._spin_s)
            now = clock.now()
            if self._before_spin is not None and deadline - now > 0.5 * self._spin_s:
                self._before_spin()
                now = clock.now()
        while now < deadline:
            t = clock.now()
            if t <= now:  # the clock does not advance while polled: sleep the rest instead
                clock.sleep(deadline - t)
                return clock.now()
            now = t
        return now

    def stats(self) -> TimingStats:
        """Statistics since the start or the last :meth:`reset_stats`.

        Costs two numpy percentiles over at most ``window`` floats (~0.2 ms at 5000 on the
        development VM, a tenth of a 2 ms tick): fine at a few Hz from the loop thread, right
        after a :meth:`wait`, not every tick.
        """
        return self._rec.stats()

    def reset_stats(self) -> None:
        """Clear counts and windows; the schedule (deadlines, :attr:`tick`) is untouched."""
        self._rec.reset()


def naive_sleep_loop(
    period_s: float,
    duration_s: float,
    clock: Clock,
    *,
    late_threshold_s: float = 0.001,
    window: int = 5000,
) -> TimingStats:
    """The baseline: ``clock.sleep(period_s)`` every tick for ``duration_s``, no work.

    Measures the same statistics as :class:`LoopTimer`, a tick's lateness being how much later
    than asked its sleep ended. Each period is ``period + lateness``, so the rate drifts below
    nominal (500 Hz → ~430 Hz on the development VM): what absolute deadlines fix.
    """
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ValueError(f"period_s must be finite and > 0, got {period_s}")
    rec = _TickRecorder(period_s, late_threshold_s, window)
    start = clock.now()
    rec.restart(start)
    now = start
    while now - start < duration_s:
        asked = now + period_s
        clock.sleep(period_s)
        now = clock.now()
        rec.record(now, max(now - asked, 0.0))
    return rec.stats()


class CyclictestError(RuntimeError):
    """cyclictest is installed but failed, timed out or printed something unparseable."""


@dataclass(frozen=True)
class CyclictestResult:
    """One cyclictest run's latency (µs resolution): wake-up delay behind the requested time.

    ``histogram[i]`` counts wake-ups with latency in ``[i, i+1)`` µs; ``overflows`` are those at
    or beyond ``len(histogram)`` µs, included in ``samples``, ``max_us``, ``avg_us`` (cyclictest's
    own summary) and ``late_fraction``.
    """

    samples: int
    min_us: float
    avg_us: float
    max_us: float
    overflows: int
    late_threshold_us: int
    late_fraction: float
    """Fraction of wake-ups at least ``late_threshold_us`` late (default 1 ms)."""
    histogram: npt.NDArray[np.int64] = field(repr=False, compare=False)
    command: tuple[str, ...] = ()

    def percentile_us(self, q: float) -> float:
        """The ``q``-th percentile (0..100) from the histogram, bin lower edges; ``inf`` when it
        falls among the overflows."""
        if self.samples == 0:
            return 0.0
        rank = math.ceil(q / 100.0 * self.samples)
        cum = np.cumsum(self.histogram)
        i = int(np.searchsorted(cum, max(rank, 1)))
        return float(i) if i < self.histogram.size else math.inf

    def latencies_us(self) -> npt.NDArray[np.float64]:
        """The in-range samples as latencies (bin lower edges, µs); overflows are left out."""
        return np.repeat(np.arange(self.histogram.size, dtype=np.float64), self.histogram)


_SUMMARY = re.compile(
    r"^#\s*(Total|Min Latencies|Avg Latencies|Max Latencies|Histogram Overflows):"
    r"\s*(\d+)"
)
_BIN = re.compile(r"^(\d+)\s+(\d+)")


def parse_cyclictest(
    text: str, *, late_threshold_us: int = 1000, command: tuple[str, ...] = ()
) -> CyclictestResult:
    """Parse ``cyclictest -q -h US`` output (one thread, µs units) into a result.

    The histogram lines are ``BIN COUNT``; the summary lines ``# Total`` (in-range samples only),
    ``# Min/Avg/Max Latencies`` and ``# Histogram Overflows``.
    """
    bins: dict[int, int] = {}
    summary: dict[str, int] = {}
    for raw in text.splitlines():
        line = raw.strip()
        if m := _SUMMARY.match(line):
            summary.setdefault(m.group(1), int(m.group(2)))
        elif m := _BIN.match(line):
            bins[int(m.group(1))] = int(m.group(2))
    missing = {"Total", "Min Latencies", "Avg Latencies", "Max Latencies"} - summary.keys()
    if missing or not bins:
        raise CyclictestError(f"cyclictest output has no histogram or lacks {sorted(missing)}")
    hist = np.zeros(max(bins) + 1, dtype=np.int64)
    for b, c in bins.items():
        hist[b] = c
    overflows = summary.get("Histogram Overflows", 0)
    if int(hist.sum()) != summary["Total"]:
        raise CyclictestError(
            f"histogram sums to {int(hist.sum())}, '# Total' says {summary['Total']}"
        )
    samples = summary["Total"] + overflows
    late = int(hist[late_threshold_us:].sum()) + overflows
    return CyclictestResult(
        samples=samples,
        min_us=float(summary["Min Latencies"]),
        avg_us=float(summary["Avg Latencies"]),
        max_us=float(summary["Max Latencies"]),
        overflows=overflows,
        late_threshold_us=late_threshold_us,
        late_fraction=late / samples if samples else 0.0,
        histogram=hist,
        command=command,
    )


def run_cyclictest(
    duration_s: float,
    interval_us: int = 2000,
    *,
    histogram_max_us: int = 10_000,
    late_threshold_us: int = 1000,
    priority: int | None = None,
) -> CyclictestResult | None:
    """Measure the machine's timer latency with cyclictest; ``None`` if it is not installed.

    Runs one thread on absolute ``clock_nanosleep`` wake-ups every ``interval_us`` for
    ``duration_s`` (``-l`` loops), under SCHED_FIFO ``priority`` (``-p``) or, with None,
    SCHED_OTHER — give it the policy the loop it is compared with got, so the two are comparable.
    ``--default-system``: cyclictest does not hold ``/dev/cpu_dma_latency`` at 0 itself; whoever
    compares decides that (:class:`CpuLatencyRequest`), so that it does not measure a better
    machine than the loop runs on. Never hangs: the subprocess is killed
    after ``duration_s + 10`` s (:class:`CyclictestError`). Debian package: ``rt-tests``.
    """
    exe = shutil.which("cyclictest")
    if exe is None:
        return None
    if histogram_max_us <= late_threshold_us:
        raise ValueError("histogram_max_us must exceed late_threshold_us to count late wake-ups")
    loops = max(1, round(duration_s * 1e6 / interval_us))
    cmd = (
        exe,
        "-q",
        "--default-system",
        "-i",
        str(interval_us),
        "-l",
        str(loops),
        "-h",
        str(histogram_max_us),
        *(() if priority is None else ("-p", str(priority))),
    )
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=duration_s + 10.0, check=False
        )
    except subprocess.TimeoutExpired as exc:
        raise CyclictestError(f"cyclictest did not finish within {duration_s + 10.0} s") from exc
    if proc.returncode != 0:
        raise CyclictestError(f"cyclictest exited {proc.returncode}: {proc.stderr.strip()[-500:]}")
    return parse_cyclictest(proc.stdout, late_threshold_us=late_threshold_us, command=cmd)


REALTIME_PRIORITY = 80
"""SCHED_FIFO priority of the loop thread: above ordinary threads and IRQ threads' default 50,
below the kernel's watchdogs (99)."""


def set_realtime(priority: int = REALTIME_PRIORITY) -> str | None:
    """Put the calling thread under SCHED_FIFO at ``priority`` (Linux; as real exoskeleton
    loops run, ideally on a PREEMPT_RT kernel). Returns None on success, else why not (not
    permitted without CAP_SYS_NICE / an rtprio limit, or not Linux). Threads started *later*
    from this thread inherit the policy: call it after the link's threads exist."""
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_FIFO is not available on this platform"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        return f"SCHED_FIFO {priority} not permitted ({exc})"
    return None


def lock_memory() -> str | None:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page fault (a disk read, a swap-in) can stall
    the loop. Returns None on success, else why not (RLIMIT_MEMLOCK too small without
    CAP_IPC_LOCK — systemd: ``LimitMEMLOCK=infinity`` — or not Linux)."""
    import ctypes  # noqa: PLC0415
    import ctypes.util  # noqa: PLC0415

    name = ctypes.util.find_library("c")
    if not name:
        return "no C library to call mlockall"
    libc = ctypes.CDLL(name, use_errno=True)
    mcl_current, mcl_future = 1, 2
    if libc.mlockall(mcl_current | mcl_future) != 0:
        err = ctypes.get_errno()
        return f"mlockall not permitted ({os.strerror(err)})"
    return None


CPU_LATENCY_QOS = "/dev/cpu_dma_latency"
"""Linux's PM QoS interface for the CPUs' wake-up latency: a request holds while its file
descriptor is open, and the kernel honours the smallest request of all processes."""


class CpuLatencyRequest:
    """Hold the CPUs' wake-up latency at ``max_us`` (PM QoS, ``/dev/cpu_dma_latency``) until
    :meth:`close` — what real-time Linux setups do for a control loop, and what cyclictest does by
    default while it measures.

    At 0 µs the idle CPUs poll instead of halting. On the development VM a halted vCPU is given
    back to the host, and waking it for the next deadline costs an exit and a cold cache. One
    morning, with the request held, the live loop's per-tick work median fell from 24–42 µs to
    15–18 µs (six interleaved 10 s runs each, ``negdamp device --duration 10``) and a paced
    replay's timing error p99 from 0.5–2.3 ms to 0.16–0.24 ms; an hour later the same comparison
    showed no difference in work (27–41 µs either way): the host decides. The price is power: an
    idle core spins (on a VM, the host sees both vCPUs busy), though any runnable thread still
    gets the CPU at once.

    Construction never raises: if the request cannot be made (no such file outside Linux, not
    permitted without root or a udev rule granting write access), :attr:`why_not` says why and
    nothing is held.
    """

    def __init__(self, max_us: int = 0, path: str = CPU_LATENCY_QOS) -> None:
        if not 0 <= max_us <= 2**31 - 1:
            raise ValueError(f"max_us must be 0 … 2³¹−1, got {max_us}")
        self.max_us = max_us
        self.why_not: str | None = None
        self._fd: int | None = None
        try:
            fd = os.open(path, os.O_WRONLY)
        except OSError as exc:
            self.why_not = f"cannot request a CPU wake-up latency ({path}: {exc.strerror})"
            return
        try:
            # The kernel reads a native signed 32-bit number of microseconds.
            os.write(fd, max_us.to_bytes(4, sys.byteorder, signed=True))
        except OSError as exc:
            os.close(fd)
            self.why_not = f"cannot request a CPU wake-up latency ({path}: {exc.strerror})"
            return
        self._fd = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def close(self) -> None:
        """Withdraw the request (also done by the kernel when the process exits)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> CpuLatencyRequest:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

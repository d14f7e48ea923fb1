"""The baselines the device's loop is measured against, in the same run (docs/benchmarks.md):
the naive relative-sleep loop, and the machine's own timer latency from Debian's ``cyclictest``
(package ``rt-tests``) — the floor no loop on this machine can beat.

Why a naive loop: every ``time.sleep(period)`` wakes late by the OS's timer latency, and a relative
sleep adds that lateness to every period, so 500 Hz drifts to ~430 Hz on the development VM: what
the absolute deadlines of :class:`device.timing.LoopTimer` fix. Both baselines report in the
loop timer's own terms (:class:`device.timing.TimingStats`, a late fraction at the same 1 ms
threshold), so the figures sit side by side.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from device.timing import Clock, TickRecorder, TimingStats

__all__ = [
    "LATE_PCT_MAX",
    "LATE_RATIO_MAX",
    "CyclictestError",
    "CyclictestResult",
    "late_ratio",
    "late_ratio_to",
    "naive_sleep_loop",
    "parse_cyclictest",
    "run_cyclictest",
]


LATE_PCT_MAX = 0.5
"""The bench's late-tick criterion (:mod:`ground_station.bench.system`): at most this % of the
device loop's ticks more than 1 ms late, …"""
LATE_RATIO_MAX = 5.0
"""… and at most this many times a baseline's fraction measured in the same run (cyclictest's,
there; :func:`late_ratio_to`)."""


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
    rec = TickRecorder(period_s, late_threshold_s, window)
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
    compares decides that (:class:`device.rt.CpuLatencyRequest`), so that it does not measure a
    better machine than the loop runs on. Never hangs: the subprocess is killed after
    ``duration_s + 10`` s (:class:`CyclictestError`). Debian package: ``rt-tests``.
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


def late_ratio(device_late_pct: float, cyc: CyclictestResult | None) -> tuple[float | None, str]:
    """The device's late-tick fraction over cyclictest's, and a note for the baseline's label
    (:func:`late_ratio_to`); None without cyclictest."""
    if cyc is None:
        return None, ""
    return late_ratio_to(device_late_pct, cyc.late_fraction, cyc.samples)


def late_ratio_to(
    device_late_pct: float, base_late_fraction: float, base_samples: int
) -> tuple[float | None, str]:
    """The device's late-tick fraction (%) over a baseline's (a fraction of ``base_samples``),
    and a note for the baseline's label.

    When the baseline saw no late wake-up, 5× its fraction is 0: the ratio is then at least the
    device's fraction over one wake-up in that run, and that lower bound is what is reported (so
    a device with late ticks fails the ≤ 5× target there). None when neither was late."""
    base_late = 100.0 * base_late_fraction
    if base_late > 0.0:
        return device_late_pct / base_late, ""
    if device_late_pct <= 0.0:
        return None, ""
    bound = device_late_pct / (100.0 / max(1, base_samples))
    return bound, f", 0 of {base_samples} late: ratio ≥ {bound:.1f}"

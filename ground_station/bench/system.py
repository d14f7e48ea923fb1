"""The two-process demo over Zenoh, measured from its summaries: the device loop's rate and late
ticks beside the machine's floor (a naive sleep loop and cyclictest, in the same run), the
per-tick work beside the same tick run back to back, the telemetry latency and the β round trip.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

from device.backends import BACKENDS, BackendOptions
from device.memory_link import MemoryLink
from device.rt import REALTIME_PRIORITY, CpuLatencyRequest
from device.runtime import DeviceCore
from device.timing import MonotonicClock, TimingStats
from ground_station.bench.baselines import (
    LATE_PCT_MAX,
    LATE_RATIO_MAX,
    CyclictestResult,
    late_ratio,
    naive_sleep_loop,
    run_cyclictest,
)
from ground_station.bench.common import BenchResult, demo, result
from ground_station.station.core import ROUND_TRIP_STAGES, STAGES
from shared.config import DeviceConfig

SYSTEM_SECONDS = 60.0
FLOOR_SECONDS = min(SYSTEM_SECONDS, 20.0)
"""How long each baseline runs: the floor's statistics settle well before the demo's minute."""


def warm_tick_us(ticks: int = 5000) -> float:
    """Median of ``DeviceCore.step`` run back to back (the demo's device: the simulated person
    and motor, an in-memory link), µs: the tick's own cost with warm caches, the baseline of the
    live per-tick work, where each tick follows 2 ms of whatever else the host ran."""
    core = DeviceCore(
        DeviceConfig(), BACKENDS["sim"](BackendOptions(loop_hz=500.0)), MemoryLink(keep=0), 0.0
    )
    clock = time.perf_counter
    work = []
    for k in range(ticks + 500):
        t0 = clock()
        core.step(k * 0.002)
        work.append(clock() - t0)
    core.backend.close()
    return statistics.median(work[500:]) * 1e6


def machine_floor(fifo: bool) -> tuple[TimingStats, CyclictestResult | None]:
    """The naive sleep loop, then cyclictest (None when not installed), under the CPU wake-up
    latency request the device holds by default (when permitted), cyclictest under the
    scheduling policy the device's loop got: so that all three measure the same machine."""
    with CpuLatencyRequest(0):
        naive = naive_sleep_loop(0.002, FLOOR_SECONDS, MonotonicClock())
        cyc = run_cyclictest(FLOOR_SECONDS, priority=REALTIME_PRIORITY if fifo else None)
    return naive, cyc


def bench_system(repeats: int) -> list[BenchResult]:
    """The two-process demo over Zenoh, then a naive ``time.sleep`` loop and cyclictest for the
    same time, one after the other in this run: the device's timing next to the machine's floor."""
    s, g = demo(SYSTEM_SECONDS)
    warm = warm_tick_us()
    fifo = str(s.get("device_scheduling") or "").startswith("SCHED_FIFO")
    naive, cyc = machine_floor(fifo)
    return [
        *_timing(s, naive, cyc, fifo),
        result(
            "per-tick work (demo, median over the run)",
            s["work_us_p50"],
            "µs",
            "same tick back to back (warm caches)",
            warm,
            ratio=s["work_us_p50"] / warm,
            # Issue #19's goal (docs/benchmarks.md, per-tick work; it was ≤ 20 µs before).
            target="≤ 10 µs median",
            ok=s["work_us_p50"] <= 10.0,
        ),
        result("per-tick work (demo, p99 over the run)", s["work_us_p99"], "µs"),
        result("device CPU (demo)", s["device_cpu_pct"], "% of a core"),
        *_latencies(s),
        *_stages(g["devices"].get(s["device_id"], {})),
    ]


def _timing(
    s: dict[str, Any], naive: TimingStats, cyc: CyclictestResult | None, fifo: bool
) -> list[BenchResult]:
    """The loop's rate, late ticks and worst lateness, each beside its baseline."""
    dev_late = 100.0 * s["late_fraction"]
    naive_late = 100.0 * naive.late_fraction
    cyc_late = None if cyc is None else 100.0 * cyc.late_fraction
    ratio, floor_note = late_ratio(dev_late, cyc)
    floor = (
        f"cyclictest{' SCHED_FIFO' if fifo else ''} (machine floor{floor_note})"
        if cyc
        else "cyclictest not installed"
    )
    rate = s["mean_rate_hz"]
    return [
        result(
            "device loop rate (demo)",
            rate,
            "Hz",
            "naive time.sleep loop",
            naive.mean_rate_hz,
            target="500 Hz ± 0.1 %",
            ok=abs(rate - 500.0) <= 0.5,
        ),
        result(
            "ticks > 1 ms late (demo)",
            dev_late,
            "%",
            floor,
            cyc_late,
            ratio=ratio,
            target=(
                f"≤ {LATE_PCT_MAX:g} % and ≤ {LATE_RATIO_MAX:g}× cyclictest; "
                f"naive loop {naive_late:.2f} %"
            ),
            ok=dev_late <= LATE_PCT_MAX and (ratio is None or ratio <= LATE_RATIO_MAX),
        ),
        result(
            "max lateness (demo)",
            s["max_lateness_ms"],
            "ms",
            "cyclictest max",
            None if cyc is None else cyc.max_us / 1e3,
        ),
    ]


def _latencies(s: dict[str, Any]) -> list[BenchResult]:
    """Telemetry latency (device → ground) and the β round trip (window end → applied)."""
    rtt_p99 = s["round_trip_ms_p99"]
    return [
        result(
            "telemetry latency p50 / p99",
            s["latency_ms_p50"],
            "ms",
            "p99",
            s["latency_ms_p99"],
            target="(device → ground, same host clock)",
        ),
        result(
            "β round trip p50 / p99",
            s["round_trip_ms_p50"],
            "ms",
            "p99",
            rtt_p99,
            # Issue #19's goal on a quiet link (docs/benchmarks.md, β round trip by stage).
            target="p99 ≤ 30 ms (window end → applied)",
            ok=rtt_p99 is not None and rtt_p99 <= 30.0,
        ),
    ]


_IN_ROUND_TRIP = "+ (the stages marked + add up to the round trip)"
_OUTSIDE = {
    "close": "before the round trip starts",
    "score": "before the round trip starts",
    "journal": "after publishing, beside deliver",
}
"""Where the stages outside the round trip fall (ground_station.station.core.STAGES)."""


def _stages(g: dict[str, Any]) -> list[BenchResult]:
    """The β round trip by stage (the station's summary of the device, ``g``: issue #19), p50
    beside p99; the stages marked + add up to the round trip, window by window."""
    stages = g.get("stages_ms") or {}
    rows = []
    for stage in STAGES:
        st = stages.get(stage) or {}
        p50, p99 = st.get("p50"), st.get("p99")
        if p50 is None:
            continue
        part = _IN_ROUND_TRIP if stage in ROUND_TRIP_STAGES else _OUTSIDE[stage]
        rows.append(result(f"β round trip stage {stage} p50 / p99", p50, "ms", "p99", p99,
                           target=part))  # fmt: skip
    return rows

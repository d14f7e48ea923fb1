"""One ground station tuning a fleet: N simulated devices in one device process, over Zenoh, for a
minute each (docs/benchmarks.md, the fleet runs)."""

from __future__ import annotations

import statistics
from typing import Any

from ground_station.bench.common import BenchResult, demo, result, round_trip_row

FLEET_SIZES = (1, 4, 16, 32)
"""One device first: the baseline each larger fleet's late ticks are printed beside."""
FLEET_SECONDS = 60.0


def bench_fleet(repeats: int) -> list[BenchResult]:
    """One ground station tuning N simulated devices (one device process) for a minute each:
    windows scored per device per minute, failed windows, the worst device's β round trip p99,
    the station's and the device process's CPU, the device loop's late ticks beside one
    device's (the first run)."""
    results = []
    single: float | None = None
    for n in FLEET_SIZES:
        s, ground = demo(FLEET_SECONDS, "--devices", str(n), slack_s=240.0)
        if single is None:
            single = float(s["late_or_missed_fraction"])
        results += fleet_results(n, s, ground, single)
    return results


def fleet_results(
    n: int, s: dict[str, Any], ground: dict[str, Any], single_late: float | None = None
) -> list[BenchResult]:
    """The rows of one fleet size, from the demo's summary ``s`` and the station's;
    ``single_late``: the late-or-missed fraction of one device alone, the baseline."""
    fleet = s.get("fleet") or [  # one device: its figures are the summary's own
        {
            "windows_scored": s["windows_scored"],
            "windows_failed": s["windows_failed"],
            "round_trip_ms_p99": s["round_trip_ms_p99"],
            "gaps": s["telemetry_gaps"],
        }
    ]
    per_min = statistics.mean(d["windows_scored"] for d in fleet) / (FLEET_SECONDS / 60.0)
    failed = sum(d["windows_failed"] for d in fleet)
    rtts = [d["round_trip_ms_p99"] for d in fleet if d["round_trip_ms_p99"] is not None]
    gaps = sum(d["gaps"] for d in fleet)
    # A saturated loop skips deadlines after its long overruns (LoopTimer): those count too, or a
    # loop that keeps up less would look better.
    late_pct = 100.0 * float(s["late_or_missed_fraction"])
    return [
        result(
            f"fleet {n}: windows scored per device per minute",
            per_min,
            "/min",
            "failed windows (all devices)",
            float(failed),
            target="≤ 24 (2 s window + 0.5 s settle); 30 with no settling",
        ),
        round_trip_row(f"fleet {n}", rtts),
        result(
            f"fleet {n}: device loop deadlines > 1 ms late or missed",
            late_pct,
            "%",
            "1 device",
            None if single_late is None else 100.0 * single_late,
            target="≤ 0.5 %",
            ok=late_pct <= 0.5,
        ),
        result(
            f"fleet {n}: ground station CPU",
            ground["cpu_pct"],
            "% of a core",
            "device process CPU",
            s["device_cpu_pct"],
            target=f"telemetry gaps {gaps}",
        ),
    ]

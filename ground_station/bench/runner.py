"""The table of benchmarks (``negdamp bench``): each one a module of this package, each result
beside a baseline measured in the same run (docs/benchmarks.md keeps the results and the commands
that produced them). The command line is :mod:`ground_station.cli.bench`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from ground_station.bench.can_servo import bench_can_servo
from ground_station.bench.common import BenchResult
from ground_station.bench.controller import bench_controller
from ground_station.bench.course import bench_course
from ground_station.bench.day import bench_day
from ground_station.bench.drain import bench_drain
from ground_station.bench.fleet import bench_fleet
from ground_station.bench.fuzz_bench import bench_fuzz
from ground_station.bench.recording import bench_recording
from ground_station.bench.rerun import bench_rerun
from ground_station.bench.rerun_memory import bench_rerun_memory
from ground_station.bench.soak import bench_soak
from ground_station.bench.station_scale import bench_station
from ground_station.bench.system import bench_system
from ground_station.bench.treadmill import bench_treadmill
from ground_station.bench.tuner import bench_tuner
from ground_station.output import run_dir

BENCHMARKS: dict[str, Callable[[int], BenchResult | list[BenchResult]]] = {
    "controller": bench_controller,
    "drain": bench_drain,
    "can-servo": bench_can_servo,
    "course": bench_course,
    "treadmill": bench_treadmill,
    "tuner": bench_tuner,
    "system": bench_system,
    "recording": bench_recording,
    "rerun": bench_rerun,
    "rerun-memory": bench_rerun_memory,
    "fleet": bench_fleet,
    "station": bench_station,
    "fuzz": bench_fuzz,
}
"""The default run, in this order; each takes the number of repetitions."""

SOAK = "soak"
"""The hour-long demo (:func:`ground_station.bench.soak.bench_soak`): run only when named."""
DAY = "day"
"""A lab day on one station, time-compressed (:func:`ground_station.bench.day.bench_day`): run
only when named."""


def run_benchmarks(
    names: Sequence[str] | None,
    repeats: int,
    *,
    soak_minutes: float = 60.0,
    soak_out: str | None = None,
    day_hours: float = 8.0,
) -> list[BenchResult]:
    """The named benchmarks (all of :data:`BENCHMARKS` with None) in the order given; the soak
    writes to ``soak_out`` (default ``runs/soak-<timestamp>``), the day lasts ``day_hours``."""
    results: list[BenchResult] = []
    for name in names or list(BENCHMARKS):
        if name == SOAK:
            results.extend(bench_soak(soak_minutes, run_dir(soak_out, "soak")))
            continue
        if name == DAY:
            results.extend(bench_day(day_hours))
            continue
        r = BENCHMARKS[name](repeats)
        results.extend(r if isinstance(r, list) else [r])
    return results

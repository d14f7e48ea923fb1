"""``negdamp bench``: run the benchmarks (:mod:`ground_station.bench.runner`) and print a table,
with the machine they ran on; ``--json`` keeps it."""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING

from shared import argtypes as types

if TYPE_CHECKING:  # the benchmarks (scipy, numba, Optuna, …) load only when they run
    from ground_station.bench.common import BenchResult

NAMES = (
    "controller",
    "drain",
    "can-servo",
    "course",
    "treadmill",
    "tuner",
    "system",
    "recording",
    "rerun",
    "rerun-memory",
    "fleet",
    "station",
    "fuzz",
)
"""The names of :data:`ground_station.bench.runner.BENCHMARKS`, in its order, written out so that
``--help`` and ``--only``'s choices need not import every benchmark (2 s of scipy, numba and
Optuna; issue #17's fast --help). tests/system/test_cli_help.py keeps the two equal."""
SOAK = "soak"
""":data:`ground_station.bench.runner.SOAK`, likewise."""
DAY = "day"
""":data:`ground_station.bench.runner.DAY`, likewise."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--only",
        nargs="+",
        choices=[*NAMES, SOAK, DAY],
        help="run only these (soak, the hour-long demo, and day, a lab day time-compressed, run "
        "only when named)",
    )
    parser.add_argument(
        "--soak-minutes",
        type=types.number(gt=0.0, unit="min"),
        default=60.0,
        help="soak length (default 60 min)",
    )
    parser.add_argument("--soak-out", help="soak output folder (default runs/soak-<timestamp>)")
    parser.add_argument(
        "--day-hours",
        type=types.number(gt=1.0, unit="h"),
        default=8.0,
        help="the day's length, simulated (default 8 h; it runs in ~1 min an hour)",
    )
    parser.add_argument(
        "--repeats", type=types.integer(ge=1), default=5, help="repetitions (median; default 5)"
    )
    parser.add_argument(
        "--json", type=types.output_file, metavar="PATH", help="also write the results as JSON"
    )


def run(args: argparse.Namespace) -> int:
    from ground_station.bench.common import BenchReport, machine  # noqa: PLC0415 (fast --help)
    from ground_station.bench.runner import run_benchmarks  # noqa: PLC0415
    from ground_station.output import write_json  # noqa: PLC0415

    results = run_benchmarks(
        args.only,
        args.repeats,
        soak_minutes=args.soak_minutes,
        soak_out=args.soak_out,
        day_hours=args.day_hours,
    )
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores']} cores, Python {info['python']}\n")
    print(results_table(results))
    write_json(args.json, BenchReport(machine=info, results=results))
    return 0


def results_table(results: list[BenchResult]) -> str:
    """One row per result: the median, the baseline beside it, their ratio, the target."""
    from ground_station.output import table  # noqa: PLC0415 (a fast --help)

    def num(v: float | None) -> str:
        if v is None or not math.isfinite(v):
            return "—"
        return f"{v:.3g}"

    return table(
        ["benchmark", "median", "unit", "baseline", "baseline", "×", "target", "ok"],
        [
            [
                r.name,
                num(r.value),
                r.unit,
                r.baseline or "—",
                num(r.baseline_value),
                num(r.ratio),
                r.target,
                {True: "yes", False: "NO", None: "—"}[r.ok],
            ]
            for r in results
        ],
    )

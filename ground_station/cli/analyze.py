"""``negdamp analyze FILE``: the paper's metrics for a recording (table, JSON, CSV, report)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from shared import argtypes as types
from shared.config import DEFAULT_SUBJECT
from shared.errors import NegdampError

if TYPE_CHECKING:  # scipy, matplotlib, mcap (and numpy) load only when it runs: a fast --help
    from ground_station.analysis import calorimetry
    from ground_station.report.report import DeviceReport


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="an MCAP recording")
    parser.add_argument(
        "--mass",
        type=float,
        default=DEFAULT_SUBJECT.mass_kg,
        help=f"body mass (kg), default {DEFAULT_SUBJECT.mass_kg:g} (the paper's mean subject)",
    )
    parser.add_argument("--out", help="report folder (default runs/analysis-<timestamp>)")
    parser.add_argument(
        "--json", type=types.output_file, metavar="PATH", help="also write the numbers as JSON"
    )
    parser.add_argument(
        "--calorimetry",
        nargs=2,
        metavar=("EXO.csv", "NOEXO.csv"),
        help="indirect calorimetry (time s, VO₂ and VCO₂ L/min) of this session and of a no-exo "
        "one: the Weir-based metabolic cost change (§II-E)",
    )
    parser.add_argument(
        "--rest",
        default="30:120",
        metavar="T0:T1",
        help="resting interval in each calorimetry file, seconds (default 30:120)",
    )
    parser.add_argument(
        "--last", type=float, default=120.0, help="seconds averaged at each trial's end (120)"
    )


def _print_report(rep: DeviceReport) -> None:
    """One device's line and per-terrain table."""
    from ground_station.output import table  # noqa: PLC0415 (a fast --help)

    print(
        f"{rep.device_id}: {rep.samples} samples ({rep.seconds:.1f} s); tuner windows "
        f"{rep.windows_scored} scored, {rep.windows_failed} failed; best β "
        f"{rep.best_beta if rep.best_beta is not None else '—'}"
    )
    print(
        table(
            [
                "terrain",
                "time (s)",
                "mean β",
                "neg. power (%)",
                "peak Γ/kg",
                "cadence",
                "stance/swing",
                "ROM (°)",
            ],
            [
                [
                    f"{r.tag} {r.terrain}",
                    r.seconds,
                    r.beta_mean,
                    r.negative_power_pct,
                    r.peak_torque_nm_kg,
                    r.cadence_steps_min,
                    r.stance_swing_ratio,
                    r.rom_deg,
                ]
                for r in rep.terrains
            ],
        )
    )


def run(args: argparse.Namespace) -> int:
    # Heavy (scipy, matplotlib, mcap, numpy): only when it runs, so that --help is instant; and
    # the report's (scipy, matplotlib: ~2 s on the 2-vCPU lab machine) only once the recording
    # and the calorimetry files have been read, so that a bad one is named at once.
    from ground_station.analysis import calorimetry  # noqa: PLC0415
    from ground_station.output import run_dir, write_json  # noqa: PLC0415
    from ground_station.recording.quarantine import Skipped  # noqa: PLC0415
    from ground_station.recording.reader import load  # noqa: PLC0415

    if not 20.0 <= args.mass <= 250.0:
        raise NegdampError(f"--mass must be a body mass in kg (20–250), got {args.mass}")
    path = Path(args.file)
    skipped = Skipped()
    recs = {d: r for d, r in load(path, skipped).items() if r.arrays}
    if skipped.total:  # hostile or broken traffic costs nothing but a line (issue #17)
        print(f"negdamp analyze: {skipped.describe()}", file=sys.stderr)
    if not recs:
        raise NegdampError(f"{path}: no telemetry in this recording")
    metabolic = _metabolic(args) if args.calorimetry else None
    out = run_dir(args.out, "analysis")
    from ground_station.report.report import analyze_device, write_csv, write_html  # noqa: PLC0415

    reports = [analyze_device(r, args.mass, out) for r in recs.values()]
    for rep in reports:
        _print_report(rep)
    if metabolic is not None:
        e, n = metabolic.exo, metabolic.noexo
        print(
            f"\nmetabolic cost (Weir, last {metabolic.last_s:g} s minus rest "
            f"{metabolic.rest_s[0]:g}–{metabolic.rest_s[1]:g} s): exo {e.net_w:.1f} W "
            f"({e.net_w_kg:.2f} W/kg), no exo {n.net_w:.1f} W ({n.net_w_kg:.2f} W/kg); "
            f"change {metabolic.change_pct:+.1f} %"
        )
        calorimetry.write_summary(out / "metabolic.csv", metabolic)
    write_csv(reports, out / "metrics.csv")
    write_html(reports, path, out / "report.html", metabolic)
    result = {"devices": reports, "metabolic": metabolic, "skipped": skipped.by_key()}
    write_json(out / "analysis.json", result)
    write_json(args.json, result)
    print(f"\nreport: {out / 'report.html'}  (table: {out / 'metrics.csv'})")
    return 0


def _metabolic(args: argparse.Namespace) -> calorimetry.MetabolicChange:
    from ground_station.analysis import calorimetry  # noqa: PLC0415 (a fast --help)

    t0, sep, t1 = args.rest.partition(":")
    try:
        rest = (float(t0), float(t1))
    except ValueError:
        rest = (math.nan, math.nan)
    if not sep or not 0 <= rest[0] < rest[1]:
        raise NegdampError(f"--rest must be T0:T1 seconds with 0 ≤ T0 < T1, got {args.rest!r}")
    if not args.last > 0:
        raise NegdampError(f"--last must be positive, got {args.last}")
    exo, noexo = (Path(p) for p in args.calorimetry)
    return calorimetry.change(exo, noexo, mass_kg=args.mass, rest_s=rest, last_s=args.last)

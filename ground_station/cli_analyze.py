"""``negdamp analyze FILE``: the paper's metrics for a recording (table, JSON, CSV, report)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ground_station.output import run_dir, table, write_json
from ground_station.recording import load
from ground_station.report import analyze_device, write_csv, write_html
from shared.errors import NegdampError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="an MCAP recording")
    parser.add_argument("--mass", type=float, default=65.8, help="body mass (kg), default 65.8")
    parser.add_argument("--out", help="report folder (default runs/analysis-<timestamp>)")
    parser.add_argument("--json", metavar="PATH", help="also write the numbers as JSON")


def run(args: argparse.Namespace) -> int:
    if not 20.0 <= args.mass <= 250.0:
        raise NegdampError(f"--mass must be a body mass in kg (20–250), got {args.mass}")
    path = Path(args.file)
    recs = load(path)
    recs = {d: r for d, r in recs.items() if r.arrays}
    if not recs:
        raise NegdampError(f"{path}: no telemetry in this recording")
    out = run_dir(args.out, "analysis")
    reports = [analyze_device(r, args.mass, out) for r in recs.values()]
    for rep in reports:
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
    write_csv(reports, out / "metrics.csv")
    write_html(reports, path, out / "report.html")
    write_json(out / "analysis.json", reports)
    write_json(args.json, reports)
    print(f"\nreport: {out / 'report.html'}  (table: {out / 'metrics.csv'})")
    return 0

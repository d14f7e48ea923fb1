"""``negdamp replay FILE``: republish a recording on Zenoh, or re-run it through the controller."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ground_station.output import table, write_json
from ground_station.recording import load
from ground_station.replay import resimulate, to_zenoh
from shared.config import ControllerConfig, ZenohConfig, load_toml
from shared.errors import NegdampError
from shared.transport import add_zenoh_arguments, open_session, zenoh_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="an MCAP recording")
    how = parser.add_mutually_exclusive_group(required=True)
    how.add_argument("--to", choices=["zenoh"], help="republish as if live")
    how.add_argument(
        "--resimulate",
        action="store_true",
        help="re-run the recorded kinematics through the controller offline",
    )
    parser.add_argument("--speed", type=float, default=1.0, help="1 = real time, 0 = at once")
    parser.add_argument("--prefix", help="republish under PREFIX/negdamp/… instead")
    parser.add_argument("--start", type=float, help="seconds into the recording")
    parser.add_argument("--end", type=float, help="seconds into the recording")
    parser.add_argument("--config", metavar="FILE.toml", help="controller settings to re-run with")
    parser.add_argument("--beta", type=float, help="re-run with this fixed β instead")
    parser.add_argument("--mass", type=float, default=65.8, help="body mass for N·m/kg (kg)")
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if args.resimulate:
        cfg = load_toml(args.config, ControllerConfig) if args.config else ControllerConfig()
        recs = load(path)
        if not recs:
            raise NegdampError(f"{path}: no telemetry in this recording")
        results = {}
        for dev, rec in recs.items():
            if not rec.arrays:
                continue
            res, _ = resimulate(rec.arrays, cfg, args.beta, args.mass)
            results[dev] = res
            print(
                f"{dev}: {res.samples} samples re-run; commanded torque "
                f"{'identical, bit for bit' if res.identical else 'differs'} "
                f"(max |Δτ| {res.max_abs_torque_diff_nm:.4g} N·m, "
                f"rms {res.rms_torque_diff_nm:.4g} N·m)"
            )
            print(
                table(
                    ["", "recorded", "re-run"],
                    [[k, res.recorded[k], res.resimulated[k]] for k in res.recorded],
                )
            )
        write_json(args.json, results)
        return 0
    if args.speed < 0:
        raise NegdampError(f"--speed must be ≥ 0, got {args.speed}")
    session = open_session(zenoh_from_args(ZenohConfig(), args))
    try:
        time.sleep(0.5)  # let subscribers on the other end see our publishers' routes
        t0 = time.monotonic()
        n = to_zenoh(
            path, session, speed=args.speed, prefix=args.prefix, start_s=args.start, end_s=args.end
        )
    finally:
        session.close()
    print(
        f"negdamp replay: {n} messages republished in {time.monotonic() - t0:.1f} s",
        file=sys.stderr,
    )
    write_json(args.json, {"messages": n})
    return 0

"""``negdamp demo``: the main job. Until the two-process Zenoh demo lands, the offline
multi-terrain simulation of the default 90 s course."""

from __future__ import annotations

import argparse

from ground_station import cli_sim


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--beta", type=float, default=2.3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="output folder (default runs/course-<timestamp>)")
    parser.add_argument("--json", metavar="PATH", help="also write the summary as JSON")


def run(args: argparse.Namespace) -> int:
    ns = argparse.Namespace(
        what="course", beta=args.beta, seed=args.seed, out=args.out, json=args.json,
        course=None, subject=None,
    )  # fmt: skip
    return cli_sim.run(ns)

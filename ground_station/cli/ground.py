"""``negdamp ground``: the ground station process."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec

from ground_station.viewer import live
from shared import argtypes as types
from shared.config import StationConfig, TunerConfig, TunerStrategy, convert, load_toml
from shared.errors import NegdampError
from shared.transport import add_zenoh_arguments, checked_identity, zenoh_from_args

if TYPE_CHECKING:  # the station (Optuna, the tuner) loads only when it runs: a fast --help
    from ground_station.station import process


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE.toml", help="station configuration (TOML)")
    parser.add_argument("--station-id", help="overrides the configuration's station_id")
    parser.add_argument("--user", help="user (subject) id: one study per (device, user)")
    parser.add_argument("--devices", help="device id to tune, or * for all (default *)")
    parser.add_argument("--study-dir", default="studies", help="Optuna journals (default studies/)")
    parser.add_argument(
        "--tuner",
        choices=[s.value for s in TunerStrategy],
        help="tuner strategy (default from the configuration: "
        f"{TunerConfig().strategy.value}; paper = the paper's optimizer; docs/tuner.md)",
    )
    parser.add_argument("--out", help="folder for windows.jsonl, telemetry and the summary")
    parser.add_argument(
        "--duration",
        type=types.number(gt=0.0, unit="s"),
        help="seconds to run (default: until stopped)",
    )
    parser.add_argument(
        "--summary",
        type=types.output_file,
        metavar="PATH",
        help="write the summary JSON here at exit",
    )
    parser.add_argument("--json", type=types.output_file, metavar="PATH", help="same as --summary")
    parser.add_argument("--quiet", action="store_true", help="no console status line")
    parser.add_argument(
        "--status-every",
        type=types.number(gt=0.0, le=3600.0, unit="s"),
        metavar="S",
        help="seconds between status lines (default 1 on a terminal, 5 into a log file; "
        "negdamp demo reads them at 1 s for its live line)",
    )
    parser.add_argument(
        "--record",
        metavar="FILE.mcap",
        help="record negdamp/** here (default OUT/recording.mcap with --out)",
    )
    parser.add_argument("--no-record", action="store_true", help="do not record")
    parser.add_argument(
        "--observe",
        action="store_true",
        help="command nothing: score the windows of the β commands seen on the "
        "wire (e.g. a replay)",
    )
    live.add_arguments(parser, headless_default="save OUT/session.rrd with --out, else off")
    add_zenoh_arguments(parser)


def load_config(args: argparse.Namespace) -> StationConfig:
    cfg = load_toml(args.config, StationConfig) if args.config else StationConfig()
    data = msgspec.to_builtins(cfg)
    for arg, key in (("station_id", "station_id"), ("user", "user_id"), ("devices", "devices")):
        if getattr(args, arg):
            data[key] = getattr(args, arg)
    if getattr(args, "tuner", None):
        data["tuner"]["strategy"] = args.tuner
    zcfg = zenoh_from_args(cfg.zenoh, args)
    data["zenoh"] = msgspec.to_builtins(zcfg)
    given = args.station_id or (
        cfg.station_id if cfg.station_id != StationConfig().station_id else None
    )
    data["station_id"] = checked_identity("station id", given, data["station_id"], zcfg)
    return convert(data, StationConfig, source="command line")


def options(args: argparse.Namespace) -> process.Options:
    """The station process's options from the command line (the study folder is created).
    The options are checked before the station's modules load (Optuna, SciPy: ~2 s on the
    2-vCPU lab machine) and before anything is created, so a bad one is named at once."""
    if args.summary and args.json and args.summary != args.json:
        raise NegdampError("--summary and --json are the same option: give one path")
    if args.record and args.no_record:
        raise NegdampError(f"--record {args.record} and --no-record: choose one")
    out = Path(args.out) if args.out else None
    headless = (
        live.Options(live.Mode.SAVE, path=out / "session.rrd")
        if out
        else live.Options(live.Mode.OFF)
    )
    view = live.options_from_args(args, headless)
    study_dir = Path(args.study_dir)
    try:
        study_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NegdampError(f"cannot create study folder {study_dir}: {exc.strerror}") from None
    record = None if args.no_record else (args.record or (out / "recording.mcap" if out else None))
    from ground_station.station import process  # noqa: PLC0415 (a fast --help)

    return process.Options(
        study_dir=study_dir,
        out=out,
        duration_s=args.duration,
        quiet=args.quiet,
        record=Path(record) if record else None,
        observe=args.observe,
        view=view,
        summary=args.summary or args.json,
        status_every_s=args.status_every,
    )


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    opts = options(args)
    from ground_station.station import process  # noqa: PLC0415 (a fast --help)

    served = process.serve(cfg, opts)
    if opts.view.mode is live.Mode.SAVE:
        files = served.summary.get("rerun", {}).get("files") or [str(opts.view.path)]
        print(
            f"negdamp ground: Rerun recording {opts.view.path}"
            + (f" in {len(files)} parts" if len(files) > 1 else "")
            + f" (open it with: rerun {' '.join(files)})",
            file=sys.stderr,
        )
    for dev, d in served.summary["devices"].items():
        print(
            f"negdamp ground: {dev}: {d['samples_received']} samples, {d['gaps']} gaps, "
            f"{d['windows_scored']} windows scored, {d['windows_failed']} failed",
            file=sys.stderr,
        )
    if served.recording_error:
        # Tuning went on (the recorder has its own thread); the exit status says the record is
        # incomplete.
        print(
            f"negdamp ground: error: {served.recording_error} after "
            f"{served.recording_messages} messages; tuning and the devices were not affected",
            file=sys.stderr,
        )
        return 1
    return 0

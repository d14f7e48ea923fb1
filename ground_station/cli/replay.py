"""``negdamp replay FILE``: republish a recording on Zenoh, or re-run it through the controller."""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
import typing
from collections.abc import Callable
from pathlib import Path

from device.rt import CpuLatencyRequest, set_realtime
from ground_station.recording.quarantine import Skipped
from ground_station.viewer import live
from shared import argtypes as types
from shared.config import DEFAULT_SUBJECT, ControllerConfig, SubjectConfig, ZenohConfig, load_toml
from shared.errors import NegdampError, check_file
from shared.transport import (
    add_zenoh_arguments,
    endpoints_of,
    open_session,
    warn_if_alone,
    zenoh_from_args,
)

_PREFIX = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*")


def _prefix(text: str) -> str:
    """A literal Zenoh key prefix: no wildcard (``**/…`` would overlap the live keys) and no
    empty chunk, which Zenoh refuses."""
    if not _PREFIX.fullmatch(text):
        raise argparse.ArgumentTypeError(
            f"must be key chunks of letters, digits, _ . - joined by /, got {text!r}"
        )
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="an MCAP recording")
    how = parser.add_mutually_exclusive_group(required=True)
    how.add_argument(
        "--to",
        choices=["zenoh", "rerun"],
        help="republish on Zenoh as if live, or show in Rerun (see --rerun)",
    )
    how.add_argument(
        "--resimulate",
        action="store_true",
        help="re-run the recorded kinematics through the controller offline",
    )
    parser.add_argument(
        "--speed",
        type=float,
        help="1 = real time, 0 = at once (default 1; for --rerun save, at once)",
    )
    parser.add_argument(
        "--prefix",
        type=_prefix,
        help="republish under PREFIX/negdamp/… instead (key chunks: letters, digits, _ . -)",
    )
    parser.add_argument("--start", type=float, help="seconds into the recording")
    parser.add_argument("--end", type=float, help="seconds into the recording")
    parser.add_argument("--config", metavar="FILE.toml", help="controller settings to re-run with")
    parser.add_argument("--beta", type=float, help="re-run with this fixed β instead")
    parser.add_argument(
        "--mass",
        type=float,
        default=DEFAULT_SUBJECT.mass_kg,
        help="body mass for N·m/kg (kg; default the paper's mean subject)",
    )
    parser.add_argument(
        "--json", type=types.output_file, metavar="PATH", help="write the results as JSON"
    )
    live.add_arguments(parser, headless_default="save FILE.rrd beside the recording")
    add_zenoh_arguments(parser)


def _bounds(kind: type, name: str) -> tuple[float, float]:
    """The range a config struct's field accepts (its ``msgspec.Meta``): one source of truth."""
    meta = typing.get_type_hints(kind, include_extras=True)[name].__metadata__[0]
    return float(meta.ge), float(meta.le)


def _check_range(args: argparse.Namespace) -> None:
    for name in ("start", "end"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise NegdampError(f"--{name} must be seconds ≥ 0 into the recording, got {v}")
    if args.start is not None and args.end is not None and not args.end > args.start:
        raise NegdampError(f"--end ({args.end}) must be after --start ({args.start})")


def _nothing_in_range(path: Path, args: argparse.Namespace, what: str) -> NegdampError:
    if args.start is None and args.end is None:
        return NegdampError(f"{path}: no {what} in this recording")
    return NegdampError(
        f"{path}: no {what} between --start {args.start or 0:g} s and --end "
        f"{'the end' if args.end is None else f'{args.end:g} s'} of the recording"
    )


def _report_skipped(skipped: Skipped) -> None:
    if skipped.total:
        print(f"negdamp replay: {skipped.describe()}", file=sys.stderr)


# The readers (mcap, numpy, the simulator's numba) and the JSON writer load only when a replay
# runs, inside the functions below: a fast --help (issue #17).


def _resimulate(args: argparse.Namespace, path: Path) -> int:
    from ground_station.output import table, write_json  # noqa: PLC0415
    from ground_station.recording.reader import load  # noqa: PLC0415
    from ground_station.recording.replay import resimulate  # noqa: PLC0415

    cfg = load_toml(args.config, ControllerConfig) if args.config else ControllerConfig()
    lo, hi = _bounds(SubjectConfig, "mass_kg")
    if not lo <= args.mass <= hi:
        raise NegdampError(f"--mass must be a body mass of {lo:g}–{hi:g} kg, got {args.mass}")
    if args.beta is not None and not cfg.beta_min <= args.beta <= cfg.beta_max:
        raise NegdampError(
            f"--beta must be within the controller's bounds [{cfg.beta_min:g}, "
            f"{cfg.beta_max:g}] N·m·s/rad, got {args.beta}"
        )
    skipped = Skipped()
    recs = {d: r for d, r in load(path, skipped, args.start, args.end).items() if r.arrays}
    _report_skipped(skipped)
    if not recs:
        raise _nothing_in_range(path, args, "telemetry")
    results = {}
    for dev, rec in recs.items():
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


def run(args: argparse.Namespace) -> int:
    path = Path(args.file)
    _check_range(args)
    if args.resimulate:
        return _resimulate(args, path)
    if args.speed is not None and not args.speed >= 0:
        raise NegdampError(f"--speed must be ≥ 0, got {args.speed}")
    check_file(path)
    if args.to == "rerun":
        return _to_rerun(args, path)
    from ground_station.output import write_json  # noqa: PLC0415
    from ground_station.recording.replay import to_zenoh  # noqa: PLC0415

    args.speed = 1.0 if args.speed is None else args.speed
    # Paced replay: this thread sends on time under SCHED_FIFO, and so do Zenoh's threads,
    # started after it by the session below and inheriting the policy (a sample is only on time
    # once Zenoh's transmit thread has written it); the CPUs poll rather than halt while it runs,
    # as the device's do. Best effort: unprivileged, it runs as is.
    qos = None
    if args.speed > 0:
        qos = CpuLatencyRequest(0)
        set_realtime()
    zcfg = zenoh_from_args(ZenohConfig(), args)
    session = open_session(zcfg)
    skipped = Skipped()
    alone = warn_if_alone(
        session,
        "negdamp replay",
        endpoints_of(zcfg),
        hint="is a station, recorder or router listening there?",
    )
    try:
        t0 = time.monotonic()
        n = to_zenoh(path, session, speed=args.speed, prefix=args.prefix, start_s=args.start,
                     end_s=args.end, skipped=skipped, progress=_progress("sent"))  # fmt: skip
    finally:
        alone.finish()
        session.close()
        if qos is not None:
            qos.close()
    _report_skipped(skipped)
    if n == 0:
        raise _nothing_in_range(path, args, "messages")
    print(
        f"negdamp replay: {n} messages republished in {time.monotonic() - t0:.1f} s",
        file=sys.stderr,
    )
    write_json(args.json, {"messages": n, "skipped": skipped.by_key()})
    return 0


def _progress(done: str) -> Callable[[int, int], None]:
    """Prints ``negdamp replay: N of TOTAL messages <done>`` (issue #17: silent for its length)."""

    def report(n: int, total: int) -> None:
        print(f"negdamp replay: {n} of {total} messages {done}", file=sys.stderr, flush=True)

    return report


def _to_rerun(args: argparse.Namespace, path: Path) -> int:
    from ground_station.output import write_json  # noqa: PLC0415
    from ground_station.recording.replay import to_rerun  # noqa: PLC0415

    opts = live.options_from_args(args, live.Options(live.Mode.SAVE, path=path.with_suffix(".rrd")))
    if opts.mode is live.Mode.OFF:
        raise NegdampError("--to rerun with --rerun off shows nothing: choose spawn, serve or save")
    speed = args.speed if args.speed is not None else (0.0 if opts.mode is live.Mode.SAVE else 1.0)
    t0 = time.monotonic()
    view = live.LiveView(
        opts, blocking=True, on_url=lambda url: print(f"Rerun web viewer: {url}", file=sys.stderr)
    )
    skipped = Skipped()
    try:
        n = to_rerun(path, view, speed=speed, start_s=args.start, end_s=args.end,
                     skipped=skipped, progress=_progress("shown"))  # fmt: skip
    finally:
        stats = view.close()
    _report_skipped(skipped)
    if n == 0:
        raise _nothing_in_range(path, args, "messages")
    where = f"saved to {opts.path} (open it with: rerun {opts.path})" if opts.path else "shown"
    print(
        f"negdamp replay: {n} messages, {stats.samples_logged} telemetry samples {where} in "
        f"{time.monotonic() - t0:.1f} s",
        file=sys.stderr,
    )
    write_json(args.json, {"messages": n, "rerun": opts.mode.value, "path": str(opts.path),
                           "skipped": skipped.by_key()})  # fmt: skip
    return 0

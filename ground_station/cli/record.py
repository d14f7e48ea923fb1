"""``negdamp record``: record everything under ``negdamp/**`` to MCAP, as its own process."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from shared import argtypes as types
from shared.config import ZenohConfig
from shared.shutdown import stop_on_signals
from shared.transport import (
    add_zenoh_arguments,
    endpoints_of,
    open_session,
    warn_if_alone,
    zenoh_from_args,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--out", required=True, metavar="FILE.mcap")
    parser.add_argument(
        "--duration",
        type=types.number(gt=0.0, unit="s"),
        help="seconds (default: until stopped)",
    )
    parser.add_argument(
        "--json",
        type=types.output_file,
        metavar="PATH",
        help="write messages, errors and CPU as JSON",
    )
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    # The recorder (mcap) and the JSON writer (numpy) load only when it runs: a fast --help.
    from ground_station.output import write_json  # noqa: PLC0415
    from ground_station.recording.recorder import Recorder, session_metadata  # noqa: PLC0415

    zcfg = zenoh_from_args(ZenohConfig(), args)
    stop = stop_on_signals()
    session = open_session(zcfg)
    t0, cpu0 = time.monotonic(), time.process_time()
    try:
        rec = Recorder(session, Path(args.out), session_metadata("negdamp record"))
    except BaseException:
        session.close()
        raise
    print(f"negdamp record: recording negdamp/** to {args.out}", file=sys.stderr, flush=True)
    alone = warn_if_alone(
        session,
        "negdamp record",
        endpoints_of(zcfg),
        hint="is a device, station or router running there?",
    )
    try:
        stop.wait(args.duration)
    finally:
        alone.finish()
        rec.close()
        session.close()
    wall = time.monotonic() - t0
    cpu_pct = 100.0 * (time.process_time() - cpu0) / max(wall, 1e-9)
    q = rec.sink.quarantined
    quarantined = f" ({q.describe('quarantined')})" if q.total else ""
    lost = (
        f"; {rec.overflowed} messages received but not written (the queue was full)"
        if rec.overflowed
        else ""
    )
    print(f"negdamp record: {rec.sink.messages} messages{quarantined} in {args.out}, "
          f"{cpu_pct:.1f} % of a core" + (f"; {rec.error}" if rec.error else "") + lost,
          file=sys.stderr)  # fmt: skip
    write_json(
        args.json,
        {
            "path": args.out,
            "messages": rec.sink.messages,
            "quarantined": rec.sink.quarantined.by_key(),
            "duplicates": rec.duplicates,
            "dropped": rec.dropped,
            "overflowed": rec.overflowed,
            "error": rec.error,
            "wall_s": wall,
            "cpu_pct": cpu_pct,
        },
    )
    return 1 if rec.error else 0

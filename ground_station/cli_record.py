"""``negdamp record``: record everything under ``negdamp/**`` to MCAP, as its own process."""

from __future__ import annotations

import argparse
import datetime as dt
import signal
import sys
import threading
import time
from pathlib import Path

from ground_station.output import write_json
from ground_station.recorder import VERSION, Recorder
from shared.config import ZenohConfig
from shared.transport import add_zenoh_arguments, open_session, zenoh_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--out", required=True, metavar="FILE.mcap")
    parser.add_argument("--duration", type=float, help="seconds (default: until stopped)")
    parser.add_argument("--json", metavar="PATH", help="write messages, errors and CPU as JSON")
    add_zenoh_arguments(parser)


def session_metadata(role: str) -> dict[str, str]:
    return {
        "software": f"negdamp {VERSION}",
        "recorder": role,
        "started_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }


def run(args: argparse.Namespace) -> int:
    zcfg = zenoh_from_args(ZenohConfig(), args)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(zcfg)
    t0, cpu0 = time.monotonic(), time.process_time()
    rec = Recorder(session, Path(args.out), session_metadata("negdamp record"))
    print(f"negdamp record: recording negdamp/** to {args.out}", file=sys.stderr, flush=True)
    try:
        stop.wait(args.duration)
    finally:
        rec.close()
        session.close()
    wall = time.monotonic() - t0
    cpu_pct = 100.0 * (time.process_time() - cpu0) / max(wall, 1e-9)
    print(f"negdamp record: {rec.sink.messages} messages in {args.out}, {cpu_pct:.1f} % of a core"
          + (f"; {rec.error}" if rec.error else ""), file=sys.stderr)  # fmt: skip
    write_json(
        args.json,
        {
            "path": args.out,
            "messages": rec.sink.messages,
            "dropped": rec.dropped,
            "error": rec.error,
            "wall_s": wall,
            "cpu_pct": cpu_pct,
        },
    )
    return 1 if rec.error else 0

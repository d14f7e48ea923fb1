"""``negdamp record``: record everything under ``negdamp/**`` to MCAP, as its own process."""

from __future__ import annotations

import argparse
import datetime as dt
import signal
import sys
import threading
from pathlib import Path

from ground_station.recorder import VERSION, Recorder
from shared.config import ZenohConfig
from shared.transport import add_zenoh_arguments, open_session, zenoh_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--out", required=True, metavar="FILE.mcap")
    parser.add_argument("--duration", type=float, help="seconds (default: until stopped)")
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
    rec = Recorder(session, Path(args.out), session_metadata("negdamp record"))
    print(f"negdamp record: recording negdamp/** to {args.out}", file=sys.stderr, flush=True)
    try:
        stop.wait(args.duration)
    finally:
        rec.close()
        session.close()
    print(f"negdamp record: {rec.sink.messages} messages in {args.out}"
          + (f"; {rec.error}" if rec.error else ""), file=sys.stderr)  # fmt: skip
    return 1 if rec.error else 0

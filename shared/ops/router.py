"""``negdamp router``: a Zenoh router (a Python Zenoh session in router mode).

For multi-host setups: devices and ground stations connect to it as clients. Endpoints come from
``--listen``/``--connect`` or a TOML file with a ``[zenoh]`` table (:class:`ZenohConfig`), and a
full Zenoh JSON5 file (``--zenoh-config``) carries TLS, authentication and access control.
"""

from __future__ import annotations

import argparse
import sys

import msgspec

from shared import argtypes as types
from shared.config import RouterConfig, ZenohConfig, ZenohMode, load_toml
from shared.errors import NegdampError
from shared.shutdown import stop_on_signals
from shared.transport import add_zenoh_arguments, endpoints, open_session, zenoh_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE.toml", help="router configuration (TOML)")
    parser.add_argument(
        "--duration",
        type=types.number(gt=0.0, unit="s"),
        help="seconds to run (default: until stopped)",
    )
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if args.config:
        cfg = load_toml(args.config, RouterConfig)
    elif args.zenoh_config:
        # The JSON5 file says where to listen (and how: TLS, authentication, access control).
        cfg = RouterConfig(zenoh=ZenohConfig(mode=ZenohMode.ROUTER))
    else:
        cfg = RouterConfig()
    if args.zenoh_mode and args.zenoh_mode != "router":
        raise NegdampError("negdamp router always runs in router mode")
    zcfg = zenoh_from_args(msgspec.structs.replace(cfg.zenoh, mode=ZenohMode.ROUTER), args)
    stop = stop_on_signals()
    session = open_session(zcfg)
    listen, connect = endpoints(zcfg)  # the command line's, else the file's
    print(
        f"negdamp router: listening on {', '.join(listen) or 'Zenoh defaults'}"
        f"{'; connecting to ' + ', '.join(connect) if connect else ''}",
        file=sys.stderr,
        flush=True,
    )
    try:
        stop.wait(args.duration)
    finally:
        session.close()
    return 0

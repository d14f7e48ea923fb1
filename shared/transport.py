"""Opening Zenoh sessions from :class:`shared.config.ZenohConfig`, with errors one can act on."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import msgspec
import zenoh
import zenoh.ext as ze

from shared.config import ZenohConfig, ZenohMode, convert
from shared.errors import NegdampError


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """A ``zenoh.Config``: the file (if any) first, then mode, endpoints, scouting and shared
    memory on top."""
    if cfg.config_file:
        path = Path(cfg.config_file)
        if not path.is_file():
            raise NegdampError(f"Zenoh configuration {path}: no such file")
        try:
            zc = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise NegdampError(f"Zenoh configuration {path}: {exc}") from None
    else:
        zc = zenoh.Config()
    # With a file, its mode and endpoints stand unless set here (command line or TOML).
    if cfg.mode is not None or not cfg.config_file:
        zc.insert_json5("mode", json.dumps((cfg.mode or ZenohMode.PEER).value))
    if cfg.listen:
        zc.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    if cfg.connect:
        zc.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    return zc


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open the session or raise :class:`NegdampError` saying which endpoint failed."""
    try:
        return zenoh.open(zenoh_config(cfg))
    except zenoh.ZError as exc:
        where = ", ".join(cfg.listen + cfg.connect) or "default endpoints"
        raise NegdampError(
            f"cannot open a Zenoh {cfg.mode_name} session on {where}: {exc}"
        ) from None


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """``--listen``, ``--connect``, ``--zenoh-mode``, ``--zenoh-config`` (every process)."""
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="listen on this endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="connect to this endpoint (repeatable)",
    )
    g.add_argument("--zenoh-mode", choices=["peer", "client", "router"], help="default: peer")
    g.add_argument("--zenoh-config", metavar="FILE", help="a full Zenoh JSON5 configuration")


def zenoh_from_args(base: ZenohConfig, args: argparse.Namespace) -> ZenohConfig:
    changes: dict[str, Any] = {}
    if args.listen:
        changes["listen"] = args.listen
    if args.connect:
        changes["connect"] = args.connect
    if args.zenoh_mode:
        changes["mode"] = args.zenoh_mode
    if args.zenoh_config:
        changes["config_file"] = args.zenoh_config
    data = msgspec.to_builtins(base) | changes
    return convert(data, ZenohConfig, source="command line")


def advanced_subscriber(session: zenoh.Session, key: str, handler: Any) -> Any:
    """Zenoh's advanced subscriber into ``handler`` (a ring channel, or a callback): the history
    of publishers that appear (or reappear after an outage) and recovery of missed samples,
    driven by their heartbeats."""
    return ze.declare_advanced_subscriber(
        session,
        key,
        handler,
        history=ze.HistoryConfig(detect_late_publishers=True),
        recovery=ze.RecoveryConfig(heartbeat=True, periodic_queries=None),
        subscriber_detection=True,
    )

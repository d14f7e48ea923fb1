"""``negdamp config``: print the default configuration, or check a configuration file.

``show KIND`` prints one file of that kind, which ``check KIND FILE`` reads back as it is: the
same kinds, one for every file a command takes (issue #17).
"""

from __future__ import annotations

import argparse
from typing import Any

import msgspec

from shared import argtypes as types
from shared.config import (
    DEFAULT_SUBJECT,
    ControllerConfig,
    CourseConfig,
    DeviceConfig,
    MotorConfig,
    RouterConfig,
    StationConfig,
    SubjectConfig,
    TunerConfig,
    default_course,
    load_toml,
)

KINDS: dict[str, tuple[type[msgspec.Struct], str]] = {
    "controller": (ControllerConfig, "the device's controller (the [controller] of a device file)"),
    "motor": (MotorConfig, "the simulated motor"),
    "tuner": (TunerConfig, "the station's tuner (the [tuner] of a station file)"),
    "subject": (SubjectConfig, "a simulated person: device/demo/sim --subject"),
    "course": (CourseConfig, "a terrain course: device/demo/sim --course"),
    "device": (DeviceConfig, "the device process: negdamp device --config"),
    "station": (StationConfig, "the ground station: negdamp ground --config"),
    "router": (RouterConfig, "the Zenoh router: negdamp router --config"),
}
"""Every kind of configuration file, and what takes it."""


def _kinds_help() -> str:
    return "; ".join(f"{k}: {what}" for k, (_, what) in KINDS.items())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="what", required=True, metavar="{show,check}")
    p = sub.add_parser(
        "show",
        help="print the defaults as TOML (with KIND: one file that `check KIND` reads back)",
        description=f"Kinds — {_kinds_help()}.",
    )
    p.add_argument("kind", nargs="?", choices=list(KINDS))
    p.add_argument(
        "--json",
        type=types.output_file,
        metavar="PATH",
        help="also write them as JSON ({kind: values})",
    )
    p = sub.add_parser(
        "check",
        help="validate a TOML file of a kind; names the bad field",
        description=f"Kinds — {_kinds_help()}.",
    )
    p.add_argument("kind", choices=list(KINDS))
    p.add_argument("file")
    p.add_argument(
        "--json", type=types.output_file, metavar="PATH", help="write the validated values as JSON"
    )


def _default(kind: str) -> msgspec.Struct:
    if kind == "course":
        return default_course()
    if kind == "subject":
        return DEFAULT_SUBJECT
    return KINDS[kind][0]()


def _without_none(data: Any) -> Any:
    """TOML has no null: a field at None is left out, which reads back as its default (every
    optional field's default is None; the round-trip test checks each kind)."""
    if isinstance(data, dict):
        return {k: _without_none(v) for k, v in data.items() if v is not None}
    if isinstance(data, list):
        return [_without_none(v) for v in data]
    return data


def _toml(data: dict[str, Any]) -> str:
    return msgspec.toml.encode(_without_none(data)).decode()


def _write_json(path: str | None, data: Any) -> None:
    if path is not None:
        from ground_station.output import write_json  # noqa: PLC0415 (numpy: not for --help)

        write_json(path, data)


def run(args: argparse.Namespace) -> int:
    if args.what == "show":
        kinds = [args.kind] if args.kind else list(KINDS)
        data = {k: msgspec.to_builtins(_default(k)) for k in kinds}
        if args.kind:
            print(_toml(data[args.kind]), end="")
        else:
            print(
                "# Every kind's defaults, one table each. `negdamp config show KIND` prints one "
                "file for `negdamp config check KIND FILE`."
            )
            print(_toml(data), end="")
        _write_json(args.json, data)
        return 0
    cfg = load_toml(args.file, KINDS[args.kind][0])
    print(f"{args.file}: valid {args.kind} configuration")
    print(_toml(msgspec.to_builtins(cfg)), end="")
    _write_json(args.json, cfg)
    return 0

"""The one console command, ``negdamp``, and its subcommands.

Subcommands live in the package that owns them (device or ground station) and are imported only
when called, from the explicit table below — so ``negdamp device`` on a board without the
ground-station extras never imports them, and ``--help`` stays instant.

Each subcommand module provides ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import io
import os
import sys
from collections.abc import Sequence
from typing import Protocol, cast

from shared.errors import NegdampError

COMMANDS: dict[str, tuple[str, str]] = {
    "device": ("device.cli", "the device: 500 Hz loop, simulated or hardware backend, over Zenoh"),
    "ground": ("ground_station.cli.ground", "the ground station: windows, tuner, β commands"),
    "router": ("shared.ops.router", "a Zenoh router for multi-host setups"),
    "deploy": ("shared.ops.deploy", "a lab's Zenoh configurations: TLS, mTLS, passwords, ACL"),
    "command": ("shared.ops.command", "send a device a mode command: stop, transparent, …"),
    "record": ("ground_station.cli.record", "record negdamp/** to a crash-safe MCAP file"),
    "recover": ("ground_station.cli.recover", "turn a truncated recording into a valid one"),
    "replay": ("ground_station.cli.replay", "replay a recording: to Zenoh or Rerun, or re-run it"),
    "analyze": ("ground_station.cli.analyze", "the paper's metrics and a report for a recording"),
    "sim": ("ground_station.cli.sim", "offline simulation: treadmill protocol, course, β sweep"),
    "config": ("ground_station.cli.config", "show the default configuration or check a file"),
    "demo": ("ground_station.cli.demo", "the main job: run the multi-terrain demo"),
    "bench": ("ground_station.cli.bench", "run the benchmarks and print a table"),
    "screenshot": ("ground_station.cli.screenshot", "a PNG of a Rerun recording, headless"),
}


class Subcommand(Protocol):
    def add_arguments(self, parser: argparse.ArgumentParser) -> None: ...
    def run(self, args: argparse.Namespace) -> int: ...


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {name:<{width}}  {desc}" for name, (_, desc) in COMMANDS.items())
    return (
        "usage: negdamp COMMAND [options]   (negdamp COMMAND --help for its options)\n\n"
        f"commands:\n{rows}\n"
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in {"-h", "--help"}:
        print(_usage(), end="")
        return 0 if args else 2
    name = args[0]
    if name not in COMMANDS:
        print(f"negdamp: unknown command {name!r}\n\n{_usage()}", end="", file=sys.stderr)
        return 2
    module_name, desc = COMMANDS[name]
    try:
        module = cast(Subcommand, importlib.import_module(module_name))
    except ModuleNotFoundError as exc:
        print(
            f"negdamp {name}: needs {exc.name!r}, which is not installed here "
            "(install the ground-station extras: pip install 'negdamp[ground]')",
            file=sys.stderr,
        )
        return 2
    parser = argparse.ArgumentParser(prog=f"negdamp {name}", description=desc)
    module.add_arguments(parser)
    ns = parser.parse_args(args[1:])
    return _run(name, module, ns)


def _stdout_for_python_only() -> None:
    """Give Python's ``sys.stdout`` a descriptor of its own and point descriptor 1 at stderr.

    Zenoh's log (``--log-level``) is written by its Rust side to descriptor 1, which would mix
    it into what a command prints as its result (``negdamp command``'s confirmation, ``config
    show``'s TOML); the project's promise is that logs go to stderr. What Python prints still
    goes to the real stdout, buffered as before; a child process that inherits descriptor 1
    writes to stderr (every child the commands start has its output redirected anyway)."""
    out = sys.stdout
    try:
        fd = out.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (embedded, captured)
        return
    if fd != 1:
        return
    out.flush()
    raw = io.FileIO(os.dup(1), "w")
    unbuffered = isinstance(getattr(out, "buffer", None), io.FileIO)  # python -u
    buffered = raw if unbuffered else io.BufferedWriter(raw)
    sys.stdout = io.TextIOWrapper(
        buffered,
        encoding=out.encoding,
        errors=out.errors,
        line_buffering=bool(out.line_buffering),
        write_through=bool(getattr(out, "write_through", False)),
    )
    os.dup2(2, 1)


def _run(name: str, module: Subcommand, ns: argparse.Namespace) -> int:
    """The subcommand, its clean errors and exit codes."""
    _stdout_for_python_only()
    try:
        return module.run(ns)
    except NegdampError as exc:
        print(f"negdamp {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"negdamp {name}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`| head`): what is left goes nowhere, as a shell tool's would
        # (https://docs.python.org/3/library/signal.html#note-on-sigpipe).
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The one console command, ``negdamp``, and its subcommands.

Subcommands live in the package that owns them (device or ground station) and are imported only
when called, from the explicit table below — so ``negdamp device`` on a board without the
ground-station extras never imports them, and ``--help`` stays instant.

Each subcommand module provides ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import contextlib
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


def _stdout_for_python_only() -> bool:
    """Give Python's ``sys.stdout`` a descriptor of its own and point descriptor 1 at stderr.

    Zenoh's log (``--log-level``) is written by its Rust side to descriptor 1, which would mix
    it into what a command prints as its result (``negdamp command``'s confirmation, ``config
    show``'s TOML); the project's promise is that logs go to stderr. What Python prints still
    goes to the real stdout, buffered as before; a child process that inherits descriptor 1
    writes to stderr (every child the commands start has its output redirected anyway).
    Returns whether descriptor 1 now points at stderr."""
    out = sys.stdout
    try:
        fd = out.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (embedded, captured)
        return False
    if fd != 1:
        return False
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
    return True


class _StderrThatOutlivesItsReader(io.TextIOBase):
    """``sys.stderr`` that, once its reader has gone (``2>&1 | head -1``), sends the rest
    nowhere instead of raising :class:`BrokenPipeError`. A progress line or a warning written
    during a command's clean-up would otherwise end it there: ``negdamp record`` then never
    closed its recording (no footer, the JSON summary never written) and hung at exit on its
    writer's thread. Descriptors 2, and 1 when it points at stderr, go to ``os.devnull``, so
    Zenoh's Rust log and child processes stop writing to the closed pipe too."""

    def __init__(self, inner: io.TextIOBase, also_fd1: bool) -> None:
        self._inner = inner
        self._also_fd1 = also_fd1

    def write(self, s: str) -> int:
        try:
            return self._inner.write(s)
        except BrokenPipeError:
            self._gone()
            return len(s)

    def flush(self) -> None:
        try:
            self._inner.flush()
        except BrokenPipeError:
            self._gone()

    def _gone(self) -> None:
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, self._inner.fileno())
            if self._also_fd1:
                os.dup2(devnull, 1)
        finally:
            os.close(devnull)
        with contextlib.suppress(OSError):
            self._inner.flush()  # what was left in its buffer: to devnull now

    def fileno(self) -> int:
        return self._inner.fileno()

    def isatty(self) -> bool:
        return self._inner.isatty()

    def writable(self) -> bool:
        return True

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return str(self._inner.encoding)

    @property
    def errors(self) -> str | None:  # type: ignore[override]
        return self._inner.errors


def _stderr_outlives_its_reader(also_fd1: bool) -> None:
    """Wrap ``sys.stderr`` (a real file only) in :class:`_StderrThatOutlivesItsReader`."""
    err = sys.stderr
    try:
        err.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (embedded, captured)
        return
    sys.stderr = _StderrThatOutlivesItsReader(cast(io.TextIOBase, err), also_fd1)


def _run(name: str, module: Subcommand, ns: argparse.Namespace) -> int:
    """The subcommand, its clean errors and exit codes."""
    _stderr_outlives_its_reader(also_fd1=_stdout_for_python_only())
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

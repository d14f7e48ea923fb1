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
from typing import TYPE_CHECKING, Protocol, TextIO, cast

from shared.errors import NegdampError

if TYPE_CHECKING:
    from _typeshed import ReadableBuffer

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


class _OutlivesItsReader(io.FileIO):
    """The descriptor under ``sys.stdout`` or ``sys.stderr``: once its reader has gone (``|
    head -1``), the rest goes to ``os.devnull`` instead of raising :class:`BrokenPipeError`, and
    the command runs to its end. A warning written during a command's clean-up would otherwise
    end it there: ``negdamp record 2>&1 | head -1`` never closed its recording (no footer, no
    JSON summary) and hung at exit on its writer's thread; a result printed to a closed pipe
    skipped whatever came after it. The descriptors in ``also`` (1, when it points at stderr) go
    to ``os.devnull`` with it, so Zenoh's Rust log and child processes stop writing there too. A
    process whose stderr reader has gone writes nothing more to stderr, tracebacks included.

    At the raw layer, under Python's own buffered text stream, so ``sys.stdout`` and
    ``sys.stderr`` keep every attribute (``buffer``, ``line_buffering``, ``reconfigure``, …)."""

    def __init__(self, fd: int, *, closefd: bool, also: tuple[int, ...] = ()) -> None:
        super().__init__(fd, "w", closefd=closefd)
        self._also = also

    def write(self, b: ReadableBuffer) -> int:
        try:
            return super().write(b)
        except BrokenPipeError:
            _to_devnull(self.fileno(), *self._also)
            return memoryview(b).nbytes


def _to_devnull(*fds: int) -> None:
    """Point ``fds`` at ``os.devnull``: their reader went away, what is left goes nowhere, as a
    shell tool's would (https://docs.python.org/3/library/signal.html#note-on-sigpipe)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(devnull, fd)
    finally:
        os.close(devnull)


def _text_over(raw: io.FileIO, like: TextIO) -> io.TextIOWrapper:
    """A text stream over ``raw`` buffered and encoded as ``like`` is (``python -u``: none)."""
    unbuffered = isinstance(getattr(like, "buffer", None), io.FileIO)
    return io.TextIOWrapper(
        raw if unbuffered else io.BufferedWriter(raw),
        encoding=like.encoding,
        errors=like.errors,
        line_buffering=bool(getattr(like, "line_buffering", False)),
        write_through=bool(getattr(like, "write_through", False)),
    )


def _stdout_for_python_only() -> bool:
    """Give Python's ``sys.stdout`` a descriptor of its own and point descriptor 1 at stderr.

    Zenoh's log (``--log-level``) is written by its Rust side to descriptor 1, which would mix
    it into what a command prints as its result (``negdamp command``'s confirmation, ``config
    show``'s TOML); the project's promise is that logs go to stderr. What Python prints still
    goes to the real stdout, buffered as before (and :class:`_OutlivesItsReader`); a child
    process that inherits descriptor 1 writes to stderr (every child the commands start has its
    output redirected anyway). Returns whether descriptor 1 now points at stderr."""
    out = sys.stdout
    try:
        fd = out.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (embedded, captured)
        return False
    if fd != 1:
        return False
    out.flush()
    sys.stdout = _text_over(_OutlivesItsReader(os.dup(1), closefd=True), out)
    os.dup2(2, 1)
    return True


def _stderr_outlives_its_reader(fd1_is_stderr: bool) -> TextIO | None:
    """Put :class:`_OutlivesItsReader` under a new ``sys.stderr`` (when it is descriptor 2);
    returns the stream it replaced, or None."""
    err = sys.stderr
    try:
        if err.fileno() != 2:  # not the process's stderr (embedded, captured)
            return None
        err.flush()
    except (AttributeError, OSError, ValueError):
        return None
    also = (1,) if fd1_is_stderr else ()
    sys.stderr = _text_over(_OutlivesItsReader(2, closefd=False, also=also), err)
    return err


def _run(name: str, module: Subcommand, ns: argparse.Namespace) -> int:
    """The subcommand, its clean errors and exit codes."""
    replaced = _stderr_outlives_its_reader(fd1_is_stderr=_stdout_for_python_only())
    try:
        rc = module.run(ns)
    except NegdampError as exc:
        print(f"negdamp {name}: error: {exc}", file=sys.stderr)
        rc = 2
    except KeyboardInterrupt:
        print(f"negdamp {name}: interrupted", file=sys.stderr)
        rc = 130
    except BrokenPipeError:
        _to_devnull(sys.stdout.fileno())
        rc = 0
    try:  # what is still buffered for a reader that has gone must not turn the exit into 120
        sys.stdout.flush()
    except BrokenPipeError:
        _to_devnull(sys.stdout.fileno())
    if replaced is not None:
        sys.stderr.flush()
        sys.stderr = replaced
    return rc


if __name__ == "__main__":
    raise SystemExit(main())

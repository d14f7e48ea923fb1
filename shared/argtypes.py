"""Range-checked option types for argparse: a value out of range is refused at the parser, with
the option's name, the range and the value (argparse's ``error: argument --X: …``, exit 2), never
passed on to fail later as a traceback or a ``nan`` (issue #17).

Light on purpose (no numpy): the subcommands' ``--help`` imports it; in ``shared`` so that the
device's and the operator's commands (``device``, ``router``, ``command``) take it too.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path


def _parse(kind: type[float] | type[int], text: str) -> float:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a{'n integer' if kind is int else ' number'}: {text!r}"
        ) from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def number(
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    unit: str = "",
    why: str = "",
) -> Callable[[str], float]:
    """A finite float in the given bounds (``ge``/``gt`` below, ``le`` above)."""
    return _checked(float, ge=ge, gt=gt, le=le, unit=unit, why=why)


def integer(*, ge: int | None = None, le: int | None = None, why: str = "") -> Callable[[str], int]:
    """An integer in ``[ge, le]``."""
    check = _checked(int, ge=ge, gt=None, le=le, unit="", why=why)
    return lambda text: int(check(text))


def _checked(
    kind: type[float] | type[int],
    *,
    ge: float | None,
    gt: float | None,
    le: float | None,
    unit: str,
    why: str,
) -> Callable[[str], float]:
    u = f" {unit}" if unit else ""
    reason = f" ({why})" if why else ""

    def parse(text: str) -> float:
        v = _parse(kind, text)
        if ge is not None and le is not None and not ge <= v <= le:
            raise argparse.ArgumentTypeError(f"must be in [{ge:g}, {le:g}]{u}{reason}, got {text}")
        if ge is not None and not v >= ge:
            raise argparse.ArgumentTypeError(f"must be at least {ge:g}{u}{reason}, got {text}")
        if gt is not None and not v > gt:
            raise argparse.ArgumentTypeError(f"must be more than {gt:g}{u}{reason}, got {text}")
        if le is not None and not v <= le:
            raise argparse.ArgumentTypeError(f"must be at most {le:g}{u}{reason}, got {text}")
        return v

    return parse


seed = integer(ge=0, le=2**31 - 1)
"""A random seed (NumPy's generators take non-negative integers)."""
jobs = integer(ge=1, le=256)
"""Parallel processes."""


def output_file(text: str) -> str:
    """A file a command will write at its end (``--json``, ``--summary``): refused now if it
    cannot be, rather than after the run (a directory, or a folder that exists but cannot be
    written). A folder not there yet is fine: it is created then."""
    path = Path(text)
    if not text or path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a file to write")
    folder = next((p for p in path.absolute().parents if p.exists()), None)
    if folder is not None and (not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK)):
        raise argparse.ArgumentTypeError(f"cannot write {text}: {folder} is not a writable folder")
    return text

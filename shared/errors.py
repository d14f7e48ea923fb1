"""Errors that reach the user: each says what is wrong; the CLI prints it without a traceback."""

from __future__ import annotations

from pathlib import Path


class NegdampError(Exception):
    """Base class for every error meant for the person at the terminal (exit code 2)."""


class ConfigError(NegdampError):
    """A configuration, subject or course file is missing, unreadable or invalid.

    The message names the file and the offending field (``$.segments[3].duration_s``).
    """


def check_file(path: Path) -> None:
    """Refuse a file to read that is not one: ``PATH: no such file`` or ``PATH: is a
    directory``."""
    if not path.is_file():
        raise NegdampError(f"{path}: " + ("is a directory" if path.is_dir() else "no such file"))

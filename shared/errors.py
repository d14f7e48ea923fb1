"""Errors that reach the user: each says what is wrong; the CLI prints it without a traceback."""

from __future__ import annotations


class NegdampError(Exception):
    """Base class for every error meant for the person at the terminal (exit code 2)."""


class ConfigError(NegdampError):
    """A configuration, subject or course file is missing, unreadable or invalid.

    The message names the file and the offending field (``$.segments[3].duration_s``).
    """

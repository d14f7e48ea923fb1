"""Shared test helpers: run the real ``negdamp`` command in a subprocess."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def negdamp(
    *args: str, cwd: Path | None = None, timeout: float = 240.0
) -> subprocess.CompletedProcess[str]:
    """Run ``negdamp ARGS`` as a user would (``python -m shared.cli``), capturing its output."""
    return subprocess.run(
        [sys.executable, "-m", "shared.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd or ROOT,
        timeout=timeout,
        check=False,
    )


@pytest.fixture
def run_negdamp():  # type: ignore[no-untyped-def]
    return negdamp

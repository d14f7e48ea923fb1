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


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Modules marked slow first, each kept whole (its module fixtures set up once): ``make
    test`` runs them on two workers by module (pytest-xdist ``--dist loadscope``), and the longest
    ones started last would be the run's tail, one worker idle."""

    def slow(item: pytest.Item) -> bool:
        module = item.getparent(pytest.Module)
        return module is not None and module.get_closest_marker("slow") is not None

    items.sort(key=lambda item: not slow(item))

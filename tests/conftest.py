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


SERIAL = (
    "tests/system/test_system.py",
    "tests/system/test_cli_help.py",
    "tests/system/test_demo_serve.py",
    "tests/system/test_demo_terminal.py",
    "tests/faults/test_clock_jump.py",
    "tests/faults/test_crashes.py",
    "tests/faults/test_link_quality.py",
    "tests/faults/test_outage.py",
    "tests/shared/test_deploy.py",
    "tests/device/test_can_servo.py",
    "tests/device/test_rt.py",
    "tests/recording/test_late_join.py",
    "tests/recording/test_quarantine.py",
    "tests/station/test_late_join.py",
    "tests/station/test_station.py",
    "tests/bench/test_station_scale.py",
    "tests/bench/test_baselines.py",
    "tests/bench/test_can_servo_bench.py",
    "tests/tuner/test_tuner.py",
)
"""Modules run alone (marked ``serial``): real processes, Zenoh sessions and the real-time
promises they assert (a 500 Hz loop's late ticks, a stop applied within 20 ms, ``--help`` in
0.3 s) hold on this 2-core machine when nothing runs beside them. ``make test`` runs every other
test first on two workers (pytest-xdist), then these in one process. In the other modules such
tests carry ``@pytest.mark.serial`` themselves (tests/system/test_cli.py, test_cli_sim_demo.py,
tests/viewer/test_live.py)."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Marks the :data:`SERIAL` modules; then modules marked slow first, each kept whole (its
    module fixtures set up once): on two workers by module (``--dist loadscope``) the longest
    ones started last would be the run's tail, one worker idle."""
    for item in items:
        rel = item.path.resolve().relative_to(ROOT).as_posix()
        if rel.startswith(SERIAL):
            item.add_marker(pytest.mark.serial)

    def slow(item: pytest.Item) -> bool:
        module = item.getparent(pytest.Module)
        return module is not None and module.get_closest_marker("slow") is not None

    items.sort(key=lambda item: not slow(item))

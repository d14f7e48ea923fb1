"""The CAN servo backend's bench row (ground_station/bench/can_servo.py, `negdamp bench --only
can-servo`): run short, its row is there and its figures are sane — the CAN tick's cost beside the
sim backend's, from the same run. Speed itself is the bench's to measure (docs/benchmarks.md)."""

from __future__ import annotations

import pytest

from ground_station.bench import can_servo
from ground_station.bench.runner import run_benchmarks


def test_the_can_servo_row_reports_the_can_tick_beside_the_sim_tick(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(can_servo, "TICKS", 200)  # 0.4 s of device time a batch, not 4 s
    [row] = run_benchmarks(["can-servo"], 1)
    assert row.name == "device tick over the CAN servo backend (emulated servos)"
    assert row.baseline == "the same tick over the sim backend"
    assert row.unit == "µs"
    assert row.repeats == 3  # at least three batches, whatever the repeats
    assert row.baseline_value is not None
    # Both measured, each well inside the 2 ms period; the CAN tick carries the sim's plant too
    # (the emulated servos' motion), and its frames: it costs more.
    assert 0.0 < row.baseline_value < row.value < 2000.0
    assert row.ratio == pytest.approx(row.baseline_value / row.value)
    assert row.ok is (row.value <= 500.0)

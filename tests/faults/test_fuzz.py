"""Fuzzing in CI: a short run of every decoder and loader (``negdamp bench --only fuzz`` runs
≥ 100 000 cases)."""

from __future__ import annotations

from pathlib import Path

from ground_station import fuzz


def test_decoders_and_loaders_only_ever_accept_or_reject_with_a_reason(tmp_path: Path) -> None:
    out = fuzz.run(1500, tmp_path)
    v = out["decoder_verdicts"]
    assert out["decoder_inputs"] >= 1500
    # Both verdicts happen (the fuzzer reaches valid messages and many kinds of invalid ones).
    assert v.get("accepted", 0) > 0
    assert {"malformed", "schema"} <= set(v), v
    assert out["config_verdicts"].get("rejected", 0) > 0

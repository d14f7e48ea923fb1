"""A study a whole lab day long (docs/benchmarks.md, "The tuner over a long day"): a step must not
read a list of every trial (Optuna's ``get_trials`` copies one at each call, and the step had grown
from ~5 ms in the first hour to ~13 ms after eight), and what it reads instead must choose exactly
what the full lists chose."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from optuna.storages import JournalStorage

from ground_station.bench.tuner_step import _prefill, _random_context, _synthetic_objective
from ground_station.station.windowing import Context
from ground_station.tuner.context import CONTEXT_SCALE, PARAM, ContextIndex, DoneTrials
from ground_station.tuner.tuner import Tuner
from shared.config import TunerConfig, TunerStrategy


@pytest.mark.parametrize("strategy", ["context", "forget", "fixed"])
def test_a_step_never_lists_every_trial(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, strategy: str
) -> None:
    rng = np.random.default_rng(3)
    cfg = msgspec.structs.replace(TunerConfig(), strategy=TunerStrategy(strategy))
    with Tuner(tmp_path, "dev", "user", cfg) as tuner:
        tuner.add_trials(_prefill(300, rng))
        listed: list[int] = []
        real = JournalStorage.get_all_trials

        def counting(self: JournalStorage, *args: Any, **kwargs: Any) -> list[Any]:
            listed.append(1)
            return real(self, *args, **kwargs)

        monkeypatch.setattr(JournalStorage, "get_all_trials", counting)
        betas = []
        for i in range(20):
            ctx = _random_context(rng)
            p = tuner.ask(ctx)
            if i == 7:
                tuner.fail(p.trial_number, "standing still")
            else:
                tuner.tell(p.trial_number, _synthetic_objective(p.beta), ctx)
            betas.append(p.beta)
        assert listed == [], f"{len(listed)} lists of every trial in 20 steps"
        monkeypatch.undo()
        # What the journal holds is what was applied, trial by trial.
        history = tuner.history()
    assert len(history) == 320
    assert [r.beta for r in history[300:]] == betas
    assert [r.state for r in history[300:]].count("FAIL") == 1


def test_the_nearest_windows_are_those_a_full_sort_gives() -> None:
    """Against a plain lexsort of every row: nearest first, the more recent among equals; trials
    without a context (infinitely far) and exact ties at the history's edge included."""
    rng = np.random.default_rng(11)
    done = DoneTrials()
    rows: list[list[float]] = []
    grid = [[40.0, 100.0, 0.6], [61.0, 88.0, 0.66], [36.0, 96.0, 0.66]]
    for step in range(600):
        # Contexts on a coarse grid (many exact ties), some missing.
        if rng.random() < 0.1:
            ctx = None
        else:
            base = grid[int(rng.integers(3))]
            ctx = [base[0] + float(rng.integers(3)), base[1], base[2]]
        done.append(step, 1.5, 0.0, ctx)
        rows.append([math.inf] * 3 if ctx is None else ctx)
        query = Context(*grid[step % 3])
        for history in (5, 80):
            got = [t.number for t in done.nearest(query, history)]
            d = np.linalg.norm(
                (np.array(rows) - np.asarray(query.values())) / CONTEXT_SCALE, axis=1
            )
            want = sorted(np.lexsort((-np.arange(len(rows)), d))[:history].tolist())
            assert got == want, f"step {step}, history {history}"
    missing = next(i for i, r in enumerate(rows) if math.isinf(r[0]))
    assert math.isinf(ContextIndex().context_of(done[missing])[0])


def test_the_complete_trials_stay_in_number_order_and_read_back_as_told() -> None:
    """DoneTrials: a trial completed out of order (a benchmark's added history) takes its place;
    best is the highest f, the earliest among equals; tail and indexing read what was put in."""
    done = DoneTrials()
    for n, f in ((0, 0.1), (1, 0.5), (3, 0.2), (4, 0.5)):
        done.append(n, 1.0 + n / 10, f, [40.0, 100.0, 0.6])
    done.append(2, 1.2, 0.3, None)
    assert [t.number for t in done.tail(10)] == [0, 1, 2, 3, 4]
    assert (done[2].beta, done[2].value) == (1.2, 0.3)
    assert math.isinf(done[2].context[0])
    assert done[-1].params == {PARAM: 1.4}
    best = done.best()
    assert best is not None
    assert best.number == 1  # 0.5 twice: the earlier
    done.truncate(3)
    assert [t.number for t in done.tail(10)] == [0, 1, 2]
    with pytest.raises(IndexError):
        done[3]

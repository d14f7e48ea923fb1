"""A study's journal in parts (docs/tuner.md, "A study in parts"): a station open all day keeps
only the current part's trials in Optuna's memory, and nothing a user or the strategies see
changes — the same β, the same history, the same best, across restarts — while every part stays
a journal Optuna itself reads."""

from __future__ import annotations

import errno
import random
from pathlib import Path

import msgspec
import optuna
import pytest
from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend

from ground_station.station.windowing import Context
from ground_station.tuner import tuner as tuner_module
from ground_station.tuner.journal import JournalFile
from ground_station.tuner.tuner import TrialRecord, Tuner
from shared.config import TunerConfig, TunerStrategy

PART = 100
"""The smallest part the settings allow."""
TERRAINS = ((40.0, 104.0, 0.60), (61.0, 88.0, 0.66), (36.0, 96.0, 0.66))


def _session(
    study_dir: Path, cfg: TunerConfig, windows: int, reopen_at: tuple[int, ...] = ()
) -> tuple[list[float], list[TrialRecord], float | None, int, Tuner]:
    """``windows`` windows of a person changing terrain every 20 windows, one in 13 failed;
    the tuner closed with a trial pending and opened again after each window in ``reopen_at``.
    The β applied, the history, the best β and the trial count; the tuner, closed."""
    rng = random.Random(5)
    tuner = Tuner(study_dir, "exo1", "u", cfg)
    betas: list[float] = []
    for w in range(windows):
        rom, cadence, stance = TERRAINS[(w // 20) % 3]
        ctx = Context(rom + rng.random() * 2, cadence + rng.random() * 5, stance)
        p = tuner.ask(ctx)
        betas.append(p.beta)
        if w % 13 == 12:
            tuner.fail(p.trial_number, "standing still")
        else:
            f = [0.5, 0.86, 0.15][(w // 20) % 3] - 0.02 * (p.beta - 1.6) ** 2
            tuner.tell(p.trial_number, f + rng.gauss(0, 0.02), ctx)
        if w in reopen_at:
            tuner.ask(ctx)  # left pending: failed as "ground station restarted" on reopening
            tuner.close()
            tuner = Tuner(study_dir, "exo1", "u", cfg)
    best = tuner.best()
    result = (betas, tuner.history(), None if best is None else best.beta, tuner.n_trials, tuner)
    tuner.close()
    return result


@pytest.mark.parametrize("strategy", ["context", "forget"])
def test_a_study_in_parts_proposes_and_remembers_what_one_file_does(
    tmp_path: Path, strategy: str
) -> None:
    cfg = msgspec.structs.replace(TunerConfig(), strategy=TunerStrategy(strategy))
    one = _session(
        tmp_path / "one", msgspec.structs.replace(cfg, part_trials=None), 250, (120, 210)
    )
    parts = _session(
        tmp_path / "parts", msgspec.structs.replace(cfg, part_trials=PART), 250, (120, 210)
    )
    assert parts[0] == one[0]  # every β
    assert parts[1] == one[1]  # every trial: number, β, f, state, reason
    assert parts[2:4] == one[2:4]  # the best β; 252 trials (two failed by the restarts)
    assert one[3] == 252
    assert [p.name for p in one[4].journal_paths] == ["negdamp-exo1-u.journal"]
    assert [p.name for p in parts[4].journal_paths] == [
        "negdamp-exo1-u.journal",
        "negdamp-exo1-u.part1.journal",
        "negdamp-exo1-u.part2.journal",
    ]
    assert all(p.exists() for p in parts[4].journal_paths)


def test_only_the_current_part_stays_in_optuna_s_memory(tmp_path: Path) -> None:
    """And each part is a journal Optuna reads by itself, its first trial's number kept with
    its study."""
    cfg = msgspec.structs.replace(TunerConfig(), part_trials=PART)
    rng = random.Random(2)
    with Tuner(tmp_path, "exo1", "u", cfg) as tuner:
        for _ in range(250):
            ctx = Context(40 + rng.random(), 104.0, 0.6)
            p = tuner.ask(ctx)
            tuner.tell(p.trial_number, rng.random(), ctx)
        held = len(tuner._study.get_trials(deepcopy=False))
        paths = tuner.journal_paths
    assert held == 50  # trials 200–249: the earlier 200 are on disk only
    counts, firsts = [], []
    for path in paths:
        study = optuna.load_study(
            study_name="negdamp-exo1-u", storage=JournalStorage(JournalFileBackend(str(path)))
        )
        counts.append(len(study.trials))
        firsts.append(study.user_attrs.get("first_trial", 0))
    assert counts == [100, 100, 50]
    assert firsts == [0, 100, 200]


def test_a_missing_part_is_named_not_guessed_at(tmp_path: Path) -> None:
    """A part gone from the folder, or one of another session put in its place: opening fails
    with the file named, rather than going on without the trials (or numbering them twice)."""
    cfg = msgspec.structs.replace(TunerConfig(), part_trials=PART)
    _, history, _, _, tuner = _session(tmp_path, cfg, 230)
    paths = tuner.journal_paths
    assert len(history) == 230
    assert len(paths) == 3
    paths[1].rename(tmp_path / "part1.bak")
    with pytest.raises(ValueError, match=r"has part 2 of its journal .* but not part 1"):
        Tuner(tmp_path, "exo1", "u", cfg)
    paths[2].rename(paths[1])  # part 2 where part 1 belongs
    with pytest.raises(ValueError, match=r"part 1 of study negdamp-exo1-u, starts at trial 200"):
        Tuner(tmp_path, "exo1", "u", cfg)
    paths[1].rename(paths[2])
    (tmp_path / "part1.bak").rename(paths[1])
    with Tuner(tmp_path, "exo1", "u", cfg) as again:  # all three back: as before
        assert again.history() == history


def test_the_paper_s_optimizer_keeps_one_file(tmp_path: Path) -> None:
    """Its TPE reads the whole history, so ``part_trials`` does not split its journal."""
    cfg = msgspec.structs.replace(TunerConfig(), strategy=TunerStrategy.PAPER, part_trials=PART)
    _, history, _, n, tuner = _session(tmp_path, cfg, 130)
    assert n == 130
    assert len(history) == 130
    assert [p.name for p in tuner.journal_paths] == ["negdamp-exo1-u.journal"]
    assert sorted(p.name for p in tmp_path.glob("*.journal")) == ["negdamp-exo1-u.journal"]


@pytest.mark.parametrize("bad", [0, 99, True, 1.5])
def test_a_part_too_small_is_refused_by_name(tmp_path: Path, bad: object) -> None:
    cfg = msgspec.structs.replace(TunerConfig(), part_trials=bad)
    with pytest.raises(ValueError, match="part_trials must be an integer >= 100"):
        Tuner(tmp_path, "exo1", "u", cfg)
    with pytest.raises(msgspec.ValidationError, match="part_trials"):
        msgspec.convert({"part_trials": bad}, TunerConfig)


def test_a_part_that_cannot_be_started_loses_nothing(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The new part's file cannot be made (a full disk): the study goes on in the part it has,
    says so, and a later session splits it on."""
    cfg = msgspec.structs.replace(TunerConfig(), part_trials=PART)

    class FullDisk(JournalFile):
        def __init__(self, path: str) -> None:
            if ".part" in path:
                raise OSError(errno.ENOSPC, "No space left on device", path)
            super().__init__(path)

    monkeypatch.setattr(tuner_module, "JournalFile", FullDisk)
    _, history, _, n, tuner = _session(tmp_path, cfg, 130)
    assert n == 130
    assert [r.number for r in history] == list(range(130))
    assert tuner.journal_paths == [tmp_path / "negdamp-exo1-u.journal"]
    assert sorted(p.name for p in tmp_path.glob("*.journal")) == ["negdamp-exo1-u.journal"]
    assert "could not start part 1 of study negdamp-exo1-u" in caplog.text
    monkeypatch.undo()
    _, again, _, n, tuner = _session(tmp_path, cfg, 10)  # the next session: 130 + 10
    assert n == 140
    assert again[:130] == history
    assert len(tuner.journal_paths) == 2

"""Tests of the β tuner (paper §II-B): ask/tell, reproducibility, resume, crash repair."""

from __future__ import annotations

import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from ground_station.bench.tuner_step import step_time_ms
from ground_station.tuner.tuner import (
    RESTART_REASON,
    JournalCorruptError,
    Proposal,
    StudyInUseError,
    Tuner,
)
from tests.tuner.config import PAPER
from tests.tuner.config import open_tuner as open_with

ROOT = Path(__file__).resolve().parents[2]
DEVICE, USER = "exo-01", "S1"

OpenTuner = Callable[..., Tuner]


def concave(beta: float) -> float:
    """Synthetic objective with its maximum at β = 1.9."""
    return -((beta - 1.9) ** 2)


@pytest.fixture
def open_tuner(tmp_path: Path) -> Iterator[OpenTuner]:
    """Open tuners (default: tmp_path, DEVICE, USER); all are closed at teardown."""
    opened: list[Tuner] = []

    def factory(
        study_dir: Path = tmp_path, device: str = DEVICE, user: str = USER, **kw: object
    ) -> Tuner:
        tuner = open_with(study_dir, device, user, **kw)
        opened.append(tuner)
        return tuner

    yield factory
    for tuner in opened:
        tuner.close()


def plain_optuna(tuner: Tuner) -> optuna.Study:
    """The tuner's study as plain Optuna reads its journal (as optuna-dashboard would)."""
    storage = optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(tuner.journal_path))
    )
    return optuna.load_study(study_name=tuner.study_name, storage=storage)


def run_trials(tuner: Tuner, n: int, objective: Callable[[float], float] = concave) -> list[float]:
    betas = []
    for _ in range(n):
        proposal = tuner.ask()
        betas.append(proposal.beta)
        tuner.tell(proposal.trial_number, objective(proposal.beta))
    return betas


# -- optimization ---------------------------------------------------------------------------


@pytest.mark.parametrize("sampler", ["tpe", "random"])
def test_proposals_within_bounds(open_tuner: OpenTuner, sampler: str) -> None:
    tuner = open_tuner(beta_min=1.2, beta_max=2.1, sampler=sampler, n_startup_trials=5)
    betas = run_trials(tuner, 30)
    assert len(betas) == 30
    assert all(1.2 <= b <= 2.1 for b in betas)
    assert len(set(betas)) > 20  # it explores, rather than repeating one value


def test_maximizes_concave_objective(open_tuner: OpenTuner) -> None:
    tuner = open_tuner(seed=0)
    run_trials(tuner, 40)
    best = tuner.best()
    assert best is not None
    assert abs(best.beta - 1.9) < 0.15
    history = tuner.history()
    assert (
        best.trial_number
        == max(
            (r for r in history if r.value is not None), key=lambda r: r.value or -math.inf
        ).number
    )


def test_best_is_none_before_any_complete_trial(open_tuner: OpenTuner) -> None:
    tuner = open_tuner()
    assert tuner.best() is None
    proposal = tuner.ask()
    tuner.fail(proposal.trial_number, "standing still")
    assert tuner.best() is None


def test_ask_is_idempotent_while_pending(open_tuner: OpenTuner) -> None:
    tuner = open_tuner()
    assert tuner.pending is None
    first = tuner.ask()
    assert tuner.pending == first.trial_number
    assert tuner.ask() == first
    assert len(tuner.history()) == 1
    tuner.tell(first.trial_number, 0.5)
    assert tuner.pending is None
    assert tuner.ask().trial_number == first.trial_number + 1


# -- reproducibility ------------------------------------------------------------------------


@pytest.mark.parametrize("sampler", ["tpe", "random"])
def test_same_seed_gives_identical_sequences(
    open_tuner: OpenTuner, tmp_path: Path, sampler: str
) -> None:
    a = open_tuner(tmp_path / "a", seed=7, sampler=sampler, n_startup_trials=5)
    b = open_tuner(tmp_path / "b", seed=7, sampler=sampler, n_startup_trials=5)
    seq_a, seq_b = run_trials(a, 15), run_trials(b, 15)
    assert seq_a == seq_b  # bit-identical floats, including the TPE phase after 5 start-up trials


def test_different_seed_gives_different_sequence(open_tuner: OpenTuner, tmp_path: Path) -> None:
    a = open_tuner(tmp_path / "a", seed=1)
    b = open_tuner(tmp_path / "b", seed=2)
    seq_a, seq_b = run_trials(a, 12), run_trials(b, 12)
    assert all(x != y for x, y in zip(seq_a, seq_b, strict=True))


def test_resumed_tuner_is_reproducible_from_same_journal(
    open_tuner: OpenTuner, tmp_path: Path
) -> None:
    first = open_tuner(tmp_path / "orig", seed=5)
    run_trials(first, 12)
    first.close()
    for copy in ("c1", "c2"):
        shutil.copytree(tmp_path / "orig", tmp_path / copy)
    r1 = open_tuner(tmp_path / "c1", seed=5)
    r2 = open_tuner(tmp_path / "c2", seed=5)
    assert r1.sampler_seed == r2.sampler_seed
    p1, p2 = r1.ask(), r2.ask()
    assert p1 == p2
    assert p1.trial_number == 12


def test_resume_does_not_replay_first_session_proposals(
    open_tuner: OpenTuner, tmp_path: Path
) -> None:
    # The sampler's RNG restarts on resume; a derived seed keeps it from re-proposing
    # the first session's start-up β sequence.
    fresh = open_tuner(tmp_path / "a", seed=3, sampler="random")
    first_session = run_trials(fresh, 4)
    fresh.close()
    resumed = open_tuner(tmp_path / "a", seed=3, sampler="random")
    assert resumed.sampler_seed != 3
    assert resumed.ask().beta not in first_session


# -- resume and crash repair ----------------------------------------------------------------


def test_resume_continues_trial_numbers_and_keeps_values(
    open_tuner: OpenTuner, tmp_path: Path
) -> None:
    tuner = open_tuner()
    run_trials(tuner, 5)
    before = tuner.history()
    tuner.close()

    reopened = open_tuner()
    assert reopened.repaired.clean
    assert reopened.study_name == f"negdamp-{DEVICE}-{USER}"
    assert reopened.journal_path == tmp_path / f"negdamp-{DEVICE}-{USER}.journal"
    assert reopened.history() == before
    assert all(r.state == "COMPLETE" and r.value == concave(r.beta or 0.0) for r in before)
    assert reopened.pending is None
    assert reopened.ask().trial_number > before[-1].number


def test_studies_are_per_device_and_user(open_tuner: OpenTuner) -> None:
    run_trials(open_tuner(device="exo-01", user="S1"), 3)
    other = open_tuner(device="exo-01", user="S2")
    assert other.history() == []
    assert other.ask().trial_number == 0


@pytest.mark.parametrize("defer_sync", [False, True])
def test_running_trial_after_sigkill_is_failed_on_reopen(
    open_tuner: OpenTuner, tmp_path: Path, defer_sync: bool
) -> None:
    """Also with ``defer_sync`` and no sync() ever called: every record was written when made,
    so a killed process loses none of them (only a kernel crash could, before the fsync)."""
    child = textwrap.dedent(
        """
        import sys
        from pathlib import Path
        from tests.tuner.config import open_tuner

        defer = sys.argv[4] == "1"
        tuner = open_tuner(Path(sys.argv[1]), sys.argv[2], sys.argv[3], seed=3, defer_sync=defer)
        for _ in range(4):
            p = tuner.ask()
            tuner.tell(p.trial_number, -((p.beta - 1.9) ** 2))
        p = tuner.ask()
        print(p.trial_number, repr(p.beta), flush=True)
        sys.stdin.read()  # blocks until the parent kills us
        """
    )
    with subprocess.Popen(
        [sys.executable, "-c", child, str(tmp_path), DEVICE, USER, str(int(defer_sync))],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    ) as proc:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        os.kill(proc.pid, signal.SIGKILL)  # the PID we started, and only that
        _, err = proc.communicate(timeout=60)
    assert line, f"child exited early: {err}"
    assert proc.returncode == -signal.SIGKILL
    asked_number, asked_beta = int(line.split()[0]), float(line.split()[1])
    assert asked_number == 4

    tuner = open_tuner()
    assert tuner.repaired.running_trials_failed == [4]
    assert tuner.repaired.torn_bytes_removed == 0
    history = tuner.history()
    assert [r.state for r in history] == ["COMPLETE"] * 4 + ["FAIL"]
    assert all(r.value == concave(r.beta or 0.0) for r in history[:4])
    assert history[4].beta == asked_beta
    assert history[4].value is None
    assert history[4].fail_reason == RESTART_REASON
    proposal = tuner.ask()
    assert proposal.trial_number == 5
    tuner.tell(proposal.trial_number, concave(proposal.beta))
    assert tuner.history()[5].state == "COMPLETE"


def test_each_ask_tell_and_fail_is_fsynced_unless_deferred_to_sync(
    open_tuner: OpenTuner, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fsyncs: list[int] = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (fsyncs.append(fd), real_fsync(fd))[1])
    now = open_tuner(tmp_path / "now")
    p = now.ask()
    assert len(fsyncs) == 2  # what opening wrote (the study), then the ask
    now.tell(p.trial_number, 1.0)
    p = now.ask()
    now.fail(p.trial_number, "standing still")
    assert len(fsyncs) == 5  # one per call, however many records each wrote
    fsyncs.clear()
    later = open_tuner(tmp_path / "later", defer_sync=True)
    fsyncs.clear()
    p = later.ask()
    later.tell(p.trial_number, 1.0)
    p = later.ask()
    assert fsyncs == []
    # Written all the same: another reader of the file sees the told trial before any fsync.
    reader = plain_optuna(later)
    assert [t.state for t in reader.trials] == [TrialState.COMPLETE, TrialState.RUNNING]
    later.sync()
    assert len(fsyncs) == 1
    later.sync()  # nothing new written: no flush
    assert len(fsyncs) == 1
    later.tell(p.trial_number, 2.0)
    later.close()  # closing makes it durable
    assert len(fsyncs) == 2


def test_the_journal_is_optuna_s_own_format(open_tuner: OpenTuner) -> None:
    """Written by the tuner's own appender, read by plain Optuna (e.g. optuna-dashboard)."""
    tuner = open_tuner(seed=1)
    betas = run_trials(tuner, 5)
    tuner.close()
    study = plain_optuna(tuner)
    assert [t.params["beta"] for t in study.trials] == betas
    assert [t.value for t in study.trials] == [concave(b) for b in betas]


def test_torn_last_line_is_cut_and_study_kept(open_tuner: OpenTuner, tmp_path: Path) -> None:
    tuner = open_tuner()
    run_trials(tuner, 6)
    before = tuner.history()
    path = tuner.journal_path
    tuner.close()

    data = path.read_bytes()
    last_start = data.rstrip(b"\n").rfind(b"\n") + 1
    last_line = data[last_start:]  # the record that finished trial 5
    keep = len(last_line) // 2
    path.write_bytes(data[: last_start + keep])  # as if killed mid-write: no trailing newline

    reopened = open_tuner()
    assert reopened.repaired.torn_bytes_removed == keep
    # The torn record was trial 5's tell, so trial 5 was still RUNNING and is failed now.
    assert reopened.repaired.running_trials_failed == [5]
    assert path.read_bytes().startswith(data[:last_start])
    history = reopened.history()
    assert history[:5] == before[:5]
    assert history[5].state == "FAIL"
    assert history[5].fail_reason == RESTART_REASON
    proposal = reopened.ask()
    assert proposal.trial_number == 6
    reopened.tell(proposal.trial_number, concave(proposal.beta))
    reopened.close()

    # The repaired file is a valid journal that Optuna (and we) can reopen cleanly.
    again = open_tuner()
    assert again.repaired.clean
    assert len(again.history()) == 7


def test_the_owner_reads_its_own_appends_from_memory_and_the_file_agrees(
    open_tuner: OpenTuner, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The owner is the journal's only writer: Optuna's reads of what it appended come from
    # memory (no reopening of the file per storage call), appends take no Optuna lock — and the
    # file, read by plain Optuna, holds exactly the study the tuner sees.
    tuner = open_tuner()
    run_trials(tuner, 3)
    reads: list[int] = []
    reader = optuna.storages.journal.JournalFileBackend
    original = reader.read_logs

    def counted(self: object, log_number_from: int) -> object:
        reads.append(log_number_from)
        return original(self, log_number_from)  # type: ignore[arg-type]

    monkeypatch.setattr(reader, "read_logs", counted)
    lock = Path(f"{tuner.journal_path}.lock")
    made: list[str] = []

    def symlink(src: object, dst: object, *args: object, **kwargs: object) -> None:
        made.append(str(dst))  # Optuna's write lock is a symlink

    monkeypatch.setattr(os, "symlink", symlink)
    run_trials(tuner, 12)
    assert reads == [], "the owner reread the file for its own records"
    assert made == []
    assert not os.path.lexists(lock)
    mine = [(r.number, r.state, r.beta, r.value) for r in tuner.history()]
    monkeypatch.undo()
    theirs = [
        (t.number, t.state.name, t.params.get("beta"), t.value)
        for t in plain_optuna(tuner).get_trials()
    ]
    assert mine == theirs
    assert len(mine) == 15


def test_stale_optuna_write_lock_is_removed(open_tuner: OpenTuner) -> None:
    tuner = open_tuner()
    run_trials(tuner, 2)
    path = tuner.journal_path
    tuner.close()
    lock = Path(f"{path}.lock")
    os.symlink(path, lock)  # what a writer killed inside Optuna's append_logs leaves behind

    t0 = time.monotonic()
    reopened = open_tuner()
    assert reopened.repaired.stale_lock_removed
    assert not os.path.lexists(lock)
    run_trials(reopened, 1)
    # Optuna itself would wait out its 30 s grace period before breaking the lock.
    assert time.monotonic() - t0 < 10.0
    assert len(reopened.history()) == 3


@pytest.mark.parametrize("where", ["middle", "last_line_with_newline", "not_a_record"])
def test_corrupt_journal_raises_clear_error(
    open_tuner: OpenTuner, tmp_path: Path, where: str
) -> None:
    tuner = open_tuner()
    run_trials(tuner, 3)
    path = tuner.journal_path
    tuner.close()
    data = path.read_bytes()
    lines = data.splitlines(keepends=True)
    if where == "middle":
        index, bad = 4, b'{"op_code": 4, "wor\x00garbage\n'
    elif where == "last_line_with_newline":
        index, bad = len(lines), b"garbage\n"
    else:
        index, bad = 2, b"[1, 2, 3]\n"
    corrupted = b"".join([*lines[:index], bad, *lines[index:]])
    path.write_bytes(corrupted)
    offset = sum(len(line) for line in lines[:index])

    for _ in range(2):  # the owner lock is released on failure: the second open fails the same way
        with pytest.raises(JournalCorruptError) as info:
            open_tuner()
        assert info.value.offset == offset
        assert info.value.line_number == index + 1
        assert str(path) in str(info.value)
        assert f"byte offset {offset}" in str(info.value)
    assert path.read_bytes() == corrupted  # never modified when refusing


# Line 10 of the journal after 3 trials is trial 1's β record (op_code 5), line 11 its result.
_UNAPPLICABLE = {
    "distribution_keyword": (10, '\\"log\\"', '\\"l-g\\"'),  # TypeError inside Optuna
    "distribution_key": (10, '\\"name\\"', '\\"nxme\\"'),  # KeyError inside Optuna
    "operation": (11, '"op_code":6', '"op_code":96'),  # Optuna's failed assertion
}


@pytest.mark.parametrize("flaw", sorted(_UNAPPLICABLE))
def test_a_record_optuna_cannot_apply_is_named_by_its_line(
    open_tuner: OpenTuner, flaw: str
) -> None:
    """A record that is valid JSON with an op_code but that Optuna cannot apply (one flipped
    byte) raised KeyError, TypeError or AssertionError out of Optuna on opening: a traceback
    that ended the station. Now it is refused as a corrupt journal, naming its line."""
    tuner = open_tuner()
    run_trials(tuner, 3)
    path = tuner.journal_path
    tuner.close()
    index, old, new = _UNAPPLICABLE[flaw]
    lines = path.read_text().splitlines(keepends=True)
    assert old in lines[index - 1]
    lines[index - 1] = lines[index - 1].replace(old, new)
    corrupted = "".join(lines)
    path.write_text(corrupted)
    with pytest.raises(JournalCorruptError, match="Optuna cannot apply it") as info:
        open_tuner()
    assert info.value.line_number == index
    assert info.value.offset == sum(len(line.encode()) for line in lines[: index - 1])
    assert path.read_text() == corrupted  # never modified when refusing


@pytest.mark.parametrize("error", [MemoryError, RecursionError])
def test_the_journal_check_lets_this_machine_s_trouble_through(
    open_tuner: OpenTuner, monkeypatch: pytest.MonkeyPatch, error: type[Exception]
) -> None:
    """Short of memory, or a recursion limit, while Optuna replays a record is not the file's
    fault: it is raised as itself, not reported as a corrupt journal to be moved aside."""
    from ground_station.tuner import journal  # noqa: PLC0415

    tuner = open_tuner()
    run_trials(tuner, 1)
    path = tuner.journal_path
    tuner.close()

    def fail(self: object, logs: object) -> None:
        raise error

    monkeypatch.setattr(journal.JournalStorageReplayResult, "apply_logs", fail)
    with pytest.raises(error):
        journal.check_journal(path)


def test_a_complete_trial_without_a_beta_is_refused_naming_the_file(
    open_tuner: OpenTuner,
) -> None:
    """Optuna applies a β record whose parameter name lost a byte; the tuner then met a complete
    trial without β and raised KeyError on opening. Now it names the file and the trial."""
    tuner = open_tuner()
    run_trials(tuner, 3)
    path = tuner.journal_path
    tuner.close()
    text = path.read_text()
    path.write_text(text.replace('"param_name":"beta"', '"param_name":"bxta"', 2))
    with pytest.raises(ValueError, match=r"trial 0 of study .* without a 'beta' parameter") as info:
        open_tuner()
    assert str(path) in str(info.value)


def test_a_failed_trial_turned_complete_is_refused_naming_the_file(
    open_tuner: OpenTuner,
) -> None:
    tuner = open_tuner()
    run_trials(tuner, 2)
    proposal = tuner.ask()
    tuner.fail(proposal.trial_number, "link gap")
    path = tuner.journal_path
    tuner.close()
    text = path.read_text()
    fail = '"state":3,"values":null'  # TrialState.FAIL, in the record that failed trial 2
    assert text.count(fail) == 1
    path.write_text(text.replace(fail, '"state":1,"values":null'))
    with pytest.raises(ValueError, match=r"trial 2 of study .* complete without one value"):
        open_tuner()


def test_a_value_whose_point_became_a_comma_is_refused_naming_the_file(
    open_tuner: OpenTuner,
) -> None:
    """One bit (0x2E → 0x2C) turns ``"values":[0.75]`` into ``"values":[0,75]``: valid JSON that
    Optuna applies, after which reading the trial's value raised RuntimeError (a two-objective
    trial) and ended the station."""
    tuner = open_tuner()
    run_trials(tuner, 3, objective=lambda b: 0.75)
    path = tuner.journal_path
    tuner.close()
    text = path.read_text()
    assert text.count('"values":[0.75]') == 3
    path.write_text(text.replace('"values":[0.75]', '"values":[0,75]', 1))
    with pytest.raises(ValueError, match=r"trial 0 of study .* one value \(it has \[0, 75\]\)"):
        open_tuner()


def test_a_journal_whose_study_name_lost_a_byte_is_refused_not_started_afresh(
    open_tuner: OpenTuner,
) -> None:
    """One flipped byte in the name of the study its first record creates made the tuner start
    a new, empty study in the same file: its trials silently ignored. Now it is refused."""
    tuner = open_tuner()
    run_trials(tuner, 3)
    path = tuner.journal_path
    name = tuner.study_name
    tuner.close()
    text = path.read_text()
    path.write_text(text.replace(f'"study_name":"{name}"', f'"study_name":"{name[:-1]}X"', 1))
    with pytest.raises(ValueError, match=rf"holds the study '{name[:-1]}X', not '{name}'"):
        open_tuner()
    assert path.read_text().count("op_code") == text.count("op_code")  # nothing appended


def test_second_tuner_on_same_study_is_refused(open_tuner: OpenTuner) -> None:
    first = open_tuner()
    with pytest.raises(StudyInUseError, match="already open"):
        open_tuner()
    first.close()
    assert open_tuner().ask().trial_number == 0


def test_reopen_with_other_bounds_is_refused(open_tuner: OpenTuner) -> None:
    tuner = open_tuner()
    run_trials(tuner, 1)
    tuner.close()
    with pytest.raises(ValueError, match=r"β bounds \[1.0, 2.5\], not \[1.0, 2.0\]"):
        open_tuner(beta_max=2.0)
    assert len(open_tuner().history()) == 1  # refusing released the study


# -- fail and validation --------------------------------------------------------------------


def test_fail_keeps_reason_across_restart(open_tuner: OpenTuner) -> None:
    tuner = open_tuner()
    run_trials(tuner, 2)
    proposal = tuner.ask()
    tuner.fail(proposal.trial_number, "link gap")
    assert tuner.pending is None
    record = tuner.history()[2]
    assert (record.state, record.value, record.fail_reason) == ("FAIL", None, "link gap")
    assert record.beta == proposal.beta
    tuner.close()
    assert open_tuner().history()[2].fail_reason == "link gap"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_tell_rejects_non_finite_objective(open_tuner: OpenTuner, bad: float) -> None:
    tuner = open_tuner()
    proposal = tuner.ask()
    with pytest.raises(ValueError, match="finite"):
        tuner.tell(proposal.trial_number, bad)
    assert tuner.pending == proposal.trial_number  # still open: it can be failed instead
    tuner.fail(proposal.trial_number, "non-finite objective")
    assert tuner.history()[0].state == "FAIL"


def test_tell_and_fail_reject_unknown_or_finished_trials(open_tuner: OpenTuner) -> None:
    tuner = open_tuner()
    proposal = tuner.ask()
    for number in (1, 99, -1):
        with pytest.raises(ValueError, match=f"unknown trial number {number}"):
            tuner.tell(number, 1.0)
        with pytest.raises(ValueError, match=f"unknown trial number {number}"):
            tuner.fail(number, "x")
    tuner.tell(proposal.trial_number, 1.0)
    with pytest.raises(ValueError, match="already finished"):
        tuner.tell(proposal.trial_number, 2.0)
    with pytest.raises(ValueError, match="already finished"):
        tuner.fail(proposal.trial_number, "late")
    with pytest.raises(ValueError, match="real number"):
        tuner.tell(proposal.trial_number, "1.0")  # type: ignore[arg-type]
    assert tuner.history()[0].value == 1.0


@pytest.mark.parametrize("bad_id", ["", "a b", "x" * 65, "a/b", "../up", "ü"])
def test_ids_are_validated(tmp_path: Path, bad_id: str) -> None:
    with pytest.raises(ValueError, match="device_id"):
        Tuner(tmp_path, bad_id, USER, PAPER)
    with pytest.raises(ValueError, match="user_id"):
        Tuner(tmp_path, DEVICE, bad_id, PAPER)
    assert list(tmp_path.iterdir()) == []


def test_unknown_sampler_names_the_allowed_ones(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"tpe, random") as info:
        Tuner(tmp_path, DEVICE, USER, PAPER, sampler="gp")
    assert "torch" in str(info.value)


def test_closed_tuner_refuses_work(open_tuner: OpenTuner) -> None:
    tuner = open_tuner()
    tuner.close()
    tuner.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        tuner.ask()


# -- logging and cost -----------------------------------------------------------------------


def test_optuna_info_is_silenced_without_touching_other_loggers(
    open_tuner: OpenTuner, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    previous = optuna.logging.get_verbosity()
    monkeypatch.setattr(logging.getLogger(), "level", logging.DEBUG)
    optuna.logging.set_verbosity(optuna.logging.INFO)
    try:
        tuner = open_tuner()
        run_trials(tuner, 3)
        assert optuna.logging.get_verbosity() == optuna.logging.WARNING
        assert logging.getLogger().level == logging.DEBUG
    finally:
        optuna.logging.set_verbosity(previous)
    assert "finished with value" not in capfd.readouterr().err


def test_step_time_smoke() -> None:
    ms = step_time_ms(10)
    assert math.isfinite(ms)
    assert ms > 0


def test_proposal_is_frozen() -> None:
    proposal = Proposal(0, 1.5)
    with pytest.raises(AttributeError):
        proposal.beta = 2.0  # type: ignore[misc]

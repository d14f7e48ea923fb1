"""Bayesian optimization of the assistance gain β (paper §II-B, docs/architecture.md#tuner).

The paper adapts the multiplicative coefficient β ∈ [1.0, 2.5] N·m·s/rad with Optuna: at the end
of each 2 s observation window the kinematic objective f = q_rom − jerk_mean is told to the
optimizer, which *maximizes* it and proposes the next β. This module is that optimizer, with
Optuna's ask/tell interface, one study per (device, user), persisted in a journal file so that a
restarted ground station continues the same study.

Choices (documented here because they change behaviour):

* Storage: ``optuna.storages.JournalStorage`` in ``study_dir/negdamp-<device>-<user>.journal``,
  Optuna's journal file format and write lock (read by ``journal.JournalFileBackend``). Every
  record is written when Optuna makes it (one ``write``, in the OS's page cache: a killed
  process loses nothing), and ask/tell/fail fsync it before they return — unless the tuner was
  opened with ``defer_sync=True``: then :meth:`Tuner.sync` does, once, which the ground station
  calls right after publishing each new β. Optuna itself fsyncs every record (about five per
  window); on this VM one fsync in ~300 takes 20–95 ms, which had put the β round trip over
  its 50 ms target in one bench run of five.
* Crash repair on open (none of it is fatal; all is reported in :class:`RepairReport`):
  a torn last line (partial record without ``\\n``, as ``kill -9`` mid-write leaves) is cut off
  before Optuna reads the file, because Optuna would append after it and break the file; trials
  left RUNNING (asked, never told) are marked FAIL with reason ``"ground station restarted"``;
  an Optuna write lock left behind by a killed writer is removed (else the next write stalls
  for Optuna's 30 s grace period). Garbage *before* the last line is not guessed at: opening
  raises :class:`JournalCorruptError` naming the file and the byte offset.
* Single owner: a :class:`Tuner` holds an exclusive ``flock`` on ``<journal>.owner`` while open,
  so a second ground station on the same study fails fast (:class:`StudyInUseError`). Holding
  it is also what makes removing a stale Optuna lock safe.
* Reproducibility: a fresh study uses the sampler seed ``seed`` itself, so two fresh tuners with
  the same seed fed the same objectives propose bit-identical β. The sampler's RNG cannot be
  persisted, so on resume the seed is derived from ``(seed, number of trials in the journal)``:
  a resumed run is reproducible given the same journal and seed, and a restart does not replay
  the start-up β sequence of the first session.
* ``ask()`` is idempotent while a trial is pending: it returns the same proposal again (e.g. to
  re-publish β after a link gap) instead of leaving an orphan RUNNING trial.
* The study records its β bounds; reopening it with different bounds is a ``ValueError`` (use a
  new user id or study directory), so one study never mixes search spaces.
* Logging: Optuna's per-trial INFO lines are silenced by lowering only the ``optuna`` logger to
  WARNING (``optuna.logging.set_verbosity``); other libraries' logging is untouched. None of the
  Optuna APIs used here emit ``ExperimentalWarning`` or deprecation warnings in optuna 5.0.0
  (only ``seed`` and ``n_startup_trials`` are passed to ``TPESampler``; several of its other
  arguments are deprecated), so nothing needs suppressing.
* The GP sampler needs torch and is not offered.
* The journal in parts (``TunerConfig.part_trials``, 1 000 by default; ``forget``, ``context`` and
  ``fixed`` only): after that many trials the study goes on in a new file beside the first,
  ``negdamp-<device>-<user>.part<k>.journal``, a study of the same name whose user attribute
  ``first_trial`` is the number, in the whole study, of its trial 0. Only the current part is
  open in Optuna; every complete trial is kept as its number, β, f and context
  (:class:`~ground_station.tuner.context.DoneTrials`), which is all these strategies read, so
  their proposals are exactly what one file gives (tests/tuner/test_parts.py) while Optuna's
  ~2 KB a trial no longer accumulates over a lab day (docs/tuner.md, "A study in parts"). On
  opening, the earlier parts are read once and closed; a part missing between two others is an
  error naming it. Trial numbers are the whole study's; :meth:`Tuner.history` reads the earlier
  parts from their files. A journal already in parts, reopened with ``paper`` or ``warm``, goes
  on in its last part, and their TPE then reads that part's trials.

Settings come from :class:`shared.config.TunerConfig` (β bounds, seed, start-up trials, strategy,
history, trust region and its anchor, warm start, fixed β); the sampler and TPE's candidates,
which only the offline evaluation varies, are keyword arguments. The journal file and its repair
are :mod:`ground_station.tuner.journal`; context selection and the trust region's anchor,
:mod:`ground_station.tuner.context`.

Strategies (``TunerConfig.strategy``; compared in docs/tuner.md by ``negdamp sim tune-eval``).
The journal (all its parts) always holds every trial; what differs is which past windows the
proposal is drawn from:

* ``paper``: the paper's optimizer, one TPE study over all history (§II-B), Optuna's random
  start-up (``n_startup_trials``, 10) first.
* ``warm``: the same, but the start-up is ``warm_start`` (by default β = 1.3, 1.2, 1.4; the
  paper's treadmill β and the bounds, 2.3, β_min, β_max, before), then TPE.
* ``forget``: warm start, then TPE over only the last ``history`` complete windows (a scratch
  in-memory study): old terrains stop pulling, and the step cost stops growing.
* ``context`` (the default): warm start, then TPE over the ``history`` complete windows whose
  gait *context* (ROM, cadence, stance fraction of their own window:
  :class:`~ground_station.station.windowing.Context`) is nearest the latest window's —
  terrain-agnostic features, no terrain classifier. A terrain seen before brings its own windows
  back. Contexts are kept in the journal (trial attribute).

  For both, the proposal is kept within ``max_step`` of an *anchor* (a trust region): by default
  (``anchor="prior"``) the best of a quadratic fitted to f's changes between consecutive
  windows of one gait, so that terrains' different levels of f cancel, as a robust Bayesian
  regression under the population's curve ``TunerConfig.prior`` (2 s windows at ±0.1 say little
  about a slope; docs/tuner.md); ``anchor="differenced"`` the same fit by least squares
  (:func:`~ground_station.tuner.context.differenced_best`); ``anchor="model"`` the β maximizing
  a quadratic least-squares fit of f(β) itself over the same windows (a change of terrain while
  β moves misleads it, docs/tuner.md); ``anchor="last"`` is the previous window's β.
* ``fixed``: β = ``fixed_beta`` every window (the paper's treadmill condition, 2.3).

Random search is ``strategy="paper", sampler="random"``. The proposal of ``forget`` and
``context`` (and ``fixed``, and every warm start) is written into the real study as a new running
trial holding that β, whose own sampler is then random and never consulted, so the journal
records exactly the β that was applied.
"""

from __future__ import annotations

import contextlib
import glob
import logging
import math
import numbers
import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Final

import msgspec
import numpy as np
import optuna
from optuna.distributions import FloatDistribution
from optuna.storages import BaseStorage, InMemoryStorage, JournalStorage
from optuna.storages.journal import JournalFileBackend
from optuna.trial import FrozenTrial, TrialState

from ground_station.station.windowing import Context
from ground_station.tuner.context import (
    CONTEXT_ATTR,
    PARAM,
    ContextIndex,
    Done,
    DoneTrials,
    differenced_best,
    model_best,
    value_of,
)
from ground_station.tuner.journal import (
    JournalCorruptError,
    JournalFile,
    RepairReport,
    StudyInUseError,
    acquire_owner,
    repair_file,
)
from shared.config import TunerAnchor, TunerConfig

__all__ = [
    "RESTART_REASON",
    "SAMPLERS",
    "STRATEGIES",
    "JournalCorruptError",
    "Proposal",
    "RepairReport",
    "StudyInUseError",
    "TrialRecord",
    "Tuner",
]

_log = logging.getLogger(__name__)

SAMPLERS: Final = ("tpe", "random")
ANCHORS: Final = tuple(a.value for a in TunerAnchor)
"""The trust region's centre: a quadratic fit of f(β), the previous β, or a quadratic fit of f's
changes between consecutive windows, by least squares or under the population's curve (see the
module docstring)."""
STRATEGIES: Final = ("paper", "warm", "forget", "context", "fixed")
PARTED: Final = ("forget", "context", "fixed")
"""The strategies whose journal is written in parts of ``part_trials`` (they choose every β
themselves, from :class:`~ground_station.tuner.context.DoneTrials`); ``paper`` and ``warm`` keep
one part: their TPE reads the study's whole history."""
SLIM_CACHE_PER_HISTORY: Final = 4
"""The slim trials cached (:meth:`Tuner._slim`) are at most this many times ``history``, then
cleared (rebuilding one ask's costs ~1 ms). Each is ~1 KB, and a drifting trust region makes new
ones every ask (~7 000 an hour at the defaults, docs/benchmarks.md "Station memory"): uncapped
they were most of the tuner's memory growth."""
RESTART_REASON: Final = "ground station restarted"
_FAIL_ATTR: Final = "fail_reason"
_ID_RE: Final = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_FINISHED: Final = (TrialState.COMPLETE, TrialState.FAIL, TrialState.PRUNED)


@dataclass(frozen=True)
class Proposal:
    """A β to apply for one observation window (paper §II-B), and the trial it belongs to."""

    trial_number: int
    beta: float


@dataclass(frozen=True)
class TrialRecord:
    """One trial of the study: β (None only if a crash came before it was drawn), f if told."""

    number: int
    beta: float | None
    value: float | None
    state: str
    fail_reason: str | None


def make_sampler(sampler: str, seed: int, n_startup_trials: int) -> optuna.samplers.BaseSampler:
    """The sampler for the β search of paper §II-B; TPE is the default
    (docs/architecture.md#tuner)."""
    if sampler == "tpe":
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=n_startup_trials)
    if sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise ValueError(
        f"unknown sampler {sampler!r}: allowed samplers are {', '.join(SAMPLERS)} "
        "(Optuna's GP sampler needs torch and is not offered)"
    )


def quiet_optuna() -> None:
    """Silence Optuna's per-trial INFO lines; only the ``optuna`` logger is changed."""
    if optuna.logging.get_verbosity() < optuna.logging.WARNING:
        optuna.logging.set_verbosity(optuna.logging.WARNING)


def _resume_seed(seed: int, n_existing_trials: int) -> int:
    """Sampler seed for a study that already holds ``n_existing_trials`` trials.

    Fresh studies use ``seed`` unchanged. A resumed study cannot restore the sampler's RNG, so
    it gets a seed derived from both numbers: deterministic for a given journal, yet not a
    replay of the first session's random start-up proposals.
    """
    if n_existing_trials == 0:
        return seed
    return int(np.random.SeedSequence([seed, n_existing_trials]).generate_state(1)[0])


def _lacks(trial: FrozenTrial) -> str | None:
    """What a complete trial this tuner wrote cannot lack, if it lacks it: its β, or exactly one
    value (two read as a multi-objective trial, whose ``value`` raises)."""
    if PARAM not in trial.params:
        return f"a {PARAM!r} parameter (it has {sorted(trial.params)})"
    if trial.values is None or len(trial.values) != 1:
        return f"one value (it has {trial.values})"
    return None


def _check_settings(
    device_id: str, user_id: str, c: TunerConfig, sampler: str, candidates: int
) -> None:
    """Every setting checked before any I/O, each error naming its setting (a TunerConfig made
    in code, e.g. by ``msgspec.structs.replace``, is not validated against its fields' bounds by
    msgspec; the bounds of β and the fixed β, checked across fields, are the config's own
    ``__post_init__``'s, which runs however it is made)."""
    for what, value in (("device_id", device_id), ("user_id", user_id)):
        if not isinstance(value, str) or not _ID_RE.fullmatch(value):
            raise ValueError(f"{what} must match {_ID_RE.pattern}, got {value!r}")
    if isinstance(c.seed, bool) or not 0 <= c.seed < 2**32:
        raise ValueError(f"seed must be an integer in [0, 2**32), got {c.seed!r}")
    if isinstance(c.n_startup_trials, bool) or c.n_startup_trials < 0:
        raise ValueError(f"n_startup_trials must be >= 0, got {c.n_startup_trials!r}")
    make_sampler(sampler, c.seed, c.n_startup_trials)  # validates the name
    if c.strategy not in STRATEGIES:
        raise ValueError(
            f"unknown tuner strategy {c.strategy!r}: allowed are {', '.join(STRATEGIES)}"
        )
    if isinstance(c.history, bool) or not isinstance(c.history, int) or c.history < 3:
        raise ValueError(f"history must be an integer >= 3, got {c.history!r}")
    if isinstance(candidates, bool) or not isinstance(candidates, int) or candidates < 1:
        raise ValueError(f"candidates must be a positive integer, got {candidates!r}")
    step = c.max_step
    if step is not None and not (math.isfinite(step) and step > 0):
        raise ValueError(f"max_step must be a positive number or None, got {step!r}")
    if c.anchor not in ANCHORS:
        raise ValueError(f"anchor must be one of {', '.join(ANCHORS)}, got {c.anchor!r}")
    warm = c.warm_start
    if not warm or not all(isinstance(b, numbers.Real) and math.isfinite(b) for b in warm):
        raise ValueError(f"warm_start must be one or more finite β, got {warm!r}")
    _check_context(c)
    _check_prior(c)


def _check_prior(c: TunerConfig) -> None:
    """The ``prior`` anchor's population curve (:class:`~shared.config.TunerPrior`)."""
    p = c.prior
    if not all(math.isfinite(x) for x in msgspec.structs.astuple(p)):
        raise ValueError(f"prior's values must be finite, got {p!r}")
    if p.curvature > 0:
        raise ValueError(f"prior.curvature must be <= 0 (f falls away from the best), got {p!r}")
    for name in ("curvature_sd", "slope_sd", "change_sd"):
        if not getattr(p, name) > 0:
            raise ValueError(f"prior.{name} must be > 0, got {getattr(p, name)!r}")


def _check_context(c: TunerConfig) -> None:
    """The ``context`` strategy's radius settings (docs/tuner.md), and the journal's parts."""
    r = c.context_radius
    if r is not None and not (math.isfinite(r) and r > 0):
        raise ValueError(f"context_radius must be a positive number or None, got {r!r}")
    n = c.min_neighbours
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"min_neighbours must be a positive integer, got {n!r}")
    if not (math.isfinite(c.wide_step) and c.wide_step > 0):
        raise ValueError(f"wide_step must be a positive number, got {c.wide_step!r}")
    part = c.part_trials
    if part is not None and (isinstance(part, bool) or not isinstance(part, int) or part < 100):
        raise ValueError(f"part_trials must be an integer >= 100 or None, got {part!r}")


class Tuner:
    """Bayesian optimization of β (paper §II-B) with Optuna's ask/tell interface.

    One study per (device, user), persisted in a journal file, resumed across restarts.

    Protocol: ``ask()`` gives the β for the next 2 s window; after the window, ``tell(number, f)``
    with the objective f = ROM − jerk term (maximized), or ``fail(number, reason)`` when the window
    was invalid (standing still, faults, link gaps: docs/architecture.md#tuner). At most one trial
    is pending at a time. On open, crash damage is repaired and described in :attr:`repaired`. Not
    reentrant across processes (see :class:`StudyInUseError`); thread-safe within one.

    Every ask/tell/fail is durable (fsynced) when it returns; with ``defer_sync=True`` its
    records are written (a killed process loses none) and made durable by the next
    :meth:`sync` or :meth:`close` — the ground station syncs right after publishing each β, so
    that no disk flush stands between a window's end and the device's new β.
    """

    repaired: RepairReport
    #: Seed actually given to the sampler: ``seed`` for a fresh study, derived on resume.
    sampler_seed: int

    def __init__(
        self,
        study_dir: Path,
        device_id: str,
        user_id: str,
        config: TunerConfig,
        *,
        sampler: str = "tpe",
        candidates: int = 24,
        defer_sync: bool = False,
    ) -> None:
        """``config``: the search (β bounds, seed, strategy, history, trust region); ``sampler``
        (``tpe`` or ``random``), ``candidates`` (TPE's expected-improvement candidates of the
        ``forget``/``context`` proposal) are what only the offline evaluation varies."""
        _check_settings(device_id, user_id, config, sampler, candidates)
        self.strategy = str(config.strategy)
        self._history = config.history
        self._candidates = candidates
        self._max_step = config.max_step
        self._radius = config.context_radius
        self._min_neighbours = config.min_neighbours
        self._wide_step = config.wide_step
        self._anchor = str(config.anchor)
        self._prior = config.prior
        # Within the bounds, as every proposal: narrower bounds need no warm start of their own.
        self._warm_start = tuple(
            min(float(config.beta_max), max(float(config.beta_min), float(b)))
            for b in config.warm_start
        )
        self._fixed_beta = float(config.fixed_beta)
        self._seed = config.seed
        self._slim_trials: dict[tuple[int, float, float], FrozenTrial] = {}
        self._n_trials = 0
        self._last_beta: float | None = None
        self._done = DoneTrials()
        self._index = ContextIndex()
        self._part_trials = config.part_trials if self.strategy in PARTED else None
        self._part = 0
        """The journal's part the study is written to now (0: :attr:`journal_path` itself)."""
        self._firsts = [0]
        """The number of each part's first trial."""
        self._closed_last_beta: float | None = None
        """The β of the last trial of the parts before the current one."""
        self._device_id = device_id
        self._user_id = user_id
        self._beta_min = float(config.beta_min)
        self._beta_max = float(config.beta_max)
        self._study_dir = Path(study_dir)
        self._lock = threading.RLock()
        self._pending: Proposal | None = None
        self._closed = False
        self._defer_sync = defer_sync

        self._study_dir.mkdir(parents=True, exist_ok=True)
        self._owner_fd = acquire_owner(self.journal_path, self.study_name)
        try:
            self._open(config.seed, config.n_startup_trials, sampler)
        except BaseException:
            if hasattr(self, "_journal"):
                self._journal.close()
            os.close(self._owner_fd)
            raise
        self._journal.sync()  # what opening repaired

    # -- opening and repair ------------------------------------------------------------------

    def _open(self, seed: int, n_startup_trials: int, sampler: str) -> None:
        last = 0
        while self._part_path(last + 1).exists():
            last += 1
        later = sorted(
            int(m.group(1))
            for p in self._study_dir.glob(f"{glob.escape(self.study_name)}.part*.journal")
            if (m := re.fullmatch(rf"{re.escape(self.study_name)}\.part(\d+)\.journal", p.name))
            and int(m.group(1)) > last
        )
        if later:
            raise ValueError(
                f"study {self.study_name} has part {later[0]} of its journal "
                f"({self._part_path(later[0])}) but not part {last + 1}: "
                "a part is missing, and its trials would be lost"
            )
        for part in range(last):
            self._read_closed_part(part)
        self._part = last
        path = self._part_path(last)
        # We own the study (flock), so a leftover Optuna write lock is from a dead writer.
        torn, stale_lock = repair_file(path)
        quiet_optuna()
        self._journal = JournalFile(str(path))
        self._storage: BaseStorage = JournalStorage(self._journal)
        try:
            existing_id: int | None = self._storage.get_study_id_from_name(self.study_name)
        except KeyError:
            existing_id = None
            others = [st.study_name for st in self._storage.get_all_studies()]
            if others:  # one flipped byte in the name would start an empty study beside them
                raise ValueError(
                    f"{path} holds the study {', '.join(map(repr, others))}, not "
                    f"{self.study_name!r}: damaged, or another study's journal under this name"
                ) from None
        n_existing = self._offset + (
            0
            if existing_id is None
            else len(self._storage.get_all_trials(existing_id, deepcopy=False))
        )
        self.sampler_seed = _resume_seed(seed, n_existing)
        # forget/context/fixed choose every β themselves (_create_running): the study's own
        # sampler is never consulted, and a random one costs nothing (TPE would scan the history).
        own = sampler if self.strategy in ("paper", "warm") else "random"
        startup = len(self._warm_start) if self.strategy == "warm" else n_startup_trials
        study_sampler = make_sampler(own, self.sampler_seed, startup)
        if existing_id is None:
            self._study = optuna.create_study(
                storage=self._storage,
                sampler=study_sampler,
                study_name=self.study_name,
                direction="maximize",
            )
        else:
            # load_study, not create_study(load_if_exists=True): the latter appends a
            # create-study record (and takes the write lock) on every reopen.
            self._study = optuna.load_study(
                study_name=self.study_name, storage=self._storage, sampler=study_sampler
            )
        self._study_id = self._storage.get_study_id_from_name(self.study_name)
        self._check_study_attrs()
        if existing_id is not None:
            self._check_first(self._part, self._study.user_attrs)

        running = [t.number for t in self._study.get_trials(states=(TrialState.RUNNING,))]
        for number in running:
            self._finish_failed(number, RESTART_REASON)
        self._reload()
        self.repaired = RepairReport(torn, [self._offset + n for n in running], stale_lock)
        if not self.repaired.clean:
            _log.warning("repaired tuner journal %s: %s", path, self.repaired)

    def _reload(self) -> None:
        """What each step reads, from the study's current part (the earlier parts were read on
        opening): the number of trials, the latest one's β and the complete trials in number
        order. Kept up to date by ask and tell from then on, because Optuna's ``get_trials``
        copies the list of every trial at each call (docs/benchmarks.md, "The tuner over a long
        day")."""
        trials = self._study.get_trials(deepcopy=False)
        first = self._offset
        self._n_trials = first + len(trials)
        self._done.truncate(first)
        last = self._take_part(trials, self._part)
        self._last_beta = last if trials else self._closed_last_beta

    def _take_part(self, trials: list[FrozenTrial], part: int) -> float | None:
        """Part ``part``'s trials (its trial 0 is number ``_firsts[part]`` of the study): the
        complete ones into the complete trials; the last one's β (None without trials, or before
        its β was drawn).
        A complete trial without a β or a value is refused, naming the file: Optuna applied the
        records, but they are not what this tuner wrote (flipped bytes in the parameter's name,
        a failed trial's state turned to complete)."""
        first = self._firsts[part]
        for t in trials:
            if t.state == TrialState.COMPLETE:
                if lacks := _lacks(t):
                    raise ValueError(
                        f"{self._part_path(part)}: trial {first + t.number} of study "
                        f"{self.study_name} is complete without {lacks}: the journal is damaged "
                        "or not a negdamp study's"
                    )
                self._remember_done(first + t.number, t)
        last = trials[-1].params.get(PARAM) if trials else None
        return None if last is None else float(last)

    def _remember_done(self, number: int, trial: FrozenTrial) -> None:
        """A complete trial (``number`` in the whole study), into the complete trials."""
        self._done.append(
            number, float(trial.params[PARAM]), value_of(trial), trial.user_attrs.get(CONTEXT_ATTR)
        )

    # -- the journal in parts ----------------------------------------------------------------

    @property
    def _offset(self) -> int:
        """The number, in the whole study, of the current part's first trial."""
        return self._firsts[self._part]

    def _part_path(self, part: int) -> Path:
        if part == 0:
            return self.journal_path
        return self._study_dir / f"{self.study_name}.part{part}.journal"

    @property
    def journal_paths(self) -> list[Path]:
        """Every part of the study's journal in order: :attr:`journal_path` first, then one file
        per ``part_trials`` trials (docs/tuner.md, "A study in parts")."""
        return [self._part_path(k) for k in range(self._part + 1)]

    def _part_trials_of(self, part: int) -> list[FrozenTrial]:
        """The trials of an earlier part, read from its file (nothing of it is kept open)."""
        path = self._part_path(part)
        storage = JournalStorage(JournalFileBackend(str(path)))
        try:
            study_id = storage.get_study_id_from_name(self.study_name)
        except KeyError:
            raise ValueError(
                f"{path}, part {part} of study {self.study_name}, holds no such study; "
                "it is not this study's journal"
            ) from None
        attrs = storage.get_study_user_attrs(study_id)
        self._check_first(part, attrs)
        self._check_bounds(attrs, path)
        return storage.get_all_trials(study_id, deepcopy=False)

    def _check_first(self, part: int, attrs: dict[str, object]) -> None:
        """A part after the first names the number of its first trial: it must follow on from
        the parts before it (none missing, none from another study)."""
        first = self._firsts[part]
        if part and attrs.get("first_trial") != first:
            raise ValueError(
                f"{self._part_path(part)}, part {part} of study {self.study_name}, starts at "
                f"trial {attrs.get('first_trial')}, but the parts before it hold {first} trials"
            )

    def _read_closed_part(self, part: int) -> None:
        """An earlier part, on opening: its complete trials into :attr:`_done`, its count."""
        repair_file(self._part_path(part))  # a torn tail is cut; garbage before it is an error
        trials = self._part_trials_of(part)
        first = self._firsts[part]
        last = self._take_part(trials, part)
        if trials:
            self._closed_last_beta = last
        self._firsts.append(first + len(trials))

    def _roll(self) -> None:
        """Go on in a new part of the journal: the current part's file is closed, and Optuna's
        trial objects of it let go; the strategies keep reading every complete trial from
        :class:`~ground_station.tuner.context.DoneTrials`. If the new part cannot be started
        (a full disk), the study goes on in the current one, and no other part is tried."""
        part = self._part + 1
        path = self._part_path(part)
        journal: JournalFile | None = None
        try:
            journal = JournalFile(str(path))
            storage = JournalStorage(journal)
            study = optuna.create_study(
                storage=storage,
                sampler=make_sampler("random", self.sampler_seed, 0),
                study_name=self.study_name,
                direction="maximize",
            )
            self._write_identity(study, self._n_trials)
            journal.sync()
        except (OSError, optuna.exceptions.OptunaError) as exc:
            if journal is not None:
                with contextlib.suppress(OSError):
                    journal.close()
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)
            self._part_trials = None
            _log.warning(
                "could not start part %d of study %s (%s): going on in part %d",
                part,
                self.study_name,
                exc,
                self._part,
            )
            return
        old = self._journal
        self._journal, self._storage, self._study = journal, storage, study
        self._study_id = storage.get_study_id_from_name(self.study_name)
        self._firsts.append(self._n_trials)
        self._part = part
        self._closed_last_beta = self._last_beta
        old.close()

    def _check_study_attrs(self) -> None:
        if self._study.direction != optuna.study.StudyDirection.MAXIMIZE:
            raise ValueError(f"study {self.study_name} in {self.journal_path} is not maximizing")
        attrs = self._study.user_attrs
        if "beta_min" not in attrs:
            self._write_identity(self._study, self._offset if self._part else None)
        else:
            self._check_bounds(attrs, self._part_path(self._part))

    def _write_identity(self, study: optuna.Study, first_trial: int | None) -> None:
        """A new study's (or part's) attributes: whose it is, its β bounds, and for a part after
        the first the number of its first trial."""
        study.set_user_attr("device_id", self._device_id)
        study.set_user_attr("user_id", self._user_id)
        study.set_user_attr("beta_min", self._beta_min)
        study.set_user_attr("beta_max", self._beta_max)
        if first_trial is not None:
            study.set_user_attr("first_trial", first_trial)

    def _check_bounds(self, attrs: dict[str, Any], path: Path) -> None:
        """One study never mixes search spaces: the bounds it (this part of it) was made with."""
        if (attrs.get("beta_min"), attrs.get("beta_max")) != (self._beta_min, self._beta_max):
            raise ValueError(
                f"study {self.study_name} in {path} was created with β bounds "
                f"[{attrs.get('beta_min')}, {attrs.get('beta_max')}], not "
                f"[{self._beta_min}, {self._beta_max}]; use a new user id or study directory"
            )

    # -- identity ---------------------------------------------------------------------------

    @property
    def study_name(self) -> str:
        """``negdamp-<device_id>-<user_id>``: one study per device and user."""
        return f"negdamp-{self._device_id}-{self._user_id}"

    @property
    def journal_path(self) -> Path:
        """The Optuna journal file holding the study (its first part: :attr:`journal_paths`)."""
        return self._study_dir / f"{self.study_name}.journal"

    @property
    def beta_bounds(self) -> tuple[float, float]:
        """The search interval for β in N·m·s/rad (paper §II-B: [1.0, 2.5])."""
        return (self._beta_min, self._beta_max)

    # -- ask / tell -------------------------------------------------------------------------

    def ask(self, context: Context | None = None) -> Proposal:
        """The β to apply for the next observation window, within [beta_min, beta_max].

        ``context``: the gait features of the latest scored window (``context`` strategy; the
        others ignore it). While a trial is pending (asked, not yet told or failed), returns
        that same proposal.
        """
        with self._lock:
            self._check_open()
            if self._pending is not None:
                return self._pending
            if self._part_trials is not None and self._n_trials - self._offset >= self._part_trials:
                self._roll()
            chosen = self._strategy_beta(context)
            if chosen is None:
                trial = self._study.ask()
                number = self._offset + trial.number
                beta = trial.suggest_float(PARAM, self._beta_min, self._beta_max)
            else:
                number, beta = self._offset + self._create_running(chosen), chosen
            self._n_trials = max(self._n_trials, number + 1)
            self._last_beta = beta
            self._pending = Proposal(number, beta)
            self._synced()
            return self._pending

    def _create_running(self, beta: float) -> int:
        """A new RUNNING trial that holds ``beta`` (the strategy's choice), in one journal
        record; its number in the current part. ``enqueue_trial`` then ``ask`` wrote three, and
        each ``ask`` scans every trial of the study for a waiting one: a step that grew with the
        day (docs/benchmarks.md, "The tuner over a long day")."""
        template = optuna.trial.create_trial(
            state=TrialState.RUNNING,
            params={PARAM: beta},
            distributions={PARAM: FloatDistribution(self._beta_min, self._beta_max)},
        )
        trial_id = self._storage.create_new_trial(self._study_id, template_trial=template)
        return self._storage.get_trial_number_from_id(trial_id)

    def sync(self) -> None:
        """Make every record written so far durable (one fsync; nothing when there is none).
        Needed only with ``defer_sync=True``; :meth:`close` does it too."""
        with self._lock:
            self._check_open()
            self._journal.sync()

    def _synced(self) -> None:
        if not self._defer_sync:
            self._journal.sync()

    def _strategy_beta(self, context: Context | None) -> float | None:
        """The strategy's β for the next trial, or None to let the study's sampler draw it."""
        if self.strategy == "fixed":
            return self._fixed_beta
        if self.strategy == "paper":
            return None
        n = self._n_trials
        done = self._done
        if len(done) < len(self._warm_start):
            # Counted in scored windows: one that failed (standing still at a session's start,
            # a link gap) is run again at its warm-start β, not replaced by a random draw.
            return self._warm_start[len(done)]
        if self.strategy == "warm":
            return None
        step = self._max_step
        chosen: list[Done]
        if self.strategy == "context" and context is not None:
            chosen = done.nearest(context, self._history, self._radius)
            if self._radius is not None and len(chosen) < self._min_neighbours:
                # Too few windows near this gait (a terrain not met yet, or a session's start):
                # a wider search, around what the near ones say or else the latest β.
                step = self._wide_step
        else:
            chosen = done.tail(self._history)
        lo, hi = self._beta_min, self._beta_max
        if step is not None:
            # The trust region: TPE searches only within max_step of the anchor, and learns
            # only from the windows inside it (their β in the region's own distribution).
            last = 0.5 * (lo + hi) if self._last_beta is None else self._last_beta
            anchor = self._anchor_beta(chosen, last)
            lo, hi = max(lo, anchor - step), min(hi, anchor + step)
            chosen = [t for t in chosen if lo <= t.beta <= hi]
        scratch = optuna.create_study(
            storage=InMemoryStorage(),
            sampler=optuna.samplers.TPESampler(
                seed=_resume_seed(self._seed, n) if n else self._seed,
                n_startup_trials=len(self._warm_start),
                n_ei_candidates=self._candidates,
            ),
            direction="maximize",
        )
        scratch.add_trials([self._slim(t, lo, hi) for t in chosen])
        t = scratch.ask()
        return float(t.suggest_float(PARAM, lo, hi))

    def _anchor_beta(self, chosen: list[Done], last: float) -> float:
        """The trust region's centre (:data:`ANCHORS`); ``last``: the previous window's β."""
        if not chosen or self._anchor == "last":
            return last
        if self._anchor in ("differenced", "prior"):
            return differenced_best(
                chosen,
                self._index,
                self._beta_min,
                self._beta_max,
                reach=self._max_step,
                prior=self._prior if self._anchor == "prior" else None,
            )
        return model_best(chosen, self._beta_min, self._beta_max)

    def _slim(self, trial: Done, lo: float, hi: float) -> FrozenTrial:
        """β (in the search interval [lo, hi]) and f only, what TPE reads; cached per interval:
        copying whole trials dominated the step."""
        key = (trial.number, lo, hi)
        slim = self._slim_trials.get(key)
        if slim is None:
            if len(self._slim_trials) >= SLIM_CACHE_PER_HISTORY * self._history:
                self._slim_trials.clear()
            slim = optuna.trial.create_trial(
                params={PARAM: trial.beta},
                distributions={PARAM: FloatDistribution(lo, hi)},
                value=trial.value,
            )
            self._slim_trials[key] = slim
        return slim

    def tell(self, trial_number: int, objective: float, context: Context | None = None) -> None:
        """Report the objective f of the window run with that trial's β (maximized, finite),
        and the gait features of that window (kept with the trial for the ``context``
        strategy)."""
        if isinstance(objective, bool) or not isinstance(objective, numbers.Real):
            raise ValueError(f"objective must be a real number, got {objective!r}")
        if not math.isfinite(objective):
            raise ValueError(
                f"objective for trial {trial_number} must be finite, got {objective!r}; "
                "use fail() for an invalid window"
            )
        with self._lock:
            self._check_open()
            trial_id = self._check_running(trial_number)
            if context is not None:
                self._storage.set_trial_user_attr(trial_id, CONTEXT_ATTR, context.values())
            self._study.tell(trial_number - self._offset, float(objective))
            self._remember_done(trial_number, self._storage.get_trial(trial_id))
            self._clear_pending(trial_number)
            self._synced()

    def fail(self, trial_number: int, reason: str) -> None:
        """Mark the trial FAIL (an invalid window, never scored); ``reason`` is kept."""
        if not isinstance(reason, str) or not reason:
            raise ValueError("fail() needs a non-empty reason")
        with self._lock:
            self._check_open()
            self._check_running(trial_number)
            self._finish_failed(trial_number - self._offset, reason)
            self._clear_pending(trial_number)
            self._synced()

    def _finish_failed(self, trial_number: int, reason: str) -> None:
        """Fail trial ``trial_number`` of the current part (its number there)."""
        trial_id = self._storage.get_trial_id_from_study_id_trial_number(
            self._study_id, trial_number
        )
        self._storage.set_trial_user_attr(trial_id, _FAIL_ATTR, reason)
        self._study.tell(trial_number, state=TrialState.FAIL)

    def _check_running(self, trial_number: int) -> int:
        """The storage's id of ``trial_number``, a trial of this study still running."""
        if isinstance(trial_number, bool) or not isinstance(trial_number, int):
            raise ValueError(f"trial number must be an int, got {trial_number!r}")
        if 0 <= trial_number < self._offset:
            raise ValueError(
                f"trial {trial_number} of study {self.study_name} is already finished "
                "(an earlier part of its journal)"
            )
        try:
            if trial_number < 0:
                raise KeyError(trial_number)
            trial_id = self._storage.get_trial_id_from_study_id_trial_number(
                self._study_id, trial_number - self._offset
            )
        except KeyError:
            raise ValueError(
                f"unknown trial number {trial_number} in study {self.study_name} "
                f"({self._n_trials} trials so far)"
            ) from None
        state = self._storage.get_trial(trial_id).state
        if state in _FINISHED:
            raise ValueError(
                f"trial {trial_number} of study {self.study_name} is already finished "
                f"({state.name})"
            )
        return trial_id

    def _clear_pending(self, trial_number: int) -> None:
        if self._pending is not None and self._pending.trial_number == trial_number:
            self._pending = None

    # -- queries ----------------------------------------------------------------------------

    def add_trials(self, trials: list[FrozenTrial]) -> None:
        """Add finished trials to the study as they are (a benchmark's history: the tuner's cost
        at a given number of trials, ground_station.bench.tuner_step)."""
        with self._lock:
            self._check_open()
            self._study.add_trials(trials)
            self._synced()
            self._reload()

    @property
    def pending(self) -> int | None:
        """The trial number asked but not yet told or failed, if any."""
        with self._lock:
            return None if self._pending is None else self._pending.trial_number

    def best(self) -> Proposal | None:
        """The complete trial with the highest objective so far (earliest on ties)."""
        with self._lock:
            self._check_open()
            top = self._done.best()
            return None if top is None else Proposal(top.number, top.beta)

    def history(self) -> list[TrialRecord]:
        """Every trial in number order: β, objective (None unless COMPLETE), state, reason.
        The journal's earlier parts are read from their files for it."""
        with self._lock:
            self._check_open()
            records = []
            for part in range(self._part):
                first = self._firsts[part]
                records += [_record(t, first) for t in self._part_trials_of(part)]
            first = self._offset
            return records + [_record(t, first) for t in self._study.get_trials(deepcopy=False)]

    @property
    def n_trials(self) -> int:
        """The study's trials so far, in every part (what :meth:`history` would list)."""
        with self._lock:
            return self._n_trials

    # -- lifetime ---------------------------------------------------------------------------

    def close(self) -> None:
        """Release the study (a pending trial stays RUNNING and is failed on the next open)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                try:
                    self._journal.close()
                finally:
                    os.close(self._owner_fd)

    def __enter__(self) -> Tuner:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"tuner for study {self.study_name} is closed")


def _record(trial: FrozenTrial, first: int) -> TrialRecord:
    """``trial`` of a part whose first trial is number ``first`` of the study."""
    beta = trial.params.get(PARAM)
    reason = trial.user_attrs.get(_FAIL_ATTR)
    return TrialRecord(
        number=first + trial.number,
        beta=None if beta is None else float(beta),
        value=value_of(trial) if trial.state == TrialState.COMPLETE else None,
        state=trial.state.name,
        fail_reason=None if reason is None else str(reason),
    )

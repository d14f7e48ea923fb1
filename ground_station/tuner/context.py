"""Which past windows a proposal is drawn from (``forget`` and ``context`` strategies of
:mod:`ground_station.tuner.tuner`; docs/tuner.md), and the trust region around their fitted best.

* Context selection: the ``history`` complete windows whose gait *context* (ROM, cadence, stance
  fraction of their own window: :class:`~ground_station.station.windowing.Context`) is nearest
  the latest window's — terrain-agnostic features, no terrain classifier (paper §II-B adapts β
  per user and terrain; the features stand in for the terrain).
* Trust region: the proposal stays within ``max_step`` of an anchor: the β maximizing a
  quadratic least-squares fit of f(β) over the chosen windows (``model``), or the
  ``differenced`` anchor, which fits the same quadratic to the *changes* of f between consecutive
  windows of one gait, so that what differs between terrains (f ≈ 0.86 on stairs up, ≈ 0.5 on
  level ground, whatever β: docs/tuner.md) cancels instead of being read as an effect of β; or,
  by default, the ``prior`` anchor: that fit as a robust Bayesian regression under a population's
  curve (:class:`~shared.config.TunerPrior`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Final

import numpy as np
from optuna.trial import FrozenTrial

from ground_station.station.windowing import Context
from shared.config import TunerPrior

PARAM: Final = "beta"
"""The study's one parameter."""
CONTEXT_ATTR: Final = "context"
"""Trial attribute holding the window's context (kept in the journal)."""
CONTEXT_SCALE: Final = (5.0, 10.0, 0.05)
"""What counts as one unit of gait difference: 5° of ROM, 10 steps/min, 0.05 stance fraction."""
SAME_GAIT: Final = 2.0
"""``differenced`` anchor: two consecutive windows whose contexts are farther apart than this (in
units of :data:`CONTEXT_SCALE`) straddle a change of terrain, and their change of f is not used.
One terrain's 2 s windows scatter by 0.8–1.5 units (mostly cadence, from two or three stance swaps
per window); stairs up lie ≈ 4 units from level ground (docs/tuner.md)."""
ROBUST_STEPS: Final = 6
"""``prior`` anchor: reweighting iterations of its robust fit."""
CAUCHY_C: Final = 2.385
"""``prior`` anchor: the Cauchy weight's scale, in SDs of a change (95 % efficiency for Gaussian
changes). Changes of f between windows of one gait have tails 2–3× their robust SD
(docs/tuner.md)."""
MIN_PAIRS: Final = 4
"""``differenced`` anchor: fewer usable pairs than this leave β where it is."""


def value_of(trial: FrozenTrial | Done) -> float:
    """The objective of a COMPLETE trial."""
    value = trial.value
    if value is None:  # only COMPLETE trials are passed here
        raise ValueError(f"trial {trial.number} has no value")
    return float(value)


def model_best(chosen: Sequence[FrozenTrial | Done], beta_min: float, beta_max: float) -> float:
    """β maximizing a quadratic least-squares fit of f(β) over ``chosen`` (within bounds)."""
    b = np.asarray([t.params[PARAM] for t in chosen])
    f = np.asarray([value_of(t) for t in chosen])
    distinct = len(np.unique(np.round(b, 3)))
    if distinct < 2:
        return float(b.mean())
    with warnings.catch_warnings():
        # Nearly equal β (clipped at a bound) make a degenerate but still least-squares fit.
        warnings.simplefilter("ignore", np.exceptions.RankWarning)
        fit = np.polynomial.Polynomial.fit(b, f, 2 if distinct >= 3 else 1)
    grid = np.linspace(beta_min, beta_max, 151)
    return float(grid[int(np.argmax(fit(grid)))])


def differenced_best(
    chosen: Sequence[FrozenTrial | Done],
    contexts: ContextIndex,
    beta_min: float,
    beta_max: float,
    reach: float | None = None,
    prior: TunerPrior | None = None,
) -> float:
    """β maximizing q(β) = a·β² + b·β fitted to f's changes between consecutive windows.

    For each pair of consecutive trials (numbers n − 1 and n) in ``chosen`` whose contexts are
    within :data:`SAME_GAIT`, f_n − f_(n−1) = q(β_n) − q(β_(n−1)) + noise: a terrain's (or the
    person's slowly drifting) level cancels, β's effect remains. Least squares over the pairs;
    a convex or flat fit puts the best at the bound its slope points to (the grid's argmax).
    ``reach``: the fit is trusted only this far beyond the β its pairs ran (a line through
    windows at 1.2–1.4 says nothing about 2.5), so the best is sought there and the anchor walks
    outward at most ``reach`` a window; None: anywhere in [beta_min, beta_max].
    With fewer than :data:`MIN_PAIRS` pairs, or β spread under 0.05, the latest β.

    ``prior``: the fit is Bayesian instead, in centred form q(β) = a·(β − β₀)² + g·(β − β₀) under
    the population's curve (:class:`~shared.config.TunerPrior`: a Gaussian prior on a and g, a
    ridge regression toward it) and robust to outlying changes (:func:`_posterior`): with no
    pairs the best is the prior's β₀, and a person's own changes of f move it only as far as they
    outweigh the population's scatter (2 s windows at ±0.1 say little about a slope: each pair's
    weight grows with its Δβ²). No pair minimum then."""
    latest = float(chosen[-1].params[PARAM])
    by_number = {t.number: t for t in chosen}
    rows: list[tuple[float, float]] = []
    changes: list[float] = []
    ran: list[float] = []
    scale = np.asarray(CONTEXT_SCALE)
    for t in chosen:
        before = by_number.get(t.number - 1)
        if before is None:
            continue
        gap = (np.asarray(contexts.context_of(t)) - contexts.context_of(before)) / scale
        if not float(np.linalg.norm(gap)) <= SAME_GAIT:  # also drops a missing (inf) context
            continue
        b0, b1 = float(before.params[PARAM]), float(t.params[PARAM])
        rows.append((b1 * b1 - b0 * b0, b1 - b0))
        changes.append(value_of(t) - value_of(before))
        ran += (b0, b1)
    if prior is None:
        spread = np.ptp([float(t.params[PARAM]) for t in chosen])
        if len(rows) < MIN_PAIRS or spread < 0.05:
            return latest
    lo, hi = beta_min, beta_max
    if reach is not None:
        ran = ran or [latest]  # no pair yet (the prior alone): around the latest β
        lo, hi = max(lo, min(ran) - reach), min(hi, max(ran) + reach)
    grid = np.linspace(lo, hi, 151)
    if prior is None:
        (a, b), *_ = np.linalg.lstsq(np.asarray(rows), np.asarray(changes), rcond=None)
        q = a * grid * grid + b * grid
    else:
        a, g = _posterior(rows, changes, prior)
        x = grid - prior.best_beta
        q = a * x * x + g * x
    return float(grid[int(np.argmax(q))])


def _posterior(
    rows: list[tuple[float, float]], changes: list[float], prior: TunerPrior
) -> tuple[float, float]:
    """Posterior mode of (a, g) of :class:`~shared.config.TunerPrior` given the pairs ``rows``
    (β_n² − β_(n−1)², β_n − β_(n−1)) and their changes of f, robust to outlying changes: the
    normal equations with the prior's precision added, reweighted as for Cauchy-distributed
    changes."""
    x = np.asarray(rows, dtype=float).reshape(-1, 2)
    y = np.asarray(changes, dtype=float)
    b0 = prior.best_beta
    # In centred form: (β_n − β₀)² − (β_(n−1) − β₀)² = (β_n² − β_(n−1)²) − 2·β₀·(β_n − β_(n−1)).
    centred = np.column_stack((x[:, 0] - 2.0 * b0 * x[:, 1], x[:, 1]))
    prior_precision = np.diag((1.0 / prior.curvature_sd**2, 1.0 / prior.slope_sd**2))
    prior_pull = np.array((prior.curvature / prior.curvature_sd**2, 0.0))
    w = np.full(y.size, 1.0 / prior.change_sd**2)
    theta = np.zeros(2)
    for _ in range(ROBUST_STEPS):
        theta = np.linalg.solve(
            (centred.T * w) @ centred + prior_precision, (centred.T * w) @ y + prior_pull
        )
        # Cauchy weights (iteratively reweighted): a change many SDs off the fit — a window
        # that straddles a change of terrain within SAME_GAIT — counts for little.
        r = (y - centred @ theta) / (CAUCHY_C * prior.change_sd)
        w = 1.0 / (prior.change_sd**2 * (1.0 + r * r))
    return float(theta[0]), float(theta[1])


def stored_context(stored: object) -> tuple[float, ...]:
    """A window's context as a trial's attribute holds it (a list of three numbers), or all
    ``inf`` (farthest from every gait) when it has none."""
    if isinstance(stored, list) and len(stored) == 3:
        return tuple(float(x) for x in stored)
    return (math.inf,) * 3


class Done:
    """A complete trial as the strategies read it: its number, β, f and its window's context
    (all ``inf`` when it has none). What :class:`DoneTrials` hands out; it reads like an Optuna
    ``FrozenTrial`` where the strategies read one (``number``, ``params``, ``value``)."""

    __slots__ = ("beta", "context", "number", "value")

    def __init__(self, number: int, beta: float, value: float, context: tuple[float, ...]) -> None:
        self.number = number
        self.beta = beta
        self.value = value
        self.context = context

    @property
    def params(self) -> dict[str, float]:
        return {PARAM: self.beta}


class DoneTrials:
    """Every complete trial of a study, in number order, as columns: number, β, f and the three
    numbers of the window's context (48 bytes a trial). The tuner keeps these instead of Optuna's
    trial objects (~2 KB each), so a study's earlier parts need not stay in memory
    (docs/tuner.md, "A study in parts")."""

    def __init__(self) -> None:
        self._n = 0
        self._numbers = np.empty(0, dtype=np.int64)
        self._values = np.empty(0)
        self._betas = np.empty(0)
        self._contexts = np.empty((0, 3))

    def __len__(self) -> int:
        return self._n

    def _grow(self, need: int) -> None:
        size = max(need, 2 * len(self._numbers), 64)
        n = self._n
        for name in ("_numbers", "_values", "_betas", "_contexts"):
            old = getattr(self, name)
            grown = np.empty((size, *old.shape[1:]), dtype=old.dtype)
            grown[:n] = old[:n]
            setattr(self, name, grown)

    def append(self, number: int, beta: float, value: float, context: list[float] | None) -> None:
        """A trial just completed (or read from the journal); ``context`` as stored with it.
        In number order: a number below the last one is put in its place."""
        n = self._n
        if n + 1 > len(self._numbers):
            self._grow(n + 1)
        at = n
        if n and number < self._numbers[n - 1]:
            at = int(np.searchsorted(self._numbers[:n], number))
            for col in (self._numbers, self._values, self._betas, self._contexts):
                col[at + 1 : n + 1] = col[at:n].copy()
        self._numbers[at] = number
        self._values[at] = value
        self._betas[at] = beta
        self._contexts[at] = stored_context(context)
        self._n = n + 1

    def truncate(self, below: int) -> None:
        """Forget the trials numbered ``below`` or more (the study's current part, read again)."""
        self._n = int(np.searchsorted(self._numbers[: self._n], below))

    def _done(self, i: int) -> Done:
        return Done(
            int(self._numbers[i]),
            float(self._betas[i]),
            float(self._values[i]),
            tuple(float(x) for x in self._contexts[i]),
        )

    def __getitem__(self, i: int) -> Done:
        if not -self._n <= i < self._n:
            raise IndexError(i)
        return self._done(i % self._n)

    def tail(self, k: int) -> list[Done]:
        """The latest ``k`` (fewer if there are fewer)."""
        return [self._done(i) for i in range(max(0, self._n - k), self._n)]

    def best(self) -> Done | None:
        """The highest f, the earliest among equals; None when there is none."""
        if not self._n:
            return None
        return self._done(int(np.argmax(self._values[: self._n])))

    def nearest(self, context: Context, history: int, radius: float | None = None) -> list[Done]:
        """The ``history`` trials whose own window's context is nearest ``context`` (Euclidean in
        units of :data:`CONTEXT_SCALE`; ties to the more recent), in number order; only those
        within ``radius`` when one is given; trials without a context count as farthest."""
        rows = self._contexts[: self._n]
        d = np.linalg.norm(
            (rows - np.asarray(context.values())) / np.asarray(CONTEXT_SCALE), axis=1
        )
        # Nearest first, the most recent among equals (lexsort's last key is the primary one);
        # sorted only among the candidates as near as the history-th nearest (ties included), so
        # a step does not sort a day's worth of rows (docs/benchmarks.md, "The tuner over a long
        # day").
        if len(d) > history:
            kth = np.partition(d, history - 1)[history - 1]
            candidates = np.flatnonzero(d <= kth) if not np.isnan(kth) else np.arange(len(d))
        else:
            candidates = np.arange(len(d))
        order = candidates[np.lexsort((-candidates, d[candidates]))][:history]
        if radius is not None:
            order = order[d[order] <= radius]
        return [self._done(int(i)) for i in sorted(order)]


class ContextIndex:
    """The contexts of the trials the anchors compare: a :class:`Done` carries its own; an Optuna
    trial's is read from its attribute once."""

    def __init__(self) -> None:
        self._contexts: dict[int, tuple[float, ...]] = {}

    def context_of(self, t: FrozenTrial | Done) -> tuple[float, ...]:
        """The context of a complete trial's window (all ``inf`` when it has none)."""
        if isinstance(t, Done):
            return t.context
        c = self._contexts.get(t.number)
        if c is None:
            c = self._contexts[t.number] = stored_context(t.user_attrs.get(CONTEXT_ATTR))
        return c

"""The offline simulator (unpaced): the paper's treadmill protocol, the multi-terrain course, and
the β sweep of the tuner's objective. Same controller code as the live device; the simulated
human and motor of :mod:`device.sim`.
"""

from __future__ import annotations

import math
import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TypeVar

import msgspec
import numpy as np

from device.sim.energetics import calorimetry
from device.sim.person import draw_person_params
from device.sim.runner import RunLog, simulate
from ground_station.analysis import bouts, metrics
from ground_station.analysis.terrain import TerrainBout, TerrainSummary, terrain_summaries
from ground_station.station import features
from shared.config import (
    PAPER_MEAN_HEIGHT_M,
    PAPER_MEAN_MASS_KG,
    CourseConfig,
    Segment,
    SubjectConfig,
    Terrain,
    TunerConfig,
)

# Paper §II-C: five healthy subjects, height 1.73 ± 0.10 m, weight 65.8 ± 6.4 kg (mean, sd).
PAPER_HEIGHT_M = (PAPER_MEAN_HEIGHT_M, 0.10)
PAPER_MASS_KG = (PAPER_MEAN_MASS_KG, 6.4)
PAPER_TREADMILL_SPEED_M_S = 1.1
PAPER_BETA_TREADMILL = 2.3
REST_S = 120.0
"""Resting metabolic rate is measured over the 2 min before each trial (§II-E)."""
REST_WINDOW_S = (30.0, REST_S)
"""The part of the rest that is averaged (the first 30 s: the subject settles on the treadmill)."""
METABOLIC_LAST_S = 120.0
"""Exercise metabolic rate: the last 2 min of each 5 min trial (§II-E)."""
VO2_TAU_S = 30.0
"""Time constant of the simulated gas exchange (:func:`device.sim.energetics.calorimetry`)."""
KINEMATICS_SETTLE_S = 30.0
"""Kinematics and torque skip the first 30 s of walking (the person learns the device)."""
PERSON_STREAM = 15
"""The second key of the traits' random stream (issue #15's person): ``default_rng([seed, 15])``."""
FAMILIARIZATION_S = 600.0
"""Paper §II-C: 10 min of walking with the device before the treadmill tests."""
MIN_TREADMILL_WALK_S = METABOLIC_LAST_S + 3.0 * VO2_TAU_S
"""The shortest walk whose last 2 min are in steady state: VO₂ is 95 % of the way (3 time
constants) before the metabolic window opens. Shorter, the window averages the on-kinetics, or
the rest itself (a 1 min walk gave 47 W of net metabolic cost instead of 171 W)."""

T = TypeVar("T")
R = TypeVar("R")


def draw_subjects(n: int, seed: int) -> list[SubjectConfig]:
    """``n`` simulated subjects with the paper's anthropometrics (normal, seeded, clipped to ±2 sd)
    and each their own neuromuscular traits from published ranges
    (:func:`device.sim.person.draw_person_params`, docs/simulator.md: swing impedance, delays,
    acceptance of the help per terrain, learning, guarding).

    Heights and masses come from ``default_rng(seed)`` in the same sequence as before the person's
    traits were drawn (each subject still consumes its four former trait numbers), so a seed gives
    the same people in size; the traits come from ``default_rng([seed, 15])``.
    """
    rng = np.random.default_rng(seed)
    traits = np.random.default_rng([seed, PERSON_STREAM])
    out = []
    for i in range(n):
        h = float(np.clip(rng.normal(*PAPER_HEIGHT_M), 1.53, 1.93))
        m = float(np.clip(rng.normal(*PAPER_MASS_KG), 53.0, 78.6))
        rng.uniform(0.9, 1.1, size=3)  # the former impedance and delay traits: sizes stay put
        rng.uniform(0.65, 0.85)  # the former adaptation
        out.append(
            SubjectConfig(
                subject_id=f"S{i + 1}",
                height_m=round(h, 3),
                mass_kg=round(m, 2),
                **draw_person_params(traits, h, m),
            )
        )
    return out


def treadmill_course(
    walk_s: float, speed_m_s: float = PAPER_TREADMILL_SPEED_M_S, familiarize_s: float = 0.0
) -> CourseConfig:
    """``familiarize_s`` of level walking (with the device: the paper's 10 min familiarization),
    2 min standing rest, then ``walk_s`` of level walking (paper §II-C treadmill trial)."""
    first = [Segment(terrain=Terrain.LEVEL, duration_s=familiarize_s, speed_m_s=speed_m_s)]
    return CourseConfig(
        name="treadmill",
        segments=(first if familiarize_s > 0 else [])
        + [
            Segment(terrain=Terrain.STANDING, duration_s=REST_S),
            Segment(terrain=Terrain.LEVEL, duration_s=walk_s, speed_m_s=speed_m_s),
        ],
    )


def run_parallel(
    fn: Callable[[T], R], items: Sequence[T], jobs: int, on_done: Callable[[], None] | None
) -> list[R]:
    """Map ``fn`` over ``items`` in ``jobs`` processes (in order); ``on_done`` after each."""
    if jobs <= 1 or len(items) <= 1:
        out = []
        for it in items:
            out.append(fn(it))
            if on_done:
                on_done()
        return out
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = [pool.submit(fn, it) for it in items]
        for f in futures:
            f.result()
            if on_done:
                on_done()
        return [f.result() for f in futures]


# --- treadmill protocol -------------------------------------------------------------------------


class ConditionResult(msgspec.Struct, frozen=True, kw_only=True):
    """One subject, one condition (no-exo or exo) of the treadmill protocol."""

    condition: str
    bout: bouts.BoutMetrics
    metabolic_net_w: float
    """Weir equation on simulated calorimetry, last 2 min minus rest (§II-E)."""
    metabolic_gross_w_kg: float


class SubjectResult(msgspec.Struct, frozen=True, kw_only=True):
    subject: SubjectConfig
    noexo: ConditionResult
    exo: ConditionResult
    mc_change_pct: float
    peak_torque_nm_kg: float
    cadence_ratio: float
    negative_power_pct: float


class TreadmillResult(msgspec.Struct, frozen=True, kw_only=True):
    beta: float
    walk_s: float
    seed: int
    subjects: list[SubjectResult]
    mean_mc_change_pct: float
    sd_mc_change_pct: float | None
    """None with one subject (no SD)."""


def _treadmill_condition(
    args: tuple[SubjectConfig, bool, float, float, int, str | None],
) -> ConditionResult:
    subject, worn, beta, walk_s, seed, calorimetry_dir = args
    # Paper §II-C: participants walked 10 min with the device before the tests.
    familiarize_s = FAMILIARIZATION_S if worn else 0.0
    course = treadmill_course(walk_s, familiarize_s=familiarize_s)
    log = simulate(subject, course, beta=beta, worn=worn, seed=seed)
    out = Path(calorimetry_dir) if calorimetry_dir else None
    return condition_metrics(log, "exo" if worn else "noexo", seed, out, offset_s=familiarize_s)


def condition_metrics(
    log: RunLog,
    condition: str,
    seed: int,
    calorimetry_dir: Path | None = None,
    *,
    offset_s: float = 0.0,
) -> ConditionResult:
    """Treadmill metrics from a run: kinematics and torque from the walking part after 30 s of
    settling, energetics from calorimetry (rest = the standing 2 min); the protocol starts
    ``offset_s`` into the run (after a familiarization walk). With ``calorimetry_dir``, the
    simulated calorimetry is also written there as ``<subject>_<condition>.csv`` (the format
    ``negdamp analyze --calorimetry`` reads)."""
    fs = log.fs_hz
    a = round(offset_s * fs)
    walk_s = (log.n - a) / fs - REST_S
    if walk_s < MIN_TREADMILL_WALK_S - 1e-9:
        raise ValueError(
            f"a {walk_s:g} s walk is shorter than {MIN_TREADMILL_WALK_S:g} s: its last "
            f"{METABOLIC_LAST_S:g} s are not in metabolic steady state (§II-E)"
        )
    start = a + round((REST_S + KINEMATICS_SETTLE_S) * fs)
    t = log.t_s[start:]
    torque = log.tau_applied[start:] if log.worn else None
    bout = bouts.analyze_bout(t, log.q[start:], log.subject.mass_kg, torque)
    tb, vo2, vco2 = calorimetry(log.t_s[a:] - log.t_s[a], log.truth.metabolic_w[a:], seed=seed)
    if calorimetry_dir is not None:
        from ground_station.analysis import calorimetry as cal  # noqa: PLC0415

        cal.write(calorimetry_dir / f"{log.subject.subject_id}_{condition}.csv", tb, vo2, vco2)
    net = metrics.metabolic_cost(tb, vo2, vco2, rest=REST_WINDOW_S, last_s=METABOLIC_LAST_S)
    gross = float(np.mean(log.truth.metabolic_w[-round(METABOLIC_LAST_S * fs) :]))
    return ConditionResult(
        condition=condition,
        bout=bout,
        metabolic_net_w=net,
        metabolic_gross_w_kg=gross / log.subject.mass_kg,
    )


def treadmill(
    subjects: Sequence[SubjectConfig],
    *,
    beta: float = PAPER_BETA_TREADMILL,
    walk_s: float = 300.0,
    seed: int = 0,
    jobs: int = 2,
    on_done: Callable[[], None] | None = None,
    calorimetry_dir: Path | None = None,
) -> TreadmillResult:
    """The paper's treadmill protocol (§II-C): each subject walks ``walk_s`` at 1.1 m/s without
    the device and with it at fixed β (2.3 in the paper), after 2 min standing rest."""
    if walk_s < MIN_TREADMILL_WALK_S:
        raise ValueError(f"walk_s must be at least {MIN_TREADMILL_WALK_S:g} s, got {walk_s:g}")
    items = [
        (
            s,
            worn,
            beta,
            walk_s,
            seed * 1000 + i * 2 + int(worn),
            str(calorimetry_dir) if calorimetry_dir else None,
        )
        for i, s in enumerate(subjects)
        for worn in (False, True)
    ]
    res = run_parallel(_treadmill_condition, items, jobs, on_done)
    out = []
    for i, s in enumerate(subjects):
        noexo, exo = res[2 * i], res[2 * i + 1]
        assert exo.bout.peak_torque_nm_kg is not None
        assert exo.bout.negative_power_pct is not None
        out.append(
            SubjectResult(
                subject=s,
                noexo=noexo,
                exo=exo,
                mc_change_pct=metrics.mc_change_percent(exo.metabolic_net_w, noexo.metabolic_net_w),
                peak_torque_nm_kg=exo.bout.peak_torque_nm_kg,
                cadence_ratio=metrics.cadence_ratio(
                    exo.bout.cadence_steps_min, noexo.bout.cadence_steps_min
                ),
                negative_power_pct=exo.bout.negative_power_pct,
            )
        )
    mc = np.array([r.mc_change_pct for r in out])
    return TreadmillResult(
        beta=beta,
        walk_s=walk_s,
        seed=seed,
        subjects=out,
        mean_mc_change_pct=float(mc.mean()),
        sd_mc_change_pct=float(mc.std(ddof=1)) if mc.size > 1 else None,
    )


# --- multi-terrain course -----------------------------------------------------------------------


class CourseResult(msgspec.Struct, frozen=True, kw_only=True):
    course: str
    subject: SubjectConfig
    duration_s: float
    beta: float | None
    bouts: list[TerrainBout]
    terrains: list[TerrainSummary]


def course_metrics(log: RunLog, course_name: str, beta: float | None) -> CourseResult:
    """Per-terrain numbers of a course run (those of the paper's Figs. 7–8)."""
    per_bout, summaries = terrain_summaries(
        log.t_s, log.q, log.tau_applied, log.beta, log.truth.terrain, log.fs_hz
    )
    return CourseResult(
        course=course_name,
        subject=log.subject,
        duration_s=log.n / log.fs_hz,
        beta=beta,
        bouts=per_bout,
        terrains=summaries,
    )


# --- β sweep ------------------------------------------------------------------------------------

DEFAULT_SWEEP_BETAS: tuple[float, ...] = (1.0, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5)
"""Seven fixed β spanning the controller's [β_min, β_max] (the device clamps to it, §II-A)."""
SWEEP_SETTLE_S = 60.0
"""Walking before each β's first scored window: the simulated person learns the device's torque
over about 20 strides (≈ 23 s, docs/simulator.md), so a point measures the learned response."""
INTERIOR_MARGIN = 0.15
"""A best β at least this far (N·m·s/rad) from both bounds of the sweep is interior (issue #15)."""
MIN_SWEEP_WINDOWS = 2
"""Per subject, terrain and β: one window has no SD."""
MIN_SWEEP_BETAS = 3
"""A quadratic needs three distinct β."""
POOLED = "all"
"""The ``subject`` of the pooled view (every subject's windows together)."""


class SweepPoint(msgspec.Struct, frozen=True, kw_only=True):
    subject: str
    """The subject's id, or :data:`POOLED`."""
    terrain: str
    beta: float
    windows: int
    rom_rad_mean: float
    jerk_mean: float
    objective_mean: float
    objective_sd: float
    """SD of one window's objective at this β."""


class SweepBest(msgspec.Struct, frozen=True, kw_only=True):
    """One subject's (or the pool's) f(β) on one terrain, summarised."""

    subject: str
    terrain: str
    best_beta: float
    """Vertex of the quadratic through the per-β means, clipped to the swept range; the better
    bound where the fit opens upward (no interior maximum)."""
    interior: bool
    """``best_beta`` at least :data:`INTERIOR_MARGIN` from both bounds."""
    f_range: float
    """Largest minus smallest per-β mean objective."""
    window_sd: float
    """SD of one 2 s window's objective at fixed β, pooled over the β."""
    resolved: bool
    """``f_range ≥ 2·window_sd``: the curve stands out of one window's noise (issue #15)."""
    coef: tuple[float, float, float]
    """The fit f ≈ a·β² + b·β + c."""


class SweepResult(msgspec.Struct, frozen=True, kw_only=True):
    subjects: list[str]
    duration_s: float
    """Scored seconds per subject, terrain and β."""
    settle_s: float
    """Walked before them (not scored)."""
    window_s: float
    betas: list[float]
    w_rom_per_rad: float
    w_jerk_s3_per_rad: float
    balanced_w_jerk_s3_per_rad: float | None
    """w_jerk that gives the two terms equal spread across this sweep (how the default was set);
    None where jerk does not vary with β."""
    points: list[SweepPoint]
    """Per subject, terrain and β."""
    best: list[SweepBest]
    """Per subject and terrain."""
    pooled: list[SweepPoint]
    """Per terrain and β, every subject's windows together (subject :data:`POOLED`)."""
    pooled_best: list[SweepBest]
    best_beta: dict[str, float]
    """Per terrain: the pooled curve's best β."""
    ordering_as_paper: bool | None
    """Pooled best β highest on stair ascent, lowest on stair descent, level in between (§III);
    None when the sweep lacks one of those three terrains (it cannot be judged)."""
    warnings: list[str]
    """What the numbers cannot carry (a curve inside one window's noise), in words."""


def _sweep_run(
    args: tuple[SubjectConfig, Terrain, float, float, int, float, float],
) -> list[tuple[float, float]]:
    subject, terrain, beta, duration_s, seed, window_s, settle_s = args
    course = CourseConfig(
        name=f"sweep-{terrain.value}",
        segments=[Segment(terrain=terrain, duration_s=duration_s + settle_s)],
    )
    log = simulate(subject, course, beta=beta, seed=seed)
    w = round(window_s * log.fs_hz)
    out = []
    for a in range(round(settle_s * log.fs_hz), log.n - w + 1, w):
        f = features.window_features(log.q[a : a + w, 0], log.q[a : a + w, 1], log.fs_hz)
        out.append((f.rom_rad, f.jerk_rad_s3))
    return out


_SweepWindows = dict[tuple[str, Terrain, float], list[tuple[float, float]]]
"""(ROM, jerk) of every window, per (subject, terrain, β)."""


def _check_sweep(
    subjects: Sequence[SubjectConfig],
    betas: Sequence[float],
    duration_s: float,
    settle_s: float,
    window_s: float,
) -> None:
    ids = [s.subject_id for s in subjects]
    if not ids or len(set(ids)) != len(ids) or POOLED in ids:
        raise ValueError(f"a sweep needs subjects with distinct ids (not {POOLED!r}), got {ids}")
    if len(set(betas)) < MIN_SWEEP_BETAS:
        raise ValueError(f"a quadratic fit needs {MIN_SWEEP_BETAS} distinct β, got {list(betas)}")
    if not duration_s >= MIN_SWEEP_WINDOWS * window_s:
        raise ValueError(
            f"{duration_s} s per point holds fewer than {MIN_SWEEP_WINDOWS} windows of {window_s} s"
        )
    if not settle_s >= 0.0:
        raise ValueError(f"settle_s must be ≥ 0, got {settle_s}")


def sweep(
    subjects: Sequence[SubjectConfig],
    *,
    betas: Sequence[float] = DEFAULT_SWEEP_BETAS,
    terrains: Sequence[Terrain] = (Terrain.LEVEL, Terrain.STAIR_ASCENT, Terrain.STAIR_DESCENT),
    duration_s: float = 60.0,
    settle_s: float = SWEEP_SETTLE_S,
    tuner: TunerConfig | None = None,
    seed: int = 0,
    jobs: int = 2,
    on_done: Callable[[], None] | None = None,
) -> SweepResult:
    """Objective f = w_rom·ROM − w_jerk·jerk over 2 s windows at fixed β, per subject and terrain
    (§II-B), after ``settle_s`` of walking at that β; any :class:`SubjectConfig` will do.

    Nothing here knows the answer: each point is a closed-loop simulation, scored exactly as the
    live tuner scores a window.
    """
    cfg = tuner or TunerConfig()
    betas = sorted({float(b) for b in betas})
    _check_sweep(subjects, betas, duration_s, settle_s, cfg.window_s)
    items = [
        (s, terr, b, duration_s, seed * 7919 + i, cfg.window_s, settle_s)
        for terr in terrains
        for b in betas
        for i, s in enumerate(subjects)
    ]
    res = run_parallel(_sweep_run, items, jobs, on_done)
    by_key: _SweepWindows = {}
    for (s, terr, b, *_rest), windows in zip(items, res, strict=True):
        by_key[(s.subject_id, terr, b)] = windows
        by_key.setdefault((POOLED, terr, b), []).extend(windows)
    ids = [s.subject_id for s in subjects]
    points = [p for sid in ids for p in _sweep_points(by_key, sid, terrains, betas, cfg)]
    pooled = _sweep_points(by_key, POOLED, terrains, betas, cfg)
    pooled_best = _bests(pooled)
    best_beta = {b.terrain: b.best_beta for b in pooled_best}
    best = _bests(points)
    return SweepResult(
        subjects=ids,
        duration_s=duration_s,
        settle_s=settle_s,
        window_s=cfg.window_s,
        betas=betas,
        w_rom_per_rad=cfg.w_rom_per_rad,
        w_jerk_s3_per_rad=cfg.w_jerk_s3_per_rad,
        balanced_w_jerk_s3_per_rad=_balanced_w_jerk(pooled, cfg),
        points=points,
        best=best,
        pooled=pooled,
        pooled_best=pooled_best,
        best_beta=best_beta,
        ordering_as_paper=_ordered_as_paper(best_beta),
        warnings=[
            f"{b.subject} {b.terrain}: f range {b.f_range:.4f} < 2 × window SD "
            f"{b.window_sd:.4f} = {2 * b.window_sd:.4f} (the best β is inside one window's noise)"
            for b in best
            if not b.resolved
        ],
    )


def true_best_beta(
    subject: SubjectConfig,
    terrains: Sequence[Terrain],
    seed: int = 0,
    *,
    duration_s: float = 30.0,
    settle_s: float = SWEEP_SETTLE_S,
    jobs: int = 2,
    on_done: Callable[[], None] | None = None,
) -> list[SweepBest]:
    """The simulator's ground truth for ``subject``: per terrain, the best fixed β of a sweep of
    that very person (the demo shows it beside the tuned β; device and tuner never read it)."""
    return sweep(
        [subject],
        terrains=terrains,
        duration_s=duration_s,
        settle_s=settle_s,
        seed=seed,
        jobs=jobs,
        on_done=on_done,
    ).best


def _balanced_w_jerk(pooled: Sequence[SweepPoint], cfg: TunerConfig) -> float | None:
    """The jerk weight giving both terms the same spread of their per-β means (how the default
    w_jerk was set, docs/simulator.md); None where jerk does not vary with β."""
    rom_spread, jerk_spread = [], []
    for terr in dict.fromkeys(p.terrain for p in pooled):
        pts = [p for p in pooled if p.terrain == terr]
        rom_spread.append(np.std([p.rom_rad_mean for p in pts]))
        jerk_spread.append(np.std([p.jerk_mean for p in pts]))
    jerk = float(np.mean(jerk_spread))
    if not (math.isfinite(jerk) and jerk > 0.0):
        return None
    return cfg.w_rom_per_rad * float(np.mean(rom_spread)) / jerk


def _sweep_points(
    by_key: _SweepWindows,
    subject: str,
    terrains: Sequence[Terrain],
    betas: Sequence[float],
    cfg: TunerConfig,
) -> list[SweepPoint]:
    """The objective's mean ± window SD per (terrain, β) of one subject (or the pool)."""
    points = []
    for terr in terrains:
        for b in betas:
            arr = np.array(by_key[(subject, terr, b)])
            f = cfg.w_rom_per_rad * arr[:, 0] - cfg.w_jerk_s3_per_rad * arr[:, 1]
            points.append(
                SweepPoint(
                    subject=subject,
                    terrain=terr.value,
                    beta=b,
                    windows=int(arr.shape[0]),
                    rom_rad_mean=float(arr[:, 0].mean()),
                    jerk_mean=float(arr[:, 1].mean()),
                    objective_mean=float(f.mean()),
                    objective_sd=float(f.std(ddof=1)),
                )
            )
    return points


def _bests(points: Sequence[SweepPoint]) -> list[SweepBest]:
    """:func:`best_of_curve` per (subject, terrain) of ``points``, in their order."""
    keys = dict.fromkeys((p.subject, p.terrain) for p in points)
    return [best_of_curve([p for p in points if (p.subject, p.terrain) == k]) for k in keys]


def best_of_curve(points: Sequence[SweepPoint]) -> SweepBest:
    """One subject's f(β) on one terrain: the quadratic's best β on the swept range, whether it
    is interior, the curve's range and one window's SD."""
    b = np.array([p.beta for p in points])
    m = np.array([p.objective_mean for p in points])
    lo, hi = float(b.min()), float(b.max())
    coef = np.polyfit(b, m, 2)
    if coef[0] < 0.0:
        best = float(np.clip(-coef[1] / (2.0 * coef[0]), lo, hi))
    else:  # opens upward (or a line): the maximum on the range is at a bound
        best = lo if np.polyval(coef, lo) >= np.polyval(coef, hi) else hi
    dof = np.array([p.windows - 1 for p in points], dtype=float)
    var = np.array([p.objective_sd for p in points]) ** 2
    window_sd = float(np.sqrt(np.sum(dof * var) / np.sum(dof)))
    f_range = float(m.max() - m.min())
    return SweepBest(
        subject=points[0].subject,
        terrain=points[0].terrain,
        best_beta=best,
        interior=best - lo >= INTERIOR_MARGIN and hi - best >= INTERIOR_MARGIN,
        f_range=f_range,
        window_sd=window_sd,
        resolved=f_range >= 2.0 * window_sd,
        coef=(float(coef[0]), float(coef[1]), float(coef[2])),
    )


def _ordered_as_paper(best: dict[str, float]) -> bool | None:
    """Best β highest on stair ascent, lowest on stair descent, level in between (paper §III);
    None without all three terrains."""
    sa, lv, sd = (t.value for t in (Terrain.STAIR_ASCENT, Terrain.LEVEL, Terrain.STAIR_DESCENT))
    if not all(t in best for t in (sa, lv, sd)):
        return None
    return best[sa] >= best[lv] and best[lv] >= best[sd] and best[sa] > best[sd]

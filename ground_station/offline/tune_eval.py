"""Offline evaluation of tuner strategies over terrain courses (``negdamp sim tune-eval``).

Each run is the live tuning loop without the network, unpaced: the simulated person walks a
course closed loop (:func:`device.sim.runner.simulate`); every tick's measurement goes through the
live station's window code (:class:`ground_station.station.windowing.Window`: wait for the β to
show as applied, settle, collect 2 s, score f = ROM − w·jerk, paper §II-B) and the finished
window to the live station's :class:`~ground_station.tuner.tuner.Tuner` (an Optuna journal on
disk, the strategy under test); the next β reaches the controller after the link's latency and
the device's slew limit.

What a strategy is judged on (per run, then averaged):

* **regret**: per scored window, how much worse its β is than the best fixed β for that subject
  on that terrain, on the subject's own noise-free objective curve f(β) — a quadratic fitted to a
  fixed-β sweep of that subject and terrain (:func:`reference`; the ``sim sweep`` procedure).
* **time to adapt**: after each terrain change, the time until two windows in a row ran a β within
  10 % of the new terrain's best (censored at the bout's end: counted as the bout's length).
* **oscillation**: mean |Δβ| from one window to the next; and the same within a bout only
  (the one move a terrain change calls for not counted).
* **paired differences** (same subject, course and seed) against the paper's optimizer and against
  a fixed β = 2.3: mean ± standard error of the regret difference.
* **failed windows**, and the tuner's **time per step** (tell + ask, journal included).

Courses are random sequences of walking terrains, 20–45 s each, seeded; subjects are drawn with
the paper's anthropometrics (:func:`ground_station.offline.experiments.draw_subjects`), seeded.
The choice of default is made on one set of seeds and checked on another (docs/tuner.md).
"""

from __future__ import annotations

import bisect
import collections
import itertools
import math
import statistics
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Final

import msgspec
import numpy as np

from device.controller import Measurement, Output
from device.runtime import slew_beta
from device.sim.runner import simulate
from ground_station.offline import experiments
from ground_station.station.core import StationCore
from ground_station.station.windowing import Window
from ground_station.tuner.tuner import Tuner
from shared.config import (
    TERRAIN_CODES,
    CourseConfig,
    DeviceConfig,
    Segment,
    StationConfig,
    SubjectConfig,
    Terrain,
    TunerAnchor,
    TunerConfig,
    TunerStrategy,
)
from shared.protocol import BetaCommand, DeviceState, TelemetryBatch, Truth, TunerWindow

WALKING: tuple[Terrain, ...] = (
    Terrain.LEVEL,
    Terrain.TURN,
    Terrain.STAIR_ASCENT,
    Terrain.STAIR_DESCENT,
)
REFERENCE_BETAS: tuple[float, ...] = tuple(float(b) for b in np.round(np.linspace(1.0, 2.5, 7), 3))
ADAPT_TOLERANCE = 0.10
"""β within 10 % of the terrain's best counts as adapted."""
LINK_LATENCY_S = 0.02
"""Window end → the device has the next β (the live round trip's median is ~15–20 ms)."""
DEVICE_ID = "eval"


class Variant(msgspec.Struct, frozen=True, kw_only=True):
    name: str
    strategy: str
    sampler: str = "tpe"
    history: int = 24
    candidates: int = 24
    """TPE's expected-improvement candidates per proposal (more: greedier, steadier)."""
    max_step: float | None = None
    """Trust region: β moves at most this much from one window to the next."""
    anchor: str = TunerConfig().anchor
    warm_start: tuple[float, ...] = TunerConfig().warm_start
    context_radius: float | None = None
    """``context``: neighbours only within this gait distance, else a wider search."""
    min_neighbours: int = TunerConfig().min_neighbours
    wide_step: float = TunerConfig().wide_step
    fixed_beta: float = TunerConfig().fixed_beta
    description: str = ""


PAPER_WARM_START: Final = (2.3, 1.0, 2.5)
"""The start-up of ``warm`` and of the earlier defaults: the paper's treadmill β, then bounds."""

_BEFORE: Final[dict[str, Any]] = {"anchor": "model", "warm_start": PAPER_WARM_START}
"""What the default's variants before 2026-12-22 had: the quadratic anchor, the paper's start."""


def _context(name: str, description: str, **settings: Any) -> Variant:
    """A ``context`` variant: the default's history and trust region, ``settings`` replaced."""
    return Variant(
        name=name,
        strategy="context",
        history=TunerConfig().history,
        max_step=TunerConfig().max_step,
        description=description,
        **settings,
    )


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant(
            name="paper",
            strategy="paper",
            description="paper-faithful: one TPE study, all history, 10 random start-up trials",
        ),
        Variant(
            name="warm",
            strategy="warm",
            warm_start=PAPER_WARM_START,
            description="all history, start-up β = 2.3, β_min, β_max, then TPE",
        ),
        Variant(
            name="forget",
            strategy="forget",
            history=40,
            max_step=0.2,
            description="start 2.3, 1.0, 2.5; TPE over the last 40 windows, ±0.2 of their "
            "fitted best",
            **_BEFORE,
        ),
        _context(
            "context",
            "the default: start 1.3, 1.2, 1.4; TPE over the 80 windows of the nearest gait "
            "context, ±0.1 of the best of f's changes between them under the population's curve",
        ),
        _context(
            "context-noprior",
            "the default of 2026-12-22: the same without the population's curve (the plain "
            "differenced fit)",
            anchor="differenced",
        ),
        _context(
            "context-model",
            "the default before: start 2.3, 1.0, 2.5; ±0.1 of the best of a "
            "quadratic fitted to f over the 80 windows of the nearest gait context",
            **_BEFORE,
        ),
        *(
            _context(
                f"context-r{radius:g}",
                f"context-model, neighbours within {radius:g} gait units (else ±0.5 around them)",
                context_radius=radius,
                **_BEFORE,
            )
            for radius in (2.0, 3.0)
        ),
        *(
            _context(
                f"context-radius{radius:g}",
                f"the default, neighbours within {radius:g} gait units (else ±0.5 around them)",
                context_radius=radius,
            )
            for radius in (2.0, 3.0)
        ),
        _context(
            "context-diff",
            "the paper's start: 2.3, 1.0, 2.5, then ±0.1 around the best of f's changes "
            "between consecutive windows of one gait (no population curve)",
            anchor="differenced",
            warm_start=PAPER_WARM_START,
        ),
        Variant(name="random", strategy="paper", sampler="random", description="random search"),
        Variant(name="fixed", strategy="fixed", description="fixed β = 2.3 (paper's treadmill)"),
        Variant(
            name="fixed-1.1",
            strategy="fixed",
            fixed_beta=1.1,
            description="fixed β = 1.1 (near the choosing sets' best single β for everyone)",
        ),
    )
}


MIN_SEGMENT_S = 10.0
"""The shortest segment of a random course (five 2 s windows)."""


def random_course(seed: int, seconds: float) -> CourseConfig:
    """Walking terrains in random order (never the same twice in a row), 20–45 s each, ending at
    ``seconds`` exactly: the last is cut to what is left, and a remainder under
    ``MIN_SEGMENT_S`` lengthens the segment before it instead (so one segment may run 10–20 s,
    or up to 55 s, and a course is never longer than asked)."""
    if not seconds >= MIN_SEGMENT_S:
        raise ValueError(f"a random course of {seconds} s is shorter than {MIN_SEGMENT_S:g} s")
    rng = np.random.default_rng(seed)
    segs: list[Segment] = []
    total = 0.0
    prev: Terrain | None = None
    while seconds - total > 1e-9:
        left = seconds - total
        if segs and left < MIN_SEGMENT_S:
            segs[-1] = msgspec.structs.replace(segs[-1], duration_s=segs[-1].duration_s + left)
            break
        choices = [t for t in WALKING if t is not prev]
        terr = choices[int(rng.integers(len(choices)))]
        dur = min(float(np.round(rng.uniform(20.0, 45.0), 1)), left)
        segs.append(Segment(terrain=terr, duration_s=dur))
        total += dur
        prev = terr
    return CourseConfig(name=f"random-{seed}", segments=segs)


# --- the reference: each subject's objective curve per terrain ---------------------------------


class Curve(msgspec.Struct, frozen=True, kw_only=True):
    """f(β) ≈ a·β² + b·β + c on [β_min, β_max], fitted to a fixed-β sweep."""

    terrain: str
    coef: tuple[float, float, float]
    best_beta: float
    best_f: float
    betas: list[float]
    means: list[float]

    def f(self, beta: float) -> float:
        a, b, c = self.coef
        return a * beta * beta + b * beta + c

    def regret(self, beta: float) -> float:
        return self.best_f - self.f(beta)


class Reference(msgspec.Struct, frozen=True, kw_only=True):
    subject_id: str
    curves: dict[str, Curve]


def fit_curve(terrain: str, betas: Sequence[float], means: Sequence[float]) -> Curve:
    lo, hi = min(betas), max(betas)
    coef = np.polyfit(np.asarray(betas), np.asarray(means), 2)
    grid = np.linspace(lo, hi, 301)
    vals = np.polyval(coef, grid)
    i = int(np.argmax(vals))
    return Curve(
        terrain=terrain,
        coef=(float(coef[0]), float(coef[1]), float(coef[2])),
        best_beta=float(grid[i]),
        best_f=float(vals[i]),
        betas=[float(b) for b in betas],
        means=[float(m) for m in means],
    )


def reference(
    subject: SubjectConfig,
    *,
    seed: int,
    duration_s: float = 30.0,
    tuner: TunerConfig | None = None,
    jobs: int = 2,
    on_done: Callable[[], None] | None = None,
) -> Reference:
    """The subject's mean objective at fixed β on each walking terrain (the ``sim sweep``
    procedure), a quadratic through it, and its best β."""
    res = experiments.sweep(
        [subject],
        betas=REFERENCE_BETAS,
        terrains=WALKING,
        duration_s=duration_s,
        tuner=tuner,
        seed=seed,
        jobs=jobs,
        on_done=on_done,
    )
    curves = {}
    for terr in WALKING:
        pts = [p for p in res.points if p.terrain == terr.value]
        curves[terr.value] = fit_curve(
            terr.value, [p.beta for p in pts], [p.objective_mean for p in pts]
        )
    return Reference(subject_id=subject.subject_id, curves=curves)


# --- one closed-loop run ---------------------------------------------------------------------


class WindowRecord(msgspec.Struct, frozen=True, kw_only=True, array_like=True):
    t_start_s: float
    t_end_s: float
    beta: float
    objective: float | None
    terrain: str
    reason: str
    step_ms: float


class RunResult(msgspec.Struct, frozen=True, kw_only=True):
    variant: str
    subject_id: str
    course: str
    seed: int
    windows: list[WindowRecord]
    regret: float
    """Mean over scored windows (objective units)."""
    adapt_s: list[float]
    """Per terrain change."""
    adapt_censored: int
    oscillation: float
    oscillation_in_bout: float = 0.0
    """Mean |Δβ| between consecutive windows that start in the same bout."""
    failed: int
    step_ms_median: float
    step_ms_max: float


def _bouts(course: CourseConfig) -> list[tuple[float, float, str]]:
    out, t = [], 0.0
    for s in course.segments:
        out.append((t, t + s.duration_s, s.terrain.value))
        t += s.duration_s
    return out


class _Device:
    """The device's side of the offline loop: a β command reaches it ``latency`` ticks after it
    was sent, is accepted at once (its sequence number acknowledged in telemetry), and the applied
    β slews toward it at ``DeviceConfig.beta_slew_per_s``."""

    def __init__(self, device: DeviceConfig, latency_ticks: int) -> None:
        self.latency = latency_ticks
        self.inflight: collections.deque[tuple[int, float, int]] = collections.deque()
        self.target = self.applied = device.beta_initial
        self.seq = 0
        self.step = device.beta_slew_per_s / device.controller.loop_hz
        self.k = 0
        """The tick being simulated."""

    def send(self, beta: float, seq: int, at_tick: int) -> None:
        self.inflight.append((at_tick + self.latency, beta, seq))

    def beta_at(self, k: int) -> float:
        self.k = k
        while self.inflight and self.inflight[0][0] <= k:
            _, self.target, self.seq = self.inflight.popleft()
        self.applied = slew_beta(self.applied, self.target, self.step)
        return self.applied


_ASSISTING = int(DeviceState.ASSISTING)

Row = tuple[int, float, Measurement, Output, int, int]
"""One tick as the device would report it: (tick, t, measurement, output, β command seq,
terrain code)."""


def _batch(seq: int, rows: list[Row]) -> TelemetryBatch:
    """Ticks as the device would report them: the station's core reads the kinematics, β and its
    acknowledgement, state and fault, flags, and the terrain (the only ground truth it reads)."""
    ks, t, ms, outs, cmd_seq, terrain = zip(*rows, strict=True)
    q_l, q_r, dq_l, dq_r, _, tau_a_l, tau_a_r = zip(*ms, strict=True)
    tau_l, tau_r, dqf_l, dqf_r, stance, beta, flags, fault = zip(*outs, strict=True)
    n = len(rows)
    zeros, no = [0.0] * n, [False] * n
    return TelemetryBatch(
        seq=seq, t_mono_s=t[-1], device_id=DEVICE_ID, tick0=ks[0], t_s=list(t),
        q_left=list(q_l), q_right=list(q_r), dq_raw_left=list(dq_l), dq_raw_right=list(dq_r),
        dq_filt_left=list(dqf_l), dq_filt_right=list(dqf_r), stance=list(stance),
        tau_cmd_left=list(tau_l), tau_cmd_right=list(tau_r), tau_applied_left=list(tau_a_l),
        tau_applied_right=list(tau_a_r), beta=list(beta), beta_cmd_seq=list(cmd_seq),
        flags=list(flags), fault=list(fault), state=[_ASSISTING] * n,
        truth=Truth(terrain=list(terrain), phase_left=zeros, phase_right=zeros,
                    heel_strike_left=no, heel_strike_right=no, human_power_left_w=zeros,
                    human_power_right_w=zeros, metabolic_w=zeros),
    )  # fmt: skip


class _Run:
    """One run's station side: the live station's core (no Zenoh, unpaced), fed the device's
    telemetry batches, its β commands handed to the :class:`_Device`, its windows kept as
    :class:`WindowRecord`."""

    def __init__(
        self, variant: Variant, subject_id: str, course: CourseConfig, seed: int, cfg: TunerConfig
    ) -> None:
        self.device = DeviceConfig()
        self.fs = self.device.controller.loop_hz
        self.dt = 1.0 / self.fs
        self.dev = _Device(self.device, round(LINK_LATENCY_S * self.fs))
        # A β decided at a window's last sample reaches the device LINK_LATENCY_S later; batches
        # no longer than that are handed over before any tick that command could reach.
        self.batch_size = max(1, min(self.device.telemetry_batch, self.dev.latency))
        self.rows: list[Row] = []
        self.batches = 0
        bouts = _bouts(course)
        self.codes = [TERRAIN_CODES.index(Terrain(b[2])) for b in bouts]
        self.ends = [b[1] for b in bouts]
        self.records: list[WindowRecord] = []
        self.tmp = tempfile.TemporaryDirectory(prefix="negdamp-eval-", dir=_fast_tmp())
        self.core = StationCore(
            msgspec.structs.replace(StationConfig(), tuner=cfg),
            self,
            study_dir=Path(self.tmp.name),
            clock=lambda: self.dev.k * self.dt,
            keep_telemetry=False,
            open_tuner=self._tuner(variant, f"{variant.name}-{subject_id}-{seed}", seed, cfg),
        )

    def _tuner(
        self, variant: Variant, user: str, seed: int, cfg: TunerConfig
    ) -> Callable[[str], Tuner]:
        search = msgspec.structs.replace(
            cfg,
            seed=seed,
            strategy=TunerStrategy(variant.strategy),
            history=variant.history,
            max_step=variant.max_step,
            context_radius=variant.context_radius,
            min_neighbours=variant.min_neighbours,
            wide_step=variant.wide_step,
            anchor=TunerAnchor(variant.anchor),
            warm_start=variant.warm_start,
            fixed_beta=variant.fixed_beta,
        )
        return lambda device_id: Tuner(
            Path(self.tmp.name),
            device_id,
            user,
            search,
            sampler=variant.sampler,
            candidates=variant.candidates,
        )

    def terrain_at(self, t: float) -> int:
        return self.codes[min(len(self.codes) - 1, bisect.bisect_right(self.ends, t))]

    # The core's outbox.
    def beta(self, device_id: str, cmd: BetaCommand, after_s: float | None) -> None:
        self.dev.send(
            cmd.beta, cmd.seq, self.dev.k if after_s is None else round(after_s * self.fs)
        )

    def window(self, rec: TunerWindow, w: Window) -> None:
        t_end = w.t[-1] if w.t else self.dev.k * self.dt
        code = self.terrain_at(t_end) if rec.terrain is None else rec.terrain
        self.records.append(
            WindowRecord(
                t_start_s=rec.t_start_s,
                t_end_s=t_end,
                beta=rec.beta,
                objective=rec.objective,
                terrain=TERRAIN_CODES[code].value,
                reason=rec.reason,
                step_ms=self.core.tracks[DEVICE_ID].tuner_ms[-1],
            )
        )

    # The simulator's side.
    def observe(self, k: int, m: Measurement, o: Output) -> None:
        t = k * self.dt
        self.rows.append((k, t, m, o, self.dev.seq, self.terrain_at(t)))
        if len(self.rows) >= self.batch_size:
            self.flush()

    def flush(self) -> None:
        if self.rows:
            self.batches += 1
            self.core.telemetry(_batch(self.batches, self.rows))
            self.rows = []


def run_one(
    variant: Variant,
    subject: SubjectConfig,
    course: CourseConfig,
    ref: Reference,
    *,
    seed: int,
    tuner_cfg: TunerConfig | None = None,
) -> RunResult:
    """One variant on one subject and course: the live loop minus the network (see module doc)."""
    run = _Run(variant, subject.subject_id, course, seed, tuner_cfg or TunerConfig())
    try:
        run.core.device_config(DEVICE_ID, run.fs)  # the device appears: its first β goes out
        simulate(
            subject,
            course,
            beta=run.dev.beta_at,
            controller=run.device.controller,
            seed=seed,
            observe=run.observe,
        )
        run.flush()
    finally:
        run.core.close()
        run.tmp.cleanup()
    return summarize(variant.name, subject.subject_id, course, seed, run.records, ref)


def _fast_tmp() -> str | None:
    """Studies of the evaluation on tmpfs when there is one (the journal's fsyncs are free)."""
    shm = Path("/dev/shm")
    return str(shm) if shm.is_dir() else None


def summarize(
    variant: str,
    subject_id: str,
    course: CourseConfig,
    seed: int,
    records: list[WindowRecord],
    ref: Reference,
) -> RunResult:
    scored = [r for r in records if r.objective is not None and r.terrain in ref.curves]
    regret = statistics.fmean(ref.curves[r.terrain].regret(r.beta) for r in scored) if scored else 0
    adapt: list[float] = []
    censored = 0
    bouts = _bouts(course)
    for a, b, terr in bouts[1:]:
        best = ref.curves[terr].best_beta
        inside = [r for r in records if a <= r.t_start_s < b]
        ok = [abs(r.beta - best) <= ADAPT_TOLERANCE * best for r in inside]
        hit = next((i for i in range(len(ok) - 1) if ok[i] and ok[i + 1]), None)
        if hit is None:
            adapt.append(b - a)
            censored += 1
        else:
            adapt.append(inside[hit].t_start_s - a)
    betas = [r.beta for r in records]
    jumps = [abs(x - y) for x, y in itertools.pairwise(betas)]
    osc = statistics.fmean(jumps) if jumps else 0.0
    starts = [a for a, _, _ in bouts]
    same = [
        abs(x.beta - y.beta)
        for x, y in itertools.pairwise(records)
        if bisect.bisect_right(starts, x.t_start_s) == bisect.bisect_right(starts, y.t_start_s)
    ]
    steps = [r.step_ms for r in records]
    return RunResult(
        variant=variant,
        subject_id=subject_id,
        course=course.name,
        seed=seed,
        windows=records,
        regret=float(regret),
        adapt_s=adapt,
        adapt_censored=censored,
        oscillation=float(osc),
        oscillation_in_bout=statistics.fmean(same) if same else 0.0,
        failed=sum(r.objective is None for r in records),
        step_ms_median=statistics.median(steps) if steps else 0.0,
        step_ms_max=max(steps) if steps else 0.0,
    )


# --- many runs ----------------------------------------------------------------------------------


class VariantSummary(msgspec.Struct, frozen=True, kw_only=True):
    variant: str
    description: str
    runs: int
    regret_mean: float
    regret_se: float
    """Standard error over runs."""
    adapt_s_mean: float
    adapt_censored_pct: float
    oscillation_mean: float
    failed: int
    windows: int
    adapt_s_median: float = 0.0
    oscillation_in_bout_mean: float = 0.0
    step_ms_median: float
    step_ms_max: float
    regret_vs_paper_wins: int | None = None
    """Runs (same subject, course, seed) in which this variant's regret was below paper's."""
    regret_minus_paper: tuple[float, float] | None = None
    """Paired regret difference against ``paper`` (same subject, course, seed): mean, se."""
    regret_minus_fixed: tuple[float, float] | None = None
    """Paired regret difference against ``fixed`` (β = 2.3): mean, se."""


class EvalResult(msgspec.Struct, frozen=True, kw_only=True):
    subjects: list[SubjectConfig]
    subject_seed: int
    courses: list[CourseConfig]
    course_seed: int
    tuner_seed: int
    references: list[Reference]
    summaries: list[VariantSummary]
    runs: list[RunResult]


def _run_item(
    item: tuple[Variant, SubjectConfig, CourseConfig, Reference, int, TunerConfig],
) -> RunResult:
    variant, subject, course, ref, seed, cfg = item
    return run_one(variant, subject, course, ref, seed=seed, tuner_cfg=cfg)


def _ref_item(item: tuple[SubjectConfig, int, float, TunerConfig]) -> Reference:
    subject, seed, duration_s, cfg = item
    return reference(subject, seed=seed, duration_s=duration_s, tuner=cfg, jobs=1)


def evaluate(
    variants: Sequence[Variant],
    *,
    n_subjects: int,
    subject_seed: int,
    n_courses: int,
    course_seed: int,
    course_s: float,
    tuner_seed: int = 0,
    reference_s: float = 30.0,
    tuner_cfg: TunerConfig | None = None,
    references: Sequence[Reference] | None = None,
    jobs: int = 2,
    on_done: Callable[[], None] | None = None,
) -> EvalResult:
    """Every variant on every (subject, course) pair; subjects drawn with ``subject_seed``,
    courses with ``course_seed`` + i. ``references``: reuse the subjects' curves (same seeds)."""
    cfg = tuner_cfg or TunerConfig()
    subjects = experiments.draw_subjects(n_subjects, subject_seed)
    courses = [random_course(course_seed + i, course_s) for i in range(n_courses)]
    if references is None:
        refs = experiments.run_parallel(
            _ref_item,
            [(s, subject_seed * 1000 + i, reference_s, cfg) for i, s in enumerate(subjects)],
            jobs,
            on_done,
        )
    else:
        refs = list(references)
    items = [
        (v, s, c, r, tuner_seed + 31 * j + 7 * i, cfg)
        for j, c in enumerate(courses)
        for i, (s, r) in enumerate(zip(subjects, refs, strict=True))
        for v in variants
    ]
    runs = experiments.run_parallel(_run_item, items, jobs, on_done)
    return EvalResult(
        subjects=subjects,
        subject_seed=subject_seed,
        courses=courses,
        course_seed=course_seed,
        tuner_seed=tuner_seed,
        references=refs,
        summaries=summarize_variants(variants, runs),
        runs=runs,
    )


def _paired(
    rs: Sequence[RunResult], other: dict[tuple[str, str, int], float]
) -> tuple[float, float] | None:
    """Mean and standard error of this variant's regret minus ``other``'s, run by run (same
    subject, course and seed); None when a run has no partner or there are fewer than two."""
    keys = [(r.subject_id, r.course, r.seed) for r in rs]
    if len(rs) < 2 or not all(k in other for k in keys):
        return None
    d = [r.regret - other[k] for r, k in zip(rs, keys, strict=True)]
    return statistics.fmean(d), statistics.stdev(d) / math.sqrt(len(d))


def summarize_variants(
    variants: Sequence[Variant], runs: Sequence[RunResult]
) -> list[VariantSummary]:
    by: dict[str, dict[tuple[str, str, int], float]] = collections.defaultdict(dict)
    for r in runs:
        by[r.variant][(r.subject_id, r.course, r.seed)] = r.regret
    paper, fixed = by.get("paper", {}), by.get("fixed", {})
    out = []
    for v in variants:
        rs = [r for r in runs if r.variant == v.name]
        regrets = [r.regret for r in rs]
        adapt = [a for r in rs for a in r.adapt_s]
        steps = [w.step_ms for r in rs for w in r.windows]
        changes = sum(len(r.adapt_s) for r in rs)
        vs_paper = _paired(rs, paper) if v.name != "paper" else None
        wins = (
            sum(r.regret < paper[(r.subject_id, r.course, r.seed)] for r in rs)
            if vs_paper is not None
            else None
        )
        out.append(
            VariantSummary(
                variant=v.name,
                description=v.description,
                runs=len(rs),
                regret_mean=statistics.fmean(regrets),
                regret_se=(statistics.stdev(regrets) / math.sqrt(len(regrets)))
                if len(regrets) > 1
                else 0.0,
                adapt_s_mean=statistics.fmean(adapt) if adapt else 0.0,
                adapt_s_median=statistics.median(adapt) if adapt else 0.0,
                adapt_censored_pct=100.0 * sum(r.adapt_censored for r in rs) / max(1, changes),
                oscillation_mean=statistics.fmean(r.oscillation for r in rs),
                oscillation_in_bout_mean=statistics.fmean(r.oscillation_in_bout for r in rs),
                failed=sum(r.failed for r in rs),
                windows=sum(len(r.windows) for r in rs),
                step_ms_median=statistics.median(steps) if steps else 0.0,
                step_ms_max=max(steps) if steps else 0.0,
                regret_vs_paper_wins=wins,
                regret_minus_paper=vs_paper,
                regret_minus_fixed=_paired(rs, fixed) if v.name != "fixed" else None,
            )
        )
    return out

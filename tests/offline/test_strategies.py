"""Tests of the tuner strategies (ground_station.tuner.tuner: warm, forget, context, fixed) and of
the window code the live station and the offline evaluation share
(ground_station.station.windowing)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import numpy as np
import optuna
import pytest
from optuna.distributions import FloatDistribution
from optuna.trial import FrozenTrial

from device.controller import Flag
from ground_station.offline import tune_eval
from ground_station.offline.experiments import draw_subjects
from ground_station.station.windowing import Context, Feed, Window
from ground_station.tuner.context import (
    CONTEXT_ATTR,
    CONTEXT_SCALE,
    PARAM,
    SAME_GAIT,
    ContextIndex,
    differenced_best,
    model_best,
)
from ground_station.tuner.tuner import Tuner
from shared.config import (
    CourseConfig,
    Segment,
    StationConfig,
    Terrain,
    TunerAnchor,
    TunerConfig,
    TunerPrior,
    load_toml,
)
from shared.errors import ConfigError
from shared.protocol import DeviceState
from tests.tuner.config import open_tuner

DEVICE, USER = "exo-01", "S1"
LEVEL = Context(rom_deg=40.0, cadence_spm=100.0, stance_fraction=0.5)
STAIRS = Context(rom_deg=62.0, cadence_spm=80.0, stance_fraction=0.55)


@pytest.fixture
def tuners(tmp_path: Path) -> Iterator[list[Tuner]]:
    opened: list[Tuner] = []
    yield opened
    for t in opened:
        t.close()


def make(opened: list[Tuner], path: Path, **kw: object) -> Tuner:
    t = open_tuner(path, DEVICE, USER, **kw)
    opened.append(t)
    return t


def test_warm_start_is_the_configured_betas_clipped_to_the_bounds(
    tuners: list[Tuner], tmp_path: Path
) -> None:
    """The default start (1.3, 1.2, 1.4), a start given in the configuration (the paper's β and
    the bounds), and a start outside narrowed bounds, clipped to them like every proposal."""
    assert TunerConfig().warm_start == (1.3, 1.2, 1.4)
    cases = [
        ({}, [1.3, 1.2, 1.4]),
        ({"warm_start": (2.3, 1.0, 2.5)}, [2.3, 1.0, 2.5]),
        ({"warm_start": (2.3, 1.0, 2.5), "beta_min": 1.2, "beta_max": 2.0}, [2.0, 1.2, 2.0]),
    ]
    for i, (settings, want) in enumerate(cases):
        for strategy in ("warm", "forget", "context"):
            kw = {"beta_min": 1.0, "beta_max": 2.5, "warm_start": TunerConfig().warm_start}
            kw |= settings
            t = make(tuners, tmp_path / f"{strategy}{i}", strategy=strategy, **kw)
            got = []
            for _ in range(3):
                p = t.ask(LEVEL)
                got.append(p.beta)
                t.tell(p.trial_number, -abs(p.beta - 2.0), LEVEL)
            assert got == want, (strategy, settings)


def test_a_failed_window_does_not_use_up_the_warm_start(
    tuners: list[Tuner], tmp_path: Path
) -> None:
    """A session that starts standing (its first windows fail): the warm start begins once
    windows are scored, and each failed one is run again at its β, not at a random draw."""
    for strategy in ("warm", "forget", "context"):
        t = make(tuners, tmp_path / strategy, strategy=strategy, warm_start=(1.3, 1.2, 1.4))
        got = []
        for i in range(6):
            p = t.ask(LEVEL)
            got.append(p.beta)
            if i in (0, 1, 3):
                t.fail(p.trial_number, "standing")
            else:
                t.tell(p.trial_number, 0.5, LEVEL)
        assert got == [1.3, 1.3, 1.3, 1.2, 1.2, 1.4], strategy


def test_fixed_strategy_always_proposes_fixed_beta(tuners: list[Tuner], tmp_path: Path) -> None:
    t = make(tuners, tmp_path, strategy="fixed", fixed_beta=1.7)
    for _ in range(5):
        p = t.ask()
        assert p.beta == 1.7
        t.tell(p.trial_number, 0.5)
    assert [r.beta for r in t.history()] == [1.7] * 5


def test_forget_uses_only_recent_windows(tuners: list[Tuner], tmp_path: Path) -> None:
    """Old windows said β = 1 is best, recent ones say β = 2.5: a forgetting tuner follows the
    recent ones, the paper's keeps being pulled back."""
    means = {}
    for strategy in ("forget", "paper"):
        t = make(tuners, tmp_path / strategy, strategy=strategy, history=10, seed=3)
        late = []
        for i in range(80):
            p = t.ask()
            f = -abs(p.beta - (1.0 if i < 40 else 2.5))
            t.tell(p.trial_number, f)
            if i >= 60:
                late.append(p.beta)
        means[strategy] = float(np.mean(late))
    assert means["forget"] > 1.6
    assert means["forget"] > means["paper"] + 0.4


def test_context_draws_from_windows_of_similar_gait(tuners: list[Tuner], tmp_path: Path) -> None:
    """Level walking wants β = 2.5, stairs β = 1.0; back on stairs after level walking, the
    context tuner proposes from the stair windows at once."""
    t = make(tuners, tmp_path, strategy="context", history=12, seed=1)
    for i in range(60):
        ctx = STAIRS if (i // 15) % 2 == 0 else LEVEL
        p = t.ask(ctx)
        best = 1.0 if ctx is STAIRS else 2.5
        t.tell(p.trial_number, -abs(p.beta - best), ctx)
    stairs = [t.ask(STAIRS).beta]
    t.fail(t.pending or 0, "test")
    for _ in range(4):
        p = t.ask(STAIRS)
        stairs.append(p.beta)
        t.tell(p.trial_number, -abs(p.beta - 1.0), STAIRS)
    assert float(np.mean(stairs)) < 1.6


def _level_then_stairs(t: Tuner, stairs_windows: int) -> list[float]:
    """30 level windows whose f peaks at β = 1.6, then stair windows whose f peaks at 2.4: the
    β proposed on the stairs."""
    for _ in range(30):
        p = t.ask(LEVEL)
        t.tell(p.trial_number, -((p.beta - 1.6) ** 2), LEVEL)
    got = []
    for _ in range(stairs_windows):
        p = t.ask(STAIRS)
        got.append(p.beta)
        t.tell(p.trial_number, -((p.beta - 2.4) ** 2), STAIRS)
    return got


def test_context_radius_widens_the_search_on_a_gait_not_met_yet(
    tuners: list[Tuner], tmp_path: Path
) -> None:
    """The first stair window (4.5 gait units from level) after level walking: without a radius
    the level windows are the nearest and keep β within ±0.1 of their best (1.6); with a radius of
    2 none is near, the search widens to ±0.5 and β leaves level's region."""
    scale = np.array([5.0, 10.0, 0.05])
    assert np.linalg.norm((np.array(STAIRS.values()) - LEVEL.values()) / scale) > 2.0
    without, with_radius = [], []
    for seed in range(4):
        plain = make(tuners, tmp_path / f"plain{seed}", strategy="context", max_step=0.1, seed=seed)
        near = make(
            tuners,
            tmp_path / f"radius{seed}",
            strategy="context",
            max_step=0.1,
            seed=seed,
            context_radius=2.0,
        )
        without += _level_then_stairs(plain, 1)
        with_radius += _level_then_stairs(near, 1)
    assert max(abs(b - 1.6) for b in without) <= 0.1 + 0.03
    assert max(abs(b - 1.6) for b in with_radius) > 0.2


def test_context_radius_narrows_once_enough_windows_are_near(
    tuners: list[Tuner], tmp_path: Path
) -> None:
    """Once min_neighbours stair windows exist, the stairs' own fit anchors the ±max_step region:
    β settles near the stairs' best."""
    t = make(
        tuners,
        tmp_path,
        strategy="context",
        max_step=0.1,
        seed=4,
        context_radius=2.0,
        min_neighbours=6,
    )
    got = _level_then_stairs(t, 30)
    assert abs(float(np.mean(got[-10:])) - 2.4) < 0.15
    moves = np.abs(np.diff(got[-10:]))
    assert moves.max() <= 0.2 + 1e-9


@pytest.mark.parametrize(
    ("setting", "value"),
    [
        ("context_radius", 0.0),
        ("context_radius", math.nan),
        ("min_neighbours", 0),
        ("wide_step", -1.0),
    ],
)
def test_context_radius_settings_are_checked(
    tuners: list[Tuner], tmp_path: Path, setting: str, value: float
) -> None:
    with pytest.raises(ValueError, match=setting):
        make(tuners, tmp_path, strategy="context", **{setting: value})


def test_context_persists_in_the_journal(tuners: list[Tuner], tmp_path: Path) -> None:
    t = make(tuners, tmp_path, strategy="context")
    p = t.ask()
    t.tell(p.trial_number, 0.5, STAIRS)
    t.close()
    again = make(tuners, tmp_path, strategy="context")
    trial = again._study.get_trials(deepcopy=False)[0]
    assert trial.user_attrs["context"] == STAIRS.values()


def test_max_step_around_the_fitted_best(tuners: list[Tuner], tmp_path: Path) -> None:
    """The quadratic anchor (``model``): proposals stay within max_step of the β that a quadratic
    fit of the windows' f(β) puts highest (here 1.9), once the warm start has spanned the range."""
    t = make(tuners, tmp_path, strategy="forget", max_step=0.2, seed=5, history=30)
    late = []
    for i in range(40):
        p = t.ask()
        if i >= 10:
            late.append(p.beta)
        t.tell(p.trial_number, -((p.beta - 1.9) ** 2))
    assert max(abs(b - 1.9) for b in late) <= 0.2 + 0.05


def test_max_step_bounds_each_move(tuners: list[Tuner], tmp_path: Path) -> None:
    t = make(tuners, tmp_path, strategy="forget", max_step=0.2, seed=5, anchor="last")
    betas = []
    for _ in range(40):
        p = t.ask()
        betas.append(p.beta)
        t.tell(p.trial_number, -((p.beta - 1.9) ** 2))
    moves = np.abs(np.diff(betas[3:]))  # after the warm start (2.3, β_min, β_max)
    assert moves.max() <= 0.2 + 1e-9
    assert all(1.0 <= b <= 2.5 for b in betas)


@pytest.mark.parametrize(
    ("kw", "what"),
    [
        ({"strategy": "gp"}, "strategy"),
        ({"history": 2}, "history"),
        ({"max_step": 0.0}, "max_step"),
        ({"max_step": math.nan}, "max_step"),
        ({"strategy": "fixed", "fixed_beta": 3.0}, "fixed_beta"),
        ({"candidates": 0}, "candidates"),
        ({"anchor": "best"}, "anchor"),
        ({"warm_start": ()}, "warm_start"),
        ({"warm_start": (1.5, math.nan)}, "warm_start"),
        ({"prior": TunerPrior(change_sd=-1.0)}, "prior.change_sd"),
        ({"prior": TunerPrior(curvature=0.1)}, "prior.curvature"),
        ({"prior": TunerPrior(best_beta=math.inf)}, "finite"),
    ],
)
def test_bad_strategy_arguments_are_named(tmp_path: Path, kw: dict[str, object], what: str) -> None:
    with pytest.raises(ValueError, match=what):
        open_tuner(tmp_path, DEVICE, USER, **kw)


# -- the window --------------------------------------------------------------------------------


def feed_n(w: Window, cfg: TunerConfig, n: int, t0: float, **kw: float) -> list[Feed]:
    out = []
    for i in range(n):
        t = t0 + i / 500.0
        args = {
            "beta": w.beta,
            "cmd_seq": w.cmd_seq,
            "state": int(DeviceState.ASSISTING),
            "fault": 0,
            "q_left": 0.5 * math.sin(2 * math.pi * t),
            "q_right": -0.5 * math.sin(2 * math.pi * t),
            "dq_left": math.cos(2 * math.pi * t),
            "dq_right": -math.cos(2 * math.pi * t),
            "flags": int(Flag.SWAP) if i % 250 == 0 else 0,
        } | kw
        out.append(
            w.feed(
                cfg,
                500.0,
                t,
                args["beta"],
                int(args["cmd_seq"]),
                int(args["state"]),
                int(args["fault"]),
                args["q_left"],
                args["q_right"],
                args["dq_left"],
                args["dq_right"],
                int(args["flags"]),
            )
        )
        if out[-1] is Feed.FULL:
            break
    return out


def test_window_waits_settles_collects_and_scores() -> None:
    cfg = TunerConfig()
    w = Window(trial=0, beta=2.0, cmd_seq=7, published_at=0.0, resent_at=0.0, origin=0.0)
    assert feed_n(w, cfg, 10, 0.0, beta=1.5) == [Feed.NOTHING] * 10  # old β: still waiting
    evs = feed_n(w, cfg, 1 + 251 + 1000, 0.02)
    assert evs[0] is Feed.APPLIED
    full = len(evs) - 1  # 2 s at 500 Hz, after 0.5 s (250 ± 1 samples) of settling
    assert evs[full] is Feed.FULL
    assert 1 + 249 + 999 <= full <= 1 + 251 + 999
    assert len(w.t) == 1000  # 2 s at 500 Hz, after 0.5 s of settling
    assert w.t[0] - w.applied_t == pytest.approx(cfg.settle_s, abs=2.1e-3)
    sc = w.score(cfg, 500.0, min_rom_rad=0.05)
    assert sc.objective is not None
    assert sc.rom_rad == pytest.approx(1.0, abs=0.01)
    assert sc.context.rom_deg == pytest.approx(math.degrees(sc.rom_rad))
    assert sc.context.cadence_spm == pytest.approx(60.0 * 4 / 2.0, rel=0.01)  # 4 swaps in 2 s
    assert sc.context.stance_fraction == pytest.approx(0.5, abs=0.01)


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"fault": 1}, "device not assisting"),
        ({"state": int(DeviceState.STOPPING)}, "device not assisting"),
        ({"beta": 1.0}, "β changed in window"),
    ],
)
def test_window_fails_on_fault_state_or_beta(kw: dict[str, float], reason: str) -> None:
    cfg = TunerConfig()
    w = Window(trial=0, beta=2.0, cmd_seq=1, published_at=0.0, resent_at=0.0, origin=0.0)
    assert feed_n(w, cfg, 1, 0.0) == [Feed.APPLIED]
    assert feed_n(w, cfg, 1, 0.01, **kw) == [Feed.FAILED]
    assert w.fail_reason == reason


def test_standing_still_fails_when_scored() -> None:
    cfg = TunerConfig()
    w = Window(trial=0, beta=2.0, cmd_seq=1, published_at=0.0, resent_at=0.0, origin=0.0)
    evs = feed_n(w, cfg, 1 + 251 + 1000, 0.0, q_left=0.01, q_right=0.01)
    assert Feed.FULL in evs
    sc = w.score(cfg, 500.0, min_rom_rad=0.05)
    assert sc.objective is None
    assert sc.reason == "standing still"


# -- the offline evaluation --------------------------------------------------------------------


def test_tune_eval_runs_the_loop_and_measures_it() -> None:
    """A short closed-loop run per variant: windows at the live cadence, fixed β never moves,
    each terrain change gets an adaptation time, regret is against the subject's own curve."""
    subject = draw_subjects(1, 0)[0]
    ref = tune_eval.reference(subject, seed=0, duration_s=6.0, jobs=1)
    course = CourseConfig(
        name="t",
        segments=[
            Segment(terrain=Terrain.LEVEL, duration_s=20.0),
            Segment(terrain=Terrain.STAIR_ASCENT, duration_s=20.0),
        ],
    )
    runs = {
        v: tune_eval.run_one(tune_eval.VARIANTS[v], subject, course, ref, seed=0)
        for v in ("fixed", "context")
    }
    for r in runs.values():
        # 40 s: the first β after the link latency, then 2.5 s per window (0.5 s settle + 2 s).
        assert 14 <= len(r.windows) <= 16
        assert len(r.adapt_s) == 1
        assert 0.0 <= r.adapt_s[0] <= 20.0
        assert r.failed == 0
        assert all(r.windows[i].t_end_s < r.windows[i + 1].t_start_s for i in range(14))
    fixed = runs["fixed"]
    assert {w.beta for w in fixed.windows} == {2.3}
    assert fixed.oscillation == 0.0
    expected = np.mean([ref.curves[w.terrain].regret(2.3) for w in fixed.windows])
    assert fixed.regret == pytest.approx(expected)
    assert runs["context"].oscillation > 0.0
    for c in ref.curves.values():
        assert 1.0 <= c.best_beta <= 2.5
        assert c.regret(c.best_beta) == pytest.approx(0.0, abs=1e-12)


def _told(number: int, beta: float, f: float, context: Context) -> FrozenTrial:
    return optuna.trial.create_trial(
        params={PARAM: beta},
        distributions={PARAM: FloatDistribution(1.0, 2.5)},
        value=f,
        user_attrs={CONTEXT_ATTR: context.values()},
    )


def test_differenced_anchor_is_not_fooled_by_a_terrain_s_level() -> None:
    """Level ground at β near 1.2, then stairs up (f higher by 0.35 at any β) at β near 2.2;
    the person's best is 1.5 on both. A quadratic through f(β) reads the stairs' level as β's
    effect and puts the best at the top; the fit to consecutive windows' changes finds 1.5."""
    best = 1.5
    trials: list[FrozenTrial] = []
    for i in range(20):
        stairs = i >= 10
        beta = (2.2 if stairs else 1.2) + (0.1 if i % 2 else -0.1)
        f = (0.85 if stairs else 0.5) - 0.05 * (beta - best) ** 2
        trials.append(_told(i, beta, f, STAIRS if stairs else LEVEL))
    for number, t in enumerate(trials):
        t.number = number
    index = ContextIndex()
    assert model_best(trials, 1.0, 2.5) == pytest.approx(2.5)
    assert differenced_best(trials, index, 1.0, 2.5) == pytest.approx(best, abs=0.011)
    # The one pair across the change of terrain is left out (its gait differs by more than
    # SAME_GAIT); counted, it would pull the fit off.
    gap = np.linalg.norm((np.subtract(STAIRS.values(), LEVEL.values())) / CONTEXT_SCALE)
    assert gap > SAME_GAIT


def test_differenced_anchor_is_trusted_only_near_the_beta_it_ran() -> None:
    """Six windows at 1.2–1.4. Noise-free, the fit extrapolates a quadratic peaked at 1.9 exactly;
    on a line rising with β it jumps to the bound 2.5, where nothing was run. With the trust
    region's reach the best is sought at most that far beyond the β the pairs ran (1.5)."""
    trials = []
    for i, beta in enumerate((1.3, 1.2, 1.4, 1.3, 1.2, 1.4)):
        trials.append(_told(i, beta, 0.5 - 0.05 * (beta - 1.9) ** 2, LEVEL))
    for number, t in enumerate(trials):
        t.number = number
    index = ContextIndex()
    assert differenced_best(trials, index, 1.0, 2.5) == pytest.approx(1.9, abs=0.011)
    rising = [_told(t.number, t.params[PARAM], 0.5 + 0.2 * t.params[PARAM], LEVEL) for t in trials]
    for number, t in enumerate(rising):
        t.number = number
    assert differenced_best(rising, index, 1.0, 2.5) == pytest.approx(2.5)
    assert differenced_best(rising, index, 1.0, 2.5, reach=0.1) == pytest.approx(1.5)


def test_differenced_anchor_keeps_beta_with_too_few_pairs() -> None:
    """Windows that alternate between gaits give no usable pair: β stays where it is."""
    trials = [
        _told(i, 1.0 + 0.1 * i, 0.5 + 0.35 * (i % 2), STAIRS if i % 2 else LEVEL) for i in range(8)
    ]
    for number, t in enumerate(trials):
        t.number = number
    assert differenced_best(trials, ContextIndex(), 1.0, 2.5) == pytest.approx(1.7)


def test_context_diff_variant_proposes_near_the_differenced_best(
    tuners: list[Tuner], tmp_path: Path
) -> None:
    """The tuner with ``anchor="differenced"``: after windows of two gaits at different levels of
    f, its proposals stay within max_step of the person's best, not at the bound."""
    t = make(tuners, tmp_path, strategy="context", max_step=0.1, seed=3, anchor="differenced")
    late = []
    for i in range(60):
        stairs = 20 <= i < 40
        ctx = STAIRS if stairs else LEVEL
        p = t.ask(ctx)
        if i >= 45:
            late.append(p.beta)
        t.tell(p.trial_number, (0.85 if stairs else 0.5) - 0.05 * (p.beta - 1.6) ** 2, ctx)
    assert max(abs(b - 1.6) for b in late) <= 0.1 + 0.1


PRIOR = TunerPrior()


def _walk(
    betas: list[float], curve: Callable[[float], float], noise: float = 0.0
) -> list[FrozenTrial]:
    """Consecutive windows of one gait at ``betas``, f = curve(β) (+ seeded Gaussian noise)."""
    rng = np.random.default_rng(4)
    trials = [
        _told(i, b, curve(b) + noise * float(rng.normal()), LEVEL) for i, b in enumerate(betas)
    ]
    for number, t in enumerate(trials):
        t.number = number
    return trials


def test_prior_anchor_without_pairs_is_the_population_s_best_within_reach() -> None:
    """No usable pair yet (one window): the posterior is the prior, whose best is β₀ = 1.0, sought
    within the reach of the β run; a prior peaked at 1.8 gives 1.8 without reach."""
    one = _walk([1.3], lambda b: 0.5)
    index = ContextIndex()
    assert differenced_best(one, index, 1.0, 2.5, reach=0.1, prior=PRIOR) == pytest.approx(1.2)
    high = msgspec.structs.replace(PRIOR, best_beta=1.8)
    assert differenced_best(one, index, 1.0, 2.5, prior=high) == pytest.approx(1.8, abs=0.011)
    # Without a prior, too few pairs leave β where it is.
    assert differenced_best(one, index, 1.0, 2.5) == pytest.approx(1.3)


def test_prior_anchor_moves_as_far_as_the_evidence_outweighs_the_population() -> None:
    """A person whose f rises with β (best at the bound): six noise-free windows at ±0.1 around
    1.3 are too little evidence against a population peaked at 1.0, and the anchor stays below
    the plain fit's; a long walk over 1.0–2.5 carries it to the person's own best."""

    def rising(b: float) -> float:
        return 0.5 - 0.02 * (b - 2.5) ** 2

    index = ContextIndex()
    short = _walk([1.3, 1.2, 1.4, 1.3, 1.2, 1.4], rising)
    plain = differenced_best(short, index, 1.0, 2.5, reach=0.1)
    shrunk = differenced_best(short, index, 1.0, 2.5, reach=0.1, prior=PRIOR)
    assert plain == pytest.approx(1.5)
    assert shrunk < plain - 0.1
    sweep = [float(b) for b in np.tile(np.linspace(1.0, 2.5, 16), 6)]
    walked = _walk(sweep, rising, noise=0.01)
    assert differenced_best(walked, index, 1.0, 2.5, prior=PRIOR) == pytest.approx(2.5, abs=0.15)


def test_prior_anchor_with_a_vague_prior_is_the_plain_fit() -> None:
    """The posterior mean is the least-squares fit regularised toward the prior: with a prior
    100× vaguer than the data it gives the plain differenced fit's best."""

    def peaked(b: float) -> float:
        return 0.5 - 0.05 * (b - 1.7) ** 2

    trials = _walk([1.2, 1.5, 1.9, 2.2, 1.4, 2.0, 1.6, 2.3, 1.1, 1.8], peaked, noise=0.005)
    index = ContextIndex()
    vague = msgspec.structs.replace(PRIOR, curvature_sd=10.0, slope_sd=10.0)
    plain = differenced_best(trials, index, 1.0, 2.5)
    assert differenced_best(trials, index, 1.0, 2.5, prior=vague) == pytest.approx(plain, abs=0.011)
    assert plain == pytest.approx(1.7, abs=0.1)


def test_the_prior_is_configuration_and_bad_values_are_named(tmp_path: Path) -> None:
    """``[tuner.prior]`` in a station's TOML: read, and a zero SD refused naming the field."""
    good = tmp_path / "good.toml"
    good.write_text('[tuner]\nanchor = "prior"\n[tuner.prior]\nbest_beta = 1.4\n')
    cfg = load_toml(good, StationConfig)
    assert cfg.tuner.anchor is TunerAnchor.PRIOR
    assert cfg.tuner.prior.best_beta == 1.4
    assert cfg.tuner.prior.curvature == TunerConfig().prior.curvature
    bad = tmp_path / "bad.toml"
    bad.write_text("[tuner.prior]\nslope_sd = 0.0\n")
    with pytest.raises(ConfigError, match=r"slope_sd"):
        load_toml(bad, StationConfig)


def test_the_prior_anchor_keeps_the_population_s_best_until_the_evidence_says_otherwise(
    tuners: list[Tuner], tmp_path: Path
) -> None:
    """A tuner with the default ``prior`` anchor, one gait, f = 0.5 − 0.05·(β − best)² plus the
    2 s windows' noise (SD 0.02), 150 windows from the warm start 1.3, 1.2, 1.4. A person whose
    best is the population's (1.0) is kept there. One whose best is 1.8 is found with a trust
    region of ±0.3 (changes of f over larger steps carry more evidence) and not with ±0.1 (150
    windows of ±0.1 do not outweigh the population's curve: docs/tuner.md)."""
    rng = np.random.default_rng(11)

    def session(best: float, step: float) -> float:
        t = make(tuners, tmp_path / f"{best}-{step}", strategy="context", max_step=step, seed=5,
                 anchor="prior", warm_start=(1.3, 1.2, 1.4))  # fmt: skip
        betas = []
        for _ in range(150):
            p = t.ask(LEVEL)
            betas.append(p.beta)
            f = 0.5 - 0.05 * (p.beta - best) ** 2 + 0.02 * float(rng.normal())
            t.tell(p.trial_number, f, LEVEL)
        return float(np.mean(betas[-30:]))

    kept, found, not_found = session(1.0, 0.1), session(1.8, 0.3), session(1.8, 0.1)
    assert kept == pytest.approx(1.0, abs=0.15)
    assert found == pytest.approx(1.8, abs=0.3)
    assert not_found < 1.5

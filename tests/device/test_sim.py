"""Tests of the simulated human + exoskeleton (docs/architecture.md#simulator) through the
closed-loop runner.

Normative bands are checked on the simulator's ground truth (the true hip angle, heel strikes and
foot contact), never on what the controller sees. Runs are shared through module-scoped fixtures:
once numba's kernel is compiled (or loaded from its cache) a 30 s run takes well under a second.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np
import pytest

from device.backends.sim import SimBackend
from device.controller import Flag, Measurement, Mode, Output, Params, State, step
from device.sim import gait, person, plant
from device.sim.anthropometry import leg_params
from device.sim.gait import OUNoise
from device.sim.runner import RunLog, simulate
from ground_station.offline.experiments import draw_subjects
from shared.config import (
    TERRAIN_CODES,
    ControllerConfig,
    CourseConfig,
    MotorConfig,
    Segment,
    SubjectConfig,
    Terrain,
    default_course,
)

SEGMENT_S = 30.0
SKIP_S = 5.0
SUBJECTS = {
    "small": SubjectConfig(subject_id="small", height_m=1.60, mass_kg=55.0),
    "median": SubjectConfig(subject_id="median", height_m=1.73, mass_kg=66.0),
    "tall": SubjectConfig(subject_id="tall", height_m=1.85, mass_kg=80.0),
    # The simulated cohort of `negdamp sim treadmill` (paper anthropometrics, seed 0).
    **{s.subject_id: s for s in draw_subjects(5, 0)},
}
MEDIAN = SUBJECTS["median"]


def one_segment(
    terrain: Terrain, duration_s: float = SEGMENT_S, speed: float = 1.1
) -> CourseConfig:
    return CourseConfig(
        name=f"only_{terrain.value}",
        segments=[Segment(terrain=terrain, duration_s=duration_s, speed_m_s=speed)],
    )


LEVEL = one_segment(Terrain.LEVEL)


@dataclass(frozen=True)
class Gait:
    """Gait summary from ground truth (degrees, steps/min, fraction)."""

    flexion_deg: float
    extension_deg: float
    rom_deg: float
    cadence_steps_min: float
    stance_fraction: float
    strides: int


def gait_summary(log: RunLog, skip_s: float = SKIP_S) -> Gait:
    """Median over strides (both legs) of the per-stride peaks of the true hip angle, etc."""
    k0 = round(skip_s * log.fs_hz)
    q = np.degrees(log.truth.q[k0:])
    strikes = log.truth.heel_strike[k0:]
    hi, lo = [], []
    all_strikes = []
    for leg in range(2):
        idx = np.flatnonzero(strikes[:, leg])
        all_strikes.append(idx)
        for a, b in itertools.pairwise(idx):
            hi.append(float(q[a:b, leg].max()))
            lo.append(float(q[a:b, leg].min()))
    flex, ext = np.asarray(hi), np.asarray(lo)
    # Steps (heel strikes of either leg; two per stride) per minute between the first and last one.
    steps = np.sort(np.concatenate(all_strikes))
    cadence = 60.0 * (steps.size - 1) / ((steps[-1] - steps[0]) / log.fs_hz)
    stance = float(np.mean(log.truth.stance_weight[k0:] > 0.5))
    return Gait(
        flexion_deg=float(np.median(flex)),
        extension_deg=float(np.median(ext)),
        rom_deg=float(np.median(flex - ext)),
        cadence_steps_min=float(cadence),
        stance_fraction=stance,
        strides=flex.size,
    )


@pytest.fixture(scope="module")
def run() -> Callable[..., RunLog]:
    """Memoized ``simulate`` so runs are shared between the tests of this module."""

    @cache
    def _run(
        subject: str = "median",
        terrain: Terrain = Terrain.LEVEL,
        *,
        worn: bool = False,
        beta: float = 2.3,
        seed: int = 1,
        mode: Mode = Mode.ASSIST,
    ) -> RunLog:
        return simulate(
            SUBJECTS[subject], one_segment(terrain), beta=beta, worn=worn, seed=seed, mode=mode
        )

    return _run


# --- determinism


@pytest.fixture(scope="module")
def assisted_pair() -> tuple[RunLog, RunLog, RunLog]:
    course = one_segment(Terrain.LEVEL, duration_s=10.0)
    a = simulate(MEDIAN, course, beta=2.3, worn=True, seed=11)
    b = simulate(MEDIAN, course, beta=2.3, worn=True, seed=11)
    c = simulate(MEDIAN, course, beta=2.3, worn=True, seed=12)
    return a, b, c


def test_same_seed_is_bit_identical(assisted_pair: tuple[RunLog, RunLog, RunLog]) -> None:
    a, b, _ = assisted_pair
    assert a.n == b.n == 5000
    assert np.array_equal(a.q, b.q)
    assert np.array_equal(a.tau_cmd, b.tau_cmd)
    assert np.array_equal(a.truth.q, b.truth.q)
    assert np.array_equal(a.truth.metabolic_w, b.truth.metabolic_w)


def test_different_seed_differs(assisted_pair: tuple[RunLog, RunLog, RunLog]) -> None:
    a, _, c = assisted_pair
    assert not np.array_equal(a.q, c.q)
    assert not np.array_equal(a.tau_cmd, c.tau_cmd)


def test_duration_runs_the_first_part_of_the_course(
    assisted_pair: tuple[RunLog, RunLog, RunLog],
) -> None:
    a, _, _ = assisted_pair
    short = simulate(MEDIAN, one_segment(Terrain.LEVEL), beta=2.3, worn=True, seed=11, duration_s=4)
    assert short.n == 2000
    assert short.truth.q.shape == (2000, 2)
    assert np.array_equal(short.q, a.q[:2000])
    assert np.array_equal(short.tau_cmd, a.tau_cmd[:2000])


def _ticked_through_the_backend(
    worn: bool, beta: Callable[[int], float], n: int
) -> tuple[list[Measurement], list[Output]]:
    """The device's tick as DeviceCore.step makes it (backend.read → step → backend.write), on
    the backend simulate() builds: the reference its direct kernel calls must equal."""
    be = SimBackend(MEDIAN, ACROSS_CHUNKS, seed=4, worn=worn, chunk_s=30.0, keep_truth=True)
    p = Params.from_config(ControllerConfig())
    mode = int(Mode.ASSIST) if worn else int(Mode.TRANSPARENT)
    s = State()
    ms, outs = [], []
    for k in range(n):
        m = be.read()
        s, o = step(p, s, m, beta(k), 1.0 / 500.0, mode)
        be.write(o.tau_left, o.tau_right)
        ms.append(m)
        outs.append(o)
    return ms, outs


ACROSS_CHUNKS = one_segment(Terrain.LEVEL, duration_s=31.0)
"""Longer than simulate()'s 30 s chunks of intent: the run crosses a chunk boundary."""


@pytest.mark.parametrize("worn", [True, False])
def test_offline_run_equals_the_device_s_tick_through_the_backend(worn: bool) -> None:
    """simulate() calls the plant's kernel itself, a span of ticks at a time (Plant.span), not
    backend.read()/write() per tick; every measurement and output must be the same, bit for bit,
    on its fast path (constant β) and on the general one (β scheduled, observed, not worn)."""
    n = 15_200
    if worn:
        log = simulate(MEDIAN, ACROSS_CHUNKS, beta=2.3, seed=4, duration_s=n / 500.0)
        seen: list[tuple[int, Measurement, Output]] = []
        ms, outs = _ticked_through_the_backend(True, lambda _: 2.3, n)
    else:
        seen = []

        def schedule(k: int) -> float:
            return 1.0 + (k // 700) % 3 * 0.6

        log = simulate(
            MEDIAN,
            ACROSS_CHUNKS,
            beta=schedule,
            worn=False,
            seed=4,
            duration_s=n / 500.0,
            observe=lambda k, m, o: seen.append((k, m, o)),
        )
        ms, outs = _ticked_through_the_backend(False, schedule, n)
        assert seen == [(k, ms[k], outs[k]) for k in range(n)]
        assert all(type(m) is Measurement for _, m, _ in seen)
    assert log.n == n
    assert np.array_equal(log.q, [(m.q_left, m.q_right) for m in ms])
    assert np.array_equal(log.dq_raw, [(m.dq_left, m.dq_right) for m in ms])
    assert np.array_equal(log.tau_applied, [(m.tau_applied_left, m.tau_applied_right) for m in ms])
    assert np.array_equal(log.tau_cmd, [(o.tau_left, o.tau_right) for o in outs])
    assert np.array_equal(log.dq_filt, [(o.dq_filt_left, o.dq_filt_right) for o in outs])
    assert np.array_equal(log.stance, [o.stance for o in outs])
    assert np.array_equal(log.beta, [o.beta for o in outs])
    assert np.array_equal(log.flags, [o.flags for o in outs])
    assert np.abs(log.tau_cmd).max() > (1.0 if worn else -1.0)  # the torque path was exercised


# --- normative bands, unassisted (docs/architecture.md#simulator, gait.py's table)


def _in(value: float, lo: float, hi: float) -> bool:
    return lo <= value <= hi


@pytest.mark.parametrize("subject", SUBJECTS)
def test_level_walking_is_normative(run: Callable[..., RunLog], subject: str) -> None:
    g = gait_summary(run(subject, Terrain.LEVEL))
    assert g.strides >= 30
    assert _in(g.flexion_deg, 25.0, 35.0), g
    assert _in(g.extension_deg, -15.0, -5.0), g
    assert _in(g.rom_deg, 35.0, 45.0), g
    assert _in(g.cadence_steps_min, 98.0, 110.0), g
    assert _in(g.stance_fraction, 0.57, 0.63), g


@pytest.mark.parametrize("subject", SUBJECTS)
def test_stair_ascent_is_normative(run: Callable[..., RunLog], subject: str) -> None:
    g = gait_summary(run(subject, Terrain.STAIR_ASCENT))
    assert g.strides >= 30
    assert _in(g.rom_deg, 55.0, 66.0), g
    assert _in(g.flexion_deg, 58.0, 68.0), g
    assert _in(g.stance_fraction, 0.63, 0.69), g


@pytest.mark.parametrize("subject", SUBJECTS)
def test_stair_descent_is_normative(run: Callable[..., RunLog], subject: str) -> None:
    g = gait_summary(run(subject, Terrain.STAIR_DESCENT))
    assert g.strides >= 30
    assert _in(g.rom_deg, 30.0, 40.0), g
    # Beaulieu, Pelland & Robertson 2008: stance 65:35 to 70:30 in stair descent.
    assert _in(g.stance_fraction, 0.63, 0.71), g


def test_terrains_differ_from_each_other(run: Callable[..., RunLog]) -> None:
    level = gait_summary(run("median", Terrain.LEVEL))
    up = gait_summary(run("median", Terrain.STAIR_ASCENT))
    down = gait_summary(run("median", Terrain.STAIR_DESCENT))
    assert up.rom_deg > level.rom_deg + 10.0
    assert up.stance_fraction > level.stance_fraction
    assert down.rom_deg < level.rom_deg


def test_unassisted_has_no_torque(run: Callable[..., RunLog]) -> None:
    log = run("median", Terrain.LEVEL)
    assert not log.worn
    assert np.all(log.tau_cmd == 0.0)
    assert np.all(log.tau_applied == 0.0)
    assert np.all(log.beta == 0.0)
    assert np.all(log.truth.tau_motor == 0.0)


def test_ground_truth_terrain_is_tagged(run: Callable[..., RunLog]) -> None:
    log = run("median", Terrain.STAIR_ASCENT)
    assert np.all(log.truth.terrain == TERRAIN_CODES.index(Terrain.STAIR_ASCENT))


# --- the exoskeleton changes the motion (a model, not a playback)


def test_assistance_changes_rom_and_applies_torque(run: Callable[..., RunLog]) -> None:
    free = run("median", Terrain.LEVEL, worn=False)
    helped = run("median", Terrain.LEVEL, worn=True, beta=2.3)
    g_free, g_helped = gait_summary(free), gait_summary(helped)
    assert abs(g_helped.rom_deg - g_free.rom_deg) > 0.25, (g_free, g_helped)
    assert not np.array_equal(free.truth.q, helped.truth.q)
    assert np.abs(helped.tau_cmd).max() > 2.0
    assert np.abs(helped.tau_applied).max() > 2.0
    assert np.all(helped.beta == 2.3)
    # the human's own torque changes too: the person works with (or against) the device
    assert np.abs(helped.truth.tau_human - free.truth.tau_human).max() > 0.5


def test_rom_grows_with_beta(run: Callable[..., RunLog]) -> None:
    low = gait_summary(run("median", Terrain.LEVEL, worn=True, beta=1.0))
    high = gait_summary(run("median", Terrain.LEVEL, worn=True, beta=2.5))
    assert high.rom_deg > low.rom_deg


def test_assisted_walk_stays_safe(run: Callable[..., RunLog]) -> None:
    log = run("median", Terrain.LEVEL, worn=True, beta=2.3)
    limit = ControllerConfig().torque_limit_nm
    assert np.abs(log.tau_cmd).max() <= limit
    assert not np.any(log.flags & Flag.FAULTED)
    assert np.all(np.isfinite(log.q))
    assert np.all(np.isfinite(log.tau_applied))
    # The motor follows the command through its first-order current-loop lag (gain dt/(τ + dt)),
    # and the device reads the torque applied after the previous tick's command.
    motor = MotorConfig()
    dt = 1.0 / log.fs_hz
    g = dt / (motor.current_loop_tau_s + dt)
    tm = np.zeros(2)
    expected = np.empty_like(log.tau_cmd)
    for k, u in enumerate(np.clip(log.tau_cmd, -motor.peak_torque_nm, motor.peak_torque_nm)):
        tm = tm + (u - tm) * g
        expected[k] = tm
    np.testing.assert_allclose(log.tau_applied[1:], expected[:-1], rtol=0, atol=1e-9)
    assert np.all(log.tau_applied[0] == 0.0)
    assert not np.array_equal(log.tau_applied, log.tau_cmd)


def test_default_course_assisted_without_faults() -> None:
    course = default_course()
    log = simulate(MEDIAN, course, beta=2.3, worn=True, seed=5)
    assert log.n == round(course.duration_s * 500.0)
    assert not np.any(log.flags & Flag.FAULTED)
    assert np.abs(log.tau_cmd).max() <= ControllerConfig().torque_limit_nm
    seen = {TERRAIN_CODES[int(c)] for c in np.unique(log.truth.terrain)}
    assert seen == {s.terrain for s in course.segments}
    # standing at start and end: the true hip barely moves, the torque stays small
    stand = slice(0, round(1.0 * 500.0))
    assert np.ptp(np.degrees(log.truth.q[stand]), axis=0).max() < 3.0
    assert np.abs(log.tau_cmd[stand]).max() < 0.5


# --- the motor model: encoder resolution and velocity from encoder differences


def test_encoder_quantized_and_velocity_from_differences(run: Callable[..., RunLog]) -> None:
    log = run("median", Terrain.LEVEL, worn=True, beta=2.3)
    motor = MotorConfig()
    quantum = 2.0 * math.pi / (motor.encoder_counts_per_motor_rev * motor.reduction)
    counts = log.q / quantum
    assert np.abs(counts - np.round(counts)).max() < 1e-6
    np.testing.assert_allclose(log.dq_raw[1:], np.diff(log.q, axis=0) * log.fs_hz, atol=1e-9)
    # The encoder reads the true angle, at the same tick, to within half a count.
    err = float(np.abs(log.q - log.truth.q).max())
    assert err <= quantum / 2 + 1e-12
    assert err > 0.0


def test_truth_is_aligned_with_measurements(run: Callable[..., RunLog]) -> None:
    log = run("median", Terrain.LEVEL, worn=True, beta=2.3)
    motor = MotorConfig()
    quantum = 2.0 * math.pi / (motor.encoder_counts_per_motor_rev * motor.reduction)
    # The measurement of tick k and the ground truth of tick k describe the same instant t_s[k]:
    # the encoder angle is the true angle rounded to a count.
    assert np.abs(log.q - log.truth.q).max() <= quantum / 2 + 1e-12


# --- the backend contract


def test_sim_backend_contract() -> None:
    be = SimBackend(MEDIAN, LEVEL, seed=3, keep_truth=True)
    info = be.metadata()
    assert info.kind == "sim"
    assert info.simulated
    assert info.loop_hz == 500.0
    assert info.subject_id == "median"
    assert be.truth_columns(0, 1) is None  # nothing advanced yet
    m0 = be.read()
    assert m0.encoder_ok
    assert (m0.dq_left, m0.dq_right) == (0.0, 0.0)
    assert be.read() == m0  # reading does not advance time
    for _ in range(10):
        be.write(1.0, -1.0)
    truth = be.truth_columns(9, 1)
    assert truth is not None
    assert 0 <= truth.terrain[0] < len(TERRAIN_CODES)
    assert be.truth_log().q.shape == (10, 2)
    be.close()
    be.close()  # idempotent


def test_truth_columns_are_each_tick_s_truth_across_chunks() -> None:
    """The device gathers ground truth a telemetry batch at a time; each entry must be the tick's
    own, as the whole-run truth log computes it, also for batches spanning the intent chunks."""
    be = SimBackend(MEDIAN, LEVEL, seed=3, chunk_s=0.05, keep_truth=True)  # 25-tick chunks
    for k in range(120):
        be.write(0.5 * math.sin(k / 20.0), -0.3)
    log = be.truth_log()
    for first in (50, 60, 70, 90, 110):  # 70–79 spans the chunk boundary at tick 75
        cols = be.truth_columns(first, 10)
        assert cols is not None
        ticks = slice(first, first + 10)
        assert cols.terrain == log.terrain[ticks].tolist()
        for leg, side in enumerate(("left", "right")):
            assert getattr(cols, f"phase_{side}") == log.phase[ticks, leg].tolist()
            assert getattr(cols, f"heel_strike_{side}") == log.heel_strike[ticks, leg].tolist()
            power = getattr(cols, f"human_power_{side}_w")
            assert power == log.human_power_w[ticks, leg].tolist()
        assert cols.metabolic_w == log.metabolic_w[ticks].tolist()
    last = be.truth_columns(119, 1)
    assert last is not None
    assert last.metabolic_w == [log.metabolic_w[-1]]
    assert be.truth_columns(0, 10) is None  # older than the chunks kept
    assert be.truth_columns(115, 10) is None  # not all written yet


def _live_run(be: SimBackend, ticks: int, idle_every: int | None) -> list[tuple[float, ...]]:
    seen = []
    for k in range(ticks):
        m = be.read()
        seen.append(tuple(m))
        be.write(0.8 * m.dq_left, -0.5 * m.dq_right)
        if idle_every is not None and k % idle_every == 0:
            be.idle()
    return seen


def test_intent_prepared_in_steps_is_the_intent_prepared_whole() -> None:
    """Live, the next chunk of intent is prepared one step per idle() in the loop's slack; the
    closed loop must not see a difference from preparing each chunk whole when it starts, nor
    from a loop that never calls idle() (each chunk is then finished in the tick needing it)."""

    def backend(prefetch: bool) -> SimBackend:  # 100-tick chunks
        return SimBackend(MEDIAN, LEVEL, seed=7, chunk_s=0.2, keep_truth=True, prefetch=prefetch)

    whole, stepped, starved = backend(False), backend(True), backend(True)
    assert not whole.has_idle_work
    assert stepped.has_idle_work
    ref = _live_run(whole, 1050, None)
    assert _live_run(stepped, 1050, 1) == ref
    assert _live_run(starved, 1050, None) == ref
    a, b, c = whole.truth_log(), stepped.truth_log(), starved.truth_log()
    for field in ("q", "dq", "tau_human", "tau_motor", "metabolic_w", "phase", "heel_strike"):
        np.testing.assert_array_equal(getattr(b, field), getattr(a, field))
        np.testing.assert_array_equal(getattr(c, field), getattr(a, field))
    assert stepped._plant.prepared_at_refill == 0
    assert starved._plant.prepared_at_refill == 10  # every chunk after the first


def test_a_chunk_is_prepared_in_many_small_steps_well_before_it_is_needed() -> None:
    be = SimBackend(MEDIAN, LEVEL, seed=7, chunk_s=0.2, prefetch=True)
    plant = be._plant
    steps = 0
    while plant._prepared is None:
        be.idle()
        steps += 1
        assert steps < 30, "a chunk must be ready after a few idle() steps"
    assert steps >= 8  # split: each step is a fraction of the ~1.5 ms a chunk costs whole
    be.idle()  # nothing under way: does nothing
    assert plant._prepared is not None
    be.close()
    assert plant._next is None


def test_truth_log_requires_keep_truth() -> None:
    be = SimBackend(MEDIAN, LEVEL, seed=3)
    be.write(0.0, 0.0)
    with pytest.raises(RuntimeError, match="keep_truth"):
        be.truth_log()


def test_unworn_backend_ignores_torque() -> None:
    a = SimBackend(MEDIAN, LEVEL, seed=4, worn=False, keep_truth=True)
    b = SimBackend(MEDIAN, LEVEL, seed=4, worn=False, keep_truth=True)
    for _ in range(500):
        a.write(0.0, 0.0)
        b.write(15.0, -15.0)
    assert np.array_equal(a.truth_log().q, b.truth_log().q)


def test_noise_grid_stays_bounded_and_output_unchanged() -> None:
    """An hour of 0.2 s chunks keeps only the last ~30 s of grid points (it once kept them all:
    40 MB an hour, and a copy of the whole list per chunk), with the same noise as keeping all."""
    kept = OUNoise(np.random.default_rng(1), 2.0, 3, rate_hz=50.0)
    everything = OUNoise(np.random.default_rng(1), 2.0, 3, rate_hz=50.0)
    everything.KEEP_S = 1e9
    for k in range(3000):  # 600 s
        t = np.arange(k * 0.2, (k + 1) * 0.2, 0.002)
        np.testing.assert_array_equal(kept.at(t), everything.at(t))
    assert len(everything._grid) > 30_000
    assert len(kept._grid) <= (OUNoise.KEEP_S + 1.0) * 50.0 + 5
    with pytest.raises(ValueError, match="forgotten"):
        kept.at(np.array([1.0]))


def test_compiled_noise_recursion_gives_the_row_loops_bits() -> None:
    """The OU grid's AR(1) recursion, compiled, is the numpy row loop's bit for bit (and the
    light install, without numba, runs the row loop)."""
    rng = np.random.default_rng(11)
    for channels, rows in ((1, 1), (2, 300), (3, 1500), (2, 7)):
        x0 = rng.standard_normal(channels)
        eps = 0.3 * rng.standard_normal((rows, channels))
        a = float(rng.uniform(0.5, 0.999))
        want = gait._ar1_rows(x0, a, eps)
        got = gait._ar1_compiled(x0, a, eps)
        assert got.dtype == want.dtype
        assert got.shape == want.shape
        assert got.tobytes() == want.tobytes()
        assert got[0, 0] != x0[0]  # the recursion ran
    x0 = np.array([1.0])
    np.testing.assert_array_equal(gait._ar1_compiled(x0, 0.5, np.zeros((2, 1))), [[0.5], [0.25]])
    assert x0[0] == 1.0  # the caller's grid row is not written


def test_compiled_noise_interpolation_gives_numpy_s_bits() -> None:
    """The grid's Catmull–Rom interpolation, compiled, is the numpy expression's bit for bit, at
    the grid's ends (the neighbour two points on clamped to the last; OUNoise.at extends the grid
    to one point past every time asked) and after the grid's start has been let go (``base``)."""
    rng = np.random.default_rng(12)
    for channels, points, base in ((1, 40, 0), (2, 300, 0), (3, 90, 57)):
        g = rng.standard_normal((points, channels))
        last = base + points - 1
        x = np.concatenate(
            ([base + 1.0, last - 1.25, last - 1.0], rng.uniform(base + 1, last - 1, 500))
        )
        if base == 0:
            x = np.concatenate(([0.0, 0.5], x))  # the first point's left neighbour clamped
        j = np.floor(x).astype(np.intp)
        want = gait._catmull_rom_rows(g, j, x, base, last)
        got = gait._catmull_rom_compiled(g, j, x, base, last)
        assert got.shape == want.shape == (len(x), channels)
        assert got.tobytes() == want.tobytes()
        whole = j == x
        np.testing.assert_array_equal(got[whole], g[j[whole] - base])  # it passes through points


# --- the person's traits (device/sim/person.py)


def test_person_draw_is_seeded_within_published_ranges() -> None:
    draws = [person.draw_person_params(np.random.default_rng(3), 1.7, 65.0) for _ in range(2)]
    assert draws[0] == draws[1]
    rng = np.random.default_rng(5)
    many = [person.draw_person_params(rng, 1.7, 65.0) for _ in range(200)]
    k = [d["swing_stiffness_nm_per_rad"] for d in many]
    b = [d["swing_damping_nms_per_rad"] for d in many]
    assert min(k) >= 34.0
    assert max(k) <= 66.0
    assert np.ptp(k) > 25.0
    assert min(b) >= 1.9
    assert max(b) <= 4.6
    assert np.ptp(b) > 2.0
    for d in many:
        SubjectConfig(subject_id="p", height_m=1.7, mass_kg=65.0, **d)  # valid config
        assert d["stair_ascent_acceptance_ratio"] > 1.0
        assert 0.8 <= d["stair_descent_acceptance_ratio"] <= 1.2
        assert 0.5 <= d["guard_onset"] <= 0.7
        assert 0.7 <= d["stair_descent_guard_ratio"] <= 0.9
    # a fixed number of draws: the next draw does not depend on the values drawn
    a, c = np.random.default_rng(9), np.random.default_rng(9)
    person.draw_person_params(a, 1.5, 50.0)
    person.draw_person_params(c, 1.9, 90.0)
    assert a.uniform() == c.uniform()


def test_linear_margin_follows_the_swing_damping() -> None:
    """The swing leg's margin under negative damping (the β where the linear loop through the
    4 Hz filter and the delays loses stability) is about its own damping: low-damping people reach
    it inside the tuner's range, high-damping ones above it."""
    leg = leg_params(1.73, 65.8, 0.6)

    def margin(b: float, k: float) -> float:
        return person.linear_margin_beta(
            leg.inertia_kgm2, leg.gravity_moment_nm, k, b, 0.3, 0.04, 4.0, 0.0015
        )

    low, mid, high = margin(1.9, 34.0), margin(3.2, 50.0), margin(4.6, 66.0)
    assert 1.0 < low < mid < high
    for b, m in ((1.9, low), (3.2, mid), (4.6, high)):
        assert 0.75 * b < m < 1.1 * b


def test_guarding_sets_in_at_a_beta_that_grows_with_swing_damping() -> None:
    """People guard as they near their own margin: under the same negative damping a person with
    the lowest published swing damping co-contracts, one with the highest hardly does."""
    seg = CourseConfig(name="g", segments=[Segment(terrain=Terrain.LEVEL, duration_s=30.0)])

    def guard(b: float) -> float:
        s = SubjectConfig(subject_id="g", height_m=1.73, mass_kg=65.8, swing_damping_nms_per_rad=b)
        be = SimBackend(s, seg, seed=2)
        a = 1.0 - math.exp(-2.0 * math.pi * 4.0 / 500.0)  # a 4 Hz first-order velocity filter
        v = [0.0, 0.0]
        c = []
        for k in range(14000):
            m = be.read()
            v = [v[0] + a * (m[2] - v[0]), v[1] + a * (m[3] - v[1])]
            be.write(1.8 * v[0], 1.8 * v[1])
            if k > 10000:
                c.append(be._plant._st[0, plant.GUARD])
        return float(np.mean(c))

    low, high = guard(1.9), guard(4.6)
    assert low > 0.3
    assert high < 0.1


def test_guarding_fades_with_familiarity() -> None:
    """Familiarity h = 1 − e^(−t/τ_h) grows only while the device is worn, and multiplies the
    guard: after 5 minutes of walking with the device about two thirds of the co-contraction are
    gone (90 % after the paper's 10 min of familiarization)."""
    seg = CourseConfig(name="g", segments=[Segment(terrain=Terrain.LEVEL, duration_s=400.0)])
    s = SubjectConfig(subject_id="g", height_m=1.73, mass_kg=65.8, swing_damping_nms_per_rad=1.9)
    be = SimBackend(s, seg, seed=2)
    bare = SimBackend(s, seg, seed=2, worn=False)
    a = 1.0 - math.exp(-2.0 * math.pi * 4.0 / 500.0)
    v = [0.0, 0.0]
    early, late = [], []
    for k in range(150_000):  # 300 s at 500 Hz
        m = be.read()
        v = [v[0] + a * (m[2] - v[0]), v[1] + a * (m[3] - v[1])]
        be.write(1.8 * v[0], 1.8 * v[1])
        if k < 2000:
            bare.read()
            bare.write(0.0, 0.0)
        if 10_000 <= k < 15_000:
            early.append(be._plant._st[0, plant.GUARD])
        if k >= 145_000:
            late.append(be._plant._st[0, plant.GUARD])
    h = be._plant._st[0, plant.HABIT]
    assert h == pytest.approx(1.0 - math.exp(-300.0 / plant.HABITUATION_TAU_S), abs=0.01)
    assert bare._plant._st[0, plant.HABIT] == 0.0
    assert float(np.mean(early)) > 0.3
    assert float(np.mean(late)) < 0.5 * float(np.mean(early))


def test_acceptance_follows_the_terrain(run: Callable[..., RunLog]) -> None:
    """The person resists the help on stairs down and lets it change their motion on stairs up:
    the change of ROM under assistance (β = 2.5 against 1.0) is larger going up than going down.
    (Going down it may be negative: at β = 2.5 the median person guards, co-contracting.)"""

    def gain(terrain: Terrain) -> float:
        lo = gait_summary(run("median", terrain, worn=True, beta=1.0))
        hi = gait_summary(run("median", terrain, worn=True, beta=2.5))
        return hi.rom_deg - lo.rom_deg

    assert gain(Terrain.STAIR_ASCENT) > gain(Terrain.STAIR_DESCENT)


def test_stair_descent_assistance_does_more_negative_work(run: Callable[..., RunLog]) -> None:
    """The quick reversals around foot contact in stair descent outrun the 4 Hz filtered velocity:
    more of the device's power is negative than on level ground (paper §III: < 2 % on the
    treadmill, < 11 % on stairs down)."""

    def negative_pct(terrain: Terrain) -> float:
        log = run("median", terrain, worn=True, beta=2.3)
        p = log.tau_applied[2500:] * log.truth.dq[2500:]
        return float(100.0 * -p[p < 0].sum() / np.abs(p).sum())

    level, down = negative_pct(Terrain.LEVEL), negative_pct(Terrain.STAIR_DESCENT)
    assert level < 2.0
    assert 2.0 * level < down < 11.0

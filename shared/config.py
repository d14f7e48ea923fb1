"""Frozen, validated configuration for every part of negdamp
(docs/architecture.md#code-conventions).

Every config is a frozen :class:`msgspec.Struct` loaded from TOML, with units in the field names and
ranges checked on load: a missing, negative, non-finite or unknown field fails at load naming the
field. Defaults follow the paper (§II-A, §II-B, §II-D) where it gives a number.
"""

from __future__ import annotations

import math
import tomllib
from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Final, TypeVar

import msgspec

from shared.errors import ConfigError

# Float types with physical ranges. NaN fails every comparison and ±inf fails the finite bounds,
# so these also reject non-finite values from TOML (which allows `nan` and `inf`).
_BIG = 1e12
Positive = Annotated[float, msgspec.Meta(gt=0.0, lt=_BIG)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, lt=_BIG)]
Finite = Annotated[float, msgspec.Meta(gt=-_BIG, lt=_BIG)]
Fraction = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]


class _Config(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Base: frozen, keyword-only, unknown fields rejected."""


LOOP_HZ_RANGE: Final = (50.0, 5000.0)
"""The loop rates a device can be configured to (``ControllerConfig.loop_hz``); the station takes
no other rate from a device's sample clock either."""


class ControllerConfig(_Config, frozen=True):
    """The device's control law and its safety limits (paper §II-A,
    docs/architecture.md#control-law, #safety)."""

    loop_hz: Annotated[float, msgspec.Meta(ge=LOOP_HZ_RANGE[0], le=LOOP_HZ_RANGE[1])] = 500.0
    """Control rate; the paper's BeagleBone Black runs at 500 Hz (§II-D)."""
    filter_cutoff_hz: Annotated[float, msgspec.Meta(gt=0.1, le=50.0)] = 4.0
    """Velocity low-pass cutoff; 4 Hz from the paper's power-spectrum analysis (§II-A)."""
    beta_min: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 1.0
    beta_max: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 2.5
    """β bounds in N·m·s/rad while assisting: [1.0, 2.5], tuned experimentally (paper §II-B)."""
    beta_fixed: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 2.3
    """Fixed-β mode value: the paper's treadmill protocol uses 2.3 for everyone (§II-C)."""
    torque_limit_nm: Annotated[float, msgspec.Meta(gt=0.0, le=32.0)] = 20.0
    """Joint torque saturation; never above the motor's 32 N·m peak (§II-D)."""
    torque_slew_nm_per_s: Annotated[float, msgspec.Meta(gt=0.0, le=1e5)] = 500.0
    velocity_deadband_rad_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.05
    """Inside this band a velocity sign counts as undecided and the stance assignment holds."""
    angle_min_rad: Annotated[float, msgspec.Meta(ge=-3.2, le=0.0)] = -0.7
    angle_max_rad: Annotated[float, msgspec.Meta(ge=0.0, le=3.2)] = 2.3
    velocity_max_rad_s: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 12.0
    encoder_jump_max_rad: Annotated[float, msgspec.Meta(gt=0.0, le=3.2)] = 0.1
    """Largest plausible angle change in one tick (0.1 rad at 500 Hz is 50 rad/s)."""

    def __post_init__(self) -> None:
        if self.beta_min > self.beta_max:
            raise ValueError(f"beta_min ({self.beta_min}) is above beta_max ({self.beta_max})")
        if not self.beta_min <= self.beta_fixed <= self.beta_max:
            raise ValueError(
                f"beta_fixed ({self.beta_fixed}) is outside [beta_min, beta_max] = "
                f"[{self.beta_min}, {self.beta_max}]"
            )
        if self.filter_cutoff_hz >= self.loop_hz / 2:
            raise ValueError(
                f"filter_cutoff_hz ({self.filter_cutoff_hz}) must be below Nyquist "
                f"({self.loop_hz / 2})"
            )


class Sex(StrEnum):
    FEMALE = "female"
    MALE = "male"


class SubjectConfig(_Config, frozen=True):
    """One simulated person. Segment parameters come from height and mass (Winter's tables).

    The hip's impedance differs between stance and swing (docs/simulator.md, "The person"). Swing:
    absolute values as identified by van der Kooij et al. 2022 (arXiv 2112.05564, LOPER, 9
    subjects, swing phase; the muscle's own stiffness, gravity being in their multibody model).
    Stance: per kg of body mass, the model's loaded stance leg. Both scale with activation.
    :func:`device.sim.person.draw_person_params` draws a person's values from published ranges.
    """

    subject_id: Name
    height_m: Annotated[float, msgspec.Meta(ge=1.2, le=2.2)]
    mass_kg: Annotated[float, msgspec.Meta(ge=30.0, le=150.0)]
    neural_delay_s: Annotated[float, msgspec.Meta(ge=0.0, le=0.15)] = 0.04
    """Delay of the reflexive (feedback) part of the muscle impedance."""
    reflex_stiffness_nm_per_rad_kg: Annotated[float, msgspec.Meta(ge=0.0, le=20.0)] = 1.5
    reflex_damping_nms_per_rad_kg: Annotated[float, msgspec.Meta(ge=0.0, le=2.0)] = 0.04
    intrinsic_stiffness_nm_per_rad_kg: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 1.5
    intrinsic_damping_nms_per_rad_kg: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.058
    """Stance-phase impedance (the four fields above), per kg: the loaded stance leg of the model
    (an inverted pendulum of stiffness M·g·h) needs a hip stiffer than M·g·h = 1.8 N·m/rad/kg."""
    swing_stiffness_nm_per_rad: Annotated[float, msgspec.Meta(ge=0.0, le=500.0)] = 50.0
    swing_damping_nms_per_rad: Annotated[float, msgspec.Meta(ge=0.0, le=50.0)] = 3.2
    """Swing-phase hip impedance at level walking's activation: van der Kooij et al. 2022 report
    34–66 N·m/rad and 1.9–4.6 N·m·s/rad (defaults: the middle of both ranges)."""
    swing_reflex_fraction: Fraction = 0.3
    """Share of the swing impedance that acts through the neural delay (the rest is intrinsic)."""
    adaptation: Fraction = 0.75
    """Fraction of the exoskeleton's average torque the human learns to rely on (feed-forward) on
    level ground: the rest is accepted as a change of motion."""
    stair_ascent_acceptance_ratio: Annotated[float, msgspec.Meta(ge=0.0, le=4.0)] = 1.6
    stair_descent_acceptance_ratio: Annotated[float, msgspec.Meta(ge=0.0, le=4.0)] = 1.0
    """The accepted share (1 − adaptation) on stairs, relative to level ground: more of the help
    changes the motion on stairs up, less on stairs down (a modelling assumption,
    docs/simulator.md)."""
    guard_onset: Annotated[float, msgspec.Meta(gt=0.0, le=4.0)] = 0.6
    """Guarding: the share ρ_on of their own dissipation the person lets the device cancel (ρ,
    averaged over about a stride and both legs) before they co-contract; above it co-contraction
    grows with ρ/ρ_on − 1 (a modelling assumption: about half of the ρ ≈ 0.5 at which the median
    person's legs reach their stability margin, docs/simulator.md)."""
    stair_ascent_guard_ratio: Annotated[float, msgspec.Meta(gt=0.0, le=4.0)] = 1.0
    stair_descent_guard_ratio: Annotated[float, msgspec.Meta(gt=0.0, le=4.0)] = 0.8
    """The onset ratio on stairs, relative to level ground (docs/simulator.md)."""
    adaptation_time_strides: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 20.0
    """Time constant of learning the device's torque per gait phase (20 strides ≈ 23 s: most of
    it within the first minute: most kinematic adaptation to an exoskeleton happens in the first
    minute, JNER 2021, doi 10.1186/s12984-021-00946-9)."""
    stride_variability: Annotated[float, msgspec.Meta(ge=0.0, le=0.2)] = 0.02
    """Coefficient of variation of stride duration and amplitude (stride-to-stride variability)."""


PAPER_MEAN_HEIGHT_M = 1.73
PAPER_MEAN_MASS_KG = 65.8
"""The paper's subjects, on average: 1.73 ± 0.10 m, 65.8 ± 6.4 kg (§II-C)."""
DEFAULT_SUBJECT = SubjectConfig(
    subject_id="sim", height_m=PAPER_MEAN_HEIGHT_M, mass_kg=PAPER_MEAN_MASS_KG
)
"""The one default person: the paper's mean subject (§II-C), where no subject file is given (the
simulated backend) and as the body mass of analyses that are given none (``--mass``)."""


class Terrain(StrEnum):
    STANDING = "standing"
    LEVEL = "level"
    TURN = "turn"
    STAIR_ASCENT = "stair_ascent"
    STAIR_DESCENT = "stair_descent"


TERRAIN_TAGS: dict[Terrain, str] = {
    Terrain.STANDING: "ST",
    Terrain.LEVEL: "FW",
    Terrain.TURN: "TR",
    Terrain.STAIR_ASCENT: "SA",
    Terrain.STAIR_DESCENT: "SD",
}
"""Short tags as in the paper's Figs. 7–8 (FW flat walking, SA stairs ascending, SD descending)."""
TERRAIN_CODES: tuple[Terrain, ...] = tuple(Terrain)
"""Integer code of each terrain in arrays and on the wire (``Truth.terrain``,
``TunerWindow.terrain``): its index here, i.e. :class:`Terrain` in declaration order."""


class TurnDirection(StrEnum):
    LEFT = "left"
    RIGHT = "right"


class Segment(_Config, frozen=True):
    """One bout of a course: a terrain for a duration, at a walking speed."""

    terrain: Terrain
    duration_s: Annotated[float, msgspec.Meta(gt=0.0, le=86400.0)]
    speed_m_s: Annotated[float, msgspec.Meta(ge=0.3, le=2.0)] = 1.1
    """Walking speed on level ground and in turns; stairs set their own pace."""
    direction: TurnDirection = TurnDirection.LEFT
    """For turns: the inner leg takes shorter steps."""


class CourseConfig(_Config, frozen=True):
    """A terrain course: segments walked in order, blended over ``transition_s`` at each change."""

    name: Name
    segments: Annotated[list[Segment], msgspec.Meta(min_length=1, max_length=10000)]
    transition_s: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 1.5

    def __post_init__(self) -> None:
        for i, seg in enumerate(self.segments):
            if seg.duration_s < self.transition_s:
                raise ValueError(
                    f"segments[{i}].duration_s ({seg.duration_s}) is shorter than "
                    f"transition_s ({self.transition_s})"
                )

    @property
    def duration_s(self) -> float:
        return math.fsum(s.duration_s for s in self.segments)


class MotorConfig(_Config, frozen=True):
    """The exoskeleton's actuator as seen at the joint (paper §II-D: 32 N·m peak, 1:9 reduction)."""

    reduction: Annotated[float, msgspec.Meta(ge=1.0, le=200.0)] = 9.0
    peak_torque_nm: Annotated[float, msgspec.Meta(gt=0.0, le=200.0)] = 32.0
    current_loop_tau_s: Annotated[float, msgspec.Meta(ge=0.0, le=0.05)] = 0.0015
    encoder_counts_per_motor_rev: Annotated[int, msgspec.Meta(ge=16, le=1 << 24)] = 16384
    coulomb_friction_nm: NonNegative = 0.25
    viscous_friction_nms_per_rad: NonNegative = 0.04
    """Friction and viscous loss of motor + gearbox, at the joint (felt by the human when worn)."""
    exo_mass_kg: Annotated[float, msgspec.Meta(ge=0.0, le=30.0)] = 4.4
    """Total device mass (eWalk: 4.4 kg, §II-D)."""
    thigh_cuff_mass_kg: Annotated[float, msgspec.Meta(ge=0.0, le=5.0)] = 0.6
    """Part of the device mass that moves with each thigh."""


class TunerStrategy(StrEnum):
    PAPER = "paper"
    WARM = "warm"
    FORGET = "forget"
    CONTEXT = "context"
    FIXED = "fixed"


class TunerAnchor(StrEnum):
    """The centre of the ``forget``/``context`` trust region (docs/tuner.md)."""

    MODEL = "model"
    LAST = "last"
    DIFFERENCED = "differenced"
    PRIOR = "prior"


class TunerPrior(_Config, frozen=True):
    """The ``prior`` anchor's population curve of f(β) (docs/tuner.md): q(β) = a·(β − β₀)² +
    g·(β − β₀), a ~ N(``curvature``, ``curvature_sd``²), g ~ N(0, ``slope_sd``²). The defaults are
    the 100 reference curves (25 simulated subjects × 4 walking terrains) of the evaluation's
    choosing sets (subject seeds 0 and 5, ``negdamp sim tune-eval``), never its held-out ones."""

    best_beta: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 1.0
    """β₀: where the population's mean curve peaks (its mean slope is zero there)."""
    curvature: Annotated[float, msgspec.Meta(ge=-10.0, le=0.0)] = -0.014
    """Mean a, f per (N·m·s/rad)²; negative: f falls away from the best β."""
    curvature_sd: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.012
    slope_sd: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.021
    """SD across people and terrains of f's slope at β₀, f per N·m·s/rad."""
    change_sd: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.03
    """SD of f's change between two consecutive 2 s windows of one gait at one β (robust SD
    0.02–0.035 per terrain in the same runs, heavier tails)."""


class TunerConfig(_Config, frozen=True):
    """The ground station's β optimizer (paper §II-B)."""

    window_s: Annotated[float, msgspec.Meta(ge=0.5, le=60.0)] = 2.0
    """Observation window: the paper scores every fixed 2 s window."""
    w_rom_per_rad: NonNegative = 1.0
    w_jerk_s3_per_rad: NonNegative = 0.0024
    """Objective f = w_rom·ROM − w_jerk·mean|q⃛| (paper: f_obj = q_rom − q⃛_mean). The paper gives no
    scale; the default makes the two terms' spread across β equal in ``negdamp sim sweep``
    (seed 0, 3 subjects, 3 terrains: balanced w_jerk = 0.00242; see docs/simulator.md)."""
    jerk_window_s: Annotated[float, msgspec.Meta(ge=0.02, le=1.0)] = 0.15
    """Savitzky–Golay window for the jerk (third derivative of the hip angle)."""
    settle_s: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.5
    """After β changes, this long is not scored (the ramp and the person's response)."""
    beta_min: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 1.0
    beta_max: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 2.5
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**32 - 1)] = 0
    n_startup_trials: Annotated[int, msgspec.Meta(ge=0, le=1000)] = 10
    """Random start-up trials of the ``paper`` strategy (Optuna's TPE default)."""
    strategy: TunerStrategy = TunerStrategy.CONTEXT
    """Which past windows propose the next β (docs/tuner.md). The default, ``context``, was chosen
    on held-out simulated subjects and courses; ``paper`` is the paper's optimizer (one TPE study
    over all history); :mod:`ground_station.tuner.tuner` describes them all."""
    history: Annotated[int, msgspec.Meta(ge=3, le=10000)] = 80
    """``forget``/``context``: how many past windows the proposal is drawn from."""
    max_step: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] | None = 0.1
    """``forget``/``context``: β moves at most this much from one window to the next."""
    anchor: TunerAnchor = TunerAnchor.PRIOR
    """``forget``/``context``: the trust region's centre: ``prior`` (the default), the best of a
    quadratic fitted to f's changes between consecutive windows of one gait (terrains' different
    levels of f cancel), Bayesian under a population's curve (``prior``) and robust to outlying
    changes; ``differenced``, the same fit by plain least squares (the default of 2026-12-22);
    ``model``, of a quadratic fitted to f itself; ``last``, the previous window's β."""
    prior: TunerPrior = msgspec.field(default_factory=TunerPrior)
    """``prior`` anchor: the population's curve of f(β) the fit starts from."""
    warm_start: Annotated[
        tuple[Annotated[float, msgspec.Meta(ge=0.0, le=10.0)], ...],
        msgspec.Meta(min_length=1, max_length=10),
    ] = (1.3, 1.2, 1.4)
    """``warm``/``forget``/``context``: the β of a session's first windows, before any proposal
    (each clipped to [beta_min, beta_max]). The default starts in the lower middle of the range and
    probes ±0.1 around it: on simulated people the best β lies between 1.0 and 1.9 for most
    (docs/simulator.md), and each window spent at a bound costs the person (docs/tuner.md). The
    paper's treadmill β and the bounds, ``[2.3, 1.0, 2.5]``, was the default before."""
    fixed_beta: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 2.3
    """``fixed``: the β of every window (the paper's treadmill β)."""
    context_radius: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] | None = None
    """``context``: only windows within this gait distance (units of 5° ROM, 10 steps/min, 0.05
    stance fraction) are neighbours; with fewer than ``min_neighbours`` of them — a terrain not
    met yet, or the start of a session — the search widens to ``wide_step`` (docs/tuner.md).
    None: the ``history`` nearest, however far."""
    min_neighbours: Annotated[int, msgspec.Meta(ge=1, le=10000)] = 6
    """``context`` with a radius: fewer neighbours than this widen the search."""
    wide_step: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.5
    """``context`` with a radius: the trust region's half-width while too few windows are near."""
    part_trials: Annotated[int, msgspec.Meta(ge=100, le=10_000_000)] | None = 1000
    """``context``/``forget``/``fixed``: the study's journal is written in parts of this many
    trials, and only the current part's trials stay in Optuna's memory (the strategies read every
    complete trial from four numbers each), so a station open all day does not grow with its
    trials (docs/tuner.md, "A study in parts"). None: one file. ``paper`` and ``warm`` always
    keep one: their TPE reads the study's whole history."""

    def __post_init__(self) -> None:
        # Checked whenever one is made (read from a file or the command line's --tuner, built
        # or replaced in code), so that the tuner never opens a study with bounds it cannot
        # search: a station would otherwise start, and then fail every device it meets.
        lo, hi = self.beta_min, self.beta_max
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
            raise ValueError(f"beta_min ({lo}) must be above 0 and below beta_max ({hi}), finite")
        fixed = self.strategy == TunerStrategy.FIXED
        if fixed and not self.beta_min <= self.fixed_beta <= self.beta_max:
            raise ValueError(
                f"fixed_beta ({self.fixed_beta}) must be within [beta_min, beta_max] = "
                f"[{self.beta_min}, {self.beta_max}] with strategy fixed"
            )


Endpoint = Annotated[str, msgspec.Meta(pattern=r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")]


class ZenohMode(StrEnum):
    PEER = "peer"
    CLIENT = "client"
    ROUTER = "router"


class ZenohConfig(_Config, frozen=True):
    """How a process joins the Zenoh network (explicit endpoints; multicast scouting off)."""

    mode: ZenohMode | None = None
    """peer when unset — or, with ``config_file``, whatever that file says."""
    listen: list[Endpoint] = msgspec.field(default_factory=list)
    connect: list[Endpoint] = msgspec.field(default_factory=list)
    multicast_scouting: bool = False
    """Off by default: explicit endpoints open in ~1 ms instead of ~0.5 s, and nothing else on
    the network is discovered by accident."""
    shared_memory: bool = False
    """Zenoh's shared-memory transport between processes of one host. Off by default: telemetry
    batches are ~7 KB at 50 a second, which loopback TCP copies in microseconds, and with it on
    (zenoh 1.x) each process that had received through it left a segment in /dev/shm behind when
    it exited — host memory lost with every run (docs/architecture.md)."""
    config_file: str | None = None
    """A full Zenoh JSON5 configuration (TLS, authentication, ACL), applied first."""

    @property
    def mode_name(self) -> str:
        if self.mode is not None:
            return self.mode.value
        return "(as configured)" if self.config_file else ZenohMode.PEER.value


class Fallback(StrEnum):
    HOLD_THEN_MIN = "hold_then_min"
    """Keep the last β for ``fallback_hold_s``, then ramp to β_min (gentlest assistance)."""
    TRANSPARENT = "transparent"
    """Ramp β to zero: no assistance while the link is down."""
    HOLD = "hold"
    """Keep the last β for as long as the link is down."""


MotorId = Annotated[int, msgspec.Meta(ge=1, le=32)]
Direction = Annotated[int, msgspec.Meta(ge=-1, le=1)]


class CanServoConfig(_Config, frozen=True):
    """The CAN servo backend (docs/can-servo.md): the bus, the two motors (left, right), and the
    motor-to-joint mapping. The limits are the sim's (:class:`MotorConfig`, paper §II-D)."""

    interface: Name = "socketcan"
    """python-can interface: ``socketcan`` on the lab's computer, ``virtual`` in tests."""
    channel: Name = "can0"
    bitrate: Annotated[int, msgspec.Meta(ge=10_000, le=1_000_000)] = 1_000_000
    """The servos' bus speed (1 Mbit/s, the protocol's default)."""
    protocol: Annotated[str, msgspec.Meta(pattern=r"^rmd-v1\.61$")] = "rmd-v1.61"
    motor_ids: Annotated[list[MotorId], msgspec.Meta(min_length=2, max_length=2)] = msgspec.field(
        default_factory=lambda: [1, 2]
    )
    """CAN ids of the left and the right hip's servo."""
    directions: Annotated[list[Direction], msgspec.Meta(min_length=2, max_length=2)] = (
        msgspec.field(default_factory=lambda: [1, -1])
    )
    """Sign from motor to joint per leg (flexion positive): mirrored servos turn opposite ways."""
    start_angle_rad: Annotated[
        list[Annotated[float, msgspec.Meta(ge=-0.7, le=2.3)]],
        msgspec.Meta(min_length=2, max_length=2),
    ] = msgspec.field(default_factory=lambda: [0.0, 0.0])
    """Hip angles at start-up (standing: 0): the single-turn rotor encoder read then is the zero."""
    torque_constant_nm_per_a: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 1.0
    """Joint torque per ampere of q-axis current (motor constant × reduction). A placeholder: set
    it from the servo's datasheet (docs/can-servo.md)."""
    reply_deadline_s: Annotated[float, msgspec.Meta(ge=0.0002, le=0.0019)] = 0.0015
    """A reply stamped later than this after its command is late: a fault (below the 2 ms tick)."""
    startup_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.2
    max_temperature_c: Annotated[float, msgspec.Meta(ge=20.0, le=120.0)] = 80.0
    """A reply at or above this temperature is a fault."""
    motor: MotorConfig = msgspec.field(default_factory=MotorConfig)

    def __post_init__(self) -> None:
        if self.motor_ids[0] == self.motor_ids[1]:
            raise ValueError(f"motor_ids must differ, got {self.motor_ids}")
        if 0 in self.directions:
            raise ValueError(f"directions must be 1 or -1, got {self.directions}")


class DeviceConfig(_Config, frozen=True):
    """The device process (docs/architecture.md#safety): identity, loop, β intake, link watchdog."""

    device_id: Name = "exo1"
    start_mode: Annotated[str, msgspec.Meta(pattern=r"^(adaptive|fixed|transparent)$")] = "adaptive"
    beta_initial: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 1.75
    """β applied in adaptive mode until the first command arrives (middle of [1.0, 2.5])."""
    beta_slew_per_s: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 100.0
    """How fast the applied β follows a new target (a 1.0 → 2.5 change takes 15 ms); the torque
    slew limit still bounds how fast the torque itself may change."""
    telemetry_batch: Annotated[int, msgspec.Meta(ge=1, le=500)] = 10
    status_hz: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 5.0
    queue_batches: Annotated[int, msgspec.Meta(ge=1, le=100000)] = 1000
    """Telemetry batches the publisher may lag behind before the loop drops (and counts) them."""
    fallback: Fallback = Fallback.HOLD_THEN_MIN
    fallback_hold_s: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 0.5
    command_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=3600.0)] = 10.0
    """In adaptive mode, no β command for this long counts as a lost link."""
    stop_ramp_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.5
    controller: ControllerConfig = msgspec.field(default_factory=ControllerConfig)
    zenoh: ZenohConfig = msgspec.field(default_factory=ZenohConfig)
    can_servo: CanServoConfig = msgspec.field(default_factory=CanServoConfig)
    """Used by ``--backend can-servo`` (docs/can-servo.md)."""

    def __post_init__(self) -> None:
        c = self.controller
        if not c.beta_min <= self.beta_initial <= c.beta_max:
            raise ValueError(
                f"beta_initial ({self.beta_initial}) is outside the controller's [beta_min, "
                f"beta_max] = [{c.beta_min}, {c.beta_max}] (it would be clipped at run time)"
            )


class StationConfig(_Config, frozen=True):
    """The ground station process."""

    station_id: Name = "ground"
    user_id: Name = "default"
    devices: Annotated[str, msgspec.Meta(pattern=r"^(\*|[A-Za-z0-9][A-Za-z0-9_.\-]{0,63})$")] = "*"
    """Which devices to tune: ``*`` for every device seen, or one device id."""
    max_devices: Annotated[int, msgspec.Meta(ge=1, le=4096)] = 256
    """The most devices one station follows (each has a study, open files and memory): a new
    device id beyond it is ignored, counted (``devices_refused`` in the summary) and logged, so
    ids invented on an open network cannot exhaust the station (docs/reliability.md)."""
    tuner: TunerConfig = msgspec.field(default_factory=TunerConfig)
    min_rom_rad: Annotated[float, msgspec.Meta(ge=0.0, le=2.0)] = 0.09
    """A window with less hip motion than this (≈5°) is standing still: failed, not scored."""
    zenoh: ZenohConfig = msgspec.field(default_factory=ZenohConfig)


class RouterConfig(_Config, frozen=True):
    """The Zenoh router process (``negdamp router --config``): its ``[zenoh]`` table."""

    zenoh: ZenohConfig = msgspec.field(
        default_factory=lambda: ZenohConfig(mode=ZenohMode.ROUTER, listen=["tcp/0.0.0.0:7447"])
    )


class SimConfig(_Config, frozen=True):
    """The offline simulator's run settings."""

    seed: Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)] = 0
    motor: MotorConfig = msgspec.field(default_factory=MotorConfig)
    controller: ControllerConfig = msgspec.field(default_factory=ControllerConfig)


T = TypeVar("T", bound=msgspec.Struct)


def convert(data: Any, kind: type[T], *, source: str) -> T:
    """Validate already-parsed data as ``kind``; errors name ``source`` and the field path."""
    try:
        return msgspec.convert(data, kind, strict=True)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"{source}: invalid {kind.__name__}: {exc}") from None


def load_toml(path: str | Path, kind: type[T]) -> T:
    """Load a TOML file as the config ``kind``; :class:`ConfigError` names the bad field."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return convert(data, kind, source=str(p))


def load_packaged(name: str, kind: type[T]) -> T:
    """Load a TOML shipped in ``shared/data`` (default course, paper cohort)."""
    text = resources.files("shared").joinpath("data", name).read_text(encoding="utf-8")
    return convert(tomllib.loads(text), kind, source=f"shared/data/{name}")


def default_course() -> CourseConfig:
    """The 90 s multi-terrain course modelled on the paper's EPFL route (§II-C, Fig. 9)."""
    return load_packaged("course_default.toml", CourseConfig)


def to_toml_dict(cfg: msgspec.Struct) -> dict[str, Any]:
    """Plain builtins for printing (``negdamp config``) and JSON output."""
    out: dict[str, Any] = msgspec.to_builtins(cfg)
    return out

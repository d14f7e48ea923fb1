"""What the simulated person intends to do: hip trajectories per terrain
(docs/architecture.md#simulator).

The intent is open-loop — a neural rhythm with stride-to-stride variability — so it is generated
ahead in vectorized chunks; the closed loop (:mod:`device.sim.plant`) then tracks it tick by tick.

Normative shapes (hip flexion positive; the cycle starts at peak flexion, the onset of extension,
which is also where the exoskeleton's velocity-sign rule sees a heel strike):

============  ============  ==============  =====  =================  ==========================
terrain       peak flexion  peak extension  ROM    stance:swing       cadence
============  ============  ==============  =====  =================  ==========================
level         +30°          −10°            40°    60:40              104 steps/min at 1.1 m/s
stair ascent  +63°          +2°             61°    66:34              88 steps/min
stair descent +30°          −6°             36°    66:34              96 steps/min
============  ============  ==============  =====  =================  ==========================

Stair descent (Beaulieu, Pelland & Robertson 2008, Gait Posture 27:564: stance 65:35–70:30) has a
short swing and, around foot contact, a quick reversal: the hip extends in late swing to reach the
lower step and flexes back a little as the knee yields under weight acceptance, before extending
through stance (a dip of :data:`DESCENT_CONTACT_DIP` of the half-excursion, ≈ 3–6° over ≈ 0.15 s,
σ = :data:`DESCENT_DIP_WIDTH` of the cycle; depth and width are modelling assumptions,
docs/simulator.md "The stair-descent contact dip"). Those fast reversals are what the device's
4 Hz filtered velocity lags behind, so its torque does negative work there.

Level walking scales with speed v: cadence ∝ (v/1.1)^0.5, ROM ∝ (v/1.1)^0.35, stance fraction
+0.06 per m/s slower. A turn is level walking at 95 % cadence with the inner leg's ROM at 80 % and
the outer's at 105 %. Standing holds 3° of flexion with a little postural sway.

Each cycle's shape is a phase-warped cosine (peak flexion → peak extension over the stance
fraction, back over the swing fraction, the change of pace smoothed so acceleration stays
continuous), stored as six Fourier harmonics and rescaled to the exact peaks.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Generator
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from device.sim.jit import JIT, jit
from shared.config import TERRAIN_CODES, CourseConfig, Segment, Terrain, TurnDirection

F64 = NDArray[np.float64]
T = TypeVar("T")
Steps = Generator[None, None, T]
"""Work done in steps: each ``next()`` runs one stage; the last one returns the result."""
HARMONICS = 8
DESCENT_CONTACT_DIP = 0.5
"""Depth of the stair-descent contact dip (late-swing reach, then yield), in half-excursions."""
DESCENT_DIP_WIDTH = 0.05
"""Its width (Gaussian σ) in cycle fraction."""


@dataclass(frozen=True, slots=True)
class GaitTarget:
    """Intended gait on one segment (per leg where legs differ)."""

    flexion_deg: tuple[float, float]
    extension_deg: tuple[float, float]
    stance_fraction: float
    cadence_steps_min: float
    walking: float
    """1 while walking, 0 while standing (blended through transitions)."""
    contact_dip: float = 0.0
    """Quick extension-then-flexion around foot contact (stair descent), in half-excursions."""


REFERENCE_HEIGHT_M = 1.73


def gait_target(seg: Segment, height_m: float = REFERENCE_HEIGHT_M) -> GaitTarget:
    """Normative intent for one course segment (table in the module docstring).

    On level ground and in turns the person's size matters at a given speed: a shorter person
    walks at a relatively faster pace, with a higher cadence (∝ (1.73 m / H)^0.4) and a longer
    stance (the speed used for the stance fraction is scaled by H / 1.73 m), as the paper saw.
    """
    t = seg.terrain
    if t is Terrain.STAIR_ASCENT:
        return GaitTarget((63.0, 63.0), (2.0, 2.0), 0.66, 88.0, 1.0)
    if t is Terrain.STAIR_DESCENT:
        return GaitTarget((30.0, 30.0), (-6.0, -6.0), 0.66, 96.0, 1.0, DESCENT_CONTACT_DIP)
    if t is Terrain.STANDING:
        return GaitTarget((3.0, 3.0), (3.0, 3.0), 0.60, 104.0, 0.0)
    r = seg.speed_m_s / 1.1
    size = height_m / REFERENCE_HEIGHT_M
    half = 20.0 * r**0.35
    cadence = 104.0 * r**0.5 * size**-0.4
    stance = min(0.68, max(0.56, 0.60 + 0.06 * (1.1 - seg.speed_m_s * size)))
    if t is Terrain.TURN:
        inner, outer = 0.80, 1.05
        left, right = (inner, outer) if seg.direction is TurnDirection.LEFT else (outer, inner)
        return GaitTarget(
            (10.0 + half * left, 10.0 + half * right),
            (10.0 - half * left, 10.0 - half * right),
            stance,
            0.95 * cadence,
            1.0,
        )
    return GaitTarget((10.0 + half,) * 2, (10.0 - half,) * 2, stance, cadence, 1.0)


def _periodic_smooth(x: F64, width: float) -> F64:
    """Circular convolution with a Hann window spanning ``width`` of the cycle."""
    n = x.size
    m = max(3, int(width * n))
    kern = np.zeros(n)
    kern[:m] = np.hanning(m)
    kern = np.roll(kern / kern.sum(), -(m // 2))
    return np.real(np.fft.ifft(np.fft.fft(x) * np.fft.fft(kern)))


_FINE = 2.0 * np.pi * np.outer(np.arange(4096) / 4096, np.arange(1, HARMONICS + 1))
_FINE_COS, _FINE_SIN = np.cos(_FINE), np.sin(_FINE)
"""The truncated series' terms on a fine grid of the cycle, for rescaling it (built once)."""


def shape_coefficients(
    stance_fraction: float, n: int = 512, smoothing: float = 0.3, dip: float = 0.0
) -> F64:
    """Fourier coefficients [a0, a1..aK, b1..bK] of the unit cycle shape c(φ) ∈ [−1, 1] (a fresh
    array; the same arguments are computed once: :func:`_shape_coefficients`)."""
    return _shape_coefficients(float(stance_fraction), n, float(smoothing), float(dip)).copy()


@functools.lru_cache(maxsize=1024)
def _shape_coefficients(stance_fraction: float, n: int, smoothing: float, dip: float) -> F64:
    """:func:`shape_coefficients`, cached: a pure function of its arguments, called per stride.

    c = cos(2π·w(φ)) with a phase warp w that runs at one rate through stance and another through
    swing, the rate change smoothed over ``smoothing`` of the cycle, so that c(0) = +1 (peak
    flexion) and c(s) = −1 (peak extension) with s the stance fraction, and the acceleration stays
    continuous (no cusps for the human's feed-forward to chase). ``dip`` subtracts a periodic
    Gaussian (σ = :data:`DESCENT_DIP_WIDTH`) centred on foot contact (φ = 0): the peak flexion then
    falls in late swing, and the hip extends onto the step and flexes back just after contact.
    """
    s = stance_fraction
    phi = np.arange(n) / n
    stance = (phi < s).astype(np.float64)
    # Rates a (stance) and c (swing) such that, after smoothing, w(s) = 1/2 and w(1) = 1.
    sm_st = _periodic_smooth(stance, smoothing)
    sm_sw = _periodic_smooth(1.0 - stance, smoothing)
    upto_s = phi < s
    m = np.array([[sm_st[upto_s].sum(), sm_sw[upto_s].sum()], [sm_st.sum(), sm_sw.sum()]]) / n
    rate_st, rate_sw = np.linalg.solve(m, [0.5, 1.0])
    rate = rate_st * sm_st + rate_sw * sm_sw
    w = np.concatenate(([0.0], np.cumsum(rate)[:-1])) / n
    raw = np.cos(2.0 * np.pi * w)
    if dip > 0.0:
        d = np.minimum(phi, 1.0 - phi) / DESCENT_DIP_WIDTH
        raw = raw - dip * np.exp(-0.5 * d * d)
    spec = np.fft.rfft(raw) / n
    a = 2.0 * spec.real[1 : HARMONICS + 1]
    b = -2.0 * spec.imag[1 : HARMONICS + 1]
    a0 = spec.real[0]
    # Rescale the truncated series so its extremes are exactly ±1.
    c = a0 + _FINE_COS @ a + _FINE_SIN @ b
    hi, lo = float(c.max()), float(c.min())
    mid, half = (hi + lo) / 2.0, (hi - lo) / 2.0
    return np.concatenate(([(a0 - mid) / half], a / half, b / half))


def smoothstep(x: F64) -> F64:
    """C¹ ramp from 0 (x ≤ 0) to 1 (x ≥ 1)."""
    y = np.clip(x, 0.0, 1.0)
    return y * y * (3.0 - 2.0 * y)


def blend(values: F64, boundaries_s: F64, t: F64, width_s: float) -> F64:
    """Per-tick parameters: piecewise constant per segment, smoothstep-blended at boundaries.

    ``values`` is (segments, D); the result is (len(t), D).
    """
    idx = np.searchsorted(boundaries_s, t, side="right")
    out = values[idx]  # fancy indexing already makes a new array
    if width_s <= 0.0:
        return out
    for j, b in enumerate(boundaries_s):
        lo, hi = np.searchsorted(t, [b - width_s / 2.0, b + width_s / 2.0])
        if lo == hi:
            continue
        u = smoothstep((t[lo:hi] - b) / width_s + 0.5)[:, None]
        out[lo:hi] = values[j] * (1.0 - u) + values[j + 1] * u
    return out


def run_steps(steps: Steps[T]) -> T:
    """Run stepped work to its end; its result."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            result: T = done.value
            return result


def _ar1_rows(x0: F64, a: float, eps: F64) -> F64:
    """The AR(1) recursion x[i] = a·x[i−1] + eps[i] from x[−1] = ``x0``, channels on axis 1: one
    numpy row at a time (no numba)."""
    out = np.empty_like(eps)
    x = x0
    for i, e in enumerate(eps):
        x = a * x + e
        out[i] = x
    return out


@jit
def _ar1_compiled(x0: F64, a: float, eps: F64) -> F64:
    """:func:`_ar1_rows`, compiled: the same multiply and add per element in the same order, so
    the same bits (tests/device/test_sim.py); the row loop's numpy calls were 28 ms of a 90 s
    course's 0.2 s (docs/benchmarks.md, offline speed)."""
    out = np.empty_like(eps)
    x = x0.copy()
    for i in range(eps.shape[0]):
        for c in range(eps.shape[1]):
            x[c] = a * x[c] + eps[i, c]
            out[i, c] = x[c]
    return out


_ar1 = _ar1_compiled if JIT else _ar1_rows
"""The recursion the noise grid runs: compiled where numba is installed."""


def _catmull_rom_rows(g: F64, j: NDArray[np.intp], x: F64, base: int, last: int) -> F64:
    """Catmull–Rom interpolation of the grid ``g`` (point, channel; point 0 is grid index
    ``base``) at grid coordinates ``x`` (``j`` = ⌊x⌋), the neighbours clamped to grid indices
    0 … ``last``: numpy over whole arrays (no numba)."""
    p0, p1 = g[np.maximum(j - 1, 0) - base], g[j - base]
    p2, p3 = g[j + 1 - base], g[np.minimum(j + 2, last) - base]
    u = (x - j)[:, None]
    out: F64 = 0.5 * (
        2.0 * p1
        + (p2 - p0) * u
        + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * u * u
        + (3.0 * p1 - p0 - 3.0 * p2 + p3) * u * u * u
    )
    return out


@jit
def _catmull_rom_compiled(g: F64, j: NDArray[np.intp], x: F64, base: int, last: int) -> F64:
    """:func:`_catmull_rom_rows`, compiled: per element the same operations in the same order, so
    the same bits (tests/device/test_sim.py), without the ~20 temporary arrays of a 15 000-tick
    chunk (docs/benchmarks.md, offline speed)."""
    n, channels = j.shape[0], g.shape[1]
    out = np.empty((n, channels))
    for i in range(n):
        ji = j[i]
        u = x[i] - ji
        i0, i1 = max(ji - 1, 0) - base, ji - base
        i2, i3 = ji + 1 - base, min(ji + 2, last) - base
        for c in range(channels):
            p0, p1, p2, p3 = g[i0, c], g[i1, c], g[i2, c], g[i3, c]
            out[i, c] = 0.5 * (
                2.0 * p1
                + (p2 - p0) * u
                + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * u * u
                + (3.0 * p1 - p0 - 3.0 * p2 + p3) * u * u * u
            )
    return out


_catmull_rom = _catmull_rom_compiled if JIT else _catmull_rom_rows
"""The noise grid's interpolation: compiled where numba is installed."""


class OUNoise:
    """Unit-variance Ornstein–Uhlenbeck noise on a coarse grid, extended on demand (deterministic).

    The grid rate bounds the bandwidth: slow modulations of the gait use 10 Hz, motor noise more.
    """

    KEEP_S = 30.0
    """Grid points further back than this before the earliest time asked for are forgotten: the
    intent is generated forward, and a session of hours must not keep (or copy) them all."""

    def __init__(
        self, rng: np.random.Generator, tau_s: float, channels: int, rate_hz: float = 10.0
    ) -> None:
        self.rate_hz = rate_hz
        self._rng = rng
        self._a = math.exp(-1.0 / (self.rate_hz * tau_s))
        self._grid: F64 = rng.standard_normal((1, channels))
        """Grid points (point, channel), one array: a chunk reads it without first assembling an
        array out of hundreds of rows (which had cost ~0.3 ms a chunk at 50 Hz)."""
        self._base = 0
        """Grid index of ``_grid[0]``."""

    def at(self, t: F64) -> F64:
        """Noise at times ``t`` (s), linearly interpolated: (len(t), channels)."""
        need = math.ceil(float(t[-1]) * self.rate_hz) + 3
        have = self._base + len(self._grid)
        if need > have:
            a, b = self._a, math.sqrt(1.0 - self._a * self._a)
            eps = b * self._rng.standard_normal((need - have, self._grid.shape[1]))
            new = _ar1(self._grid[-1], a, eps)
            self._grid = np.concatenate((self._grid, new))
            have = need
        x = t * self.rate_hz
        j = np.floor(x).astype(np.intp)
        first = int(j.min())
        if first - 1 < self._base and self._base > 0:
            raise ValueError(
                f"noise asked at t = {first / self.rate_hz:.2f} s, forgotten "
                f"(kept from {self._base / self.rate_hz:.2f} s)"
            )
        # Catmull–Rom interpolation (C¹, so the intent's velocity and acceleration stay smooth),
        # from the grid as it is, before the points no longer needed are let go.
        out = _catmull_rom(self._grid, j, x, self._base, have - 1)
        keep_from = first - 1 - math.ceil(self.KEEP_S * self.rate_hz)
        if keep_from > self._base:
            self._grid = self._grid[keep_from - self._base :]  # a view; the next extension copies
            self._base = keep_from
        return out


@dataclass(frozen=True, slots=True)
class Intent:
    """A chunk of intended motion and its ground truth; arrays are per tick, legs on axis 1."""

    t_s: F64
    terrain: NDArray[np.int8]
    walking: F64
    phase: F64
    """Gait phase of each leg in [0, 1), 0 = peak flexion / onset of extension."""
    q: F64
    dq: F64
    ddq: F64
    q_mid: F64
    """Middle of the intended excursion (between peak flexion and extension)."""
    stance_weight: F64
    """Foot contact: 1 in stance, 0 in swing, smooth at the edges (ground truth)."""
    heel_strike: NDArray[np.bool_]
    stance_fraction: F64
    speed_m_s: F64
    terrain_mix: F64
    """Membership of each terrain (columns in :data:`shared.config.TERRAIN_CODES` order), blended
    through transitions like the gait: what the person's terrain-dependent traits follow."""


class IntentGenerator:
    """Generates the intended hip trajectories of both legs along a course, chunk by chunk."""

    EDGE = 0.03
    """Width (in cycle fraction) of the smooth edges of the stance indicator."""

    def __init__(
        self,
        course: CourseConfig,
        fs_hz: float,
        seed: int,
        variability: float = 0.02,
        height_m: float = REFERENCE_HEIGHT_M,
    ) -> None:
        self.course = course
        self.fs_hz = fs_hz
        self.dt = 1.0 / fs_hz
        self.variability = variability
        segs = course.segments
        self._bounds = np.cumsum([s.duration_s for s in segs])[:-1]
        rows = []
        for seg in segs:
            g = gait_target(seg, height_m)
            coef = shape_coefficients(g.stance_fraction, dip=g.contact_dip)
            mix = np.zeros(len(TERRAIN_CODES))
            mix[TERRAIN_CODES.index(seg.terrain)] = 1.0
            rows.append(
                np.concatenate(
                    (
                        np.radians(np.add(g.flexion_deg, g.extension_deg) / 2.0),
                        np.radians(np.subtract(g.flexion_deg, g.extension_deg) / 2.0),
                        [g.cadence_steps_min / 120.0, g.walking, g.stance_fraction, seg.speed_m_s],
                        coef,
                        mix,
                    )
                )
            )
        self._params = np.asarray(rows)
        self._terrain = np.array([TERRAIN_CODES.index(s.terrain) for s in segs], dtype=np.int8)
        rng = np.random.default_rng(seed)
        self._noise_rhythm = OUNoise(rng, tau_s=2.0, channels=1)
        self._noise_amp = OUNoise(rng, tau_s=1.5, channels=2)
        self._noise_mid = OUNoise(rng, tau_s=3.0, channels=2)
        self._phase = 0.0
        self._next_tick = 0

    def chunk(self, n_ticks: int) -> Intent:
        """The next ``n_ticks`` of intent (continuous with the previous chunk)."""
        return run_steps(self.chunk_steps(n_ticks))

    # long: a generator whose yields are the chunk's preparation slices, run one per tick's slack
    # (docs/architecture.md#the-device); splitting it would split those slices.
    def chunk_steps(self, n_ticks: int) -> Steps[Intent]:  # noqa: PLR0915
        """:meth:`chunk` in steps: a generator that yields between stages of a few hundred
        microseconds and returns the intent. A live device runs one step in the slack after each
        tick (:meth:`device.sim.plant.Plant.idle`), on the loop's own thread: the same numbers as
        :meth:`chunk`, without a second thread contending for the interpreter."""
        k0 = self._next_tick
        t = np.arange(k0, k0 + n_ticks, dtype=np.float64) * self.dt
        self._next_tick += n_ticks
        p = blend(self._params, self._bounds, t, self.course.transition_s)
        yield
        mid, half = p[:, 0:2], p[:, 2:4]
        f_stride, walking, stance_frac, speed = p[:, 4], p[:, 5], p[:, 6], p[:, 7]
        coef = p[:, 8 : 8 + 2 * HARMONICS + 1]
        mix = p[:, 8 + 2 * HARMONICS + 1 :]
        v = self.variability
        f = f_stride * (1.0 + v * self._noise_rhythm.at(t)[:, 0])
        phase_l = self._phase + np.cumsum(f) * self.dt
        self._phase = float(phase_l[-1])
        yield
        walking_w = walking[:, None]
        half = half * (1.0 + 1.5 * v * self._noise_amp.at(t)) * walking_w
        yield
        # Postural sway while standing (≈0.3°), a drifting offset (≈0.5°) while walking.
        sway = np.radians(0.3 + 0.2 * walking_w) * self._noise_mid.at(t)
        mid = mid + sway
        yield

        phases = np.stack([phase_l, phase_l + 0.5], axis=1)
        q = np.empty((n_ticks, 2))
        dq = np.empty_like(q)
        ddq = np.empty_like(q)
        dt = self.dt
        dmid = np.gradient(mid, dt, axis=0)
        ddmid = np.gradient(dmid, dt, axis=0)
        dhalf = np.gradient(half, dt, axis=0)
        ddhalf = np.gradient(dhalf, dt, axis=0)
        # c(φ) = a0 + Σ a_k cos 2πkφ + b_k sin 2πkφ = a0 + Re Σ (a_k − i·b_k) z^k with z = e^{i2πφ};
        # powers of z by repeated multiplication are far cheaper than 2K sin/cos per tick.
        # a − i·b assembled in place, one contiguous row per harmonic: ``a - 1j * b`` on the
        # strided per-tick views, and then reading a column of it per harmonic, took ~3 ms a chunk.
        a0 = coef[:, 0]
        ab = np.empty((HARMONICS, n_ticks), np.complex128)
        ab.real = coef[:, 1 : HARMONICS + 1].T
        ab.imag = coef[:, HARMONICS + 1 :].T
        np.negative(ab.imag, out=ab.imag)
        yield
        for leg in range(2):
            z = np.exp(2j * np.pi * phases[:, leg])
            zk = np.ones_like(z)
            c = a0.copy()
            dc = np.zeros(n_ticks)
            ddc = np.zeros(n_ticks)
            for k in range(1, HARMONICS + 1):
                zk = zk * z
                term = ab[k - 1] * zk
                w = 2.0 * np.pi * k
                c += term.real
                dc -= w * term.imag
                ddc -= w * w * term.real
            # Chain rule incl. the slowly varying mid and half (transitions, variability).
            h, dh, ddh = half[:, leg], dhalf[:, leg], ddhalf[:, leg]
            q[:, leg] = mid[:, leg] + h * c
            dq[:, leg] = dmid[:, leg] + dh * c + h * dc * f
            ddq[:, leg] = ddmid[:, leg] + ddh * c + 2.0 * dh * dc * f + h * ddc * f * f
            yield

        frac = phases - np.floor(phases)
        e = self.EDGE
        x = np.where(frac > 1.0 - e, frac - 1.0, frac)
        s = stance_frac[:, None]
        contact = smoothstep((x + e / 2) / e) * (1.0 - smoothstep((x - s + e / 2) / e))
        stance_w = walking_w * contact + (1.0 - walking_w)
        prev = np.concatenate(([phases[0] - f[0] * self.dt], phases[:-1]))
        strike = (np.floor(phases) > np.floor(prev)) & (walking_w > 0.5)
        terr_idx = np.searchsorted(self._bounds, t, side="right")
        return Intent(
            t_s=t,
            terrain=self._terrain[terr_idx],
            walking=walking,
            phase=frac,
            q=q,
            dq=dq,
            ddq=ddq,
            q_mid=mid,
            stance_weight=stance_w,
            heel_strike=strike,
            stance_fraction=stance_frac,
            speed_m_s=speed * walking,
            terrain_mix=mix,
        )

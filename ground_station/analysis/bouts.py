"""The paper's §II-E analysis of one walking bout, from the exoskeleton's own signals.

Input is plain arrays — time, hip angles, applied torques, body mass — so the same code serves a
simulated run now and a recorded session later. Velocities for segmentation and power are
recomputed from the angles with a zero-phase low-pass (offline, so no lag enters the power sign;
the causal 4 Hz filter belongs to the controller, not to the analysis).
"""

from __future__ import annotations

from dataclasses import dataclass

import msgspec
import numpy as np
from numpy.typing import NDArray
from scipy import signal

from ground_station.analysis import metrics

F64 = NDArray[np.float64]
ANALYSIS_CUTOFF_HZ = 8.0
"""Zero-phase low-pass on the angle-derived velocity (keeps the gait's harmonics, drops encoder
quantization)."""
N_POINTS = 101


class BoutMetrics(msgspec.Struct, frozen=True, kw_only=True):
    """§II-E metrics of one bout; profiles are over 0–100 % of the gait cycle (101 points)."""

    cycles: int
    cadence_steps_min: float
    stance_swing_ratio: float
    rom_deg: float
    peak_flexion_deg: float
    peak_extension_deg: float
    angle_profile_deg: list[float]
    torque_profile_nm: list[float] | None = None
    torque_profile_sd_nm: list[float] | None = None
    power_profile_w_kg: list[float] | None = None
    peak_torque_nm_kg: float | None = None
    negative_power_pct: float | None = None
    positive_work_j_kg: float | None = None
    """Per cycle and leg, from the mean power profile."""
    negative_work_j_kg: float | None = None


def sample_interval_s(t: F64) -> float:
    """The median interval between samples: a late tick (and the early one after it) does not
    move it."""
    return float(np.median(np.diff(t)))


def loop_rate_hz(t: F64) -> float:
    """The device's loop rate, read from its telemetry's own clock instead of assumed: the median
    tick interval to the microsecond. The wake-ups of a live loop scatter around their deadlines,
    but the median of their intervals stays well within a microsecond of the period, so this is
    the configured rate exactly for any period of whole microseconds (500 Hz, 1 kHz, …)."""
    return 1.0 / (round(sample_interval_s(t) * 1e6) / 1e6)


def tick_grid(tick: NDArray[np.integer], t_s: F64) -> F64:
    """The samples' times on the device's tick grid: the first sample's device time plus tick
    index × period. ``t_s`` is when each tick actually ran, late by the host's jitter (up to
    ~20 ms here); differentiating against it turns that jitter into velocity noise,
    while the controller's samples are one period apart by construction (issue #17). A missing
    batch leaves a gap on the grid, as it should."""
    if t_s.size < 2:
        return np.asarray(t_s, dtype=np.float64)
    period = 1.0 / loop_rate_hz(t_s)
    grid: F64 = t_s[0] + (tick - tick[0]).astype(np.float64) * period
    return grid


def velocity(t: F64, q: F64) -> F64:
    """Zero-phase low-passed derivative of the angle (rad/s), per column."""
    fs = 1.0 / sample_interval_s(t)
    b, a = signal.butter(2, ANALYSIS_CUTOFF_HZ, fs=fs)
    dq = np.gradient(q, t, axis=0)
    out: F64 = signal.filtfilt(b, a, dq, axis=0)
    return out


def analyze_bout(t: F64, q: F64, mass_kg: float, torque: F64 | None = None) -> BoutMetrics:
    """Metrics of one bout. ``q`` and ``torque`` are (n, 2): left, right.

    Profiles are averaged across cycles, then between legs (the paper's procedure, §II-E). Power is
    P = ω·Γ per sample, then cycle-averaged and normalized by body mass. The negative-power share
    is the negative area of the mean power profile over its total area.
    """
    if q.ndim != 2 or q.shape[1] != 2:
        raise ValueError(f"q must be (n, 2) for left and right, got {q.shape}")
    dq = velocity(t, q)
    angle, torque_c, power_c = [], [], []
    cadences, ratios, strides = [], [], []
    for leg in range(2):
        strikes = metrics.segment_gait(t, dq[:, leg])
        n_cyc = len(metrics.cycle_bounds(strikes, min_cycle_s=0.5, max_cycle_s=3.0))
        if n_cyc < 2:
            raise ValueError(f"only {n_cyc} complete gait cycles on leg {leg}: need at least 2")
        strides.append(n_cyc)
        angle.append(metrics.cycle_profiles(t, q[:, leg], strikes, N_POINTS))
        cadences.append(metrics.cadence_steps_per_min(strikes))
        ratios.append(metrics.stance_swing_ratio(t, dq[:, leg], strikes))
        if torque is not None:
            torque_c.append(metrics.cycle_profiles(t, torque[:, leg], strikes, N_POINTS))
            p = metrics.power(dq[:, leg], torque[:, leg])
            power_c.append(metrics.cycle_profiles(t, p, strikes, N_POINTS))
    ang = np.degrees(np.concatenate(angle))
    ang_mean = ang.mean(axis=0)
    peak_flex = float(np.median(ang.max(axis=1)))
    peak_ext = float(np.median(ang.min(axis=1)))
    out = {
        "cycles": int(min(strides)),
        "cadence_steps_min": float(np.mean(cadences)),
        "stance_swing_ratio": float(np.mean(ratios)),
        "rom_deg": peak_flex - peak_ext,
        "peak_flexion_deg": peak_flex,
        "peak_extension_deg": peak_ext,
        "angle_profile_deg": ang_mean.tolist(),
    }
    if torque is not None:
        tq = np.concatenate(torque_c)
        tq_mean = tq.mean(axis=0)
        p_mean = metrics.mean_power_profile_per_kg(np.concatenate(power_c), mass_kg)
        cycle_s = 120.0 / float(np.mean(cadences))
        dt_pct = cycle_s / (N_POINTS - 1)
        out |= {
            "torque_profile_nm": tq_mean.tolist(),
            "torque_profile_sd_nm": tq.std(axis=0).tolist(),
            "power_profile_w_kg": p_mean.tolist(),
            "peak_torque_nm_kg": metrics.peak_torque_per_kg(tq_mean, mass_kg),
            "negative_power_pct": metrics.negative_power_percent(p_mean),
            "positive_work_j_kg": float(np.trapezoid(np.maximum(p_mean, 0.0), dx=dt_pct)),
            "negative_work_j_kg": float(np.trapezoid(np.minimum(p_mean, 0.0), dx=dt_pct)),
        }
    return msgspec.convert(out, BoutMetrics)


@dataclass(frozen=True, slots=True)
class Slice:
    """Sample range [start, stop) of a bout inside a longer recording."""

    start: int
    stop: int


def terrain_bouts(
    terrain: NDArray[np.int8], fs_hz: float, trim_s: float = 1.5
) -> list[tuple[int, Slice]]:
    """Contiguous runs of one terrain code, trimmed at both ends (transitions are not a terrain)."""
    change = np.flatnonzero(np.diff(terrain)) + 1
    starts = np.concatenate(([0], change))
    stops = np.concatenate((change, [terrain.size]))
    trim = round(trim_s * fs_hz)
    return [
        (int(terrain[a]), Slice(a + trim, b - trim))
        for a, b in zip(starts, stops, strict=True)
        if b - a > 2 * trim
    ]

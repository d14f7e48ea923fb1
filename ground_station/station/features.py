"""Kinematic window features of the β tuner (paper §II-B, "Torque Amplitude Optimization").

For each 2 s observation window with a constant β the tuner scores f_obj = q_rom − q⃛_mean: hip
range of motion (which should raise the assistance, e.g. on stair ascent) against mean jerk
(which should lower it when the motion turns jerky). The paper gives no scale for the two terms,
so :func:`objective` takes both weights from configuration.

Units: angle rad, jerk rad/s³, sampling rate Hz.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.signal import savgol_filter

from ground_station.analysis.metrics import as_finite_1d

FloatArray = npt.NDArray[np.float64]

#: Savitzky-Golay polynomial order for the third derivative. For an odd derivative on a symmetric
#: window, orders 2k and 2k−1 give the same filter, so 4 would be no better than 3; 5 keeps the
#: gait band (1–2 Hz strides) essentially unattenuated with a 0.15 s window (see mean_abs_jerk).
JERK_POLYORDER = 5
DEFAULT_JERK_WINDOW_S = 0.15


def _angle(name: str, q: npt.ArrayLike, *, min_len: int = 2) -> FloatArray:
    return as_finite_1d(name, q, min_len=min_len)


def rom(q: npt.ArrayLike) -> float:
    """Hip range of motion over the window, max(q) − min(q), rad (§II-B, q_rom)."""
    arr = _angle("q", q)
    return float(np.max(arr) - np.min(arr))


def jerk_window_samples(fs_hz: float, window_s: float = DEFAULT_JERK_WINDOW_S) -> int:
    """Savitzky-Golay window length in samples: the odd count nearest ``window_s·fs_hz``."""
    if not np.isfinite(fs_hz) or fs_hz <= 0.0:
        raise ValueError(f"fs_hz must be finite and > 0, got {fs_hz!r}")
    if not np.isfinite(window_s) or window_s <= 0.0:
        raise ValueError(f"window_s must be finite and > 0, got {window_s!r}")
    n = round(window_s * fs_hz)
    n += 1 - n % 2  # savgol needs an odd, centred window
    if n <= JERK_POLYORDER:
        raise ValueError(
            f"jerk window of {window_s} s at {fs_hz} Hz is {n} samples; "
            f"need more than polyorder {JERK_POLYORDER}"
        )
    return int(n)


def mean_abs_jerk(
    q: npt.ArrayLike, fs_hz: float, *, window_s: float = DEFAULT_JERK_WINDOW_S
) -> float:
    """Mean absolute jerk |d³q/dt³| over the window, rad/s³ (§II-B, q⃛_mean).

    The paper differentiates filtered signals; differentiating raw encoder angles three times
    would be dominated by quantization noise. We use one Savitzky-Golay filter (polyorder 5,
    deriv=3) that smooths and differentiates at once, with a ``window_s`` = 0.15 s window.

    Frequency response (gain relative to the ideal (2πf)³, window 0.15 s; nearly independent of
    fs for 100–1000 Hz): −0.004 % at 1 Hz, −0.07 % at 2 Hz, −1 % at 4 Hz, −13 % at 8 Hz, −3 dB at
    10.4 Hz. So stride-frequency motion passes and encoder noise is cut. Measured on a 2 s,
    500 Hz window of A·sin(2πft), the mean |jerk| is within +0.004 % (1 Hz) and +0.07 % (2 Hz) of
    the closed form A(2πf)³·2/π.

    Edges: ``mode='interp'`` fits one polynomial to the first and last windows and differentiates
    it there, so every sample of the window counts (an integer number of periods stays integer)
    and polynomials up to degree 5 come out exact everywhere, edges included.
    """
    arr = _angle("q", q)
    n = jerk_window_samples(fs_hz, window_s)
    if arr.size < n:
        raise ValueError(f"q has {arr.size} samples, fewer than the {n}-sample jerk window")
    return float(np.mean(np.abs(jerk_rad_s3(arr, n, fs_hz))))


def jerk_rad_s3(q: FloatArray, n: int, fs_hz: float) -> FloatArray:
    """The third derivative of ``q`` (at least ``n`` samples) by the Savitzky-Golay filter of
    :func:`mean_abs_jerk`: ``savgol_filter(q, n, JERK_POLYORDER, deriv=3, delta=1/fs_hz,
    mode="interp")``, to within float rounding (~1e-14 relative; tests/station/test_features.py),
    from the filter's matrix (:func:`_jerk_operator`): a convolution inside, and at each edge a
    matrix of the polynomial fit scipy makes there per call (0.6 ms of its 0.65 ms per leg and
    window at 500 Hz, against ~0.03 ms here; scoring was 11 % of a station's work at 64 devices,
    docs/benchmarks.md)."""
    inner, left, right = _jerk_operator(n, fs_hz)
    return np.concatenate([left @ q[:n], np.convolve(q, inner[::-1], mode="valid"), right @ q[-n:]])


@functools.lru_cache(maxsize=16)
def _jerk_operator(n: int, fs_hz: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The jerk filter on ``n`` samples as a matrix, by filtering the identity (the filter is
    linear; column j is its answer to a unit sample at j), cut into its centre row (the
    convolution weights of every sample with a full window around it) and the rows of the first
    and last ``n // 2`` samples (scipy's edge fit to the first and last ``n`` samples)."""
    op = savgol_filter(
        np.eye(n), n, JERK_POLYORDER, deriv=3, delta=1.0 / fs_hz, mode="interp", axis=0
    )
    op.setflags(write=False)  # shared by every call (cached)
    half = n // 2
    return op[half], op[:half], op[half + 1 :]


def objective(rom_rad: float, jerk: float, *, w_rom: float, w_jerk: float) -> float:
    """Tuner objective f = w_rom·ROM − w_jerk·jerk, maximized (§II-B, f_obj = q_rom − q⃛_mean).

    The weights carry the units (1/rad and s³/rad) that make the two terms comparable; the paper
    leaves them implicit, so they come from configuration.
    """
    values = {"rom_rad": rom_rad, "jerk": jerk, "w_rom": w_rom, "w_jerk": w_jerk}
    for name, value in values.items():
        if not np.isfinite(value) or value < 0.0:
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return float(w_rom * rom_rad - w_jerk * jerk)


@dataclass(frozen=True, slots=True)
class WindowFeatures:
    """Features of one observation window, averaged over the two legs."""

    rom_rad: float
    jerk_rad_s3: float


def window_features(
    q_left: npt.ArrayLike,
    q_right: npt.ArrayLike,
    fs_hz: float,
    *,
    window_s: float = DEFAULT_JERK_WINDOW_S,
) -> WindowFeatures:
    """ROM and mean |jerk| computed per leg, then combined by the mean of the two legs (§II-B)."""
    left = _angle("q_left", q_left)
    right = _angle("q_right", q_right)
    if left.shape != right.shape:
        raise ValueError(
            f"q_left and q_right must have the same shape, got {left.shape} and {right.shape}"
        )
    return WindowFeatures(
        rom_rad=0.5 * (rom(left) + rom(right)),
        jerk_rad_s3=0.5
        * (
            mean_abs_jerk(left, fs_hz, window_s=window_s)
            + mean_abs_jerk(right, fs_hz, window_s=window_s)
        ),
    )

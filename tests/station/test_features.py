"""Tests of ground_station.station.features (paper §II-B window features) against closed forms."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ground_station.station import features as f

FS = 500.0
T_WINDOW = np.arange(int(2.0 * FS)) / FS  # one 2 s observation window (§II-B) at 500 Hz


def _ideal_mean_abs_jerk(amp: float, freq_hz: float) -> float:
    # d³/dt³ A sin(ωt) = −A ω³ cos(ωt); the mean of |cos| over whole periods is 2/π.
    return amp * (2.0 * math.pi * freq_hz) ** 3 * 2.0 / math.pi


# --- ROM ---------------------------------------------------------------------------------------


def test_rom_of_sinusoid_is_peak_to_peak() -> None:
    t = np.linspace(0.0, 1.0, 401)  # samples land on both peaks (t = 0.25, 0.75)
    assert f.rom(0.35 * np.sin(2.0 * np.pi * t) + 0.1) == pytest.approx(0.7, abs=1e-12)


def test_rom_of_parabola() -> None:
    t = np.linspace(0.0, 1.0, 101)  # q = t² − t: 0 at both ends, −1/4 at t = 1/2
    assert f.rom(t**2 - t) == pytest.approx(0.25, abs=1e-12)


@given(
    arrays(np.float64, st.integers(2, 50), elements=st.floats(-3.0, 3.0)),
    st.floats(-10.0, 10.0),
)
def test_rom_ignores_offset_and_direction(q: np.ndarray, offset: float) -> None:
    r = f.rom(q)
    assert r >= 0.0
    assert f.rom(q + offset) == pytest.approx(r, abs=1e-9)
    assert f.rom(-q) == pytest.approx(r, abs=1e-12)


@pytest.mark.parametrize(
    ("q", "message"),
    [([1.0], "at least 2"), ([0.0, np.nan], "NaN"), (np.zeros((3, 2)), "1-D")],
)
def test_rom_rejects_bad_input(q: npt.ArrayLike, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        f.rom(q)


# --- jerk --------------------------------------------------------------------------------------


@pytest.mark.parametrize("a", [1.0, -2.5, 40.0])
def test_jerk_of_cubic_is_six_a_everywhere(a: float) -> None:
    # Lower-order terms must not leak in; savgol with polyorder 5 and mode="interp" is exact on
    # polynomials up to degree 5, edges included.
    q = a * T_WINDOW**3 - 0.7 * T_WINDOW**2 + 0.3 * T_WINDOW + 0.05
    assert f.mean_abs_jerk(q, FS) == pytest.approx(6.0 * abs(a), rel=1e-6)


def test_jerk_of_quintic_matches_derivative_at_edges() -> None:
    # q = t⁵ on [−1, 1] → q⃛ = 60 t², which varies fastest at the window edges.
    t = np.linspace(-1.0, 1.0, 1001)
    assert f.mean_abs_jerk(t**5, 500.0) == pytest.approx(np.mean(60.0 * t**2), rel=1e-6)


@pytest.mark.parametrize("freq_hz", [1.0, 2.0])
@pytest.mark.parametrize("phase", [0.0, 0.3, 1.2])
def test_jerk_of_gait_band_sinusoid_matches_closed_form(freq_hz: float, phase: float) -> None:
    # Required: within 2 %. Measured: +0.004 % at 1 Hz, +0.07 % at 2 Hz; assert 0.2 % so a
    # regression (e.g. polyorder 4, which is −3.6 % at 2 Hz) fails loudly.
    q = 0.35 * np.sin(2.0 * np.pi * freq_hz * T_WINDOW + phase)
    ideal = _ideal_mean_abs_jerk(0.35, freq_hz)
    assert f.mean_abs_jerk(q, FS) == pytest.approx(ideal, rel=2e-3)


def test_jerk_filter_attenuates_above_gait_band() -> None:
    # Documented response: ≈ −13 % at 8 Hz, −3 dB at 10.4 Hz; 30 Hz (noise) is mostly removed.
    def gain(freq_hz: float) -> float:
        q = 0.01 * np.sin(2.0 * np.pi * freq_hz * T_WINDOW + 0.3)
        return f.mean_abs_jerk(q, FS) / _ideal_mean_abs_jerk(0.01, freq_hz)

    assert 0.80 < gain(8.0) < 0.95
    assert gain(30.0) < 0.2


def test_jerk_window_samples_is_odd_and_scales_with_rate() -> None:
    assert f.jerk_window_samples(500.0) == 75  # 0.15 s
    assert f.jerk_window_samples(500.0, 0.1) == 51  # 50 rounded up to odd
    assert f.jerk_window_samples(100.0) == 15
    with pytest.raises(ValueError, match="polyorder"):
        f.jerk_window_samples(20.0)  # 3 samples cannot carry a degree-5 fit
    with pytest.raises(ValueError, match="fs_hz"):
        f.jerk_window_samples(0.0)


@pytest.mark.parametrize("fs_hz", [100.0, 333.3, 500.0, 1000.0])
@pytest.mark.parametrize("extra", [0, 1, 2, 37, 925])
def test_jerk_is_scipys_savitzky_golay_filter(fs_hz: float, extra: int) -> None:
    """The cached matrix form of the jerk filter gives scipy's ``savgol_filter`` output, edges
    included, for any length from one filter window up, at several rates."""
    from scipy.signal import savgol_filter  # noqa: PLC0415

    n = f.jerk_window_samples(fs_hz)
    rng = np.random.default_rng(extra)
    t = np.arange(n + extra) / fs_hz
    q = 0.5 * np.sin(2 * np.pi * 0.9 * t + 1.0) + np.cumsum(rng.normal(0.0, 1e-3, t.size))
    ref = savgol_filter(q, n, f.JERK_POLYORDER, deriv=3, delta=1.0 / fs_hz, mode="interp")
    got = f.jerk_rad_s3(q, n, fs_hz)
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)))
    assert f.mean_abs_jerk(q, fs_hz) == pytest.approx(np.mean(np.abs(ref)), rel=1e-12)


def test_jerk_rejects_window_shorter_than_filter() -> None:
    with pytest.raises(ValueError, match="fewer than the 75-sample jerk window"):
        f.mean_abs_jerk(np.zeros(50), FS)


# --- objective and window features -----------------------------------------------------------


def test_objective_is_weighted_difference() -> None:
    # f = 2·0.7 − 0.01·60 = 1.4 − 0.6 = 0.8 (f_obj = q_rom − q⃛_mean with config weights).
    assert f.objective(0.7, 60.0, w_rom=2.0, w_jerk=0.01) == pytest.approx(0.8)
    # More jerk at the same ROM must score lower (§II-B: limit torque when motion turns jerky).
    assert f.objective(0.7, 80.0, w_rom=2.0, w_jerk=0.01) < 0.8


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"rom_rad": np.nan, "jerk": 1.0, "w_rom": 1.0, "w_jerk": 1.0}, "rom_rad"),
        ({"rom_rad": 1.0, "jerk": -1.0, "w_rom": 1.0, "w_jerk": 1.0}, "jerk"),
        ({"rom_rad": 1.0, "jerk": 1.0, "w_rom": -1.0, "w_jerk": 1.0}, "w_rom"),
        ({"rom_rad": 1.0, "jerk": 1.0, "w_rom": 1.0, "w_jerk": math.inf}, "w_jerk"),
    ],
)
def test_objective_rejects_bad_input(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        f.objective(**kwargs)


def test_window_features_average_the_two_legs() -> None:
    # Left q = t³ and right q = −2t³ on t ∈ [−1, 1]: ROM 2 and 4, jerk 6 and 12 → means 3 and 9.
    t = np.linspace(-1.0, 1.0, 1001)
    feats = f.window_features(t**3, -2.0 * t**3, 500.0)
    assert feats.rom_rad == pytest.approx(3.0, abs=1e-12)
    assert feats.jerk_rad_s3 == pytest.approx(9.0, rel=1e-6)
    with pytest.raises(dataclasses.FrozenInstanceError):
        feats.rom_rad = 0.0  # type: ignore[misc]


def test_window_features_reject_mismatched_legs() -> None:
    with pytest.raises(ValueError, match="same shape"):
        f.window_features(np.zeros(100), np.zeros(99), FS)

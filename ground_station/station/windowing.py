"""One trial's observation window, sample by sample (paper §II-B; docs/architecture.md#tuner).

The ground station's core (:mod:`ground_station.station.core`), live or driven by the offline
tuner evaluation (:mod:`ground_station.offline.tune_eval`), cuts windows with this code: after a
β is commanded the window *waits* until the device reports that β applied under that command's
sequence number, lets ``settle_s`` pass (the ramp and the person's response are not scored), then
*collects* ``window_s`` of hip angles with that β. A fault, a state other than assisting or a
different β while settling or collecting fails the window; standing still (ROM below a floor)
fails it when scored.
Scoring is ROM − w·jerk on the collected angles (:mod:`ground_station.station.features`).

Besides the angles the window keeps three terrain-agnostic gait features the device already
measures, the *context* a context-aware tuner may use (:class:`Context`): ROM, cadence (stance
swaps per minute: each heel strike swaps the stance and swing roles, §II-A) and the stance
fraction (share of samples in which a hip extends, q̇ < 0, the controller's stance criterion).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import msgspec
import numpy as np

from device.controller import Flag
from ground_station.station import features
from shared.config import TunerConfig
from shared.protocol import DeviceState, TelemetryBatch

_SWAP = int(Flag.SWAP)
_ASSISTING = int(DeviceState.ASSISTING)


STAGGER_S = 0.02
"""How much longer the first window of each further device a station tunes settles than the one
before (modulo settle + window): windows of devices that started together (a simulated fleet, a
lab starting its devices at once) otherwise all end within ~50 ms, and the station, scoring and
asking one after another (~5 ms each), made the last wait for the others: at 32 devices β round
trip p99 up to 66 ms, by the device's place in that queue (docs/benchmarks.md, the fleet runs).
Spaced by more than one window's work they do not wait, and their phases then keep apart."""


class Feed(enum.Enum):
    """What one sample did to the window."""

    NOTHING = 0
    APPLIED = 1
    """The device's telemetry shows the window's β applied: settling starts."""
    FAILED = 2
    """The window can no longer be scored (:attr:`Window.fail_reason` says why)."""
    FULL = 3
    """``window_s`` of samples collected: score it."""


class Context(msgspec.Struct, frozen=True):
    """Terrain-agnostic gait features of one window (what the context-aware tuner compares)."""

    rom_deg: float
    """Hip range of motion, mean of the two legs."""
    cadence_spm: float
    """Steps per minute (stance swaps)."""
    stance_fraction: float
    """Share of samples with a hip extending (q̇_filt < 0), mean of the two legs."""

    def values(self) -> list[float]:
        return [self.rom_deg, self.cadence_spm, self.stance_fraction]


@dataclass(frozen=True, slots=True)
class Score:
    objective: float | None
    """None: failed (``reason``)."""
    rom_rad: float
    jerk_rad_s3: float
    context: Context
    reason: str = ""


@dataclass
class Window:
    trial: int
    beta: float
    cmd_seq: int
    published_at: float
    resent_at: float
    origin: float
    """When the previous window ended (or, for the first trial, when β was published): the round
    trip window end → tell/ask → publish → device applies → telemetry shows it starts here."""
    follows_window: bool = False
    """False for a device's first trial: its command goes out on a publisher declared that
    instant, and Zenoh's route takes 50–75 ms to settle; round-trip statistics cover the tuning
    loop proper (window after window)."""
    phase: str = "wait"  # wait → settle → collect
    extra_settle_s: float = 0.0
    """Settling beyond ``settle_s``: a station's later devices' first windows, so that the
    windows of devices that started together do not all end at once (:data:`STAGGER_S`)."""
    applied_t: float = 0.0
    fail_reason: str = ""
    q_left: list[float] = field(default_factory=list)
    q_right: list[float] = field(default_factory=list)
    t: list[float] = field(default_factory=list)
    terrain: list[int] = field(default_factory=list)
    swaps: int = 0
    extending: int = 0
    """Samples × legs with q̇_filt < 0 while collecting."""

    def feed(
        self,
        cfg: TunerConfig,
        fs_hz: float | None,
        t: float,
        beta: float,
        cmd_seq: int,
        state: int,
        fault: int,
        q_left: float,
        q_right: float,
        dq_filt_left: float,
        dq_filt_right: float,
        flags: int,
        terrain: int | None = None,
    ) -> Feed:
        """One telemetry sample (device time ``t``) of a device looping at ``fs_hz``; the caller
        acts on what it returns. While the rate is not known yet (None) the window does not fill:
        ``window_s`` is a number of samples only at a known rate."""
        applied = abs(beta - self.beta) < 1e-9 and cmd_seq == self.cmd_seq
        if self.phase == "wait":
            if applied:
                self.phase, self.applied_t = "settle", t
                return Feed.APPLIED
            return Feed.NOTHING
        if fault or state != _ASSISTING:
            self.fail_reason = "device not assisting"
        elif not applied:
            self.fail_reason = "β changed in window"
        if self.fail_reason:
            return Feed.FAILED
        if self.phase == "settle":
            if t - self.applied_t < cfg.settle_s + self.extra_settle_s:
                return Feed.NOTHING
            self.phase = "collect"
        self.t.append(t)
        self.q_left.append(q_left)
        self.q_right.append(q_right)
        if terrain is not None:
            self.terrain.append(terrain)
        self.swaps += flags & _SWAP
        self.extending += (dq_filt_left < 0.0) + (dq_filt_right < 0.0)
        if fs_hz is None:
            return Feed.NOTHING
        return Feed.FULL if self.full(cfg, fs_hz) else Feed.NOTHING

    def collect_batch(
        self,
        cfg: TunerConfig,
        fs_hz: float,
        b: TelemetryBatch,
        start: int,
        terrain: list[int] | None,
    ) -> int:
        """While collecting at a known rate: take the batch's samples from ``start`` at once, up
        to what fills the window, if every one of them would be taken as :meth:`feed` takes it
        (β and command as the window's, assisting, no fault). Returns how many it took: 0 when
        one of them would not be (the caller then feeds them one by one, so that sample fails
        the window exactly as :meth:`feed` says). The station's per-sample feed was 18 % of its
        work at 64 devices (docs/benchmarks.md); the window after it is the same, field for field
        (tests/station/test_windowing.py)."""
        if self.phase != "collect":
            return 0
        end = min(len(b.t_s), start + round(cfg.window_s * fs_hz) - len(self.t))
        if end <= start:
            return 0
        k = end - start
        betas = b.beta[start:end]
        if (
            abs(max(betas) - self.beta) >= 1e-9
            or abs(min(betas) - self.beta) >= 1e-9
            or b.beta_cmd_seq[start:end].count(self.cmd_seq) != k
            or b.state[start:end].count(_ASSISTING) != k
            or b.fault[start:end].count(0) != k
        ):
            return 0
        self.t.extend(b.t_s[start:end])
        self.q_left.extend(b.q_left[start:end])
        self.q_right.extend(b.q_right[start:end])
        if terrain is not None:
            self.terrain.extend(terrain[start:end])
        self.swaps += sum([f & _SWAP for f in b.flags[start:end]])
        self.extending += sum([d < 0.0 for d in b.dq_filt_left[start:end]]) + sum(
            [d < 0.0 for d in b.dq_filt_right[start:end]]
        )
        return k

    def full(self, cfg: TunerConfig, fs_hz: float) -> bool:
        """``window_s`` of samples collected (what :meth:`feed` reports as :attr:`Feed.FULL`)."""
        return len(self.t) >= round(cfg.window_s * fs_hz)

    def context(self, rom_rad: float) -> Context:
        n = max(1, len(self.t))
        return Context(
            rom_deg=float(np.degrees(rom_rad)),
            cadence_spm=60.0 * self.swaps / max(1e-9, self.t[-1] - self.t[0]) if self.t else 0.0,
            stance_fraction=self.extending / (2.0 * n),
        )

    def score(self, cfg: TunerConfig, fs_hz: float, min_rom_rad: float) -> Score:
        """Objective of the collected window (paper §II-B: f = q_rom − q⃛_mean, weighted)."""
        f = features.window_features(
            np.asarray(self.q_left), np.asarray(self.q_right), fs_hz, window_s=cfg.jerk_window_s
        )
        ctx = self.context(f.rom_rad)
        if f.rom_rad < min_rom_rad:
            return Score(None, f.rom_rad, f.jerk_rad_s3, ctx, "standing still")
        obj = features.objective(
            f.rom_rad, f.jerk_rad_s3, w_rom=cfg.w_rom_per_rad, w_jerk=cfg.w_jerk_s3_per_rad
        )
        return Score(obj, f.rom_rad, f.jerk_rad_s3, ctx)

    def dominant_terrain(self) -> int | None:
        return int(np.bincount(self.terrain).argmax()) if self.terrain else None

"""Replaying recordings: re-running the recorded kinematics through the controller offline
(:func:`resimulate`), republishing a recording on Zenoh as if live (:func:`to_zenoh`), and showing
it in the Rerun viewer (:func:`to_rerun`)."""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from device.controller import Measurement, Mode, Output, Params, State, step
from ground_station.analysis import metrics
from ground_station.recording.quarantine import Skipped
from ground_station.recording.reader import in_range, iter_decoded
from ground_station.viewer.live import LiveView
from shared import protocol
from shared.collector import paused_gc
from shared.config import ControllerConfig
from shared.protocol import DeviceState

PROGRESS_S = 2.0
"""How often a paced replay reports its progress (issue #17: it was silent for its length)."""


class Resimulated(msgspec.Struct, frozen=True, kw_only=True):
    samples: int
    identical: bool
    """Commanded torques equal to the recorded ones, bit for bit."""
    max_abs_torque_diff_nm: float
    rms_torque_diff_nm: float
    recorded: dict[str, float]
    resimulated: dict[str, float]


def resimulate_controller(
    a: dict[str, np.ndarray], cfg: ControllerConfig, beta: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The controller over recorded encoder samples; (tau_cmd (n, 2), dq_filt (n, 2)).

    The mode per tick is what the device used: assist while it was assisting with β > 0,
    transparent otherwise; β is the recorded applied β unless ``beta`` overrides it.
    """
    p = Params.from_config(cfg)
    dt = 1.0 / cfg.loop_hz
    s = State()
    cols = [a[k].tolist() for k in ("q_left", "q_right", "dq_raw_left", "dq_raw_right")]
    betas = a["beta"].tolist()
    states = a["state"].tolist()
    assist, transparent = int(Mode.ASSIST), int(Mode.TRANSPARENT)
    assisting = int(DeviceState.ASSISTING)
    # The outputs as one list of tuples, made arrays once: a numpy row assignment per tick
    # cost as much as the controller's step (issue #19).
    out: list[Output] = []
    keep = out.append
    with paused_gc():
        for ql, qr, vl, vr, b_rec, state in zip(*cols, betas, states, strict=True):
            mode = assist if state == assisting and b_rec > 0.0 else transparent
            s, o = step(
                p, s, Measurement(ql, qr, vl, vr), b_rec if beta is None else beta, dt, mode
            )
            keep(o)
    if not out:
        return np.empty((0, 2)), np.empty((0, 2))
    o_arr = np.array(out, dtype=np.float64)
    fields = Output._fields
    tau = o_arr[:, [fields.index("tau_left"), fields.index("tau_right")]]
    filt = o_arr[:, [fields.index("dq_filt_left"), fields.index("dq_filt_right")]]
    return tau, filt


def _velocity(a: dict[str, np.ndarray]) -> np.ndarray:
    """The recorded hips' velocity, zero-phase, on the tick grid (issue #17): once for both
    torque traces (it does not depend on them)."""
    from ground_station.analysis.bouts import tick_grid, velocity  # noqa: PLC0415 (only when needed)

    q = np.column_stack([a["q_left"], a["q_right"]])
    return velocity(tick_grid(a["tick"], a["t_s"]), q)


def _torque_summary(tau: np.ndarray, dq: np.ndarray, mass_kg: float) -> dict[str, float]:
    """Power and peak torque of one torque trace over the recorded motion (recorded against
    re-simulated, side by side); each leg's areas its own (issue #17)."""
    p = dq * tau
    return {
        "negative_power_pct": metrics.negative_power_percent_per_leg(p) if np.any(p) else 0.0,
        "peak_torque_nm": float(np.abs(tau).max()),
        "peak_torque_nm_kg": float(np.abs(tau).max() / mass_kg),
        "mean_positive_power_w": float(np.maximum(p, 0.0).mean() * 2),
    }


def resimulate(
    a: dict[str, np.ndarray], cfg: ControllerConfig, beta: float | None, mass_kg: float
) -> tuple[Resimulated, np.ndarray]:
    tau_new, _ = resimulate_controller(a, cfg, beta)
    tau_rec = np.column_stack([a["tau_cmd_left"], a["tau_cmd_right"]])
    diff = tau_new - tau_rec
    dq = _velocity(a)
    return (
        Resimulated(
            samples=int(tau_rec.shape[0]),
            identical=bool(np.array_equal(tau_new, tau_rec)),
            max_abs_torque_diff_nm=float(np.abs(diff).max()),
            rms_torque_diff_nm=float(np.sqrt(np.mean(diff**2))),
            recorded=_torque_summary(tau_rec, dq, mass_kg),
            resimulated=_torque_summary(tau_new, dq, mass_kg),
        ),
        tau_new,
    )


MATCH_TIMEOUT_S = 2.0
"""How long a replay waits for a subscriber to match its publishers before it sends anyway."""


def _matched(pub: zenoh.Publisher) -> bool:
    """Whether a subscriber matches ``pub`` (zenoh 1.10 returns a MatchingStatus; its type stub
    says bool)."""
    status = pub.matching_status
    return bool(getattr(status, "matching", status))


def to_zenoh(
    path: Path,
    session: zenoh.Session,
    *,
    speed: float = 1.0,
    prefix: str | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    skipped: Skipped | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Republish a recording on its original keys (or under ``prefix``), spaced as recorded
    (``speed`` 1 = real time, 0 = as fast as possible). Returns the number of messages sent.
    Messages that do not decode are not sent (counted in ``skipped``); ``progress(sent, total)``
    is called about every ``PROGRESS_S`` seconds. Sending starts once a subscriber matches the
    publishers (at most :data:`MATCH_TIMEOUT_S` later)."""
    pubs: dict[str, zenoh.Publisher] = {}
    # Read (and decompress) the selected range first, so that no chunk boundary or garbage
    # collection lands between two messages that are due a millisecond apart.
    skipped = skipped if skipped is not None else Skipped()
    selected = [(rel, m.topic, m.data) for rel, m, _ in iter_decoded(path, skipped, start_s, end_s)]
    # Every publisher before the first message: declaring one takes milliseconds, which would
    # land between two messages due 20 ms apart.
    for _, topic, _ in selected:
        key = topic if prefix is None else f"{prefix.rstrip('/')}/{topic}"
        if key not in pubs:
            pubs[key] = session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
    # Until a subscriber on the other end matches one of them (its routes to us are up), at most
    # MATCH_TIMEOUT_S: a replay into nothing still runs (the caller warns that no peer is there).
    deadline = clock() + MATCH_TIMEOUT_S
    while pubs and clock() < deadline and not any(_matched(p) for p in pubs.values()):
        sleep(0.01)
    sent = 0
    gc.collect()
    t0_wall = clock()
    next_report = t0_wall + PROGRESS_S
    try:
        with paused_gc():
            for rel, topic, data in selected:
                if speed > 0:
                    due = t0_wall + (rel - (start_s or 0.0)) / speed
                    wait = due - clock()
                    if wait > 0.0005:
                        sleep(wait - 0.0003)
                    while clock() < due:
                        pass
                key = topic if prefix is None else f"{prefix.rstrip('/')}/{topic}"
                pubs[key].put(data)
                sent += 1
                if progress is not None and clock() >= next_report:
                    progress(sent, len(selected))  # a print, once in PROGRESS_S
                    next_report += PROGRESS_S
    finally:
        for pub in pubs.values():
            pub.undeclare()
    return sent


def to_rerun(
    path: Path,
    view: LiveView,
    *,
    speed: float = 0.0,
    start_s: float | None = None,
    end_s: float | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    skipped: Skipped | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Show a recording in Rerun exactly as the station showed it live: the same entities and
    blueprint (``ground_station.viewer.live``). ``speed`` 0 logs it all at once (saving an .rrd);
    1 paces it as recorded, for watching. Returns the number of messages shown; those that do not
    decode are skipped, counted in ``skipped``. ``progress(shown, total)`` is called about every
    ``PROGRESS_S`` seconds, as :func:`to_zenoh` does (``total``: the messages in the range,
    counted in a first pass over the file when ``progress`` is given)."""
    shown = 0
    total = sum(1 for _ in in_range(path, start_s, end_s, Skipped())) if progress else 0
    t0_wall = clock()
    next_report = t0_wall + PROGRESS_S
    skipped = skipped if skipped is not None else Skipped()
    for rel, m, msg in iter_decoded(path, skipped, start_s, end_s):
        if speed > 0:
            wait = t0_wall + (rel - (start_s or 0.0)) / speed - clock()
            if wait > 0:
                sleep(wait)
        dev = m.topic.split("/")[1]
        if isinstance(msg, protocol.TelemetryBatch):
            view.telemetry(msg)
        elif isinstance(msg, protocol.Status):
            view.status(msg)
        elif isinstance(msg, protocol.Event):
            view.event(msg)
        elif isinstance(msg, protocol.TunerWindow):
            view.window(msg)
        elif isinstance(msg, protocol.BetaCommand | protocol.ModeCommand):
            view.command(dev, msg)
        shown += 1
        if progress is not None and clock() >= next_report:
            progress(shown, total)
            next_report += PROGRESS_S
    return shown

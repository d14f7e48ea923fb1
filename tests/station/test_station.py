"""The ground station: its core without Zenoh (windows at the device's loop rate, scoring, β
commands, observing, a lost device), and its link over real Zenoh sessions in this process
(sequence gaps, bad telemetry rejected)."""

from __future__ import annotations

import itertools
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from device.controller import Flag
from ground_station.bench import samples
from ground_station.station import features
from ground_station.station.core import FIELDS, StationCore
from ground_station.station.link import Station
from ground_station.station.windowing import STAGGER_S, Window
from shared import keys, protocol
from shared.config import ControllerConfig, StationConfig, ZenohConfig
from shared.protocol import DeviceState
from shared.transport import open_session
from tests.helpers.system import endpoint, free_port, wait_for


def batch(seq: int, n: int = 10) -> protocol.TelemetryBatch:
    t0 = (seq - 1) * n
    z = [0.0] * n
    return protocol.TelemetryBatch(
        seq=seq, t_mono_s=time.monotonic(), device_id="exo9", tick0=t0,
        t_s=[(t0 + i) * 0.002 for i in range(n)], q_left=z, q_right=z, dq_raw_left=z,
        dq_raw_right=z, dq_filt_left=z, dq_filt_right=z, stance=[0] * n, tau_cmd_left=z,
        tau_cmd_right=z, tau_applied_left=z, tau_applied_right=z, beta=[1.75] * n,
        beta_cmd_seq=[0] * n, flags=[0] * n, fault=[0] * n, state=[1] * n,
    )  # fmt: skip


def test_every_gap_is_counted_and_bad_telemetry_rejected(tmp_path: Path) -> None:
    port = free_port()
    gs_session = open_session(ZenohConfig(listen=[endpoint(port)]))
    dev_session = open_session(ZenohConfig(connect=[endpoint(port)]))
    station = Station(StationConfig(), gs_session, study_dir=tmp_path, out_dir=tmp_path / "o")
    pub = dev_session.declare_publisher(
        keys.telemetry("exo9"), congestion_control=zenoh.CongestionControl.BLOCK
    )
    # The device's configuration queryable (device/link.py), as device/cli.py answers it.
    reply = b'{"device": {"device_id": "exo9", "controller": {"loop_hz": 1000.0}}, "backend": {}}'
    config = dev_session.declare_queryable(
        keys.config("exo9"), lambda q: q.reply(q.key_expr, reply)
    )
    try:
        # The station's subscriber is declared on the device's session once this is true.
        wait_for("the station's subscriber", lambda: pub.matching_status.matching, 10.0)
        for seq in (1, 2, 4, 5, 9, 10):  # missing 3, 6, 7, 8: two gaps, four batches
            pub.put(protocol.TELEMETRY.encode(batch(seq)))
        pub.put(b'{"v": 1, "seq": 11}')
        pub.put(protocol.TELEMETRY.encode(batch(12)).replace(b'"device_id":"exo9"',
                                                             b'"device_id":"exo8"'))  # fmt: skip

        def done() -> bool:
            station.poll()
            tr = station.tracks.get("exo9")
            return bool(tr and tr.batches == 6 and sum(station.rejected.values()) == 2)

        wait_for("six batches and two rejections", done, 10.0)
        tr = station.tracks["exo9"]
        assert tr.gaps == 2
        assert tr.missing_batches == 4
        assert tr.samples == 60
        assert station.rejected == {"schema": 1, "wrong_device": 1}
        # The station asked its tuner for a first β and published it for the device.
        assert tr.window is not None
        assert 1.0 <= tr.window.beta <= 2.5
        # Its journal is fsynced once, after the β went out, not per record before it (by the
        # station's syncer thread, off its loop).
        assert tr.tuner is not None
        assert tr.tuner._defer_sync
        assert station.core.syncer is not None
        tuner = tr.tuner
        wait_for("the journal fsynced", lambda: not tuner._journal.unsynced, 10.0)
        # The device's loop rate is its configuration's, asked for when it appeared.
        wait_for("the configuration", lambda: station.poll() >= 0 and tr.rate.configured, 10.0)
        assert tr.rate.hz == 1000.0
    finally:
        config.undeclare()
        pub.undeclare()
        station.close()
        dev_session.close()
        gs_session.close()


# -- the core, without Zenoh ----------------------------------------------------------------------


class Outbox:
    """What the core publishes, kept."""

    def __init__(self) -> None:
        self.commands: list[tuple[str, protocol.BetaCommand]] = []
        self.windows: list[tuple[protocol.TunerWindow, Window]] = []

    def beta(self, device_id: str, cmd: protocol.BetaCommand, after_s: float | None) -> None:
        self.commands.append((device_id, cmd))

    def window(self, rec: protocol.TunerWindow, window: Window) -> None:
        self.windows.append((rec, window))


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Walker:
    """A device walking (hip angles ±0.5 rad at 1 Hz, a stance swap every half stride) at
    ``loop_hz``, applying each β command it is given at once, in batches of ``batch`` ticks."""

    def __init__(self, loop_hz: float, device_id: str = "exo9", batch: int = 10) -> None:
        self.fs, self.device_id, self.n = loop_hz, device_id, batch
        self.tick = 0
        self.seq = 0
        self.beta, self.cmd_seq = 1.75, 0

    def apply(self, cmd: protocol.BetaCommand) -> None:
        self.beta, self.cmd_seq = cmd.beta, cmd.seq

    def batch(self, clock: Clock) -> protocol.TelemetryBatch:
        n, k0 = self.n, self.tick
        t = [(k0 + i) / self.fs for i in range(n)]
        q = [0.5 * math.sin(2 * math.pi * x) for x in t]
        dq = [math.pi * math.cos(2 * math.pi * x) for x in t]
        half = round(self.fs / 2)
        self.tick += n
        self.seq += 1
        clock.t = 100.0 + t[-1]
        return protocol.TelemetryBatch(
            seq=self.seq, t_mono_s=clock.t, device_id=self.device_id, tick0=k0, t_s=t,
            q_left=q, q_right=[-x for x in q], dq_raw_left=dq, dq_raw_right=[-x for x in dq],
            dq_filt_left=dq, dq_filt_right=[-x for x in dq], stance=[0] * n,
            tau_cmd_left=[0.0] * n, tau_cmd_right=[0.0] * n, tau_applied_left=[0.0] * n,
            tau_applied_right=[0.0] * n, beta=[self.beta] * n, beta_cmd_seq=[self.cmd_seq] * n,
            flags=[int(Flag.SWAP) if (k0 + i) % half == 0 else 0 for i in range(n)],
            fault=[0] * n, state=[int(DeviceState.ASSISTING)] * n,
        )  # fmt: skip


def walk(core: StationCore, out: Outbox, dev: Walker, clock: Clock, seconds: float) -> None:
    """``seconds`` of telemetry into the core; each β it commands is applied by the device."""
    applied = 0
    for _ in range(round(seconds * dev.fs / dev.n)):
        core.telemetry(dev.batch(clock))
        for _, cmd in out.commands[applied:]:
            dev.apply(cmd)
        applied = len(out.commands)


def tuning_core(tmp_path: Path, **kw: Any) -> tuple[StationCore, Outbox, Clock]:
    out, clock = Outbox(), Clock()
    core = StationCore(StationConfig(), out, study_dir=tmp_path, clock=clock, **kw)
    return core, out, clock


def test_core_counts_gaps_and_publishes_first_beta_before_syncing(tmp_path: Path) -> None:
    core, out, clock = tuning_core(tmp_path)
    dev = Walker(500.0)
    try:
        for seq in (1, 2, 4, 5, 9, 10):  # missing 3, 6, 7, 8: two gaps, four batches
            dev.seq = seq - 1
            core.telemetry(dev.batch(clock))
        tr = core.tracks["exo9"]
        assert (tr.gaps, tr.missing_batches, tr.samples, tr.batches) == (2, 4, 60, 6)
        assert set(FIELDS) <= set(protocol.SAMPLE_FIELDS)
        # The device's first β went out once, then the journal was fsynced (not per record).
        assert [d for d, _ in out.commands] == ["exo9"]
        cmd = out.commands[0][1]
        assert tr.window is not None
        assert (cmd.beta, cmd.seq, cmd.trial) == (tr.window.beta, tr.window.cmd_seq, 0)
        assert tr.tuner is not None
        assert tr.tuner._defer_sync
        assert not tr.tuner._journal.unsynced
    finally:
        core.close()


def test_a_slow_journal_fsync_does_not_hold_up_the_station(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the syncer (the live station's), the fsync after a β is published runs on its own
    thread: while it is stuck (a disk stalling for seconds) the station goes on taking in the
    device's telemetry and filling its window; once the disk answers, the journal is durable,
    the stage counts the time it was stuck, and tuning goes on."""
    gate = threading.Event()
    real_fsync = os.fsync

    def stuck_on_the_syncer(fd: int) -> None:
        if threading.current_thread().name == "negdamp-journal-sync":
            assert gate.wait(30.0), "the test never released the disk"
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", stuck_on_the_syncer)
    core, out, clock = tuning_core(tmp_path, background_sync=True)
    assert core.syncer is not None
    dev = Walker(500.0)
    try:
        walk(core, out, dev, clock, 1.0)  # the first β goes out; its fsync sticks
        tr = core.tracks["exo9"]
        assert tr.tuner is not None
        assert tr.window is not None
        assert tr.batches == 50  # every batch of that second taken in meanwhile
        assert tr.window.phase == "collect"
        assert len(tr.window.t) > 0
        assert tr.tuner._journal.unsynced
        assert len(tr.stages_s["journal"]) == 0
        published, released = out.commands[0][1].t_mono_s, clock.t
        gate.set()
        core.syncer.wait()
        assert not tr.tuner._journal.unsynced
        walk(core, out, dev, clock, 4.0)
        assert tr.windows_scored >= 1
        assert len(out.commands) >= 2
        stages = tr.stages_s["journal"].values()
        assert len(stages) >= 1
        # Publication → durable: at least the time the disk was stuck (the core's clock).
        assert released - published > 0.9
        assert stages[0] >= released - published
        assert core.syncer.failures == 0
    finally:
        gate.set()
        core.close()
    assert not core.syncer._thread.is_alive()


@pytest.mark.parametrize("configured", [True, False])
@pytest.mark.parametrize("loop_hz", [500.0, 1000.0])
def test_windows_are_the_devices_loop_rate(
    tmp_path: Path, loop_hz: float, configured: bool
) -> None:
    """2 s windows are 2 s of the device's own ticks, scored with its own dt, at 500 or 1000 Hz,
    from the device's configuration or (nothing answered) its samples' clock."""
    core, out, clock = tuning_core(tmp_path)
    dev = Walker(ControllerConfig(loop_hz=loop_hz).loop_hz)
    try:
        if configured:
            core.device_config(dev.device_id, ControllerConfig(loop_hz=loop_hz).loop_hz)
        walk(core, out, dev, clock, 8.0)
        tr = core.tracks[dev.device_id]
        assert tr.rate.hz == loop_hz
        scored = [(rec, w) for rec, w in out.windows if rec.state == "scored"]
        assert len(scored) >= 2
        cfg = StationConfig().tuner
        for rec, w in scored:
            assert len(w.t) == round(cfg.window_s * loop_hz)  # 1000 or 2000 samples
            assert rec.t_end_s - rec.t_start_s == pytest.approx(cfg.window_s - 1 / loop_hz)
            assert w.t[0] - w.applied_t == pytest.approx(cfg.settle_s, abs=1.01 / loop_hz)
            f = features.window_features(w.q_left, w.q_right, loop_hz, window_s=cfg.jerk_window_s)
            assert rec.rom_rad == f.rom_rad
            assert rec.jerk_rad_s3 == f.jerk_rad_s3
            # ±0.5 rad at 1 Hz: ROM 1 rad, mean |jerk| A(2πf)³·2/π (features' own check).
            assert rec.rom_rad == pytest.approx(1.0, abs=1e-3)
            assert rec.jerk_rad_s3 == pytest.approx(
                0.5 * (2 * math.pi) ** 3 * 2 / math.pi, rel=1e-3
            )
            assert rec.next_beta is not None
        # Every window's end commanded the next trial's β, which the device then applied.
        assert len(out.commands) == len(out.windows) + 1
        assert core.device_summary(tr)["windows_scored"] == len(scored)
    finally:
        core.close()


def test_devices_that_start_together_have_their_windows_end_apart(tmp_path: Path) -> None:
    """Four devices started on the same tick, batch for batch: the first device's windows are a
    lone device's (settle_s), each further device's first window settles STAGGER_S longer than
    the one before, later windows settle settle_s again, so their windows keep ending apart
    rather than all at once (where the station scored them one after another)."""
    core, out, clock = tuning_core(tmp_path)
    devs = [Walker(500.0, device_id=f"exo{i}") for i in range(1, 5)]
    by_id = {d.device_id: d for d in devs}
    cfg = StationConfig().tuner
    applied = 0
    try:
        for d in devs:
            core.device_config(d.device_id, 500.0)
        for _ in range(round(9.0 * 500.0 / 10)):
            for d in devs:
                core.telemetry(d.batch(clock))
            for dev_id, cmd in out.commands[applied:]:
                by_id[dev_id].apply(cmd)
            applied = len(out.commands)
        ends: dict[str, list[float]] = {d.device_id: [] for d in devs}
        for k, d in enumerate(devs):
            mine = [w for rec, w in out.windows if rec.device_id == d.device_id]
            assert len(mine) >= 3, (d.device_id, len(mine))
            settles = [w.t[0] - w.applied_t for w in mine]
            assert settles[0] == pytest.approx(cfg.settle_s + k * STAGGER_S, abs=1.01 / 500.0)
            assert settles[1:] == pytest.approx([cfg.settle_s] * (len(mine) - 1), abs=1.01 / 500)
            ends[d.device_id] = [w.t[-1] for w in mine]
        for i in range(3):  # window by window, the devices' ends stay STAGGER_S apart
            at = sorted(e[i] for e in ends.values())
            assert min(b - a for a, b in itertools.pairwise(at)) >= STAGGER_S - 0.0021
    finally:
        core.close()


def test_observing_core_follows_the_wire_and_commands_nothing(tmp_path: Path) -> None:
    core, out, clock = tuning_core(tmp_path, observe=True)
    dev = Walker(500.0)
    core.device_config(dev.device_id, 500.0)
    cmd = protocol.BetaCommand(seq=4, t_mono_s=0.0, epoch=1, beta=2.0, trial=7)
    core.command(dev.device_id, cmd)
    tr = core.tracks[dev.device_id]
    opened = tr.window
    core.command(dev.device_id, cmd)  # re-sent: the same trial, the same window
    assert tr.window is opened
    dev.apply(cmd)
    walk(core, out, dev, clock, 3.0)
    assert out.commands == []
    assert [(r.state, r.trial, r.beta) for r, _ in out.windows] == [("scored", 7, 2.0)]
    assert tr.tuner is None
    assert tr.window is None  # until the next command is seen
    assert core.device_summary(tr)["trials"] is None
    core.close()


def test_lost_device_fails_its_open_window_and_waiting_resends(tmp_path: Path) -> None:
    core, out, clock = tuning_core(tmp_path)
    dev = Walker(500.0)
    try:
        core.device_config(dev.device_id, 500.0)
        walk(core, out, dev, clock, 1.0)  # applied, settling or collecting
        core.alive(dev.device_id, False)
        assert [(r.state, r.reason) for r, _ in out.windows] == [("failed", "device lost")]
        tr = core.tracks[dev.device_id]
        assert not tr.alive
        assert tr.failed_reasons == {"device lost": 1}
        # The next trial waits for its β to show; unapplied, it is re-sent every RESEND_S.
        sent = len(out.commands)
        for _ in range(60):  # 1.2 s of telemetry that never shows the new β
            core.telemetry(dev.batch(clock))
        assert len(out.commands) == sent + 1
        assert out.commands[-1][1].seq == out.commands[-2][1].seq
    finally:
        core.close()


def test_the_station_says_loudly_when_a_device_does_not_see_its_token(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Denied liveliness (e.g. by access control) is silent in Zenoh: the device's status lists
    the sessions it sees, and the station checks that its own is among them."""
    core, _, clock = tuning_core(tmp_path)
    try:
        core.status("exo9", samples.status(device_id="exo9", station_epochs=[core.epoch]))
        assert not core.tracks["exo9"].token_unseen
        for _ in range(16):  # 5 Hz, 3.2 s: the device lists another session only
            clock.t += 0.2
            core.status("exo9", samples.status(device_id="exo9", station_epochs=[core.epoch + 1]))
        tr = core.tracks["exo9"]
        assert tr.token_unseen
        assert "STATION TOKEN NOT SEEN BY DEVICE" in core.status_line(tr)
        assert core.device_summary(tr)["station_token_seen"] is False
        assert any(
            "has not seen this station's liveliness token" in r.message for r in caplog.records
        )
        clock.t += 0.2
        core.status("exo9", samples.status(device_id="exo9", station_epochs=[core.epoch]))
        assert not tr.token_unseen
        assert core.device_summary(tr)["station_token_seen"] is True
    finally:
        core.close()


def test_an_observer_expects_no_token_to_be_seen(tmp_path: Path) -> None:
    core, _, clock = tuning_core(tmp_path, observe=True)
    try:
        for _ in range(30):
            clock.t += 0.2
            core.status("exo9", samples.status(device_id="exo9", station_epochs=[]))
        assert not core.tracks["exo9"].token_unseen
    finally:
        core.close()


def test_a_beta_command_left_unapplied_is_reported(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    core, out, clock = tuning_core(tmp_path)
    dev = Walker(500.0)
    try:
        for _ in range(int(7.0 * 500 / 10)):  # 7 s of telemetry that never shows the β applied
            core.telemetry(dev.batch(clock))
        assert len(out.commands) >= 5  # re-sent every second
        errors = [r for r in caplog.records if "has not applied β command" in r.message]
        assert len(errors) == 1  # once per device
        assert core.tracks["exo9"].unapplied_warned
    finally:
        core.close()

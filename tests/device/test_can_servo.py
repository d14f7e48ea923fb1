"""The CAN servo backend against emulated servos on python-can's virtual bus
(docs/can-servo.md): start-up checks, faults and their reasons on the wire, shutdown, selection by
name, one 20 s run of the 500 Hz loop accounting for every frame (beside the sim backend's, for the
bench's late-tick criterion), and `negdamp device` over the emulated servos on loopback Zenoh."""

from __future__ import annotations

import itertools
import json
import re
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from device.backends.can_servo import (
    CanServoBackend,
    CanServoError,
    EmulatedServos,
    open_emulated,
)
from device.backends.can_servo.protocol import CMD_MOTOR_OFF, CMD_TORQUE
from device.backends.sim import SimBackend
from device.controller import Fault
from device.memory_link import MemoryLink
from device.rt import CpuLatencyRequest, set_realtime
from device.runtime import DeviceCore, run_loop
from device.timing import FakeClock, LoopTimer, MonotonicClock, TimingStats
from ground_station.bench.baselines import LATE_RATIO_MAX, late_ratio_to
from shared import protocol
from shared.config import DEFAULT_SUBJECT, CanServoConfig, DeviceConfig, default_course
from shared.protocol import DeviceState
from tests.conftest import negdamp
from tests.helpers.system import (
    Observer,
    Proc,
    endpoint,
    free_port,
    processes,
    wait_listening,
)

DT = 0.002
_names = itertools.count()


@pytest.fixture
def rig() -> Iterator[tuple[DeviceCore, CanServoBackend, EmulatedServos, MemoryLink]]:
    """A device core assisting at fixed β over the backend and its emulated servos; the test
    steps it by hand (its own times: nothing waits on them)."""
    backend, servos = open_emulated(
        CanServoConfig(), loop_hz=500.0, subject=DEFAULT_SUBJECT, course=default_course()
    )
    link = MemoryLink()
    core = DeviceCore(DeviceConfig(start_mode="fixed"), backend, link, 0.0)
    yield core, backend, servos, link
    backend.close()


def _steps(core: DeviceCore, n: int) -> None:
    for _ in range(n):
        core.step(core.tick * DT)


def _walk_until_torque(core: DeviceCore, servos: EmulatedServos) -> None:
    """Step until both commanded currents are non-zero (the person walking, β assisting)."""
    for _ in range(3000):
        _steps(core, 1)
        if servos._iq[0] and servos._iq[1]:
            return
    raise AssertionError("the device never commanded torque")


def _clear(core: DeviceCore, link: MemoryLink, seq: int) -> None:
    msg = protocol.ModeCommand(seq=seq, t_mono_s=0.0, epoch=1, mode=protocol.Mode.CLEAR_FAULT)
    link.priority.append(protocol.MODE_COMMAND.encode(msg))


def _silent(s: EmulatedServos) -> None:
    s.silent.add(1)


def _late(s: EmulatedServos) -> None:
    s.latency_s = 0.0025


def _error_frame(s: EmulatedServos) -> None:
    s.error_frames_next = 1


def _bus_off(s: EmulatedServos) -> None:
    s.bus_off_next = True


def _hot(s: EmulatedServos) -> None:
    s.temperature_c[0] = 85


def _jump(s: EmulatedServos) -> None:
    s.jump_counts[1] = 4000  # 4000 rotor counts at 1:9 = 0.17 rad at the hip, above 0.1


def _undo(s: EmulatedServos) -> None:
    s.silent.clear()
    s.latency_s = 0.0
    s.temperature_c = [35, 35]


def _status(core: DeviceCore) -> protocol.Status:
    """The core's status as a remote reader decodes it."""
    st = core.status(core.tick * DT, LoopTimer(DT, clock=FakeClock()).stats(), 0.0)
    return protocol.STATUS.decode(protocol.STATUS.encode(st))


_LATE = r"late reply \(motor {}\): \d+\.\d\d ms after its command"


@pytest.mark.parametrize(
    ("inject", "cause", "bits"),
    [
        (_silent, re.escape("no reply (motor 2)"), Fault.ENCODER),
        (_late, f"{_LATE.format(1)}; {_LATE.format(2)}", Fault.ENCODER),  # both replies late
        (_error_frame, re.escape("error frame: error class 0x4"), Fault.ENCODER),
        (_bus_off, re.escape("bus-off: error class 0x40"), Fault.ENCODER),
        (_hot, re.escape("over-temperature (motor 1): 85 °C"), Fault.ENCODER),
        (_jump, None, Fault.ENCODER_JUMP),  # the controller's own check: no backend reason
    ],
)
def test_a_fault_gives_zero_torque_within_one_tick_latched_until_cleared(
    rig: tuple[DeviceCore, CanServoBackend, EmulatedServos, MemoryLink],
    inject: Callable[[EmulatedServos], None],
    cause: str | None,
    bits: Fault,
) -> None:
    core, _, servos, link = rig
    _walk_until_torque(core, servos)
    assert _status(core).fault_reason is None
    inject(servos)
    _steps(core, 1)  # this tick's frames carry the fault's cause
    _steps(core, 1)  # its read sees it: the command it sends is zero
    assert servos._iq == [0, 0]
    assert core.state is DeviceState.FAULT
    assert core.law.fault & bits
    # The reason leaves the process: in the state event and, while latched, the status.
    events = [m.message for k, m in link.messages if k == "events"]  # type: ignore[attr-defined]
    head = f"assisting → fault: controller fault bits {core.law.fault}"
    want = re.escape(head) + ("" if cause is None else f": {cause}")
    assert re.fullmatch(want, events[-1]), (events[-1], want)
    reason = _status(core).fault_reason
    assert reason is None if cause is None else re.fullmatch(cause, reason or ""), reason
    _undo(servos)
    _steps(core, 50)  # the cause gone, the fault stays latched: zero torque
    assert core.state is DeviceState.FAULT
    assert servos._iq == [0, 0]
    assert _status(core).fault_reason == reason  # the first cause, kept while latched
    _clear(core, link, 1)
    _steps(core, 2)
    assert core.state is not DeviceState.FAULT
    assert core.law.fault == 0
    assert _status(core).fault_reason is None


def test_a_dropped_reply_is_counted_and_faults(
    rig: tuple[DeviceCore, CanServoBackend, EmulatedServos, MemoryLink],
) -> None:
    core, backend, servos, _ = rig
    _steps(core, 10)
    servos.drop_next[0] = 1
    _steps(core, 2)
    assert backend.counts.missing == [1, 0]
    assert core.state is DeviceState.FAULT
    assert backend.fault_reason == "no reply (motor 1)"


def test_the_samples_are_the_plant_s_motion_in_joint_units(
    rig: tuple[DeviceCore, CanServoBackend, EmulatedServos, MemoryLink],
) -> None:
    _, backend, servos, _ = rig
    for _ in range(300):
        backend.read()
        backend.write(2.0, -3.0)
    truth = servos.sim.read()  # the plant after the last command
    m = backend.read()
    # One rotor count at 1:9 is 2π/(16384·9) = 4.3e-5 rad; 1 dps of rotor is 1.9e-3 rad/s.
    assert m.q_left == pytest.approx(truth.q_left, abs=5e-5)
    assert m.q_right == pytest.approx(truth.q_right, abs=5e-5)
    assert m.dq_left == pytest.approx(truth.dq_left, abs=2e-3)
    assert m.tau_applied_left == pytest.approx(truth.tau_applied_left, abs=0.02)
    assert m.tau_applied_right == pytest.approx(truth.tau_applied_right, abs=0.02)
    assert m.encoder_ok


def _bare(
    configure: Callable[[EmulatedServos], None],
) -> tuple[CanServoBackend, EmulatedServos]:
    cfg = CanServoConfig(interface="virtual", channel=f"t-{next(_names)}", startup_timeout_s=0.02)
    sim = SimBackend(DEFAULT_SUBJECT, default_course())
    servos = EmulatedServos(cfg.channel, cfg, sim)
    configure(servos)
    servos.start()
    bus = can.Bus(channel=cfg.channel, interface="virtual")
    return CanServoBackend(cfg, bus, on_close=servos.stop), servos


def test_start_up_refuses_a_motor_that_does_not_answer_or_reports_an_error() -> None:
    backend, _ = _bare(lambda s: s.silent.add(1))
    with pytest.raises(CanServoError, match=r"motor 2 \(CAN id 0x142\) did not answer"):
        backend.start()
    backend.close()
    backend, _ = _bare(lambda s: setattr(s, "error_state", 0x08))
    with pytest.raises(CanServoError, match="motor 1: over-temperature protection"):
        backend.start()
    backend.close()


def test_start_up_reads_the_zero_offsets_and_shutdown_sends_zero_then_off() -> None:
    backend, servos = _bare(lambda s: None)
    backend.start()
    assert backend.servo_offsets == [5000, 11000]
    assert servos.received[(0, CMD_TORQUE)] == 1  # the start-up zero-torque command
    backend.read()
    backend.write(5.0, 5.0)
    assert servos._iq != [0, 0]
    backend.close()
    backend.close()  # idempotent
    assert servos._iq == [0, 0]
    assert servos.received[(0, CMD_MOTOR_OFF)] == servos.received[(1, CMD_MOTOR_OFF)] == 1
    assert servos.received[(0, CMD_TORQUE)] == 3  # start-up, the write, the shutdown's zero


def test_the_device_command_selects_the_backend_and_refuses_a_silent_bus() -> None:
    r = negdamp(
        "device", "--backend", "can-servo", "--can-interface", "virtual",
        "--can-channel", "nobody-here", "--motor-ids", "3", "4", "--duration", "1",
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "motor 3 (CAN id 0x143) did not answer command 0x9A" in r.stderr
    assert "Traceback" not in r.stderr
    r = negdamp("device", "--backend", "can-servo", "--motor-ids", "1", "1")
    assert r.returncode == 2
    assert "motor_ids must differ" in r.stderr


# --- one 20 s run at 500 Hz, shared ---------------------------------------------------------


ROUNDS = 4
"""Rounds of the 20 s comparison (:func:`run20`)."""


@pytest.fixture(scope="module")
def run20() -> dict[str, object]:
    """20 s of the live loop (real clock, 500 Hz) stepping a device over the emulated CAN servos,
    and 20 s stepping one over the simulator, the bench's comparison in the same run: one after
    the other, each run on a timer of its own (neither's ticks wait on the other's), interleaved
    in :data:`ROUNDS` rounds of sim, CAN, sim (2.5 s, 5 s, 2.5 s), so that the host's slow
    stretches — steal of a few seconds on this shared VM, which the loop's SCHED_FIFO does not
    shield — fall on both alike. (With one 20 s CAN run between two 10 s sim runs, the CAN run
    alone caught such a stretch in 1 of 3 fresh-clone runs: 17–18 late ticks against 0. Under an
    even load, two CPU hogs beside the loop, the two had 4 and 3.)"""
    backend, servos = open_emulated(
        CanServoConfig(), loop_hz=500.0, subject=DEFAULT_SUBJECT, course=default_course()
    )
    sim = SimBackend(DEFAULT_SUBJECT, default_course(), chunk_s=0.5, prefetch=True)
    clock = MonotonicClock()
    link = MemoryLink()
    core, sim_core = (
        DeviceCore(DeviceConfig(device_id=d, start_mode="fixed"), b, lk, clock.now())
        for d, b, lk in (("can", backend, link), ("sim", sim, MemoryLink(keep=0)))
    )
    sim_timing, can_timing = [], []
    try:
        for _ in range(ROUNDS):
            sim_timing.append(_run(sim_core, clock, 20.0 / ROUNDS / 2))
            can_timing.append(_run(core, clock, 20.0 / ROUNDS))
            sim_timing.append(_run(sim_core, clock, 20.0 / ROUNDS / 2))
    finally:
        backend.close()
        sim.close()
    return {
        "core": core,
        "backend": backend,
        "servos": servos,
        "can_timing": can_timing,
        "link": link,
        "sim_core": sim_core,
        "sim_timing": sim_timing,
    }


def _run(core: DeviceCore, clock: MonotonicClock, seconds: float) -> TimingStats:
    """``seconds`` more of ``run_loop`` over ``core`` on a thread and a timer of their own, as
    `negdamp device` runs it; the timer's figures."""
    sys_interval = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)  # as `negdamp device` does
    timer = LoopTimer(DT, clock=clock, before_spin=core.warm)
    until_s = core.tick * DT + seconds  # run_loop counts the core's ticks from its first
    stop = threading.Event()
    failed: list[BaseException] = []

    def loop() -> None:  # as `negdamp device` runs it: SCHED_FIFO and wake-up latency held, if
        set_realtime()  # permitted (each says why not, otherwise; the run goes on without)
        try:
            with CpuLatencyRequest(0):
                run_loop([core], timer, clock, duration_s=until_s, should_stop=stop)
        except BaseException as exc:  # re-raised on the test's thread
            failed.append(exc)

    thread = threading.Thread(target=loop, name=f"loop-{core.cfg.device_id}")
    try:
        thread.start()
        thread.join(timeout=3.0 * seconds)
        stop.set()
        thread.join(timeout=5.0)
        if failed:
            raise failed[0]
        assert not thread.is_alive(), f"the loop over {core.cfg.device_id} did not end"
    finally:
        sys.setswitchinterval(sys_interval)
    return timer.stats()


@pytest.mark.slow
def test_20_s_at_500_hz_every_frame_accounted_for(run20: dict[str, object]) -> None:
    core: DeviceCore = run20["core"]  # type: ignore[assignment]
    backend: CanServoBackend = run20["backend"]  # type: ignore[assignment]
    servos: EmulatedServos = run20["servos"]  # type: ignore[assignment]
    assert core.tick == 10_000
    c = backend.counts
    for leg in (0, 1):
        # The start-up command, one per tick, the shutdown's zero: each reached its servo.
        assert c.commands[leg] == 1 + 10_000
        assert servos.received[(leg, CMD_TORQUE)] == c.commands[leg] + 1
        # Each was answered; every reply but the last tick's (read by no later tick) was taken
        # on time by the next read.
        assert servos.replied[(leg, CMD_TORQUE)] == c.commands[leg] + 1
        assert c.replies[leg] == c.commands[leg] - 1
        assert c.late[leg] == c.missing[leg] == 0
    assert c.stale == c.malformed == c.error_frames == c.send_failures == c.other == 0
    assert not backend.faults
    assert core.state is DeviceState.ASSISTING
    assert servos.advances == c.commands[0] + 1  # the plant advanced once per tick's pair


POISSON_ZERO_95 = 3
"""Late ticks indistinguishable from none at 95 % (a Poisson count of 0: upper bound ≈ 3.0)."""


@pytest.mark.slow
def test_20_s_late_ticks_within_the_bench_criterion_beside_the_sim(
    run20: dict[str, object],
) -> None:
    can_core: DeviceCore = run20["core"]  # type: ignore[assignment]
    sim_core: DeviceCore = run20["sim_core"]  # type: ignore[assignment]
    can_runs: list[TimingStats] = run20["can_timing"]  # type: ignore[assignment]
    sim_runs: list[TimingStats] = run20["sim_timing"]  # type: ignore[assignment]
    sim_ticks = sum(s.ticks for s in sim_runs)
    sim_late = sum(s.late_ticks for s in sim_runs)
    can_ticks = sum(s.ticks for s in can_runs)
    can_late = sum(s.late_ticks for s in can_runs)
    assert can_ticks == sim_ticks == 10_000
    # `negdamp bench`'s late-tick criterion (ground_station/bench/system.py): ticks more than 1 ms
    # late at most LATE_RATIO_MAX × a baseline's in the same run, the ratio computed as the bench
    # does (late_ratio_to). The baseline here is the sim backend's 20 s, in the rounds around
    # the CAN run's (run20). A count of late ticks under 3 cannot be told from none (3.0 is the
    # 95 % upper bound of a Poisson count of 0), so the sim's count is taken as at least 3: on a
    # quiet host both backends have 0–2 late ticks in 10 000, and 6 against 1 is noise, not 6×.
    can_pct, sim_pct = 100.0 * can_late / can_ticks, 100.0 * sim_late / sim_ticks
    ratio, note = late_ratio_to(can_pct, max(sim_late, POISSON_ZERO_95) / sim_ticks, sim_ticks)
    print(
        f"ticks > 1 ms late: CAN {can_late} ({can_pct:.3f} %), sim {sim_late} "
        f"({sim_pct:.3f} %); per-tick work p50: CAN {can_core.run_work_us(50):.1f} µs, "
        f"sim {sim_core.run_work_us(50):.1f} µs; late per run: CAN "
        f"{[r.late_ticks for r in can_runs]}, sim {[r.late_ticks for r in sim_runs]}"
    )
    assert ratio is None or ratio <= LATE_RATIO_MAX, (
        f"the bench's criterion (ticks > 1 ms late ≤ {LATE_RATIO_MAX:g}× the baseline's) against "
        f"the sim backend in the same run: CAN {can_late} of {can_ticks} late "
        f"({can_pct:.3f} %), sim {sim_late} of {sim_ticks} ({sim_pct:.3f} %): "
        f"{ratio:.1f}×{note}"
    )
    # The CAN tick's own work stays well inside the 2 ms period.
    assert can_core.run_work_us(99) < 1000.0


@pytest.mark.slow
def test_20_s_measured_torque_follows_the_command(run20: dict[str, object]) -> None:
    link: MemoryLink = run20["link"]  # type: ignore[assignment]
    batches = [m for k, m in link.messages if k == "telemetry"]
    cmd_l = np.concatenate([b.tau_cmd_left for b in batches])  # type: ignore[attr-defined]
    got_l = np.concatenate([b.tau_applied_left for b in batches])  # type: ignore[attr-defined]
    assert cmd_l.size == 10_000
    # Tick k's sample answers tick k−1's command (through the servo's 1.5 ms current loop).
    c, g = cmd_l[:-1], got_l[1:]
    assert np.sqrt(np.mean(c**2)) > 0.5  # the device did assist
    assert np.corrcoef(c, g)[0, 1] > 0.95
    assert np.sqrt(np.mean((c - g) ** 2)) < 0.3 * np.sqrt(np.mean(c**2))


def test_the_demo_refuses_a_fleet_over_emulated_servos() -> None:
    r = negdamp("demo", "--backend", "can-servo-emulated", "--devices", "2", "--no-truth")
    assert r.returncode == 2
    assert "--backend can-servo-emulated runs one device, not --devices 2" in r.stderr


@pytest.mark.slow
def test_the_device_over_emulated_servos_publishes_telemetry_whose_torque_follows_the_command(
    tmp_path: Path,
) -> None:
    # `negdamp device --backend can-servo-emulated` in its own process, over Zenoh on loopback:
    # its telemetry arrives, from that backend, and the torque the servos report follows the
    # torque commanded (as the 20 s in-process run checks, here through the whole device).
    port = free_port()
    summary = tmp_path / "device.json"
    args = ["device", "--backend", "can-servo-emulated", "--mode", "fixed",
            "--listen", endpoint(port), "--duration", "8", "--summary", str(summary)]  # fmt: skip
    with processes() as procs:
        device = Proc(args, tmp_path / "device.log")
        procs.append(device)
        wait_listening(port)
        obs = Observer(endpoint(port))
        try:
            device.p.wait(60)
            obs.pump()
        finally:
            obs.close()
    assert device.p.returncode == 0, device.output()
    assert {st.backend for _, st in obs.statuses} == {"can-servo-emulated"}, device.output()
    states = {st.state for _, st in obs.statuses}
    assert "assisting" in states
    assert states <= {"assisting", "stopping", "idle"}, states  # no fault
    assert json.loads(summary.read_text())["ticks"] >= 4000  # 8 s at 500 Hz, then the stop's
    batches = [b for _, b in obs.batches]
    assert sum(len(b) for b in batches) >= 2500  # ≥ 5 s of the 8 s: the observer joins late
    # Tick k's sample answers tick k−1's command: pairs within each batch.
    c = np.concatenate([b.tau_cmd_left[:-1] + b.tau_cmd_right[:-1] for b in batches])
    g = np.concatenate([b.tau_applied_left[1:] + b.tau_applied_right[1:] for b in batches])
    assert np.sqrt(np.mean(c**2)) > 0.5  # the device did assist
    assert np.corrcoef(c, g)[0, 1] > 0.95
    assert np.sqrt(np.mean((c - g) ** 2)) < 0.3 * np.sqrt(np.mean(c**2))

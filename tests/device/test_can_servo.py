"""The CAN servo backend against emulated servos on python-can's virtual bus
(docs/can-servo.md): start-up checks, faults, shutdown, selection by name, and one 20 s run of the
500 Hz loop accounting for every frame."""

from __future__ import annotations

import itertools
import json
import re
import sys
import threading
from collections.abc import Callable, Iterator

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
from device.timing import FakeClock, LoopTimer, MonotonicClock
from shared import protocol
from shared.config import DEFAULT_SUBJECT, CanServoConfig, DeviceConfig, default_course
from shared.protocol import DeviceState
from tests.conftest import negdamp
from tests.helpers.system import helper_process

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
    st = core.status(core.tick * DT, LoopTimer(DT, clock=FakeClock()), 0.0)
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


@pytest.fixture(scope="module")
def run20(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """20 s of the live loop (real clock, 500 Hz) stepping two devices on one timer: one over
    the emulated CAN servos, one over the simulator (the bench's comparison, same run), and an
    empty loop in a process of its own over the same seconds (the machine's floor)."""
    tmp = tmp_path_factory.mktemp("run20")
    with helper_process(
        "floor_loop", ["--out", str(tmp / "floor.json"), "--max-seconds", "60"], tmp / "floor.log"
    ) as floor:
        out = _run20()
        floor.terminate()
        assert floor.wait(10) == 0
    out["floor_late"] = json.loads((tmp / "floor.json").read_text())["late_fraction"]
    return out


def _run20() -> dict[str, object]:
    sys_interval = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)  # as `negdamp device` does
    backend, servos = open_emulated(
        CanServoConfig(), loop_hz=500.0, subject=DEFAULT_SUBJECT, course=default_course()
    )
    sim = SimBackend(DEFAULT_SUBJECT, default_course(), chunk_s=0.5, prefetch=True)
    clock = MonotonicClock()
    links = [MemoryLink(), MemoryLink(keep=0)]
    cores = [
        DeviceCore(DeviceConfig(device_id=d, start_mode="fixed"), b, link, clock.now())
        for d, b, link in zip(("can", "sim"), (backend, sim), links, strict=True)
    ]
    timer = LoopTimer(DT, clock=clock, before_spin=cores[0].warm)
    stop = threading.Event()
    failed: list[BaseException] = []

    def loop() -> None:  # as `negdamp device` runs it: SCHED_FIFO and wake-up latency held, if
        set_realtime()  # permitted (each says why not, otherwise; the run goes on without)
        try:
            with CpuLatencyRequest(0):
                run_loop(cores, timer, clock, duration_s=20.0, should_stop=stop)
        except BaseException as exc:  # re-raised on the test's thread
            failed.append(exc)

    thread = threading.Thread(target=loop, name="loop-20s")
    try:
        thread.start()
        thread.join(timeout=60.0)
        stop.set()
        thread.join(timeout=5.0)
        if failed:
            raise failed[0]
        assert not thread.is_alive(), "the 20 s loop did not end"
    finally:
        sys.setswitchinterval(sys_interval)
        backend.close()
        sim.close()
    return {"cores": cores, "backend": backend, "servos": servos, "timer": timer, "link": links[0]}


@pytest.mark.slow
def test_20_s_at_500_hz_every_frame_accounted_for(run20: dict[str, object]) -> None:
    core, _ = run20["cores"]  # type: ignore[misc]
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


@pytest.mark.slow
def test_20_s_late_ticks_within_the_bench_criterion_beside_the_sim(
    run20: dict[str, object],
) -> None:
    can_core, sim_core = run20["cores"]  # type: ignore[misc]
    timer: LoopTimer = run20["timer"]  # type: ignore[assignment]
    st = timer.stats()
    # docs/benchmarks.md: ticks more than 1 ms late ≤ 0.5 %, for both devices' ticks together —
    # or, when the host is busy (other tests beside, the VM's host taking the vCPUs), no more than
    # 5× an empty loop's over the same seconds (tests/helpers/floor_loop.py), as the fault tests.
    floor = float(run20["floor_late"])  # type: ignore[arg-type]
    assert st.late_fraction <= max(0.005, 5.0 * floor), (st, floor)
    can_p50, sim_p50 = can_core.run_work_us(50), sim_core.run_work_us(50)
    print(f"per-tick work p50: CAN {can_p50:.1f} µs, sim {sim_p50:.1f} µs; late {st.late_ticks}")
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


def test_the_demo_runs_one_device_over_emulated_servos_and_refuses_a_fleet() -> None:
    r = negdamp("demo", "--backend", "can-servo-emulated", "--devices", "2", "--no-truth")
    assert r.returncode == 2
    assert "--backend can-servo-emulated runs one device, not --devices 2" in r.stderr

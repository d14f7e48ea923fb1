"""The device's loop body on a fake clock: state machine, β intake, watchdog and fallback; the
Zenoh link's command channels and their drain."""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable, Iterator

import msgspec
import numpy as np
import pytest
import zenoh

from device import link as link_module
from device.backends.sim import SimBackend
from device.link import CLOCK_EVERY, COMMAND_QUEUE, Publisher, ZenohLink
from device.memory_link import MemoryLink
from device.runtime import (
    COMMANDS_PER_TICK,
    IDLE_MARGIN_S,
    PRIORITY_QUEUE,
    RECEIVE_PER_TICK,
    WORK_BIN_US,
    WORK_KEPT,
    DeviceCore,
    run_loop,
    slew_beta,
)
from device.timing import FakeClock, LoopTimer
from ground_station.bench import samples
from shared import keys, protocol
from shared.config import DeviceConfig, SubjectConfig, default_course
from shared.protocol import DeviceFlag, DeviceState
from shared.transport import isolated_session
from tests.helpers.system import wait_for

DT = 0.002
SUBJECT = SubjectConfig(subject_id="t", height_m=1.73, mass_kg=65.8)


def make(**cfg: object) -> tuple[DeviceCore, MemoryLink]:
    backend = SimBackend(SUBJECT, default_course(), seed=1)
    link = MemoryLink()
    core = DeviceCore(msgspec.convert(cfg, DeviceConfig), backend, link, 0.0)
    return core, link


def beta_cmd(seq: int, beta: float, epoch: int = 1) -> tuple[str, bytes]:
    msg = protocol.BetaCommand(seq=seq, t_mono_s=0.0, epoch=epoch, beta=beta)
    return "beta", protocol.BETA_COMMAND.encode(msg)


def mode_cmd(seq: int, mode: str) -> tuple[str, bytes]:
    msg = protocol.ModeCommand(seq=seq, t_mono_s=0.0, epoch=1, mode=protocol.Mode(mode))
    return "mode", protocol.MODE_COMMAND.encode(msg)


def run(core: DeviceCore, seconds: float) -> None:
    for _ in range(round(seconds / DT)):
        core.step(core.tick * DT)


def test_beta_command_is_applied_through_the_slew_and_acknowledged() -> None:
    core, link = make()
    run(core, 0.1)
    assert core.beta_applied == pytest.approx(DeviceConfig().beta_initial)
    link.commands.append(beta_cmd(1, 2.5))
    core.step(core.tick * DT)
    assert core.cmd_seq == 1
    # 100 /s: 0.75 of change takes 7.5 ms = 4 ticks after the first.
    run(core, 0.008)
    assert core.beta_applied == 2.5
    run(core, 0.02)  # a telemetry batch (10 ticks) later, the acknowledgement is on the wire
    tel = [m for k, m in link.messages if k == "telemetry"]
    assert isinstance(tel[-1], protocol.TelemetryBatch)
    assert tel[-1].beta_cmd_seq[-1] == 1


def test_the_ticks_taking_up_a_beta_and_reaching_it_go_out_at_once() -> None:
    """The batch ends at the tick that takes up a new β command and at the tick its ramp lands
    on it (what the station waits for), not up to ten ticks later; steady ticks batch by ten."""
    core, link = make()
    run(core, 0.1)
    link.messages.clear()
    link.commands.append(beta_cmd(1, 2.5))
    run(core, 0.06)
    tel = [m for k, m in link.messages if k == "telemetry"]
    assert all(isinstance(m, protocol.TelemetryBatch) for m in tel)
    rows = [(b, s) for m in tel for b, s in zip(m.beta, m.beta_cmd_seq, strict=True)]  # type: ignore[attr-defined]
    take_up = next(i for i, (_, s) in enumerate(rows) if s == 1)
    landed = next(i for i, (b, _) in enumerate(rows) if b == 2.5)
    assert take_up < landed
    ends = np.cumsum([len(m.t_s) for m in tel]) - 1  # type: ignore[attr-defined]
    assert take_up in ends
    assert landed in ends
    assert max(len(m.t_s) for m in tel) == 10  # type: ignore[attr-defined]
    # With no command, no early batch: ten ticks each.
    link.messages.clear()
    run(core, 0.1)
    assert [len(m.t_s) for k, m in link.messages if k == "telemetry"] == [10] * 5  # type: ignore[attr-defined]


def test_the_slew_steps_by_at_most_its_limit_and_lands_exactly_on_the_target() -> None:
    assert slew_beta(0.0, 1.0, 0.2) == 0.2
    assert slew_beta(1.0, 0.1, 0.2) == 0.8
    assert slew_beta(2.3, 2.4, 0.2) == 2.4  # within one step: the target itself, no overshoot
    assert slew_beta(2.4, 2.4, 0.2) == 2.4
    # What the core applies, tick by tick: the same function, the same product rate · dt.
    core, _ = make()
    step = DeviceConfig().beta_slew_per_s * DT
    expected = 0.0
    for _ in range(30):
        core.step(core.tick * DT)
        expected = slew_beta(expected, DeviceConfig().beta_initial, step)
        assert core.beta_applied == expected


def test_fallback_holds_then_ramps_to_beta_min_when_the_station_dies() -> None:
    core, link = make(fallback="hold_then_min", fallback_hold_s=0.5)
    link.commands.append(beta_cmd(1, 2.2))
    run(core, 1.0)
    assert core.beta_applied == 2.2
    link.station_alive = False  # the station's liveliness token went away
    run(core, 0.4)
    assert core.beta_applied == 2.2  # holding
    run(core, 0.2)
    assert core.beta_applied == 1.0  # then β_min
    st = core.status(core.tick * DT, _timer().stats(), 0.0)
    assert st.fallback == "hold_then_min"
    assert not st.link_ok
    flags = [f for k, m in link.messages if k == "telemetry" for f in m.flags]  # type: ignore[attr-defined]
    assert flags[-1] & DeviceFlag.FALLBACK
    assert any(k == "events" and m.code == "link_lost" for k, m in link.messages)  # type: ignore[attr-defined]
    # A station comes back and commands again: the fallback ends.
    link.station_alive = True
    link.station_epochs = frozenset({2})  # a new session of the station
    link.commands.append(beta_cmd(2, 1.8, epoch=2))
    run(core, 0.1)
    assert core.beta_applied == 1.8
    assert core.link_lost_at is None


def test_transparent_fallback_drops_assistance() -> None:
    core, link = make(fallback="transparent")
    link.commands.append(beta_cmd(1, 2.0))
    run(core, 2.0)
    link.station_alive = False
    run(core, 0.1)
    assert core.beta_applied == 0.0
    tel = [m for k, m in link.messages if k == "telemetry"]
    assert all(t == 0.0 for t in tel[-1].tau_cmd_left)  # type: ignore[attr-defined]


def test_command_timeout_counts_as_a_lost_link_in_adaptive_mode() -> None:
    core, link = make(command_timeout_s=1.0, fallback_hold_s=0.0)
    link.station_alive = None  # no station ever seen: only the command age can tell
    run(core, 0.9)
    assert core.link_lost_at is None
    run(core, 0.2)
    assert core.link_lost_at is not None
    assert core.beta_applied == 1.0


def test_stop_always_works_and_fault_needs_clearing() -> None:
    core, link = make()
    run(core, 0.5)
    link.commands.append(mode_cmd(1, "stop"))
    run(core, 0.2)
    assert core.state is DeviceState.IDLE
    link.commands.append(mode_cmd(2, "adaptive"))
    run(core, 0.1)
    assert core.state is DeviceState.ASSISTING
    core.law = core.law._replace(fault=1)  # a latched controller fault
    run(core, 0.01)
    assert core.state is DeviceState.FAULT
    link.commands.append(mode_cmd(3, "stop"))
    run(core, 0.05)
    assert core.state is DeviceState.FAULT  # stop does not clear a fault: torque is already zero
    link.commands.append(mode_cmd(4, "clear_fault"))
    run(core, 0.01)
    assert core.state is DeviceState.IDLE


def test_fixed_mode_ignores_the_tuner() -> None:
    core, link = make(start_mode="fixed")
    link.commands.append(beta_cmd(1, 1.2))
    run(core, 0.2)
    assert core.beta_applied == DeviceConfig().controller.beta_fixed
    assert core.counters.rejected == {"not_accepted_in_state": 1}


def test_command_intake_is_bounded_per_tick() -> None:
    core, link = make()
    link.commands.extend(beta_cmd(i + 1, 1.5) for i in range(5 * COMMANDS_PER_TICK))
    core.step(0.0)
    assert len(link.commands) == 4 * COMMANDS_PER_TICK
    assert core.counters.accepted == COMMANDS_PER_TICK


def _beta_raw(seq: int, beta: float, epoch: int = 1) -> tuple[str, bytes]:
    """A β command encoded without the struct's checks (an out-of-range β on the wire)."""
    raw = {"v": 1, "seq": seq, "t_mono_s": 0.0, "epoch": epoch, "beta": beta}
    return "beta", msgspec.json.encode(raw)


def test_a_repeated_or_older_seq_of_the_same_session_is_stale() -> None:
    core, link = make()
    link.commands.append(beta_cmd(5, 2.0))
    core.step(0.0)
    link.commands.extend([beta_cmd(5, 1.2), beta_cmd(4, 1.4)])
    run(core, 0.05)
    assert core.beta_cmd == 2.0
    assert core.counters.rejected == {"stale": 2}
    assert core.cmd_seq == 5


def test_an_out_of_range_beta_is_rejected_at_intake() -> None:
    core, link = make()
    for i, beta in enumerate((2.6, 0.5, 100.0, -1.0)):
        link.commands.append(_beta_raw(i + 1, beta))
    run(core, 0.02)
    assert core.counters.rejected == {"out_of_range": 4}
    assert core.counters.accepted == 0
    assert core.beta_cmd == DeviceConfig().beta_initial


def test_commands_are_fresh_only_from_a_live_station_session() -> None:
    core, link = make()
    link.station_epochs = frozenset({7})
    # An invented epoch — far in the future, the largest seq — belongs to no live session…
    link.commands.append(beta_cmd(2**63 - 1, 2.5, epoch=2**63 - 1))
    link.commands.append(("mode", mode_cmd(1, "transparent")[1]))  # epoch 1: not live
    run(core, 0.02)
    assert core.counters.rejected == {"stale": 2}
    assert core.state is DeviceState.ASSISTING
    # … so it locks nobody out: the live session's commands are accepted, β and mode alike.
    link.commands.append(beta_cmd(1, 1.7, epoch=7))
    run(core, 0.02)
    assert core.beta_cmd == 1.7
    # The session ends (its token goes), another starts: a replay of the old session's command
    # is stale, though its seq is newer than anything the new session sent.
    link.station_epochs = frozenset({8})
    link.commands.extend([beta_cmd(2, 2.4, epoch=7), beta_cmd(1, 1.9, epoch=8)])
    run(core, 0.02)
    assert core.beta_cmd == 1.9
    assert core.counters.rejected == {"stale": 3}


def test_mode_commands_are_checked_like_beta_commands() -> None:
    core, link = make()
    link.commands.append(mode_cmd(3, "transparent"))
    run(core, 0.02)
    assert core.state is DeviceState.IDLE
    link.commands.extend([mode_cmd(3, "adaptive"), mode_cmd(2, "adaptive")])  # replays
    run(core, 0.05)
    assert core.state is DeviceState.IDLE
    assert core.counters.rejected == {"stale": 2}


def test_a_stop_is_applied_in_the_next_tick_whatever_else_is_queued() -> None:
    core, link = make()
    run(core, 0.1)
    link.commands.extend(("beta", b"junk") for _ in range(1024))  # a full command queue
    link.priority.append(mode_cmd(1, "stop")[1])
    core.step(core.tick * DT)
    assert core.state in (DeviceState.STOPPING, DeviceState.IDLE)  # idle once torque is zero
    stops = [m for k, m in link.messages if k == "events" and "stop command" in m.message]  # type: ignore[attr-defined]
    assert len(stops) == 1
    assert len(link.commands) == 1024 - COMMANDS_PER_TICK


def _timer() -> LoopTimer:
    return LoopTimer(DT, clock=FakeClock())


def test_the_summary_s_work_is_the_whole_run_s_not_the_latest_ticks() -> None:
    """The status reports the latest 2000 ticks' work; the summary's percentiles span the run,
    folded into a 0.1 µs histogram as the list is bounded."""
    core, _ = make()
    rng = np.random.default_rng(5)
    early = rng.uniform(40.0, 60.0, 30_000).tolist()  # a slow start…
    late = rng.uniform(5.0, 15.0, 15_000).tolist()  # …then fast ticks
    for w in early + late:
        core.work_us.append(w)
        if len(core.work_us) > WORK_KEPT:
            core.fold_work()
    assert len(core.work_us) <= WORK_KEPT
    every = np.array(early + late)
    for q in (50, 99):
        assert core.run_work_us(q) == pytest.approx(np.percentile(every, q), abs=WORK_BIN_US)
    assert core.run_work_us(50) > 40.0  # two thirds of the run were slow
    status = core.status(0.0, LoopTimer(DT, clock=FakeClock()).stats(), 0.0)
    assert status.loop.work_p50_us < 15.0  # the latest ticks were fast
    assert core.run_work_us(50) == core.run_work_us(50)  # reading it folds nothing away


def test_the_loop_prepares_the_simulator_s_intent_in_its_slack() -> None:
    """run_loop steps the backend's deferred work once after each tick, on its own thread, and
    only for a backend that has some: every chunk of intent is ready before the tick needing it."""
    live = SimBackend(SUBJECT, default_course(), seed=1, chunk_s=0.2, prefetch=True)
    core = DeviceCore(DeviceConfig(), live, MemoryLink(), 0.0)
    clock = FakeClock()
    run_loop(
        [core], LoopTimer(DT, clock=clock), clock, duration_s=2.0, should_stop=threading.Event()
    )
    assert core.tick == 1000
    assert live._plant.k == 1000  # ten 100-tick chunks run …
    assert live._plant.prepared_at_refill == 0  # … each prepared in the slack before it was due

    calls: list[int] = []
    quiet = SimBackend(SUBJECT, default_course(), seed=1)
    quiet.idle = lambda: calls.append(1)  # type: ignore[method-assign]
    core = DeviceCore(DeviceConfig(), quiet, MemoryLink(), 0.0)
    run_loop(
        [core], LoopTimer(DT, clock=clock), clock, duration_s=0.1, should_stop=threading.Event()
    )
    assert calls == []  # has_idle_work is False: not even a call per tick


def test_a_fleet_s_deferred_work_keeps_clear_of_the_next_deadline_and_takes_turns() -> None:
    """Steps of deferred work start only while IDLE_MARGIN_S remains before the next deadline;
    with several backends, each tick starts with the next one, so none is starved."""
    clock = FakeClock()
    timer = LoopTimer(DT, clock=clock)
    calls: list[tuple[int, int, float]] = []
    cores = []
    for i in range(3):
        be = SimBackend(SUBJECT, default_course(), seed=i, chunk_s=0.2, prefetch=True)
        step = be.idle

        def idle(i: int = i, step: Callable[[], None] = step) -> None:
            calls.append((timer.tick, i, timer.next_deadline - clock.now()))
            clock.advance(0.0006)  # each step takes 0.6 ms of the 2 ms period
            step()

        be.idle = idle  # type: ignore[method-assign]
        cores.append(DeviceCore(DeviceConfig(), be, MemoryLink(), 0.0))
    run_loop(cores, timer, clock, duration_s=2.0, should_stop=threading.Event())
    assert all(left >= IDLE_MARGIN_S for _, _, left in calls)
    per_tick = collections.Counter(tick for tick, _, _ in calls)
    assert max(per_tick.values()) == 2  # 2 ms − 1 ms margin: two 0.6 ms steps, not three
    firsts = [i for j, (tick, i, _) in enumerate(calls) if j == 0 or calls[j - 1][0] != tick]
    assert firsts[:6] == [0, 1, 2, 0, 1, 2]
    for c in cores:  # two steps a tick are plenty: every chunk was ready in time
        assert c.backend._plant.prepared_at_refill == 0  # type: ignore[attr-defined]


def test_a_fleet_s_status_messages_are_spread_over_the_period_on_one_timing_snapshot(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Each device sends its status at status_hz, the first on the tick that ends each period
    (as a device alone does), the others spread over the period: never two on one tick for a
    fleet smaller than a period's ticks. The loop's timing statistics (two percentiles) are
    computed once per period for the whole fleet, not once per device."""
    clock = FakeClock()
    timer = LoopTimer(DT, clock=clock)
    snapshots: list[int] = []
    stats = timer.stats

    def counted() -> object:
        snapshots.append(timer.tick)
        return stats()

    monkeypatch.setattr(timer, "stats", counted)
    n = 8
    links = [MemoryLink() for _ in range(n)]
    cores = [
        DeviceCore(DeviceConfig(), SimBackend(SUBJECT, default_course(), seed=i), link, 0.0)
        for i, link in enumerate(links)
    ]
    run_loop(cores, timer, clock, duration_s=2.0, should_stop=threading.Event())
    every = cores[0]._status_every
    assert every == 100  # 5 Hz at 500 Hz
    sent_at: list[list[int]] = [
        [round(m.t_mono_s / DT) for k, m in link.messages if k == "status"]  # type: ignore[attr-defined]
        for link in links
    ]
    assert sent_at[0] == list(range(every, 1001, every))  # the first device: as alone
    for ticks in sent_at:
        assert len(ticks) == 10  # 5 Hz for 2 s, every device
        assert set(np.diff(ticks)) == {every}
    per_tick = collections.Counter(t for ticks in sent_at for t in ticks)
    assert max(per_tick.values()) == 1
    assert len({t % every for t in per_tick}) == n  # n phases, one per device
    assert len(snapshots) == 1 + 10  # before the loop, then once a period


def test_warming_the_control_law_changes_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop timer runs DeviceCore.warm in its spin: the law on the latest measurement, result
    discarded; the device's state, its telemetry rows and the backend are untouched."""
    from device import runtime  # noqa: PLC0415

    laws: list[object] = []
    law = runtime.step

    def counted(*args: object) -> object:
        laws.append(args[2])
        return law(*args)  # type: ignore[arg-type]

    core, link = make()
    monkeypatch.setattr(runtime, "step", counted)
    core.warm()  # no tick yet: nothing to warm with, and no error
    assert laws == []
    for ticks in (52, 60):  # mid-batch (two rows held), then right after a flush (none)
        run(core, ticks * DT - core.tick * DT)
        assert core.tick == ticks
        before = (core.law, core.beta_applied, core.tick, list(core._rows), core.backend.read())
        sent = len(link.messages)
        n, latest = len(laws), laws[-1]  # what the latest tick's law was given
        core.warm()
        assert len(laws) == n + 1  # the law did run …
        assert laws[-1] is latest  # … on the latest tick's measurement
        assert (core.law, core.beta_applied, core.tick, core._rows, core.backend.read()) == before
        assert len(link.messages) == sent


# --- the Zenoh link's command channels, drained by the loop ----------------------------------


@pytest.fixture
def zlink() -> Iterator[tuple[zenoh.Session, ZenohLink]]:
    """A real ZenohLink on a session that talks to nobody: a put on the same session reaches its
    subscribers' channels before ``put`` returns (local delivery)."""
    session = isolated_session()
    link = ZenohLink(session, "t1", queue_size=8, config_reply=lambda: b"{}")
    try:
        yield session, link
    finally:
        link.close()
        session.close()


def test_a_fleet_s_links_share_one_publisher_and_each_close_flushes_its_own(
    zlink: tuple[zenoh.Session, ZenohLink],
) -> None:
    """Two links on one shared Publisher: each message is put on its own link's key, in order;
    closing one link puts everything queued before it undeclares, and the other goes on."""
    session, _ = zlink
    got: dict[str, list[int]] = {"a": [], "b": []}
    subs = [
        session.declare_subscriber(
            keys.status(dev),
            lambda s, dev=dev: got[dev].append(protocol.STATUS.decode(s.payload.to_bytes()).seq),
        )
        for dev in ("a", "b")
    ]
    shared = Publisher(queue_size=64)
    links = {
        dev: ZenohLink(session, dev, queue_size=8, config_reply=lambda: b"{}", publisher=shared)
        for dev in ("a", "b")
    }
    try:
        for seq in range(1, 21):  # 40 messages: more than a link's own queue_size of 8
            for dev, link in links.items():
                assert link.send("status", samples.status(device_id=dev, seq=seq))
        links["a"].close()
        assert links["a"].sent["status"] == 20  # all of a's were put before it closed
        assert links["b"].send("status", samples.status(device_id="b", seq=21))
        links["b"].close()
        assert links["b"].sent["status"] == 21
        assert got == {"a": list(range(1, 21)), "b": list(range(1, 22))}  # local delivery
        assert links["a"].dropped == links["b"].dropped == 0
    finally:
        shared.close(2.0)
        for sub in subs:
            sub.undeclare()
    assert not shared._thread.is_alive()


def _counted(link: ZenohLink) -> int:
    """Samples the link has taken: queued, set aside as junk, or counted."""
    return (
        len(link.commands)
        + len(link.priority)
        + len(link._junk)
        + link.overflow
        + link.too_large
        + sum(link.rejected.values())
    )


def test_a_stop_behind_a_flood_is_drained_first_and_every_sample_is_counted(
    zlink: tuple[zenoh.Session, ZenohLink],
) -> None:
    """β junk first, then mode junk, then a stop, then more of both: the stop is in the priority
    queue after the drains that pass the mode junk ahead of it (none of the β junk), and every
    sample drained is queued or counted (mode junk rejected by reason at the drain, overflow
    beyond the command queue, too large)."""
    session, link = zlink
    junk = b'{"v":1,"junk":1}'
    for _ in range(3000):
        session.put(keys.cmd_beta("t1"), junk)
    for _ in range(2500):
        session.put(keys.cmd_mode("t1"), junk)
    session.put(keys.cmd_mode("t1"), b"x" * (protocol.MAX_COMMAND_BYTES + 1))
    session.put(keys.cmd_mode("t1"), mode_cmd(1, "stop")[1])
    for _ in range(1000):
        session.put(keys.cmd_beta("t1"), junk)
        session.put(keys.cmd_mode("t1"), junk)
    total = 3000 + 2500 + 1 + 1 + 2000
    drains = 0
    while not link.priority:
        link.drain(1.0, lambda: 0.0)  # the clock never reaches the bound: the count bounds it
        drains += 1
        assert drains <= 2  # 2502 mode samples to the stop: two drains of RECEIVE_PER_TICK
    assert list(link.priority) == [mode_cmd(1, "stop")[1]]
    assert _counted(link) == 2 * RECEIVE_PER_TICK  # nothing taken without being counted
    assert link.too_large == 1
    while _counted(link) < total:
        link.drain(1.0, lambda: 0.0)
        drains += 1
        assert drains <= 8  # ceil(8002 / 2048): the channels are bounded per drain
    assert _counted(link) == total
    assert link.rejected == {"schema": 3500}  # every mode junk, counted where it was refused
    assert len(link.commands) == COMMAND_QUEUE  # the first of the β flood, in order …
    assert {kind for kind, _ in link.commands} == {"beta"}  # … none of the mode junk queued
    assert link.overflow == 4000 - COMMAND_QUEUE  # … the rest counted as overflow


def test_junk_or_forged_stops_behind_a_stop_never_push_it_out(
    zlink: tuple[zenoh.Session, ZenohLink],
) -> None:
    """A stop, then 200 payloads that merely contain "stop" and 200 well-formed stops of an
    invented session, all in one drain's reach: the junk is refused at the drain; the priority
    queue fills to PRIORITY_QUEUE and the drain takes no more modes until the loop has emptied
    it, so the real stop is never pushed out; the device applies it and rejects the forgeries as
    stale; every sample is counted."""
    session, link = zlink
    real = mode_cmd(1, "stop")[1]
    forged = protocol.MODE_COMMAND.encode(
        protocol.ModeCommand(seq=1, t_mono_s=0.0, epoch=999, mode=protocol.Mode.STOP)
    )
    session.put(keys.cmd_mode("t1"), real)
    for _ in range(200):
        session.put(keys.cmd_mode("t1"), b'{"junk":"stop"}')
        session.put(keys.cmd_mode("t1"), forged)
    link.drain(1.0, lambda: 0.0)
    assert len(link.priority) == PRIORITY_QUEUE
    assert link.priority[0] == real
    assert link.overflow == 0
    # The loop: a device on a memory link that is handed what this link queued, tick by tick.
    core, mem = make()
    run(core, 0.1)
    assert core.state is DeviceState.ASSISTING
    popped = 0
    for _ in range(20):
        mem.priority.extend(link.priority)
        popped += len(link.priority)
        link.priority.clear()
        core.step(core.tick * DT)
        link.drain(1.0, lambda: 0.0)
    assert core.state in (DeviceState.STOPPING, DeviceState.IDLE)
    assert core.counters.accepted == 1  # the real stop
    assert core.counters.rejected == {"stale": 200}  # every forged one, none dropped
    assert link.rejected == {"schema": 200}
    assert popped == 201


def test_junk_ahead_of_a_stop_never_stops_the_drain_and_is_all_counted(
    zlink: tuple[zenoh.Session, ZenohLink], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stop behind 30 junk mode payloads, in a loop with no slack left (the clock is past the
    bound): the drain takes its floor of CLOCK_EVERY, sets JUNK_QUEUE of the junk aside (10 here)
    and counts the rest's reasons on the spot, so the stop is queued in this very drain; of the
    set-aside junk SORT_FLOOR are counted that drain, and settle() counts the others. Each is
    counted once, by its reason; nothing dropped."""
    monkeypatch.setattr(link_module, "JUNK_QUEUE", 10)
    session, link = zlink
    for i in range(30):
        junk = b'{"v":1,"junk":%d}' % i if i % 3 else b"not json %d" % i
        session.put(keys.cmd_mode("t1"), junk)
    stop = mode_cmd(1, "stop")[1]
    session.put(keys.cmd_mode("t1"), stop)
    link.drain(1.0, lambda: 2.0)
    assert list(link.priority) == [stop]
    assert sum(link.rejected.values()) == 20 + link_module.SORT_FLOOR
    assert _counted(link) == 31
    link.settle()
    assert link.rejected == {"schema": 20, "malformed": 10}
    assert link.overflow == link.too_large == 0


def test_a_flood_of_station_tokens_is_followed_only_up_to_its_limit(
    zlink: tuple[zenoh.Session, ZenohLink], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A peer declaring station tokens without end: the device follows MAX_STATIONS of them (5
    here), counts the rest, and a token that goes frees its place for the next."""
    monkeypatch.setattr(link_module, "MAX_STATIONS", 5)
    session, link = zlink
    tokens = [
        session.liveliness().declare_token(keys.station_alive(f"st{i}", i + 1)) for i in range(8)
    ]
    wait_for("the tokens", lambda: link.stations_refused == 3, 10.0)
    assert link.station_epochs == frozenset(range(1, 6))
    assert link.station_alive is True
    tokens[0].undeclare()
    wait_for("a place freed", lambda: 1 not in link.station_epochs, 10.0)
    late = session.liveliness().declare_token(keys.station_alive("late", 99))
    wait_for("the next followed", lambda: 99 in link.station_epochs, 10.0)
    assert len(link.station_epochs) == 5
    for t in [*tokens[1:], late]:
        t.undeclare()


def test_a_flood_of_configuration_queries_is_answered_only_up_to_its_rate(
    zlink: tuple[zenoh.Session, ZenohLink],
) -> None:
    """50 configuration queries at once: the device answers its burst (CONFIG_REPLIES_BURST),
    leaves the rest unanswered and counts them; the budget comes back with (simulated) time."""
    session, _ = zlink
    clock = FakeClock(100.0)
    link = ZenohLink(session, "t2", queue_size=8, config_reply=lambda: b"{}", clock=clock.now)
    try:
        pending = [session.get(keys.config("t2"), timeout=2.0) for _ in range(50)]
        answered = sum(1 for handler in pending for reply in handler if reply.ok is not None)
        assert answered == link_module.CONFIG_REPLIES_BURST
        assert link.queries_refused == 50 - link_module.CONFIG_REPLIES_BURST
        clock.advance(2.5 / link_module.CONFIG_REPLIES_PER_S)  # two and a half answers of time
        again = [
            r
            for _ in range(3)
            for r in session.get(keys.config("t2"), timeout=2.0)
            if r.ok is not None
        ]
        assert len(again) == 2
        assert link.queries_refused == 50 - link_module.CONFIG_REPLIES_BURST + 1
    finally:
        link.close()


def test_the_drain_keeps_to_its_time_bound(zlink: tuple[zenoh.Session, ZenohLink]) -> None:
    """The drain takes a channel's first CLOCK_EVERY samples, then reads the clock every
    CLOCK_EVERY and stops once it reaches ``until`` (the loop's margin before the next
    deadline): a clock that advances 1 s per read and a bound 4 s ahead let five batches of β
    through (the empty mode channel needed no read)."""
    session, link = zlink
    for i in range(500):
        session.put(keys.cmd_beta("t1"), beta_cmd(i + 1, 1.5)[1])
    reads = iter(range(100))
    link.drain(4.0, lambda: float(next(reads)))
    assert len(link.commands) == 5 * CLOCK_EVERY
    assert next(reads) == 5  # read at 0, 1, 2, 3 (go on) and 4 (stop)
    link.drain(1e9, lambda: 0.0)
    assert len(link.commands) == 500


def test_a_loop_with_no_slack_still_takes_up_a_stop_and_a_beta_every_tick(
    zlink: tuple[zenoh.Session, ZenohLink],
) -> None:
    """A loop that runs late calls the drain with its bound already passed: each channel still
    gives up its first CLOCK_EVERY samples, so a stop (and a β) is never held back for as long
    as the loop stays behind, and no more than those are taken while it is."""
    session, link = zlink
    session.put(keys.cmd_mode("t1"), mode_cmd(1, "stop")[1])
    for i in range(3 * CLOCK_EVERY):
        session.put(keys.cmd_beta("t1"), beta_cmd(i + 1, 1.5)[1])
    late = lambda: 10.0  # noqa: E731 (a clock past the bound of 1.0)
    link.drain(1.0, late)
    assert list(link.priority) == [mode_cmd(1, "stop")[1]]
    assert len(link.commands) == CLOCK_EVERY  # the β channel's first block, and no more
    for tick in range(2, 4):
        link.drain(1.0, late)
        assert len(link.commands) == tick * CLOCK_EVERY


def test_the_loop_drains_its_links_once_a_tick_within_the_margin() -> None:
    """run_loop calls each link's drain once per tick, after the tick, bounded IDLE_MARGIN_S
    before the next deadline; a fleet's links take turns in going first."""
    clock = FakeClock()
    timer = LoopTimer(DT, clock=clock)
    calls: list[tuple[int, int, float]] = []

    class Recorded(MemoryLink):
        def __init__(self, i: int) -> None:
            super().__init__()
            self.i = i

        def drain(self, until: float, now: Callable[[], float]) -> None:
            calls.append((timer.tick, self.i, timer.next_deadline - until))
            assert now() < until  # the tick's work on a fake clock takes no time

    cores = [
        DeviceCore(DeviceConfig(), SimBackend(SUBJECT, default_course(), seed=i), Recorded(i), 0.0)
        for i in range(2)
    ]
    run_loop(cores, timer, clock, duration_s=0.1, should_stop=threading.Event())
    assert len(calls) == 2 * 50
    assert all(margin == pytest.approx(IDLE_MARGIN_S) for _, _, margin in calls)
    assert [i for _, i, _ in calls[:6]] == [0, 1, 1, 0, 0, 1]

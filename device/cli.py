"""``negdamp device``: the device process — the 500 Hz loop with a backend, over Zenoh."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import msgspec

from device.backends import BACKENDS, BackendOptions
from device.rt import REALTIME_PRIORITY, CpuLatencyRequest, lock_memory, set_realtime
from shared import argtypes as types
from shared.config import (
    CourseConfig,
    DeviceConfig,
    Fallback,
    MotorId,
    SubjectConfig,
    convert,
    load_toml,
)
from shared.errors import NegdampError
from shared.shutdown import stop_on_signals
from shared.transport import (
    PeerWatch,
    add_zenoh_arguments,
    checked_identity,
    config_identity,
    endpoints_of,
    open_session,
    warn_if_alone,
    zenoh_from_args,
)

if TYPE_CHECKING:  # the loop, its link and numpy load only when the device runs: a fast --help
    import zenoh

    from device.backends.base import Backend
    from device.link import Publisher, ZenohLink
    from device.runtime import DeviceCore
    from device.timing import LoopTimer, MonotonicClock, TimingStats
    from shared import protocol


_MOTOR_ID = typing.get_args(MotorId)[1]
"""The CAN servo ids the configuration takes (its ``msgspec.Meta``): one source of truth."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE.toml", help="device configuration (TOML)")
    parser.add_argument("--device-id", help="overrides the configuration's device_id")
    parser.add_argument("--backend", choices=sorted(BACKENDS), default="sim")
    parser.add_argument(
        "--can-interface", help="can-servo: python-can interface (config default socketcan)"
    )
    parser.add_argument("--can-channel", help="can-servo: CAN channel (config default can0)")
    parser.add_argument(
        "--motor-ids",
        type=types.integer(ge=_MOTOR_ID.ge, le=_MOTOR_ID.le, why="a CAN servo id"),
        nargs=2,
        metavar=("LEFT", "RIGHT"),
        help="can-servo: the servos' CAN ids, left then right (config default 1 2)",
    )
    parser.add_argument("--subject", metavar="FILE.toml", help="simulated subject")
    parser.add_argument("--course", metavar="FILE.toml", help="simulated terrain course")
    parser.add_argument("--seed", type=types.seed, default=0)
    parser.add_argument("--mode", choices=["adaptive", "fixed", "transparent"])
    parser.add_argument("--fallback", choices=[f.value for f in Fallback])
    parser.add_argument(
        "--duration",
        type=types.number(gt=0.0, unit="s"),
        help="seconds to run (default: until stopped)",
    )
    parser.add_argument(
        "--summary", type=types.output_file, metavar="PATH", help="write a summary JSON at exit"
    )
    parser.add_argument(
        "--mlock",
        action="store_true",
        help="lock the process's memory (mlockall): no page fault can stall the loop; costs "
        "start-up time (the first β applies ~50 ms later here)",
    )
    parser.add_argument(
        "--count",
        type=types.integer(ge=1, le=256),
        default=1,
        help="simulated devices in this process (a fleet): ids exo1 … exoN from the device id's "
        "prefix, seeds seed … seed+N−1 (default 1)",
    )
    parser.add_argument(
        "--realtime",
        choices=["auto", "on", "off"],
        default="auto",
        help=f"run the loop thread under SCHED_FIFO {REALTIME_PRIORITY}: auto (when permitted; "
        "default), on (refuse to start otherwise), off",
    )
    parser.add_argument(
        "--cpu-latency",
        choices=["auto", "on", "off"],
        default="auto",
        help="hold the CPUs' wake-up latency at 0 µs while the loop runs (PM QoS, "
        "/dev/cpu_dma_latency): idle CPUs poll instead of halting, so deadlines and ticks do not "
        "pay an idle exit (docs/benchmarks.md: it halved the per-tick work on the development VM "
        "at some hours, not at others); costs power. auto (when permitted; default), on (refuse "
        "to start otherwise), off",
    )
    add_zenoh_arguments(parser)


def load_config(args: argparse.Namespace) -> DeviceConfig:
    """The configuration file (or the defaults) with the command line's options over it."""
    cfg = load_toml(args.config, DeviceConfig) if args.config else DeviceConfig()
    given = {"device_id": args.device_id, "start_mode": args.mode, "fallback": args.fallback}
    changes = {key: value for key, value in given.items() if value}
    zcfg = zenoh_from_args(cfg.zenoh, args)
    changes["zenoh"] = msgspec.to_builtins(zcfg)
    data = msgspec.to_builtins(cfg) | changes
    can_given = {
        "interface": args.can_interface,
        "channel": args.can_channel,
        "motor_ids": args.motor_ids,
    }
    data["can_servo"] |= {key: value for key, value in can_given.items() if value}
    if args.backend.startswith("can-servo") and args.count != 1:
        raise NegdampError(f"--count {args.count}: --backend {args.backend} drives one device")
    named = args.device_id or (cfg.device_id if cfg.device_id != DeviceConfig().device_id else None)
    data["device_id"] = checked_identity("device id", named, data["device_id"], zcfg)
    if config_identity(zcfg) is not None and args.count != 1:
        raise NegdampError(
            f"--count {args.count}: {zcfg.config_file} is one device's identity; a simulated "
            "fleet runs without a deployment's identity"
        )
    return convert(data, DeviceConfig, source="command line")


@dataclass
class Fleet:
    """What one device process runs: a backend, a link and a core per device (one, or a
    simulated fleet), over one Zenoh session, stepped by one loop timer."""

    cfg: DeviceConfig
    ids: list[str]
    backends: list[Backend]
    session: zenoh.Session
    links: list[ZenohLink]
    cores: list[DeviceCore]
    clock: MonotonicClock
    timer: LoopTimer
    publisher: Publisher | None = None
    """A fleet's links' shared publisher thread (None: one device, whose link has its own)."""
    alone: PeerWatch | None = None
    """Says on stderr if no station or router is reachable after the command timeout."""

    def close(self) -> None:
        """Close the links (flushing what they hold), then the session."""
        if self.alone is not None:
            self.alone.cancel()
        for link in self.links:
            link.close()
        if self.publisher is not None:
            self.publisher.close(2.0)
        self.session.close()


def make_backends(
    args: argparse.Namespace,
    cfg: DeviceConfig,
    subject: SubjectConfig | None,
    course: CourseConfig | None,
) -> list[Backend]:
    """``--count`` backends of the ``--backend`` kind, seeds ``--seed`` upwards."""
    return [
        BACKENDS[args.backend](
            BackendOptions(
                loop_hz=cfg.controller.loop_hz,
                seed=args.seed + i,
                subject=subject,
                course=course,
                can=cfg.can_servo,
            )
        )
        for i in range(args.count)
    ]


def build(cfg: DeviceConfig, backends: list[Backend]) -> Fleet:
    """Open the session and give every backend its link (answering config queries with its
    configuration) and its core; the loop timer warms the first core's law in its spin."""
    from device.link import Publisher, ZenohLink  # noqa: PLC0415 (a fast --help)
    from device.runtime import DeviceCore  # noqa: PLC0415
    from device.timing import LoopTimer, MonotonicClock  # noqa: PLC0415

    ids = fleet_ids(cfg.device_id, len(backends))
    session = open_session(cfg.zenoh)
    clock = MonotonicClock()
    cores: list[DeviceCore] = []
    links: list[ZenohLink] = []
    # A fleet's links share one publisher thread, its queue as deep as theirs would be together.
    shared = Publisher(cfg.queue_batches * len(backends)) if len(backends) > 1 else None
    for dev_id, backend in zip(ids, backends, strict=True):
        dcfg = msgspec.structs.replace(cfg, device_id=dev_id)
        config_json = json.dumps(
            {
                "device": msgspec.to_builtins(dcfg),
                "backend": dataclasses.asdict(backend.metadata()),
            }
        ).encode()
        link = ZenohLink(
            session,
            dev_id,
            queue_size=cfg.queue_batches,
            config_reply=lambda c=config_json: c,  # type: ignore[misc]
            publisher=shared,
        )
        links.append(link)
        cores.append(DeviceCore(dcfg, backend, link, clock.now()))
    # The first device's control law is run (and discarded) in the spin before each deadline,
    # so the tick starts with it in cache: ~20 % less work per tick (docs/benchmarks.md).
    timer = LoopTimer(1.0 / cfg.controller.loop_hz, clock=clock, before_spin=cores[0].warm)
    # Alone on the network a device runs as it should (its watchdog falls back), and says
    # nothing otherwise: pointed at the wrong endpoint it would run its whole session untuned.
    alone = warn_if_alone(
        session,
        f"negdamp device {cfg.device_id}",
        endpoints_of(cfg.zenoh),
        after_s=cfg.command_timeout_s,
        hint="is the ground station or router running there?",
    )
    return Fleet(cfg, ids, backends, session, links, cores, clock, timer, shared, alone)


def _warn(message: str) -> None:
    print(f"negdamp device: warning: {message}", file=sys.stderr)


def prepare_host(
    args: argparse.Namespace, refuse: Callable[[str], NoReturn]
) -> tuple[str, CpuLatencyRequest | None]:
    """The loop thread's scheduling policy, the CPU wake-up latency request and the memory lock,
    as ``--realtime``, ``--cpu-latency`` and ``--mlock`` ask (``on``: ``refuse`` to start
    without; ``auto``: warn and run without). Returns how the loop is scheduled (for the start
    event and the summary) and the latency request to close at the end.

    Called on the loop's thread once Zenoh's and the publishers' threads exist: they keep the
    ordinary policy (:func:`device.rt.set_realtime`)."""
    realtime = "off"
    if args.realtime != "off":
        why_not = set_realtime(REALTIME_PRIORITY)
        if why_not is None:
            realtime = f"SCHED_FIFO {REALTIME_PRIORITY}"
        elif args.realtime == "on":
            refuse(f"--realtime on: {why_not}")
        else:
            realtime = f"off: {why_not}"
            _warn(f"{why_not}; the loop runs unprioritised")
    qos: CpuLatencyRequest | None = None
    if args.cpu_latency != "off":
        qos = CpuLatencyRequest(0)
        if qos.held:
            realtime += "; CPU wake-up latency held at 0 µs"
        elif args.cpu_latency == "on":
            refuse(f"--cpu-latency on: {qos.why_not}")
        else:
            realtime += f"; CPU wake-up latency not held: {qos.why_not}"
            _warn(f"{qos.why_not}")
    if args.mlock:
        unlocked = lock_memory()
        realtime += f"; memory not locked: {unlocked}" if unlocked else "; memory locked"
        if unlocked:
            _warn(unlocked)
    return realtime, qos


def announce(fleet: Fleet) -> None:
    """One line on stderr: which devices, how fast, where on Zenoh."""
    cfg, ids = fleet.cfg, fleet.ids
    where = ", ".join(cfg.zenoh.listen + cfg.zenoh.connect) or (
        f"the endpoints of {cfg.zenoh.config_file}" if cfg.zenoh.config_file else "defaults"
    )
    one = len(ids) == 1
    what = fleet.backends[0].metadata().description if one else f"{len(ids)} devices"
    print(
        f"negdamp device {ids[0] if one else ', '.join(ids)}: {what}; "
        f"{cfg.controller.loop_hz:g} Hz, {cfg.start_mode} mode, zenoh {cfg.zenoh.mode_name} "
        f"on {where}",
        file=sys.stderr,
        flush=True,
    )


def finish(fleet: Fleet, qos: CpuLatencyRequest | None) -> list[protocol.Status]:
    """Torque to zero and the backends closed (:func:`device.runtime.shutdown`), the latency
    request withdrawn, a last status per device sent, the links and the session closed. Returns
    those last statuses."""
    from device.runtime import shutdown  # noqa: PLC0415 (a fast --help)

    clock = fleet.clock
    shutdown(fleet.cores, fleet.timer, clock)
    if qos is not None:
        qos.close()
    stats = fleet.timer.stats()
    for link in fleet.links:
        link.settle()  # the junk still set aside: counted in the last status
    finals = [core.status(clock.now(), stats, 0.0) for core in fleet.cores]
    for link, final in zip(fleet.links, finals, strict=True):
        link.send("status", final)
    fleet.close()
    return finals


def summary(
    fleet: Fleet,
    finals: list[protocol.Status],
    stats: TimingStats,
    realtime: str,
    cpu0: float,
) -> dict[str, object]:
    """The ``--summary`` JSON: the first device's figures (and every device's, for a fleet), the
    loop's timing, the process's CPU."""
    from device.runtime import cpu_seconds  # noqa: PLC0415 (a fast --help)

    wall = time.monotonic() - fleet.cores[0].t0
    per: list[dict[str, object]] = [
        {
            "device_id": core.cfg.device_id,
            "ticks": core.tick,
            "telemetry_batches": core.counters.batches,
            "telemetry_samples": core.tick,
            "telemetry_dropped": link.dropped,
            "commands_accepted": core.counters.accepted,
            "commands_rejected": final.commands_rejected,
            "state": core.state.name.lower(),
            # Over the whole run (the status messages report the latest 2000 ticks).
            "work_us_p50": core.run_work_us(50),
            "work_us_p99": core.run_work_us(99),
        }
        for core, link, final in zip(fleet.cores, fleet.links, finals, strict=True)
    ]
    out = {
        **per[0],
        "timing": dataclasses.asdict(stats),
        "wall_s": wall,
        "realtime": realtime,
        "cpu_pct": 100.0 * (cpu_seconds() - cpu0) / max(1e-9, wall),
    }
    if len(per) > 1:
        out["fleet"] = per
    return out


def run_cmd(args: argparse.Namespace) -> int:
    from device.runtime import cpu_seconds, run_loop  # noqa: PLC0415 (a fast --help)

    cfg = load_config(args)
    subject = load_toml(args.subject, SubjectConfig) if args.subject else None
    course = load_toml(args.course, CourseConfig) if args.course else None
    backends = make_backends(args, cfg, subject, course)
    # A short GIL switch interval: the loop thread gets the interpreter back within 0.5 ms of its
    # deadline even while the publisher thread is encoding (default 5 ms).
    sys.setswitchinterval(0.0005)
    stop = stop_on_signals()
    fleet = build(cfg, backends)
    cpu0 = cpu_seconds()
    announce(fleet)

    def refuse(why: str) -> NoReturn:  # before the loop starts: close what is open, then fail
        fleet.close()
        raise NegdampError(why)

    realtime, qos = prepare_host(args, refuse)
    clock = fleet.clock
    for core in fleet.cores:
        start = f"device started ({core.info.kind}; loop scheduling {realtime})"
        core.event("info", "start", start, clock.now())
    try:
        run_loop(fleet.cores, fleet.timer, clock, duration_s=args.duration, should_stop=stop)
    finally:
        finals = finish(fleet, qos)
    stats = fleet.timer.stats()
    out = summary(fleet, finals, stats, realtime, cpu0)
    if args.summary:
        Path(args.summary).write_text(json.dumps(out, indent=2))
    accepted = sum(core.counters.accepted for core in fleet.cores)
    who = fleet.ids[0] if args.count == 1 else f"fleet of {args.count}"
    print(
        f"negdamp device {who}: stopped after {fleet.cores[0].tick} ticks, "
        f"{stats.late_ticks} late, {accepted} commands accepted",
        file=sys.stderr,
    )
    return 0


def fleet_ids(device_id: str, count: int) -> list[str]:
    """``exo1`` with 3 → exo1, exo2, exo3 (a trailing number is the first index; otherwise
    ``name`` → name1 … nameN). One device keeps its id as given."""
    if count == 1:
        return [device_id]
    stem = device_id.rstrip("0123456789")
    first = int(device_id[len(stem) :] or 1)
    return [f"{stem}{first + i}" for i in range(count)]


def run(args: argparse.Namespace) -> int:
    return run_cmd(args)

"""``negdamp device``: the device process — the 500 Hz loop with a backend, over Zenoh."""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
import time
from pathlib import Path

import msgspec

from device.backends import BACKENDS, BackendOptions
from device.link import ZenohLink
from device.runtime import DeviceCore, cpu_seconds, run_loop, shutdown
from device.timing import REALTIME_PRIORITY, LoopTimer, MonotonicClock, set_realtime
from shared.config import (
    CourseConfig,
    DeviceConfig,
    Fallback,
    SubjectConfig,
    convert,
    load_toml,
)
from shared.errors import NegdampError
from shared.transport import add_zenoh_arguments, open_session, zenoh_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE.toml", help="device configuration (TOML)")
    parser.add_argument("--device-id", help="overrides the configuration's device_id")
    parser.add_argument("--backend", choices=sorted(BACKENDS), default="sim")
    parser.add_argument("--subject", metavar="FILE.toml", help="simulated subject")
    parser.add_argument("--course", metavar="FILE.toml", help="simulated terrain course")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mode", choices=["adaptive", "fixed", "transparent"])
    parser.add_argument("--fallback", choices=[f.value for f in Fallback])
    parser.add_argument("--duration", type=float, help="seconds to run (default: until stopped)")
    parser.add_argument("--summary", metavar="PATH", help="write a summary JSON at exit")
    parser.add_argument(
        "--realtime",
        choices=["auto", "on", "off"],
        default="auto",
        help=f"run the loop thread under SCHED_FIFO {REALTIME_PRIORITY}: auto (when permitted; "
        "default), on (refuse to start otherwise), off",
    )
    add_zenoh_arguments(parser)


def load_config(args: argparse.Namespace) -> DeviceConfig:
    cfg = load_toml(args.config, DeviceConfig) if args.config else DeviceConfig()
    data = msgspec.to_builtins(cfg)
    if args.device_id:
        data["device_id"] = args.device_id
    if args.mode:
        data["start_mode"] = args.mode
    if args.fallback:
        data["fallback"] = args.fallback
    data["zenoh"] = msgspec.to_builtins(zenoh_from_args(cfg.zenoh, args))
    return convert(data, DeviceConfig, source="command line")


def run_cmd(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0:
        raise NegdampError(f"--duration must be positive, got {args.duration}")
    cfg = load_config(args)
    subject = load_toml(args.subject, SubjectConfig) if args.subject else None
    course = load_toml(args.course, CourseConfig) if args.course else None
    backend = BACKENDS[args.backend](
        BackendOptions(
            loop_hz=cfg.controller.loop_hz, seed=args.seed, subject=subject, course=course
        )
    )
    # A short GIL switch interval: the loop thread gets the interpreter back within 0.5 ms of its
    # deadline even while the publisher thread is encoding (default 5 ms).
    sys.setswitchinterval(0.0005)
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    session = open_session(cfg.zenoh)
    clock = MonotonicClock()
    config_json = json.dumps(
        {"device": msgspec.to_builtins(cfg), "backend": dataclasses.asdict(backend.metadata())}
    ).encode()
    link = ZenohLink(
        session, cfg.device_id, queue_size=cfg.queue_batches, config_reply=lambda: config_json
    )
    timer = LoopTimer(1.0 / cfg.controller.loop_hz, clock=clock)
    core = DeviceCore(cfg, backend, link, clock.now())
    cpu0 = cpu_seconds()
    where = ", ".join(cfg.zenoh.listen + cfg.zenoh.connect) or "default endpoints"
    print(
        f"negdamp device {cfg.device_id}: {backend.metadata().description}; "
        f"{cfg.controller.loop_hz:g} Hz, {cfg.start_mode} mode, zenoh {cfg.zenoh.mode.value} "
        f"on {where}",
        file=sys.stderr,
        flush=True,
    )
    # The loop runs on this thread; Zenoh's and the publisher's threads exist already and keep
    # the ordinary policy.
    realtime = "off"
    if args.realtime != "off":
        why_not = set_realtime(REALTIME_PRIORITY)
        if why_not is None:
            realtime = f"SCHED_FIFO {REALTIME_PRIORITY}"
        elif args.realtime == "on":
            link.close()
            session.close()
            raise NegdampError(f"--realtime on: {why_not}")
        else:
            realtime = f"off: {why_not}"
            print(
                f"negdamp device: warning: {why_not}; the loop runs unprioritised", file=sys.stderr
            )
    core.event(
        "info",
        "start",
        f"device started ({backend.metadata().kind}; loop scheduling {realtime})",
        clock.now(),
    )
    try:
        run_loop(core, timer, clock, duration_s=args.duration, should_stop=stop)
    finally:
        shutdown(core, timer, clock)
        stats = timer.stats()
        final = core.status(clock.now(), timer, 0.0)
        link.send("status", final)
        link.close()
        session.close()
    summary = {
        "device_id": cfg.device_id,
        "ticks": core.tick,
        "timing": dataclasses.asdict(stats),
        "telemetry_batches": core.counters.batches,
        "telemetry_samples": core.tick,
        "telemetry_dropped": link.dropped,
        "commands_accepted": core.counters.accepted,
        "commands_rejected": final.commands_rejected,
        "state": core.state.name.lower(),
        "work_us_p50": final.loop.work_p50_us,
        "work_us_p99": final.loop.work_p99_us,
        "wall_s": time.monotonic() - core.t0,
        "realtime": realtime,
        "cpu_pct": 100.0 * (cpu_seconds() - cpu0) / max(1e-9, time.monotonic() - core.t0),
    }
    if args.summary:
        Path(args.summary).write_text(json.dumps(summary, indent=2))
    print(
        f"negdamp device {cfg.device_id}: stopped after {core.tick} ticks, "
        f"{stats.late_ticks} late, {core.counters.accepted} commands accepted",
        file=sys.stderr,
    )
    return 0


def run(args: argparse.Namespace) -> int:
    return run_cmd(args)

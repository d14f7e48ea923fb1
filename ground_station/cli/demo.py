"""``negdamp demo``: the main job — a device and a ground station as two OS processes over real
Zenoh on loopback, tuning β on the simulated 90 s multi-terrain course.

This module parses the options, calls :mod:`ground_station.demo` (which runs the processes, reads
what they wrote under ``--out`` and analyses the recording) and prints one summary (also
``--json``), after saving it: a closed stdout (``negdamp demo | head -1``) loses nothing. The
library and its NumPy are imported when the demo runs, not for ``--help``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TextIO

from ground_station.launch import free_port, port_free
from ground_station.viewer import live
from shared import argtypes as types
from shared.config import (
    DEFAULT_SUBJECT,
    CourseConfig,
    SubjectConfig,
    TunerConfig,
    TunerStrategy,
    default_course,
    load_toml,
)
from shared.errors import NegdampError

if TYPE_CHECKING:
    from ground_station import demo

TRUTH_LABEL = "true best β (simulator ground truth)"
"""``demo.TRUTH_LABEL``."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--duration",
        type=types.number(gt=0.0, le=86400.0, unit="s"),
        help="seconds (default: the whole course)",
    )
    parser.add_argument("--course", metavar="FILE.toml", help="course (default: the 90 s route)")
    parser.add_argument(
        "--backend",
        choices=["sim", "can-servo-emulated"],
        default="sim",
        help="the device's backend: the simulator, or emulated CAN servos moved by it "
        "(docs/can-servo.md)",
    )
    parser.add_argument("--subject", metavar="FILE.toml", help="simulated subject")
    parser.add_argument("--endpoint", help="loopback endpoint, default tcp/127.0.0.1:<free port>")
    parser.add_argument(
        "--router",
        action="store_true",
        help="through a Zenoh router: it listens on the endpoint, device and station are clients",
    )
    parser.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh JSON5 configuration for every process (e.g. deploy/zenoh/lowlatency.json5)",
    )
    parser.add_argument("--out", help="output folder (default runs/demo-<timestamp>)")
    parser.add_argument("--seed", type=types.seed, default=0)
    parser.add_argument(
        "--devices",
        type=types.integer(ge=1, le=64),
        default=1,
        help="simulated devices (one process; ids exo1 … exoN), all tuned by one station",
    )
    parser.add_argument(
        "--tuner",
        choices=[s.value for s in TunerStrategy],
        help=f"tuner strategy (default {TunerConfig().strategy.value}; docs/tuner.md)",
    )
    parser.add_argument(
        "--cpu-latency",
        choices=["auto", "on", "off"],
        default="auto",
        help="the device's CPU wake-up latency request (see negdamp device --help; default auto)",
    )
    parser.add_argument(
        "--no-truth",
        action="store_true",
        help=f"skip the {TRUTH_LABEL}: a fixed-β sweep of the subject before the run (~10 s)",
    )
    parser.add_argument("--quiet", action="store_true", help="no live status line")
    parser.add_argument(
        "--json", type=types.output_file, metavar="PATH", help="also write the summary as JSON"
    )
    live.add_arguments(parser, headless_default="save OUT/session.rrd")


def _check_ports(endpoint: str | None, view: live.Options) -> str:
    """The endpoint (a free port unless given); a clear error where a port is already taken,
    before any child starts."""
    from ground_station import demo  # noqa: PLC0415

    if endpoint is None:
        return f"tcp/127.0.0.1:{free_port()}"
    endpoint = demo.check_endpoint(endpoint)
    port = int(endpoint.rpartition(":")[2])
    if not port_free(port):
        raise NegdampError(f"--endpoint {endpoint}: port {port} is in use: choose another")
    if view.mode is live.Mode.SERVE:
        for p, flag in ((view.grpc_port, "--rerun-port"), (view.web_port, "--rerun-web-port")):
            if p == port:
                raise NegdampError(f"{flag} {p} is the endpoint's port: choose another")
    return endpoint


def plan_from_args(args: argparse.Namespace) -> demo.Plan:
    """The run the options ask for; a bad file, value or taken port fails here, not in a child.
    The files and options are checked before the demo's modules load (the simulator, SciPy and
    the report's plotting: ~3 s on the 2-vCPU lab machine), so a bad one is named at once."""
    from ground_station.output import run_dir  # noqa: PLC0415

    course: CourseConfig = load_toml(args.course, CourseConfig) if args.course else default_course()
    subject = load_toml(args.subject, SubjectConfig) if args.subject else DEFAULT_SUBJECT
    duration = args.duration if args.duration is not None else course.duration_s
    if not 0 < duration <= course.duration_s:
        raise NegdampError(f"--duration must be in (0, {course.duration_s:g}] s, got {duration}")
    view = live.options_from_args(args, live.Options(live.Mode.SAVE, path=None))
    if view.mode is live.Mode.SERVE:
        for p, flag in ((view.grpc_port, "--rerun-port"), (view.web_port, "--rerun-web-port")):
            if not port_free(p):
                raise NegdampError(f"{flag} {p} is in use: choose another port")
    if args.backend != "sim" and args.devices != 1:
        raise NegdampError(
            f"--backend {args.backend} runs one device, not --devices {args.devices}"
        )
    from ground_station import demo  # noqa: PLC0415

    endpoint = _check_ports(args.endpoint, view)
    out = run_dir(args.out, "demo")
    if view.mode is live.Mode.SAVE and view.path is None:
        view = dataclasses.replace(view, path=out / "session.rrd")
    return demo.Plan(
        out=out,
        endpoint=endpoint,
        course=course,
        duration_s=duration,
        view=view,
        course_file=args.course,
        subject_file=args.subject,
        subject=subject,
        devices=args.devices,
        seed=args.seed,
        router=args.router,
        zenoh_config=args.zenoh_config,
        tuner=args.tuner,
        cpu_latency=args.cpu_latency,
        truth=not args.no_truth,
        backend=args.backend,
        status_every_s=None if args.quiet else demo.STATUS_EVERY_S,
    )


def _say(text: str = "", *, file: Any = None) -> None:
    """Print and flush; a reader that went away (``| head``) silences stdout instead of failing."""
    stream = file or sys.stdout
    try:
        print(text, file=stream, flush=True)
    except BrokenPipeError:
        # Further writes, and the interpreter's flush at exit, go nowhere (Python's documented
        # remedy for SIGPIPE: https://docs.python.org/3/library/signal.html#note-on-sigpipe).
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, stream.fileno())


class _Status:
    """The one-line live status on stderr (issue #17 item 7): in place on a terminal, refreshed
    once a second (the station writes its status once a second in a demo,
    :data:`ground_station.demo.STATUS_EVERY_S`); into a file or pipe, a line every 5 s when it
    changed. Off with ``--quiet`` (the plan then asks the station for no status period).
    ``clock`` and ``stream``: a test's."""

    def __init__(
        self,
        plan: demo.Plan,
        clock: Callable[[], float] = time.monotonic,
        stream: TextIO | None = None,
    ) -> None:
        from ground_station import demo  # noqa: PLC0415

        self.reader = demo.StatusReader(plan.out / "ground.log")
        self.duration = plan.duration_s
        self.enabled = plan.status_every_s is not None
        self.clock = clock
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.every = 1.0 if self.tty else 5.0
        self.next = 0.0
        self.shown = False

    def tick(self, elapsed: float) -> None:
        now = self.clock()
        if not self.enabled or now < self.next:
            return
        self.next = now + self.every
        changed = self.reader.poll()
        if not (changed or self.tty):
            return
        line = self.reader.line(elapsed, self.duration)
        if self.tty:
            self.stream.write("\r\033[K" + line[: _columns(self.stream) - 1])
            self.stream.flush()
            self.shown = True
        else:
            _say(line, file=self.stream)

    def end(self) -> None:
        if self.shown:
            self.stream.write("\n")
            self.stream.flush()


def _columns(stream: TextIO) -> int:
    """The terminal's width; 100 where it reports none (a new pseudo-terminal says 0)."""
    try:
        return os.get_terminal_size(stream.fileno()).columns or 100
    except (OSError, ValueError):
        return 100


def _truth(plan: demo.Plan) -> dict[str, Any] | None:
    """The subject's true best β, before the children start (progress bar on stderr)."""
    from ground_station import demo  # noqa: PLC0415
    from ground_station.output import progress  # noqa: PLC0415

    if not plan.truth:
        return None
    with progress(demo.truth_points(plan), "true best β") as bar:
        truth = demo.true_best(plan, on_done=bar.update)
    if truth is not None:
        _say(
            f"{TRUTH_LABEL} of subject {truth['subject']}: {truth['method']}; "
            f"{truth['seconds']:.1f} s, before the run (device and tuner never read it)"
        )
    return truth


def run(args: argparse.Namespace) -> int:
    from ground_station.output import write_json  # noqa: PLC0415

    # SIGTERM (`timeout`, systemd, a closing terminal) ends the demo as Ctrl-C does: the
    # finally clauses stop its station and device instead of leaving them running.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    plan = plan_from_args(args)
    from ground_station import demo  # noqa: PLC0415

    _say(
        f"negdamp demo: device ⇄ {'router ⇄ ' if plan.router else ''}ground station over Zenoh "
        f"on {plan.endpoint}; "
        f"{plan.duration_s:g} s of course {plan.course.name!r}; output in {plan.out}"
    )
    truth = _truth(plan)
    status = _Status(plan)
    try:
        wall = demo.run_processes(
            plan, on_url=lambda url: _say(f"Rerun web viewer: {url}"), on_tick=status.tick
        )
    finally:
        status.end()
    rec, recs = demo.recording(plan)
    summary = demo.build_summary(plan.out, plan.endpoint, wall, recs, truth)
    lines = []
    if rec.exists() and plan.devices > demo.MAX_ANALYSED_DEVICES:
        lines.append(f"\nrecording {rec} (analyze it with: negdamp analyze {rec})")
    elif recs:
        true_best = {k: v["best_beta"] for k, v in truth["terrains"].items()} if truth else None
        _, report = demo.write_report(
            recs, rec, plan.out / "analysis", plan.subject.mass_kg, true_best
        )
        summary["report"] = str(report)
        lines.append(f"\nrecording {rec}; report {summary['report']}")
    view = plan.view
    if view.mode is live.Mode.SAVE and view.path is not None and view.path.exists():
        summary["rerun"] = str(view.path)
        files = live.parts(view.path)
        if len(files) > 1:
            summary["rerun_parts"] = [str(f) for f in files]
        lines.append(
            f"Rerun recording {view.path}: open it with  rerun {' '.join(map(str, files))}"
        )
    write_json(plan.out / "summary.json", summary)
    write_json(args.json, summary)
    _say(format_summary(summary))
    for line in lines:
        _say(line)
    return 0


def format_summary(s: dict[str, Any]) -> str:
    """The summary as the demo prints it: loop, link and tuner figures, then per terrain."""
    from ground_station.output import table  # noqa: PLC0415

    def f(v: Any, spec: str = ".2f") -> str:
        return "—" if v is None else format(v, spec)

    rej = ", ".join(f"{k} {v}" for k, v in s["commands_rejected"].items()) or "none"
    parts = [
        f"""
ticks {s["ticks"]}   mean rate {s["mean_rate_hz"]:.2f} Hz   late (> 1 ms) {s["late_ticks"]} \
({100 * s["late_fraction"]:.2f} %)   missed deadlines {s["missed_deadlines"]}   max lateness \
{s["max_lateness_ms"]:.1f} ms
per-tick work p50 {s["work_us_p50"]:.1f} µs, p99 {s["work_us_p99"]:.1f} µs   loop \
{s.get("device_scheduling") or "—"}
samples sent {s["samples_sent"]}   received {s["samples_received"]}   gaps \
{s["telemetry_gaps"]}   dropped batches {s["telemetry_dropped_batches"]}
telemetry latency p50 {f(s["latency_ms_p50"])} ms, p99 {f(s["latency_ms_p99"])} ms
windows scored {s["windows_scored"]}   failed {s["windows_failed"]} {s["failed_reasons"] or ""}
β commands accepted {s["commands_accepted"]}   rejected: {rej}
β round trip (window end → applied, seen in telemetry) p50 {f(s["round_trip_ms_p50"])} ms, \
p99 {f(s["round_trip_ms_p99"])} ms
β applied on the device (window end → its tick) p50 {f(s["apply_ms_p50"])} ms, \
p99 {f(s["apply_ms_p99"])} ms   best β so far {f(s["best_beta"])}"""
    ]
    if s.get("fleet"):
        parts += ["", _fleet_table(s["fleet"])]
    if s["terrains"]:
        truth = "true_best_beta" in s
        head = ["terrain", "time (s)", "mean β", *([TRUTH_LABEL] if truth else [])]
        rows = [
            [
                f"{t['tag']} {t['terrain']}",
                t["seconds"],
                t["beta_mean"],
                *([t.get("true_best_beta")] if truth else []),
                t["negative_power_pct"],
            ]
            for t in s["terrains"]
        ]
        parts += ["", table([*head, "negative power (%)"], rows)]
    return "\n".join(parts)


def print_summary(s: dict[str, Any]) -> None:
    _say(format_summary(s))


def _fleet_table(fleet: list[dict[str, Any]]) -> str:
    from ground_station.output import table  # noqa: PLC0415

    return table(
        ["device", "received", "gaps", "scored", "failed", "RTT p99 (ms)", "best β"],
        [
            [
                d["device_id"],
                d["samples_received"],
                d["gaps"],
                d["windows_scored"],
                d["windows_failed"],
                d["round_trip_ms_p99"],
                d["best_beta"],
            ]
            for d in fleet
        ],
    )

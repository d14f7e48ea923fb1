"""The main job (``negdamp demo``): a device and a ground station as two OS processes over real
Zenoh on loopback, tuning β on the simulated multi-terrain course.

:func:`run_processes` starts the ground station (listening on an explicit loopback endpoint, or
through a router), waits until it accepts connections, starts the device (connecting to it), lets
the device run its course and stops the station with SIGINT. :func:`build_summary` then reads what
both wrote under the output folder (the device's and station's summaries, the recording or the
station's telemetry file) and :func:`write_report` analyses the recording (§II-E) with the
simulated subject's body mass. ``ground_station/cli/demo.py`` parses, calls these and prints.

A library module beside ``launch.py`` (not under ``offline/``, which runs without processes or
Zenoh): the benchmarks and the soak drive the same command, as a child process.
"""

from __future__ import annotations

import datetime as dt
import json
import re
import signal
import subprocess
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ground_station.analysis.bouts import loop_rate_hz, tick_grid
from ground_station.analysis.terrain import terrain_summaries
from ground_station.launch import log_tail, spawn, stop_child, wait_listening, wait_ready
from ground_station.offline import experiments
from ground_station.output import write_json
from ground_station.recording.reader import DeviceRecording, load
from ground_station.report.report import DeviceReport, analyze_device, write_html
from ground_station.viewer import live
from shared.config import DEFAULT_SUBJECT, CourseConfig, SubjectConfig, Terrain
from shared.errors import NegdampError

MAX_ANALYSED_DEVICES = 4
"""A fleet larger than this is only recorded: its analysis is left to ``negdamp analyze``."""

STATUS_EVERY_S = 1.0
"""The station's status period in a demo: the live line refreshes once a second (issue #17)."""


@dataclass(frozen=True)
class Plan:
    """One demo run, as the command line asked for it (checked)."""

    out: Path
    endpoint: str
    """``tcp/127.0.0.1:PORT``: the station listens here (or the router, with ``router``)."""
    course: CourseConfig
    duration_s: float
    view: live.Options
    course_file: str | None = None
    subject_file: str | None = None
    subject: SubjectConfig = DEFAULT_SUBJECT
    """The simulated person (``subject_file``'s, else the device's default): the report's mass."""
    devices: int = 1
    seed: int = 0
    router: bool = False
    zenoh_config: str | None = None
    tuner: str | None = None
    cpu_latency: str = "auto"
    truth: bool = True
    """Compute the subject's true best β per terrain (simulator ground truth) before the run."""
    backend: str = "sim"
    """The device's ``--backend``: ``sim`` or ``can-servo-emulated`` (docs/can-servo.md)."""
    status_every_s: float | None = STATUS_EVERY_S
    """The station's status period (``negdamp ground --status-every``; None: its default, 5 s
    into its log): the demo's live line shows what the station last wrote (issue #17)."""

    @property
    def host_port(self) -> tuple[str, int]:
        _, _, addr = self.endpoint.partition("/")
        host, _, port = addr.rpartition(":")
        return host, int(port)


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` if it is a loopback TCP endpoint, else a :class:`NegdampError`."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto != "tcp" or host not in {"127.0.0.1", "localhost"} or not port.isdigit():
        raise NegdampError(f"--endpoint must be tcp/127.0.0.1:PORT (loopback), got {endpoint!r}")
    if not 0 < int(port) < 65536:
        raise NegdampError(f"--endpoint {endpoint}: the port must be 1–65535")
    return endpoint


def _view_args(view: live.Options, truth: Path | None) -> list[str]:
    """The station's ``--rerun …`` options for the demo's view (``truth``: the true best β file,
    for the viewer alone)."""
    args = ["--rerun", view.mode.value]
    if view.path is not None:
        args.append(str(view.path))
    if truth is not None and view.mode is not live.Mode.OFF:
        args += ["--rerun-truth", str(truth)]
    return [
        *args,
        "--rerun-port",
        str(view.grpc_port),
        "--rerun-web-port",
        str(view.web_port),
        "--rerun-memory",
        view.memory_limit,
        "--rerun-window",
        str(view.window_s),
        "--rerun-roll",
        "0" if view.roll_s is None else f"{view.roll_s / 60.0:g}",
    ]


def _zenoh_args(plan: Plan) -> tuple[list[str], list[str]]:
    """(the config file option for every process, the client options with a router)."""
    zargs = ["--zenoh-config", plan.zenoh_config] if plan.zenoh_config else []
    return zargs, ["--zenoh-mode", "client", "--connect", plan.endpoint]


def _ground_args(plan: Plan) -> list[str]:
    zargs, client = _zenoh_args(plan)
    out = plan.out
    return [
        "ground",
        *(client if plan.router else ["--listen", plan.endpoint]),
        *zargs,
        "--out",
        str(out / "ground"),
        "--study-dir",
        str(out / "studies"),
        "--summary",
        str(out / "ground" / "summary.json"),
        *_view_args(plan.view, truth_path(plan) if truth_path(plan).exists() else None),
        *(["--tuner", plan.tuner] if plan.tuner else []),
        *(["--status-every", f"{plan.status_every_s:g}"] if plan.status_every_s else []),
    ]


def _device_args(plan: Plan) -> list[str]:
    zargs, client = _zenoh_args(plan)
    return [
        "device",
        *(client if plan.router else ["--connect", plan.endpoint]),
        *zargs,
        "--duration",
        str(plan.duration_s),
        "--seed",
        str(plan.seed),
        "--summary",
        str(plan.out / "device_summary.json"),
        "--count",
        str(plan.devices),
        "--cpu-latency",
        plan.cpu_latency,
        "--backend",
        plan.backend,
        *(["--course", plan.course_file] if plan.course_file else []),
        *(["--subject", plan.subject_file] if plan.subject_file else []),
    ]


def _wait_station(plan: Plan, ground: subprocess.Popen[bytes]) -> None:
    host, port = plan.host_port
    log = plan.out / "ground.log"
    if not plan.router:
        wait_listening(host, port, 20.0, ground, log=log)
        return
    # A client opens no port: wait for the station's start-up line.
    wait_ready(
        lambda: log.exists() and "negdamp ground" in log.read_text(errors="replace"),
        20.0,
        ground,
        "the ground station",
        "did not start",
        log,
    )


_URL_LINE = re.compile(r"negdamp ground: Rerun web viewer at (\S+)")
_ERROR_LINE = re.compile(r"^negdamp ground: error: (.+)$", re.MULTILINE)


def _served_url(plan: Plan, ground: subprocess.Popen[bytes]) -> str:
    """The web viewer's address as the station printed it once it served it (never a URL
    computed here: another program may hold the port, even one taken after the demo's check;
    the station prints it only once it listens on both ports itself). A station that could not
    serve: its own error, which names the port, then the log."""
    log = plan.out / "ground.log"
    found: list[str] = []

    def printed() -> bool:
        m = _URL_LINE.search(log.read_text(errors="replace")) if log.exists() else None
        if m:
            found.append(m.group(1))
        return m is not None

    try:
        wait_ready(printed, 30.0, ground, "the ground station", "did not serve the viewer", log)
    except NegdampError as exc:
        why = _ERROR_LINE.search(log.read_text(errors="replace")) if log.exists() else None
        if why is None:
            raise
        raise NegdampError(
            f"the ground station did not serve the Rerun viewer: {why.group(1)}\n{exc}"
        ) from None
    return found[0]


class ChildError(NegdampError):
    """A child process failed: which, its exit code and the tail of its log."""

    def __init__(self, what: str, code: int | None, log: Path, detail: str = "") -> None:
        if code is None:
            how = "was stopped"
        elif code < 0:
            how = f"was killed by signal {signal.Signals(-code).name}"
        else:
            how = f"exited with code {code}"
        super().__init__(f"{what} {how}{detail} ({log}):\n{log_tail(log)}")


def run_processes(
    plan: Plan,
    on_url: Callable[[str], None] = print,
    on_tick: Callable[[float], None] | None = None,
) -> float:
    """Router (if asked), station and device as child processes until the device has run its
    course; the wall time of the device's run. ``on_url`` gets the web viewer's address (serve);
    ``on_tick(seconds since the device started)`` is called about ten times a second.

    Both children are supervised: the first to fail stops the other, and the error (a
    :class:`ChildError`) carries its exit code and the tail of its log."""
    (plan.out / "ground").mkdir(exist_ok=True)
    router: subprocess.Popen[bytes] | None = None
    if plan.router:
        zargs, _ = _zenoh_args(plan)
        router = spawn(["router", "--listen", plan.endpoint, *zargs], plan.out / "router.log")
        wait_listening(*plan.host_port, 20.0, router, "the router", plan.out / "router.log")
    ground = spawn(_ground_args(plan), plan.out / "ground.log")
    device: subprocess.Popen[bytes] | None = None
    try:
        _wait_station(plan, ground)
        if plan.view.mode is live.Mode.SERVE:
            on_url(_served_url(plan, ground))
        t0 = time.monotonic()
        device = spawn(_device_args(plan), plan.out / "device.log")
        _supervise(plan, ground, device, router, on_tick)
        wall = time.monotonic() - t0
    finally:
        if device is not None:
            stop_child(device, 10.0)
        ground_rc = stop_child(ground, 20.0)
        if router is not None:
            stop_child(router, 10.0)
    if not (plan.out / "ground" / "summary.json").exists():
        log = plan.out / "ground.log"
        raise ChildError("the ground station", ground_rc, log, " and wrote no summary")
    return wall


def _supervise(
    plan: Plan,
    ground: subprocess.Popen[bytes],
    device: subprocess.Popen[bytes],
    router: subprocess.Popen[bytes] | None,
    on_tick: Callable[[float], None] | None,
) -> None:
    """Until the device ends its course; the first child to fail (or a device past its time
    limit) raises, and the caller stops the others."""
    # The device runs its course's ticks; a loop that fell behind takes longer than the course.
    # Past 20 % more it is stopped, and the run reports so.
    limit = 1.2 * plan.duration_s + 60.0
    t0 = time.monotonic()
    while device.poll() is None:
        if ground.poll() is not None:
            log = plan.out / "ground.log"
            raise ChildError("the ground station", ground.returncode, log, " while the device ran")
        if router is not None and router.poll() is not None:
            raise ChildError("the router", router.returncode, plan.out / "router.log")
        if time.monotonic() - t0 > limit:
            raise NegdampError(
                f"the device had not finished its {plan.duration_s:g} s course after {limit:g} s "
                f"(its loop fell behind; stopped): see {plan.out}/device.log"
            )
        if on_tick is not None:
            on_tick(time.monotonic() - t0)
        time.sleep(0.1)  # polling two children; no event to wait on across processes
    if device.returncode != 0:
        raise ChildError("the device", device.returncode, plan.out / "device.log")


# --- the live status line ------------------------------------------------------------------

_STATUS = re.compile(
    r"^(?P<dev>[A-Za-z0-9][\w.\-]*): +(?P<rate>[\d.]+|—) Hz +late (?P<late>\S+) +β (?P<beta>\S+)"
    r" +f (?P<f>\S+) +windows (?P<scored>\d+) scored/(?P<failed>\d+) failed"
)


@dataclass
class StatusReader:
    """The station's status lines (``ground.log``: rate, β, windows per device), read as they
    come, for the demo's one-line live status; nothing is asked of the children."""

    log: Path
    offset: int = 0
    latest: dict[str, dict[str, str]] = field(default_factory=dict)

    def poll(self) -> bool:
        """Read what was appended; whether a device's status changed."""
        try:
            with self.log.open("rb") as f:
                f.seek(self.offset)
                data = f.read()
        except OSError:
            return False
        end = data.rfind(b"\n") + 1
        self.offset += end
        changed = False
        for line in data[:end].decode(errors="replace").splitlines():
            m = _STATUS.match(line.strip())
            if m and self.latest.get(m["dev"]) != m.groupdict():
                self.latest[m["dev"]] = m.groupdict()
                changed = True
        return changed

    def line(self, elapsed_s: float, duration_s: float, limit: int = 3) -> str:
        """``[12 s/90 s] exo1 500.0 Hz, β 1.75, 4 windows (0 failed) | …``"""
        parts = [
            f"{d}: {s['rate']} Hz, β {s['beta']}, {s['scored']} windows ({s['failed']} failed)"
            for d, s in list(self.latest.items())[:limit]
        ]
        more = f" | … {len(self.latest) - limit} more" if len(self.latest) > limit else ""
        body = " | ".join(parts) or "waiting for the station's first status"
        return f"[{elapsed_s:3.0f} s/{duration_s:g} s] {body}{more}"


# --- the simulator's ground truth ------------------------------------------------------------

TRUTH_LABEL = "true best β (simulator ground truth)"
TRUTH_SCORED_S = 30.0
"""Scored seconds per β and terrain of the truth's sweep (after ``SWEEP_SETTLE_S`` of walking)."""


def truth_path(plan: Plan) -> Path:
    return plan.out / "true_best_beta.json"


def walked_terrains(course: CourseConfig, duration_s: float) -> list[Terrain]:
    """The walking terrains of the course's first ``duration_s``, in order of first visit."""
    out: dict[Terrain, None] = {}
    t = 0.0
    for seg in course.segments:
        if t >= duration_s:
            break
        if seg.terrain is not Terrain.STANDING:
            out[seg.terrain] = None
        t += seg.duration_s
    return list(out)


def true_best(plan: Plan, on_done: Callable[[], None] | None = None) -> dict[str, Any] | None:
    """The simulated subject's best fixed β per walking terrain of the run, from a sweep of that
    person (:func:`experiments.true_best_beta`), written to ``OUT/true_best_beta.json``; None when
    the run walks no terrain. Computed here, before the children start: the device and the tuner
    never see it (only the viewer is given the file)."""
    terrains = walked_terrains(plan.course, plan.duration_s)
    if not terrains:
        return None
    t0 = time.perf_counter()
    bests = experiments.true_best_beta(
        plan.subject, terrains, plan.seed, duration_s=TRUTH_SCORED_S, jobs=1, on_done=on_done
    )
    truth = {
        "label": TRUTH_LABEL,
        "subject": plan.subject.subject_id,
        "method": "fixed-β sweep of this subject per terrain: "
        f"{len(experiments.DEFAULT_SWEEP_BETAS)} β × ({experiments.SWEEP_SETTLE_S:g} s walked + "
        f"{TRUTH_SCORED_S:g} s scored), "
        "quadratic fit (negdamp sim sweep)",
        "seconds": time.perf_counter() - t0,
        "terrains": {
            b.terrain: {
                "best_beta": b.best_beta,
                "interior": b.interior,
                "f_range": b.f_range,
                "window_sd": b.window_sd,
                "resolved": b.resolved,
            }
            for b in bests
        },
    }
    write_json(truth_path(plan), truth)
    return truth


def truth_points(plan: Plan) -> int:
    """Simulations :func:`true_best` runs (its progress bar's total)."""
    return len(walked_terrains(plan.course, plan.duration_s)) * len(experiments.DEFAULT_SWEEP_BETAS)


def recording(plan: Plan) -> tuple[Path, dict[str, DeviceRecording]]:
    """The station's recording and, for up to :data:`MAX_ANALYSED_DEVICES` devices, its
    devices with telemetry."""
    rec = plan.out / "ground" / "recording.mcap"
    if not rec.exists() or plan.devices > MAX_ANALYSED_DEVICES:
        return rec, {}
    return rec, {d: r for d, r in load(rec).items() if r.arrays}


def write_report(
    recs: Mapping[str, DeviceRecording],
    source: Path,
    out: Path,
    mass_kg: float,
    true_best: Mapping[str, float] | None = None,
) -> tuple[list[DeviceReport], Path]:
    """The §II-E analysis of each device (``mass_kg``: the simulated subject's) and the HTML
    report, in ``out``; ``true_best``: per terrain, the :func:`true_best` β beside the tuned."""
    out.mkdir(exist_ok=True)
    reports = [analyze_device(r, mass_kg, out) for r in recs.values()]
    write_html(reports, source, out / "report.html", true_best=true_best)
    return reports, out / "report.html"


# --- the summary ------------------------------------------------------------------------------


def build_summary(
    out: Path,
    endpoint: str,
    wall_s: float,
    recs: Mapping[str, DeviceRecording] | None = None,
    truth: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The run's summary from the two processes' summaries; the per-terrain numbers from the
    recording (``recs``), or from the station's telemetry file when it wrote no recording;
    beside each terrain's tuned mean β, the :func:`true_best` β of ``truth``."""
    dev = json.loads((out / "device_summary.json").read_text())
    gs = json.loads((out / "ground" / "summary.json").read_text())
    device_id = dev["device_id"]
    summary: dict[str, Any] = {
        "endpoint": endpoint,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "device_id": device_id,
        "wall_s": wall_s,
        **_device_and_link(dev, gs["devices"].get(device_id, {})),
        "terrains": [],
    }
    if "fleet" in dev:
        summary["fleet"] = [
            _fleet_row(d, gs["devices"].get(d["device_id"], {})) for d in dev["fleet"]
        ]
    npz = out / "ground" / f"telemetry_{device_id}.npz"
    cols: Mapping[str, np.ndarray] | None = None
    if recs and device_id in recs:
        cols = recs[device_id].arrays
    elif npz.exists():
        cols = np.load(npz)
    if cols is not None and "terrain" in cols and cols["t_s"].size > 1000:
        summary["terrains"] = _terrains(cols)
    if truth is not None:
        summary["true_best_beta"] = dict(truth)
        for row in summary["terrains"]:
            row["true_best_beta"] = truth["terrains"].get(row["terrain"], {}).get("best_beta")
    return summary


_STATION_DELAYS = (
    "latency_ms_p50",
    "latency_ms_p99",
    "round_trip_ms_p50",
    "round_trip_ms_p99",
    "round_trip_ms_max",
    "apply_ms_p50",
    "apply_ms_p99",
    "apply_ms_max",
)
"""The station's delay figures of a device (``negdamp ground --summary``), copied as they are."""


def _device_and_link(dev: dict[str, Any], g: dict[str, Any]) -> dict[str, Any]:
    """The device's loop and link figures (``dev``: its summary) beside the station's view of
    the same device (``g``)."""
    timing = dev["timing"]
    return {
        "ticks": dev["ticks"],
        "late_ticks": timing["late_ticks"],
        "late_fraction": timing["late_ticks"] / max(1, timing["ticks"]),
        # Deadlines skipped after a long overrun are neither served nor late: counted apart,
        # and together with the late ones as the share of all deadlines not met on time.
        "missed_deadlines": timing["missed_deadlines"],
        "late_or_missed_fraction": (timing["late_ticks"] + timing["missed_deadlines"])
        / max(1, timing["ticks"] + timing["missed_deadlines"]),
        "mean_rate_hz": timing["mean_rate_hz"],
        "max_lateness_ms": timing["max_lateness_s"] * 1e3,
        "work_us_p50": dev["work_us_p50"],
        "work_us_p99": dev["work_us_p99"],
        "device_cpu_pct": dev.get("cpu_pct"),
        "device_scheduling": dev.get("realtime"),
        "samples_sent": dev["telemetry_samples"],
        "samples_received": g.get("samples_received", 0),
        "telemetry_dropped_batches": dev["telemetry_dropped"],
        "telemetry_gaps": g.get("gaps", 0),
        "windows_scored": g.get("windows_scored", 0),
        "windows_failed": g.get("windows_failed", 0),
        "failed_reasons": g.get("failed_reasons", {}),
        "commands_accepted": dev["commands_accepted"],
        "commands_rejected": dev["commands_rejected"],
        **{k: g.get(k) for k in _STATION_DELAYS},
        "first_apply_ms": g.get("first_apply_ms"),
        "best_beta": (g.get("best") or {}).get("beta"),
    }


def _fleet_row(d: dict[str, Any], gd: dict[str, Any]) -> dict[str, Any]:
    """One device of a fleet: its summary ``d`` beside the station's ``gd``."""
    return {
        "device_id": d["device_id"],
        "samples_sent": d["telemetry_samples"],
        "samples_received": gd.get("samples_received", 0),
        "gaps": gd.get("gaps", 0),
        "windows_scored": gd.get("windows_scored", 0),
        "windows_failed": gd.get("windows_failed", 0),
        "round_trip_ms_p99": gd.get("round_trip_ms_p99"),
        "commands_accepted": d["commands_accepted"],
        "best_beta": (gd.get("best") or {}).get("beta"),
    }


def _terrains(cols: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    """Time, mean β and negative power per terrain (the paper's Fig. 8), at the loop rate the
    telemetry shows; velocity and power on the tick grid, not the jittery ``t_s``, as
    ``negdamp analyze`` computes them (:func:`ground_station.report.report.analyze_device`)."""
    q = np.column_stack([cols["q_left"], cols["q_right"]])
    tau = np.column_stack([cols["tau_applied_left"], cols["tau_applied_right"]])
    t = tick_grid(cols["tick"], cols["t_s"])
    _, terrains = terrain_summaries(t, q, tau, cols["beta"], cols["terrain"], loop_rate_hz(t))
    return [
        {
            "terrain": s.terrain,
            "tag": s.tag,
            "seconds": s.seconds,
            "beta_mean": s.beta_mean,
            "negative_power_pct": s.negative_power_pct,
        }
        for s in terrains
    ]

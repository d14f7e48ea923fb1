"""Live monitoring in Rerun (docs/architecture.md#shape): every telemetry stream, the tuner's
windows, device status
and events, with a default blueprint.

The station hands decoded messages to :class:`LiveView` and goes on: ``telemetry()``, ``status()``,
``event()`` and ``window()`` only put onto a bounded queue (never blocking; when full the message
is dropped *for display*, counted). A thread of its own drains the queue and, every ``flush_s``,
sends each device's accumulated samples with one ``send_columns`` call per entity — never one log
call per 500 Hz sample. When the thread falls behind (the queue more than half full) it decimates
the 500 Hz streams for display, counted as well. Tuning and recording never wait on Rerun.

Entities, per device ``D`` (``device/<id>``), on the timelines ``device_time`` (the device's own
clock, seconds since its loop started) and ``tick`` (its tick index):

=========================  ==================================================================
``D/angle``                hip angle q, left / right (rad)
``D/velocity``             q̇ raw left / right, filtered (4 Hz, paper §II-A) left / right (rad/s)
``D/torque``               commanded and applied Γ, left / right (N·m; Γ = β·R·q̇, eq. 1)
``D/power``                exoskeleton power Γ_applied · q̇_raw, left / right (W)
``D/beta``                 β applied at each tick
``D/stance``               stance leg (0 left, 1 right) — paper §II-A sign rule
``D/terrain``              simulator ground truth terrain code (simulated devices only)
``D/tuner/objective/<T>``  per 2 s window: f = ROM − w·jerk (paper §II-B), by terrain T
``D/tuner/beta/<T>``       per window: the trial's β, by terrain T
``D/tuner/beta/true_best/<T>`` the simulated subject's true best β on T (simulator ground
                           truth, the demo's ``--rerun-truth``), beside each window of T
``D/tuner/rom``            per window ROM (rad)
``D/tuner/jerk``           per window jerk (rad/s³)
``D/status/*``             loop rate (Hz), late ticks, dropped batches (queue drops), state code
``D/log``                  device events, state changes, failed windows (text log)
=========================  ==================================================================
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import logging
import math
import os
import queue
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal
from urllib.parse import quote

from ground_station.viewer.blueprint import blueprint
from shared import protocol
from shared.config import TERRAIN_CODES
from shared.errors import NegdampError

if TYPE_CHECKING:
    import numpy as np  # at run time only where used: `--help` of the commands stays light

log = logging.getLogger("negdamp.rerun")

APP_ID = "negdamp"
TERRAIN_COLORS: dict[str, tuple[int, int, int]] = {
    "standing": (150, 150, 150),
    "level": (52, 152, 219),
    "turn": (155, 89, 182),
    "stair_ascent": (231, 76, 60),
    "stair_descent": (46, 204, 113),
    "unknown": (241, 196, 15),
}
LEFT_RIGHT = ((230, 126, 34), (41, 128, 185))
TRUE_BEST_LABEL = "true best β (simulator ground truth)"
STATE_NAMES = {s.value: s.name.lower() for s in protocol.DeviceState}


ROLL_S = 600.0
"""Default length of one part of a saved session (``--rerun-roll``, minutes × 60)."""


def part_path(path: Path, k: int) -> Path:
    """Part ``k`` (1-based) of a saved session: ``FILE.rrd``, then ``FILE-002.rrd``, …"""
    return path if k == 1 else path.with_name(f"{path.stem}-{k:03d}{path.suffix}")


def parts(path: Path) -> list[Path]:
    """The parts of a saved session that exist, in order (``path`` first)."""
    out = []
    k = 1
    while part_path(path, k).exists():
        out.append(part_path(path, k))
        k += 1
    return out


class Mode(enum.StrEnum):
    SPAWN = "spawn"
    """The native viewer (needs a display)."""
    SERVE = "serve"
    """A gRPC server plus the web viewer, on this machine's ports."""
    SAVE = "save"
    """Write an .rrd file."""
    OFF = "off"


@dataclasses.dataclass(frozen=True)
class Options:
    mode: Mode
    path: Path | None = None
    """The .rrd file (save)."""
    grpc_port: int = 9876
    web_port: int = 9090
    memory_limit: str = "1GiB"
    """Cap on the viewer's (spawn) or the gRPC server's (serve) memory: old data is dropped."""
    window_s: float = 10.0
    """Width of the scrolling live panels."""
    truth: tuple[tuple[str, float], ...] = ()
    """Per terrain, the simulated subject's true best β (simulator ground truth, the demo's
    ``true_best_beta.json``): drawn beside the tuned β. Only the viewer is given it."""
    roll_s: float | None = ROLL_S
    """Saving: start the next part of the file (:func:`part_path`) after this long; ``None``
    never. Rerun keeps an index entry for every chunk of an open file until it closes, so one
    file over a lab day grows the station's memory all day (docs/monitoring.md)."""


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def add_arguments(parser: Any, headless_default: str) -> None:
    """``--rerun MODE [FILE]`` and its port / memory options."""
    parser.add_argument(
        "--rerun",
        nargs="+",
        metavar="MODE",
        help="Rerun viewer: spawn | serve | save FILE.rrd | off "
        f"(default: spawn with a display, otherwise {headless_default})",
    )
    parser.add_argument("--rerun-port", type=int, default=9876, help="gRPC port (serve; 9876)")
    parser.add_argument("--rerun-web-port", type=int, default=9090, help="web port (serve; 9090)")
    parser.add_argument(
        "--rerun-memory", default="1GiB", help="viewer / server memory limit (default 1GiB)"
    )
    parser.add_argument(
        "--rerun-window", type=float, default=10.0, help="seconds shown in the live panels (10)"
    )
    parser.add_argument(
        "--rerun-roll",
        type=float,
        default=ROLL_S / 60.0,
        metavar="MINUTES",
        help="save: start the next part of the file (FILE-002.rrd, …) every MINUTES, so that a "
        f"long session's memory stays bounded; 0 never (default {ROLL_S / 60.0:g})",
    )
    parser.add_argument(
        "--rerun-truth",
        metavar="FILE.json",
        help="a true_best_beta.json (negdamp demo writes it): the simulated subject's true best β "
        "per terrain, drawn beside the tuned β (the viewer's only; the tuner never reads it)",
    )


def _load_truth(path: str | None) -> tuple[tuple[str, float], ...]:
    """``{"terrains": {terrain: {"best_beta": β}}}`` of ``path``, as (terrain, β) pairs."""
    if path is None:
        return ()
    import json  # noqa: PLC0415

    try:
        data = json.loads(Path(path).read_text())
        return tuple((str(t), float(v["best_beta"])) for t, v in data["terrains"].items())
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise NegdampError(f"--rerun-truth {path}: not a true best β file ({exc})") from None


def _roll_s(minutes: float) -> float | None:
    if not math.isfinite(minutes) or minutes < 0:
        raise NegdampError(f"--rerun-roll must be minutes ≥ 0 (0: never), got {minutes:g}")
    return None if minutes == 0 else 60.0 * minutes


def options_from_args(args: Any, headless: Options) -> Options:
    """Parse ``--rerun``; ``headless`` is used when it is absent and there is no display."""
    words: list[str] | None = args.rerun
    common = {
        "grpc_port": args.rerun_port,
        "web_port": args.rerun_web_port,
        "memory_limit": args.rerun_memory,
        "window_s": args.rerun_window,
        "truth": _load_truth(getattr(args, "rerun_truth", None)),
        "roll_s": _roll_s(getattr(args, "rerun_roll", ROLL_S / 60.0)),
    }
    for name, flag in (("grpc_port", "--rerun-port"), ("web_port", "--rerun-web-port")):
        if not 0 < common[name] < 65536:
            raise NegdampError(f"{flag} must be a port 1–65535, got {common[name]}")
    if not args.rerun_window > 0:
        raise NegdampError(f"--rerun-window must be positive, got {args.rerun_window}")
    if not words:
        if has_display():
            return Options(Mode.SPAWN, **common)
        return dataclasses.replace(headless, **common)
    try:
        mode = Mode(words[0])
    except ValueError:
        raise NegdampError(
            f"--rerun: unknown mode {words[0]!r} (choose spawn, serve, save FILE.rrd or off)"
        ) from None
    if mode is Mode.SAVE:
        if len(words) != 2 or not words[1].endswith(".rrd"):
            raise NegdampError("--rerun save needs one file name ending in .rrd")
        if Path(words[1]).is_dir():
            raise NegdampError(f"--rerun save {words[1]}: is a directory, not a file name")
        return Options(mode, path=Path(words[1]), **common)
    if len(words) != 1:
        raise NegdampError(f"--rerun {mode}: takes no further argument, got {words[1:]}")
    return Options(mode, **common)


def web_url(o: Options, grpc_url: str | None = None) -> str:
    """The page that opens the web viewer on the stream."""
    grpc = grpc_url or f"rerun+http://127.0.0.1:{o.grpc_port}/proxy"
    return f"http://127.0.0.1:{o.web_port}/?url={quote(grpc, safe='')}"


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))  # a listener on 0.0.0.0 (Rerun) also blocks this
        except OSError:
            return False
    return True


# Per entity of the per-tick streams: (path, series names, the batch fields of its (n, k) columns).
_SERIES: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("angle", ("left", "right"), ("q_left", "q_right")),
    (
        "velocity",
        ("raw left", "raw right", "filtered left", "filtered right"),
        ("dq_raw_left", "dq_raw_right", "dq_filt_left", "dq_filt_right"),
    ),
    (
        "torque",
        ("commanded left", "commanded right", "applied left", "applied right"),
        ("tau_cmd_left", "tau_cmd_right", "tau_applied_left", "tau_applied_right"),
    ),
    ("beta", ("β applied",), ("beta",)),
    ("stance", ("stance leg (0 left, 1 right)",), ("stance",)),
)
SERIES_COLORS = {
    "angle": LEFT_RIGHT,
    "velocity": ((240, 178, 122), (133, 193, 233), LEFT_RIGHT[0], LEFT_RIGHT[1]),
    "torque": ((240, 178, 122), (133, 193, 233), LEFT_RIGHT[0], LEFT_RIGHT[1]),
    "power": LEFT_RIGHT,
    "beta": ((39, 174, 96),),
    "stance": ((127, 140, 141),),
    "terrain": ((142, 68, 173),),
}


@dataclasses.dataclass
class _Device:
    pending: list[protocol.TelemetryBatch] = dataclasses.field(default_factory=list)
    clock_offset: float | None = None
    """Device monotonic time − device time, from its latest telemetry (status/events carry the
    monotonic time only)."""
    last_t_s: float = 0.0
    styled: bool = False


@dataclasses.dataclass
class Stats:
    samples_logged: int = 0
    samples_dropped: int = 0
    """Queue full: never shown (tuning and recording had them)."""
    samples_decimated: int = 0
    """Behind: shown one in ``decimate``."""
    messages_dropped: int = 0
    flushes: int = 0
    send_calls: int = 0
    cpu_s: float = 0.0
    """CPU time of the Rerun thread."""
    layouts_sent: int = 0
    """Blueprints sent: one per flush at which devices had appeared (:meth:`_send_layout`)."""
    files: list[str] = dataclasses.field(default_factory=list)
    """Saving: the parts written, in order (one unless the session outlasted ``roll_s``)."""


class LiveView:
    """Rerun logging off the telemetry path. ``blocking=True`` (replays) waits instead of
    dropping."""

    def __init__(
        self,
        opts: Options,
        *,
        recording_id: str | None = None,
        flush_s: float | None = None,
        max_queue: int = 4000,
        decimate: int = 10,
        blocking: bool = False,
        clock: Callable[[], float] = time.monotonic,
        on_url: Callable[[str], None] | None = None,
        autostart: bool = True,
    ) -> None:
        import rerun as rr  # noqa: PLC0415 (the ground station's extra; heavy)

        if opts.mode is Mode.OFF:
            raise ValueError("no LiveView when Rerun is off")
        self.opts = opts
        self.rr = rr
        # Each flush sends a chunk per entity. A viewer wants them often; a saved file does not,
        # and its footer keeps a manifest entry per chunk in memory all session (at 0.25 s,
        # ~170 MB an hour; at 5 s, a twentieth).
        self.flush_s = flush_s if flush_s is not None else (5.0 if opts.mode is Mode.SAVE else 0.25)
        self.decimate = decimate
        self.blocking = blocking
        self.clock = clock
        self.stats = Stats()
        self.url: str | None = None
        self.devices: dict[str, _Device] = {}
        self._styled_paths: set[str] = set()
        self._layout_due = False
        self._q: queue.Queue[tuple[str, Any] | None] = queue.Queue(max_queue)
        # Saving, Rerun's own batcher (what ``rr.log`` of status and windows goes through) flushes
        # on the same period, not on its file-sink default of 200 ms: every chunk it makes costs
        # the stream memory until the file closes (the .rrd footer's manifest), and at 200 ms
        # that was ~80 MB an hour of the station's growth (docs/benchmarks.md, station memory).
        # A viewer keeps the default.
        batcher = (
            rr.ChunkBatcherConfig(flush_tick=float(self.flush_s))
            if opts.mode is Mode.SAVE
            else None
        )
        self.rec = rr.RecordingStream(
            APP_ID, recording_id=recording_id or str(uuid.uuid4()), batcher_config=batcher
        )
        self._open_sink(on_url)
        self._part_since = clock()
        self._thread = threading.Thread(target=self._run, name="rerun", daemon=True)
        if autostart:
            self.start()

    def start(self) -> None:
        """Start the logging thread (``autostart=False``: tests fill the queue first)."""
        self._thread.start()

    def _open_sink(self, on_url: Callable[[str], None] | None) -> None:
        o = self.opts
        if o.mode is Mode.SAVE:
            self._open_save()
        elif o.mode is Mode.SPAWN:
            self._open_spawn()
        elif o.mode is Mode.SERVE:
            self._open_serve(on_url)

    def _open_save(self) -> None:
        o = self.opts
        assert o.path is not None
        try:
            o.path.parent.mkdir(parents=True, exist_ok=True)
            o.path.touch()
        except OSError as exc:
            raise NegdampError(f"cannot write {o.path}: {exc.strerror}") from None
        # Saving to FILE.rrd replaces that session whole: the parts an earlier, longer
        # session left there (FILE-002.rrd, FILE-003.rrd, … while they follow on) would
        # otherwise read as this one's. Other files are not touched.
        for stale in parts(o.path)[1:]:
            with contextlib.suppress(OSError):
                stale.unlink()
        try:
            self.rec.save(o.path)
        except RuntimeError as exc:
            raise NegdampError(f"--rerun save {o.path}: {exc}") from None
        self.stats.files.append(str(o.path))

    def _open_spawn(self) -> None:
        o = self.opts
        # The viewer of the pinned rerun-sdk sits beside this interpreter (the venv's bin),
        # which need not be on PATH.
        here = str(Path(sys.executable).parent)
        if here not in os.environ.get("PATH", "").split(os.pathsep):
            os.environ["PATH"] = here + os.pathsep + os.environ.get("PATH", "")
        try:
            self.rec.spawn(port=o.grpc_port, memory_limit=o.memory_limit)
        except Exception as exc:  # the viewer binary's own failure, as text
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise NegdampError(f"cannot spawn the Rerun viewer: {first}") from None
        if _port_free(o.grpc_port):  # nobody listens: the viewer exited (no display, no GPU)
            raise NegdampError(
                "the Rerun viewer did not start (it needs a display): use --rerun serve "
                "or --rerun save FILE.rrd"
            )

    def _open_serve(self, on_url: Callable[[str], None] | None) -> None:
        o, rr = self.opts, self.rr
        for port, what in ((o.grpc_port, "--rerun-port"), (o.web_port, "--rerun-web-port")):
            if not _port_free(port):
                raise NegdampError(f"{what} {port} is in use: choose another port")
        try:
            grpc = self.rec.serve_grpc(grpc_port=o.grpc_port, server_memory_limit=o.memory_limit)
        except RuntimeError as exc:
            hint = (
                f" (--rerun-memory {o.memory_limit!r}: give bytes with a unit, e.g. 1GiB or "
                "500MB, or a share of the RAM, e.g. 25%)"
                if "memory" in str(exc).lower()
                else ""
            )
            raise NegdampError(f"cannot serve the Rerun stream: {exc}{hint}") from None
        try:
            rr.serve_web_viewer(web_port=o.web_port, open_browser=False, connect_to=grpc)
        except RuntimeError as exc:
            raise NegdampError(f"cannot serve the Rerun web viewer: {exc}") from None
        self.url = web_url(o, grpc)
        if on_url is not None:
            on_url(self.url)

    # --- the station's side: enqueue and go on ----------------------------------------------

    def _put(self, kind: str, msg: Any, samples: int = 0) -> None:
        try:
            if self.blocking:
                self._q.put((kind, msg))
            else:
                self._q.put_nowait((kind, msg))
        except queue.Full:
            self.stats.samples_dropped += samples
            self.stats.messages_dropped += 1

    def telemetry(self, b: protocol.TelemetryBatch) -> None:
        self._put("telemetry", b, len(b))

    def status(self, st: protocol.Status) -> None:
        self._put("status", st)

    def event(self, ev: protocol.Event) -> None:
        self._put("event", ev)

    def window(self, w: protocol.TunerWindow) -> None:
        self._put("window", w)

    def command(self, device_id: str, cmd: protocol.BetaCommand | protocol.ModeCommand) -> None:
        """A command seen on the wire (replays): a line in the device's log."""
        if isinstance(cmd, protocol.BetaCommand):
            text = f"β command {cmd.beta:.3f} (trial {cmd.trial}, seq {cmd.seq})"
        else:
            text = f"mode command {cmd.mode.value} (seq {cmd.seq})"
        self._put("note", (device_id, "info", text))

    def note(self, device_id: str, level: str, text: str) -> None:
        """A line in the device's log (e.g. liveliness changes seen by the station)."""
        self._put("note", (device_id, level, text))

    def queued(self) -> int:
        return self._q.qsize()

    def close(self) -> Stats:
        """Log what is queued, flush and end the stream (the .rrd gets its footer)."""
        self._q.put(None)
        self._thread.join(60.0)
        with contextlib.suppress(Exception):
            self.rec.flush()
        if self.opts.mode is not Mode.SERVE:
            with contextlib.suppress(Exception):
                self.rec.disconnect()
        return self.stats

    # --- the Rerun thread ----------------------------------------------------------------------

    def process_now(self, kind: str, msg: Any) -> None:
        """Log one message on the caller's thread (a view built with ``autostart=False``;
        benchmarks), as the thread would: ``kind`` is telemetry, status, event or window."""
        self._handle(kind, msg)

    def flush_now(self) -> None:
        self._flush_all()

    def _run(self) -> None:
        next_flush = self.clock() + self.flush_s
        while True:
            timeout = max(0.0, next_flush - self.clock())
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                item = ()  # type: ignore[assignment]
            if item is None:
                break
            if item:
                try:
                    self._handle(*item)
                except Exception:  # a bad message must never end the view
                    log.exception("rerun: could not log %s", item[0])
            if self.clock() >= next_flush:
                self._flush_all()
                next_flush = self.clock() + self.flush_s
        while True:  # whatever arrived before close()
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                break
            if item:
                self._handle(*item)
        self._flush_all()

    def _device(self, device_id: str) -> _Device:
        d = self.devices.get(device_id)
        if d is None:
            d = self.devices[device_id] = _Device()
            # A new device: the layout gets its tab, at the next flush (_send_layout).
            self._layout_due = True
        return d

    def _send_layout(self) -> None:
        """The layout with a tab per device known, once for all the devices that appeared since
        the last: in rerun-sdk 0.41 every ``send_blueprint`` keeps its size in memory for good
        (~1 MB for one device's tab, more with each tab), so 64 devices appearing one after the
        other, each sending the whole layout again, had grown the station by 720 MB."""
        self._layout_due = False
        self.stats.layouts_sent += 1
        self.rec.send_blueprint(
            blueprint(sorted(self.devices), self.opts.window_s), make_default=True
        )

    def _handle(self, kind: str, msg: Any) -> None:
        t0 = time.thread_time()
        if kind == "telemetry":
            d = self._device(msg.device_id)
            d.pending.append(msg)
            d.clock_offset = msg.t_mono_s - msg.t_s[-1]
            d.last_t_s = msg.t_s[-1]
        elif kind == "status":
            self._log_status(msg)
        elif kind == "event":
            self._text(msg.device_id, msg.t_mono_s, msg.level, f"{msg.code}: {msg.message}")
        elif kind == "window":
            self._log_window(msg)
        elif kind == "note":
            dev, level, text = msg
            self._text(dev, None, level, text)
        self.stats.cpu_s += time.thread_time() - t0

    def _set_device_time(self, d: _Device, t_mono_s: float | None) -> bool:
        if t_mono_s is None or d.clock_offset is None:
            return False
        self.rec.set_time("device_time", duration=max(0.0, t_mono_s - d.clock_offset))
        return True

    def _text(self, device_id: str, t_mono_s: float | None, level: str, text: str) -> None:
        rr = self.rr
        d = self._device(device_id)
        self.rec.reset_time()
        if not self._set_device_time(d, t_mono_s):
            # Before the device's first telemetry (or a station's own note): at the session's
            # start, or at the latest device time shown.
            self.rec.set_time("device_time", duration=d.last_t_s)
        levels = {"info": "INFO", "warn": "WARN", "error": "ERROR"}
        self.rec.log(
            f"device/{device_id}/log", rr.TextLog(text, level=levels.get(level, level.upper()))
        )

    def _log_status(self, st: protocol.Status) -> None:
        rr = self.rr
        d = self._device(st.device_id)  # state changes come as the device's own events
        self.rec.reset_time()
        if not self._set_device_time(d, st.t_mono_s):
            return  # no telemetry yet: nothing to place it on the device's time axis
        base = f"device/{st.device_id}/status"
        code = next((k for k, v in STATE_NAMES.items() if v == st.state), -1)
        for name, value in (
            ("rate_hz", st.loop.rate_hz),
            ("late_ticks", st.loop.late_ticks),
            ("dropped_batches", st.telemetry_dropped),
            ("state", code),
        ):
            self.rec.log(f"{base}/{name}", rr.Scalars(float(value)))

    def _log_window(self, w: protocol.TunerWindow) -> None:
        rr = self.rr
        self._device(w.device_id)
        d = f"device/{w.device_id}/tuner"
        terrain = (
            TERRAIN_CODES[w.terrain].value
            if w.terrain is not None and 0 <= w.terrain < len(TERRAIN_CODES)
            else "unknown"
        )
        self.rec.reset_time()
        self.rec.set_time("device_time", duration=w.t_end_s)
        if w.state == "scored" and w.objective is not None:
            self._style_points(f"{d}/objective/{terrain}", terrain)
            self.rec.log(f"{d}/objective/{terrain}", rr.Scalars(w.objective))
        self._style_points(f"{d}/beta/{terrain}", terrain)
        self.rec.log(f"{d}/beta/{terrain}", rr.Scalars(w.beta))
        true_best = dict(self.opts.truth).get(terrain)
        if true_best is not None:  # beside each window: the β the tuner should find there
            path = f"{d}/beta/true_best/{terrain}"
            self._style_points(path, terrain, TRUE_BEST_LABEL, "cross")
            self.rec.log(path, rr.Scalars(true_best))
        if w.rom_rad is not None and w.jerk_rad_s3 is not None:
            self._style_points(f"{d}/rom", "rom")
            self._style_points(f"{d}/jerk", "jerk")
            self.rec.log(f"{d}/rom", rr.Scalars(w.rom_rad))
            self.rec.log(f"{d}/jerk", rr.Scalars(w.jerk_rad_s3))
        if w.state == "failed":
            self._text(
                w.device_id, None, "warn", f"window {w.window} (β {w.beta:.3f}) failed: {w.reason}"
            )

    def _style_points(
        self,
        path: str,
        name: str,
        label: str | None = None,
        marker: Literal["circle", "cross"] = "circle",
    ) -> None:
        if path in self._styled_paths:
            return
        self._styled_paths.add(path)
        color = TERRAIN_COLORS.get(name, (52, 73, 94) if name == "rom" else (192, 57, 43))
        self.rec.log(
            path,
            self.rr.SeriesPoints(
                colors=[color],
                names=[f"{label} {name}" if label else name],
                markers=[marker],
                marker_sizes=[4.0],
            ),
            static=True,
        )

    def _flush_all(self) -> None:
        t0 = time.thread_time()
        behind = self._q.qsize() > self._q.maxsize // 2 and not self.blocking
        if self._layout_due:
            self._send_layout()
        roll = self.opts.roll_s
        if (
            roll is not None
            and self.opts.mode is Mode.SAVE
            and self.clock() - self._part_since >= roll
            and any(d.pending for d in self.devices.values())
        ):  # a part begins with samples: none is left holding only the layout
            self._next_part()
        for dev, d in self.devices.items():
            if d.pending:
                self._flush(dev, d, behind)
        self.stats.flushes += 1
        self.stats.cpu_s += time.thread_time() - t0

    def _next_part(self) -> None:
        """End this part of the saved session and go on in the next (same recording id: the
        viewer given all the parts shows one session, in the layout the first part holds). The
        series' names and colours are logged again, so that each part also reads on its own.
        The layout is not sent again: in rerun-sdk 0.41 every ``send_blueprint`` keeps ~1 MB of
        the station's memory for good (measured: 120 sends, +126 MB; docs/monitoring.md)."""
        assert self.opts.path is not None
        self.rec.flush()
        nxt = part_path(self.opts.path, len(self.stats.files) + 1)
        self.rec.save(nxt)
        self.stats.files.append(str(nxt))
        self._part_since = self.clock()
        self._styled_paths.clear()
        for d in self.devices.values():
            d.styled = False

    def _flush(self, dev: str, d: _Device, behind: bool) -> None:
        rr = self.rr
        bs, d.pending = d.pending, []
        n = sum(len(b) for b in bs)
        t, tick, entities = _entities(bs, n)
        keep = slice(None)
        if behind:
            keep = slice(None, None, self.decimate)
            self.stats.samples_decimated += n - len(range(n)[keep])
        base = f"device/{dev}"
        if not d.styled:
            d.styled = True
            self._style_series(base)
        indexes = [
            rr.TimeColumn("tick", sequence=tick[keep]),
            rr.TimeColumn("device_time", duration=t[keep]),
        ]
        for name, arr in entities:
            self.rec.send_columns(
                f"{base}/{name}",
                indexes=indexes,
                columns=rr.Scalars.columns(scalars=arr[keep]),
            )
            self.stats.send_calls += 1
        self.stats.samples_logged += len(range(n)[keep])

    def _style_series(self, base: str) -> None:
        """Names and colours of a device's per-tick series, once (static)."""
        rr = self.rr
        for name, labels, _ in (*_SERIES, ("power", ("left", "right"), ())):
            self.rec.log(
                f"{base}/{name}",
                rr.SeriesLines(names=list(labels), colors=list(SERIES_COLORS[name])),
                static=True,
            )
        codes = ", ".join(f"{i} {x.value}" for i, x in enumerate(TERRAIN_CODES))
        self.rec.log(
            f"{base}/terrain",
            rr.SeriesLines(names=[f"terrain (0 {codes})"], colors=list(SERIES_COLORS["terrain"])),
            static=True,
        )


def _entities(
    bs: list[protocol.TelemetryBatch], n: int
) -> tuple[np.ndarray, np.ndarray, list[tuple[str, np.ndarray]]]:
    """The ``n`` samples of batches ``bs`` as (device time, tick, [(entity, (n, k) values)]): the
    :data:`_SERIES`, the power Γ_applied·q̇_raw per leg, and the terrain when all have truth."""
    import numpy as np  # noqa: PLC0415

    cols: dict[str, np.ndarray] = {}
    for _, _, fields in _SERIES:
        for f in fields:
            cols[f] = np.fromiter((x for b in bs for x in getattr(b, f)), dtype=np.float64, count=n)
    t = np.fromiter((x for b in bs for x in b.t_s), dtype=np.float64, count=n)
    tick = np.concatenate([np.arange(b.tick0, b.tick0 + len(b)) for b in bs])
    entities: list[tuple[str, np.ndarray]] = [
        (name, np.column_stack([cols[f] for f in fields])) for name, _, fields in _SERIES
    ]
    power = np.column_stack(
        [
            cols["tau_applied_left"] * cols["dq_raw_left"],
            cols["tau_applied_right"] * cols["dq_raw_right"],
        ]
    )
    entities.append(("power", power))
    if all(b.truth is not None for b in bs):
        terrain = np.fromiter(
            (x for b in bs for x in b.truth.terrain),  # type: ignore[union-attr]
            dtype=np.float64,
            count=n,
        )
        entities.append(("terrain", terrain[:, None]))
    return t, tick, entities

"""The ground station process (``negdamp ground``): a Zenoh session, the recorder, the live view and
the :class:`~ground_station.station.link.Station`, polled until the duration or a signal, then the
summary (``station_summary.json``) with the recorder's and the viewer's figures."""

from __future__ import annotations

import contextlib
import gc
import json
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from ground_station.output import write_json
from ground_station.recording.recorder import Recorder, session_metadata
from ground_station.station.link import Station, print_status
from ground_station.viewer import live
from shared.config import StationConfig
from shared.errors import NegdampError
from shared.shutdown import stop_on_signals
from shared.transport import endpoints_of, open_session, warn_if_alone


@dataclass(frozen=True)
class Options:
    study_dir: Path
    out: Path | None
    """windows.jsonl, events, telemetry, the summary (and by default the recordings)."""
    duration_s: float | None
    """None: until stopped."""
    quiet: bool
    """No console status line."""
    record: Path | None
    """The MCAP recording of negdamp/**, or none."""
    observe: bool
    view: live.Options
    summary: str | None = None
    """Also write the summary JSON here."""
    status_every_s: float | None = None
    """Seconds between status lines; None: 1 s on a terminal, 5 s into a log file. The demo asks
    for 1 s: its live status line is read from the station's log (issue #17)."""


@dataclass(frozen=True)
class Served:
    summary: dict[str, Any]
    recording_error: str | None
    recording_messages: int


MEMORY_TRACE_ENV = "NEGDAMP_TRACEMALLOC"
"""A debugging aid (docs/benchmarks.md, "Station memory"): ``FILE[:SECONDS]`` in the station's
environment starts :mod:`tracemalloc` and appends to FILE, every SECONDS (60), the resident set,
the Python heap traced and the allocation sites that grew most since the first snapshot. It slows
the station (every allocation is traced): for finding what grows, never for timing."""


class _MemoryTrace:
    """What :data:`MEMORY_TRACE_ENV` asks for: periodic ``tracemalloc`` snapshots to a file."""

    def __init__(self, spec: str) -> None:
        import tracemalloc  # noqa: PLC0415 (a debugging aid: loaded only when asked for)

        path, _, every = spec.partition(":")
        self.path = Path(path)
        self.every_s = float(every or 60.0)
        self._tm = tracemalloc
        self._first: Any = None
        self._t0 = time.monotonic()
        self._next = self._t0 + self.every_s
        tracemalloc.start(4)

    def maybe_dump(self, now: float) -> None:
        if now < self._next:
            return
        self._next = now + self.every_s
        snap = self._tm.take_snapshot()
        current, _ = self._tm.get_traced_memory()
        rss = Path("/proc/self/statm").read_text().split()[1]
        lines = [
            f"t {now - self._t0:.0f} s  rss {int(rss) * os.sysconf('SC_PAGE_SIZE') / 2**20:.1f} MB"
            f"  traced {current / 2**20:.2f} MB"
        ]
        if self._first is None:
            self._first = snap
        for st in snap.compare_to(self._first, "traceback")[:12]:
            where = " <- ".join(f"{f.filename}:{f.lineno}" for f in reversed(st.traceback))
            lines.append(f"  {st.size_diff / 2**20:+.3f} MB {st.count_diff:+d} blocks  {where}")
        with self.path.open("a") as f:
            f.write("\n".join(lines) + "\n")


SERVE_BIND_S = 3.0
"""How long Rerun's servers may take to listen once started (they bind on threads of their own:
milliseconds here) before the station says its port was taken."""


def _listeners(port: int) -> set[str] | None:
    """The socket inodes listening on TCP ``port`` on any address (``/proc/net/tcp``, ``tcp6``);
    None where the kernel does not show them (not Linux)."""
    found: set[str] | None = None
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        found = found or set()
        for row in rows:
            f = row.split()  # sl, local address (hex IP:port), remote, state (0A: listen), …
            if len(f) > 9 and f[3] == "0A" and int(f[1].rpartition(":")[2], 16) == port:
                found.add(f[9])
    return found


def _own_sockets() -> set[str]:
    """The inodes of this process's sockets (``/proc/self/fd``)."""
    out: set[str] = set()
    with contextlib.suppress(OSError):
        for fd in os.listdir("/proc/self/fd"):
            with contextlib.suppress(OSError):
                link = os.readlink(f"/proc/self/fd/{fd}")
                if link.startswith("socket:["):
                    out.add(link[8:-1])
    return out


def check_serving(view: live.Options, timeout_s: float = SERVE_BIND_S) -> None:
    """Raise :class:`NegdampError` naming the port unless this process listens on the Rerun
    gRPC and web ports. Rerun's gRPC server binds on a thread of its own and, when the port is
    taken, only logs it and still returns its URL: a port free at the check before (taken in
    between, or held on another loopback address, which a 127.0.0.1 test bind does not see) would
    have the station print a URL it does not serve, another program's (issue #17)."""
    ports = ((view.grpc_port, "--rerun-port"), (view.web_port, "--rerun-web-port"))
    deadline = time.monotonic() + timeout_s
    for port, flag in ports:
        while True:
            held = _listeners(port)
            if held is None or held & _own_sockets():  # ours (or no way to tell: trusted)
                break
            if time.monotonic() > deadline:
                raise NegdampError(
                    f"{flag} {port}: the Rerun server could not listen on it (another program "
                    "holds the port): choose another port"
                )
            time.sleep(0.02)  # the server's thread is binding; no event to wait on


def _print_url(url: str, view: live.Options) -> None:
    check_serving(view)
    print(f"negdamp ground: Rerun web viewer at {url}", file=sys.stderr, flush=True)


def _banner(cfg: StationConfig, observe: bool = False) -> str:
    where = ", ".join(cfg.zenoh.listen + cfg.zenoh.connect) or (
        f"the endpoints of {cfg.zenoh.config_file}" if cfg.zenoh.config_file else "defaults"
    )
    doing = (
        f"observing {cfg.devices!r} (commanding nothing)"
        if observe
        else f"tuning {cfg.devices!r} for user {cfg.user_id}"
    )
    return f"negdamp ground {cfg.station_id}: {doing}, zenoh {cfg.zenoh.mode_name} on {where}"


def _open_viewer(
    opts: Options, recorder: Recorder | None, session: zenoh.Session
) -> live.LiveView | None:
    try:
        if opts.view.mode is not live.Mode.OFF:
            return live.LiveView(opts.view, on_url=lambda url: _print_url(url, opts.view))
    except BaseException:
        if recorder is not None:
            recorder.close()
        session.close()
        raise
    return None


def _poll(station: Station, opts: Options, stop: threading.Event) -> tuple[float, float]:
    """Poll until the duration or ``stop``; returns (wall s, CPU %)."""
    # Start-up objects (numpy, optuna, zenoh) out of the cyclic collector's sight: its full passes
    # over them were the long tail of the β round trip.
    gc.collect()
    gc.freeze()
    t0 = time.monotonic()
    cpu0 = time.process_time()
    every = opts.status_every_s or (1.0 if sys.stderr.isatty() else 5.0)
    next_print = t0 + every
    spec = os.environ.get(MEMORY_TRACE_ENV)
    trace = _MemoryTrace(spec) if spec else None
    try:
        while not stop.is_set():
            now = time.monotonic()
            if trace is not None:
                trace.maybe_dump(now)
            if opts.duration_s is not None and now - t0 >= opts.duration_s:
                break
            if station.poll() == 0:
                time.sleep(0.0005)
            if not opts.quiet and now >= next_print:
                next_print = now + every
                print_status(station)
        station.poll()
    finally:
        wall = time.monotonic() - t0
        cpu = 100.0 * (time.process_time() - cpu0) / max(wall, 1e-9)
    return wall, cpu


def _close(
    station: Station,
    viewer: live.LiveView | None,
    recorder: Recorder | None,
    opts: Options,
    summary: dict[str, Any],
) -> None:
    """Close everything, adding the viewer's and the recorder's figures to ``summary``."""
    station.save_telemetry()
    station.close()
    if viewer is not None:
        stats = viewer.close()
        summary["rerun"] = {
            "mode": opts.view.mode.value,
            "path": str(opts.view.path) if opts.view.path else None,
            "url": viewer.url,
            **msgspec.to_builtins(stats),
        }
    if recorder is not None:
        recorder.close()
        summary["recording"] = {
            "path": str(recorder.sink.path),
            "messages": recorder.sink.messages,
            "overflowed": recorder.overflowed,
            "error": recorder.error,
        }
        if recorder.overflowed:
            print(
                f"negdamp ground: recording {recorder.sink.path}: {recorder.overflowed} messages "
                "received but not written (its queue was full)",
                file=sys.stderr,
            )


def serve(cfg: StationConfig, opts: Options) -> Served:
    """Run the station until ``opts.duration_s`` or SIGINT/SIGTERM; the summary is written to
    ``opts.summary`` and ``OUT/station_summary.json``."""
    stop = stop_on_signals()  # from the start: a signal while starting ends the run cleanly too
    session = open_session(cfg.zenoh)
    alone = warn_if_alone(session, f"negdamp ground {cfg.station_id}", endpoints_of(cfg.zenoh))
    recorder = (
        Recorder(session, opts.record, session_metadata(f"negdamp ground {cfg.station_id}"))
        if opts.record
        else None
    )
    viewer = _open_viewer(opts, recorder, session)
    station = Station(
        cfg,
        session,
        study_dir=opts.study_dir,
        out_dir=opts.out,
        observe=opts.observe,
        viewer=viewer,
        # The MCAP recording is the record; kept in memory too, an hour would be ~0.5 GB.
        keep_telemetry=recorder is None,
    )
    print(_banner(cfg, opts.observe), file=sys.stderr, flush=True)
    wall, cpu = float("nan"), float("nan")
    try:
        wall, cpu = _poll(station, opts, stop)
    finally:
        summary = station.summary()
        summary["wall_s"] = wall
        summary["cpu_pct"] = cpu
        try:
            _close(station, viewer, recorder, opts, summary)
        finally:
            alone.cancel()
            session.close()
    if opts.summary:
        write_json(opts.summary, summary)
    if opts.out is not None:
        (opts.out / "station_summary.json").write_text(json.dumps(summary, indent=2))
    return Served(
        summary=summary,
        recording_error=recorder.error if recorder is not None else None,
        recording_messages=recorder.sink.messages if recorder is not None else 0,
    )

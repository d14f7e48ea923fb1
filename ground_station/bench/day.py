"""A lab day on one ground station, time-compressed (``negdamp bench --only day [--day-hours 8]``;
issue #19: an 8-hour day must not need more memory than its first hour).

What a station holds over a day, without the network: the live station's core
(:class:`~ground_station.station.core.StationCore`: windows, scoring, its tuner on an Optuna
journal on disk with the default strategy), the recorder's MCAP file
(:class:`~ground_station.recording.recorder.McapSink`: every telemetry batch, status, β command
and tuner window, as the recorder writes them) and the Rerun view saving in parts
(:class:`~ground_station.viewer.live.LiveView`), all on one fake clock (the device's ticks). The
device is the simulated person walking random 5-minute walking courses back to back, closed loop
through the offline evaluation's device side (each β command applied after the link's latency,
then slewed; :mod:`ground_station.offline.tune_eval`); each course is a run of its own whose log is
freed, its ticks and times continuing the day's. The day takes minutes instead of hours.

After each course the process's resident set is read after ``malloc_trim`` (what the allocator
holds free is not growth). The figure: the highest resident set after the first hour, less the
highest within it. Zenoh's own memory is not in it (no sessions here); the hour's soak
(``--only soak``) measures the whole station with its network. Each day runs in a fresh process
(``python -m ground_station.bench.day HOURS``) so that it inherits no other benchmark's heap.
"""

from __future__ import annotations

import bisect
import gc
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from ground_station.bench.common import BenchResult, result, rss_trimmed_mb, run_json_child
from ground_station.bench.rerun import _status
from shared import keys, protocol
from shared.config import TERRAIN_CODES
from shared.errors import NegdampError

COURSE_S = 300.0
"""One course of the day: five minutes of walking terrains in random order."""
FLUSH_S = 5.0
"""The view's flush while saving (``LiveView``'s own when saving a session)."""
STATUS_EVERY = 100
"""Ticks between status messages (5 Hz at 500 Hz)."""
HOUR_S = 3600.0


class _Day:
    """The station core's outbox and the simulator's observer, ticks numbered over the day: each
    batch to the core, the recording and the view; status at 5 Hz; the view's flush every 5 s."""

    def __init__(self, dev: Any, sink: Any, view: Any, fs: float, batch_size: int) -> None:
        from ground_station.offline import tune_eval as te  # noqa: PLC0415

        self.te, self.dev, self.sink, self.view = te, dev, sink, view
        self.fs, self.dt, self.batch_size = fs, 1.0 / fs, batch_size
        self.core: Any = None
        self.k0 = 0
        self.rows: list[Any] = []
        self.seq = 0
        self.status_seq = 0
        self.next_flush = FLUSH_S
        self.codes: list[int] = []
        self.ends: list[float] = []

    def now(self) -> float:
        return float(self.dev.k * self.dt)

    def course(self, segments: Any) -> None:
        """The terrain of each tick of the next course (what its batches carry as truth)."""
        self.codes, self.ends, t_end = [], [], self.k0 * self.dt
        for seg in segments:
            t_end += seg.duration_s
            self.codes.append(TERRAIN_CODES.index(seg.terrain))
            self.ends.append(t_end)

    def _record(self, key: str, payload: bytes, t_s: float) -> None:
        ns = round(t_s * 1e9)
        self.sink.write(key, payload, ns, ns)

    def beta(self, device_id: str, cmd: Any, after_s: float | None) -> None:
        at = self.dev.k if after_s is None else round(after_s * self.fs)
        self.dev.send(cmd.beta, cmd.seq, at)
        self._record(keys.cmd_beta(device_id), protocol.BETA_COMMAND.encode(cmd), self.now())

    def window(self, rec: Any, w: Any) -> None:
        del w
        self._record(
            keys.tuner_window(self.te.DEVICE_ID), protocol.TUNER_WINDOW.encode(rec), self.now()
        )
        self.view.process_now("window", rec)

    def observe(self, k: int, m: Any, o: Any) -> None:
        kk = self.k0 + k
        t = kk * self.dt
        code = self.codes[min(len(self.codes) - 1, bisect.bisect_right(self.ends, t))]
        self.rows.append((kk, t, m, o, self.dev.seq, code))
        if len(self.rows) >= self.batch_size:
            self.flush()
        if kk % STATUS_EVERY == 0:
            self.status_seq += 1
            st = _status(self.status_seq, t)
            self._record(keys.status(self.te.DEVICE_ID), protocol.STATUS.encode(st), t)
            self.view.process_now("status", st)
        if t >= self.next_flush:
            self.view.flush_now()
            self.next_flush += FLUSH_S

    def flush(self) -> None:
        if self.rows:
            self.seq += 1
            b = self.te._batch(self.seq, self.rows)
            self.rows = []
            self.core.telemetry(b)
            self._record(keys.telemetry(b.device_id), protocol.TELEMETRY.encode(b), b.t_mono_s)
            self.view.process_now("telemetry", b)
        self.sink.flush_due()


def run_day(hours: float, out: Path) -> dict[str, Any]:
    """``hours`` of one device on a station (in this process), recording and viewing into
    ``out``: the resident set after each course, and what the day left on disk."""
    from device.sim.runner import simulate  # noqa: PLC0415
    from ground_station.offline import tune_eval as te  # noqa: PLC0415
    from ground_station.recording.recorder import McapSink  # noqa: PLC0415
    from ground_station.station.core import StationCore  # noqa: PLC0415
    from ground_station.viewer.live import ROLL_S, LiveView, Mode, Options  # noqa: PLC0415
    from shared.config import DEFAULT_SUBJECT, DeviceConfig, StationConfig  # noqa: PLC0415

    device = DeviceConfig()
    fs = device.controller.loop_hz
    dev = te._Device(device, round(te.LINK_LATENCY_S * fs))
    clock = lambda: dev.k / fs  # noqa: E731
    view = LiveView(
        Options(Mode.SAVE, path=out / "day.rrd", roll_s=ROLL_S),
        flush_s=FLUSH_S,
        clock=clock,
        autostart=False,
    )
    sink = McapSink(out / "day.mcap", {"bench": "day"}, clock=clock)
    day = _Day(dev, sink, view, fs, max(1, min(device.telemetry_batch, dev.latency)))
    core = StationCore(
        StationConfig(), day, study_dir=out / "studies", clock=clock, keep_telemetry=False
    )
    day.core = core
    rss: list[tuple[float, float]] = []
    t0 = time.perf_counter()
    try:
        core.device_config(te.DEVICE_ID, fs)
        rss.append((0.0, rss_trimmed_mb("day")))
        for i in range(max(1, round(hours * HOUR_S / COURSE_S))):
            course = te.random_course(7_000 + i, COURSE_S)
            day.course(course.segments)
            k0 = day.k0
            log = simulate(
                DEFAULT_SUBJECT,
                course,
                beta=lambda k, k0=k0: dev.beta_at(k0 + k),  # type: ignore[misc]
                controller=device.controller,
                seed=7_000 + i,
                observe=day.observe,
            )
            day.k0 += log.n
            del log
            # The simulator's log holds reference cycles (it runs with the collector paused):
            # the harness's own garbage, collected so that only the station's memory is read.
            gc.collect()
            day.flush()
            rss.append((day.k0 / fs, rss_trimmed_mb("day")))
        tr = core.tracks[te.DEVICE_ID]
        trials = tr.tuner.n_trials if tr.tuner else 0
        chunks = sink.chunks
    finally:
        core.close()
        sink.close()
        view.flush_now()  # a view built without its thread: closed as its thread would
        view.rec.flush()
        view.rec.disconnect()
    return {
        "rss": rss,
        "wall_s": time.perf_counter() - t0,
        "windows_scored": tr.windows_scored,
        "windows_failed": tr.windows_failed,
        "trials": trials,
        "mcap_chunks": chunks,
        "mcap_bytes": (out / "day.mcap").stat().st_size,
        "rrd_files": len(view.stats.files),
    }


def growth_after_first_hour(rss: list[tuple[float, float]]) -> tuple[float, float]:
    """(highest after the first hour − highest within it, the first hour's own growth), MB."""
    first = [m for t, m in rss if t <= HOUR_S]
    later = [m for t, m in rss if t > HOUR_S]
    if not later:
        raise NegdampError("day bench: the day must be longer than an hour")
    return max(later) - max(first), max(first) - first[0]


def bench_day(hours: float) -> list[BenchResult]:
    """The day in a fresh process; its figure beside the first hour's own growth."""
    with tempfile.TemporaryDirectory(prefix="negdamp-bench-day-") as tmp:
        data = run_json_child(
            "ground_station.bench.day", [str(hours), tmp], "day bench", max(1800.0, hours * 900.0)
        )
    rss = [(float(t), float(m)) for t, m in data["rss"]]
    later, first = growth_after_first_hour(rss)
    return [
        result(
            f"station over a {hours:g}-hour day, time-compressed ({data['trials']} trials, "
            f"{data['rrd_files']} .rrd parts, {data['wall_s']:.0f} s): highest resident set "
            "after the first hour − highest within it",
            later,
            "MB",
            "the first hour's own growth",
            first,
            target="≤ 5 MB (no more than its first hour)",
            ok=later <= 5.0,
        )
    ]


def main(argv: list[str]) -> int:
    hours, out = float(argv[0]), Path(argv[1])
    data = run_day(hours, out)
    print(json.dumps(data))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

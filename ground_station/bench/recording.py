"""The recorder: its CPU live beside a 500 Hz device (``negdamp record`` as its own process, beside
a bare Zenoh session counting the same messages), the MCAP sink's own cost per second of
telemetry, the file size per minute, and a 10-minute recording read back into ``analyze``."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec

from ground_station.bench.common import BenchResult, median_time, result, session_batches
from ground_station.recording.recorder import McapSink
from shared import protocol
from shared.config import DEFAULT_SUBJECT
from shared.errors import NegdampError

TELEMETRY_KEY = "negdamp/exo1/telemetry"


def bench_recording(repeats: int) -> list[BenchResult]:
    """Recorder cost per second of 500 Hz telemetry (writing only: the sink), file size per
    minute, and reading a 10-minute recording back into ``analyze``."""
    minute = session_batches(60.0)
    with tempfile.TemporaryDirectory(prefix="negdamp-bench-") as tmp:
        path = Path(tmp) / "m.mcap"
        t0 = time.process_time()
        write_minute(path, minute)
        cpu_pct = 100.0 * (time.process_time() - t0) / 60.0
        mb_min = path.stat().st_size / 1e6
        ten = Path(tmp) / "ten.mcap"
        write_ten_minutes(ten, minute)
        analyze_s, raw_s = _analyze(ten, Path(tmp), repeats)
        resim_s, controller_s = _resimulate(ten, repeats)
    live, bare = _live_recorder_cpu()
    return [
        result(
            "recorder process CPU, live at 500 Hz (negdamp record beside a device)",
            live,
            "% of a core",
            "a bare Zenoh session counting the same messages",
            bare,
            target="≤ 3 %",
            ok=live <= 3.0,
        ),
        result(
            "recorder CPU at 500 Hz (MCAP writing)",
            cpu_pct,
            "% of a core",
            target="≤ 3 %",
            ok=cpu_pct <= 3.0,
        ),
        result("recording size", mb_min, "MB/min", target="(zstd, a chunk every 0.5 s)"),
        result(
            "10-min recording into analyze, report included (issue #19)",
            analyze_s,
            "s",
            "reading its messages alone (no decoding)",
            raw_s,
            ratio=raw_s / analyze_s,
            target="≤ 5 s",
            ok=analyze_s <= 5.0,
            repeats=repeats,
        ),
        result(
            "replay --resimulate of 90 s (issue #19)",
            resim_s,
            "s",
            "the controller's steps alone over the same samples",
            controller_s,
            ratio=controller_s / resim_s,
            target="≤ 1 s",
            ok=resim_s <= 1.0,
            repeats=repeats,
        ),
    ]


def _analyze(path: Path, out: Path, repeats: int) -> tuple[float, float]:
    """``negdamp analyze``'s work on a recording (read, metrics, figures, the HTML page), median
    wall time, beside reading its messages alone, interleaved (the host's noise hits both)."""
    from ground_station.recording.reader import iter_messages, load  # noqa: PLC0415
    from ground_station.report.report import analyze_device, write_html  # noqa: PLC0415

    def analyze() -> None:
        reports = [analyze_device(r, DEFAULT_SUBJECT.mass_kg, out) for r in load(path).values()]
        write_html(reports, path, out / "report.html")

    a, r = [], []
    for _ in range(max(1, repeats)):
        a.append(median_time(analyze, 1))
        r.append(median_time(lambda: sum(1 for _ in iter_messages(path)), 1))
    return statistics.median(a), statistics.median(r)


def _resimulate(path: Path, repeats: int) -> tuple[float, float]:
    """``replay --resimulate`` of the first 90 s (read, controller, torque summaries), beside
    the controller's steps over the same samples."""
    from ground_station.recording.reader import load  # noqa: PLC0415
    from ground_station.recording.replay import resimulate, resimulate_controller  # noqa: PLC0415
    from shared.config import ControllerConfig  # noqa: PLC0415

    cfg = ControllerConfig()

    def run() -> None:
        for rec in load(path, end_s=90.0).values():
            resimulate(rec.arrays, cfg, None, DEFAULT_SUBJECT.mass_kg)

    arrays = load(path, end_s=90.0)["exo1"].arrays
    return median_time(run, max(1, repeats)), median_time(
        lambda: resimulate_controller(arrays, cfg), max(1, repeats)
    )


def write_minute(path: Path, minute: list[bytes]) -> None:
    """The minute's batches through the recorder's sink, 50 a second (what is timed)."""
    sink = McapSink(path, {})
    for i, b in enumerate(minute):
        sink.write(TELEMETRY_KEY, b, i * 20_000_000, i)
    sink.close()


def write_ten_minutes(path: Path, minute: list[bytes]) -> None:
    """Ten minutes: the same minute again and again, shifted in ticks and time."""
    sink = McapSink(path, {})
    decoded = [protocol.TELEMETRY.decode(b) for b in minute]
    for rep in range(10):
        for i, batch in enumerate(decoded):
            moved = msgspec.structs.replace(
                batch, tick0=batch.tick0 + rep * 30_000, t_s=[t + 60.0 * rep for t in batch.t_s]
            )
            sink.write(
                TELEMETRY_KEY,
                protocol.TELEMETRY.encode(moved),
                (rep * 3000 + i) * 20_000_000,
                i,
            )
    sink.close()


LIVE_RECORD_SECONDS = 30.0


_BARE_SUBSCRIBER = """
import sys, time, zenoh
cfg = zenoh.Config()
cfg.insert_json5("mode", '"peer"')
cfg.insert_json5("connect/endpoints", '["' + sys.argv[1] + '"]')
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("transport/shared_memory/enabled", "false")  # as negdamp's own sessions
s = zenoh.open(cfg)
n = [0]
sub = s.declare_subscriber("negdamp/**", lambda x: n.__setitem__(0, n[0] + 1))
t0, c0 = time.monotonic(), time.process_time()
time.sleep(float(sys.argv[2]))
pct = 100.0 * (time.process_time() - c0) / (time.monotonic() - t0)
sub.undeclare()
s.close()
print(pct, n[0])
"""


def _live_recorder_cpu() -> tuple[float, float]:
    """``negdamp record`` as its own process, recording a 500 Hz device over loopback Zenoh for
    30 s: the CPU of the recorder process (its session, Zenoh's delivery, the writing); then,
    beside the same device, a bare Zenoh session that only counts the same messages (8 s)."""
    from ground_station.launch import free_port, stop_child, wait_listening  # noqa: PLC0415

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="negdamp-bench-") as tmp:
        cmd = [sys.executable, "-m", "shared.cli"]
        device = subprocess.Popen(
            [*cmd, "device", "--listen", endpoint, "--duration", str(LIVE_RECORD_SECONDS + 10)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            wait_listening("127.0.0.1", port, 30.0, device, "the device")
            rec = subprocess.run(
                [
                    *cmd,
                    "record",
                    "--connect",
                    endpoint,
                    "-o",
                    f"{tmp}/r.mcap",
                    "--duration",
                    str(LIVE_RECORD_SECONDS),
                    "--json",
                    f"{tmp}/r.json",
                ],
                capture_output=True,
                text=True,
                timeout=LIVE_RECORD_SECONDS + 60,
                check=False,
            )
            if rec.returncode != 0:
                raise NegdampError(f"negdamp record failed: {rec.stderr.strip()[-300:]}")
            cpu: float = json.loads(Path(f"{tmp}/r.json").read_text())["cpu_pct"]
            bare = subprocess.run(
                [sys.executable, "-c", _BARE_SUBSCRIBER, endpoint, "8"],
                capture_output=True,
                text=True,
                timeout=60,
                check=False,
            )
            if bare.returncode != 0:
                raise NegdampError(f"bare subscriber failed: {bare.stderr.strip()[-300:]}")
            bare_cpu = float(bare.stdout.split()[0])
        finally:
            stop_child(device, 20.0)
    return cpu, bare_cpu

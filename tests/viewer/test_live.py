"""Live monitoring in Rerun: the logging thread's overload behaviour, the viewer modes, errors.

The full content check (every entity, one row per sample, values, blueprint) runs on the demo's
own recording in tests/system/test_system.py (``check_session_rrd``).
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import struct
import subprocess
import urllib.request
from pathlib import Path

import pytest

from device.sim.runner import simulate
from device.timing import FakeClock
from ground_station.recording.reader import batches_from_run
from ground_station.viewer import live
from ground_station.viewer.rrd import read_rrd
from shared.config import SubjectConfig, default_course
from tests.conftest import negdamp
from tests.helpers.rerun_checks import RERUN
from tests.helpers.system import Proc, free_port, processes, wait_for, wait_listening


def _batches(n: int) -> list:  # type: ignore[type-arg]
    subject = SubjectConfig(subject_id="r", height_m=1.73, mass_kg=65.8)
    log = simulate(subject, default_course(), beta=2.0, seed=1, duration_s=n * 10 / 500 + 0.1)
    return batches_from_run(log)[:n]


def test_full_queue_drops_and_a_backlog_decimates_for_display_counted(tmp_path: Path) -> None:
    bs = _batches(12)
    opts = live.Options(live.Mode.SAVE, path=tmp_path / "v.rrd")
    view = live.LiveView(opts, max_queue=10, flush_s=0.0, decimate=10, autostart=False)
    for b in bs:  # the thread is not running: 10 fit, 2 are dropped (never blocking the caller)
        view.telemetry(b)
    assert view.stats.samples_dropped == 20
    assert view.stats.messages_dropped == 2
    view.start()
    wait_for("the queue drained", lambda: view.queued() == 0 or None, 30.0)
    stats = view.close()
    # Flushing after each batch: behind (queue > 5) for the first 4 batches — each shown one
    # sample in 10 — then every sample of the other 6.
    assert stats.samples_decimated == 4 * 9
    assert stats.samples_logged == 4 * 1 + 6 * 10
    got = read_rrd(opts.path)  # type: ignore[arg-type]
    angle = got.entities["device/exo1/angle"]
    assert angle.tick is not None
    assert len(angle.tick) == stats.samples_logged
    assert angle.tick.max() == 99  # the last queued batch; the two dropped ones never arrive


def test_blocking_view_loses_nothing(tmp_path: Path) -> None:
    bs = _batches(50)
    opts = live.Options(live.Mode.SAVE, path=tmp_path / "v.rrd")
    view = live.LiveView(opts, max_queue=4, flush_s=0.05, blocking=True)
    for b in bs:
        view.telemetry(b)
    stats = view.close()
    assert stats.samples_dropped == stats.samples_decimated == 0
    assert stats.samples_logged == 500
    angle = read_rrd(opts.path).entities["device/exo1/angle"]  # type: ignore[arg-type]
    assert angle.tick is not None
    assert angle.tick.tolist() == list(range(500))


def test_a_long_saved_session_goes_on_in_parts_that_each_open_alone(tmp_path: Path) -> None:
    import rerun.chunk as rc  # noqa: PLC0415

    bs = _batches(30)
    for name in ("v-002.rrd", "v-003.rrd", "v-004.rrd"):  # an earlier, longer session's parts
        (tmp_path / name).write_bytes(b"old")
    mine = tmp_path / "v-2024.rrd"  # not a part: never touched
    mine.write_bytes(b"mine")
    clock = FakeClock(100.0)
    opts = live.Options(live.Mode.SAVE, path=tmp_path / "v.rrd", roll_s=60.0)
    view = live.LiveView(opts, flush_s=1.0, clock=clock.now, autostart=False)
    assert not any((tmp_path / f"v-00{k}.rrd").exists() for k in (2, 3, 4))
    assert mine.read_bytes() == b"mine"
    for third in range(3):
        for b in bs[10 * third : 10 * third + 10]:
            view.process_now("telemetry", b)
        view.flush_now()
        clock.advance(59.0)  # not yet a part's length: the next flush stays in this part
        view.flush_now()
        clock.advance(2.0)
    view.flush_now()  # nothing pending: no part is begun that would hold only the layout
    view.start()
    stats = view.close()
    files = [tmp_path / "v.rrd", tmp_path / "v-002.rrd", tmp_path / "v-003.rrd"]
    assert stats.files == [str(f) for f in files]
    assert live.parts(tmp_path / "v.rrd") == files
    assert not (tmp_path / "v-004.rrd").exists()
    assert mine.read_bytes() == b"mine"
    ids = set()
    for k, f in enumerate(files):
        got = read_rrd(f)  # each part alone: its samples and its series' names and colours
        angle = got.entities["device/exo1/angle"]
        assert angle.tick is not None
        assert angle.tick.tolist() == list(range(100 * k, 100 * k + 100))
        # The layout, once, in the first part (each send_blueprint costs memory for good).
        assert bool(got.views) == (k == 0), got.views
        reader = rc.RrdReader(f)
        (store,) = reader.recordings()
        ids.add(store.recording_id)
        static = {c.entity_path for c in reader.stream(store=store).to_chunks() if c.is_static}
        assert "/device/exo1/angle" in static, static
    assert len(ids) == 1  # one session: the viewer given every part shows it as one
    assert stats.layouts_sent == 1


def test_devices_that_appear_together_get_one_layout_with_a_tab_each(tmp_path: Path) -> None:
    import msgspec  # noqa: PLC0415

    bs = _batches(2)
    opts = live.Options(live.Mode.SAVE, path=tmp_path / "v.rrd")
    view = live.LiveView(opts, flush_s=1.0, autostart=False)
    for dev in ("exo1", "exo2", "exo3"):
        view.process_now("telemetry", msgspec.structs.replace(bs[0], device_id=dev))
    view.flush_now()
    view.process_now("telemetry", msgspec.structs.replace(bs[1], device_id="exo2"))
    view.flush_now()  # no device is new: no layout sent again
    view.process_now("telemetry", msgspec.structs.replace(bs[0], device_id="exo4"))
    view.flush_now()  # a late device: the layout again, with its tab
    view.start()
    stats = view.close()
    assert stats.layouts_sent == 2
    origins = {origin for _, _, origin in read_rrd(opts.path).views}  # type: ignore[arg-type]
    for dev in ("exo1", "exo2", "exo3", "exo4"):
        assert any(dev in o for o in origins), origins


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["ground", "--rerun", "save"], "--rerun save needs one file name ending in .rrd"),
        (["ground", "--rerun", "save", "x.txt"], "ending in .rrd"),
        (["ground", "--rerun", "movie"], "unknown mode 'movie'"),
        (["ground", "--rerun", "off", "x"], "takes no further argument"),
        (["demo", "--rerun-port", "0"], "--rerun-port must be a port"),
        (["demo", "--rerun-window", "-1"], "--rerun-window must be positive"),
        (["ground", "--rerun-roll", "-1"], "--rerun-roll must be minutes ≥ 0 (0: never), got -1"),
        (["demo", "--rerun-roll", "nan"], "--rerun-roll must be minutes ≥ 0"),
    ],
)
def test_bad_rerun_options_are_clear_errors(args: list[str], needle: str, tmp_path: Path) -> None:
    proc = negdamp(*args, "--out", str(tmp_path / "o"))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    assert needle in proc.stderr


def test_serve_on_a_busy_port_is_a_clear_error(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        proc = negdamp(
            "ground",
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--rerun",
            "serve",
            "--rerun-web-port",
            str(busy),
            "--rerun-port",
            str(free_port()),
            "--duration",
            "1",
            "--study-dir",
            str(tmp_path / "s"),
        )
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"--rerun-web-port {busy} is in use" in proc.stderr


def test_replay_to_rerun_off_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "x.mcap"
    f.write_bytes(b"\x89MCAP0\r\n")
    proc = negdamp("replay", str(f), "--to", "rerun", "--rerun", "off")
    assert proc.returncode == 2
    assert "shows nothing" in proc.stderr


@pytest.mark.slow
def test_serve_mode_answers_http_and_a_second_process_receives_the_stream(
    tmp_path: Path,
) -> None:
    grpc, web, other = free_port(), free_port(), free_port()
    saved = tmp_path / "received.rrd"
    with processes() as procs:
        demo = Proc(
            [
                "demo",
                "--no-truth",  # the simulator's true best β: tested in test_cli_sim_demo
                "--duration",
                "8",
                "--out",
                str(tmp_path / "d"),
                "--rerun",
                "serve",
                "--rerun-port",
                str(grpc),
                "--rerun-web-port",
                str(web),
                "--rerun-memory",
                "200MB",
            ],
            tmp_path / "demo.log",
        )
        procs.append(demo)
        wait_listening(web, 60.0)
        wait_listening(grpc, 10.0)
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
            assert r.status == 200
            page = r.read().decode()
        assert "Rerun" in page
        saver = subprocess.Popen(
            [RERUN, "--port", str(other), f"rerun+http://127.0.0.1:{grpc}/proxy", "--save", saved],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            wait_for("the demo's end", lambda: not demo.alive() or None, 120.0, 0.2)
            # The saver ends by itself when the stream ends (the station exits).
            saver.wait(30)
        finally:
            if saver.poll() is None:
                saver.send_signal(signal.SIGINT)
                saver.wait(10)
        assert demo.stop() == 0, demo.output()
    assert "Rerun web viewer: http://127.0.0.1:" in demo.output()
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    angle = read_rrd(saved).entities["device/exo1/angle"]
    # The server keeps the session (within its memory limit): a viewer joining late sees it all.
    assert angle.tick is not None
    assert len(angle.tick) == summary["samples_received"] > 3000


def test_screenshot_of_a_missing_or_wrong_file_is_a_clear_error(tmp_path: Path) -> None:
    proc = negdamp("screenshot", str(tmp_path / "none.rrd"), "-o", str(tmp_path / "x.png"))
    assert proc.returncode == 2
    assert "no such file" in proc.stderr
    (tmp_path / "a.mcap").write_bytes(b"x")
    proc = negdamp("screenshot", str(tmp_path / "a.mcap"), "-o", str(tmp_path / "x.png"))
    assert proc.returncode == 2
    assert "not a Rerun recording" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
@pytest.mark.skipif(
    shutil.which("chromium") is None, reason="needs Chromium (make screenshot-deps)"
)
def test_screenshot_renders_the_viewer_headless(tmp_path: Path) -> None:
    rrd = tmp_path / "v.rrd"
    view = live.LiveView(live.Options(live.Mode.SAVE, path=rrd), blocking=True)
    for b in _batches(300):
        view.telemetry(b)
    view.close()
    png = tmp_path / "v.png"
    proc = negdamp("screenshot", str(rrd), "-o", str(png), "--width", "800", "--height", "600")
    assert proc.returncode == 0, proc.stderr
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    assert (width, height) == (800, 600)
    # Not a blank page: a rendered viewer has many distinct colours (compressed size is a proxy).
    assert len(data) > 30_000

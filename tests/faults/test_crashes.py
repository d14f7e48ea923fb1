"""Processes dying or freezing mid-session."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from ground_station.recording.reader import iter_messages
from shared import protocol
from shared.errors import NegdampError
from tests.conftest import negdamp
from tests.helpers.system import (
    Proc,
    endpoint,
    free_port,
    processes,
    wait_for,
    wait_listening,
    windows,
)

pytestmark = pytest.mark.slow


def _station(tmp: Path, port: int) -> Proc:
    return Proc(
        ["ground", "--listen", endpoint(port), "--out", str(tmp / "g"), "--study-dir",
         str(tmp / "s"), "--rerun", "off", "--quiet"],
        tmp / "ground.log",
    )  # fmt: skip


def _scored(tmp: Path) -> int:
    return sum(w["state"] == "scored" for w in windows(tmp / "g" / "windows.jsonl"))


def _newer_command(tmp: Path, t_s: float) -> bool:
    """The station's recording shows the device on a newer β command than the one in effect at
    device time ``t_s`` (the first window's end): the next window is open — settling or
    collecting, no longer waiting for its β — so the device lost now fails it."""
    at_t, newest = None, -1
    try:
        for m in iter_messages(tmp / "g" / "recording.mcap"):  # the recorder flushes as it goes
            if m.topic == "negdamp/exo1/telemetry":
                b = protocol.TELEMETRY.decode(m.data)
                for t, seq in zip(b.t_s, b.beta_cmd_seq, strict=True):
                    if at_t is None and t >= t_s:
                        at_t = seq
                    newest = max(newest, seq)
    except (OSError, NegdampError):  # not created, or its header not written yet
        return False
    return at_t is not None and newest > at_t


def test_device_sigkill_station_marks_it_lost_within_1_s(tmp_path: Path) -> None:
    port = free_port()
    with processes() as procs:
        ground = _station(tmp_path, port)
        procs.append(ground)
        wait_listening(port)
        device = Proc(["device", "--connect", endpoint(port), "--duration", "60"],
                      tmp_path / "device.log")  # fmt: skip
        procs.append(device)
        # Kill it while a window is open (the station has scored at least one before).
        first = wait_for("a first window", lambda: windows(tmp_path / "g" / "windows.jsonl"), 40.0)
        t_end = float(first[0]["t_end_s"])  # type: ignore[arg-type]
        wait_for("the next window's β taken up", lambda: _newer_command(tmp_path, t_end), 20.0, 0.2)
        t_kill = time.monotonic()
        device.kill9()
        lost = wait_for(
            "the open window failed as 'device lost'",
            lambda: [w for w in windows(tmp_path / "g" / "windows.jsonl")
                     if w["reason"] == "device lost"],
            10.0,
        )  # fmt: skip
        detect_s = lost[0]["t_mono_s"] - t_kill  # the station's clock: same host
        assert ground.stop() == 0, ground.output()
    assert detect_s <= 1.0, detect_s
    # The recording stays readable (the station closed it) and holds the telemetry to the end.
    proc = negdamp("analyze", str(tmp_path / "g" / "recording.mcap"), "--out", str(tmp_path / "a"),
                   "--json", str(tmp_path / "a.json"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "a.json").read_text())["devices"][0]["samples"] > 1000
    (tmp_path / "detect_s").write_text(f"{detect_s:.3f}\n")


def test_station_frozen_3_s_sigstop_resumes_without_losing_telemetry(tmp_path: Path) -> None:
    port = free_port()
    with processes() as procs:
        ground = _station(tmp_path, port)
        procs.append(ground)
        wait_listening(port)
        device = Proc(
            ["device", "--connect", endpoint(port), "--duration", "60",
             "--summary", str(tmp_path / "device.json")],
            tmp_path / "device.log",
        )  # fmt: skip
        procs.append(device)
        wait_for("a first window", lambda: windows(tmp_path / "g" / "windows.jsonl"), 40.0)
        os.kill(ground.pid, signal.SIGSTOP)
        time.sleep(3.0)  # the freeze is what is being tested: its length
        os.kill(ground.pid, signal.SIGCONT)
        # Tuning goes on: once three windows are scored (the freeze's included) the session has
        # shown it, and the device is stopped (SIGINT: it ends as at its --duration).
        wait_for("three scored windows", lambda: _scored(tmp_path) >= 3 or None, 40.0, 0.2)
        assert device.stop() == 0, device.output()
        assert ground.stop() == 0, ground.output()
    dev = json.loads((tmp_path / "device.json").read_text())
    g = json.loads((tmp_path / "g" / "station_summary.json").read_text())
    d = g["devices"]["exo1"]
    # A 3 s freeze is shorter than Zenoh's lease: the session holds, Zenoh buffers; nothing is
    # lost and the device's loop never noticed.
    assert d["samples_received"] == dev["telemetry_samples"]
    assert d["gaps"] == 0
    assert dev["telemetry_dropped"] == 0
    assert abs(dev["timing"]["mean_rate_hz"] - 500.0) < 2.5
    assert _scored(tmp_path) >= 3

"""A wall-clock jump mid-session: +1 h at ~8 s, back at ~15 s, in one process only.

NTP stepping the clock, or someone setting it, moves CLOCK_REALTIME; CLOCK_MONOTONIC does not move.
The device loop's deadlines, the windows, the lateness of batches and the β round trip are all on
CLOCK_MONOTONIC (docs/architecture.md#code-conventions), so none of them may notice, nor may the
recording.

The machine's clock is never touched. libfaketime (LD_PRELOAD; the ``libfaketime`` package of the
dev extra bundles the library) fakes CLOCK_REALTIME for the one process under test, reading its
offset from a file on every read (``FAKETIME_TIMESTAMP_FILE`` with ``FAKETIME_NO_CACHE=1``, the
README's way of changing it at run time), so the test steps it mid-run; CLOCK_MONOTONIC is left
alone (``FAKETIME_DONT_FAKE_MONOTONIC=1``). Before the session a probe process with the same
environment shows that Python's ``time.time``/``time_ns``/``datetime.now`` and Zenoh's Rust
``SystemTime`` (``Session.new_timestamp``) follow the faked clock and ``time.monotonic`` does not;
during it libfaketime logs every wall-clock time it hands the jumped process
(``FAKETIME_SAVE_FILE``), which shows the +1 h step and the step back really happened there.

What libfaketime cannot fake: a wait already armed in the kernel on CLOCK_REALTIME does not wake
at the step (a real step would fire or stretch it). Python and Zenoh arm none: their sleeps,
locks and condition variables are on CLOCK_MONOTONIC or relative.

Zenoh: in this (default, peer-to-peer) configuration no sample carries an HLC timestamp (peers
have timestamping off), so a jumped sender's clock never reaches Zenoh's data path; the advanced
subscriber's recovery works on sequence numbers. (Measured aside: with timestamping on at the
sender, the step back leaves its HLC an hour ahead — an HLC never goes back — so each of its puts
logs "Error treating timestamp ... exceeding delta 500ms" there and at a router, which re-stamps
it; with ``drop_future_timestamp`` a router drops them all, heartbeats too, and no miss is
reported.)
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ground_station.recording import reader as recording
from shared import protocol
from shared.errors import NegdampError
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

JUMP_S = 3600.0
JUMP_AT_S = 8.0
"""After the device process starts (and not before the station has scored a first window)."""
BACK_AFTER_S = 7.0
"""The device is stopped (SIGINT) once two windows scored after the step back (the second begun
after it), five in all: 5–7 s after it."""


def _libfaketime() -> Path | None:
    """The library the ``libfaketime`` package (dev extra) bundles, if it is installed."""
    spec = importlib.util.find_spec("libfaketime")
    if spec is None or not spec.submodule_search_locations:
        return None
    pkg = Path(next(iter(spec.submodule_search_locations)))
    so = pkg / "vendor" / "libfaketime" / "src" / "libfaketime.so.1"
    return so if so.is_file() else None


def _faked_env(so: Path, offset_file: Path, seen_file: Path) -> dict[str, str]:
    return {
        "LD_PRELOAD": str(so),
        "FAKETIME_TIMESTAMP_FILE": str(offset_file),
        "FAKETIME_NO_CACHE": "1",  # the offset file is read on every wall-clock read
        "FAKETIME_DONT_FAKE_MONOTONIC": "1",
        # libfaketime's "forced monotonic fix" (its default on glibc ≥ 2.30) mixes the faked wall
        # time into the deadlines of timed waits on CLOCK_MONOTONIC condition variables (Python's
        # GIL) when monotonic time is not faked: with it the device used 40 % more CPU and lost
        # 4.6 % of its ticks (477 Hz, 561 missed deadlines), even before any step.
        "FAKETIME_FORCE_MONOTONIC_FIX": "0",
        "NO_FAKE_STAT": "1",  # file times stay real (a real clock step does not move them)
        "FAKETIME_SAVE_FILE": str(seen_file),  # every faked wall-clock time handed out
    }


def _set_offset(offset_file: Path, seconds: float) -> None:
    """The faked clock's offset from the real one, seen by the next wall-clock read."""
    tmp = offset_file.with_suffix(".new")
    tmp.write_text(f"{seconds:+.0f}\n")
    tmp.replace(offset_file)  # atomic: a read sees the old offset or the new one


def _remove_shm(pid: int) -> None:
    """libfaketime's shared memory of one of our processes (left behind only by a SIGKILL)."""
    for name in (f"faketime_shm_{pid}", f"sem.faketime_sem_{pid}"):
        with contextlib.suppress(OSError):
            (Path("/dev/shm") / name).unlink()


_PROBE = """
import datetime, json, time
import zenoh
c = zenoh.Config()
c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("transport/shared_memory/enabled", "false")  # as negdamp's own sessions
s = zenoh.open(c)
print(json.dumps({
    "time": time.time(),
    "time_ns": time.time_ns() * 1e-9,
    "datetime_now": datetime.datetime.now(datetime.UTC).timestamp(),
    "zenoh_new_timestamp": s.new_timestamp().get_time().timestamp(),
    "monotonic": time.monotonic(),
}))
s.close()
"""


def _probe(so: Path, tmp: Path) -> dict[str, float]:
    """What a process under the faked environment reads, with its clock set +1 h; skips the test
    when libfaketime does not take effect here."""
    offset = tmp / "probe.rc"
    _set_offset(offset, JUMP_S)
    env = dict(os.environ, **_faked_env(so, offset, tmp / "probe_seen.bin"))
    wall0, mono0 = time.time(), time.monotonic()
    p = subprocess.run(
        [sys.executable, "-c", _PROBE],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    wall1, mono1 = time.time(), time.monotonic()
    if p.returncode != 0:
        pytest.skip(f"libfaketime probe failed here (exit {p.returncode}): {p.stderr[-500:]}")
    seen = json.loads(p.stdout.strip().splitlines()[-1])
    offsets = {k: v - (wall0 + wall1) / 2 for k, v in seen.items() if k != "monotonic"}
    if all(abs(v) < 60 for v in offsets.values()):
        pytest.skip(f"libfaketime ({so}) did not take effect here: {p.stderr[-500:]}")
    # Every wall clock, Python's and Zenoh's, followed the faked one; the monotonic one did not.
    for name, v in offsets.items():
        assert abs(v - JUMP_S) < (wall1 - wall0) + 1.0, (name, v)
    assert mono0 <= seen["monotonic"] <= mono1, (mono0, seen["monotonic"], mono1)
    return {k: round(v, 3) for k, v in offsets.items()}


def _records_telemetry(path: Path) -> bool:
    """Whether the recording being written holds telemetry yet (read up to where it ends)."""
    try:
        return any(m.topic.endswith("/telemetry") for m in recording.iter_messages(path))
    except (NegdampError, OSError):
        return False


def _scored_after(tmp: Path, t_back: float) -> bool:
    """Whether two windows closed since ``t_back`` were scored (the later begun after it: windows
    do not overlap) and five in all."""
    scored = [w["t_mono_s"] for w in windows(tmp / "g" / "windows.jsonl") if w["state"] == "scored"]
    return len(scored) >= 5 and sum(t > t_back for t in scored) >= 2


def _faked_times(path: Path) -> np.ndarray:
    """The wall-clock times libfaketime handed a process (big-endian s, ns pairs)."""
    data = path.read_bytes() if path.exists() else b""
    return np.array([s + ns * 1e-9 for s, ns in struct.iter_unpack(">qQ", data)])


@pytest.mark.parametrize("jumped", ["device", "ground"])
def test_a_wall_clock_jump_changes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, jumped: str
) -> None:
    so = _libfaketime()
    if so is None:
        pytest.skip("libfaketime is not installed (the dev extra's `libfaketime` package)")
    probe = _probe(so, tmp_path)
    offset_file, seen_file = tmp_path / "faketime.rc", tmp_path / "faked_wall_times.bin"
    _set_offset(offset_file, 0.0)
    faked = _faked_env(so, offset_file, seen_file)

    def start(which: str, args: list[str]) -> Proc:
        with monkeypatch.context() as mp:  # the environment of this one process only
            if which == jumped:
                for k, v in faked.items():
                    mp.setenv(k, v)
            return Proc(args, tmp_path / f"{which}.log")

    port = free_port()
    pids: list[int] = []
    try:
        with processes() as procs:
            t_start = time.monotonic()
            device = start(
                "device",
                ["device", "--listen", endpoint(port), "--duration", "90",
                 "--summary", str(tmp_path / "device.json")],
            )  # fmt: skip
            procs.append(device)
            pids.append(device.pid)
            wait_listening(port)
            ground = start(
                "ground",
                ["ground", "--connect", endpoint(port), "--out", str(tmp_path / "g"),
                 "--study-dir", str(tmp_path / "s"), "--rerun", "off", "--quiet"],
            )  # fmt: skip
            procs.append(ground)
            pids.append(ground.pid)
            wait_for("a first window", lambda: windows(tmp_path / "g" / "windows.jsonl"), 40.0)
            rec = tmp_path / "g" / "recording.mcap"
            wait_for("recorded telemetry", lambda: _records_telemetry(rec), 30.0, 0.2)
            # The jump itself is what is being tested: when it happens, and how long it lasts.
            time.sleep(max(0.0, t_start + JUMP_AT_S - time.monotonic()))
            _set_offset(offset_file, JUMP_S)
            t_jump = time.monotonic()
            time.sleep(BACK_AFTER_S)
            _set_offset(offset_file, 0.0)
            t_back = time.monotonic()
            wait_for(
                "two windows scored after the step back, five in all",
                lambda: _scored_after(tmp_path, t_back) or None,
                30.0,
                0.2,
            )
            assert device.alive(), device.output()
            assert device.stop() == 0, device.output()  # SIGINT: it ends as at --duration
            assert ground.stop() == 0, ground.output()
            t_end = time.monotonic()
    finally:
        for pid in pids:
            _remove_shm(pid)

    dev = json.loads((tmp_path / "device.json").read_text())
    timing = dev["timing"]
    g = json.loads((tmp_path / "g" / "station_summary.json").read_text())
    d = g["devices"]["exo1"]
    # The recording, through negdamp's own loader, and per batch (device monotonic time, and
    # the time the recorder logged it at).
    path = tmp_path / "g" / "recording.mcap"
    arrays = recording.load(path)["exo1"].arrays
    ticks, t_s = arrays["tick"], arrays["t_s"]
    batches: list[tuple[protocol.TelemetryBatch, int]] = [
        (protocol.TELEMETRY.decode(m.data), m.log_time_ns)
        for m in recording.iter_messages(path)
        if m.topic == "negdamp/exo1/telemetry"
    ]
    t_mono = np.array([b.t_mono_s for b, _ in batches])
    loop_t0 = np.array([b.t_mono_s - b.t_s[-1] for b, _ in batches])  # the loop's start
    logged = np.array([ns for _, ns in batches], dtype=np.int64)
    log_minus_mono = (logged - logged[0]) * 1e-9 - (t_mono - t_mono[0])
    ws = windows(tmp_path / "g" / "windows.jsonl")
    t0 = float(np.median(loop_t0))
    scored = [w for w in ws if w["state"] == "scored"]
    in_jump = [w for w in scored if t0 + w["t_start_s"] > t_jump and t0 + w["t_end_s"] < t_back]
    after = [w for w in scored if t0 + w["t_start_s"] > t_back]
    walls = _faked_times(seen_file)
    steps = np.diff(walls) if walls.size > 1 else np.zeros(1)
    device_figures = {
        k: timing[k]
        for k in ("ticks", "late_ticks", "missed_deadlines", "max_lateness_s", "mean_rate_hz")
    }
    device_figures["dropped"] = dev["telemetry_dropped"]
    device_figures["cpu_pct"] = round(dev["cpu_pct"], 1)
    station_keys = ("samples_received", "gaps", "missing_batches", "late_batches",
                    "windows_scored", "windows_failed", "failed_reasons", "round_trip_ms_max",
                    "round_trip_ms_p50", "apply_ms_max", "latency_ms_p50")  # fmt: skip
    station_figures = {k: d[k] for k in station_keys}
    station_figures["unrecovered"] = g["unrecovered_batches"]
    figures: dict[str, Any] = {
        "jumped": jumped,
        "probe_wall_offsets_s": probe,
        "jump_at_s": round(t_jump - t_start, 2),
        "back_at_s": round(t_back - t_start, 2),
        "session_s": round(t_end - t_start, 1),
        "faked_wall_reads": int(walls.size),
        "faked_step_up_s": round(float(steps.max()), 3),
        "faked_step_down_s": round(float(steps.min()), 3),
        "device": device_figures,
        "station": station_figures,
        "recording": {
            "first_tick": int(ticks[0]),
            "samples": len(ticks),
            "t_s_step_max_s": round(float(np.diff(t_s).max()), 4),
            "loop_t0_spread_s": float(loop_t0.max() - loop_t0.min()),
            "log_time_minus_device_time_spread_s": round(
                float(log_minus_mono.max() - log_minus_mono.min()), 3
            ),
            "log_time_minus_device_time_step_max_s": round(
                float(np.abs(np.diff(log_minus_mono)).max()), 3
            ),
        },
        "windows_scored_in_jump": len(in_jump),
        "windows_scored_after_back": len(after),
    }
    (tmp_path / "figures.json").write_text(json.dumps(figures, indent=2))
    print(json.dumps(figures))

    # The jump happened, in that process: libfaketime handed it a wall clock 1 h ahead, then
    # 1 h back (each step ± the real time between two of its reads: 0.02–2.7 s measured).
    assert walls.size > 0, "libfaketime handed the jumped process no wall-clock time"
    up, down = int(np.argmax(steps)), int(np.argmin(steps))
    assert JUMP_S - 0.5 < steps[up] < JUMP_S + 10.0, figures
    assert -JUMP_S - 0.5 < steps[down] < -JUMP_S + 10.0, figures
    assert up < down, figures
    assert t_back - t_jump >= BACK_AFTER_S
    # The device loop kept its schedule: its rate, nothing dropped, few late ticks. The bounds
    # are the machine's, not the clock's: on this 2-core VM, shared with a soak benchmark and
    # other test runs, the loop measured 486–500 Hz, up to 371 missed deadlines and 0.64 s of
    # lateness, as much when the device ran without libfaketime (the station's clock stepped) as
    # with its own clock stepped. A loop on the wall clock sleeps the hour back (measured: it
    # hung, and did not even stop on SIGINT) or skips the hour ahead.
    assert abs(timing["mean_rate_hz"] - 500.0) < 25.0, figures
    assert dev["telemetry_dropped"] == 0, figures
    assert timing["missed_deadlines"] <= 0.05 * timing["ticks"], figures
    assert timing["late_ticks"] <= 0.05 * timing["ticks"], figures
    assert timing["max_lateness_s"] < 2.0, figures
    assert dev["commands_rejected"] == {}, figures
    # Every sample from the station's first on arrived, in sequence, none judged late (a batch's
    # lateness is on the monotonic clocks: on the wall clock 7 s of batches, ~350, would be an
    # hour late). The station joins the running device ~1 s in; its recording (checked below)
    # holds the head from the device's history, but its tuning subscriber does not always: in 1
    # of 3 fresh-clone runs (2026-12-15) it began 64 batches in, the history it missed being the
    # head its recorder kept — a race in the advanced subscriber at start-up (docs/reliability.md),
    # not the clock's doing, and no sample is missing from the session's record.
    assert dev["ticks"] - 2000 < d["samples_received"] <= dev["telemetry_samples"], figures
    assert dev["telemetry_samples"] == dev["ticks"], figures
    assert d["gaps"] == 0, figures
    assert d["missing_batches"] == 0, figures
    assert g["unrecovered_batches"] == {}, figures
    assert d["late_batches"] <= 25, figures  # ≤ 0.5 s of batches held up by the busy machine
    # Windows were scored throughout: inside the hour ahead and after the step back.
    reasons = d["failed_reasons"]
    assert not {"telemetry gap", "device lost"} & set(reasons), figures
    assert reasons.get("telemetry outage", 0) <= 1, figures
    assert d["windows_scored"] >= 5, figures  # 6–9 measured, fewer when the machine is busy
    assert in_jump, figures
    assert after, figures
    # β round trip (window end → the device's telemetry shows the new β applied) bounded: p50
    # 17–58 ms; the maximum 36–378 ms measured on a loaded machine (a load spike, away from the
    # steps). An interval on the wall clock would be off by the hour, a wait on it by seconds.
    assert d["round_trip_ms_max"] is not None, figures
    assert d["round_trip_ms_p50"] <= 100.0, figures
    assert 0.0 < d["round_trip_ms_max"] < 1000.0, figures
    assert 0.0 < d["apply_ms_max"] < 1000.0, figures
    # The recording reads back (negdamp's loader) and holds every sample once, in order, from
    # its first to the device's last.
    assert ticks.tolist() == list(range(int(ticks[0]), dev["ticks"])), figures
    assert ticks[0] < (t_jump - t0) * 500.0, figures  # it covers the jump
    # Device monotonic time: strictly increasing, no jump, on the host's CLOCK_MONOTONIC
    # (the test's own clock) within the process's life, and t_s = t_mono_s − the loop's start.
    assert np.all(np.diff(t_s) > 0.0), figures
    assert float(np.diff(t_s).max()) < 2.0, figures  # as the lateness bound above
    span = t_s[-1] - t_s[0]  # ticks at 500 Hz, less the missed deadlines (≤ 5 %)
    assert abs(span - (len(t_s) - 1) / 500.0) < 0.06 * span, figures
    assert np.all(np.diff(t_mono) > 0.0), figures
    assert t_start < t_mono[0], (t_start, t_mono[0])
    assert t_mono[-1] < t_end, (t_mono[-1], t_end)
    # A batch's t_mono_s is the time it was handed over: the tick of its last sample, except
    # the partial batches flushed after the loop ends and after the shutdown ticks, which go a
    # little later (1.1 ms measured, 2026-12-22). Every other batch gives the loop's start to
    # the rounding; none is before it, none is off by the hour.
    off = loop_t0 - float(np.median(loop_t0))
    assert np.count_nonzero(np.abs(off) > 1e-6) <= 2, figures
    assert off.min() > -1e-6, figures
    assert off.max() < 0.05, figures
    # The recorder's log times advance with the monotonic clocks, as a replay (which paces and
    # selects by log time) and MCAP tools (which order by it) need: from one batch to the next,
    # within a batch's latency (the history recovered at the start comes in a burst: a lag of up
    # to 3.6 s, built up 20 ms a batch), never by the hour.
    step = float(np.abs(np.diff(log_minus_mono)).max())
    assert step < 2.0, (
        f"the recorder's log time stepped {step:.1f} s against the device's monotonic time: it "
        f"follows the {jumped} process's wall clock",
        figures,
    )

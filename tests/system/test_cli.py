"""The command line as a user meets it: exit codes, clear errors without tracebacks, --json."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from device.rt import CPU_LATENCY_QOS
from tests.conftest import ROOT, negdamp
from tests.helpers.system import free_port

GOOD_SUBJECT = 'subject_id = "P1"\nheight_m = 1.70\nmass_kg = 62.0\n'


def _assert_clean_error(proc, *needles: str) -> None:  # type: ignore[no-untyped-def]
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in proc.stderr, proc.stderr


def test_usage_lists_commands() -> None:
    proc = negdamp("--help")
    assert proc.returncode == 0
    for cmd in ("sim", "config", "demo", "bench"):
        assert cmd in proc.stdout


def test_unknown_command_is_an_error() -> None:
    proc = negdamp("fly")
    assert proc.returncode == 2
    assert "unknown command 'fly'" in proc.stderr


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ('subject_id = "P1"\nheight_m = 1.70\n', "mass_kg"),
        ('subject_id = "P1"\nheight_m = -1.70\nmass_kg = 62.0\n', "$.height_m"),
        ('subject_id = "P1"\nheight_m = 1.70\nmass_kg = nan\n', "$.mass_kg"),
        ('subject_id = "P1"\nheight_m = 1.70\nmass_kg = inf\n', "$.mass_kg"),
        (GOOD_SUBJECT + "heigth_m = 1.7\n", "heigth_m"),
        ('subject_id = "P1"\nheight_m = "tall"\nmass_kg = 62.0\n', "$.height_m"),
    ],
)
def test_bad_subject_file_fails_at_load_naming_the_field(
    tmp_path: Path, body: str, field: str
) -> None:
    f = tmp_path / "subject.toml"
    f.write_text(body)
    proc = negdamp("sim", "course", "--subject", str(f), "--out", str(tmp_path / "o"))
    _assert_clean_error(proc, field, str(f))


@pytest.mark.parametrize(
    ("segment", "field"),
    [
        ('terrain = "swimming"\nduration_s = 5.0', "$.segments[0].terrain"),
        ('terrain = "level"\nduration_s = -5.0', "$.segments[0].duration_s"),
        ('terrain = "level"\nduration_s = 5.0\nslope = 3', "slope"),
        ('terrain = "level"\nduration_s = 0.5', "segments[0].duration_s"),
        ('terrain = "level"\nduration_s = nan', "$.segments[0].duration_s"),
    ],
)
def test_bad_course_file_fails_at_load_naming_the_field(
    tmp_path: Path, segment: str, field: str
) -> None:
    f = tmp_path / "course.toml"
    f.write_text(f'name = "bad"\n[[segments]]\n{segment}\n')
    proc = negdamp("sim", "course", "--course", str(f), "--out", str(tmp_path / "o"))
    _assert_clean_error(proc, field)


def test_missing_and_garbled_files(tmp_path: Path) -> None:
    proc = negdamp("sim", "course", "--course", str(tmp_path / "nope.toml"))
    _assert_clean_error(proc, "nope.toml", "no such file")
    f = tmp_path / "x.toml"
    f.write_text("this is = = not toml")
    proc = negdamp("config", "check", "course", str(f))
    _assert_clean_error(proc, "not valid TOML")


def test_config_show_and_check_round_trip(tmp_path: Path) -> None:
    proc = negdamp("config", "show", "controller", "--json", str(tmp_path / "c.json"))
    assert proc.returncode == 0, proc.stderr
    assert "filter_cutoff_hz = 4.0" in proc.stdout
    data = json.loads((tmp_path / "c.json").read_text())
    assert data["controller"]["beta_min"] == 1.0
    assert data["controller"]["beta_max"] == 2.5
    # What `show` prints is itself a valid file for `check`.
    proc = negdamp("config", "show", "course")
    (tmp_path / "course.toml").write_text(proc.stdout.replace("[course]\n", "", 1))
    assert negdamp("config", "check", "course", str(tmp_path / "course.toml")).returncode == 0


def test_unwritable_output_is_a_clean_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    proc = negdamp("sim", "course", "--out", str(blocker / "sub"))
    _assert_clean_error(proc, "cannot create output folder")


def test_sim_course_writes_figures_and_json(tmp_path: Path) -> None:
    proc = negdamp(
        "sim", "course", "--out", str(tmp_path / "o"), "--json", str(tmp_path / "c.json")
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "c.json").read_text())
    tags = {t["tag"] for t in data["terrains"]}
    assert {"FW", "SA", "SD"} <= tags
    for t in data["terrains"]:
        # Printed table and JSON carry the same numbers.
        assert f"{t['negative_power_pct']:.2f}" in proc.stdout
        assert 0.0 <= t["negative_power_pct"] < 20.0
    for name in ("fig7_course.png", "fig8_negative_power.png"):
        png = (tmp_path / "o" / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        assert len(png) > 10_000


def test_recover_rejects_what_is_not_a_recording(tmp_path: Path) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_text("this is not an MCAP file at all")
    proc = negdamp("recover", str(bad), "-o", str(tmp_path / "out.mcap"))
    _assert_clean_error(proc, "not an MCAP file", str(bad))
    proc = negdamp("recover", str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "o.mcap"))
    _assert_clean_error(proc, "missing.mcap")


def test_sim_tune_eval_table_json_and_figure(tmp_path: Path) -> None:
    proc = negdamp(
        "sim", "tune-eval", "--variants", "paper", "fixed", "--subjects", "1", "--courses", "1",
        "--course-minutes", "0.75", "--reference-s", "4", "--jobs", "1",
        "--out", str(tmp_path / "o"), "--json", str(tmp_path / "e.json"),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "e.json").read_text())
    summaries = {s["variant"]: s for s in data["summaries"]}
    assert set(summaries) == {"paper", "fixed"}
    assert summaries["fixed"]["oscillation_mean"] == 0.0
    assert summaries["fixed"]["runs"] == 1
    for s in summaries.values():
        assert s["windows"] >= 15  # 45 s at one window per 2.5 s
        assert f"{s['regret_mean'] * 1e3:.2f}" in proc.stdout
    png = (tmp_path / "o" / "tune_eval.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--subjects", "0"], "argument --subjects: must be in [1, 200], got 0"),
        (["--course-minutes", "0.1"], "argument --course-minutes: must be in [0.166667, 600] min"),
        (["--variants", "gp"], "invalid choice: 'gp'"),
    ],
)
def test_sim_tune_eval_bad_arguments(args: list[str], needle: str) -> None:
    _assert_clean_error(negdamp("sim", "tune-eval", *args), needle)


def test_device_holds_the_cpu_latency_request_or_refuses_cleanly(tmp_path: Path) -> None:
    # `--cpu-latency on`: the request is held for the run (and said so in the summary), or, where
    # not permitted, the device refuses to start with a clear error. `off` never makes it.
    summary = tmp_path / "s.json"
    port = free_port()
    args = ["device", "--listen", f"tcp/127.0.0.1:{port}", "--duration", "0.5"]
    proc = negdamp(*args, "--cpu-latency", "on", "--summary", str(summary), timeout=60)
    if os.access(CPU_LATENCY_QOS, os.W_OK):
        assert proc.returncode == 0, proc.stderr
        assert "CPU wake-up latency held at 0 µs" in json.loads(summary.read_text())["realtime"]
    else:
        assert proc.returncode != 0
        assert "--cpu-latency on: cannot request a CPU wake-up latency" in proc.stderr
        assert "Traceback" not in proc.stderr
    proc = negdamp(*args, "--cpu-latency", "off", "--summary", str(summary), timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "CPU wake-up latency" not in json.loads(summary.read_text())["realtime"]


# --- issue #17, helper 8: truthful readers and no silence (recording, replay, recover,
# screenshot, record) ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """5 s of a simulated session, written with the recorder's own sink (log times 2 ms a
    tick)."""
    from device.sim.runner import simulate  # noqa: PLC0415
    from ground_station.recording.reader import batches_from_run  # noqa: PLC0415
    from ground_station.recording.recorder import McapSink  # noqa: PLC0415
    from shared import protocol  # noqa: PLC0415
    from shared.config import DEFAULT_SUBJECT, default_course  # noqa: PLC0415

    path = tmp_path_factory.mktemp("short") / "short.mcap"
    log = simulate(DEFAULT_SUBJECT, default_course(), beta=2.0, seed=2, duration_s=5.0)
    sink = McapSink(path, {})
    for b in batches_from_run(log):
        sink.write("negdamp/exo1/telemetry", protocol.TELEMETRY.encode(b), b.tick0 * 2_000_000, 0)
    sink.close()
    return path


def test_replay_refuses_an_empty_or_reversed_range(short_recording: Path) -> None:
    rec = str(short_recording)
    for how in (["--resimulate"], ["--to", "zenoh", "--speed", "0"]):
        _assert_clean_error(negdamp("replay", rec, *how, "--start", "10", "--end", "5"),
                            "--end (5.0) must be after --start (10.0)")  # fmt: skip
        _assert_clean_error(negdamp("replay", rec, *how, "--start", "-1"), "--start must be")
    _assert_clean_error(negdamp("replay", rec, "--resimulate", "--start", "30"),
                        "no telemetry between --start 30 s and --end the end")  # fmt: skip


def test_replay_resimulate_honours_the_range(short_recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    proc = negdamp("replay", str(short_recording), "--resimulate", "--start", "1", "--end", "3",
                   "--json", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    # 2 s of log time at 500 Hz, in whole batches of 10 ticks.
    assert abs(json.loads(out.read_text())["exo1"]["samples"] - 1000) <= 10


@pytest.mark.parametrize(
    ("option", "needle"),
    [
        (["--beta", "50"], "--beta must be within the controller's bounds [1, 2.5]"),
        (["--beta", "-1"], "--beta must be within the controller's bounds"),
        (["--mass", "-5"], "--mass must be a body mass of 30–150 kg, got -5.0"),
    ],
)
def test_replay_resimulate_range_checks_beta_and_mass(
    short_recording: Path, option: list[str], needle: str
) -> None:
    _assert_clean_error(negdamp("replay", str(short_recording), "--resimulate", *option), needle)


def test_recover_refuses_what_holds_nothing(short_recording: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    _assert_clean_error(negdamp("recover", str(empty), "-o", str(tmp_path / "o.mcap")),
                        f"{empty}: empty file, nothing to recover")  # fmt: skip
    five = tmp_path / "five.mcap"
    five.write_bytes(short_recording.read_bytes()[:5])
    _assert_clean_error(
        negdamp("recover", str(five), "-o", str(tmp_path / "o.mcap")),
        f"{five}: ends inside the MCAP magic (5 bytes): nothing to recover",
    )
    header = tmp_path / "header.mcap"
    header.write_bytes(short_recording.read_bytes()[:40])
    _assert_clean_error(negdamp("recover", str(header), "-o", str(tmp_path / "o.mcap")),
                        "nothing to recover: no complete message")  # fmt: skip
    assert not (tmp_path / "o.mcap").exists()
    _assert_clean_error(
        negdamp("recover", str(short_recording), "-o", str(tmp_path / "missing/dir/x.mcap")),
        f"no folder {tmp_path / 'missing/dir'} to write into",
    )


def test_screenshot_refuses_a_file_that_is_no_rerun_recording_and_a_missing_browser(
    tmp_path: Path,
) -> None:
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(b"this is no recording")
    _assert_clean_error(negdamp("screenshot", str(garbage), "-o", str(tmp_path / "g.png")),
                        f"{garbage}: not a Rerun recording")  # fmt: skip
    rrd = tmp_path / "ok.rrd"
    made = subprocess.run(
        [sys.executable, "-c", "import rerun as rr, sys; rr.init('t', spawn=False); "
         "rr.save(sys.argv[1]); rr.log('a', rr.Scalars(1.0)); rr.disconnect()", str(rrd)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    _assert_clean_error(
        negdamp("screenshot", str(rrd), "-o", str(tmp_path / "s.png"), "--chromium",
                "/nonexistent"),
        "--chromium /nonexistent: no such program",
    )  # fmt: skip
    assert not (tmp_path / "s.png").exists()


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        # issue #17: both exited 0 with "0 messages"
        (["record", "-o", "{tmp}/r.mcap", "--duration", "-1"],
         ["argument --duration: must be more than 0 s, got -1"]),
        (["record", "-o", "{tmp}/r.mcap", "--duration", "nan"],
         ["argument --duration: must be a finite number, got nan"]),
        (["router", "--listen", "tcp/127.0.0.1:{port}", "--duration", "-1"],  # exited 0
         ["argument --duration: must be more than 0 s, got -1"]),
        (["command", "exo1", "--beta", "50"],
         ["argument --beta: must be in [1, 2.5] N·m·s/rad (the paper's β bounds), got 50"]),
        (["command", "exo1", "stop", "--timeout", "0"], ["argument --timeout", "got 0"]),
        (["device", "--seed", "-1"], ["argument --seed", "got -1"]),
        (["device", "--count", "0"], ["argument --count", "got 0"]),
        (["device", "--backend", "can-servo", "--motor-ids", "0", "2"],
         ["argument --motor-ids: must be in [1, 32] (a CAN servo id), got 0"]),
        (["device", "--duration", "inf"], ["argument --duration", "finite"]),
        (["ground", "--duration", "0"], ["argument --duration", "got 0"]),
        (["bench", "--soak-minutes", "-1"], ["argument --soak-minutes", "min"]),
        (["bench", "--repeats", "0"], ["argument --repeats", "got 0"]),
    ],
)  # fmt: skip
def test_every_command_s_numbers_are_range_checked_at_the_parser(
    tmp_path: Path, args: list[str], needles: list[str]
) -> None:
    argv = [a.format(tmp=tmp_path, port=free_port()) for a in args]
    _assert_clean_error(negdamp(*argv, timeout=60), *needles)
    assert not list(tmp_path.iterdir())  # refused before anything ran


def test_record_and_replay_to_zenoh_warn_when_no_peer_is_there(
    short_recording: Path, tmp_path: Path
) -> None:
    """Pointed where nothing runs, both said nothing (issue #17); now a named warning within
    5 s, and a paced replay shows its progress."""
    alone = "no Zenoh peer or router reachable on tcp/127.0.0.1:"
    port = free_port()
    proc = negdamp("record", "--listen", f"tcp/127.0.0.1:{port}", "-o", str(tmp_path / "r.mcap"),
                   "--duration", "4.5", timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert f"negdamp record: warning: {alone}{port} after 3 s" in proc.stderr
    port = free_port()
    proc = negdamp("replay", str(short_recording), "--to", "zenoh", "--listen",
                   f"tcp/127.0.0.1:{port}", timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert f"negdamp replay: warning: {alone}{port} after 3 s" in proc.stderr
    progress = [line for line in proc.stderr.splitlines() if " messages sent" in line]
    assert len(progress) >= 2, proc.stderr  # one line every 2 s of a 5 s replay
    assert progress[0].startswith("negdamp replay: ")
    assert progress[0].endswith(f"of {len(list(_telemetry(short_recording)))} messages sent")
    # Shorter than the check: said at the end (an unpaced replay to no one once said only how
    # many messages it had "republished").
    port = free_port()
    proc = negdamp("replay", str(short_recording), "--to", "zenoh", "--speed", "0", "--listen",
                   f"tcp/127.0.0.1:{port}", timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert f"negdamp replay: warning: {alone}{port} during its " in proc.stderr
    assert "is a station, recorder or router listening there?" in proc.stderr


def test_record_whose_stderr_reader_has_gone_still_finishes_its_recording(
    tmp_path: Path,
) -> None:
    """``negdamp record 2>&1 | head -1``: the reader of stderr leaves after the first line. The
    no-peer warning at its end then raised BrokenPipeError before the recording was closed: no
    JSON, and the process hung at exit until killed. Now the rest goes nowhere and the command
    finishes as if stderr were open."""
    out, summary = tmp_path / "r.mcap", tmp_path / "r.json"
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "shared.cli", "record", "--listen", f"tcp/127.0.0.1:{port}",
         "-o", str(out), "--json", str(summary), "--duration", "4"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        assert proc.stderr is not None
        assert proc.stderr.readline().startswith(b"negdamp record: recording")
        proc.stderr.close()  # as `head -1` does
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert json.loads(summary.read_text())["path"] == str(out)
    assert out.read_bytes().endswith(b"\x89MCAP0\r\n")  # finished: footer and closing magic


_GONE_READER = """
import argparse, sys, time, types
from pathlib import Path
from shared import cli

go, done = Path(sys.argv[1]), Path(sys.argv[2])

def run(args):
    print("first line", file=sys.stderr, flush=True)
    while not go.exists():  # the reader has closed its end
        time.sleep(0.01)
    for i in range(2000):  # more than a pipe holds, to a reader that has gone
        print(f"result {i}")
        print(f"progress {i}", file=sys.stderr)
    sys.stdout.buffer.write(b"bytes too\\n")
    sys.stderr.buffer.write(b"bytes too\\n")
    sys.stdout.flush()
    done.write_text("ran")  # to its end: what a command does after its output (a JSON file)
    return 0

module = types.SimpleNamespace(add_arguments=lambda p: None, run=run)
sys.exit(cli._run("fake", module, argparse.Namespace()))
"""


@pytest.mark.parametrize("unbuffered", ["1", ""])
def test_a_command_whose_reader_has_gone_runs_to_its_end_and_exits_0(
    tmp_path: Path, unbuffered: str
) -> None:
    """``negdamp … 2>&1 | head -1``: stdout and stderr are one pipe, whose reader leaves after
    the first line. The command still runs to its end (what it writes after its output
    included), writes through every attribute of ``sys.stdout`` and ``sys.stderr``
    (``buffer``), and exits 0 (not 1, or 120 for a failed flush at exit), buffered or not."""
    go, done = tmp_path / "go", tmp_path / "done"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    if unbuffered:
        env["PYTHONUNBUFFERED"] = unbuffered
    proc = subprocess.Popen(
        [sys.executable, "-c", _GONE_READER, str(go), str(done)],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == b"first line\n"
        proc.stdout.close()
        go.touch()
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert done.read_text() == "ran"


def test_ground_warns_when_no_peer_is_there(tmp_path: Path) -> None:
    """``ground`` pointed where nothing runs waited in silence (issue #17); now a named warning
    within 5 s (the run is 4.5 s long)."""
    port = free_port()
    proc = negdamp("ground", "--listen", f"tcp/127.0.0.1:{port}", "--duration", "4.5",
                   "--no-record", "--rerun", "off", "--study-dir", str(tmp_path / "studies"),
                   timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert (
        "negdamp ground ground: warning: no Zenoh peer or router reachable on "
        f"tcp/127.0.0.1:{port} after 3 s"
    ) in proc.stderr


def test_paced_replay_to_rerun_shows_its_progress(short_recording: Path, tmp_path: Path) -> None:
    """A paced ``replay --to rerun`` was silent for its whole length (issue #17); now it reports
    as ``--to zenoh`` does, every 2 s."""
    rrd = tmp_path / "r.rrd"
    proc = negdamp("replay", str(short_recording), "--to", "rerun", "--speed", "1", "--rerun",
                   "save", str(rrd), timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    total = len(_telemetry(short_recording))
    progress = [line for line in proc.stderr.splitlines() if " messages shown" in line]
    assert len(progress) >= 2, proc.stderr  # one line every 2 s of a 5 s replay
    for line in progress:
        assert line.startswith("negdamp replay: ")
        assert line.endswith(f" of {total} messages shown")
    assert rrd.stat().st_size > 0


def _telemetry(path: Path) -> list[bytes]:
    from ground_station.recording.reader import iter_messages  # noqa: PLC0415

    return [m.data for m in iter_messages(path)]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["replay", "r.mcap", "--to", "zenoh", "--prefix", ""], "argument --prefix"),
        (["replay", "r.mcap", "--to", "zenoh", "--prefix", "a//b"], "argument --prefix"),
        (["replay", "r.mcap", "--to", "zenoh", "--prefix", "**"], "argument --prefix"),
        (["demo", "--endpoint", "tcp/127.0.0.1:99999"], "the port must be 1–65535"),
        (["command", "exo1", "fixed", "--beta", "1.5"], "--beta is a β for adaptive mode"),
        (["ground", "--rerun", "save", "{dir}.rrd", "--duration", "1"], "is a directory"),
        # … or that it did what it could not: checked before the run, not after it.
        (["sim", "treadmill", "--json", "{dir}.rrd"], "is a directory, not a file to write"),
        (["ground", "--summary", "a.json", "--json", "b.json"], "the same option"),
        (["ground", "--record", "x.mcap", "--no-record"], "choose one"),
        (
            ["deploy", "--out", "d", "--certs", "c", "--router", "tls/h:7447",
             "--station", "a/b", "--device", "exo1"],
            "--station: station 'a/b' is not a valid id",
        ),
    ],
)  # fmt: skip
def test_what_once_ended_in_a_traceback_is_a_clean_error(
    tmp_path: Path, args: list[str], needle: str
) -> None:
    """Found trying the commands as a new user would (2026-12-25): each of these ended in a
    traceback (zenoh's key-expression error, an OverflowError from bind, Rerun's RuntimeError,
    a ValueError from the id check)."""
    (tmp_path / "dir.rrd").mkdir()
    args = [a.replace("{dir}", str(tmp_path / "dir")) for a in args]
    _assert_clean_error(negdamp(*args, cwd=tmp_path), needle)


def test_zenoh_s_own_log_goes_to_stderr_without_colour_codes(tmp_path: Path) -> None:
    """Zenoh's Rust side writes its log to descriptor 1: it was mixed, in colour, into what a
    command prints as its result (``negdamp command``'s confirmation). Now it goes to stderr, as
    ``--log-level`` says, plain in a file or pipe."""
    port = free_port()
    proc = negdamp("record", "--connect", f"tcp/127.0.0.1:{port}", "-o", str(tmp_path / "r.mcap"),
                   "--duration", "1", timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    assert "WARN" in proc.stderr  # the scouting warning of a session that found no one
    assert "\x1b[" not in proc.stderr

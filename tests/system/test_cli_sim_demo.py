"""``negdamp sim``, ``config`` and ``demo`` as a user types them (issues #15 item 2 and 4, #17
items 3–7): the sweep per subject, options refused at the parser, config files that read back,
the demo's true best β, its supervision of the children, a closed stdout, light ``--help``.

One demo run (module fixture) serves the true-best-β, status-line and closed-pipe checks."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import ROOT, negdamp


def _clean_error(proc: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in proc.stderr, proc.stderr


# --- sim sweep per subject (issue #15 item 2) --------------------------------------------------


def test_sweep_reports_each_subject_s_curve_and_best(tmp_path: Path) -> None:
    out = tmp_path / "o"
    proc = negdamp(
        "sim", "sweep", "--subjects", "2", "--subject-seed", "4", "--betas", "1", "1.75", "2.5",
        "--terrains", "level", "--duration", "4", "--settle", "2", "--jobs", "1",
        "--out", str(out), "--json", str(tmp_path / "s.json"),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "s.json").read_text())
    assert data["subjects"] == ["S1", "S2"]
    assert {(p["subject"], p["beta"]) for p in data["points"]} == {
        (s, b) for s in ("S1", "S2") for b in (1.0, 1.75, 2.5)
    }
    assert [b["subject"] for b in data["best"]] == ["S1", "S2"]
    for b in data["best"]:
        assert set(b) >= {"subject", "terrain", "best_beta", "interior", "f_range", "window_sd"}
        assert 1.0 <= b["best_beta"] <= 2.5
        assert b["interior"] == (1.15 <= b["best_beta"] <= 2.35)
        assert b["window_sd"] > 0.0
        table = proc.stdout.split(f"\n{b['subject']}\n")[1].splitlines()
        row = next(ln for ln in table if ln.startswith("level"))
        assert f"{b['best_beta']:.2f}" in row
        assert f"{b['f_range']:.4f}" in row
    assert data["settle_s"] == 2.0
    assert {p["subject"] for p in data["pooled"]} == {"all"}
    assert "pooled (every subject's windows)" in proc.stdout
    assert "best β interior for" in proc.stdout
    for name in ("sweep_objective.png", "sweep_subjects.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sweep_of_subject_files(tmp_path: Path) -> None:
    files = []
    for i, mass in enumerate((55.0, 80.0)):
        f = tmp_path / f"p{i}.toml"
        f.write_text(f'subject_id = "P{i}"\nheight_m = 1.70\nmass_kg = {mass}\n')
        files += ["--subject", str(f)]
    proc = negdamp(
        "sim", "sweep", *files, "--betas", "1", "1.5", "2", "--terrains", "stair_ascent",
        "--duration", "4", "--settle", "0", "--jobs", "1", "--out", str(tmp_path / "o"),
        "--json", str(tmp_path / "s.json"),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert [b["subject"] for b in json.loads((tmp_path / "s.json").read_text())["best"]] == [
        "P0",
        "P1",
    ]


# --- options refused at the parser (issue #17 items 4, 5) --------------------------------------


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        # issue #17: ±nan and w_jerk = nan
        (["sim", "sweep", "--duration", "3"], ["argument --duration", "two 2 s windows"]),
        # issue #17: IndexError
        (["sim", "sweep", "--betas", "1", "--duration", "1"], ["argument --duration"]),
        (["sim", "sweep", "--betas", "1", "--duration", "5"], ["--betas", "3 distinct β"]),
        (["sim", "sweep", "--subjects", "0"], ["argument --subjects", "got 0"]),  # KeyError
        (["sim", "sweep", "--betas", "0.5"], ["argument --betas", "β range"]),
        (["sim", "sweep", "--settle", "-1"], ["argument --settle"]),
        (["sim", "sweep", "--duration", "nan"], ["argument --duration", "finite"]),
        (["sim", "sweep", "--jobs", "0"], ["argument --jobs"]),
        # issue #17: 46.9 W instead of 171 W, into the rest period
        (["sim", "treadmill", "--minutes", "1"], ["argument --minutes", "§II-E"]),
        (["sim", "treadmill", "--minutes", "0.3"], ["argument --minutes"]),  # IndexError
        (["sim", "treadmill", "--subjects", "0"], ["argument --subjects"]),
        (["sim", "treadmill", "--beta", "9"], ["argument --beta"]),
        (["sim", "course", "--beta", "-1"], ["argument --beta"]),
        (["sim", "tune-eval", "--reference-s", "1"], ["argument --reference-s"]),
        (["sim", "course", "--seed", "-1"], ["argument --seed"]),
        (["demo", "--duration", "-5"], ["argument --duration"]),
        (["demo", "--devices", "0"], ["argument --devices"]),
        (["demo", "--seed", "x"], ["argument --seed", "not an integer"]),
        (["demo", "--rerun-window", "0"], ["--rerun-window"]),
    ],
)
def test_out_of_range_options_are_refused(args: list[str], needles: list[str]) -> None:
    _clean_error(negdamp(*args), *needles)


def test_treadmill_says_which_metabolic_window_it_used(tmp_path: Path) -> None:
    proc = negdamp(
        "sim", "treadmill", "--subjects", "1", "--minutes", "3.5", "--jobs", "1",
        "--out", str(tmp_path),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    # 2 min rest + 3.5 min walking: the last 2 min are t = 210–330 s, the rest 30–120 s.
    assert "metabolic cost: mean of t = 210–330 s" in proc.stdout
    assert "minus the rest t = 30–120 s" in proc.stdout
    assert "± nan" not in proc.stdout


def test_tune_eval_variant_names_match_the_library() -> None:
    from ground_station.cli import sim  # noqa: PLC0415
    from ground_station.offline import tune_eval  # noqa: PLC0415

    assert tuple(tune_eval.VARIANTS) == sim.VARIANT_NAMES


# --- config show / check (issue #17 item 6) ----------------------------------------------------

KINDS = ("controller", "motor", "tuner", "subject", "course", "device", "station", "router")


@pytest.mark.parametrize("kind", KINDS)
def test_config_show_kind_reads_back_with_check(tmp_path: Path, kind: str) -> None:
    shown = negdamp("config", "show", kind, "--json", str(tmp_path / "show.json"))
    assert shown.returncode == 0, shown.stderr
    f = tmp_path / f"{kind}.toml"
    f.write_text(shown.stdout)
    checked = negdamp("config", "check", kind, str(f), "--json", str(tmp_path / "check.json"))
    assert checked.returncode == 0, checked.stderr
    defaults = json.loads((tmp_path / "show.json").read_text())[kind]
    assert json.loads((tmp_path / "check.json").read_text()) == defaults


def test_config_check_of_a_folder_or_binary_file_says_what_it_is(tmp_path: Path) -> None:
    """It said ``cannot read: [Errno 21] Is a directory: '…'`` (Python's own wording) and, for a
    binary file, the codec's."""
    (tmp_path / "bad.toml").write_bytes(b"\xff\xfe bad")
    _clean_error(
        negdamp("config", "check", "station", str(tmp_path)), f"{tmp_path}: is a directory"
    )
    _clean_error(
        negdamp("config", "check", "station", str(tmp_path / "bad.toml")),
        "bad.toml: not UTF-8 text (invalid start byte at byte 0)",
    )


def test_config_show_all_names_each_kind() -> None:
    proc = negdamp("config", "show")
    assert proc.returncode == 0, proc.stderr
    for kind in KINDS:  # a kind of tables only (router: [zenoh]) shows as [kind.table]
        assert f"[{kind}]" in proc.stdout or f"[{kind}." in proc.stdout


# --- --help is light (issue #17 item 7) --------------------------------------------------------


# --- the demo: true best β, status line, closed stdout (one run) -------------------------------


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int, str, str]:
    """``negdamp demo --duration 12 | head -1``: stdout closed after its first line."""
    out = tmp_path_factory.mktemp("demo")
    proc = subprocess.Popen(
        [sys.executable, "-m", "shared.cli", "demo", "--duration", "12", "--rerun", "save",
         str(out / "s.rrd"), "--out", str(out), "--json", str(out / "j.json")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
    )  # fmt: skip
    assert proc.stdout is not None
    assert proc.stderr is not None
    first = proc.stdout.readline().decode()
    proc.stdout.close()  # as `head -1` does
    try:
        err = proc.stderr.read().decode()
        proc.wait(240)
    finally:
        proc.stderr.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return out, proc.returncode, first, err


def test_demo_with_a_closed_stdout_saves_its_summary(demo_run) -> None:  # type: ignore[no-untyped-def]
    out, rc, first, err = demo_run
    assert first.startswith("negdamp demo:")
    assert rc == 0, err
    assert "BrokenPipe" not in err, err
    assert "Traceback" not in err, err
    assert json.loads((out / "summary.json").read_text()) == json.loads(
        (out / "j.json").read_text()
    )


def test_demo_shows_the_true_best_beta_beside_the_tuned(demo_run) -> None:  # type: ignore[no-untyped-def]
    from ground_station.cli.demo import format_summary  # noqa: PLC0415
    from ground_station.viewer.rrd import read_rrd  # noqa: PLC0415

    out, rc, _, err = demo_run
    assert rc == 0, err
    s = json.loads((out / "summary.json").read_text())
    truth = s["true_best_beta"]
    assert truth["label"] == "true best β (simulator ground truth)"
    assert truth["seconds"] > 0.0
    assert set(truth["terrains"]) >= {"level"}
    assert s["terrains"]
    for row in s["terrains"]:
        assert row["true_best_beta"] == truth["terrains"][row["terrain"]]["best_beta"]
        assert 1.0 <= row["true_best_beta"] <= 2.5
    table = format_summary(s)
    assert "true best β (simulator ground truth)" in table
    page = (out / "analysis" / "report.html").read_text()
    assert "<th>true best β (simulator ground truth)</th>" in page
    rrd = read_rrd(out / "s.rrd").entities
    col = rrd["device/exo1/tuner/beta/true_best/level"]
    assert col.values is not None
    assert set(col.values.ravel()) == {truth["terrains"]["level"]["best_beta"]}


def test_demo_prints_a_live_status_line(demo_run) -> None:  # type: ignore[no-untyped-def]
    _, rc, _, err = demo_run
    assert rc == 0, err
    lines = [ln for ln in err.splitlines() if ln.startswith("[") and "exo1: 500" in ln]
    assert lines, err
    assert "windows" in lines[-1]
    assert "β " in lines[-1]


# --- the demo supervises its children (issue #17 item 3) ---------------------------------------


def _listener() -> tuple[socket.socket, int]:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s, s.getsockname()[1]


def test_demo_refuses_a_taken_endpoint_or_web_port(tmp_path: Path) -> None:
    s, port = _listener()
    with s:
        proc = negdamp(
            "demo", "--endpoint", f"tcp/127.0.0.1:{port}", "--rerun", "off", "--out", str(tmp_path)
        )
        _clean_error(proc, f"port {port} is in use")
        proc = negdamp("demo", "--rerun", "serve", "--rerun-web-port", str(port))
        _clean_error(proc, f"--rerun-web-port {port} is in use")
        assert "http://" not in proc.stdout  # never another program's URL


def _children(pid: int) -> list[int]:
    return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def _wait_for(cond, timeout_s: float) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
def test_demo_stops_when_the_station_dies(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "shared.cli", "demo", "--no-truth", "--rerun", "off", "--quiet",
         "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        _wait_for((tmp_path / "device.log").exists, 60.0)
        children = _children(proc.pid)
        ground = [k for k in children if b"ground" in Path(f"/proc/{k}/cmdline").read_bytes()]
        assert len(ground) == 1
        t0 = time.monotonic()
        os.kill(ground[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
        # Not the device's 90 s course run to its end, then a FileNotFoundError (issue #17).
        assert time.monotonic() - t0 < 30.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 2, err
    assert "the ground station was killed by signal SIGKILL while the device ran" in err
    assert "ground.log" in err
    assert "Traceback" not in err
    assert not any(Path(f"/proc/{k}").exists() for k in children)  # the device stopped too


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
def test_a_terminated_demo_stops_its_children(tmp_path: Path) -> None:
    """SIGTERM to the demo (what `timeout` and systemd send) stops the station and the device
    too, and the demo says it was interrupted; no orphan keeps walking its course."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "shared.cli", "demo", "--no-truth", "--rerun", "off", "--quiet",
         "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    children: list[int] = []
    try:
        _wait_for((tmp_path / "device.log").exists, 60.0)
        children = _children(proc.pid)
        assert len(children) == 2
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        left = [k for k in children if Path(f"/proc/{k}").exists()]
        for k in left:  # the test's own grandchildren, should the demo have left them
            os.kill(k, signal.SIGINT)
    assert not left, f"the demo left {left} running"
    assert proc.returncode == 130, err
    assert "negdamp demo: interrupted" in err
    assert "Traceback" not in err

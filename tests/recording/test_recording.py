"""Recordings read back and analysed: the report, and clear errors for bad files."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.writer import Writer
from scipy import signal

from device.sim.runner import simulate
from ground_station.recording.reader import batches_from_run, load
from ground_station.recording.recorder import McapSink
from ground_station.report.report import analyze_device
from shared import protocol
from shared.config import TERRAIN_CODES, ControllerConfig, SubjectConfig, Terrain, default_course
from tests.conftest import negdamp


def _write_session(
    path: Path, seconds: float = 40.0, loop_hz: float = 500.0, jitter_s: float = 0.0
) -> int:
    """A recording of a simulated run, written with the recorder's own sink; ``jitter_s``: each
    tick's device time late by up to that much (a host's wake-up jitter), the samples
    themselves taken on the tick grid as the device's are."""
    subject = SubjectConfig(subject_id="r", height_m=1.73, mass_kg=65.8)
    controller = ControllerConfig(loop_hz=loop_hz)
    log = simulate(
        subject, default_course(), beta=2.0, seed=3, duration_s=seconds, controller=controller
    )
    sink = McapSink(path, {"software": "test"})
    batches = batches_from_run(log)
    if jitter_s:
        rng = np.random.default_rng(5)
        batches = [
            msgspec.structs.replace(b, t_s=(np.asarray(b.t_s) + rng.uniform(0, jitter_s, len(b)))
                                    .tolist())
            for b in batches
        ]  # fmt: skip
    for b in batches:
        log_ns = round(b.tick0 * 1e9 / loop_hz)
        sink.write("negdamp/exo1/telemetry", protocol.TELEMETRY.encode(b), log_ns, 0)
    sink.close()
    return 10 * len(batches)


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    path = tmp_path_factory.mktemp("rec") / "session.mcap"
    return path, _write_session(path)


def test_analyze_writes_table_json_csv_and_a_self_contained_report(
    session: tuple[Path, int], tmp_path: Path
) -> None:
    path, n = session
    proc = negdamp(
        "analyze", str(path), "--out", str(tmp_path / "a"), "--json", str(tmp_path / "a.json")
    )
    assert proc.returncode == 0, proc.stderr
    rep = json.loads((tmp_path / "a.json").read_text())["devices"][0]
    assert rep["samples"] == n
    tags = {r["tag"] for r in rep["terrains"]}
    assert {"FW", "SA"} <= tags
    fw = next(r for r in rep["terrains"] if r["tag"] == "FW")
    assert fw["beta_mean"] == pytest.approx(2.0)
    assert 95.0 < fw["cadence_steps_min"] < 112.0
    assert 0.0 <= fw["negative_power_pct"] < 5.0
    assert 0.05 < fw["peak_torque_nm_kg"] < 0.3
    assert f"{fw['negative_power_pct']:.2f}" in proc.stdout
    csv_rows = (tmp_path / "a" / "metrics.csv").read_text().splitlines()
    assert csv_rows[0].startswith("device,terrain")
    assert len(csv_rows) == 1 + len(rep["terrains"])
    page = (tmp_path / "a" / "report.html").read_text()
    assert page.count("data:image/png;base64,") == len(rep["figures"]) >= 2
    assert "<script" not in page  # self-contained and static


def _independent_negative_power(path: Path, tag_code: int, fs: float) -> float:
    """Negative power of one terrain straight from the recording, leg by leg: velocity on the
    tick grid, low-passed as the analysis does (8 Hz, zero phase), each bout trimmed 1.5 s at
    both ends; areas by a fine Riemann sum of the linear interpolant (no zero-crossing algebra),
    summed over bouts and legs (§II-E)."""
    a = load(path)["exo1"].arrays
    t = a["tick"] / fs
    b, den = signal.butter(2, 8.0, fs=fs)
    runs = np.flatnonzero(np.diff(np.concatenate(([0], a["terrain"] == tag_code, [0]))))
    trim = round(1.5 * fs)
    neg = total = 0.0
    for side in ("left", "right"):
        dq = signal.filtfilt(b, den, np.gradient(a[f"q_{side}"], t))
        p = dq * a[f"tau_applied_{side}"]
        for s0, s1 in zip(runs[::2] + trim, runs[1::2] - trim, strict=True):
            if s1 - s0 < 2:
                continue
            fine = np.interp(np.linspace(s0, s1 - 1, (s1 - s0) * 200), np.arange(s0, s1), p[s0:s1])
            neg += -np.minimum(fine, 0.0).sum()
            total += np.abs(fine).sum()
    return 100.0 * neg / total


@pytest.mark.parametrize("jitter_s", [0.0, 0.004])
def test_analyze_negative_power_is_per_leg_on_the_tick_grid(
    tmp_path: Path, jitter_s: float
) -> None:
    """Issue #17: analyze flattened the (n, 2) power row by row (0.04 % where each leg's own
    areas give 0.2 %), and differentiated against the jittery device time."""
    path = tmp_path / "s.mcap"
    _write_session(path, seconds=25.0, jitter_s=jitter_s)
    proc = negdamp("analyze", str(path), "--out", str(tmp_path / "a"), "--json",
                   str(tmp_path / "a.json"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rows = json.loads((tmp_path / "a.json").read_text())["devices"][0]["terrains"]
    fw = next(r for r in rows if r["tag"] == "FW")
    want = _independent_negative_power(path, TERRAIN_CODES.index(Terrain.LEVEL), 500.0)
    assert want > 0.1  # the interleaved split read well under half of this
    assert fw["negative_power_pct"] == pytest.approx(want, abs=0.05)


def test_the_demo_s_negative_power_is_on_the_tick_grid(tmp_path: Path) -> None:
    """The demo's summary differentiated against the jittery device time (issue #17), where
    analyze uses the tick grid: with ticks up to 4 ms late, its level-walking negative power read
    tens of percent instead of the leg-by-leg 0.2 %."""
    from ground_station import demo  # noqa: PLC0415
    from ground_station.analysis.bouts import loop_rate_hz  # noqa: PLC0415
    from ground_station.analysis.terrain import terrain_summaries  # noqa: PLC0415

    path = tmp_path / "s.mcap"
    _write_session(path, seconds=25.0, jitter_s=0.004)
    a = load(path)["exo1"].arrays
    want = _independent_negative_power(path, TERRAIN_CODES.index(Terrain.LEVEL), 500.0)
    fw = next(r for r in demo._terrains(a) if r["tag"] == "FW")
    assert fw["negative_power_pct"] == pytest.approx(want, abs=0.05)
    # Against t_s itself the same samples give another answer: the test tells the two apart.
    q = np.column_stack([a["q_left"], a["q_right"]])
    tau = np.column_stack([a["tau_applied_left"], a["tau_applied_right"]])
    _, on_t_s = terrain_summaries(a["t_s"], q, tau, a["beta"], a["terrain"], loop_rate_hz(a["t_s"]))
    assert abs(next(s for s in on_t_s if s.tag == "FW").negative_power_pct - want) > 1.0


def test_the_analysis_reads_the_loop_rate_from_the_telemetry(tmp_path: Path) -> None:
    """A 1 000 Hz device's recording gives the terrains' times of a 500 Hz one (issue #18: the
    rate was assumed to be 500 Hz, which doubled every time of a faster device)."""
    seconds = {}
    for hz in (500.0, 1000.0):
        path = tmp_path / f"s{hz:g}.mcap"
        n = _write_session(path, seconds=25.0, loop_hz=hz)
        rep = analyze_device(load(path)["exo1"], 65.8, tmp_path)
        assert rep.samples == n
        seconds[hz] = {r.tag: r.seconds for r in rep.terrains}
    # The default course: 12 s level walking from 3 s, then a 4 s turn (less the 1.5 s trimmed
    # at both ends of each bout, shared/data/course_default.toml).
    assert {"FW", "TR"} <= set(seconds[500.0])
    assert seconds[1000.0].keys() == seconds[500.0].keys()
    for tag, s in seconds[500.0].items():
        assert seconds[1000.0][tag] == pytest.approx(s, abs=0.02), tag
    assert seconds[1000.0]["TR"] == pytest.approx(4.0 - 2 * 1.5, abs=0.5)


def test_replay_resimulate_of_a_recording_is_exact(
    session: tuple[Path, int], tmp_path: Path
) -> None:
    path, n = session
    proc = negdamp("replay", str(path), "--resimulate", "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 0, proc.stderr
    r = json.loads((tmp_path / "r.json").read_text())["exo1"]
    assert r["identical"] is True
    assert r["samples"] == n


def _clean_error(proc, *needles: str) -> None:  # type: ignore[no-untyped-def]
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    for s in needles:
        assert s in proc.stderr, proc.stderr


def test_truncated_recording_is_read_up_to_where_it_ends(
    session: tuple[Path, int], tmp_path: Path
) -> None:
    path, n = session
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    proc = negdamp(
        "analyze", str(cut), "--out", str(tmp_path / "a"), "--json", str(tmp_path / "a.json")
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads((tmp_path / "a.json").read_text())["devices"][0]["samples"]
    assert 0 < got < n


def test_not_mcap_unknown_schema_and_corrupt_message_are_clear_errors(tmp_path: Path) -> None:
    notes = tmp_path / "notes.mcap"
    notes.write_text("hello")
    _clean_error(negdamp("analyze", str(notes)), str(notes), "not an MCAP file")

    foreign = tmp_path / "foreign.mcap"
    with foreign.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("geometry_msgs/Pose", "ros2msg", b"float64 x")
        ch = w.register_channel("/pose", "cdr", sid)
        w.add_message(ch, 1, b"\x00" * 8, 1)
        w.finish()
    _clean_error(negdamp("analyze", str(foreign)), str(foreign), "'/pose'")

    # A message that does not decode is quarantined, skipped and counted (issue #17): only
    # the lack of any telemetry is an error here.
    corrupt = tmp_path / "corrupt.mcap"
    sink = McapSink(corrupt, {})
    sink.write("negdamp/exo1/telemetry", b'{"v": 1, "seq": 1, "t_mono_s": 1', 123, 0)
    sink.close()
    _clean_error(
        negdamp("replay", str(corrupt), "--resimulate"),
        "1 messages skipped (quarantined or undecodable): negdamp/exo1/telemetry: malformed ×1",
        f"{corrupt}: no telemetry in this recording",
    )


def test_analyze_with_calorimetry_gives_the_weir_mc_change_of_the_treadmill_protocol(
    session: tuple[Path, int], tmp_path: Path
) -> None:
    # The simulator's treadmill protocol writes its calorimetry; analyze, given the same files,
    # must find the MC change the protocol's Table I reports (§II-E).
    cal = tmp_path / "cal"
    proc = negdamp(
        "sim",
        "treadmill",
        "--subjects",
        "1",
        "--minutes",
        "3.5",  # the shortest treadmill protocol with a steady-state last 2 min (helper 7)
        "--calorimetry-out",
        str(cal),
        "--out",
        str(tmp_path / "t"),
        "--json",
        str(tmp_path / "t.json"),
    )
    assert proc.returncode == 0, proc.stderr
    table1 = json.loads((tmp_path / "t.json").read_text())["subjects"][0]
    sid = table1["subject"]["subject_id"]
    exo, noexo = cal / f"{sid}_exo.csv", cal / f"{sid}_noexo.csv"
    path, _ = session
    proc = negdamp(
        "analyze",
        str(path),
        "--calorimetry",
        str(exo),
        str(noexo),
        "--out",
        str(tmp_path / "a"),
        "--json",
        str(tmp_path / "a.json"),
    )
    assert proc.returncode == 0, proc.stderr
    m = json.loads((tmp_path / "a.json").read_text())["metabolic"]
    # (The CSV keeps 6 decimals of L/min: agreement to well under a tenth of a percent point.)
    assert m["change_pct"] == pytest.approx(table1["mc_change_pct"], abs=0.02)
    assert m["noexo"]["net_w"] == pytest.approx(table1["noexo"]["metabolic_net_w"], rel=1e-4)
    # A rest interval that runs into the walk's last 2 min once gave a meaningless change.
    bad = negdamp("analyze", str(path), "--calorimetry", str(exo), str(noexo), "--rest", "0:inf",
                  "--out", str(tmp_path / "b"))  # fmt: skip
    assert bad.returncode == 2, bad.stderr
    assert "runs into the last 120 s" in bad.stderr
    assert m["change_pct"] < 0  # the device helps in the model
    assert f"change {m['change_pct']:+.1f} %" in proc.stdout
    rows = (tmp_path / "a" / "metabolic.csv").read_text().splitlines()
    assert rows[0].startswith("trial,file")
    assert len(rows) == 3
    assert "Metabolic cost" in (tmp_path / "a" / "report.html").read_text()
    # Bad files and options: a clear error naming the file, line and column.
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,vo2_l_min,vco2_l_min\n0,0.3,0.25\n3,abc,0.25\n6,0.3,0.25\n")
    for args, needle in (
        ([str(bad), str(noexo)], f"{bad}: line 3, column 'vo2_l_min': 'abc' is not a number"),
        ([str(tmp_path / "none.csv"), str(noexo)], "none.csv: No such file"),
        ([str(exo), str(noexo), "--rest", "9:3"], "--rest must be T0:T1"),
        ([str(exo), str(noexo), "--last", "9999"], "shorter than last_s"),
    ):
        proc = negdamp("analyze", str(path), "--out", str(tmp_path / "b"), "--calorimetry", *args)
        _clean_error(proc, needle)

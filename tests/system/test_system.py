"""The two-process system over real Zenoh on loopback (issue: the heart of the mission).

Shared work (``make test`` stays fast): two demos, run once and side by side (the ``demos``
fixture), feed every test that reads a demo's outputs (summary, recording, Rerun files, replays);
one router session serves the router and the full-disk checks (``router_session``)."""

from __future__ import annotations

import itertools
import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from ground_station.bench import samples
from ground_station.recording.reader import in_range
from ground_station.station.core import ROUND_TRIP_STAGES, STAGES
from shared import keys, protocol
from shared.config import ZenohConfig
from shared.protocol import DeviceFlag
from shared.transport import open_session
from tests.conftest import negdamp
from tests.helpers.rerun_checks import check_session_rrd
from tests.helpers.system import (
    DemoRun,
    Observer,
    Proc,
    endpoint,
    free_port,
    helper_process,
    processes,
    run_demos,
    wait_for,
    wait_listening,
    windows,
)

pytestmark = pytest.mark.slow


# --- two demos, run once for this module, side by side -----------------------------------------

DEMO_S = 30
"""Both demos' length: ≥ 8 windows scored (the first ~5 s are the station's start and standing)."""


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> dict[str, DemoRun]:
    """``peer``: the 30 s demo, device and station peers, with its live Rerun recording;
    ``router``: a fleet of three devices tuned by one station, all clients of a Zenoh router,
    as long (its exo1 is compared with ``peer``). Every test below that only reads a demo's
    outputs reads these; the two run at once (:func:`run_demos`). Neither computes the
    simulator's true best β (``--no-truth``): tests/system/test_cli_sim_demo.py tests it."""
    tmp = tmp_path_factory.mktemp("demos")
    common = ["--no-truth", "--duration", str(DEMO_S)]
    return run_demos(
        {
            "peer": [*common, "--json", str(tmp / "s.json"),
                     "--rerun", "save", str(tmp / "peer" / "live.rrd")],
            "router": [*common, "--router", "--devices", "3", "--rerun", "off"],
        },
        tmp,
        timeout_s=240.0,
    )  # fmt: skip


ROUND_TRIP_MAX_MS = 500.0
"""The longest β round trip a demo may show: a quarter of a 2 s window (windows are attributed by
the β the device reports it applied, so a late report costs time, never a wrong score)."""


def _recording(run: DemoRun) -> Path:
    return run.out / "ground" / "recording.mcap"


def test_demo_tunes_over_zenoh_for_30_s(demos: dict[str, DemoRun]) -> None:
    run = demos["peer"]
    s = run.summary()
    assert s == json.loads((run.out.parent / "s.json").read_text())  # --json: the same summary
    assert s["windows_scored"] >= 8, s
    # Every telemetry sample the device sent arrived, in sequence.
    assert s["samples_sent"] == s["ticks"]
    assert s["samples_received"] == s["samples_sent"]
    assert s["telemetry_gaps"] == 0
    assert s["telemetry_dropped_batches"] == 0
    # Each new β is applied within 100 ms, measured from even earlier than its publication — the
    # end of the previous window, before tell/ask — to the device's tick that applied it under
    # that command's sequence number: an upper bound.
    assert s["apply_ms_max"] is not None
    assert s["apply_ms_max"] <= 100.0, s
    # The round trip adds the telemetry batch that shows it back at the station, which waits on
    # whatever else the station's host runs (here a second demo beside this one): typically
    # within 100 ms, always well inside the next window.
    assert s["round_trip_ms_p50"] <= 100.0, s
    assert s["round_trip_ms_max"] <= ROUND_TRIP_MAX_MS, s
    # The very first command (published as the device appears, while routes settle) too.
    assert s["first_apply_ms"] is not None
    assert s["first_apply_ms"] <= 100.0, s
    assert s["commands_accepted"] >= s["windows_scored"]
    assert s["commands_rejected"] == {}
    assert abs(s["mean_rate_hz"] - 500.0) < 2.5
    # Skipped deadlines are counted apart from late ones, and both in the share not met on time.
    dev = json.loads((run.out / "device_summary.json").read_text())["timing"]
    assert s["missed_deadlines"] == dev["missed_deadlines"]
    assert s["late_or_missed_fraction"] == pytest.approx(
        (s["late_ticks"] + s["missed_deadlines"]) / (dev["ticks"] + s["missed_deadlines"])
    )
    assert f"missed deadlines {s['missed_deadlines']}" in run.output
    # The round trip by stage (issue #19): every stage in the station's summary, and window by
    # window the round trip's stages add up to it (one host: the device's clock is the
    # station's, so none is negative).
    g = json.loads((run.out / "ground" / "summary.json").read_text())["devices"][s["device_id"]]
    assert set(g["stages_ms"]) == set(STAGES)
    assert all(g["stages_ms"][k]["p50"] is not None for k in STAGES), g["stages_ms"]
    per = g["round_trip_windows_ms"]
    assert len(per["round_trip"]) >= s["windows_scored"] - 1
    assert all(len(per[k]) == len(per["round_trip"]) for k in ROUND_TRIP_STAGES), per
    for i, rtt in enumerate(per["round_trip"]):
        parts = [per[k][i] for k in ROUND_TRIP_STAGES]
        assert min(parts) >= 0.0, (i, parts)
        assert sum(parts) == pytest.approx(rtt, abs=0.01), (i, parts, rtt)
    # The printed summary is the JSON's.
    assert f"windows scored {s['windows_scored']}" in run.output


def test_demo_recording_holds_every_sample_once_under_a_schema(demos: dict[str, DemoRun]) -> None:
    # The recording: valid (CRCs checked), a JSON Schema on every channel, and every telemetry
    # sample the device published exactly once.
    s = demos["peer"].summary()
    ticks: list[int] = []
    with _recording(demos["peer"]).open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            assert summary.schemas[ch.schema_id].encoding == "jsonschema", ch.topic
            assert ch.message_encoding == "json"
        topics = {ch.topic for ch in summary.channels.values()}
        assert {
            "negdamp/exo1/telemetry",
            "negdamp/exo1/status",
            "negdamp/exo1/cmd/beta",
            "negdamp/exo1/tuner/window",
            "negdamp/exo1/events",
        } <= topics
        for _, _, msg in reader.iter_messages(topics=["negdamp/exo1/telemetry"]):
            b = protocol.TELEMETRY.decode(msg.data)
            ticks.extend(range(b.tick0, b.tick0 + len(b)))
    assert ticks == list(range(s["samples_sent"]))


def test_resimulating_the_demo_recording_reproduces_its_torques(
    demos: dict[str, DemoRun], tmp_path: Path
) -> None:
    # Re-running the recorded kinematics through the controller reproduces its torques exactly.
    s = demos["peer"].summary()
    rec = _recording(demos["peer"])
    proc = negdamp("replay", str(rec), "--resimulate", "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 0, proc.stderr
    re_run = json.loads((tmp_path / "r.json").read_text())["exo1"]
    assert re_run["identical"] is True
    assert re_run["samples"] == s["samples_sent"]
    # … and with a different filter cutoff it does not (the comparison is not vacuous).
    (tmp_path / "c.toml").write_text("filter_cutoff_hz = 6.0\n")
    proc = negdamp("replay", str(rec), "--resimulate", "--config", str(tmp_path / "c.toml"),
                   "--json", str(tmp_path / "r6.json"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "r6.json").read_text())["exo1"]["identical"] is False


def test_a_station_fed_a_replay_of_the_demo_scores_the_same_windows(
    demos: dict[str, DemoRun], tmp_path: Path
) -> None:
    s = demos["peer"].summary()
    rec = _recording(demos["peer"])
    tuned = windows(demos["peer"].out / "ground" / "windows.jsonl")
    # A station fed by a replay of the recording (observing: it commands nothing) scores the
    # same windows, to the last digit.
    port = free_port()
    with processes() as procs:
        procs.append(
            Proc(
                ["ground", "--observe", "--listen", endpoint(port), "--quiet", "--no-record",
                 "--out", str(tmp_path / "obs"), "--study-dir", str(tmp_path / "obs_studies")],
                tmp_path / "obs.log",
            )
        )  # fmt: skip
        wait_listening(port)  # the replay itself waits until the observer's subscribers match
        proc = negdamp(
            "replay", str(rec), "--to", "zenoh", "--speed", "0", "--connect", endpoint(port)
        )
        assert proc.returncode == 0, proc.stderr
        seen = wait_for(
            "the observer's windows",
            lambda: (
                (w := windows(tmp_path / "obs" / "windows.jsonl"))
                and len(w) >= len(tuned) - 1
                and w
            ),
            20.0,
        )
    # (The original's last window was cut by the device's shutdown; the replay ends with it, so
    # the observer need not close that one.)
    keyed = [(w["state"], w["beta"], w["objective"]) for w in tuned]
    assert [(w["state"], w["beta"], w["objective"]) for w in seen][: len(tuned) - 1] == keyed[:-1]
    scored = [w for w in tuned if w["state"] == "scored"]
    assert len(scored) == s["windows_scored"]
    for w in scored:
        assert 1.0 <= w["beta"] <= 2.5
        assert math.isfinite(w["objective"])
        # 1000 samples, 2 ms apart on the device clock (±lateness of the first and last tick).
        assert 1.98 <= w["t_end_s"] - w["t_start_s"] <= 2.1


def test_the_demo_live_rerun_recording_shows_every_stream(demos: dict[str, DemoRun]) -> None:
    # The Rerun recording made live: every stream, one row per sample, the blueprint.
    run = demos["peer"]
    tuned = windows(run.out / "ground" / "windows.jsonl")
    assert run.summary()["rerun"] == str(run.out / "live.rrd")
    check_session_rrd(run.out / "live.rrd", _recording(run), tuned)


def test_a_rerun_replay_of_the_demo_recording_is_the_same_view(
    demos: dict[str, DemoRun], tmp_path: Path
) -> None:
    # Replayed from the MCAP recording into Rerun: the same view, row for row.
    run = demos["peer"]
    rec, tuned = _recording(run), windows(run.out / "ground" / "windows.jsonl")
    proc = negdamp("replay", str(rec), "--to", "rerun", "--rerun", "save", str(tmp_path / "r.rrd"))
    assert proc.returncode == 0, proc.stderr
    check_session_rrd(tmp_path / "r.rrd", rec, tuned)


def test_one_station_tunes_a_fleet_each_device_with_its_own_study(
    demos: dict[str, DemoRun],
) -> None:
    run = demos["router"]
    s = run.summary()
    fleet = {d["device_id"]: d for d in s["fleet"]}
    assert set(fleet) == {"exo1", "exo2", "exo3"}
    for d in fleet.values():
        assert d["samples_received"] == d["samples_sent"] > 9000
        assert d["gaps"] == 0
        assert d["windows_scored"] >= 4, d
        assert d["commands_accepted"] >= d["windows_scored"]
    g = json.loads((run.out / "ground" / "summary.json").read_text())["devices"]
    studies = {dev: g[dev]["study"] for dev in fleet}
    assert len(set(studies.values())) == 3  # one study per (device, user)
    assert all(dev in name for dev, name in studies.items())
    # The recorder has each device's own channels.
    with _recording(run).open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {ch.topic for ch in summary.channels.values()}
    for dev in fleet:
        assert {f"negdamp/{dev}/telemetry", f"negdamp/{dev}/status", f"negdamp/{dev}/cmd/beta"} <= (
            topics
        )
    assert "exo3" in run.output  # the fleet table


def test_the_demo_through_a_router_in_client_mode_works_as_in_peer_mode(
    demos: dict[str, DemoRun],
) -> None:
    # (The router's demo tunes a fleet: its summary's figures are its first device's, exo1.)
    runs = {how: demos[how].summary() for how in ("peer", "router")}
    for how, s in runs.items():
        assert s["device_id"] == "exo1", how
        assert s["samples_received"] == s["samples_sent"] == s["ticks"], how
        assert s["telemetry_gaps"] == 0, how
        assert s["windows_scored"] >= 4, (how, s)
        assert s["apply_ms_max"] <= 100.0, (how, s)
        assert s["round_trip_ms_p50"] <= 100.0, (how, s)
        assert s["round_trip_ms_max"] <= ROUND_TRIP_MAX_MS, (how, s)
        assert s["commands_rejected"] == {}, how
    # The router really carried it: its log shows it listened, and the clients connected to it.
    router = demos["router"].out
    assert "negdamp router: listening on" in (router / "router.log").read_text()
    assert "zenoh client" in (router / "device.log").read_text()
    assert abs(runs["router"]["windows_scored"] - runs["peer"]["windows_scored"]) <= 1


# --- one device, or a device and a station, started by the test -------------------------------


def _device(procs: list[Proc], tmp: Path, listen: int, duration: float, *extra: str) -> Proc:
    p = Proc(
        [
            "device",
            "--listen",
            endpoint(listen),
            "--duration",
            str(duration),
            "--summary",
            str(tmp / "device.json"),
            *extra,
        ],
        tmp / "device.log",
    )
    procs.append(p)
    wait_listening(listen)
    return p


def _ground(procs: list[Proc], tmp: Path, connect: int, name: str) -> Proc:
    out = tmp / name
    p = Proc(
        [
            "ground",
            "--connect",
            endpoint(connect),
            "--out",
            str(out),
            "--study-dir",
            str(tmp / "studies"),
            "--quiet",
        ],
        tmp / f"{name}.log",
    )
    procs.append(p)
    return p


def test_ground_station_killed_device_falls_back_and_study_resumes(tmp_path: Path) -> None:
    port = free_port()
    with processes() as procs:
        dev = _device(procs, tmp_path, port, 60.0)
        obs = Observer(endpoint(port))
        try:
            g1 = _ground(procs, tmp_path, port, "ground1")
            wait_for(
                "three accepted β commands",
                lambda: (st := obs.last_status()) and st.commands_accepted >= 3,
                40.0,
            )
            before = windows(tmp_path / "ground1" / "windows.jsonl")
            assert before, "the first station scored no window"
            accepted_before = obs.last_status().commands_accepted  # type: ignore[union-attr]
            g1.kill9()
            t_kill = time.monotonic()

            # The device notices and applies its fallback (hold 0.5 s, then β_min) within 1.5 s.
            def fallback_applied() -> float | None:
                obs.pump()
                for t, b in obs.batches:
                    if t >= t_kill and b.flags[-1] & DeviceFlag.FALLBACK and b.beta[-1] == 1.0:
                        return t
                return None

            t_fb = wait_for("the fallback β = β_min in telemetry", fallback_applied, 5.0)
            print(f"fallback β_min applied {t_fb - t_kill:.3f} s after the station's SIGKILL")
            assert t_fb - t_kill <= 1.5

            # The outage in the loop statistics: a status 1 000 ticks (2 s) into it.
            def in_outage(ticks: int) -> protocol.Status | None:
                st = obs.last_status()
                return st if st is not None and not st.link_ok and st.loop.ticks >= ticks else None

            ticks0 = wait_for("a status showing the outage", lambda: in_outage(0), 5.0).loop.ticks
            st = wait_for("2 s of the loop in the outage", lambda: in_outage(ticks0 + 1000), 10.0)
            assert st.fallback == "hold_then_min"
            assert abs(st.loop.rate_hz - 500.0) < 2.5
            # The loop kept its rate through the outage: no sequence gap, no tick missing.
            seqs = [b.seq for _, b in obs.batches]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
            # Each batch starts where the previous one ended (a batch is 10 ticks, shorter when
            # it carries the tick that took up a new β command).
            spans = [(b.tick0, len(b)) for _, b in obs.batches]
            assert all(t0 + n == t1 for (t0, n), (t1, _) in itertools.pairwise(spans))
            assert all(1 <= n <= 10 for _, n in spans)

            # A restarted station resumes the same study: trial numbers continue.
            _ground(procs, tmp_path, port, "ground2")
            wait_for(
                "the restarted station's commands",
                lambda: (
                    (s := obs.last_status()) and s.commands_accepted > accepted_before and s.link_ok
                ),
                30.0,
            )
            after = wait_for(
                "a window of the restarted station",
                lambda: windows(tmp_path / "ground2" / "windows.jsonl"),
                30.0,
            )
            assert min(int(w["trial"]) for w in after) > max(int(w["trial"]) for w in before)
            assert dev.alive()
        finally:
            obs.close()


def _raw_beta(seq: int, beta: object, v: int = 1, epoch: int = 1) -> bytes:
    return json.dumps({"v": v, "seq": seq, "t_mono_s": 1.0, "epoch": epoch, "beta": beta}).encode()


def test_bad_beta_commands_are_rejected_counted_and_never_applied(tmp_path: Path) -> None:
    port = free_port()
    with processes() as procs:
        _device(procs, tmp_path, port, 60.0)
        obs = Observer(endpoint(port))
        try:
            wait_for("device status", obs.last_status, 20.0)
            # The configuration queryable answers with the device's own settings.
            replies = list(obs.session.get(keys.config("exo1"), timeout=5.0))
            cfg = json.loads(replies[0].ok.payload.to_bytes())
            assert cfg["device"]["device_id"] == "exo1"
            assert cfg["device"]["controller"]["beta_max"] == 2.5
            assert cfg["backend"]["kind"] == "sim"
            # Commands are fresh only from a live station session: hold one (epoch 1).
            session = obs.station_session(1)  # noqa: F841 (held: the session lives while it does)
            pub = obs.publisher(keys.cmd_beta("exo1"))
            good = protocol.BETA_COMMAND.encode(
                protocol.BetaCommand(seq=10, t_mono_s=1.0, epoch=1, beta=2.0)
            )
            pub.put(good)
            wait_for(
                "the good command",
                lambda: (s := obs.last_status()) and s.commands_accepted == 1,
                10.0,
            )
            bad = {
                "malformed": [
                    b'{"v":1,"seq":11,"t_mono_s":1,"epoch":1,"beta":NaN}',
                    _raw_beta(19, math.inf),  # json writes Infinity: not JSON
                    good[: len(good) // 2],
                ],
                "out_of_range": [
                    b'{"v":1,"seq":12,"t_mono_s":1,"epoch":1,"beta":1e999}',
                    _raw_beta(13, 1e9),
                    _raw_beta(14, -1.0),
                    _raw_beta(15, 2.6),
                    _raw_beta(16, 0.5),
                ],
                "schema": [_raw_beta(17, "2.0"), b'["beta", 2]'],
                "unknown_version": [_raw_beta(18, 2.0, v=2)],
                "stale": [_raw_beta(5, 1.5), _raw_beta(10, 1.2)],
                "too_large": [b"x" * 10_000_000],
            }
            for payloads in bad.values():
                for p in payloads:
                    pub.put(p)
            flood = 10_000
            for i in range(flood):
                pub.put(_raw_beta(100 + i, 1e9))  # out of range, or dropped as overflow
            expected = sum(len(v) for v in bad.values()) + flood

            def all_counted() -> protocol.Status | None:
                s = obs.last_status()
                return s if s and sum(s.commands_rejected.values()) >= expected else None

            st = wait_for("every rejection counted", all_counted, 30.0)
            rej = st.commands_rejected
            for reason, payloads in bad.items():
                if reason != "out_of_range":
                    assert rej.get(reason, 0) == len(payloads), (reason, rej)
            assert rej["out_of_range"] + rej.get("overflow", 0) == len(bad["out_of_range"]) + flood
            assert sum(rej.values()) == expected
            assert st.commands_accepted == 1
            assert st.beta_target == 2.0
            # A second of telemetry after every rejection was counted (50 batches at 500 Hz).
            n0 = len(obs.batches)
            wait_for(
                "a second of telemetry after the flood",
                lambda: obs.pump() or len(obs.batches) >= n0 + 50 or None,
                10.0,
            )
            betas = [x for _, b in obs.batches for x in b.beta]
            assert betas
            assert all(1.0 <= x <= 2.5 for x in betas if x > 0.0)
            assert max(betas) <= 2.0 + 1e-12
            # The loop kept its rate through the flood: its mean over the first 6 s (the flood
            # included) is within 0.5 % of 500 Hz, and it is still assisting, fault-free.
            st = wait_for(
                "6 s of loop statistics",
                lambda: (s := obs.last_status()) and s.loop.ticks >= 3000 and s,
                20.0,
            )
            assert abs(st.loop.rate_hz - 500.0) < 2.5, st.loop
            assert st.state == "assisting"
            assert st.fault == 0
        finally:
            obs.close()


@pytest.fixture(scope="module")
def router_session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int, str]:
    """A device and a station as clients of a router, the station recording to a full disk
    (/dev/full: it accepts the open and fails every write with ENOSPC, as a full disk does):
    (folder, the station's exit code, its output). Two scenarios, one session: how the pair
    finds each other and what the station does when its recording fails are independent."""
    tmp = tmp_path_factory.mktemp("router_session")
    full = "/dev/full" if Path("/dev/full").exists() else str(tmp / "rec.mcap")
    port = free_port()
    with processes() as procs:
        procs.append(Proc(["router", "--listen", endpoint(port)], tmp / "router.log"))
        wait_listening(port)
        client = ["--zenoh-mode", "client", "--connect", endpoint(port)]
        ground = Proc(
            ["ground", *client, "--record", full, "--rerun", "off", "--out", str(tmp / "g"),
             "--study-dir", str(tmp / "studies")],
            tmp / "g.log",
        )  # fmt: skip
        procs.append(ground)
        dev = Proc(
            ["device", *client, "--duration", "14", "--summary", str(tmp / "device.json")],
            tmp / "device.log",
        )
        procs.append(dev)
        assert dev.p.wait(60) == 0, dev.output()
        wait_for(
            "windows through the router",
            lambda: [w for w in windows(tmp / "g" / "windows.jsonl") if w["state"] == "scored"],
            5.0,
        )
        code = ground.stop()
    return tmp, code, ground.output()


def test_device_and_station_as_clients_of_a_router(router_session: tuple[Path, int, str]) -> None:
    tmp, _, _ = router_session
    scored = [w for w in windows(tmp / "g" / "windows.jsonl") if w["state"] == "scored"]
    assert len(scored) >= 3
    summary = json.loads((tmp / "device.json").read_text())
    assert summary["commands_accepted"] >= 4


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_disk_full_stops_recording_with_a_clear_error_and_tuning_goes_on(
    router_session: tuple[Path, int, str],
) -> None:
    tmp, code, out = router_session
    assert code == 1, out
    assert "error: recording to /dev/full stopped: No space left on device" in out, out
    assert "Traceback" not in out
    g = json.loads((tmp / "g" / "station_summary.json").read_text())
    assert g["recording"]["error"].endswith("No space left on device")
    d = g["devices"]["exo1"]
    assert d["windows_scored"] >= 2, d
    assert d["gaps"] == 0
    dev = json.loads((tmp / "device.json").read_text())
    assert dev["telemetry_dropped"] == 0
    assert dev["commands_accepted"] >= d["windows_scored"]
    # Everything from the station's first sample on (its tuning subscriber may miss the device's
    # first second: docs/reliability.md).
    assert dev["telemetry_samples"] - 2000 < d["samples_received"] <= dev["telemetry_samples"]


def test_recorder_killed_recover_keeps_all_but_the_last_second(tmp_path: Path) -> None:
    port = free_port()
    rec = tmp_path / "rec.mcap"
    with processes() as procs:
        _device(procs, tmp_path, port, 30.0)
        obs = Observer(endpoint(port))
        try:
            recorder = Proc(
                ["record", "--connect", endpoint(port), "-o", str(rec)], tmp_path / "record.log"
            )
            procs.append(recorder)
            wait_for("telemetry", lambda: (obs.pump(), len(obs.batches) > 300)[1], 20.0)
            recorder.kill9()
            obs.pump()
            last = obs.batches[-1][1]
            last_tick = last.tick0 + len(last) - 1  # what the device had published by then
        finally:
            obs.close()
    proc = negdamp("recover", str(rec), "-o", str(tmp_path / "fixed.mcap"))
    assert proc.returncode == 0, proc.stderr
    ticks: list[int] = []
    total = 0
    with (tmp_path / "fixed.mcap").open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for _, channel, msg in reader.iter_messages():
            total += 1
            if channel.topic == "negdamp/exo1/telemetry":
                b = protocol.TELEMETRY.decode(msg.data)
                ticks.extend(range(b.tick0, b.tick0 + len(b)))
    assert f"kept {total} messages" in proc.stdout
    assert ticks, "nothing recovered"
    # Every tick once, none missing between the first and the last. In file order the head the
    # recorder fetched from the device's cache as it joined may come after the first live
    # batches (docs/reliability.md); readers put telemetry in tick order.
    assert len(set(ticks)) == len(ticks), "a tick recorded twice"
    assert sorted(ticks) == list(range(min(ticks), max(ticks) + 1)), "a gap in the ticks"
    assert last_tick - max(ticks) <= 500  # at most 1 s at 500 Hz lost to the SIGKILL


REPLAYS = 3
"""How many times the replay-timing test replays its recording (the statistics are pooled)."""
REPLAY_FROM_S = (10.0, 20.0)
"""The part of the demo's recording it replays (s into the recording: ``--start``, ``--end``)."""


def test_replay_to_zenoh_keeps_the_recorded_timing(
    demos: dict[str, DemoRun], tmp_path: Path
) -> None:
    # Ten seconds of the peer demo's recording, mid-session (a live session recorded by the
    # station as it tuned): what is replayed, and the telemetry's recorded receive times.
    rec = _recording(demos["peer"])
    start_s, end_s = REPLAY_FROM_S
    recorded = [
        (m.log_time_ns, protocol.TELEMETRY.decode(m.data).seq)
        for _, m in in_range(rec, start_s, end_s)
        if m.topic == "negdamp/exo1/telemetry"
    ]
    assert len(recorded) > 200
    # Replay it at speed 1 to a listening receiver, three times, and compare inter-message timing.
    # Both ends on Zenoh's low-latency unicast transport (deploy/zenoh/lowlatency.json5): the
    # default transport's own loopback p99 is 2–4 ms on this VM. The receiver is a
    # small process of its own under SCHED_FIFO (tests/stamp_receiver.py): stamping inside this
    # process, under the ordinary scheduler, measured its own stalls (p99 3.5 ms with two CPU hogs
    # beside it, against 0.6 ms for the same replay stamped by the receiver process).
    port2 = free_port()
    lowlat = str(Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "lowlatency.json5")
    stamps = tmp_path / "arrivals.txt"
    receiver_args = ["--listen", endpoint(port2), "--key", "replayed/negdamp/exo1/telemetry",
                     "--count", str(REPLAYS * len(recorded)), "--out", str(stamps),
                     "--config-file", lowlat, "--timeout", "150"]  # fmt: skip
    log = tmp_path / "receiver.log"
    with helper_process("stamp_receiver", receiver_args, log) as receiver:
        wait_listening(port2)
        for _ in range(REPLAYS):
            proc = negdamp(
                "replay",
                str(rec),
                "--to",
                "zenoh",
                "--start",
                str(start_s),
                "--end",
                str(end_s),
                "--speed",
                "1",
                "--prefix",
                "replayed",
                "--connect",
                endpoint(port2),
                "--zenoh-config",
                lowlat,
                timeout=120,
            )
            assert proc.returncode == 0, proc.stderr
        assert receiver.wait(30) == 0, log.read_text()
    lines = (ln.split() for ln in stamps.read_text().splitlines())
    arrivals = [(float(t), int(q)) for t, q in lines]
    n = len(recorded)
    rec_dt = np.diff([t for t, _ in recorded]) * 1e-9
    # A recording that starts with a device's history (a recorder that joins a running device
    # recovers about a second of batches at once) has a recorded spacing of ~0 there, not a rate
    # to reproduce: skipped (mid-session, as here, there is none). After it, the first half second
    # is the routes' start-up (the first messages arrive 5–9 ms late, once): the pacing is judged
    # on the rest.
    first = int(np.argmax(rec_dt > 0.005)) + 25
    assert n - first > 300, (first, n)
    errors = []
    for k in range(REPLAYS):
        run = arrivals[k * n : (k + 1) * n]
        assert [q for _, q in run] == [q for _, q in recorded], f"replay {k + 1}"
        got_dt = np.diff([t for t, _ in run])
        errors.append(np.abs(got_dt - rec_dt)[first:] * 1e3)
    # The target: p99 ≤ 2 ms, judged on the three replays pooled (~1400 intervals). Why
    # three: on this VM the host takes a vCPU away for 2–4 ms about 0.4 times a second (cyclictest
    # under SCHED_FIFO, 20 s: 7–9 wake-ups over 2 ms), whatever runs on it; each such stall that
    # hits a message costs two intervals, so in one 10 s replay three of them — a bad ten seconds —
    # exceed the 1 %. Pooled, the percentile is that of the replay, not of one unlucky stretch.
    # The paced replay and its Zenoh threads run under SCHED_FIFO where permitted (as here), with
    # the CPU wake-up latency request held, over Zenoh's low-latency transport on both ends.
    # Measured alone: p99 0.16–0.41 ms per replay; after the rest of this file, 0.48–1.19 ms.
    err_ms = np.concatenate(errors)
    p50, p99, worst = np.percentile(err_ms, [50, 99, 100])
    print(
        f"replay timing error, {REPLAYS} replays of {n} batches pooled: p50 {p50:.3f} ms, "
        f"p99 {p99:.3f} ms, max {worst:.3f} ms; p99 per replay "
        + ", ".join(f"{np.percentile(e, 99):.3f}" for e in errors)
    )
    worst_k = [(k, int(i)) for k, e in enumerate(errors) for i in np.argsort(e)[-3:]]
    why = (
        f"p50 {p50:.3f} ms, p99 {p99:.3f} ms; judged from interval {first}; the largest errors "
        "(replay/interval: recorded interval, error, in ms) "
        + ", ".join(
            f"{k + 1}/{i + first}: {rec_dt[i + first] * 1e3:.2f}, {errors[k][i]:.2f}"
            for k, i in worst_k
        )
    )
    assert p50 <= 0.5, why
    assert p99 <= 2.0, why


def test_operator_stop_and_resume_from_the_command_line(tmp_path: Path) -> None:
    port = free_port()
    with processes() as procs:
        _device(procs, tmp_path, port, 30.0)
        proc = negdamp("command", "exo1", "stop", "--connect", endpoint(port), timeout=30)
        assert proc.returncode == 0, proc.stderr
        assert "exo1: idle" in proc.stdout
        proc = negdamp("command", "exo1", "adaptive", "--connect", endpoint(port), timeout=30)
        assert proc.returncode == 0, proc.stderr
        assert "exo1: assisting" in proc.stdout
    # A device that is not there: a clear failure, not a hang.
    proc = negdamp(
        "command", "ghost", "stop", "--connect", endpoint(free_port()), "--timeout", "1", timeout=30
    )
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr


def test_a_garbled_or_forged_status_does_not_stop_the_command_tool(tmp_path: Path) -> None:
    """``negdamp command`` reads the device's status to see its command confirmed. Statuses on
    the device's key that do not decode, or that name another device, are skipped and counted
    (one such status used to end the tool with a traceback before it sent anything)."""
    port = free_port()
    peer = open_session(ZenohConfig(listen=[endpoint(port)]))
    stop = threading.Event()
    other = protocol.STATUS.encode(samples.status(device_id="exo2"))

    def garble() -> None:
        drop = zenoh.CongestionControl.DROP
        pub = peer.declare_publisher(keys.status("exo1"), congestion_control=drop)
        for _ in range(400):  # bounded: 20 s at most
            if stop.wait(0.05):
                break
            pub.put(b'{"not": "a status"}')
            pub.put(other)
        pub.undeclare()

    t = threading.Thread(target=garble, daemon=True)
    t.start()
    try:
        proc = negdamp(
            "command", "exo1", "stop", "--connect", endpoint(port), "--timeout", "2", timeout=60
        )
    finally:
        stop.set()
        t.join(10)
        peer.close()
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "did not confirm within 2 s" in proc.stderr
    assert "status messages on its key did not decode or named another device" in proc.stderr

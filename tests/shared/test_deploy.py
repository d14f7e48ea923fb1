"""Deployment: systemd units (and, with the security configuration, TLS sessions)."""

from __future__ import annotations

import configparser
import datetime as dt
import json
import re
import shutil
import statistics
import subprocess
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from ground_station.recording.reader import load
from shared import keys, protocol
from shared.errors import NegdampError
from tests.conftest import negdamp
from tests.helpers.system import Observer, Proc, free_port, processes, wait_for, wait_listening

ROOT = Path(__file__).resolve().parents[2]
UNITS = ("negdamp-device.service", "negdamp-ground.service", "negdamp-router.service")


def _zenoh_file(path: Path) -> zenoh.Config:
    """A deployment's Zenoh file as a plain session in this test uses it, shared memory off as in
    negdamp's own sessions (exiting processes left segments behind in /dev/shm)."""
    cfg = zenoh.Config.from_file(str(path))
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    return cfg


def _unit(path: Path) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read(path)
    return cp


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
def test_systemd_units_install_and_verify_cleanly(tmp_path: Path) -> None:
    proc = subprocess.run(
        [str(ROOT / "deploy" / "systemd" / "install.sh"), str(ROOT), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stderr == ""  # systemd-analyze prints even the warnings it only ignores
    paths = [tmp_path / u for u in UNITS]
    verify = subprocess.run(
        ["systemd-analyze", "verify", *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert verify.returncode == 0, verify.stderr
    assert verify.stderr == "", verify.stderr
    dev = _unit(tmp_path / "negdamp-device.service")["Service"]
    assert dev["ExecStart"].startswith(f"{ROOT}/.venv/bin/negdamp device ")
    assert "--realtime auto" in dev["ExecStart"]
    assert "--cpu-latency auto" in dev["ExecStart"]
    assert "--mlock" in dev["ExecStart"]
    assert dev["KillSignal"] == "SIGINT"  # the device slews torque to zero on SIGINT
    assert dev["Restart"] == "on-failure"
    assert dev["LimitRTPRIO"] == "90"
    assert dev["LimitMEMLOCK"] == "infinity"
    assert dev["CPUAffinity"] == "1"
    env = [
        line
        for line in (tmp_path / "negdamp-device.service").read_text().splitlines()
        if line.startswith("Environment=")
    ]
    assert any("OMP_NUM_THREADS=1" in e and "OPENBLAS_NUM_THREADS=1" in e for e in env), env


def test_install_script_refuses_a_prefix_without_negdamp(tmp_path: Path) -> None:
    proc = subprocess.run(
        [str(ROOT / "deploy" / "systemd" / "install.sh"), str(tmp_path), str(tmp_path / "u")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2
    assert "not found" in proc.stderr


# --- the lab deployment: TLS with mutual authentication, passwords, access control ----------


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if shutil.which("openssl") is None:
        pytest.skip("needs openssl")
    tmp = tmp_path_factory.mktemp("lab")
    make = str(ROOT / "deploy" / "certs" / "make_certs.sh")
    for d in ("certs", "other"):  # the lab's CA, and a stranger's with the same names
        proc = subprocess.run(
            [
                make,
                str(tmp / d),
                "-r",
                "localhost",
                "-r",
                "127.0.0.1",
                "-s",
                "station-1",
                "-d",
                "exo1",
                "-d",
                "exo2",
            ],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert proc.returncode == 0, proc.stderr
    port = free_port()
    proc = negdamp(
        "deploy",
        "--out",
        str(tmp / "conf"),
        "--certs",
        str(tmp / "certs"),
        "--router",
        f"tls/127.0.0.1:{port}",
        "--listen",
        f"tls/127.0.0.1:{port}",
        "--station",
        "station-1",
        "--device",
        "exo1",
        "--device",
        "exo2",
    )
    assert proc.returncode == 0, proc.stderr
    return {"dir": tmp, "conf": tmp / "conf", "other": tmp / "other", "port": Path(str(port))}


def _variant(lab: dict[str, Path], base: str, name: str, **tls_or_auth: str) -> Path:
    """A copy of a generated client configuration with some TLS or password fields changed (or
    removed, given ``""``), retrying its router for 1 s only."""
    cfg = json.loads((lab["conf"] / base).read_text())
    cfg["connect"]["timeout_ms"] = 1000
    tls = cfg["transport"]["link"]["tls"]
    for k, v in tls_or_auth.items():
        target = cfg["transport"]["auth"]["usrpwd"] if k == "password" else tls
        if v:
            target[k] = v
        else:
            target.pop(k, None)
    out = lab["dir"] / name
    out.write_text(json.dumps(cfg))
    return out


@pytest.mark.slow
def test_tls_refuses_no_certificate_a_strangers_certificate_and_a_wrong_password(
    lab: dict[str, Path], tmp_path: Path
) -> None:
    conf, other = lab["conf"], lab["other"]
    with processes() as procs:
        procs.append(
            Proc(["router", "--zenoh-config", str(conf / "router.json5")], tmp_path / "r.log")
        )
        wait_listening(int(str(lab["port"])))
        # The real thing first: the generated station configuration connects.
        ok = zenoh.open(_zenoh_file(conf / "station-station-1.json5"))
        ok.close()
        cases = {
            "no certificate": _variant(
                lab,
                "station-station-1.json5",
                "nocert.json5",
                connect_private_key="",
                connect_certificate="",
                enable_mtls="",  # a client that does not even try mutual TLS
            ),
            "another CA's certificate": _variant(
                lab,
                "station-station-1.json5",
                "stranger.json5",
                connect_private_key=str(other / "station-1.key"),
                connect_certificate=str(other / "station-1.pem"),
            ),
            "a wrong password": _variant(
                lab, "station-station-1.json5", "badpw.json5", password="not-the-password"
            ),
        }
        for what, path in cases.items():
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                zenoh.open(_zenoh_file(path))
            # … and a negdamp process says so, without a traceback.
            proc = negdamp(
                "ground",
                "--zenoh-config",
                str(path),
                "--duration",
                "1",
                "--study-dir",
                str(tmp_path / "s"),
                "--rerun",
                "off",
                "--no-record",
            )
            assert proc.returncode == 2, (what, proc.stderr)
            assert "cannot open a Zenoh" in proc.stderr, (what, proc.stderr)
            assert "Traceback" not in proc.stderr
    # The router said why, in its own log, at its default level (deploy/README.md shows these).
    log = (tmp_path / "r.log").read_text()
    assert "peer sent no certificates" in log, log[-2000:]
    assert "invalid peer certificate" in log  # another CA's
    assert "Invalid password" in log, log[-2000:]
    assert "Common Name: station-1" in log  # the accepted connections, with their identity


@pytest.mark.slow
def test_only_the_ground_station_identity_can_command_a_device(
    lab: dict[str, Path], tmp_path: Path
) -> None:
    conf = lab["conf"]
    with processes() as procs:
        procs.append(
            Proc(["router", "--zenoh-config", str(conf / "router.json5")], tmp_path / "r.log")
        )
        wait_listening(int(str(lab["port"])))
        device = Proc(
            [
                "device",
                "--zenoh-config",
                str(conf / "device-exo1.json5"),
                "--duration",
                "60",
                "--summary",
                str(tmp_path / "device.json"),
            ],
            tmp_path / "device.log",
        )
        procs.append(device)
        # Watching the device as the ground station's identity (subscribing is allowed to all).
        obs = Observer(None, "exo1", config_file=str(conf / "station-station-1.json5"))
        rogue = zenoh.open(_zenoh_file(conf / "device-exo2.json5"))
        try:
            first = wait_for("the device's status", obs.last_status, 30.0)
            # Another authenticated identity (device exo2) sends well-formed β commands, newer
            # than anything: Zenoh's ACL drops them silently, so look at the device.
            pub = rogue.declare_publisher(keys.cmd_beta("exo1"))
            for i in range(20):
                pub.put(
                    protocol.BETA_COMMAND.encode(
                        protocol.BetaCommand(
                            seq=i + 1, t_mono_s=time.monotonic(), epoch=2**40, beta=2.4, trial=0
                        )
                    )
                )
            t_sent = time.monotonic()

            # Statuses come at 5 Hz: wait for ten made after the last rogue command.
            def ten_more() -> bool:
                obs.pump()
                return sum(t > t_sent + 0.1 for t, _ in obs.statuses) >= 10

            wait_for("ten statuses", ten_more, 20.0)
            after = [st for t, st in obs.statuses if t > t_sent + 0.1]
            assert all(st.commands_accepted == 0 for st in after), after[-1]
            assert all(st.commands_rejected == {} for st in after)  # never even received
            assert all(st.beta_applied == first.beta_applied for st in after)
            # The ground station's identity is obeyed.
            procs.append(
                Proc(
                    [
                        "ground",
                        "--zenoh-config",
                        str(conf / "station-station-1.json5"),
                        "--study-dir",
                        str(tmp_path / "s"),
                        "--rerun",
                        "off",
                        "--no-record",
                        "--quiet",
                    ],
                    tmp_path / "ground.log",
                )
            )

            def obeyed() -> protocol.Status | None:
                st = obs.last_status()
                return st if st is not None and st.commands_accepted >= 1 else None

            st = wait_for("a command from the station applied", obeyed, 30.0)
            assert 1.0 <= st.beta_target <= 2.5
            assert st.beta_cmd_seq >= 1
        finally:
            rogue.close()
            obs.close()


@pytest.mark.slow
def test_two_sites_linked_routers_carry_tuning_across(lab: dict[str, Path], tmp_path: Path) -> None:
    # Site A: the ground station's router; site B: the device's, linked to A over TLS.
    certs = lab["dir"] / "certs"
    pa, pb = free_port(), free_port()
    users = tmp_path / "users.txt"
    for site, port, extra in (
        ("a", pa, ["--accept-links"]),
        ("b", pb, ["--link-to", f"tls/127.0.0.1:{pa}"]),
    ):
        proc = negdamp(
            "deploy",
            "--out",
            str(tmp_path / site),
            "--certs",
            str(certs),
            "--users",
            str(users),
            "--router",
            f"tls/127.0.0.1:{port}",
            "--listen",
            f"tls/127.0.0.1:{port}",
            "--station",
            "station-1",
            "--device",
            "exo1",
            *extra,
        )
        assert proc.returncode == 0, proc.stderr
    with processes() as procs:
        for site, port in (("a", pa), ("b", pb)):
            procs.append(
                Proc(
                    ["router", "--zenoh-config", str(tmp_path / site / "router.json5")],
                    tmp_path / f"router-{site}.log",
                )
            )
            wait_listening(port)
        procs.append(
            Proc(
                [
                    "ground",
                    "--zenoh-config",
                    str(tmp_path / "a" / "station-station-1.json5"),
                    "--study-dir",
                    str(tmp_path / "s"),
                    "--rerun",
                    "off",
                    "--no-record",
                    "--quiet",
                    "--out",
                    str(tmp_path / "g"),
                ],
                tmp_path / "ground.log",
            )
        )
        device = Proc(
            [
                "device",
                "--zenoh-config",
                str(tmp_path / "b" / "device-exo1.json5"),
                "--duration",
                "20",
                "--summary",
                str(tmp_path / "device.json"),
            ],
            tmp_path / "device.log",
        )
        procs.append(device)
        wait_for("the device's end", lambda: not device.alive() or None, 90.0, 0.2)
    dev = json.loads((tmp_path / "device.json").read_text())
    assert dev["commands_accepted"] >= 3, device.output()
    windows = [
        json.loads(line) for line in (tmp_path / "g" / "windows.jsonl").read_text().splitlines()
    ]
    assert sum(w["state"] == "scored" for w in windows) >= 3


# --- the whole lab as deploy/README.md sets it up, and what it must hold against -------------


def _statuses_after(obs: Observer, t0: float, n: int = 10) -> list[protocol.Status]:
    """``n`` statuses made after ``t0`` (5 Hz: about n/5 s; the device's CLOCK_MONOTONIC, on
    this host the test's), waited for."""

    def enough() -> list[protocol.Status] | None:
        obs.pump()
        after = [st for _, st in obs.statuses if st.t_mono_s > t0]
        return after if len(after) >= n else None

    return wait_for(f"{n} statuses", enough, 20.0)


def _applied_at(obs: Observer, t_sent: float, state: protocol.DeviceState) -> float | None:
    """The monotonic time of the first tick after ``t_sent`` in ``state`` (same host: the
    device's CLOCK_MONOTONIC, mapped from each batch's stamp to its ticks)."""
    obs.pump()
    for _, b in obs.batches:
        offset = b.t_mono_s - b.t_s[-1]  # the batch is stamped right after its last tick
        for t, s in zip(b.t_s, b.state, strict=True):
            if t + offset >= t_sent and s == int(state):
                return t + offset
    return None


def _junk_counted(st: protocol.Status) -> int:
    """Rejections of the floods' junk so far: not a command (``schema``) or beyond the queue."""
    return st.commands_rejected.get("schema", 0) + st.commands_rejected.get("overflow", 0)


def _assisting_since(o: Observer, t0: float, states: tuple[str, ...] = ("assisting",)) -> bool:
    """Whether a status made after ``t0`` shows the device assisting (or in one of ``states``)."""
    o.pump()
    return any(st.state in states and st.t_mono_s > t0 for _, st in o.statuses)


def _stop_in_a_flood(o: Observer, flood: Observer, epoch: int, seq: int) -> float:
    """Send a stop (as ``o``'s session ``epoch``, mode seq ``seq``) between two halves of 10 000
    junk commands from ``flood``'s session, β and mode alternately; how long after it was sent
    the device was stopping (or already idle: torque zero within a tick)."""
    stop_pub = o.session.declare_publisher(
        keys.cmd_mode("exo1"), priority=zenoh.Priority.REAL_TIME, express=True
    )
    junk_beta = flood.publisher(keys.cmd_beta("exo1"))
    junk_mode = flood.publisher(keys.cmd_mode("exo1"))
    try:
        for i in range(5000):
            (junk_beta if i % 2 else junk_mode).put(b'{"v":1,"junk":%d}' % i)
        t_stop = time.monotonic()
        stop_pub.put(
            protocol.MODE_COMMAND.encode(
                protocol.ModeCommand(seq=seq, t_mono_s=1.0, epoch=epoch, mode=protocol.Mode.STOP)
            )
        )
        for i in range(5000):
            (junk_beta if i % 2 else junk_mode).put(b'{"v":1,"junk":%d}' % i)
        applied = wait_for(
            "the stop applied",
            lambda: (
                _applied_at(o, t_stop, protocol.DeviceState.STOPPING)
                or _applied_at(o, t_stop, protocol.DeviceState.IDLE)
            ),
            20.0,
        )
    finally:
        for pub in (stop_pub, junk_beta, junk_mode):
            pub.undeclare()
    return applied - t_stop


def _router_identity(lab: dict[str, Path], name: str, password: str) -> Path:
    """A client configuration with the router's certificate and key and ``name``/``password``."""
    certs = lab["dir"] / "certs"
    return _variant(
        lab,
        "device-exo1.json5",
        f"as-router-{name}.json5",
        connect_certificate=str(certs / "router.pem"),
        connect_private_key=str(certs / "router.key"),
        password=password,
    )


@pytest.mark.slow
def test_the_lab_keeps_its_safety_and_recovery_promises(
    lab: dict[str, Path], tmp_path: Path
) -> None:
    """Router on TLS with mTLS, passwords and access control; one station and two devices as
    separate processes started as deploy/README.md says (ids from their configuration files)."""
    conf, port = lab["conf"], int(str(lab["port"]))
    station_file = str(conf / "station-station-1.json5")
    router_args = ["router", "--zenoh-config", str(conf / "router.json5")]
    users = dict(
        line.split(":", 1) for line in (conf / "users.txt").read_text().splitlines() if line
    )
    with processes() as procs:
        procs.append(Proc(router_args, tmp_path / "router.log"))
        wait_listening(port)
        station = Proc(
            ["ground", "--zenoh-config", station_file, "--study-dir", str(tmp_path / "s"),
             "--rerun", "off", "--quiet", "--out", str(tmp_path / "g")],
            tmp_path / "ground.log",
        )  # fmt: skip
        procs.append(station)
        for dev in ("exo1", "exo2"):
            procs.append(
                Proc(
                    [
                        "device",
                        "--zenoh-config",
                        str(conf / f"device-{dev}.json5"),
                        "--duration",
                        "150",
                    ],
                    tmp_path / f"{dev}.log",
                )
            )
        obs = {d: Observer(None, d, config_file=station_file) for d in ("exo1", "exo2")}
        try:
            # The station's token reaches both devices (its id comes from its file), and its
            # commands are applied.
            for d, o in obs.items():
                st = wait_for(
                    f"{d} assisted by the station",
                    lambda o=o: (
                        (s := o.last_status()) and s.station_alive and s.commands_accepted and s
                    ),
                    60.0,
                )
                assert st.link_ok, st
                assert len(st.station_epochs) == 1, st

            # The router restarts: 3 s without it. Nothing is lost (checked in the recording).
            procs[0].kill9()
            procs[0].stop()  # closes its log
            t_down = time.monotonic()
            while time.monotonic() - t_down < 3.0:  # the outage itself
                time.sleep(0.1)
            procs[0] = Proc(router_args, tmp_path / "router2.log")
            wait_listening(port)
            before = obs["exo1"].last_status()
            assert before is not None
            wait_for(
                "tuning after the router's restart",
                lambda: (
                    (s := obs["exo1"].last_status())
                    and s.commands_accepted > before.commands_accepted + 1
                ),
                60.0,
            )

            # An operator's mode command, captured on the wire, then replayed: no effect.
            wire = obs["exo1"].session.declare_subscriber(
                keys.cmd_mode("exo1"), zenoh.handlers.RingChannel(100)
            )
            for mode in ("fixed", "adaptive"):
                proc = negdamp("command", "exo1", mode, "--zenoh-config", station_file, timeout=60)
                assert proc.returncode == 0, proc.stderr
            captured = [s.payload.to_bytes() for s in iter(wire.try_recv, None)]
            fixed = [p for p in captured if b'"fixed"' in p]
            assert fixed, captured
            replay = obs["exo1"].publisher(keys.cmd_mode("exo1"))
            t0 = time.monotonic()
            replay.put(fixed[0])
            # A far-future epoch and seq in a β command, as the station's identity.
            beta_pub = obs["exo1"].publisher(keys.cmd_beta("exo1"))
            top = 2**63 - 1
            beta_pub.put(
                protocol.BETA_COMMAND.encode(
                    protocol.BetaCommand(seq=top, t_mono_s=1.0, epoch=top, beta=2.5, trial=0)
                )
            )
            after = _statuses_after(obs["exo1"], t0)
            assert all(st.mode == "adaptive" for st in after), [
                (s.mode, s.state, s.commands_accepted, s.commands_rejected) for s in after
            ]
            assert after[-1].commands_rejected.get("stale", 0) >= 2, after[-1]
            # … and the station is not locked out: its next commands are still applied.
            n = after[-1].commands_accepted
            wait_for(
                "the station's commands after the attacks",
                lambda: (s := obs["exo1"].last_status()) and s.commands_accepted >= n + 2,
                30.0,
            )

            # The router's identity, with a device's password or its own, commands nothing.
            base = obs["exo1"].last_status()
            assert base is not None
            for name, pw in (("exo1", users["exo1"]), ("router", users["router"])):
                cfg = _router_identity(lab, name, pw)
                try:
                    rogue = zenoh.open(_zenoh_file(cfg))
                except zenoh.ZError:
                    continue  # refused at connect: nothing to command with
                try:
                    epoch = 42
                    token = rogue.liveliness().declare_token(keys.station_alive(name, epoch))
                    for i in range(20):
                        mode = protocol.ModeCommand(
                            seq=i + 1, t_mono_s=1.0, epoch=epoch, mode=protocol.Mode.TRANSPARENT
                        )
                        beta = protocol.BetaCommand(seq=i + 1, t_mono_s=1.0, epoch=epoch, beta=2.5)
                        rogue.put(keys.cmd_mode("exo1"), protocol.MODE_COMMAND.encode(mode))
                        rogue.put(keys.cmd_beta("exo1"), protocol.BETA_COMMAND.encode(beta))
                    after = _statuses_after(obs["exo1"], time.monotonic())
                    assert all(st.state == "assisting" for st in after), after[-1]
                    assert all(epoch not in st.station_epochs for st in after)
                    assert after[-1].commands_rejected == base.commands_rejected
                    token.undeclare()
                finally:
                    rogue.close()

            # A stop in a flood of 10 000 junk commands. From another session (a hostile peer of
            # the unauthenticated demo; in the lab only station identities may put commands) it
            # is applied within 20 ms: the median of three floods, as one flood on this loaded
            # 2-core host measures the scheduler as much as negdamp (one in ~15 took 22 ms), and
            # none later than 100 ms. From the stop's own session (a station gone wrong) the junk
            # is ahead of it in the one TLS stream to the router, which forwards it in order, so
            # it waits for them: 4–60 ms on this host, asserted ≤ 100 ms (docs/reliability.md, a
            # stop in a flood).
            o = obs["exo1"]
            epoch = time.time_ns() // 1000
            token = o.station_session(epoch, "station-1")
            seq = 0
            other: list[float] = []
            for flood in (o, obs["exo2"], obs["exo2"], obs["exo2"]):
                before = o.last_status()
                assert before is not None
                seq += 1
                late = _stop_in_a_flood(o, flood, epoch, seq)
                what = "its own session" if flood is o else "another session"
                print(f"lab: stop applied {1e3 * late:.1f} ms after it was sent, flood from {what}")
                after = _statuses_after(o, time.monotonic() + 1.0, 1)[-1]
                print(
                    f"lab: through the flood: +{after.loop.late_ticks - before.loop.late_ticks}"
                    f" late ticks, +{after.loop.missed_deadlines - before.loop.missed_deadlines}"
                    f" missed deadlines, rejected {after.commands_rejected}"
                )
                assert late <= 0.100, f"stop applied {1e3 * late:.1f} ms late, flood from {what}"
                if flood is not o:
                    other.append(late)
                # Every junk command was counted: rejected as not a command, or overflow. The
                # running station's own β commands of those seconds (one per window) may find
                # the queue full too and count as overflow: at most a few more.
                assert 10_000 <= _junk_counted(after) - _junk_counted(before) <= 10_005, after
                t_cmd = time.monotonic()
                seq += 1
                # As the stop was sent: blocking, never dropped by congestion after the flood.
                o.session.put(
                    keys.cmd_mode("exo1"),
                    protocol.MODE_COMMAND.encode(
                        protocol.ModeCommand(
                            seq=seq, t_mono_s=1.0, epoch=epoch, mode=protocol.Mode.ADAPTIVE
                        )
                    ),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.REAL_TIME,
                )
                wait_for("exo1 assisting again", partial(_assisting_since, o, t_cmd), 20.0)
            median = statistics.median(other)
            each = ", ".join(f"{1e3 * x:.1f}" for x in other)
            print(f"lab: from another session, median {1e3 * median:.1f} ms of {each}")
            assert median <= 0.020, f"stop applied a median {1e3 * median:.1f} ms late: {each}"
            token.undeclare()
            # … and the station's own commands are still applied after the floods.
            t_cmd = time.monotonic()
            proc = negdamp("command", "exo1", "stop", "--zenoh-config", station_file, timeout=60)
            assert proc.returncode == 0, proc.stderr
            stopped = partial(_assisting_since, o, t_cmd, ("stopping", "idle"))
            wait_for("exo1 stopped by the station", stopped, 20.0)
            t_cmd = time.monotonic()
            proc = negdamp(
                "command", "exo1", "adaptive", "--zenoh-config", station_file, timeout=60
            )
            assert proc.returncode == 0, proc.stderr
            wait_for("exo1 assisting again", partial(_assisting_since, o, t_cmd), 20.0)

            # The station dies: exo2 (adaptive, assisted) falls back within 1.5 s.
            station.kill9()
            t_kill = time.monotonic()

            def fallen_back() -> protocol.Status | None:
                obs["exo2"].pump()
                late = [s for _, s in obs["exo2"].statuses if s.t_mono_s > t_kill and not s.link_ok]
                return late[0] if late else None

            st = wait_for("exo2's fallback", fallen_back, 10.0)
            assert st.t_mono_s - t_kill <= 1.5, st.t_mono_s - t_kill
            assert st.fallback == "hold_then_min"
        finally:
            for o in obs.values():
                o.close()
    # Every telemetry sample from the station's first to its last, across the router's restart.
    recs = load(tmp_path / "g" / "recording.mcap")
    for dev in ("exo1", "exo2"):
        ticks = np.unique(recs[dev].arrays["tick"])
        assert ticks.size == ticks[-1] - ticks[0] + 1, (dev, ticks.size, ticks[0], ticks[-1])
        assert ticks.size > 10 * 500  # the whole run, router restart included


def test_a_process_started_with_an_id_its_configuration_does_not_carry_refuses(
    lab: dict[str, Path], tmp_path: Path
) -> None:
    conf = lab["conf"]
    cases = [
        ("ground", "--station-id", "ground", "station-station-1.json5", "station-1"),
        ("device", "--device-id", "exo2", "device-exo1.json5", "exo1"),
    ]
    for cmd, flag, wrong, file, right in cases:
        proc = negdamp(
            cmd, "--zenoh-config", str(conf / file), flag, wrong, "--duration", "1",
            *(["--study-dir", str(tmp_path / "s"), "--rerun", "off"] if cmd == "ground" else []),
        )  # fmt: skip
        assert proc.returncode == 2, (cmd, proc.stderr)
        assert f"{wrong!r} is not the identity" in proc.stderr, proc.stderr
        assert repr(right) in proc.stderr
        assert "Traceback" not in proc.stderr
    proc = negdamp("device", "--zenoh-config", str(conf / "device-exo1.json5"), "--count", "2")
    assert proc.returncode == 2
    assert "one device's identity" in proc.stderr


# --- deploy reads the certificates before it writes configurations around them ----------------


def _encrypt_key(certs: Path) -> None:
    key, plain = certs / "exo1.key", certs / "exo1.plain.key"
    key.rename(plain)
    subprocess.run(
        ["openssl", "pkey", "-in", str(plain), "-aes256", "-passout", "pass:x", "-out", str(key)],
        check=True,
        capture_output=True,
        timeout=30,
    )


def _copy_identity(src: Path, dst: Path, name: str, as_name: str) -> None:
    for ext in (".pem", ".key"):
        shutil.copy(src / f"{name}{ext}", dst / f"{as_name}{ext}")


# flaw: (what is done to a copy of the lab's certificates, the --router host, the message)
CERT_FLAWS = {
    "router_not_named": (lambda c, o: None, "ground.lab", "router.pem: its subjectAltName names "
                         "DNS:localhost, IP:127.0.0.1, not 'ground.lab'"),
    "renamed_copy": (lambda c, o: _copy_identity(c, c, "exo1", "exo2"), "127.0.0.1",
                     "exo2.pem: common name 'exo1', not 'exo2'"),
    "strangers_ca": (lambda c, o: _copy_identity(o, c, "exo1", "exo1"), "127.0.0.1",
                     "exo1.pem: not signed by this lab's CA"),
    "wrong_key": (lambda c, o: shutil.copy(c / "exo2.key", c / "exo1.key"), "127.0.0.1",
                  "exo1.key: not the key of"),
    "not_pem": (lambda c, o: (c / "station-1.pem").write_text("junk\n"), "127.0.0.1",
                "station-1.pem: not a PEM certificate"),
    "encrypted_key": (lambda c, o: _encrypt_key(c), "127.0.0.1", "exo1.key: encrypted"),
}  # fmt: skip


@pytest.mark.parametrize("flaw", sorted(CERT_FLAWS))
def test_deploy_refuses_certificates_the_handshakes_or_the_rules_would(
    lab: dict[str, Path], tmp_path: Path, flaw: str
) -> None:
    """Each of these was written around without a word: a router certificate that does not name
    the host the clients dial, a device's certificate copied under another device's name (the
    rules key on the common name: its device could publish nothing), another lab's certificate,
    a key that is not the certificate's, an encrypted key. Each was found only at the first
    connection, as a TLS error or a silent denial. Now deploy names the file."""
    from shared.ops.certs import check_certificates  # noqa: PLC0415

    certs = tmp_path / "certs"
    shutil.copytree(lab["dir"] / "certs", certs)
    spoil, host, needle = CERT_FLAWS[flaw]
    spoil(certs, lab["other"])
    with pytest.raises(NegdampError, match=re.escape(needle)):
        check_certificates(certs, host, ["station-1", "exo1", "exo2"])


def test_deploy_with_a_certificate_it_refuses_writes_nothing(
    lab: dict[str, Path], tmp_path: Path
) -> None:
    certs = tmp_path / "certs"
    shutil.copytree(lab["dir"] / "certs", certs)
    _copy_identity(certs, certs, "exo1", "exo2")
    out = tmp_path / "conf"
    proc = negdamp("deploy", "--out", str(out), "--certs", str(certs), "--router",
                   "tls/127.0.0.1:7447", "--station", "station-1", "--device", "exo1",
                   "--device", "exo2")  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "exo2.pem: common name 'exo1', not 'exo2'" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_deploy_refuses_a_certificate_out_of_date_and_warns_before_it_ends(
    lab: dict[str, Path],
) -> None:
    from cryptography import x509  # noqa: PLC0415

    from shared.ops.certs import EXPIRY_WARNING_DAYS, check_certificates  # noqa: PLC0415

    certs = lab["dir"] / "certs"
    names = ["station-1", "exo1", "exo2"]
    assert check_certificates(certs, "127.0.0.1", names) == []
    end = x509.load_pem_x509_certificate((certs / "exo1.pem").read_bytes()).not_valid_after_utc
    # make_certs.sh gives the CA and every certificate the same days. The CA is a trust anchor,
    # whose dates TLS does not check: a warning; the router's, read next, is refused.
    with pytest.raises(NegdampError, match=r"router\.pem: expired on"):
        check_certificates(certs, "localhost", names, now=end + dt.timedelta(minutes=1))
    with pytest.raises(NegdampError, match=r"router\.pem: not valid before"):
        check_certificates(certs, "localhost", names, now=dt.datetime(2000, 1, 1, tzinfo=dt.UTC))
    soon = check_certificates(certs, "localhost", names, now=end - dt.timedelta(days=10))
    assert len(soon) == 5  # the CA, the router and the three identities
    assert all(re.search(r" expires in (9|10) days, on \d{4}-\d\d-\d\d$", w) for w in soon), soon
    assert any("exo1.pem expires" in w for w in soon)
    assert EXPIRY_WARNING_DAYS > 10


def test_the_router_host_is_matched_as_tls_verification_matches_it() -> None:
    import ipaddress  # noqa: PLC0415

    from cryptography import x509  # noqa: PLC0415

    from shared.ops.certs import host_matches  # noqa: PLC0415

    ips = [x509.IPAddress(ipaddress.ip_address(a)) for a in ("10.0.0.5", "::1")]
    san = x509.SubjectAlternativeName([x509.DNSName("*.lab.example"), x509.DNSName("Ground"), *ips])
    assert host_matches("ground.lab.example", san)
    assert host_matches("ground", san)
    assert host_matches("GROUND.", san)
    assert host_matches("10.0.0.5", san)
    assert host_matches("[::1]", san)
    assert not host_matches("a.b.lab.example", san)  # a wildcard covers one label
    assert not host_matches("lab.example", san)
    assert not host_matches("10.0.0.6", san)
    assert not host_matches("ground2", san)


def _issue(
    name: str, signer: tuple[Any, Any] | None = None, san: list[Any] | None = None
) -> tuple[Any, Any]:
    """A certificate and its key: a CA (no ``san``; self-signed without a ``signer``) or a leaf
    with the subjectAltName ``san``, signed by ``signer`` (certificate, key)."""
    from cryptography import x509  # noqa: PLC0415
    from cryptography.hazmat.primitives import hashes  # noqa: PLC0415
    from cryptography.hazmat.primitives.asymmetric import ec  # noqa: PLC0415
    from cryptography.x509.oid import NameOID  # noqa: PLC0415

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    issuer_cert, issuer_key = signer if signer else (None, key)
    now = dt.datetime.now(dt.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer_cert.subject if issuer_cert else subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(days=1))
        .not_valid_after(now + dt.timedelta(days=400 if san is None else 300))
        .add_extension(x509.BasicConstraints(ca=san is None, path_length=None), critical=True)
    )
    if san is not None:
        builder = builder.add_extension(x509.SubjectAlternativeName(san), critical=False)
    return builder.sign(issuer_key, hashes.SHA256()), key


def _pem(*certs: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization  # noqa: PLC0415

    return b"".join(c.public_bytes(serialization.Encoding.PEM) for c in certs)


def _key_pem(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization  # noqa: PLC0415

    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def test_deploy_accepts_what_tls_accepts_an_intermediate_ca_a_ca_bundle_any_router_name(
    lab: dict[str, Path], tmp_path: Path
) -> None:
    """A university's PKI (leaves signed by an issuing CA, each file the leaf and then that CA),
    a ca.pem of a new and an old CA while the lab changes CAs, and, on a single site, a router
    certificate whose common name is its host: rustls accepts all three, so deploy must."""
    import ipaddress  # noqa: PLC0415

    from cryptography import x509  # noqa: PLC0415

    from shared.ops.certs import check_certificates  # noqa: PLC0415

    names = ["station-1", "exo1"]
    root = _issue("university root CA")
    issuing = _issue("university issuing CA", root)
    chained = tmp_path / "chained"
    chained.mkdir()
    (chained / "ca.pem").write_bytes(_pem(root[0]))
    for name, cn in (("router", "ground.lab"), ("station-1", "station-1"), ("exo1", "exo1")):
        san = [x509.DNSName("ground.lab"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
        cert, key = _issue(cn, issuing, san)
        (chained / f"{name}.pem").write_bytes(_pem(cert, issuing[0]))
        (chained / f"{name}.key").write_bytes(_key_pem(key))
    assert check_certificates(chained, "ground.lab", names) == []
    # Where routers link, the router's common name is what the rules trust: then it must be so.
    with pytest.raises(NegdampError, match=r"router\.pem: common name 'ground\.lab', not 'router'"):
        check_certificates(chained, "ground.lab", names, router_links=True)
    # Without the issuing CA in the leaf's file, nothing links it to the root.
    (chained / "exo1.pem").write_bytes((chained / "exo1.pem").read_bytes().split(b"-----END")[0]
                                       + b"-----END CERTIFICATE-----\n")  # fmt: skip
    with pytest.raises(NegdampError, match=r"exo1\.pem: not signed by this lab's CA"):
        check_certificates(chained, "ground.lab", names)

    bundle = tmp_path / "bundle"
    shutil.copytree(lab["dir"] / "certs", bundle)
    (bundle / "ca.pem").write_bytes(
        _pem(_issue("negdamp lab CA 2027")[0]) + (bundle / "ca.pem").read_bytes()
    )
    assert check_certificates(bundle, "127.0.0.1", names) == []
    # A --link-to host the router's certificate does not name is a warning, not a refusal (the
    # other site's router may present a certificate of its own).
    warned = check_certificates(bundle, "127.0.0.1", names, link_hosts=("site-b.lab",))
    assert len(warned) == 1
    assert "does not name 'site-b.lab' (--link-to)" in warned[0]


def test_deploy_without_cryptography_says_it_did_not_check_and_writes(
    lab: dict[str, Path], tmp_path: Path
) -> None:
    """A device-only install has no cryptography: deploy still writes the configurations, and
    says the certificates were not checked (any other failed import is not hidden so)."""
    out = tmp_path / "conf"
    code = (
        "import sys; sys.modules['cryptography'] = None; from shared.cli import main; "
        f"sys.exit(main(['deploy', '--out', {str(out)!r}, '--certs', "
        f"{str(lab['dir'] / 'certs')!r}, '--router', 'tls/127.0.0.1:7447', "
        "'--station', 'station-1', '--device', 'exo1']))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT,
        check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "warning: certificates not checked: install negdamp's ground extras" in proc.stderr
    assert (out / "device-exo1.json5").is_file()
    # A cryptography that is there but broken (here: without its x509 module) is not taken for
    # a missing one: the import error goes on up, and nothing is written.
    broken = code.replace(
        "sys.modules['cryptography'] = None",
        "import types; sys.modules['cryptography'] = types.ModuleType('cryptography')",
    ).replace(str(out), str(tmp_path / "conf2"))
    proc = subprocess.run(
        [sys.executable, "-c", broken], capture_output=True, text=True, timeout=120, cwd=ROOT,
        check=False,
    )  # fmt: skip
    assert proc.returncode != 0
    assert "ImportError" in proc.stderr
    assert "certificates not checked" not in proc.stderr
    assert not (tmp_path / "conf2").exists()

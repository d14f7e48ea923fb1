"""A poor link for a whole session: added delay and packet loss (as TCP shows it: stalls).

The device and the ground station run as processes; the station reaches the device only through
the proxy (:mod:`tests.helpers.proxy`), degraded from before the station connects to the end. What
must hold on a slow, lossy Wi-Fi: every telemetry sample is recorded once and in order, the
device's loop does not notice, tuning goes on, and β's round trip grows by the link's delay (and
its stalls) but no more.

Both processes run with Zenoh's shared memory off (``NO_SHM``). On one host Zenoh passes any
payload over 3 KB — every telemetry batch with its ground truth — through shared memory and sends
only a 60-byte reference over TCP: the proxy would delay the references, not the bytes, and a
reference still in the proxy when the device exits points to memory that is gone (the last
``delay`` of telemetry is lost, a loopback artefact). Between a device and a station on two
hosts, as over the paper's Wi-Fi, every byte crosses the link: so it does here.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh
from mcap.reader import make_reader

from shared import protocol
from shared.config import DeviceConfig
from shared.protocol import DeviceFlag
from tests.helpers.proxy import NO_SHM, TO_CLIENT, TO_TARGET, Impairment, Proxy
from tests.helpers.system import (
    Proc,
    endpoint,
    free_port,
    helper_process,
    processes,
    wait_for,
    wait_listening,
    windows,
)

pytestmark = pytest.mark.slow

STATION_SHARE_MS = 250.0
"""β's round trip without the link's delays: tests/system/test_system.py bounds it (window end →
tell/ask → publish → applied → seen in the telemetry) to 100 ms on a clean link; × 2.5 for a
machine busy with other suites (see the round-trip assertion)."""
LATE_S = 0.5
"""The station's threshold (ground_station.station.core.LATE_S, not imported: the station is the
system under test): telemetry later than this is counted late (held up); over
ground_station.station.core.OUTAGE_LATENESS_S (2 s) it is an outage's and fails its window."""


@dataclass(frozen=True)
class Link:
    delay_s: float
    jitter_s: float
    loss: float
    tune_s: float
    """How long, at least, the station tunes through the link after its first window; then the
    device is stopped, once ``min_windows`` and ``min_scored`` are reached (the station's start
    takes 3 s on a quiet machine, up to 10 s on a busy one: a fixed --duration would leave a busy
    machine fewer windows)."""
    min_windows: int
    """Windows closed (scored or failed): one per 2.6–3.5 s of tuning, the first included."""
    min_scored: int


CASES = [
    # Measured with 16 s of tuning (quiet machine): 7–8 windows, 6–7 scored, the last failed by
    # the device's stop; no late batch; wall 22–23 s. 10 s: ~500 chunks each way, ~10 stalled.
    pytest.param(Link(0.020, 0.005, 0.02, 10.0, min_windows=4, min_scored=3), id="20ms-2pct"),
    # Measured with 22 s: 8 windows, 7 scored, the last failed by the device's stop; stalls
    # chain (half the chunks toward the station are held over 0.4 s, the longest 1.3 s: 307 late
    # batches) but stay under the station's 2 s outage threshold, and the samples are all there;
    # wall 30 s. (With a 0.5 s threshold, 3 of 11 were scored, the rest failed "telemetry
    # outage".) 14 s: ~5 windows, ~70 stalls toward the station.
    pytest.param(Link(0.100, 0.010, 0.10, 14.0, min_windows=4, min_scored=4), id="100ms-10pct"),
]


@dataclass
class Recording:
    ticks: list[int]
    """Telemetry ticks in recorded order."""
    fallback_samples: int
    lost_samples: int
    """Samples flagged fallback / link lost after the device's first β command (before it, no
    station has spoken yet)."""
    statuses: list[protocol.Status]
    events: list[protocol.Event]


def _read(path: Path) -> Recording:
    rec = Recording([], 0, 0, [], [])
    mask_fb, mask_lost = int(DeviceFlag.FALLBACK), int(DeviceFlag.LINK_LOST)
    with path.open("rb") as f:
        for _, ch, msg in make_reader(f, validate_crcs=True).iter_messages(
            topics=["negdamp/exo1/telemetry", "negdamp/exo1/status", "negdamp/exo1/events"]
        ):
            if ch.topic.endswith("/status"):
                rec.statuses.append(protocol.STATUS.decode(msg.data))
                continue
            if ch.topic.endswith("/events"):
                rec.events.append(protocol.EVENT.decode(msg.data))
                continue
            b = protocol.TELEMETRY.decode(msg.data)
            rec.ticks.extend(range(b.tick0, b.tick0 + len(b)))
            for flags, seq in zip(b.flags, b.beta_cmd_seq, strict=True):
                if seq > 0:
                    rec.fallback_samples += bool(flags & mask_fb)
                    rec.lost_samples += bool(flags & mask_lost)
    return rec


def _loop_while_linked(statuses: list[protocol.Status]) -> dict[str, float]:
    """The device's loop from the first status under a station's command to the last: the span
    the degraded link was in use (a hiccup while the station was still starting is not the
    link's doing)."""
    linked = [s for s in statuses if s.beta_cmd_seq > 0]
    a, b = linked[0], linked[-1]
    ticks = b.loop.ticks - a.loop.ticks
    return {
        "span_s": round(b.t_mono_s - a.t_mono_s, 2),
        "rate_hz": round(ticks / (b.t_mono_s - a.t_mono_s), 2),
        "late_fraction": (b.loop.late_ticks - a.loop.late_ticks) / ticks,
        "missed_deadlines": b.loop.missed_deadlines - a.loop.missed_deadlines,
        "t0": a.t_mono_s,
    }


def _closed(tmp: Path, link: Link) -> bool:
    """Whether the station has closed ``link.min_windows`` windows, ``link.min_scored`` scored;
    the one still open when the device stops is failed by it, so these are all before it."""
    ws = windows(tmp / "g" / "windows.jsonl")
    scored = sum(w["state"] == "scored" for w in ws)
    return len(ws) >= link.min_windows and scored >= link.min_scored


def _echo_server() -> tuple[socket.socket, threading.Thread]:
    srv = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        with contextlib.suppress(OSError):
            conn, _ = srv.accept()
            with conn:
                while data := conn.recv(65536):
                    conn.sendall(data)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return srv, t


def _round_trips(port: int, n: int) -> list[float]:
    """``n`` sequential 8-byte echoes through the proxy: each one chunk each way."""
    rtts = []
    with socket.create_connection(("127.0.0.1", port), timeout=10) as c:
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for i in range(n):
            t, msg, got = time.monotonic(), f"{i:08d}".encode(), b""
            c.sendall(msg)
            while len(got) < len(msg):
                got += c.recv(64)
            assert got == msg  # every byte, in order
            rtts.append(time.monotonic() - t)
    return rtts


def test_the_proxy_delays_stalls_reproducibly_and_cleans_up() -> None:
    before = set(threading.enumerate())
    runs = []
    for _ in range(2):
        srv, server_thread = _echo_server()
        proxy = Proxy(free_port(), srv.getsockname()[1], seed=3)
        proxy.impair(0.005, 0.002, 0.1, rto_s=0.03)
        try:
            rtts = _round_trips(proxy.listen_port, 60)
        finally:
            proxy.close()
            srv.close()
        server_thread.join(5.0)
        runs.append((rtts, proxy.stats()))
    # No thread outlives close().
    assert set(threading.enumerate()) <= before
    (rtts, st), (_, st2) = runs
    # Each way ≥ delay − jitter; a stall adds its RTO (30 ms) or, its retransmission lost, 90 ms.
    assert min(rtts) >= 2 * (0.005 - 0.002)
    assert sorted(rtts)[len(rtts) // 2] < 0.030  # the median round trip is not stalled
    for d in (TO_TARGET, TO_CLIENT):
        assert st[d]["chunks"] == 60, st
        assert 2 <= st[d]["stalls"] <= 15, st  # 10 % of 60, seeded
        assert st[d]["hold_ms_max"] <= (0.007 + 7 * 0.03) * 1e3 + 1, st
        assert st[d]["delivered"] == st[d]["bytes"] == 480
    stalled = sum(r > 0.03 for r in rtts)
    assert stalled >= max(st[TO_TARGET]["stalls"], st[TO_CLIENT]["stalls"])
    # One chunk at a time: the same seed draws the same losses on the same chunks.
    assert {d: st[d]["stalls"] for d in st} == {d: st2[d]["stalls"] for d in st2}


def test_a_cut_drops_what_the_proxy_holds_and_a_restore_serves_again() -> None:
    srv, server_thread = _echo_server()
    proxy = Proxy(free_port(), srv.getsockname()[1])
    try:
        proxy.impair(0.5)
        with socket.create_connection(("127.0.0.1", proxy.listen_port), timeout=5) as c:
            c.sendall(b"held")
            wait_for("the chunk held", lambda: proxy.held_bytes() == 4 or None, 2.0)
            proxy.cut()
            assert proxy.held_bytes() == 0
            with contextlib.suppress(ConnectionResetError):
                assert c.recv(64) == b""  # reset, never the held bytes
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", proxy.listen_port), timeout=1).close()
        proxy.restore()
        proxy.impair()
        srv.close()
        server_thread.join(5.0)
        srv, server_thread = _echo_server()
        proxy.target_port = srv.getsockname()[1]
        assert len(_round_trips(proxy.listen_port, 3)) == 3
    finally:
        proxy.close()
        srv.close()
    server_thread.join(5.0)
    assert proxy.cuts == 2  # the one above and close()'s


@pytest.mark.parametrize("link", CASES)
def test_a_slow_lossy_link_loses_nothing_and_tuning_goes_on(tmp_path: Path, link: Link) -> None:
    imp = Impairment(link.delay_s, link.jitter_s, link.loss)
    # The device's watchdog: the station's liveliness token (it goes when Zenoh's lease expires
    # without a word on the link) or no β command for command_timeout_s. The longest stall the
    # proxy can draw (7 RTO: three losses in a row) must be well under both, or falling back
    # would be the right answer.
    lease_s = json.loads(zenoh.Config().get_json("transport/link/tx/lease")) / 1e3
    watchdog_s = min(lease_s, DeviceConfig().command_timeout_s)
    assert imp.max_hold_s < watchdog_s / 3, (imp.max_hold_s, watchdog_s)

    zenoh_config = tmp_path / "zenoh.json5"
    zenoh_config.write_text(NO_SHM)
    dev_port, proxy_port = free_port(), free_port()
    proxy = Proxy(proxy_port, dev_port, seed=7)
    proxy.impair(link.delay_s, link.jitter_s, link.loss)
    t0 = time.monotonic()
    try:
        with processes() as procs, contextlib.ExitStack() as stack:
            device = Proc(
                ["device", "--listen", endpoint(dev_port), "--zenoh-config", str(zenoh_config),
                 "--duration", "120", "--summary", str(tmp_path / "device.json")],
                tmp_path / "device.log",
            )  # fmt: skip
            procs.append(device)
            wait_listening(dev_port)
            floor_args = ["--out", str(tmp_path / "floor.json"), "--max-seconds", "240"]
            floor = stack.enter_context(
                helper_process("floor_loop", floor_args, tmp_path / "floor.log")
            )
            ground = Proc(
                ["ground", "--connect", endpoint(proxy_port), "--zenoh-config", str(zenoh_config),
                 "--out", str(tmp_path / "g"), "--study-dir", str(tmp_path / "s"), "--rerun", "off",
                 "--status-every", "0.2"],
                tmp_path / "ground.log",
            )  # fmt: skip
            procs.append(ground)
            wait_for("a first window", lambda: windows(tmp_path / "g" / "windows.jsonl"), 60.0)
            time.sleep(link.tune_s)  # the session's length through the poor link is the test
            wait_for(
                f"{link.min_windows} windows, {link.min_scored} scored",
                lambda: _closed(tmp_path, link) or None,
                30.0,
                0.2,
            )
            assert device.stop() == 0, device.output()
            stopped_at = len(ground.output())
            floor.terminate()
            assert floor.wait(10) == 0
            # Its last batches may still be held in the proxy (a stall): the station's link ends
            # only once they are delivered (the stream's end follows its data). The station marks
            # the device lost when that end reaches it, after everything ahead of it was taken in.
            wait_for("the proxy to deliver all", lambda: proxy.held_bytes() == 0 or None, 10.0)
            wait_for(
                "the station to see the device gone",
                lambda: "LOST" in ground.output()[stopped_at:] or None,
                lease_s + 10.0,
                0.1,
            )
            assert ground.stop() == 0, ground.output()
    finally:
        proxy.close()
    wall_s = time.monotonic() - t0
    link_stats = proxy.stats()
    dev = json.loads((tmp_path / "device.json").read_text())
    g = json.loads((tmp_path / "g" / "station_summary.json").read_text())
    d = g["devices"]["exo1"]
    ws = windows(tmp_path / "g" / "windows.jsonl")
    scored = [w for w in ws if w["state"] == "scored"]
    failed: dict[str, int] = {}
    for w in ws:
        if w["state"] == "failed":
            failed[str(w["reason"])] = failed.get(str(w["reason"]), 0) + 1
    rec = _read(tmp_path / "g" / "recording.mcap")
    ticks = rec.ticks
    missing = dev["ticks"] - ticks[0] - len(set(ticks))
    timing = dev["timing"]
    loop = _loop_while_linked(rec.statuses)
    floor_late = json.loads((tmp_path / "floor.json").read_text())["late_fraction"]
    # The loop's wake-ups more than 5 ms late (its "overrun" events), while the link was in use.
    overruns_ms = [
        float(e.message.split(" woke ")[1].split(" ms")[0])
        for e in rec.events
        if e.code == "overrun" and e.t_mono_s >= loop["t0"]
    ]
    linked = [s for s in rec.statuses if s.beta_cmd_seq > 0]
    # A device that heard no station for command_timeout_s at start (one slow to start on a busy
    # machine) falls back until the first command: not the link's doing. From then on it must not.
    link_lost = [e for e in rec.events if e.code == "link_lost" and e.t_mono_s >= loop["t0"]]
    report: dict[str, Any] = {
        "link": f"{imp.delay_s * 1e3:g} ± {imp.jitter_s * 1e3:g} ms, {imp.loss:.0%} loss, "
        f"RTO {imp.rto * 1e3:.0f} ms",
        "wall_s": round(wall_s, 1),
        "samples_recorded": len(ticks),
        "samples_missing": missing,
        "gaps": d["gaps"],
        "unrecovered": g["unrecovered_batches"],
        "late_batches": d["late_batches"],
        "dropped_on_device": dev["telemetry_dropped"],
        "device_run": {
            "rate_hz": round(timing["mean_rate_hz"], 2),
            "late_ticks": timing["late_ticks"],
            "missed_deadlines": timing["missed_deadlines"],
            "max_lateness_ms": round(timing["max_lateness_s"] * 1e3, 2),
        },
        "while_linked": {
            "span_s": loop["span_s"],
            "rate_hz": loop["rate_hz"],
            "late_ticks_pct": round(100 * loop["late_fraction"], 3),
            "empty_loop_late_ticks_pct": round(100 * floor_late, 3),
            "missed_deadlines": loop["missed_deadlines"],
            "overruns_ms": overruns_ms,
        },
        "windows_scored": len(scored),
        "windows_failed": failed,
        "trials": d["trials"],
        "round_trip_ms": [d["round_trip_ms_p50"], d["round_trip_ms_p99"], d["round_trip_ms_max"]],
        "apply_ms": d["apply_ms"],
        "latency_ms_p50_p99": [d["latency_ms_p50"], d["latency_ms_p99"]],
        "fallback_samples": rec.fallback_samples,
        "link_lost_events": len(link_lost),
        "proxy_connections": proxy.connections,
        "proxy": link_stats,
    }
    print("link quality:", json.dumps(report, indent=1))
    (tmp_path / "report.json").write_text(json.dumps(report, indent=1))

    # The link really was degraded (the test is not vacuous): chunks were stalled both ways.
    up, down = link_stats[TO_TARGET], link_stats[TO_CLIENT]
    assert down["chunks"] >= 40 * link.tune_s, down  # ≈ 50 telemetry batches a second
    assert down["stalls"] >= 1, down
    assert up["chunks"] >= 10, up
    assert down["delivered"] == down["bytes"] >= 1e6, down  # the payloads crossed it (no SHM)
    # 1. Every sample to the device's last, exactly once: TCP delivers everything, late; the
    # recorder also fetches the device's cached head once its publisher is seen (the late-join
    # fix, shared/transport.py CachedHeads), which arrives after the first live batches.
    assert len(set(ticks)) == len(ticks), "a sample recorded twice"
    ticks = sorted(ticks)
    assert ticks == list(range(ticks[0], dev["ticks"])), (len(ticks), ticks[0], dev["ticks"])
    assert len(ticks) >= dev["ticks"] / 2  # the station saw most of the session
    assert g["unrecovered_batches"] == {}
    assert d["gaps"] == 0
    assert d["missing_batches"] == 0
    # Batches the station counts "late" (held up: 0.5 s later than the fastest) are the
    # ones the proxy held that long. When none was held over 0.4 s (one loss at 20 ms of delay,
    # 265 ms, stays under it; two in a row — 3 RTO — do not), at most a few are: a busy machine
    # can stall the station's own poll for the rest (measured: 0 quiet, 2 of 1000 with the soak).
    # Were a 265 ms stall an outage to it, a tenth of the batches would be.
    if down["hold_ms_max"] < (LATE_S - 0.1) * 1e3:
        assert d["late_batches"] <= 0.01 * d["batches_received"], (d["late_batches"], down)
    # 2. While the station used the link, the device's loop kept its rate and dropped no batch:
    # the link's troubles stop at its publisher thread (nothing on the device waits on the link).
    # The other fault tests hold the rate to 500 ± 2.5 Hz on a quiet machine; with the hour-long
    # soak and other suites sharing the 2 cores, it was measured at 490–492 Hz here, its worst
    # wake-up 250 ms late: CPU, not the link (its sends never block, the proxy never pushes
    # back; the outage test's loop fell to 497 Hz in the same minutes). A loop that waited out the
    # link's stalls would lose a stall per stall — 20 × 240 ms in 16 s at 2 %, half of the time
    # at 10 % —, i.e. run below 420 Hz and show a late wake-up ≥ RTO / 2 per stall.
    assert loop["span_s"] >= link.tune_s, loop
    assert loop["rate_hz"] >= 475.0, loop
    # Late ticks (> 1 ms): at most 3 %, or 5× what an empty loop beside it showed in the same
    # seconds (tests/helpers/floor_loop.py: the same timer and policy, no work, no network) — the
    # bench's criterion against cyclictest. When the VM's host is busy the empty loop is late too
    # (measured: the device 6–6.5 % late at 496.8 Hz in such minutes); a loop that waited out the
    # link would be late a third of the time.
    assert loop["late_fraction"] <= max(0.03, 5.0 * floor_late), (loop, floor_late)
    assert sum(ms >= 500 * imp.rto for ms in overruns_ms) <= 2, overruns_ms
    assert dev["telemetry_dropped"] == 0
    assert all(s.telemetry_dropped == 0 for s in rec.statuses)
    # 3. Tuning went on: windows closed and scored; a window fails only for the link's reason (a
    # stall past the station's threshold is an outage to it), the walker's, or — the last one —
    # the device's stop at its end.
    assert len(ws) >= link.min_windows, (len(ws), failed)
    assert len(scored) >= link.min_scored, (len(scored), failed)
    ending = {"device not assisting", "device lost"}
    allowed = {"telemetry outage", "standing still", "β changed in window", *ending}
    assert set(failed) <= allowed, failed
    assert all(w["reason"] not in ending for w in ws[:-1]), ws
    assert d["trials"] >= len(ws)  # each window was a trial, told or failed, and the next asked
    # 4. β's round trip carries the delay both ways — the command to the device, its telemetry
    # back — so even its median is at least 2·(delay − jitter) (the proxy is really in the loop),
    # the command's own leg (window end → applied, device clock) at least delay − jitter …
    p50, p99 = d["round_trip_ms_p50"], d["round_trip_ms_p99"]
    assert p50 >= 2e3 * (imp.delay_s - imp.jitter_s), d
    assert min(d["apply_ms"]) >= 1e3 * (imp.delay_s - imp.jitter_s), d["apply_ms"]
    # … and no more than the station's own share plus the longest the proxy held a chunk each
    # way: a round trip crosses each direction once. The station's share is a clean link's
    # bound (100 ms; unimpaired through this proxy: p50 17 ms, max 77 ms) × 2.5 for a busy
    # machine (tell/ask and the station's poll slow down: window end → applied, 25–40 ms quiet,
    # up to 200 ms with the soak). Any excess is the station's or the device's own doing (a
    # command re-sent after RESEND_S = 1 s, a window end noticed late, a loop that waited): that
    # is what this catches. A bound from the configured link alone would be 2·(delay + jitter) +
    # 2·RTO, more when a retransmission is lost too or stalls chain — and with a few windows
    # p99 is their max, on the heavy link a stalled one.
    bound = STATION_SHARE_MS + up["hold_ms_max"] + down["hold_ms_max"]
    assert p99 <= bound, (p99, bound, d)
    # 5. No fallback: the longest stall stayed far below the watchdog (checked above). The
    # device's status said so all along, its telemetry flags too, and it never sent link_lost.
    assert rec.fallback_samples == 0
    assert rec.lost_samples == 0
    assert link_lost == []
    assert all(s.link_ok and s.station_alive and s.fallback is None for s in linked), linked

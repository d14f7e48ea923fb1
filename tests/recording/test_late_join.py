"""A recorder that joins a running device gets the device's whole cached head (issue #17,
docs/reliability.md's known limit; the same race as ros2/rmw_zenoh issue 976).

One device, a CPU hog beside it (the load under which a stand-alone recorder lost its head in 4
of ~16 runs), and 20 short joins of a recorder, each with a Zenoh session of its own: each
recording must hold every tick from the oldest the device's cache still held at the join (its
first tick while the device is younger than the cache's 20 s) to its end, contiguous, and in tick
order in the file (the head can arrive after the first live batch: the recorder holds a joined
device's batches until it has, ``JOIN_HOLD_S``).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import zenoh

from device.link import HISTORY_BATCHES
from ground_station.recording.reader import iter_messages
from ground_station.recording.recorder import Recorder
from shared import keys, protocol
from shared.config import ZenohConfig
from shared.transport import open_session
from tests.helpers.system import Proc, endpoint, free_port, processes, wait_for, wait_listening

JOINS = 20
CACHE_TICKS = HISTORY_BATCHES * 10
"""The device's cache, in ticks (batches of 10)."""
LIVE_TICKS = 300
"""How long each recorder stays, in ticks after its join (0.6 s at 500 Hz)."""


def _ticks(path: Path) -> tuple[list[int], int, list[int]]:
    """The recorded ticks, sorted and unique; how many batches repeat one recorded before
    (batches are 10 ticks, or fewer where the device ends one early: a β taken up or reached);
    and each batch's first tick in the file's order."""
    out: set[int] = set()
    seen: set[int] = set()
    order: list[int] = []
    repeats = 0
    for m in iter_messages(path):
        if m.topic.endswith("/telemetry"):
            b = protocol.TELEMETRY.decode(m.data)
            repeats += b.tick0 in seen
            seen.add(b.tick0)
            order.append(b.tick0)
            out.update(range(b.tick0, b.tick0 + len(b)))
    return sorted(out), repeats, order


def _join(connect: str, path: Path, latest: list[int]) -> tuple[int, list[int], int, list[int]]:
    """One late join: (the device's last tick before it, the recorded ticks, duplicates, the
    batches' first ticks in file order)."""
    at_join = latest[0]
    session = open_session(ZenohConfig(connect=[connect]))
    try:
        rec = Recorder(session, path, {})
        wait_for("live telemetry", lambda: latest[0] >= at_join + LIVE_TICKS, 10.0, 0.005)
        rec.close()
        assert rec.error is None, rec.error
    finally:
        session.close()
    return (at_join, *_ticks(path))


def test_twenty_late_joins_under_load_all_get_the_cached_head(tmp_path: Path) -> None:
    port = free_port()
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    misses: list[str] = []
    try:
        with processes() as procs:
            procs.append(
                Proc(
                    ["device", "--listen", endpoint(port), "--duration", "120"], tmp_path / "d.log"
                )
            )
            wait_listening(port)
            watch = open_session(ZenohConfig(connect=[endpoint(port)]))
            latest = [-1]

            def on_batch(s: zenoh.Sample) -> None:
                latest[0] = max(latest[0], protocol.TELEMETRY.decode(s.payload.to_bytes()).tick0)

            sub = watch.declare_subscriber(keys.telemetry("exo1"), on_batch)
            try:
                wait_for("the device's telemetry", lambda: latest[0] > 0, 20.0)
                t0 = time.monotonic()
                for i in range(JOINS):
                    at, ticks, dup, order = _join(endpoint(port), tmp_path / f"r{i}.mcap", latest)
                    head = max(0, at + LIVE_TICKS - CACHE_TICKS + 500)  # 1 s of slack
                    if not ticks or ticks[0] > head or len(ticks) != ticks[-1] - ticks[0] + 1:
                        first = ticks[0] if ticks else None
                        misses.append(f"join {i} at tick {at}: recorded from {first}, ≤ {head} due")
                    assert dup == 0, f"join {i}: {dup} batches recorded twice"
                    assert order == sorted(order), f"join {i}: not in tick order: {order[:12]}"
                elapsed = time.monotonic() - t0
            finally:
                sub.undeclare()
                watch.close()
    finally:
        hog.kill()
        hog.wait(10)
    assert not misses, misses
    assert elapsed < 90.0


def _batch(tick0: int, n: int = 10) -> protocol.TelemetryBatch:
    """A telemetry batch of ``n`` ticks from ``tick0`` (the samples' values do not matter here)."""
    samples: dict[str, list[float]] = {f: [0.0] * n for f in protocol.SAMPLE_FIELDS}
    samples["t_s"] = [0.002 * k for k in range(tick0, tick0 + n)]
    return protocol.TelemetryBatch(
        seq=1 + tick0 // 10, t_mono_s=0.0, device_id="exo1", tick0=tick0, **samples
    )


def test_a_joining_device_is_complete_once_its_batches_run_from_tick_0_without_a_hole() -> None:
    """What the recorder holds while it joins a running device (``_Joining``): the first live
    batch, then the cached head in any order, with a repeat; complete only when every tick from
    0 to the latest is there (a whole 1 000-batch head in one step a batch)."""
    from ground_station.recording.recorder import _Joining  # noqa: PLC0415

    j = _Joining(until_ns=0)
    j.hold(1, b"", _batch(500))  # the first live batch
    for t0 in (20, 0, 30):
        j.hold(2, b"", _batch(t0))
        assert not j.complete()  # 10 … 19 missing
    j.hold(3, b"", _batch(0))  # a repeat
    for t0 in range(40, 500, 10):
        j.hold(4, b"", _batch(t0))
    assert not j.complete()  # still 10 … 19
    j.hold(5, b"", _batch(10))
    assert j.complete()
    j.hold(6, b"", _batch(520))  # a live batch past a new hole (510 … 519)
    assert not j.complete()
    j.hold(7, b"", _batch(510, 5))  # a short batch (the device ended one early) …
    j.hold(8, b"", _batch(515, 5))  # … and the rest of those ticks
    assert j.complete()
    assert len(j.held) == 55  # every batch kept, the repeat too (written once on release)

    head = _Joining(until_ns=0)
    for t0 in range(10_000, 0, -10):  # a whole cache, newest first, then its first batch
        head.hold(0, b"", _batch(t0))
        assert not head.complete()
    head.hold(0, b"", _batch(0))
    assert head.complete()

"""What a SIGKILL'd recorder leaves on disk: all but well under a second (recorder.py: the chunk
closed and the file flushed every 0.5 s; a chunk left open until it fills left nothing). The disk is
read while the sink is still open, as the killed process left it: only what reached the kernel
counts. The clock is fake, so the flush interval is exact."""

from __future__ import annotations

from pathlib import Path

from device.sim.runner import simulate
from ground_station.recording.reader import batches_from_run, iter_messages
from ground_station.recording.recorder import McapSink
from shared import protocol
from shared.config import DEFAULT_SUBJECT, default_course

BATCHES_PER_S = 50.0
"""500 Hz in batches of 10, as the device sends them."""


def test_a_killed_recorder_leaves_all_but_well_under_a_second_on_disk(tmp_path: Path) -> None:
    log = simulate(DEFAULT_SUBJECT, default_course(), beta=2.0, seed=1, duration_s=6.0)
    batches = batches_from_run(log)
    now = [0.0]
    path = tmp_path / "killed.mcap"
    sink = McapSink(path, {}, clock=lambda: now[0])
    lost: list[float] = []
    try:
        for i, b in enumerate(batches, start=1):
            now[0] += 1.0 / BATCHES_PER_S
            assert sink.write("negdamp/exo1/telemetry", protocol.TELEMETRY.encode(b), 1, 0)
            if i % 25 == 0:  # a kill now: the file as it would be left
                lost.append((i - sum(1 for _ in iter_messages(path))) / BATCHES_PER_S)
    finally:
        sink.close()
    assert len(lost) == 12
    assert max(lost) < 0.7, f"a kill would lose up to {max(lost):.2f} s: {lost}"
    assert sum(1 for _ in iter_messages(path)) == len(batches)  # closed: everything


def test_what_came_before_a_pause_reaches_the_disk_without_another_message(tmp_path: Path) -> None:
    """The recorder's thread calls ``flush_due`` while its queue is empty: a device that stops
    sending leaves nothing of its last half second in memory only."""
    log = simulate(DEFAULT_SUBJECT, default_course(), beta=2.0, seed=1, duration_s=1.0)
    batches = batches_from_run(log)
    now = [0.0]
    path = tmp_path / "paused.mcap"
    sink = McapSink(path, {}, clock=lambda: now[0])
    try:
        for b in batches[:10]:
            now[0] += 1.0 / BATCHES_PER_S
            sink.write("negdamp/exo1/telemetry", protocol.TELEMETRY.encode(b), 1, 0)
        on_disk = sum(1 for _ in iter_messages(path))  # the first message flushed at once
        sink.flush_due()  # not yet due: 0.18 s since the first flush
        assert sum(1 for _ in iter_messages(path)) == on_disk == 1
        now[0] += 0.4  # the pause
        sink.flush_due()
        assert sum(1 for _ in iter_messages(path)) == 10
    finally:
        sink.close()

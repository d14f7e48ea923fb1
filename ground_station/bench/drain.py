"""The device's drain of its mode-command channel in a flood of junk (:meth:`ZenohLink.drain`),
on a real Zenoh session: what it costs a sample to reach a stop behind junk, beside decoding each
one in full as it is taken (what the drain did before 2026-12-25, docs/reliability.md)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Iterator
from contextlib import contextmanager

import zenoh

from device.link import ZenohLink
from device.runtime import RECEIVE_PER_TICK
from ground_station.bench.common import BenchResult, result
from shared import keys, protocol
from shared.transport import isolated_session

_DEVICE = "bench-drain"


@contextmanager
def _link() -> Iterator[tuple[zenoh.Publisher, ZenohLink]]:
    """A link on a session that talks to nobody (a put reaches its channel before ``put``
    returns), and a publisher on its mode key."""
    session = isolated_session()
    link = ZenohLink(session, _DEVICE, queue_size=8, config_reply=lambda: b"{}")
    pub = session.declare_publisher(keys.cmd_mode(_DEVICE))
    try:
        yield pub, link
    finally:
        pub.undeclare()
        link.close()
        session.close()


def _fill(pub: zenoh.Publisher, n: int) -> None:
    for i in range(n):
        pub.put(b'{"v":1,"junk":%d}' % i)


def bench_drain(repeats: int) -> BenchResult:
    """Per junk mode sample: the drain's take (checked, queued for its reason) and, apart, the
    counting of its reason, against a full decode of each as it is taken. Median over batches
    of ``RECEIVE_PER_TICK`` samples."""
    n = RECEIVE_PER_TICK
    takes, sorts, fulls = [], [], []
    decode = protocol.MODE_COMMAND.decode
    with _link() as (pub, link):
        recv = link._mode_rx.try_recv
        for _ in range(max(repeats, 5)):
            _fill(pub, n)
            t0 = time.perf_counter()
            link._drain_modes(n, t0 + 10.0, time.perf_counter)
            t1 = time.perf_counter()
            link._sort_junk(t1 + 10.0, time.perf_counter)
            t2 = time.perf_counter()
            takes.append((t1 - t0) / n)
            sorts.append((t2 - t1) / n)
            _fill(pub, n)
            t0 = time.perf_counter()
            while (sample := recv()) is not None:
                try:  # noqa: SIM105 (suppress() would add its own cost to the baseline)
                    decode(sample.payload.to_bytes())
                except protocol.Rejected:
                    pass
            fulls.append((time.perf_counter() - t0) / n)
        assert link.rejected.get("schema", 0) == n * max(repeats, 5)  # every one counted
    take, sort, full = (statistics.median(x) * 1e6 for x in (takes, sorts, fulls))
    return result(
        f"mode drain in a junk flood (per sample; its reason counted after: {sort:.2f} µs)",
        take,
        "µs",
        "each decoded in full as it is taken",
        full,
        ratio=full / take,
        target="≥ 2× faster than the full decode",
        ok=full / take >= 2.0,
        repeats=max(repeats, 5),
    )

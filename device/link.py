"""The device's Zenoh link (docs/architecture.md#wire, #safety): nothing here ever blocks the
control loop.

- Commands wait in Zenoh's own channels (Rust: no Python, no interpreter lock on the receive
  thread per sample); the loop drains them in its slack after each tick (:meth:`ZenohLink.drain`,
  bounded in samples and in time), mode commands first and would-be stops into a queue of their
  own, and validates a bounded number per tick.
- Telemetry, status and events go through a bounded queue to a publisher thread that encodes and
  puts them; when the queue is full the loop drops the message and counts it.
- Ground-station liveliness is tracked by a callback that adds/removes a key in a set.
- The device's own liveliness token, and a queryable that answers with its configuration.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec
import zenoh
import zenoh.ext as ze

from device.runtime import PRIORITY_QUEUE, RECEIVE_PER_TICK
from shared import keys, protocol

log = logging.getLogger("negdamp.device.link")

COMMAND_QUEUE = 1024
"""Raw commands held between ticks; a flood beyond this is dropped and counted (``overflow``)."""

COMMAND_CHANNEL = 8192
"""Samples each command subscriber's Zenoh channel holds until the loop drains them. A FIFO, never
a ring: a ring drops its oldest without telling anyone, and every command that reaches the device
is counted (accepted, or rejected with its reason, ``overflow`` included). Full, it makes Zenoh's
receive wait for the loop's next drain (a few hundred thousand samples a second) instead:
backpressure toward the sender, whose own congestion control decides what it sends. Large enough
that a flood of 10 000 never fills the β channel, so a stop behind it in the socket is not held up
by β junk (docs/reliability.md)."""
CONFIG_REPLIES_PER_S = 20
CONFIG_REPLIES_BURST = 20
"""Configuration queries the device answers (a token bucket: this many a second, this many at
once). A station asks when it meets the device; each answer takes ~20 µs on Zenoh's thread,
under the interpreter lock the loop needs, so a flood of queries from a peer on a network
without access control (50 000 a second would take all of it) is left unanswered beyond."""
MAX_STATIONS = 64
"""Live station tokens a device follows at most (a lab has a station or a few, and an operator's
``negdamp command`` for a moment). Each token's arrival rebuilds the set of live sessions on
Zenoh's thread, under the interpreter lock the loop needs: 3 000 tokens declared by a peer on a
network without access control took 0.6 s of it (quadratic), 10 000 would take seconds. Beyond
the limit a token is counted, logged and ignored (its commands are stale)."""
JUNK_QUEUE = 4096
"""Mode payloads that did not decode held until their reason is counted (at most 16 MB a link, at
the largest payload a command may have): room for a burst, so that the drain reaches a stop
behind thousands of them in a few ticks. Beyond it, the reason is counted as each is taken."""
SORT_FLOOR = 8
"""Junk payloads whose reason is counted each drain whatever the clock (~4 µs each)."""
CLOCK_EVERY = 32
"""Samples drained between two reads of the clock (~30–60 µs of draining)."""

Command = tuple[str, bytes]
"""(``"beta"`` | ``"mode"``, raw payload)."""


HISTORY_BATCHES = 1000
"""Telemetry batches kept for recovery: 20 s at 50 batches/s — a 5 s outage, the reconnect and
a wide margin (~2 MB of memory)."""
HISTORY_EVENTS = 200
HEARTBEAT_S = 0.5


def _cached_publisher(session: zenoh.Session, key: str, history: int) -> ze.AdvancedPublisher:
    """Zenoh's advanced publisher: the last ``history`` samples cached for subscribers to recover
    after an outage, a heartbeat so that even a lost last sample is noticed."""
    return ze.declare_advanced_publisher(
        session,
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        cache=ze.CacheConfig(max_samples=history),
        sample_miss_detection=ze.MissDetectionConfig(
            heartbeat=HEARTBEAT_S, sporadic_heartbeat=None
        ),
        publisher_detection=True,
    )


class Publisher:
    """The thread that encodes and puts what links hand it, oldest first, so the loop never
    waits on encoding or the network. A device has its own; a simulated fleet's links share one,
    because a thread per link, each woken for its own few messages a tick, contended with the
    loop for the interpreter (docs/benchmarks.md, the fleet runs)."""

    def __init__(self, queue_size: int) -> None:
        self._out: queue.Queue[tuple[ZenohLink, str, Any] | threading.Event | None] = queue.Queue(
            maxsize=queue_size
        )
        self._thread = threading.Thread(target=self._run, name="negdamp-publisher", daemon=True)
        self._thread.start()

    def submit(self, link: ZenohLink, kind: str, msg: msgspec.Struct) -> bool:
        """Queue one message of ``link``'s; False if the queue is full (the caller counts it)."""
        try:
            self._out.put_nowait((link, kind, msg))
        except queue.Full:
            return False
        return True

    def flush(self, timeout_s: float) -> None:
        """Wait, up to ``timeout_s``, until everything queued so far has been put."""
        done = threading.Event()
        with contextlib.suppress(queue.Full):
            self._out.put(done, timeout=timeout_s)
            done.wait(timeout_s)

    def close(self, timeout_s: float) -> None:
        """Put what is queued (bounded by ``timeout_s``), then end the thread."""
        with contextlib.suppress(queue.Full):
            self._out.put(None, timeout=timeout_s)
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            item = self._out.get()
            if item is None:
                return
            if isinstance(item, threading.Event):
                item.set()
            else:
                link, kind, msg = item
                link.publish(kind, msg)


class ZenohLink:
    """Everything the device says and hears over Zenoh. ``publisher``: a fleet's shared
    :class:`Publisher` (which its owner closes); by default the link has its own, of
    ``queue_size`` messages."""

    def __init__(
        self,
        session: zenoh.Session,
        device_id: str,
        *,
        queue_size: int,
        config_reply: Callable[[], bytes],
        publisher: Publisher | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.session = session
        self.device_id = device_id
        self.commands: collections.deque[Command] = collections.deque()
        """Raw β commands drained from Zenoh's channel, oldest first, validated by the loop (mode
        commands go to :attr:`priority`)."""
        self.overflow = 0
        """Commands dropped because the command queue was full."""
        self.too_large = 0
        """Commands dropped in :meth:`drain` because their payload was too large to copy."""
        self.priority: collections.deque[bytes] = collections.deque(maxlen=PRIORITY_QUEUE)
        """Mode commands that decode (a ``stop`` among them), drained whole before
        :attr:`commands`; never fuller than ``PRIORITY_QUEUE``, so none is ever pushed out."""
        self.rejected: dict[str, int] = {}
        """Mode payloads refused in :meth:`drain` because they do not decode, by reason (the
        status adds them to the loop's own rejections)."""
        self._junk: collections.deque[bytes] = collections.deque()
        """Mode payloads that do not decode, waiting for their reason to be counted; at most
        ``JUNK_QUEUE``."""
        self._stations: dict[str, int | None] = {}
        """Live station tokens: key → the session's epoch (None: not a session key); at most
        ``MAX_STATIONS``."""
        self.stations_refused = 0
        """Station tokens not followed because ``MAX_STATIONS`` were already."""
        self.station_epochs: frozenset[int] = frozenset()
        """Epochs of the live ground-station sessions, replaced whole by the liveliness callback
        (the loop reads it; a frozenset swap is atomic)."""
        self.station_alive: bool | None = None
        """True while a ground station's liveliness token is alive; False once every one seen has
        gone; None before any was seen. A plain attribute, set by the liveliness callback: the loop
        reads it every tick."""
        self.sent = {"telemetry": 0, "status": 0, "events": 0}
        self.dropped = 0
        self.publish_errors = 0
        cc = zenoh.CongestionControl.BLOCK
        # Telemetry and events survive outages (the paper's link is Wi-Fi): Zenoh's advanced
        # publisher keeps the last HISTORY_BATCHES (20 s of telemetry) for the station's advanced
        # subscriber to recover after a reconnect, with heartbeats so that a lost last sample is
        # noticed too. Status is current state only: a plain publisher.
        self._pubs: dict[str, zenoh.Publisher | ze.AdvancedPublisher] = {
            "telemetry": _cached_publisher(session, keys.telemetry(device_id), HISTORY_BATCHES),
            "status": session.declare_publisher(keys.status(device_id), congestion_control=cc),
            "events": _cached_publisher(session, keys.events(device_id), HISTORY_EVENTS),
        }
        # Channels, not callbacks: a Python callback takes the interpreter lock on Zenoh's
        # receive thread for every sample, and through a flood the loop kept waiting for it
        # (~4× the late ticks; docs/reliability.md, a stop in a flood). Draining a channel costs
        # ~1 µs a sample on the loop's own thread, in its slack. Mode and β apart, so a stop
        # queues behind no β junk.
        self._mode_rx = session.declare_subscriber(
            keys.cmd_mode(device_id), zenoh.handlers.FifoChannel(COMMAND_CHANNEL)
        )
        self._beta_rx = session.declare_subscriber(
            keys.cmd_beta(device_id), zenoh.handlers.FifoChannel(COMMAND_CHANNEL)
        )
        self._station_watch = session.liveliness().declare_subscriber(
            keys.ALL_STATIONS_ALIVE, self._on_station, history=True
        )
        self._token = session.liveliness().declare_token(keys.device_alive(device_id))
        self._config_reply = config_reply
        self._clock = clock
        """For the rate of configuration replies (a fake clock in tests)."""
        self._reply_budget, self._reply_t = float(CONFIG_REPLIES_BURST), clock()
        self.queries_refused = 0
        """Configuration queries left unanswered beyond ``CONFIG_REPLIES_PER_S``."""
        self._queryable = session.declare_queryable(keys.config(device_id), self._on_query)
        self._own_publisher = publisher is None
        self._publisher = Publisher(queue_size) if publisher is None else publisher

    # --- the loop's drain of the command channels ---------------------------------------------

    def drain(self, until: float, now: Callable[[], float]) -> None:
        """Move what Zenoh has delivered into :attr:`priority` and :attr:`commands`: at most
        ``RECEIVE_PER_TICK`` samples; from each channel the first ``CLOCK_EVERY`` whatever the
        clock, then more until ``now()`` (read every ``CLOCK_EVERY``) reaches ``until``. The
        floor is for a loop that runs late, with no slack before its next deadline: it still
        takes up a stop and a β every tick (a saturated fleet's commands waited seconds without
        it, docs/benchmarks.md). Mode commands first, each checked as it is taken, so no junk and
        no β stands between the loop and a stop; β with what is left; then the reasons of the
        junk set aside, with the time that is left (``SORT_FLOOR`` at least). Every sample taken
        is queued, set aside (counted by :meth:`settle` at the latest) or counted."""
        left = self._drain_modes(RECEIVE_PER_TICK, until, now)
        if left:
            self._drain_betas(left, until, now)
        if self._junk:
            self._sort_junk(until, now)

    def _drain_modes(self, left: int, until: float, now: Callable[[], float]) -> int:
        """Drain the mode channel (see :meth:`drain`); returns what is left of the budget.

        Each payload is checked here (``Codec.check``, ~1 µs, a third of working out why junk is
        junk): one that decodes goes to :attr:`priority`, which the loop drains whole next tick
        (its session and seq checked there); one that does not is set aside for its reason to be
        counted after the β channel (:meth:`_sort_junk`), so junk neither takes a place before a
        command nor slows the drain that reaches a stop behind it (a flood of 2 500 junk modes
        ahead of a stop held it up 20–40 ms when each was fully decoded here, docs/reliability.md).
        With ``JUNK_QUEUE`` set aside already, the reason is counted on the spot: the drain never
        stops for junk. A full :attr:`priority` ends the drain of modes for this tick, nothing
        pushed out: the rest waits in Zenoh's channel, in order, for the next."""
        recv = self._mode_rx.try_recv
        priority, junk = self.priority, self._junk
        check, bad = protocol.MODE_COMMAND.check, protocol.DECODE_ERRORS
        taken = 0
        while taken < left and len(priority) < PRIORITY_QUEUE:
            if taken and not taken % CLOCK_EVERY and now() >= until:
                break
            sample = recv()
            if sample is None:
                break
            taken += 1
            payload = sample.payload
            if len(payload) > protocol.MAX_COMMAND_BYTES:  # counted without copying it
                self.too_large += 1
                continue
            raw = payload.to_bytes()
            try:
                check(raw)
            except bad:
                if len(junk) < JUNK_QUEUE:
                    junk.append(raw)
                else:
                    self._count_junk(raw)
                continue
            priority.append(raw)
        return left - taken

    def _count_junk(self, raw: bytes) -> None:
        """Count the reason a mode payload that does not decode is refused for."""
        try:
            protocol.MODE_COMMAND.decode(raw)
        except protocol.Rejected as exc:
            reason = exc.reason.value
        else:  # cannot happen (check() refused it); counted rather than lost
            reason = protocol.Reason.SCHEMA.value
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def _sort_junk(self, until: float, now: Callable[[], float]) -> None:
        """Count the reasons of the junk :meth:`_drain_modes` set aside: the first
        ``SORT_FLOOR`` whatever the clock (so that a loop with no slack still makes progress),
        then until ``now()`` (read every ``SORT_FLOOR``) reaches ``until``."""
        junk, count = self._junk, self._count_junk
        done = 0
        while junk:
            if done and not done % SORT_FLOOR and now() >= until:
                return
            done += 1
            count(junk.popleft())

    def settle(self) -> None:
        """Count the reasons of every junk payload still set aside (at most ``JUNK_QUEUE``,
        ~4 µs each): before the device's last status, so that it counts everything taken."""
        self._sort_junk(math.inf, time.monotonic)

    def _drain_betas(self, left: int, until: float, now: Callable[[], float]) -> None:
        """Drain the β channel (see :meth:`drain`)."""
        recv = self._beta_rx.try_recv
        commands = self.commands
        taken = 0
        while taken < left:
            if taken and not taken % CLOCK_EVERY and now() >= until:
                return
            sample = recv()
            if sample is None:
                return
            taken += 1
            if len(commands) >= COMMAND_QUEUE:  # a flood: counted unread, whatever its size
                self.overflow += 1
                continue
            payload = sample.payload
            if len(payload) > protocol.MAX_COMMAND_BYTES:
                self.too_large += 1
            else:
                commands.append(("beta", payload.to_bytes()))

    # --- Zenoh callbacks: tiny, never block -----------------------------------------------------

    def _on_station(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            if key not in self._stations and len(self._stations) >= MAX_STATIONS:
                self.stations_refused += 1
                if protocol.worth_logging(self.stations_refused, first=1):
                    log.warning(
                        "%d station tokens refused: %d are followed already (%s); a peer "
                        "declaring station tokens without end? Commands of stations beyond them "
                        "are stale",
                        self.stations_refused,
                        MAX_STATIONS,
                        key,
                    )
                return
            session = keys.station_session(key)
            self._stations[key] = None if session is None else session[1]
        else:
            self._stations.pop(key, None)
        self.station_epochs = frozenset(e for e in self._stations.values() if e is not None)
        if self._stations:
            self.station_alive = True
        elif self.station_alive is not None:  # every station seen has gone
            self.station_alive = False

    def _on_query(self, query: zenoh.Query) -> None:
        now = self._clock()
        self._reply_budget = min(
            float(CONFIG_REPLIES_BURST),
            self._reply_budget + (now - self._reply_t) * CONFIG_REPLIES_PER_S,
        )
        self._reply_t = now
        if self._reply_budget < 1.0:  # a flood: unanswered (the querier times out), counted
            self.queries_refused += 1
            if protocol.worth_logging(self.queries_refused, first=1, every=10_000):
                log.warning(
                    "%d configuration queries left unanswered: more than %d a second",
                    self.queries_refused,
                    CONFIG_REPLIES_PER_S,
                )
            return
        self._reply_budget -= 1.0
        query.reply(query.key_expr, self._config_reply())

    # --- what the loop calls -------------------------------------------------------------------

    def send(self, kind: str, msg: msgspec.Struct) -> bool:
        """Hand a message to the publisher thread; False (and counted) if its queue is full."""
        if self._publisher.submit(self, kind, msg):
            return True
        self.dropped += 1
        return False

    def publish(self, kind: str, msg: msgspec.Struct) -> None:
        """Encode and put one message: on the publisher thread."""
        try:
            self._pubs[kind].put(protocol.CODECS[kind].encode(msg))
            self.sent[kind] += 1
        except zenoh.ZError as exc:  # a closed or failing session must not kill the thread
            self.publish_errors += 1
            log.warning("publish %s failed: %s", kind, exc)

    def close(self, timeout_s: float = 2.0) -> None:
        """Flush what is queued (bounded by ``timeout_s``), then undeclare everything."""
        if self._own_publisher:
            self._publisher.close(timeout_s)
        else:
            self._publisher.flush(timeout_s)
        self._mode_rx.undeclare()
        self._beta_rx.undeclare()
        self._station_watch.undeclare()
        self._queryable.undeclare()
        self._token.undeclare()
        for pub in self._pubs.values():
            pub.undeclare()  # type: ignore[no-untyped-call]

"""A link that keeps the device's messages in memory: :class:`device.runtime.DeviceCore` over no
network, for tests and benchmarks (the loop body driven on a fake clock, a tick timed without
Zenoh's threads). The same interface as :class:`device.link.ZenohLink` as the loop sees it
(:class:`device.runtime.Link`), plus ``close``.

Commands are appended to :attr:`MemoryLink.commands` (or :attr:`MemoryLink.priority`) by whoever
plays the ground station, as :meth:`device.link.ZenohLink.drain` moves them there from Zenoh's
channels; the loop pops them. Messages the loop sends are kept in
:attr:`MemoryLink.messages`, in order, and counted by kind in :attr:`MemoryLink.sent`.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterable

import msgspec

from device.runtime import PRIORITY_QUEUE


class MemoryLink:
    """The loop's view of a network that is never there.

    ``keep``: how many of the latest messages :attr:`messages` holds (None: all; 0: none, only
    counted — a benchmark's thousands of ticks keep nothing alive). ``station_alive`` and
    ``station_epochs``: what the liveliness watch would say (a ground station alive, its
    session's epoch 1; the test changes them to play one going away or another starting).
    """

    def __init__(
        self,
        *,
        keep: int | None = None,
        station_alive: bool | None = True,
        station_epochs: Iterable[int] = (1,),
    ) -> None:
        # Not device.link's Command alias: importing that module imports Zenoh.
        self.commands: collections.deque[tuple[str, bytes]] = collections.deque()
        """Raw ``(kind, payload)`` commands, oldest first, drained by the loop."""
        self.priority: collections.deque[bytes] = collections.deque(maxlen=PRIORITY_QUEUE)
        """Raw mode commands, drained before :attr:`commands` (as the Zenoh link fills it with
        those that decode)."""
        self.station_alive = station_alive
        self.station_epochs = frozenset(station_epochs)
        """The live station sessions whose commands the device accepts; the test sets it to play
        a session starting or ending."""
        self.overflow = 0
        self.too_large = 0
        self.rejected: dict[str, int] = {}
        """Always empty: nothing is decoded on the way in (the loop validates what it pops)."""
        self.dropped = 0
        """Always 0: a list never backs up (the counters are the interface's)."""
        self.messages: collections.deque[tuple[str, msgspec.Struct]] = collections.deque(
            maxlen=keep
        )
        """``(kind, message)`` as the loop sent them, oldest first."""
        self.sent = {"telemetry": 0, "status": 0, "events": 0}

    def drain(self, until: float, now: Callable[[], float]) -> None:
        """Nothing to move: commands are put straight into the queues the loop validates."""

    def settle(self) -> None:
        """Nothing taken and uncounted."""

    def send(self, kind: str, msg: msgspec.Struct) -> bool:
        """Keep the message; always accepted."""
        self.messages.append((kind, msg))
        self.sent[kind] += 1
        return True

    def close(self) -> None:
        """Nothing to undeclare: the messages stay readable."""

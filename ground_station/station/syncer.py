"""The live station's journal fsyncs, on a thread of their own (docs/architecture.md#tuner).

A tuning station makes its study durable once per window, right after the next β is published
(:meth:`ground_station.tuner.tuner.Tuner.sync`). Done on the station's loop, one slow fsync held
the whole loop: on the development VM one took 361 ms in a bench run, and for those 361 ms no
device's telemetry was taken in, so the β round trip's p99 was 376 ms against ~15 ms
(docs/benchmarks.md). Here the loop hands the tuner over and goes on; the fsync releases the
interpreter while the disk works.

The tuner's own lock orders the fsync with that tuner's next tell or ask: a device whose next
window ended while its journal was still being synced waits for it, as before; every other device
does not. How long each fsync took (from the β's publication, the round trip's ``journal`` stage)
is handed back to the loop, which owns the device tracks (:meth:`JournalSyncer.finished`).
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
from collections.abc import Callable

from ground_station.tuner.tuner import Tuner

log = logging.getLogger("negdamp.ground")


class JournalSyncer:
    """Syncs tuners' journals in the order they are handed over (:meth:`submit`), on its own
    thread, until :meth:`close`."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self._clock = clock
        self._queue: queue.Queue[tuple[str, Tuner, float] | None] = queue.Queue()
        self._done: collections.deque[tuple[str, float]] = collections.deque()
        self.failures = 0
        """fsyncs that raised (logged with the device's id; the journal keeps the records)."""
        self._thread = threading.Thread(target=self._run, name="negdamp-journal-sync", daemon=True)
        self._thread.start()

    def submit(self, device_id: str, tuner: Tuner, since: float) -> None:
        """Make ``tuner``'s journal durable soon; ``since`` (the core's clock): when its β went
        out, what the stage's duration counts from."""
        self._queue.put((device_id, tuner, since))

    def finished(self) -> list[tuple[str, float]]:
        """(device id, seconds from ``since`` to durable) of the syncs done since the last call."""
        done = self._done
        return [done.popleft() for _ in range(len(done))]

    def wait(self) -> None:
        """Return once every sync handed over so far is done (tests, and :meth:`close`)."""
        self._queue.join()

    def close(self) -> None:
        """Finish what was handed over, then stop the thread."""
        self._queue.put(None)
        self._thread.join()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                device_id, tuner, since = item
                try:
                    tuner.sync()
                except Exception:  # a full disk, a closed tuner: said, and the loop goes on
                    self.failures += 1
                    log.exception("could not make %s's tuner journal durable", device_id)
                    continue
                self._done.append((device_id, self._clock() - since))
            finally:
                self._queue.task_done()

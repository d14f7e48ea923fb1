"""A study's Optuna journal file: the backend the tuner writes through, its single-owner lock, and
the repair of what a crash left (:mod:`ground_station.tuner.tuner` documents the choices).

* Storage: Optuna's journal file format, read by ``JournalFileBackend``. Every record is written
  when Optuna makes it (one ``write`` with ``O_APPEND``, in the OS's page cache: a killed process
  loses nothing) and fsynced by :meth:`JournalFile.sync`, not after every record. The owner lock
  below makes this process the file's only writer, so appends take no Optuna write lock (a
  symlink made and removed per record: 20 % of a 64-device station's time,
  docs/benchmarks.md), and what Optuna reads back of its own appends comes from memory instead of
  reopening and rereading the file per storage call.
* Repair on open: a torn last line (a partial record without ``\\n``, as ``kill -9`` mid-write
  leaves) is cut off before Optuna reads the file, because Optuna would append after it and break
  the file; an Optuna write lock left behind by a killed writer is removed (safe because the
  owner lock is held). Garbage *before* the last line is not guessed at:
  :class:`JournalCorruptError` names the file and the byte offset.
* Single owner: an exclusive ``flock`` on ``<journal>.owner`` while a tuner is open, so a second
  ground station on the same study fails fast (:class:`StudyInUseError`).
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from optuna.storages.journal import BaseJournalBackend, JournalFileBackend
from optuna.storages.journal._storage import JournalStorageReplayResult

OPTUNA_LOCK_SUFFIX: Final = ".lock"  # optuna.storages.journal._file.LOCK_FILE_SUFFIX
OWNER_SUFFIX: Final = ".owner"


@dataclass(frozen=True)
class RepairReport:
    """What opening the journal had to repair after a crash (empty for a clean file)."""

    torn_bytes_removed: int = 0
    running_trials_failed: list[int] = field(default_factory=list)
    stale_lock_removed: bool = False

    @property
    def clean(self) -> bool:
        """True when nothing had to be repaired."""
        return (
            self.torn_bytes_removed == 0
            and not self.running_trials_failed
            and not self.stale_lock_removed
        )


class JournalCorruptError(ValueError):
    """A journal record before the last line is not a valid Optuna journal record."""

    def __init__(self, path: Path, offset: int, line_number: int, detail: str) -> None:
        self.path = path
        self.offset = offset
        self.line_number = line_number
        super().__init__(
            f"corrupt Optuna journal {path}: line {line_number} at byte offset {offset} "
            f"is not a valid record ({detail}); only a torn last line is repaired "
            "automatically — restore the file from a backup or move it aside"
        )


class StudyInUseError(RuntimeError):
    """Another open :class:`~ground_station.tuner.tuner.Tuner` (in this or another process)
    owns the study."""


def check_journal(path: Path) -> int:
    """Validate the journal's complete lines; return the length of a torn tail to cut.

    Every complete line must be a JSON object with an ``op_code`` (Optuna's record format) that
    Optuna can apply after the lines before it: the lines are replayed here one at a time, as
    ``JournalStorage`` replays them when it opens the file, so that a record Optuna cannot apply
    (flipped bytes in a distribution, a key, an operation code: KeyError, TypeError or a failed
    assertion inside Optuna) is named by its line, not raised out of Optuna on opening.
    Anything after the last newline is a write interrupted by a crash. Raises
    :class:`JournalCorruptError` for a bad complete line, without touching the file.
    """
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1  # 0 when there is no newline at all
    offset = 0
    # Optuna 5.0's own replay (pinned in pyproject.toml), the one JournalStorage runs on opening.
    replay = JournalStorageReplayResult("check")
    for line_number, line in enumerate(data[:end].splitlines(keepends=True), start=1):
        try:
            record = json.loads(line)
        except ValueError as err:  # JSONDecodeError and UnicodeDecodeError
            raise JournalCorruptError(path, offset, line_number, str(err)) from None
        if not isinstance(record, dict) or "op_code" not in record:
            raise JournalCorruptError(path, offset, line_number, "no op_code")
        try:
            replay.apply_logs([record])
        except (MemoryError, RecursionError):  # this machine's trouble, not the file's
            raise
        except Exception as err:  # whatever Optuna raises on a record it cannot apply
            why = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
            detail = f"Optuna cannot apply it: {why}"
            raise JournalCorruptError(path, offset, line_number, detail) from None
        offset += len(line)
    return len(data) - end


def cut_tail(path: Path, n_bytes: int) -> None:
    """Truncate ``n_bytes`` torn bytes from the end of ``path`` and make it durable."""
    fd = os.open(path, os.O_RDWR)
    try:
        os.ftruncate(fd, os.fstat(fd).st_size - n_bytes)
        os.fsync(fd)
    finally:
        os.close(fd)


def repair_file(path: Path) -> tuple[int, bool]:
    """Before Optuna reads ``path``: cut a torn tail and remove a stale Optuna write lock (the
    caller owns the study). Returns (torn bytes removed, whether a stale lock was removed)."""
    torn = check_journal(path) if path.exists() else 0
    if torn:
        cut_tail(path, torn)
    optuna_lock = Path(f"{path}{OPTUNA_LOCK_SUFFIX}")
    stale_lock = os.path.lexists(optuna_lock)
    if stale_lock:
        optuna_lock.unlink()
    return torn, stale_lock


def acquire_owner(journal: Path, study_name: str) -> int:
    """The exclusive owner lock of a study (held by the returned fd until it is closed)."""
    owner = journal.parent / f"{journal.name}{OWNER_SUFFIX}"
    fd = os.open(owner, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise StudyInUseError(
            f"study {study_name} is already open by another tuner (lock {owner})"
        ) from None
    return fd


class JournalFile(BaseJournalBackend):
    """A study's journal file, appended only by its owner (:func:`acquire_owner`): read by
    Optuna's own backend, written here in Optuna's line format, fsynced by :meth:`sync` rather
    than after every record."""

    def __init__(self, path: str) -> None:
        self._reader = JournalFileBackend(path)  # creates the file if missing
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        self.unsynced = False
        """Records written since the last fsync."""
        self._end: int | None = None
        """How many records the file holds, known once it has been read to its end."""
        self._unread: list[tuple[int, dict[str, Any]]] = []
        """Records appended since then, by number, until Optuna has read past them."""

    def read_logs(self, log_number_from: int) -> Iterable[dict[str, Any]]:
        end = self._end
        if end is not None and end - len(self._unread) <= log_number_from <= end:
            # Only this process appends: what is new since the file was read is what it wrote.
            self._unread = [(n, log) for n, log in self._unread if n >= log_number_from]
            return [log for _, log in self._unread]
        logs = list(self._reader.read_logs(log_number_from))
        self._end = log_number_from + len(logs)
        self._unread = []
        return logs

    def append_logs(self, logs: list[dict[str, Any]]) -> None:
        lines = [json.dumps(log, separators=(",", ":")) for log in logs]
        data = memoryview(("\n".join(lines) + "\n").encode())
        while data:  # one write(2) for a regular file, unless interrupted or the disk fills
            data = data[os.write(self._fd, data) :]
        self.unsynced = True
        if self._end is not None:
            # Read back as the file would give them (JSON's lists and string keys, and no object
            # shared with the caller), not as passed in.
            self._unread.extend(enumerate((json.loads(line) for line in lines), start=self._end))
            self._end += len(logs)

    def sync(self) -> None:
        if self.unsynced:
            os.fsync(self._fd)
            self.unsynced = False

    def close(self) -> None:
        self.sync()
        os.close(self._fd)

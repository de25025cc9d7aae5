"""`Claim`: one store per database file. Two writers on one file each keep their own maps in memory
and checkpoint over each other's rows (acknowledged observations lost, a file that no longer
loads), so a store claims its file for its whole life, before it reads or writes anything.

The claim is an exclusive `flock` on `<db>.lock`, which names its holder (pid, host, since when).
The kernel drops the lock when the holder dies however it dies, so a claim left by a killed
process is stale by construction: the next opener takes it over, and says whose it was because
the file still names the dead holder (a clean close empties it). flock is seen by every process of
one host; on a network filesystem other hosts may not see it, but SQLite's WAL mode needs every
process on one host anyway (docs/ARCHITECTURE.md "The store").
"""

from __future__ import annotations

import datetime
import fcntl
import json
import logging
import os
import socket
from pathlib import Path

from tcsm.server.store.state import StoreError

log = logging.getLogger("tcsm.store")


class DatabaseInUse(StoreError):
    """Another live store (another `tcsm serve`, or a Store in this process) holds the file."""


def lock_path(db_path: Path) -> Path:
    """The lock file beside the file itself: a symlink to a database leads to its claim too."""
    real = db_path.resolve()
    return real.with_name(real.name + ".lock")


def _describe(holder: dict) -> str:
    return (f"pid {holder.get('pid', '?')} on host {holder.get('host', '?')} "
            f"since {holder.get('since', '?')}")


def _read_holder(fd: int) -> dict | None:
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 4096).decode("utf-8", "replace").strip()
    if not text:
        return None
    try:
        holder = json.loads(text)
    except ValueError:
        return {"pid": "?", "host": "?", "since": f"? (the lock file holds {text[:80]!r})"}
    return holder if isinstance(holder, dict) else {}


class Claim:
    """The exclusive claim of this process on a database file, until `release`."""

    def __init__(self, db_path: Path) -> None:
        self.db_path = Path(db_path)
        self.path = lock_path(self.db_path)
        try:
            self._fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise StoreError(f"cannot open {self.db_path}: cannot open its lock file {self.path}: "
                             f"{error.strerror} (errno {error.errno})") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(self._fd) or {}
            os.close(self._fd)
            self._fd = None
            raise DatabaseInUse(f"{self.db_path} is in use by {_describe(holder)}; stop that server first "
                                f"(one server per database: {self.path} names it)") from None
        stale = _read_holder(self._fd)
        if stale is not None:
            log.warning("%s: took over the stale claim of %s (that process is gone without closing the "
                        "database; its acknowledged observations are in the log and are replayed now)",
                        self.db_path, _describe(stale))
        self.holder = {"pid": os.getpid(), "host": socket.gethostname(),
                       "since": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}
        self._write(json.dumps(self.holder) + "\n")

    def _write(self, text: str) -> None:
        os.ftruncate(self._fd, 0)
        os.lseek(self._fd, 0, os.SEEK_SET)
        os.write(self._fd, text.encode())

    def release(self) -> None:
        """Give the file up: the lock file is emptied (not removed: removing it would let two openers
        lock two different files of that name) and unlocked."""
        if self._fd is None:
            return
        try:
            self._write("")
        except OSError:
            pass  # a read-only or full disk: the next opener reports a stale claim, nothing worse
        os.close(self._fd)  # drops the flock
        self._fd = None

"""`Claim`: one store per database file. Two writers on one file each keep their own maps in memory
and checkpoint over each other's rows (acknowledged observations lost, a file that no longer loads),
so a store claims its file for its whole life, before it reads or writes anything.

The claim is an exclusive `flock` on the database file itself: on its inode, so a second name for it
(a symlink, a hard link, a bind mount) leads to the same claim. SQLite locks with POSIX record
locks, which flock does not touch on Linux; but closing *any* descriptor of a file drops every
record lock the process holds on it, those of SQLite connections still open in the process included
(SQLite's "How To Corrupt" 2.2: a clean close corrupted the file in the kill tests while the process
held another connection). So the claim's descriptor is never closed: `release` unlocks it and keeps
it, idle, for the next claim of that file in this process. Beside the file, `<db>.lock` names the
holder (pid, host, since when) for the message a second opener gets; it is opened without following
a symlink, so a lock file made a symlink cannot make a store truncate what it points to. The kernel
drops the flock when the holder dies however it dies, so a claim left by a killed process is stale
by construction: the next opener takes it over, and says whose it was because the note still names
the dead holder (a clean close empties it). flock is seen by every process of one host; on a network
filesystem other hosts may not see it, but SQLite's WAL mode needs every process on one host anyway
(docs/ARCHITECTURE.md "The store")."""

from __future__ import annotations

import datetime
import errno
import fcntl
import json
import logging
import os
import socket
import threading
from pathlib import Path

from tcsm.server.store.state import StoreError

log = logging.getLogger("tcsm.store")


class DatabaseInUse(StoreError):
    """Another live store (another `tcsm serve`, or a Store in this process) holds the file."""


def lock_path(db_path: Path) -> Path:
    """The holder's note beside the file itself (a symlink to a database leads to its note too)."""
    real = db_path.resolve()
    return real.with_name(real.name + ".lock")


def _describe(holder: dict) -> str:
    return (
        f"pid {holder.get('pid', '?')} on host {holder.get('host', '?')} "
        f"since {holder.get('since', '?')}"
    )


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


# (device, inode) -> unlocked descriptors of released claims
_idle: dict[tuple[int, int], list[int]] = {}
_idle_lock = threading.Lock()


def _descriptor(path: Path) -> int:
    """A descriptor of the file, an idle one of an earlier claim if there is one."""
    found = os.stat(path)
    with _idle_lock:
        idle = _idle.get((found.st_dev, found.st_ino))
        if idle:
            return idle.pop()
    # read-only: a flock needs no more, and a disk can still go read-only
    return os.open(path, os.O_RDONLY)


def _set_idle(fd: int) -> None:
    found = os.fstat(fd)
    with _idle_lock:
        _idle.setdefault((found.st_dev, found.st_ino), []).append(fd)


class Claim:
    """The exclusive claim of this process on a database file, until `release`."""

    def __init__(self, db_path: Path) -> None:
        self.db_path = Path(db_path)
        self.path = lock_path(self.db_path)
        # the file did not exist: the claim made it (empty, as SQLite takes a new one)
        self.created = False
        try:
            self._db_fd: int | None = _descriptor(self.db_path.resolve())
        except FileNotFoundError:
            try:
                self._db_fd = os.open(
                    self.db_path.resolve(), os.O_RDONLY | os.O_CREAT | os.O_EXCL, 0o644
                )
            except OSError as error:
                raise StoreError(
                    f"cannot open {self.db_path}: {error.strerror} (errno {error.errno})"
                ) from None
            self.created = True
        except OSError as error:
            raise StoreError(
                f"cannot open {self.db_path}: {error.strerror} (errno {error.errno})"
            ) from None
        try:
            fcntl.flock(self._db_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._read_note()
            _set_idle(self._db_fd)
            self._db_fd = None
            who = (
                _describe(holder)
                if holder
                else "another process (that opened it under another name: a link?)"
            )
            raise DatabaseInUse(
                f"{self.db_path} is in use by {who}; stop that server first (one server per "
                f"database file, whatever its name)"
            ) from None
        try:
            self._fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as error:
            self._give_back()
            why = "it is a symlink: remove it" if error.errno == errno.ELOOP else error.strerror
            raise StoreError(
                f"cannot open {self.db_path}: cannot open its lock file {self.path}: {why} "
                f"(errno {error.errno})"
            ) from None
        stale = _read_holder(self._fd)
        if stale is not None:
            log.warning(
                "%s: took over the stale claim of %s (that process is gone without closing the "
                "database; its acknowledged observations are in the log and are replayed now)",
                self.db_path,
                _describe(stale),
            )
        self.holder = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        }
        self._write(json.dumps(self.holder) + "\n")

    def _read_note(self) -> dict | None:
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW)
        except OSError:
            return None
        try:
            return _read_holder(fd)
        finally:
            os.close(fd)

    def _write(self, text: str) -> None:
        os.ftruncate(self._fd, 0)
        os.lseek(self._fd, 0, os.SEEK_SET)
        os.write(self._fd, text.encode())

    def release(self) -> None:
        """Give the file up: the lock file is emptied (not removed: removing it would let two
        openers
        lock two different files of that name) and unlocked."""
        if self._fd is None:
            return
        try:
            self._write("")
        except OSError:
            pass  # a read-only or full disk: the next opener reports a stale claim, nothing worse
        os.close(self._fd)
        self._fd = None
        self._give_back()

    def _give_back(self) -> None:
        if self.created and os.fstat(self._db_fd).st_size == 0:
            # nothing was written: leave no empty file behind
            self.db_path.resolve().unlink(missing_ok=True)
        fcntl.flock(self._db_fd, fcntl.LOCK_UN)
        # not closed: that would drop SQLite's record locks of this process on it
        _set_idle(self._db_fd)
        self._db_fd = None

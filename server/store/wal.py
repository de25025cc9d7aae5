"""Folding the write-ahead log into the database file, beside the writer, never in its way.

SQLite in WAL mode appends each commit's pages to `<db>-wal`; a *WAL checkpoint* (not a map's
checkpoint) copies them into the file itself and fsyncs it. By default the connection that commits
runs one whenever the WAL passes 1,000 pages: that was the writer thread, in the middle of an
ingest's COMMIT. A voxel observation logs about 130 KB, so every ~31st ingest waited 10-30 ms for
the copy and the file's fsync, and a fleet's p99 with it (issue 36; `tcsm bench --fleet-capacity`).

So the writer's connection never checkpoints the WAL (`wal_autocheckpoint=0`), and `WalFolder` does
it from its own thread and connection: PASSIVE, which copies what no reader still needs and never
waits for a lock, so a commit and a fold run at once (sqlite3 lets go of the GIL in both). It folds
whenever `FOLD_BYTES` of observations have been logged since its last fold, and at least every
`FOLD_IDLE_S` for whatever else was written (checkpoints, log trims, labels; a fold with nothing
to copy costs next to nothing): the WAL stays a few MB, as SQLite's own default keeps it.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from pathlib import Path

FOLD_BYTES = 4 * 1024 * 1024  # SQLite's default: 1,000 pages of 4 KiB
FOLD_IDLE_S = 1.0
POLL_S = 0.05
log = logging.getLogger("tcsm.store")


class WalFolder:
    """The thread that copies the WAL into the database file (`fold`) while the writer writes."""

    def __init__(self, path: Path, logged_bytes) -> None:
        """`logged_bytes()`: the bytes the writer has committed since it started (it only grows)."""
        self.path = path
        self.logged_bytes = logged_bytes
        self.folds = 0  # WAL checkpoints run (tests and /metrics may count them)
        self._folded_bytes = 0  # logged_bytes() when the last fold started
        self._last_fold_s = time.monotonic()
        self._stopping = threading.Event()
        self._connection = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        self._thread = threading.Thread(target=self._run, name="tcsm-wal-folder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stopping.wait(POLL_S):
            behind = self.logged_bytes() - self._folded_bytes
            if behind >= FOLD_BYTES or time.monotonic() - self._last_fold_s >= FOLD_IDLE_S:
                self.fold()

    def fold(self) -> None:
        """One PASSIVE WAL checkpoint. A failure (a full disk) is logged and retried at the next
        turn: the WAL keeps every page until a fold copies it."""
        self._folded_bytes = self.logged_bytes()
        self._last_fold_s = time.monotonic()
        try:
            self._connection.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
            self.folds += 1
        except sqlite3.Error as error:
            log.warning("cannot fold the WAL of %s into it: %s", self.path, error)

    def stop(self) -> None:
        """Stop the thread and close its connection (before the store's last connection closes:
        SQLite removes the -wal file only when the last one does)."""
        self._stopping.set()
        self._thread.join()
        self._connection.close()

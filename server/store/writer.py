"""The store's one writer thread: group commit, apply, acknowledge; checkpoints.

Each batch of waiting observations is validated completely, logged in one transaction, and only
after the COMMIT applied to the maps in memory and acknowledged (docs/ARCHITECTURE.md
"The store"). Whatever else changes the database (creating a map, registering labels, a
checkpoint) runs in this thread too, as a call (`Writer.call`), so one connection writes and
the order of writes is the order of the queue.

A checkpoint is prepared outside this thread (`Writer.checkpoint`, in the caller's thread or the
checkpoint thread the writer hands due ones to): under the map's lock it copies only the changed
blocks' rows and the inventory's changed region, then sorts, encodes and matches objects without
the lock, and only its one transaction runs in this thread, between batches. So ingest never waits
for a checkpoint's encoding (issue 15). The log's payloads the checkpoint covers are then trimmed
in pieces of `TRIM_OBSERVATIONS`, each its own call, so ingests pass between them (issue 36).

Nor does it wait for SQLite's WAL checkpoints: the write connection never runs one itself, the
WAL folder does, from its own thread (`tcsm.server.store.wal`); after each fold this thread
copies only what was committed while it ran, which lets SQLite start the WAL over.
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import queue
import sqlite3
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import tcsm.server.store.schema as schema
from tcsm.schemas.frame import ObservationError
from tcsm.schemas.voxels import VoxelObservation
from tcsm.server.serializer import encode_blocks
from tcsm.server.store.state import Ack, MapState, StoreError
from tcsm.server.store.wal import WalFolder

MAX_GROUP = 64  # observations per transaction at most
# Observations whose payloads one piece of a checkpoint's log trim frees: about 0.16 ms each (a
# voxel observation's 130 KB of pages), so a piece holds the writer for a few ms.
TRIM_OBSERVATIONS = 16
# An ingest passes the GIL between threads about four times (the caller, the writer, SQLite's
# fsync, the caller again); beside a reader busy in Python each pass waits up to the interpreter's
# switch interval, 5 ms by default, which made a 1 ms ingest take 20 ms beside an objects query
# (issue 15). At 1 ms the readers lose little (a thread switch costs microseconds).
GIL_SWITCH_INTERVAL_S = 0.001
log = logging.getLogger("tcsm.store")
# upper bounds of the buckets of the ingest commits' durations (`tcsm_writer_commit_seconds`)
COMMIT_BUCKETS_S = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)


@dataclasses.dataclass
class Entry:
    """An observation waiting for the writer, its log payload, and the future its Ack goes to.
    `observation` is the one `payload` replays to (`log_format.log_form`): the writer applies it."""

    map_id: str
    observation: VoxelObservation
    payload: bytes
    future: Future


class Writer:
    """The thread that owns the write connection of one database and the maps' states in memory."""

    def __init__(
        self,
        path: Path,
        connection: sqlite3.Connection,
        maps: dict[str, MapState],
        *,
        checkpoint_every_observations: int,
        checkpoint_every_s: float,
    ) -> None:
        self.path = path
        self.connection = connection
        self.maps = maps
        self.checkpoint_every_observations = checkpoint_every_observations
        self.checkpoint_every_s = checkpoint_every_s
        self.listeners: list[Callable[[set[str]], None]] = []
        # ingest transactions committed (observations per commit shows group commit), and how
        # long each COMMIT took (its fsync), counted per bucket of COMMIT_BUCKETS_S (the last:
        # slower than all): an acknowledgement waits for its commit, so a disk whose fsync
        # stalls now and then sets a fleet's p99, and shows here
        self.commits = 0
        self.commit_counts = [0] * (len(COMMIT_BUCKETS_S) + 1)
        # Seconds the writer spent per stage of its ingest batches, and the observations they
        # logged: where a fleet's time goes (`tcsm_writer_seconds` on /metrics). Only this
        # thread adds to them.
        self.stage_seconds = {"log": 0.0, "commit": 0.0, "apply": 0.0}
        self.observations_logged = 0
        self.bytes_logged = 0  # payload bytes committed: what the WAL folder keeps up with
        # SQLite's WAL checkpoints run in the folder's thread, not in this one's commits
        connection.execute("PRAGMA wal_autocheckpoint=0")
        self.wal = WalFolder(path, lambda: self.bytes_logged)
        self._wal_folds_caught_up = 0
        self.closed = False
        self._queue: queue.Queue = queue.Queue()
        self._checkpointer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tcsm-checkpoint")
        self._scheduling = True  # False once the store closes: no new background checkpoints
        self._reader: sqlite3.Connection | None = None  # the checkpoints' read-only connection
        self._reader_lock = threading.Lock()
        sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._run, name="tcsm-store-writer", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ from other threads
    def put(self, item: Entry) -> None:
        if self.closed:
            raise StoreError("the store is closed")
        self._queue.put(item)

    def call(self, fn: Callable, *args) -> Any:
        """Run fn(*args) in the writer thread, in queue order, and return what it returns."""
        future: Future = Future()
        self.put((fn, args, future))
        return future.result()

    def stop_checkpoints(self) -> None:
        """Schedule no more background checkpoints and wait for the one running (the writer must
        still be running: it commits it)."""
        self._scheduling = False
        self._checkpointer.shutdown(wait=True)

    def stop(self) -> None:
        self.closed = True
        self._queue.put(None)
        self._thread.join()
        self.wal.stop()
        with self._reader_lock:
            if self._reader is not None:
                self._reader.close()  # it holds the -shm file open for writing
                self._reader = None

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        item = None
        while True:
            if item is None:
                try:
                    item = self._queue.get(timeout=min(1.0, self.checkpoint_every_s))
                except queue.Empty:
                    self._checkpoints_due()
                    continue
            if item is None:
                return
            if isinstance(item, tuple):
                fn, args, future = item
                try:
                    future.set_result(fn(*args))
                except BaseException as error:  # noqa: BLE001 - handed to the caller
                    future.set_exception(error)
                item = None
                self._catch_up_wal()
                continue
            # Group commit: every observation already waiting joins this transaction.
            batch, item = [item], None
            while len(batch) < MAX_GROUP:
                try:
                    following = self._queue.get_nowait()
                except queue.Empty:
                    break
                if not isinstance(following, Entry):
                    item = following  # a call or the stop: it runs right after this batch
                    break
                batch.append(following)
            try:
                self._ingest(batch)
            except Exception as error:  # noqa: BLE001 - the writer must outlive any one batch
                log.exception("ingest of %d observation(s) failed", len(batch))
                for entry in batch:
                    if not entry.future.done():
                        entry.future.set_exception(error)
            finally:
                for entry in batch:
                    if entry.map_id in self.maps:
                        self.maps[entry.map_id].pending -= 1
            self._catch_up_wal()
            if item is None and self.closed:
                return

    def _catch_up_wal(self) -> None:
        """After each fold of the WAL, fold what was committed while it ran, here, between
        transactions: SQLite starts the WAL over only when a write transaction begins with all of it
        folded, which a fold beside a stream of commits never sees. The folder copied the bulk;
        this copies the last commit or two (store/wal.py)."""
        if self.wal.folds == self._wal_folds_caught_up:
            return
        self._wal_folds_caught_up = self.wal.folds
        try:
            self.connection.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
        except sqlite3.Error as error:
            log.warning("cannot fold the WAL of %s into it: %s", self.path, error)

    def _ingest(self, batch: list[Entry]) -> None:
        """Validate and log the whole batch in one transaction, then apply, then acknowledge."""
        accepted: list[tuple[Entry, int]] = []
        duplicates: list[tuple[Entry, int]] = []
        next_seq = {map_id: state.map.seq + 1 for map_id, state in self.maps.items()}
        seen: dict[tuple, int] = {}
        c = self.connection
        started = time.perf_counter()
        try:
            c.execute("BEGIN IMMEDIATE")
            for entry in batch:
                obs = entry.observation
                key = (entry.map_id, obs.agent_id, obs.agent_seq)
                try:
                    self.state(entry.map_id).validate(obs, next_seq[entry.map_id])
                except (KeyError, ObservationError, StoreError) as error:
                    entry.future.set_exception(error)
                    continue
                logged = seen.get(key) or schema.logged_seq(c, *key)
                if logged is not None:
                    duplicates.append((entry, logged))
                    continue
                seq = next_seq[entry.map_id]
                next_seq[entry.map_id] = seq + 1
                seen[key] = seq
                schema.log_observation(c, entry.map_id, seq, obs, entry.payload)
                accepted.append((entry, seq))
            for map_id in {entry.map_id for entry, _ in accepted}:
                c.execute("UPDATE maps SET seq = ? WHERE id = ?", (next_seq[map_id] - 1, map_id))
            logged_at = time.perf_counter()
            c.execute("COMMIT")
            committed_at = time.perf_counter()
            self.commits += 1
            self.commit_counts[bisect.bisect_left(COMMIT_BUCKETS_S, committed_at - logged_at)] += 1
        except Exception as error:  # noqa: BLE001 - whatever failed, the transaction must not stay open
            self.rollback()
            if not isinstance(error, sqlite3.Error):
                log.exception("logging a batch of %d observation(s) failed", len(batch))
            failure = StoreError(
                f"could not log {len(batch)} observation(s) in {self.path}: {error}; "
                "nothing was written"
            )
            for entry in batch:
                if not entry.future.done():
                    entry.future.set_exception(failure)
            return
        self._apply(accepted)
        self.stage_seconds["log"] += logged_at - started
        self.stage_seconds["commit"] += committed_at - logged_at
        self.stage_seconds["apply"] += time.perf_counter() - committed_at
        self.observations_logged += len(accepted)
        self.bytes_logged += sum(len(entry.payload) for entry, _ in accepted)
        for entry, seq in duplicates:
            entry.future.set_result(Ack(entry.map_id, seq, True))
        applied = {entry.map_id for entry, _ in accepted}
        if applied:
            for listener in list(self.listeners):
                listener(applied)
        for map_id in applied:
            self._maybe_checkpoint(self.maps[map_id])

    def _apply(self, accepted: list[tuple[Entry, int]]) -> None:
        """Apply what was committed and acknowledge it. Validation makes a failure here a bug or
        an exhausted machine (memory); then the map is reloaded from the database, which holds
        every committed observation, and the error is reported, never swallowed."""
        now_s = time.time()
        reloaded: set[str] = set()
        for entry, seq in accepted:
            state = self.maps[entry.map_id]
            if entry.map_id in reloaded:  # the reload replayed this observation from the log
                state.record(entry.observation, seq, now_s)
                entry.future.set_result(Ack(entry.map_id, seq, False))
                continue
            try:
                with state.lock:
                    try:
                        result = state.map.integrate(entry.observation, seq=seq)
                    except BaseException:
                        # Marked before the lock is let go: no reader, and above all no checkpoint,
                        # may take the half-applied map (a checkpoint would make it durable).
                        state.failed = f"applying observation seq {seq} failed; reloading the map"
                        raise
            except Exception as error:  # noqa: BLE001 - reported to the caller, the map reloaded
                log.exception("applying observation seq %d of map %r failed", seq, entry.map_id)
                reloaded.add(entry.map_id)
                entry.future.set_exception(self._reload(state, seq, error))
                continue
            state.record(entry.observation, seq, now_s)
            entry.future.set_result(Ack(entry.map_id, seq, False, result.voxels_updated))

    def _reload(self, state: MapState, seq: int, error: Exception) -> StoreError:
        """Rebuild a map whose apply failed from the database; mark it failed if that fails too."""
        what = (
            f"observation seq {seq} of map {state.map_id!r} was logged but applying it failed "
            f"({error!r})"
        )
        state.failed = f"{what}; reloading it from the database"
        try:
            with state.lock:
                state.map, state.checkpoint_seq = schema.read_map(self.connection, state.map_id)
        except Exception as reload_error:  # noqa: BLE001 - the map stays failed, the log holds it all
            state.failed = (
                f"{what}, and reloading it from the database failed too ({reload_error!r}); the "
                "log holds every acknowledged observation: restart the server"
            )
            return StoreError(state.failed)
        state.failed = None
        return StoreError(
            f"{what}; the map was reloaded from the database, which holds it (a retry is "
            "answered as a duplicate)"
        )

    def state(self, map_id: str) -> MapState:
        try:
            return self.maps[map_id]
        except KeyError:
            raise KeyError(
                f"no map {map_id!r}; maps: {', '.join(sorted(self.maps)) or 'none'}"
            ) from None

    @contextmanager
    def transaction(self, what: str, hint: str = ""):
        """BEGIN IMMEDIATE ... COMMIT; on any SQLite error roll back and raise StoreError."""
        c = self.connection
        try:
            c.execute("BEGIN IMMEDIATE")
            yield c
            c.execute("COMMIT")
        except sqlite3.Error as error:
            self.rollback()
            raise StoreError(f"{what} failed in {self.path}: {error}{hint}") from None
        except BaseException:
            # whatever failed, the transaction must not stay open for the next writer
            self.rollback()
            raise

    def rollback(self) -> None:
        try:
            self.connection.execute("ROLLBACK")
        except sqlite3.Error:
            pass  # no transaction was open

    # ------------------------------------------------------------------ checkpoints
    def _maybe_checkpoint(self, state: MapState) -> None:
        due_by_count = state.map.seq - state.checkpoint_seq >= self.checkpoint_every_observations
        due_by_time = time.monotonic() - state.last_checkpoint_s >= self.checkpoint_every_s
        if due_by_count or due_by_time:
            self._schedule(state)

    def _checkpoints_due(self) -> None:
        """Checkpoint the maps whose last checkpoint is older than checkpoint_every_s (when
        idle)."""
        for state in list(self.maps.values()):
            if (
                state.failed is None
                and state.map.seq > state.checkpoint_seq
                and time.monotonic() - state.last_checkpoint_s >= self.checkpoint_every_s
            ):
                self._schedule(state)

    def _schedule(self, state: MapState) -> None:
        """Hand a checkpoint of this map to the checkpoint thread (in the writer thread)."""
        if state.checkpoint_scheduled or not self._scheduling:
            return
        state.checkpoint_scheduled = True
        try:
            self._checkpointer.submit(self._background_checkpoint, state)
        except RuntimeError:  # shut down meanwhile: the close checkpoints every map itself
            state.checkpoint_scheduled = False

    def _background_checkpoint(self, state: MapState) -> None:
        try:
            if self.maps.get(state.map_id) is state:
                self.checkpoint(state.map_id)
        except StoreError as error:  # the log still holds everything; the next one retries
            log.warning("%s", error)
        except Exception:  # noqa: BLE001 - the checkpoint thread must outlive any one map
            log.exception("checkpoint of map %r failed", state.map_id)
        finally:
            # a failing one is retried later, not at once
            state.last_checkpoint_s = time.monotonic()
            state.checkpoint_scheduled = False

    def checkpoint_all(self) -> None:
        """Every usable map (a failed one is left to the log, which the next start replays)."""
        for state in list(self.maps.values()):
            if state.failed is None:
                self.checkpoint(state.map_id)

    def checkpoint(self, map_id: str) -> None:
        """Changed blocks, the inventory, poses, the checkpoint seq and the log trim, in one
        transaction. Called in any thread but the writer's (which commits what this prepares)."""
        if threading.current_thread() is self._thread:
            raise RuntimeError(
                "a checkpoint is prepared outside the writer thread, which commits it"
            )
        state = self.state(map_id)
        with state.checkpoint_lock:
            state.check_usable()
            work = self._prepare(state)
            self.call(self._commit, state, work)
            if work is not None:
                with state.inventory.lock:
                    state.inventory.committed(work[-1])
                # The log's payloads up to the checkpoint are trimmed in pieces, each its own
                # transaction between ingest batches: trimming a steady fleet's 500 at once held
                # the writer for tens of ms (freeing their pages), and every ingest behind it.
                while self.call(self._trim_log, state, work[0]) == TRIM_OBSERVATIONS:
                    pass

    def _prepare(self, state: MapState) -> tuple | None:
        """(seq, block rows, objects, rows of the objects changed, ids of those gone, the
        inventory's marks of them) of a checkpoint of the map as it is; None if nothing changed
        since the last. The map's lock is held only to copy the changed rows."""
        since_seq = state.checkpoint_seq

        def changed_rows(semantic_map):
            if semantic_map.seq == since_seq:
                return None
            blocks = semantic_map.changed_blocks(since_seq=since_seq)
            return blocks, semantic_map.voxel_rows(blocks)

        with state.inventory.lock:
            seq, changed = state.refresh_inventory(self._agents_of(state.map_id), also=changed_rows)
            if changed is None:
                return None
            objects = state.inventory.objects()
            marks, changed_objects, gone_ids = state.inventory.changed_objects()
        blocks, voxel_rows = changed
        rows = [
            (state.map_id, *block, seq, count, payload)
            for block, payload, count in encode_blocks(voxel_rows.sorted())
        ]
        # a changed block with no voxel left (free space removed them all) loses its row
        emptied = {tuple(b) for b in blocks.tolist()} - {row[1:4] for row in rows}
        gone_blocks = [(state.map_id, *block) for block in sorted(emptied)]
        return (
            seq,
            rows,
            gone_blocks,
            objects,
            schema.object_rows(state, changed_objects),
            gone_ids,
            marks,
        )

    def _commit(self, state: MapState, work: tuple | None) -> None:
        """The checkpoint's one transaction (in the writer thread)."""
        map_id = state.map_id
        if self.maps.get(map_id) is not state:
            return  # deleted (or reloaded) meanwhile: nothing to write of it
        if work is None:
            if any(a.T_W_S is not None for a in state.agents.values()):
                with self.transaction(f"saving agent poses of map {map_id!r}") as c:
                    schema.write_poses(c, state)
            state.last_checkpoint_s = time.monotonic()
            return
        seq, rows, gone_blocks, objects, object_rows, gone_ids, _ = work
        with self.transaction(
            f"checkpoint of map {map_id!r}", "; the log still holds every observation"
        ) as c:
            c.executemany(
                "INSERT OR REPLACE INTO blocks (map_id, bi, bj, bk, seq, voxels, payload) VALUES "
                "(?, ?, ?, ?, ?, ?, ?)",
                rows,
            )
            c.executemany(
                "DELETE FROM blocks WHERE map_id = ? AND bi = ? AND bj = ? AND bk = ?", gone_blocks
            )
            schema.write_objects(c, map_id, object_rows, gone_ids)
            c.execute("UPDATE maps SET checkpoint_seq = ? WHERE id = ?", (seq, map_id))
            schema.write_poses(c, state)
        previous_seq, state.checkpoint_seq = state.checkpoint_seq, seq
        state.last_checkpoint_s = time.monotonic()
        state.objects = objects
        # Removals up to the checkpoint before this one are forgotten: those since it are what a
        # consumer a little behind (the delta stream, the inventory) may still ask for.
        with state.lock:
            state.map.forget_removals(previous_seq)

    def _trim_log(self, state: MapState, through_seq: int) -> int:
        """One piece of a checkpoint's log trim (in the writer thread); the payloads trimmed."""
        if self.maps.get(state.map_id) is not state:
            return 0  # deleted meanwhile: its rows are gone
        with self.transaction(
            f"trimming the log of map {state.map_id!r}", "; the next checkpoint trims it"
        ) as c:
            return schema.trim_log(c, state.map_id, through_seq, TRIM_OBSERVATIONS)

    def _agents_of(self, map_id: str):
        """agents_of(seqs) for the inventory, over the checkpoints' read-only connection."""

        def agents_of(seqs):
            with self._reader_lock:
                if self._reader is None:
                    self._reader = sqlite3.connect(
                        f"file:{self.path}?mode=ro", uri=True, check_same_thread=False
                    )
                return schema.agents_of(self._reader, map_id, seqs)

        return agents_of

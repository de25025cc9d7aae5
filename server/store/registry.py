"""`Store`: the registry of the maps of one SQLite file, and what callers may ask of them.

Reads run in the caller's thread (under the map's lock for the map itself); everything that
writes is handed to the writer thread (`tcsm.server.store.writer`).
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np

import tcsm.server.store.log_format as log_format
import tcsm.server.store.schema as schema
from tcsm.schemas.frame import MAX_CLASS_ID, Frame, ObservationError
from tcsm.schemas.voxels import VoxelObservation
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings
from tcsm.server.objects import DEFAULT_MIN_CONFIDENCE, MapObject, carry_over, objects_of_cloud
from tcsm.server.reduction import reduce_frame
from tcsm.server.store.claim import Claim
from tcsm.server.store.state import Ack, AgentInfo, MapExists, MapState, StoreError
from tcsm.server.store.writer import COMMIT_BUCKETS_S, Entry, Writer

DEFAULT_PATH = "tcsm.db"
SYNCHRONOUS = ("FULL", "NORMAL")
MAX_LABEL_CHARS = 200


class TooManyLabels(ValueError):
    """A registration that would pass the map's limit of label names."""


class LabelInUse(ValueError):
    """A label some voxels hold as their label cannot be retired."""


class Store:
    """The maps of one SQLite file, with a writer thread that logs, applies and checkpoints."""

    def __init__(
        self,
        path: str | Path = DEFAULT_PATH,
        *,
        synchronous: str = "FULL",
        checkpoint_every_observations: int = 500,
        checkpoint_every_s: float = 30.0,
    ) -> None:
        """Open the database at `path` (created if missing, its schema upgraded) and load every
        map in it.

        Arguments:
        - `path`: The database file (WAL mode: `-wal` and `-shm` files sit beside it); allowed: a
          file path.
        - `synchronous`: `FULL` syncs the log to disk at every commit, so an acknowledged
          observation survives a power cut. `NORMAL` syncs only at WAL checkpoints: faster, still
          safe against a crash of tcsm (`kill -9`), but a power cut or OS crash can lose the last
          acknowledged observations (never corrupt the file); allowed: `FULL`, `NORMAL`.
        - `checkpoint_every_observations`: Checkpoint a map after this many observations; allowed:
          >= 1.
        - `checkpoint_every_s`: Checkpoint a map with new observations after this many seconds;
          allowed: > 0."""
        synchronous = synchronous.upper()
        if synchronous not in SYNCHRONOUS:
            raise ValueError(
                f"synchronous must be one of {', '.join(SYNCHRONOUS)}, got {synchronous!r}"
            )
        self.path = Path(path)
        self.synchronous = synchronous
        # A map exists once it is in this dict: the writer adds a map's state whole and deletes it
        # first.
        self._maps: dict[str, MapState] = {}
        self._readers = threading.local()
        # every thread's, to close them on close()
        self._reader_connections: list[sqlite3.Connection] = []
        self._readers_lock = threading.Lock()
        # Before anything reads or writes the file: a second store on it changes nothing.
        self._claim = Claim(self.path)
        try:
            self._open(checkpoint_every_observations, checkpoint_every_s)
        except BaseException:
            self._claim.release()
            raise

    def _open(self, checkpoint_every_observations: int, checkpoint_every_s: float) -> None:
        if not self._claim.created and self.path.is_file() and self.path.stat().st_size == 0:
            # SQLite would take it as a new database and tcsm would serve no maps from a file that
            # perhaps held them: a truncated copy, a disk that filled while it was written.
            raise StoreError(
                f"{self.path} is an empty file, not a tcsm database (perhaps it was truncated); "
                f"restore it from a backup, or delete it to start with no maps"
            )
        schema.migrate(self.path)
        try:
            connection = self._connect()
            schema.ensure_signing_key(connection)
            for (map_id,) in connection.execute("SELECT id FROM maps ORDER BY id").fetchall():
                self._maps[map_id] = schema.read_state(connection, map_id)
        except sqlite3.Error as error:
            raise StoreError(f"cannot open {self.path}: {error}") from None
        self._writer = Writer(
            self.path,
            connection,
            self._maps,
            checkpoint_every_observations=checkpoint_every_observations,
            checkpoint_every_s=checkpoint_every_s,
        )

    def _connect(self) -> sqlite3.Connection:
        connection = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        connection.execute("PRAGMA journal_mode=WAL")
        connection.execute(f"PRAGMA synchronous={self.synchronous}")
        connection.execute("PRAGMA foreign_keys=ON")
        return connection

    @property
    def commits(self) -> int:
        """Ingest transactions committed so far (observations per commit shows group commit)."""
        return self._writer.commits

    def commit_durations(self) -> tuple[tuple[float, ...], list[int]]:
        """The ingest commits so far by duration: the buckets' upper bounds in seconds and the
        commits in each (one more count: slower than every bound)."""
        return COMMIT_BUCKETS_S, list(self._writer.commit_counts)

    def writer_stages(self) -> tuple[dict[str, float], int]:
        """Seconds the writer spent logging, committing (the fsync) and applying ingest batches,
        and the observations they logged, since the store opened."""
        return dict(self._writer.stage_seconds), self._writer.observations_logged

    # ------------------------------------------------------------------ maps
    def create_map(self, map_id: str, settings: MapSettings | None = None) -> None:
        """Create an empty map; MapExists if one of that id exists."""
        self._writer.call(self._create_map, map_id, settings or MapSettings())

    def delete_map(self, map_id: str) -> None:
        """Delete a map and everything stored of it."""
        self._writer.call(self._delete_map, map_id)

    def map_ids(self) -> list[str]:
        return sorted(self._maps.copy())  # a copy is atomic; the writer may be adding a map

    def settings(self, map_id: str) -> MapSettings:
        """A map's settings (KeyError naming the maps there are if there is no such map)."""
        return self._state(map_id).settings

    def checkpoint_seq(self, map_id: str) -> int:
        return self._state(map_id).checkpoint_seq

    def queue_depth(self, map_id: str) -> int:
        """Observations of this map queued and not yet answered."""
        state = self._maps.get(map_id)
        return state.pending if state is not None else 0

    # ------------------------------------------------------------------ ingest
    def ingest(
        self, map_id: str, observation: Frame | VoxelObservation, *, timeout_s: float = 60.0
    ) -> Ack:
        """Log, apply and acknowledge one observation; returns once it is durable."""
        return self.submit(map_id, observation).result(timeout=timeout_s)

    def submit(self, map_id: str, observation: Frame | VoxelObservation) -> Future:
        """Queue one observation; the future's result is its Ack (observations queued together are
        committed together). Its class ids must be registered labels of the map."""
        if not isinstance(observation, (Frame, VoxelObservation)):
            raise TypeError(
                f"ingest takes a Frame or a VoxelObservation, got {type(observation).__name__}"
            )
        future: Future = Future()
        try:
            state = self._state(map_id)
            if isinstance(observation, Frame):
                # Reduced here, in the caller's thread (numba releases the GIL), to the voxel
                # observation that is logged and applied: a tenth of the frame's bytes, and replay
                # is exact.
                observation = reduce_frame(observation, state.settings, state.structure_class_ids)
            # Encoded here too, off the writer thread; the writer applies what the log replays.
            payload, observation = log_format.log_form(observation)
        except (KeyError, ObservationError) as error:
            future.set_exception(error)
            return future
        state.pending += 1
        try:
            self._writer.put(Entry(map_id, observation, payload, future))
        except StoreError:
            state.pending -= 1
            raise
        return future

    # ------------------------------------------------------------------ agents
    def set_pose(
        self, map_id: str, agent_id: str, T_W_S: np.ndarray, stamp_s: float | None = None
    ) -> tuple[AgentInfo, int]:
        """Record an agent's pose heartbeat; the agent as it is now and its rank among the map's
        agents by id. Poses are kept in memory and written at checkpoints: a pose is superseded
        by the next one within seconds, so it is not worth an fsync."""
        state = self._state(map_id)
        info = state.agent(agent_id)
        info.set_pose(T_W_S, stamp_s, time.time())
        return info.copy(), state.agent_rank(agent_id)

    def set_online(self, map_id: str, agent_id: str, online: bool) -> None:
        """Whether an agent is up (its liveliness token), kept in memory only."""
        self._state(map_id).agent(agent_id).online = online

    def agents(self, map_id: str) -> list[AgentInfo]:
        """Every agent that posted an observation or a pose to this map, by id."""
        return [a.copy() for _, a in sorted(self._state(map_id).agents.items())]

    def add_listener(self, fn: Callable[[set[str]], None]) -> None:
        """Call fn(map ids) in the writer thread after each batch is applied; fn must not block."""
        self._writer.listeners.append(fn)

    def remove_listener(self, fn: Callable[[set[str]], None]) -> None:
        self._writer.listeners.remove(fn)

    # ------------------------------------------------------------------ labels and objects
    def register_labels(
        self, map_id: str, names: list[str], *, max_labels: int = MAX_CLASS_ID + 1
    ) -> list[int]:
        """Class ids of label names, registering new names (open vocabulary); kept in `labels`.
        TooManyLabels (nothing registered) if the map would hold more than `max_labels` names."""
        return self._writer.call(self._register_labels, map_id, list(names), max_labels)

    def retire_label(self, map_id: str, name: str) -> int:
        """Forget a label name that no voxel holds as its label (LabelInUse if some do; ValueError
        if
        the map has no such name); its class id is never given again. The class id retired."""
        return self._writer.call(self._retire_label, map_id, name)

    def labels(self, map_id: str) -> dict[int, str]:
        """The map's registered labels, class id -> name."""
        return dict(self._state(map_id).labels)  # replaced, never changed in place, by the writer

    def structure_class_ids(self, map_id: str) -> tuple[int, ...]:
        """The class ids of the map's labels named in palette.STRUCTURE_CLASSES."""
        return self._state(map_id).structure_class_ids

    def objects(self, map_id: str, label: int | str | None = None) -> list[MapObject]:
        """The object inventory of the last checkpoint, optionally of one class (id or name)."""
        state = self._state(map_id)
        found = state.objects
        if label is None:
            return list(found)
        wanted = (
            label
            if isinstance(label, int)
            else next((i for i, n in state.labels.items() if n == label), None)
        )
        return [o for o in found if o.label == wanted]

    def live_objects(
        self,
        map_id: str,
        label: int | None = None,
        *,
        min_confidence: float = DEFAULT_MIN_CONFIDENCE,
        max_voxels: int | None = None,
    ) -> tuple[list[MapObject], int]:
        """The objects of the map as it is now (of one class id if given) and the seq they reflect.
        Ids, first-seen seqs and agents carry over from the objects each replaces: at the default
        min_confidence from the inventory as it was before the change, at another from the
        inventory as it is now.

        At the default min_confidence this is the inventory the store keeps up to date from the
        blocks changed since it was last asked (`MapState.live_objects`); at another, the
        components are computed afresh from a snapshot of the map, outside the map's lock, from at
        most `max_voxels` qualifying voxels (ValueError beyond: that is the cost to bound)."""
        state = self._state(map_id)
        state.check_usable()
        if min_confidence == DEFAULT_MIN_CONFIDENCE:
            reader = self._reader()
            return state.live_objects(lambda seqs: schema.agents_of(reader, map_id, seqs), label)
        # a copy at memory speed; the rest without the lock
        snapshot = self.read(map_id, lambda m: m.snapshot())
        cloud = snapshot.voxels(label=label, min_confidence=min_confidence)
        if max_voxels is not None and len(cloud) > max_voxels:
            raise ValueError(
                f"objects at min_confidence {min_confidence} are computed from scratch from "
                f"{len(cloud)} voxels, "
                f"more than the limit of {max_voxels} (setting max_query_voxels); ask for one "
                "label, or at the "
                f"default min_confidence {DEFAULT_MIN_CONFIDENCE}, whose inventory the store keeps "
                "up to date"
            )
        objects = objects_of_cloud(cloud, state.settings.voxel_size_m)
        # Ids from the live inventory (not the last checkpoint's, which a new map has not got): the
        # same object keeps its id whichever confidence and label it is asked at.
        reader = self._reader()
        with state.inventory.lock:
            state.refresh_inventory(lambda seqs: schema.agents_of(reader, map_id, seqs))
            previous = state.inventory.objects(None)
        next_id = max((o.object_id for o in previous), default=0) + 1
        carry_over(
            objects,
            [o for o in previous if label is None or o.label == label],
            state.settings.voxel_size_m,
            next_id,
        )
        schema.add_agents(self._reader(), map_id, objects)
        return objects, cloud.seq

    # ------------------------------------------------------------------ reads
    def read(self, map_id: str, fn: Callable[[SemanticMap], Any]) -> Any:
        """Run fn(map) in this thread under the map's lock: it sees every acknowledged observation
        and no half-applied one. The writer waits meanwhile, so fn should only copy what its
        query needs (the voxels of a box, of a label) and leave the work to after."""
        state = self._state(map_id)
        with state.lock:
            # under the lock: a failed apply marks the map before letting it go
            state.check_usable()
            return fn(state.map)

    def signing_key(self) -> bytes:
        """The server's private signing key (made with the database; tcsm.schemas.signing)."""
        (key,) = self._reader().execute("SELECT signing_key FROM server WHERE id = 1").fetchone()
        return bytes(key)

    def _reader(self) -> sqlite3.Connection:
        """This thread's read-only connection (WAL readers never block the writer)."""
        connection = getattr(self._readers, "connection", None)
        if connection is None:
            connection = sqlite3.connect(
                f"file:{self.path}?mode=ro", uri=True, check_same_thread=False
            )
            self._readers.connection = connection
            with self._readers_lock:
                self._reader_connections.append(connection)
        return connection

    # ------------------------------------------------------------------ lifecycle
    def checkpoint(self, map_id: str | None = None) -> None:
        """Write the changed blocks of one map (or all) and trim their log, now (prepared in this
        thread, committed by the writer's)."""
        if map_id is None:
            self._writer.checkpoint_all()
        else:
            self._writer.checkpoint(map_id)

    def close(self) -> None:
        """Checkpoint every map and stop the writer thread (clean shutdown). If the checkpoint
        fails (a full or read-only disk), the store still closes and the error is raised: the log
        holds every acknowledged observation, and the next start replays it."""
        if self._writer.closed:
            return
        failure = None
        self._writer.stop_checkpoints()
        try:
            self._writer.checkpoint_all()
        except StoreError as error:
            failure = error
        self._writer.stop()
        # SQLite removes the -wal when the last connection closes, not before: close the readers
        # (one per thread that read), then fold the log into the file and truncate it.
        with self._readers_lock:
            for connection in self._reader_connections:
                connection.close()
            self._reader_connections.clear()
        try:
            self._writer.connection.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        except sqlite3.Error as error:  # a full disk: the log stays, and the next start replays it
            failure = failure or StoreError(f"cannot checkpoint the log of {self.path}: {error}")
        self._writer.connection.close()
        self._claim.release()
        if failure is not None:
            raise failure

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _state(self, map_id: str) -> MapState:
        try:
            return self._maps[map_id]
        except KeyError:
            raise KeyError(
                f"no map {map_id!r}; maps: {', '.join(sorted(self._maps.copy())) or 'none'}"
            ) from None

    # ------------------------------------------------------------------ run by the writer thread
    def _create_map(self, map_id: str, settings: MapSettings) -> None:
        if map_id in self._maps:
            raise MapExists(f"map {map_id!r} exists already")
        with self._writer.transaction(f"creating map {map_id!r}") as c:
            schema.insert_map(c, map_id, settings)
        self._maps[map_id] = MapState.empty(map_id, settings, time.monotonic())

    def _delete_map(self, map_id: str) -> None:
        self._state(map_id)
        with self._writer.transaction(f"deleting map {map_id!r}") as c:
            schema.delete_map_rows(c, map_id)
        del self._maps[map_id]

    def _retire_label(self, map_id: str, name: str) -> int:
        state = self._state(map_id)
        by_name = {n: i for i, n in state.labels.items()}
        if name not in by_name:
            raise ValueError(f"map {map_id!r} has no label {name!r}")
        class_id = by_name[name]
        # (the writer's thread is the one that changes the map: its counts hold still here)
        held = state.map.counts().per_class.get(class_id, 0)
        if held:
            raise LabelInUse(
                f"{held} voxels of map {map_id!r} are labelled {name!r}; a label is retired only "
                "once no voxel holds it as its label"
            )
        with self._writer.transaction(f"retiring label {name!r} of map {map_id!r}") as c:
            c.execute(
                "UPDATE labels SET name = NULL WHERE map_id = ? AND class_id = ?",
                (map_id, class_id),
            )
        state.retired = state.retired | {class_id}
        state.set_labels({i: n for i, n in state.labels.items() if i != class_id})
        return class_id

    def _register_labels(self, map_id: str, names: list[str], max_labels: int) -> list[int]:
        state = self._state(map_id)
        for name in names:
            if not isinstance(name, str) or not name.strip() or len(name) > MAX_LABEL_CHARS:
                raise ValueError(
                    f"a label name must be a non-empty string of at most {MAX_LABEL_CHARS} "
                    f"characters, got {name!r}"
                )
        by_name = {n: i for i, n in state.labels.items()}
        new = [n for n in dict.fromkeys(names) if n not in by_name]
        if len(by_name) + len(new) > max_labels:
            raise TooManyLabels(
                f"map {map_id!r} holds {len(by_name)} labels and {len(new)} new would pass its "
                f"limit of {max_labels} (setting max_labels)"
            )
        if new:
            # After every id in use, named or not, so a name never takes an id frames already use.
            used = set(state.labels) | state.retired | set(state.map.counts().per_class)
            next_id = max(used, default=-1) + 1
            if next_id + len(new) > MAX_CLASS_ID + 1:
                raise ValueError(
                    f"map {map_id!r} has no class ids left for {len(new)} new label(s)"
                )
            rows = [(map_id, next_id + k, name) for k, name in enumerate(new)]
            with self._writer.transaction(f"registering labels of map {map_id!r}") as c:
                c.executemany("INSERT INTO labels (map_id, class_id, name) VALUES (?, ?, ?)", rows)
            table = dict(state.labels)
            for _, class_id, name in rows:
                table[class_id] = name
                by_name[name] = class_id
            state.set_labels(table)
        return [by_name[n] for n in names]

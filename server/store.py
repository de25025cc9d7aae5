"""The store: every map lives in one SQLite file and survives kill -9 and restarts.

ARCHITECTURE.md "Persistence": one database file, WAL, `synchronous=FULL` by default, one writer
thread, schema created and upgraded by sqlite-utils migrations. Tables:
- `maps`: settings, the current seq and the seq of the last checkpoint;
- `labels`: each map's open vocabulary (class id <-> name);
- `blocks`: the map at its last checkpoint, one compressed payload per 8x8x8 block
  (`tcsm.server.serializer`);
- `observations`: the log. Every accepted observation gets a row (map, seq, agent, agent_seq)
  that stays, so a retry is recognised for ever; its payload (the msgpack wire form of its voxel
  observation: frames are reduced to theirs before logging, a tenth of the bytes, applied and
  replayed identically) is kept until a checkpoint has written its effect into `blocks`;
- `agents`: per map and agent, the last seq, last stamp and number of observations;
- `objects`: the object inventory at the last checkpoint (`tcsm.server.objects`): per object its
  class, centroid, bounding box, mean and max confidence, voxels, first and last seen seq and
  the agents that saw it (a JSON list). `sqlite-utils query tcsm.db "select * from objects where
  label = 'tv_monitor'"` answers "where is the TV?".

Write path: `ingest` hands the observation to the writer thread, which takes every observation
waiting (group commit), and in one transaction logs each under the map's next seq; after the
commit it applies them to the in-memory maps and only then acknowledges each with its seq. So an
acknowledged observation is on disk, and one that is not acknowledged is either wholly logged or
absent: start-up loads the blocks and replays the log after the checkpoint, in seq order.

Every map is written only by the writer thread, which holds the map's lock while it applies a
batch; `read` runs a function on a map under that lock in the caller's thread, so no reader sees a
half-applied observation, readers never wait for a commit's fsync, and readers of different maps
run in parallel (numba's kernels release the GIL).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import sqlite_utils
from sqlite_utils.migrations import Migrations

from tcsm.schemas.codec import packb, unpackb
from tcsm.schemas.frame import MAX_CLASS_ID, Frame, ObservationError
from tcsm.schemas.voxels import VoxelObservation, observation_from_wire
from tcsm.server.map import MapSettings, SemanticMap, reduce_frame
from tcsm.server.objects import DEFAULT_MIN_CONFIDENCE, MapObject, carry_over, find_objects
from tcsm.server.serializer import concatenate, decode_block, encode_blocks

DEFAULT_PATH = "tcsm.db"
SYNCHRONOUS = ("FULL", "NORMAL")
MAX_GROUP = 64  # observations per transaction at most
TRAIL_POSES = 300
MIGRATION_SET = "tcsm"
log = logging.getLogger("tcsm.store")

migrations = Migrations(MIGRATION_SET)


@migrations()
def m001_initial(db: sqlite_utils.Database) -> None:
    db["maps"].create({
        "id": str, "voxel_size_m": float, "rule": str, "gamma": float, "max_classes": int,
        "seq": int, "checkpoint_seq": int, "created_s": float,
    }, pk="id", not_null={"voxel_size_m", "rule", "gamma", "max_classes", "seq", "checkpoint_seq"})
    db["labels"].create({"map_id": str, "class_id": int, "name": str}, pk=("map_id", "class_id"),
                        foreign_keys=[("map_id", "maps", "id")])
    db["labels"].create_index(["map_id", "name"], unique=True)
    db["blocks"].create({
        "map_id": str, "bi": int, "bj": int, "bk": int, "seq": int, "voxels": int, "payload": bytes,
    }, pk=("map_id", "bi", "bj", "bk"), foreign_keys=[("map_id", "maps", "id")])
    db["observations"].create({
        "map_id": str, "seq": int, "agent_id": str, "agent_seq": int, "stamp_s": float, "kind": str,
        "received_s": float, "payload": bytes,
    }, pk=("map_id", "seq"), foreign_keys=[("map_id", "maps", "id")])
    db["observations"].create_index(["map_id", "agent_id", "agent_seq"], unique=True)
    db["agents"].create({
        "map_id": str, "agent_id": str, "last_seq": int, "last_stamp_s": float, "observations": int,
    }, pk=("map_id", "agent_id"), foreign_keys=[("map_id", "maps", "id")])


@migrations()
def m002_objects(db: sqlite_utils.Database) -> None:
    db["objects"].create({
        "map_id": str, "object_id": int, "label_id": int, "label": str,
        "x": float, "y": float, "z": float, "min_x": float, "min_y": float, "min_z": float,
        "max_x": float, "max_y": float, "max_z": float, "mean_confidence": float, "max_confidence": float,
        "voxels": int, "first_seen_seq": int, "last_seen_seq": int, "agents": str,
    }, pk=("map_id", "object_id"), foreign_keys=[("map_id", "maps", "id")])
    db["objects"].create_index(["map_id", "label"])


@migrations()
def m003_agent_poses(db: sqlite_utils.Database) -> None:
    db["agents"].add_column("last_seen_s", float)
    db["agents"].add_column("pose", str)  # JSON: the 16 numbers of T_W_S, row-major
    db["agents"].add_column("pose_stamp_s", float)


KNOWN_MIGRATIONS = ("m001_initial", "m002_objects", "m003_agent_poses")
OBJECT_COLUMNS = ("map_id", "object_id", "label_id", "label", "x", "y", "z", "min_x", "min_y", "min_z", "max_x",
                  "max_y", "max_z", "mean_confidence", "max_confidence", "voxels", "first_seen_seq",
                  "last_seen_seq", "agents")


class StoreError(RuntimeError):
    """The store cannot do what was asked (disk full or read-only, newer schema, ...); nothing was
    written and the maps in memory are as they were."""


@dataclasses.dataclass(frozen=True)
class Ack:
    """The store's answer to an ingest: the observation's seq, durable on disk."""

    map_id: str
    seq: int
    duplicate: bool  # a retry of an observation logged before: nothing changed
    voxels_updated: int = 0


@dataclasses.dataclass
class AgentInfo:
    """What the map knows of one agent: its last pose, when it was last heard from, its work."""

    agent_id: str
    observations: int = 0
    last_seq: int = 0  # the map seq of its last observation (0: none yet)
    last_stamp_s: float | None = None  # the agent's own stamp of its last observation
    last_seen_s: float | None = None  # server wall time of its last observation or pose
    T_W_S: list[list[float]] | None = None
    pose_stamp_s: float | None = None
    online: bool = False  # holds a liveliness token (zenoh); not stored
    # Its last TRAIL_POSES positions (x, y, z) from frames and poses, in memory only: the dashboard's trails.
    trail_W: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=TRAIL_POSES))


@dataclasses.dataclass
class _Entry:
    map_id: str
    observation: Frame | VoxelObservation
    future: Future


class Store:
    """The maps of one SQLite file, with a writer thread that logs, applies and checkpoints."""

    def __init__(self, path: str | Path = DEFAULT_PATH, *, synchronous: str = "FULL",
                 checkpoint_every_observations: int = 500, checkpoint_every_s: float = 30.0) -> None:
        synchronous = synchronous.upper()
        if synchronous not in SYNCHRONOUS:
            raise ValueError(f"synchronous must be one of {', '.join(SYNCHRONOUS)}, got {synchronous!r}")
        self.path = Path(path)
        self.synchronous = synchronous
        self.checkpoint_every_observations = checkpoint_every_observations
        self.checkpoint_every_s = checkpoint_every_s
        self._maps: dict[str, SemanticMap] = {}
        self._labels: dict[str, dict[int, str]] = {}
        self._objects: dict[str, list[MapObject]] = {}
        self._settings: dict[str, MapSettings] = {}  # read by callers' threads, written by the writer
        self._checkpoint_seq: dict[str, int] = {}
        self._last_checkpoint_s: dict[str, float] = {}
        self._locks: dict[str, threading.Lock] = {}  # held by the writer while it applies, by readers
        self._agents: dict[str, dict[str, AgentInfo]] = {}
        self._pending: dict[str, int] = {}  # observations queued per map, not yet answered
        self._readers = threading.local()
        self._listeners: list[Callable[[set[str]], None]] = []
        self._queue: queue.Queue = queue.Queue()
        self._closed = False
        self.commits = 0  # ingest transactions committed (observations per commit shows group commit)
        self._migrate()
        try:
            self._connection = self._connect()
            self._load()
        except sqlite3.Error as error:
            raise StoreError(f"cannot open {self.path}: {error}") from None
        self._thread = threading.Thread(target=self._run, name="tcsm-store-writer", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ opening
    def _migrate(self) -> None:
        try:
            db = sqlite_utils.Database(self.path)
            applied = {m.name for m in migrations.applied(db)}
            newer = sorted(applied - set(KNOWN_MIGRATIONS))
            if newer:
                raise StoreError(
                    f"{self.path} was written by a newer tcsm (schema migration {', '.join(newer)} is unknown "
                    f"to this version); upgrade tcsm to open it"
                )
            db.execute("PRAGMA journal_mode=WAL")
            migrations.apply(db)
            db.close()
        except sqlite3.Error as error:
            raise StoreError(f"cannot open {self.path}: {error}") from None

    def _connect(self) -> sqlite3.Connection:
        connection = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        connection.execute("PRAGMA journal_mode=WAL")
        connection.execute(f"PRAGMA synchronous={self.synchronous}")
        connection.execute("PRAGMA foreign_keys=ON")
        return connection

    def _load(self) -> None:
        """Every map: its blocks, then the log after its checkpoint, in seq order."""
        c = self._connection
        for map_id in [row[0] for row in c.execute("SELECT id FROM maps ORDER BY id")]:
            semantic_map, checkpoint_seq = read_map(c, map_id)
            self._maps[map_id] = semantic_map
            self._settings[map_id] = semantic_map.settings
            self._labels[map_id] = dict(c.execute("SELECT class_id, name FROM labels WHERE map_id = ?", (map_id,)))
            self._objects[map_id] = [_object_from_row(row) for row in c.execute(
                f"SELECT {', '.join(OBJECT_COLUMNS)} FROM objects WHERE map_id = ?", (map_id,))]
            self._checkpoint_seq[map_id] = checkpoint_seq
            self._last_checkpoint_s[map_id] = time.monotonic()
            self._locks[map_id] = threading.Lock()
            self._agents[map_id] = {row[0]: AgentInfo(row[0], row[1], row[2], row[3], row[4],
                                                      json.loads(row[5]) if row[5] else None, row[6])
                                    for row in c.execute(
                "SELECT agent_id, observations, last_seq, last_stamp_s, last_seen_s, pose, pose_stamp_s "
                "FROM agents WHERE map_id = ?", (map_id,))}

    # ------------------------------------------------------------------ API
    def create_map(self, map_id: str, settings: MapSettings | None = None) -> None:
        """Create an empty map; StoreError if one of that id exists."""
        self._call(self._create_map, map_id, settings or MapSettings())

    def delete_map(self, map_id: str) -> None:
        """Delete a map and everything stored of it."""
        self._call(self._delete_map, map_id)

    def map_ids(self) -> list[str]:
        return sorted(self._settings.copy())  # a copy is atomic; the writer may be adding a map

    def ingest(self, map_id: str, observation: Frame | VoxelObservation, *, timeout_s: float = 60.0) -> Ack:
        """Log, apply and acknowledge one observation; returns once it is durable."""
        return self.submit(map_id, observation).result(timeout=timeout_s)

    def submit(self, map_id: str, observation: Frame | VoxelObservation) -> Future:
        """Queue one observation; the future's result is its Ack (observations queued together are
        committed together)."""
        if not isinstance(observation, (Frame, VoxelObservation)):
            raise TypeError(f"ingest takes a Frame or a VoxelObservation, got {type(observation).__name__}")
        future: Future = Future()
        if isinstance(observation, Frame):
            # Reduced here, in the caller's thread (numba releases the GIL), to the voxel observation
            # that is logged and applied: a tenth of the frame's bytes, and replay is exact.
            settings = self._settings.get(map_id)
            if settings is None:
                future.set_exception(KeyError(f"no map {map_id!r}"))
                return future
            try:
                observation = reduce_frame(observation, settings)
            except ObservationError as error:
                future.set_exception(error)
                return future
        self._pending[map_id] = self._pending.get(map_id, 0) + 1
        try:
            self._put(_Entry(map_id, observation, future))
        except StoreError:
            self._pending[map_id] -= 1
            raise
        return future

    def queue_depth(self, map_id: str) -> int:
        """Observations of this map queued and not yet answered."""
        return self._pending.get(map_id, 0)

    def settings(self, map_id: str) -> MapSettings:
        """A map's settings (KeyError naming the maps there are if there is no such map)."""
        try:
            return self._settings[map_id]
        except KeyError:
            raise KeyError(f"no map {map_id!r}; maps: {', '.join(sorted(self._settings)) or 'none'}") from None

    def checkpoint_seq(self, map_id: str) -> int:
        self.settings(map_id)
        return self._checkpoint_seq[map_id]

    def set_pose(self, map_id: str, agent_id: str, T_W_S: np.ndarray, stamp_s: float | None = None) -> AgentInfo:
        """Record an agent's pose heartbeat. Poses are kept in memory and written at checkpoints:
        a pose is superseded by the next one within seconds, so it is not worth an fsync."""
        self.settings(map_id)
        agents = self._agents[map_id]
        info = agents.get(agent_id)
        if info is None:
            info = agents.setdefault(agent_id, AgentInfo(agent_id))
        info.T_W_S = np.asarray(T_W_S, dtype=np.float64).reshape(4, 4).tolist()
        info.pose_stamp_s = stamp_s
        info.last_seen_s = time.time()
        info.trail_W.append([row[3] for row in info.T_W_S[:3]])
        return dataclasses.replace(info, trail_W=collections.deque(info.trail_W))

    def set_online(self, map_id: str, agent_id: str, online: bool) -> None:
        """Whether an agent is up (its liveliness token), kept in memory only."""
        self.settings(map_id)
        agents = self._agents[map_id]
        (agents.get(agent_id) or agents.setdefault(agent_id, AgentInfo(agent_id))).online = online

    def add_listener(self, fn: Callable[[set[str]], None]) -> None:
        """Call fn(map ids) in the writer thread after each batch is applied; fn must not block."""
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[set[str]], None]) -> None:
        self._listeners.remove(fn)

    def agents(self, map_id: str) -> list[AgentInfo]:
        """Every agent that posted an observation or a pose to this map, by id."""
        self.settings(map_id)
        return [dataclasses.replace(a, trail_W=collections.deque(a.trail_W)) for _, a in sorted(self._agents[map_id].items())]

    def register_labels(self, map_id: str, names: list[str]) -> list[int]:
        """Class ids of label names, registering new names (open vocabulary); kept in `labels`."""
        return self._call(self._register_labels, map_id, list(names))

    def labels(self, map_id: str) -> dict[int, str]:
        """The map's registered labels, class id -> name."""
        self.settings(map_id)
        return dict(self._labels[map_id])  # replaced, never changed in place, by the writer

    def objects(self, map_id: str, label: int | str | None = None) -> list[MapObject]:
        """The object inventory of the last checkpoint, optionally of one class (id or name)."""
        def select() -> list[MapObject]:
            found = self._objects[self._map_id(map_id)]
            if label is None:
                return list(found)
            names = self._labels[map_id]
            wanted = label if isinstance(label, int) else next((i for i, n in names.items() if n == label), None)
            return [o for o in found if o.label == wanted]
        return self._call(select)

    def live_objects(self, map_id: str, label: int | None = None, *,
                     min_confidence: float = DEFAULT_MIN_CONFIDENCE) -> tuple[list[MapObject], int]:
        """The objects of the map as it is now (of one class id if given) and the seq they reflect.
        Ids, first-seen seqs and agents carry over from the last checkpoint's inventory; objects
        new since then get ids the next checkpoint will give them if nothing else appears."""
        def select(semantic_map: SemanticMap):
            return find_objects(semantic_map, label=label, min_confidence=min_confidence), semantic_map.seq
        objects, seq = self.read(map_id, select)
        previous = self._objects.get(map_id, [])
        next_id = max((o.object_id for o in previous), default=0) + 1
        carry_over(objects, [o for o in previous if label is None or o.label == label],
                   self._settings[map_id].voxel_size_m, next_id)
        reader = self._reader()
        self._add_agents(reader, map_id, objects)
        return objects, seq

    def _reader(self) -> sqlite3.Connection:
        """This thread's read-only connection (WAL readers never block the writer)."""
        connection = getattr(self._readers, "connection", None)
        if connection is None:
            connection = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, check_same_thread=False)
            self._readers.connection = connection
        return connection

    def read(self, map_id: str, fn: Callable[[SemanticMap], Any]) -> Any:
        """Run fn(map) in this thread under the map's lock: it sees every acknowledged observation
        and no half-applied one."""
        semantic_map = self._map(map_id)
        with self._locks[map_id]:
            return fn(semantic_map)

    def checkpoint(self, map_id: str | None = None) -> None:
        """Write the changed blocks of one map (or all) and trim their log, now."""
        self._call(self._checkpoint_all if map_id is None else (lambda: self._checkpoint(map_id)))

    def close(self) -> None:
        """Checkpoint every map and stop the writer thread (clean shutdown). If the checkpoint
        fails (a full or read-only disk), the store still closes and the error is raised: the log
        holds every acknowledged observation, and the next start replays it."""
        if self._closed:
            return
        failure = None
        try:
            self._call(self._checkpoint_all)
        except StoreError as error:
            failure = error
        self._closed = True
        self._queue.put(None)
        self._thread.join()
        self._connection.close()
        if failure is not None:
            raise failure

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ writer thread
    def _put(self, item) -> None:
        if self._closed:
            raise StoreError("the store is closed")
        self._queue.put(item)

    def _call(self, fn: Callable, *args) -> Any:
        future: Future = Future()
        self._put((fn, args, future))
        return future.result()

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
                continue
            # Group commit: every observation already waiting joins this transaction.
            batch, item = [item], None
            while len(batch) < MAX_GROUP:
                try:
                    following = self._queue.get_nowait()
                except queue.Empty:
                    break
                if not isinstance(following, _Entry):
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
            if item is None and self._closed:
                return

    def _map_id(self, map_id: str) -> str:
        self._map(map_id)
        return map_id

    def _label_table(self, map_id: str) -> dict[int, str]:
        self._map(map_id)
        return self._labels[map_id]

    def _register_labels(self, map_id: str, names: list[str]) -> list[int]:
        table = self._label_table(map_id)
        for name in names:
            if not isinstance(name, str) or not name.strip() or len(name) > 200:
                raise ValueError(f"a label name must be a non-empty string of at most 200 characters, got {name!r}")
        by_name = {n: i for i, n in table.items()}
        new = [n for n in dict.fromkeys(names) if n not in by_name]
        if new:
            # After every id in use, named or not, so a name never takes an id frames already use.
            used = set(table) | set(self._maps[map_id].counts().per_class)
            next_id = max(used, default=-1) + 1
            if next_id + len(new) > MAX_CLASS_ID + 1:
                raise ValueError(f"map {map_id!r} has no class ids left for {len(new)} new label(s)")
            rows = [(map_id, next_id + k, name) for k, name in enumerate(new)]
            with self._transaction(f"registering labels of map {map_id!r}") as c:
                c.executemany("INSERT INTO labels (map_id, class_id, name) VALUES (?, ?, ?)", rows)
            table = dict(table)
            for _, class_id, name in rows:
                table[class_id] = name
                by_name[name] = class_id
            self._labels[map_id] = table
        return [by_name[n] for n in names]

    def _map(self, map_id: str) -> SemanticMap:
        try:
            return self._maps[map_id]
        except KeyError:
            raise KeyError(f"no map {map_id!r}; maps: {', '.join(sorted(self._maps)) or 'none'}") from None

    def _ingest(self, batch: list[_Entry]) -> None:
        """One transaction for the whole batch, then apply, then acknowledge."""
        try:
            self._ingest_batch(batch)
        finally:
            for entry in batch:
                self._pending[entry.map_id] -= 1

    def _ingest_batch(self, batch: list[_Entry]) -> None:
        accepted: list[tuple[_Entry, int]] = []
        duplicates: list[tuple[_Entry, int]] = []
        next_seq = {map_id: m.seq + 1 for map_id, m in self._maps.items()}
        seen: dict[tuple, int] = {}
        c = self._connection
        try:
            c.execute("BEGIN IMMEDIATE")
            for entry in batch:
                obs = entry.observation
                try:
                    semantic_map = self._map(entry.map_id)
                    semantic_map.check(obs)
                except (KeyError, ObservationError) as error:
                    entry.future.set_exception(error)
                    continue
                key = (entry.map_id, obs.agent_id, obs.agent_seq)
                row = seen.get(key)
                if row is None:
                    found = c.execute(
                        "SELECT seq FROM observations WHERE map_id = ? AND agent_id = ? AND agent_seq = ?",
                        key).fetchone()
                    row = found[0] if found else None
                if row is not None:
                    duplicates.append((entry, row))
                    continue
                seq = next_seq[entry.map_id]
                next_seq[entry.map_id] = seq + 1
                seen[key] = seq
                c.execute(
                    "INSERT INTO observations (map_id, seq, agent_id, agent_seq, stamp_s, kind, received_s, payload) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (entry.map_id, seq, obs.agent_id, obs.agent_seq, obs.stamp_s,
                     "voxels", time.time(), packb(obs.to_wire())))
                c.execute(
                    "INSERT INTO agents (map_id, agent_id, last_seq, last_stamp_s, last_seen_s, observations) "
                    "VALUES (?, ?, ?, ?, ?, 1) ON CONFLICT (map_id, agent_id) DO UPDATE SET "
                    "last_seq = excluded.last_seq, last_stamp_s = excluded.last_stamp_s, "
                    "last_seen_s = excluded.last_seen_s, observations = observations + 1",
                    (entry.map_id, obs.agent_id, seq, obs.stamp_s, time.time()))
                accepted.append((entry, seq))
            for map_id in {entry.map_id for entry, _ in accepted}:
                c.execute("UPDATE maps SET seq = ? WHERE id = ?", (next_seq[map_id] - 1, map_id))
            c.execute("COMMIT")
            self.commits += 1
        except sqlite3.Error as error:
            self._rollback()
            failure = StoreError(f"could not log {len(batch)} observation(s) in {self.path}: {error}; "
                                 "nothing was written")
            for entry in batch:
                if not entry.future.done():
                    entry.future.set_exception(failure)
            return
        now = time.time()
        for entry, seq in accepted:
            with self._locks[entry.map_id]:
                result = self._maps[entry.map_id].integrate(entry.observation, seq=seq)
            obs = entry.observation
            agents = self._agents[entry.map_id]
            info = agents.get(obs.agent_id) or agents.setdefault(obs.agent_id, AgentInfo(obs.agent_id))
            info.observations += 1
            info.last_seq, info.last_stamp_s, info.last_seen_s = seq, obs.stamp_s, now
            if isinstance(obs, Frame):  # a frame says where its camera was: the agent's latest pose
                info.T_W_S, info.pose_stamp_s = obs.T_W_S.tolist(), obs.stamp_s
                info.trail_W.append(obs.T_W_S[:3, 3].tolist())
            entry.future.set_result(Ack(entry.map_id, seq, False, result.voxels_updated))
        for entry, seq in duplicates:
            entry.future.set_result(Ack(entry.map_id, seq, True))
        applied = {entry.map_id for entry, _ in accepted}
        if applied:
            for listener in list(self._listeners):
                listener(applied)
        for map_id in {entry.map_id for entry, _ in accepted}:
            self._maybe_checkpoint(map_id)

    @contextmanager
    def _transaction(self, what: str, hint: str = ""):
        """BEGIN IMMEDIATE ... COMMIT; on any SQLite error roll back and raise StoreError."""
        c = self._connection
        try:
            c.execute("BEGIN IMMEDIATE")
            yield c
            c.execute("COMMIT")
        except sqlite3.Error as error:
            self._rollback()
            raise StoreError(f"{what} failed in {self.path}: {error}{hint}") from None

    def _rollback(self) -> None:
        try:
            self._connection.execute("ROLLBACK")
        except sqlite3.Error:
            pass  # no transaction was open

    def _maybe_checkpoint(self, map_id: str) -> None:
        semantic_map = self._maps[map_id]
        due_by_count = semantic_map.seq - self._checkpoint_seq[map_id] >= self.checkpoint_every_observations
        due_by_time = time.monotonic() - self._last_checkpoint_s[map_id] >= self.checkpoint_every_s
        if due_by_count or due_by_time:
            self._checkpoint(map_id)

    def _checkpoints_due(self) -> None:
        """Checkpoint the maps whose last checkpoint is older than checkpoint_every_s (when idle)."""
        for map_id, semantic_map in list(self._maps.items()):
            if (semantic_map.seq > self._checkpoint_seq[map_id]
                    and time.monotonic() - self._last_checkpoint_s[map_id] >= self.checkpoint_every_s):
                try:
                    self._checkpoint(map_id)
                except StoreError as error:  # the log still holds everything; the next one retries
                    log.warning("%s", error)

    def _checkpoint_all(self) -> None:
        for map_id in list(self._maps):
            self._checkpoint(map_id)

    def _checkpoint(self, map_id: str) -> None:
        """Changed blocks, the checkpoint seq and the log trim, in one transaction."""
        semantic_map = self._map(map_id)
        since = self._checkpoint_seq[map_id]
        if semantic_map.seq == since:
            if any(a.T_W_S is not None for a in self._agents[map_id].values()):
                with self._transaction(f"saving agent poses of map {map_id!r}") as c:
                    self._write_poses(c, map_id)
            self._last_checkpoint_s[map_id] = time.monotonic()
            return
        rows = [(map_id, *block, semantic_map.seq, count, payload) for block, payload, count in
                encode_blocks(semantic_map.voxel_state(semantic_map.changed_blocks(since_seq=since)))]
        objects = self._inventory(map_id)
        with self._transaction(f"checkpoint of map {map_id!r}", "; the log still holds every observation") as c:
            c.executemany(
                "INSERT OR REPLACE INTO blocks (map_id, bi, bj, bk, seq, voxels, payload) VALUES (?, ?, ?, ?, ?, ?, ?)",
                rows)
            c.execute("DELETE FROM objects WHERE map_id = ?", (map_id,))
            c.executemany(f"INSERT INTO objects ({', '.join(OBJECT_COLUMNS)}) VALUES ({', '.join('?' * len(OBJECT_COLUMNS))})",
                          [self._object_row(map_id, o) for o in objects])
            c.execute("UPDATE maps SET checkpoint_seq = ? WHERE id = ?", (semantic_map.seq, map_id))
            self._write_poses(c, map_id)
            c.execute("UPDATE observations SET payload = NULL WHERE map_id = ? AND seq <= ? AND payload IS NOT NULL",
                      (map_id, semantic_map.seq))
        self._checkpoint_seq[map_id] = semantic_map.seq
        self._last_checkpoint_s[map_id] = time.monotonic()
        self._objects[map_id] = objects

    def _write_poses(self, c: sqlite3.Connection, map_id: str) -> None:
        c.executemany(
            "INSERT INTO agents (map_id, agent_id, last_seq, last_stamp_s, last_seen_s, observations, pose, "
            "pose_stamp_s) VALUES (?, ?, 0, NULL, ?, 0, ?, ?) ON CONFLICT (map_id, agent_id) DO UPDATE SET "
            "last_seen_s = max(coalesce(last_seen_s, 0), excluded.last_seen_s), pose = excluded.pose, "
            "pose_stamp_s = excluded.pose_stamp_s",
            [(map_id, a.agent_id, a.last_seen_s, json.dumps(a.T_W_S), a.pose_stamp_s)
             for a in self._agents[map_id].values() if a.T_W_S is not None])

    def _inventory(self, map_id: str) -> list[MapObject]:
        """This checkpoint's objects: ids, first-seen seqs and agents carried over from the last."""
        semantic_map = self._maps[map_id]
        objects = find_objects(semantic_map)
        previous = self._objects[map_id]
        next_id = max((o.object_id for o in previous), default=0) + 1
        carry_over(objects, previous, semantic_map.settings.voxel_size_m, next_id)
        self._add_agents(self._connection, map_id, objects)
        return objects

    @staticmethod
    def _add_agents(connection: sqlite3.Connection, map_id: str, objects: list[MapObject]) -> None:
        """Add to each object the agents of the observations that last saw its voxels."""
        seqs = sorted({int(s) for o in objects for s in o.voxel_seqs})
        agent_of: dict[int, str] = {}
        for start in range(0, len(seqs), 500):
            chunk = seqs[start:start + 500]
            agent_of.update(connection.execute(
                f"SELECT seq, agent_id FROM observations WHERE map_id = ? AND seq IN ({', '.join('?' * len(chunk))})",
                (map_id, *chunk)))
        for o in objects:
            o.agents = sorted(set(o.agents) | {agent_of[int(s)] for s in o.voxel_seqs if int(s) in agent_of})

    def _object_row(self, map_id: str, o: MapObject) -> tuple:
        return (map_id, o.object_id, o.label, self._labels[map_id].get(o.label), *o.centroid_W.tolist(),
                *o.bbox_min_W.tolist(), *o.bbox_max_W.tolist(), o.mean_confidence, o.max_confidence, o.voxels,
                o.first_seen_seq, o.last_seen_seq, json.dumps(o.agents))

    def _create_map(self, map_id: str, settings: MapSettings) -> None:
        if map_id in self._maps:
            raise StoreError(f"map {map_id!r} exists already")
        with self._transaction(f"creating map {map_id!r}") as c:
            c.execute("INSERT INTO maps (id, voxel_size_m, rule, gamma, max_classes, seq, checkpoint_seq, created_s) "
                      "VALUES (?, ?, ?, ?, ?, 0, 0, ?)",
                      (map_id, settings.voxel_size_m, settings.rule, settings.gamma, settings.max_classes, time.time()))
        self._maps[map_id] = SemanticMap(settings)
        self._labels[map_id] = {}
        self._objects[map_id] = []
        self._checkpoint_seq[map_id] = 0
        self._last_checkpoint_s[map_id] = time.monotonic()
        self._locks[map_id] = threading.Lock()
        self._agents[map_id] = {}
        self._settings[map_id] = settings  # last: other threads take a map to exist by its settings

    def _delete_map(self, map_id: str) -> None:
        self._map(map_id)
        with self._transaction(f"deleting map {map_id!r}") as c:
            for table in ("blocks", "observations", "agents", "labels", "objects"):
                c.execute(f"DELETE FROM {table} WHERE map_id = ?", (map_id,))
            c.execute("DELETE FROM maps WHERE id = ?", (map_id,))
        del self._settings[map_id]  # first: other threads take a map to exist by its settings
        del self._maps[map_id], self._checkpoint_seq[map_id], self._labels[map_id]
        del self._objects[map_id], self._agents[map_id], self._locks[map_id]
        del self._last_checkpoint_s[map_id]


def _object_from_row(row) -> MapObject:
    (_, object_id, label_id, _, x, y, z, min_x, min_y, min_z, max_x, max_y, max_z, mean_c, max_c, voxels,
     first_seen, last_seen, agents) = row
    return MapObject(label=label_id, centroid_W=np.array([x, y, z]), bbox_min_W=np.array([min_x, min_y, min_z]),
                     bbox_max_W=np.array([max_x, max_y, max_z]), mean_confidence=mean_c, max_confidence=max_c,
                     voxels=voxels, first_seen_seq=first_seen, last_seen_seq=last_seen,
                     voxel_seqs=np.zeros(0, np.uint32), agents=json.loads(agents), object_id=object_id)


def read_map(connection: sqlite3.Connection, map_id: str) -> tuple[SemanticMap, int]:
    """A map as the database holds it: its blocks, then its log after the checkpoint replayed in
    seq order; and its checkpoint seq. Reads only, so it works beside a running store (WAL)."""
    row = connection.execute(
        "SELECT voxel_size_m, rule, gamma, max_classes, checkpoint_seq FROM maps WHERE id = ?", (map_id,)).fetchone()
    if row is None:
        maps = [r[0] for r in connection.execute("SELECT id FROM maps ORDER BY id")]
        raise KeyError(f"no map {map_id!r}; maps: {', '.join(maps) or 'none'}")
    voxel_size_m, rule, gamma, max_classes, checkpoint_seq = row
    semantic_map = SemanticMap(MapSettings(voxel_size_m=voxel_size_m, rule=rule, gamma=gamma, max_classes=max_classes))
    states = [decode_block((bi, bj, bk), payload, max_classes) for bi, bj, bk, payload in connection.execute(
        "SELECT bi, bj, bk, payload FROM blocks WHERE map_id = ?", (map_id,))]
    semantic_map.load_voxel_state(concatenate(states, max_classes))
    semantic_map.seq = checkpoint_seq
    for seq, payload in connection.execute(
            "SELECT seq, payload FROM observations WHERE map_id = ? AND seq > ? ORDER BY seq", (map_id, checkpoint_seq)):
        semantic_map.integrate(observation_from_wire(unpackb(payload)), seq=seq)
    return semantic_map, checkpoint_seq

"""What the store keeps in memory of each map (`MapState`), its errors and its acknowledgement."""

from __future__ import annotations

import bisect
import collections
import dataclasses
import threading

import numpy as np

from tcsm.schemas.frame import UNLABELED, ObservationError
from tcsm.schemas.palette import structure_ids
from tcsm.schemas.voxels import VoxelObservation
from tcsm.server.map import MAX_SEQ, SemanticMap
from tcsm.server.map_types import MapSettings
from tcsm.server.objects import MapObject, ObjectInventory

TRAIL_POSES = 300


class StoreError(RuntimeError):
    """The store cannot do what was asked (disk full or read-only, newer schema, ...); nothing was
    written and the maps in memory are as they were."""


class MapExists(StoreError):
    """A map of that id exists already."""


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
    # Its last TRAIL_POSES positions (x, y, z) from frames and poses, in memory only: the
    # dashboard's trails.
    trail_W: collections.deque = dataclasses.field(
        default_factory=lambda: collections.deque(maxlen=TRAIL_POSES)
    )

    def set_pose(self, T_W_S, stamp_s: float | None, now_s: float) -> None:
        self.T_W_S = np.asarray(T_W_S, dtype=np.float64).reshape(4, 4).tolist()
        self.pose_stamp_s = stamp_s
        self.last_seen_s = now_s
        self.trail_W.append([row[3] for row in self.T_W_S[:3]])

    def copy(self) -> AgentInfo:
        """A copy for another thread (the writer goes on changing this one)."""
        return dataclasses.replace(
            self, trail_W=collections.deque(self.trail_W, maxlen=TRAIL_POSES)
        )


@dataclasses.dataclass
class MapState:
    """One map of the store: the map itself and everything kept beside it.

    Written only by the writer thread; `map` only under `lock`, which readers hold too, but only
    long enough to copy what they need (docs/ARCHITECTURE.md "Concurrency"). `labels` and
    `objects` are replaced, never changed in place, so a reader may take them without the lock.
    `inventory` is the default object inventory of the map as it is, ids and all, kept up to date
    by whoever asks for it (a query, a checkpoint) under its own lock; after a reset it takes its
    ids from `objects`.
    """

    map_id: str
    map: SemanticMap
    labels: dict[int, str]
    objects: list[MapObject]  # the inventory of the last checkpoint
    agents: dict[str, AgentInfo]
    checkpoint_seq: int
    last_checkpoint_s: float  # time.monotonic() of the last checkpoint
    lock: threading.Lock
    retired: frozenset[int] = frozenset()  # class ids of retired labels: never given again
    pending: int = 0  # observations queued, not yet answered
    # why the map cannot be used until it is reloaded (the log holds it all)
    failed: str | None = None
    # registered[c]: class id c may be observed (a registered label, or UNLABELED). A lookup per
    # row instead of a sort: the writer checks every observation's classes, one at a time.
    registered: np.ndarray = dataclasses.field(init=False, repr=False)
    # palette.structure_ids
    structure_class_ids: tuple[int, ...] = dataclasses.field(init=False, repr=False)
    inventory: ObjectInventory = dataclasses.field(init=False, repr=False)
    # one checkpoint at a time
    checkpoint_lock: threading.Lock = dataclasses.field(init=False, repr=False)
    checkpoint_scheduled: bool = False  # the writer handed one to the checkpoint thread
    # The agents' ids in order, so an agent's rank (its colour) costs a bisection, not a sort of
    # them all: a pose must cost the same with 10^5 agents as with one.
    agent_ids: list[str] = dataclasses.field(init=False, repr=False)
    agents_lock: threading.Lock = dataclasses.field(init=False, repr=False)  # a new agent at a time

    def __post_init__(self) -> None:
        self.agent_ids = sorted(self.agents)
        self.agents_lock = threading.Lock()
        self.set_labels(self.labels)
        self.inventory = ObjectInventory(self.settings.voxel_size_m, baseline=lambda: self.objects)
        self.checkpoint_lock = threading.Lock()

    def set_labels(self, labels: dict[int, str]) -> None:
        """Replace the label table (never changed in place: readers take it without the lock)."""
        registered = np.zeros(UNLABELED + 1, dtype=bool)
        registered[list(labels)] = True
        registered[UNLABELED] = True
        self.labels, self.registered, self.structure_class_ids = (
            labels,
            registered,
            structure_ids(labels),
        )

    @classmethod
    def empty(cls, map_id: str, settings: MapSettings, now_s: float) -> MapState:
        return cls(
            map_id=map_id,
            map=SemanticMap(settings),
            labels={},
            objects=[],
            agents={},
            checkpoint_seq=0,
            last_checkpoint_s=now_s,
            lock=threading.Lock(),
        )

    @property
    def settings(self) -> MapSettings:
        return self.map.settings

    def agent(self, agent_id: str) -> AgentInfo:
        info = self.agents.get(agent_id)
        if info is not None:
            return info
        with self.agents_lock:
            if agent_id not in self.agents:
                bisect.insort(self.agent_ids, agent_id)
                self.agents[agent_id] = AgentInfo(agent_id)
            return self.agents[agent_id]

    def agent_rank(self, agent_id: str) -> int:
        """The agent's place among the map's agents by id (which picks its colour)."""
        return bisect.bisect_left(self.agent_ids, agent_id)

    def check_usable(self) -> None:
        if self.failed is not None:
            raise StoreError(f"map {self.map_id!r} is unavailable: {self.failed}")

    def validate(self, observation: VoxelObservation, seq: int) -> None:
        """Raise ObservationError (or StoreError) if applying `observation` as `seq` would fail:
        called before it is logged, so nothing that is logged can fail to apply."""
        self.check_usable()
        if seq > MAX_SEQ:
            raise StoreError(
                f"map {self.map_id!r} has reached its maximum sequence number {MAX_SEQ}"
            )
        self.map.check(observation)
        outside = observation.class_id[~self.registered[observation.class_id]]
        if outside.size:
            unknown = np.unique(outside).tolist()
            shown = ", ".join(map(str, unknown[:10])) + (" ..." if len(unknown) > 10 else "")
            raise ObservationError(
                f"class id(s) {shown} are not registered labels of map {self.map_id!r}; register "
                "the names "
                f"first (POST /v1/maps/{self.map_id}/labels, or Store.register_labels) and use the "
                "ids it returns"
            )

    def record(self, observation: VoxelObservation, seq: int, now_s: float) -> None:
        """The agent's bookkeeping after `observation` was applied as `seq`."""
        info = self.agent(observation.agent_id)
        info.observations += 1
        info.last_seq, info.last_stamp_s, info.last_seen_s = seq, observation.stamp_s, now_s
        # a frame says where its camera was: the agent's latest pose
        if observation.T_W_S is not None:
            info.set_pose(observation.T_W_S, observation.stamp_s, now_s)

    def refresh_inventory(self, agents_of, also=None) -> tuple[int, object]:
        """Bring `inventory` up to the map as it is; returns its seq and `also(snapshot)` of the
        map at that same seq. The map's lock is held only for a copy: of the changed blocks'
        qualifying voxels when only a kept inventory is brought up to date, else a snapshot of
        the map (memory speed); the components and `also` are worked out after. Call with
        `inventory.lock` held."""
        inventory = self.inventory
        with self.lock:
            self.check_usable()  # under the lock: a map that failed to apply is not to be copied
            source = self.map
            seq = source.seq
            if also is None and inventory.source is source and inventory.seq > 0:
                # Only the inventory, kept before: copy the changed blocks' voxels (a copy of the
                # change; a snapshot copies the map, 60 ms at 2M voxels).
                snapshot, changes = None, inventory.changes_since(source)
            else:
                snapshot = source.snapshot()
        if snapshot is not None:
            changes = inventory.changes_since(snapshot, source)
        if changes is not None:
            inventory.update(*changes, agents_of=agents_of)
        return seq, also(snapshot) if also is not None else None

    def live_objects(self, agents_of, label: int | None = None) -> tuple[list[MapObject], int]:
        """The objects of the map as it is now (of one class id if given) and the seq they
        reflect. Their ids, first-seen seqs and agents are the inventory's: carried over from
        update to update, and from the last checkpoint's inventory after a restart. The objects
        are shared between callers: not to be changed."""
        with self.inventory.lock:
            seq, _ = self.refresh_inventory(agents_of)
            return self.inventory.objects(label), seq

"""The store's database: its schema (sqlite-utils migrations) and the rows of a map's state.

Tables (docs/ARCHITECTURE.md "The store"):
- `maps`: settings, the current seq and the seq of the last checkpoint;
- `labels`: each map's open vocabulary (class id <-> name; a retired label's name is NULL, its id
  never given again);
- `blocks`: the map at its last checkpoint, one compressed payload per 8x8x8 block
  (`tcsm.server.serializer`);
- `observations`: the log. Every accepted observation gets a row (map, seq, agent, agent_seq)
  that stays, so a retry is recognised for ever; its payload (its voxel observation in the format
  `log_format` names, `tcsm.server.store.log_format`) is kept until a checkpoint has written its
  effect into `blocks`;
- `agents`: per map and agent, the last seq, stamp and pose, and the number of observations;
- `objects`: the object inventory at the last checkpoint (`tcsm.server.objects`);
- `server`: one row, the server's signing key (`tcsm.schemas.signing`).

Everything here reads or writes through a connection it is given; the writer owns the one that
writes.
"""

from __future__ import annotations

import collections
import json
import sqlite3
import threading
import time

import numpy as np
import sqlite_utils
from sqlite_utils.migrations import Migrations

import tcsm.server.store.log_format as log_format
from tcsm.schemas.signing import new_private_key
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings
from tcsm.server.objects import MapObject, no_cyclic_gc
from tcsm.server.serializer import decode_blocks
from tcsm.server.store.state import TRAIL_POSES, AgentInfo, MapState, StoreError

MIGRATION_SET = "tcsm"
migrations = Migrations(MIGRATION_SET)


@migrations()
def m001_initial(db: sqlite_utils.Database) -> None:
    db["maps"].create(
        {
            "id": str,
            "voxel_size_m": float,
            "rule": str,
            "gamma": float,
            "max_classes": int,
            "seq": int,
            "checkpoint_seq": int,
            "created_s": float,
        },
        pk="id",
        not_null={"voxel_size_m", "rule", "gamma", "max_classes", "seq", "checkpoint_seq"},
    )
    db["labels"].create(
        {"map_id": str, "class_id": int, "name": str},
        pk=("map_id", "class_id"),
        foreign_keys=[("map_id", "maps", "id")],
    )
    db["labels"].create_index(["map_id", "name"], unique=True)
    db["blocks"].create(
        {
            "map_id": str,
            "bi": int,
            "bj": int,
            "bk": int,
            "seq": int,
            "voxels": int,
            "payload": bytes,
        },
        pk=("map_id", "bi", "bj", "bk"),
        foreign_keys=[("map_id", "maps", "id")],
    )
    db["observations"].create(
        {
            "map_id": str,
            "seq": int,
            "agent_id": str,
            "agent_seq": int,
            "stamp_s": float,
            "kind": str,
            "received_s": float,
            "payload": bytes,
        },
        pk=("map_id", "seq"),
        foreign_keys=[("map_id", "maps", "id")],
    )
    db["observations"].create_index(["map_id", "agent_id", "agent_seq"], unique=True)
    db["agents"].create(
        {
            "map_id": str,
            "agent_id": str,
            "last_seq": int,
            "last_stamp_s": float,
            "observations": int,
        },
        pk=("map_id", "agent_id"),
        foreign_keys=[("map_id", "maps", "id")],
    )


@migrations()
def m002_objects(db: sqlite_utils.Database) -> None:
    db["objects"].create(
        {
            "map_id": str,
            "object_id": int,
            "label_id": int,
            "label": str,
            "x": float,
            "y": float,
            "z": float,
            "min_x": float,
            "min_y": float,
            "min_z": float,
            "max_x": float,
            "max_y": float,
            "max_z": float,
            "mean_confidence": float,
            "max_confidence": float,
            "voxels": int,
            "first_seen_seq": int,
            "last_seen_seq": int,
            "agents": str,
        },
        pk=("map_id", "object_id"),
        foreign_keys=[("map_id", "maps", "id")],
    )
    db["objects"].create_index(["map_id", "label"])


@migrations()
def m003_agent_poses(db: sqlite_utils.Database) -> None:
    db["agents"].add_column("last_seen_s", float)
    db["agents"].add_column("pose", str)  # JSON: the 16 numbers of T_W_S, row-major
    db["agents"].add_column("pose_stamp_s", float)


@migrations()
def m004_free_space(db: sqlite_utils.Database) -> None:
    # maps made before it: the paper's update
    db["maps"].add_column("free_space", str, not_null_default="off")


@migrations()
def m005_log_format(db: sqlite_utils.Database) -> None:
    # The rows logged before it hold the msgpack wire form. A tcsm without this migration refuses
    # the file (a newer schema) rather than misread the compact rows logged after it.
    db["observations"].add_column("log_format", str, not_null_default=log_format.WIRE)


@migrations()
def m006_depth_edge_ratio(db: sqlite_utils.Database) -> None:
    # maps made before it kept every label
    db["maps"].add_column("depth_edge_ratio", float, not_null_default=0.0)


@migrations()
def m007_retired_labels(db: sqlite_utils.Database) -> None:
    # No change of shape: from here a retired label keeps its row with name NULL, so that its class
    # id is never given again. A tcsm without this migration refuses the file rather than read a
    # NULL name as a label.
    pass


@migrations()
def m008_server_key(db: sqlite_utils.Database) -> None:
    # The server's signing key (tcsm.schemas.signing): one row, made by the first store that opens
    # the file (`ensure_signing_key`) and kept, so that replicas which pinned its public key keep
    # trusting the server across restarts. Exports leave it out.
    db["server"].create({"id": int, "signing_key": bytes}, pk="id")


@migrations()
def m009_agent_trails(db: sqlite_utils.Database) -> None:
    # An agent's last TRAIL_POSES positions (JSON [[x, y, z], ...], oldest first), written with its
    # pose at checkpoints: its trail outlives a restart (the dashboard's, Foxglove's).
    db["agents"].add_column("trail", str)


@migrations()
def m010_untrimmed_log(db: sqlite_utils.Database) -> None:
    # The log's rows whose payload no checkpoint has trimmed yet, by seq: a checkpoint trims them a
    # few at a time between ingests (`trim_log`), found without a scan of the whole log.
    db.execute(
        "CREATE INDEX IF NOT EXISTS observations_untrimmed ON observations (map_id, seq) "
        "WHERE payload IS NOT NULL"
    )


def trim_log(connection: sqlite3.Connection, map_id: str, through_seq: int, limit: int) -> int:
    """NULL the payloads of at most `limit` of the map's observations up to `through_seq` (a
    checkpoint holds them); the number trimmed (fewer than `limit`: none are left)."""
    return connection.execute(
        "UPDATE observations SET payload = NULL WHERE map_id = ? AND seq IN (SELECT seq FROM "
        "observations WHERE map_id = ? AND seq <= ? AND payload IS NOT NULL ORDER BY seq LIMIT ?)",
        (map_id, map_id, through_seq, limit),
    ).rowcount


def ensure_signing_key(connection: sqlite3.Connection) -> None:
    """Make the server's signing key if the file has none (a new database, an exported copy)."""
    connection.execute(
        "INSERT OR IGNORE INTO server (id, signing_key) VALUES (1, ?)", (new_private_key(),)
    )


KNOWN_MIGRATIONS = (
    "m001_initial",
    "m002_objects",
    "m003_agent_poses",
    "m004_free_space",
    "m005_log_format",
    "m006_depth_edge_ratio",
    "m007_retired_labels",
    "m008_server_key",
    "m009_agent_trails",
    "m010_untrimmed_log",
)
OBJECT_COLUMNS = (
    "map_id",
    "object_id",
    "label_id",
    "label",
    "x",
    "y",
    "z",
    "min_x",
    "min_y",
    "min_z",
    "max_x",
    "max_y",
    "max_z",
    "mean_confidence",
    "max_confidence",
    "voxels",
    "first_seen_seq",
    "last_seen_seq",
    "agents",
)
AGENT_COLUMNS = (
    "agent_id, observations, last_seq, last_stamp_s, last_seen_s, pose, pose_stamp_s, trail"
)


def migrate(path) -> None:
    """Create or upgrade the schema; refuse a database written by a newer tcsm."""
    try:
        db = sqlite_utils.Database(path)
        applied = {m.name for m in migrations.applied(db)}
        newer = sorted(applied - set(KNOWN_MIGRATIONS))
        if newer:
            raise StoreError(
                f"{path} was written by a newer tcsm (schema migration {', '.join(newer)} is "
                f"unknown to this version); upgrade tcsm to open it"
            )
        db.execute("PRAGMA journal_mode=WAL")
        migrations.apply(db)
        db.close()
    except sqlite3.Error as error:
        raise StoreError(f"cannot open {path}: {error}") from None


def read_map(connection: sqlite3.Connection, map_id: str) -> tuple[SemanticMap, int]:
    """A map as the database holds it: its blocks, then its log after the checkpoint replayed in
    seq order; and its checkpoint seq. Reads only, so it works beside a running store (WAL)."""
    row = connection.execute(
        "SELECT voxel_size_m, rule, gamma, max_classes, free_space, depth_edge_ratio, "
        "checkpoint_seq FROM maps WHERE id = ?",
        (map_id,),
    ).fetchone()
    if row is None:
        maps = [r[0] for r in connection.execute("SELECT id FROM maps ORDER BY id")]
        raise KeyError(f"no map {map_id!r}; maps: {', '.join(maps) or 'none'}")
    voxel_size_m, rule, gamma, max_classes, free_space, depth_edge_ratio, checkpoint_seq = row
    semantic_map = SemanticMap(
        MapSettings(
            voxel_size_m=voxel_size_m,
            rule=rule,
            gamma=gamma,
            max_classes=max_classes,
            free_space=free_space,
            depth_edge_ratio=depth_edge_ratio,
        )
    )
    semantic_map.load_voxel_state(
        decode_blocks(
            (
                ((bi, bj, bk), payload)
                for bi, bj, bk, payload in connection.execute(
                    "SELECT bi, bj, bk, payload FROM blocks WHERE map_id = ?", (map_id,)
                )
            ),
            max_classes,
        )
    )
    semantic_map.seq = checkpoint_seq
    for seq, row_format, payload in connection.execute(
        "SELECT seq, log_format, payload FROM observations WHERE map_id = ? AND seq > ? ORDER BY "
        "seq",
        (map_id, checkpoint_seq),
    ):
        observation = log_format.decode(
            row_format, payload, f"observation seq {seq} of map {map_id!r}"
        )
        semantic_map.integrate(observation, seq=seq)
    # what was removed before the checkpoint is in its blocks, not known one by one
    semantic_map.forget_removals(checkpoint_seq)
    return semantic_map, checkpoint_seq


def read_state(connection: sqlite3.Connection, map_id: str) -> MapState:
    """Everything the store keeps in memory of one map, from the database."""
    semantic_map, checkpoint_seq = read_map(connection, map_id)
    rows = connection.execute(
        "SELECT class_id, name FROM labels WHERE map_id = ?", (map_id,)
    ).fetchall()
    labels = {class_id: name for class_id, name in rows if name is not None}
    retired = frozenset(class_id for class_id, name in rows if name is None)
    objects = [
        object_from_row(row)
        for row in connection.execute(
            f"SELECT {', '.join(OBJECT_COLUMNS)} FROM objects WHERE map_id = ?", (map_id,)
        )
    ]
    agents = {
        row[0]: AgentInfo(
            row[0],
            row[1],
            row[2],
            row[3],
            row[4],
            json.loads(row[5]) if row[5] else None,
            row[6],
            trail_W=collections.deque(json.loads(row[7]) if row[7] else [], maxlen=TRAIL_POSES),
        )
        for row in connection.execute(
            f"SELECT {AGENT_COLUMNS} FROM agents WHERE map_id = ?", (map_id,)
        )
    }
    return MapState(
        map_id=map_id,
        map=semantic_map,
        labels=labels,
        retired=retired,
        objects=objects,
        agents=agents,
        checkpoint_seq=checkpoint_seq,
        last_checkpoint_s=time.monotonic(),
        lock=threading.Lock(),
    )


def insert_map(connection: sqlite3.Connection, map_id: str, settings: MapSettings) -> None:
    connection.execute(
        "INSERT INTO maps (id, voxel_size_m, rule, gamma, max_classes, free_space, "
        "depth_edge_ratio, seq, checkpoint_seq, created_s) VALUES (?, ?, ?, ?, ?, ?, ?, 0, 0, ?)",
        (
            map_id,
            settings.voxel_size_m,
            settings.rule,
            settings.gamma,
            settings.max_classes,
            settings.free_space,
            settings.depth_edge_ratio,
            time.time(),
        ),
    )


def delete_map_rows(connection: sqlite3.Connection, map_id: str) -> None:
    for table in ("blocks", "observations", "agents", "labels", "objects"):
        connection.execute(f"DELETE FROM {table} WHERE map_id = ?", (map_id,))
    connection.execute("DELETE FROM maps WHERE id = ?", (map_id,))


def log_observation(
    connection: sqlite3.Connection, map_id: str, seq: int, observation, payload: bytes
) -> None:
    """The observation's log row (its compact payload, `log_format.log_form`) and its agent's row
    (last seq, stamp and pose), in the caller's transaction: an agent's pose is as durable as its
    observations."""
    now = time.time()
    connection.execute(
        "INSERT INTO observations (map_id, seq, agent_id, agent_seq, stamp_s, kind, received_s, "
        "log_format, payload) VALUES (?, ?, ?, ?, ?, 'voxels', ?, ?, ?)",
        (
            map_id,
            seq,
            observation.agent_id,
            observation.agent_seq,
            observation.stamp_s,
            now,
            log_format.COMPACT,
            payload,
        ),
    )
    pose = None if observation.T_W_S is None else json.dumps(observation.T_W_S.tolist())
    connection.execute(
        "INSERT INTO agents (map_id, agent_id, last_seq, last_stamp_s, last_seen_s, observations, "
        "pose, pose_stamp_s) "
        "VALUES (?, ?, ?, ?, ?, 1, ?, ?) ON CONFLICT (map_id, agent_id) DO UPDATE SET "
        "last_seq = excluded.last_seq, last_stamp_s = excluded.last_stamp_s, last_seen_s = "
        "excluded.last_seen_s, "
        "observations = observations + 1, pose = coalesce(excluded.pose, pose), "
        "pose_stamp_s = CASE WHEN excluded.pose IS NULL THEN pose_stamp_s ELSE "
        "excluded.pose_stamp_s END",
        (
            map_id,
            observation.agent_id,
            seq,
            observation.stamp_s,
            now,
            pose,
            None if pose is None else observation.stamp_s,
        ),
    )


def logged_seq(
    connection: sqlite3.Connection, map_id: str, agent_id: str, agent_seq: int
) -> int | None:
    """The seq an observation (agent_id, agent_seq) was logged under, if it was."""
    found = connection.execute(
        "SELECT seq FROM observations WHERE map_id = ? AND agent_id = ? AND agent_seq = ?",
        (map_id, agent_id, agent_seq),
    ).fetchone()
    return found[0] if found else None


def write_poses(connection: sqlite3.Connection, state: MapState) -> None:
    """The agents' latest poses and trails (heartbeats are kept in memory between checkpoints)."""
    connection.executemany(
        "INSERT INTO agents (map_id, agent_id, last_seq, last_stamp_s, last_seen_s, observations, "
        "pose, "
        "pose_stamp_s, trail) VALUES (?, ?, 0, NULL, ?, 0, ?, ?, ?) ON CONFLICT (map_id, agent_id) "
        "DO UPDATE SET "
        "last_seen_s = max(coalesce(last_seen_s, 0), excluded.last_seen_s), pose = excluded.pose, "
        "pose_stamp_s = excluded.pose_stamp_s, trail = excluded.trail",
        [
            (
                state.map_id,
                a.agent_id,
                a.last_seen_s,
                json.dumps(a.T_W_S),
                a.pose_stamp_s,
                json.dumps(list(a.trail_W)),
            )
            for a in state.agents.values()
            if a.T_W_S is not None
        ],
    )


def object_rows(state: MapState, objects: list[MapObject]) -> list[tuple]:
    """The `objects` rows of these objects (built outside the writer thread)."""
    with no_cyclic_gc():
        return [
            (
                state.map_id,
                o.object_id,
                o.label,
                state.labels.get(o.label),
                *o.centroid_W.tolist(),
                *o.bbox_min_W.tolist(),
                *o.bbox_max_W.tolist(),
                o.mean_confidence,
                o.max_confidence,
                o.voxels,
                o.first_seen_seq,
                o.last_seen_seq,
                json.dumps(o.agents),
            )
            for o in objects
        ]


def write_objects(
    connection: sqlite3.Connection, map_id: str, rows: list[tuple], gone_ids: list[int]
) -> None:
    """Write the rows of the objects given or changed since the last checkpoint and delete those
    gone (the inventory marks both): a checkpoint after a small change writes a few of 50k."""
    connection.executemany(
        "DELETE FROM objects WHERE map_id = ? AND object_id = ?", [(map_id, i) for i in gone_ids]
    )
    connection.executemany(
        f"INSERT OR REPLACE INTO objects ({', '.join(OBJECT_COLUMNS)}) VALUES "
        f"({', '.join('?' * len(OBJECT_COLUMNS))})",
        rows,
    )


def object_from_row(row) -> MapObject:
    (
        _,
        object_id,
        label_id,
        _,
        x,
        y,
        z,
        min_x,
        min_y,
        min_z,
        max_x,
        max_y,
        max_z,
        mean_c,
        max_c,
        voxels,
        first_seen,
        last_seen,
        agents,
    ) = row
    return MapObject(
        label=label_id,
        centroid_W=np.array([x, y, z]),
        bbox_min_W=np.array([min_x, min_y, min_z]),
        bbox_max_W=np.array([max_x, max_y, max_z]),
        mean_confidence=mean_c,
        max_confidence=max_c,
        voxels=voxels,
        first_seen_seq=first_seen,
        last_seen_seq=last_seen,
        voxel_seqs=np.zeros(0, np.uint32),
        agents=json.loads(agents),
        object_id=object_id,
    )


def agents_of(connection: sqlite3.Connection, map_id: str, seqs) -> dict[int, str]:
    """The agent of each of these observation seqs (that the log holds)."""
    seqs = sorted({int(s) for s in seqs})
    agent_of: dict[int, str] = {}
    for start in range(0, len(seqs), 500):
        chunk = seqs[start : start + 500]
        agent_of.update(
            connection.execute(
                "SELECT seq, agent_id FROM observations WHERE map_id = ? AND seq IN "
                f"({', '.join('?' * len(chunk))})",
                (map_id, *chunk),
            )
        )
    return agent_of


def add_agents(connection: sqlite3.Connection, map_id: str, objects: list[MapObject]) -> None:
    """Add to each object the agents of the observations that last saw its voxels."""
    agent_of = agents_of(connection, map_id, [s for o in objects for s in o.voxel_seqs.tolist()])
    for o in objects:
        o.agents = sorted(
            set(o.agents) | {agent_of[int(s)] for s in o.voxel_seqs if int(s) in agent_of}
        )

"""The crash harness: a child process that ingests a deterministic stream into a store, printing
each acknowledgement until it is killed or the stream ends, and the checks made after the kills.

    python tests/store_child.py DB_PATH COUNT [FREE_SPACE]

The child resumes the stream a few observations before the last one the store logged: those come
back as duplicates with their original seq (the retries a restarted robot would send).
Used by tests/test_store.py and by the longer soak, scripts/soak_store.py.
"""

from __future__ import annotations

import random
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from tcsm.schemas import UNLABELED, Frame, Intrinsics
from tcsm.server.map_types import MapSettings
from tcsm.server.store import Store

MAP_ID = "crash"
# or with free_space="decay"
SETTINGS = MapSettings(voxel_size_m=0.1, max_classes=4, free_space="off")
HEIGHT, WIDTH = 24, 32
# class ids 0..6: the stream uses 1..6
NAMES = ["floor", "wall", "chair", "table", "sofa", "bed", "plant"]


def create_map(store: Store, map_id: str = MAP_ID, free_space: str = "off") -> None:
    """A map with the stream's settings and labels (the store refuses unregistered class ids)."""
    store.create_map(map_id, replace(SETTINGS, free_space=free_space))
    store.register_labels(map_id, NAMES)


def stream_frame(i: int, *, tiled: bool = True) -> Frame:
    """Observation i of the stream: a small noisy frame from a pose on a circle. Not `tiled`: the
    stream as it was before the map dropped labels at depth edges, every pixel's depth drawn
    alone (an edge nearly everywhere)."""
    rng = np.random.default_rng([7, i])
    yaw = 0.3 * i
    T = np.eye(4)
    # camera z (forward) horizontal, y down: columns are the camera axes in the world
    T[:3, :3] = np.array(
        [[np.sin(yaw), 0.0, np.cos(yaw)], [-np.cos(yaw), 0.0, np.sin(yaw)], [0.0, -1.0, 0.0]]
    )
    T[:3, 3] = [0.05 * (i % 7), 0.03 * (i % 5), 0.9]
    labels = rng.choice(np.array([1, 2, 3, 4, 5, 6, UNLABELED], np.uint16), (HEIGHT, WIDTH))
    # surfaces in tiles of 8 x 8 pixels, 0.5-4 m away, with 0.5% noise: the labels inside a tile
    # are away from the depth edges between tiles, so the map keeps them (depth_edge_ratio)
    if tiled:
        tiles = np.kron(rng.uniform(0.5, 4.0, (HEIGHT // 8, WIDTH // 8)), np.ones((8, 8)))
        depth = tiles * rng.uniform(0.995, 1.005, (HEIGHT, WIDTH))
    else:
        depth = rng.uniform(0.5, 4.0, (HEIGHT, WIDTH))
    return Frame(
        depth=depth.astype(np.float32),
        labels=labels,
        confidences=rng.random((HEIGHT, WIDTH), dtype=np.float32),
        intrinsics=Intrinsics.from_hfov(WIDTH, HEIGHT, 79.0),
        T_W_S=T,
        agent_id="robot-1",
        agent_seq=i,
        stamp_s=float(i),
    )


def main(path: str, count: int, free_space: str) -> None:
    store = Store(path, checkpoint_every_observations=17, checkpoint_every_s=3600)
    if MAP_ID not in store.map_ids():
        create_map(store, free_space=free_space)
    with sqlite3.connect(path) as connection:
        (logged,) = connection.execute(
            "SELECT max(agent_seq) FROM observations WHERE map_id = ? AND agent_id = ?",
            (MAP_ID, "robot-1"),
        ).fetchone()
    # Like a restarted robot, resend the last few observations it may not have seen acknowledged.
    first = 0 if logged is None else max(0, logged - 2)
    print("ready", flush=True)
    for i in range(first, count):
        ack = store.ingest(MAP_ID, stream_frame(i))
        print(f"ack {i} {ack.seq} {int(ack.duplicate)}", flush=True)
    store.close()
    print("done", flush=True)


def run_child(
    db_path: Path,
    count: int,
    kill_after_acks: int | None,
    rng: random.Random,
    free_space: str = "off",
) -> tuple[list[tuple[int, int]], bool]:
    """Start a child; SIGKILL it after `kill_after_acks` acknowledgements of new observations and
    a random delay (None: let it finish); return the (i, seq) it acknowledged, and whether it was
    killed (False when it finished the stream first)."""
    child = subprocess.Popen(
        [sys.executable, __file__, str(db_path), str(count), free_space],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    acks = []
    fresh = 0  # acks of observations new to the store (retries of logged ones do not count)
    try:
        first = child.stdout.readline().strip()
        if first != "ready":
            raise AssertionError(f"the child did not start: {first!r} {child.stderr.read()}")
        for line in child.stdout:
            if line.startswith("ack"):
                _, i, seq, duplicate = line.split()
                acks.append((int(i), int(seq)))
                fresh += duplicate == "0"
                if kill_after_acks is not None and fresh >= kill_after_acks:
                    # land anywhere in the next commit or checkpoint
                    time.sleep(rng.uniform(0, 0.01))
                    break
        killed = kill_after_acks is not None and child.poll() is None
        if killed:
            child.send_signal(signal.SIGKILL)
        child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    if not killed and child.returncode != 0:
        raise AssertionError(f"the child failed: {child.stderr.read()}")
    return acks, killed


def check_store_after_crashes(db_path: Path, acked: dict[int, int]) -> int:
    """The database is intact, its log a prefix of the stream in order that holds every
    acknowledged observation, and its map equals the reference replay of that prefix; returns
    the prefix's length."""
    with sqlite3.connect(db_path) as connection:
        integrity = connection.execute("PRAGMA integrity_check").fetchone()[0]
        logged = connection.execute(
            "SELECT agent_seq, seq FROM observations WHERE map_id = ? ORDER BY seq", (MAP_ID,)
        ).fetchall()
        (free_space,) = connection.execute(
            "SELECT free_space FROM maps WHERE id = ?", (MAP_ID,)
        ).fetchone()
    if integrity != "ok":
        raise AssertionError(f"integrity_check says {integrity}")
    if [seq for _, seq in logged] != list(range(1, len(logged) + 1)) or [
        i for i, _ in logged
    ] != list(range(len(logged))):
        raise AssertionError("the log is not a prefix of the stream in order")
    lost = [i for i, seq in acked.items() if seq != i + 1 or i >= len(logged)]
    if lost:
        raise AssertionError(f"acknowledged observations lost or renumbered: {lost[:10]}")
    with Store(db_path) as store:
        seq, state = store.read(MAP_ID, lambda m: (m.seq, m.voxel_state()))
    expected = reference_map(len(logged), free_space).voxel_state()
    if seq != len(logged) or any(
        not np.array_equal(getattr(state, f), getattr(expected, f))
        for f in ("index", "hits", "last_seq", "classes", "confidences")
    ):
        raise AssertionError("the loaded map differs from the reference replay of the log")
    return len(logged)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else "off")


def reference_map(count: int, free_space: str = "off"):
    """What a store's map must be after the first `count` observations of the stream: the stream
    reduced to voxel observations, in the form the store logs them (`log_format.log_form`: float32
    confidences), applied in order."""
    from tcsm.server.map import SemanticMap
    from tcsm.server.reduction import reduce_frame
    from tcsm.server.store import log_format

    settings = replace(SETTINGS, free_space=free_space)
    semantic_map = SemanticMap(settings)
    for i in range(count):
        _, logged = log_format.log_form(reduce_frame(stream_frame(i), settings))
        semantic_map.integrate(logged)
    return semantic_map

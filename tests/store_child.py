"""A child process for the crash tests: ingests a deterministic stream into a store, printing each
acknowledgement, until it is killed or the stream ends.

    python tests/store_child.py DB_PATH COUNT

It starts the stream from the beginning every time: observations logged before a kill come back
as duplicates with their original seq (the retries a restarted robot would send).
"""

from __future__ import annotations

import sys

import numpy as np

from tcsm.schemas import UNLABELED, Frame, Intrinsics
from tcsm.server.map import MapSettings
from tcsm.server.store import Store

MAP_ID = "crash"
SETTINGS = MapSettings(voxel_size_m=0.1, max_classes=4)
HEIGHT, WIDTH = 24, 32


def stream_frame(i: int) -> Frame:
    """Observation i of the stream: a small noisy frame from a pose on a circle."""
    rng = np.random.default_rng([7, i])
    yaw = 0.3 * i
    T = np.eye(4)
    # camera z (forward) horizontal, y down: columns are the camera axes in the world
    T[:3, :3] = np.array([[np.sin(yaw), 0.0, np.cos(yaw)], [-np.cos(yaw), 0.0, np.sin(yaw)], [0.0, -1.0, 0.0]])
    T[:3, 3] = [0.05 * (i % 7), 0.03 * (i % 5), 0.9]
    labels = rng.choice(np.array([1, 2, 3, 4, 5, 6, UNLABELED], np.uint16), (HEIGHT, WIDTH))
    return Frame(depth=rng.uniform(0.5, 4.0, (HEIGHT, WIDTH)).astype(np.float32), labels=labels,
                 confidences=rng.random((HEIGHT, WIDTH), dtype=np.float32),
                 intrinsics=Intrinsics.from_hfov(WIDTH, HEIGHT, 79.0), T_W_S=T, agent_id="robot-1",
                 agent_seq=i, stamp_s=float(i))


def main(path: str, count: int) -> None:
    store = Store(path, checkpoint_every_observations=17, checkpoint_every_s=3600)
    if MAP_ID not in store.map_ids():
        store.create_map(MAP_ID, SETTINGS)
    print("ready", flush=True)
    for i in range(count):
        ack = store.ingest(MAP_ID, stream_frame(i))
        print(f"ack {i} {ack.seq} {int(ack.duplicate)}", flush=True)
    store.close()
    print("done", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))


def reference_map(count: int):
    """What a store's map must be after the first `count` observations of the stream: the stream
    reduced to voxel observations (as the store logs them) applied in order."""
    from tcsm.server.map import SemanticMap, reduce_frame

    semantic_map = SemanticMap(SETTINGS)
    for i in range(count):
        semantic_map.integrate(reduce_frame(stream_frame(i), SETTINGS))
    return semantic_map

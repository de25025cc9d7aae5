"""The map's numba kernels compiled before the server answers its first request.

numba compiles a kernel on its first call and caches it on disk. The first time
after an install, the first observation paid for every kernel its path touches: 16 s on the 2-core
VM, inside the request. A client with httpx's default 5 s timeout, such as the docs' snippets,
then saw a ReadTimeout on a server that was working. `tcsm serve` now pays before it listens. It
sends two frames through the service's own paths (ingest under each update rule and free-space
mode, then semantic, objects, layers) on a throwaway database. Once cached, this takes a fraction
of a second.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from tcsm.schemas import api
from tcsm.schemas.camera import Intrinsics
from tcsm.schemas.frame import UNLABELED, Frame
from tcsm.schemas.voxels import FREE_SPACE_MODES, RULES

# A camera 0.9 m up looking along +x (optical z forward, x right, y down).
_T_W_S = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.9], [0.0, 0.0, 0.0, 1.0]]
)


def warm_frames() -> list[Frame]:
    """Two 640 x 480 frames from one pose (the size most cameras send, and large enough for the
    two-half reduction): a wall 2.5 m ahead over a floor, with a box (class 0)
    1.2 m ahead in the first and gone in the second. So there are depth edges, a surface, free
    space seen through, and voxels that a decaying map forgets. Their arrays have the dtypes real
    frames have, so the kernels compiled for them are the ones real frames use."""
    height, width = 480, 640
    intrinsics = Intrinsics.from_hfov(width, height, 79.0)
    rows = np.arange(height, dtype=float)[:, None] + 0.5 - intrinsics.cy
    floor_m = np.where(rows > 0, 0.9 * intrinsics.fy / np.maximum(rows, 1e-9), np.inf)
    depth_m = np.minimum(np.full((height, width), 2.5), floor_m)
    labels = np.full((height, width), UNLABELED, np.uint16)
    labels[depth_m == 2.5] = 1
    frames = []
    for agent_seq, box in enumerate((True, False)):
        depth, classes = depth_m.copy(), labels.copy()
        if box:
            depth[160:400, 240:400] = 1.2
            classes[160:400, 240:400] = 0
        frames.append(
            Frame(
                depth=np.round(depth * 1000).astype(np.uint16),
                labels=classes,
                confidences=np.full((height, width), 204, np.uint8),
                intrinsics=intrinsics,
                T_W_S=_T_W_S,
                agent_id="warm-up",
                agent_seq=agent_seq,
                stamp_s=0.0,
            )
        )
    return frames


def warm_kernels() -> float:
    """Run the frames through every update rule and free-space mode and the queries agents make,
    on a throwaway store; the seconds it took."""
    from tcsm.server.service import MapService
    from tcsm.server.store import Store

    started = time.monotonic()
    wires = [frame.to_wire() for frame in warm_frames()]
    with tempfile.TemporaryDirectory(prefix="tcsm-warm-up-") as directory:
        store = Store(Path(directory) / "warm-up.db", synchronous="NORMAL")
        try:
            service = MapService(store)
            for rule in RULES:
                for free_space in FREE_SPACE_MODES:
                    map_id = f"warm-{rule}-{free_space}"
                    service.create_map(api.MapCreate(id=map_id, rule=rule, free_space=free_space))
                    service.register_labels(map_id, ["thing", "wall"])
                    for wire in wires:
                        service.ingest(map_id, wire)
                    service.semantic(map_id, api.SemanticQuery(label="thing"))
                    service.objects(map_id, api.ObjectsQuery())
                    service.layers(map_id, api.LayersQuery(box="-1,-2,3,2"))
        finally:
            store.close()
    return time.monotonic() - started

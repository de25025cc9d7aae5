"""The object inventory: connected components of each class in a map.

An object is a 26-connected set of voxels whose label (argmax class) is the same and whose
confidence in it is at least `min_confidence`. The store keeps the inventory in its `objects`
table at every checkpoint, which is where a person asks "where is the TV?".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from tcsm.schemas import api
from tcsm.schemas.voxels import pack_keys
from tcsm.server.map import SemanticMap

DEFAULT_MIN_CONFIDENCE = api.defaults(api.ObjectsQuery)["min_confidence"]  # the objects query's
DEFAULT_MIN_VOXELS = 3
# Half of the 26 neighbour offsets: each pair of neighbours is found once.
_FORWARD_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                             if (i, j, k) > (0, 0, 0)], dtype=np.int32)


@dataclass
class MapObject:
    """One object: a class, where it is, how sure the map is, when and by whom it was seen."""

    label: int
    centroid_W: np.ndarray  # (3,) float64
    bbox_min_W: np.ndarray  # (3,) float64, voxel corners
    bbox_max_W: np.ndarray
    mean_confidence: float
    max_confidence: float
    voxels: int
    first_seen_seq: int
    last_seen_seq: int
    voxel_seqs: np.ndarray = field(repr=False)  # the distinct last seqs of its voxels
    agents: list[str] = field(default_factory=list)
    object_id: int | None = None


def find_objects(semantic_map: SemanticMap, *, label: int | None = None,
                 min_confidence: float = DEFAULT_MIN_CONFIDENCE,
                 min_voxels: int = DEFAULT_MIN_VOXELS) -> list[MapObject]:
    """The objects of a map (of one class if `label` is given), largest first within each class,
    classes in id order."""
    cloud = semantic_map.voxels(label=label, min_confidence=min_confidence)
    voxel_size_m = semantic_map.settings.voxel_size_m
    objects: list[MapObject] = []
    for label in np.unique(cloud.label).tolist():
        if label == 65535:
            continue
        members = np.flatnonzero(cloud.label == label)
        index = cloud.index[members]
        keys = pack_keys(index)
        order = np.argsort(keys)
        sorted_keys = keys[order]
        rows, cols = [], []
        for offset in _FORWARD_OFFSETS:
            neighbour = pack_keys(index + offset)
            at = np.minimum(np.searchsorted(sorted_keys, neighbour), len(sorted_keys) - 1)
            hit = sorted_keys[at] == neighbour
            rows.append(np.flatnonzero(hit))
            cols.append(order[at[hit]])
        rows_, cols_ = np.concatenate(rows), np.concatenate(cols)
        graph = coo_matrix((np.ones(len(rows_), np.int8), (rows_, cols_)), shape=(len(members), len(members)))
        _, component = connected_components(graph, directed=False)
        # Per-component statistics in one pass over the members sorted by component.
        order = np.argsort(component, kind="stable")
        sorted_component = component[order]
        starts = np.flatnonzero(np.r_[True, sorted_component[1:] != sorted_component[:-1]])
        sizes = np.diff(np.r_[starts, len(order)])
        centers = cloud.centers_W[members][order]
        confidence = cloud.confidence[members][order].astype(np.float64)
        seqs = cloud.last_seq[members][order].astype(np.int64)
        centroid = np.add.reduceat(centers, starts) / sizes[:, None]
        low, high = np.minimum.reduceat(centers, starts), np.maximum.reduceat(centers, starts)
        mean_c = np.add.reduceat(confidence, starts) / sizes
        max_c = np.maximum.reduceat(confidence, starts)
        first, last = np.minimum.reduceat(seqs, starts), np.maximum.reduceat(seqs, starts)
        for c in np.argsort(-sizes, kind="stable"):
            if sizes[c] < min_voxels:
                break
            objects.append(MapObject(
                label=int(label), centroid_W=centroid[c], bbox_min_W=low[c] - voxel_size_m / 2,
                bbox_max_W=high[c] + voxel_size_m / 2, mean_confidence=float(mean_c[c]),
                max_confidence=float(max_c[c]), voxels=int(sizes[c]), first_seen_seq=int(first[c]),
                last_seen_seq=int(last[c]), voxel_seqs=np.unique(seqs[starts[c]:starts[c] + sizes[c]]),
            ))
    return objects


def carry_over(current: list[MapObject], previous: list[MapObject], margin_m: float, next_id: int) -> int:
    """Give each current object the id, first-seen seq and agents of the previous objects of its
    class that it overlaps (objects persist across checkpoints); new ones get new ids.
    Returns the next free id."""
    by_label: dict[int, list[MapObject]] = {}
    for old in previous:
        by_label.setdefault(old.label, []).append(old)
    for label in sorted({obj.label for obj in current}):
        mine = [obj for obj in current if obj.label == label]
        olds = by_label.get(label, [])
        if olds:
            old_min = np.array([o.bbox_min_W for o in olds]) - margin_m
            old_max = np.array([o.bbox_max_W for o in olds]) + margin_m
            old_rank = np.array([(o.first_seen_seq, o.object_id) for o in olds])
            available = np.ones(len(olds), dtype=bool)
        for start in range(0, len(mine), 256):  # bounded (chunk x previous) overlap matrices
            chunk = mine[start:start + 256]
            if olds:
                lo = np.array([o.bbox_min_W for o in chunk])
                hi = np.array([o.bbox_max_W for o in chunk])
                overlap = (np.all(lo[:, None, :] <= old_max[None], axis=2)
                           & np.all(old_min[None] <= hi[:, None, :], axis=2))
            for k, obj in enumerate(chunk):
                matches = np.flatnonzero(overlap[k] & available) if olds else []
                if len(matches):
                    oldest = matches[np.lexsort((old_rank[matches, 1], old_rank[matches, 0]))[0]]
                    available[oldest] = False
                    obj.object_id = olds[oldest].object_id
                    obj.first_seen_seq = min(obj.first_seen_seq, int(old_rank[matches, 0].min()))
                    obj.agents = sorted(set(obj.agents).union(*(olds[m].agents for m in matches)))
                else:
                    obj.object_id = next_id
                    next_id += 1
    return next_id

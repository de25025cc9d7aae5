"""The literal reference implementation of the TCSM update (docs/ARCHITECTURE.md "The TCSM update", paper Eq. 1-2).

Plain Python dicts, one pixel at a time, written to be read against the equations rather than to
be fast. It is the oracle of the property tests: `SemanticMap` must agree with it to 1e-5 on
every input where no voxel exceeds `max_classes` (and here it also agrees beyond that, since both
evict per pixel). The arithmetic of back-projection follows `tcsm.schemas.camera.backproject`
term by term, so both give the same voxels.

It also holds the quadratic object matching (`carry_over`) that `tcsm.server.objects` replaced
with a spatial hash, as the oracle of that one's property test.
"""

from __future__ import annotations

import math

import numpy as np

from tcsm.schemas.frame import UNLABELED, Frame


class ReferenceVoxel:
    __slots__ = ("classes", "hits", "last_seq")

    def __init__(self) -> None:
        self.classes: dict[int, float] = {}
        self.hits = 0
        self.last_seq = 0

    @property
    def label(self) -> int:
        """argmax_s c_s, ties to the smaller class id; UNLABELED when the dictionary is empty."""
        if not self.classes:
            return UNLABELED
        return min(self.classes, key=lambda s: (-self.classes[s], s))


class ReferenceMap:
    """voxel index (i, j, k) -> ReferenceVoxel, updated pixel by pixel."""

    def __init__(self, voxel_size_m: float = 0.05, rule: str = "weighted", gamma: float = 0.2,
                 max_classes: int = 8) -> None:
        self.voxel_size_m = voxel_size_m
        self.rule = rule
        self.gamma = gamma
        self.max_classes = max_classes
        self.voxels: dict[tuple[int, int, int], ReferenceVoxel] = {}
        self.seq = 0

    def integrate(self, frame: Frame) -> None:
        self.seq += 1
        T = frame.T_W_S.tolist()
        fx, fy = frame.intrinsics.fx, frame.intrinsics.fy
        cx, cy = frame.intrinsics.cx, frame.intrinsics.cy
        depth = frame.depth.tolist()
        labels = frame.labels.tolist()
        confidences = frame.confidences.tolist()
        depth_scale, confidence_scale = frame.depth_scale, frame.confidence_scale
        for row in range(frame.intrinsics.height):
            for col in range(frame.intrinsics.width):
                d = float(depth[row][col]) * depth_scale
                if not (d > 0.0 and d >= frame.min_depth_m and d <= frame.max_depth_m):
                    continue  # NaN, inf, 0 and out-of-range depth: invalid pixel
                x = (col - cx) / fx * d
                y = (row - cy) / fy * d
                z = d
                index = tuple(
                    math.floor((T[i][0] * x + T[i][1] * y + T[i][2] * z + T[i][3]) / self.voxel_size_m)
                    for i in range(3)
                )
                voxel = self.voxels.get(index)
                if voxel is None:
                    voxel = self.voxels[index] = ReferenceVoxel()
                voxel.hits += 1
                voxel.last_seq = self.seq
                s = labels[row][col]
                if s == UNLABELED:
                    continue  # geometry only
                c = float(confidences[row][col]) * confidence_scale
                self._update(voxel.classes, s, c)

    def _update(self, classes: dict[int, float], s: int, c: float) -> None:
        if self.rule == "replace":
            classes.clear()
            classes[s] = c
        elif s in classes:
            classes[s] = (1.0 - self.gamma) * classes[s] + self.gamma * c
        else:
            if len(classes) >= self.max_classes:
                weakest = min(classes, key=lambda k: (classes[k], -k))  # ties: larger class id
                del classes[weakest]
            classes[s] = c


def carry_over(current: list, previous: list, margin_m: float, next_id: int) -> int:
    """Give each current object the id, first-seen seq and agents of the previous objects of its
    class that it overlaps (objects persist across checkpoints); new ones get new ids.
    Returns the next free id.

    The quadratic original of `tcsm.server.objects.carry_over` (each current object against every
    previous one of its class), kept as the oracle of its property test."""
    by_label: dict[int, list] = {}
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

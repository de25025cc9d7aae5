"""The literal reference implementation of the TCSM update (docs/ARCHITECTURE.md "The TCSM update", paper Eq. 1-2).

Plain Python dicts, one pixel at a time, written to be read against the equations rather than to
be fast. It is the oracle of the property tests: `SemanticMap` must agree with it to 1e-5 on
every input where no voxel exceeds `max_classes` (and here it also agrees beyond that, since both
evict per pixel). The arithmetic of back-projection follows `tcsm.schemas.camera.backproject`
term by term, so both give the same voxels.
"""

from __future__ import annotations

import math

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

"""The literal reference implementation of the TCSM update (docs/ARCHITECTURE.md "The TCSM update",
paper Eq. 1-2).

Plain Python dicts, one pixel at a time, written to be read against the equations rather than to be
fast. It is the oracle of the property tests: `SemanticMap` must agree with it to 1e-5 on every
input where no voxel exceeds `max_classes` (and here it also agrees beyond that, since both evict
per pixel). The arithmetic of back-projection follows `tcsm.schemas.camera.backproject` term by
term, so both give the same voxels.

It also holds the quadratic object matching (`carry_over`) that `tcsm.server.objects` replaced with
a spatial hash, as the oracle of that one's property test."""

from __future__ import annotations

import math

import numpy as np

from tcsm.schemas.frame import UNLABELED, Frame
from tcsm.schemas.voxels import (
    DEFAULT_DEPTH_EDGE_RATIO,
    DEFAULT_GAMMA,
    DEFAULT_MAX_CLASSES,
    DEFAULT_RULE,
    DEFAULT_VOXEL_SIZE_M,
    DEPTH_EDGE_RADIUS_PX,
    FREE_SPACE_CELL_PX,
    FREE_SPACE_DECAY,
    FREE_SPACE_MIN_CONFIDENCE,
    FREE_SPACE_NOISE_FRACTION,
)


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

    def __init__(
        self,
        voxel_size_m: float = DEFAULT_VOXEL_SIZE_M,
        rule: str = DEFAULT_RULE,
        gamma: float = DEFAULT_GAMMA,
        max_classes: int = DEFAULT_MAX_CLASSES,
        free_space: str = "off",
        depth_edge_ratio: float = DEFAULT_DEPTH_EDGE_RATIO,
        structure_class_ids=(),
    ) -> None:
        self.voxel_size_m = voxel_size_m
        self.structure_class_ids = frozenset(int(s) for s in structure_class_ids)
        self.depth_edge_ratio = depth_edge_ratio
        self.rule = rule
        self.gamma = gamma
        self.max_classes = max_classes
        self.free_space = free_space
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
                    math.floor(
                        (T[i][0] * x + T[i][1] * y + T[i][2] * z + T[i][3]) / self.voxel_size_m
                    )
                    for i in range(3)
                )
                voxel = self.voxels.get(index)
                if voxel is None:
                    voxel = self.voxels[index] = ReferenceVoxel()
                voxel.hits += 1
                voxel.last_seq = self.seq
                s = labels[row][col]
                if s == UNLABELED or self._at_depth_edge(frame, depth, row, col, d):
                    continue  # geometry only
                c = float(confidences[row][col]) * confidence_scale
                self._update(voxel.classes, s, c)
        if self.free_space == "decay":
            self._clear(frame)

    def _at_depth_edge(self, frame: Frame, depth: list, row: int, col: int, d: float) -> bool:
        """Whether the valid depths of the pixel's (2 r + 1)^2 neighbourhood (clipped at the border)
        span more than depth_edge_ratio times its depth, in the image's raw units (`depth` holds
        them; d, the pixel's depth in metres, only says that it is valid)."""
        if self.depth_edge_ratio == 0.0:
            return False
        r = DEPTH_EDGE_RADIUS_PX
        own = nearest = farthest = float(depth[row][col])
        for a in range(max(0, row - r), min(frame.intrinsics.height, row + r + 1)):
            for b in range(max(0, col - r), min(frame.intrinsics.width, col + r + 1)):
                q = float(depth[a][b])
                if (
                    q * frame.depth_scale > 0.0
                    and frame.min_depth_m <= q * frame.depth_scale <= frame.max_depth_m
                ):
                    nearest, farthest = min(nearest, q), max(farthest, q)
        return farthest - nearest > self.depth_edge_ratio * own

    def _clear(self, frame: Frame) -> None:
        """Free space, voxel by voxel and pixel by pixel: a voxel not hit by this frame whose
        centre projects into the image at depth z, and whose footprint (the pixels within
        r = (sqrt(3) / 2) voxel_size_m max(fx, fy) / z of its centre's projection, its bounding
        sphere's, clipped to the image) lies on cells of FREE_SPACE_CELL_PX x FREE_SPACE_CELL_PX
        pixels that are all valid and whose depths, in whole millimetres, all exceed
        z + voxel_size_m + FREE_SPACE_NOISE_FRACTION z, was seen through: each of its
        confidences and its hits (rounded down) are multiplied by 1 - FREE_SPACE_DECAY, and it is
        removed when its hits reach 0 or its label confidence falls below
        FREE_SPACE_MIN_CONFIDENCE.

        Or, across classes (structure seen where an object stood): a voxel that holds a class not
        in structure_class_ids, whose footprint lies on cells whose pixels are all valid and all
        labelled (after depth edges) with structure classes, and whose centre's cell's depths all
        exceed z + FREE_SPACE_NOISE_FRACTION z: the ray went past its centre to the floor or wall
        behind it (the voxel's own extent is not asked for: the floor is within it). Such a voxel
        is seen through, unless it also holds a structure class: then, as a voxel this frame hit
        whose footprint lies on such cells (every pixel that hit it saw structure: the floor's
        surface passes through the voxels an object stood on), it keeps (1 - FREE_SPACE_DECAY) of
        the confidences of its classes that are not structure, and nothing else changes."""
        T = frame.T_W_S.tolist()
        fx, fy = frame.intrinsics.fx, frame.intrinsics.fy
        cx, cy = frame.intrinsics.cx, frame.intrinsics.cy
        width, height = frame.intrinsics.width, frame.intrinsics.height
        depth = frame.depth.tolist()
        labels = frame.labels.tolist()
        cell = FREE_SPACE_CELL_PX
        for index, voxel in list(self.voxels.items()):
            # hit by this frame: a hit wins, but for its classes below
            hit = voxel.last_seq == self.seq
            other = any(s not in self.structure_class_ids for s in voxel.classes)
            if hit and not (self.structure_class_ids and other):
                continue
            # the centre in the camera frame: R^T (c - t), term by term as the kernel does
            d = [(index[i] + 0.5) * self.voxel_size_m - T[i][3] for i in range(3)]
            x, y, z = (T[0][a] * d[0] + T[1][a] * d[1] + T[2][a] * d[2] for a in range(3))
            if not z > 0.0:
                continue
            u, v = fx * x / z + cx, fy * y / z + cy
            col, row = math.floor(u + 0.5), math.floor(v + 0.5)
            if not (0 <= col < width and 0 <= row < height):
                continue
            beyond = z + self.voxel_size_m + FREE_SPACE_NOISE_FRACTION * z
            radius_px = 0.5 * math.sqrt(3.0) * self.voxel_size_m * max(fx, fy) / z
            col_lo, col_hi = (
                max(0, math.floor(u - radius_px + 0.5)),
                min(width - 1, math.floor(u + radius_px + 0.5)),
            )
            row_lo, row_hi = (
                max(0, math.floor(v - radius_px + 0.5)),
                min(height - 1, math.floor(v + radius_px + 0.5)),
            )
            footprint = [
                (a, b)
                for a in range(row_lo // cell, row_hi // cell + 1)
                for b in range(col_lo // cell, col_hi // cell + 1)
            ]
            if hit:
                if all(self._cell_structure(frame, depth, labels, a, b) for a, b in footprint):
                    self._lower_other_classes(voxel)
                continue
            seen_through = all(self._cell_beyond(frame, depth, a, b, beyond) for a, b in footprint)
            if (
                not seen_through
                and self.structure_class_ids
                and other
                and self._cell_beyond(
                    frame, depth, row // cell, col // cell, z + FREE_SPACE_NOISE_FRACTION * z
                )
                and all(self._cell_structure(frame, depth, labels, a, b) for a, b in footprint)
            ):
                if any(s in self.structure_class_ids for s in voxel.classes):
                    self._lower_other_classes(voxel)  # the floor itself, or a wall: it stays
                    continue
                seen_through = True
            if not seen_through:
                continue
            for s in voxel.classes:
                voxel.classes[s] *= 1.0 - FREE_SPACE_DECAY
            voxel.hits = math.floor((1.0 - FREE_SPACE_DECAY) * voxel.hits)
            if voxel.hits == 0 or (
                voxel.classes and max(voxel.classes.values()) < FREE_SPACE_MIN_CONFIDENCE
            ):
                del self.voxels[index]  # a voxel kept keeps its last seq: the last that hit it

    def _lower_other_classes(self, voxel: ReferenceVoxel) -> None:
        for s in voxel.classes:
            if s not in self.structure_class_ids:
                voxel.classes[s] *= 1.0 - FREE_SPACE_DECAY

    def _cell_pixels(self, frame: Frame, a: int, b: int):
        cell = FREE_SPACE_CELL_PX
        for r in range(a * cell, min(frame.intrinsics.height, (a + 1) * cell)):
            for q in range(b * cell, min(frame.intrinsics.width, (b + 1) * cell)):
                yield r, q

    def _valid_m(self, frame: Frame, depth: list, r: int, q: int) -> float | None:
        pixel_m = float(depth[r][q]) * frame.depth_scale
        return (
            pixel_m if pixel_m > 0.0 and frame.min_depth_m <= pixel_m <= frame.max_depth_m else None
        )

    def _cell_beyond(self, frame: Frame, depth: list, a: int, b: int, beyond_m: float) -> bool:
        """Every pixel of cell (a, b) valid (a pixel that saw nothing says nothing), each depth in
        whole millimetres beyond `beyond_m`."""
        for r, q in self._cell_pixels(frame, a, b):
            pixel_m = self._valid_m(frame, depth, r, q)
            if pixel_m is None or not min(math.floor(pixel_m * 1000.0), 65535) * 0.001 > beyond_m:
                return False
        return True

    def _cell_structure(self, frame: Frame, depth: list, labels: list, a: int, b: int) -> bool:
        """Every pixel of cell (a, b) valid and labelled, not at a depth edge, with a structure
        class."""
        for r, q in self._cell_pixels(frame, a, b):
            pixel_m = self._valid_m(frame, depth, r, q)
            if (
                pixel_m is None
                or labels[r][q] not in self.structure_class_ids
                or self._at_depth_edge(frame, depth, r, q, pixel_m)
            ):
                return False
        return True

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
            chunk = mine[start : start + 256]
            if olds:
                lo = np.array([o.bbox_min_W for o in chunk])
                hi = np.array([o.bbox_max_W for o in chunk])
                overlap = np.all(lo[:, None, :] <= old_max[None], axis=2) & np.all(
                    old_min[None] <= hi[:, None, :], axis=2
                )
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


def components(index, label, reach_voxels: int) -> list[int]:
    """Per voxel (a list of (i, j, k), unique) its object's number: voxels of one label at most
    `reach_voxels` apart on every axis are one object, numbered in the order of their first
    voxel. The literal definition (every voxel against every other, a search from each voxel not
    yet numbered), the oracle of `tcsm.server.objects.link_components`."""
    index = [tuple(int(v) for v in voxel) for voxel in index]
    label = [int(v) for v in label]
    number = [-1] * len(index)
    count = 0
    for first in range(len(index)):
        if number[first] != -1:
            continue
        number[first], todo = count, [first]
        while todo:
            voxel = todo.pop()
            for other in range(len(index)):
                if (
                    number[other] == -1
                    and label[other] == label[voxel]
                    and max(abs(a - b) for a, b in zip(index[voxel], index[other], strict=True))
                    <= reach_voxels
                ):
                    number[other] = count
                    todo.append(other)
        count += 1
    return number

"""The settings of a `tcsm.server.map.SemanticMap` and the types its calls return or raise:
`MapSettings` (fixed when a map is created), `IntegrationResult`, `VoxelCloud`, `VoxelInfo`,
`VoxelState` / `VoxelRows` (what the store writes and loads back), `MapCounts`, and the query
errors `RemovalsForgotten` and `TooManyVoxels`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tcsm.schemas.frame import ObservationError
from tcsm.schemas.voxels import (
    BLOCK_SHIFT,
    DEFAULT_DEPTH_EDGE_RATIO,
    DEFAULT_FREE_SPACE,
    DEFAULT_GAMMA,
    DEFAULT_MAX_CLASSES,
    DEFAULT_RULE,
    DEFAULT_VOXEL_SIZE_M,
    FREE_SPACE_MODES,
    MAX_CLASSES_LIMIT,
    MAX_VOXEL_SIZE_M,
    MIN_VOXEL_SIZE_M,
    pack_keys,
    unpack_keys,
    validate_depth_edge_ratio,
    validate_rule,
)


@dataclass(frozen=True)
class MapSettings:
    """Settings fixed when a map is created."""

    voxel_size_m: float = DEFAULT_VOXEL_SIZE_M
    """Voxel edge in metres; allowed: 0.001-10."""
    rule: str = DEFAULT_RULE
    """The confidence-weighted update (Eq. 2) or the replacement baseline; allowed: `weighted`,
    `replace`."""
    gamma: float = DEFAULT_GAMMA
    """Weight of a new observation in the weighted update; allowed: (0, 1]."""
    max_classes: int = DEFAULT_MAX_CLASSES
    """Classes a voxel keeps; a new class beyond that evicts the weakest; allowed: 1-64."""
    free_space: str = DEFAULT_FREE_SPACE
    """`decay`: voxels a frame sees through lose confidence and hits and are removed; `off`: the
    paper's update (voxels are only added); allowed: `off`, `decay`."""
    depth_edge_ratio: float = DEFAULT_DEPTH_EDGE_RATIO
    """A pixel whose 5 x 5 neighbourhood spans more than this share of its depth (a silhouette,
    where a segmenter's mask bleeds onto what lies behind) adds its geometry but not its label; `0`
    keeps every label (the paper's update); allowed: 0-10."""

    def __post_init__(self) -> None:
        if (
            isinstance(self.voxel_size_m, bool)
            or not isinstance(self.voxel_size_m, (int, float))
            or not math.isfinite(self.voxel_size_m)
            or not MIN_VOXEL_SIZE_M <= self.voxel_size_m <= MAX_VOXEL_SIZE_M
        ):
            raise ValueError(
                f"voxel_size_m must be a number in [{MIN_VOXEL_SIZE_M}, "
                f"{MAX_VOXEL_SIZE_M}] metres, got {self.voxel_size_m!r}"
            )
        rule, gamma = validate_rule(self.rule, self.gamma)
        if self.free_space not in FREE_SPACE_MODES:
            raise ValueError(
                f"free_space must be one of {', '.join(FREE_SPACE_MODES)}, got {self.free_space!r}"
            )
        object.__setattr__(self, "voxel_size_m", float(self.voxel_size_m))
        object.__setattr__(self, "gamma", gamma)
        if (
            isinstance(self.max_classes, bool)
            or not isinstance(self.max_classes, int)
            or not 1 <= self.max_classes <= MAX_CLASSES_LIMIT
        ):
            raise ValueError(
                f"max_classes must be an integer in [1, {MAX_CLASSES_LIMIT}], "
                f"got {self.max_classes!r}"
            )
        try:
            ratio = validate_depth_edge_ratio(self.depth_edge_ratio)
            object.__setattr__(self, "depth_edge_ratio", ratio)
        except ObservationError as error:
            raise ValueError(str(error)) from None


@dataclass(frozen=True)
class IntegrationResult:
    """What one integrate call did."""

    seq: int
    valid_pixels: int
    voxels_updated: int  # hit by this observation
    voxels_created: int
    out_of_range: int
    voxels_seen_through: int = 0  # free space `decay`: lowered, not hit
    voxels_removed: int = 0  # of those, removed (their keys are in `SemanticMap.removed_since`)


@dataclass(frozen=True)
class VoxelCloud:
    """Voxels as arrays: index (N, 3) int32, centers_W (N, 3) float64, label, confidence, ..."""

    index: np.ndarray
    centers_W: np.ndarray
    label: np.ndarray
    confidence: np.ndarray
    hits: np.ndarray
    last_seq: np.ndarray
    seq: int

    def __len__(self) -> int:
        return int(self.index.shape[0])


class RemovalsForgotten(LookupError):
    """Asked which voxels were removed since a seq older than the map still remembers
    (`SemanticMap.removals_horizon`): start again from the whole map."""


class TooManyVoxels(ValueError):
    """A voxel query matching more than its `max_voxels`: `found` of them, refused before any was
    gathered."""

    def __init__(self, found: int, max_voxels: int) -> None:
        super().__init__(f"the query matches {found} voxels, more than max_voxels={max_voxels}")
        self.found, self.max_voxels = found, max_voxels


@dataclass(frozen=True)
class VoxelInfo:
    """The full state of one voxel."""

    index: tuple[int, int, int]
    classes: dict[int, float]
    label: int
    hits: int
    last_seq: int
    seq: int


@dataclass(frozen=True)
class VoxelState:
    """The complete state of some voxels as arrays: what the store writes and loads back.

    `classes` and `confidences` are (N, max_classes); a voxel's entries come first and unused ones
    hold class UNLABELED with confidence 0.
    """

    index: np.ndarray  # (N, 3) int32
    hits: np.ndarray  # (N,) uint32
    last_seq: np.ndarray  # (N,) uint32
    classes: np.ndarray  # (N, max_classes) uint16
    confidences: np.ndarray  # (N, max_classes) float32

    def __len__(self) -> int:
        return int(self.index.shape[0])


@dataclass(frozen=True)
class VoxelRows:
    """Voxels' full state as copied out of the pool, unsorted (`VoxelState` once sorted)."""

    keys: np.ndarray  # (N,) packed voxel keys
    hits: np.ndarray
    last_seq: np.ndarray
    classes: np.ndarray
    confidences: np.ndarray

    def sorted(self) -> VoxelState:
        """By block, then by voxel index."""
        block_of = pack_keys(unpack_keys(self.keys) >> BLOCK_SHIFT)
        order = np.lexsort((self.keys, block_of))
        return VoxelState(
            index=unpack_keys(self.keys[order]),
            hits=self.hits[order],
            last_seq=self.last_seq[order],
            classes=self.classes[order],
            confidences=self.confidences[order],
        )


@dataclass(frozen=True)
class MapCounts:
    voxels: int
    blocks: int
    per_class: dict[int, int]
    seq: int

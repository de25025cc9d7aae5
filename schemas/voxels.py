"""Voxel and block indexing, update-rule names and a map's defaults, voxel observations, the
reduction of a frame to one, and the one decoder of an observation's wire tree.

- `voxel_index = floor(p_W / voxel_size_m)` as int32 triples; blocks are 8x8x8 voxels and
  `block_index = voxel_index >> 3` (an arithmetic shift, so it floors for negative indices too).
- A voxel index packs into one int64 key (`pack_keys`): 21 bits per axis, so every axis spans
  [-2**20, 2**20) voxels: +-52 km at 5 cm voxels, +-10.4 km at 1 cm.
- A `VoxelObservation` is a frame reduced to one row per (voxel, class) group (docs/ARCHITECTURE.md
  "The TCSM update"): applying it to a map gives the same result as applying the frame.
  `VoxelObservation.from_frame` is the one definition of that reduction; its steps are computed
  by `ReductionSteps` here (numpy) or by the server's numba subclass.
- `observation_from_wire` turns a decoded wire tree into a Frame or a VoxelObservation.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from tcsm.schemas.camera import Intrinsics, IntrinsicsError, PoseError, backproject, validate_pose
from tcsm.schemas.codec import CodecError, array_from_wire, array_to_wire
from tcsm.schemas.frame import UNLABELED, Frame, ObservationError, validate_agent

BLOCK_SIZE = 8
BLOCK_SHIFT = 3
KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)
MIN_VOXEL_COORD = -KEY_OFFSET
MAX_VOXEL_COORD = KEY_OFFSET - 1

RULES = ("weighted", "replace")

# A map's settings when its creator names none, and their bounds: the one definition that the
# API's `MapCreate`, the server's `MapSettings`, the reduction, the literal reference and the
# agent's experiments take. The paper's update: 5 cm voxels, the weighted rule with gamma 0.2 and
# at most 8 classes per voxel (`DEFAULT_FREE_SPACE` and `DEFAULT_DEPTH_EDGE_RATIO` are below).
DEFAULT_VOXEL_SIZE_M = 0.05
MIN_VOXEL_SIZE_M, MAX_VOXEL_SIZE_M = 0.001, 10
DEFAULT_RULE = "weighted"
DEFAULT_GAMMA = 0.2
DEFAULT_MAX_CLASSES = 8
MAX_CLASSES_LIMIT = 64  # the most classes a map may keep per voxel

# Free-space evidence (the map setting `free_space`; docs/ARCHITECTURE.md "Free space"). `off` is
# the paper's update; with `decay` an observation lowers the voxels its depth saw through.
FREE_SPACE_MODES = ("off", "decay")
DEFAULT_FREE_SPACE = "decay"  # new maps: docs/MAP.md's "Free space" says why
FREE_SPACE_CELL_PX = 4  # the free-space image's cells: 4 x 4 pixels, each its nearest depth
FREE_SPACE_DECAY = 0.5  # delta: a voxel seen through keeps (1 - delta) of each class confidence
FREE_SPACE_MIN_CONFIDENCE = 0.1  # tau: a voxel whose label confidence falls below is removed
# depth noise, a fraction of the range: seen through beyond z + s + 2% z
FREE_SPACE_NOISE_FRACTION = 0.02
# an observation's structure class ids (palette.STRUCTURE_CLASSES: 3 names)
MAX_STRUCTURE_CLASSES = 64

# Labels at depth edges (the map setting `depth_edge_ratio`; docs/ARCHITECTURE.md "Labels at depth
# edges"). A segmenter's mask and the depth image disagree by a pixel or two at an object's
# silhouette, so the pixels there carry the object's label onto the wall behind it (or the wall's
# onto the object): fused over frames, these become thin false objects. A pixel whose
# neighbourhood's depth spans more than `depth_edge_ratio` of its own depth keeps its depth
# (geometry and free space) but gives no label.
DEPTH_EDGE_RADIUS_PX = 2  # the neighbourhood: (2 r + 1) x (2 r + 1) pixels, the valid ones
DEFAULT_DEPTH_EDGE_RATIO = 0.05  # new maps; 0 keeps every label (the paper's update)
MAX_DEPTH_EDGE_RATIO = 10.0


def voxel_index(points_W: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """int32 (N, 3) voxel indices of world points; raises ObservationError outside the key range."""
    index = np.floor(np.asarray(points_W, dtype=np.float64) / voxel_size_m)
    if index.size and (index.min() < MIN_VOXEL_COORD or index.max() > MAX_VOXEL_COORD):
        raise ObservationError(
            f"a point lies outside the map's range: voxel indices must be in "
            f"[{MIN_VOXEL_COORD}, {MAX_VOXEL_COORD}] (+-{KEY_OFFSET * voxel_size_m:.0f} m at "
            f"{voxel_size_m} m voxels)"
        )
    return index.astype(np.int32)


def block_index(voxel_index_: np.ndarray) -> np.ndarray:
    """Block indices (N, 3) int32 of voxel indices: floor(voxel / 8)."""
    return np.right_shift(np.asarray(voxel_index_, dtype=np.int32), BLOCK_SHIFT)


def voxel_centers(voxel_index_: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """World coordinates (N, 3) float64 of voxel centres."""
    return (np.asarray(voxel_index_, dtype=np.float64) + 0.5) * voxel_size_m


def pack_keys(voxel_index_: np.ndarray) -> np.ndarray:
    """One int64 key per voxel index (N, 3) -> (N,); inverse of `unpack_keys`."""
    index = np.asarray(voxel_index_, dtype=np.int64) + KEY_OFFSET
    return (index[:, 0] << (2 * KEY_BITS)) | (index[:, 1] << KEY_BITS) | index[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """Voxel indices (N, 3) int32 of int64 keys."""
    keys = np.asarray(keys, dtype=np.int64)
    mask = (1 << KEY_BITS) - 1
    out = np.empty((keys.shape[0], 3), dtype=np.int32)
    out[:, 0] = (keys >> (2 * KEY_BITS)) - KEY_OFFSET
    out[:, 1] = ((keys >> KEY_BITS) & mask) - KEY_OFFSET
    out[:, 2] = (keys & mask) - KEY_OFFSET
    return out


def validate_rule(rule: str, gamma: float) -> tuple[str, float]:
    """Check an update rule name and its gamma; returns them normalised."""
    if rule not in RULES:
        raise ObservationError(f"rule must be one of {', '.join(RULES)}; got {rule!r}")
    try:
        gamma = float(gamma)
    except (TypeError, ValueError):
        raise ObservationError(f"gamma must be a number in (0, 1], got {gamma!r}") from None
    if not (0.0 < gamma <= 1.0):
        raise ObservationError(f"gamma must be in (0, 1], got {gamma}")
    return rule, gamma


RANGE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class VoxelObservation:
    """A frame reduced to per-(voxel, class) groups, in the order of each group's first pixel.

    Row k says: voxel `voxel_index[k]` received `n[k]` pixels of class `class_id[k]`, the first with
    confidence `first_confidence[k]`; `rest_weighted[k]` is the sum over the group's later pixels i
    = 2..n of gamma * (1 - gamma)**(n - i) * c_i. Rows with class `UNLABELED` carry geometry only (n
    pixel hits, confidences 0). For rule `replace`, each voxel has one labelled row, the class and
    confidence of its last labelled pixel, with n = its number of labelled pixels and rest_weighted
    = 0. A voxel observation is only valid for the rule, gamma, voxel size and `depth_edge_ratio`
    (the labels it dropped at depth edges) it was built for; a map refuses one built for other
    settings, except that any map takes one of ratio 0 (made without the rule: by hand, from a point
    cloud).

    `T_W_S` is the camera pose of the frame it was reduced from, if any (None for one built by other
    means): the store records it as the agent's pose. For a map with `free_space` `decay`,
    `free_depth_mm` is the frame's free-space image (`free_space_image`: per 4 x 4 pixel cell its
    nearest depth in whole millimetres, 0 where a pixel was invalid) and `intrinsics` its camera,
    from which the map finds the voxels the frame saw through; an observation without them clears
    nothing."""

    voxel_index: np.ndarray
    class_id: np.ndarray
    n: np.ndarray
    first_confidence: np.ndarray
    rest_weighted: np.ndarray
    voxel_size_m: float
    rule: str
    gamma: float
    agent_id: str
    agent_seq: int
    stamp_s: float = 0.0
    meta: dict = field(default_factory=dict)
    T_W_S: np.ndarray | None = None
    free_depth_mm: np.ndarray | None = None
    intrinsics: Intrinsics | None = None
    # cross-class free space: `free_structure_image` and the structure class ids it was made with
    free_structure: np.ndarray | None = None
    structure_class_ids: np.ndarray | None = None
    # the labels dropped at depth edges by the reduction; 0 (also when the wire form has none, as
    # observations made before the rule): every label kept
    depth_edge_ratio: float = 0.0

    def __post_init__(self) -> None:
        rule, gamma = validate_rule(self.rule, self.gamma)
        object.__setattr__(
            self, "depth_edge_ratio", validate_depth_edge_ratio(self.depth_edge_ratio)
        )
        object.__setattr__(self, "rule", rule)
        object.__setattr__(self, "gamma", gamma)
        if not (
            isinstance(self.voxel_size_m, (int, float))
            and math.isfinite(self.voxel_size_m)
            and self.voxel_size_m > 0
        ):
            raise ObservationError(
                f"voxel_size_m must be a positive number, got {self.voxel_size_m!r}"
            )
        agent_seq, stamp_s = validate_agent(self.agent_id, self.agent_seq, self.stamp_s)
        object.__setattr__(self, "agent_seq", agent_seq)
        object.__setattr__(self, "stamp_s", stamp_s)
        index = _as_array("voxel_index", self.voxel_index, (np.int32,))
        if index.ndim != 2 or index.shape[1] != 3:
            raise ObservationError(f"voxel_index must have shape (N, 3), got {index.shape}")
        rows = index.shape[0]
        # Outside the key range a voxel's packed key would spill into its neighbour axis's bits.
        if rows and (int(index.min()) < MIN_VOXEL_COORD or int(index.max()) > MAX_VOXEL_COORD):
            raise ObservationError(
                f"voxel_index must be in [{MIN_VOXEL_COORD}, {MAX_VOXEL_COORD}] on every axis "
                f"(the map's range), got {int(index.min())}..{int(index.max())}"
            )
        if self.T_W_S is not None:
            try:
                object.__setattr__(self, "T_W_S", validate_pose(self.T_W_S))
            except PoseError as error:
                raise ObservationError(str(error)) from None
        if (self.free_depth_mm is None) != (self.intrinsics is None) or (
            self.free_depth_mm is not None and self.T_W_S is None
        ):
            raise ObservationError(
                "free_depth_mm needs intrinsics and T_W_S (the camera that saw the free space), "
                "and intrinsics need free_depth_mm"
            )
        if self.free_depth_mm is not None:
            free = _as_array("free_depth_mm", self.free_depth_mm, (np.uint16,))
            cells = free_space_shape(self.intrinsics)
            if free.shape != cells:
                raise ObservationError(
                    f"free_depth_mm must have shape {cells} (the {self.intrinsics.height}x"
                    f"{self.intrinsics.width} image in cells of {FREE_SPACE_CELL_PX} pixels), "
                    f"got {free.shape}"
                )
        if (self.free_structure is None) != (self.structure_class_ids is None) or (
            self.free_structure is not None and self.free_depth_mm is None
        ):
            raise ObservationError(
                "free_structure needs structure_class_ids and free_depth_mm, and "
                "structure_class_ids need free_structure"
            )
        if self.free_structure is not None:
            structure = _as_array("free_structure", self.free_structure, (np.uint8,))
            if structure.shape != self.free_depth_mm.shape:
                raise ObservationError(
                    f"free_structure must have free_depth_mm's shape {self.free_depth_mm.shape}, "
                    f"got {structure.shape}"
                )
            if structure.size and int(structure.max()) > 1:
                raise ObservationError("free_structure must hold 0 or 1 in every cell")
            ids = _as_array("structure_class_ids", self.structure_class_ids, (np.uint16,))
            if ids.ndim != 1 or ids.shape[0] > MAX_STRUCTURE_CLASSES:
                raise ObservationError(
                    f"structure_class_ids must be a list of at most {MAX_STRUCTURE_CLASSES} "
                    f"class ids, got shape {ids.shape}"
                )
        columns = {
            "class_id": (np.uint16,),
            "n": (np.uint32,),
            "first_confidence": (np.float64,),
            "rest_weighted": (np.float64,),
        }
        for name, dtypes in columns.items():
            array = _as_array(name, getattr(self, name), dtypes)
            if array.shape != (rows,):
                raise ObservationError(
                    f"{name} has shape {array.shape} but voxel_index has {rows} rows; expected "
                    f"({rows},)"
                )
        if rows and int(self.n.min()) < 1:
            raise ObservationError("n must be >= 1 in every row (a group has at least one pixel)")
        labelled = self.class_id != UNLABELED
        first = self.first_confidence[labelled]
        if first.size and not (np.all(first >= 0.0) and np.all(first <= 1.0)):
            raise ObservationError("first_confidence must be in [0, 1] in every labelled row")
        rest = self.rest_weighted[labelled]
        # The weighted sum of a long run of confidences of 1 approaches 1 from below, but its float
        # accumulation can land an ulp or two above it: that is still a valid observation.
        if rest.size and not (np.all(rest >= 0.0) and np.all(rest <= 1.0 + RANGE_TOLERANCE)):
            raise ObservationError("rest_weighted must be in [0, 1] in every labelled row")

    @classmethod
    def of_validated_fields(cls, **fields) -> VoxelObservation:
        """The observation of fields that a VoxelObservation already validated, not checked again:
        the store's log form of an observation it has just validated (`log_form`), so that an
        observation is validated once, where it comes in."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(fields) - set(names)
        if unknown:
            raise TypeError(f"VoxelObservation has no field(s) {', '.join(sorted(unknown))}")
        observation = object.__new__(cls)
        for name, f in names.items():
            value = (
                fields[name]
                if name in fields
                else (f.default if f.default is not dataclasses.MISSING else f.default_factory())
            )
            object.__setattr__(observation, name, value)
        return observation

    def __len__(self) -> int:
        return int(self.voxel_index.shape[0])

    _ARRAYS = ("voxel_index", "class_id", "n", "first_confidence", "rest_weighted")
    _FREE_ARRAYS = ("free_depth_mm", "free_structure", "structure_class_ids")

    def to_wire(self, *, binary: bool = True) -> dict:
        """The observation as a wire tree for `tcsm.schemas.codec`."""
        tree = {"kind": "voxels"}
        tree.update(
            {name: array_to_wire(getattr(self, name), binary=binary) for name in self._ARRAYS}
        )
        tree.update(
            voxel_size_m=self.voxel_size_m,
            rule=self.rule,
            gamma=self.gamma,
            agent_id=self.agent_id,
            agent_seq=self.agent_seq,
            stamp_s=self.stamp_s,
            depth_edge_ratio=self.depth_edge_ratio,
        )
        if self.T_W_S is not None:
            tree["T_W_S"] = self.T_W_S.tolist()
        if self.free_depth_mm is not None:
            tree["free_depth_mm"] = array_to_wire(self.free_depth_mm, binary=binary)
            tree["intrinsics"] = self.intrinsics.as_dict()
        if self.free_structure is not None:
            tree["free_structure"] = array_to_wire(self.free_structure, binary=binary)
            tree["structure_class_ids"] = array_to_wire(self.structure_class_ids, binary=binary)
        return tree

    @classmethod
    def from_frame(
        cls,
        frame: Frame,
        voxel_size_m: float,
        rule: str = DEFAULT_RULE,
        gamma: float = DEFAULT_GAMMA,
        free_space: str = "off",
        depth_edge_ratio: float = DEFAULT_DEPTH_EDGE_RATIO,
        structure_class_ids=(),
        steps: ReductionSteps | None = None,
    ) -> VoxelObservation:
        """Reduce a frame to its voxel observation for a map with these settings; a `decay` map's
        `structure_class_ids` (its labels named in palette.STRUCTURE_CLASSES) give it cross-class
        free space. `free_space` is `off` unless given (an observation without free-space images,
        which any map takes), not a new map's DEFAULT_FREE_SPACE: pass the map's. The one
        definition of the reduction: `steps` computes its steps, numpy's (`ReductionSteps`) by
        default, the server's numba kernels in `tcsm.server.reduction`."""
        rule, gamma = validate_rule(rule, gamma)
        free_space = validate_free_space(free_space)
        depth_edge_ratio = validate_depth_edge_ratio(depth_edge_ratio)
        steps = NUMPY_STEPS if steps is None else steps
        (keys, class_id, n, first, rest), edge_free = steps.groups(
            frame, voxel_size_m, rule, gamma, depth_edge_ratio
        )
        free: dict = {}
        if free_space == "decay":
            structure_ids = structure_ids_array(structure_class_ids)
            free_depth_mm, structure = steps.free_space_images(frame, edge_free, structure_ids)
            free.update(free_depth_mm=free_depth_mm, intrinsics=frame.intrinsics)
            if structure is not None:
                free.update(free_structure=structure, structure_class_ids=structure_ids)
        return cls(
            voxel_index=unpack_keys(keys),
            class_id=class_id,
            n=n,
            first_confidence=first,
            rest_weighted=rest,
            voxel_size_m=float(voxel_size_m),
            rule=rule,
            gamma=gamma,
            agent_id=frame.agent_id,
            agent_seq=frame.agent_seq,
            stamp_s=frame.stamp_s,
            T_W_S=frame.T_W_S,
            depth_edge_ratio=depth_edge_ratio,
            **free,
        )


def validate_depth_edge_ratio(ratio) -> float:
    if (
        isinstance(ratio, bool)
        or not isinstance(ratio, (int, float))
        or not math.isfinite(ratio)
        or not 0.0 <= ratio <= MAX_DEPTH_EDGE_RATIO
    ):
        raise ObservationError(
            f"depth_edge_ratio must be a number in [0, {MAX_DEPTH_EDGE_RATIO:g}] (0 keeps every "
            f"label), got {ratio!r}"
        )
    return float(ratio)


def depth_edges(frame: Frame, depth_edge_ratio: float) -> np.ndarray:
    """(H, W) bool: the valid pixels at a depth edge, whose labels the map does not take. A pixel is
    at a depth edge when the valid depths of its (2 r + 1)^2 neighbourhood (r =
    DEPTH_EDGE_RADIUS_PX, clipped at the image's border, the pixel itself included) span more than
    `depth_edge_ratio` times its own depth: max - min > ratio * d, in the image's raw units
    (millimetres or metres: the scale cancels), float64. A ratio of 0 marks none."""
    valid = frame.valid_mask()
    if depth_edge_ratio == 0.0:
        return np.zeros(valid.shape, dtype=bool)
    r = DEPTH_EDGE_RADIUS_PX
    raw = frame.depth.astype(np.float64)
    low = np.pad(np.where(valid, raw, np.inf), r, constant_values=np.inf)
    high = np.pad(np.where(valid, raw, -np.inf), r, constant_values=-np.inf)
    window = (2 * r + 1, 2 * r + 1)
    nearest = np.lib.stride_tricks.sliding_window_view(low, window).min(axis=(2, 3))
    farthest = np.lib.stride_tricks.sliding_window_view(high, window).max(axis=(2, 3))
    with np.errstate(invalid="ignore"):
        return valid & (farthest - nearest > depth_edge_ratio * raw)


def edge_free_labels(frame: Frame, depth_edge_ratio: float) -> np.ndarray:
    """The frame's labels with UNLABELED at its depth edges (`depth_edges`)."""
    if depth_edge_ratio == 0.0:
        return frame.labels
    return np.where(
        depth_edges(frame, depth_edge_ratio), np.uint16(UNLABELED), frame.labels
    ).astype(np.uint16)


def validate_free_space(free_space: str) -> str:
    if free_space not in FREE_SPACE_MODES:
        raise ObservationError(
            f"free_space must be one of {', '.join(FREE_SPACE_MODES)}; got {free_space!r}"
        )
    return free_space


def free_space_shape(intrinsics: Intrinsics) -> tuple[int, int]:
    """The free-space image's (rows, columns) of cells for an image."""
    return (-(-intrinsics.height // FREE_SPACE_CELL_PX), -(-intrinsics.width // FREE_SPACE_CELL_PX))


def free_space_image(frame: Frame) -> np.ndarray:
    """The frame's free-space image (the server's numba kernel computes the same): per cell of
    FREE_SPACE_CELL_PX x FREE_SPACE_CELL_PX pixels (fewer in the last row and column of cells), the
    nearest depth in whole millimetres (rounded down, at most 65535) when every pixel of the cell
    is valid, else 0."""
    cell = FREE_SPACE_CELL_PX
    rows, cols = free_space_shape(frame.intrinsics)
    depth = np.full((rows * cell, cols * cell), np.inf)  # the padding: beyond any depth, and valid
    valid = np.ones(depth.shape, dtype=bool)
    height, width = frame.depth.shape
    depth[:height, :width] = frame.depth_m()
    valid[:height, :width] = frame.valid_mask()
    depth = depth.reshape(rows, cell, cols, cell)
    complete = valid.reshape(rows, cell, cols, cell).all(axis=(1, 3))
    nearest = np.where(complete, depth.min(axis=(1, 3)), 0.0)
    return np.minimum(np.floor(nearest * 1000.0), 65535.0).astype(np.uint16)


def structure_ids_array(structure_class_ids) -> np.ndarray:
    """The class ids a map counts as structure (its labels named in palette.STRUCTURE_CLASSES), as
    the sorted uint16 array observations carry."""
    return np.unique(np.asarray(list(structure_class_ids), dtype=np.uint16))


def free_structure_image(
    frame: Frame, edge_free: np.ndarray, structure_ids: np.ndarray
) -> np.ndarray:
    """uint8 per free-space cell (`free_space_shape`): 1 where every pixel of the cell is valid and
    labelled, after depth edges (`edge_free`: the frame's `edge_free_labels`), with one of
    `structure_ids` (`structure_ids_array`), else 0.
    Where such a cell lies behind a voxel of another class, the floor or wall was seen where an
    object stood (docs/ARCHITECTURE.md "Free space")."""
    cell = FREE_SPACE_CELL_PX
    rows, cols = free_space_shape(frame.intrinsics)
    # the padding: no pixel, no objection
    structure = np.ones((rows * cell, cols * cell), dtype=bool)
    height, width = frame.depth.shape
    structure[:height, :width] = frame.valid_mask() & np.isin(edge_free, structure_ids)
    return structure.reshape(rows, cell, cols, cell).all(axis=(1, 3)).astype(np.uint8)


class ReductionSteps:
    """How the steps of a frame's reduction (`VoxelObservation.from_frame`) are computed: here in
    numpy, the definition, and all a client or an agent needs. The server's subclass
    (`tcsm.server.reduction.FastSteps`) computes the same numbers with numba kernels, about 50
    times faster; tests/test_map.py, tests/test_free_space.py and tests/test_depth_edges.py hold
    the two equal."""

    def groups(
        self, frame: Frame, voxel_size_m: float, rule: str, gamma: float, depth_edge_ratio: float
    ) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        """The frame's (voxel, class) groups as (packed voxel key int64, class uint16, n uint32,
        first confidence float64, rest weighted float64), one row per `VoxelObservation` row (under
        the weighted rule in the order of each group's first pixel), with the frame's labels after
        depth edges (`edge_free_labels`)."""
        pixel = np.flatnonzero(frame.valid_mask())
        points_W = backproject(frame.depth_m(), frame.intrinsics, frame.T_W_S).reshape(-1, 3)[pixel]
        keys = pack_keys(voxel_index(points_W, voxel_size_m))
        edge_free = edge_free_labels(frame, depth_edge_ratio)
        labels = edge_free.reshape(-1)[pixel]
        confidences = frame.confidences_float().reshape(-1)[pixel]
        # Sort by (voxel, class), stable so each group keeps pixel order.
        order = np.lexsort((labels, keys))
        keys_sorted, labels_sorted = keys[order], labels[order]
        conf_sorted = confidences[order]
        if order.size:
            changed = (keys_sorted[1:] != keys_sorted[:-1]) | (
                labels_sorted[1:] != labels_sorted[:-1]
            )
            starts = np.flatnonzero(np.r_[True, changed])
        else:
            starts = np.zeros(0, dtype=np.int64)
        counts = np.diff(np.r_[starts, order.size]).astype(np.int64)
        group_of = np.repeat(np.arange(starts.size), counts)
        position = np.arange(order.size) - starts[group_of]  # 0-based position i - 1
        first_pixel = order[starts]
        first_conf = conf_sorted[starts] if starts.size else np.zeros(0)
        n_of = counts[group_of]
        if rule == "weighted":
            weight = gamma * (1.0 - gamma) ** (n_of - 1 - position)
            weight[position == 0] = 0.0
            rest = np.bincount(group_of, weights=weight * conf_sorted, minlength=starts.size)
            group_keys, group_labels, group_n = keys_sorted[starts], labels_sorted[starts], counts
        else:
            group_keys, group_labels = keys_sorted[starts], labels_sorted[starts]
            group_n, rest = counts, np.zeros(starts.size)
            # replace: per voxel keep one labelled row, its last labelled pixel's class.
            last_pixel = order[starts + counts - 1]
            last_conf = conf_sorted[starts + counts - 1]
            labelled = group_labels != UNLABELED
            lab_idx = np.flatnonzero(labelled)
            keep = np.ones(starts.size, dtype=bool)
            n_labelled = np.zeros(starts.size, dtype=np.int64)
            if lab_idx.size:
                # among the labelled groups of a voxel, the one whose last pixel is latest wins
                by_voxel = lab_idx[np.lexsort((last_pixel[lab_idx], group_keys[lab_idx]))]
                is_last = np.r_[group_keys[by_voxel][1:] != group_keys[by_voxel][:-1], True]
                winners = by_voxel[is_last]
                keep[lab_idx] = False
                keep[winners] = True
                voxel_keys = group_keys[by_voxel]
                voxel_start = np.flatnonzero(np.r_[True, voxel_keys[1:] != voxel_keys[:-1]])
                totals = np.add.reduceat(counts[by_voxel], voxel_start)
                n_labelled[winners] = totals
                first_conf = first_conf.copy()
                first_conf[winners] = last_conf[winners]
            group_n = np.where(labelled, n_labelled, counts)
            group_keys, group_labels = group_keys[keep], group_labels[keep]
            group_n, rest, first_conf = group_n[keep], rest[keep], first_conf[keep]
            first_pixel = first_pixel[keep]
        # UNLABELED rows carry geometry only: their confidences are 0.
        geometry_only = group_labels == UNLABELED
        first_conf = np.where(geometry_only, 0.0, first_conf)
        rest = np.where(geometry_only, 0.0, rest)
        # Rows in the order of each group's first pixel (the order the per-pixel loop meets them).
        row_order = np.argsort(first_pixel, kind="stable")
        return (
            group_keys[row_order],
            group_labels[row_order].astype(np.uint16),
            group_n[row_order].astype(np.uint32),
            np.asarray(first_conf, dtype=np.float64)[row_order],
            np.asarray(rest, dtype=np.float64)[row_order],
        ), edge_free

    def free_space_images(
        self, frame: Frame, edge_free: np.ndarray, structure_ids: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The frame's free-space image (`free_space_image`) and, when the map has structure
        classes (`structure_ids`, as `structure_ids_array` gives them), its structure image
        (`free_structure_image`); None without them."""
        structure = None
        if len(structure_ids):
            structure = free_structure_image(frame, edge_free, structure_ids)
        return free_space_image(frame), structure


NUMPY_STEPS = ReductionSteps()


def _as_array(name: str, value, dtypes: tuple) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ObservationError(f"{name} must be a numpy array, got {type(value).__name__}")
    if value.dtype.type not in dtypes:
        allowed = " or ".join(np.dtype(d).name for d in dtypes)
        raise ObservationError(f"{name} must have dtype {allowed}, got {value.dtype.name}")
    return value


# ------------------------------------------------------------------------- the wire
# An observation's one way in: the codec (`unpackb`, `loads_json`) turns bytes into a tree whose
# arrays are numpy arrays, then `observation_from_wire` turns the tree into a Frame or a
# VoxelObservation, whose constructor validates it, once. Every transport (REST, the bus) and the
# store's `wire` log rows come this way.

_WIRE_FIELDS = {  # kind -> (required fields, optional fields), the wire tree's `kind` aside
    "frame": (
        ("depth", "labels", "confidences", "intrinsics", "T_W_S", "agent_id", "agent_seq"),
        ("stamp_s", "min_depth_m", "max_depth_m"),
    ),
    "voxels": (
        VoxelObservation._ARRAYS + ("voxel_size_m", "rule", "gamma", "agent_id", "agent_seq"),
        ("stamp_s", "T_W_S", "intrinsics", "depth_edge_ratio") + VoxelObservation._FREE_ARRAYS,
    ),
}
_WIRE_ARRAYS = {
    "frame": ("depth", "labels", "confidences"),
    "voxels": VoxelObservation._ARRAYS + VoxelObservation._FREE_ARRAYS,
}


def observation_from_wire(obj) -> Frame | VoxelObservation:
    """A frame or a voxel observation from a decoded wire tree, by its `kind` field;
    ObservationError names what is wrong. A frame's `T_W_S` may be a 4x4 nested list or
    {"translation": [x, y, z], "quaternion_xyzw": [...]}."""
    kind = obj.get("kind") if isinstance(obj, dict) else None
    if kind not in _WIRE_FIELDS:
        raise ObservationError(f"an observation must have kind 'frame' or 'voxels', got {kind!r}")
    required, optional = _WIRE_FIELDS[kind]
    fields = {k: v for k, v in obj.items() if k != "kind"}
    missing = [name for name in required if name not in fields]
    if missing:
        raise ObservationError(f"{kind} is missing field(s): {', '.join(missing)}")
    unknown = sorted(set(fields) - set(required) - set(optional))
    if unknown:
        raise ObservationError(
            f"{kind} has unknown field(s): {', '.join(unknown)}; "
            f"allowed: {', '.join(required + optional)}"
        )
    for name in _WIRE_ARRAYS[kind]:
        if name in fields:
            fields[name] = _wire_array(fields[name], name)
    if "intrinsics" in fields:
        fields["intrinsics"] = intrinsics_from_wire(fields["intrinsics"])
    if kind == "voxels":
        return VoxelObservation(**fields)
    pose = fields["T_W_S"]
    if isinstance(pose, dict):
        if set(pose) != {"translation", "quaternion_xyzw"}:
            raise ObservationError(
                "T_W_S as a map must have exactly translation and quaternion_xyzw"
            )
        fields["T_W_S"] = (pose["translation"], pose["quaternion_xyzw"])
    elif isinstance(pose, np.ndarray):
        fields["T_W_S"] = np.asarray(pose, dtype=np.float64)
    return Frame(**fields)


def intrinsics_from_wire(intrinsics) -> Intrinsics:
    """Intrinsics from their wire map (`Intrinsics.as_dict`); ObservationError names what is
    wrong."""
    names = {"fx", "fy", "cx", "cy", "width", "height"}
    if not isinstance(intrinsics, dict) or set(intrinsics) != names:
        raise ObservationError(
            "intrinsics must be a map with exactly fx, fy, cx, cy, width, height"
        )
    try:
        return Intrinsics(**intrinsics)
    except IntrinsicsError as error:
        raise ObservationError(str(error)) from None


def _wire_array(value, name: str) -> np.ndarray:
    """An array field of a wire tree: already an ndarray when the codec decoded the tree, still a
    {dtype, shape, data} map in a tree built in Python (`to_wire()`)."""
    if isinstance(value, np.ndarray):
        return value
    try:
        return array_from_wire(value, field=name)
    except CodecError as error:
        raise ObservationError(str(error)) from None

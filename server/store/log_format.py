"""The store's log format: how an observation's row in `observations.payload` is encoded.

An observation is logged in the compact form (`COMPACT`, docs/ARCHITECTURE.md "The store"), about
a third of the bytes of its msgpack wire form (`WIRE`, the format of logs written before it, still
read). At 2 cm a frame's voxel observation has tens of thousands of rows and its bytes, written to
the WAL, fsynced and copied into the file by the WAL checkpoints, were most of a commit's time.

The compact form is a msgpack tree (`tcsm.schemas.codec`) of the observation's fields with its
rows, in their order, as:
- `voxel_delta` int8 (N, 3): each row's voxel index minus the previous row's; rows are in the
  order of their first pixel, so neighbours are almost always within 127 voxels. The rows where
  that is not so, and row 0, are `jump_rows` (uint32, increasing), whose whole voxel indices are
  `jump_voxels` int32 (J, 3) (their `voxel_delta` is 0);
- `classes` uint16 (C,), the observation's distinct class ids in the order they first appear, and
  `class_of_row` (uint8 when C <= 256, else uint16), each row's position in `classes`;
- `n` in the narrowest of uint8, uint16, uint32 that holds its largest value;
- `first_confidence` and `rest_weighted` as float32: the map keeps confidences as float32, and the
  update of a float32-rounded row stays within the 1e-5 the fast path is held to (a frame's
  float32 confidences make `first_confidence` exact).

The voxel observation the writer applies is the one decoded from the bytes it logs
(`log_form`), so a replay of the log rebuilds the map in memory bit for bit.
"""

from __future__ import annotations

import msgpack
import numpy as np

from tcsm.schemas.codec import CodecError, packb, unpackb
from tcsm.schemas.frame import ObservationError
from tcsm.schemas.voxels import (
    MAX_VOXEL_COORD,
    MIN_VOXEL_COORD,
    VoxelObservation,
    intrinsics_from_wire,
    observation_from_wire,
)
from tcsm.server.kernels import log_rows
from tcsm.server.store.state import StoreError

# the msgpack wire form (`VoxelObservation.to_wire`), logs written before the compact form
WIRE = "wire"
COMPACT = "compact1"
LOG_FORMATS = (WIRE, COMPACT)
DELTA_LIMIT = 127  # the largest |voxel delta| of a row that is not a jump row (int8)
COMPACT_FIELDS = (
    "rows",
    "voxel_delta",
    "jump_rows",
    "jump_voxels",
    "classes",
    "class_of_row",
    "n",
    "first_confidence",
    "rest_weighted",
    "voxel_size_m",
    "rule",
    "gamma",
    "agent_id",
    "agent_seq",
    "stamp_s",
)
# absent ratio: 0, every label
OPTIONAL_FIELDS = (
    "T_W_S",
    "free_depth_mm",
    "intrinsics",
    "depth_edge_ratio",
    # free_structure, a bit per cell (np.packbits)
    "free_structure_bits",
    "structure_class_ids",
)


def narrowest_unsigned(largest: int) -> type:
    for dtype in (np.uint8, np.uint16, np.uint32):
        if largest <= np.iinfo(dtype).max:
            return dtype
    raise ValueError(f"{largest} does not fit in uint32")


def encode(observation: VoxelObservation) -> bytes:
    """The compact log payload of a voxel observation."""
    rows = len(observation)
    delta = np.empty((rows, 3), np.int8)
    jump_rows = np.empty(rows, np.uint32)
    jumps = log_rows.encode_voxel_deltas(observation.voxel_index, DELTA_LIMIT, delta, jump_rows)
    jump_rows = jump_rows[:jumps]
    classes = np.empty(rows, np.uint16)
    class_of_row = np.empty(rows, np.uint16)
    distinct = log_rows.class_positions(observation.class_id, classes, class_of_row)
    tree = {
        "rows": rows,
        "voxel_delta": delta,
        "jump_rows": jump_rows,
        "jump_voxels": observation.voxel_index[jump_rows],
        "classes": classes[:distinct],
        "class_of_row": class_of_row.astype(np.uint8) if distinct <= 256 else class_of_row,
        "n": observation.n.astype(narrowest_unsigned(int(observation.n.max(initial=0)))),
        "first_confidence": observation.first_confidence.astype(np.float32),
        "rest_weighted": observation.rest_weighted.astype(np.float32),
        "voxel_size_m": observation.voxel_size_m,
        "rule": observation.rule,
        "gamma": observation.gamma,
        "agent_id": observation.agent_id,
        "agent_seq": observation.agent_seq,
        "stamp_s": observation.stamp_s,
    }
    if observation.T_W_S is not None:
        tree["T_W_S"] = observation.T_W_S.tolist()
    if observation.free_depth_mm is not None:
        tree["free_depth_mm"] = observation.free_depth_mm
        tree["intrinsics"] = observation.intrinsics.as_dict()
    if observation.depth_edge_ratio:
        tree["depth_edge_ratio"] = observation.depth_edge_ratio
    if observation.free_structure is not None:
        tree["free_structure_bits"] = np.packbits(observation.free_structure, axis=None)
        tree["structure_class_ids"] = observation.structure_class_ids
    return packb(tree)


def _array(tree: dict, name: str, dtypes: tuple[type, ...], shape: tuple) -> np.ndarray:
    value = tree[name]
    if not isinstance(value, np.ndarray) or value.dtype.type not in dtypes or value.shape != shape:
        allowed = " or ".join(np.dtype(d).name for d in dtypes)
        found = (
            f"{value.dtype.name} {value.shape}"
            if isinstance(value, np.ndarray)
            else type(value).__name__
        )
        raise ObservationError(f"{name} must be a {allowed} array of shape {shape}, got {found}")
    return value


def decode_compact(payload: bytes, *, validated: bool = False) -> VoxelObservation:
    """The voxel observation of a compact payload; ObservationError or CodecError if malformed.
    `validated`: the payload was just encoded from a validated observation (`log_form`), whose
    fields are not checked again."""
    tree = unpackb(payload)
    if not isinstance(tree, dict) or not set(COMPACT_FIELDS) <= set(tree) <= set(
        COMPACT_FIELDS + OPTIONAL_FIELDS
    ):
        keys = sorted(tree) if isinstance(tree, dict) else type(tree).__name__
        raise ObservationError(
            f"a compact log payload has the fields {', '.join(COMPACT_FIELDS)} "
            f"(and optionally {', '.join(OPTIONAL_FIELDS)}), got {keys}"
        )
    rows = tree["rows"]
    if not isinstance(rows, int) or rows < 0:
        raise ObservationError(f"rows must be a non-negative integer, got {rows!r}")
    delta = _array(tree, "voxel_delta", (np.int8,), (rows, 3))
    jump_rows = tree["jump_rows"]
    jumps = jump_rows.shape[0] if isinstance(jump_rows, np.ndarray) and jump_rows.ndim == 1 else -1
    jump_rows = _array(tree, "jump_rows", (np.uint32,), (jumps,))
    jump_voxels = _array(tree, "jump_voxels", (np.int32,), (jumps, 3))
    voxel = np.empty((rows, 3), np.int32)
    wrong_row = log_rows.decode_voxel_deltas(
        delta, jump_rows, jump_voxels, MIN_VOXEL_COORD, MAX_VOXEL_COORD, voxel
    )
    if wrong_row >= 0:
        raise ObservationError(
            f"the voxel indices are wrong from row {wrong_row}: jump_rows must increase strictly "
            f"from row 0 within the rows, and every voxel lie in [{MIN_VOXEL_COORD}, "
            f"{MAX_VOXEL_COORD}] on every axis"
        )
    classes = tree["classes"]
    classes = _array(
        tree,
        "classes",
        (np.uint16,),
        (classes.shape[0] if isinstance(classes, np.ndarray) else -1,),
    )
    class_of_row = _array(tree, "class_of_row", (np.uint8, np.uint16), (rows,))
    if rows and int(class_of_row.max()) >= classes.shape[0]:
        raise ObservationError(f"class_of_row must index the {classes.shape[0]} classes")
    tree_n = _array(tree, "n", (np.uint8, np.uint16, np.uint32), (rows,))
    fields = {
        "voxel_index": voxel,
        "class_id": classes[class_of_row],
        "n": tree_n.astype(np.uint32),
        "first_confidence": _array(tree, "first_confidence", (np.float32,), (rows,)).astype(
            np.float64
        ),
        "rest_weighted": _array(tree, "rest_weighted", (np.float32,), (rows,)).astype(np.float64),
    }
    for name in (
        "voxel_size_m",
        "rule",
        "gamma",
        "agent_id",
        "agent_seq",
        "stamp_s",
        "T_W_S",
        "free_depth_mm",
        "depth_edge_ratio",
    ):
        if name in tree:
            fields[name] = tree[name]
    if "T_W_S" in fields:
        fields["T_W_S"] = np.asarray(fields["T_W_S"], dtype=np.float64)
    if "intrinsics" in tree:
        fields["intrinsics"] = intrinsics_from_wire(tree["intrinsics"])
    if "free_structure_bits" in tree or "structure_class_ids" in tree:
        cells = fields.get("free_depth_mm")
        if (
            not isinstance(cells, np.ndarray)
            or cells.ndim != 2
            or "structure_class_ids" not in tree
        ):
            raise ObservationError("free_structure_bits need free_depth_mm and structure_class_ids")
        bits = _array(tree, "free_structure_bits", (np.uint8,), (-(-cells.size // 8),))
        fields["free_structure"] = np.unpackbits(bits, count=cells.size).reshape(cells.shape)
        fields["structure_class_ids"] = tree["structure_class_ids"]
    if validated:
        return VoxelObservation.of_validated_fields(**fields)
    return VoxelObservation(**fields)


def decode(log_format: str, payload: bytes, what: str) -> VoxelObservation:
    """The voxel observation of a log row in either format; StoreError naming `what` (the map and
    seq) if the row is not one."""
    try:
        if log_format == COMPACT:
            return decode_compact(payload)
        if log_format == WIRE:
            observation = observation_from_wire(unpackb(payload))
            if not isinstance(observation, VoxelObservation):
                raise ObservationError(
                    f"the log holds voxel observations, not a {type(observation).__name__}"
                )
            return observation
        raise ObservationError(
            f"unknown log format {log_format!r} (this tcsm reads {', '.join(LOG_FORMATS)})"
        )
    except (ObservationError, CodecError, msgpack.ExtraData, TypeError, ValueError) as error:
        raise StoreError(
            f"{what} in the log cannot be read ({error}); the database is damaged: restore it "
            "from a backup"
        ) from None


def log_form(observation: VoxelObservation) -> tuple[bytes, VoxelObservation]:
    """The payload the store logs for an observation, and the observation that payload replays to
    (what the writer applies, so the map in memory is the map a restart rebuilds). `observation`
    was validated where it came in (its constructor), so its log form is not checked again."""
    payload = encode(observation)
    return payload, decode_compact(payload, validated=True)

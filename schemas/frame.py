"""`Frame`: one depth + segmentation observation from an agent's camera.

A frame carries, per pixel, a depth, a class id and the segmenter's confidence in it:
- `depth`: (H, W) float32 metres, or uint16 millimetres (as most RGB-D drivers publish). A pixel
  whose depth is NaN, inf, 0, or outside [min_depth_m, max_depth_m] is invalid: it is skipped.
- `labels`: (H, W) uint16 class ids; `UNLABELED` (65535) marks a pixel with geometry but no
  semantic label (it updates the voxel's hit count, never its class dictionary).
- `confidences`: (H, W) float32 in [0, 1], or uint8 meaning value / 255.
- `intrinsics` (width and height must match the arrays), `T_W_S` (validated rigid transform),
  `agent_id` (letters, digits, `-`, `_`, `.`), `agent_seq` (the agent's own counter, >= 0, which
  makes a resend idempotent), `stamp_s` (seconds since the epoch, the capture time).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from tcsm.schemas.camera import Intrinsics, validate_pose
from tcsm.schemas.codec import array_to_wire
from tcsm.schemas.ids import ID_RULE, is_valid_id

UNLABELED = 65535
MAX_CLASS_ID = UNLABELED - 1
DEFAULT_MIN_DEPTH_M = 0.1
DEFAULT_MAX_DEPTH_M = 10.0


class ObservationError(ValueError):
    """An observation (frame or voxel observation) that cannot be integrated; says why."""


MAX_AGENT_SEQ = 2**63 - 1  # the store's agent_seq column is a signed 64-bit integer


def validate_agent(agent_id, agent_seq, stamp_s) -> tuple[int, float]:
    """Check the agent identity fields shared by frames and voxel observations; the agent_seq and
    stamp_s as Python int and float (what the store binds: SQLite's integers are signed 64-bit)."""
    if not is_valid_id(agent_id):
        raise ObservationError(f"agent_id must be {ID_RULE}, got {agent_id!r}")
    if (
        isinstance(agent_seq, (bool, np.bool_))
        or not isinstance(agent_seq, (int, np.integer))
        or not 0 <= agent_seq <= MAX_AGENT_SEQ
    ):
        raise ObservationError(
            f"agent_seq must be an integer in [0, {MAX_AGENT_SEQ}] (2^63 - 1), got {agent_seq!r}"
        )
    if (
        isinstance(stamp_s, (bool, np.bool_))
        or not isinstance(stamp_s, (int, float, np.integer, np.floating))
        or not math.isfinite(stamp_s)
    ):
        raise ObservationError(f"stamp_s must be a finite number of seconds, got {stamp_s!r}")
    return int(agent_seq), float(stamp_s)


@dataclass(frozen=True)
class Frame:
    """A validated depth + labels + confidences image with its camera, pose and agent."""

    depth: np.ndarray
    labels: np.ndarray
    confidences: np.ndarray
    intrinsics: Intrinsics
    T_W_S: np.ndarray
    agent_id: str
    agent_seq: int
    stamp_s: float = field(default_factory=time.time)
    min_depth_m: float = DEFAULT_MIN_DEPTH_M
    max_depth_m: float = DEFAULT_MAX_DEPTH_M

    def __post_init__(self) -> None:
        if not isinstance(self.intrinsics, Intrinsics):
            raise ObservationError(
                "intrinsics must be a tcsm.schemas.camera.Intrinsics, got "
                f"{type(self.intrinsics).__name__}"
            )
        expected = (self.intrinsics.height, self.intrinsics.width)
        allowed = {
            "depth": ("float32", "uint16"),
            "labels": ("uint16",),
            "confidences": ("float32", "uint8"),
        }
        for name, dtypes in allowed.items():
            array = getattr(self, name)
            if not isinstance(array, np.ndarray):
                raise ObservationError(f"{name} must be a numpy array, got {type(array).__name__}")
            if array.dtype.name not in dtypes:
                raise ObservationError(
                    f"{name} must have dtype {' or '.join(dtypes)}, got {array.dtype.name}"
                )
            if array.shape != expected:
                raise ObservationError(
                    f"{name} has shape {array.shape} but the intrinsics say (height, width) = "
                    f"{expected}"
                )
            # e.g. big-endian from a file: the kernels need native order
            if not array.dtype.isnative:
                object.__setattr__(self, name, array.astype(array.dtype.newbyteorder("=")))
        if self.confidences.dtype == np.float32:
            c = self.confidences
            if not (np.all(c >= 0.0) and np.all(c <= 1.0)):  # also false for NaN
                bad = np.argwhere(~((c >= 0.0) & (c <= 1.0)))[0]
                raise ObservationError(
                    f"confidences must be in [0, 1] (float32) or uint8 (value / 255); "
                    f"pixel (row {bad[0]}, col {bad[1]}) is {c[bad[0], bad[1]]}"
                )
        for name in ("min_depth_m", "max_depth_m"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
                or value < 0
            ):
                raise ObservationError(f"{name} must be a finite number >= 0 metres, got {value!r}")
        if self.min_depth_m > self.max_depth_m:
            raise ObservationError(
                f"min_depth_m ({self.min_depth_m}) must not exceed max_depth_m ({self.max_depth_m})"
            )
        try:
            pose = validate_pose(self.T_W_S)
        except ValueError as error:
            raise ObservationError(str(error)) from None
        object.__setattr__(self, "T_W_S", pose)
        agent_seq, stamp_s = validate_agent(self.agent_id, self.agent_seq, self.stamp_s)
        object.__setattr__(self, "agent_seq", agent_seq)
        object.__setattr__(self, "stamp_s", stamp_s)
        object.__setattr__(self, "min_depth_m", float(self.min_depth_m))
        object.__setattr__(self, "max_depth_m", float(self.max_depth_m))

    @property
    def depth_scale(self) -> float:
        """Metres per unit of `depth` (1 for float32 metres, 0.001 for uint16 millimetres)."""
        return 0.001 if self.depth.dtype == np.uint16 else 1.0

    @property
    def confidence_scale(self) -> float:
        """Confidence per unit of `confidences` (1 for float32, 1/255 for uint8)."""
        return 1.0 / 255.0 if self.confidences.dtype == np.uint8 else 1.0

    def depth_m(self) -> np.ndarray:
        """Depth in metres, float64 (H, W)."""
        return self.depth.astype(np.float64) * self.depth_scale

    def confidences_float(self) -> np.ndarray:
        """Confidences in [0, 1], float64 (H, W)."""
        return self.confidences.astype(np.float64) * self.confidence_scale

    def to_wire(self, *, binary: bool = True) -> dict:
        """The frame as a wire tree (arrays as {dtype, shape, data}) for `tcsm.schemas.codec`;
        `tcsm.schemas.voxels.observation_from_wire` decodes it."""
        return {
            "kind": "frame",
            "depth": array_to_wire(self.depth, binary=binary),
            "labels": array_to_wire(self.labels, binary=binary),
            "confidences": array_to_wire(self.confidences, binary=binary),
            "intrinsics": self.intrinsics.as_dict(),
            "T_W_S": self.T_W_S.tolist(),
            "agent_id": self.agent_id,
            "agent_seq": self.agent_seq,
            "stamp_s": self.stamp_s,
            "min_depth_m": self.min_depth_m,
            "max_depth_m": self.max_depth_m,
        }

    def valid_mask(self) -> np.ndarray:
        """Pixels whose depth is finite, > 0 and within [min_depth_m, max_depth_m]."""
        d = self.depth_m()
        return (d > 0.0) & (d >= self.min_depth_m) & (d <= self.max_depth_m)

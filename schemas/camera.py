"""Pinhole camera model, poses `T_W_S`, and back-projection of depth images into the world.

Conventions (docs/ARCHITECTURE.md "Frames, units, names"):
- camera frame `S` is OpenCV's: x right, y down, z forward; depth is the z coordinate of the
  point in `S` (what RGB-D cameras report), in metres;
- pixel (row v, column u) has its centre at image coordinates (u, v), as in OpenCV, so a camera
  whose principal point is the image centre has cx = (width - 1) / 2;
- `T_W_S` maps sensor points into the world: p_W = R @ p_S + t.

The arithmetic of `backproject` is written out term by term (no matmul) in a fixed order, so
that the numba kernels of `tcsm.server` and the reference implementation, which repeat it, get
bit-identical points and therefore identical voxels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# How far a pose's rotation may be from orthonormal (max |R^T R - I|, and a quaternion's norm from
# 1): real trajectories are orthonormal only to a few 1e-4 (the 7-Scenes sample: 3.7e-4, from
# KinectFusion's tracking), a robot's TF tree through float32 messages and rounded text files to
# about 1e-3. Within it the rotation is replaced by the nearest one (SVD); beyond it, it is a
# scale or a shear, not a pose.
ORTHONORMAL_TOLERANCE = 1e-2
EXACTLY_ORTHONORMAL = 1e-12  # what the nearest rotation leaves in float64: taken as it is


class PoseError(ValueError):
    """A pose that is not a rigid transform."""


class IntrinsicsError(ValueError):
    """Camera intrinsics that cannot describe a pinhole camera."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; (cx, cy) in OpenCV pixel-centre coordinates."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(
                value
            ):
                raise IntrinsicsError(f"intrinsics.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise IntrinsicsError(
                    f"intrinsics.{name} must be > 0 pixels, got {getattr(self, name)}"
                )
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise IntrinsicsError(
                    f"intrinsics.{name} must be a positive integer, got {value!r}"
                )
            object.__setattr__(self, name, int(value))

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square-pixel intrinsics for a horizontal field of view, principal point at the centre."""
        if not 0 < hfov_deg < 180:
            raise IntrinsicsError(f"hfov_deg must be in (0, 180), got {hfov_deg}")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(
            fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height
        )

    def as_dict(self) -> dict:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
        }


def quaternion_to_rotation(q_xyzw) -> np.ndarray:
    """Rotation matrix of a unit quaternion given as (x, y, z, w) (the ROS / scipy order)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    if q.shape != (4,):
        raise PoseError(f"quaternion must have 4 numbers (x, y, z, w), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise PoseError(f"quaternion has a non-finite number: {q.tolist()}")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > ORTHONORMAL_TOLERANCE:
        raise PoseError(
            f"quaternion must have unit norm (within {ORTHONORMAL_TOLERANCE}), got norm {norm:.6g}"
        )
    x, y, z, w = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def validate_pose(T_W_S, *, field: str = "T_W_S") -> np.ndarray:
    """Return `T_W_S` as a float64 4x4 rigid transform, or raise PoseError saying what is wrong.

    Accepts a 4x4 matrix, or a pair (translation xyz, quaternion xyzw). A rotation orthonormal
    within ORTHONORMAL_TOLERANCE is made exactly orthonormal (the nearest rotation); a scale, a
    shear, a reflection or a non-finite number is refused, named.
    """
    if isinstance(T_W_S, (tuple, list)) and len(T_W_S) == 2 and np.size(T_W_S[0]) == 3:
        translation = np.asarray(T_W_S[0], dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(translation)):
            raise PoseError(f"{field}: translation has a non-finite number: {translation.tolist()}")
        matrix = np.eye(4)
        matrix[:3, :3] = quaternion_to_rotation(T_W_S[1])
        matrix[:3, 3] = translation
        return matrix
    try:
        matrix = np.array(T_W_S, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise PoseError(
            f"{field} must be a 4x4 matrix of numbers or (translation, quaternion): {error}"
        ) from None
    if matrix.shape != (4, 4):
        raise PoseError(
            f"{field} must be a 4x4 matrix or (translation, quaternion xyzw), got shape "
            f"{matrix.shape}"
        )
    if not np.all(np.isfinite(matrix)):
        raise PoseError(f"{field} has a non-finite number (NaN or inf)")
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=ORTHONORMAL_TOLERANCE, rtol=0):
        raise PoseError(f"{field}: last row must be [0, 0, 0, 1], got {matrix[3].tolist()}")
    rotation = matrix[:3, :3]
    if np.linalg.det(rotation) < 0:
        raise PoseError(f"{field}: rotation is a reflection (det R < 0), not a rotation")
    error = float(np.max(np.abs(rotation.T @ rotation - np.eye(3))))
    # already a rotation to rounding: kept as it is (so this is idempotent)
    if error <= EXACTLY_ORTHONORMAL:
        matrix[3] = [0.0, 0.0, 0.0, 1.0]
        return matrix
    u, singular, vt = np.linalg.svd(rotation)
    if error > ORTHONORMAL_TOLERANCE:
        spread = float(singular.max() - singular.min())
        kind = (
            f"it scales by {float(singular.mean()):.4g}"
            if spread <= ORTHONORMAL_TOLERANCE
            else "it shears or scales unequally (singular values "
            f"{', '.join(f'{s:.4g}' for s in singular)})"
        )
        raise PoseError(
            f"{field}: rotation is not orthonormal: {kind}; max |R^T R - I| = {error:.3g}, allowed "
            f"{ORTHONORMAL_TOLERANCE} (a pose is a rotation and a translation)"
        )
    matrix[:3, :3] = u @ vt  # the nearest rotation: what real trajectories' rounding meant
    matrix[3] = [0.0, 0.0, 0.0, 1.0]
    return matrix


def pixel_rays_S(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel factors (x_S / depth, y_S / depth), each (height, width) float64."""
    u = np.arange(intrinsics.width, dtype=np.float64)
    v = np.arange(intrinsics.height, dtype=np.float64)
    x_over_z = (u - intrinsics.cx) / intrinsics.fx
    y_over_z = (v - intrinsics.cy) / intrinsics.fy
    return (
        np.broadcast_to(x_over_z[None, :], (intrinsics.height, intrinsics.width)),
        np.broadcast_to(y_over_z[:, None], (intrinsics.height, intrinsics.width)),
    )


def backproject(depth_m: np.ndarray, intrinsics: Intrinsics, T_W_S: np.ndarray) -> np.ndarray:
    """World points (height, width, 3) float64 of every pixel, valid or not, in row-major order.

    Computed as x_S = (u - cx) / fx * d, then p_W = R[i,0] x + R[i,1] y + R[i,2] z + t[i],
    left to right: the kernels repeat exactly this order.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    x_over_z, y_over_z = pixel_rays_S(intrinsics)
    # Invalid pixels (NaN or infinite depth) give NaN points, by design: callers mask them.
    with np.errstate(invalid="ignore"):
        x = x_over_z * d
        y = y_over_z * d
        z = d
        R = T_W_S[:3, :3]
        t = T_W_S[:3, 3]
        points_W = np.empty(d.shape + (3,), dtype=np.float64)
        for i in range(3):
            points_W[..., i] = R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i]
    return points_W

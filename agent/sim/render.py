"""Renderer of depth and per-pixel ids for scenes made of triangles (boxes, meshes).

The simulator's camera (`tcsm.agent.sim.simulator`), which renders the benchmarks' frames too
(`tcsm.bench`).
A z-buffer rasteriser in numba: every triangle is moved into the camera frame, clipped at a
near plane, projected, and each pixel centre it covers keeps the nearest depth. For a pinhole
camera this is what casting one ray through every pixel centre and keeping the first hit gives
(`tests/test_render.py` holds it to a literal per-pixel ray-triangle intersection), at a fraction
of the cost: a frame of a 300 m² home (7,000 triangles, 640x480) takes a few ms on one core,
where casting 307,200 rays with Embree took 58 ms (docs/PERFORMANCE.md).

Conventions are those of `tcsm.schemas.camera`: OpenCV camera frame `S` (x right, y down,
z forward), pixel (v, u) centred at image coordinates (u, v), depth = z in `S`, in metres.
Surfaces nearer than `NEAR_M` (1 mm) are not drawn.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from tcsm.schemas.camera import Intrinsics, validate_pose
from tcsm.schemas.numba_cache import ensure_cache

ensure_cache(__file__)  # before the first cached kernel is decorated

NO_HIT_ID = -1
NEAR_M = 1e-3
# A pixel centre this close outside a triangle (in pixels) still counts as covered, so that the
# rounding of two triangles' spans never leaves a gap along the edge they share.
_EDGE_SLACK_PX = 1e-7


class SceneError(ValueError):
    """Geometry that cannot be rendered (wrong shapes, non-finite coordinates)."""


def _unit_box_triangles() -> np.ndarray:
    """The 12 triangles (12, 3, 3) of the unit cube centred at 0, counter-clockwise outside."""
    triangles = []
    for axis in range(3):
        u_axis, v_axis = [a for a in range(3) if a != axis]
        for sign in (-0.5, 0.5):
            quad = []
            for su, sv in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)):
                corner = np.zeros(3)
                corner[axis], corner[u_axis], corner[v_axis] = sign, su, sv
                quad.append(corner)
            for a, b, c in ((0, 1, 2), (0, 2, 3)):
                tri = np.array([quad[a], quad[b], quad[c]])
                normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
                if normal[axis] * sign < 0:  # make the normal point out of the box
                    tri = tri[[0, 2, 1]]
                triangles.append(tri)
    return np.array(triangles)


_UNIT_BOX_TRIANGLES = _unit_box_triangles()
TRIANGLES_PER_BOX = len(_UNIT_BOX_TRIANGLES)


def boxes_to_triangles(
    centers_W: np.ndarray, sizes: np.ndarray, yaw_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closed triangle meshes of boxes rotated by `yaw_rad` about the world z axis.

    Returns `(triangles (12N, 3, 3) float32, box_of_triangle (12N,) int32)`; the triangles of box
    `i` are rows `12 i .. 12 i + 11`, wound counter-clockwise seen from outside.
    """
    centers = np.asarray(centers_W, dtype=np.float64)
    sizes = np.asarray(sizes, dtype=np.float64)
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    if centers.ndim != 2 or centers.shape[1] != 3:
        raise SceneError(f"centers_W must have shape (N, 3), got {centers.shape}")
    n = centers.shape[0]
    if sizes.shape != (n, 3):
        raise SceneError(f"sizes must have shape ({n}, 3) like centers_W, got {sizes.shape}")
    if yaw.shape != (n,):
        raise SceneError(f"yaw_rad must have shape ({n},) like centers_W, got {yaw.shape}")
    for name, array in (("centers_W", centers), ("sizes", sizes), ("yaw_rad", yaw)):
        if not np.all(np.isfinite(array)):
            raise SceneError(f"{name} has a non-finite number (NaN or inf)")
    if np.any(sizes <= 0):
        raise SceneError(f"box sizes must be > 0 m, got a minimum of {sizes.min():.6g}")
    cos, sin = np.cos(yaw), np.sin(yaw)
    local = _UNIT_BOX_TRIANGLES[None, :, :, :] * sizes[:, None, None, :]  # (N, 12, 3, 3)
    world = np.empty_like(local)
    world[..., 0] = cos[:, None, None] * local[..., 0] - sin[:, None, None] * local[..., 1]
    world[..., 1] = sin[:, None, None] * local[..., 0] + cos[:, None, None] * local[..., 1]
    world[..., 2] = local[..., 2]
    world += centers[:, None, None, :]
    triangles = world.reshape(n * TRIANGLES_PER_BOX, 3, 3).astype(np.float32)
    box_of_triangle = np.repeat(np.arange(n, dtype=np.int32), TRIANGLES_PER_BOX)
    return triangles, box_of_triangle


@numba.njit(cache=True, nogil=True)
def _draw(depth, index, triangle, u, v, inverse_z):
    """Z-buffer one projected triangle: vertices at image coordinates (u, v) with 1/z each."""
    height, width = depth.shape
    area = (u[1] - u[0]) * (v[2] - v[0]) - (u[2] - u[0]) * (v[1] - v[0])
    if abs(area) < 1e-12:
        return  # seen edge-on: it covers no pixel centre
    v_low = max(0, math.ceil(min(v[0], v[1], v[2]) - _EDGE_SLACK_PX))
    v_high = min(height - 1, math.floor(max(v[0], v[1], v[2]) + _EDGE_SLACK_PX))
    u_low_box = max(0, math.ceil(min(u[0], u[1], u[2]) - _EDGE_SLACK_PX))
    u_high_box = min(width - 1, math.floor(max(u[0], u[1], u[2]) + _EDGE_SLACK_PX))
    if v_low > v_high or u_low_box > u_high_box:
        return
    # Barycentric weight of vertex k: w_k(u, v) = a_k u + b_k v + c_k, from the edge opposite k,
    # divided by the area so the weights are >= 0 inside whatever the winding.
    a = np.empty(3)
    b = np.empty(3)
    c = np.empty(3)
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        a[k] = (v[i] - v[j]) / area
        b[k] = (u[j] - u[i]) / area
        c[k] = (u[i] * v[j] - u[j] * v[i]) / area
    # 1/z is affine in image coordinates on a plane: 1/z = A u + B v + C.
    A = a[0] * inverse_z[0] + a[1] * inverse_z[1] + a[2] * inverse_z[2]
    B = b[0] * inverse_z[0] + b[1] * inverse_z[1] + b[2] * inverse_z[2]
    C = c[0] * inverse_z[0] + c[1] * inverse_z[1] + c[2] * inverse_z[2]
    # Edge slack in weight units: a weight changes by |a_k| per pixel along u.
    for row in range(v_low, v_high + 1):
        low, high = float(u_low_box), float(u_high_box)
        for k in range(3):
            rest = b[k] * row + c[k]  # w_k = a_k u + rest >= 0
            slack = _EDGE_SLACK_PX * (abs(a[k]) + abs(b[k]))
            if a[k] > 0.0:
                low = max(low, (-rest - slack) / a[k])
            elif a[k] < 0.0:
                high = min(high, (-rest - slack) / a[k])
            elif rest < -slack:
                high = -1.0
        first, last = max(u_low_box, math.ceil(low)), min(u_high_box, math.floor(high))
        base = B * row + C
        for column in range(first, last + 1):
            inverse = A * column + base
            if inverse > 0.0:
                z = 1.0 / inverse
                if z < depth[row, column]:
                    depth[row, column] = z
                    index[row, column] = triangle


@numba.njit(cache=True, nogil=True)
def _rasterise(triangles_W, R_S_W, t_S_W, fx, fy, cx, cy, max_range_m, depth, index):
    """Every triangle into the z-buffer `depth` (inf = empty) and `index` (the nearest triangle)."""
    p = np.empty((3, 3))  # the triangle's vertices in S
    polygon = np.empty((4, 3))  # after clipping at the near plane: 3 or 4 vertices
    u = np.empty(3)
    v = np.empty(3)
    inverse_z = np.empty(3)
    for t in range(triangles_W.shape[0]):
        nearer, farther = 0, 0
        for k in range(3):
            for i in range(3):
                p[k, i] = (
                    R_S_W[i, 0] * triangles_W[t, k, 0]
                    + R_S_W[i, 1] * triangles_W[t, k, 1]
                    + R_S_W[i, 2] * triangles_W[t, k, 2]
                    + t_S_W[i]
                )
            if p[k, 2] < NEAR_M:
                nearer += 1
            if p[k, 2] > max_range_m:
                farther += 1
        if nearer == 3 or farther == 3:
            continue  # wholly behind the near plane, or wholly beyond range (a miss anyway)
        # Sutherland-Hodgman against z = NEAR_M.
        n = 0
        for k in range(3):
            j = (k + 1) % 3
            inside_k, inside_j = p[k, 2] >= NEAR_M, p[j, 2] >= NEAR_M
            if inside_k:
                polygon[n] = p[k]
                n += 1
            if inside_k != inside_j:
                s = (NEAR_M - p[k, 2]) / (p[j, 2] - p[k, 2])
                for i in range(3):
                    polygon[n, i] = p[k, i] + s * (p[j, i] - p[k, i])
                polygon[n, 2] = NEAR_M
                n += 1
        for fan in range(1, n - 1):
            for k, corner in enumerate((0, fan, fan + 1)):
                z = polygon[corner, 2]
                u[k] = fx * polygon[corner, 0] / z + cx
                v[k] = fy * polygon[corner, 1] / z + cy
                inverse_z[k] = 1.0 / z
            _draw(depth, index, t, u, v, inverse_z)


class Renderer:
    """Renders z-depth and the id of the nearest triangle for every pixel of a pinhole camera.

    `triangle_ids` (T,) int32 says what each triangle belongs to (an instance id, a box id...);
    `render` reports it per pixel, or -1 where nothing lies within range. Threads may share a
    renderer: everything but the triangles is per call.
    """

    def __init__(self, triangles: np.ndarray, triangle_ids: np.ndarray) -> None:
        triangles = np.asarray(triangles)
        if triangles.ndim != 3 or triangles.shape[1:] != (3, 3) or triangles.shape[0] == 0:
            raise SceneError(
                f"triangles must have shape (T, 3, 3) with T >= 1, got {triangles.shape}"
            )
        if not np.all(np.isfinite(triangles)):
            raise SceneError("triangles have a non-finite coordinate (NaN or inf)")
        triangle_ids = np.asarray(triangle_ids)
        if triangle_ids.shape != (triangles.shape[0],):
            raise SceneError(
                f"triangle_ids must have shape ({triangles.shape[0]},), one per triangle, "
                f"got {triangle_ids.shape}"
            )
        if not np.issubdtype(triangle_ids.dtype, np.integer):
            raise SceneError(f"triangle_ids must be integers, got dtype {triangle_ids.dtype}")
        # float64 vertices: the projection's rounding then stays far below a pixel.
        self._triangles_W = np.ascontiguousarray(triangles, dtype=np.float64)
        self.triangle_ids = triangle_ids.astype(np.int32)
        self._ids_or_miss = np.append(self.triangle_ids, np.int32(NO_HIT_ID))
        self.n_triangles = triangles.shape[0]

    def render_triangles(
        self, intrinsics: Intrinsics, T_W_S: np.ndarray, max_range_m: float = 10.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """`(depth_m float32 (H, W), triangle int32 (H, W))`: the nearest triangle's row per
        pixel, -1 (and depth 0.0) where no triangle lies within `max_range_m` of depth."""
        if not max_range_m > 0:
            raise ValueError(f"max_range_m must be > 0, got {max_range_m}")
        T_W_S = validate_pose(T_W_S)
        R_S_W = np.ascontiguousarray(T_W_S[:3, :3].T)
        t_S_W = -R_S_W @ T_W_S[:3, 3]
        shape = (intrinsics.height, intrinsics.width)
        depth = np.full(shape, np.inf)
        triangle = np.full(shape, NO_HIT_ID, dtype=np.int32)
        _rasterise(
            self._triangles_W,
            R_S_W,
            t_S_W,
            float(intrinsics.fx),
            float(intrinsics.fy),
            float(intrinsics.cx),
            float(intrinsics.cy),
            float(max_range_m),
            depth,
            triangle,
        )
        miss = depth > max_range_m
        triangle[miss] = NO_HIT_ID
        depth[miss] = 0.0
        return depth.astype(np.float32), triangle

    def render(
        self, intrinsics: Intrinsics, T_W_S: np.ndarray, max_range_m: float = 10.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """`(depth_m float32 (H, W), ids int32 (H, W))` seen from pose `T_W_S`.

        Pixels where nothing lies within `max_range_m` of depth get depth 0.0 and id -1.
        """
        depth_m, triangle = self.render_triangles(intrinsics, T_W_S, max_range_m)
        return depth_m, self._ids_or_miss[triangle]

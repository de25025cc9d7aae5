"""Ray-casting renderer of depth and per-pixel ids for scenes made of triangles (boxes, meshes).

The simulator's camera (`tcsm.agent.sim`), which renders the benchmarks' frames too (`tcsm.bench`).
Rays are cast by Intel Embree through `embreex`, an optional dependency
(`pip install 'tcsm[sim]'`): it is imported only when a `RayCaster` is built, so the rest of
`tcsm.schemas` keeps needing numpy alone.

Conventions are those of `tcsm.schemas.camera`: OpenCV camera frame `S` (x right, y down,
z forward), pixel (v, u) centred at image coordinates (u, v), depth = z in `S`, in metres.
"""

from __future__ import annotations

import numpy as np

from tcsm.schemas.camera import Intrinsics, pixel_rays_S, validate_pose

EMBREEX_MISSING = "ray casting needs embreex: pip install 'tcsm[sim]'"
NO_HIT_ID = -1


class SceneError(ValueError):
    """Geometry that cannot be ray cast (wrong shapes, non-finite coordinates)."""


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


class _CameraRays:
    """Per-intrinsics ray bundle: unit directions in `S` and the ray-distance-to-depth factor."""

    def __init__(self, intrinsics: Intrinsics) -> None:
        x_over_z, y_over_z = pixel_rays_S(intrinsics)
        directions = np.stack([x_over_z, y_over_z, np.ones_like(x_over_z)], axis=-1).reshape(-1, 3)
        norm = np.linalg.norm(directions, axis=1)
        self.directions_S = (directions / norm[:, None]).astype(np.float32)
        # depth = t * (z component of the unit direction) = t / |(x/z, y/z, 1)|
        self.depth_per_distance = (1.0 / norm).astype(np.float32)
        self.shape = (intrinsics.height, intrinsics.width)


class RayCaster:
    """Renders z-depth and the id of the hit triangle for every pixel of a pinhole camera.

    `triangle_ids` (T,) int32 says what each triangle belongs to (an instance id, a box id...);
    `render` reports it per pixel, or -1 where the ray hits nothing within range. Threads may
    share a caster: the per-intrinsics ray directions are only read, everything else is per call.
    """

    def __init__(self, triangles: np.ndarray, triangle_ids: np.ndarray) -> None:
        try:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh
        except ImportError as error:
            raise ImportError(EMBREEX_MISSING) from error
        triangles = np.ascontiguousarray(triangles, dtype=np.float32)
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
        self.triangle_ids = triangle_ids.astype(np.int32)
        self._ids_or_miss = np.append(self.triangle_ids, np.int32(NO_HIT_ID))
        self.n_triangles = triangles.shape[0]
        self._scene = rtcore_scene.EmbreeScene()
        # The mesh object must outlive the scene's use of its buffers.
        self._mesh = TriangleMesh(self._scene, triangles)
        self._rays: dict[Intrinsics, _CameraRays] = {}

    def _camera_rays(self, intrinsics: Intrinsics) -> _CameraRays:
        rays = self._rays.get(intrinsics)
        if rays is None:
            rays = self._rays[intrinsics] = _CameraRays(intrinsics)
        return rays

    def render(
        self, intrinsics: Intrinsics, T_W_S: np.ndarray, max_range_m: float = 10.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """`(depth_m float32 (H, W), ids int32 (H, W))` seen from pose `T_W_S`.

        Pixels whose ray hits nothing, or whose hit lies deeper than `max_range_m`, get depth 0.0
        and id -1.
        """
        if not max_range_m > 0:
            raise ValueError(f"max_range_m must be > 0, got {max_range_m}")
        T_W_S = validate_pose(T_W_S)
        rays = self._camera_rays(intrinsics)
        R = T_W_S[:3, :3].astype(np.float32)
        directions_W = rays.directions_S @ R.T
        # Origins per call, not a shared buffer: bodies in several threads render at once.
        origins = np.empty_like(directions_W)
        origins[:] = T_W_S[:3, 3].astype(np.float32)
        # Limiting each ray's length to the range lets Embree stop early.
        max_distance = np.float32(max_range_m) / rays.depth_per_distance
        hits = self._scene.run(origins, directions_W, dists=max_distance, output=1)
        # primID is -1 on a miss, which picks the trailing NO_HIT_ID of _ids_or_miss
        primitive = hits["primID"]
        ids = self._ids_or_miss[primitive]
        depth_m = np.multiply(hits["tfar"], rays.depth_per_distance, out=hits["tfar"])
        miss = primitive < 0
        # a hit's ray length is capped at the range; only float rounding can push it past
        miss |= depth_m > max_range_m
        depth_m[miss] = 0.0
        ids[miss] = NO_HIT_ID
        return depth_m.reshape(rays.shape), ids.reshape(rays.shape)

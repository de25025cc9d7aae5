"""The simulator: an RGB-D + segmentation camera on a cylinder body moving through a scene.

Faithful to Habitat's ObjectNav setup: a 640x480 camera with a 79 deg horizontal field of view at
0.88 m, depth 0.1-10 m, a body of radius 0.18 m, actions `move_forward` (0.25 m), `turn_left` /
`turn_right` (30 deg) and `stop`. Rendering is a z-buffer rasteriser (`tcsm.agent.sim.render`): what
a ray through every pixel centre would hit. Collisions: the body may stand only on navigable cells
(`NavGrid`: room floor where a 0.18 m disc touches nothing); a blocked step slides along the
obstacle (its x or y part alone, as far as it goes) or stops, as Habitat's sliding does.
Several bodies can share one Simulator (they do not collide with each other).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from tcsm.agent.sim.render import NO_HIT_ID, Renderer, boxes_to_triangles
from tcsm.agent.sim.scene import CATEGORIES, CLASS_ID, FLOOR_ID, Scene
from tcsm.schemas.camera import Intrinsics
from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.palette import colour_table

CAMERA = Intrinsics.from_hfov(640, 480, 79.0)
CAMERA_HEIGHT_M = 0.88
MIN_DEPTH_M, MAX_DEPTH_M = 0.1, 10.0
BODY_RADIUS_M = 0.18
FORWARD_M = 0.25
TURN_RAD = math.radians(30.0)
ACTIONS = ("move_forward", "turn_left", "turn_right", "stop")
GRID_M = 0.05
# The project's palette (tcsm.schemas.palette) over the categories, for the RGB image and the PNGs.
PALETTE = colour_table(dict(enumerate(CATEGORIES)))


def camera_pose(
    x: float, y: float, yaw_rad: float, height_m: float = CAMERA_HEIGHT_M
) -> np.ndarray:
    """T_W_S of a level camera at (x, y, height) looking along yaw (OpenCV axes: z forward, y
    down)."""
    forward = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    right = np.array([math.sin(yaw_rad), -math.cos(yaw_rad), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, forward, (x, y, height_m)
    return T


@dataclass
class View:
    """What the camera sees: depth (m, 0 = nothing), instance and class ids, a flat-shaded RGB."""

    depth_m: np.ndarray  # (480, 640) float32
    instance: np.ndarray  # (480, 640) int32, -1 = nothing
    class_id: np.ndarray  # (480, 640) uint16, UNLABELED = nothing
    rgb: np.ndarray  # (480, 640, 3) uint8
    T_W_S: np.ndarray


class NavGrid:
    """The floor where the body fits, at GRID_M: `navigable[i, j]` for the cell at
    x0 + (i + 0.5) r, y0 + (j + 0.5) r."""

    def __init__(
        self,
        scene: Scene,
        radius_m: float = BODY_RADIUS_M,
        resolution_m: float = GRID_M,
        agent_height_m: float = CAMERA_HEIGHT_M,
    ) -> None:
        low, high = scene.bounds_xy()
        self.resolution_m = resolution_m
        self.origin = low - 0.5
        self.shape = tuple(np.ceil((high + 0.5 - self.origin) / resolution_m).astype(int).tolist())
        xs = self.origin[0] + (np.arange(self.shape[0]) + 0.5) * resolution_m
        ys = self.origin[1] + (np.arange(self.shape[1]) + 0.5) * resolution_m
        self.xs, self.ys = xs, ys
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        floor = np.zeros(self.shape, bool)
        for room in scene.rooms:
            floor |= self.cells_in(room.polygon)
        blocked = np.zeros(self.shape, bool)
        centers, sizes, yaws, ids = scene.boxes()
        for center, size, yaw, instance in zip(centers, sizes, yaws, ids, strict=True):
            bottom, top = center[2] - size[2] / 2, center[2] + size[2] / 2
            if instance == FLOOR_ID or top <= 0.05 or bottom >= agent_height_m:
                continue  # the floor, rugs, and what hangs above the body
            c, s = math.cos(yaw), math.sin(yaw)
            dx, dy = gx - center[0], gy - center[1]
            u, v = c * dx + s * dy, -s * dx + c * dy
            blocked |= (np.abs(u) <= size[0] / 2) & (np.abs(v) <= size[1] / 2)
        self.free = floor & ~blocked
        # From a cell's centre to the nearest blocked cell's edge (half a cell before its centre).
        clearance = ndimage.distance_transform_edt(~blocked) * resolution_m - resolution_m / 2
        self.navigable = self.free & (clearance >= radius_m)

    def cells_in(self, polygon: np.ndarray) -> np.ndarray:
        """Bool grid of the cells whose centre lies inside the (N, 2) polygon (even-odd rule)."""
        gx, gy = np.meshgrid(self.xs, self.ys, indexing="ij")
        return _inside_polygon(polygon, gx, gy)

    def cell(self, xy) -> tuple[int, int]:
        i, j = np.floor((np.asarray(xy, float) - self.origin) / self.resolution_m).astype(int)
        return int(i), int(j)

    def center(self, cell) -> np.ndarray:
        return self.origin + (np.asarray(cell, float) + 0.5) * self.resolution_m

    def is_navigable(self, xy) -> bool:
        i, j = self.cell(xy)
        return 0 <= i < self.shape[0] and 0 <= j < self.shape[1] and bool(self.navigable[i, j])


@dataclass
class BodyState:
    """One agent's body: where it stands and which way it looks."""

    x: float
    y: float
    yaw_rad: float
    agent_id: str = "robot-1"
    steps: int = 0
    path_length_m: float = 0.0
    collisions: int = 0
    stopped: bool = False


class Simulator:
    """A scene, its renderer and its navigable grid, shared by any number of bodies."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        centers, sizes, yaws, ids = scene.boxes()
        triangles, box_of = boxes_to_triangles(centers, sizes, yaws)
        self.triangle_instance = ids[box_of]
        edges1, edges2 = triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
        normals = np.cross(edges1, edges2)
        self.triangle_normal = normals / np.linalg.norm(normals, axis=1, keepdims=True)
        self.renderer = Renderer(triangles, np.arange(len(triangles), dtype=np.int32))
        self.instance_class = {int(i): CLASS_ID[scene.category_of(int(i))] for i in np.unique(ids)}
        # Per triangle, with one more entry for "nothing" (index -1): everything a pixel needs.
        self._triangle_instance = np.append(self.triangle_instance, -1).astype(np.int32)
        self._triangle_class = np.append(
            [self.instance_class[int(i)] for i in self.triangle_instance], UNLABELED
        ).astype(np.uint16)
        # Flat shading: the category colour, lit from above and from the side.
        light = np.abs(self.triangle_normal @ np.array([0.3, 0.2, 0.93])) * 0.5 + 0.5
        colour = (
            PALETTE[self._triangle_class[:-1] % len(PALETTE)].astype(np.float32) * light[:, None]
        )
        self._triangle_rgb = np.vstack([colour.astype(np.uint8), np.zeros((1, 3), np.uint8)])
        self.grid = NavGrid(scene)

    def render(self, body_or_pose) -> View:
        """The camera's view from a body (at CAMERA_HEIGHT_M) or from a T_W_S."""
        T_W_S = (
            camera_pose(body_or_pose.x, body_or_pose.y, body_or_pose.yaw_rad)
            if isinstance(body_or_pose, BodyState)
            else np.asarray(body_or_pose, float)
        )
        depth, triangle = self.renderer.render_triangles(CAMERA, T_W_S, max_range_m=MAX_DEPTH_M)
        too_near = depth < MIN_DEPTH_M
        depth[too_near] = 0.0
        triangle[too_near] = NO_HIT_ID  # -1 picks the trailing "nothing" entry of each table
        # np.take: a quarter of the time of fancy indexing for a (T + 1, 3) table
        return View(
            depth,
            np.take(self._triangle_instance, triangle),
            np.take(self._triangle_class, triangle),
            np.take(self._triangle_rgb, triangle, axis=0),
            T_W_S,
        )

    # ------------------------------------------------------------------ bodies
    def spawn(
        self, x: float, y: float, yaw_rad: float = 0.0, agent_id: str = "robot-1"
    ) -> BodyState:
        if not self.grid.is_navigable((x, y)):
            raise ValueError(
                f"({x:.2f}, {y:.2f}) is not navigable for a body of radius {BODY_RADIUS_M} m"
            )
        return BodyState(x, y, yaw_rad, agent_id)

    def act(self, body: BodyState, action: str) -> bool:
        """Apply one action; True when the body moved as asked (False: a collision)."""
        if action not in ACTIONS:
            raise ValueError(f"unknown action {action!r}; actions: {', '.join(ACTIONS)}")
        body.steps += 1
        if action == "stop":
            body.stopped = True
            return True
        if action == "turn_left":
            body.yaw_rad = (body.yaw_rad + TURN_RAD + math.pi) % (2 * math.pi) - math.pi
            return True
        if action == "turn_right":
            body.yaw_rad = (body.yaw_rad - TURN_RAD + math.pi) % (2 * math.pi) - math.pi
            return True
        start = np.array([body.x, body.y])
        step = FORWARD_M * np.array([math.cos(body.yaw_rad), math.sin(body.yaw_rad)])
        end, clear = self._sweep(start, step)
        if not clear:  # slide: the step's x part or y part alone, whichever goes further
            body.collisions += 1
            rest = start + step - end
            candidates = [
                self._sweep(end, np.array([rest[0], 0.0]))[0],
                self._sweep(end, np.array([0.0, rest[1]]))[0],
            ]
            end = max(candidates, key=lambda p: np.linalg.norm(p - end))
        body.path_length_m += float(np.linalg.norm(end - start))
        body.x, body.y = float(end[0]), float(end[1])
        return clear

    def _sweep(self, start: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, bool]:
        """How far along `delta` the body gets in 1 cm steps; and whether it got all the way."""
        n = max(1, int(math.ceil(np.linalg.norm(delta) / 0.01)))
        last = start
        for k in range(1, n + 1):
            point = start + delta * k / n
            if not self.grid.is_navigable(point):
                return last, False
            last = point
        return last, True


def _inside_polygon(polygon: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    inside = np.zeros(gx.shape, bool)
    n = len(polygon)
    for k in range(n):
        x0, y0 = polygon[k]
        x1, y1 = polygon[(k + 1) % n]
        if y0 == y1:
            continue
        crosses = (y0 > gy) != (y1 > gy)
        x_at = x0 + (gy - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (gx < x_at)
    return inside

"""A camera tour of a house: the poses of a body that maps it room by room, as a robot would.

The body visits every room it can reach once, the nearest unvisited one next. In each room it
stands at a sweep spot (a navigable cell among the farthest from anything, drawn by the seed) and
turns 360 deg on the spot in 12 turns of `TURN_RAD`; between spots it walks the shortest navigable
path (A* on the `NavGrid`, straightened wherever the straight line stays navigable), turning on the
spot by at most `TURN_RAD` at a time before each straight stretch and stepping at most `FORWARD_M`
at a time along it. One pose per action, so a tour is what the simulator's actions would give.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from tcsm.agent.nav.planning import astar
from tcsm.agent.sim.scene import Scene
from tcsm.agent.sim.simulator import FORWARD_M, TURN_RAD, NavGrid

SWEEP_TURNS = 12  # 12 x 30 deg: one full turn
# A sweep spot is drawn among the room's navigable cells at least this fraction as far from
# anything as the room's farthest: the middle of the free floor, where the sweep sees the most.
SPOT_CLEARANCE_FRACTION = 0.8


def camera_tour(scene: Scene, grid: NavGrid, seed: int = 0) -> np.ndarray:
    """(K, 3) body poses `(x, y, yaw_rad)`, one per action, through every reachable room of `scene`.

    The same scene, grid and seed give the same tour; another seed gives other spots, another
    first room and another first heading. Rooms the body cannot reach (no navigable cell joined to
    the largest navigable region) are left out.
    """
    rng = np.random.default_rng([5, seed])
    spots = _sweep_spots(scene, grid, rng)
    if not spots:
        raise ValueError(f"scene {scene.name!r} has no navigable room to tour")
    first = int(rng.integers(len(spots)))
    position = spots.pop(first)
    poses = [(float(position[0]), float(position[1]), float(rng.uniform(-math.pi, math.pi)))]
    _sweep(poses)
    while spots:
        nearest = int(np.argmin([np.linalg.norm(spot - position) for spot in spots]))
        target = spots.pop(nearest)
        for waypoint in _straightened(grid, _path(grid, position, target)):
            _walk(poses, waypoint)
        _sweep(poses)
        position = target
    return np.array(poses, dtype=np.float64)


def _sweep_spots(scene: Scene, grid: NavGrid, rng: np.random.Generator) -> list[np.ndarray]:
    """One spot per reachable room (the centre of a drawn cell), in the scene's room order."""
    if not grid.navigable.any():
        return []
    regions, _ = ndimage.label(grid.navigable)
    sizes = np.bincount(regions.ravel())
    sizes[0] = 0  # label 0 is everything not navigable
    reachable = regions == int(np.argmax(sizes))
    clearance = ndimage.distance_transform_edt(grid.free)
    spots = []
    for room in scene.rooms:
        cells = reachable & grid.cells_in(room.polygon)
        if not cells.any():
            continue
        wide = cells & (clearance >= SPOT_CLEARANCE_FRACTION * clearance[cells].max())
        candidates = np.argwhere(wide)
        spots.append(grid.center(candidates[int(rng.integers(len(candidates)))]))
    return spots


def _path(grid: NavGrid, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """(N, 2) cell centres of the shortest navigable path from start to goal, both included."""
    cells = astar(grid.navigable, grid.cell(start), grid.cell(goal))
    if cells is None:  # pragma: no cover - both spots are in the one largest navigable region
        raise RuntimeError("no navigable path between two spots of the same region")
    return np.array([grid.center(cell) for cell in cells])


def _straightened(grid: NavGrid, path: np.ndarray) -> list[np.ndarray]:
    """The path's corners: from each, the last point of the path that a straight navigable line
    reaches before one does not (a greedy string pull; the end is always kept)."""
    corners = []
    anchor, k = 0, 1
    while k < len(path) - 1:
        if not _clear(grid, path[anchor], path[k + 1]):
            corners.append(path[k])
            anchor = k
        k += 1
    corners.append(path[-1])
    return corners


def _clear(grid: NavGrid, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether every cell the segment a-b touches is navigable, corners included.

    Exact, not sampled: in cell units, the segment enters a new cell only where it crosses a grid
    line, so its points at the crossings and halfway between them meet every cell it touches; a
    point on a grid line counts for the cells on both sides (a step may end there).
    """
    start = (np.asarray(a, float) - grid.origin) / grid.resolution_m
    offset = (np.asarray(b, float) - grid.origin) / grid.resolution_m - start
    crossings = [np.array([0.0, 1.0])]
    for axis in (0, 1):
        if offset[axis] != 0:
            low, high = sorted((start[axis], start[axis] + offset[axis]))
            lines = np.arange(math.ceil(low), math.floor(high) + 1)
            crossings.append((lines - start[axis]) / offset[axis])
    t = np.unique(np.concatenate(crossings))
    t = np.concatenate([t, (t[:-1] + t[1:]) / 2])
    points = start + t[:, None] * offset
    for nudge in ((-1e-9, -1e-9), (-1e-9, 1e-9), (1e-9, -1e-9), (1e-9, 1e-9)):
        i, j = np.floor(points + nudge).astype(int).T
        inside = (i >= 0) & (i < grid.shape[0]) & (j >= 0) & (j < grid.shape[1])
        if not (inside.all() and grid.navigable[i, j].all()):
            return False
    return True


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2 * math.pi) - math.pi


def _turn_to(poses: list, yaw_rad: float) -> None:
    x, y, yaw = poses[-1]
    delta = _wrap(yaw_rad - yaw)
    turns = int(math.ceil(abs(delta) / TURN_RAD - 1e-9))
    for k in range(1, turns + 1):
        poses.append((x, y, _wrap(yaw + delta * k / turns)))


def _walk(poses: list, target: np.ndarray) -> None:
    """Turn towards target, then step to it in equal steps of at most FORWARD_M."""
    x, y, _ = poses[-1]
    offset = np.asarray(target, float) - (x, y)
    distance = float(np.linalg.norm(offset))
    if distance < 1e-9:
        return
    heading = math.atan2(offset[1], offset[0])
    _turn_to(poses, heading)
    steps = int(math.ceil(distance / FORWARD_M - 1e-9))
    for k in range(1, steps + 1):
        poses.append((x + offset[0] * k / steps, y + offset[1] * k / steps, heading))


def _sweep(poses: list) -> None:
    x, y, yaw = poses[-1]
    for k in range(1, SWEEP_TURNS + 1):
        poses.append((x, y, _wrap(yaw + k * TURN_RAD)))

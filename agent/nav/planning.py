"""The planner of the paper's section 3.4: value maps (Eq. 3-5), beyond line of sight (Eq. 7-9), A*.

All maps are bird's-eye grids of the server's layers (`grid[i, j]`, i along x). Distances are in
metres; `normalise` is min-max over the cells where the map is finite.

- Eq. 3-5: V = (V_sem + V_frontier + V_traj + V_intu) * (d_obs > th_obs), with
  V_sem = 1 - N(d_sem) (near the semantic target is good), V_frontier = 1 - N(d_frontier)
  (near the unexplored is good), V_traj = N(d_traj) (far from where the agent has been is good),
  V_intu = N(cos of the angle between the direction to a cell and the intuition direction), and
  the obstacle mask keeping cells whose distance to an obstacle exceeds th_obs (0.25 m). A term
  with no target (no semantic points yet, no frontier) contributes 0.
- Eq. 7-9 (BLOS): when the target is in the map with confidence but no navigable cell near it can
  be reached, the proxy region is the server's viewshed of the target intersected with the
  reachable navigable cells; the target's value (its confidence, falling with distance) is
  broadcast over that region, V_blos(c) = conf * (1 - N(|c - target|)) in the region and 0
  outside, and V_blos takes V_sem's place in the sum.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

from tcsm.schemas.numba_cache import ensure_cache

ensure_cache(__file__)  # before the first cached kernel is decorated

TH_OBS_M = 0.25


@dataclass
class Grid:
    """The geometry of a layers answer: cell [i, j] has its centre at origin + (i + 0.5, j + 0.5)
    r."""

    origin: np.ndarray  # (2,) world x, y of cell [0, 0]'s minimum corner
    resolution_m: float
    shape: tuple[int, int]

    @classmethod
    def from_answer(cls, answer: dict) -> Grid:
        g = answer["grid"]
        return cls(np.asarray(g["origin_W"], float), float(g["resolution_m"]), tuple(g["shape"]))

    def cell(self, xy) -> tuple[int, int]:
        i, j = np.floor((np.asarray(xy, float)[:2] - self.origin) / self.resolution_m).astype(int)
        return int(i), int(j)

    def center(self, cell) -> np.ndarray:
        return self.origin + (np.asarray(cell, float) + 0.5) * self.resolution_m

    def contains(self, cell) -> bool:
        return 0 <= cell[0] < self.shape[0] and 0 <= cell[1] < self.shape[1]

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        xs = self.origin[0] + (np.arange(self.shape[0]) + 0.5) * self.resolution_m
        ys = self.origin[1] + (np.arange(self.shape[1]) + 0.5) * self.resolution_m
        return np.meshgrid(xs, ys, indexing="ij")


def normalise(values: np.ndarray) -> np.ndarray:
    """Min-max over the finite cells; inf cells get 1 (the far end), a flat map 0."""
    finite = np.isfinite(values)
    if not finite.any():
        return np.zeros_like(values, dtype=float)
    low, high = values[finite].min(), values[finite].max()
    out = np.ones_like(values, dtype=float)
    out[finite] = (values[finite] - low) / (high - low) if high > low else 0.0
    return out


def distance_to_cells(mask: np.ndarray, resolution_m: float) -> np.ndarray:
    """Euclidean metres from every cell to the nearest cell of `mask` (inf if it is empty)."""
    if not mask.any():
        return np.full(mask.shape, np.inf)
    return ndimage.distance_transform_edt(~mask) * resolution_m


def cells_of(points_W: np.ndarray, grid: Grid) -> np.ndarray:
    """Bool grid of the cells holding the points (those outside the grid are dropped)."""
    mask = np.zeros(grid.shape, bool)
    if len(points_W) == 0:
        return mask
    ij = np.floor((np.asarray(points_W, float)[:, :2] - grid.origin) / grid.resolution_m).astype(
        int
    )
    inside = (
        (ij[:, 0] >= 0) & (ij[:, 0] < grid.shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < grid.shape[1])
    )
    mask[ij[inside, 0], ij[inside, 1]] = True
    return mask


def value_map(
    grid: Grid,
    obstacle: np.ndarray,
    *,
    semantic: np.ndarray | None = None,
    frontier: np.ndarray | None = None,
    trajectory: np.ndarray | None = None,
    intuition: tuple[np.ndarray, np.ndarray] | None = None,
    th_obs_m: float = TH_OBS_M,
) -> np.ndarray:
    """Eq. 3-5. `semantic`, `frontier`, `trajectory` are bool grids of their target cells;
    `intuition` is (agent xy, unit direction). Returns V (0 where the obstacle mask is false)."""
    r = grid.resolution_m
    total = np.zeros(grid.shape)
    if semantic is not None and semantic.any():
        total += 1.0 - normalise(distance_to_cells(semantic, r))
    if frontier is not None and frontier.any():
        total += 1.0 - normalise(distance_to_cells(frontier, r))
    if trajectory is not None and trajectory.any():
        total += normalise(distance_to_cells(trajectory, r))
    if intuition is not None:
        origin, direction = intuition
        gx, gy = grid.centres()
        dx, dy = gx - origin[0], gy - origin[1]
        norm = np.hypot(dx, dy)
        cosine = np.where(
            norm > 0, (dx * direction[0] + dy * direction[1]) / np.maximum(norm, 1e-9), 0.0
        )
        total += normalise(cosine)
    mask = distance_to_cells(obstacle, r) > th_obs_m
    return total * mask


def blos_value(
    grid: Grid, proxy_region: np.ndarray, target_xy: np.ndarray, confidence: float
) -> np.ndarray:
    """Eq. 7-8: the target's value broadcast over the proxy region (0 outside it)."""
    gx, gy = grid.centres()
    distance = np.hypot(gx - target_xy[0], gy - target_xy[1])
    distance = np.where(proxy_region, distance, np.inf)
    return np.where(proxy_region, confidence * (1.0 - normalise(distance)), 0.0)


def fuse_blos(
    v_blos: np.ndarray,
    grid: Grid,
    obstacle: np.ndarray,
    *,
    trajectory=None,
    intuition=None,
    th_obs_m: float = TH_OBS_M,
) -> np.ndarray:
    """Eq. 9: V_blos in V_sem's place in the value map (frontiers left out: the target is known)."""
    rest = value_map(grid, obstacle, trajectory=trajectory, intuition=intuition, th_obs_m=th_obs_m)
    mask = distance_to_cells(obstacle, grid.resolution_m) > th_obs_m
    return (v_blos + rest) * mask


def best_cell(values: np.ndarray, allowed: np.ndarray) -> tuple[int, int] | None:
    """The allowed cell of highest value (None when no cell is allowed)."""
    masked = np.where(allowed, values, -np.inf)
    flat = int(np.argmax(masked))
    if not np.isfinite(masked.flat[flat]):
        return None
    return tuple(int(v) for v in np.unravel_index(flat, values.shape))


def astar(
    free: np.ndarray,
    start: tuple[int, int],
    goal: tuple[int, int],
    *,
    cost: np.ndarray | None = None,
    max_expansions: int = 400_000,
) -> list[tuple[int, int]] | None:
    """Cheapest 8-connected path over `free` cells (no corner cutting), octile heuristic; None if
    there is none. A step costs its length times `cost` of the cell it enters (>= 1, default 1:
    the shortest path). The path includes both ends."""
    if not (free[start] and free[goal]):
        return None
    if cost is None:
        cost = np.ones(free.shape)
    if cost.shape != free.shape or not (cost >= 1.0).all():
        raise ValueError(
            "cost must have the grid's shape and be >= 1 everywhere (the heuristic assumes it)"
        )
    came = _astar(
        np.ascontiguousarray(free, np.bool_),
        np.ascontiguousarray(cost, np.float64),
        start[0],
        start[1],
        goal[0],
        goal[1],
        max_expansions,
    )
    if came[goal] < 0 and start != goal:
        return None
    path = [goal]
    ny = free.shape[1]
    while path[-1] != start:
        flat = int(came[path[-1]])
        path.append((flat // ny, flat % ny))
    return path[::-1]


@numba.njit(cache=True)
def _astar(free, cost, si, sj, gi, gj, max_expansions):
    """A* on the grid; returns each reached cell's predecessor as a flat index (-1: not reached)."""
    nx, ny = free.shape
    sqrt2 = math.sqrt(2.0)
    best = np.full((nx, ny), np.inf)
    came = np.full((nx, ny), -1, np.int64)
    best[si, sj] = 0.0
    dx0, dy0 = abs(si - gi), abs(sj - gj)
    heap = [(float(dx0 + dy0) + (sqrt2 - 2.0) * min(dx0, dy0), 0.0, si * ny + sj)]
    expansions = 0
    while len(heap):
        _, g, flat = heapq.heappop(heap)
        i, j = flat // ny, flat % ny
        if i == gi and j == gj:
            return came
        if g > best[i, j]:
            continue
        expansions += 1
        if expansions > max_expansions:
            break
        for di in range(-1, 2):
            for dj in range(-1, 2):
                if di == 0 and dj == 0:
                    continue
                a, b = i + di, j + dj
                if a < 0 or a >= nx or b < 0 or b >= ny or not free[a, b]:
                    continue
                if di != 0 and dj != 0 and not (free[i + di, j] and free[i, j + dj]):
                    continue
                step = (sqrt2 if di != 0 and dj != 0 else 1.0) * cost[a, b]
                if g + step < best[a, b]:
                    best[a, b] = g + step
                    came[a, b] = flat
                    dx, dy = abs(a - gi), abs(b - gj)
                    heapq.heappush(
                        heap,
                        (
                            g + step + float(dx + dy) + (sqrt2 - 2.0) * min(dx, dy),
                            g + step,
                            a * ny + b,
                        ),
                    )
    came[gi, gj] = -1
    return came


def path_lengths(free: np.ndarray, start: tuple[int, int], resolution_m: float) -> np.ndarray:
    """Shortest-path metres from `start` to every cell over `free` cells (8-connected, no corner
    cutting, as `astar`); inf where no path goes. One Dijkstra answers every target at once: the
    agent ranks remembered goals and frontiers by it."""
    if not (0 <= start[0] < free.shape[0] and 0 <= start[1] < free.shape[1]) or not free[start]:
        return np.full(free.shape, np.inf)
    return _dijkstra(np.ascontiguousarray(free, np.bool_), start[0], start[1]) * resolution_m


@numba.njit(cache=True)
def _dijkstra(free, si, sj):
    nx, ny = free.shape
    sqrt2 = math.sqrt(2.0)
    best = np.full((nx, ny), np.inf)
    best[si, sj] = 0.0
    heap = [(0.0, si * ny + sj)]
    while len(heap):
        g, flat = heapq.heappop(heap)
        i, j = flat // ny, flat % ny
        if g > best[i, j]:
            continue
        for di in range(-1, 2):
            for dj in range(-1, 2):
                if di == 0 and dj == 0:
                    continue
                a, b = i + di, j + dj
                if a < 0 or a >= nx or b < 0 or b >= ny or not free[a, b]:
                    continue
                if di != 0 and dj != 0 and not (free[i + di, j] and free[i, j + dj]):
                    continue
                step = sqrt2 if di != 0 and dj != 0 else 1.0
                if g + step < best[a, b]:
                    best[a, b] = g + step
                    heapq.heappush(heap, (g + step, a * ny + b))
    return best


def clearance_cost(
    obstacle: np.ndarray,
    resolution_m: float,
    *,
    margin_m: float,
    band_m: float = 0.3,
    weight: float = 4.0,
) -> np.ndarray:
    """A* cell costs that keep paths off obstacles where there is room: 1 beyond `margin_m +
    band_m` from any obstacle, rising linearly to 1 + weight at `margin_m`. A body that moves in
    0.25 m steps and 30 deg turns cannot follow a path that grazes the margin."""
    distance = distance_to_cells(obstacle, resolution_m)
    closeness = np.clip((margin_m + band_m - distance) / band_m, 0.0, 1.0)
    return 1.0 + weight * closeness


def planning_mask(
    navigable: np.ndarray, obstacle: np.ndarray, resolution_m: float, th_obs_m: float = TH_OBS_M
) -> np.ndarray:
    """Where the planner may put the body: navigable and farther than th_obs from any obstacle."""
    return navigable & (distance_to_cells(obstacle, resolution_m) > th_obs_m)

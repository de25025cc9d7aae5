"""Line of sight (paper Eq. 6): pairwise tests and the viewshed that is BLOS's proxy goal region.

docs/ARCHITECTURE.md "Line of sight". `LoS(p, q)` in 2-D is clear when the segment p -> q, in the
x-y plane, crosses no wall cell other than the cells holding p and q themselves (a target is often
on or in a wall: a TV, a shelf); in 3-D, when it crosses no occupied voxel other than those holding
p and q. Both walk the exact set of cells (voxels) the segment passes through (Amanatides-Woo);
cells outside the grid are free (never observed).

The viewshed marks the cells of a grid that see at least one target within `range_m` (centre to
target distance). From each target it walks rays to the centres of all cells on the digital
circle just past the range, marking the cells each ray crosses until it meets a wall: a cell is
visible when a clear sight line from the target enters it. That costs about 8 r^2 steps per
target (r the range in cells: 2 pi r rays of 1.27 r steps) instead of one walk per (cell, target)
pair, and agrees with the pairwise test from the cell's centre on all but a thin fringe of cells
at shadow edges (tests/test_los.py measures it). Only targets on the outline of their cells are
walked (`_outline`), and a ray stops where it enters another target's cell (beyond it, the rays
of the outline cells where it would leave the targets take over), so an object costs its
perimeter in cells, and mostly the rays that face away from it.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from tcsm.schemas.numba_cache import ensure_cache
from tcsm.server.layers import Grid, LayerError

ensure_cache(__file__)  # before the first cached kernel is decorated

MAX_PAIRS = 1_000_000
MAX_VIEWSHED_TARGETS = 1024
# Cell steps of all the walks of one request together: about half a second of the kernels here.
MAX_WALK_STEPS = 200_000_000


@numba.njit(nogil=True, cache=True, inline="always")
def _axis_start(origin, delta):
    """One axis of a cell walk (Amanatides-Woo) from `origin` along `delta`, in cell units: the
    step, the ray parameter per cell, and the parameter of the first cell boundary."""
    if delta == 0:
        return (1 if delta > 0 else -1), np.inf, np.inf
    t_per_cell = abs(1.0 / delta)
    cell = math.floor(origin)
    return (
        (1 if delta > 0 else -1),
        t_per_cell,
        ((cell + 1 - origin) if delta > 0 else (origin - cell)) * t_per_cell,
    )


@numba.njit(nogil=True, cache=True, inline="always")
def _walk_2d(wall, gx0, gy0, gx1, gy1):
    """True when the segment (in cell units, grid-relative) crosses no wall cell except its ends."""
    nx, ny = wall.shape
    i, j = math.floor(gx0), math.floor(gy0)
    i_end, j_end = math.floor(gx1), math.floor(gy1)
    step_i, t_dx, t_x = _axis_start(gx0, gx1 - gx0)
    step_j, t_dy, t_y = _axis_start(gy0, gy1 - gy0)
    n = abs(i_end - i) + abs(j_end - j)
    for _ in range(n):
        if t_x < t_y:
            i += step_i
            t_x += t_dx
        else:
            j += step_j
            t_y += t_dy
        if i == i_end and j == j_end:
            return True
        if 0 <= i < nx and 0 <= j < ny and wall[i, j]:
            return False
    return True


@numba.njit(nogil=True, cache=True)
def _pairwise_2d(wall, origins, targets, out):
    for a in range(origins.shape[0]):
        for b in range(targets.shape[0]):
            out[a, b] = _walk_2d(wall, origins[a, 0], origins[a, 1], targets[b, 0], targets[b, 1])


def pairwise_2d(
    wall: np.ndarray, grid: Grid, origins_W: np.ndarray, targets_W: np.ndarray
) -> np.ndarray:
    """(N, M) bool: does origin a see target b past the wall cells of `grid`?"""
    origins, targets = _points(origins_W, "origins"), _points(targets_W, "targets")
    check_pairwise(len(origins), len(targets), (grid.nx, grid.ny))
    offset = np.array([grid.i0, grid.j0], dtype=np.float64)
    out = np.zeros((len(origins), len(targets)), dtype=np.bool_)
    _pairwise_2d(
        wall,
        origins[:, :2] / grid.resolution_m - offset,
        targets[:, :2] / grid.resolution_m - offset,
        out,
    )
    return out


@numba.njit(nogil=True, cache=True)
def _pairwise_3d(occupied, origins, targets, out):
    nx, ny, nz = occupied.shape
    for a in range(origins.shape[0]):
        for b in range(targets.shape[0]):
            p = origins[a]
            q = targets[b]
            cell = np.empty(3, np.int64)
            end = np.empty(3, np.int64)
            step = np.empty(3, np.int64)
            t_d = np.empty(3)
            t_next = np.empty(3)
            n = 0
            for ax in range(3):
                cell[ax] = math.floor(p[ax])
                end[ax] = math.floor(q[ax])
                step[ax], t_d[ax], t_next[ax] = _axis_start(p[ax], q[ax] - p[ax])
                n += abs(end[ax] - cell[ax])
            clear = True
            for _ in range(n):
                ax = 0
                if t_next[1] < t_next[ax]:
                    ax = 1
                if t_next[2] < t_next[ax]:
                    ax = 2
                cell[ax] += step[ax]
                t_next[ax] += t_d[ax]
                if cell[0] == end[0] and cell[1] == end[1] and cell[2] == end[2]:
                    break
                i, j, k = cell[0], cell[1], cell[2]
                if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz and occupied[i, j, k]:
                    clear = False
                    break
            out[a, b] = clear


def pairwise_3d(
    occupied: np.ndarray,
    corner_index: np.ndarray,
    voxel_size_m: float,
    origins_W: np.ndarray,
    targets_W: np.ndarray,
) -> np.ndarray:
    """(N, M) bool: does origin a see target b past the occupied voxels? `occupied` is a dense
    occupancy grid whose [0, 0, 0] is the voxel `corner_index`."""
    origins, targets = _points(origins_W, "origins", dims=3), _points(targets_W, "targets", dims=3)
    check_pairwise(len(origins), len(targets), occupied.shape)
    offset = np.asarray(corner_index, dtype=np.float64)
    out = np.zeros((len(origins), len(targets)), dtype=np.bool_)
    _pairwise_3d(occupied, origins / voxel_size_m - offset, targets / voxel_size_m - offset, out)
    return out


@numba.njit(nogil=True, cache=True)
def _viewshed(wall, is_target, target_cells, target_xy, ring, range_cells, visible):
    nx, ny = wall.shape
    limit = range_cells**2 * (1.0 + 1e-9)  # a cell exactly at the range is in it
    for t in range(target_cells.shape[0]):
        ti, tj = target_cells[t, 0], target_cells[t, 1]
        tx, ty = target_xy[t, 0], target_xy[t, 1]
        # One ray to the centre of every cell of the ring at the range: together they cross
        # every cell of the disc.
        for r in range(ring.shape[0]):
            ei, ej = ti + ring[r, 0], tj + ring[r, 1]
            i, j = ti, tj
            # The cell walk of `_walk_2d`, written out: this one marks every cell it passes
            # (until a wall) instead of answering for its end, and stays inside the grid.
            step_i, t_dx, t_x = _axis_start(tx, ei + 0.5 - tx)
            step_j, t_dy, t_y = _axis_start(ty, ej + 0.5 - ty)
            for _ in range(abs(ei - ti) + abs(ej - tj)):
                if t_x < t_y:
                    i += step_i
                    t_x += t_dx
                else:
                    j += step_j
                    t_y += t_dy
                if 0 <= i < nx and 0 <= j < ny:
                    if wall[i, j] or is_target[i, j]:
                        # Into another target cell: what lies beyond, the cells where the ray
                        # leaves the targets see.
                        break
                    if (i + 0.5 - tx) ** 2 + (j + 0.5 - ty) ** 2 <= limit:
                        visible[i, j] = True


def _ring(range_cells: float) -> np.ndarray:
    """Cell offsets (K, 2) of the digital circle at the range, one cell past it so rays reach it:
    the cells whose centre lies at a distance in [range + 0.5, range + 1.5), row by row (di, then
    dj ascending). Each row's candidates are the few columns around the circle's two crossings,
    so memory grows with the circumference, not with the disc's area (a dense (2r+1)^2 grid was
    1.7 GB at 4096 cells)."""
    inner, outer = range_cells + 0.5, range_cells + 1.5
    r = int(math.ceil(range_cells)) + 1
    rows = []
    for di in range(-r, r + 1):
        lo = math.sqrt(max(0.0, inner * inner - di * di))
        hi = math.sqrt(max(0.0, outer * outer - di * di))
        side = np.arange(max(0, math.floor(lo) - 1), min(r, math.ceil(hi) + 1) + 1)
        dj = np.unique(np.concatenate([-side, side]))
        distance = np.hypot(di, dj)
        dj = dj[(distance >= inner) & (distance < outer)]
        rows.append(np.column_stack([np.full(len(dj), di), dj]))
    return np.concatenate(rows).astype(np.int64)


def viewshed(wall: np.ndarray, grid: Grid, targets_W: np.ndarray, range_m: float) -> np.ndarray:
    """(nx, ny) bool: the cells of `grid` that see at least one target within range_m."""
    targets = _points(targets_W, "targets")
    if not (math.isfinite(range_m) and range_m > 0):
        raise LayerError(f"range_m must be a positive number, got {range_m}")
    if range_m / grid.resolution_m > 4096:
        raise LayerError(f"range_m {range_m} is more than 4096 cells of {grid.resolution_m} m")
    xy = targets[:, :2] / grid.resolution_m - np.array([grid.i0, grid.j0], dtype=np.float64)
    cells = np.floor(xy).astype(np.int64)
    keep = _outline(cells)
    if len(keep) > MAX_VIEWSHED_TARGETS:
        raise LayerError(
            f"the targets' outline has {len(keep)} cells; at most {MAX_VIEWSHED_TARGETS} are "
            "allowed: send the points of fewer objects"
        )
    range_cells = range_m / grid.resolution_m
    ring = _ring(range_cells)  # at most about 26k cells (4096 cells of range)
    # Every ray is walked to the range: the request's cost, bounded before the walk.
    check_walk(
        len(keep) * len(ring),
        int(range_cells) + 2,
        f"a viewshed of {len(keep)} target cells at range_m {range_m} ({range_cells:.0f} cells)",
        "ask for a smaller range_m or send the points of fewer objects",
    )
    visible = np.zeros((grid.nx, grid.ny), dtype=np.bool_)
    inside = np.all((cells >= 0) & (cells < np.array([grid.nx, grid.ny])), axis=1)
    visible[cells[inside, 0], cells[inside, 1]] = True  # a target's cell sees it
    _viewshed(wall, visible.copy(), cells[keep], xy[keep], ring, range_cells, visible)
    return visible


def _outline(cells: np.ndarray) -> np.ndarray:
    """Indices of one target per distinct cell, of the cells on the outline of the set (a cell with
    a 4-neighbour outside it). Targets in one cell see the same cells to within their offset in it,
    and a sight line from inside the set to a cell outside leaves it through an outline cell, so the
    outline sees what the whole set sees: a large object costs its perimeter, not its area."""
    unique, first = np.unique(cells, axis=0, return_index=True)
    low = unique.min(axis=0) - 1
    local = unique - low
    occupied = np.zeros(tuple((local.max(axis=0) + 2).tolist()), dtype=np.bool_)
    occupied[local[:, 0], local[:, 1]] = True
    i, j = local[:, 0], local[:, 1]
    interior = occupied[i + 1, j] & occupied[i - 1, j] & occupied[i, j + 1] & occupied[i, j - 1]
    return np.sort(first[~interior])


def _points(points, name: str, dims: int = 2) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] not in (2, 3) or (dims == 3 and array.shape[1] != 3):
        need = "(N, 3)" if dims == 3 else "(N, 2) or (N, 3)"
        raise LayerError(f"{name} must be a list of points {need}, got shape {list(array.shape)}")
    if len(array) == 0:
        raise LayerError(f"{name} is empty; give at least one point")
    if not np.all(np.isfinite(array)):
        raise LayerError(f"{name} must be finite numbers")
    return array


def check_walk(rays: int, cells_per_ray: int, what: str, ask: str) -> None:
    """Refuse a request whose walks would take more than MAX_WALK_STEPS cell steps, before they run
    (a cell walk crosses at most |di| + |dj| (+ |dk|) cells)."""
    steps = rays * cells_per_ray
    if steps > MAX_WALK_STEPS:
        raise LayerError(
            f"{what} walks up to {steps:.2g} cells; at most {MAX_WALK_STEPS:.2g} are allowed: {ask}"
        )


def check_pairwise(n_origins: int, n_targets: int, cells_across) -> None:
    """Refuse pairwise line of sight over a grid of `cells_across` (2 or 3 sizes) that is too many
    pairs or too long a walk, before the grid is even built."""
    check_pairs(n_origins, n_targets)
    check_walk(
        n_origins * n_targets,
        int(sum(cells_across)),
        f"line of sight of {n_origins} x {n_targets} pairs across "
        f"{' x '.join(map(str, cells_across))} cells",
        "ask for fewer pairs, or pairs closer together",
    )


def check_pairs(n_origins: int, n_targets: int) -> None:
    if n_origins * n_targets > MAX_PAIRS:
        raise LayerError(
            f"{n_origins} origins x {n_targets} targets = {n_origins * n_targets} pairs; at most "
            f"{MAX_PAIRS} are allowed"
        )

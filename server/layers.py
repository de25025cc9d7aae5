"""Short-term memory: the bird's-eye grids a planner needs, derived from a map on request.

docs/ARCHITECTURE.md "Short-term memory". For a box in the world's x-y plane, an agent height
profile and optionally the agent's position, every grid has one cell per map voxel column: `grid[i,
j]` covers x in [x0 + i r, x0 + (i + 1) r) and y in [y0 + j r, y0 + (j + 1) r), where r is the voxel
size and (x0, y0) the corner of the voxel column holding the box's minimum corner.

A voxel belongs to a height band by its centre's height `h` above the floor height:
- `floor`: h in [-step_height_m, step_height_m] (a voxel at floor level);
- `obstacle`: h in (step_height_m, agent_height_m] (something the body would hit);
- `wall`: the column holds a voxel of a wall class with h in (step_height_m, top], or a voxel whose
  centre is within one voxel of wall_min_height_m (a column that tall is a wall for line of sight);
  a wall label at floor level does not count: segmenters bleed the wall's label onto the floor at
  its foot, and a real wall has labelled voxels above the floor band anyway;
- `explored`: the column holds any voxel with h in [-step_height_m, top], where top is
  max(agent_height_m, wall_min_height_m + voxel size);
- `navigable`: floor, and neither obstacle nor wall; with an agent position, only the cells
  4-connected to a navigable cell within seed_radius_m of the agent (the floor right under and
  around a robot is out of its camera's view, so the seed is a disc, not one cell);
- `frontier`: navigable cells 4-adjacent to a cell never explored (inside the box);
- per requested class, `best_confidence[c]`: the highest confidence among the column's voxels
  labelled c (0 where none), the paper's PC_sem in bird's-eye form."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy import ndimage

from tcsm.schemas import api
from tcsm.schemas.numba_cache import ensure_cache
from tcsm.schemas.voxels import KEY_OFFSET, MAX_VOXEL_COORD, MIN_VOXEL_COORD
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import VoxelCloud

ensure_cache(__file__)  # before the first cached kernel is decorated

MAX_GRID_CELLS = 4_000_000
# Cells of the per-class confidence grids of one request together (float32 each: 64 MB), so that a
# box at MAX_GRID_CELLS can have four classes, a quarter of it sixteen.
MAX_CLASS_CELLS = 4 * MAX_GRID_CELLS


class LayerError(ValueError):
    """A layers, line-of-sight or viewshed request that cannot be answered as asked."""


@dataclass(frozen=True)
class Grid:
    """A bird's-eye grid aligned with a map's voxel columns."""

    i0: int  # voxel column index of cell [0, 0]
    j0: int
    nx: int
    ny: int
    resolution_m: float

    @classmethod
    def for_box(
        cls,
        x_min: float,
        y_min: float,
        x_max: float,
        y_max: float,
        resolution_m: float,
        max_cells: int = MAX_GRID_CELLS,
    ) -> Grid:
        values = (x_min, y_min, x_max, y_max)
        if not all(math.isfinite(v) for v in values):
            raise LayerError(f"the box must be finite numbers, got {list(values)}")
        if x_min > x_max or y_min > y_max:
            raise LayerError(
                f"the box's minimum must not exceed its maximum, got min ({x_min}, {y_min}) "
                f"and max ({x_max}, {y_max})"
            )
        i0, j0 = math.floor(x_min / resolution_m), math.floor(y_min / resolution_m)
        nx = math.floor(x_max / resolution_m) - i0 + 1
        ny = math.floor(y_max / resolution_m) - j0 + 1
        if min(i0, j0) < MIN_VOXEL_COORD or max(i0 + nx, j0 + ny) > MAX_VOXEL_COORD + 1:
            reach_m = KEY_OFFSET * resolution_m
            raise LayerError(
                f"the box must lie within the map's range, x and y in [{-reach_m:.0f}, "
                f"{reach_m:.0f}] m "
                f"at {resolution_m} m voxels, got min ({x_min}, {y_min}) and max ({x_max}, {y_max})"
            )
        if nx * ny > max_cells:
            raise LayerError(
                f"the box is {nx} x {ny} = {nx * ny} cells at {resolution_m} m; at most "
                f"{max_cells} are allowed: ask for a smaller box"
            )
        return cls(i0, j0, nx, ny, resolution_m)

    @property
    def origin_W(self) -> tuple[float, float]:
        """World x, y of cell [0, 0]'s minimum corner."""
        return self.i0 * self.resolution_m, self.j0 * self.resolution_m

    @property
    def box_max_W(self) -> tuple[float, float]:
        return (self.i0 + self.nx) * self.resolution_m, (self.j0 + self.ny) * self.resolution_m

    def cells_of(self, points_W: np.ndarray) -> np.ndarray:
        """(N, 2) int64 cell indices of world points (may lie outside the grid)."""
        points = np.asarray(points_W, dtype=np.float64)
        return np.floor(points[:, :2] / self.resolution_m).astype(np.int64) - np.array(
            [self.i0, self.j0]
        )


_PROFILE = api.DEFAULT_PROFILE


@dataclass(frozen=True)
class LayerParams:
    """An agent height profile and what to derive (defaults: the API's, Habitat's ObjectNav
    agent)."""

    floor_z_m: float = _PROFILE.floor_z_m
    step_height_m: float = _PROFILE.step_height_m
    agent_height_m: float = _PROFILE.agent_height_m
    wall_min_height_m: float = _PROFILE.wall_min_height_m
    agent_xy_W: tuple[float, float] | None = None
    seed_radius_m: float = api.defaults(api.LayersQuery)["seed_radius_m"]
    wall_classes: tuple[int, ...] = ()
    classes: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        for name in (
            "floor_z_m",
            "step_height_m",
            "agent_height_m",
            "wall_min_height_m",
            "seed_radius_m",
        ):
            if not math.isfinite(getattr(self, name)):
                raise LayerError(f"{name} must be a finite number, got {getattr(self, name)}")
        if self.step_height_m < 0:
            raise LayerError(f"step_height_m must be >= 0, got {self.step_height_m}")
        if self.agent_height_m <= self.step_height_m:
            raise LayerError(
                f"agent_height_m ({self.agent_height_m}) must exceed step_height_m "
                f"({self.step_height_m})"
            )
        if self.seed_radius_m < 0:
            raise LayerError(f"seed_radius_m must be >= 0, got {self.seed_radius_m}")
        if self.agent_xy_W is not None and not all(math.isfinite(v) for v in self.agent_xy_W):
            raise LayerError(f"the agent position must be finite, got {list(self.agent_xy_W)}")


@dataclass
class Layers:
    """The grids of one request, all (nx, ny), and the map seq they reflect."""

    grid: Grid
    seq: int
    navigable: np.ndarray
    obstacle: np.ndarray
    wall: np.ndarray
    frontier: np.ndarray
    explored: np.ndarray
    floor: np.ndarray
    best_confidence: dict[int, np.ndarray] = field(default_factory=dict)


@numba.njit(nogil=True, cache=True)
def _columns(
    index,
    label,
    confidence,
    i0,
    j0,
    nx,
    ny,
    k_floor_lo,
    k_floor_hi,
    k_obstacle_hi,
    k_tall_lo,
    k_tall_hi,
    k_top,
    wall_classes,
    classes,
    floor,
    obstacle,
    wall,
    explored,
    best,
):
    for v in range(index.shape[0]):
        i = index[v, 0] - i0
        j = index[v, 1] - j0
        k = index[v, 2]
        if i < 0 or j < 0 or i >= nx or j >= ny or k < k_floor_lo or k > k_top:
            continue
        explored[i, j] = True
        if k <= k_floor_hi:
            floor[i, j] = True
        elif k <= k_obstacle_hi:
            obstacle[i, j] = True
        if k_tall_lo <= k <= k_tall_hi:
            wall[i, j] = True
        s = label[v]
        if k > k_floor_hi:
            for w in wall_classes:
                if s == w:
                    wall[i, j] = True
        for c in range(classes.shape[0]):
            if s == classes[c] and confidence[v] > best[c, i, j]:
                best[c, i, j] = confidence[v]


def _band(low_m: float, high_m: float, voxel_size_m: float) -> tuple[int, int]:
    """The voxel z indices whose centres lie in [low_m, high_m], clipped to just outside the map's
    range (the same voxels, and numbers the kernel's int64 holds however high the band)."""

    def clip(k: float) -> float:
        return min(max(k, MIN_VOXEL_COORD - 1.0), MAX_VOXEL_COORD + 1.0)

    return (
        math.ceil(clip(low_m / voxel_size_m - 0.5 - 1e-9)),
        math.floor(clip(high_m / voxel_size_m - 0.5 + 1e-9)),
    )


def compute_layers(semantic_map: SemanticMap, grid: Grid, params: LayerParams) -> Layers:
    """The layers of `grid` under `params`, from the map as it is."""
    return layers_of_cloud(
        semantic_map.voxels(*layers_box(grid, params, semantic_map.settings.voxel_size_m)),
        semantic_map.settings.voxel_size_m,
        grid,
        params,
    )


def layers_box(grid: Grid, params: LayerParams, vs: float) -> tuple[tuple, tuple]:
    """The box (min corner, max corner) of the voxels the layers of `grid` read: what a caller
    copies out of the map under its lock before `layers_of_cloud` works without it."""
    if not math.isclose(grid.resolution_m, vs):
        raise LayerError(
            f"the grid's resolution {grid.resolution_m} m is not the map's voxel size {vs} m"
        )
    check_classes(grid, len(params.classes))
    top_m = max(params.agent_height_m, params.wall_min_height_m + vs)
    x1, y1 = grid.box_max_W
    x0, y0 = grid.origin_W
    z0 = params.floor_z_m - params.step_height_m - vs
    return (x0, y0, z0), (x1, y1, params.floor_z_m + top_m + vs)


def layers_of_cloud(cloud: VoxelCloud, vs: float, grid: Grid, params: LayerParams) -> Layers:
    """The layers of `grid` from the voxels of `layers_box` (`cloud.seq` is the seq they
    reflect)."""
    layers_box(grid, params, vs)  # the resolution check
    top_m = max(params.agent_height_m, params.wall_min_height_m + vs)
    floor_lo, floor_hi = _band(
        params.floor_z_m - params.step_height_m, params.floor_z_m + params.step_height_m, vs
    )
    _, obstacle_hi = _band(params.floor_z_m, params.floor_z_m + params.agent_height_m, vs)
    tall_lo, tall_hi = _band(
        params.floor_z_m + params.wall_min_height_m - vs,
        params.floor_z_m + params.wall_min_height_m + vs,
        vs,
    )
    _, top_k = _band(params.floor_z_m, params.floor_z_m + top_m, vs)
    shape = (grid.nx, grid.ny)
    floor, obstacle, wall, explored = (np.zeros(shape, dtype=np.bool_) for _ in range(4))
    classes = np.asarray(params.classes, dtype=np.int64)
    best = np.zeros((len(classes), *shape), dtype=np.float32)
    _columns(
        cloud.index,
        cloud.label.astype(np.int64),
        cloud.confidence,
        grid.i0,
        grid.j0,
        grid.nx,
        grid.ny,
        floor_lo,
        floor_hi,
        obstacle_hi,
        tall_lo,
        tall_hi,
        top_k,
        np.asarray(params.wall_classes, dtype=np.int64),
        classes,
        floor,
        obstacle,
        wall,
        explored,
        best,
    )
    navigable = floor & ~obstacle & ~wall
    if params.agent_xy_W is not None:
        navigable = _connected_to(navigable, grid, params.agent_xy_W, params.seed_radius_m)
    unexplored = np.pad(~explored, 1, constant_values=False)
    next_to_unexplored = (
        unexplored[:-2, 1:-1] | unexplored[2:, 1:-1] | unexplored[1:-1, :-2] | unexplored[1:-1, 2:]
    )
    frontier = navigable & next_to_unexplored
    return Layers(
        grid=grid,
        seq=cloud.seq,
        navigable=navigable,
        obstacle=obstacle,
        wall=wall,
        frontier=frontier,
        explored=explored,
        floor=floor,
        best_confidence={int(c): best[n] for n, c in enumerate(classes.tolist())},
    )


def check_classes(grid: Grid, n_classes: int) -> None:
    """Refuse best_confidence grids for more class cells than MAX_CLASS_CELLS, before allocating
    them."""
    cells = grid.nx * grid.ny
    if cells * n_classes > MAX_CLASS_CELLS:
        raise LayerError(
            f"the box's {cells} cells x {n_classes} classes = {cells * n_classes} class cells; at "
            f"most {MAX_CLASS_CELLS} are allowed: ask for fewer classes or a smaller box"
        )


def _connected_to(
    navigable: np.ndarray, grid: Grid, agent_xy_W, seed_radius_m: float
) -> np.ndarray:
    """The navigable cells 4-connected to a navigable cell within seed_radius_m of the agent."""
    components, _ = ndimage.label(navigable)
    r = grid.resolution_m
    ax, ay = agent_xy_W
    reach = int(math.ceil(seed_radius_m / r)) + 1
    ci, cj = math.floor(ax / r) - grid.i0, math.floor(ay / r) - grid.j0
    i_lo, i_hi = max(ci - reach, 0), min(ci + reach + 1, grid.nx)
    j_lo, j_hi = max(cj - reach, 0), min(cj + reach + 1, grid.ny)
    if i_lo >= i_hi or j_lo >= j_hi:
        return np.zeros_like(navigable)
    ii, jj = np.meshgrid(np.arange(i_lo, i_hi), np.arange(j_lo, j_hi), indexing="ij")
    centre_x = (grid.i0 + ii + 0.5) * r
    centre_y = (grid.j0 + jj + 0.5) * r
    near = (centre_x - ax) ** 2 + (centre_y - ay) ** 2 <= seed_radius_m**2 + 1e-12
    seeds = np.unique(components[i_lo:i_hi, j_lo:j_hi][near])
    seeds = seeds[seeds > 0]
    return np.isin(components, seeds)


def path_lengths(navigable: np.ndarray, grid: Grid, start_xy_W, seed_radius_m: float) -> np.ndarray:
    """Metres of the shortest 8-connected walk over navigable cells from a start (through the
    navigable cell nearest it, when one is within seed_radius_m) to each cell (inf where none
    leads); a diagonal step may not cut a corner of a cell that is not navigable."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    r = grid.resolution_m
    cells = np.argwhere(navigable)
    distances = np.full(navigable.shape, np.inf)
    if not len(cells):
        return distances
    node = np.full(navigable.shape, -1, np.int64)
    node[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
    rows, cols, weights = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        target = cells + (di, dj)
        inside = (
            (target[:, 0] >= 0)
            & (target[:, 0] < grid.nx)
            & (target[:, 1] >= 0)
            & (target[:, 1] < grid.ny)
        )
        ok = inside.copy()
        ok[inside] = navigable[target[inside, 0], target[inside, 1]]
        if di and dj:  # both cells the diagonal passes beside must be navigable too
            ok[ok] &= (
                navigable[cells[ok, 0] + di, cells[ok, 1]]
                & navigable[cells[ok, 0], cells[ok, 1] + dj]
            )
        rows.append(node[cells[ok, 0], cells[ok, 1]])
        cols.append(node[target[ok, 0], target[ok, 1]])
        weights.append(np.full(int(ok.sum()), r * (math.sqrt(2) if di and dj else 1.0)))
    x, y = start_xy_W
    centres = (cells + (grid.i0, grid.j0) + 0.5) * r
    offset = np.hypot(centres[:, 0] - x, centres[:, 1] - y)
    # The walk begins at the navigable cell nearest the start (not at every cell within the radius:
    # that would step through a wall beside the robot), if one is within seed_radius_m.
    nearest = int(np.argmin(offset))
    if offset[nearest] > max(seed_radius_m, r / math.sqrt(2)):
        return distances
    seeds = np.array([nearest])
    # The start as one more node, joined to the seed by its straight offset (a sparse graph drops
    # zero weights: an offset of 0 is a nanometre).
    start = len(cells)
    rows.append(np.full(len(seeds), start))
    cols.append(seeds)
    weights.append(np.maximum(offset[seeds], 1e-9))
    rows, cols, weights = map(np.concatenate, (rows, cols, weights))
    graph = coo_matrix((weights, (rows, cols)), shape=(start + 1, start + 1)).tocsr()
    distances[cells[:, 0], cells[:, 1]] = dijkstra(graph, directed=False, indices=start)[:start]
    return distances

"""ObjectNav episodes and their metrics, as Habitat defines them.

Geodesic distances are shortest paths over the navigable grid (8-connected, steps of r and
r sqrt 2, scipy's Dijkstra). A goal category's success region is its *viewpoints*, as HM3D's
ObjectNav defines them: the navigable cells within SUCCESS_DISTANCE_M (1.0 m, horizontally) of
an instance of it from which the instance can be seen (here: a sight line from the cell's centre
to the nearest point of the instance's footprint or to a box's centre that crosses no wall and
no furniture taller than TALL_M; a cell within 1 m of a chair on the other side of a wall or
behind a wardrobe is not a viewpoint). An episode starts on a navigable
cell from which that region is reachable, and its geodesic distance is the shortest path from
the start to the region. Success: `stop` inside the region within MAX_STEPS (500) steps.
SPL = S * l / max(p, l) per episode (l the geodesic distance, p the path walked); SR and SPL are
their means; SuccSPL = SPL / SR (the mean SPL of the successes).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import asdict, dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from tcsm.agent.sim.scene import GOAL_CATEGORIES, TALL_M, Scene, SceneObject
from tcsm.agent.sim.simulator import NavGrid, Simulator, camera_pose

SUCCESS_DISTANCE_M = 1.0
MAX_STEPS = 500


@dataclass(frozen=True)
class Episode:
    scene: str
    episode_id: int
    start_xy: tuple[float, float]
    start_yaw_rad: float
    goal: str
    geodesic_m: float

    def to_json(self) -> dict:
        return asdict(self)


def grid_graph(grid: NavGrid):
    """The navigable cells as a sparse graph (8-connected, edge lengths in metres) and cell
    index."""
    cells = np.argwhere(grid.navigable)
    index = np.full(grid.navigable.shape, -1, np.int64)
    index[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
    rows, cols, weights = [], [], []
    r = grid.resolution_m
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = cells
        b = cells + (di, dj)
        ok = (
            (b[:, 0] >= 0)
            & (b[:, 0] < index.shape[0])
            & (b[:, 1] >= 0)
            & (b[:, 1] < index.shape[1])
        )
        a, b = a[ok], b[ok]
        target = index[b[:, 0], b[:, 1]]
        ok = target >= 0
        if di and dj:  # a diagonal step may not cut a corner
            ok &= grid.navigable[a[:, 0] + di, a[:, 1]] & grid.navigable[a[:, 0], a[:, 1] + dj]
        rows.append(index[a[ok, 0], a[ok, 1]])
        cols.append(target[ok])
        weights.append(np.full(int(ok.sum()), r * (math.sqrt(2) if di and dj else 1.0)))
    rows, cols, weights = map(np.concatenate, (rows, cols, weights))
    graph = coo_matrix((weights, (rows, cols)), shape=(len(cells), len(cells))).tocsr()
    return graph, cells, index


def success_region(scene: Scene, grid: NavGrid, goal: str) -> np.ndarray:
    """The viewpoints of `goal`: navigable cells within SUCCESS_DISTANCE_M of an instance of it
    with a sight line to it that crosses no wall and no furniture taller than the camera
    (`sight_blockers`) (bool grid)."""
    region = np.zeros(grid.navigable.shape, bool)
    for obj in scene.instances_of(goal):
        region |= viewpoints(grid, obj, sight_blockers(scene, obj))
    return region


def sight_blockers(scene: Scene, seen: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    """What hides `seen` from a standing camera, as pieces for `crosses_wall`: the walls' solid
    pieces and the footprint edges of every other object whose top is TALL_M or more."""
    starts, ends = wall_pieces(scene)
    more_starts, more_ends = [starts], [ends]
    for obj in scene.objects:
        if obj.id == seen.id:
            continue
        for box in obj.boxes:
            if box.center[2] + box.size[2] / 2 < TALL_M:
                continue
            c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
            hx, hy = box.size[0] / 2, box.size[1] / 2
            corners = (
                np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]) @ np.array([[c, s], [-s, c]])
                + box.center[:2]
            )
            more_starts.append(corners)
            more_ends.append(np.roll(corners, -1, axis=0))
    return np.concatenate(more_starts), np.concatenate(more_ends)


def viewpoints(grid: NavGrid, obj: SceneObject, walls: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """One instance's viewpoints (bool grid): navigable cells within SUCCESS_DISTANCE_M of its
    footprint, with a sight line to its footprint's nearest point or to a box's centre that
    crosses none of `walls` (`wall_pieces`)."""
    gx, gy = np.meshgrid(grid.xs, grid.ys, indexing="ij")
    distance = np.full(grid.navigable.shape, np.inf)
    nearest = np.zeros((*grid.navigable.shape, 2))
    for box in obj.boxes:
        c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
        dx, dy = gx - box.center[0], gy - box.center[1]
        u, v = c * dx + s * dy, -s * dx + c * dy
        # The footprint rectangle's nearest point to the cell centre, and the distance to it.
        nu = np.clip(u, -box.size[0] / 2, box.size[0] / 2)
        nv = np.clip(v, -box.size[1] / 2, box.size[1] / 2)
        d = np.hypot(u - nu, v - nv)
        closer = d < distance
        distance = np.where(closer, d, distance)
        nearest[closer] = np.stack(
            [box.center[0] + c * nu - s * nv, box.center[1] + s * nu + c * nv], -1
        )[closer]
    region = np.zeros(grid.navigable.shape, bool)
    cells = np.argwhere((distance <= SUCCESS_DISTANCE_M) & grid.navigable)
    if len(cells) == 0:
        return region
    eyes = np.stack([grid.xs[cells[:, 0]], grid.ys[cells[:, 1]]], -1)
    seen = ~crosses_wall(eyes, nearest[cells[:, 0], cells[:, 1]], walls)
    for box in obj.boxes:
        seen |= ~crosses_wall(eyes, np.broadcast_to(box.center[:2], eyes.shape), walls)
    region[cells[seen, 0], cells[seen, 1]] = True
    return region


def wall_pieces(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The walls as (N, 2) starts and ends of their solid pieces (the door openings left out)."""
    starts, ends = [], []
    for wall in scene.walls:
        length = wall.length_m
        if length == 0:
            continue
        direction = (np.asarray(wall.end, float) - wall.start) / length
        at = 0.0
        for a, b in sorted(wall.openings) + [(length, length)]:
            if a > at:
                starts.append(wall.start + direction * at)
                ends.append(wall.start + direction * a)
            at = max(at, b)
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.array(starts, float), np.array(ends, float)


def crosses_wall(a: np.ndarray, b: np.ndarray, walls: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Whether each segment a[k] -> b[k] ((K, 2) each) properly crosses a wall piece: (K,) bool."""
    starts, ends = walls
    if len(starts) == 0 or len(a) == 0:
        return np.zeros(len(a), bool)

    def side(p, q, r):  # the sign of the turn p -> q -> r, broadcast (K, 1) against (1, N)
        return np.sign(
            (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
            - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])
        )

    a, b = a[:, None, :], b[:, None, :]
    s, e = starts[None], ends[None]
    crossing = (side(a, b, s) * side(a, b, e) < 0) & (side(s, e, a) * side(s, e, b) < 0)
    return crossing.any(axis=1)


def succeeded(grid: NavGrid, region: np.ndarray, xy, stopped: bool, steps: int) -> bool:
    """The episode's success: stopped inside the goal's region within MAX_STEPS."""
    i, j = grid.cell(xy)
    inside = 0 <= i < region.shape[0] and 0 <= j < region.shape[1] and bool(region[i, j])
    return stopped and steps <= MAX_STEPS and inside


def distance_to(grid: NavGrid, region: np.ndarray, graph=None) -> np.ndarray:
    """Geodesic metres from every cell to the region (inf where it cannot be reached)."""
    graph, cells, index = graph or grid_graph(grid)
    sources = index[region & grid.navigable]
    field = np.full(grid.navigable.shape, np.inf)
    if len(sources) == 0:
        return field
    distances = dijkstra(graph, directed=False, indices=sources, min_only=True)
    field[cells[:, 0], cells[:, 1]] = distances
    return field


def make_episodes(
    scene: Scene,
    grid: NavGrid,
    count: int,
    seed: int = 0,
    *,
    min_geodesic_m: float = 1.0,
    goals=GOAL_CATEGORIES,
) -> list[Episode]:
    """`count` episodes: a goal category present and reachable, a start from which it is."""
    rng = np.random.default_rng([7, seed])
    graph = grid_graph(grid)
    fields = {}
    for goal in goals:
        region = success_region(scene, grid, goal)
        if region.any():
            field = distance_to(grid, region, graph)
            if np.isfinite(field[grid.navigable]).any():
                fields[goal] = field
    if not fields:
        raise ValueError(f"scene {scene.name!r} has no reachable instance of {', '.join(goals)}")
    episodes = []
    names = sorted(fields)
    attempts = 0
    while len(episodes) < count:
        attempts += 1
        if attempts > 100 * count:
            raise ValueError(
                f"found only {len(episodes)} of {count} episodes with starts at least "
                f"{min_geodesic_m} m from their goal in scene {scene.name!r}"
            )
        goal = names[int(rng.integers(len(names)))]
        field = fields[goal]
        candidates = np.argwhere(grid.navigable & np.isfinite(field) & (field >= min_geodesic_m))
        if len(candidates) == 0:
            continue
        cell = candidates[int(rng.integers(len(candidates)))]
        xy = grid.center(cell)
        episodes.append(
            Episode(
                scene.name,
                len(episodes),
                (float(xy[0]), float(xy[1])),
                float(rng.uniform(-math.pi, math.pi)),
                goal,
                float(field[cell[0], cell[1]]),
            )
        )
    return episodes


# BLOS scenarios (`blos_episodes`): the goal in the first frame (enough pixels for an object report,
# `tcsm.agent.nav.runner.post_glance`, which the map starts with) and 7-14 m away, beyond the floor
# the agent's first sweep maps densely (at 0.88 m a pixel row spans more than a 5 cm voxel of floor
# past about 5 m). Measured (docs/RESULTS.md, "BLOS scenarios"): at 4-8 m on an empty map BLOS
# planned in 0 of 16 quick scenarios (nothing was remembered until the floor to it was mapped); as
# here, in 1 of 16 (the sweep's sparse far floor still joins the goal most times).
BLOS_SEEN_PIXELS = 800
BLOS_DISTANCE_M = (7.0, 14.0)


def blos_episodes(
    simulator: Simulator, count: int, seed: int = 0, goals=GOAL_CATEGORIES
) -> list[Episode]:
    """`count` episodes built for the paper's "BLOS conditions and disconnected navigable regions":
    each starts facing an instance of its goal BLOS_DISTANCE_M away, across a room or through a
    doorway (the sight line crosses no wall), that fills at least BLOS_SEEN_PIXELS of the first
    frame. The run starts each on a map holding only the goal's points (`post_glance`); whether
    the floor to it stays unconnected long enough for BLOS to plan is the run's to find: episodes
    record `used_blos`."""
    scene, grid = simulator.scene, simulator.grid
    rng = np.random.default_rng([13, seed])
    graph = grid_graph(grid)
    walls = wall_pieces(scene)
    instances = [obj for goal in goals for obj in scene.instances_of(goal)]
    starts = np.argwhere(grid.navigable)
    if not instances or not len(starts):
        raise ValueError(
            f"scene {scene.name!r} has no instance of {', '.join(goals)} to build BLOS episodes on"
        )
    to_goal: dict[str, np.ndarray] = {}
    episodes: list[Episode] = []
    for _ in range(3000 * count):
        if len(episodes) == count:
            break
        obj = instances[int(rng.integers(len(instances)))]
        cell = starts[int(rng.integers(len(starts)))]
        xy = grid.center(cell)
        center = np.mean([box.center[:2] for box in obj.boxes], axis=0)
        if (
            not BLOS_DISTANCE_M[0] <= float(np.linalg.norm(center - xy)) <= BLOS_DISTANCE_M[1]
            or crosses_wall(xy[None], center[None], walls)[0]
        ):
            continue
        if obj.category not in to_goal:
            to_goal[obj.category] = distance_to(
                grid, success_region(scene, grid, obj.category), graph
            )
        geodesic_m = float(to_goal[obj.category][cell[0], cell[1]])
        if not np.isfinite(geodesic_m) or geodesic_m < 1.0:
            continue
        yaw = math.atan2(center[1] - xy[1], center[0] - xy[0])
        view = simulator.render(camera_pose(float(xy[0]), float(xy[1]), yaw))
        if int((view.instance == obj.id).sum()) >= BLOS_SEEN_PIXELS:
            episodes.append(
                Episode(
                    scene.name,
                    len(episodes),
                    (float(xy[0]), float(xy[1])),
                    yaw,
                    obj.category,
                    geodesic_m,
                )
            )
    if len(episodes) < count:
        raise ValueError(
            f"found only {len(episodes)} of {count} BLOS episodes in scene {scene.name!r}"
        )
    return episodes


def task_sequences(
    scene: Scene, grid: NavGrid, sequences: int, length: int, seed: int = 0
) -> list[list[Episode]]:
    """Sequences of `length` tasks in one scene, for the persistent-memory experiments: in each,
    the goals cycle through the scene's reachable goal categories in a shuffled order (so a
    later task may look for what an earlier one saw), each task from its own start. The order
    is drawn from the seed and the scene's name: houses with the same goals do not share it."""
    rng = np.random.default_rng([11, seed, zlib.crc32(scene.name.encode())])
    pool = make_episodes(scene, grid, sequences * length * 3, seed=seed)
    by_goal: dict[str, list[Episode]] = {}
    for episode in pool:
        by_goal.setdefault(episode.goal, []).append(episode)
    goals = sorted(by_goal)
    result = []
    for _ in range(sequences):
        order = [goals[int(k)] for k in rng.permutation(len(goals))]
        sequence = []
        for position in range(length):
            choices = by_goal[order[position % len(order)]]
            picked = choices[int(rng.integers(len(choices)))]
            sequence.append(
                Episode(
                    scene.name,
                    position,
                    picked.start_xy,
                    picked.start_yaw_rad,
                    picked.goal,
                    picked.geodesic_m,
                )
            )
        result.append(sequence)
    return result


def spl(success: bool, geodesic_m: float, path_m: float) -> float:
    """Success weighted by (normalised inverse) path length, one episode."""
    if not success:
        return 0.0
    return geodesic_m / max(path_m, geodesic_m) if geodesic_m > 0 else 1.0


def summary(records) -> dict:
    """SR, SPL and SuccSPL of (success, geodesic_m, path_m) records."""
    records = list(records)
    if not records:
        return {"episodes": 0, "sr": 0.0, "spl": 0.0, "succ_spl": 0.0}
    values = [spl(s, g, p) for s, g, p in records]
    sr = sum(1 for s, _, _ in records if s) / len(records)
    mean_spl = sum(values) / len(records)
    return {
        "episodes": len(records),
        "sr": sr,
        "spl": mean_spl,
        "succ_spl": mean_spl / sr if sr else 0.0,
    }

"""A house that changes between tasks: objects moved, removed and added, deterministically from a
seed.

`change_scene(scene, seed, move=K, remove=R, add=A)` returns the changed scene and a `SceneChange`
recording what changed (object ids, classes, rooms, old and new x-y). Only objects standing on the
floor with nothing on them are moved or removed, and moves and removals pick goal classes
(`GOAL_CATEGORIES`) first, the `prefer` classes before all: the point is a goal that is no longer
where a memory saw it. Additions are new instances of goal classes the scene already has, shaped as
an existing instance (its boxes, turned and carried). A placement is valid when the object's
footprint lies on the floor of one room, keeps `WALL_CLEARANCE_M` from every wall,
`OBJECT_CLEARANCE_M` from every other object and stays out of every door's zone, and the navigable
grid keeps its largest component's reach: every room it reached, at least `KEPT_FLOOR_FRACTION` of
its cells, and the placed object within the success distance of it (so episodes stay solvable). A
move lands at least `MIN_MOVE_M` from where the object stood. When no valid place is found for an
object, the next candidate is tried; the record says what was done. Works on any `Scene`: procedural
apartments and ProcTHOR houses alike."""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage

from tcsm.agent.sim.episodes import SUCCESS_DISTANCE_M, Episode, make_episodes
from tcsm.agent.sim.scene import GOAL_CATEGORIES, Box, Scene, SceneObject, inside_polygon

MIN_MOVE_M = 2.0
WALL_CLEARANCE_M = 0.1  # from the wall's face
OBJECT_CLEARANCE_M = 0.3  # as the generator keeps between furniture
DOOR_CLEARANCE_M = 0.3  # beyond half the door's width, either side
KEPT_FLOOR_FRACTION = 0.9
ON_FLOOR_M = 0.02  # an object whose lowest box starts this low stands on the floor
PLACEMENT_ATTEMPTS = 150


@dataclass(frozen=True)
class ObjectChange:
    """One object's change: `moved` (old and new), `removed` (old only) or `added` (new only)."""

    kind: str
    id: int
    category: str
    old_xy: tuple[float, float] | None = None
    new_xy: tuple[float, float] | None = None
    old_room: str | None = None
    new_room: str | None = None

    def describe(self) -> str:
        def at(xy, room):
            return f"({xy[0]:.2f}, {xy[1]:.2f}) in {room}"

        if self.kind == "moved":
            return (
                f"moved {self.category} {self.id} from {at(self.old_xy, self.old_room)} to "
                f"{at(self.new_xy, self.new_room)}"
            )
        if self.kind == "removed":
            return f"removed {self.category} {self.id} from {at(self.old_xy, self.old_room)}"
        return f"added {self.category} {self.id} at {at(self.new_xy, self.new_room)}"


@dataclass(frozen=True)
class SceneChange:
    """What `change_scene` did to a scene, in the order it did it."""

    scene: str
    seed: int
    changes: tuple[ObjectChange, ...] = field(default_factory=tuple)

    def of_kind(self, kind: str) -> list[ObjectChange]:
        return [c for c in self.changes if c.kind == kind]

    @property
    def categories_gone(self) -> set[str]:
        """Classes an instance of which is no longer where it was (moved or removed)."""
        return {c.category for c in self.changes if c.kind in ("moved", "removed")}

    def to_json(self) -> dict:
        return {
            "scene": self.scene,
            "seed": self.seed,
            "changes": [asdict(c) for c in self.changes],
        }


@dataclass(frozen=True)
class DynamicTask:
    """One task of a sequence in a changing house: the episode, the house as it is during it, what
    changed just before it (None for the first), and whether an instance of its goal class was
    moved or removed by that change (memory of it may point at a place it no longer is)."""

    episode: Episode
    scene: Scene
    change: SceneChange | None
    goal_moved: bool


# A goal is asked this many times in a row, the house changing between (its instances moved
# first), so that all but the first ask for an object memory saw elsewhere.
ASKS_PER_GOAL = 3


def dynamic_sequence(
    scene: Scene, length: int, seed: int, *, move: int = 2, remove: int = 0, add: int = 0
) -> list[DynamicTask]:
    """`length` tasks in a house that changes between them, the same for the same scene and seed.
    Goals come in runs of `ASKS_PER_GOAL` (the classes in a shuffled order, then again); before
    each task but the first the house changes (`change_scene` with seed `seed * 1000 + task`,
    moving the previous task's goal class first), so a run's later tasks ask for an object that
    moved. Each task starts from its own navigable start in the house as it is then."""
    from tcsm.agent.sim.simulator import NavGrid

    if length < 1:
        raise ValueError(f"a sequence has at least one task, got {length}")
    rng = np.random.default_rng([19, seed])
    order = [GOAL_CATEGORIES[int(k)] for k in rng.permutation(len(GOAL_CATEGORIES))]
    tasks: list[DynamicTask] = []
    current, change, previous_goal = scene, None, None
    wanted = 0  # index into the goal runs
    for index in range(length):
        if index:
            current, change = change_scene(
                current,
                seed * 1000 + index,
                move=move,
                remove=remove,
                add=add,
                prefer=(previous_goal,),
            )
        grid = NavGrid(current)
        episode = None
        # a class the house lacks (or cannot reach) is skipped
        for _ in range(len(order) * ASKS_PER_GOAL):
            goal = order[(wanted // ASKS_PER_GOAL) % len(order)]
            try:
                (episode,) = make_episodes(
                    current, grid, 1, seed=seed * 1000 + index, goals=(goal,)
                )
                break
            except ValueError:
                wanted = (wanted // ASKS_PER_GOAL + 1) * ASKS_PER_GOAL
        if episode is None:
            raise ValueError(f"scene {scene.name!r} has no reachable goal after {index} changes")
        wanted += 1
        episode = Episode(
            current.name,
            index,
            episode.start_xy,
            episode.start_yaw_rad,
            episode.goal,
            episode.geodesic_m,
        )
        tasks.append(
            DynamicTask(
                episode,
                current,
                change,
                change is not None and episode.goal in change.categories_gone,
            )
        )
        previous_goal = episode.goal
    return tasks


def change_scene(
    scene: Scene,
    seed: int,
    *,
    move: int = 2,
    remove: int = 0,
    add: int = 0,
    prefer: tuple[str, ...] = (),
) -> tuple[Scene, SceneChange]:
    """The scene with `move` objects moved, `remove` removed and `add` added (as many as fit),
    the same for the same scene and seed; and the record of it. The input is left as it was."""
    for name, count in (("move", move), ("remove", remove), ("add", add)):
        if count < 0:
            raise ValueError(f"{name} must be 0 or more, got {count}")
    rng = np.random.default_rng([17, seed])
    changed = copy.deepcopy(scene)
    checker = _Checker(changed)
    done: list[ObjectChange] = []

    def candidates(exclude: set[int], avoid: tuple[str, ...] = ()) -> list[SceneObject]:
        movable = [
            o
            for o in changed.objects
            if o.id not in exclude
            and o.category not in avoid
            and _on_floor(o)
            and not _carries(changed, o)
        ]
        tiers = (
            [o for o in movable if o.category in prefer],
            [o for o in movable if o.category in GOAL_CATEGORIES and o.category not in prefer],
            [o for o in movable if o.category not in GOAL_CATEGORIES and o.category not in prefer],
        )
        return [t[int(k)] for t in tiers for k in rng.permutation(len(t))]

    touched: set[int] = set()
    for obj in candidates(touched):
        if len(done) >= move:
            break
        old_xy, old_room = _xy(obj), obj.room
        placed = checker.place(rng, obj, away_from=old_xy)
        if placed is None:
            continue
        obj.boxes, obj.room = placed
        touched.add(obj.id)
        done.append(
            ObjectChange(
                "moved", obj.id, obj.category, _tuple(old_xy), _tuple(_xy(obj)), old_room, obj.room
            )
        )
    # Removals spare the preferred classes: a task is about to ask for them.
    removed = 0
    for obj in candidates(touched, avoid=prefer):
        if removed >= remove:
            break
        if obj.category in GOAL_CATEGORIES and len(changed.instances_of(obj.category)) <= 1:
            continue  # the last of a goal class stays: every goal class of the house stays findable
        changed.objects.remove(obj)
        checker.refresh()
        touched.add(obj.id)
        removed += 1
        done.append(
            ObjectChange("removed", obj.id, obj.category, _tuple(_xy(obj)), None, obj.room, None)
        )
    templates = [
        o
        for o in changed.objects
        if o.category in GOAL_CATEGORIES and _on_floor(o) and not _carries(changed, o)
    ]
    added = 0
    # above the removed ones too: no id names two objects
    next_id = max([o.id for o in scene.objects] + [0]) + 1
    for _ in range(3 * add):
        if added >= add or not templates:
            break
        template = templates[int(rng.integers(len(templates)))]
        new = SceneObject(next_id, template.category, copy.deepcopy(template.boxes), None)
        placed = checker.place(rng, new, away_from=None)
        if placed is None:
            continue
        new.boxes, new.room = placed
        next_id += 1
        changed.objects.append(new)
        checker.refresh()
        added += 1
        done.append(
            ObjectChange("added", new.id, new.category, None, _tuple(_xy(new)), None, new.room)
        )
    return changed, SceneChange(scene.name, seed, tuple(done))


class _Checker:
    """Where an object may go in a scene, and the navigable grid's reach to keep."""

    def __init__(self, scene: Scene) -> None:
        from tcsm.agent.sim.simulator import NavGrid

        self.scene = scene
        grid = NavGrid(scene)
        self._reach = self._reach_of(grid)

    def refresh(self) -> None:
        """After a removal or an addition: the reach to keep is the scene's as it is now."""
        from tcsm.agent.sim.simulator import NavGrid

        self._reach = self._reach_of(NavGrid(self.scene))

    def _reach_of(self, grid) -> tuple[int, set[str]]:
        largest = _largest_component(grid.navigable)
        rooms = {r.id for r in self.scene.rooms if (largest & grid.cells_in(r.polygon)).any()}
        return int(largest.sum()), rooms

    def place(self, rng, obj: SceneObject, away_from) -> tuple[list[Box], str] | None:
        """Boxes and room of a valid new place for `obj` (it is not changed), or None."""
        from tcsm.agent.sim.simulator import NavGrid

        rooms = self.scene.rooms
        others = [o for o in self.scene.objects if o.id != obj.id]
        other_boxes = [_aabb(o.footprint_corners()) for o in others]
        here = _xy(obj)
        for _ in range(PLACEMENT_ATTEMPTS):
            room = rooms[int(rng.integers(len(rooms)))]
            low, high = room.polygon.min(axis=0), room.polygon.max(axis=0)
            target = rng.uniform(low, high)
            turn = float(rng.integers(4)) * math.pi / 2
            if away_from is not None and np.linalg.norm(target - away_from) < MIN_MOVE_M:
                continue
            boxes = _carried(obj.boxes, here, target, turn)
            corners = SceneObject(obj.id, obj.category, boxes).footprint_corners()
            if not self._fits(room, corners, other_boxes):
                continue
            trial = copy.copy(self.scene)
            trial.objects = others + [SceneObject(obj.id, obj.category, boxes, room.id)]
            grid = NavGrid(trial)
            largest = _largest_component(grid.navigable)
            size, reached = self._reach
            if largest.sum() < KEPT_FLOOR_FRACTION * size:
                continue
            if not reached <= {r.id for r in rooms if (largest & grid.cells_in(r.polygon)).any()}:
                continue
            if not _reachable_near(grid, largest, corners):
                continue
            return boxes, room.id
        return None

    def _fits(self, room, corners: np.ndarray, other_boxes: list[np.ndarray]) -> bool:
        scene = self.scene
        edge = _edge_points(corners)
        if not all(inside_polygon(room.polygon, p) for p in edge):
            return False
        wall_gap = scene.wall_thickness_m / 2 + WALL_CLEARANCE_M
        for wall in scene.walls:
            if _segment_distance(edge, wall.start, wall.end).min() < wall_gap:
                return False
        box = _aabb(corners)
        grown = box + np.array(
            [-OBJECT_CLEARANCE_M, -OBJECT_CLEARANCE_M, OBJECT_CLEARANCE_M, OBJECT_CLEARANCE_M]
        )
        if any(_overlap(grown, other) for other in other_boxes):
            return False
        for door in scene.doors:
            half = door.width_m / 2 + DOOR_CLEARANCE_M
            zone = np.array(
                [
                    door.center[0] - half,
                    door.center[1] - half,
                    door.center[0] + half,
                    door.center[1] + half,
                ]
            )
            if _overlap(box, zone):
                return False
        return True


def _largest_component(navigable: np.ndarray) -> np.ndarray:
    components, count = ndimage.label(navigable)
    if count == 0:
        return np.zeros_like(navigable)
    sizes = np.bincount(components.ravel())
    sizes[0] = 0
    return components == int(np.argmax(sizes))


def _reachable_near(grid, largest: np.ndarray, corners: np.ndarray) -> bool:
    """Whether a cell of the largest component lies within the success distance of the footprint."""
    gx, gy = np.meshgrid(grid.xs, grid.ys, indexing="ij")
    low, high = corners.min(axis=0), corners.max(axis=0)
    dx = np.maximum(np.maximum(low[0] - gx, gx - high[0]), 0)
    dy = np.maximum(np.maximum(low[1] - gy, gy - high[1]), 0)
    return bool((largest & (np.hypot(dx, dy) <= SUCCESS_DISTANCE_M - grid.resolution_m)).any())


def _on_floor(obj: SceneObject) -> bool:
    return min(b.center[2] - b.size[2] / 2 for b in obj.boxes) <= ON_FLOOR_M


def _carries(scene: Scene, obj: SceneObject) -> bool:
    """Whether something rests on `obj` (its footprint's centre over obj's, its bottom above the
    floor)."""
    box = _aabb(obj.footprint_corners())
    for other in scene.objects:
        if other.id == obj.id or _on_floor(other):
            continue
        x, y = other.footprint_corners().mean(axis=0)
        if box[0] <= x <= box[2] and box[1] <= y <= box[3]:
            return True
    return False


def _xy(obj: SceneObject) -> np.ndarray:
    return obj.footprint_corners().mean(axis=0)


def _tuple(xy) -> tuple[float, float]:
    return (round(float(xy[0]), 3), round(float(xy[1]), 3))


def _carried(boxes: list[Box], here: np.ndarray, target: np.ndarray, turn_rad: float) -> list[Box]:
    """The boxes turned by `turn_rad` about `here` and carried to `target` (heights kept)."""
    c, s = math.cos(turn_rad), math.sin(turn_rad)
    out = []
    for box in boxes:
        offset = box.center[:2] - here
        xy = target + np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]])
        yaw = (box.yaw_rad + turn_rad + math.pi) % (2 * math.pi) - math.pi
        out.append(Box(np.array([xy[0], xy[1], box.center[2]]), box.size.copy(), yaw))
    return out


def _aabb(corners: np.ndarray) -> np.ndarray:
    return np.array([*corners.min(axis=0), *corners.max(axis=0)])


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _edge_points(corners: np.ndarray, step_m: float = 0.05) -> np.ndarray:
    """Points every `step_m` along the edges of each 4-corner rectangle in `corners`."""
    points = []
    for k in range(0, len(corners), 4):
        rect = corners[k : k + 4]
        for a, b in zip(rect, np.roll(rect, -1, axis=0), strict=True):
            n = max(1, int(math.ceil(np.linalg.norm(b - a) / step_m)))
            points.append(a + (b - a) * (np.arange(n)[:, None] / n))
    return np.concatenate(points)


def _segment_distance(points: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    direction = end - start
    length2 = float(direction @ direction) or 1e-12
    t = np.clip((points - start) @ direction / length2, 0.0, 1.0)
    return np.linalg.norm(points - (start + t[:, None] * direction), axis=1)

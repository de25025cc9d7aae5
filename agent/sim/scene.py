"""Scenes for the simulator: rooms, walls with door openings, floor, ceiling and objects.

World frame W: z up, metres. A scene is plain data with a JSON form (`Scene.to_json` /
`Scene.from_json`):

    {"format": "tcsm-scene/1", "name": "...", "wall_height_m": 2.6, "wall_thickness_m": 0.1,
     "rooms":   [{"id": "room-0", "type": "kitchen", "polygon": [[x, y], ...]}],
     "walls":   [{"start": [x, y], "end": [x, y], "openings": [[from_m, to_m], ...]}],
     "doors":   [{"center": [x, y], "width_m": 0.9, "rooms": ["room-0", "room-1"]}],
     "objects": [{"id": 7, "category": "chair", "room": "room-0",
                  "boxes": [{"center": [x, y, z], "size": [sx, sy, sz], "yaw_rad": 0.0}]}]}

A wall is a straight segment, `wall_thickness_m` thick and `wall_height_m` tall, with door
openings given as distances along it from `start` (a door is 2.1 m tall). An object is one or a
few oriented boxes (`yaw_rad` about z). Every category has a class id (`CATEGORIES`), the
structure too: `floor`, `wall`, `ceiling`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "tcsm-scene/1"
DOOR_HEIGHT_M = 2.1
SLAB_M = 0.1
# The six HM3D ObjectNav goals first, then the other furniture, then the structure.
GOAL_CATEGORIES = ("chair", "bed", "plant", "toilet", "tv_monitor", "sofa")
CATEGORIES = GOAL_CATEGORIES + (
    "table",
    "cabinet",
    "sink",
    "refrigerator",
    "shelf",
    "desk",
    "dresser",
    "nightstand",
    "stove",
    "bathtub",
    "shower",
    "washing_machine",
    "armchair",
    "lamp",
    "counter",
    "bin",
    "picture",
    "object",
    "wardrobe",
    "box",
    "basket",
    "bag",
    "stool",
    "floor",
    "wall",
    "ceiling",
)
CLASS_ID = {name: i for i, name in enumerate(CATEGORIES)}
STRUCTURE = ("floor", "wall", "ceiling")
# Instance ids of the structure (objects are numbered from FIRST_OBJECT_ID).
FLOOR_ID, WALL_ID, CEILING_ID = 0, 1, 2
FIRST_OBJECT_ID = 10
# Furniture whose top is at least this high hides what stands behind it from a standing camera
# (0.88 m): a goal behind it is not in view (`tcsm.agent.sim.episodes.sight_blockers`).
TALL_M = 1.2


class SceneFormatError(ValueError):
    """A scene file that does not follow the format; says which field."""


@dataclass
class Box:
    center: np.ndarray  # (3,) metres, W
    size: np.ndarray  # (3,) metres, the box's own axes
    yaw_rad: float = 0.0


@dataclass
class SceneObject:
    id: int
    category: str
    boxes: list[Box]
    room: str | None = None

    def footprint_corners(self) -> np.ndarray:
        """(4 * boxes, 2) x-y corners of the boxes."""
        corners = []
        for box in self.boxes:
            c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
            hx, hy = box.size[0] / 2, box.size[1] / 2
            for dx, dy in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)):
                corners.append((box.center[0] + c * dx - s * dy, box.center[1] + s * dx + c * dy))
        return np.array(corners)


@dataclass
class Room:
    id: str
    type: str
    polygon: np.ndarray  # (N, 2)


@dataclass
class Wall:
    start: np.ndarray  # (2,)
    end: np.ndarray
    # metres along the wall from start
    openings: list[tuple[float, float]] = field(default_factory=list)

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.end - self.start))


@dataclass
class Door:
    center: np.ndarray  # (2,)
    width_m: float
    rooms: tuple[str, str]


@dataclass
class Scene:
    name: str
    rooms: list[Room]
    walls: list[Wall]
    doors: list[Door]
    objects: list[SceneObject]
    wall_height_m: float = 2.6
    wall_thickness_m: float = 0.1

    # ------------------------------------------------------------------ queries
    def bounds_xy(self) -> tuple[np.ndarray, np.ndarray]:
        points = np.concatenate([r.polygon for r in self.rooms])
        return points.min(axis=0), points.max(axis=0)

    def category_of(self, instance_id: int) -> str:
        if instance_id == FLOOR_ID:
            return "floor"
        if instance_id == WALL_ID:
            return "wall"
        if instance_id == CEILING_ID:
            return "ceiling"
        return self._by_id()[instance_id].category

    def _by_id(self) -> dict[int, SceneObject]:
        return {o.id: o for o in self.objects}

    def instances_of(self, category: str) -> list[SceneObject]:
        return [o for o in self.objects if o.category == category]

    # ------------------------------------------------------------------ geometry
    def boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every box of the scene: centers (N, 3), sizes (N, 3), yaw (N,), instance id (N,)."""
        centers, sizes, yaws, ids = [], [], [], []

        def add(center, size, yaw, instance):
            centers.append(center)
            sizes.append(size)
            yaws.append(yaw)
            ids.append(instance)

        low, high = self.bounds_xy()
        middle, extent = (low + high) / 2, high - low + 2 * self.wall_thickness_m
        add((*middle, -SLAB_M / 2), (*extent, SLAB_M), 0.0, FLOOR_ID)
        add((*middle, self.wall_height_m + SLAB_M / 2), (*extent, SLAB_M), 0.0, CEILING_ID)
        h, t = self.wall_height_m, self.wall_thickness_m
        for wall in self.walls:
            direction = (wall.end - wall.start) / max(wall.length_m, 1e-9)
            yaw = math.atan2(direction[1], direction[0])
            # Solid pieces between the openings, and the lintel above each opening.
            cuts = sorted(wall.openings)
            solid, position = [], 0.0
            for a, b in cuts:
                solid.append((position, a))
                position = b
                if h > DOOR_HEIGHT_M:
                    mid = wall.start + direction * (a + b) / 2
                    add(
                        (*mid, (DOOR_HEIGHT_M + h) / 2), (b - a, t, h - DOOR_HEIGHT_M), yaw, WALL_ID
                    )
            solid.append((position, wall.length_m))
            for a, b in solid:
                if b - a <= 1e-6:
                    continue
                # Extend each piece by half a thickness at the wall's ends so corners close.
                a_ext = a - (t / 2 if a <= 1e-6 else 0.0)
                b_ext = b + (t / 2 if b >= wall.length_m - 1e-6 else 0.0)
                mid = wall.start + direction * (a_ext + b_ext) / 2
                add((*mid, h / 2), (b_ext - a_ext, t, h), yaw, WALL_ID)
        for obj in self.objects:
            for box in obj.boxes:
                add(tuple(box.center), tuple(box.size), box.yaw_rad, obj.id)
        return (
            np.array(centers, float),
            np.array(sizes, float),
            np.array(yaws, float),
            np.array(ids, np.int32),
        )

    # ------------------------------------------------------------------ JSON
    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "name": self.name,
            "wall_height_m": self.wall_height_m,
            "wall_thickness_m": self.wall_thickness_m,
            "rooms": [
                {"id": r.id, "type": r.type, "polygon": r.polygon.tolist()} for r in self.rooms
            ],
            "walls": [
                {
                    "start": w.start.tolist(),
                    "end": w.end.tolist(),
                    "openings": [list(o) for o in w.openings],
                }
                for w in self.walls
            ],
            "doors": [
                {"center": d.center.tolist(), "width_m": d.width_m, "rooms": list(d.rooms)}
                for d in self.doors
            ],
            "objects": [
                {
                    "id": o.id,
                    "category": o.category,
                    "room": o.room,
                    "boxes": [
                        {"center": b.center.tolist(), "size": b.size.tolist(), "yaw_rad": b.yaw_rad}
                        for b in o.boxes
                    ],
                }
                for o in self.objects
            ],
        }

    @classmethod
    def from_json(cls, data: dict) -> Scene:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise SceneFormatError(f"not a tcsm scene: 'format' must be {FORMAT!r}")
        try:
            rooms = [
                Room(r["id"], r["type"], _array(r["polygon"], (-1, 2), f"rooms[{i}].polygon"))
                for i, r in enumerate(data["rooms"])
            ]
            walls = [
                Wall(
                    _array(w["start"], (2,), f"walls[{i}].start"),
                    _array(w["end"], (2,), f"walls[{i}].end"),
                    [tuple(map(float, o)) for o in w.get("openings", [])],
                )
                for i, w in enumerate(data["walls"])
            ]
            doors = [
                Door(
                    _array(d["center"], (2,), f"doors[{i}].center"),
                    float(d["width_m"]),
                    tuple(d["rooms"]),
                )
                for i, d in enumerate(data["doors"])
            ]
            objects = []
            for i, o in enumerate(data["objects"]):
                if o["category"] not in CLASS_ID:
                    raise SceneFormatError(
                        f"objects[{i}].category {o['category']!r} is not one of {CATEGORIES}"
                    )
                boxes = [
                    Box(
                        _array(b["center"], (3,), f"objects[{i}].center"),
                        _array(b["size"], (3,), f"objects[{i}].size"),
                        float(b.get("yaw_rad", 0.0)),
                    )
                    for b in o["boxes"]
                ]
                objects.append(SceneObject(int(o["id"]), o["category"], boxes, o.get("room")))
        except KeyError as error:
            raise SceneFormatError(f"a scene is missing the field {error.args[0]!r}") from None
        return cls(
            data.get("name", "scene"),
            rooms,
            walls,
            doors,
            objects,
            float(data.get("wall_height_m", 2.6)),
            float(data.get("wall_thickness_m", 0.1)),
        )

    def save(self, path: Path | str) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def load(cls, path: Path | str) -> Scene:
        return cls.from_json(json.loads(Path(path).read_text()))


def _array(value, shape, name) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.ndim != len(shape) or any(
        s not in (-1, n) for s, n in zip(shape, array.shape, strict=True)
    ):
        raise SceneFormatError(f"{name} must have shape {shape}, got {list(array.shape)}")
    if not np.all(np.isfinite(array)):
        raise SceneFormatError(f"{name} must be finite numbers")
    return array


def inside_polygon(polygon: np.ndarray, xy) -> bool:
    """Even-odd rule."""
    x, y = float(xy[0]), float(xy[1])
    inside = False
    n = len(polygon)
    for k in range(n):
        x0, y0 = polygon[k]
        x1, y1 = polygon[(k + 1) % n]
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            inside = not inside
    return inside

"""The furnished apartments and the frame stream that `tcsm bench` fuses into maps.

The benchmark reproduces the paper's map-size table (12 ObjectNav tasks in one house: 1190k voxels
at 2 cm, 188k at 5 cm, 80k at 8 cm, 49k at 10 cm). It needs a realistic stream of 640x480 RGB-D +
segmentation frames (HFOV 79 deg, camera 0.88 m above the floor, depth 0.1-10 m), so it renders
seeded, box-built apartments by ray casting and walks a camera through them the way an ObjectNav
robot does: a 360 deg sweep of 12 turns of 30 deg at a couple of spots per room, and 0.25 m steps
from room to room through the doors.

`bench_scene(copies)` puts identical apartments 50 m apart in x (each one closed by exterior walls,
floor and ceiling, so none sees another) to build maps many times larger from the same kind of
frames. `frame_stream` goes through apartment 0's trajectory, then apartment 1's, ..., then again
with slightly shifted trajectories, for ever.

Each apartment's origin (`APARTMENT_ORIGIN_W`) is a few millimetres off multiples of 1 cm, so that
its floor and outer walls do not lie on voxel boundaries: there float rounding alone would double
their voxel count.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from tcsm.schemas.camera import Intrinsics
from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.raycast import RayCaster, boxes_to_triangles

BENCH_CLASSES: tuple[str, ...] = (
    "floor", "wall", "ceiling", "rug",
    "table", "chair", "sofa", "bed", "nightstand", "wardrobe", "desk",
    "cabinet", "shelf", "tv_monitor", "plant",
    "counter", "sink", "stove", "refrigerator", "toilet", "bathtub",
)
CLASS_ID = {name: i for i, name in enumerate(BENCH_CLASSES)}

# What a segmentation model mistakes each class for.
CONFUSABLE: dict[str, tuple[str, ...]] = {
    "floor": ("rug",), "rug": ("floor",), "wall": ("ceiling",), "ceiling": ("wall",),
    "table": ("desk", "counter"), "desk": ("table",), "counter": ("table", "cabinet"),
    "chair": ("sofa",), "sofa": ("chair", "bed"), "bed": ("sofa",),
    "nightstand": ("cabinet",), "wardrobe": ("cabinet",), "cabinet": ("shelf", "wardrobe"),
    "shelf": ("cabinet",), "tv_monitor": ("cabinet",), "plant": ("shelf",),
    "sink": ("toilet", "counter"), "stove": ("counter",), "refrigerator": ("wardrobe", "cabinet"),
    "toilet": ("sink", "bathtub"), "bathtub": ("toilet",),
}

BENCH_INTRINSICS = Intrinsics.from_hfov(640, 480, 79.0)
CAMERA_HEIGHT_M = 0.88
MIN_RANGE_M = 0.1
MAX_RANGE_M = 10.0
COPY_OFFSET_M = 50.0
APARTMENT_ORIGIN_W = np.array([0.013, 0.007, 0.003])

WALL_THICKNESS_M = 0.1
SLAB_THICKNESS_M = 0.1
DOOR_WIDTH_M = 0.9
DOOR_HEIGHT_M = 2.1
STEP_M = 0.25
TURN_RAD = math.radians(30.0)
SWEEP_TURNS = 12
PITCH_RAD = math.radians(10.0)
# Free space kept around every walked segment, so the camera never enters furniture.
PATH_CLEARANCE_M = 0.5
DOOR_APPROACH_M = 0.6
GRID_M = 0.05

# Segmentation noise model.
CONFIDENCE_RANGE = (0.4, 0.95)
CONFUSED_FRACTION = 0.10
UNLABELED_FRACTION = 0.05
CONFUSION_CELL_PX = 16
SHIFT_M = 0.1
SHIFT_YAW_RAD = math.radians(15.0)


# ---------------------------------------------------------------- furniture templates
# A part is (x, y, z_bottom, sx, sy, sz) in the object frame: x along the wall it stands
# against, y away from that wall into the room (its back is at y = 0), z up from the floor.

def _table(w, d, h):
    leg = 0.05
    parts = [(0, d / 2, h - 0.04, w, d, 0.04)]
    for sx in (-1, 1):
        for y in (leg, d - leg):
            parts.append((sx * (w / 2 - leg), y, 0, leg, leg, h - 0.04))
    return parts


def _chair(y0=0.0, flip=False):
    """Seat, back and legs; the back is at y0 (or at y0 + 0.45 when flipped)."""
    s, leg = 0.45, 0.04
    back_y = y0 + (s - 0.025 if flip else 0.025)
    parts = [(0, y0 + s / 2, 0.42, s, s, 0.05), (0, back_y, 0.47, s, 0.05, 0.45)]
    for sx in (-1, 1):
        for y in (y0 + leg, y0 + s - leg):
            parts.append((sx * (s / 2 - leg), y, 0, leg, leg, 0.42))
    return parts


def _sofa(w):
    return [
        (0, 0.45, 0, w, 0.9, 0.42), (0, 0.1, 0.42, w, 0.2, 0.43),
        (-(w / 2 - 0.1), 0.5, 0.42, 0.2, 0.8, 0.2), (w / 2 - 0.1, 0.5, 0.42, 0.2, 0.8, 0.2),
    ]


def _shelf(w, d, h, boards):
    parts = [(0, 0.01, 0, w, 0.02, h), (-(w / 2 - 0.01), d / 2, 0, 0.02, d, h),
             (w / 2 - 0.01, d / 2, 0, 0.02, d, h)]
    for k in range(boards):
        parts.append((0, d / 2, k * (h - 0.02) / (boards - 1), w - 0.04, d, 0.02))
    return parts


def _solid(w, d, h, z=0.0):
    return [(0, d / 2, z, w, d, h)]


@dataclass(frozen=True)
class _Template:
    """A piece of furniture: one or more instances, each a class and its parts."""

    width: float
    depth: float
    instances: tuple[tuple[str, tuple], ...]
    against_wall: bool = True
    blocks_floor: bool = True


def _template(name: str, rng: np.random.Generator) -> _Template:
    u = rng.uniform
    if name == "sofa":
        w = u(1.8, 2.3)
        return _Template(w, 0.9, (("sofa", _sofa(w)),))
    if name == "armchair":
        return _Template(0.85, 0.85, (("chair", _sofa(0.85)),), against_wall=False)
    if name == "tv_set":
        w = u(1.4, 1.8)
        tv = [(0, 0.15, 0.5, 0.3, 0.2, 0.03), (0, 0.15, 0.53, w * 0.75, 0.06, 0.7)]
        return _Template(w, 0.45, (("cabinet", _solid(w, 0.45, 0.5)), ("tv_monitor", tv)))
    if name == "coffee_table":
        w, d = u(0.9, 1.2), u(0.5, 0.7)
        return _Template(w, d, (("table", _table(w, d, 0.45)),), against_wall=False)
    if name == "shelf":
        w, h = u(0.8, 1.2), u(1.6, 2.0)
        return _Template(w, 0.35, (("shelf", _shelf(w, 0.35, h, 5)),))
    if name == "plant":
        parts = [(0, 0.25, 0, 0.3, 0.3, 0.35), (0, 0.25, 0.35, 0.5, 0.5, u(0.5, 0.9))]
        return _Template(0.5, 0.5, (("plant", parts),))
    if name == "rug":
        w, d = u(1.6, 2.4), u(1.2, 1.8)
        return _Template(w, d, (("rug", _solid(w, d, 0.01)),), against_wall=False,
                         blocks_floor=False)
    if name == "sideboard":
        w = u(1.2, 1.6)
        return _Template(w, 0.45, (("cabinet", _solid(w, 0.45, 0.85)),))
    if name in ("dining_set", "kitchen_set"):
        # a table against the wall, chairs on its free side (space is short in apartments)
        w, d = (u(1.4, 1.8), 0.9) if name == "dining_set" else (u(0.8, 1.0), 0.7)
        instances = [("table", tuple(_table(w, d, 0.75)))]
        for x in (-w / 4, w / 4) if w > 1.2 else (0.0,):
            chair = tuple((px + x, py, pz, sx, sy, sz)
                          for px, py, pz, sx, sy, sz in _chair(d - 0.1, True))
            instances.append(("chair", chair))
        return _Template(w, d + 0.35, tuple(instances))
    if name == "counter_run":
        w = u(2.2, 3.0)
        sink = [(w / 4, 0.3, 0.9, 0.6, 0.45, 0.04)]
        stove = [(-w / 4, 0.3, 0.9, 0.6, 0.55, 0.03)]
        upper = _solid(w, 0.35, 0.7, z=1.45)
        return _Template(w, 0.6, (("counter", _solid(w, 0.6, 0.9)), ("sink", sink),
                                  ("stove", stove), ("cabinet", upper)))
    if name == "refrigerator":
        return _Template(0.7, 0.7, (("refrigerator", _solid(0.7, 0.7, u(1.7, 1.9))),))
    if name == "bed":
        w = u(1.4, 1.8)
        parts = [(0, 0.04, 0, w, 0.08, 1.0), (0, 1.08, 0, w, 2.0, 0.5)]
        return _Template(w, 2.08, (("bed", parts),))
    if name == "nightstand":
        return _Template(0.45, 0.4, (("nightstand", _solid(0.45, 0.4, 0.55)),))
    if name == "wardrobe":
        w = u(1.0, 1.6)
        return _Template(w, 0.6, (("wardrobe", _solid(w, 0.6, u(1.9, 2.2))),))
    if name == "desk_set":
        w = u(1.1, 1.4)
        chair = tuple((px, py, pz, sx, sy, sz) for px, py, pz, sx, sy, sz in _chair(0.45, True))
        return _Template(w, 0.95, (("desk", _table(w, 0.6, 0.75)), ("chair", chair)))
    if name == "toilet":
        parts = [(0, 0.45, 0, 0.4, 0.5, 0.4), (0, 0.1, 0, 0.45, 0.2, 0.8)]
        return _Template(0.45, 0.7, (("toilet", parts),))
    if name == "vanity":
        return _Template(0.7, 0.45, (("sink", _solid(0.7, 0.45, 0.85)),
                                     ("cabinet", _solid(0.6, 0.2, 0.6, z=1.4))))
    if name == "bathtub":
        return _Template(1.7, 0.75, (("bathtub", _solid(1.7, 0.75, 0.55)),))
    raise KeyError(name)


ROOM_FURNITURE: dict[str, tuple[str, ...]] = {
    "living_room": ("rug", "sofa", "tv_set", "coffee_table", "shelf", "armchair", "plant", "plant"),
    "dining_room": ("dining_set", "sideboard", "shelf", "plant"),
    "kitchen": ("counter_run", "refrigerator", "kitchen_set", "sideboard"),
    "bedroom": ("rug", "bed", "wardrobe", "nightstand", "nightstand", "desk_set", "plant"),
    "office": ("desk_set", "shelf", "shelf", "sideboard", "armchair", "plant"),
    "bathroom": ("bathtub", "toilet", "vanity"),
}


# ---------------------------------------------------------------- layout

@dataclass
class _Room:
    name: str
    x0: float
    y0: float
    x1: float
    y1: float
    spots: list
    doors: list  # (door index, approach point inside this room)

    def interior(self, margin=WALL_THICKNESS_M / 2):
        return self.x0 + margin, self.y0 + margin, self.x1 - margin, self.y1 - margin


@dataclass
class _Door:
    rooms: tuple[int, int]
    center: np.ndarray
    axis: int  # the wall it cuts runs along this axis (0: x, 1: y)


class _Builder:
    """Collects boxes (apartment coordinates, floor top at z = 0) and their instances."""

    def __init__(self) -> None:
        self.boxes: list[tuple[float, ...]] = []  # cx, cy, cz, sx, sy, sz, yaw, instance
        self.instance_class: list[int] = []

    def instance(self, class_name: str) -> int:
        self.instance_class.append(CLASS_ID[class_name])
        return len(self.instance_class) - 1

    def box(self, instance, x0, y0, z0, x1, y1, z1) -> None:
        self.boxes.append(((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2,
                           x1 - x0, y1 - y0, z1 - z0, 0.0, instance))


def _partition(rng, total, n, min_width):
    for _ in range(1000):
        w = rng.uniform(0.7, 1.3, n)
        w = w / w.sum() * total
        if w.min() >= min_width:
            return np.concatenate([[0.0], np.cumsum(w)])
    raise RuntimeError("cannot partition")  # pragma: no cover - widths are always satisfiable


def _layout(rng: np.random.Generator):
    """Rooms in two rows (public rooms in front, private behind) and the doors of a tree."""
    margin = DOOR_WIDTH_M / 2 + WALL_THICKNESS_M / 2 + 0.3
    for _ in range(1000):
        # ~120 m2 inside the walls: what one apartment's trajectory needs to observe the
        # paper's 1.2M voxels at 2 cm (about 10k of them per m2 of floor)
        front, back = rng.uniform(4.8, 5.6), rng.uniform(3.8, 4.4)
        width = rng.uniform(124.0, 130.0) / (front + back)
        n_front, n_back = int(rng.integers(2, 4)), 3
        xf = _partition(rng, width, n_front, 3.6)
        xb = _partition(rng, width, n_back, 2.6)
        front_names = ["living_room", "kitchen"] if n_front == 2 else [
            "living_room", "dining_room", "kitchen"]
        front_names = [front_names[i] for i in rng.permutation(n_front)]
        back_names = ["bedroom", str(rng.choice(["bedroom", "office"]))]
        bath = int(np.argmin(np.diff(xb)))
        back_names.insert(bath, "bathroom")
        rooms = [_Room(front_names[i], xf[i], 0.0, xf[i + 1], front, [], [])
                 for i in range(n_front)]
        rooms += [_Room(back_names[j], xb[j], front, xb[j + 1], front + back, [], [])
                  for j in range(n_back)]
        doors: list[_Door] = []
        for i in range(n_front - 1):
            y = rng.uniform(margin, front - margin)
            doors.append(_Door((i, i + 1), np.array([xf[i + 1], y]), 1))
        ok = True
        for j in range(n_back):
            overlaps = [min(xf[i + 1], xb[j + 1]) - max(xf[i], xb[j]) for i in range(n_front)]
            i = int(np.argmax(overlaps))
            lo, hi = max(xf[i], xb[j]) + margin, min(xf[i + 1], xb[j + 1]) - margin
            if hi <= lo:
                ok = False
                break
            doors.append(_Door((i, n_front + j), np.array([rng.uniform(lo, hi), front]), 0))
        if ok:
            return rooms, doors, width, front + back
    raise RuntimeError("no apartment layout with reachable rooms")  # pragma: no cover


def _structure(builder, rooms, doors, width, depth, height) -> None:
    """Floor and ceiling slabs per room, walls with door gaps and lintels."""
    t = WALL_THICKNESS_M / 2
    for room in rooms:
        # slabs reach the wall centre lines, and the outer faces of exterior walls
        x0 = room.x0 - t if room.x0 == 0 else room.x0
        y0 = room.y0 - t if room.y0 == 0 else room.y0
        x1 = room.x1 + t if math.isclose(room.x1, width) else room.x1
        y1 = room.y1 + t if math.isclose(room.y1, depth) else room.y1
        builder.box(builder.instance("floor"), x0, y0, -SLAB_THICKNESS_M, x1, y1, 0.0)
        builder.box(builder.instance("ceiling"), x0, y0, height, x1, y1,
                    height + SLAB_THICKNESS_M)

    def wall(axis, fixed, lo, hi):
        """A wall along `axis` at coordinate `fixed` of the other axis, cut by its doors."""
        cuts = sorted(d.center[axis] for d in doors
                      if d.axis == axis and math.isclose(d.center[1 - axis], fixed)
                      and lo < d.center[axis] < hi)
        instance = builder.instance("wall")
        # walls reach into the slabs, so no ray can slip out through a crack at a joint
        top = height + SLAB_THICKNESS_M / 2
        start = lo - t
        for c in cuts + [None]:
            end = hi + t if c is None else c - DOOR_WIDTH_M / 2
            spans = [(start, end, -SLAB_THICKNESS_M / 2)]
            if c is not None:
                spans.append((end, c + DOOR_WIDTH_M / 2, DOOR_HEIGHT_M))
            for a, b, z0 in spans:
                if axis == 0:
                    builder.box(instance, a, fixed - t, z0, b, fixed + t, top)
                else:
                    builder.box(instance, fixed - t, a, z0, fixed + t, b, top)
            if c is not None:
                start = c + DOOR_WIDTH_M / 2

    front = rooms[0].y1
    wall(0, 0.0, 0.0, width)
    wall(0, depth, 0.0, width)
    wall(1, 0.0, 0.0, depth)
    wall(1, width, 0.0, depth)
    wall(0, front, 0.0, width)
    for room in rooms:
        if room.x1 < width - 1e-9:
            wall(1, room.x1, room.y0, room.y1)


def _spots_and_approaches(rng, rooms, doors) -> None:
    """Door approach points, then the sweep spots: along the room's long axis, on the doors' side
    of its short axis, which leaves the far side free for big furniture (beds, dining sets)."""
    for k, door in enumerate(doors):
        for r in door.rooms:
            room = rooms[r]
            normal = np.zeros(2)
            centre = np.array([(room.x0 + room.x1) / 2, (room.y0 + room.y1) / 2])
            normal[1 - door.axis] = np.sign(centre[1 - door.axis] - door.center[1 - door.axis])
            room.doors.append((k, door.center + DOOR_APPROACH_M * normal))
    for room in rooms:
        x0, y0, x1, y1 = room.interior()
        long_axis = 0 if x1 - x0 >= y1 - y0 else 1
        short_axis = 1 - long_axis
        lo = np.array([x0, y0])
        size = np.array([x1 - x0, y1 - y0])
        door_side = np.mean([p[short_axis] for _, p in room.doors]) - (lo + size / 2)[short_axis]
        short = 0.38 if door_side < 0 else 0.62
        for f in (0.3, 0.7) if size[long_axis] >= 3.6 else (0.5,):
            p = lo + size * short
            p[long_axis] = lo[long_axis] + f * size[long_axis]
            room.spots.append(p + rng.uniform(-0.15, 0.15, 2))


def _segments(rooms, doors):
    """Every segment the camera may walk: spot to spot, door approach to spot, through doors."""
    segments = []
    for room in rooms:
        for i, a in enumerate(room.spots):
            for b in room.spots[i + 1:]:
                segments.append((a, b))
            for _, approach in room.doors:
                segments.append((approach, a))
    for k in range(len(doors)):
        ends = [approach for room in rooms for j, approach in room.doors if j == k]
        segments.append((ends[0], ends[1]))
    return segments


class _FloorGrid:
    """Occupancy of the floor at GRID_M, for placing furniture off walls, paths and each other."""

    def __init__(self, rooms, width, depth, segments) -> None:
        self.nx, self.ny = int(math.ceil(width / GRID_M)) + 1, int(math.ceil(depth / GRID_M)) + 1
        xs = (np.arange(self.nx) + 0.5) * GRID_M
        ys = (np.arange(self.ny) + 0.5) * GRID_M
        self.cx, self.cy = np.meshgrid(xs, ys, indexing="ij")
        self.blocked = np.ones((self.nx, self.ny), dtype=bool)
        for room in rooms:
            x0, y0, x1, y1 = room.interior()
            self.blocked &= ~((self.cx > x0) & (self.cx < x1) & (self.cy > y0) & (self.cy < y1))
        self.path = np.zeros_like(self.blocked)
        points = np.stack([self.cx, self.cy], axis=-1)
        for a, b in segments:
            ab = b - a
            s = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
            closest = a + s[..., None] * ab
            self.path |= np.linalg.norm(points - closest, axis=-1) < PATH_CLEARANCE_M

    def footprint(self, origin, yaw, w, d, margin=0.0):
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = self.cx - origin[0], self.cy - origin[1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        return (np.abs(lx) <= w / 2 + margin) & (ly >= -margin) & (ly <= d + margin)


def _place(rng, grid: _FloorGrid, room: _Room, template: _Template):
    """(origin, yaw) of a free spot for the template in the room, or None."""
    x0, y0, x1, y1 = room.interior()
    for _ in range(300):
        if template.against_wall:
            side = int(rng.integers(4))
            # inward normal and the wall face point at the start of that side
            start, normal, length = [
                (np.array([x0, y0]), np.array([0.0, 1.0]), x1 - x0),
                (np.array([x1, y1]), np.array([0.0, -1.0]), x1 - x0),
                (np.array([x0, y1]), np.array([1.0, 0.0]), y1 - y0),
                (np.array([x1, y0]), np.array([-1.0, 0.0]), y1 - y0),
            ][side]
            if length < template.width + 0.1:
                continue
            tangent = np.array([normal[1], -normal[0]])  # `start` is where the tangent begins
            along = rng.uniform(template.width / 2 + 0.05, length - template.width / 2 - 0.05)
            origin = start + along * tangent + 0.02 * normal
            yaw = math.atan2(tangent[1], tangent[0])
        else:
            origin = rng.uniform([x0, y0], [x1, y1])
            yaw = int(rng.integers(4)) * math.pi / 2 + rng.uniform(-0.3, 0.3)
        cells = grid.footprint(origin, yaw, template.width, template.depth)
        if not cells.any() or np.any(grid.blocked & cells):
            continue
        if template.blocks_floor:
            if np.any(grid.path & cells):
                continue
            grid.blocked |= grid.footprint(origin, yaw, template.width, template.depth, 0.08)
        return origin, yaw
    return None


def _furnish(rng, builder, rooms, grid) -> None:
    for room in rooms:
        for name in ROOM_FURNITURE[room.name]:
            template = _template(name, rng)
            placed = _place(rng, grid, room, template)
            if placed is None:
                continue
            origin, yaw = placed
            c, s = math.cos(yaw), math.sin(yaw)
            for class_name, parts in template.instances:
                instance = builder.instance(class_name)
                for x, y, z, sx, sy, sz in parts:
                    builder.boxes.append((origin[0] + c * x - s * y, origin[1] + s * x + c * y,
                                          z + sz / 2, sx, sy, sz, yaw, instance))


# ---------------------------------------------------------------- trajectory

def _wrap(angle):
    return (angle + math.pi) % (2 * math.pi) - math.pi


class _Walker:
    """Discrete robot motion: turns of at most 30 deg and steps of at most 0.25 m, a frame each."""

    def __init__(self, position, yaw) -> None:
        self.position = np.asarray(position, dtype=np.float64)
        self.yaw = yaw
        self.poses: list[tuple[float, float, float, float]] = []
        self.post()

    def post(self, pitch=0.0):
        self.poses.append((self.position[0], self.position[1], self.yaw, pitch))

    def turn_to(self, yaw):
        delta = _wrap(yaw - self.yaw)
        n = int(math.ceil(abs(delta) / TURN_RAD - 1e-9))
        for _ in range(n):
            self.yaw = _wrap(self.yaw + delta / n)
            self.post()

    def walk_to(self, target):
        target = np.asarray(target, dtype=np.float64)
        offset = target - self.position
        distance = float(np.linalg.norm(offset))
        if distance < 1e-6:
            return
        self.turn_to(math.atan2(offset[1], offset[0]))
        n = int(math.ceil(distance / STEP_M - 1e-9))
        start = self.position
        for k in range(1, n + 1):
            self.position = start + offset * (k / n)
            self.post()

    def sweep(self, pitch):
        for _ in range(SWEEP_TURNS):
            self.yaw = _wrap(self.yaw + TURN_RAD)
            self.post(pitch)


def _trajectory(rng, rooms, doors) -> np.ndarray:
    """(K, 4) rows (x, y, yaw, pitch) in apartment coordinates: a DFS tour of the door tree."""
    neighbours: dict[int, list[tuple[int, int]]] = {i: [] for i in range(len(rooms))}
    for k, door in enumerate(doors):
        a, b = door.rooms
        neighbours[a].append((b, k))
        neighbours[b].append((a, k))
    order, parent = [], {0: None}
    stack = [0]
    while stack:
        r = stack.pop()
        order.append(r)
        for n, k in sorted(neighbours[r], reverse=True):
            if n not in parent:
                parent[n] = (r, k)
                stack.append(n)

    def approach(room, door):
        return next(p for k, p in rooms[room].doors if k == door)

    def nearest_spot(room, point):
        spots = rooms[room].spots
        return spots[int(np.argmin([np.linalg.norm(s - point) for s in spots]))]

    def path_rooms(a, b):
        """Rooms and doors from a to b along the tree: [(room, door to the next room)...]."""
        up_a, up_b = [a], [b]
        while parent[up_a[-1]] is not None:
            up_a.append(parent[up_a[-1]][0])
        while parent[up_b[-1]] is not None:
            up_b.append(parent[up_b[-1]][0])
        common = next(r for r in up_a if r in up_b)
        down = up_b[: up_b.index(common)][::-1]
        seq = up_a[: up_a.index(common)] + [common] + down
        return [(seq[i], _door_between(doors, seq[i], seq[i + 1])) for i in range(len(seq) - 1)]

    first = rooms[order[0]]
    walker = _Walker(first.spots[0], rng.uniform(-math.pi, math.pi))
    for i, r in enumerate(order):
        spots = rooms[r].spots
        if i > 0:
            spots = sorted(spots, key=lambda s: np.linalg.norm(s - walker.position))
        for j, spot in enumerate(spots):
            walker.walk_to(spot)
            pitch = 0.0 if j == 0 else float(rng.choice([0.0, PITCH_RAD, -PITCH_RAD]))
            walker.sweep(pitch)
        if i + 1 == len(order):
            break
        steps = path_rooms(r, order[i + 1])
        for s, (room, door) in enumerate(steps):
            if s > 0:  # passing through an intermediate room: go by its nearest spot
                walker.walk_to(nearest_spot(room, walker.position))
            walker.walk_to(approach(room, door))
            other = doors[door].rooms[0] if doors[door].rooms[1] == room else doors[door].rooms[1]
            walker.walk_to(approach(other, door))
    return np.array(walker.poses, dtype=np.float64)


def _door_between(doors, a, b) -> int:
    return next(k for k, d in enumerate(doors) if set(d.rooms) == {a, b})


def camera_pose(x, y, z, yaw_rad, pitch_rad) -> np.ndarray:
    """OpenCV `T_W_S` of a camera at (x, y, z) heading `yaw_rad`, pitched up by `pitch_rad`."""
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    forward = np.array([cp * cy, cp * sy, sp])
    right = np.array([sy, -cy, 0.0])
    down = np.cross(forward, right)
    T_W_S = np.eye(4)
    T_W_S[:3, 0], T_W_S[:3, 1], T_W_S[:3, 2] = right, down, forward
    T_W_S[:3, 3] = (x, y, z)
    return T_W_S


# ---------------------------------------------------------------- public API

@dataclass(frozen=True, eq=False)
class BenchScene:
    """`copies` furnished apartments, their ray caster and their camera trajectories."""

    caster: RayCaster
    instance_class: np.ndarray  # (I,) int32: class id (index into BENCH_CLASSES) per instance
    instance_copy: np.ndarray  # (I,) int32: the apartment each instance belongs to
    box_instance: np.ndarray  # (B,) int32: instance of each box
    boxes_W: np.ndarray  # (B, 7) float64: cx, cy, cz, sx, sy, sz, yaw (world)
    trajectories: tuple[np.ndarray, ...]  # per copy, (K, 4): x, y, yaw, pitch in apartment coords
    origins_W: np.ndarray  # (copies, 3): world position of each apartment's origin (floor top)
    room_names: tuple[str, ...]
    floor_area_m2: float  # of one apartment, inside the walls
    seed: int

    @property
    def copies(self) -> int:
        return len(self.trajectories)

    @property
    def frames_per_pass(self) -> int:
        return sum(len(t) for t in self.trajectories)

    def poses(self, copy: int, pass_index: int = 0) -> np.ndarray:
        """(K, 4, 4) `T_W_S` of apartment `copy`'s trajectory on pass `pass_index` (0: as built)."""
        rows = self.trajectories[copy].copy()
        if pass_index > 0:
            shift = np.random.default_rng([self.seed, 1, pass_index, copy])
            rows[:, :2] += shift.uniform(-SHIFT_M, SHIFT_M, 2)
            rows[:, 2] += shift.uniform(-SHIFT_YAW_RAD, SHIFT_YAW_RAD)
        origin = self.origins_W[copy]
        return np.array([
            camera_pose(origin[0] + x, origin[1] + y, origin[2] + CAMERA_HEIGHT_M, yaw, pitch)
            for x, y, yaw, pitch in rows
        ])


def bench_scene(copies: int = 1, seed: int = 0) -> BenchScene:
    """`copies` identical seeded apartments, `COPY_OFFSET_M` apart in x, ready to render."""
    if isinstance(copies, bool) or not isinstance(copies, (int, np.integer)) or copies < 1:
        raise ValueError(f"copies must be an integer >= 1, got {copies!r}")
    rng = np.random.default_rng([seed, 0])
    height = rng.uniform(2.6, 2.8)
    rooms, doors, width, depth = _layout(rng)
    _spots_and_approaches(rng, rooms, doors)
    builder = _Builder()
    _structure(builder, rooms, doors, width, depth, height)
    grid = _FloorGrid(rooms, width, depth, _segments(rooms, doors))
    _furnish(rng, builder, rooms, grid)
    trajectory = _trajectory(rng, rooms, doors)

    boxes = np.array(builder.boxes, dtype=np.float64)
    n_instances = len(builder.instance_class)
    origins_W = np.array([APARTMENT_ORIGIN_W + [COPY_OFFSET_M * c, 0.0, 0.0]
                          for c in range(copies)])
    boxes_W = np.concatenate([boxes[:, :7] + np.r_[o, 0, 0, 0, 0] for o in origins_W])
    box_instance = np.concatenate([boxes[:, 7].astype(np.int32) + c * n_instances
                                   for c in range(copies)])
    triangles, box_of_triangle = boxes_to_triangles(boxes_W[:, :3], boxes_W[:, 3:6], boxes_W[:, 6])
    caster = RayCaster(triangles, box_instance[box_of_triangle])
    floor_area = sum((r.x1 - r.x0 - WALL_THICKNESS_M) * (r.y1 - r.y0 - WALL_THICKNESS_M)
                     for r in rooms)
    return BenchScene(
        caster=caster,
        instance_class=np.tile(np.array(builder.instance_class, dtype=np.int32), copies),
        instance_copy=np.repeat(np.arange(copies, dtype=np.int32), n_instances),
        box_instance=box_instance,
        boxes_W=boxes_W,
        trajectories=tuple(trajectory for _ in range(copies)),
        origins_W=origins_W,
        room_names=tuple(r.name for r in rooms),
        floor_area_m2=float(floor_area),
        seed=seed,
    )


def _confusion_table() -> np.ndarray:
    """(classes, 6) confusable class ids; 6 = lcm(1, 2, 3), so a random column is fair."""
    table = np.empty((len(BENCH_CLASSES), 6), dtype=np.int32)
    for name, others in CONFUSABLE.items():
        table[CLASS_ID[name]] = [CLASS_ID[others[k % len(others)]] for k in range(6)]
    return table


_CONFUSION_TABLE = _confusion_table()


def noisy_segmentation(scene: BenchScene, depth_m: np.ndarray, instance_ids: np.ndarray,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A segmentation model's view of a render: `(depth_m, labels uint16, confidences float32)`.

    Per instance a smooth confidence (lower far away) plus per-pixel noise, in CONFIDENCE_RANGE;
    ~10% of an instance's pixels (16x16 px patches) take a confusable class at lower confidence;
    ~5% of hit pixels are UNLABELED; pixels with no hit or out of range get depth 0, UNLABELED
    and confidence 0.
    """
    height, width = depth_m.shape
    lo, hi = CONFIDENCE_RANGE
    hit = (instance_ids >= 0) & (depth_m >= MIN_RANGE_M) & (depth_m <= MAX_RANGE_M)
    safe_ids = np.where(hit, instance_ids, 0)
    n_instances = len(scene.instance_class)
    base = rng.uniform(0.65, 0.9, n_instances).astype(np.float32)
    wrong = _CONFUSION_TABLE[scene.instance_class, rng.integers(0, 6, n_instances)]
    confidences = base[safe_ids] - np.float32(0.15 / MAX_RANGE_M) * depth_m
    confidences += np.float32(0.04) * rng.standard_normal((height, width), dtype=np.float32)
    cells = rng.random((-(-height // CONFUSION_CELL_PX), -(-width // CONFUSION_CELL_PX)),
                       dtype=np.float32) < CONFUSED_FRACTION
    confused = np.repeat(np.repeat(cells, CONFUSION_CELL_PX, 0), CONFUSION_CELL_PX, 1)
    confused = confused[:height, :width]
    labels = np.where(confused, wrong[safe_ids], scene.instance_class[safe_ids])
    confidences = np.where(confused, confidences - np.float32(0.25), confidences)
    np.clip(confidences, lo, hi, out=confidences)
    unlabeled = ~hit | (rng.random((height, width), dtype=np.float32) < UNLABELED_FRACTION)
    labels = np.where(unlabeled, UNLABELED, labels).astype(np.uint16)
    confidences = np.where(unlabeled, np.float32(0.0), confidences).astype(np.float32)
    depth_m = np.where(hit, depth_m, np.float32(0.0)).astype(np.float32)
    return depth_m, labels, confidences


def frame_stream(
    scene: BenchScene, intrinsics: Intrinsics
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Endless `(depth_m float32, labels uint16, confidences float32, T_W_S float64)` frames.

    Apartment 0's trajectory, then apartment 1's, ...; then the same again with each trajectory
    shifted by up to 0.1 m and 15 deg per pass. Frame n's noise comes from
    `default_rng([seed, 2, n])`, so a stream is reproducible.
    """
    frame = 0
    pass_index = 0
    while True:
        for copy in range(scene.copies):
            for T_W_S in scene.poses(copy, pass_index):
                depth_m, instance_ids = scene.caster.render(intrinsics, T_W_S, MAX_RANGE_M)
                rng = np.random.default_rng([scene.seed, 2, frame])
                depth_m, labels, confidences = noisy_segmentation(scene, depth_m, instance_ids, rng)
                yield depth_m, labels, confidences, T_W_S
                frame += 1
        pass_index += 1

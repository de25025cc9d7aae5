"""Procedural houses, seeded and deterministic (the same seed, the same house): apartments
(`generate_house`) and large homes at HM3D's scale (`generate_large_home`, `seed:N:large`).

An apartment's footprint is split (binary space partition) into 3-10 rectangular rooms of at least
2.4 m a side; rooms get types by size (the largest is the living room, the smallest a bathroom,
...); doors join rooms that share at least 1.2 m of wall, along a random spanning tree (so every
room is reachable) plus a few extra doors; furniture is placed by per-room-type priors, against
walls or free-standing, with 0.3 m of clearance and door areas kept free. Some rooms hold several
instances of a goal class (chairs at tables), and some houses lack some goal classes.

A large home (150-300 m², 12-20 rooms) is laid out around a corridor instead (its docstring says
how); it is furnished by the same priors, so common classes come in several instances (a bed per
bedroom, a toilet per bathroom, chairs in the kitchen, dining room and office).

An HM3D-like home (`generate_hm3d_home`, `seed:N:hm3d`) is the same large home furnished as HM3D's
scanned homes are (`HM3D_FURNISHING`): clutter on the floor, goal instances of HM3D's spread of
sizes (small potted plants, single beds, small monitors), tall furniture (wardrobes, free-standing
shelves) and some goals placed where their room's doors do not see them."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tcsm.agent.sim.scene import (
    FIRST_OBJECT_ID,
    GOAL_CATEGORIES,
    TALL_M,
    Box,
    Door,
    Room,
    Scene,
    SceneObject,
    Wall,
)

MIN_SIDE_M = 2.4
DOOR_WIDTH_M = 0.9
CLEARANCE_M = 0.3

# Per room type: (category, (width, depth, height) m, placement, count (min, max), probability).
# "wall": back against a wall; "free": anywhere; "around-table": chairs at the last table;
# "on:<category>": on top of the last object of that category in the room.
FURNITURE = {
    "living_room": [
        ("sofa", (2.0, 0.9, 0.85), "wall", (1, 1), 0.95),
        ("cabinet", (1.4, 0.45, 0.5), "wall", (1, 1), 0.8),
        ("tv_monitor", (1.1, 0.1, 0.65), "on:cabinet", (1, 1), 0.85),
        ("table", (1.0, 0.6, 0.45), "free", (1, 1), 0.8),
        ("armchair", (0.8, 0.8, 0.9), "free", (0, 2), 0.6),
        ("plant", (0.4, 0.4, 1.0), "wall", (0, 2), 0.7),
        ("shelf", (1.0, 0.35, 1.8), "wall", (0, 1), 0.5),
        ("lamp", (0.35, 0.35, 1.5), "wall", (0, 1), 0.5),
        ("picture", (0.8, 0.04, 0.6), "wall", (0, 1), 0.4),
    ],
    "kitchen": [
        ("counter", (2.0, 0.6, 0.9), "wall", (1, 1), 1.0),
        ("refrigerator", (0.7, 0.7, 1.8), "wall", (1, 1), 0.95),
        ("stove", (0.6, 0.6, 0.9), "wall", (1, 1), 0.8),
        ("sink", (0.6, 0.5, 0.9), "wall", (1, 1), 0.9),
        ("table", (1.2, 0.8, 0.75), "free", (0, 1), 0.6),
        ("chair", (0.45, 0.45, 0.9), "around-table", (2, 4), 1.0),
        ("bin", (0.35, 0.35, 0.6), "wall", (0, 1), 0.7),
    ],
    "dining_room": [
        ("table", (1.6, 0.9, 0.75), "free", (1, 1), 1.0),
        ("chair", (0.45, 0.45, 0.9), "around-table", (4, 6), 1.0),
        ("cabinet", (1.2, 0.45, 0.9), "wall", (0, 1), 0.7),
        ("plant", (0.4, 0.4, 1.0), "wall", (0, 1), 0.6),
    ],
    "bedroom": [
        ("bed", (1.6, 2.0, 0.6), "wall", (1, 1), 1.0),
        ("nightstand", (0.45, 0.4, 0.55), "wall", (1, 2), 0.8),
        ("dresser", (1.2, 0.5, 0.9), "wall", (0, 1), 0.7),
        ("tv_monitor", (1.0, 0.1, 0.6), "wall", (0, 1), 0.3),
        ("desk", (1.2, 0.6, 0.75), "wall", (0, 1), 0.3),
        ("chair", (0.45, 0.45, 0.9), "free", (0, 1), 0.4),
        ("plant", (0.4, 0.4, 1.0), "wall", (0, 1), 0.3),
        ("lamp", (0.35, 0.35, 1.5), "wall", (0, 1), 0.4),
    ],
    "bathroom": [
        ("toilet", (0.4, 0.65, 0.75), "wall", (1, 1), 1.0),
        ("sink", (0.6, 0.45, 0.85), "wall", (1, 1), 0.95),
        ("bathtub", (1.6, 0.75, 0.55), "wall", (0, 1), 0.5),
        ("shower", (0.9, 0.9, 2.0), "wall", (0, 1), 0.4),
        ("cabinet", (0.6, 0.35, 0.8), "wall", (0, 1), 0.4),
        ("bin", (0.3, 0.3, 0.4), "wall", (0, 1), 0.5),
    ],
    "office": [
        ("desk", (1.4, 0.7, 0.75), "wall", (1, 1), 1.0),
        ("chair", (0.5, 0.5, 1.0), "free", (1, 2), 0.9),
        ("tv_monitor", (0.6, 0.2, 0.4), "on:desk", (0, 1), 0.8),
        ("shelf", (0.9, 0.35, 1.8), "wall", (0, 2), 0.7),
        ("plant", (0.4, 0.4, 1.0), "wall", (0, 1), 0.5),
        ("cabinet", (0.8, 0.45, 0.8), "wall", (0, 1), 0.4),
    ],
    "hallway": [
        ("shelf", (0.8, 0.3, 1.0), "wall", (0, 1), 0.4),
        ("plant", (0.4, 0.4, 1.0), "wall", (0, 1), 0.4),
    ],
}


@dataclass(frozen=True)
class Furnishing:
    """How rooms are furnished beyond FURNITURE's priors (the default: exactly by them)."""

    # Per room type, rows of FURNITURE's form placed before its own rows (tall furniture, so that
    # the goals after them can hide behind it) and after them (plants on the tables).
    first: dict = field(default_factory=dict)
    last: dict = field(default_factory=dict)
    # Floor clutter: (category, (w, d, h) m) kinds, and the mean count per m² of room by type.
    clutter: tuple = ()
    clutter_per_m2: dict = field(default_factory=dict)
    # Per goal category, the (footprint, height) scale ranges each instance's size is drawn from.
    sizes: dict = field(default_factory=dict)
    # The share of goal instances (on the floor or against a wall) placed where no door of their
    # room sees them (behind tall furniture), when such a spot is found.
    hidden_share: float = 0.0


# HM3D's homes against our large homes' priors (issue 33, docs/RESULTS.md "The HM3D regime"):
# scanned homes are lived in. Their floors carry boxes, baskets, bags and stools; HM3D's goal
# instances come in a wide spread of sizes (the "plant" class is mostly small pots, beds include
# singles, tv_monitor includes desk monitors); bedrooms have wardrobes and living rooms shelving
# that stand taller than the camera; and a goal is often out of sight from its room's door.
HM3D_FURNISHING = Furnishing(
    first={
        "bedroom": [("wardrobe", (1.0, 0.6, 2.0), "wall", (1, 1), 0.7)],
        "living_room": [("shelf", (1.2, 0.4, 1.8), "free", (0, 1), 0.5)],
        "office": [("shelf", (1.0, 0.4, 1.8), "free", (0, 1), 0.4)],
        "dining_room": [("cabinet", (1.0, 0.5, 1.9), "wall", (0, 1), 0.5)],
    },
    last={
        "living_room": [("plant", (0.3, 0.3, 0.35), "on:table", (0, 1), 0.4)],
        "kitchen": [("plant", (0.25, 0.25, 0.3), "on:table", (0, 1), 0.3)],
        "dining_room": [("plant", (0.3, 0.3, 0.35), "on:table", (0, 1), 0.4)],
        "office": [("plant", (0.25, 0.25, 0.3), "on:desk", (0, 1), 0.3)],
    },
    clutter=(
        ("box", (0.45, 0.35, 0.35)),
        ("box", (0.6, 0.4, 0.5)),
        ("basket", (0.4, 0.4, 0.35)),
        ("bag", (0.4, 0.25, 0.45)),
        ("stool", (0.35, 0.35, 0.45)),
    ),
    clutter_per_m2={
        "living_room": 0.2,
        "bedroom": 0.25,
        "office": 0.25,
        "kitchen": 0.12,
        "dining_room": 0.12,
        "bathroom": 0.08,
        "hallway": 0.08,
    },
    sizes={
        "plant": ((0.6, 1.3), (0.35, 1.2)),
        "tv_monitor": ((0.55, 1.3), (0.55, 1.3)),
        "bed": ((0.6, 1.1), (0.9, 1.2)),
        "sofa": ((0.75, 1.25), (0.9, 1.1)),
        "chair": ((0.9, 1.15), (0.9, 1.1)),
    },
    hidden_share=0.4,
)
TYPE_ORDER = (
    "living_room",
    "kitchen",
    "bedroom",
    "bathroom",
    "bedroom",
    "dining_room",
    "office",
    "bathroom",
    "bedroom",
    "hallway",
)


def generate_house(seed: int, n_rooms: int | None = None) -> Scene:
    """A furnished apartment of 3-10 rooms (random unless `n_rooms` is given)."""
    rng = np.random.default_rng([2026, seed])
    n = int(rng.integers(3, 11)) if n_rooms is None else int(n_rooms)
    if not 3 <= n <= 10:
        raise ValueError(f"an apartment has 3 to 10 rooms, got {n}")
    rects = _partition(rng, n)
    n = len(rects)  # the partition stops early when no room is big enough to split
    order = sorted(range(n), key=lambda k: -_area(rects[k]))
    types = [""] * n
    for rank, k in enumerate(order):
        types[k] = TYPE_ORDER[rank]
    # The smallest room is a bathroom whatever the order gave it.
    smallest = order[-1]
    if "bathroom" not in types:
        types[smallest] = "bathroom"
    rooms = [Room(f"room-{k}", types[k], _polygon(rects[k])) for k in range(n)]
    walls = _walls(rects)
    doors = _doors(rng, rects, rooms, walls)
    objects = _furnish(rng, rects, rooms, doors)
    return Scene(name=f"apartment-{seed}", rooms=rooms, walls=walls, doors=doors, objects=objects)


def generate_large_home(seed: int, furnishing: Furnishing | None = None) -> Scene:
    """A furnished home at HM3D's scale: 150-300 m², 12-20 rooms, a corridor, rooms reached only
    through other rooms.

    A living wing spans the west end (its north part sometimes a kitchen reached only through
    the living room); east of it a corridor runs to the east wall with a strip of rooms either
    side, each room's door on the corridor; deep strip rooms are split into a front room and a
    back room reached only through it (a bedroom's en-suite bathroom, a dining room's kitchen).
    A few extra doors join neighbours. Seeded and deterministic, as `generate_house`; the same
    seed gives the same plan whatever the `furnishing`."""
    rng = np.random.default_rng([2027, seed])
    for _attempt in range(200):
        plan = _large_plan(rng)
        if plan is not None:
            break
    else:  # pragma: no cover - the draws above succeed within a few attempts for every seed tried
        raise ValueError(f"no large home of 12-20 rooms came out of seed {seed}")
    rects, types, pairs = plan
    rooms = [Room(f"room-{k}", types[k], _polygon(rects[k])) for k in range(len(rects))]
    walls = _walls(rects)
    doors = _place_doors(rng, rects, rooms, walls, pairs)
    if furnishing is None:
        return Scene(
            name=f"home-{seed}",
            rooms=rooms,
            walls=walls,
            doors=doors,
            objects=_furnish(rng, rects, rooms, doors),
        )
    objects = _furnish(np.random.default_rng([2028, seed]), rects, rooms, doors, furnishing)
    return Scene(name=f"hm3d-home-{seed}", rooms=rooms, walls=walls, doors=doors, objects=objects)


def generate_hm3d_home(seed: int) -> Scene:
    """The large home of `seed` furnished as HM3D's homes are (HM3D_FURNISHING): the same plan
    as `generate_large_home(seed)`, other furniture."""
    return generate_large_home(seed, HM3D_FURNISHING)


LARGE_AREA_M2 = (150.0, 300.0)
LARGE_ROOMS = (12, 20)
CORRIDOR_WIDTH_M = 1.4
# Strip rooms' widths along the corridor, and the depth a room needs to hold a back room.
STRIP_ROOM_M = (2.6, 4.4)
BACK_ROOM_MIN_DEPTH_M = 2 * MIN_SIDE_M + 0.1
# The types a room behind a front room of each type may have (none: no back room).
BACK_ROOM = {
    "bedroom": ("bathroom", "office", "bathroom"),
    "dining_room": ("kitchen",),
    "office": ("bedroom",),
    "kitchen": ("dining_room",),
    "bathroom": (),
}


def _large_plan(rng):
    """One draw of a large home's rooms: (rects, types, door pairs), or None when the draw misses
    LARGE_AREA_M2 or LARGE_ROOMS."""

    def tenth(v):
        return round(v * 10) / 10

    depth = tenth(rng.uniform(10.0, 13.5))
    width = tenth(rng.uniform(15.0, 24.0))
    if not LARGE_AREA_M2[0] <= width * depth <= LARGE_AREA_M2[1]:
        return None
    living_w = tenth(rng.uniform(4.6, 6.2))
    south = tenth(rng.uniform(0.4, 0.6) * (depth - CORRIDOR_WIDTH_M))
    corridor = (living_w, south, width, south + CORRIDOR_WIDTH_M)
    rects = []
    types = []
    pairs = []

    def add(rect, kind):
        rects.append(tuple(float(v) for v in rect))
        types.append(kind)
        return len(rects) - 1

    # The living wing: the living room, and behind it (north) sometimes a kitchen only it reaches.
    # The living room keeps the corridor's end on its east wall.
    lowest_cut = max(6.5, corridor[3] + 1.0)
    kitchen_in_wing = depth - lowest_cut >= MIN_SIDE_M and rng.random() < 0.5
    if kitchen_in_wing:
        cut = tenth(rng.uniform(lowest_cut, depth - MIN_SIDE_M))
        living = add((0.0, 0.0, living_w, cut), "living_room")
        pairs.append((living, add((0.0, cut, living_w, depth), "kitchen")))
    else:
        living = add((0.0, 0.0, living_w, depth), "living_room")
    hall = add(corridor, "hallway")
    pairs.append((living, hall))
    # The strips: front rooms on the corridor, some with a back room.
    fronts = []  # (index, strip side, strip depth)
    for y0, y1, side in ((0.0, south, "south"), (south + CORRIDOR_WIDTH_M, depth, "north")):
        x = living_w
        while width - x > 0.01:
            left = width - x
            if left <= 2 * STRIP_ROOM_M[0]:
                w = left
            else:
                w = (
                    round(
                        rng.uniform(STRIP_ROOM_M[0], min(STRIP_ROOM_M[1], left - STRIP_ROOM_M[0]))
                        * 20
                    )
                    / 20
                )
            fronts.append((add((x, y0, x + w, y1), ""), side))
            x += w
    # Types by size: the largest front room is the dining room (the kitchen, when the wing has
    # none), the two smallest are bathrooms, one an office, the rest bedrooms.
    by_area = sorted((k for k, _ in fronts), key=lambda k: -_area(rects[k]))
    for rank, k in enumerate(by_area):
        if rank == 0:
            types[k] = "dining_room" if kitchen_in_wing else "kitchen"
        elif rank >= len(by_area) - 2:
            types[k] = "bathroom"
        elif rank == 2:
            types[k] = "office"
        else:
            types[k] = "bedroom"
    for k, side in fronts:
        pairs.append((hall, k))
        x0, y0, x1, y1 = rects[k]
        choices = BACK_ROOM[types[k]]
        if not choices or y1 - y0 < BACK_ROOM_MIN_DEPTH_M or rng.random() < 0.2:
            continue
        behind = choices[int(rng.integers(len(choices)))]
        if behind in ("kitchen", "dining_room") and behind in types:  # one kitchen, one dining room
            continue
        front_depth = tenth(rng.uniform(MIN_SIDE_M, (y1 - y0) - MIN_SIDE_M))
        if side == "south":  # the corridor is north of the strip: the back room is to the south
            rects[k] = (x0, y1 - front_depth, x1, y1)
            back = (x0, y0, x1, y1 - front_depth)
        else:
            rects[k] = (x0, y0, x1, y0 + front_depth)
            back = (x0, y0 + front_depth, x1, y1)
        pairs.append((k, add(back, behind)))
    # A few extra doors between neighbours that share enough wall, for loops.
    linked = {frozenset(p) for p in pairs}
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            if (
                frozenset((i, j)) in linked
                or hall in (i, j)
                or not _shared_edge(rects[i], rects[j])
            ):
                continue
            if rng.random() < 0.12:
                pairs.append((i, j))
    if not LARGE_ROOMS[0] <= len(rects) <= LARGE_ROOMS[1] or "bedroom" not in types:
        return None
    return rects, types, pairs


# The procedural houses a `seed:N:KIND` scene spec names (`tcsm.agent.sim.scene_spec`), by kind.
HOUSE_KINDS = {
    "apartment": generate_house,
    "large": generate_large_home,
    "hm3d": generate_hm3d_home,
}


def _area(rect) -> float:
    return (rect[2] - rect[0]) * (rect[3] - rect[1])


def _polygon(rect) -> np.ndarray:
    x0, y0, x1, y1 = rect
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def _partition(rng, n: int) -> list[tuple]:
    area = n * rng.uniform(11.0, 16.0)
    aspect = rng.uniform(1.0, 1.6)
    width = round(math.sqrt(area * aspect) * 10) / 10
    height = round(area / width * 10) / 10
    rects = [(0.0, 0.0, width, height)]
    while len(rects) < n:
        rects.sort(key=_area)
        x0, y0, x1, y1 = rects.pop()
        w, h = x1 - x0, y1 - y0
        vertical = w >= h
        side = w if vertical else h
        if side < 2 * MIN_SIDE_M:  # cannot split the biggest room any more: stop with what we have
            rects.append((x0, y0, x1, y1))
            break
        cut = (
            round(
                rng.uniform(max(MIN_SIDE_M, 0.35 * side), min(side - MIN_SIDE_M, 0.65 * side)) * 20
            )
            / 20
        )
        if vertical:
            rects += [(x0, y0, x0 + cut, y1), (x0 + cut, y0, x1, y1)]
        else:
            rects += [(x0, y0, x1, y0 + cut), (x0, y0 + cut, x1, y1)]
    return sorted(rects)


def _walls(rects) -> list[Wall]:
    """Every room edge, merged where rooms share a line, as straight walls."""
    lines: dict[tuple, list[tuple[float, float]]] = {}
    for x0, y0, x1, y1 in rects:
        lines.setdefault(("h", round(y0, 3)), []).append((x0, x1))
        lines.setdefault(("h", round(y1, 3)), []).append((x0, x1))
        lines.setdefault(("v", round(x0, 3)), []).append((y0, y1))
        lines.setdefault(("v", round(x1, 3)), []).append((y0, y1))
    walls = []
    for (kind, c), intervals in sorted(lines.items()):
        intervals.sort()
        merged = [list(intervals[0])]
        for a, b in intervals[1:]:
            if a <= merged[-1][1] + 1e-9:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        for a, b in merged:
            start, end = ((a, c), (b, c)) if kind == "h" else ((c, a), (c, b))
            walls.append(Wall(np.array(start, float), np.array(end, float)))
    return walls


def _shared_edge(r, s):
    """The shared wall segment of two rooms (line kind, coordinate, from, to) or None."""
    for kind in ("v", "h"):
        if kind == "v":
            for c in (r[0], r[2]):
                if math.isclose(c, s[0]) or math.isclose(c, s[2]):
                    a, b = max(r[1], s[1]), min(r[3], s[3])
                    if b - a >= DOOR_WIDTH_M + 0.3:
                        return kind, c, a, b
        else:
            for c in (r[1], r[3]):
                if math.isclose(c, s[1]) or math.isclose(c, s[3]):
                    a, b = max(r[0], s[0]), min(r[2], s[2])
                    if b - a >= DOOR_WIDTH_M + 0.3:
                        return kind, c, a, b
    return None


def _doors(rng, rects, rooms, walls) -> list[Door]:
    """Doors along a random spanning tree of the rooms that share enough wall, plus a few more."""
    n = len(rects)
    edges = [(i, j) for i in range(n) for j in range(i + 1, n) if _shared_edge(rects[i], rects[j])]
    rng.shuffle(edges)
    parent = list(range(n))

    def root(k):
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    chosen = []
    for i, j in edges:
        if root(i) != root(j):
            parent[root(i)] = root(j)
            chosen.append((i, j))
        elif rng.random() < 0.2:
            chosen.append((i, j))
    return _place_doors(rng, rects, rooms, walls, chosen)


def _place_doors(rng, rects, rooms, walls, pairs) -> list[Door]:
    """A door in the shared wall of each pair of rooms (indices into `rects`), the wall opened."""
    doors = []
    for i, j in pairs:
        kind, c, a, b = _shared_edge(rects[i], rects[j])
        position = rng.uniform(a + DOOR_WIDTH_M / 2 + 0.15, b - DOOR_WIDTH_M / 2 - 0.15)
        center = np.array((c, position) if kind == "v" else (position, c))
        doors.append(Door(center, DOOR_WIDTH_M, (rooms[i].id, rooms[j].id)))
        for wall in walls:
            along = wall.end - wall.start
            length = wall.length_m
            offset = float(np.dot(center - wall.start, along / length))
            distance = np.linalg.norm(wall.start + along / length * offset - center)
            if distance < 1e-6 and 0 <= offset <= length:
                wall.openings.append((offset - DOOR_WIDTH_M / 2, offset + DOOR_WIDTH_M / 2))
    return doors


def _furnish(rng, rects, rooms, doors, furnishing: Furnishing = Furnishing()) -> list[SceneObject]:
    objects: list[SceneObject] = []
    next_id = FIRST_OBJECT_ID
    for rect, room in zip(rects, rooms, strict=True):
        room_doors = [d for d in doors if room.id in d.rooms]
        taken: list[np.ndarray] = [_door_zone(d) for d in room_doors]
        placed: list[np.ndarray] = []  # footprints on the floor, for the connectivity check
        # footprints of furniture taller than the camera, for hiding goals
        tall: list[np.ndarray] = []
        eyes = [inside_door(d, rect) for d in room_doors]
        last_of: dict[str, SceneObject] = {}
        rows = (
            list(furnishing.first.get(room.type, ()))
            + FURNITURE[room.type]
            + list(furnishing.last.get(room.type, ()))
        )
        count = (
            rng.poisson(furnishing.clutter_per_m2.get(room.type, 0.0) * _area(rect))
            if furnishing.clutter
            else 0
        )
        for k in range(count):  # clutter: one row per item, a kind drawn for each
            category, size = furnishing.clutter[int(rng.integers(len(furnishing.clutter)))]
            rows.append((category, size, "wall" if k % 2 else "free", (1, 1), 1.0))
        for category, size, placement, (low, high), probability in rows:
            if rng.random() > probability:
                continue
            for _ in range(int(rng.integers(low, high + 1))):
                drawn = _drawn_size(rng, size, furnishing.sizes.get(category))
                boxes = None
                for _attempt in range(40):
                    if placement == "around-table":
                        if "table" not in last_of:
                            break
                        center, yaw = _beside(rng, last_of["table"], drawn)
                    elif placement.startswith("on:"):
                        below = last_of.get(placement[3:])
                        if below is None:
                            break
                        base = below.boxes[0]
                        center = np.array(
                            [base.center[0], base.center[1], base.size[2] + drawn[2] / 2]
                        )
                        boxes = [Box(center, np.array(drawn, float), base.yaw_rad)]
                        break
                    else:
                        center, yaw = _spot(rng, rect, drawn, placement == "wall")
                    boxes = _shape(category, center, np.array(drawn, float), yaw)
                    footprint = _footprint(
                        boxes[0], 0.02 if placement == "around-table" else CLEARANCE_M
                    )
                    if (
                        _inside_rect(footprint, rect)
                        and not any(_overlap(footprint, t) for t in taken)
                        and _doors_stay_connected(
                            rect, placed + [_footprint(boxes[0], 0.0)], room_doors
                        )
                    ):
                        break
                    boxes = None
                if boxes is None:
                    continue
                obj = SceneObject(next_id, category, boxes, room.id)
                next_id += 1
                objects.append(obj)
                if not placement.startswith("on:"):
                    taken.append(_footprint(boxes[0], 0.0))
                    placed.append(_footprint(boxes[0], 0.0))
                    if boxes[0].size[2] >= TALL_M:
                        tall.append(_footprint(boxes[0], 0.0))
                last_of[category] = obj
                # (hidden_share first: the default furnishing draws nothing more than FURNITURE's.)
                if (
                    furnishing.hidden_share
                    and category in GOAL_CATEGORIES
                    and eyes
                    and not placement.startswith(("on:", "around"))
                    and rng.random() < furnishing.hidden_share
                ):
                    screen = _screen(rng, boxes[0], rect, eyes, taken, placed, tall, room_doors)
                    if screen is not None:
                        objects.append(SceneObject(next_id, "shelf", [screen], room.id))
                        next_id += 1
                        for kept in (taken, placed, tall):
                            kept.append(_footprint(screen, 0.0))
    return objects


SCREEN_SIZE_M = (1.2, 0.4, 1.8)  # the tall shelf a hidden goal stands behind


def _screen(rng, goal: Box, rect, eyes, taken, placed, tall, room_doors) -> Box | None:
    """A tall shelf between a goal and its room's doors, so that no door sees the goal (every
    sight line from `eyes` to it blocked), the doors still connected; None when no spot does."""
    w, d, h = SCREEN_SIZE_M
    target = goal.center[:2]
    for _attempt in range(40):
        eye = eyes[int(rng.integers(len(eyes)))]
        line = eye - target
        length = float(np.linalg.norm(line))
        if length < 1.6:
            return None
        # Across the sight line (snapped to the room's axes, so its footprint is exact).
        yaw = 0.0 if abs(line[1]) >= abs(line[0]) else math.pi / 2
        along = rng.uniform(0.8, min(1.6, length - 0.6))
        xy = target + line / length * along + rng.normal(0.0, 0.15, 2)
        screen = Box(np.array([xy[0], xy[1], h / 2]), np.array([w, d, h]), yaw)
        footprint = _footprint(screen, 0.0)
        clear = _footprint(screen, CLEARANCE_M / 2)
        if (
            _inside_rect(_footprint(screen, CLEARANCE_M), rect)
            and not any(_overlap(clear, t) for t in taken)
            and _unseen(target, eyes, tall + [footprint])
            and _doors_stay_connected(rect, placed + [footprint], room_doors)
        ):
            return screen
    return None


def _drawn_size(rng, size, ranges) -> tuple[float, float, float]:
    """An instance's size: the prior's, scaled by draws from (footprint, height) ranges."""
    if ranges is None:
        return size
    (f_low, f_high), (h_low, h_high) = ranges
    f, h = rng.uniform(f_low, f_high), rng.uniform(h_low, h_high)
    return (round(size[0] * f, 2), round(size[1] * f, 2), round(size[2] * h, 2))


def inside_door(door: Door, rect) -> np.ndarray:
    """Where one stands half a metre into the room from a door's centre."""
    x0, y0, x1, y1 = rect
    return np.clip(door.center, [x0 + 0.5, y0 + 0.5], [x1 - 0.5, y1 - 0.5])


def _unseen(target_xy, eyes, tall) -> bool:
    """Whether every sight line from `eyes` to `target_xy` passes through a tall footprint."""
    for eye in eyes:
        along = np.linspace(0.0, 1.0, 60)[:, None]
        line = eye + along * (np.asarray(target_xy) - eye)
        if not any(
            (
                (line[:, 0] > f[0])
                & (line[:, 0] < f[2])
                & (line[:, 1] > f[1])
                & (line[:, 1] < f[3])
            ).any()
            for f in tall
        ):
            return False
    return True


def _doors_stay_connected(
    rect, footprints, room_doors, body_m: float = 0.25, cell_m: float = 0.05
) -> bool:
    """Whether a body (radius plus a margin) can still walk between all the room's doors (and,
    with one door, reach most of the room) with these footprints on the floor."""
    from scipy import ndimage

    x0, y0, x1, y1 = rect
    xs = np.arange(x0 + cell_m / 2, x1, cell_m)
    ys = np.arange(y0 + cell_m / 2, y1, cell_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    free = (
        (gx > x0 + 0.05 + body_m)
        & (gx < x1 - 0.05 - body_m)
        & (gy > y0 + 0.05 + body_m)
        & (gy < y1 - 0.05 - body_m)
    )
    for fx0, fy0, fx1, fy1 in footprints:
        free &= ~(
            (gx > fx0 - body_m) & (gx < fx1 + body_m) & (gy > fy0 - body_m) & (gy < fy1 + body_m)
        )
    components, _ = ndimage.label(free)
    reached = set()
    for door in room_doors:
        # The cell half a metre into the room from the door's centre.
        inward = np.clip(door.center, [x0 + 0.5, y0 + 0.5], [x1 - 0.5, y1 - 0.5])
        i = min(int((inward[0] - x0) / cell_m), len(xs) - 1)
        j = min(int((inward[1] - y0) / cell_m), len(ys) - 1)
        if components[i, j] == 0:
            return False
        reached.add(int(components[i, j]))
    if len(reached) > 1:
        return False
    if reached:  # most of the room's free floor stays reachable
        (label,) = reached
        return np.count_nonzero(components == label) >= 0.8 * np.count_nonzero(components)
    return True


def _door_zone(door: Door) -> np.ndarray:
    half = DOOR_WIDTH_M / 2 + 0.3
    c = door.center
    return np.array([c[0] - half, c[1] - half, c[0] + half, c[1] + half])


def _spot(rng, rect, size, against_wall: bool) -> tuple[np.ndarray, float]:
    x0, y0, x1, y1 = rect
    w, d, h = size
    if not against_wall:
        yaw = float(rng.choice([0.0, math.pi / 2]))
        return np.array(
            [rng.uniform(x0 + 0.5, x1 - 0.5), rng.uniform(y0 + 0.5, y1 - 0.5), h / 2]
        ), yaw
    side = int(rng.integers(4))
    gap = 0.05 + 0.05  # half the wall thickness and a little air
    if side == 0:  # south wall, facing +y
        return np.array([rng.uniform(x0 + w / 2, x1 - w / 2), y0 + gap + d / 2, h / 2]), 0.0
    if side == 1:  # north wall, facing -y
        return np.array([rng.uniform(x0 + w / 2, x1 - w / 2), y1 - gap - d / 2, h / 2]), math.pi
    if side == 2:  # west wall, facing +x
        return np.array(
            [x0 + gap + d / 2, rng.uniform(y0 + w / 2, y1 - w / 2), h / 2]
        ), -math.pi / 2
    return np.array([x1 - gap - d / 2, rng.uniform(y0 + w / 2, y1 - w / 2), h / 2]), math.pi / 2


def _beside(rng, table: SceneObject, size) -> tuple[np.ndarray, float]:
    box = table.boxes[0]
    angle = rng.uniform(0, 2 * math.pi)
    reach = max(box.size[0], box.size[1]) / 2 + size[1] / 2 + 0.1
    center = box.center[:2] + reach * np.array([math.cos(angle), math.sin(angle)])
    return np.array([center[0], center[1], size[2] / 2]), angle + math.pi / 2


def _shape(category: str, center, size, yaw) -> list[Box]:
    """Chairs are a seat and a back; everything else one box."""
    if category in ("chair", "armchair"):
        w, d, h = size
        seat_h = 0.45 * h
        seat = Box(np.array([center[0], center[1], seat_h / 2]), np.array([w, d, seat_h]), yaw)
        back_offset = np.array([-math.sin(yaw), math.cos(yaw)]) * (d / 2 - 0.04)
        back = Box(
            np.array([center[0] + back_offset[0], center[1] + back_offset[1], (seat_h + h) / 2]),
            np.array([w, 0.08, h - seat_h]),
            yaw,
        )
        return [seat, back]
    return [Box(np.asarray(center, float), size, yaw)]


def _footprint(box: Box, margin: float) -> np.ndarray:
    c, s = abs(math.cos(box.yaw_rad)), abs(math.sin(box.yaw_rad))
    hx = (c * box.size[0] + s * box.size[1]) / 2 + margin
    hy = (s * box.size[0] + c * box.size[1]) / 2 + margin
    return np.array(
        [box.center[0] - hx, box.center[1] - hy, box.center[0] + hx, box.center[1] + hy]
    )


def _inside_rect(footprint, rect) -> bool:
    margin = 0.05
    return (
        footprint[0] >= rect[0] + margin - CLEARANCE_M
        and footprint[1] >= rect[1] + margin - CLEARANCE_M
        and footprint[2] <= rect[2] - margin + CLEARANCE_M
        and footprint[3] <= rect[3] - margin + CLEARANCE_M
    )


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]

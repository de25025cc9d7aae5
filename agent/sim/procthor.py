"""ProcTHOR houses as tcsm scenes.

A ProcTHOR house JSON (the sample houses in `../shared/data/procthor/houses/`, or any of the
ProcTHOR-10k dataset) has rooms (`floorPolygon`, `roomType`), walls (vertical polygons), doors
(`holePolygon` in the coordinates of their wall), windows, and objects (`assetId`, `position` of
the bounding-box centre, `rotation` in degrees about y), nested as `children` on surfaces. Its
frame is Unity's: y up and left-handed. tcsm's W is (x, z, y) of it: x stays, Unity's z becomes
y, Unity's y becomes z, which makes it right-handed; a rotation of a degrees about Unity's y is a
yaw of -a about our z. Object sizes come from the ProcTHOR asset database (`boundingBox`, x/y/z
with y up). Object types map onto our categories (`CATEGORY_OF_TYPE`); the rest (books, cups,
...) become `object`. Windows are left closed: they do not change where a robot can go.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from tcsm.agent.sim.scene import (
    FIRST_OBJECT_ID,
    Box,
    Door,
    Room,
    Scene,
    SceneObject,
    Wall,
    inside_polygon,
)

CATEGORY_OF_TYPE = {
    "Chair": "chair",
    "Stool": "chair",
    "ArmChair": "armchair",
    "Sofa": "sofa",
    "Bed": "bed",
    "HousePlant": "plant",
    "Toilet": "toilet",
    "Television": "tv_monitor",
    "Desktop": "tv_monitor",
    "DiningTable": "table",
    "CoffeeTable": "table",
    "SideTable": "nightstand",
    "Desk": "desk",
    "Dresser": "dresser",
    "Fridge": "refrigerator",
    "Sink": "sink",
    "ShelvingUnit": "shelf",
    "TVStand": "cabinet",
    "Safe": "cabinet",
    "CounterTop": "counter",
    "GarbageCan": "bin",
    "Painting": "picture",
    "FloorLamp": "lamp",
    "DeskLamp": "lamp",
    "WashingMachine": "washing_machine",
    "ClothesDryer": "washing_machine",
    "Bathtub": "bathtub",
}
ROOM_TYPES = {
    "Kitchen": "kitchen",
    "LivingRoom": "living_room",
    "Bedroom": "bedroom",
    "Bathroom": "bathroom",
}


class ProcthorError(ValueError):
    """A house or asset file that cannot be read as ProcTHOR's; says what is missing."""


def load_assets(path: Path | str) -> dict[str, dict]:
    """assetId -> {"type", "size_W": (x, y, z) m in our frame} from ProcTHOR's asset database."""
    database = json.loads(Path(path).read_text())
    assets = {}
    for object_type, entries in database.items():
        for entry in entries:
            box = entry["boundingBox"]
            assets[entry["assetId"]] = {
                "type": entry.get("objectType", object_type),
                "size_W": (box["x"], box["z"], box["y"]),
            }
    return assets


def _xy(point: dict) -> np.ndarray:
    return np.array([point["x"], point["z"]], float)


def load_house(path: Path | str, assets: dict[str, dict] | Path | str) -> Scene:
    """A ProcTHOR house as a Scene; `assets` is `load_assets(...)` or the database's path."""
    if not isinstance(assets, dict):
        assets = load_assets(assets)
    path = Path(path)
    house = json.loads(path.read_text())
    for key in ("rooms", "walls", "doors", "objects"):
        if key not in house:
            raise ProcthorError(f"{path} is not a ProcTHOR house: it has no {key!r}")
    rooms = [
        Room(
            r["id"],
            ROOM_TYPES.get(r["roomType"], r["roomType"].lower()),
            np.array([_xy(p) for p in r["floorPolygon"]]),
        )
        for r in house["rooms"]
    ]
    # Each shared wall is there twice, once per room: keep one.
    walls: list[Wall] = []
    wall_of_id: dict[str, Wall] = {}
    seen: dict[tuple, Wall] = {}
    height = max(p["y"] for w in house["walls"] for p in w["polygon"])
    for w in house["walls"]:
        bottom = [p for p in w["polygon"] if abs(p["y"]) < 1e-6]
        start, end = _xy(bottom[0]), _xy(bottom[1])
        key = tuple(sorted((tuple(np.round(start, 3)), tuple(np.round(end, 3)))))
        if key not in seen:
            seen[key] = Wall(start, end)
            walls.append(seen[key])
        wall_of_id[w["id"]] = seen[key]
    doors = []
    for d in house["doors"]:
        source = next(w for w in house["walls"] if w["id"] == d["wall0"])
        bottom = [p for p in source["polygon"] if abs(p["y"]) < 1e-6]
        start, end = _xy(bottom[0]), _xy(bottom[1])
        direction = (end - start) / np.linalg.norm(end - start)
        a, b = sorted((d["holePolygon"][0]["x"], d["holePolygon"][1]["x"]))
        center = start + direction * (a + b) / 2
        wall = wall_of_id[d["wall0"]]
        offset = float(np.dot(center - wall.start, (wall.end - wall.start) / wall.length_m))
        wall.openings.append((offset - (b - a) / 2, offset + (b - a) / 2))
        doors.append(Door(center, b - a, (d["room0"], d["room1"])))
    objects: list[SceneObject] = []
    skipped = []

    def add(entry: dict) -> None:
        asset = assets.get(entry["assetId"])
        if asset is None:
            skipped.append(entry["assetId"])
        else:
            object_type = entry["id"].split("|")[0] if "|" in entry["id"] else asset["type"]
            category = CATEGORY_OF_TYPE.get(
                object_type, CATEGORY_OF_TYPE.get(asset["type"], "object")
            )
            p = entry["position"]
            center = np.array([p["x"], p["z"], p["y"]], float)
            yaw = -math.radians(entry.get("rotation", {}).get("y", 0.0))
            size = np.maximum(np.array(asset["size_W"], float), 0.01)
            room = next((r.id for r in rooms if inside_polygon(r.polygon, center[:2])), None)
            objects.append(
                SceneObject(
                    FIRST_OBJECT_ID + len(objects), category, [Box(center, size, yaw)], room
                )
            )
        for child in entry.get("children", []):
            add(child)

    for entry in house["objects"]:
        add(entry)
    scene = Scene(path.stem, rooms, walls, doors, objects, wall_height_m=height)
    scene.skipped_assets = skipped  # assets missing from the database, for the caller to report
    return scene

"""How far a map says what is in the house: the map against the simulator's ground truth.

The update is exact to the paper; this measures what an agent gets from it. A camera tour of a house
is posted to a map (as the navigator posts: millimetre depth, the perception's labels), and the same
frames' ground truth (the instance every pixel sees) is reduced to voxels with the map's own keys
(`backproject`, `voxel_index`), so a voxel of the truth is exactly a voxel the map was told about.
Per voxel the truth is the instance most of its pixels saw, and that instance's class.

Two levels:
- **Surface** (per class and in all): of the true voxels, the share the map holds (`present`),
  holds with the true class (`right`) and holds with another (`wrong`). With `free_space="off"`
  every true voxel is present; what `decay` removes from a static house is what it forgot wrongly.
- **Objects**, the agent's view: the map's object inventory at the navigator's confidence and
  size (`AGENT_MIN_CONFIDENCE`, `AGENT_OBJECT_MIN_VOXELS`). The true instances are the non-structure
  instances the tour saw in at least that many voxels. A map object matches the instance of its own
  class with the most true voxels inside the object's box (none: a false object). Per class:
  instance recall (instances with a match), precision (objects with a match), objects per found
  instance (over-segmentation), false objects.

`tcsm eval fidelity` runs tours under perception presets and free-space updates and writes
`fidelity.md`, `fidelity.json` and a top-down plot per run (true instances beside the map's
objects)."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from tcsm.agent.sim.scene import CATEGORIES, CLASS_ID, GOAL_CATEGORIES, STRUCTURE, Scene
from tcsm.schemas.api import AGENT_MIN_CONFIDENCE, AGENT_OBJECT_MIN_VOXELS
from tcsm.schemas.camera import backproject
from tcsm.schemas.frame import Frame
from tcsm.schemas.voxels import (
    DEFAULT_DEPTH_EDGE_RATIO,
    FREE_SPACE_MODES,
    MAX_DEPTH_EDGE_RATIO,
    pack_keys,
    unpack_keys,
    voxel_centers,
    voxel_index,
)

VOXEL_SIZE_M = 0.05
STRUCTURE_IDS = frozenset(CLASS_ID[name] for name in STRUCTURE)
NO_INSTANCE = -1


# ------------------------------------------------------------------------------------ the truth
@dataclass
class Truth:
    """Every voxel the frames hit: its packed key, its centre, the instance most of its pixels saw
    and that instance's class (CLASS_ID)."""

    keys: np.ndarray  # (N,) int64, sorted
    centers_W: np.ndarray  # (N, 3)
    instance: np.ndarray  # (N,) int64
    class_id: np.ndarray  # (N,) int64


def _reduce(keys: np.ndarray, instances: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, ...]:
    """(key, instance) rows with their counts summed, sorted by key, then instance."""
    order = np.lexsort((instances, keys))
    keys, instances, counts = keys[order], instances[order], counts[order]
    starts = (
        np.flatnonzero(np.r_[True, (keys[1:] != keys[:-1]) | (instances[1:] != instances[:-1])])
        if keys.size
        else np.zeros(0, np.int64)
    )
    return keys[starts], instances[starts], np.add.reduceat(counts, starts) if keys.size else counts


def majority(
    keys: np.ndarray, instances: np.ndarray, counts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per distinct key (sorted) the instance with the largest count summed over its rows (ties:
    the smallest instance id)."""
    keys, instances, counts = _reduce(keys, instances, counts)
    order = np.lexsort((instances, -counts, keys))
    first = order[np.r_[True, keys[order[1:]] != keys[order[:-1]]]] if keys.size else order
    return keys[first], instances[first]


class TruthAccumulator:
    """Per (voxel, instance) pixel counts over frames, reduced to a `Truth` at the end."""

    MERGE_EVERY_FRAMES = 32  # the pending rows are merged this often (a house: a few million pairs)

    def __init__(self, scene: Scene, voxel_size_m: float = VOXEL_SIZE_M) -> None:
        self.voxel_size_m = voxel_size_m
        self.class_of_instance = {obj.id: CLASS_ID[obj.category] for obj in scene.objects}
        self._merged = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, frame: Frame, instance: np.ndarray, class_id: np.ndarray) -> None:
        """The frame as posted (its depth decides the voxels, as the map's does) and the instance
        and class every pixel truly sees (-1 / UNLABELED: nothing)."""
        pixel = np.flatnonzero(frame.valid_mask().reshape(-1) & (instance.reshape(-1) >= 0))
        points_W = backproject(frame.depth_m(), frame.intrinsics, frame.T_W_S).reshape(-1, 3)[pixel]
        keys = pack_keys(voxel_index(points_W, self.voxel_size_m)).astype(np.int64)
        instances = instance.reshape(-1)[pixel].astype(np.int64)
        # The class of every instance seen, the structure's too (the scene lists its objects only).
        reduced = _reduce(keys, instances, np.ones(keys.size, np.int64))
        unknown = [int(i) for i in np.unique(reduced[1]) if int(i) not in self.class_of_instance]
        if unknown:
            classes = class_id.reshape(-1)[pixel]
            for inst in unknown:
                self.class_of_instance[inst] = int(classes[np.argmax(instances == inst)])
        self._pending.append(reduced)
        if len(self._pending) >= self.MERGE_EVERY_FRAMES:
            self._merge()

    def _merge(self) -> None:
        parts = [self._merged, *self._pending]
        self._merged = _reduce(*(np.concatenate([part[k] for part in parts]) for k in range(3)))
        self._pending = []

    def truth(self) -> Truth:
        self._merge()
        voxel_keys, voxel_instance = majority(*self._merged)
        classes = np.array([self.class_of_instance[int(i)] for i in voxel_instance], np.int64)
        centers = (
            voxel_centers(unpack_keys(voxel_keys), self.voxel_size_m)
            if voxel_keys.size
            else np.zeros((0, 3))
        )
        return Truth(voxel_keys, centers, voxel_instance, classes)


# ---------------------------------------------------------------------------------- the measure
@dataclass
class ClassFidelity:
    """One class's figures (or "all": every class, objects over the non-structure classes)."""

    name: str
    true_voxels: int = 0
    present: float = 0.0  # shares of the true voxels
    right: float = 0.0
    wrong: float = 0.0
    instances: int = 0  # true instances seen in at least AGENT_OBJECT_MIN_VOXELS voxels
    found: int = 0  # instances with at least one matching object
    objects: int = 0  # the map's objects of the class (the agent's view)
    matched_objects: int = 0
    recall: float | None = None
    precision: float | None = None
    objects_per_instance: float | None = None  # matched objects per found instance
    false_objects: int = 0


@dataclass
class ObjectMatch:
    """A map object (label as CLASS_ID, box) and the instance it matched (NO_INSTANCE: none)."""

    class_id: int
    bbox_min_W: np.ndarray
    bbox_max_W: np.ndarray
    instance: int = NO_INSTANCE


@dataclass
class Fidelity:
    classes: dict[str, ClassFidelity]
    matches: list[ObjectMatch] = field(repr=False)
    # id: (class, min, max)
    instance_boxes: dict[int, tuple[int, np.ndarray, np.ndarray]] = field(repr=False)

    def summary(self, names=GOAL_CATEGORIES) -> dict:
        """The figures the targets speak of, over `names` (the goal classes by default)."""
        rows = [self.classes[n] for n in names if n in self.classes and self.classes[n].instances]
        instances, found = sum(r.instances for r in rows), sum(r.found for r in rows)
        objects, matched = sum(r.objects for r in rows), sum(r.matched_objects for r in rows)
        matched_to_found = sum(r.matched_objects for r in rows if r.found)
        everything = self.classes["all"]
        return {
            "instances": instances,
            "recall": found / instances if instances else None,
            "precision": matched / objects if objects else None,
            "objects_per_instance": matched_to_found / found if found else None,
            "false_objects": objects - matched,
            "present": everything.present,
            "right": everything.right,
            "wrong": everything.wrong,
        }


def measure(
    truth: Truth,
    map_keys: np.ndarray,
    map_class: np.ndarray,
    objects: list[ObjectMatch],
    min_instance_voxels: int = AGENT_OBJECT_MIN_VOXELS,
) -> Fidelity:
    """The map (its voxels' packed keys and classes as CLASS_ID, -1 for none; its objects) against
    the truth. `objects` get their `instance` set."""
    order = np.argsort(map_keys, kind="stable")
    map_keys, map_class = np.asarray(map_keys)[order], np.asarray(map_class)[order]
    at = np.searchsorted(map_keys, truth.keys)
    at_clipped = np.minimum(at, max(len(map_keys) - 1, 0))
    present = (
        (at < len(map_keys)) & (map_keys[at_clipped] == truth.keys)
        if len(map_keys)
        else np.zeros(len(truth.keys), bool)
    )
    held_class = np.where(present, map_class[at_clipped] if len(map_keys) else -1, -1)
    right = present & (held_class == truth.class_id)
    classes: dict[str, ClassFidelity] = {}

    def surface(name: str, mask: np.ndarray) -> ClassFidelity:
        n = int(mask.sum())
        row = ClassFidelity(name, true_voxels=n)
        if n:
            row.present = float(present[mask].mean())
            row.right = float(right[mask].mean())
            row.wrong = row.present - row.right
        return row

    for class_id in np.unique(truth.class_id):
        classes[CATEGORIES[class_id]] = surface(CATEGORIES[class_id], truth.class_id == class_id)
    classes["all"] = surface("all", np.ones(len(truth.keys), bool))

    # True instances: non-structure instances seen in enough voxels; their voxels by class.
    instance_ids, instance_voxels = np.unique(truth.instance, return_counts=True)
    boxes: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
    for inst, count in zip(instance_ids, instance_voxels, strict=True):
        mask = truth.instance == inst
        class_id = int(truth.class_id[mask][0])
        if class_id in STRUCTURE_IDS or count < min_instance_voxels:
            continue
        points = truth.centers_W[mask]
        half = 0.5 * VOXEL_SIZE_M
        boxes[int(inst)] = (class_id, points.min(axis=0) - half, points.max(axis=0) + half)
    for match in objects:
        candidates = (
            (truth.class_id == match.class_id)
            & np.all(truth.centers_W >= match.bbox_min_W, axis=1)
            & np.all(truth.centers_W <= match.bbox_max_W, axis=1)
        )
        inside = truth.instance[candidates]
        inside = inside[np.isin(inside, list(boxes))]
        if inside.size:
            ids, counts = np.unique(inside, return_counts=True)
            match.instance = int(ids[np.argmax(counts)])
    everything = classes["all"]
    for class_id in sorted(
        {c for c, _, _ in boxes.values()} | {m.class_id for m in objects} - STRUCTURE_IDS
    ):
        name = CATEGORIES[class_id]
        row = classes.setdefault(name, ClassFidelity(name))
        row.instances = sum(1 for c, _, _ in boxes.values() if c == class_id)
        mine = [m for m in objects if m.class_id == class_id]
        row.objects = len(mine)
        row.matched_objects = sum(1 for m in mine if m.instance != NO_INSTANCE)
        row.found = len({m.instance for m in mine if m.instance != NO_INSTANCE})
        row.false_objects = row.objects - row.matched_objects
        row.recall = row.found / row.instances if row.instances else None
        row.precision = row.matched_objects / row.objects if row.objects else None
        row.objects_per_instance = row.matched_objects / row.found if row.found else None
        for counter in ("instances", "found", "objects", "matched_objects", "false_objects"):
            setattr(everything, counter, getattr(everything, counter) + getattr(row, counter))
    everything.recall = everything.found / everything.instances if everything.instances else None
    everything.precision = (
        everything.matched_objects / everything.objects if everything.objects else None
    )
    everything.objects_per_instance = (
        everything.matched_objects / everything.found if everything.found else None
    )
    return Fidelity(classes, objects, boxes)


# ------------------------------------------------------------------------------ forgetting
@dataclass
class Forgetting:
    """What a map forgot of the instances that left their place (moved or removed) between two
    tours: of those the first tour's map found (`gone`), those whose old place the second tour
    looked at in at least `min_looks` frames (`looked_at`), and of those the ones the map no
    longer holds there (`forgotten`: no object of their class overlaps their old box)."""

    gone: int = 0
    looked_at: int = 0
    forgotten: int = 0
    min_looks: int = 4
    looks: dict[int, int] = field(default_factory=dict)  # instance id -> frames of the second tour

    @property
    def share(self) -> float | None:
        return self.forgotten / self.looked_at if self.looked_at else None


def looked_at_box(
    depth_m: np.ndarray, camera, T_W_S: np.ndarray, low_W: np.ndarray, high_W: np.ndarray
) -> bool:
    """Whether a camera (depth image, pose) saw through the centre of a box: it projects into the
    image at depth z > 0 and the depth there is beyond the box's far half (z + half its size)."""
    centre_W = 0.5 * (low_W + high_W)
    x, y, z = T_W_S[:3, :3].T @ (centre_W - T_W_S[:3, 3])
    if not z > 0.0:
        return False
    col, row = (
        int(np.floor(camera.fx * x / z + camera.cx + 0.5)),
        int(np.floor(camera.fy * y / z + camera.cy + 0.5)),
    )
    if not (0 <= col < camera.width and 0 <= row < camera.height):
        return False
    d = float(depth_m[row, col])
    return bool(d > z + 0.5 * float(np.max(high_W - low_W)))


def forgotten(
    before: Fidelity,
    gone_ids: list[int],
    looks: dict[int, int],
    objects_after: list[ObjectMatch],
    min_looks: int = 4,
) -> Forgetting:
    """`Forgetting` of the instances `gone_ids` (moved or removed after the tour `before`
    measured), given how many frames of the second tour looked at each one's old place and the
    map's objects after it."""
    result = Forgetting(min_looks=min_looks, looks={i: looks.get(i, 0) for i in gone_ids})
    found = {m.instance for m in before.matches if m.instance != NO_INSTANCE}
    for inst in gone_ids:
        if inst not in found or inst not in before.instance_boxes:
            continue
        result.gone += 1
        if looks.get(inst, 0) < min_looks:
            continue
        result.looked_at += 1
        class_id, low, high = before.instance_boxes[inst]
        still = any(
            o.class_id == class_id and np.all(o.bbox_min_W < high) and np.all(low < o.bbox_max_W)
            for o in objects_after
        )
        result.forgotten += int(not still)
    return result


# ------------------------------------------------------------------------------------ a run
@dataclass(frozen=True)
class FidelityRun:
    scene: str
    perception: str
    free_space: str
    poses: int | None = None  # the tour's first poses only (None: all)
    depth_edge_ratio: float = DEFAULT_DEPTH_EDGE_RATIO
    # tour, change the house as `dynamic` does, tour again; measure what was forgotten
    changed: bool = False


def run_tour(
    run: FidelityRun, client, map_id: str, assets: str | None = None, seed: int = 0
) -> tuple[Fidelity, int, Forgetting | None]:
    """Post `run`'s camera tour to a fresh map `map_id` as the navigator posts, and measure it;
    the fidelity, the number of frames and (a `changed` run: the house changed after the tour as
    `tcsm eval dynamic` changes it, then toured again, the fidelity measured against the house
    as it is now) what the map forgot of what left."""
    from tcsm.agent.eval.experiments import SIZES
    from tcsm.agent.nav.navigator import perceived_frame
    from tcsm.agent.nav.tour import camera_tour
    from tcsm.agent.sim.changes import change_scene
    from tcsm.agent.sim.noise import SegmentationNoise
    from tcsm.agent.sim.scene_spec import load_scene
    from tcsm.agent.sim.simulator import CAMERA, Simulator, camera_pose

    scene = load_scene(run.scene, assets)
    noise = SegmentationNoise(run.perception, seed=seed)
    client.create_map(
        map_id,
        voxel_size_m=VOXEL_SIZE_M,
        free_space=run.free_space,
        depth_edge_ratio=run.depth_edge_ratio,
    )
    ids = client.register_labels(map_id, list(CATEGORIES))
    table = np.array([ids[c] for c in CATEGORIES], np.uint16)
    class_of_label = {int(table[k]): k for k in range(len(CATEGORIES))}
    agent_seq = 0

    def tour(
        house: Scene, watch: dict[int, tuple[np.ndarray, np.ndarray]]
    ) -> tuple[TruthAccumulator, dict, int]:
        nonlocal agent_seq
        simulator = Simulator(house)
        truth = TruthAccumulator(house)
        looks = dict.fromkeys(watch, 0)
        poses = camera_tour(house, simulator.grid, seed=seed)[: run.poses]
        for x, y, yaw_rad in poses:
            view = simulator.render(camera_pose(x, y, yaw_rad))
            labels, confidences = noise(view.instance, view.class_id, view.depth_m)
            frame = perceived_frame(
                view.depth_m,
                labels,
                confidences,
                table,
                CAMERA,
                view.T_W_S,
                "tour",
                agent_seq,
                float(agent_seq),
            )
            agent_seq += 1
            client.post_frame(map_id, frame)
            truth.add(frame, view.instance, view.class_id)
            for inst, (low, high) in watch.items():
                looks[inst] += looked_at_box(view.depth_m, CAMERA, view.T_W_S, low, high)
        return truth, looks, len(poses)

    def measured(truth: TruthAccumulator) -> tuple[Fidelity, list[ObjectMatch]]:
        voxels = client.voxels(map_id, fields=("index", "label"))
        index = np.asarray(voxels["index"]).reshape(-1, 3).astype(np.int32)
        label = np.asarray(voxels["label"]).astype(np.int64)
        map_class = (
            np.array([class_of_label.get(int(v), -1) for v in label], np.int64)
            if label.size
            else label
        )
        found = client.objects(
            map_id, min_confidence=AGENT_MIN_CONFIDENCE, min_voxels=AGENT_OBJECT_MIN_VOXELS
        ).objects
        objects = [
            ObjectMatch(
                class_of_label.get(o.label, -1), np.array(o.bbox_min_W), np.array(o.bbox_max_W)
            )
            for o in found
            if class_of_label.get(o.label, -1) not in STRUCTURE_IDS
        ]
        return measure(truth.truth(), pack_keys(index), map_class, objects), objects

    truth, _, frames = tour(scene, {})
    if not run.changed:
        return measured(truth)[0], frames, None
    before, _ = measured(truth)
    moved, removed, added = SIZES["quick"].changes  # as `tcsm eval dynamic` changes a house
    changed, change = change_scene(scene, seed, move=moved, remove=removed, add=added)
    gone = [c.id for c in change.changes if c.kind in ("moved", "removed")]
    watch = {i: before.instance_boxes[i][1:] for i in gone if i in before.instance_boxes}
    truth, looks, more = tour(changed, watch)
    after, objects = measured(truth)
    return after, frames + more, forgotten(before, gone, looks, objects)


# ---------------------------------------------------------------------------- tcsm eval fidelity
@dataclass(frozen=True)
class FidelitySize:
    scenes: tuple[str, ...]
    presets: tuple[str, ...]
    free_space: tuple[str, ...] = FREE_SPACE_MODES
    poses: int | None = None  # each tour's first poses only (None: the whole tour)


FIDELITY_SIZES = {
    "smoke": FidelitySize(scenes=("seed:3",), presets=("good",), poses=40),
    # Apartments (where `dynamic` was measured) and large homes (the paper's scale), every preset.
    "quick": FidelitySize(
        scenes=("seed:3", "seed:1", "seed:0:large", "seed:1:large"),
        presets=("good", "glee-like", "noisy"),
    ),
    "full": FidelitySize(
        scenes=tuple(f"seed:{k}" for k in range(4)) + tuple(f"seed:{k}:large" for k in range(8)),
        presets=("good", "glee-like", "noisy"),
    ),
}


def fidelity_runs(
    size: FidelitySize,
    scenes=None,
    perception: str | None = None,
    depth_edge_ratios=None,
    changed: bool = False,
) -> list[FidelityRun]:
    return [
        FidelityRun(scene, preset, free_space, size.poses, ratio, changed)
        for scene in (scenes or size.scenes)
        for preset in ((perception,) if perception else size.presets)
        for free_space in size.free_space
        for ratio in (depth_edge_ratios or (DEFAULT_DEPTH_EDGE_RATIO,))
    ]


def _figure(value: float | None, percent: bool = True) -> str:
    if value is None:
        return "-"
    return f"{100 * value:.1f}" if percent else f"{value:.2f}"


def house_name(scene: str) -> str:
    """A scene as the report names it: seed:N as it is, a file by its name without the suffix."""
    return scene if scene.startswith("seed:") else Path(scene).stem


def write_report(out: Path, rows: list[dict]) -> Path:
    """fidelity.md from the runs' records (as fidelity.json holds them)."""
    lines = [
        "# tcsm eval fidelity",
        "",
        "The map against the simulator's ground truth after a camera tour of each house "
        "(`tcsm.agent.eval.fidelity`). "
        "Objects are the agent's view (the inventory at the navigator's confidence and size); "
        "figures over the "
        "goal classes. Surface: shares of the true voxels (percent) the map holds, holds with the "
        "true class, holds with another.",
        "",
        "| house | perception | free space | depth edge ratio | frames | instances | recall % | "
        "precision % "
        "| objects / instance | false objects | surface present % | right % | wrong % |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        s = row["summary"]
        lines.append(
            f"| {row['house']} | {row['perception']} | {row['free_space']} | "
            f"{row.get('depth_edge_ratio', 0.0):g} | {row['frames']} | "
            f"{s['instances']} | {_figure(s['recall'])} | {_figure(s['precision'])} | "
            f"{_figure(s['objects_per_instance'], percent=False)} | {s['false_objects']} | "
            f"{_figure(s['present'])} | {_figure(s['right'])} | {_figure(s['wrong'])} |"
        )
    changed = [row for row in rows if row.get("forgetting")]
    if changed:
        lines += [
            "",
            "Changed houses (`--changed`: toured, changed as `tcsm eval dynamic` changes them, "
            "toured again; "
            "the figures above are against the house as it is now). Of the instances that left "
            "their place "
            "and that the first tour's map found: those whose old place the second tour looked at "
            "in at least "
            f"{changed[0]['forgetting']['min_looks']} frames, and the share of those the map no "
            "longer holds there:",
            "",
            "| house | perception | free space | depth edge ratio | gone | looked at | forgotten % "
            "|",
            "|---|---|---|---|---|---|---|",
        ]
        for row in changed:
            f = row["forgetting"]
            share = f["forgotten"] / f["looked_at"] if f["looked_at"] else None
            lines.append(
                f"| {row['house']} | {row['perception']} | {row['free_space']} | "
                f"{row.get('depth_edge_ratio', 0.0):g} | {f['gone']} | {f['looked_at']} | "
                f"{_figure(share)} |"
            )
    lines += ["", "Per class (goal classes, then the other furniture the houses hold):", ""]
    for row in rows:
        lines += [
            f"### {row['house']}, {row['perception']}, {row['free_space']}, depth edge ratio "
            f"{row.get('depth_edge_ratio', 0.0):g}",
            "",
            "| class | instances | found | objects | false | objects / instance | surface present "
            "% | right % |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name, c in row["classes"].items():
            if name == "all" or name in STRUCTURE or not (c["instances"] or c["objects"]):
                continue
            lines.append(
                f"| {name} | {c['instances']} | {c['found']} | {c['objects']} | "
                f"{c['false_objects']} | "
                f"{_figure(c['objects_per_instance'], percent=False)} | {_figure(c['present'])} | "
                f"{_figure(c['right'])} |"
            )
        lines += ["", f"![true instances and the map's objects]({row['plot']})", ""]
    path = out / "fidelity.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def plot(fidelity: Fidelity, title: str, path: Path) -> None:
    """Top view: each true instance's box (filled, its class's colour) beside the map's objects
    (outlined: matched in the class's colour, false in red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from tcsm.agent.sim.simulator import PALETTE

    fig, axes = plt.subplots(1, 2, figsize=(13, 6.5), sharex=True, sharey=True)
    for class_id, low, high in fidelity.instance_boxes.values():
        colour = PALETTE[class_id] / 255.0
        for ax in axes:
            ax.add_patch(
                Rectangle(
                    low[:2],
                    *(high - low)[:2],
                    facecolor=colour,
                    alpha=0.35 if ax is axes[1] else 0.8,
                    edgecolor="none",
                )
            )
    for match in fidelity.matches:
        false = match.instance == NO_INSTANCE
        colour = (0.85, 0.1, 0.1) if false else PALETTE[match.class_id] / 255.0
        axes[1].add_patch(
            Rectangle(
                match.bbox_min_W[:2],
                *(match.bbox_max_W - match.bbox_min_W)[:2],
                fill=False,
                edgecolor=colour,
                linewidth=2.0 if false else 1.2,
            )
        )
    for class_id, low, high in fidelity.instance_boxes.values():
        axes[0].annotate(CATEGORIES[class_id], (low[0], high[1]), fontsize=6)
    for match in fidelity.matches:
        if match.instance == NO_INSTANCE:
            axes[1].annotate(
                CATEGORIES[match.class_id],
                (match.bbox_min_W[0], match.bbox_max_W[1]),
                fontsize=6,
                color=(0.85, 0.1, 0.1),
            )
    axes[0].set_title("true instances the tour saw")
    axes[1].set_title("the map's objects (red: false)")
    for ax in axes:
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run_fidelity(args: argparse.Namespace) -> int:
    """`tcsm eval fidelity`: tours posted to fresh maps under each preset and free-space update,
    each map measured against the truth; fidelity.md, fidelity.json and the plots in --out."""
    from tcsm.agent.nav.runner import local_server
    from tcsm.agent.sim.scene_spec import load_scene
    from tcsm.client import MapClient
    from tcsm.client.progress import Progress

    size = FIDELITY_SIZES["full" if args.full else "smoke" if args.smoke else "quick"]
    assets = str(Path(args.assets).resolve()) if args.assets else None
    ratios = getattr(args, "depth_edge_ratio", None)
    if ratios and not all(0.0 <= r <= MAX_DEPTH_EDGE_RATIO for r in ratios):
        print(
            f"tcsm eval: --depth-edge-ratio takes values in [0, {MAX_DEPTH_EDGE_RATIO:g}], got "
            f"{ratios}",
            file=sys.stderr,
        )
        return 2
    runs = fidelity_runs(
        size, args.scenes, args.perception, ratios, getattr(args, "changed", False)
    )
    try:
        for scene in {r.scene for r in runs}:
            load_scene(scene, assets)
    except ValueError as error:
        print(f"tcsm eval: {error}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(
        f"tcsm eval fidelity: {len(runs)} tours ({len({r.scene for r in runs})} houses x "
        f"{len({r.perception for r in runs})} presets x {len(size.free_space)} free-space updates "
        f"x {len({r.depth_edge_ratio for r in runs})} depth edge ratios); results in {out}",
        flush=True,
    )
    rows = []
    with (
        tempfile.TemporaryDirectory() as maps,
        local_server(Path(maps) / "maps.db") as url,
        MapClient.http(url, timeout_s=120) as client,
        Progress(len(runs), "tcsm eval fidelity", "tour") as bar,
    ):
        for k, run in enumerate(runs):
            started = time.monotonic()
            fidelity, frames, forgetting = run_tour(run, client, f"fidelity-{k}", assets)
            client.delete_map(f"fidelity-{k}")
            house = house_name(run.scene)
            plot_path = (
                out / f"fidelity-{k}-{house.replace(':', '-')}-{run.perception}-{run.free_space}-"
                f"edge{run.depth_edge_ratio:g}.png"
            )
            plot(
                fidelity,
                f"{house}, {run.perception}, free space {run.free_space}, depth edge ratio "
                f"{run.depth_edge_ratio:g}: {frames} frames",
                plot_path,
            )
            rows.append(
                {
                    **asdict(run),
                    "house": house,
                    "frames": frames,
                    "seconds": round(time.monotonic() - started, 1),
                    "summary": fidelity.summary(),
                    "plot": plot_path.name,
                    "classes": {n: asdict(c) for n, c in fidelity.classes.items()},
                    "forgetting": None if forgetting is None else asdict(forgetting),
                }
            )
            bar.update(1)
    (out / "fidelity.json").write_text(json.dumps(rows, indent=1) + "\n")
    path = write_report(out, rows)
    print(f"report: {path}; records: {out / 'fidelity.json'}")
    for line in path.read_text().splitlines():
        if line.startswith("| ") and "---" not in line:
            print(line)
        elif line.startswith("Per class"):
            break
    return 0

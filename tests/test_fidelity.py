"""The fidelity measurement (`tcsm.agent.eval.fidelity`, `tcsm eval fidelity`): its truth reduction
against a literal reference, its matching on a house built by hand, and the command end to end on
a real server with a rendered tour."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter, defaultdict

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcsm.agent.eval.fidelity import (
    NO_INSTANCE,
    VOXEL_SIZE_M,
    Fidelity,
    ObjectMatch,
    Truth,
    forgotten,
    looked_at_box,
    majority,
    measure,
)
from tcsm.agent.sim.scene import CLASS_ID
from tcsm.agent.sim.simulator import CAMERA, camera_pose
from tcsm.schemas.voxels import pack_keys, voxel_centers

CHAIR, TABLE, FLOOR = CLASS_ID["chair"], CLASS_ID["table"], CLASS_ID["floor"]


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 6), st.integers(0, 4), st.integers(1, 5)), min_size=0, max_size=60
    )
)
def test_majority_is_the_instance_with_the_most_pixels_per_voxel(rows):
    keys = np.array([r[0] for r in rows], np.int64)
    instances = np.array([r[1] for r in rows], np.int64)
    counts = np.array([r[2] for r in rows], np.int64)
    got_keys, got_instances = majority(keys, instances, counts)
    totals: dict[int, Counter] = defaultdict(Counter)
    for key, instance, count in rows:
        totals[key][instance] += count
    expected = {
        key: min(i for i, c in per.items() if c == max(per.values())) for key, per in totals.items()
    }
    assert list(got_keys) == sorted(expected)
    assert dict(zip(got_keys.tolist(), got_instances.tolist(), strict=True)) == expected


def block(origin, size, instance: int, class_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The voxels of a box of `size` voxels at voxel `origin`, all of one instance."""
    index = np.array(
        [
            (origin[0] + i, origin[1] + j, origin[2] + k)
            for i in range(size[0])
            for j in range(size[1])
            for k in range(size[2])
        ],
        np.int32,
    )
    return index, np.full(len(index), instance), np.full(len(index), class_id)


def box_of(index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return index.min(axis=0) * VOXEL_SIZE_M, (index.max(axis=0) + 1) * VOXEL_SIZE_M


def test_matching_counts_split_missed_false_and_confused_objects_and_the_surface_shares():
    chair_a = block((0, 0, 1), (4, 4, 4), 10, CHAIR)  # 64 voxels
    chair_b = block((20, 0, 1), (4, 4, 4), 11, CHAIR)
    table = block((40, 0, 1), (8, 4, 2), 12, TABLE)
    # 8 voxels: too few to be an instance the agent could see
    tiny = block((60, 0, 1), (2, 2, 2), 13, CHAIR)
    floor = block((0, 0, 0), (70, 10, 1), 0, FLOOR)
    parts = [chair_a, chair_b, table, tiny, floor]
    index = np.concatenate([p[0] for p in parts])
    keys = pack_keys(index)
    order = np.argsort(keys)
    truth = Truth(
        keys[order],
        voxel_centers(index, VOXEL_SIZE_M)[order],
        np.concatenate([p[1] for p in parts])[order],
        np.concatenate([p[2] for p in parts])[order],
    )
    # The map: every voxel but 16 of chair b's; 8 of the table's labelled chair.
    map_class = np.concatenate([p[2] for p in parts]).copy()
    map_class[len(chair_a[0]) + len(chair_b[0]) :][:8] = CHAIR
    keep = np.ones(len(index), bool)
    keep[len(chair_a[0]) : len(chair_a[0]) + 16] = False
    low_a, high_a = box_of(chair_a[0])
    half = (low_a + high_a) / 2
    objects = [
        # chair a, split in two
        ObjectMatch(CHAIR, low_a, np.array([half[0], high_a[1], high_a[2]])),
        ObjectMatch(CHAIR, np.array([half[0], low_a[1], low_a[2]]), high_a),
        ObjectMatch(TABLE, *box_of(table[0])),  # the table
        ObjectMatch(TABLE, *box_of(chair_b[0])),  # a table where chair b stands: confused, so false
        ObjectMatch(CHAIR, np.array([5.0, 5.0, 1.0]), np.array([5.2, 5.2, 1.2])),  # nothing there
        ObjectMatch(CHAIR, *box_of(tiny[0])),  # the tiny chair: not an instance, so false
    ]
    fidelity = measure(truth, keys[keep], map_class[keep], objects)
    chair, table_row, everything = (
        fidelity.classes["chair"],
        fidelity.classes["table"],
        fidelity.classes["all"],
    )
    assert [m.instance for m in objects] == [10, 10, 12, NO_INSTANCE, NO_INSTANCE, NO_INSTANCE]
    assert (
        chair.instances,
        chair.found,
        chair.objects,
        chair.matched_objects,
        chair.false_objects,
    ) == (2, 1, 4, 2, 2)
    assert chair.recall == 0.5 and chair.precision == 0.5 and chair.objects_per_instance == 2.0
    assert (table_row.instances, table_row.found, table_row.objects, table_row.false_objects) == (
        1,
        1,
        2,
        1,
    )
    assert table_row.recall == 1.0 and table_row.precision == 0.5
    assert set(fidelity.instance_boxes) == {10, 11, 12}  # never the floor, nor the tiny chair
    # Surface: chair b lost 16 of its 64 voxels; 8 of the table's 64 are held as chairs.
    assert fidelity.classes["chair"].true_voxels == 64 * 2 + 8
    assert fidelity.classes["chair"].present == 1 - 16 / 136
    assert table_row.present == 1.0 and table_row.right == 56 / 64 and table_row.wrong == 8 / 64
    assert everything.present == 1 - 16 / len(index) and everything.right == 1 - 24 / len(index)
    summary = fidelity.summary(("chair", "table"))
    assert (
        summary["recall"] == 2 / 3
        and summary["precision"] == 3 / 6
        and summary["false_objects"] == 3
    )
    assert summary["objects_per_instance"] == 3 / 2


def test_a_camera_looks_at_a_box_when_its_centre_projects_inside_and_the_depth_lies_beyond_it():
    T_W_S = camera_pose(0.0, 0.0, 0.0)  # at (0, 0, 0.88), looking along +x
    low, high = np.array([1.8, -0.2, 0.68]), np.array([2.2, 0.2, 1.08])  # 2 m ahead, at eye height
    far, near = (
        np.full((CAMERA.height, CAMERA.width), 4.0),
        np.full((CAMERA.height, CAMERA.width), 2.1),
    )
    # the wall behind: the box's place seen through
    assert looked_at_box(far, CAMERA, T_W_S, low, high)
    assert not looked_at_box(near, CAMERA, T_W_S, low, high)  # something still there
    # behind the camera
    assert not looked_at_box(far, CAMERA, camera_pose(0.0, 0.0, np.pi), low, high)
    # outside the image
    assert not looked_at_box(far, CAMERA, camera_pose(0.0, 0.0, 1.2), low, high)


def test_forgetting_counts_the_found_instances_looked_at_and_the_ones_no_object_holds_any_more():
    boxes = {
        1: (CHAIR, np.zeros(3), np.ones(3)),
        2: (CHAIR, np.full(3, 5.0), np.full(3, 6.0)),
        3: (TABLE, np.full(3, 10.0), np.full(3, 11.0)),
        4: (CHAIR, np.full(3, 20.0), np.full(3, 21.0)),
    }
    before = Fidelity(
        {},
        [
            ObjectMatch(CHAIR, np.zeros(3), np.ones(3), 1),
            ObjectMatch(CHAIR, np.full(3, 5.0), np.full(3, 6.0), 2),
            ObjectMatch(TABLE, np.full(3, 10.0), np.full(3, 11.0), 3),
        ],
        boxes,
    )
    # chair 2 still held where it stood
    after = [
        ObjectMatch(CHAIR, np.full(3, 5.5), np.full(3, 5.8)),
        # a chair where the table stood: not a table
        ObjectMatch(CHAIR, np.full(3, 10.2), np.full(3, 10.8)),
    ]
    # 1 forgotten; 2 still held; 3 (a table) forgotten; 4 never found; 3's old place looked at too
    # little
    result = forgotten(before, [1, 2, 3, 4], {1: 5, 2: 4, 3: 9, 4: 9}, after, min_looks=4)
    assert (result.gone, result.looked_at, result.forgotten, result.share) == (3, 3, 2, 2 / 3)
    assert forgotten(before, [1, 2, 3], {1: 5, 2: 3, 3: 0}, after).looked_at == 1
    assert forgotten(before, [], {}, after).share is None


@pytest.mark.slow
def test_tcsm_eval_fidelity_measures_real_maps_against_the_truth(tmp_path):
    out = tmp_path / "fidelity"
    # --changed: the house toured, changed as `dynamic` changes it, toured again (40 poses each)
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "eval",
            "fidelity",
            "--smoke",
            "--changed",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    rows = json.loads((out / "fidelity.json").read_text())
    assert [
        (r["scene"], r["perception"], r["free_space"], r["depth_edge_ratio"], r["frames"])
        for r in rows
    ] == [("seed:3", "good", "off", 0.05, 80), ("seed:3", "good", "decay", 0.05, 80)]
    off, decay = rows
    for row in rows:  # seed:3's change moves and removes 3 instances; `off` forgets none of them
        f = row["forgetting"]
        assert (
            f["gone"] <= 3
            and set(f["looks"])
            and 0 <= f["forgotten"] <= f["looked_at"] <= f["gone"]
        )
    assert off["forgetting"]["forgotten"] == 0
    # The truth's voxels are the map's keys: a map that forgets nothing holds every one of them.
    assert off["summary"]["present"] == 1.0 and off["classes"]["all"]["true_voxels"] > 10_000
    assert (
        decay["summary"]["present"] <= 1.0
        and decay["classes"]["all"]["true_voxels"] == off["classes"]["all"]["true_voxels"]
    )
    for row in rows:
        s = row["summary"]
        assert s["instances"] >= 3 and 0 < s["recall"] <= 1 and 0 < s["precision"] <= 1
        assert 0.9 < s["right"] < 1.0  # good perception: mostly right, never perfect
        assert (
            s["right"] + s["wrong"] == s["present"]
            or abs(s["right"] + s["wrong"] - s["present"]) < 1e-12
        )
        assert (out / row["plot"]).stat().st_size > 10_000
    report = (out / "fidelity.md").read_text()
    assert (
        "| seed:3 | good | off | 0.05 | 80 |" in report
        and "| seed:3 | good | decay | 0.05 | 80 |" in report
    )
    assert "| seed:3 | good | off | 0.05 | 80 |" in done.stdout and "Changed houses" in report
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "eval",
            "fidelity",
            "--smoke",
            "--scenes",
            str(tmp_path / "no-such-house.json"),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "does not exist" in bad.stderr

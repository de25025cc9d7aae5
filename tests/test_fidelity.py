"""The fidelity measurement (`tcsm.agent.fidelity`, `tcsm eval fidelity`): its truth reduction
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

from tcsm.agent.fidelity import NO_INSTANCE, VOXEL_SIZE_M, ObjectMatch, Truth, majority, measure
from tcsm.agent.scene import CLASS_ID
from tcsm.schemas.voxels import pack_keys, voxel_centers

CHAIR, TABLE, FLOOR = CLASS_ID["chair"], CLASS_ID["table"], CLASS_ID["floor"]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 6), st.integers(0, 4), st.integers(1, 5)), min_size=0, max_size=60))
def test_majority_is_the_instance_with_the_most_pixels_per_voxel(rows):
    keys = np.array([r[0] for r in rows], np.int64)
    instances = np.array([r[1] for r in rows], np.int64)
    counts = np.array([r[2] for r in rows], np.int64)
    got_keys, got_instances = majority(keys, instances, counts)
    totals: dict[int, Counter] = defaultdict(Counter)
    for key, instance, count in rows:
        totals[key][instance] += count
    expected = {key: min(i for i, c in per.items() if c == max(per.values())) for key, per in totals.items()}
    assert list(got_keys) == sorted(expected)
    assert dict(zip(got_keys.tolist(), got_instances.tolist(), strict=True)) == expected


def block(origin, size, instance: int, class_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The voxels of a box of `size` voxels at voxel `origin`, all of one instance."""
    index = np.array([(origin[0] + i, origin[1] + j, origin[2] + k) for i in range(size[0]) for j in range(size[1])
                      for k in range(size[2])], np.int32)
    return index, np.full(len(index), instance), np.full(len(index), class_id)


def box_of(index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return index.min(axis=0) * VOXEL_SIZE_M, (index.max(axis=0) + 1) * VOXEL_SIZE_M


def test_matching_counts_split_missed_false_and_confused_objects_and_the_surface_shares():
    chair_a = block((0, 0, 1), (4, 4, 4), 10, CHAIR)  # 64 voxels
    chair_b = block((20, 0, 1), (4, 4, 4), 11, CHAIR)
    table = block((40, 0, 1), (8, 4, 2), 12, TABLE)
    tiny = block((60, 0, 1), (2, 2, 2), 13, CHAIR)  # 8 voxels: too few to be an instance the agent could see
    floor = block((0, 0, 0), (70, 10, 1), 0, FLOOR)
    parts = [chair_a, chair_b, table, tiny, floor]
    index = np.concatenate([p[0] for p in parts])
    keys = pack_keys(index)
    order = np.argsort(keys)
    truth = Truth(keys[order], voxel_centers(index, VOXEL_SIZE_M)[order], np.concatenate([p[1] for p in parts])[order],
                  np.concatenate([p[2] for p in parts])[order])
    # The map: every voxel but 16 of chair b's; 8 of the table's labelled chair.
    map_class = np.concatenate([p[2] for p in parts]).copy()
    map_class[len(chair_a[0]) + len(chair_b[0]):][:8] = CHAIR
    keep = np.ones(len(index), bool)
    keep[len(chair_a[0]):len(chair_a[0]) + 16] = False
    low_a, high_a = box_of(chair_a[0])
    half = (low_a + high_a) / 2
    objects = [
        ObjectMatch(CHAIR, low_a, np.array([half[0], high_a[1], high_a[2]])),  # chair a, split in two
        ObjectMatch(CHAIR, np.array([half[0], low_a[1], low_a[2]]), high_a),
        ObjectMatch(TABLE, *box_of(table[0])),  # the table
        ObjectMatch(TABLE, *box_of(chair_b[0])),  # a table where chair b stands: confused, so false
        ObjectMatch(CHAIR, np.array([5.0, 5.0, 1.0]), np.array([5.2, 5.2, 1.2])),  # nothing there
        ObjectMatch(CHAIR, *box_of(tiny[0])),  # the tiny chair: not an instance, so false
    ]
    fidelity = measure(truth, keys[keep], map_class[keep], objects)
    chair, table_row, everything = fidelity.classes["chair"], fidelity.classes["table"], fidelity.classes["all"]
    assert [m.instance for m in objects] == [10, 10, 12, NO_INSTANCE, NO_INSTANCE, NO_INSTANCE]
    assert (chair.instances, chair.found, chair.objects, chair.matched_objects, chair.false_objects) == (2, 1, 4, 2, 2)
    assert chair.recall == 0.5 and chair.precision == 0.5 and chair.objects_per_instance == 2.0
    assert (table_row.instances, table_row.found, table_row.objects, table_row.false_objects) == (1, 1, 2, 1)
    assert table_row.recall == 1.0 and table_row.precision == 0.5
    assert set(fidelity.instance_boxes) == {10, 11, 12}  # never the floor, nor the tiny chair
    # Surface: chair b lost 16 of its 64 voxels; 8 of the table's 64 are held as chairs.
    assert fidelity.classes["chair"].true_voxels == 64 * 2 + 8
    assert fidelity.classes["chair"].present == 1 - 16 / 136
    assert table_row.present == 1.0 and table_row.right == 56 / 64 and table_row.wrong == 8 / 64
    assert everything.present == 1 - 16 / len(index) and everything.right == 1 - 24 / len(index)
    summary = fidelity.summary(("chair", "table"))
    assert summary["recall"] == 2 / 3 and summary["precision"] == 3 / 6 and summary["false_objects"] == 3
    assert summary["objects_per_instance"] == 3 / 2


@pytest.mark.slow
def test_tcsm_eval_fidelity_measures_real_maps_against_the_truth(tmp_path):
    out = tmp_path / "fidelity"
    done = subprocess.run([sys.executable, "-m", "tcsm.schemas.cli", "eval", "fidelity", "--smoke", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = json.loads((out / "fidelity.json").read_text())
    assert [(r["scene"], r["perception"], r["free_space"], r["frames"]) for r in rows] == [
        ("seed:3", "good", "off", 40), ("seed:3", "good", "decay", 40)]
    off, decay = rows
    # The truth's voxels are the map's keys: a map that forgets nothing holds every one of them.
    assert off["summary"]["present"] == 1.0 and off["classes"]["all"]["true_voxels"] > 10_000
    assert decay["summary"]["present"] <= 1.0 and decay["classes"]["all"]["true_voxels"] == off["classes"]["all"]["true_voxels"]
    for row in rows:
        s = row["summary"]
        assert s["instances"] >= 3 and 0 < s["recall"] <= 1 and 0 < s["precision"] <= 1
        assert 0.9 < s["right"] < 1.0  # good perception: mostly right, never perfect
        assert s["right"] + s["wrong"] == s["present"] or abs(s["right"] + s["wrong"] - s["present"]) < 1e-12
        assert (out / row["plot"]).stat().st_size > 10_000
    report = (out / "fidelity.md").read_text()
    assert "| seed:3 | good | off | 40 |" in report and "| seed:3 | good | decay | 40 |" in report
    assert "| seed:3 | good | off | 40 |" in done.stdout
    bad = subprocess.run([sys.executable, "-m", "tcsm.schemas.cli", "eval", "fidelity", "--smoke", "--scenes",
                          str(tmp_path / "no-such-house.json"), "--out", str(out)], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "does not exist" in bad.stderr

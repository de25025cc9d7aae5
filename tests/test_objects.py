"""The object inventory: connected components per class, kept in the store's `objects` table."""

from __future__ import annotations

import numpy as np
import pytest
import sqlite_utils

from tcsm.schemas import ObservationError, VoxelObservation
from tcsm.server.map import MapSettings, SemanticMap
from tcsm.server.objects import find_objects
from tcsm.server.store import Store

SETTINGS = MapSettings(voxel_size_m=0.1)


def cube(origin, size, label, confidence=0.9):
    grid = np.stack(np.meshgrid(*[np.arange(size)] * 3, indexing="ij"), -1).reshape(-1, 3) + np.asarray(origin)
    return grid.astype(np.int32), np.full(len(grid), label, np.uint16), np.full(len(grid), confidence)


def observation(parts, agent_id="robot-1", agent_seq=0) -> VoxelObservation:
    index = np.concatenate([p[0] for p in parts])
    return VoxelObservation(
        voxel_index=index, class_id=np.concatenate([p[1] for p in parts]), n=np.ones(len(index), np.uint32),
        first_confidence=np.concatenate([p[2] for p in parts]), rest_weighted=np.zeros(len(index)),
        voxel_size_m=SETTINGS.voxel_size_m, rule=SETTINGS.rule, gamma=SETTINGS.gamma, agent_id=agent_id,
        agent_seq=agent_seq)


def test_components_per_class_with_26_connectivity_and_filters():
    semantic_map = SemanticMap(SETTINGS)
    semantic_map.integrate(observation([
        cube((0, 0, 0), 3, 3), cube((3, 3, 3), 2, 3),  # touch at a corner: one object of 27 + 8
        cube((10, 0, 0), 2, 3),                          # a second object of class 3
        cube((0, 10, 0), 2, 5, confidence=0.2),          # below min_confidence: no object
        cube((20, 0, 0), 1, 5),                          # 1 voxel < min_voxels
    ]))
    objects = find_objects(semantic_map, min_confidence=0.3, min_voxels=3)
    assert [(o.label, o.voxels) for o in objects] == [(3, 35), (3, 8)]
    big = objects[0]
    assert big.bbox_min_W == pytest.approx([0, 0, 0]) and big.bbox_max_W == pytest.approx([0.5, 0.5, 0.5])
    assert big.max_confidence == pytest.approx(0.9) and big.first_seen_seq == big.last_seen_seq == 1
    assert objects[1].centroid_W == pytest.approx([1.1, 0.1, 0.1])


def test_inventory_persists_ids_first_seen_and_agents_across_checkpoints(tmp_path):
    path = tmp_path / "tcsm.db"
    with Store(path) as store:
        store.create_map("home", SETTINGS)
        tv, sofa = store.register_labels("home", ["tv_monitor", "sofa"])
        store.ingest("home", observation([cube((0, 0, 0), 3, tv)], "robot-1", 0))
        store.checkpoint()
        (first,) = store.objects("home", "tv_monitor")
        # Another robot sees the TV again, a little further, and a sofa.
        store.ingest("home", observation([cube((2, 0, 0), 3, tv), cube((10, 10, 0), 3, sofa)], "robot-2", 0))
        store.checkpoint()
        (again,) = store.objects("home", "tv_monitor")
        assert again.object_id == first.object_id and again.first_seen_seq == 1 and again.last_seen_seq == 2
        assert again.agents == ["robot-1", "robot-2"] and again.voxels == 27 + 18
    with Store(path) as store:  # loaded back from the table
        assert [o.object_id for o in store.objects("home", "tv_monitor")] == [first.object_id]
        assert store.labels("home") == {tv: "tv_monitor", sofa: "sofa"}
    rows = list(sqlite_utils.Database(path).query("select label, voxels, agents from objects order by label"))
    assert rows == [{"label": "sofa", "voxels": 27, "agents": '["robot-2"]'},
                    {"label": "tv_monitor", "voxels": 45, "agents": '["robot-1", "robot-2"]'}]


def test_the_store_refuses_class_ids_that_are_not_registered_labels(tmp_path):
    # The store checks the vocabulary for every transport: a raw class id would otherwise be
    # stored nameless, and take the name registered for that id later.
    with Store(tmp_path / "tcsm.db") as store:
        store.create_map("home", SETTINGS)
        with pytest.raises(ObservationError, match=r"class id\(s\) 7 are not registered labels of map 'home'"):
            store.ingest("home", observation([cube((0, 0, 0), 2, 7)]))
        assert store.read("home", lambda m: (m.seq, m.n_voxels)) == (0, 0)  # nothing logged or applied
        ids = store.register_labels("home", ["refrigerator", "sink", "refrigerator"])
        assert ids[0] == ids[2] and ids[1] == ids[0] + 1
        assert store.ingest("home", observation([cube((0, 0, 0), 2, ids[1])])).seq == 1
        assert store.register_labels("home", ["sink"]) == [ids[1]]
        with pytest.raises(ValueError, match="non-empty string"):
            store.register_labels("home", [""])

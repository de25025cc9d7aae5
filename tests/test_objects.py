"""The object inventory: connected components per class, kept in the store's `objects` table."""

from __future__ import annotations

import statistics
import threading
import time

import numpy as np
import pytest
import sqlite_utils
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from tcsm.schemas import ObservationError, VoxelObservation
from tcsm.schemas.voxels import MAX_VOXEL_COORD, MIN_VOXEL_COORD, pack_keys
from tcsm.server import reference
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings
from tcsm.server.objects import (
    MapObject,
    ObjectInventory,
    carry_over,
    find_objects,
    link_components,
    overlapping_pairs,
)
from tcsm.server.store import Store

SETTINGS = MapSettings(voxel_size_m=0.1)


def cube(origin, size, label, confidence=0.9):
    grid = np.stack(np.meshgrid(*[np.arange(size)] * 3, indexing="ij"), -1).reshape(
        -1, 3
    ) + np.asarray(origin)
    return (
        grid.astype(np.int32),
        np.full(len(grid), label, np.uint16),
        np.full(len(grid), confidence),
    )


def observation(parts, agent_id="robot-1", agent_seq=0) -> VoxelObservation:
    index = np.concatenate([p[0] for p in parts])
    return VoxelObservation(
        voxel_index=index,
        class_id=np.concatenate([p[1] for p in parts]),
        n=np.ones(len(index), np.uint32),
        first_confidence=np.concatenate([p[2] for p in parts]),
        rest_weighted=np.zeros(len(index)),
        voxel_size_m=SETTINGS.voxel_size_m,
        rule=SETTINGS.rule,
        gamma=SETTINGS.gamma,
        agent_id=agent_id,
        agent_seq=agent_seq,
    )


def test_components_per_class_and_filters():
    semantic_map = SemanticMap(SETTINGS)
    semantic_map.integrate(
        observation(
            [
                cube((0, 0, 0), 3, 3),
                cube((3, 3, 3), 2, 3),  # touch at a corner: one object of 27 + 8
                cube((10, 0, 0), 2, 3),  # a second object of class 3
                cube((0, 10, 0), 2, 5, confidence=0.2),  # below min_confidence: no object
                cube((20, 0, 0), 1, 5),  # 1 voxel < min_voxels
            ]
        )
    )
    objects = find_objects(semantic_map, min_confidence=0.3, min_voxels=3)
    assert [(o.label, o.voxels) for o in objects] == [(3, 35), (3, 8)]
    big = objects[0]
    assert big.bbox_min_W == pytest.approx([0, 0, 0]) and big.bbox_max_W == pytest.approx(
        [0.5, 0.5, 0.5]
    )
    assert big.max_confidence == pytest.approx(0.9) and big.first_seen_seq == big.last_seen_seq == 1
    assert objects[1].centroid_W == pytest.approx([1.1, 0.1, 0.1])


_voxels = st.lists(
    st.tuples(st.integers(-6, 6), st.integers(-6, 6), st.integers(-3, 3), st.integers(0, 2)),
    max_size=120,
    unique_by=lambda v: v[:3],
)


@given(
    _voxels,
    st.integers(1, 4),
    st.sampled_from(
        [
            (0, 0, 0),
            (MIN_VOXEL_COORD, MAX_VOXEL_COORD - 6, 0),
            (MAX_VOXEL_COORD - 6, MIN_VOXEL_COORD + 6, MAX_VOXEL_COORD - 3),
        ]
    ),
)
@settings(max_examples=300, deadline=None)
def test_objects_link_voxels_of_one_class_within_reach_as_the_literal_definition_does(
    voxels, reach, corner
):
    # Near the key space's edges too, where a neighbour's coordinate would leave it.
    index = np.array([v[:3] for v in voxels], np.int32).reshape(-1, 3) + np.array(corner, np.int32)
    label = np.array([v[3] for v in voxels], np.uint16)
    component = np.empty(len(index), np.int64)
    count = link_components(
        np.sort(pack_keys(index)), np.argsort(pack_keys(index)), label, reach, component
    )
    expected = reference.components(index, label, reach)
    assert component.tolist() == expected and count == len(set(expected))


def test_with_a_reach_of_3_a_gap_of_two_voxels_is_one_object_and_three_are_two():
    semantic_map = SemanticMap(SETTINGS)
    # 2 empty columns
    semantic_map.integrate(
        observation(
            [
                cube((0, 0, 0), 3, 1),
                cube((5, 0, 0), 3, 1),
                cube((11, 0, 0), 3, 1),  # 3 empty columns: another object
                cube((0, 5, 0), 3, 2),
            ]
        )
    )  # another class, 2 away: another
    assert [(o.label, o.voxels) for o in find_objects(semantic_map, reach_voxels=3)] == [
        (1, 54),
        (1, 27),
        (2, 27),
    ]
    # the default: 26-connectivity
    assert [o.voxels for o in find_objects(semantic_map)] == [27, 27, 27, 27]
    with pytest.raises(ValueError, match="reach_voxels"):
        ObjectInventory(SETTINGS.voxel_size_m, reach_voxels=9)


def test_inventory_persists_ids_first_seen_and_agents_across_checkpoints(tmp_path):
    path = tmp_path / "tcsm.db"
    with Store(path) as store:
        store.create_map("home", SETTINGS)
        tv, sofa = store.register_labels("home", ["tv_monitor", "sofa"])
        store.ingest("home", observation([cube((0, 0, 0), 3, tv)], "robot-1", 0))
        store.checkpoint()
        (first,) = store.objects("home", "tv_monitor")
        # Another robot sees the TV again, a little further, and a sofa.
        store.ingest(
            "home", observation([cube((2, 0, 0), 3, tv), cube((10, 10, 0), 3, sofa)], "robot-2", 0)
        )
        store.checkpoint()
        (again,) = store.objects("home", "tv_monitor")
        assert (
            again.object_id == first.object_id
            and again.first_seen_seq == 1
            and again.last_seen_seq == 2
        )
        assert again.agents == ["robot-1", "robot-2"] and again.voxels == 27 + 18
    with Store(path) as store:  # loaded back from the table
        assert [o.object_id for o in store.objects("home", "tv_monitor")] == [first.object_id]
        assert store.labels("home") == {tv: "tv_monitor", sofa: "sofa"}
    rows = list(
        sqlite_utils.Database(path).query(
            "select label, voxels, agents from objects order by label"
        )
    )
    assert rows == [
        {"label": "sofa", "voxels": 27, "agents": '["robot-2"]'},
        {"label": "tv_monitor", "voxels": 45, "agents": '["robot-1", "robot-2"]'},
    ]


def test_the_store_refuses_class_ids_that_are_not_registered_labels(tmp_path):
    # The store checks the vocabulary for every transport: a raw class id would otherwise be
    # stored nameless, and take the name registered for that id later.
    with Store(tmp_path / "tcsm.db") as store:
        store.create_map("home", SETTINGS)
        with pytest.raises(
            ObservationError, match=r"class id\(s\) 7 are not registered labels of map 'home'"
        ):
            store.ingest("home", observation([cube((0, 0, 0), 2, 7)]))
        # nothing logged or applied
        assert store.read("home", lambda m: (m.seq, m.n_voxels)) == (0, 0)
        ids = store.register_labels("home", ["refrigerator", "sink", "refrigerator"])
        assert ids[0] == ids[2] and ids[1] == ids[0] + 1
        assert store.ingest("home", observation([cube((0, 0, 0), 2, ids[1])])).seq == 1
        assert store.register_labels("home", ["sink"]) == [ids[1]]
        with pytest.raises(ValueError, match="non-empty string"):
            store.register_labels("home", [""])


# ---------------------------------------------------------------- the incremental inventory
def _stats(objects):
    """Objects as comparable tuples (sums in another order differ in the last bits); not their
    ids, first-seen seqs and agents, which carry over from the objects they replace."""
    return sorted(
        (
            o.label,
            o.voxels,
            *np.round(o.centroid_W, 9),
            *np.round(o.bbox_min_W, 9),
            *np.round(o.bbox_max_W, 9),
            round(o.mean_confidence, 9),
            round(o.max_confidence, 6),
            o.last_seen_seq,
            tuple(o.voxel_seqs.tolist()),
        )
        for o in objects
    )


def _overlap_counts(current, previous, margin_m):
    """Per current object how many previous ones of its class its box overlaps (grown by the
    margin), and per previous one how many current ones: each with each, as plainly as can be."""
    mine, theirs = [0] * len(current), [0] * len(previous)
    for k, new in enumerate(current):
        for m, old in enumerate(previous):
            if (
                new.label == old.label
                and np.all(new.bbox_min_W <= old.bbox_max_W + margin_m)
                and np.all(old.bbox_min_W - margin_m <= new.bbox_max_W)
            ):
                mine[k] += 1
                theirs[m] += 1
    return mine, theirs


def _check_ids(inventory, before, next_id_before, expected):
    """The inventory's ids after an update against the reference semantics: `carry_over` of the
    objects from scratch (`expected`, in listing order) against the objects before the update.
    Where no object overlaps two and none is overlapped twice (no merge, split or contest: then
    the order of matching decides, and the inventory, which matches only the objects an update
    found against those they replace, may differ from matching the whole map), ids, first-seen
    seqs and agents are the reference's exactly; in every case ids are unique, old or new, and
    an object is never younger nor seen by fewer agents than its voxels say."""
    got = inventory.objects()
    ids = [o.object_id for o in got]
    assert len(set(ids)) == len(ids)
    old_ids = {o.object_id for o in before}
    assert all(i in old_ids or next_id_before <= i < inventory.next_id for i in ids)
    # The objects from scratch in the inventory's order (find_objects breaks ties of size by pool
    # order, the inventory by smallest voxel key): the order carry_over hands ids out in.
    scratch: dict[tuple, list[MapObject]] = {}
    for o in expected:
        scratch.setdefault(_stats([o])[0], []).append(o)
    expected = [scratch[_stats([o])[0]].pop() for o in got]
    for o, fresh in zip(got, expected, strict=True):
        assert o.first_seen_seq <= fresh.first_seen_seq and set(fresh.agents) <= set(o.agents)
    mine, theirs = _overlap_counts(expected, before, SETTINGS.voxel_size_m)
    if max(mine + theirs, default=0) <= 1:
        assert (
            reference.carry_over(expected, before, SETTINGS.voxel_size_m, next_id_before)
            == inventory.next_id
        )
        assert sorted((o.object_id, o.first_seen_seq, tuple(o.agents)) for o in got) == sorted(
            (o.object_id, o.first_seen_seq, tuple(o.agents)) for o in expected
        )
        return True
    return False


# Each observation is a few voxels near a random corner of an 18^3 box around the origin (27
# blocks), so it changes a block or a few and leaves the rest: components cross block faces, and
# with three labels and confidences either side of the inventory's 0.3 voxels join, leave and change
# label (merging and splitting components) as observations pile up.
_offset = st.tuples(
    st.integers(0, 3),
    st.integers(0, 3),
    st.integers(0, 3),
    st.integers(0, 2),
    st.sampled_from([0.1, 0.25, 0.5, 0.9]),
)
_observation = st.tuples(
    st.tuples(*[st.integers(-9, 5)] * 3),
    st.lists(_offset, min_size=1, max_size=30, unique_by=lambda v: v[:3]),
)
_observations = st.lists(_observation, min_size=1, max_size=25)


@given(_observations, st.sampled_from([1, 3, 8]), st.data())
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_the_incremental_inventory_equals_the_components_from_scratch(batches, reach, data):
    semantic_map = SemanticMap(SETTINGS)
    inventory = ObjectInventory(SETTINGS.voxel_size_m, reach_voxels=reach)
    agent_of, exact = {}, []
    for k, (corner, batch) in enumerate(batches):
        index = np.array([v[:3] for v in batch], np.int32) + np.array(corner, np.int32)
        obs = VoxelObservation(
            voxel_index=index,
            class_id=np.array([v[3] for v in batch], np.uint16),
            n=np.ones(len(batch), np.uint32),
            first_confidence=np.array([v[4] for v in batch]),
            rest_weighted=np.zeros(len(batch)),
            voxel_size_m=SETTINGS.voxel_size_m,
            rule=SETTINGS.rule,
            gamma=SETTINGS.gamma,
            agent_id=f"robot-{k % 2}",
            agent_seq=k,
        )
        agent_of[semantic_map.integrate(obs).seq] = obs.agent_id
        if data.draw(st.booleans(), label="bring the inventory up to date now"):
            before, next_id_before = inventory.objects(), inventory.next_id
            changes = inventory.changes_since(semantic_map)
            inventory.update(*changes, agents_of=lambda seqs: {s: agent_of[s] for s in seqs})
            expected = find_objects(semantic_map, reach_voxels=reach)
            for o in expected:
                o.agents = sorted({agent_of[int(s)] for s in o.voxel_seqs})
            assert _stats(inventory.objects()) == _stats(expected)
            exact.append(_check_ids(inventory, before, next_id_before, expected))
            assert inventory.seq == semantic_map.seq
            assert inventory.changes_since(semantic_map) is None
            # one class's listing is the whole one's part
            for label in {o.label for o in expected} | {7}:
                assert inventory.objects(label) == [
                    o for o in inventory.objects() if o.label == label
                ]
    event(f"updates whose ids were checked exactly: {sum(exact)} of {len(exact)}")
    # And in find_objects' order: classes in id order, largest first.
    changes = inventory.changes_since(semantic_map)
    if changes is not None:
        inventory.update(*changes)
    listed = [(o.label, -o.voxels) for o in inventory.objects()]
    assert listed == sorted(listed)


def test_the_inventory_merges_across_a_block_face_and_splits_again():
    # The old object lies wholly in block 0; the voxels that join it (then cut it) are in block 1.
    semantic_map = SemanticMap(SETTINGS)
    inventory = ObjectInventory(SETTINGS.voxel_size_m)
    steps = [
        [cube((5, 0, 0), 3, 1)],
        [cube((8, 0, 0), 2, 1)],
        [cube((8, 0, 0), 1, 2)],
        [cube((8, 0, 0), 2, 2), cube((10, 0, 0), 2, 1)],
    ]
    for k, parts in enumerate(steps):
        semantic_map.integrate(observation(parts, agent_seq=k))
        inventory.update(*inventory.changes_since(semantic_map))
        assert _stats(inventory.objects()) == _stats(find_objects(semantic_map)), f"after step {k}"


def test_ids_live_on_the_components_through_a_merge_and_a_split_and_far_objects_are_left_alone():
    semantic_map = SemanticMap(SETTINGS)
    inventory = ObjectInventory(SETTINGS.voxel_size_m)
    agent_of = {}

    def step(parts, agent_id):
        agent_of[semantic_map.integrate(observation(parts, agent_id, len(agent_of))).seq] = agent_id
        inventory.update(
            *inventory.changes_since(semantic_map),
            agents_of=lambda seqs: {s: agent_of[s] for s in seqs},
        )
        return sorted(inventory.objects(1), key=lambda o: o.centroid_W[0])  # class 1, along x

    (a,) = step([cube((0, 0, 0), 3, 1), cube((40, 40, 0), 3, 2)], "robot-1")  # A, and F far away
    (far,) = inventory.objects(2)
    assert (a.object_id, far.object_id) == (1, 2)
    # B beside A (their boxes touch): a new object
    a_again, b = step([cube((4, 0, 0), 3, 1)], "robot-2")
    assert (a_again.object_id, b.object_id, b.first_seen_seq) == (1, 3, 2)
    assert inventory.objects(2)[0] is far  # outside the change: the very object, no work
    # One voxel (confidence 0.5) bridges A and B: one object, with the older one's id and first
    # seen.
    (merged,) = step(
        [(np.array([[3, 0, 0]], np.int32), np.array([1], np.uint16), np.array([0.5]))], "robot-3"
    )
    assert (merged.object_id, merged.first_seen_seq, merged.voxels) == (1, 1, 55)
    assert merged.agents == ["robot-1", "robot-2", "robot-3"]
    # The bridge turns to class 2 (a single voxel, no object): A keeps the id, B is new again.
    parts = step(
        [(np.array([[3, 0, 0]], np.int32), np.array([2], np.uint16), np.array([0.9]))], "robot-4"
    )
    assert [(o.object_id, o.first_seen_seq, o.voxels) for o in parts] == [(1, 1, 27), (4, 2, 27)]
    assert parts[0].agents == ["robot-1", "robot-2", "robot-3"] and parts[1].agents == ["robot-2"]
    assert inventory.objects(2)[0] is far and inventory.next_id == 5


def test_a_checkpoint_writes_the_changed_objects_rows_and_deletes_the_gone_ones(tmp_path):
    path = tmp_path / "tcsm.db"

    def rows():
        return sorted(
            (r["object_id"], r["label"], r["voxels"])
            for r in sqlite_utils.Database(path).query(
                "select object_id, label, voxels from objects"
            )
        )

    def listed(store):
        names = store.labels("home")
        return sorted(
            (o.object_id, names[o.label], o.voxels) for o in store.live_objects("home")[0]
        )

    with Store(path) as store:
        store.create_map("home", SETTINGS)
        tv, sofa = store.register_labels("home", ["tv_monitor", "sofa"])
        store.ingest(
            "home",
            observation([cube((0, 0, 0), 3, tv, 0.5), cube((40, 0, 0), 2, sofa)], "robot-1", 0),
        )
        store.checkpoint()
        assert rows() == listed(store) == [(1, "tv_monitor", 27), (2, "sofa", 8)]
        # The TV's voxels turn into a sofa: its row goes, a new object's comes; the far sofa is
        # kept.
        store.ingest("home", observation([cube((0, 0, 0), 3, sofa, 0.9)], "robot-1", 1))
        store.checkpoint()
        assert rows() == listed(store) == [(2, "sofa", 8), (3, "sofa", 27)]
    with Store(path) as store:  # after a restart the inventory takes the checkpoint's ids again
        assert listed(store) == [(2, "sofa", 8), (3, "sofa", 27)]
        # the far sofa grows
        store.ingest("home", observation([cube((40, 2, 0), 2, sofa)], "robot-2", 0))
        store.checkpoint()
        assert rows() == listed(store) == [(2, "sofa", 16), (3, "sofa", 27)]


def test_the_inventory_starts_again_for_a_reloaded_map():
    semantic_map = SemanticMap(SETTINGS)
    semantic_map.integrate(observation([cube((0, 0, 0), 3, 1)]))
    inventory = ObjectInventory(SETTINGS.voxel_size_m)
    inventory.update(*inventory.changes_since(semantic_map))
    reloaded = SemanticMap(SETTINGS)
    reloaded.integrate(observation([cube((20, 0, 0), 2, 2)]))
    inventory.update(*inventory.changes_since(reloaded))
    assert [(o.label, o.voxels) for o in inventory.objects()] == [(2, 8)]


def test_objects_at_another_confidence_are_bounded_and_the_kept_inventory_is_not(tmp_path):
    from tcsm.schemas import api
    from tcsm.server.service import Invalid, MapService

    with Store(tmp_path / "tcsm.db") as store:
        store.create_map("home", SETTINGS)
        (tv,) = store.register_labels("home", ["tv_monitor"])
        store.ingest("home", observation([cube((0, 0, 0), 3, tv)]))  # 27 voxels
        service = MapService(store, max_query_voxels=20)
        with pytest.raises(
            Invalid, match=r"from 27 voxels, more than the limit of 20 \(setting max_query_voxels\)"
        ):
            service.objects("home", api.ObjectsQuery(min_confidence=0.5))
        # the default: kept up to date, no bound needed
        answer = service.objects("home", api.ObjectsQuery())
        assert [o.voxels for o in answer.objects] == [27] and answer.seq == 1
        assert [
            o.voxels
            for o in MapService(store).objects("home", api.ObjectsQuery(min_confidence=0.5)).objects
        ] == [27]


# ---------------------------------------------------------------- carry_over
def _box_object(label, low, size, first_seen, object_id=None, agents=()):
    low = np.asarray(low, np.float64) * 0.1
    return MapObject(
        label=label,
        centroid_W=low,
        bbox_min_W=low,
        bbox_max_W=low + np.asarray(size) * 0.1,
        mean_confidence=0.5,
        max_confidence=0.5,
        voxels=1,
        first_seen_seq=first_seen,
        last_seen_seq=first_seen,
        voxel_seqs=np.zeros(0, np.uint32),
        agents=list(agents),
        object_id=object_id,
    )


_box = st.tuples(
    st.integers(0, 2),
    st.tuples(*[st.integers(-20, 20)] * 3),
    st.tuples(*[st.integers(0, 6)] * 2, st.sampled_from([0, 1, 3, 40])),
    st.integers(1, 9),
)


@given(st.lists(_box, max_size=40), st.lists(_box, max_size=40), st.sampled_from([0.0, 0.05, 0.3]))
@settings(max_examples=150, deadline=None)
def test_carry_over_by_grid_gives_the_quadratic_ones_ids(current, previous, margin_m):
    old = [
        _box_object(label, low, size, first, object_id=100 + k, agents=[f"a{k % 3}"])
        for k, (label, low, size, first) in enumerate(previous)
    ]

    def fresh():
        return [
            _box_object(label, low, size, first + 5, agents=[f"b{k % 2}"])
            for k, (label, low, size, first) in enumerate(current)
        ]

    fast, slow = fresh(), fresh()
    assert carry_over(fast, old, margin_m, 500) == reference.carry_over(slow, old, margin_m, 500)
    assert [(o.object_id, o.first_seen_seq, o.agents) for o in fast] == [
        (o.object_id, o.first_seen_seq, o.agents) for o in slow
    ]


def test_overlapping_pairs_finds_a_box_too_big_for_the_grid():
    small = np.array([[0.0, 0, 0], [5, 5, 5]]), np.array([[0.1, 0.1, 0.1], [5.1, 5.1, 5.1]])
    big = np.array([[-100.0, -100, -100]]), np.array([[100.0, 100, 100]])
    pairs = overlapping_pairs(*small, *big, np.zeros(2, int), np.zeros(1, int))
    assert pairs.tolist() == [[0, 0], [1, 0]]
    # another label
    assert overlapping_pairs(*small, *big, np.zeros(2, int), np.ones(1, int)).tolist() == []


# ---------------------------------------------------------------- readers never stall the writer
@pytest.mark.slow
def test_ingest_latency_stays_near_alone_while_objects_los_and_checkpoints_run(tmp_path):
    # A noisy map of 300k voxels and 10k objects: before issue 15, the objects query computed every
    # component under the map's lock (about a second here) and a checkpoint did that and encoded
    # every changed block in the writer thread, so a small observation waited up to both: its
    # median latency rose about 4000 times (2457 ms vs 0.6 ms, measured with this test on the old
    # code). Now they copy what they need under the lock (a snapshot: milliseconds) and compute
    # after; only the checkpoint's transaction runs in the writer. The bound, 20x, is what the
    # writer still shares with three busy readers in one process on two cores: the GIL (each of an
    # ingest's four or so hand-offs between threads waits up to the 1 ms switch interval, against
    # an ingest of 0.6-0.8 ms alone here) and the snapshots' copies; measured 5-17x on this shared
    # machine, so 20x passes the new code and fails the old two hundredfold.
    from tcsm.bench.noisy import build_noisy_map, ingest_latencies_ms, small_observations
    from tcsm.schemas import api
    from tcsm.server.service import MapService

    with Store(
        tmp_path / "tcsm.db", checkpoint_every_observations=10**9, checkpoint_every_s=10**9
    ) as store:
        build_noisy_map(store, "noisy", 300_000)
        service = MapService(store)
        store.checkpoint("noisy")
        probes = small_observations(200, seed=1)
        ingest_latencies_ms(store, "noisy", [next(probes) for _ in range(3)])  # warm
        alone = ingest_latencies_ms(store, "noisy", [next(probes) for _ in range(30)])
        rng = np.random.default_rng(2)
        los = api.LosRequest(
            dims="3d",
            origins=(rng.uniform(0.1, 9.0, (300, 3)) * [1, 1, 0.2]).tolist(),
            targets=(rng.uniform(0.1, 9.0, (300, 3)) * [1, 1, 0.2]).tolist(),
        )
        stop, started = threading.Event(), [threading.Event() for _ in range(3)]
        runs = [0, 0, 0]
        errors = []

        def loop(k, work):
            try:
                while not stop.is_set():
                    started[k].set()
                    work()
                    runs[k] += 1
            except Exception as error:  # noqa: BLE001 - reported by the test below
                errors.append(error)
                started[k].set()

        heavy = [
            lambda: store.live_objects("noisy") and store.live_objects("noisy", min_confidence=0.5),
            lambda: service.los("noisy", los),
            lambda: store.checkpoint("noisy"),
        ]
        threads = [threading.Thread(target=loop, args=(k, work)) for k, work in enumerate(heavy)]
        for thread in threads:
            thread.start()
        try:
            assert all(event.wait(timeout=120) for event in started)
            during = []
            for obs in [next(probes) for _ in range(30)]:
                during += ingest_latencies_ms(store, "noisy", [obs])
                time.sleep(0.02)  # spread the probes over the readers' work
        finally:
            stop.set()
            for thread in threads:
                thread.join(timeout=300)
        assert not errors
        # they really ran beside the probes
        assert min(runs) >= 1, f"the heavy readers ran {runs} times"
        ratio = statistics.median(during) / statistics.median(alone)
        assert ratio < 20, (
            f"ingest median {statistics.median(during):.1f} ms beside the readers vs "
            f"{statistics.median(alone):.1f} ms alone"
        )

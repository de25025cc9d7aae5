"""The fast map against the literal reference implementation (docs/ARCHITECTURE.md "The TCSM
update")."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tcsm.schemas import UNLABELED, Frame, Intrinsics, ObservationError, VoxelObservation
from tcsm.schemas.camera import quaternion_to_rotation
from tcsm.server import reduction
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings, TooManyVoxels
from tcsm.server.reduction import reduce_frame
from tcsm.server.reference import ReferenceMap

TOLERANCE = 1e-5
CLASSES = [0, 1, 2, 3, 7, 300, UNLABELED]


# Frames whose pixels all land in the one 10 m voxel (0, 0, 0): the camera sits at (5, 5, 0).
ONE_VOXEL_M = 10.0
INSIDE = [5.0, 5.0, 1.0]
T_INSIDE = np.eye(4)
T_INSIDE[:3, 3] = [5.0, 5.0, 0.0]


def make_frame(depth, labels, confidences, T_W_S=T_INSIDE, intrinsics=None, agent_seq=0, **kwargs):
    height, width = depth.shape
    if intrinsics is None:
        intrinsics = Intrinsics(
            fx=width, fy=width, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height
        )
    return Frame(
        depth=depth,
        labels=labels,
        confidences=confidences,
        intrinsics=intrinsics,
        T_W_S=T_W_S,
        agent_id="robot-1",
        agent_seq=agent_seq,
        stamp_s=0.0,
        **kwargs,
    )


@st.composite
def poses(draw):
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(q / np.linalg.norm(q))
    T[:3, 3] = draw(st.lists(st.floats(-3, 3), min_size=3, max_size=3))
    return T


@st.composite
def frames(draw, height, width, agent_seq=0):
    n = height * width
    depth_values = draw(
        st.lists(
            st.one_of(st.floats(0.0, 4.0), st.sampled_from([0.0, math.nan, math.inf, 0.05, 12.0])),
            min_size=n,
            max_size=n,
        )
    )
    depth = np.array(depth_values, dtype=np.float32).reshape(height, width)
    if draw(st.booleans()):
        depth = np.nan_to_num(depth * 1000.0, nan=0.0, posinf=0.0).clip(0, 65535).astype(np.uint16)
    labels = np.array(
        draw(st.lists(st.sampled_from(CLASSES), min_size=n, max_size=n)), dtype=np.uint16
    ).reshape(height, width)
    if draw(st.booleans()):
        confidences = np.array(
            draw(st.lists(st.integers(0, 255), min_size=n, max_size=n)), dtype=np.uint8
        ).reshape(height, width)
    else:
        confidences = np.array(
            draw(st.lists(st.floats(0.0, 1.0, width=32), min_size=n, max_size=n)), dtype=np.float32
        ).reshape(height, width)
    # Long focal lengths crowd many pixels into one voxel (several classes per voxel, repeated
    # classes); short ones spread them over many voxels.
    intrinsics = Intrinsics(
        fx=draw(st.floats(1.0, 300.0)),
        fy=draw(st.floats(1.0, 300.0)),
        cx=draw(st.floats(-1.0, width)),
        cy=draw(st.floats(-1.0, height)),
        width=width,
        height=height,
    )
    return make_frame(depth, labels, confidences, draw(poses()), intrinsics, agent_seq=agent_seq)


def assert_same_as_reference(fast: SemanticMap, reference: ReferenceMap) -> None:
    assert fast.n_voxels == len(reference.voxels)
    assert fast.seq == reference.seq
    for index, expected in reference.voxels.items():
        got = fast.voxel_by_index(index)
        assert got is not None, f"voxel {index} missing"
        assert got.hits == expected.hits
        assert got.last_seq == expected.last_seq
        assert set(got.classes) == set(expected.classes), (index, got.classes, expected.classes)
        for s, c in expected.classes.items():
            assert abs(got.classes[s] - c) <= TOLERANCE, (index, s, got.classes[s], c)
        ranked = sorted(expected.classes.values(), reverse=True)
        if len(ranked) < 2 or ranked[0] - ranked[1] > TOLERANCE:  # else argmax is a near-tie
            assert got.label == expected.label
    cloud = fast.voxels()
    assert len(cloud) == fast.n_voxels
    for index, label in zip(map(tuple, cloud.index.tolist()), cloud.label.tolist(), strict=True):
        assert index in reference.voxels
        if label != UNLABELED:
            assert label in reference.voxels[index].classes
    assert_counts_kept(fast)


def assert_counts_kept(fast: SemanticMap) -> None:
    """The counts the map keeps as it changes are those of its voxels' labels, counted afresh."""
    labels = fast.voxels().label
    values, numbers = np.unique(labels[labels != UNLABELED], return_counts=True)
    assert fast.counts().per_class == dict(zip(values.tolist(), numbers.tolist(), strict=True))


SETTINGS = st.fixed_dictionaries(
    {
        "voxel_size_m": st.sampled_from([0.1, 0.25, 0.5, 1.0]),
        "rule": st.sampled_from(["weighted", "replace"]),
        "gamma": st.floats(0.01, 1.0),
        "free_space": st.just("off"),  # the paper's update (free space: tests/test_free_space.py)
        # mostly every label kept: these random depths are edges nearly everywhere
        # (tests/test_depth_edges.py)
        "depth_edge_ratio": st.sampled_from([0.0, 0.0, 0.0, 0.05, 1.0]),
    }
)


@pytest.mark.parametrize(
    "as_voxel_observations", [False, True], ids=["frames", "voxel-observations"]
)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=st.data(),
    map_settings=SETTINGS,
    height=st.integers(1, 6),
    width=st.integers(1, 8),
    count=st.integers(1, 3),
)
def test_fast_map_matches_reference(
    as_voxel_observations, data, map_settings, height, width, count
):
    # 7 classes < max_classes = 8: no eviction, so frames and their voxel observations must both
    # match the per-pixel reference exactly.
    fast = SemanticMap(MapSettings(max_classes=8, **map_settings), initial_voxels=16)
    reference = ReferenceMap(max_classes=8, **map_settings)
    for agent_seq in range(count):
        frame = data.draw(frames(height, width, agent_seq))
        fast.integrate(
            VoxelObservation.from_frame(frame, **map_settings) if as_voxel_observations else frame
        )
        reference.integrate(frame)
    assert_same_as_reference(fast, reference)


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(), height=st.integers(1, 5), width=st.integers(1, 6), max_classes=st.integers(1, 4)
)
def test_eviction_per_pixel_matches_reference(data, height, width, max_classes):
    # Confidences on a coarse grid and gamma = 1/2 keep every value exact in float32, so the
    # eviction order (lowest confidence, ties to the larger class id) is decided identically.
    n = height * width
    labels = np.array(
        data.draw(st.lists(st.sampled_from(CLASSES), min_size=n, max_size=n)), dtype=np.uint16
    ).reshape(height, width)
    confidences = (
        np.array(data.draw(st.lists(st.integers(0, 4), min_size=n, max_size=n)), dtype=np.float32)
        / 4
    ).reshape(height, width)
    frame = make_frame(np.full((height, width), 1.0, np.float32), labels, confidences)
    fast = SemanticMap(
        voxel_size_m=ONE_VOXEL_M, gamma=0.5, max_classes=max_classes, initial_voxels=16
    )
    reference = ReferenceMap(voxel_size_m=ONE_VOXEL_M, gamma=0.5, max_classes=max_classes)
    fast.integrate(frame)
    reference.integrate(frame)
    assert_same_as_reference(fast, reference)
    assert all(len(fast.voxel_by_index(i).classes) <= max_classes for i in reference.voxels)


def test_every_pixel_invalid_changes_nothing_but_seq():
    depth = np.array([[0.0, np.nan, np.inf, 0.01, 50.0, -1.0]], dtype=np.float32)
    frame = make_frame(depth, np.zeros((1, 6), np.uint16), np.ones((1, 6), np.float32))
    fast = SemanticMap()
    result = fast.integrate(frame)
    assert (result.seq, result.valid_pixels, result.voxels_updated, fast.n_voxels) == (1, 0, 0, 0)
    assert fast.voxels().index.shape == (0, 3)
    assert fast.changed_blocks().shape == (0, 3)


def test_one_valid_pixel_creates_one_voxel_in_its_block():
    depth = np.zeros((3, 3), np.float32)
    depth[1, 1] = 2.0  # the principal point: straight ahead
    labels = np.full((3, 3), 5, np.uint16)
    fast = SemanticMap(voxel_size_m=0.05)
    result = fast.integrate(
        make_frame(depth, labels, np.full((3, 3), 0.7, np.float32), T_W_S=np.eye(4))
    )
    assert (result.valid_pixels, result.voxels_created, fast.n_voxels, fast.n_blocks) == (
        1,
        1,
        1,
        1,
    )
    info = fast.voxel_at([0.0, 0.0, 2.0])
    assert info.index == (0, 0, 40)
    assert info.classes == pytest.approx({5: 0.7})
    assert info.label == 5 and info.hits == 1 and info.last_seq == 1
    assert fast.changed_blocks().tolist() == [[0, 0, 5]]
    assert fast.changed_blocks(since_seq=1).shape == (0, 3)


def test_more_classes_than_max_classes_evicts_the_weakest():
    # One voxel receives ten classes, each once, with rising confidence: the last max_classes stay.
    classes = np.arange(10, dtype=np.uint16).reshape(1, 10)
    confidences = np.linspace(0.1, 0.91, 10, dtype=np.float32).reshape(1, 10)
    frame = make_frame(np.full((1, 10), 1.0, np.float32), classes, confidences)
    for max_classes in (1, 2, 3, 8):
        fast = SemanticMap(voxel_size_m=ONE_VOXEL_M, max_classes=max_classes)
        reference = ReferenceMap(voxel_size_m=ONE_VOXEL_M, max_classes=max_classes)
        fast.integrate(frame)
        reference.integrate(frame)
        assert_same_as_reference(fast, reference)
        info = fast.voxel_at(INSIDE)
        assert sorted(info.classes) == list(range(10 - max_classes, 10))
        assert info.label == 9


def test_eviction_ties_go_to_the_larger_class_id():
    classes = np.array([[4, 9, 2]], dtype=np.uint16)
    confidences = np.array([[0.5, 0.5, 0.8]], dtype=np.float32)
    fast = SemanticMap(voxel_size_m=ONE_VOXEL_M, max_classes=2)
    fast.integrate(make_frame(np.ones((1, 3), np.float32), classes, confidences))
    assert fast.voxel_at(INSIDE).classes == pytest.approx({4: 0.5, 2: 0.8})


def test_unlabeled_pixels_update_geometry_only():
    labels = np.array([[UNLABELED, 3, UNLABELED]], dtype=np.uint16)
    fast = SemanticMap(voxel_size_m=ONE_VOXEL_M)
    fast.integrate(
        make_frame(np.ones((1, 3), np.float32), labels, np.full((1, 3), 0.9, np.float32))
    )
    info = fast.voxel_at(INSIDE)
    assert info.hits == 3 and info.classes == pytest.approx({3: 0.9})
    only_geometry = SemanticMap(voxel_size_m=ONE_VOXEL_M)
    only_geometry.integrate(
        make_frame(
            np.ones((1, 2), np.float32),
            np.full((1, 2), UNLABELED, np.uint16),
            np.ones((1, 2), np.float32),
        )
    )
    info = only_geometry.voxel_at(INSIDE)
    assert info.hits == 2 and info.classes == {} and info.label == UNLABELED
    assert only_geometry.counts().per_class == {}


def test_repeated_frames_converge_as_the_ema_says():
    gamma = 0.2
    fast = SemanticMap(voxel_size_m=ONE_VOXEL_M, gamma=gamma)
    ones = np.ones((1, 1), np.float32)
    fast.integrate(
        make_frame(ones, np.full((1, 1), 1, np.uint16), np.full((1, 1), 0.3, np.float32))
    )
    for n in range(1, 40):
        fast.integrate(
            make_frame(
                ones, np.full((1, 1), 1, np.uint16), np.full((1, 1), 0.9, np.float32), agent_seq=n
            )
        )
        expected = 0.9 + (0.3 - 0.9) * (1 - gamma) ** n  # c_n = (1-g)^n c_0 + (1 - (1-g)^n) c
        assert fast.voxel_at(INSIDE).classes[1] == pytest.approx(expected, abs=1e-6)


def test_replace_rule_keeps_only_the_last_pixel():
    labels = np.array([[1, 2, 1, 3]], dtype=np.uint16)
    confidences = np.array([[0.9, 0.8, 0.7, 0.2]], dtype=np.float32)
    fast = SemanticMap(voxel_size_m=ONE_VOXEL_M, rule="replace")
    fast.integrate(make_frame(np.ones((1, 4), np.float32), labels, confidences))
    assert fast.voxel_at(INSIDE).classes == pytest.approx({3: 0.2})


@pytest.mark.parametrize("offset_m", [0.0, -1e-9, 1e-9, -0.05, 10_000.0, -10_000.0, 9_999.987])
def test_voxel_indices_near_zero_and_far_away(offset_m):
    voxel_size_m = 0.05
    T = np.eye(4)
    T[:3, 3] = [offset_m, -offset_m, offset_m]
    depth = np.zeros((3, 3), np.float32)
    depth[1, 1] = 1.0
    fast = SemanticMap(voxel_size_m=voxel_size_m)
    reference = ReferenceMap(voxel_size_m=voxel_size_m)
    frame = make_frame(depth, np.full((3, 3), 2, np.uint16), np.ones((3, 3), np.float32), T_W_S=T)
    fast.integrate(frame)
    reference.integrate(frame)
    assert_same_as_reference(fast, reference)
    expected = tuple(math.floor(x / voxel_size_m) for x in (offset_m, -offset_m, offset_m + 1.0))
    assert list(reference.voxels) == [expected]
    centre = fast.voxels().centers_W[0]
    assert np.all(np.abs(centre - (np.array(expected) + 0.5) * voxel_size_m) < 1e-9)


def test_frames_beyond_the_key_range_are_refused():
    T = np.eye(4)
    T[0, 3] = 60_000.0  # beyond +-52 km at 5 cm voxels
    frame = make_frame(
        np.ones((1, 1), np.float32),
        np.zeros((1, 1), np.uint16),
        np.ones((1, 1), np.float32),
        T_W_S=T,
    )
    with pytest.raises(ObservationError, match="spans"):
        SemanticMap(voxel_size_m=0.05).integrate(frame)


def test_voxel_observation_for_other_settings_is_refused():
    frame = make_frame(
        np.ones((2, 2), np.float32), np.zeros((2, 2), np.uint16), np.ones((2, 2), np.float32)
    )
    observation = VoxelObservation.from_frame(frame, voxel_size_m=0.05, gamma=0.5)
    with pytest.raises(ObservationError, match="gamma=0.5"):
        SemanticMap(voxel_size_m=0.05, gamma=0.2).integrate(observation)


def test_seq_must_be_the_next_one():
    fast = SemanticMap()
    frame = make_frame(
        np.ones((1, 1), np.float32), np.zeros((1, 1), np.uint16), np.ones((1, 1), np.float32)
    )
    assert fast.integrate(frame, seq=1).seq == 1
    with pytest.raises(ValueError, match="next sequence number 2"):
        fast.integrate(frame, seq=5)


def test_pools_grow_without_changing_results():
    # Start tiny so every pool and hash table grows many times mid-frame.
    rng = np.random.default_rng(3)
    height, width = 24, 32
    depth = rng.uniform(0.5, 6.0, (height, width)).astype(np.float32)
    labels = rng.choice(np.array(CLASSES, dtype=np.uint16), (height, width))
    confidences = rng.random((height, width), dtype=np.float32)
    frame = make_frame(depth, labels, confidences)
    small = SemanticMap(voxel_size_m=0.1, max_classes=4, initial_voxels=1)
    large = SemanticMap(voxel_size_m=0.1, max_classes=4, initial_voxels=1 << 14)
    reference = ReferenceMap(voxel_size_m=0.1, max_classes=4)
    for m in (small, large, reference):
        m.integrate(frame)
    assert_same_as_reference(small, reference)
    assert small.counts() == large.counts()


def test_queries_filter_by_box_label_and_confidence():
    depth = np.ones((1, 3), np.float32)
    labels = np.array([[1, 2, 2]], dtype=np.uint16)
    confidences = np.array([[0.9, 0.3, 0.6]], dtype=np.float32)
    # pixels 1 m apart at 1 m
    intrinsics = Intrinsics(fx=1.0, fy=1.0, cx=1.0, cy=0.0, width=3, height=1)
    fast = SemanticMap(voxel_size_m=0.5)
    fast.integrate(make_frame(depth, labels, confidences, T_W_S=np.eye(4), intrinsics=intrinsics))
    assert len(fast.voxels()) == 3
    assert sorted(fast.semantic(2).index.tolist()) == [[0, 0, 2], [2, 0, 2]]
    assert fast.semantic(2, min_confidence=0.5).index.tolist() == [[2, 0, 2]]
    # voxel centres are at x = -0.75, 0.25, 1.25
    in_box = fast.voxels([-1.2, -1, 0], [0.3, 1, 2])
    assert sorted(in_box.index.tolist()) == [[-2, 0, 2], [0, 0, 2]]
    assert sorted(fast.voxels([-1.2, -1, 0], [0.2, 1, 2]).index.tolist()) == [[-2, 0, 2]]
    assert fast.counts().per_class == {1: 1, 2: 2}
    assert fast.semantic(9).index.shape == (0, 3)
    with pytest.raises(ValueError, match="label"):
        fast.semantic(UNLABELED)
    with pytest.raises(ValueError, match="min_confidence"):
        fast.voxels(min_confidence=1.5)


def test_frame_cost_does_not_scan_the_map():
    # Complexity, not wall-clock: integrating a frame touches only that frame's voxels, whatever
    # the size of the map (the kernels never iterate over the pool).
    frame = make_frame(
        np.ones((4, 4), np.float32), np.zeros((4, 4), np.uint16), np.ones((4, 4), np.float32)
    )
    fast = SemanticMap(voxel_size_m=0.05)
    bulk = VoxelObservation(
        voxel_index=np.stack(np.meshgrid(np.arange(100), np.arange(100), np.arange(-60, -50)), -1)
        .reshape(-1, 3)
        .astype(np.int32),
        class_id=np.zeros(100_000, np.uint16),
        n=np.ones(100_000, np.uint32),
        first_confidence=np.full(100_000, 0.5),
        rest_weighted=np.zeros(100_000),
        voxel_size_m=0.05,
        rule="weighted",
        gamma=0.2,
        agent_id="bulk",
        agent_seq=0,
    )
    fast.integrate(bulk)
    result = fast.integrate(frame)
    assert result.voxels_updated <= 16
    assert fast.n_voxels == 100_000 + result.voxels_created


def test_non_contiguous_and_big_endian_arrays_integrate_like_plain_ones():
    rng = np.random.default_rng(7)
    depth = rng.uniform(0.5, 3.0, (8, 12)).astype(np.float32)
    labels = rng.integers(0, 4, (8, 12)).astype(np.uint16)
    confidences = rng.random((8, 12), dtype=np.float32)
    plain = SemanticMap(voxel_size_m=0.1)
    plain.integrate(make_frame(depth, labels, confidences, T_W_S=np.eye(4)))
    # Fortran-ordered (non-contiguous rows) and big-endian copies of the same images.
    odd = SemanticMap(voxel_size_m=0.1)
    odd.integrate(
        make_frame(
            np.asfortranarray(depth),
            labels.astype(">u2"),
            np.asfortranarray(confidences),
            T_W_S=np.eye(4),
        )
    )
    assert odd.counts() == plain.counts()
    a, b = plain.voxels(), odd.voxels()
    assert np.array_equal(a.index, b.index) and np.array_equal(a.confidence, b.confidence)


def _rows(observation: VoxelObservation):
    order = np.lexsort((observation.class_id, *observation.voxel_index.T[::-1]))
    return (
        observation.voxel_index[order],
        observation.class_id[order],
        observation.n[order],
        observation.first_confidence[order],
        observation.rest_weighted[order],
    )


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=st.data(),
    map_settings=SETTINGS,
    height=st.integers(1, 6),
    width=st.integers(1, 8),
    in_halves=st.booleans(),
)
def test_reduce_frame_equals_the_schemas_voxel_observation(
    data, map_settings, height, width, in_halves
):
    # The store's numba reduction and the agents' numpy one must agree: same groups, same sums;
    # also when the frame is reduced in two halves at once and merged (as big frames are).
    frame = data.draw(frames(height, width))
    expected = VoxelObservation.from_frame(frame, **map_settings)
    threshold = reduction.PARALLEL_MIN_PIXELS
    reduction.PARALLEL_MIN_PIXELS = 0 if in_halves else threshold
    try:
        got = reduce_frame(frame, MapSettings(**map_settings))
    finally:
        reduction.PARALLEL_MIN_PIXELS = threshold
    assert np.array_equal(got.T_W_S, frame.T_W_S) and np.array_equal(expected.T_W_S, frame.T_W_S)
    if map_settings["rule"] == "weighted":  # same row order too (each group's first pixel)
        assert np.array_equal(got.voxel_index, expected.voxel_index)
        assert np.array_equal(got.class_id, expected.class_id)
    for a, b in zip(_rows(got), _rows(expected), strict=True):
        assert a.shape == b.shape
        assert np.allclose(a, b, rtol=0, atol=1e-12)


def test_a_frame_with_more_groups_than_the_group_table_holds_is_grouped_again_with_a_larger_one():
    # `frame_groups`' hash table is sized to the groups of the thread's last frame. A real Kinect
    # frame with a random class of 64 per pixel has many times more groups than the frame before
    # it (the same frame, its classes by 0.4 m cube): its reduction must still be numpy's, and the
    # frame after it too (the table shrinks again).
    from dataclasses import replace

    from tcsm.bench.peers import real_frames
    from tcsm.server.kernels import observations

    frame = real_frames()[0]
    rng = np.random.default_rng(0)
    many = replace(frame, labels=rng.integers(0, 64, frame.labels.shape).astype(np.uint16))
    map_settings = MapSettings(voxel_size_m=0.05, free_space="off")
    for _ in range(3):  # the table fitted to this frame's groups
        reduce_frame(frame, map_settings)
    slots = reduction._reduce_scratch.table_slots
    for observation in (many, frame):
        got = reduce_frame(observation, map_settings)
        expected = VoxelObservation.from_frame(
            observation, 0.05, depth_edge_ratio=map_settings.depth_edge_ratio
        )
        for a, b in zip(_rows(got), _rows(expected), strict=True):
            assert np.array_equal(a, b) if a.dtype.kind in "iu" else np.allclose(a, b, atol=1e-12)
        if observation is many:
            assert len(got) > 2 * slots  # each half had more groups than half the table
            assert reduction._reduce_scratch.table_slots > slots
    # the kernel's own contract: -1, not a probe that never ends, when the table would fill
    keys = np.arange(64, dtype=np.int64)
    scratch = (np.empty(64, np.int64), np.empty(64, np.uint16), np.empty(64, np.uint32))
    scratch += (np.empty(64), np.empty(64), np.empty(64, np.int32))
    labels = np.zeros((1, 64), np.uint16)
    confidences = np.ones((1, 64), np.float32)
    table, generations = np.empty(64, np.int32), np.zeros(64, np.int32)
    arguments = (keys, 64, labels, confidences, 1.0, 0.2, 0, 1)
    assert observations.frame_groups(*arguments, table[:32], generations[:32], *scratch) == -1
    assert observations.frame_groups(*arguments, table, generations, *scratch) == -1  # 64 > 32
    table, generations = np.empty(128, np.int32), np.zeros(128, np.int32)
    assert observations.frame_groups(*arguments, table, generations, *scratch) == 64


def test_a_voxel_query_over_max_voxels_is_refused_before_its_cloud_is_built():
    import tracemalloc

    semantic_map = SemanticMap(MapSettings(voxel_size_m=0.1))
    index = (
        np.stack(np.meshgrid(*[np.arange(40)] * 3, indexing="ij"), -1)
        .reshape(-1, 3)
        .astype(np.int32)
    )
    n = len(index)
    labels = (np.arange(n) % 2).astype(np.uint16)
    semantic_map.integrate(
        VoxelObservation(
            index,
            labels,
            np.ones(n, np.uint32),
            np.full(n, 0.5),
            np.zeros(n),
            0.1,
            "weighted",
            0.2,
            "a",
            0,
        ),
        seq=1,
    )
    assert len(semantic_map.voxels(max_voxels=n)) == n
    assert len(semantic_map.semantic(1, max_voxels=n // 2)) == n // 2
    tracemalloc.start()
    try:
        with pytest.raises(TooManyVoxels) as refused:
            semantic_map.voxels(max_voxels=n - 1)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert (refused.value.found, refused.value.max_voxels) == (n, n - 1)
    assert peak < 16 * n, (
        f"refusing {n} voxels allocated {peak} bytes; their cloud is about {60 * n}"
    )
    with pytest.raises(TooManyVoxels):
        semantic_map.semantic(0, max_voxels=n // 2 - 1)


def test_a_snapshot_is_the_map_at_its_seq_and_stays_so_while_the_map_changes():
    # Readers and checkpoints take a snapshot under the map's lock and work on it after.
    rng = np.random.default_rng(3)

    def observation(k):
        index = rng.integers(-40, 40, size=(3000, 3)).astype(np.int32)
        index = np.unique(index, axis=0)
        return VoxelObservation(
            voxel_index=index,
            class_id=rng.integers(0, 12, len(index)).astype(np.uint16),
            n=np.ones(len(index), np.uint32),
            first_confidence=rng.uniform(0, 1, len(index)),
            rest_weighted=np.zeros(len(index)),
            voxel_size_m=0.05,
            rule="weighted",
            gamma=0.2,
            agent_id="a",
            agent_seq=k,
        )

    semantic_map = SemanticMap(MapSettings(voxel_size_m=0.05, max_classes=4), initial_voxels=64)
    for k in range(4):
        semantic_map.integrate(observation(k))  # grows its pools, fills overflow rows
    snapshot = semantic_map.snapshot()
    before = semantic_map.voxel_state()
    for k in range(4, 8):
        semantic_map.integrate(observation(k))
    after = snapshot.voxel_state()
    for field in ("index", "hits", "last_seq", "classes", "confidences"):
        assert np.array_equal(getattr(after, field), getattr(before, field))
    assert snapshot.seq == 4 and semantic_map.seq == 8
    # the map went on (new voxels), the snapshot did not
    assert len(semantic_map.voxel_state()) > len(after)
    probe = tuple(int(x) for x in before.index[0])
    assert snapshot.voxel_by_index(probe).classes == {
        int(c): pytest.approx(float(v))
        for c, v in zip(before.classes[0], before.confidences[0], strict=True)
        if c != UNLABELED
    }
    # It is a whole map: it can be changed too, and that leaves the original alone.
    state_of_map = semantic_map.voxel_state()
    snapshot.integrate(observation(8))
    assert snapshot.seq == 5 and np.array_equal(
        semantic_map.voxel_state().confidences, state_of_map.confidences
    )


def test_real_frames_in_key_bands_with_pool_growth_equal_one_band_and_the_reference(monkeypatch):
    # A 640x480 Kinect frame's keys come in bands from a helper thread while the pixel pass runs;
    # a pool that must grow stops the pass mid-band. Neither may change the map: the same as one
    # band with pools big enough, and as the literal reference on the first frame.
    from tcsm.bench.peers import real_frames

    frames = real_frames()
    settings_ = MapSettings(voxel_size_m=0.05, free_space="off")
    banded = SemanticMap(settings_, initial_voxels=16)  # grows many times, inside bands
    for frame in frames:
        result = banded.integrate(frame)
    assert reduction.KEY_BANDS > 1 and result.valid_pixels > 100_000
    monkeypatch.setattr(reduction, "KEY_BANDS", 1)
    whole = SemanticMap(settings_, initial_voxels=1 << 16)
    for frame in frames:
        whole.integrate(frame)
    a, b = banded.voxel_state(), whole.voxel_state()
    assert len(a) == len(b) > 4_000
    for name in ("index", "hits", "last_seq", "classes", "confidences"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    reference = ReferenceMap(voxel_size_m=0.05)
    reference.integrate(frames[0])
    first = SemanticMap(settings_, initial_voxels=16)
    first.integrate(frames[0])
    assert_same_as_reference(first, reference)


def float64_keys(frame: Frame, voxel_size_m: float) -> np.ndarray:
    """The keys `frame_keys` must give: floor(p / voxel_size_m) of `backproject`'s float64
    points, -1 for invalid pixels, -2 outside the key range."""
    from tcsm.schemas.camera import backproject
    from tcsm.schemas.voxels import MAX_VOXEL_COORD, MIN_VOXEL_COORD, pack_keys

    with np.errstate(invalid="ignore"):
        index = np.floor(
            backproject(frame.depth_m(), frame.intrinsics, frame.T_W_S) / voxel_size_m
        ).reshape(-1, 3)
    valid = frame.valid_mask().reshape(-1)
    in_range = valid & np.all((index >= MIN_VOXEL_COORD) & (index <= MAX_VOXEL_COORD), axis=1)
    keys = np.where(valid, -2, -1).astype(np.int64)
    keys[in_range] = pack_keys(index[in_range].astype(np.int64))
    return keys


def test_frame_keys_are_the_float64_voxels_on_voxel_boundaries():
    # The keys are computed in float32 and recomputed in float64 near a voxel boundary. Here
    # every point lies on or within rounding of a boundary (depths and offsets in whole voxels,
    # rays through whole voxels), where float32 alone picks the wrong voxel for many pixels.
    for voxel_size_m in (0.05, 0.02, 0.03, 0.1, 0.0125, 0.07):
        height, width = 24, 32
        intrinsics = Intrinsics(
            fx=width / 2, fy=width / 2, cx=width / 2, cy=height / 2, width=width, height=height
        )
        depth_mm = (np.arange(height * width).reshape(height, width) % 40 + 1) * round(
            voxel_size_m * 1000
        )
        for T_W_S in (
            np.eye(4),
            pose_at([3 * voxel_size_m, -7 * voxel_size_m, 101 * voxel_size_m], angle=np.pi / 2),
        ):
            for depth in (depth_mm.astype(np.uint16), (depth_mm * 0.001).astype(np.float32)):
                frame = make_frame(
                    depth,
                    np.zeros((height, width), np.uint16),
                    np.zeros((height, width), np.uint8),
                    T_W_S=T_W_S,
                    intrinsics=intrinsics,
                )
                keys = np.empty(height * width, np.int64)
                reduction.frame_keys(frame, voxel_size_m, keys)
                assert np.array_equal(keys, float64_keys(frame, voxel_size_m)), (
                    voxel_size_m,
                    depth.dtype,
                )


def test_frame_keys_at_the_edge_of_the_key_range_are_float64_and_say_out_of_range():
    from tcsm.schemas.voxels import KEY_OFFSET

    voxel_size_m = 0.05
    height, width = 12, 16
    intrinsics = Intrinsics(fx=8.0, fy=8.0, cx=8.0, cy=6.0, width=width, height=height)
    depth = (np.arange(height * width).reshape(height, width) % 9 * 250 + 100).astype(np.uint16)
    # looking along +x from 1 m inside the edge: the far pixels fall outside the key range
    T_W_S = pose_at([(KEY_OFFSET - 20) * voxel_size_m, 0.0, 0.0])
    T_W_S[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    frame = make_frame(
        depth,
        np.zeros((height, width), np.uint16),
        np.zeros((height, width), np.uint8),
        T_W_S=T_W_S,
        intrinsics=intrinsics,
    )
    keys = np.empty(height * width, np.int64)
    reduction.frame_keys(frame, voxel_size_m, keys)
    expected = float64_keys(frame, voxel_size_m)
    assert np.count_nonzero(expected == -2) > 0 and np.count_nonzero(expected >= 0) > 0
    assert np.array_equal(keys, expected)


def pose_at(t, angle=0.0):
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)]))
    T[:3, 3] = t
    return T


@settings(max_examples=200, deadline=None)
@given(
    data=st.data(),
    voxel_size_m=st.sampled_from([0.01, 0.02, 0.03, 0.05, 0.1, 0.25, 1.0]),
    height=st.integers(1, 6),
    width=st.integers(1, 8),
    whole_voxels=st.booleans(),
)
def test_frame_keys_are_the_float64_voxels(data, voxel_size_m, height, width, whole_voxels):
    frame = data.draw(frames(height, width))
    T_W_S = frame.T_W_S.copy()
    if whole_voxels:  # the camera on a voxel corner, far from the origin: float32's worst case
        T_W_S[:3, 3] = (
            np.array(data.draw(st.lists(st.integers(-20_000, 20_000), min_size=3, max_size=3)))
            * voxel_size_m
        )
    # depth limits between representable depths too: validity must be float64's, raw by raw
    min_depth_m = data.draw(st.sampled_from([0.0, 0.05, 0.1, 0.3337, 1.0000001]))
    max_depth_m = data.draw(st.sampled_from([4.0, 3.9999, 12.0, 1.0005, 2.0000001]))
    frame = make_frame(
        frame.depth,
        frame.labels,
        frame.confidences,
        T_W_S=T_W_S,
        intrinsics=frame.intrinsics,
        min_depth_m=min_depth_m,
        max_depth_m=max_depth_m,
    )
    keys = np.empty(height * width, np.int64)
    reduction.frame_keys(frame, voxel_size_m, keys)
    assert np.array_equal(keys, float64_keys(frame, voxel_size_m))


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(),
    voxel_size_m=st.sampled_from([0.02, 0.05, 0.1]),
    width=st.sampled_from([16, 48, 70]),
    uint16_depth=st.booleans(),
)
def test_frame_keys_skip_only_chunks_without_a_valid_pixel(data, voxel_size_m, width, uint16_depth):
    # `frame_keys` skips whole chunks of KEY_CHUNK pixels without a valid depth, and checks a
    # row for them only after a row that had one (and every 16th row). Rows here are valid
    # everywhere, or hold invalid chunks with a valid pixel left in some, at any position in the
    # chunk, so a chunk skipped wrongly, or a row not computed after an unchecked one, gives a
    # key that differs from float64's.
    from tcsm.server.kernels.update import KEY_CHUNK

    height = 40
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    depth_m = rng.uniform(0.3, 3.5, (height, width))
    for row in range(height):
        kind = data.draw(
            st.sampled_from(["valid", "invalid chunks", "one valid pixel per chunk", "tail"])
        )
        if kind == "valid":
            continue
        if kind == "tail":  # only the partial chunk at the end of the row holds valid pixels
            depth_m[row, : width - width % KEY_CHUNK] = 0.0
            continue
        chunks = rng.random(width // KEY_CHUNK + 1) < 0.6
        for chunk in np.flatnonzero(chunks):
            lo, hi = chunk * KEY_CHUNK, min(width, (chunk + 1) * KEY_CHUNK)
            keep = depth_m[row, lo:hi].copy()
            depth_m[row, lo:hi] = rng.choice([0.0, 9.0, np.nan])  # missing, or beyond max_depth_m
            if kind == "one valid pixel per chunk" and hi > lo:
                spot = int(rng.integers(lo, hi))
                depth_m[row, spot] = keep[spot - lo]
    depth = (
        np.nan_to_num(depth_m * 1000).astype(np.uint16)
        if uint16_depth
        else depth_m.astype(np.float32)
    )
    intrinsics = Intrinsics(
        fx=width * 0.8, fy=width * 0.8, cx=width / 2, cy=height / 2, width=width, height=height
    )
    frame = make_frame(
        depth,
        np.zeros((height, width), np.uint16),
        np.zeros((height, width), np.uint8),
        T_W_S=pose_at([1.0, -2.0, 0.5], angle=0.3),
        intrinsics=intrinsics,
        max_depth_m=4.0,
    )
    keys = np.empty(height * width, np.int64)
    reduction.frame_keys(frame, voxel_size_m, keys)
    expected = float64_keys(frame, voxel_size_m)
    assert np.count_nonzero(expected == -1) > 0 or not np.any(depth_m == 0)
    assert np.array_equal(keys, expected)


def test_the_pixel_pass_computes_the_keys_itself_while_the_helper_is_busy():
    # The caller takes every band no one has taken, so a frame never waits for the helper to
    # wake: with the helper held by another job, the caller computes all the bands and the map
    # is the same. (Waiting for the helper here would hang until the job is released.)
    import threading

    from tcsm.bench.peers import real_frames

    frame = real_frames()[0]
    release, started = threading.Event(), threading.Event()

    class Blocker:
        def compute_rest(self):
            started.set()
            release.wait(timeout=60)

    reduction._key_helper().put(Blocker())
    assert started.wait(timeout=10)
    try:
        alone = SemanticMap(MapSettings(voxel_size_m=0.05, free_space="off"))
        finished = threading.Event()
        worker = threading.Thread(
            target=lambda: (alone.integrate(frame), finished.set()), daemon=True
        )
        worker.start()
        assert finished.wait(timeout=30), "the frame waited for the busy helper"
    finally:
        release.set()
    helped = SemanticMap(MapSettings(voxel_size_m=0.05, free_space="off"))
    helped.integrate(frame)
    a, b = alone.voxel_state(), helped.voxel_state()
    assert len(a) == len(b) > 4_000
    for name in ("index", "hits", "last_seq", "classes", "confidences"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_the_recent_voxel_cache_fits_the_frames_and_never_changes_the_map(monkeypatch):
    # The cache holds twice the voxels recent frames touched, between 2^12 and 2^15 entries (2^13
    # in a new map): at 0.05 m a frame of the apartment touches about 9,000 voxels, one of the
    # real frames 4,000. Whatever its size, and across its resizing, the map is what a map with a
    # fixed cache gives.
    from tcsm.bench.peers import bench_stream_frames, real_frames
    from tcsm.server.kernels import pools

    frames = bench_stream_frames(1) + real_frames() * 4
    fitted = SemanticMap(MapSettings(voxel_size_m=0.05, free_space="off"))
    assert fitted._recent_keys.shape[0] == 1 << 13
    sizes = []
    for frame in frames:
        fitted.integrate(frame)
        sizes.append(fitted._recent_keys.shape[0])
    assert sizes[0] == 1 << 15  # grown at once
    # shrunk, but not at the first smaller frames
    assert sizes[-1] == 1 << 13 and sizes[3] == 1 << 15
    monkeypatch.setattr(pools, "RECENT_MIN_BITS", 15)
    monkeypatch.setattr(pools, "RECENT_INITIAL_BITS", 15)
    fixed = SemanticMap(MapSettings(voxel_size_m=0.05, free_space="off"))
    for frame in frames:
        fixed.integrate(frame)
    assert fixed._recent_keys.shape[0] == 1 << 15
    a, b = fitted.voxel_state(), fixed.voxel_state()
    assert len(a) > 10_000
    for name in ("index", "hits", "last_seq", "classes", "confidences"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_a_resized_recent_voxel_cache_keeps_its_entries():
    from tcsm.server.kernels import pools

    rng = np.random.default_rng(3)
    old_keys = np.full(1 << 13, -1, np.int64)
    old_rows = np.zeros(1 << 13, np.int32)
    keys = rng.choice(1 << 40, 3_000, replace=False)
    with np.errstate(over="ignore"):  # the hash multiplies modulo 2^64
        old_slots = (keys.astype(np.uint64) * pools.HASH_MULTIPLIER) >> np.uint64(64 - 13)
    old_keys[old_slots.astype(np.int64)] = keys
    old_rows[old_slots.astype(np.int64)] = keys % 1000
    for bits in (12, 15):
        new_keys = np.full(1 << bits, -1, np.int64)
        new_rows = np.zeros(1 << bits, np.int32)
        pools.move_recent(old_keys, old_rows, new_keys, new_rows)
        held = old_keys[old_keys >= 0]
        with np.errstate(over="ignore"):
            slots = (held.astype(np.uint64) * pools.HASH_MULTIPLIER) >> np.uint64(64 - bits)
        assert np.all(np.isin(new_keys[new_keys >= 0], held))  # only old entries, each at its slot
        assert np.array_equal(
            new_rows[slots[new_keys[slots] == held].astype(np.int64)],
            (held[new_keys[slots] == held] % 1000).astype(np.int32),
        )
        # every old entry survives but where another old entry took its new slot
        assert np.count_nonzero(new_keys >= 0) == len(np.unique(slots))


def test_an_error_in_the_key_helper_reaches_the_caller_and_the_helper_keeps_working(monkeypatch):
    import threading

    from tcsm.bench.peers import real_frames
    from tcsm.server.kernels import update

    frames = real_frames()
    compute_keys = update.frame_keys
    calls = []

    def failing_after_the_first_band(*arguments):
        calls.append(threading.current_thread().name)
        if len(calls) > 1:  # every band after the caller's first, in whichever thread takes it
            raise RuntimeError("band failed")
        compute_keys(*arguments)

    monkeypatch.setattr(update, "frame_keys", failing_after_the_first_band)
    with pytest.raises(RuntimeError, match="band failed"):
        SemanticMap(MapSettings(voxel_size_m=0.05)).integrate(frames[0])

    def recording(*arguments):
        calls.append(threading.current_thread().name)
        compute_keys(*arguments)

    monkeypatch.setattr(update, "frame_keys", recording)
    calls.clear()
    semantic_map = SemanticMap(MapSettings(voxel_size_m=0.05))
    assert all(semantic_map.integrate(frame).valid_pixels > 100_000 for frame in frames)
    assert "tcsm-keys" in calls  # the helper took bands again


def _integrate_in_child(result):
    from tcsm.bench.peers import real_frames

    result.put(SemanticMap(MapSettings(voxel_size_m=0.05)).integrate(real_frames()[0]).valid_pixels)


def test_a_forked_child_integrates_large_frames():
    # The key helper is a thread, which a forked child does not inherit: the child starts its own.
    import multiprocessing

    from tcsm.bench.peers import real_frames

    SemanticMap(MapSettings(voxel_size_m=0.05)).integrate(real_frames()[0])  # the helper runs here
    context = multiprocessing.get_context("fork")
    result = context.Queue()
    child = context.Process(target=_integrate_in_child, args=(result,))
    child.start()
    child.join(timeout=120)
    if child.is_alive():
        child.kill()
        pytest.fail("the forked child hung integrating a frame")
    assert child.exitcode == 0 and result.get(timeout=5) > 100_000

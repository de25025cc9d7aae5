"""Labels at depth edges (docs/ARCHITECTURE.md "Labels at depth edges"): the numba kernel against
the schemas' numpy rule and the reference's pixel loop, on generated and on real Kinect frames."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tcsm.client.recordings.base import read_depth_image
from tcsm.schemas import UNLABELED, Frame, Intrinsics, ObservationError, VoxelObservation
from tcsm.schemas.voxels import (
    DEFAULT_DEPTH_EDGE_RATIO,
    DEPTH_EDGE_RADIUS_PX,
    depth_edges,
    edge_free_labels,
)
from tcsm.server import reduction
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings
from tcsm.server.reduction import reduce_frame
from tcsm.server.reference import ReferenceMap

ROOT = Path(__file__).resolve().parents[1]
REAL_FRAMES = [  # (depth images, focal length): 3DMatch (a cluttered office at 3 m), 7-Scenes (2 m)
    (sorted((ROOT / "tests" / "data" / "3dmatch-sample" / "seq-01").glob("*.depth.png")), 570.342),
    (
        sorted((ROOT / "tests" / "data" / "7scenes-sample" / "seq-01").glob("*.depth.png"))[:5],
        585.0,
    ),
]


def frame_of(depth, labels=None, *, focal=None, min_depth_m=0.1, max_depth_m=10.0):
    height, width = depth.shape
    focal = focal or float(width)
    if labels is None:
        labels = np.zeros(depth.shape, np.uint16)
    return Frame(
        depth=depth,
        labels=labels,
        confidences=np.full(depth.shape, 0.8, np.float32),
        intrinsics=Intrinsics(
            fx=focal, fy=focal, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height
        ),
        T_W_S=np.eye(4),
        agent_id="robot-1",
        agent_seq=0,
        stamp_s=0.0,
        min_depth_m=min_depth_m,
        max_depth_m=max_depth_m,
    )


@st.composite
def edgy_frames(draw):
    """Frames of a few flat patches at different depths (so that edges are a part of the picture,
    not all of it), with noise, holes, NaN and out-of-range pixels."""
    height, width = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    patches = draw(st.lists(st.floats(0.2, 6.0), min_size=1, max_size=3))
    split_row, split_col = draw(st.integers(0, height)), draw(st.integers(0, width))
    depth = np.full((height, width), patches[0])
    depth[split_row:, :split_col] = patches[-1]
    depth[:split_row, split_col:] = patches[len(patches) // 2]
    noise = np.array(
        draw(st.lists(st.floats(-0.02, 0.02), min_size=height * width, max_size=height * width))
    )
    depth = depth * (1.0 + noise.reshape(height, width))
    holes = draw(
        st.lists(
            st.tuples(
                st.integers(0, height - 1),
                st.integers(0, width - 1),
                st.sampled_from([0.0, math.nan, math.inf, 0.05, 12.0]),
            ),
            max_size=6,
        )
    )
    for row, col, value in holes:
        depth[row, col] = value
    depth = depth.astype(np.float32)
    if draw(st.booleans()):
        depth = np.nan_to_num(depth * 1000.0, nan=0.0, posinf=0.0).clip(0, 65535).astype(np.uint16)
    labels = np.array(
        draw(
            st.lists(
                st.sampled_from([0, 1, 5, UNLABELED]),
                min_size=height * width,
                max_size=height * width,
            )
        ),
        dtype=np.uint16,
    ).reshape(height, width)
    return frame_of(depth, labels)


RATIOS = st.sampled_from([0.0, 0.01, DEFAULT_DEPTH_EDGE_RATIO, 0.3, 10.0])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=edgy_frames(), ratio=RATIOS, data=st.data())
def test_the_kernel_is_the_schemas_rule_on_any_rows(frame, ratio, data):
    expected = edge_free_labels(frame, ratio)
    assert np.array_equal(reduction.edge_free_labels(frame, ratio), expected)
    start = data.draw(st.integers(0, frame.intrinsics.height))
    end = data.draw(st.integers(start, frame.intrinsics.height))
    assert np.array_equal(
        reduction.edge_free_labels(frame, ratio, slice(start, end)), expected[start:end]
    )
    # what the rule drops is labels at valid pixels, never anything else
    dropped = (expected == UNLABELED) & (frame.labels != UNLABELED)
    assert np.array_equal(dropped, depth_edges(frame, ratio) & (frame.labels != UNLABELED))
    assert not (dropped & ~frame.valid_mask()).any()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=edgy_frames(), ratio=RATIOS)
def test_the_references_pixel_loop_is_the_schemas_rule(frame, ratio):
    reference = ReferenceMap(depth_edge_ratio=ratio)
    depth = frame.depth.tolist()
    valid = frame.valid_mask()
    d = frame.depth_m()
    looped = np.array(
        [
            [
                bool(valid[r, c]) and reference._at_depth_edge(frame, depth, r, c, float(d[r, c]))
                for c in range(frame.intrinsics.width)
            ]
            for r in range(frame.intrinsics.height)
        ],
        dtype=bool,
    )
    assert np.array_equal(looped.reshape(valid.shape), depth_edges(frame, ratio))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    frame=edgy_frames(),
    ratio=RATIOS,
    rule=st.sampled_from(["weighted", "replace"]),
    in_halves=st.booleans(),
)
def test_frames_and_their_voxel_observations_make_the_references_map(frame, ratio, rule, in_halves):
    settings_ = {"voxel_size_m": 0.25, "rule": rule, "gamma": 0.3, "depth_edge_ratio": ratio}
    reference = ReferenceMap(free_space="off", **settings_)
    reference.integrate(frame)
    threshold = reduction.PARALLEL_MIN_PIXELS
    reduction.PARALLEL_MIN_PIXELS = 0 if in_halves else threshold
    try:
        reduced = reduce_frame(frame, MapSettings(free_space="off", **settings_))
    finally:
        reduction.PARALLEL_MIN_PIXELS = threshold
    from_schemas = VoxelObservation.from_frame(frame, free_space="off", **settings_)
    for observation in (frame, reduced, from_schemas):
        fast = SemanticMap(MapSettings(free_space="off", **settings_))
        fast.integrate(observation)
        cloud = fast.voxels()
        got = {
            tuple(i): (int(h), int(label))
            for i, h, label in zip(cloud.index, cloud.hits, cloud.label, strict=True)
        }
        assert got == {index: (v.hits, v.label) for index, v in reference.voxels.items()}


def test_a_mask_that_bleeds_onto_the_wall_gives_the_wall_no_chair_and_keeps_every_voxel():
    # A chair 1.5 m ahead of a wall at 3 m, its mask two pixels wider than its depth, as a
    # segmenter's is: without the rule the wall behind gets chair voxels; with it, none, and the
    # geometry (voxels and hits) is the same.
    chair, wall = 7, 1
    depth = np.full((60, 80), 3.0, np.float32)
    depth[20:40, 30:50] = 1.5
    labels = np.full(depth.shape, wall, np.uint16)
    labels[18:42, 28:52] = chair  # the bleed
    frame = frame_of(depth, labels, focal=80.0)
    maps = {}
    for ratio in (0.0, DEFAULT_DEPTH_EDGE_RATIO):
        maps[ratio] = SemanticMap(
            MapSettings(voxel_size_m=0.05, free_space="off", depth_edge_ratio=ratio)
        )
        maps[ratio].integrate(frame)
    far_chair = {
        ratio: int(np.sum(m.semantic(chair).centers_W[:, 2] > 2.5)) for ratio, m in maps.items()
    }
    assert far_chair[0.0] > 20 and far_chair[DEFAULT_DEPTH_EDGE_RATIO] == 0
    assert len(maps[DEFAULT_DEPTH_EDGE_RATIO].semantic(chair)) > 10  # the chair itself stays
    bare, ruled = maps[0.0].voxels(), maps[DEFAULT_DEPTH_EDGE_RATIO].voxels()
    assert np.array_equal(bare.index, ruled.index) and np.array_equal(bare.hits, ruled.hits)


@pytest.mark.parametrize("paths, focal", REAL_FRAMES, ids=["3dmatch", "7scenes"])
def test_on_real_kinect_frames_the_default_keeps_most_labels_and_a_lower_ratio_would_not(
    paths, focal
):
    # Kinect depth noise and quantisation at 2-4 m must not read as edges at the default ratio:
    # it drops the labels of 5-10% of the valid pixels there (the silhouettes), where 2% would
    # drop a third of them on 3DMatch (the noise). Fewer would mean the rule does nothing.
    assert paths, "the real frames are missing"
    for path in paths:
        depth, _ = read_depth_image(path)
        frame = frame_of(np.where(depth == 65535, 0, depth).astype(np.uint16), focal=focal)
        valid = frame.valid_mask().sum()
        share = depth_edges(frame, DEFAULT_DEPTH_EDGE_RATIO).sum() / valid
        assert 0.02 < share < 0.15, (path.name, share)
        assert depth_edges(frame, 0.02).sum() / valid > 1.5 * share
        assert np.array_equal(
            reduction.edge_free_labels(frame, DEFAULT_DEPTH_EDGE_RATIO),
            edge_free_labels(frame, DEFAULT_DEPTH_EDGE_RATIO),
        )


def test_a_map_refuses_a_voxel_observation_built_with_another_ratio():
    frame = frame_of(np.full((4, 4), 1.0, np.float32))
    semantic_map = SemanticMap(MapSettings(depth_edge_ratio=0.1))
    with pytest.raises(
        ObservationError, match="depth_edge_ratio=0.05 but this map has .*depth_edge_ratio=0.1"
    ):
        semantic_map.integrate(VoxelObservation.from_frame(frame, 0.05))
    semantic_map.integrate(VoxelObservation.from_frame(frame, 0.05, depth_edge_ratio=0.1))
    # one made without the rule (by hand, from a point cloud) any map takes
    semantic_map.integrate(VoxelObservation.from_frame(frame, 0.05, depth_edge_ratio=0.0))
    with pytest.raises(
        ObservationError, match="depth_edge_ratio=0.1 but this map has .*depth_edge_ratio=0.0"
    ):
        SemanticMap(MapSettings(depth_edge_ratio=0.0)).integrate(
            VoxelObservation.from_frame(frame, 0.05, depth_edge_ratio=0.1)
        )
    assert semantic_map.seq == 2


@pytest.mark.parametrize("ratio", [-0.1, math.nan, math.inf, 11.0, True, "0.05"])
def test_a_ratio_outside_its_range_is_refused_with_its_range(ratio):
    with pytest.raises(ValueError, match=r"depth_edge_ratio must be a number in \[0, 10\]"):
        MapSettings(depth_edge_ratio=ratio)
    with pytest.raises(ObservationError, match=r"depth_edge_ratio must be a number in \[0, 10\]"):
        VoxelObservation.from_frame(
            frame_of(np.ones((2, 2), np.float32)), 0.05, depth_edge_ratio=ratio
        )


def test_the_radius_is_the_documented_window():
    # a single near pixel makes an edge of every pixel within DEPTH_EDGE_RADIUS_PX of it, no further
    depth = np.full((11, 11), 2.0, np.float32)
    depth[5, 5] = 1.0
    edges = depth_edges(frame_of(depth), DEFAULT_DEPTH_EDGE_RATIO)
    rows, cols = np.nonzero(edges)
    assert (
        np.max(np.abs(rows - 5)) == DEPTH_EDGE_RADIUS_PX
        and np.max(np.abs(cols - 5)) == DEPTH_EDGE_RADIUS_PX
    )
    assert edges.sum() == (2 * DEPTH_EDGE_RADIUS_PX + 1) ** 2


def test_the_ratio_is_set_over_rest_kept_by_the_store_and_used_by_the_clients_reduction(tmp_path):
    # A real server: the ratio given at creation comes back, outlives a restart, and a client's
    # own reduction (post_voxels) makes the map the server's reduction of the same frame does.
    from server_process import ServerProcess

    from tcsm.client import MapClient

    depth = np.full((60, 80), 3.0, np.float32)
    depth[20:40, 30:50] = 1.5
    labels = np.full(depth.shape, 0, np.uint16)
    labels[18:42, 28:52] = 1
    frame = frame_of(depth, labels, focal=80.0)
    server = ServerProcess(tmp_path / "tcsm.db")
    try:
        with MapClient.http(server.url) as client:
            refused = client.transport.client.post(
                "/v1/maps", json={"id": "bad", "depth_edge_ratio": -1}
            )
            assert refused.status_code == 422 and "depth_edge_ratio" in refused.text
            assert client.create_map("default").depth_edge_ratio == DEFAULT_DEPTH_EDGE_RATIO
            assert client.create_map("wide", depth_edge_ratio=0.2).depth_edge_ratio == 0.2
            for map_id in ("default", "wide"):
                assert client.register_labels(map_id, ["wall", "chair"]) == {"wall": 0, "chair": 1}
            client.post_frame("default", frame)
            client.post_voxels("wide", frame)
            answers = {
                m: client.voxels(m, fields=("index", "label", "hits")) for m in ("default", "wide")
            }
        server.stop()
        server = ServerProcess(tmp_path / "tcsm.db")
        with MapClient.http(server.url) as client:
            assert {m.id: m.depth_edge_ratio for m in client.list_maps()} == {
                "default": 0.05,
                "wide": 0.2,
            }
            for map_id, ratio in (("default", 0.05), ("wide", 0.2)):
                expected = SemanticMap(MapSettings(depth_edge_ratio=ratio))
                expected.integrate(frame)
                cloud = expected.voxels()
                answer = answers[map_id]
                got = {
                    tuple(i): (int(label), int(h))
                    for i, label, h in zip(
                        np.asarray(answer["index"]).reshape(-1, 3).tolist(),
                        answer["label"],
                        answer["hits"],
                        strict=True,
                    )
                }
                assert got == {
                    tuple(i): (int(label), int(h))
                    for i, label, h in zip(
                        cloud.index.tolist(), cloud.label, cloud.hits, strict=True
                    )
                }
            # the same geometry
            assert len(answers["default"]["label"]) == len(answers["wide"]["label"])
    finally:
        server.stop()

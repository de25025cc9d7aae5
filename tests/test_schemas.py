"""tcsm.schemas: validation that says what is wrong, back-projection, indexing, wire forms."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tcsm.schemas import (
    UNLABELED,
    Frame,
    Intrinsics,
    ObservationError,
    VoxelObservation,
    validate_pose,
)
from tcsm.schemas.camera import IntrinsicsError, PoseError, backproject, quaternion_to_rotation
from tcsm.schemas.codec import dumps_json, loads_json, packb, unpackb
from tcsm.schemas.voxels import (
    MAX_VOXEL_COORD,
    MIN_VOXEL_COORD,
    block_index,
    observation_from_wire,
    pack_keys,
    unpack_keys,
    voxel_index,
)

INTRINSICS = Intrinsics(fx=4.0, fy=4.0, cx=1.5, cy=1.0, width=4, height=3)


def frame(**overrides):
    fields = dict(
        depth=np.full((3, 4), 2.0, np.float32),
        labels=np.zeros((3, 4), np.uint16),
        confidences=np.full((3, 4), 0.5, np.float32),
        intrinsics=INTRINSICS,
        T_W_S=np.eye(4),
        agent_id="robot-1",
        agent_seq=0,
        stamp_s=1.5,
    )
    fields.update(overrides)
    return Frame(**fields)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            {"labels": np.zeros((3, 5), np.uint16)},
            r"labels has shape \(3, 5\) but the intrinsics say \(height, width\) = \(3, 4\)",
        ),
        (
            {"depth": np.ones((3, 4), np.float64)},
            "depth must have dtype float32 or uint16, got float64",
        ),
        ({"labels": np.zeros((3, 4), np.int32)}, "labels must have dtype uint16, got int32"),
        (
            {"confidences": np.full((3, 4), 1.5, np.float32)},
            r"confidences must be in \[0, 1\].*row 0, col 0.* 1.5",
        ),
        ({"confidences": np.full((3, 4), np.nan, np.float32)}, r"confidences must be in \[0, 1\]"),
        (
            {"confidences": np.ones((3, 4), np.float16)},
            "confidences must have dtype float32 or uint8",
        ),
        ({"T_W_S": np.full((4, 4), np.nan)}, "T_W_S has a non-finite number"),
        ({"T_W_S": np.diag([1.0, 1.0, 1.1, 1.0])}, "rotation is not orthonormal"),
        ({"T_W_S": np.diag([1.0, 1.0, -1.0, 1.0])}, "reflection"),
        ({"T_W_S": np.eye(3)}, "4x4"),
        ({"T_W_S": ([0, 0, np.inf], [0, 0, 0, 1])}, "translation has a non-finite number"),
        ({"T_W_S": ([0, 0, 0], [0, 0, 0, 2])}, "unit norm"),
        ({"agent_id": "robot/1"}, "agent_id must be"),
        ({"agent_seq": -1}, "agent_seq must be an integer in \\[0, "),
        ({"stamp_s": math.nan}, "stamp_s must be a finite number"),
        ({"min_depth_m": 3.0, "max_depth_m": 2.0}, "must not exceed max_depth_m"),
        ({"depth": [[1.0]]}, "depth must be a numpy array"),
    ],
)
def test_bad_frames_say_what_is_wrong(overrides, message):
    with pytest.raises(ObservationError, match=message):
        frame(**overrides)


def test_good_frames_accept_every_documented_dtype():
    f = frame(depth=np.full((3, 4), 2000, np.uint16), confidences=np.full((3, 4), 51, np.uint8))
    assert f.depth_scale == 0.001 and f.depth_m()[0, 0] == pytest.approx(2.0)
    assert f.confidences_float()[0, 0] == pytest.approx(0.2)


def test_invalid_depths_are_invalid_pixels_not_errors():
    depth = np.array(
        [[np.nan, np.inf, 0.0, 0.05], [20.0, -1.0, 0.1, 10.0], [2.0, 2.0, 2.0, 2.0]],
        dtype=np.float32,
    )
    f = frame(depth=depth)
    assert f.valid_mask().tolist() == [[False] * 4, [False, False, True, True], [True] * 4]


@pytest.mark.parametrize(
    "bad", [{"fx": 0.0}, {"fx": math.nan}, {"width": 0}, {"height": 2.5}, {"cy": math.inf}]
)
def test_bad_intrinsics_are_refused(bad):
    fields = dict(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=2, height=2)
    fields.update(bad)
    with pytest.raises(IntrinsicsError, match=next(iter(bad))):
        Intrinsics(**fields)


def test_from_hfov_matches_the_pinhole_model():
    k = Intrinsics.from_hfov(640, 480, 79.0)
    assert k.cx == 319.5 and k.cy == 239.5
    assert 2 * math.degrees(math.atan((640 / 2) / k.fx)) == pytest.approx(79.0)


@given(
    st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    st.lists(st.floats(-1e4, 1e4), min_size=3, max_size=3),
)
def test_translation_quaternion_equals_the_matrix(q, t):
    q = np.array(q) / np.linalg.norm(q)
    T = validate_pose((t, q))
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.allclose(validate_pose(T), T)
    assert T[:3, 3].tolist() == pytest.approx(t)


def test_quaternion_order_is_xyzw():
    # 90 degrees about z: x -> y
    R = quaternion_to_rotation([0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    assert R @ np.array([1.0, 0, 0]) == pytest.approx([0, 1, 0])


def test_backprojection_uses_pixel_centres_in_row_major_order():
    depth = np.full((3, 4), 2.0)
    T = np.eye(4)
    T[:3, 3] = [10.0, 0.0, 0.0]
    points_W = backproject(depth, INTRINSICS, T)
    # pixel (row 1, col 3): x = (3 - 1.5) / 4 * 2, y = (1 - 1) / 4 * 2, z = 2
    assert points_W[1, 3].tolist() == pytest.approx([10.75, 0.0, 2.0])
    assert points_W[0, 0].tolist() == pytest.approx([10.0 - 0.75, -0.5, 2.0])
    assert points_W.reshape(-1, 3)[7].tolist() == points_W[1, 3].tolist()


@given(
    st.lists(st.floats(-10_000.0, 10_000.0), min_size=3, max_size=3),
    st.sampled_from([0.01, 0.02, 0.05, 0.1]),
)
def test_voxel_index_floors_far_and_negative_coordinates(point, voxel_size_m):
    index = voxel_index(np.array([point]), voxel_size_m)[0]
    assert index.tolist() == [math.floor(x / voxel_size_m) for x in point]
    assert block_index(index[None])[0].tolist() == [i // 8 for i in index.tolist()]
    assert unpack_keys(pack_keys(index[None]))[0].tolist() == index.tolist()


def test_keys_cover_the_whole_range_and_refuse_beyond():
    corners = np.array(
        [[MIN_VOXEL_COORD] * 3, [MAX_VOXEL_COORD] * 3, [0, -1, MAX_VOXEL_COORD]], np.int32
    )
    assert unpack_keys(pack_keys(corners)).tolist() == corners.tolist()
    assert len(set(pack_keys(corners).tolist())) == 3
    with pytest.raises(ValueError, match="outside the map's range"):
        voxel_index(np.array([[0.0, 0.0, 60_000.0]]), 0.05)


def test_voxel_observation_groups_pixels_per_voxel_and_class():
    labels = np.array([[1, 1, 2, UNLABELED]] * 3, dtype=np.uint16)
    confidences = np.array([[0.2, 0.4, 0.6, 0.9]] * 3, dtype=np.float32)
    T = np.eye(4)
    T[:3, 3] = [50.0, 50.0, 0.0]
    f = frame(labels=labels, confidences=confidences, T_W_S=T)
    # all pixels in voxel (0, 0, 0)
    obs = VoxelObservation.from_frame(f, voxel_size_m=100.0, gamma=0.5)
    assert obs.voxel_index.tolist() == [[0, 0, 0]] * 3
    rows = {
        int(s): (int(n), first, rest)
        for s, n, first, rest in zip(
            obs.class_id, obs.n, obs.first_confidence, obs.rest_weighted, strict=True
        )
    }
    # class 1: pixels in row-major order 0.2, 0.4, 0.2, 0.4, 0.2, 0.4 (n = 6)
    c = [0.2, 0.4] * 3
    expected_rest = sum(0.5 * 0.5 ** (6 - i) * c[i - 1] for i in range(2, 7))
    assert (
        rows[1][0] == 6
        and rows[1][1] == pytest.approx(0.2)
        and rows[1][2] == pytest.approx(expected_rest)
    )
    assert rows[2][0] == 3 and rows[UNLABELED][0] == 3
    assert obs.class_id.tolist() == [1, 2, UNLABELED]  # order of each group's first pixel


def test_an_id_is_the_whole_string():
    from tcsm.schemas.api import check_id
    from tcsm.schemas.ids import is_valid_id

    assert (
        is_valid_id("robot-1.a_b")
        and is_valid_id("x" * 128)
        and is_valid_id("...")
        and is_valid_id(".a")
    )
    for bad in ("robot-1\n", "home\n", "", "x" * 129, "a b", "a/b", None, 7, ".", "..", "..\n"):
        assert not is_valid_id(bad), bad
    # the OpenAPI pattern (ECMA: a lookahead too) says the same
    from tcsm.schemas.ids import ID_PATTERN

    for value in ("robot-1.a_b", "...", ".", "..", "a/b"):
        assert bool(re.fullmatch(ID_PATTERN, value)) == is_valid_id(value), value
    newline_id = "home\n"
    with pytest.raises(ValueError, match=re.escape(f"map id {newline_id!r} is invalid")):
        check_id("home\n")
    with pytest.raises(ObservationError, match="agent_id must be"):
        frame(agent_id="robot-1\n")


def test_voxel_observation_validation():
    good = VoxelObservation.from_frame(frame(), voxel_size_m=0.05)
    fields = {
        name: getattr(good, name)
        for name in (
            "voxel_index",
            "class_id",
            "n",
            "first_confidence",
            "rest_weighted",
            "voxel_size_m",
            "rule",
            "gamma",
            "agent_id",
            "agent_seq",
            "stamp_s",
        )
    }
    with pytest.raises(ObservationError, match="rule must be one of weighted, replace"):
        VoxelObservation(**{**fields, "rule": "bayes"})
    with pytest.raises(ObservationError, match=r"gamma must be in \(0, 1\]"):
        VoxelObservation(**{**fields, "gamma": 0.0})
    with pytest.raises(ObservationError, match="class_id has shape"):
        VoxelObservation(**{**fields, "class_id": np.zeros(len(good) + 1, np.uint16)})
    with pytest.raises(ObservationError, match="n must be >= 1"):
        VoxelObservation(**{**fields, "n": np.zeros(len(good), np.uint32)})
    with pytest.raises(ObservationError, match="voxel_index must have dtype int32"):
        VoxelObservation(**{**fields, "voxel_index": good.voxel_index.astype(np.int64)})
    # Outside +-2**20 a packed key would spill into the next axis: refused, not wrapped.
    for outside in (MAX_VOXEL_COORD + 1, MIN_VOXEL_COORD - 1, np.iinfo(np.int32).max):
        index = good.voxel_index.copy()
        index[0, 1] = outside
        with pytest.raises(ObservationError, match=r"voxel_index must be in \[-1048576, 1048575\]"):
            VoxelObservation(**{**fields, "voxel_index": index})
    edge = good.voxel_index.copy()
    edge[0] = [MIN_VOXEL_COORD, MAX_VOXEL_COORD, 0]
    assert VoxelObservation(**{**fields, "voxel_index": edge}).voxel_index[0, 0] == MIN_VOXEL_COORD
    # The pose of the frame it came from travels with it, validated like a frame's.
    assert np.array_equal(good.T_W_S, frame().T_W_S)
    with pytest.raises(ObservationError, match="T_W_S"):
        VoxelObservation(**{**fields, "T_W_S": np.full((4, 4), 2.0)})


@pytest.mark.parametrize("codec", ["msgpack", "json"])
def test_observations_round_trip_through_the_wire(codec):
    f = frame(
        depth=np.arange(12, dtype=np.uint16).reshape(3, 4) * 500,
        labels=np.arange(12, dtype=np.uint16).reshape(3, 4),
        confidences=np.arange(12, dtype=np.uint8).reshape(3, 4),
    )
    obs = VoxelObservation.from_frame(f, voxel_size_m=0.05)
    for original in (f, obs):
        if codec == "msgpack":
            decoded = observation_from_wire(unpackb(packb(original.to_wire())))
        else:
            decoded = observation_from_wire(loads_json(dumps_json(original.to_wire(binary=False))))
        assert type(decoded) is type(original)
        for name, value in vars(original).items():
            if isinstance(value, np.ndarray):
                assert (
                    np.array_equal(getattr(decoded, name), value)
                    and getattr(decoded, name).dtype == value.dtype
                )
            elif name != "intrinsics":
                assert getattr(decoded, name) == value, name
    assert observation_from_wire(unpackb(packb(f.to_wire()))).intrinsics == f.intrinsics


def test_wire_errors_name_the_field():
    tree = frame().to_wire()
    with pytest.raises(ObservationError, match="missing field"):
        observation_from_wire({k: v for k, v in tree.items() if k != "depth"})
    with pytest.raises(ObservationError, match="unknown field.*dpeth"):
        observation_from_wire({**tree, "dpeth": 1})
    with pytest.raises(ObservationError, match="kind 'frame' or 'voxels'"):
        observation_from_wire({**tree, "kind": "image"})
    truncated = {**tree, "depth": {**tree["depth"], "data": tree["depth"]["data"][:-1]}}
    with pytest.raises(ObservationError, match="depth"):
        observation_from_wire(truncated)
    with pytest.raises(ObservationError, match="quaternion"):
        observation_from_wire(
            {**tree, "T_W_S": {"translation": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 3]}}
        )


def test_a_weighted_sum_an_ulp_over_one_is_still_a_valid_voxel_observation():
    # A long run of confidence-1 pixels accumulates rest_weighted to 1 from below, but float
    # rounding can land it a hair above: the server's own reduction produced 1 + 2e-16 (issue 7).
    from tcsm.schemas import VoxelObservation

    def observation(rest):
        return VoxelObservation(
            np.zeros((1, 3), np.int32),
            np.zeros(1, np.uint16),
            np.full(1, 400, np.uint32),
            np.ones(1),
            np.array([rest]),
            0.05,
            "weighted",
            0.2,
            "robot-1",
            0,
        )

    assert observation(1.0 + 2e-16).rest_weighted[0] > 1.0
    with pytest.raises(ObservationError, match="rest_weighted must be in"):
        observation(1.01)


UNIT_QUATERNIONS = (
    st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: np.asarray(q) / np.linalg.norm(q))
)


@given(
    q=UNIT_QUATERNIONS,
    noise=st.lists(st.floats(-1.0, 1.0), min_size=9, max_size=9),
    size=st.sampled_from([0.0, 1e-6, 1e-4, 3.7e-4, 1e-3]),
    translation=st.lists(st.floats(-50, 50), min_size=3, max_size=3),
)
def test_a_real_trajectorys_rotation_is_taken_as_the_nearest_rotation(q, noise, size, translation):
    rotation = quaternion_to_rotation(q)
    T = np.eye(4)
    # what rounding and tracking leave
    T[:3, :3] = rotation + size * np.asarray(noise).reshape(3, 3)
    T[:3, 3] = translation
    pose = validate_pose(T)
    R = pose[:3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() <= 1e-12 and np.linalg.det(R) == pytest.approx(
        1.0, abs=1e-11
    )
    # the nearest rotation: no farther than the noise
    assert np.abs(R - rotation).max() <= 6 * size + 1e-12
    assert np.array_equal(pose[:3, 3], T[:3, 3]) and np.array_equal(pose[3], [0, 0, 0, 1])


@given(q=UNIT_QUATERNIONS, scale=st.floats(0.5, 2.0).filter(lambda s: abs(s * s - 1) > 0.011))
def test_a_scaled_rotation_is_refused_and_named(q, scale):
    T = np.eye(4)
    T[:3, :3] = scale * quaternion_to_rotation(q)
    with pytest.raises(PoseError, match=f"rotation is not orthonormal: it scales by {scale:.4g}"):
        validate_pose(T)

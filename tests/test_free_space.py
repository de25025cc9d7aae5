"""Free-space evidence (map setting `free_space`, docs/ARCHITECTURE.md "Free space"): the fast map
against the literal reference, the pools kept consistent while voxels are removed, and `off`
exactly the paper's update."""

from __future__ import annotations

import hashlib
import threading
from pathlib import Path

import numpy as np
import pytest
import store_child
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_bus import BusServer
from test_map import (
    CLASSES,
    assert_counts_kept,
    assert_same_as_reference,
    frames,
    make_frame,
    poses,
)

from tcsm.client import MapClient, MapReplica
from tcsm.client.recordings.base import read_depth_image
from tcsm.schemas import Intrinsics, VoxelObservation
from tcsm.schemas.voxels import (
    BLOCK_SHIFT,
    FREE_SPACE_CELL_PX,
    free_space_image,
    pack_keys,
    unpack_keys,
)
from tcsm.server import reduction
from tcsm.server.kernels import pools, queries
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings, RemovalsForgotten
from tcsm.server.reduction import reduce_frame
from tcsm.server.reference import ReferenceMap
from tcsm.server.store import log_format

FLOOR = 1  # a structure class in these tests


def assert_pools_consistent(fast: SemanticMap) -> None:
    """What removal must keep: every voxel found at its row, the blocks exactly those of the
    voxels with their occupancy bits, every overflow row owned by the voxel that points at it."""
    n = fast.n_voxels
    keys = fast._vkeys[:n]
    assert len(np.unique(keys)) == n
    assert np.array_equal(queries.find_voxels(fast._v_table, fast._vkeys, keys), np.arange(n))
    assert int((fast._v_table >= 0).sum()) == n
    blocks = pack_keys(unpack_keys(keys) >> BLOCK_SHIFT)
    assert sorted(fast._block_keys[: fast.n_blocks].tolist()) == sorted(set(blocks.tolist()))
    assert int((fast._b_table >= 0).sum()) == fast.n_blocks
    assert np.array_equal(
        queries.find_voxels(fast._b_table, fast._block_keys, fast._block_keys[: fast.n_blocks]),
        np.arange(fast.n_blocks),
    )
    bits = np.zeros((fast.n_blocks, 8), np.uint64)
    block_row = {int(k): b for b, k in enumerate(fast._block_keys[: fast.n_blocks].tolist())}
    for key, block in zip(keys.tolist(), blocks.tolist(), strict=True):
        i, j, k = (unpack_keys(np.array([key]))[0] & 7).tolist()
        position = (i << 6) | (j << 3) | k
        bits[block_row[block], position >> 6] |= np.uint64(1) << np.uint64(position & 63)
    assert np.array_equal(bits, fast._block_bits[: fast.n_blocks])
    overflow = fast._voxels["overflow"][:n]
    used = overflow[overflow >= 0]
    assert sorted(used.tolist()) == list(range(int(fast._state[pools.S_OVERFLOW])))
    assert all(fast._owner[o] == r for r, o in enumerate(overflow.tolist()) if o >= 0)
    assert_counts_kept(fast)


@st.composite
def looks_again(draw):
    """A camera that looks at a scene, then looks again from about the same place, at depths
    drawn anew: nearer surfaces that are now seen beyond get cleared."""
    height = draw(st.integers(4, 9))
    width = draw(st.integers(4, 12))
    T = draw(poses())
    intrinsics = Intrinsics(
        fx=draw(st.floats(2.0, 20.0)),
        fy=draw(st.floats(2.0, 20.0)),
        cx=draw(st.floats(-1.0, width)),
        cy=draw(st.floats(-1.0, height)),
        width=width,
        height=height,
    )
    looks = []
    for agent_seq in range(draw(st.integers(2, 5))):
        n = height * width
        depth = np.array(
            draw(
                st.lists(
                    st.one_of(st.floats(0.3, 4.0), st.sampled_from([0.0, np.nan, 12.0])),
                    min_size=n,
                    max_size=n,
                )
            ),
            np.float32,
        ).reshape(height, width)
        if draw(st.booleans()):
            depth[:] = draw(st.floats(0.3, 4.0))  # a flat wall, near or far
        labels = np.array(
            draw(st.lists(st.sampled_from(CLASSES), min_size=n, max_size=n)), np.uint16
        ).reshape(height, width)
        # mostly the floor (class 1): cross-class free space has cells to go on
        if draw(st.booleans()):
            keep = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n))).reshape(
                height, width
            )
            labels = np.where(keep & draw(st.booleans()), labels, np.uint16(FLOOR)).astype(
                np.uint16
            )
            # the last look's surfaces, up to a voxel further: the floor now
            if looks and draw(st.booleans()):
                depth = looks[-1].depth + np.float32(draw(st.floats(0.0, 0.3)))
        confidences = np.array(
            draw(st.lists(st.floats(0.0, 1.0, width=32), min_size=n, max_size=n)), np.float32
        ).reshape(height, width)
        pose = T.copy()
        if draw(st.booleans()):
            pose[:3, 3] += draw(st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3))
        looks.append(make_frame(depth, labels, confidences, pose, intrinsics, agent_seq=agent_seq))
    return looks


MAP_SETTINGS = st.fixed_dictionaries(
    {
        "voxel_size_m": st.sampled_from([0.05, 0.1, 0.25]),
        "rule": st.sampled_from(["weighted", "replace"]),
        "gamma": st.floats(0.01, 1.0),
    }
)


STRUCTURE = st.sampled_from([(), (FLOOR,), (FLOOR, 7)])  # the map's structure class ids


@pytest.mark.parametrize(
    "as_voxel_observations", [False, True], ids=["frames", "voxel-observations"]
)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(looks=looks_again(), map_settings=MAP_SETTINGS, structure=STRUCTURE)
def test_decay_matches_the_reference(as_voxel_observations, looks, map_settings, structure):
    fast = SemanticMap(
        MapSettings(max_classes=8, free_space="decay", **map_settings), initial_voxels=16
    )
    reference = ReferenceMap(
        max_classes=8, free_space="decay", structure_class_ids=structure, **map_settings
    )
    for frame in looks:
        # reduced by the client (numpy), then through the log's compact form
        if as_voxel_observations:
            observation = VoxelObservation.from_frame(
                frame, free_space="decay", structure_class_ids=structure, **map_settings
            )
            fast.integrate(log_format.log_form(observation)[1])
        else:
            fast.integrate(frame, structure_class_ids=structure)
        reference.integrate(frame)
        assert_pools_consistent(fast)
    assert_same_as_reference(fast, reference)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=st.data(),
    height=st.integers(1, 13),
    width=st.integers(1, 13),
    in_halves=st.booleans(),
    structure=STRUCTURE,
    depth_edge_ratio=st.sampled_from([0.0, 0.05]),
)
def test_the_servers_free_space_fields_are_the_clients(
    data, height, width, in_halves, structure, depth_edge_ratio
):
    # The server's numba reduction (frames posted whole) and the client's numpy one (voxel
    # observations) must carry the same free-space and structure images.
    frame = data.draw(frames(height, width))
    settings_ = MapSettings(voxel_size_m=0.1, free_space="decay", depth_edge_ratio=depth_edge_ratio)
    expected = VoxelObservation.from_frame(
        frame,
        0.1,
        free_space="decay",
        depth_edge_ratio=depth_edge_ratio,
        structure_class_ids=structure,
    )
    threshold = reduction.PARALLEL_MIN_PIXELS
    reduction.PARALLEL_MIN_PIXELS = 0 if in_halves else threshold
    try:
        got = reduce_frame(frame, settings_, structure)
    finally:
        reduction.PARALLEL_MIN_PIXELS = threshold
    assert np.array_equal(got.free_depth_mm, expected.free_depth_mm)
    if structure:
        assert np.array_equal(got.free_structure, expected.free_structure)
        assert (
            got.structure_class_ids.tolist()
            == expected.structure_class_ids.tolist()
            == sorted(structure)
        )
    else:
        assert got.free_structure is None and expected.free_structure is None


@settings(max_examples=60, deadline=None)
@given(data=st.data(), height=st.integers(1, 13), width=st.integers(1, 13))
def test_the_free_space_image_is_the_nearest_depth_of_complete_cells(data, height, width):
    frame = data.draw(frames(height, width))
    expected = free_space_image(frame)
    assert expected.shape == (-(-height // FREE_SPACE_CELL_PX), -(-width // FREE_SPACE_CELL_PX))
    no_structure = np.zeros(0, np.uint16)
    fast, structure = reduction.FAST_STEPS.free_space_images(frame, frame.labels, no_structure)
    assert np.array_equal(fast, expected) and structure is None


def chair_look(agent_seq: int, with_chair: bool, wall: int, chair: int):
    """A wall 2 m ahead, and a chair 1 m ahead in the middle of the picture if `with_chair`."""
    depth = np.full((48, 64), 2.0, np.float32)
    labels = np.full((48, 64), wall, np.uint16)
    if with_chair:
        depth[16:32, 24:40] = 1.0
        labels[16:32, 24:40] = chair
    intrinsics = Intrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48)
    return make_frame(
        depth,
        labels,
        np.full((48, 64), 0.9, np.float32),
        np.eye(4),
        intrinsics,
        agent_seq=agent_seq,
    )


def test_a_chair_carried_away_is_forgotten_and_a_hit_wins_over_a_look_through():
    """A wall 2 m away with a chair 1 m in front of it; the chair goes: four looks at the bare
    wall remove it (confidence 0.9 -> 0.45 -> 0.225 -> 0.1125 -> 0.056 < 0.1; a voxel of 4-7 pixel
    hits has none left after three), while the wall stays."""
    chair, wall = 3, 1

    def look(agent_seq, with_chair):
        return chair_look(agent_seq, with_chair, wall, chair)

    # every label kept: the chair's 16 x 16 pixels would lose their rim at the depth edge
    fast = SemanticMap(MapSettings(voxel_size_m=0.05, free_space="decay", depth_edge_ratio=0.0))
    fast.integrate(look(0, True))
    chair_voxels = fast.counts().per_class[chair]
    assert chair_voxels > 20
    results = [fast.integrate(look(i, False)) for i in range(1, 5)]
    removed = [r.voxels_removed for r in results]
    assert removed[:2] == [0, 0] and removed[2] > 0 and sum(removed) == chair_voxels
    assert [r.voxels_seen_through for r in results] == [
        chair_voxels,
        chair_voxels,
        chair_voxels,
        chair_voxels - removed[2],
    ]
    assert chair not in fast.counts().per_class and fast.counts().per_class[wall] > 0
    assert len(fast.removed_since(1)) == chair_voxels
    assert len(fast.changed_blocks(since_seq=4)) > 0  # the blocks the chair left
    assert_pools_consistent(fast)
    # the same four looks on an `off` map change nothing of the chair
    off = SemanticMap(MapSettings(voxel_size_m=0.05, free_space="off", depth_edge_ratio=0.0))
    for i in range(5):
        off.integrate(look(i, i == 0))
    assert off.counts().per_class[chair] == chair_voxels
    # seen through and hit in one frame: the hit wins (the chair is back, and a frame that
    # both sees it and sees past it elsewhere leaves it)
    fast.integrate(look(5, True))
    assert fast.counts().per_class[chair] == chair_voxels
    assert len(fast.removed_since(5)) == 0  # created again: no longer removed


def floor_look(
    agent_seq: int, with_chair: bool, floor: int = FLOOR, chair: int = 3, x_m: float = 0.0
):
    """A camera 1.2 m above a floor (z = 0, z up) pitched 35 degrees down, looking along +y at a
    box 0.5 x 0.5 x 0.4 m (a chair, in full view) standing on the floor 1.2 m ahead if `with_chair`.
    """
    width, height = 160, 120
    intrinsics = Intrinsics(fx=240.0, fy=240.0, cx=79.5, cy=59.5, width=width, height=height)
    pitch = np.deg2rad(35.0)
    forward, right = np.array([0.0, np.cos(pitch), -np.sin(pitch)]), np.array([1.0, 0.0, 0.0])
    # columns: the camera's x, y (down), z
    R = np.stack([right, np.cross(forward, right), forward], axis=1)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [x_m, 0.0, 1.2]
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays_W = (
        np.stack(
            [
                (u - intrinsics.cx) / intrinsics.fx,
                (v - intrinsics.cy) / intrinsics.fy,
                np.ones(u.shape),
            ],
            -1,
        )
        @ R.T
    )  # per pixel, the world direction of depth 1
    origin = T[:3, 3]
    depth = np.where(rays_W[..., 2] < 0, -origin[2] / np.minimum(rays_W[..., 2], -1e-12), np.inf)
    labels = np.full((height, width), floor, np.uint16)
    if with_chair:
        low, high = np.array([-0.25, 1.2, 0.0]), np.array([0.25, 1.7, 0.4])
        with np.errstate(divide="ignore", invalid="ignore"):
            near, far = (low - origin) / rays_W, (high - origin) / rays_W
        enter = np.nanmax(np.minimum(near, far), axis=-1)
        leave = np.nanmin(np.maximum(near, far), axis=-1)
        box = (enter <= leave) & (leave > 0) & (enter < depth)
        depth[box], labels[box] = enter[box], chair
    depth = np.where(depth < 8.0, depth, 0.0).astype(np.float32)
    return make_frame(
        depth, labels, np.full((height, width), 0.9, np.float32), T, intrinsics, agent_seq=agent_seq
    )


def test_the_floor_seen_where_a_chair_stood_clears_its_lowest_voxels():
    """A chair on the floor, then the floor without it. Seen through, the chair's upper voxels go;
    its lowest two layers cannot be (the floor is within a voxel and the noise margin behind
    them, and the floor's own surface passes through the lowest) unless the map knows the floor
    is structure: the floor seen alone where the chair was clears them. A chair that stays
    loses nothing."""
    chair = 3

    def chair_voxels(structure, looks_with_chair):
        semantic_map = SemanticMap(MapSettings(voxel_size_m=0.05, free_space="decay"))
        # a step sideways between looks, so the voxels are seen from a few places
        for i in range(12):
            semantic_map.integrate(
                floor_look(i, i < looks_with_chair, x_m=0.05 * (i % 3)),
                structure_class_ids=structure,
            )
        cloud = semantic_map.voxels()
        assert semantic_map.counts().per_class[FLOOR] > 1500
        return cloud.index[cloud.label == chair]

    everywhere = chair_voxels((), 12)
    assert len(everywhere) > 100 and everywhere[:, 2].min() == 0
    left = chair_voxels((), 3)
    # the lowest layers
    assert 0 < len(left) < len(everywhere) // 3 and set(left[:, 2].tolist()) <= {0, 1}
    assert len(chair_voxels((FLOOR,), 3)) == 0
    # a chair that stays is kept whole
    assert np.array_equal(chair_voxels((FLOOR,), 12), everywhere)


def test_removals_are_forgotten_up_to_a_checkpoint():
    fast = SemanticMap(MapSettings(voxel_size_m=0.1, free_space="decay"))
    K_ = Intrinsics(fx=8.0, fy=8.0, cx=3.5, cy=3.5, width=8, height=8)
    ones = np.ones((8, 8), np.uint16)
    fast.integrate(
        make_frame(
            np.full((8, 8), 1.0, np.float32), ones, np.full((8, 8), 0.15, np.float32), np.eye(4), K_
        )
    )
    fast.integrate(
        make_frame(
            np.full((8, 8), 3.0, np.float32),
            ones,
            np.full((8, 8), 0.9, np.float32),
            np.eye(4),
            K_,
            agent_seq=1,
        )
    )
    assert len(fast.removed_since(1)) > 0
    fast.forget_removals(2)
    assert len(fast.removed_since(2)) == 0
    with pytest.raises(RemovalsForgotten):
        fast.removed_since(1)
    with pytest.raises(RemovalsForgotten):
        fast.changed_blocks(since_seq=1)
    assert len(fast.changed_blocks(since_seq=0)) == fast.n_blocks  # from scratch: every block


# ---------------------------------------------------------------------- the paper's update,
#   unchanged sha256 of the voxel state after the 30 frames of `store_child`'s stream (odd ones as
#   frames, even ones as voxel observations), computed by the last commit before free space existed
#   (416eeda): `off` with every label kept (depth_edge_ratio 0) must stay bit for bit the paper's
#   update.
BEFORE_FREE_SPACE = {
    "weighted": ("b71f7a8420efb20af6d7946a3f559f2c0f573edd75744b18a9f6009cf9670972", 22636),
    "replace": ("1332d75ace5ebe72be24e5932db2ea8775a27d50ad5a9786a26ad6b782f6accb", 22636),
}


@pytest.mark.parametrize("rule", ["weighted", "replace"])
def test_off_is_bit_for_bit_the_update_before_free_space(rule):
    fast = SemanticMap(
        MapSettings(voxel_size_m=0.05, rule=rule, free_space="off", depth_edge_ratio=0.0)
    )
    for i in range(30):
        frame = store_child.stream_frame(i, tiled=False)
        fast.integrate(
            frame
            if i % 2
            else VoxelObservation.from_frame(frame, 0.05, rule, 0.2, depth_edge_ratio=0.0)
        )
    state = fast.voxel_state()
    digest = hashlib.sha256()
    for array in (state.index, state.hits, state.last_seq, state.classes, state.confidences):
        digest.update(np.ascontiguousarray(array).tobytes())
    assert (digest.hexdigest(), len(state)) == BEFORE_FREE_SPACE[rule]


# ---------------------------------------------------------------------- through the server
def test_a_decay_map_forgets_over_rest_and_zenoh_its_replica_too_and_after_a_restart(tmp_path):
    server = BusServer(tmp_path / "tcsm.db")
    try:
        with MapClient.http(server.url) as http, MapClient.zenoh(connect=[server.endpoint]) as bus:
            refused = http.transport.client.post(
                "/v1/maps", json={"id": "bad", "free_space": "sometimes"}
            )
            assert (
                refused.status_code == 422
                and "free_space" in refused.text
                and "decay" in refused.text
            )
            # every label kept (the chair's rim would be a depth edge): this is about free space
            assert (
                http.create_map(
                    "moved", voxel_size_m=0.05, free_space="decay", depth_edge_ratio=0.0
                ).free_space
                == "decay"
            )
            assert (
                http.create_map(
                    "kept", voxel_size_m=0.05, free_space="off", depth_edge_ratio=0.0
                ).free_space
                == "off"
            )
            ids = {
                map_id: http.register_labels(map_id, ["wall", "chair"])
                for map_id in ("moved", "kept")
            }
            with MapReplica("moved", connect=[server.endpoint]) as replica:
                for map_id in ("moved", "kept"):
                    ids_ = ids[map_id]
                    http.post_frame(map_id, chair_look(0, True, ids_["wall"], ids_["chair"]))
                chair_voxels = http.stats("moved").per_class["chair"]
                assert chair_voxels > 20 and [
                    o.label_name for o in http.objects("moved", "chair").objects
                ] == ["chair"]
                # four looks at the bare wall, by every path: frames and client-reduced voxel
                # observations, over REST and zenoh
                posts = [http.post_frame, bus.post_voxels, bus.post_frame, http.post_voxels]
                for agent_seq, post in enumerate(posts, start=1):
                    for map_id in ("moved", "kept"):
                        post(
                            map_id,
                            chair_look(agent_seq, False, ids[map_id]["wall"], ids[map_id]["chair"]),
                        )
                assert "chair" not in http.stats("moved").per_class
                # what the four looks confirmed: the wall (hit by seq 5), not the chair of seq 1
                kept_chair = http.objects("kept", "chair").objects
                assert [o.last_seen_seq for o in kept_chair] == [1]
                assert http.objects("kept", "chair", seen_since_seq=1).objects == []
                assert {
                    o.label_name
                    for o in http.objects("kept", seen_since_seq=4, structure=True).objects
                } == {"wall"}
                # `off`: the paper's memory
                assert http.stats("kept").per_class["chair"] == chair_voxels
                assert http.objects("moved", "chair").objects == []
                removed = http.voxels("moved", since_seq=1)["removed"]
                assert (
                    len(removed) == chair_voxels
                    and len(http.voxels("kept", since_seq=1)["removed"]) == 0
                )
                assert len(http.voxels("moved", since_seq=5)["removed"]) == 0
                assert replica.wait_for(5)
                snapshot = bus.snapshot("moved")
                mine = replica.voxels()
                assert len(mine["index"]) == len(snapshot["index"]) == http.stats("moved").voxels
                assert set(map(tuple, mine["index"].tolist())) == set(
                    map(tuple, snapshot["index"].tolist())
                )
                assert ids["moved"]["chair"] not in set(mine["label"].tolist())
            before = http.voxels(
                "moved", fields=("index", "label", "confidence", "hits", "last_seq")
            )
        server.stop()
        server = BusServer(tmp_path / "tcsm.db")
        with MapClient.http(server.url) as http:
            after = http.voxels(
                "moved", fields=("index", "label", "confidence", "hits", "last_seq")
            )
            in_order = [np.lexsort(np.asarray(v["index"]).T[::-1]) for v in (before, after)]
            for name in ("index", "label", "confidence", "hits", "last_seq"):
                assert np.array_equal(
                    np.asarray(before[name])[in_order[0]], np.asarray(after[name])[in_order[1]]
                ), name
            assert (
                http.stats("moved").free_space == "decay"
                and "chair" not in http.stats("moved").per_class
            )
    finally:
        server.stop()


def test_the_server_knows_the_floor_by_its_name_on_every_path(tmp_path):
    # Structure is known by label name (palette.STRUCTURE_CLASSES): the server reduces frames
    # with the map's floor id, the client its voxel observations, over REST and zenoh alike.
    server = BusServer(tmp_path / "tcsm.db")
    try:
        with MapClient.http(server.url) as http, MapClient.zenoh(connect=[server.endpoint]) as bus:
            http.create_map("room", voxel_size_m=0.05, free_space="decay")
            ids = http.register_labels("room", ["chair", "sofa", "Floor"])
            assert ids["Floor"] != FLOOR  # not the tests' own id: the server finds it by name
            for i in range(3):
                http.post_frame(
                    "room", floor_look(i, True, ids["Floor"], ids["chair"], x_m=0.05 * i)
                )
            assert http.stats("room").per_class["chair"] > 100
            posts = [http.post_frame, bus.post_voxels, bus.post_frame, http.post_voxels]
            for i in range(3, 11):
                posts[i % 4](
                    "room", floor_look(i, False, ids["Floor"], ids["chair"], x_m=0.05 * (i % 3))
                )
            assert "chair" not in http.stats("room").per_class
            assert http.objects("room", "chair").objects == []
    finally:
        server.stop()


# ---------------------------------------------------------------------- real, static frames
ROOT = Path(__file__).resolve().parents[1]
# (depth images, focal length, at most this share of the `off` map's voxels removed)
REAL_SEQUENCES = {
    "3dmatch": (
        sorted((ROOT / "tests" / "data" / "3dmatch-sample" / "seq-01").glob("*.depth.png")),
        570.342,
        0.001,
    ),
    "7scenes": (
        sorted((ROOT / "tests" / "data" / "7scenes-sample" / "seq-01").glob("*.depth.png")),
        585.0,
        0.01,
    ),
}


@pytest.mark.parametrize("name", sorted(REAL_SEQUENCES))
def test_decay_forgets_next_to_nothing_of_a_real_static_room(name):
    # Real Kinect frames of rooms that do not change: what decay removes is what the map loses
    # of real surface. The centre-cell test of a voxel's projection removed 0.8% (3DMatch) and
    # 4.7% (7-Scenes) of the voxels here, the silhouettes and grazing surfaces; testing every
    # cell under the voxel's footprint removes 0.02% and 0.5% (7-Scenes' poses are KinectFusion's,
    # not exactly consistent: some of what it removes was seen through by a pose a little off).
    paths, focal, most = REAL_SEQUENCES[name]
    assert paths, f"the {name} frames are missing"
    maps = {
        mode: SemanticMap(MapSettings(voxel_size_m=0.05, free_space=mode))
        for mode in ("off", "decay")
    }
    for i, path in enumerate(paths):
        depth, _ = read_depth_image(path)
        T = np.loadtxt(str(path).replace(".depth.png", ".pose.txt"))
        # the nearest rotation: real rotations are orthonormal to ~1e-4
        u, _, vt = np.linalg.svd(T[:3, :3])
        T[:3, :3] = u @ vt
        frame = make_frame(
            np.where(depth == 65535, 0, depth).astype(np.uint16),
            np.full(depth.shape, 65535, np.uint16),
            np.zeros(depth.shape, np.float32),
            T,
            Intrinsics(fx=focal, fy=focal, cx=320.0, cy=240.0, width=640, height=480),
            agent_seq=i,
        )
        for semantic_map in maps.values():
            semantic_map.integrate(frame)
    kept, all_ = maps["decay"].n_voxels, maps["off"].n_voxels
    assert all_ > 9000 and 1 - kept / all_ <= most, (kept, all_)


def test_work_beside_the_update_is_done_by_the_caller_when_the_helper_is_busy():
    # A decay frame's free-space image is computed by the key helper while the caller updates,
    # or by the caller itself when the helper has not started it: never waited for behind
    # another frame's work, and its errors are the caller's.
    release = threading.Event()
    started = threading.Event()

    def hold_the_helper():
        started.set()
        release.wait(10)
        return threading.current_thread().name

    held = reduction.Beside(hold_the_helper)
    assert started.wait(10)
    try:
        queued = reduction.Beside(lambda: threading.current_thread())
        assert queued.result() is threading.current_thread()

        def fails():
            raise ValueError("no image")

        with pytest.raises(ValueError, match="no image"):
            reduction.Beside(fails).result()
    finally:
        release.set()
    assert held.result() == "tcsm-keys"  # the helper computed the first, and is free again
    assert reduction.Beside(lambda: 7).result() == 7

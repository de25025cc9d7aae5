"""`nearest`: the objects of a class nearest a point, by the walk over the navigable layer where
there is one, over REST and zenoh from a real `tcsm serve`; its path lengths against the literal
grid reference (Dijkstra by hand)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from grid_reference import brute_force_distances
from hypothesis import given, settings
from hypothesis import strategies as st
from server_process import ServerProcess, free_port

from tcsm.client import MapClient
from tcsm.client.transports import TcsmError
from tcsm.schemas.voxels import VoxelObservation
from tcsm.server.layers import Grid, path_lengths

VOXEL_M = 0.05
NAMES = ["floor", "wall", "chair"]
FLOOR, WALL, CHAIR = range(3)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    shape=st.tuples(st.integers(2, 14), st.integers(2, 14)),
    free=st.floats(0.4, 0.9),
)
def test_path_lengths_match_dijkstra_by_hand(seed, shape, free):
    rng = np.random.default_rng(seed)
    navigable = rng.random(shape) < free
    grid = Grid(-3, 2, shape[0], shape[1], VOXEL_M)
    start = tuple(int(v) for v in np.argwhere(navigable)[0]) if navigable.any() else (0, 0)
    centre = ((grid.i0 + start[0] + 0.5) * VOXEL_M, (grid.j0 + start[1] + 0.5) * VOXEL_M)
    sources = np.zeros(shape, bool)
    sources[start] = navigable[start]
    expected = brute_force_distances(navigable, sources, VOXEL_M)
    got = path_lengths(navigable, grid, centre, seed_radius_m=0.0)
    assert np.array_equal(np.isfinite(got), np.isfinite(expected))
    np.testing.assert_allclose(got[np.isfinite(got)], expected[np.isfinite(expected)], atol=1e-6)


def two_rooms() -> VoxelObservation:
    """A 6 m x 4 m floor split at x = 3 m by a wall with a door at y 3.0-3.8 m; a chair on each
    side:
    one 1.5 m from the start across the wall, one 2.5 m away on the start's side."""
    i, j = np.meshgrid(np.arange(120), np.arange(80), indexing="ij")
    floor = np.stack([i.ravel(), j.ravel(), np.zeros(i.size, int)], axis=1)
    wall = np.array([(60, b, k) for b in range(80) if not 60 <= b < 76 for k in range(1, 40)])
    chairs = [
        np.array([(cx + a, cy + b, k) for a in range(8) for b in range(8) for k in range(1, 18)])
        for cx, cy in ((66, 16), (16, 16))
    ]
    index = np.concatenate([floor, wall, *chairs]).astype(np.int32)
    labels = np.concatenate(
        [
            np.full(len(floor), FLOOR),
            np.full(len(wall), WALL),
            np.full(sum(map(len, chairs)), CHAIR),
        ]
    ).astype(np.uint16)
    n = len(index)
    return VoxelObservation(
        index,
        labels,
        np.ones(n, np.uint32),
        np.full(n, 0.8),
        np.zeros(n),
        VOXEL_M,
        "weighted",
        0.2,
        "robot-1",
        1,
        time.time(),
    )


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    process = ServerProcess(
        tmp_path_factory.mktemp("nearest") / "tcsm.db", "--zenoh-listen", endpoint
    )
    with MapClient.http(process.url) as client:
        client.create_map("home", voxel_size_m=VOXEL_M)
        client.register_labels("home", NAMES)
        client.post_observation("home", two_rooms())
    yield process, endpoint
    process.stop()


def test_the_nearest_chair_is_the_one_the_robot_can_walk_to_first(server):
    process, endpoint = server
    # west of the wall; the east chair is 0.8 m away through it, the west one 1.5 m
    start = (2.5, 1.0)
    with MapClient.http(process.url) as client, MapClient.zenoh(connect=[endpoint]) as bus:
        answer = client.nearest("home", "chair", start)
        assert bus.nearest("home", "chair", start) == answer  # one answer on both transports
        assert [o.distance_by for o in answer.objects] == ["path", "path"]
        west, east = answer.objects
        assert west.centroid_W[0] < 3.0 < east.centroid_W[0]
        # The walk to the west chair: to within 1 m of its box (x 0.8-1.2, y 0.8-1.2), about 0.3 m
        # from the start; the east one round the wall's end through the door (y 3.0-3.8).
        assert west.distance_m == pytest.approx(np.hypot(2.5 - 1.2, 0) - 1.0, abs=0.1)
        # up 2 m to the door, through it, and down to within 1 m of the chair's box (y <= 2.2): >=
        # 2.8 m
        assert 2.8 <= east.distance_m <= 4.0 and east.distance_m > west.distance_m + 2.0
        straight = client.objects("home", "chair", near_W=(*start, 0.4))
        # by the straight line the east chair is nearer
        assert straight.objects[0].centroid_W[0] > 3.0
        assert client.nearest("home", "chair", start, limit=1).objects == [west]
    # Hostile or wrong input: a clear 4xx, the same on both transports.
    for params, status, says in (
        ({"label": "sofa", "near": "1,1"}, 404, "no label 'sofa'"),
        ({"label": "chair", "near": "a,1"}, 422, "near must be 2 or 3 finite numbers"),
        ({"label": "chair", "near": "1,1", "limit": 1000}, 422, "limit"),
        ({"label": "chair", "near": "1,1", "detour_m": 1e9}, 422, "detour_m"),
    ):
        for transport in (MapClient.http(process.url), MapClient.zenoh(connect=[endpoint])):
            with transport as c, pytest.raises(TcsmError) as error:
                c.transport.call("nearest", "home", params=params)
            assert error.value.status == status and says in str(error.value), (
                params,
                str(error.value),
            )


def test_an_object_keeps_its_id_whatever_it_is_asked_at(server):
    # The dashboard lists the agent's view of every class (confidence 0.5, computed afresh) and asks
    # nearest for one class: the same chair must be the same id in both, and in the inventory.
    process, _ = server
    with MapClient.http(process.url) as client:
        inventory = {o.object_id for o in client.objects("home", "chair").objects}
        every = {
            o.object_id
            for o in client.objects("home", min_confidence=0.5, min_voxels=30).objects
            if o.label_name == "chair"
        }
        one_class = {
            o.object_id for o in client.objects("home", "chair", min_confidence=0.5).objects
        }
        nearest = {o.object_id for o in client.nearest("home", "chair", (2.5, 1.0)).objects}
        assert len(inventory) == 2 and inventory == every == one_class == nearest


def test_with_no_walk_in_the_layers_the_nearest_is_by_the_straight_line(server):
    process, _ = server
    with MapClient.http(process.url) as client:
        answer = client.nearest("home", "chair", (20.0, 20.0))  # off the map: no floor to walk from
        assert [o.distance_by for o in answer.objects] == ["straight", "straight"]
        expected = sorted(
            np.hypot(o.centroid_W[0] - 20, o.centroid_W[1] - 20) for o in answer.objects
        )
        assert [o.distance_m for o in answer.objects] == pytest.approx(expected)

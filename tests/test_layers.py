"""The planner's bird's-eye layers, checked against a literal per-voxel reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcsm.schemas import VoxelObservation
from tcsm.server.layers import Grid, LayerError, LayerParams, compute_layers
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings

VOXEL_M = 0.1
WALL, CHAIR, SOFA = 0, 1, 2


def make_map(index, labels, confidences) -> SemanticMap:
    semantic_map = SemanticMap(MapSettings(voxel_size_m=VOXEL_M))
    semantic_map.integrate(
        VoxelObservation(
            voxel_index=np.asarray(index, np.int32).reshape(-1, 3),
            class_id=np.asarray(labels, np.uint16),
            n=np.ones(len(labels), np.uint32),
            first_confidence=np.asarray(confidences, np.float64),
            rest_weighted=np.zeros(len(labels)),
            voxel_size_m=VOXEL_M,
            rule="weighted",
            gamma=0.2,
            agent_id="a",
            agent_seq=0,
        )
    )
    return semantic_map


def reference_layers(semantic_map: SemanticMap, grid: Grid, p: LayerParams):
    """One voxel at a time, one cell at a time, as the module docstring defines the layers."""
    shape = (grid.nx, grid.ny)
    floor, obstacle, wall, explored = (np.zeros(shape, bool) for _ in range(4))
    best = {c: np.zeros(shape, np.float32) for c in p.classes}
    top = max(p.agent_height_m, p.wall_min_height_m + VOXEL_M)
    cloud = semantic_map.voxels()
    for index, label, confidence in zip(cloud.index, cloud.label, cloud.confidence, strict=True):
        i, j = int(index[0]) - grid.i0, int(index[1]) - grid.j0
        h = (index[2] + 0.5) * VOXEL_M - p.floor_z_m
        if (
            not (0 <= i < grid.nx and 0 <= j < grid.ny)
            or h < -p.step_height_m - 1e-9
            or h > top + 1e-9
        ):
            continue
        explored[i, j] = True
        if h <= p.step_height_m + 1e-9:
            floor[i, j] = True
        elif h <= p.agent_height_m + 1e-9:
            obstacle[i, j] = True
        if abs(h - p.wall_min_height_m) <= VOXEL_M + 1e-9 or (
            int(label) in p.wall_classes and h > p.step_height_m + 1e-9
        ):
            wall[i, j] = True
        if int(label) in best:
            best[int(label)][i, j] = max(best[int(label)][i, j], confidence)
    navigable = floor & ~obstacle & ~wall
    if p.agent_xy_W is not None:
        ax, ay = p.agent_xy_W
        frontier_cells = [
            (i, j)
            for i in range(grid.nx)
            for j in range(grid.ny)
            if navigable[i, j]
            and ((grid.i0 + i + 0.5) * VOXEL_M - ax) ** 2
            + ((grid.j0 + j + 0.5) * VOXEL_M - ay) ** 2
            <= p.seed_radius_m**2 + 1e-12
        ]
        reached = np.zeros(shape, bool)
        while frontier_cells:
            i, j = frontier_cells.pop()
            if reached[i, j]:
                continue
            reached[i, j] = True
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                a, b = i + di, j + dj
                if 0 <= a < grid.nx and 0 <= b < grid.ny and navigable[a, b] and not reached[a, b]:
                    frontier_cells.append((a, b))
        navigable = reached
    frontier = np.zeros(shape, bool)
    for i, j in zip(*np.nonzero(navigable), strict=True):
        for a, b in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if 0 <= a < grid.nx and 0 <= b < grid.ny and not explored[a, b]:
                frontier[i, j] = True
    return dict(
        floor=floor,
        obstacle=obstacle,
        wall=wall,
        explored=explored,
        navigable=navigable,
        frontier=frontier,
    ), best


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31),
    n=st.integers(1, 400),
    with_agent=st.booleans(),
    # far ones: nothing there
    floor_z=st.sampled_from([0.0, 0.05, -0.1, 1e18, -1e18, 1e308, -1e308]),
)
def test_layers_match_the_literal_reference(seed, n, with_agent, floor_z):
    rng = np.random.default_rng(seed)
    index = np.unique(
        np.column_stack(
            [rng.integers(-3, 15, n), rng.integers(-3, 15, n), rng.integers(-3, 20, n)]
        ),
        axis=0,
    )
    labels = rng.choice([WALL, CHAIR, SOFA, 65535], len(index))
    semantic_map = make_map(index, labels, rng.uniform(0.05, 1.0, len(index)))
    params = LayerParams(
        floor_z_m=floor_z,
        agent_xy_W=(0.35, 0.45) if with_agent else None,
        seed_radius_m=0.5,
        wall_classes=(WALL,),
        classes=(CHAIR, SOFA),
    )
    grid = Grid.for_box(-0.2, -0.25, 1.2, 1.05, VOXEL_M)
    layers = compute_layers(semantic_map, grid, params)
    expected, best = reference_layers(semantic_map, grid, params)
    for name, grid_expected in expected.items():
        assert np.array_equal(getattr(layers, name), grid_expected), name
    for c in (CHAIR, SOFA):
        assert np.array_equal(layers.best_confidence[c], best[c])
    assert layers.seq == 1


def test_a_room_floor_is_navigable_up_to_its_walls_and_frontiers_at_the_unseen_door():
    # A 2 m x 2 m floor at z index 0 with walls along x = 0 and x = 1.9 m, 2 m tall; a chair in it.
    floor = [(i, j, 0) for i in range(20) for j in range(20)]
    walls = [(i, j, k) for i in (0, 19) for j in range(20) for k in range(20)]
    chair = [(i, j, k) for i in range(8, 11) for j in range(8, 11) for k in range(1, 9)]
    labels = [3] * len(floor) + [WALL] * len(walls) + [CHAIR] * len(chair)
    semantic_map = make_map(floor + walls + chair, labels, [0.9] * len(labels))
    layers = compute_layers(
        semantic_map,
        Grid.for_box(-0.5, 0.0, 2.45, 1.95, VOXEL_M),
        LayerParams(agent_xy_W=(0.5, 0.5), wall_classes=(WALL,), classes=(CHAIR,)),
    )
    # cells 0..4 are x < 0 (never seen), 5 and 24 the walls, 6..23 the floor
    assert layers.wall[[5, 24]].all() and not layers.wall[6:24].any()
    assert layers.navigable[6:24].sum() == 18 * 20 - 9
    assert not layers.navigable[13:16, 8:11].any() and layers.obstacle[13:16, 8:11].all()
    assert layers.best_confidence[CHAIR][13:16, 8:11] == pytest.approx(0.9)
    # walls close the room on both sides; y is open but the box ends there
    assert not layers.frontier.any()
    # Open a doorway in the wall at x = 1.9 m: the floor next to it becomes a frontier.
    semantic_map = make_map(
        floor + [w for w in walls if not (w[0] == 19 and 5 <= w[1] < 10)],
        [3] * len(floor) + [WALL] * (len(walls) - 100),
        [0.9] * (len(floor) + len(walls) - 100),
    )
    semantic_map_floor = compute_layers(
        semantic_map,
        Grid.for_box(-0.5, 0.0, 2.45, 1.95, VOXEL_M),
        LayerParams(agent_xy_W=(0.5, 0.5), wall_classes=(WALL,)),
    )
    assert semantic_map_floor.frontier[24, 5:10].all() and semantic_map_floor.frontier.sum() == 5


def test_bad_layer_requests_say_what_is_wrong():
    with pytest.raises(LayerError, match="minimum must not exceed its maximum"):
        Grid.for_box(1.0, 0.0, 0.0, 1.0, VOXEL_M)
    with pytest.raises(LayerError, match="at most"):
        Grid.for_box(0.0, 0.0, 1000.0, 1000.0, 0.05)
    with pytest.raises(LayerError, match="agent_height_m"):
        LayerParams(agent_height_m=0.1, step_height_m=0.2)
    with pytest.raises(LayerError, match="finite"):
        Grid.for_box(0.0, 0.0, float("nan"), 1.0, VOXEL_M)
    with pytest.raises(
        LayerError,
        match=r"the box must lie within the map's range, x and y in \[-104858, 104858\] m",
    ):
        Grid.for_box(1e18, 0.0, 1e18, 1.0, VOXEL_M)

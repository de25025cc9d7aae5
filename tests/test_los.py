"""Line of sight and the viewshed, checked against literal geometric references."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcsm.server import los
from tcsm.server.layers import Grid, LayerError
from tcsm.server.los import pairwise_2d, pairwise_3d, viewshed


def segment_crosses_box(p, q, lo, hi) -> bool:
    """Liang-Barsky: does the segment p->q pass through the open box (lo, hi) over positive
    length?"""
    t0, t1 = 0.0, 1.0
    for axis in range(len(p)):
        d = q[axis] - p[axis]
        if d == 0:
            if not lo[axis] < p[axis] < hi[axis]:
                return False
            continue
        a, b = (lo[axis] - p[axis]) / d, (hi[axis] - p[axis]) / d
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return t1 - t0 > 1e-9


def reference_clear(blocked: np.ndarray, p, q) -> bool:
    """Literal Eq. 6: no blocked cell, other than those of p and q, meets the segment."""
    ends = {tuple(math.floor(c) for c in p), tuple(math.floor(c) for c in q)}
    for cell in zip(*np.nonzero(blocked), strict=True):
        if tuple(int(c) for c in cell) in ends:
            continue
        lo = np.asarray(cell, dtype=float)
        if segment_crosses_box(p, q, lo, lo + 1):
            return False
    return True


off_grid = st.floats(0.02, 0.98)
coordinate = st.builds(lambda whole, part: whole + part, st.integers(-2, 13), off_grid)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31),
    origins=st.lists(st.tuples(coordinate, coordinate), min_size=1, max_size=4),
    targets=st.lists(st.tuples(coordinate, coordinate), min_size=1, max_size=4),
)
def test_pairwise_2d_matches_the_literal_definition(seed, origins, targets):
    rng = np.random.default_rng(seed)
    wall = rng.random((12, 12)) < 0.15
    grid = Grid(0, 0, 12, 12, 1.0)
    got = pairwise_2d(wall, grid, np.array(origins), np.array(targets))
    expected = [[reference_clear(wall, o, t) for t in targets] for o in origins]
    assert got.tolist() == expected


@settings(max_examples=80, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31),
    origins=st.lists(st.tuples(coordinate, coordinate, coordinate), min_size=1, max_size=3),
    targets=st.lists(st.tuples(coordinate, coordinate, coordinate), min_size=1, max_size=3),
)
def test_pairwise_3d_matches_the_literal_definition(seed, origins, targets):
    rng = np.random.default_rng(seed)
    occupied = rng.random((8, 8, 8)) < 0.08
    corner = np.array([2, 2, 2])
    # Points are in voxel units relative to the grid corner; the world voxel size is 0.1 m.
    got = pairwise_3d(
        occupied,
        corner,
        0.1,
        (np.array(origins) + corner) * 0.1,
        (np.array(targets) + corner) * 0.1,
    )
    expected = [[reference_clear(occupied, o, t) for t in targets] for o in origins]
    assert got.tolist() == expected


def test_a_wall_blocks_and_a_door_lets_through():
    grid = Grid.for_box(0.0, 0.0, 1.99, 1.99, 0.05)
    wall = np.zeros((grid.nx, grid.ny), dtype=bool)
    wall[20, :] = True  # a wall along x = 1.0 m
    wall[20, 18:22] = False  # with a door from y = 0.9 to 1.1 m
    origins = np.array([[0.5, 1.0], [0.5, 0.2]])
    targets = np.array([[1.5, 1.0], [1.5, 0.2], [0.6, 0.3]])
    assert pairwise_2d(wall, grid, origins, targets).tolist() == [
        [True, False, True],
        [False, False, True],
    ]


def test_a_target_inside_a_wall_cell_is_still_visible():
    grid = Grid(0, 0, 10, 10, 1.0)
    wall = np.zeros((10, 10), dtype=bool)
    wall[5, 5] = True
    assert pairwise_2d(wall, grid, np.array([[1.5, 5.5]]), np.array([[5.5, 5.5]])).tolist() == [
        [True]
    ]
    assert pairwise_2d(wall, grid, np.array([[1.5, 5.5]]), np.array([[8.5, 5.5]])).tolist() == [
        [False]
    ]


def test_viewshed_is_the_range_disc_in_the_open_and_respects_walls():
    grid = Grid(0, 0, 41, 41, 0.1)
    wall = np.zeros((41, 41), dtype=bool)
    target = np.array([[2.05, 2.05]])
    open_field = viewshed(wall, grid, target, 1.0)
    ii, jj = np.meshgrid(np.arange(41), np.arange(41), indexing="ij")
    disc = ((ii + 0.5) * 0.1 - 2.05) ** 2 + ((jj + 0.5) * 0.1 - 2.05) ** 2 <= 1.0 + 1e-9
    assert np.array_equal(open_field, disc)
    wall[25, :] = True  # a wall at x = 2.5 m: nothing beyond it sees the target
    walled = viewshed(wall, grid, target, 1.0)
    assert not walled[25:].any() and np.array_equal(walled[:25], disc[:25])


def exact_viewshed(wall, grid, targets, range_m):
    """Literal: a cell is visible when its centre sees some target within range (pairwise LoS)."""
    n = grid.nx
    centres = np.stack(
        np.meshgrid(
            (np.arange(n) + 0.5) * grid.resolution_m,
            (np.arange(n) + 0.5) * grid.resolution_m,
            indexing="ij",
        ),
        -1,
    ).reshape(-1, 2)
    near = np.linalg.norm(centres[:, None, :] - targets[None], axis=2) <= range_m
    exact = (pairwise_2d(wall, grid, centres, targets) & near).any(axis=1).reshape(n, n)
    target_cells = np.zeros_like(wall)
    cells = np.floor(targets / grid.resolution_m).astype(int)
    target_cells[cells[:, 0], cells[:, 1]] = True
    return exact & (~wall | target_cells)


@pytest.mark.parametrize("layout", ["rooms", "clutter"])
def test_viewshed_agrees_with_pairwise_on_all_but_a_fringe(layout):
    rng = np.random.default_rng(7)
    grid = Grid(0, 0, 60, 60, 0.1)
    if layout == "rooms":  # walls with doors, as in a house
        wall = np.zeros((60, 60), dtype=bool)
        wall[30, :], wall[:, 20], wall[:, 45] = True, True, True
        wall[30, 10:18], wall[40:48, 20], wall[5:12, 45] = False, False, False
    else:  # scattered single wall cells: the worst case for shadow edges
        wall = rng.random((60, 60)) < 0.04
    targets = rng.uniform(1.0, 5.0, size=(6, 2))
    visible = viewshed(wall, grid, targets, 2.5)
    exact = exact_viewshed(wall, grid, targets, 2.5)
    assert exact.sum() > 1000
    # A viewshed cell sees a target from some point of it, so it may hold a few more cells than
    # the centre-to-centre test, and misses almost none.
    missed, extra = np.count_nonzero(exact & ~visible), np.count_nonzero(visible & ~exact)
    assert missed <= 0.01 * exact.sum()
    assert extra <= (0.03 if layout == "rooms" else 0.15) * exact.sum()


def test_a_large_target_sees_what_all_its_points_see():
    """The outline of a block of targets stands in for all of them."""
    grid = Grid(0, 0, 60, 60, 0.1)
    wall = np.zeros((60, 60), dtype=bool)
    wall[30, :], wall[:, 20] = True, True
    wall[30, 10:18], wall[40:48, 20] = False, False
    block = np.stack(
        np.meshgrid(np.arange(35, 45) * 0.1 + 0.05, np.arange(30, 40) * 0.1 + 0.05, indexing="ij"),
        -1,
    ).reshape(-1, 2)
    visible = viewshed(wall, grid, block, 1.5)
    exact = exact_viewshed(wall, grid, block, 1.5)
    assert np.count_nonzero(exact & ~visible) <= 0.01 * exact.sum()
    assert np.count_nonzero(visible & ~exact) <= 0.03 * exact.sum()


def test_bad_los_requests_say_what_is_wrong():
    grid = Grid(0, 0, 4, 4, 1.0)
    wall = np.zeros((4, 4), dtype=bool)
    with pytest.raises(LayerError, match="origins must be a list of points"):
        pairwise_2d(wall, grid, np.zeros((2, 4)), np.zeros((1, 2)))
    with pytest.raises(LayerError, match="targets is empty"):
        pairwise_2d(wall, grid, np.zeros((1, 2)), np.zeros((0, 2)))
    with pytest.raises(LayerError, match="finite"):
        pairwise_2d(wall, grid, np.array([[np.nan, 0]]), np.zeros((1, 2)))
    with pytest.raises(LayerError, match="range_m must be a positive number"):
        viewshed(wall, grid, np.zeros((1, 2)), -1.0)
    with pytest.raises(LayerError, match="pairs; at most"):
        pairwise_2d(wall, grid, np.zeros((1001, 2)), np.zeros((1000, 2)))


def dense_ring(range_cells: float) -> np.ndarray:
    """The ring as its definition says it: every cell of the (2r+1)^2 square, kept by distance."""
    r = int(math.ceil(range_cells)) + 1
    di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    distance = np.hypot(di, dj)
    on_ring = (distance >= range_cells + 0.5) & (distance < range_cells + 1.5)
    return np.column_stack([di[on_ring], dj[on_ring]]).astype(np.int64)


@given(st.floats(0.0, 400.0))
@settings(max_examples=60, deadline=None)
def test_the_viewsheds_ring_is_the_digital_circle_without_the_disc(range_cells):
    # Built row by row around the circle's crossings: the same cells in the same order as the
    # dense definition, which at the 4096-cell limit allocated 1.7 GB for one small request.
    assert np.array_equal(los._ring(range_cells), dense_ring(range_cells))


def test_a_viewshed_too_costly_to_walk_is_refused_before_it_runs():
    grid = Grid(0, 0, 20, 20, 0.05)
    wall = np.zeros((20, 20), dtype=np.bool_)
    one = np.array([[0.5, 0.5]])
    # a 1 m box, one target, 4094 cells: ~1e8 steps, allowed
    assert viewshed(wall, grid, one, 204.7).all()
    row = np.column_stack([np.linspace(0.0, 0.95, 20), np.full(20, 0.5)])  # 20 outline cells
    with pytest.raises(
        LayerError,
        match=r"walks up to .* cells; at most 2e\+08 are allowed: ask for a smaller range_m",
    ):
        viewshed(wall, grid, row, 204.7)
    assert viewshed(wall, grid, row, 3.0).all()


def test_line_of_sight_too_costly_to_walk_is_refused_before_it_runs():
    # 500 x 500 pairs across a 100 m x 100 m grid of 10 cm cells: up to 5e8 cell steps (the issue's
    # 1000 x 1000 took 52 s); half as many pairs on half the grid is fine.
    grid = Grid(0, 0, 1000, 1000, 0.1)
    wall = np.zeros((1000, 1000), dtype=np.bool_)
    rng = np.random.default_rng(0)
    origins, targets = rng.uniform(0, 100, (500, 2)), rng.uniform(0, 100, (500, 2))
    with pytest.raises(
        LayerError, match=r"500 x 500 pairs across 1000 x 1000 cells walks up to 5e\+08 cells"
    ):
        pairwise_2d(wall, grid, origins, targets)
    small = Grid(0, 0, 500, 500, 0.1)
    assert pairwise_2d(
        np.zeros((500, 500), dtype=np.bool_), small, origins[:200] / 2, targets[:200] / 2
    ).all()
    occupied = np.zeros((400, 400, 40), dtype=np.bool_)
    with pytest.raises(
        LayerError, match="line of sight of 500 x 500 pairs across 400 x 400 x 40 cells walks up to"
    ):
        pairwise_3d(
            occupied,
            (0, 0, 0),
            0.1,
            np.column_stack([origins / 3, np.ones(500)]),
            np.column_stack([targets / 3, np.ones(500)]),
        )

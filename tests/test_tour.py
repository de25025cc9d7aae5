"""The camera tour (tcsm.agent.nav.tour): every reachable room swept, in the simulator's moves."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import ndimage

from tcsm.agent.nav.tour import SWEEP_TURNS, _clear, camera_tour
from tcsm.agent.sim.generator import generate_house
from tcsm.agent.sim.scene import Room, Scene, Wall
from tcsm.agent.sim.simulator import FORWARD_M, TURN_RAD, NavGrid, Simulator


@pytest.fixture(scope="module")
def simulator():
    return Simulator(generate_house(0, n_rooms=10))


def turns_rad(tour):
    return np.abs((np.diff(tour[:, 2]) + math.pi) % (2 * math.pi) - math.pi)


def test_every_pose_is_one_simulator_move_on_navigable_floor(simulator):
    for seed in (0, 1):
        tour = camera_tour(simulator.scene, simulator.grid, seed)
        steps, turns = np.linalg.norm(np.diff(tour[:, :2], axis=0), axis=1), turns_rad(tour)
        assert steps.max() <= FORWARD_M + 1e-9 and turns.max() <= TURN_RAD + 1e-9
        assert not np.any((steps > 1e-9) & (turns > 1e-9))  # a move turns or steps, never both
        assert all(simulator.grid.is_navigable(xy) for xy in tour[:, :2])


def test_every_reachable_room_gets_a_full_sweep(simulator):
    scene, grid = simulator.scene, simulator.grid
    tour = camera_tour(scene, grid, 0)
    turning = (turns_rad(tour) > 1e-9) & (
        np.linalg.norm(np.diff(tour[:, :2], axis=0), axis=1) < 1e-9
    )
    # Runs of turns on the spot: a sweep is SWEEP_TURNS of them (then perhaps a turn towards the
    # next room); a turn before a walk alone is half a turn at most.
    edges = np.diff(np.r_[0, turning.astype(int), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    lengths = ends - starts
    sweeps = starts[lengths >= SWEEP_TURNS]
    assert np.all(lengths[lengths < SWEEP_TURNS] <= SWEEP_TURNS // 2)
    spots = tour[sweeps, :2]
    assert SWEEP_TURNS * TURN_RAD == pytest.approx(2 * math.pi)
    regions, _ = ndimage.label(grid.navigable)
    largest = regions == np.argmax(np.bincount(regions.ravel())[1:]) + 1
    swept = set()
    for room in scene.rooms:
        cells = grid.cells_in(room.polygon)
        if (cells & largest).any():
            inside = [cells[grid.cell(xy)] for xy in spots]
            assert any(inside), room.id
            swept.add(room.id)
    assert len(swept) >= len(scene.rooms) - 1
    assert len(spots) == len(swept)  # one sweep per room


def test_the_seed_chooses_the_tour(simulator):
    scene, grid = simulator.scene, simulator.grid
    np.testing.assert_array_equal(camera_tour(scene, grid, 3), camera_tour(scene, grid, 3))
    first, other = camera_tour(scene, grid, 3), camera_tour(scene, grid, 4)
    assert first.shape != other.shape or not np.allclose(first, other)


def test_a_house_with_no_room_to_stand_in_has_no_tour():
    corners = np.array([[0.0, 0.0], [0.3, 0.0], [0.3, 0.3], [0.0, 0.3]])  # narrower than the body
    walls = [Wall(corners[k], corners[(k + 1) % 4]) for k in range(4)]
    scene = Scene("closet", [Room("room-0", "bathroom", corners)], walls, [], [])
    with pytest.raises(ValueError, match="no navigable room"):
        camera_tour(scene, NavGrid(scene))


def test_a_straight_line_never_cuts_the_corner_of_a_blocked_cell():
    navigable = np.ones((4, 4), bool)
    navigable[2, 1] = False
    grid = SimpleNamespace(
        origin=np.zeros(2), resolution_m=1.0, shape=navigable.shape, navigable=navigable
    )
    assert _clear(grid, np.array([0.5, 0.5]), np.array([3.5, 0.5]))  # along row 0
    assert not _clear(grid, np.array([0.5, 0.5]), np.array([3.5, 1.15]))  # clips cell (2, 1)
    assert not _clear(grid, np.array([1.5, 2.5]), np.array([2.5, 1.5]))  # through the corner (2, 2)
    assert _clear(grid, np.array([0.5, 3.5]), np.array([3.5, 3.5]))

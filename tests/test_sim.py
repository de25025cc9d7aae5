"""The simulator: scenes, the camera, bodies, noise, episodes, ProcTHOR houses, `tcsm sim`."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from grid_reference import brute_force_distances
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from tcsm.agent.sim.episodes import (
    BLOS_DISTANCE_M,
    BLOS_SEEN_PIXELS,
    blos_episodes,
    crosses_wall,
    distance_to,
    grid_graph,
    make_episodes,
    sight_blockers,
    spl,
    succeeded,
    success_region,
    summary,
    task_sequences,
    wall_pieces,
)
from tcsm.agent.sim.generator import (
    generate_hm3d_home,
    generate_house,
    generate_large_home,
    inside_door,
)
from tcsm.agent.sim.noise import PRESETS, SegmentationNoise, boundaries
from tcsm.agent.sim.procthor import load_house
from tcsm.agent.sim.scene import (
    CATEGORIES,
    CLASS_ID,
    FLOOR_ID,
    GOAL_CATEGORIES,
    WALL_ID,
    Box,
    Door,
    Room,
    Scene,
    SceneFormatError,
    SceneObject,
    Wall,
)
from tcsm.agent.sim.scene_spec import load_scene
from tcsm.agent.sim.simulator import BODY_RADIUS_M, CAMERA, BodyState, Simulator
from tcsm.schemas.frame import UNLABELED

# a copy of the sample house and the asset database
PROCTHOR = Path(__file__).parent / "data" / "procthor"


def one_room(objects=(), width=6.0, depth=4.0) -> Scene:
    corners = [(0, 0), (width, 0), (width, depth), (0, depth)]
    walls = [
        Wall(np.array(corners[k], float), np.array(corners[(k + 1) % 4], float)) for k in range(4)
    ]
    return Scene(
        "box-room",
        [Room("room-0", "living_room", np.array(corners, float))],
        walls,
        [],
        list(objects),
    )


def test_depth_is_the_distance_to_the_wall_and_the_box_and_ids_hit_them():
    box = SceneObject(
        10, "cabinet", [Box(np.array([3.0, 2.0, 0.5]), np.array([0.5, 0.5, 1.0]))], "room-0"
    )
    sim = Simulator(one_room([box]))
    view = sim.render(BodyState(1.0, 2.0, 0.0))
    centre = (CAMERA.height // 2, CAMERA.width // 2)
    assert view.depth_m[centre] == pytest.approx(3.0 - 0.25 - 1.0, abs=1e-4)  # the box's near face
    assert view.instance[centre] == 10 and view.class_id[centre] == CLASS_ID["cabinet"]
    # Every pixel on the far wall (plane x = 6 - 0.05) has z-depth 4.95 m: the wall is square to the
    # camera.
    on_wall = view.instance == WALL_ID
    wall_depth = view.depth_m[on_wall]
    far = wall_depth[np.abs(wall_depth - 4.95) < 0.01]
    assert far.size > 10_000 and np.allclose(far, 4.95, atol=1e-4)
    assert (view.instance[-1] == FLOOR_ID).all()  # the bottom row sees the floor
    assert view.class_id[-1, 0] == CLASS_ID["floor"] and view.rgb.shape == (480, 640, 3)
    # Looking at the floor from the camera height: the bottom row's depth follows from the geometry.
    v = CAMERA.height - 1
    expected = 0.88 / ((v - CAMERA.cy) / CAMERA.fy)
    assert view.depth_m[v, CAMERA.width // 2] == pytest.approx(expected, rel=1e-4)


def test_bodies_in_several_threads_render_what_each_alone_would_see():
    from concurrent.futures import ThreadPoolExecutor

    simulator = Simulator(generate_house(3))
    poses = [
        BodyState(*simulator.grid.center(cell), yaw)
        for cell, yaw in zip(
            np.argwhere(simulator.grid.navigable)[::4000][:6], np.linspace(-3, 3, 6), strict=False
        )
    ]
    alone = [simulator.render(body).depth_m for body in poses]
    assert len({float(d.sum()) for d in alone}) == len(poses)  # six different views
    with ThreadPoolExecutor(4) as pool:
        together = list(
            pool.map(lambda k: (k, simulator.render(poses[k % len(poses)]).depth_m), range(48))
        )
    for k, depth in together:
        np.testing.assert_array_equal(depth, alone[k % len(poses)])


def test_collisions_stop_the_body_at_walls_and_slide_it_along_them():
    sim = Simulator(one_room())
    body = sim.spawn(4.0, 2.0, 0.0)
    for _ in range(20):
        sim.act(body, "move_forward")
    assert body.collisions > 0
    assert 6.0 - 0.05 - BODY_RADIUS_M - 0.06 <= body.x <= 6.0 - 0.05 - BODY_RADIUS_M
    assert body.y == pytest.approx(2.0)
    # Into the wall at 30 deg from its normal: the body slides along it (y keeps changing).
    sim.act(body, "turn_left")
    y_before = body.y
    for _ in range(3):
        sim.act(body, "move_forward")
    assert body.y > y_before + 0.3 and body.x <= 6.0 - 0.05 - BODY_RADIUS_M
    # Turning is exact, and stop stops.
    sim.act(body, "turn_right")
    assert body.yaw_rad == pytest.approx(0.0, abs=1e-9)
    sim.act(body, "stop")
    assert body.stopped and body.steps == 26
    with pytest.raises(ValueError, match="unknown action"):
        sim.act(body, "jump")
    with pytest.raises(ValueError, match="not navigable"):
        sim.spawn(0.05, 0.05)
    # Two bodies share the simulator and move independently.
    other = sim.spawn(2.0, 1.0, math.pi / 2, agent_id="robot-2")
    sim.act(other, "move_forward")
    assert (
        (other.x, other.y) == pytest.approx((2.0, 1.25)) and body.steps == 26 and other.steps == 1
    )


def test_the_same_seed_gives_the_same_house_and_every_room_is_reachable():
    assert generate_house(5).to_json() == generate_house(5).to_json()
    assert generate_house(5).to_json() != generate_house(6).to_json()
    goal_sets, others = [], set()
    for seed in range(12):
        scene = generate_house(seed)
        assert 3 <= len(scene.rooms) <= 10
        # Doors connect all rooms.
        linked = {scene.rooms[0].id}
        for _ in scene.rooms:
            for door in scene.doors:
                if linked & set(door.rooms):
                    linked |= set(door.rooms)
        assert linked == {r.id for r in scene.rooms}
        categories = {o.category for o in scene.objects}
        others |= categories - set(GOAL_CATEGORIES)
        goal_sets.append(categories & set(GOAL_CATEGORIES))
        # Every room's floor can be reached from the house's main navigable area (through doors).
        sim = Simulator(scene)
        components, _ = ndimage.label(sim.grid.navigable)
        main = np.argmax(np.bincount(components.ravel())[1:]) + 1
        field = distance_to(sim.grid, components == main)
        for room in scene.rooms:
            inside = np.argwhere(sim.grid.navigable & _room_mask(sim.grid, room))
            assert np.isfinite(field[inside[:, 0], inside[:, 1]]).any(), (seed, room.type)
    assert any(len(s) < len(GOAL_CATEGORIES) for s in goal_sets)  # some houses lack some goals
    assert set().union(*goal_sets) == set(GOAL_CATEGORIES) and len(others) >= 15
    # several of a goal
    assert max(len(generate_house(s).instances_of("chair")) for s in range(12)) >= 3


def test_a_large_home_has_hm3d_scale_a_corridor_and_rooms_reached_only_through_others():
    assert load_scene("seed:4:large", None).to_json() == generate_large_home(4).to_json()
    # apartments unchanged
    assert load_scene("seed:4", None).to_json() == generate_house(4).to_json()
    assert generate_large_home(4).to_json() != generate_large_home(5).to_json()
    inner_rooms = 0
    for seed in range(6):
        scene = generate_large_home(seed)
        areas = [np.ptp(r.polygon[:, 0]) * np.ptp(r.polygon[:, 1]) for r in scene.rooms]
        assert 12 <= len(scene.rooms) <= 20 and 150 <= sum(areas) <= 300, seed
        types = [r.type for r in scene.rooms]
        assert (
            types.count("hallway") == 1
            and types.count("kitchen") == 1
            and types.count("bedroom") >= 2
        )
        hall = scene.rooms[types.index("hallway")].id
        neighbours: dict[str, set[str]] = {r.id: set() for r in scene.rooms}
        for door in scene.doors:
            a, b = door.rooms
            neighbours[a].add(b)
            neighbours[b].add(a)
        # The doors join every room; some rooms have no door on the corridor, only through another
        # room.
        linked, frontier = {hall}, [hall]
        while frontier:
            for other in neighbours[frontier.pop()] - linked:
                linked.add(other)
                frontier.append(other)
        assert linked == set(neighbours), seed
        inner_rooms += sum(1 for r in scene.rooms if r.id != hall and hall not in neighbours[r.id])
        # Every room's floor is reachable on the navigable grid; common goals come several times.
        sim = Simulator(scene)
        components, _ = ndimage.label(sim.grid.navigable)
        main = np.argmax(np.bincount(components.ravel())[1:]) + 1
        for room in scene.rooms:
            assert (sim.grid.navigable & _room_mask(sim.grid, room) & (components == main)).any(), (
                seed,
                room.type,
            )
        assert max(len(scene.instances_of(c)) for c in ("chair", "bed", "toilet")) >= 3, seed
    assert inner_rooms >= 6 * 2
    with pytest.raises(ValueError, match="kinds of procedural house are apartment, large"):
        load_scene("seed:4:castle", None)
    with pytest.raises(ValueError, match="a seed is a whole number"):
        load_scene("seed:x:large", None)


def _room_mask(grid, room):
    from tcsm.agent.sim.simulator import _inside_polygon

    gx, gy = np.meshgrid(grid.xs, grid.ys, indexing="ij")
    return _inside_polygon(room.polygon, gx, gy)


def two_rooms() -> Scene:
    rooms = [
        Room("room-0", "living_room", np.array([(0, 0), (3, 0), (3, 3), (0, 3)], float)),
        Room("room-1", "bedroom", np.array([(3, 0), (6, 0), (6, 3), (3, 3)], float)),
    ]
    walls = [
        Wall(np.array(a, float), np.array(b, float))
        for a, b in [((0, 0), (6, 0)), ((6, 0), (6, 3)), ((6, 3), (0, 3)), ((0, 3), (0, 0))]
    ]
    # a door at y 1.0-1.9
    walls.append(Wall(np.array((3.0, 0.0)), np.array((3.0, 3.0)), [(1.0, 1.9)]))
    bed = SceneObject(
        10, "bed", [Box(np.array([5.0, 1.5, 0.3]), np.array([1.2, 2.0, 0.6]))], "room-1"
    )
    chair = SceneObject(
        11, "chair", [Box(np.array([0.8, 0.8, 0.45]), np.array([0.45, 0.45, 0.9]))], "room-0"
    )
    return Scene(
        "two-rooms",
        rooms,
        walls,
        [Door(np.array([3.0, 1.45]), 0.9, ("room-0", "room-1"))],
        [bed, chair],
    )


def test_success_needs_a_viewpoint_of_the_goal_not_a_cell_behind_its_wall():
    # HM3D's rule: within 1 m of the goal *and* seeing it. A chair in the bedroom against the
    # wall that the door pierces higher up.
    scene = two_rooms()
    scene.objects.append(
        SceneObject(
            12, "chair", [Box(np.array([3.4, 0.5, 0.45]), np.array([0.45, 0.45, 0.9]))], "room-1"
        )
    )
    sim = Simulator(scene)
    grid = sim.grid
    region = success_region(scene, grid, "chair")
    behind_the_wall = (2.7, 0.5)  # 0.48 m from the chair, the wall between
    through_the_door = (2.8, 1.5)  # 0.86 m from it, the sight line passing the door at y 1.09
    beside_it = (3.9, 0.5)
    for xy in (behind_the_wall, through_the_door, beside_it):
        assert grid.navigable[grid.cell(xy)], xy
    assert not region[grid.cell(behind_the_wall)]
    assert region[grid.cell(through_the_door)] and region[grid.cell(beside_it)]
    # What the rule takes away is only cells across the wall: room-0's cells near the chair, whose
    # sight lines meet the wall below the door.
    gx, gy = np.meshgrid(grid.xs, grid.ys, indexing="ij")
    lo, hi = np.array([3.175, 0.275]), np.array([3.625, 0.725])
    near = (
        np.hypot(
            np.maximum(lo[0] - gx, 0) + np.maximum(gx - hi[0], 0),
            np.maximum(lo[1] - gy, 0) + np.maximum(gy - hi[1], 0),
        )
        <= 1.0
    )
    lost = near & grid.navigable & ~success_region(scene, grid, "chair")
    x, y = gx[lost], gy[lost]
    meets_wall_at_y = y + (3.0 - x) * (0.5 - y) / (3.4 - x)  # the sight line to the chair's centre
    assert lost.any() and (x < 3.0).all() and (meets_wall_at_y < 1.0 + 1e-6).all()


def test_a_goal_behind_tall_furniture_is_not_seen_from_behind_it():
    # A chair against the south wall, a 1.8 m shelf 0.8 m north of it: cells north of the shelf
    # within 1 m of the chair do not see it; a 0.6 m box in the same place hides nothing.
    chair = SceneObject(
        10, "chair", [Box(np.array([3.0, 0.4, 0.45]), np.array([0.45, 0.45, 0.9]))], "room-0"
    )
    for height, hides in ((1.8, True), (0.6, False)):
        screen = SceneObject(
            11,
            "shelf",
            [Box(np.array([3.0, 1.2, height / 2]), np.array([1.6, 0.3, height]))],
            "room-0",
        )
        scene = one_room([chair, screen])
        grid = Simulator(scene).grid
        region = success_region(scene, grid, "chair")
        # 1.0 m from the chair's centre, 0.78 m from its footprint, the shelf between
        behind = (3.0, 1.6)
        assert grid.navigable[grid.cell(behind)]
        assert region[grid.cell(behind)] != hides
        assert region[grid.cell((3.8, 0.4))]  # beside it, in plain view
        # The tall shelf adds its four edges to what hides the chair; nothing hides the shelf
        # from itself, and the chair is lower than TALL_M.
        assert len(sight_blockers(scene, chair)[0]) == len(wall_pieces(scene)[0]) + (
            4 if hides else 0
        )
        assert len(sight_blockers(scene, screen)[0]) == len(wall_pieces(scene)[0])


def test_hm3d_homes_are_the_large_homes_lived_in():
    for seed in (0, 2):
        large, hm3d = generate_large_home(seed), generate_hm3d_home(seed)
        assert generate_hm3d_home(seed).to_json() == hm3d.to_json()  # seeded
        # The same plan: rooms, walls and doors.
        assert [(r.id, r.type) for r in hm3d.rooms] == [(r.id, r.type) for r in large.rooms]
        assert all(
            np.array_equal(a.polygon, b.polygon)
            for a, b in zip(hm3d.rooms, large.rooms, strict=True)
        )
        assert [tuple(d.center) for d in hm3d.doors] == [tuple(d.center) for d in large.doors]
        # Clutter on the floor, tall furniture, and more than the large home holds.
        categories = [o.category for o in hm3d.objects]
        assert sum(c in ("box", "basket", "bag", "stool") for c in categories) >= 15
        assert "wardrobe" in categories and len(hm3d.objects) > 1.4 * len(large.objects)
        # HM3D's spread of goal sizes: plants from small pots up.
        plant_heights = [o.boxes[0].size[2] for o in hm3d.instances_of("plant")]
        assert min(plant_heights) < 0.7 or len(plant_heights) < 2
        # Some goals no door of their room sees, and each of them still has viewpoints that
        # the corridor reaches.
        sim = Simulator(hm3d)
        graph = grid_graph(sim.grid)
        hallway = next(r for r in hm3d.rooms if r.type == "hallway")
        start = sim.grid.cell(hallway.polygon.mean(axis=0))
        hidden = 0
        for obj in (o for o in hm3d.objects if o.category in GOAL_CATEGORIES):
            room = next(r for r in hm3d.rooms if r.id == obj.room)
            rect = (*room.polygon.min(axis=0), *room.polygon.max(axis=0))
            eyes = np.array([inside_door(d, rect) for d in hm3d.doors if obj.room in d.rooms])
            center = np.broadcast_to(obj.boxes[0].center[:2], eyes.shape)
            if crosses_wall(eyes, center, sight_blockers(hm3d, obj)).all():
                hidden += 1
                region = success_region(
                    Scene(
                        hm3d.name,
                        hm3d.rooms,
                        hm3d.walls,
                        hm3d.doors,
                        [o for o in hm3d.objects if o.category != obj.category or o is obj],
                    ),
                    sim.grid,
                    obj.category,
                )
                assert np.isfinite(distance_to(sim.grid, region, graph)[start]), obj
        assert hidden >= 2, seed
    assert load_scene("seed:2:hm3d", None).name == "hm3d-home-2"
    # The large homes are as the easy regime measured them: furnishing them is unchanged.
    large_json = json.dumps(generate_large_home(0).to_json(), sort_keys=True, default=str)
    assert hashlib.sha1(large_json.encode()).hexdigest()[:16] == "89fdd6d05235a0ea"


def test_blos_scenarios_face_a_goal_in_view_across_a_room():
    scene = generate_large_home(1)
    sim = Simulator(scene)
    episodes = blos_episodes(sim, 3, seed=0)
    assert blos_episodes(sim, 3, seed=0) == episodes and len(episodes) == 3  # seeded
    walls = wall_pieces(scene)
    for e in episodes:
        view = sim.render(BodyState(*e.start_xy, e.start_yaw_rad))
        shown = {o.id: int((view.instance == o.id).sum()) for o in scene.instances_of(e.goal)}
        seen = [i for i, n in shown.items() if n >= BLOS_SEEN_PIXELS]
        assert seen, (e, shown)
        obj = next(o for o in scene.objects if o.id in seen)
        center = np.mean([b.center[:2] for b in obj.boxes], axis=0)
        assert (
            BLOS_DISTANCE_M[0] <= np.linalg.norm(center - e.start_xy) <= BLOS_DISTANCE_M[1] + 1e-9
            or len(seen) > 1
        )
        assert not crosses_wall(np.array([e.start_xy]), center[None], walls)[0] or len(seen) > 1
        assert e.geodesic_m >= 1.0


def test_episodes_are_reachable_and_their_geodesic_distances_match_a_brute_force_search():
    scene = two_rooms()
    sim = Simulator(scene)
    episodes = make_episodes(scene, sim.grid, 12, seed=3)
    assert {e.goal for e in episodes} <= {"bed", "chair"}
    fields = {}
    for goal in ("bed", "chair"):
        region = success_region(scene, sim.grid, goal)
        fields[goal] = brute_force_distances(sim.grid.navigable, region, sim.grid.resolution_m)
        assert np.allclose(
            np.nan_to_num(distance_to(sim.grid, region, grid_graph(sim.grid)), posinf=-1),
            np.nan_to_num(fields[goal], posinf=-1),
        )
    for e in episodes:
        i, j = sim.grid.cell(e.start_xy)
        assert sim.grid.navigable[i, j] and np.isfinite(fields[e.goal][i, j])
        assert e.geodesic_m == pytest.approx(fields[e.goal][i, j], abs=1e-9) and e.geodesic_m >= 1.0
    # A start in the living room, the bed in the bedroom: the path goes through the door.
    living = [e for e in episodes if e.goal == "bed" and e.start_xy[0] < 3.0]
    for e in living:
        assert e.geodesic_m > np.hypot(*(np.array(e.start_xy) - [3.0, 1.45])) - 1e-9


def test_task_sequences_and_success_checks():
    scene = generate_house(3)
    sim = Simulator(scene)
    sequences = task_sequences(scene, sim.grid, sequences=2, length=8, seed=1)
    assert [len(s) for s in sequences] == [8, 8]
    goals = {e.goal for e in sequences[0]}
    assert len(goals) >= 3 and all(e.geodesic_m >= 1.0 for s in sequences for e in s)
    assert task_sequences(scene, sim.grid, 2, 8, seed=1) == sequences  # seeded
    # Another house with the same goals draws another order from the same seed.
    orders = set()
    for seed in range(4):
        house = generate_house(seed)
        orders.add(
            tuple(e.goal for e in task_sequences(house, Simulator(house).grid, 1, 6, seed=1)[0])
        )
    assert len(orders) >= 3
    episode = sequences[0][0]
    region = success_region(scene, sim.grid, episode.goal)
    inside = sim.grid.center(np.argwhere(region)[0])
    assert succeeded(sim.grid, region, inside, stopped=True, steps=40)
    assert not succeeded(sim.grid, region, inside, stopped=False, steps=40)
    assert not succeeded(sim.grid, region, inside, stopped=True, steps=501)
    assert not succeeded(sim.grid, region, episode.start_xy, stopped=True, steps=40)  # >= 1 m away


def test_spl_and_succ_spl_follow_their_definitions():
    assert (
        spl(True, 5.0, 5.0) == 1.0 and spl(True, 5.0, 10.0) == 0.5 and spl(False, 5.0, 5.0) == 0.0
    )
    result = summary([(True, 4.0, 4.0), (True, 4.0, 8.0), (False, 3.0, 1.0), (False, 2.0, 9.0)])
    assert result["sr"] == 0.5 and result["spl"] == pytest.approx(0.375)
    assert result["succ_spl"] == pytest.approx(0.75)


def noise_statistics(preset: str) -> dict:
    scene = generate_house(0)
    sim = Simulator(scene)
    noise = SegmentationNoise(preset, seed=1)
    starts = make_episodes(scene, sim.grid, 24, seed=2)
    labelled = correct = objects = detected = 0
    right_conf, wrong_conf = [], []
    for episode in starts:
        body = BodyState(*episode.start_xy, 0.0)
        for turn in range(8):  # enough views that no one large confused object decides the share
            body.yaw_rad = turn * math.pi / 4
            view = sim.render(body)
            labels, confidences = noise(view.instance, view.class_id, view.depth_m)
            is_object = view.instance >= 10
            has = labels != UNLABELED
            objects += int(is_object.sum())
            detected += int((is_object & has).sum())
            mask = is_object & has
            labelled += int(mask.sum())
            correct += int((labels[mask] == view.class_id[mask]).sum())
            right_conf.append(confidences[mask & (labels == view.class_id)])
            wrong_conf.append(confidences[has & (labels != view.class_id)])
    right, wrong = np.concatenate(right_conf), np.concatenate(wrong_conf)
    return {
        "confusion": 1 - correct / labelled,
        "detection": detected / objects,
        "right_confidence": float(right.mean()),
        "wrong_confidence": float(wrong.mean()) if wrong.size else 0.0,
    }


def test_noise_presets_move_the_confusion_statistics_in_the_documented_direction():
    stats = {name: noise_statistics(name) for name in PRESETS}
    assert stats["perfect"]["confusion"] == 0.0 and stats["perfect"]["detection"] == 1.0
    assert stats["perfect"]["right_confidence"] == 1.0
    order = ("good", "glee-like", "noisy")
    confusion = [stats[name]["confusion"] for name in order]
    detection = [stats[name]["detection"] for name in order]
    assert confusion == sorted(confusion) and detection == sorted(detection, reverse=True), stats
    # hm3d-like is glee-like made harder where HM3D is (nearer reach, small objects missed,
    # misreadings that persist): more confusion and less detection than glee-like.
    assert stats["hm3d-like"]["confusion"] > stats["glee-like"]["confusion"]
    assert stats["hm3d-like"]["detection"] < stats["glee-like"]["detection"]
    for name in (*order, "hm3d-like"):
        assert stats[name]["right_confidence"] > stats[name]["wrong_confidence"] > 0, name
    with pytest.raises(ValueError, match="unknown noise preset"):
        SegmentationNoise("psychedelic")


def repeated_confusions(confusion_frames: float) -> tuple[int, int]:
    """Over a slow turn on the spot (the same objects in view frame after frame): of the objects
    confused in one frame and detected in the next, how many carry the same wrong label again."""
    scene = generate_house(0)
    sim = Simulator(scene)
    noise = SegmentationNoise("glee-like", seed=3, confusion=0.3, confusion_frames=confusion_frames)
    start = make_episodes(scene, sim.grid, 1, seed=2)[0].start_xy
    confused_before: dict[int, int] = {}
    again = pairs = 0
    for step in range(48):
        view = sim.render(BodyState(*start, step * 0.05))
        labels, _ = noise(view.instance, view.class_id, view.depth_m)
        confused_now = {}
        for instance in np.unique(view.instance[view.instance >= 10]).tolist():
            pixels = view.instance == instance
            reported = np.bincount(labels[pixels]).argmax()
            if reported == UNLABELED:
                continue
            if instance in confused_before:
                pairs += 1
                again += int(reported == confused_before[instance])
            if reported != view.class_id[pixels][0]:
                confused_now[instance] = int(reported)
        confused_before = confused_now
    return again, pairs


@pytest.mark.parametrize("preset", ["glee-like", "hm3d-like"])
def test_the_share_of_confused_detections_is_the_one_the_parameters_say(preset):
    # One chair filling a near view, detected frame after frame: the share of its detections
    # reported as another class, over many frames, against NoiseParams.confused_share.
    instance = np.full((120, 160), 10, np.int32)
    class_id = np.full(instance.shape, CLASS_ID["chair"], np.uint16)
    depth = np.full(instance.shape, 1.5, np.float32)
    noise = SegmentationNoise(preset, seed=5, false_positives=0.0, bleed_px=0, full_view_pixels=1)
    confused = detected = 0
    for _ in range(4000):
        labels, _ = noise(instance, class_id, depth)
        reported = int(np.bincount(labels.reshape(-1)).argmax())
        if reported != UNLABELED:
            detected += 1
            confused += int(reported != CLASS_ID["chair"])
    share = noise.params.confused_share
    assert detected > 2000 and abs(confused / detected - share) < 0.03, (confused / detected, share)


@pytest.mark.parametrize(
    ("preset", "distance_m", "pixels"),
    [("glee-like", 4.0, 1500), ("hm3d-like", 2.5, 3000), ("hm3d-like", 1.2, 9000)],
)
def test_recall_is_the_share_of_frames_that_report_an_object_as_itself(preset, distance_m, pixels):
    # What the agent's check from afar counts on (Perception.recall): a chair of `pixels` at
    # `distance_m`, reported as a chair in that share of frames.
    instance = np.zeros((120, 160), np.int32)
    instance.reshape(-1)[:pixels] = 10
    class_id = np.where(instance == 10, CLASS_ID["chair"], CLASS_ID["floor"]).astype(np.uint16)
    depth = np.full(instance.shape, distance_m, np.float32)
    noise = SegmentationNoise(preset, seed=7, false_positives=0.0, bleed_px=0)
    frames = 4000
    reported_right = sum(
        int(np.bincount(noise(instance, class_id, depth)[0][instance == 10]).argmax())
        == CLASS_ID["chair"]
        for _ in range(frames)
    )
    recall = noise.params.recall("chair", distance_m, pixels)
    assert 0.05 < recall < 0.95 and abs(reported_right / frames - recall) < 0.03, (
        reported_right / frames,
        recall,
    )
    assert noise.params.recall("chair", distance_m, noise.params.min_pixels - 1) == 0.0
    assert PRESETS["perfect"].recall("chair", 9.0, 1) == 1.0


@pytest.mark.parametrize("held", [0.0, 3.0])
def test_a_false_blob_on_an_object_stays_on_it_for_as_many_frames_as_the_parameters_say(held):
    # A table filling the left half of the view, wall on the right. The first frame throws
    # blobs; after it, none are thrown: what shows on the table later is a held blob.
    instance = np.ones((120, 160), np.int32)
    instance[:, :80] = 10
    class_id = np.where(instance == 10, CLASS_ID["table"], CLASS_ID["wall"]).astype(np.uint16)
    depth = np.full(instance.shape, 2.0, np.float32)
    on_table = instance == 10

    def false_on_table(labels):
        return bool(((labels != CLASS_ID["table"]) & (labels != UNLABELED) & on_table).any())

    repeats, trials = [], 0
    for seed in range(400):
        noise = SegmentationNoise(
            "glee-like",
            seed=seed,
            confusion=0.0,
            bleed_px=0,
            false_positives=4.0,
            false_positive_frames=held,
        )
        if not false_on_table(noise(instance, class_id, depth)[0]):
            continue
        trials += 1
        noise.params = replace(noise.params, false_positives=0.0)
        repeats.append(sum(false_on_table(noise(instance, class_id, depth)[0]) for _ in range(25)))
    assert trials > 200
    if held:
        assert abs(np.mean(repeats) - held) < 0.6, np.mean(repeats)
    else:
        assert max(repeats) == 0
    with pytest.raises(ValueError, match="false_positive_frames must be >= 0"):
        SegmentationNoise("glee-like", false_positive_frames=-1)


def test_a_persistent_confusion_repeats_in_the_next_views_and_a_fresh_one_seldom_does():
    fresh_again, fresh_pairs = repeated_confusions(0.0)
    held_again, held_pairs = repeated_confusions(4.0)
    assert fresh_pairs >= 10 and held_pairs >= 10
    # a new draw: confused again (0.3), the same way (1 of 1-3)
    assert fresh_again / fresh_pairs < 0.4
    assert held_again / held_pairs > 0.6  # mean 4 more frames: 4 of 5 go on
    with pytest.raises(ValueError, match="confusion_frames must be >= 0"):
        SegmentationNoise("glee-like", confusion_frames=-1)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    shape=st.tuples(st.integers(1, 12), st.integers(1, 12)),
    ids=st.integers(1, 4),
)
def test_instance_boundaries_are_where_the_3x3_morphological_gradient_is_not_zero(seed, shape, ids):
    instance = np.random.default_rng(seed).integers(-1, ids, size=shape).astype(np.int32)
    assert np.array_equal(
        boundaries(instance), ndimage.morphological_gradient(instance, size=3) != 0
    )


def test_the_sample_procthor_house_loads_with_its_rooms_doors_and_objects():
    scene = load_house(
        PROCTHOR / "houses" / "procthor_train_1.json", PROCTHOR / "asset-database.json"
    )
    assert sorted(r.type for r in scene.rooms) == sorted(
        [
            "kitchen",
            "living_room",
            "living_room",
            "living_room",
            "bedroom",
            "bathroom",
            "bedroom",
            "bathroom",
            "bedroom",
            "bathroom",
        ]
    )
    assert len(scene.doors) == 8 and len(scene.objects) == 177 and not scene.skipped_assets
    counts = {
        c: len(scene.instances_of(c))
        for c in ("chair", "bed", "toilet", "sofa", "tv_monitor", "refrigerator")
    }
    assert counts == {
        "chair": 12,
        "bed": 3,
        "toilet": 3,
        "sofa": 2,
        "tv_monitor": 5,
        "refrigerator": 1,
    }
    fridge = scene.instances_of("refrigerator")[0]
    # Unity (x, y, z) = (15.40, 0.85, 2.20) is our (15.40, 2.20, 0.85); its 270 deg turn is a yaw of
    # -270 deg.
    assert fridge.boxes[0].center == pytest.approx([15.4028, 2.2047, 0.8463], abs=1e-3)
    assert math.isclose(fridge.boxes[0].yaw_rad, -math.radians(270))
    assert fridge.room == "room|2"  # the kitchen
    sim = Simulator(scene)
    episodes = make_episodes(scene, sim.grid, 5, seed=0)
    assert all(np.isfinite(e.geodesic_m) for e in episodes)


def test_scenes_round_trip_through_json_and_bad_files_say_what_is_wrong(tmp_path):
    scene = generate_house(2)
    scene.save(tmp_path / "house.json")
    assert Scene.load(tmp_path / "house.json").to_json() == scene.to_json()
    data = scene.to_json()
    with pytest.raises(SceneFormatError, match="format"):
        Scene.from_json({**data, "format": "other"})
    data["objects"][0]["category"] = "spaceship"
    with pytest.raises(SceneFormatError, match="spaceship"):
        Scene.from_json(data)
    del data["rooms"]
    with pytest.raises(SceneFormatError, match="rooms"):
        Scene.from_json(data)


def test_the_sim_command_makes_shows_renders_and_lists(tmp_path):
    def sim(*args):
        result = subprocess.run(
            [sys.executable, "-m", "tcsm.schemas.cli", "sim", *args],
            capture_output=True,
            text=True,
            timeout=300,
        )
        return result

    made = sim("house", "--seed", "4", "-o", str(tmp_path / "h.json"))
    assert made.returncode == 0, made.stderr
    assert "written to" in made.stdout and Scene.load(tmp_path / "h.json").name == "apartment-4"
    assert sim("show", str(tmp_path / "h.json"), "-o", str(tmp_path / "top.png")).returncode == 0
    assert (tmp_path / "top.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    listed = sim(
        "episodes", str(tmp_path / "h.json"), "--count", "3", "--json", str(tmp_path / "e.json")
    )
    assert listed.returncode == 0 and len(json.loads((tmp_path / "e.json").read_text())) == 3
    start = json.loads((tmp_path / "e.json").read_text())[0]["start_xy"]
    viewed = sim(
        "view",
        str(tmp_path / "h.json"),
        "--x",
        str(start[0]),
        "--y",
        str(start[1]),
        "-o",
        str(tmp_path / "v"),
    )
    assert viewed.returncode == 0, viewed.stderr
    for name in ("depth", "rgb", "labels", "depth-colour", "labels-colour"):
        assert (tmp_path / f"v-{name}.png").stat().st_size > 1000
    # The view is a frame of tcsm's own folder layout: 16-bit millimetres, class ids, pose, camera.
    from tcsm.agent.sim.simulator import camera_pose
    from tcsm.client.recordings import open_source

    source = open_source(tmp_path)
    (frame,) = list(source.frames())
    assert (
        source.format == "folder" and frame.intrinsics == CAMERA and frame.depth.dtype == np.uint16
    )
    expected_T_W_S = camera_pose(start[0], start[1], 0.0)
    np.testing.assert_allclose(frame.T_W_S, expected_T_W_S, atol=1e-8)
    rendered = Simulator(Scene.load(tmp_path / "h.json")).render(expected_T_W_S).depth_m
    np.testing.assert_array_equal(frame.depth, np.round(rendered * 1000).astype(np.uint16))
    assert set(source.label_map.values()) == set(CATEGORIES) and (frame.labels != UNLABELED).any()
    timed = sim("bench", "seed:4", "--frames", "24", "--json", str(tmp_path / "b.json"))
    assert timed.returncode == 0 and json.loads((tmp_path / "b.json").read_text())["frames"] == 23
    refused = sim("view", "seed:4", "--x", "-50", "--y", "0", "-o", str(tmp_path / "w"))
    assert refused.returncode == 2 and "not navigable" in refused.stderr
    missing = sim("show", str(tmp_path / "nope.json"), "-o", str(tmp_path / "x.png"))
    assert missing.returncode == 2 and "does not exist" in missing.stderr

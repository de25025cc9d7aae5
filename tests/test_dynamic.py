"""A house that changes between tasks: scene changes, task sequences across them, and the agent's
stale goal visits against a real server."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from server_process import ServerProcess

from tcsm.agent.nav.body import SimulatedBody, SimulatedPerception
from tcsm.agent.nav.navigator import AgentSettings, NavAgent
from tcsm.agent.sim.changes import MIN_MOVE_M, change_scene, dynamic_sequence
from tcsm.agent.sim.episodes import make_episodes, success_region
from tcsm.agent.sim.generator import generate_house
from tcsm.agent.sim.procthor import load_house
from tcsm.agent.sim.scene import GOAL_CATEGORIES, Scene, inside_polygon
from tcsm.agent.sim.simulator import NavGrid, Simulator
from tcsm.client import MapClient

PROCTHOR = Path(__file__).parent / "data" / "procthor"


def centroid(obj) -> np.ndarray:
    return obj.footprint_corners().mean(axis=0)


def aabb(obj) -> np.ndarray:
    corners = obj.footprint_corners()
    return np.array([*corners.min(axis=0), *corners.max(axis=0)])


def overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def reached_rooms(scene: Scene) -> tuple[int, set[str]]:
    """The largest navigable component's size and the rooms it reaches."""
    from scipy import ndimage

    grid = NavGrid(scene)
    components, _ = ndimage.label(grid.navigable)
    sizes = np.bincount(components.ravel())
    sizes[0] = 0
    largest = components == int(np.argmax(sizes))
    return int(largest.sum()), {
        r.id for r in scene.rooms if (largest & grid.cells_in(r.polygon)).any()
    }


def check_change(before: Scene, after: Scene, record) -> None:
    """The record says exactly what differs, and every placed object stands validly."""
    old = {o.id: o for o in before.objects}
    new = {o.id: o for o in after.objects}
    moved = {c.id: c for c in record.of_kind("moved")}
    removed = {c.id for c in record.of_kind("removed")}
    added = {c.id: c for c in record.of_kind("added")}
    assert set(new) == (set(old) - removed) | set(added)
    assert not set(added) & set(old)
    for oid, obj in new.items():
        if oid not in moved and oid not in added:  # untouched objects are exactly as they were
            assert [b.center.tolist() for b in obj.boxes] == [
                b.center.tolist() for b in old[oid].boxes
            ]
    for c in record.of_kind("removed"):
        assert old[c.id].category == c.category and np.allclose(
            centroid(old[c.id]), c.old_xy, atol=1e-3
        )
    for oid, c in {**moved, **added}.items():
        obj = new[oid]
        assert obj.category == c.category and obj.room == c.new_room
        assert np.allclose(centroid(obj), c.new_xy, atol=1e-3)
        if c.kind == "moved":
            assert (
                np.allclose(centroid(old[oid]), c.old_xy, atol=1e-3) and old[oid].room == c.old_room
            )
            assert np.linalg.norm(np.subtract(c.new_xy, c.old_xy)) >= MIN_MOVE_M
            # Carried whole: the same boxes, sizes and heights.
            assert [b.size.tolist() for b in obj.boxes] == [b.size.tolist() for b in old[oid].boxes]
            assert [b.center[2] for b in obj.boxes] == [b.center[2] for b in old[oid].boxes]
        else:
            assert c.category in GOAL_CATEGORIES and before.instances_of(c.category)
        # On the floor of its room, clear of the other objects and of the doors.
        assert min(b.center[2] - b.size[2] / 2 for b in obj.boxes) <= 0.02
        room = next(r for r in after.rooms if r.id == obj.room)
        assert all(inside_polygon(room.polygon, p) for p in obj.footprint_corners())
        assert not any(overlap(aabb(obj), aabb(o)) for o in after.objects if o.id != oid)
        for door in after.doors:
            half = door.width_m / 2
            assert not overlap(aabb(obj), [*(door.center - half), *(door.center + half)])
    # The floor stays connected: the largest component still reaches every room it did.
    size_before, rooms_before = reached_rooms(before)
    size_after, rooms_after = reached_rooms(after)
    assert rooms_before <= rooms_after and size_after >= 0.9 * size_before
    # Every goal class the changed house has can still be found from somewhere.
    grid = NavGrid(after)
    for goal in {o.category for o in after.objects} & set(GOAL_CATEGORIES):
        assert make_episodes(after, grid, 1, seed=0, goals=(goal,))


@pytest.mark.parametrize("house, change_seed", [(1, 0), (3, 1), (5, 2), (7, 3)])
def test_a_scene_change_is_deterministic_valid_and_its_record_says_what_changed(house, change_seed):
    scene = generate_house(house)
    untouched = scene.to_json()
    after, record = change_scene(scene, change_seed, move=3, remove=1, add=1)
    assert scene.to_json() == untouched  # the input is left as it was
    again, record_again = change_scene(generate_house(house), change_seed, move=3, remove=1, add=1)
    assert again.to_json() == after.to_json() and record_again == record
    assert len(record.of_kind("moved")) == 3 and len(record.of_kind("removed")) <= 1
    assert len(record.of_kind("added")) <= 1
    # Goal classes first: a goal class that can move is what moves.
    assert all(c.category in GOAL_CATEGORIES for c in record.of_kind("moved"))
    check_change(scene, after, record)
    other, other_record = change_scene(scene, change_seed + 100, move=3, remove=1, add=1)
    assert other_record.changes != record.changes
    # a changed house is a scene file
    assert Scene.from_json(after.to_json()).to_json() == after.to_json()


def test_preferred_classes_move_first_and_are_not_removed():
    scene = generate_house(1)
    after, record = change_scene(scene, 5, move=1, remove=2, prefer=("chair",))
    (moved,) = record.of_kind("moved")
    assert moved.category == "chair"
    # Removals spare the class a task is about to ask for (the house has six chairs to take from).
    assert len(record.of_kind("removed")) == 2 and all(
        c.category != "chair" for c in record.of_kind("removed")
    )
    assert len(after.instances_of("chair")) == len(scene.instances_of("chair"))
    check_change(scene, after, record)
    with pytest.raises(ValueError, match="move must be 0 or more"):
        change_scene(scene, 0, move=-1)


def test_a_procthor_house_changes_too():
    scene = load_house(
        PROCTHOR / "houses" / "procthor_train_1.json", PROCTHOR / "asset-database.json"
    )
    after, record = change_scene(scene, 0, move=2, remove=1, add=1)
    assert len(record.of_kind("moved")) == 2
    check_change(scene, after, record)


def test_a_sequence_in_a_changing_house_asks_for_objects_that_moved():
    scene = generate_house(3)
    tasks = dynamic_sequence(scene, 6, seed=0, move=2, remove=1, add=1)
    assert [t.episode.episode_id for t in tasks] == list(range(6))
    assert tasks[0].change is None and tasks[0].scene is scene and not tasks[0].goal_moved
    moved_tasks = [t for t in tasks if t.goal_moved]
    assert len(moved_tasks) >= 2
    previous = {t.episode.episode_id: prior for prior, t in zip(tasks, tasks[1:], strict=False)}
    for task in moved_tasks:
        before = previous[task.episode.episode_id].scene
        goal = task.episode.goal
        # The goal's instances are not all where the house before had them: memory points elsewhere.
        was = sorted(tuple(np.round(centroid(o), 3)) for o in before.instances_of(goal))
        now = sorted(tuple(np.round(centroid(o), 3)) for o in task.scene.instances_of(goal))
        assert was != now and goal in task.change.categories_gone
    for prior, task in zip(tasks, tasks[1:], strict=False):
        check_change(prior.scene, task.scene, task.change)
        # Each task starts on the floor of the house as it is then, its goal reachable there.
        grid = NavGrid(task.scene)
        assert grid.is_navigable(task.episode.start_xy)
        assert (
            success_region(task.scene, grid, task.episode.goal).any()
            and task.episode.geodesic_m > 0
        )
    again = dynamic_sequence(generate_house(3), 6, seed=0, move=2, remove=1, add=1)
    assert [(t.episode, t.change) for t in again] == [(t.episode, t.change) for t in tasks]
    assert [t.episode.goal for t in dynamic_sequence(scene, 6, seed=1)] != [
        t.episode.goal for t in tasks
    ]


def test_tcsm_sim_changes_a_house_and_prints_what_moved(tmp_path):
    out = tmp_path / "changed.json"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "sim",
            "house",
            "--seed",
            "3",
            "--change",
            "1",
            "--move",
            "2",
            "--remove",
            "1",
            "-o",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    _, record = change_scene(generate_house(3), 1, move=2, remove=1)
    for change in record.changes:
        assert change.describe() in done.stdout
    assert "apartment-3 changed with seed 1: 2 moved, 1 removed, 0 added" in done.stdout
    assert (
        Scene.load(out).to_json()
        == change_scene(generate_house(3), 1, move=2, remove=1)[0].to_json()
    )


@pytest.fixture(scope="module")
def map_server(tmp_path_factory):
    server = ServerProcess(tmp_path_factory.mktemp("dynamic") / "tcsm.db")
    yield server
    server.stop()


def run_task(
    client,
    simulator: Simulator,
    episode,
    map_id: str,
    agent_id: str,
    *,
    from_afar: bool = False,
    perception=None,
):
    """One task as `tcsm.agent.nav.runner.run_episode` runs it, keeping the TaskResult and the step
    log; without `from_afar`, remembered goals are not checked from afar (every one is walked to);
    with it, one look sets one aside (perception here is perfect: its recall is 1)."""
    state = simulator.spawn(*episode.start_xy, episode.start_yaw_rad, agent_id=agent_id)
    log: list[tuple[str, tuple[float, float], str]] = []
    settings = (
        AgentSettings(max_steps=300)
        if from_afar
        else AgentSettings(max_steps=300, check_from_afar_m=0.0)
    )
    agent = NavAgent(
        client,
        SimulatedBody(simulator, state),
        perception or SimulatedPerception("perfect"),
        agent_id=agent_id,
        settings=settings,
        on_step=lambda action, o, mode: log.append(
            (action, (float(o.xy[0]), float(o.xy[1])), mode)
        ),
    )
    result = agent.run_task(episode.goal, map_id)
    region = success_region(simulator.scene, simulator.grid, episode.goal)
    i, j = simulator.grid.cell((state.x, state.y))
    return result, log, state.stopped and bool(region[i, j])


def moved_toilet():
    """House 3 with its one toilet found once, then carried to another room."""
    scene = generate_house(3)
    (episode,) = make_episodes(scene, Simulator(scene).grid, 1, seed=2, goals=("toilet",))
    after, record = change_scene(scene, 0, move=1, prefer=("toilet",))
    (change,) = record.of_kind("moved")
    assert change.category == "toilet"
    return scene, after, episode, change


@pytest.mark.slow
def test_the_agent_records_a_stale_goal_visit_where_its_goal_was_and_searches_on(map_server):
    scene, after, episode, change = moved_toilet()
    moved_simulator = Simulator(after)
    (second,) = make_episodes(after, moved_simulator.grid, 1, seed=3, goals=("toilet",))
    with MapClient.http(map_server.url) as client:
        client.create_map("remembers")
        first, _, found = run_task(client, Simulator(scene), episode, "remembers", "robot-1")
        assert found and not first.stale_goal_visits  # the toilet was where it was seen
        result, log, found_again = run_task(client, moved_simulator, second, "remembers", "robot-1")
    assert result.goal_known_at_start
    # It went where memory put the toilet, saw it was not there, said so, and searched on.
    assert result.stale_goal_visits, result.decisions
    visit = np.array(result.stale_goal_visits[0])
    assert np.linalg.norm(visit - change.old_xy) < 1.0 < np.linalg.norm(visit - change.new_xy)
    modes = [mode for _, _, mode in log]
    assert "stale goal visit" in modes and "stale goal visit" in result.decisions
    after_visit = log[modes.index("stale goal visit") :]
    assert len(after_visit) > 10 and any(action == "move_forward" for action, _, _ in after_visit)
    assert found_again, result.decisions  # and found it where it is now
    # Counted once per place: the object set aside is not visited again in the task.
    assert len(result.stale_goal_visits) == len(
        {tuple(np.round(v, 0)) for v in result.stale_goal_visits}
    )


@pytest.mark.slow
def test_a_remembered_goal_seen_missing_from_afar_is_set_aside_without_walking_to_it(map_server):
    """Issue 33: most of a persistent agent's loss was walking to a remembered goal that is not
    there. Checked from afar, the moved toilet's old place in view twice without a toilet sets it
    aside where it was seen, before the agent stands at it, and the search goes on to where it is.
    """
    scene, after, episode, change = moved_toilet()
    moved_simulator = Simulator(after)
    # A start 4.5 m from the old place (seed 3's is 1.3 m: no "afar" to check from).
    (second,) = make_episodes(after, moved_simulator.grid, 1, seed=14, goals=("toilet",))
    assert np.linalg.norm(np.array(second.start_xy) - change.old_xy) > 4.0
    with MapClient.http(map_server.url) as client:
        client.create_map("from-afar")
        first, _, found = run_task(
            client, Simulator(scene), episode, "from-afar", "robot-1", from_afar=True
        )
        assert found and not first.set_aside_from_afar  # a goal that is there is never set aside
        result, log, found_again = run_task(
            client, moved_simulator, second, "from-afar", "robot-1", from_afar=True
        )
    assert result.goal_known_at_start
    assert result.set_aside_from_afar and not result.stale_goal_visits, result.decisions
    where = np.array(result.set_aside_from_afar[0])
    assert np.linalg.norm(where - change.old_xy) < 1.0 < np.linalg.norm(where - change.new_xy)
    modes = [mode for _, _, mode in log]
    until = modes.index("set aside from afar") if "set aside from afar" in modes else len(log)
    closest_m = min(np.linalg.norm(np.array(xy) - change.old_xy) for _, xy, _ in log[: until + 1])
    assert closest_m > AgentSettings().stop_distance_m, closest_m  # it never stood at the old place
    assert found_again, result.decisions


class ClaimsRecall(SimulatedPerception):
    """Perfect labels from a segmenter that says it finds only `recall` of what is in view."""

    def __init__(self, recall: float) -> None:
        super().__init__("perfect")
        self.claimed = recall

    def recall(self, category, distance_m, pixels):
        return self.claimed


def test_a_segmenter_that_misses_much_needs_more_looks_before_a_goal_is_set_aside(map_server):
    """Each look without the goal is evidence in proportion to the perception's recall: claiming
    recall 1, the looks on the way set the moved toilet aside from 3 m; claiming 0.2, 14 looks
    would be needed (0.8^14 < 0.05), so the agent walks to the old place and finds it empty there
    (the map's free space off, so that only the agent can give the toilet up)."""
    scene, after, episode, change = moved_toilet()
    moved_simulator = Simulator(after)
    (second,) = make_episodes(after, moved_simulator.grid, 1, seed=14, goals=("toilet",))
    results = {}
    with MapClient.http(map_server.url) as client:
        for claimed in (1.0, 0.2):
            map_id = f"claims-{claimed}"
            client.create_map(map_id, free_space="off")
            run_task(client, Simulator(scene), episode, map_id, "robot-1", from_afar=True)
            results[claimed], _, found = run_task(
                client,
                moved_simulator,
                second,
                map_id,
                "robot-1",
                from_afar=True,
                perception=ClaimsRecall(claimed),
            )
            assert results[claimed].goal_known_at_start and found
    assert results[1.0].set_aside_from_afar and not results[1.0].stale_goal_visits
    assert results[0.2].stale_goal_visits and not results[0.2].set_aside_from_afar
    (visited,) = results[0.2].stale_goal_visits
    assert np.linalg.norm(np.array(visited) - change.old_xy) < 1.0


def voxels_near(client, map_id: str, label: str, xy) -> int:
    """The voxels of the map's `label` objects within a metre of xy."""
    return sum(
        o.voxels
        for o in client.objects(map_id, label).objects
        if np.linalg.norm(np.asarray(o.centroid_W[:2]) - xy) < 1.0
    )


@pytest.mark.slow
@pytest.mark.parametrize("free_space", ["off", "decay"])
def test_with_free_space_decay_the_stale_goal_visit_lets_the_map_forget(map_server, free_space):
    scene, after, episode, change = moved_toilet()
    moved_simulator = Simulator(after)
    (second,) = make_episodes(after, moved_simulator.grid, 1, seed=3, goals=("toilet",))
    map_id = f"toilet-{free_space}"
    with MapClient.http(map_server.url) as client:
        client.create_map(map_id, free_space=free_space)
        run_task(client, Simulator(scene), episode, map_id, "robot-1")
        seen = voxels_near(client, map_id, "toilet", change.old_xy)
        result, _, found = run_task(client, moved_simulator, second, map_id, "robot-1")
        left = voxels_near(client, map_id, "toilet", change.old_xy)
        now = voxels_near(client, map_id, "toilet", change.new_xy)
    assert seen > 100 and now > 100 and found and result.stale_goal_visits
    if free_space == "off":  # the paper's update never forgets: the toilet stays where it was seen
        assert left == seen
    else:  # the frames posted around the stale visit saw through most of it
        assert left < 0.5 * seen, (seen, left)

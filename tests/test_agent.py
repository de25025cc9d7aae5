"""The agent: value maps, BLOS, A*, the reasoners, and ObjectNav end to end against a real
server."""

from __future__ import annotations

import heapq
import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import numpy as np
import pytest
from grid_reference import brute_force_distances
from hypothesis import given, settings
from hypothesis import strategies as st
from server_process import ServerProcess

from tcsm.agent.nav.body import SimulatedBody, SimulatedPerception
from tcsm.agent.nav.navigator import AgentSettings, NavAgent
from tcsm.agent.nav.planning import (
    Grid,
    astar,
    best_cell,
    blos_value,
    clearance_cost,
    distance_to_cells,
    fuse_blos,
    path_lengths,
    planning_mask,
    value_map,
)
from tcsm.agent.nav.reasoner import LlmReasoner, RuleReasoner
from tcsm.agent.nav.runner import post_glance, run_episode
from tcsm.agent.sim.episodes import blos_episodes, make_episodes
from tcsm.agent.sim.generator import generate_house, generate_large_home
from tcsm.agent.sim.simulator import Simulator
from tcsm.client import MapClient
from tcsm.schemas.api import ObjectPublic
from tcsm.server.layers import Grid as ServerGrid
from tcsm.server.los import viewshed

GRID = Grid(np.zeros(2), 0.1, (30, 20))


def cells(*ij) -> np.ndarray:
    mask = np.zeros(GRID.shape, bool)
    for i, j in ij:
        mask[i, j] = True
    return mask


def test_the_value_maps_maximum_lies_where_eq_3_to_5_put_it():
    no_obstacle = np.zeros(GRID.shape, bool)
    # V_sem alone: the semantic target's cell.
    assert best_cell(value_map(GRID, no_obstacle, semantic=cells((22, 7))), ~no_obstacle) == (22, 7)
    # V_frontier alone: the frontier cell; V_traj alone: the cell farthest from the trace.
    assert best_cell(value_map(GRID, no_obstacle, frontier=cells((3, 15))), ~no_obstacle) == (3, 15)
    assert best_cell(value_map(GRID, no_obstacle, trajectory=cells((0, 0))), ~no_obstacle) == (
        29,
        19,
    )
    # V_intu alone: along the intuition direction from the agent.
    values = value_map(GRID, no_obstacle, intuition=(np.array([1.5, 1.0]), np.array([0.0, 1.0])))
    i, j = best_cell(values, ~no_obstacle)
    assert abs(GRID.center((i, j))[0] - 1.5) < 0.11 and j > 10
    # Sum of terms: semantic and frontier at opposite ends tie, the trace away from one breaks it.
    values = value_map(
        GRID,
        no_obstacle,
        semantic=cells((25, 10)),
        frontier=cells((4, 10)),
        trajectory=cells((3, 10)),
    )
    assert best_cell(values, ~no_obstacle) == (25, 10)
    # The obstacle mask: nothing within th_obs (0.25 m) of an obstacle keeps a value.
    obstacle = cells((22, 7))
    masked = value_map(GRID, obstacle, semantic=cells((22, 7)))
    near = distance_to_cells(obstacle, GRID.resolution_m) <= 0.25
    assert np.all(masked[near] == 0) and masked.max() > 0
    assert np.linalg.norm(np.subtract(best_cell(masked, ~obstacle), (22, 7))) * 0.1 > 0.25


def test_blos_picks_a_navigable_cell_that_sees_the_target():
    # A wall at x = 1.5 m with a gap at y 0.6-0.9 m; the target behind it, the agent's side
    # navigable.
    server_grid = ServerGrid(0, 0, 30, 20, 0.1)
    wall = np.zeros((30, 20), bool)
    wall[15, :] = True
    wall[15, 6:9] = False
    target = np.array([[2.2, 0.4, 0.5]])
    visible = viewshed(wall, server_grid, target, 2.5)
    navigable = np.zeros((30, 20), bool)
    navigable[:14, :] = True  # the near side only: the target itself is out of reach
    proxy = visible & navigable
    assert proxy.any() and not proxy[14:, :].any()
    v_blos = blos_value(GRID, proxy, target[0, :2], 0.9)
    assert np.all(v_blos[~proxy] == 0) and v_blos.max() == pytest.approx(0.9)
    values = fuse_blos(v_blos, GRID, wall, trajectory=cells((0, 19)))
    chosen = best_cell(values, proxy)
    assert proxy[chosen] and visible[chosen] and navigable[chosen]
    # Of the proxy region it prefers cells nearer the target.
    assert np.linalg.norm(GRID.center(chosen) - target[0, :2]) <= np.median(
        [np.linalg.norm(GRID.center(c) - target[0, :2]) for c in np.argwhere(proxy)]
    )


def dijkstra(free: np.ndarray, start, cost=None) -> np.ndarray:
    cost = np.ones(free.shape) if cost is None else cost
    distance = np.full(free.shape, np.inf)
    distance[start] = 0.0
    heap = [(0.0, start)]
    while heap:
        d, (i, j) = heapq.heappop(heap)
        if d > distance[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if (
                    (di, dj) == (0, 0)
                    or not (0 <= a < free.shape[0] and 0 <= b < free.shape[1])
                    or not free[a, b]
                ):
                    continue
                if di and dj and not (free[i + di, j] and free[i, j + dj]):
                    continue
                step = (math.sqrt(2) if di and dj else 1.0) * cost[a, b]
                if d + step < distance[a, b]:
                    distance[a, b] = d + step
                    heapq.heappush(heap, (d + step, (a, b)))
    return distance


def path_length(path) -> float:
    return sum(math.hypot(a[0] - b[0], a[1] - b[1]) for a, b in zip(path, path[1:], strict=False))


@pytest.mark.parametrize("seed", range(6))
def test_astar_finds_shortest_paths_and_keeps_the_obstacle_margin(seed):
    rng = np.random.default_rng(seed)
    obstacle = rng.random((24, 24)) < 0.08
    free = planning_mask(np.ones((24, 24), bool), obstacle, 0.1, th_obs_m=0.1)
    assert not free[obstacle].any() and not free[distance_to_cells(obstacle, 0.1) <= 0.1].any()
    starts = np.argwhere(free)
    start = tuple(starts[0])
    distances = dijkstra(free, start)
    for goal in map(tuple, starts[rng.choice(len(starts), 8)]):
        path = astar(free, start, goal)
        if not np.isfinite(distances[goal]):
            assert path is None
            continue
        assert path[0] == start and path[-1] == goal and all(free[c] for c in path)
        assert path_length(path) == pytest.approx(distances[goal], abs=1e-9)


def path_cost(path, cost) -> float:
    return sum(
        math.hypot(a[0] - b[0], a[1] - b[1]) * cost[b] for a, b in zip(path, path[1:], strict=False)
    )


@pytest.mark.parametrize("seed", range(4))
def test_astar_with_clearance_costs_finds_the_cheapest_path_and_keeps_off_walls(seed):
    rng = np.random.default_rng(seed)
    obstacle = rng.random((30, 30)) < 0.05
    obstacle[:, 0] = obstacle[:, -1] = True
    free = planning_mask(np.ones(obstacle.shape, bool), obstacle, 0.1, th_obs_m=0.1)
    cost = clearance_cost(obstacle, 0.1, margin_m=0.1, band_m=0.3)
    assert cost.min() == 1.0 and cost[distance_to_cells(obstacle, 0.1) >= 0.4].max() == 1.0
    start = tuple(np.argwhere(free)[0])
    distances = dijkstra(free, start, cost)
    for goal in map(tuple, np.argwhere(free)[rng.choice(int(free.sum()), 8)]):
        path = astar(free, start, goal, cost=cost)
        if not np.isfinite(distances[goal]):
            assert path is None
            continue
        assert path[0] == start and path[-1] == goal and all(free[c] for c in path)
        assert path_cost(path, cost) == pytest.approx(distances[goal], rel=1e-9)
    # In a corridor 1.2 m wide the cheapest path leaves the wall for the middle, where a step costs
    # 1.
    corridor = np.zeros((40, 13), bool)
    corridor[:, 0] = corridor[:, -1] = True
    free = planning_mask(np.ones(corridor.shape, bool), corridor, 0.1, th_obs_m=0.15)
    path = astar(free, (2, 2), (37, 2), cost=clearance_cost(corridor, 0.1, margin_m=0.15))
    assert 5 <= max(j for _, j in path) <= 7  # at least margin + band (0.45 m) from either wall
    assert astar(free, (2, 2), (37, 2)) == [(i, 2) for i in range(2, 38)]
    with pytest.raises(ValueError, match=">= 1"):
        astar(free, (2, 2), (37, 2), cost=np.zeros(corridor.shape))


class ChatHandler(BaseHTTPRequestHandler):
    """A local server that speaks the OpenAI chat-completions protocol."""

    answer = '{"action": "Approach", "landmark": "table"}'
    requests: list[dict] = []

    def do_POST(self):  # noqa: N802 - http.server's name
        body = json.loads(self.rfile.read(int(self.headers["content-length"])))
        ChatHandler.requests.append(body)
        if ChatHandler.answer == "hang":
            threading.Event().wait(3)
        payload = json.dumps(
            {"choices": [{"message": {"role": "assistant", "content": ChatHandler.answer}}]}
        )
        self.send_response(200)
        self.send_header("content-type", "application/json")
        self.end_headers()
        self.wfile.write(payload.encode())

    def log_message(self, *args):
        pass


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    shape=st.tuples(st.integers(1, 14), st.integers(1, 14)),
    density=st.floats(0.0, 0.5),
)
def test_path_lengths_are_the_literal_dijkstras_over_free_cells(seed, shape, density):
    rng = np.random.default_rng(seed)
    free = rng.random(shape) >= density
    start = (int(rng.integers(shape[0])), int(rng.integers(shape[1])))
    got = path_lengths(free, start, 0.05)
    if not free[start]:
        assert np.isinf(got).all()
        return
    sources = np.zeros(shape, bool)
    sources[start] = True
    expected = brute_force_distances(free, sources, 0.05)
    assert np.array_equal(np.isinf(got), np.isinf(expected))
    assert np.allclose(got[np.isfinite(got)], expected[np.isfinite(expected)])


def _object(x: float, y: float, confidence: float) -> ObjectPublic:
    return ObjectPublic(
        object_id=None,
        label=0,
        label_name="chair",
        centroid_W=[x, y, 0.4],
        bbox_min_W=[x - 0.2, y - 0.2, 0.0],
        bbox_max_W=[x + 0.2, y + 0.2, 0.9],
        mean_confidence=confidence,
        max_confidence=confidence,
        voxels=100,
        first_seen_seq=1,
        last_seen_seq=1,
        agents=["robot-1"],
    )


def test_the_agent_heads_for_the_remembered_goal_of_shortest_path_over_confidence():
    # A 6 x 4 m grid; a wall at x = 3 m with a gap only at its north end (y > 3.4 m). The agent at
    # (2.5, 0.5): a chair 1.7 m away in straight line behind the wall (a 6-7 m walk round it), and
    # one 2.0 m away on its own side.
    grid = Grid(np.zeros(2), 0.05, (120, 80))
    free = np.ones(grid.shape, bool)
    free[58:62, :68] = False
    agent = NavAgent(None, None, None)
    agent._goal_choice_xy = None
    xy = np.array([2.5, 0.5])
    behind, beside = _object(4.2, 0.5, 0.9), _object(2.5, 2.5, 0.9)
    points = np.array([[4.2, 0.5, 0.4], [4.15, 0.55, 0.5], [2.5, 2.5, 0.4], [2.55, 2.45, 0.5]])
    field = path_lengths(free, grid.cell(xy), grid.resolution_m)
    choice = agent._choose_goal([behind, beside], points, grid, field, free, xy)
    assert np.allclose(choice.centroid_xy, (2.5, 2.5)) and 1.0 < choice.path_m < 1.5
    assert "path 1." in choice.why() and "best of 2 known" in choice.why()
    # Confidence weighs the path: a doubtful chair beside loses to a sure one behind the wall
    # only when its path over confidence is longer (here 1.2 / 0.15 = 8 against 5.7 / 0.9 = 6.4).
    agent._goal_choice_xy = None
    choice = agent._choose_goal([behind, _object(2.5, 2.5, 0.15)], points, grid, field, free, xy)
    assert np.allclose(choice.centroid_xy, (4.2, 0.5)) and 5.5 < choice.path_m < 7.5
    # The choice is kept unless another is clearly better: no dithering between two instances.
    near_tie = agent._choose_goal([behind, _object(2.5, 2.5, 0.22)], points, grid, field, free, xy)
    assert np.allclose(near_tie.centroid_xy, (4.2, 0.5))
    agent._goal_choice_xy = None
    assert np.allclose(
        agent._choose_goal(
            [behind, _object(2.5, 2.5, 0.22)], points, grid, field, free, xy
        ).centroid_xy,
        (2.5, 2.5),
    )
    # An object outside the layers ranks by its straight line times the detour factor.
    agent._goal_choice_xy = None
    far = agent._choose_goal(
        [_object(20.0, 0.5, 0.9)], np.array([[20.0, 0.5, 0.4]]), grid, field, free, xy
    )
    assert (
        not far.near.any() and math.isinf(far.path_m) and math.isclose(far.cost, 1.5 * 17.5 / 0.9)
    )


def test_the_agent_explores_the_frontier_of_most_gain_per_metre_of_path():
    grid = Grid(np.zeros(2), 0.05, (200, 60))
    free = np.ones(grid.shape, bool)
    unexplored = np.zeros(grid.shape, bool)
    # Near (1 m walk): a frontier onto a 0.5 m pocket; far (8 m walk): onto 3 m of unexplored.
    unexplored[40:50, 50:60] = True
    unexplored[170:200, 0:60] = True
    frontier = np.zeros(grid.shape, bool)
    frontier[40:50, 49] = True
    frontier[169, :] = True
    agent = NavAgent(None, None, None)
    xy = np.array([2.2, 1.0])
    field = path_lengths(free, grid.cell(xy), grid.resolution_m)
    target, why = agent._choose_frontier(grid, frontier, unexplored, field, xy, None)
    assert target[0] == 169 and why.startswith("frontier of") and " at 6." in why
    # Nothing to gain anywhere else: the near one.
    unexplored[170:200] = False
    target, _ = agent._choose_frontier(grid, frontier, unexplored, field, xy, None)
    assert 40 <= target[0] < 50
    # Unreachable frontiers are none.
    assert agent._choose_frontier(
        grid, frontier, unexplored, np.full(grid.shape, np.inf), xy, None
    ) == (None, "no frontier")


def test_the_llm_reasoner_speaks_openai_chat_and_falls_back_to_the_rule():
    server = HTTPServer(("127.0.0.1", 0), ChatHandler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_port}/v1"
        reasoner = LlmReasoner(url, "local-model", timeout_s=1.0)
        decision = reasoner.decide("chair", {"table": 0.9})
        assert (decision.action, decision.landmark, decision.source) == ("Approach", "table", "llm")
        request = ChatHandler.requests[-1]
        assert (
            request["model"] == "local-model"
            and "find a chair" in request["messages"][-1]["content"]
        )
        assert "table (0.90)" in request["messages"][-1]["content"]
        for broken in ("not json at all", '{"action": "Dance"}', "hang"):
            ChatHandler.answer = broken
            fallback = reasoner.decide("chair", {"chair": 0.8})
            assert (fallback.action, fallback.source) == ("Approach", "rule"), broken
        assert reasoner.failures == 3
    finally:
        ChatHandler.answer = '{"action": "Approach", "landmark": "table"}'
        server.shutdown()
    rule = RuleReasoner(min_confidence=0.5)
    assert rule.decide("chair", {"chair": 0.4, "table": 0.7}).action == "Explore"
    assert rule.decide("chair", {"chair": 0.4, "table": 0.7}).landmark == "table"
    assert rule.decide("chair", {"chair": 0.6}).action == "Approach"


@pytest.fixture(scope="module")
def map_server(tmp_path_factory):
    server = ServerProcess(tmp_path_factory.mktemp("agent") / "tcsm.db")
    yield server
    server.stop()


@pytest.mark.slow
def test_shared_memory_makes_the_second_search_for_a_bed_shorter(map_server):
    # A bed 12.3 m away whose room the first agent's exploration reaches late (171 steps; the
    # second agent, which remembers it, 91).
    scene = generate_house(0)
    simulator = Simulator(scene)
    (episode,) = make_episodes(scene, simulator.grid, 1, seed=2, min_geodesic_m=3.0, goals=("bed",))
    settings = AgentSettings(max_steps=300)
    with MapClient.http(map_server.url) as client:
        for map_id in ("shared", "fresh-1", "fresh-2"):
            client.create_map(map_id)
        first = run_episode(
            client,
            simulator,
            episode,
            "shared",
            agent_id="robot-1",
            settings=settings,
            perception="perfect",
        )
        second = run_episode(
            client,
            simulator,
            episode,
            "shared",
            agent_id="robot-2",
            settings=settings,
            perception="perfect",
        )
        alone_1 = run_episode(
            client,
            simulator,
            episode,
            "fresh-1",
            agent_id="robot-3",
            settings=AgentSettings(max_steps=300, memory="stateless"),
            perception="perfect",
        )
        alone_2 = run_episode(
            client,
            simulator,
            episode,
            "fresh-2",
            agent_id="robot-4",
            settings=AgentSettings(max_steps=300, memory="stateless"),
            perception="perfect",
        )
        assert first.success and second.success, (first, second)
        assert not first.goal_known_at_start and second.goal_known_at_start
        assert second.goal_seen_by == ["robot-1"]
        assert second.steps < 0.75 * first.steps, (first.steps, second.steps)
        assert second.spl > first.spl
        # Without the shared map the second agent starts from nothing, and gains nothing.
        assert not alone_2.goal_known_at_start
        assert alone_2.steps > second.steps and alone_2.steps >= 0.8 * alone_1.steps
        # The server holds what the agents saw, and who saw it.
        agents = {a.agent_id for a in client.agents("shared").agents}
        assert agents == {"robot-1", "robot-2"}
        # Read-only memory: a third agent uses the shared map and adds nothing to it.
        before = client.stats("shared")
        reader = run_episode(
            client,
            simulator,
            episode,
            "shared",
            agent_id="robot-5",
            settings=AgentSettings(max_steps=300, memory="read-only"),
            perception="perfect",
        )
        after = client.stats("shared")
        assert reader.success and reader.goal_known_at_start and reader.steps < first.steps
        assert (after.seq, after.voxels, after.observations) == (
            before.seq,
            before.voxels,
            before.observations,
        )


def test_a_blos_scenario_starts_with_its_goal_remembered_and_no_floor_to_it(map_server):
    # The premise of `tcsm eval blos`: an earlier robot's report of the goal (its points only), so
    # the map holds the goal and none of the floor that would connect it.
    simulator = Simulator(generate_large_home(1))
    (episode,) = blos_episodes(simulator, 1, seed=0)
    with MapClient.http(map_server.url) as client:
        client.create_map("blos")
        post_glance(client, simulator, episode, "blos")
        objects = client.objects("blos").objects
        assert objects and {o.label_name for o in objects} == {episode.goal}
        goal = max(objects, key=lambda o: o.voxels)
        x, y = goal.centroid_W[:2]
        layers = client.layers("blos", (x - 3, y - 3, x + 3, y + 3))
        assert layers["obstacle"].any() and not layers["navigable"].any()


class MislabelsInFrames:
    """A segmenter (the ground truth) that, in the frames listed (counted from 0), labels
    everything within a metre as the goal: a mislabelled patch close by."""

    def __init__(self, goal: str, frames: set[int]) -> None:
        self.inner = SimulatedPerception("perfect")
        self.classes = self.inner.classes
        self.goal, self.frames, self.frame = goal, frames, 0

    def segment(self, observation):
        labels, confidences = self.inner.segment(observation)
        if self.frame in self.frames:
            close = (observation.depth_m > 0) & (observation.depth_m < 1.0)
            labels, confidences = labels.copy(), confidences.copy()
            labels[close], confidences[close] = self.classes.index(self.goal), 0.9
        self.frame += 1
        return labels, confidences


def _facing_a_wall(simulator: Simulator) -> tuple[float, float, float]:
    """A navigable pose whose view is mostly within a metre (a wall or furniture close ahead)."""
    for i, j in np.argwhere(simulator.grid.navigable)[::37]:
        x, y = simulator.grid.center((i, j))
        for yaw in np.linspace(-math.pi, math.pi, 8, endpoint=False):
            view = simulator.render(simulator.spawn(float(x), float(y), float(yaw)))
            if ((view.depth_m > 0) & (view.depth_m < 1.0)).sum() > 20_000:
                return float(x), float(y), float(yaw)
    raise AssertionError("no pose faces a wall")


@pytest.mark.slow
def test_the_agent_stops_only_when_a_second_look_confirms_the_goal(map_server):
    simulator = Simulator(generate_house(3))
    x, y, yaw = _facing_a_wall(simulator)
    with MapClient.http(map_server.url) as client:
        results = {}
        for name, frames in (("once", {0}), ("twice", {0, 2})):
            client.create_map(f"confirm-{name}")
            body = SimulatedBody(simulator, simulator.spawn(x, y, yaw))
            agent = NavAgent(
                client, body, MislabelsInFrames("bed", frames), settings=AgentSettings(max_steps=40)
            )
            results[name] = (agent.run_task("bed", f"confirm-{name}"), body)
    # Mislabelled in one frame only: the look away and back does not confirm it; no stop, the search
    # goes on.
    once, body = results["once"]
    assert (
        once.decisions[:2] == ["confirm", "unconfirmed sighting"]
        and once.unconfirmed_sightings == 1
    )
    assert not (once.stopped and once.steps <= 3) and body.steps > 3
    # Seen again from the same place (frame 2: after the turn away, frame 1, and back): stop there,
    # two turns later, having walked nowhere.
    twice, body = results["twice"]
    assert twice.stopped and twice.decisions == ["confirm"] and twice.unconfirmed_sightings == 0
    assert twice.steps == 3 and twice.path_length_m == 0.0


@pytest.mark.slow
def test_tcsm_agent_prints_a_line_per_step_and_a_summary_per_task(map_server):
    command = [
        sys.executable,
        "-m",
        "tcsm.schemas.cli",
        "agent",
        "--server",
        map_server.url,
        "--map",
        "cli",
        "--scene",
        "seed:3",
        "--goal",
        "chair",
        "--tasks",
        "2",
        "--max-steps",
        "40",
        "--perception",
        "perfect",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    steps = [
        line
        for line in lines
        if re.match(r"  task [12] step +\d+: (move_forward|turn_left|turn_right) +at \(", line)
    ]
    summaries = [
        line
        for line in lines
        if re.match(r"task [12] \[robot-1\] find chair: (success|failure), \d+ steps", line)
    ]
    assert len(summaries) == 2 and len(steps) >= 2 * 12  # at least the two sweeps
    assert "goal already in memory: no" in summaries[0]
    assert re.match(r"2 tasks: SR [01]\.\d\d, SPL \d\.\d\d, SuccSPL \d\.\d\d", lines[-1])
    # Its frames told the server where it was: a pose and a trail for the dashboard, no heartbeat
    # needed.
    (robot,) = MapClient.http(map_server.url).agents("cli").agents
    assert robot.agent_id == "robot-1" and robot.T_W_S is not None and len(robot.trail_W) >= 2 * 12
    quiet = subprocess.run(
        [*command, "--quiet", "--tasks", "1"], capture_output=True, text=True, timeout=300
    )
    assert quiet.returncode == 0 and not any(
        "step" in line and "task 1 step" in line for line in quiet.stdout.splitlines()
    )
    assert "goal already in memory: yes, seen by this agent in an earlier task" in quiet.stdout
    bad = subprocess.run(
        [*command[:-2], "--perception", "psychic"], capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 2 and "psychic" in bad.stderr


@pytest.mark.slow
def test_tcsm_demo_runs_two_agents_on_one_map_and_keeps_the_database(tmp_path):
    # Run as the Quick start runs it, in a checkout (a git repository with tcsm's .gitignore).
    checkout = tmp_path / "checkout"
    checkout.mkdir()
    shutil.copy(Path(__file__).parent.parent / ".gitignore", checkout / ".gitignore")
    subprocess.run(["git", "init", "-q"], cwd=checkout, check=True, timeout=60)
    command = [
        sys.executable,
        "-m",
        "tcsm.schemas.cli",
        "demo",
        "--tasks",
        "1",
        "--max-steps",
        "60",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=checkout)
    assert done.returncode == 0, done.stderr
    out = done.stdout
    assert re.search(
        r"task 1 \[robot-1\] find \w+: (success|failure), \d+ steps.*SPL \d\.\d\d, goal already in "
        r"memory",
        out,
    )
    assert re.search(r"task 1 \[robot-2\] find \w+: (success|failure)", out)
    assert re.search(r"2 tasks by 2 agents sharing one map in \d+ s: SR", out)
    db = Path("tcsm-demo") / "tcsm-demo.db"
    assert f"the database stays in {db}; to look at it again: tcsm serve --db {db}" in out
    db = checkout / db
    assert re.search(r"watch it live: http://127\.0\.0\.1:\d+/\?map=home", out)
    # The database holds both agents' observations, readable by a fresh server.
    server = ServerProcess(db)
    try:
        with MapClient.http(server.url) as client:
            stats = client.stats("home")
            assert stats.observations >= 2 * 13
            assert {a.agent_id for a in client.agents("home").agents} == {"robot-1", "robot-2"}
    finally:
        server.stop()
    # Nothing the demo and the server left (the database, its lock, its folder) shows as a change.
    left = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=all"],
        cwd=checkout,
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout.splitlines()
    assert (checkout / "tcsm-demo" / "tcsm-demo.db.lock").exists()
    assert left == ["?? .gitignore"], left


def test_http_perception_speaks_its_documented_protocol():
    from tcsm.agent.nav.body import HttpPerception, Observation
    from tcsm.agent.sim.simulator import CAMERA
    from tcsm.schemas.codec import packb, unpackb

    seen = []

    class Segmenter(BaseHTTPRequestHandler):
        def do_POST(self):  # noqa: N802 - http.server's name
            request = unpackb(self.rfile.read(int(self.headers["content-length"])))
            seen.append(request)
            # "chair" beyond 1 m
            labels = np.where(request["depth_m"] > 1.0, 1, 65535).astype(np.uint16)
            body = packb({"labels": labels, "confidences": np.full(labels.shape, 0.7, np.float32)})
            self.send_response(200)
            self.send_header("content-type", "application/msgpack")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = HTTPServer(("127.0.0.1", 0), Segmenter)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        perception = HttpPerception(
            f"http://127.0.0.1:{server.server_port}/segment", ("floor", "chair")
        )
        depth = np.zeros((CAMERA.height, CAMERA.width), np.float32)
        depth[:, 320:] = 2.0
        observation = Observation(depth, np.zeros((*depth.shape, 3), np.uint8), np.eye(4), CAMERA)
        labels, confidences = perception.segment(observation)
        assert seen[0]["classes"] == ["floor", "chair"] and seen[0]["rgb"].shape == (480, 640, 3)
        assert (labels[:, 320:] == 1).all() and (labels[:, :320] == 65535).all()
        assert confidences.dtype == np.float32 and confidences.max() == pytest.approx(0.7)
    finally:
        server.shutdown()


def test_tcsm_agent_runs_over_zenoh_too_with_its_token(tmp_path):
    from server_process import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    (tmp_path / "tokens.toml").write_text(
        '[[token]]\nname = "robot"\nsecret = "robot-secret-0123456789"\n'
        'scopes = ["admin"]\nmaps = ["bus"]\n'
    )
    server = ServerProcess(
        tmp_path / "tcsm.db",
        "--zenoh-listen",
        endpoint,
        "--tokens-file",
        str(tmp_path / "tokens.toml"),
    )
    command = [
        sys.executable,
        "-m",
        "tcsm.schemas.cli",
        "agent",
        "--zenoh",
        endpoint,
        "--map",
        "bus",
        "--scene",
        "seed:3",
        "--goal",
        "chair",
        "--tasks",
        "1",
        "--max-steps",
        "20",
        "--perception",
        "perfect",
        "--quiet",
    ]
    try:
        with MapClient.http(server.url, token="robot-secret-0123456789") as client:
            client.create_map("bus", voxel_size_m=0.05)
        refused = subprocess.run(
            command,
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "TCSM_TOKEN": ""},
        )
        # a server with tokens lets no session without one onto its bus
        assert (
            refused.returncode == 1
            and "authenticate with one of its tokens (none given)" in refused.stderr
        ), refused.stderr
        done = subprocess.run(
            [*command, "--token", "robot-secret-0123456789"],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, done.stderr
        assert re.search(
            r"task 1 \[robot-1\] find chair: (success|failure), \d+ steps", done.stdout
        )
        # what it posted over zenoh
        with MapClient.http(server.url, token="robot-secret-0123456789") as client:
            stats = client.stats("bus")
            assert stats.observations >= 13 and stats.agents == 1
    finally:
        server.stop()

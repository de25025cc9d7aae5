"""One ObjectNav episode in the simulator against a map server: the navigator on a simulated body,
and the verdict (`EpisodeRecord`); what `tcsm agent`, `tcsm demo` and `tcsm eval` run."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tcsm.agent.nav.body import SimulatedBody, SimulatedPerception
from tcsm.agent.nav.navigator import AgentSettings, NavAgent
from tcsm.agent.sim.episodes import Episode, spl, succeeded, success_region
from tcsm.agent.sim.scene import Scene
from tcsm.agent.sim.simulator import Simulator
from tcsm.client import MapClient, TcsmError
from tcsm.client.local import LocalServer
from tcsm.schemas.voxels import DEFAULT_FREE_SPACE


@dataclass
class EpisodeRecord:
    agent_id: str
    episode: Episode
    success: bool
    steps: int
    path_length_m: float
    spl: float
    goal_known_at_start: bool
    used_blos: bool
    map_id: str
    goal_seen_by: list[str]
    stale_goal_visits: int = 0  # arrivals where memory put the goal and it was not there
    # floor the episode added to the map's explored layer (None: read-only)
    explored_m2: float | None = None
    blos_plans: int = 0  # plans whose target BLOS chose
    unconfirmed_sightings: int = 0  # close sightings of the goal a second look did not confirm
    set_aside_from_afar: int = 0  # remembered goals seen missing from afar, not walked to

    @property
    def steps_per_m2(self) -> float | None:
        """Steps per m² of floor explored: how much walking exploration costs (None: nothing
        explored)."""
        return self.steps / self.explored_m2 if self.explored_m2 else None


def post_glance(
    client: MapClient,
    simulator: Simulator,
    episode: Episode,
    map_id: str,
    *,
    agent_id: str = "glance",
) -> None:
    """Post to `map_id` what an earlier robot reported from the episode's start: the goal's pixels
    of the view from there, perfectly labelled, and nothing else (depth 0, no return, elsewhere:
    an object report, no floor). A BLOS scenario's premise: the goal is remembered, the floor to
    it is not in the map."""
    from tcsm.agent.nav.navigator import perceived_frame
    from tcsm.agent.sim.noise import SegmentationNoise
    from tcsm.agent.sim.scene import CATEGORIES
    from tcsm.agent.sim.simulator import CAMERA, camera_pose

    view = simulator.render(camera_pose(*episode.start_xy, episode.start_yaw_rad))
    labels, confidences = SegmentationNoise("perfect")(view.instance, view.class_id, view.depth_m)
    goal = labels == CATEGORIES.index(episode.goal)
    depth_m = np.where(goal, view.depth_m, 0.0)
    ids = client.register_labels(map_id, list(CATEGORIES))
    table = np.array([ids[c] for c in CATEGORIES], np.uint16)
    client.post_frame(
        map_id,
        perceived_frame(
            depth_m, labels, confidences, table, CAMERA, view.T_W_S, agent_id, 0, time.time()
        ),
    )


def run_episode(
    client: MapClient,
    simulator: Simulator,
    episode: Episode,
    map_id: str,
    *,
    agent_id: str,
    settings: AgentSettings,
    perception: str = "perfect",
    seed: int = 0,
    reasoner=None,
    on_step=None,
) -> EpisodeRecord:
    """One ObjectNav episode: a fresh body at the episode's start, the agent's task, the verdict."""
    state = simulator.spawn(*episode.start_xy, episode.start_yaw_rad, agent_id=agent_id)
    body = SimulatedBody(simulator, state)
    agent = NavAgent(
        client,
        body,
        SimulatedPerception(perception, seed=seed),
        agent_id=agent_id,
        reasoner=reasoner,
        settings=settings,
        on_step=on_step,
    )
    explored_before = (
        None if settings.memory == "read-only" else explored_m2(client, map_id, simulator.scene)
    )
    result = agent.run_task(episode.goal, map_id)
    region = success_region(simulator.scene, simulator.grid, episode.goal)
    success = succeeded(simulator.grid, region, (state.x, state.y), state.stopped, state.steps)
    explored = (
        None
        if explored_before is None
        else explored_m2(client, map_id, simulator.scene) - explored_before
    )
    return EpisodeRecord(
        agent_id,
        episode,
        success,
        result.steps,
        result.path_length_m,
        spl(success, episode.geodesic_m, result.path_length_m),
        result.goal_known_at_start,
        result.used_blos,
        map_id,
        result.goal_seen_by,
        len(result.stale_goal_visits),
        explored,
        result.blos_plans,
        result.unconfirmed_sightings,
        len(result.set_aside_from_afar),
    )


def explored_m2(client: MapClient, map_id: str, scene: Scene) -> float:
    """The floor area of the scene the map's explored layer holds (m²). With other agents on the
    same map, an episode's difference counts what they explored meanwhile too."""
    low, high = scene.bounds_xy()
    try:
        layers = client.layers(
            map_id, (float(low[0]), float(low[1]), float(high[0]), float(high[1]))
        )
    except TcsmError as error:
        if error.status == 404:  # not created yet (a read-only task on a missing map)
            return 0.0
        raise
    return float(layers["explored"].sum()) * float(layers["grid"]["resolution_m"]) ** 2


def ensure_map(client: MapClient, map_id: str, free_space: str = DEFAULT_FREE_SPACE) -> None:
    if map_id not in {m.id for m in client.list_maps()}:
        client.create_map(map_id, voxel_size_m=0.05, free_space=free_space)


@contextlib.contextmanager
def local_server(db: Path, port: int | None = None):
    """`tcsm serve` (REST only, loopback) on `db` in a child process for the length of the block
    (`tcsm.client.local.LocalServer`, its output on this terminal); yields its URL once it answers.
    `tcsm demo` and `tcsm eval` run their agents against it."""
    with LocalServer(
        db, port=port, capture_output=False, startup_timeout_s=600, stop_timeout_s=120
    ) as server:
        yield server.url

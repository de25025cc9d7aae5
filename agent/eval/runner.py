"""One unit of `tcsm eval` run against a map server: its houses, its tasks, its episode records.

A unit (`tcsm.agent.eval.experiments.Unit`) runs alone against the server at a URL, on maps of its
own: in a worker process of a local run (`tcsm.agent.eval.cli`) or as a task of a Ray cluster
(`tcsm.agent.eval.cluster`). Both import this module; it imports neither.
"""

from __future__ import annotations

import threading
import time
import zlib

from tcsm.agent.eval.experiments import Unit
from tcsm.agent.nav.navigator import AgentSettings
from tcsm.agent.nav.runner import EpisodeRecord, post_glance, run_episode
from tcsm.agent.sim.changes import dynamic_sequence
from tcsm.agent.sim.episodes import blos_episodes, make_episodes, task_sequences
from tcsm.agent.sim.scene_spec import load_scene
from tcsm.agent.sim.simulator import Simulator
from tcsm.client import MapClient


def perception_seed(unit: Unit, *parts) -> int:
    """The noise model's seed for one episode of a unit: drawn from the house, the seed and the
    episode's place in the unit, so that two houses' task k do not share their segmentation
    noise (with a seed from the task index alone, every house's first task saw the same early
    draws: the same false blobs in its first sweep)."""
    return zlib.crc32("|".join(map(str, (unit.scene, unit.seed, *parts))).encode())


def run_unit(unit: Unit, url: str, progress=None) -> list[dict]:
    """Run one unit against the server at `url`; its episode records. `progress.put(1)` per
    episode."""
    scene = load_scene(unit.scene, unit.assets)
    simulator = Simulator(scene)
    with MapClient.http(url, timeout_s=120) as client:
        records = UnitRecords(unit, client, progress)
        if unit.experiment == "memory-size":
            _run_memory_size(unit, simulator, records)
        else:
            _run_sequences(unit, url, _agents_tasks(unit, simulator), records)
    return records.rows


class UnitRecords:
    """A unit's episode records as the results database's rows, and the maps the unit creates
    (each row says the free-space update the server says its map has). Agents' threads add to it
    at once."""

    def __init__(self, unit: Unit, client: MapClient, progress=None) -> None:
        self.unit, self.client, self.progress = unit, client, progress
        self.rows: list[dict] = []
        self._lock = threading.Lock()
        self._free_space: dict[str, str] = {}  # per map, the free-space update the server says

    def fresh_map(self, map_id: str) -> str:
        unit = self.unit
        info = self.client.create_map(
            map_id, rule=unit.rule, gamma=unit.gamma, free_space=unit.free_space
        )
        self._free_space[map_id] = info.free_space  # the rows say what the server says the map does
        return map_id

    def add(
        self,
        record: EpisodeRecord,
        task_index: int,
        memory: str,
        memory_tasks: int | None,
        started: float,
        goal_moved: bool = False,
    ) -> None:
        """One episode's row (`started`: its `time.monotonic()` at the start)."""
        unit, e = self.unit, record.episode
        row = dict(
            experiment=unit.experiment,
            unit=unit.key,
            condition=unit.condition,
            scene=unit.scene,
            seed=unit.seed,
            task_index=task_index,
            agent_id=record.agent_id,
            memory=memory,
            rule=unit.rule,
            gamma=unit.gamma,
            strategy="BLOS" if unit.blos else "base",
            perception=unit.perception,
            agents=unit.agents,
            memory_tasks=memory_tasks,
            goal=e.goal,
            success=int(record.success),
            steps=record.steps,
            path_length_m=record.path_length_m,
            geodesic_m=e.geodesic_m,
            spl=record.spl,
            goal_in_memory=int(record.goal_known_at_start),
            used_blos=int(record.used_blos),
            duration_s=time.monotonic() - started,
            free_space=self._free_space[record.map_id],
            stale_goal_visits=record.stale_goal_visits,
            goal_moved=int(goal_moved),
            explored_m2=record.explored_m2,
            blos_plans=record.blos_plans,
            unconfirmed_sightings=record.unconfirmed_sightings,
            set_aside_from_afar=record.set_aside_from_afar,
        )
        with self._lock:
            self.rows.append(row)
        if self.progress is not None:
            self.progress.put(1)


def _settings(unit: Unit, memory: str) -> AgentSettings:
    return AgentSettings(memory=memory, max_steps=unit.max_steps, blos=unit.blos)


def _run_memory_size(unit: Unit, simulator: Simulator, records: UnitRecords) -> None:
    """Fig. 3: one map grown task by task (prefill), the held-out tasks run read-only on it at
    each size N."""
    scene, client = simulator.scene, records.client
    prefill = (
        task_sequences(scene, simulator.grid, 1, max(unit.memory_sizes), seed=unit.seed)[0]
        if max(unit.memory_sizes)
        else []
    )
    held_out = make_episodes(scene, simulator.grid, unit.held_out, seed=unit.seed + 1000)
    map_id = records.fresh_map(unit.map_prefix)
    done = 0
    for n in sorted(unit.memory_sizes):
        while done < n:
            started = time.monotonic()
            r = run_episode(
                client,
                simulator,
                prefill[done],
                map_id,
                agent_id="prefill",
                settings=_settings(unit, "persistent"),
                perception=unit.perception,
                seed=perception_seed(unit, "prefill", done),
            )
            records.add(r, done, "prefill", None, started)
            done += 1
        for h, episode in enumerate(held_out):
            started = time.monotonic()
            r = run_episode(
                client,
                simulator,
                episode,
                map_id,
                agent_id="held-out",
                settings=_settings(unit, "read-only"),
                perception=unit.perception,
                seed=perception_seed(unit, "held-out", n, h),
            )
            records.add(r, h, "read-only", n, started)


def _agents_tasks(unit: Unit, simulator: Simulator) -> list[list[tuple]]:
    """Per agent, its tasks: (episode, the simulator of the house as it is then, goal moved)."""
    scene = simulator.scene
    if unit.episode_set == "blos":
        episodes = blos_episodes(simulator, unit.tasks, seed=unit.seed)
        return [[(e, simulator, False) for e in episodes]]
    if unit.changes:
        moved, removed, added = unit.changes
        changing = dynamic_sequence(
            scene, unit.tasks, unit.seed, move=moved, remove=removed, add=added
        )
        return [[(t.episode, Simulator(t.scene), t.goal_moved) for t in changing]]
    sequences = task_sequences(scene, simulator.grid, unit.agents, unit.tasks, seed=unit.seed)
    return [[(e, simulator, False) for e in sequence] for sequence in sequences]


def _run_sequences(
    unit: Unit, url: str, sequences: list[list[tuple]], records: UnitRecords
) -> None:
    """The agents' tasks in synchronized batches: every agent's task `index` at once, on one
    shared map (persistent memory) or a map per task, thrown away after it (stateless)."""
    shared = records.fresh_map(unit.map_prefix) if unit.memory == "persistent" else None
    for index in range(unit.tasks):
        if unit.agents == 1:
            _run_task(unit, url, sequences, shared, records, 0, index)
            continue
        errors: list[BaseException] = []

        def guarded(agent: int, index: int = index, errors: list = errors) -> None:
            try:
                _run_task(unit, url, sequences, shared, records, agent, index)
            except BaseException as error:  # re-raised in the unit's thread below
                errors.append(error)

        threads = [threading.Thread(target=guarded, args=(a,)) for a in range(unit.agents)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise errors[0]


def _run_task(
    unit: Unit,
    url: str,
    sequences: list[list[tuple]],
    shared: str | None,
    records: UnitRecords,
    agent: int,
    index: int,
) -> None:
    """One agent's task `index`, with a client of its own, recorded."""
    client = records.client
    episode, house, goal_moved = sequences[agent][index]
    map_id = shared or records.fresh_map(f"{unit.map_prefix}-a{agent}-t{index}")
    if unit.episode_set == "blos":
        post_glance(client, house, episode, map_id)  # the goal remembered, its floor not yet joined
    started = time.monotonic()
    with MapClient.http(url, timeout_s=120) as own:
        r = run_episode(
            own,
            house,
            episode,
            map_id,
            agent_id=f"robot-{agent + 1}",
            settings=_settings(unit, unit.memory),
            perception=unit.perception,
            seed=perception_seed(unit, agent, index),
        )
    records.add(r, index, unit.memory, None, started, goal_moved)
    if shared is None:
        client.delete_map(map_id)  # a stateless task's map is thrown away with the task

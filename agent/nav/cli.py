"""`tcsm agent` and `tcsm demo`: ObjectNav tasks in the simulator against a running map server."""

from __future__ import annotations

import argparse
import itertools
import os
import shutil
import sys
import threading
import time
from pathlib import Path

from tcsm.agent.nav.navigator import MEMORY_MODES, AgentSettings
from tcsm.agent.nav.runner import EpisodeRecord, ensure_map, local_server, run_episode
from tcsm.agent.sim.episodes import Episode, make_episodes, summary, task_sequences
from tcsm.agent.sim.noise import PRESETS
from tcsm.agent.sim.scene import GOAL_CATEGORIES, Scene
from tcsm.agent.sim.scene_spec import load_scene
from tcsm.agent.sim.simulator import Simulator
from tcsm.client import MapClient, TcsmError
from tcsm.client.progress import Progress
from tcsm.schemas.voxels import DEFAULT_FREE_SPACE, FREE_SPACE_MODES


def print_record(record: EpisodeRecord, index: int) -> None:
    e = record.episode
    if not record.goal_known_at_start:
        memory = "no"
    else:
        others = [a for a in record.goal_seen_by if a != record.agent_id]
        memory = "yes, " + (
            "seen by " + ", ".join(others) if others else "seen by this agent in an earlier task"
        )
    counts = [
        (record.stale_goal_visits, "stale goal visits"),
        (record.set_aside_from_afar, "set aside from afar"),
        (record.unconfirmed_sightings, "unconfirmed sightings"),
    ]
    extras = "".join(f", {count} {what}" for count, what in counts if count)
    if record.steps_per_m2:
        extras += f", explored {record.explored_m2:.0f} m² ({record.steps_per_m2:.1f} steps per m²)"
    print(
        f"task {index + 1} [{record.agent_id}] find {e.goal}: "
        f"{'success' if record.success else 'failure'}, "
        f"{record.steps} steps, {record.path_length_m:.1f} m walked (shortest {e.geodesic_m:.1f} "
        f"m), SPL {record.spl:.2f}, goal already in memory: "
        f"{memory}{', BLOS' if record.used_blos else ''}{extras}",
        flush=True,
    )


def _client(args) -> MapClient:
    if args.zenoh:
        return MapClient.zenoh(connect=[args.zenoh], token=args.token)
    return MapClient.http(args.server, token=args.token)


def run_agent(args: argparse.Namespace) -> int:
    try:
        scene = load_scene(args.scene, args.assets)
    except ValueError as error:
        print(f"tcsm agent: {error}", file=sys.stderr)
        return 2
    simulator = Simulator(scene)
    if args.goal and args.goal not in GOAL_CATEGORIES:
        print(f"tcsm agent: --goal must be one of {', '.join(GOAL_CATEGORIES)}", file=sys.stderr)
        return 2
    try:
        if args.goal:  # tasks for this goal, each from its own start
            episodes = make_episodes(
                scene, simulator.grid, args.tasks, seed=args.seed, goals=(args.goal,)
            )
        else:  # the scene's goals in turn
            episodes = task_sequences(scene, simulator.grid, 1, args.tasks, seed=args.seed)[0]
    except ValueError:
        episodes = []
    if not episodes:
        print(
            f"tcsm agent: scene {scene.name} has no reachable {args.goal or 'goal'}",
            file=sys.stderr,
        )
        return 2
    settings = AgentSettings(memory=args.memory, max_steps=args.max_steps)
    try:
        records = _run_episodes(args, simulator, episodes, settings)
    except TcsmError as error:
        print(f"tcsm agent: the server refused: {error.status} {error.detail}", file=sys.stderr)
        return 1
    totals = summary((r.success, r.episode.geodesic_m, r.path_length_m) for r in records)
    print(
        f"{len(records)} tasks: SR {totals['sr']:.2f}, SPL {totals['spl']:.2f}, SuccSPL "
        f"{totals['succ_spl']:.2f}"
    )
    return 0


def _run_episodes(
    args: argparse.Namespace, simulator: Simulator, episodes, settings: AgentSettings
) -> list[EpisodeRecord]:
    records = []
    with _client(args) as client:
        for index, episode in enumerate(episodes):
            map_id = args.map if args.memory != "stateless" else f"{args.map}-task-{index + 1}"
            if args.memory != "read-only":
                ensure_map(client, map_id, args.free_space)

            steps = itertools.count(1)

            def progress(action, observation, mode, index=index, steps=steps):
                print(
                    f"  task {index + 1} step {next(steps):3d}: {action:12s} at "
                    f"({observation.xy[0]:.2f}, {observation.xy[1]:.2f}) [{mode}]",
                    flush=True,
                )

            record = run_episode(
                client,
                simulator,
                episode,
                map_id,
                agent_id=args.agent_id,
                settings=settings,
                perception=args.perception,
                seed=args.seed + index,
                on_step=None if args.quiet else progress,
            )
            print_record(record, index)
            records.append(record)
    return records


def run_demo(args: argparse.Namespace) -> int:
    """Start a server on a fresh demo database, build a house, run two agents at once."""
    from tcsm.agent.sim.generator import generate_house

    directory = Path(args.dir)
    if directory.exists() and any(directory.iterdir()):
        shutil.rmtree(directory)
    directory.mkdir(parents=True, exist_ok=True)
    db = directory / "tcsm-demo.db"
    started = time.monotonic()
    with local_server(db, args.port) as url:
        with MapClient.http(url, timeout_s=60) as client:
            scene: Scene = generate_house(args.seed)
            simulator = Simulator(scene)
            print(
                f"tcsm demo: {scene.name}, {len(scene.rooms)} rooms "
                f"({', '.join(r.type for r in scene.rooms)}), "
                f"{len(scene.objects)} objects; server at {url}, database {db}",
                flush=True,
            )
            print(f"watch it live: {url}/?map=home (the dashboard)", flush=True)
            client.create_map("home", voxel_size_m=0.05, free_space=args.free_space)
            sequences = task_sequences(scene, simulator.grid, 2, args.tasks, seed=args.seed)
            settings = AgentSettings(memory="persistent", max_steps=args.max_steps)
            records: list[EpisodeRecord] = []
            lock = threading.Lock()

            def agent(name: str, episodes: list[Episode]) -> None:
                with MapClient.http(url, timeout_s=60) as own:
                    for index, episode in enumerate(episodes):
                        record = run_episode(
                            own,
                            simulator,
                            episode,
                            "home",
                            agent_id=name,
                            settings=settings,
                            perception=args.perception,
                            seed=index,
                        )
                        with lock:
                            print_record(record, index)
                            records.append(record)
                            bar.update()

            threads = [
                threading.Thread(target=agent, args=(f"robot-{k + 1}", sequences[k]))
                for k in range(2)
            ]
            with Progress(sum(len(s) for s in sequences), "tcsm demo", "task") as bar:
                for thread in threads:
                    thread.start()
                for thread in threads:
                    thread.join()
            totals = summary((r.success, r.episode.geodesic_m, r.path_length_m) for r in records)
            known = sum(r.goal_known_at_start for r in records)
            print(
                f"\n{len(records)} tasks by 2 agents sharing one map in "
                f"{time.monotonic() - started:.0f} s: "
                f"SR {totals['sr']:.2f}, SPL {totals['spl']:.2f}, SuccSPL "
                f"{totals['succ_spl']:.2f}; {known} tasks found their goal already in memory"
            )
            stats = client.stats("home")
            print(
                f"the map: {stats.voxels} voxels, {stats.observations} observations, seq "
                f"{stats.seq}"
            )
            print(
                f"the database stays in {db}; to look at it again: tcsm serve --db {db}, then "
                f"http://127.0.0.1:8000/?map=home (the dashboard) or /docs (the REST API)"
            )
    return 0


def register_agent(subparsers) -> None:
    parser = subparsers.add_parser(
        "agent",
        help="run ObjectNav tasks in the simulator against a running server",
        description=run_agent.__doc__,
    )
    parser.add_argument("--map", default="home", help="the map to use (default home)")
    parser.add_argument(
        "--goal",
        default=None,
        help=f"the goal category ({', '.join(GOAL_CATEGORIES)}; default: the scene's, in turn)",
    )
    parser.add_argument(
        "--scene",
        default="seed:0",
        help="a scene file, a ProcTHOR house or seed:N (default seed:0)",
    )
    parser.add_argument(
        "--assets", default=None, help="ProcTHOR's asset-database.json (for a ProcTHOR house)"
    )
    parser.add_argument("--tasks", type=int, default=1, help="tasks to run (default 1)")
    parser.add_argument(
        "--memory",
        choices=MEMORY_MODES,
        default="persistent",
        help="memory mode (default persistent)",
    )
    parser.add_argument(
        "--perception",
        choices=PRESETS,
        default="glee-like",
        help="noise preset (default glee-like)",
    )
    parser.add_argument("--server", default="http://127.0.0.1:8000", help="the server's REST URL")
    parser.add_argument(
        "--zenoh",
        default=None,
        metavar="ENDPOINT",
        help="use zenoh instead, e.g. tcp/127.0.0.1:7447",
    )
    parser.add_argument(
        "--token",
        default=os.environ.get("TCSM_TOKEN"),
        help="the access token, for a server "
        "with a tokens file, over REST or zenoh (default: $TCSM_TOKEN)",
    )
    parser.add_argument("--agent-id", default="robot-1", help="this agent's id (default robot-1)")
    parser.add_argument(
        "--max-steps", type=int, default=500, help="step budget per task (default 500)"
    )
    parser.add_argument("--seed", type=int, default=0, help="task and noise seed (default 0)")
    parser.add_argument(
        "--quiet", action="store_true", help="no progress line per step, only the summaries"
    )
    _free_space_option(parser, "a map it creates")
    parser.set_defaults(func=run_agent)


def _free_space_option(parser, which: str) -> None:
    parser.add_argument(
        "--free-space",
        choices=FREE_SPACE_MODES,
        default=DEFAULT_FREE_SPACE,
        help=f"free space of {which}: decay (what a frame sees through fades and goes) or off (the "
        f"paper's update); default {DEFAULT_FREE_SPACE}",
    )


def register_demo(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="the tour: a server, a house, two agents sharing one memory",
        description=run_demo.__doc__,
    )
    parser.add_argument(
        "--dir", default="tcsm-demo", help="where the demo database goes (default ./tcsm-demo)"
    )
    parser.add_argument("--seed", type=int, default=3, help="the house (default 3)")
    parser.add_argument("--tasks", type=int, default=3, help="tasks per agent (default 3)")
    parser.add_argument(
        "--perception", choices=PRESETS, default="good", help="noise preset (default good)"
    )
    parser.add_argument(
        "--max-steps", type=int, default=300, help="step budget per task (default 300)"
    )
    parser.add_argument(
        "--port", type=int, default=None, help="the server's port (default: a free one)"
    )
    _free_space_option(parser, "the demo's map")
    parser.set_defaults(func=run_demo)

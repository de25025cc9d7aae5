"""`tcsm eval`: the paper's experiments (Tables 1-4, Fig. 3) rerun in the simulator; the command
(one unit's runner is `tcsm.agent.eval.runner`).

An experiment is a list of units (`tcsm.agent.eval.experiments`). Units run in worker processes
against one `tcsm serve` the harness starts on `<out>/maps.db`; each unit uses its own maps. The
parent process is the only writer of the results database `<out>/results.db`
(`tcsm.agent.eval.results`); a rerun resumes, an unfinished unit starting again from scratch (its
maps deleted, its partial records dropped). At the end `tcsm.agent.eval.report` writes
`<out>/report.md`, `<out>/episodes.csv` and the plots.

Experiments:
- `psm`: task sequences per scene, `stateless` vs `persistent` memory (Table 1, Table 2's first
  rows),
  and `persistent / decay` (a map that forgets what it sees through, in a house that never changes).
- `memory-size`: a map prefilled with the observations of N prior tasks, held-out tasks run
  read-only on it, N in the size's `memory_sizes` (Fig. 3). The prefill grows one map; the held-out
  tasks never write, so each N is measured on the same map as it grows.
- `multi-agent`: N agents at once against one map, tasks in synchronized batches of N, memory
  persisting across batches; and the stateless baseline (Table 2).
- `ablation`: replacement vs weighted update, base strategy vs BLOS, with and without persistent
  memory (Table 3).
- `gamma`: gamma x perception preset, persistent memory (Table 4's design, our noise presets in
  place of segmentation models).
- `dynamic`: task sequences in a house that changes between tasks (`tcsm.agent.sim.changes`: objects
  moved, removed, added; goals asked again after they moved), `stateless` vs `persistent / off` (the
  paper's update) vs `persistent / decay` (a map created with `free_space="decay"`, which forgets
  what its frames see through); SR, SPL and stale goal visits (issue 17).
- `blos`: scenarios built for beyond-line-of-sight navigation
  (`tcsm.agent.sim.episodes.blos_episodes`: the start faces the goal 7-14 m away across a room or
  through a doorway; the map starts with an earlier robot's report of the goal, its points alone,
  `tcsm.agent.nav.runner.post_glance`, and none of the floor to it), each on a map of its own,
  `BLOS` against `base` on the same scenarios (issue 33)."""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import queue
import sys
from dataclasses import asdict, replace
from pathlib import Path

from sqlite_utils import Database

from tcsm.agent.eval.cluster import ClusterError, run_on_cluster
from tcsm.agent.eval.experiments import EXPERIMENTS, SIZES, Size, Unit, units
from tcsm.agent.eval.fidelity import run_fidelity
from tcsm.agent.eval.report import report
from tcsm.agent.eval.results import (
    drop_episodes,
    finished_units,
    open_results,
    record_unit,
    start_run,
)
from tcsm.agent.eval.runner import run_unit
from tcsm.agent.nav.runner import local_server
from tcsm.agent.sim.noise import PRESETS
from tcsm.agent.sim.scene_spec import load_scene
from tcsm.client import MapClient, TcsmError
from tcsm.client.progress import Progress
from tcsm.schemas.voxels import DEFAULT_DEPTH_EDGE_RATIO

# ---------------------------------------------------------------------------------------- command


class Refused(ValueError):
    """Arguments `tcsm eval` refuses, and why (exit status 2)."""


def run_eval(args: argparse.Namespace) -> int:
    """Run an experiment (or all), resuming where an earlier run in the same --out stopped; or
    `fidelity`: the map measured against the simulator's truth after camera tours."""
    if args.experiment == "fidelity":
        return run_fidelity(args)
    names = EXPERIMENTS if args.experiment == "all" else (args.experiment,)
    try:
        size, assets = _size(args)
        todo_all = _chosen_units(names, size, args.perception, assets, args.conditions)
    except Refused as error:
        print(f"tcsm eval: {error}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    db = open_results(out / "results.db")
    run_id, todo = _start_run(db, args, names, size, todo_all, out)
    if todo and args.cluster:
        try:
            _run_units_on_cluster(todo, db, run_id, args.cluster)
        except ClusterError as error:
            print(
                f"tcsm eval: {error}; the units done are recorded, rerun to resume", file=sys.stderr
            )
            return 1
    elif todo:
        _run_units_locally(todo, out, db, run_id, args.workers)
    _print_report(out, report(out, db))
    return 0


def _size(args: argparse.Namespace) -> tuple[Size, str | None]:
    """The size the options choose, changed by the options that override its parts; the ProcTHOR
    asset database's absolute path. Refused: the options of `tcsm eval fidelity` alone, no
    worker."""
    if args.depth_edge_ratio is not None or args.changed:
        raise Refused("--depth-edge-ratio and --changed are options of `tcsm eval fidelity` only")
    size = SIZES["full" if args.full else "smoke" if args.smoke else "quick"]
    if args.scenes:  # files as absolute paths: the workers and a resumed run may start elsewhere
        size = replace(
            size,
            scenes=tuple(
                s if s.startswith("seed:") else str(Path(s).resolve()) for s in args.scenes
            ),
            dynamic_scenes=None,
        )
    assets = str(Path(args.assets).resolve()) if args.assets else None
    if args.seeds:
        size = replace(size, seeds=tuple(args.seeds))
    if args.tasks:
        size = replace(size, tasks=args.tasks, dynamic_tasks=args.tasks)
    if args.max_steps:
        size = replace(size, max_steps=args.max_steps, dynamic_max_steps=None)
    if args.workers < 1:
        raise Refused("--workers must be at least 1")
    return size, assets


def _chosen_units(
    names, size: Size, perception: str | None, assets: str | None, conditions: list[str] | None
) -> list[Unit]:
    """The experiments' units, only the rows `conditions` names if it names any. Refused: a scene
    that does not load, a row the experiments do not have."""
    try:
        for scene in size.scenes:
            load_scene(scene, assets)
    except ValueError as error:
        raise Refused(str(error)) from error
    todo_all = [u for name in names for u in units(name, size, perception, assets)]
    if not conditions:
        return todo_all
    known = dict.fromkeys(u.condition for u in todo_all)
    unknown = [c for c in conditions if c not in known]
    if unknown:
        raise Refused(
            f"no row {', '.join(map(repr, unknown))} in {', '.join(names)}; its rows: "
            f"{', '.join(known)}"
        )
    return [u for u in todo_all if u.condition in conditions]


def _start_run(
    db: Database, args: argparse.Namespace, names, size: Size, todo_all: list[Unit], out: Path
) -> tuple[int, list[Unit]]:
    """Record this invocation; its run id and the units not finished before (their partial
    records dropped), said on the terminal."""
    finished = finished_units(db)
    todo = [u for u in todo_all if u.key not in finished]
    config = {
        "command": "tcsm eval " + " ".join(sys.argv[2:])
        if sys.argv[1:2] == ["eval"]
        else str(vars(args)),
        "experiments": list(names),
        "size": asdict(size),
        "workers": args.workers,
        "units": len(todo_all),
        "to_run": len(todo),
    }
    run_id = start_run(db, config)
    for u in todo:  # an unfinished unit starts again from nothing
        drop_episodes(db, u.key)
    print(
        f"tcsm eval: {len(todo_all)} units of {', '.join(names)}, "
        f"{len(finished & {u.key for u in todo_all})} "
        f"already done, {len({u.run_key for u in todo})} to run (a unit the same as another runs "
        f"once); results in {out}",
        flush=True,
    )
    return run_id, todo


def _run_units_locally(
    todo: list[Unit], out: Path, db: Database, run_id: int, workers: int
) -> None:
    """The units against a server of this run's own on `<out>/maps.db`, their maps from an
    interrupted run deleted first."""
    with local_server(out / "maps.db") as url:
        with MapClient.http(url, timeout_s=60) as client:
            existing = {m.id for m in client.list_maps()}
            for u in todo:
                for map_id in [m for m in existing if m.startswith(u.map_prefix)]:
                    try:
                        client.delete_map(map_id)
                    except TcsmError:
                        pass
        _run_units(todo, url, db, run_id, workers)


def _print_report(out: Path, path: Path) -> None:
    """Where the report and the records are, and the report's headings and tables."""
    print(f"report: {path}; episodes: {out / 'episodes.csv'}; database: {out / 'results.db'}")
    for line in path.read_text().splitlines():
        if line.startswith("## ") or line.startswith("| "):
            print(line)


def _same_runs(todo: list[Unit]) -> dict[str, list[Unit]]:
    """The units by what they run (`Unit.run_key`): each group runs once."""
    same: dict[str, list[Unit]] = {}
    for u in todo:
        same.setdefault(u.run_key, []).append(u)
    return same


def _record_group(db: Database, run_id: int, group: list[Unit], rows: list[dict]) -> None:
    """One run's episodes, recorded under every unit it stands for."""
    for unit in group:
        record_unit(
            db,
            run_id,
            unit.key,
            unit.experiment,
            [
                {
                    **row,
                    "experiment": unit.experiment,
                    "unit": unit.key,
                    "condition": unit.condition,
                }
                for row in rows
            ],
        )


def _run_units_on_cluster(todo: list[Unit], db: Database, run_id: int, address: str) -> None:
    """Each distinct unit once as a task of the Ray cluster at `address`
    (`tcsm.agent.eval.cluster`); recorded as each comes back."""
    groups = list(_same_runs(todo).values())
    bar = Progress(sum(group[0].episodes for group in groups), "tcsm eval", "episode")
    try:
        for index, rows in run_on_cluster(address, [group[0] for group in groups]):
            _record_group(db, run_id, groups[index], rows)
            bar.update(groups[index][0].episodes)
            bar.set_postfix_str(" = ".join(f"{u.experiment}: {u.condition}" for u in groups[index]))
    finally:
        bar.close()


def _worker(unit: Unit, url: str, progress) -> tuple[str, list[dict]]:
    """A unit in a worker process (spawned: this function is sent by reference)."""
    return unit.key, run_unit(unit, url, progress)


def _run_units(todo: list[Unit], url: str, db: Database, run_id: int, workers: int) -> None:
    """Run each distinct unit once (`Unit.run_key`) in the worker pool; record its episodes under
    every unit it stands for."""
    same = _same_runs(todo)
    context = multiprocessing.get_context("spawn")
    manager = context.Manager()
    progress = manager.Queue()
    bar = Progress(sum(group[0].episodes for group in same.values()), "tcsm eval", "episode")
    try:
        with concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=context
        ) as pool:
            pending = {
                pool.submit(_worker, group[0], url, progress): group for group in same.values()
            }
            while pending:
                done, _ = concurrent.futures.wait(pending, timeout=0.5)
                _drain(progress, bar)
                for future in done:
                    group = pending.pop(future)
                    _, rows = future.result()  # a failed unit stops the run; a rerun resumes it
                    _record_group(db, run_id, group, rows)
                    bar.set_postfix_str(" = ".join(f"{u.experiment}: {u.condition}" for u in group))
            _drain(progress, bar)
    finally:
        bar.close()
        manager.shutdown()


def _drain(progress, bar) -> None:
    while True:
        try:
            bar.update(progress.get_nowait())
        except queue.Empty:
            return


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "eval", help="rerun the paper's experiments in the simulator", description=run_eval.__doc__
    )
    parser.add_argument(
        "experiment",
        choices=(*EXPERIMENTS, "all", "fidelity"),
        help="the experiment, or all of them; or fidelity: the map against the simulator's truth "
        "after camera tours, under every perception preset and free-space update",
    )
    sizes = parser.add_mutually_exclusive_group()
    sizes.add_argument(
        "--quick",
        action="store_true",
        help="the default size: large homes, 500 steps, hm3d-like (all: about 35 min on 2 cores)",
    )
    sizes.add_argument("--full", action="store_true", help="the paper's grid, for a bigger machine")
    sizes.add_argument(
        "--smoke", action="store_true", help="a few short episodes per experiment (CI)"
    )
    parser.add_argument(
        "--out",
        default="tcsm-eval",
        help="results directory (default ./tcsm-eval); rerun to resume",
    )
    parser.add_argument(
        "--scenes",
        nargs="+",
        default=None,
        metavar="SCENE",
        help="scenes: seed:N, a scene file or a ProcTHOR house (default: the size's)",
    )
    parser.add_argument(
        "--assets", default=None, help="ProcTHOR's asset-database.json (for ProcTHOR houses)"
    )
    parser.add_argument(
        "--seeds", nargs="+", type=int, default=None, help="task seeds (default: the size's)"
    )
    parser.add_argument(
        "--tasks", type=int, default=None, help="tasks per sequence (default: the size's)"
    )
    parser.add_argument(
        "--max-steps", type=int, default=None, help="step budget per episode (default: the size's)"
    )
    parser.add_argument(
        "--perception",
        default=None,
        choices=PRESETS,
        help="noise preset (default: the size's; the gamma experiment sweeps its own)",
    )
    parser.add_argument(
        "--conditions",
        nargs="+",
        default=None,
        metavar="ROW",
        help="run only these rows of the experiment's table (e.g. stateless), as the report names "
        "them; the default is every row",
    )
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        help="run the units as tasks of the Ray cluster at ADDRESS (its head's host:port, "
        "ray://host:port, or auto), each with a server of its own; results gathered here, "
        "resumable as a local run (needs the cluster extra on every node)",
    )
    parser.add_argument(
        "--changed",
        action="store_true",
        help="fidelity only: tour each house, change it as dynamic does (objects moved, removed, "
        "added), tour it again, and measure the share of what left that the map forgot",
    )
    parser.add_argument(
        "--depth-edge-ratio",
        nargs="+",
        type=float,
        default=None,
        metavar="RATIO",
        help="fidelity only: the maps' depth_edge_ratio, one tour per value (default: the map "
        f"default {DEFAULT_DEPTH_EDGE_RATIO}; 0 keeps every label)",
    )
    parser.set_defaults(func=run_eval)

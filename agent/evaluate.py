"""`tcsm eval`: the paper's experiments (Tables 1-4, Fig. 3) rerun in the simulator.

An experiment is a list of *units*; a unit is what must run in order against one map server: a
sequence of tasks in one scene under one condition (a memory mode, an update rule and gamma, a
strategy, a number of agents, a perception preset). Units run in worker processes against one
`tcsm serve` the harness starts on `<out>/maps.db`; each unit uses its own maps. The parent
process is the only writer of the results database `<out>/results.db`:

- `runs`: one row per invocation (its config as JSON, the code version, the start time);
- `units`: one row per finished unit (an unfinished one is rerun from scratch on resume: its maps
  are deleted and its partial records dropped);
- `episodes`: one row per episode (scene, task index, agent, memory mode, rule, gamma, strategy,
  perception, agents, memory size, goal, success, steps, path length, geodesic distance, SPL,
  whether the goal was in memory at the start, whether BLOS was used).

`report` turns the records into `<out>/report.md` (tables in the paper's layout, SR / SPL /
SuccSPL in percent with bootstrap 95% confidence intervals over episodes), `<out>/episodes.csv`
and the plots `<out>/*.png`.

Experiments:
- `psm`: task sequences per scene, `stateless` vs `persistent` memory (Table 1, Table 2's first rows).
- `memory-size`: a map prefilled with the observations of N prior tasks, held-out tasks run
  read-only on it, N in the size's `memory_sizes` (Fig. 3). The prefill grows one map; the
  held-out tasks never write, so each N is measured on the same map as it grows.
- `multi-agent`: N agents at once against one map, tasks in synchronized batches of N, memory
  persisting across batches; and the stateless baseline (Table 2).
- `ablation`: replacement vs weighted update, base strategy vs BLOS, with and without persistent
  memory (Table 3).
- `gamma`: gamma x perception preset, persistent memory (Table 4's design, our noise presets in
  place of segmentation models).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import hashlib
import json
import math
import multiprocessing
import queue
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, replace
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

EXPERIMENTS = ("psm", "memory-size", "multi-agent", "ablation", "gamma")


@dataclass(frozen=True)
class Size:
    """How big each experiment is."""

    scenes: tuple[str, ...]
    seeds: tuple[int, ...]
    tasks: int  # tasks per sequence (psm, ablation, gamma) and per agent count (multi-agent)
    max_steps: int
    memory_sizes: tuple[int, ...]
    held_out: int
    agent_counts: tuple[int, ...]
    gammas: tuple[float, ...]
    presets: tuple[str, ...]
    factorial_scenes: int = 1
    perception: str = "good"


SIZES = {
    # CI's smoke run: every experiment, a few short episodes.
    "smoke": Size(scenes=("seed:3",), seeds=(0,), tasks=1, max_steps=25, memory_sizes=(0, 1), held_out=1,
                  agent_counts=(1, 2), gammas=(0.2, 0.8), presets=("good",)),
    # `--quick`: about 25 minutes on a 2-core machine with 2 workers.
    "quick": Size(scenes=("seed:3", "seed:1"), seeds=(0,), tasks=4, max_steps=300, memory_sizes=(0, 1, 5, 10),
                  held_out=3, agent_counts=(1, 2, 4), gammas=(0.2, 0.4, 0.6, 0.8), presets=("good", "noisy")),
    # `--full`: the paper's grid, for a bigger machine (hours on 2 cores).
    "full": Size(scenes=("seed:1", "seed:3", "seed:4", "seed:5", "seed:6"), seeds=(0, 1, 2), tasks=10,
                 max_steps=500, memory_sizes=(0, 1, 5, 10, 20, 40), held_out=10, agent_counts=(1, 2, 4),
                 gammas=(0.2, 0.4, 0.6, 0.8), presets=("good", "glee-like", "noisy"), factorial_scenes=5),
}


@dataclass(frozen=True)
class Unit:
    experiment: str
    condition: str  # the row of the experiment's table
    scene: str
    seed: int
    memory: str = "persistent"
    rule: str = "weighted"
    gamma: float = 0.2
    blos: bool = True
    agents: int = 1
    perception: str = "good"
    tasks: int = 4  # per agent
    max_steps: int = 300
    memory_sizes: tuple[int, ...] = ()
    held_out: int = 0
    assets: str | None = None  # ProcTHOR's asset database, for a ProcTHOR house

    @property
    def key(self) -> str:
        """Names the unit and its every parameter: a unit run with other settings is another unit."""
        digest = hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:8]
        return f"{self.experiment}|{self.condition}|{self.scene}|{self.seed}|{digest}"

    @property
    def map_prefix(self) -> str:
        return "eval-" + hashlib.sha1(self.key.encode()).hexdigest()[:12]

    @property
    def episodes(self) -> int:
        if self.experiment == "memory-size":
            return max(self.memory_sizes) + self.held_out * len(self.memory_sizes)
        return self.tasks * self.agents


def units(experiment: str, size: Size, perception: str | None = None, assets: str | None = None) -> list[Unit]:
    """The units of one experiment at one size. `psm` and `memory-size` run in every scene; the
    factorial designs (multi-agent, ablation, gamma) in the first `factorial_scenes`."""
    preset = perception or size.perception
    scenes = size.scenes if experiment in ("psm", "memory-size") else size.scenes[:size.factorial_scenes]
    base = [dict(scene=scene, seed=seed, tasks=size.tasks, max_steps=size.max_steps, perception=preset, assets=assets)
            for scene in scenes for seed in size.seeds]
    out: list[Unit] = []
    for b in base:
        if experiment == "psm":
            out += [Unit("psm", memory, memory=memory, **b) for memory in ("stateless", "persistent")]
        elif experiment == "memory-size":
            out.append(Unit("memory-size", "memory-size", memory_sizes=size.memory_sizes, held_out=size.held_out, **b))
        elif experiment == "multi-agent":
            out.append(Unit("multi-agent", "stateless", memory="stateless", **b))
            out += [Unit("multi-agent", f"{n} agent{'s' if n > 1 else ''}", agents=n, **b) for n in size.agent_counts]
        elif experiment == "ablation":
            for memory in ("stateless", "persistent"):
                for rule in ("replace", "weighted"):
                    for blos in (False, True):
                        name = f"{rule} / {'BLOS' if blos else 'base'} / {memory}"
                        out.append(Unit("ablation", name, memory=memory, rule=rule, blos=blos, **b))
        elif experiment == "gamma":
            for p in size.presets:
                for gamma in size.gammas:
                    out.append(Unit("gamma", f"gamma {gamma:g} / {p}", gamma=gamma, **{**b, "perception": p}))
        else:
            raise ValueError(f"unknown experiment {experiment!r}; experiments: {', '.join(EXPERIMENTS)}, all")
    return out


# ---------------------------------------------------------------------------------------- running


def run_unit(unit: Unit, url: str, progress=None) -> list[dict]:
    """Run one unit against the server at `url`; its episode records. `progress.put(1)` per episode."""
    from tcsm.agent.episodes import make_episodes, task_sequences
    from tcsm.agent.navigator import AgentSettings
    from tcsm.agent.run import run_episode
    from tcsm.agent.scenes import load_scene
    from tcsm.agent.sim import Simulator
    from tcsm.client import MapClient

    scene = load_scene(unit.scene, unit.assets)
    simulator = Simulator(scene)
    records: list[dict] = []
    lock = threading.Lock()

    def settings(memory: str) -> AgentSettings:
        return AgentSettings(memory=memory, max_steps=unit.max_steps, blos=unit.blos)

    def record(client_record, task_index: int, memory: str, memory_tasks: int | None, started: float) -> None:
        e = client_record.episode
        row = dict(experiment=unit.experiment, unit=unit.key, condition=unit.condition, scene=unit.scene,
                   seed=unit.seed, task_index=task_index, agent_id=client_record.agent_id, memory=memory,
                   rule=unit.rule, gamma=unit.gamma, strategy="BLOS" if unit.blos else "base",
                   perception=unit.perception, agents=unit.agents, memory_tasks=memory_tasks, goal=e.goal,
                   success=int(client_record.success), steps=client_record.steps,
                   path_length_m=client_record.path_length_m, geodesic_m=e.geodesic_m, spl=client_record.spl,
                   goal_in_memory=int(client_record.goal_known_at_start), used_blos=int(client_record.used_blos),
                   duration_s=time.monotonic() - started)
        with lock:
            records.append(row)
        if progress is not None:
            progress.put(1)

    with MapClient.http(url, timeout_s=120) as client:
        def fresh_map(map_id: str) -> str:
            client.create_map(map_id, rule=unit.rule, gamma=unit.gamma)
            return map_id

        if unit.experiment == "memory-size":
            prefill = task_sequences(scene, simulator.grid, 1, max(unit.memory_sizes), seed=unit.seed)[0] \
                if max(unit.memory_sizes) else []
            held_out = make_episodes(scene, simulator.grid, unit.held_out, seed=unit.seed + 1000)
            map_id = fresh_map(unit.map_prefix)
            done = 0
            for n in sorted(unit.memory_sizes):
                while done < n:
                    started = time.monotonic()
                    r = run_episode(client, simulator, prefill[done], map_id, agent_id="prefill",
                                    settings=settings("persistent"), perception=unit.perception, seed=done)
                    record(r, done, "prefill", None, started)
                    done += 1
                for h, episode in enumerate(held_out):
                    started = time.monotonic()
                    r = run_episode(client, simulator, episode, map_id, agent_id="held-out",
                                    settings=settings("read-only"), perception=unit.perception, seed=10_000 + h)
                    record(r, h, "read-only", n, started)
            return records

        sequences = task_sequences(scene, simulator.grid, unit.agents, unit.tasks, seed=unit.seed)
        shared = fresh_map(unit.map_prefix) if unit.memory == "persistent" else None

        def one(agent: int, index: int) -> None:
            episode = sequences[agent][index]
            map_id = shared or fresh_map(f"{unit.map_prefix}-a{agent}-t{index}")
            started = time.monotonic()
            with MapClient.http(url, timeout_s=120) as own:
                r = run_episode(own, simulator, episode, map_id, agent_id=f"robot-{agent + 1}",
                                settings=settings(unit.memory), perception=unit.perception,
                                seed=unit.seed * 1000 + agent * 100 + index)
            record(r, index, unit.memory, None, started)
            if shared is None:
                client.delete_map(map_id)  # a stateless task's map is thrown away with the task

        for index in range(unit.tasks):  # synchronized batches: every agent's task `index` at once
            if unit.agents == 1:
                one(0, index)
                continue
            errors: list[BaseException] = []

            def guarded(agent: int, index: int = index, errors: list = errors) -> None:
                try:
                    one(agent, index)
                except BaseException as error:  # re-raised in the unit's thread below
                    errors.append(error)
            threads = [threading.Thread(target=guarded, args=(a,)) for a in range(unit.agents)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            if errors:
                raise errors[0]
    return records


def _worker(unit: Unit, url: str, progress) -> tuple[str, list[dict]]:
    return unit.key, run_unit(unit, url, progress)


# ---------------------------------------------------------------------------------------- results

EPISODE_COLUMNS = (
    ("run_id", "INTEGER"), ("experiment", "TEXT"), ("unit", "TEXT"), ("condition", "TEXT"), ("scene", "TEXT"),
    ("seed", "INTEGER"), ("task_index", "INTEGER"), ("agent_id", "TEXT"), ("memory", "TEXT"), ("rule", "TEXT"),
    ("gamma", "REAL"), ("strategy", "TEXT"), ("perception", "TEXT"), ("agents", "INTEGER"),
    ("memory_tasks", "INTEGER"), ("goal", "TEXT"), ("success", "INTEGER"), ("steps", "INTEGER"),
    ("path_length_m", "REAL"), ("geodesic_m", "REAL"), ("spl", "REAL"), ("goal_in_memory", "INTEGER"),
    ("used_blos", "INTEGER"), ("duration_s", "REAL"),
)


def open_results(path: Path) -> sqlite3.Connection:
    db = sqlite3.connect(path)
    db.execute("CREATE TABLE IF NOT EXISTS runs (run_id INTEGER PRIMARY KEY, started TEXT, code_version TEXT, "
               "config TEXT)")
    db.execute("CREATE TABLE IF NOT EXISTS units (unit TEXT PRIMARY KEY, experiment TEXT, run_id INTEGER, "
               "episodes INTEGER, finished TEXT)")
    db.execute(f"CREATE TABLE IF NOT EXISTS episodes ({', '.join(f'{n} {t}' for n, t in EPISODE_COLUMNS)})")
    db.commit()
    return db


def code_version() -> str:
    """The package version and, in a git checkout, the commit (with `+dirty` for local changes)."""
    try:
        text = version("tcsm")
    except PackageNotFoundError:
        text = "unknown"
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        text += f" ({commit}{'+dirty' if dirty else ''})"
    except (OSError, subprocess.SubprocessError):
        pass
    return text


def load_records(db: sqlite3.Connection, experiment: str | None = None) -> list[dict]:
    db.row_factory = sqlite3.Row
    query = "SELECT * FROM episodes" + (" WHERE experiment = ?" if experiment else "") + " ORDER BY rowid"
    rows = [dict(r) for r in db.execute(query, (experiment,) if experiment else ())]
    db.row_factory = None
    return rows


# ---------------------------------------------------------------------------------------- metrics


def metrics(records: list[dict]) -> dict:
    """SR, SPL and SuccSPL (the SPL of the successful episodes: SPL / SR), as fractions."""
    n = len(records)
    if n == 0:
        return {"episodes": 0, "sr": math.nan, "spl": math.nan, "succ_spl": math.nan}
    sr = sum(r["success"] for r in records) / n
    spl = sum(r["spl"] for r in records) / n
    return {"episodes": n, "sr": sr, "spl": spl, "succ_spl": spl / sr if sr else 0.0}


def bootstrap(records: list[dict], *, resamples: int = 2000, seed: int = 0) -> dict[str, tuple[float, float]]:
    """95% percentile-bootstrap intervals of SR, SPL and SuccSPL, resampling episodes."""
    n = len(records)
    if n == 0:
        return {k: (math.nan, math.nan) for k in ("sr", "spl", "succ_spl")}
    success = np.array([r["success"] for r in records], float)
    spl = np.array([r["spl"] for r in records], float)
    picks = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
    sr_b, spl_b = success[picks].mean(axis=1), spl[picks].mean(axis=1)
    succ_b = np.divide(spl_b, sr_b, out=np.zeros_like(spl_b), where=sr_b > 0)
    return {k: (float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5)))
            for k, v in (("sr", sr_b), ("spl", spl_b), ("succ_spl", succ_b))}


def _cell(value: float, interval: tuple[float, float]) -> str:
    if math.isnan(value):
        return "-"
    return f"{100 * value:.1f} [{100 * interval[0]:.0f}, {100 * interval[1]:.0f}]"


def _table(groups: list[tuple[str, list[dict]]], first: str) -> list[str]:
    lines = [f"| {first} | episodes | SR % [95% CI] | SPL % [95% CI] | SuccSPL % [95% CI] |",
             "|---|---|---|---|---|"]
    for name, rows in groups:
        m, ci = metrics(rows), bootstrap(rows)
        lines.append(f"| {name} | {m['episodes']} | {_cell(m['sr'], ci['sr'])} | {_cell(m['spl'], ci['spl'])} | "
                     f"{_cell(m['succ_spl'], ci['succ_spl'])} |")
    return lines


def _grouped(records: list[dict], key) -> list[tuple[str, list[dict]]]:
    """Records by key, in the order the experiment defines its conditions (then any others)."""
    groups: dict[str, list[dict]] = {}
    for r in records:
        groups.setdefault(key(r), []).append(r)
    order = {name: k for k, name in enumerate(
        [*("stateless", "persistent"), *(u.condition for e in EXPERIMENTS for u in units(e, SIZES["full"]))])}
    return sorted(groups.items(), key=lambda g: (order.get(g[0], len(order)), str(g[0])))


def report(out: Path, db: sqlite3.Connection) -> Path:
    """Write report.md, episodes.csv and the plots from every record in the results database."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = load_records(db)
    with (out / "episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[n for n, _ in EPISODE_COLUMNS])
        writer.writeheader()
        writer.writerows(records)
    runs = list(db.execute("SELECT run_id, started, code_version, config FROM runs ORDER BY run_id"))
    lines = ["# tcsm eval report", ""]
    for run_id, started, code, config in runs:
        c = json.loads(config)
        lines.append(f"- run {run_id}, {started}, tcsm {code}: `{c['command']}`")
    lines += ["", "SR, SPL and SuccSPL in percent; brackets: bootstrap 95% confidence intervals over episodes. "
              "SuccSPL is the SPL of the successful episodes (SPL / SR).", ""]
    by_experiment = {e: [r for r in records if r["experiment"] == e] for e in EXPERIMENTS}

    psm = by_experiment["psm"]
    if psm:
        lines += ["## Persistent shared memory (Table 1)", ""]
        lines += _table(_grouped(psm, lambda r: r["memory"]), "memory")
        lines += ["", "Per task index along a sequence (SR % / SPL %): memory at work shows as a rise.", ""]
        indices = sorted({r["task_index"] for r in psm})
        lines.append("| memory | " + " | ".join(f"task {i + 1}" for i in indices) + " |")
        lines.append("|---|" + "---|" * len(indices))
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
        for memory, rows in _grouped(psm, lambda r: r["memory"]):
            per = [metrics([r for r in rows if r["task_index"] == i]) for i in indices]
            lines.append(f"| {memory} | " + " | ".join(f"{100 * m['sr']:.0f} / {100 * m['spl']:.0f}" for m in per) + " |")
            for ax, key in zip(axes, ("sr", "spl"), strict=True):
                ax.plot([i + 1 for i in indices], [100 * m[key] for m in per], "o-", label=memory)
        for ax, key in zip(axes, ("SR %", "SPL %"), strict=True):
            ax.set_xlabel("task index in the sequence")
            ax.set_ylabel(key)
            ax.set_ylim(-5, 105)
            ax.legend()
        fig.tight_layout()
        fig.savefig(out / "psm-by-task.png", dpi=100)
        plt.close(fig)
        lines += ["", "![SR and SPL per task index](psm-by-task.png)", ""]

    sizes = [r for r in by_experiment["memory-size"] if r["memory"] == "read-only"]
    if sizes:
        lines += ["## Memory size (Fig. 3)", "",
                  "Held-out tasks, read-only, on a map prefilled with the observations of N prior tasks.", ""]
        groups = sorted(_grouped(sizes, lambda r: r["memory_tasks"]), key=lambda g: g[0])
        lines += _table([(f"N = {n}", rows) for n, rows in groups], "prior tasks")
        fig, ax = plt.subplots(figsize=(5, 3.5))
        xs = [n for n, _ in groups]
        for key, label in (("sr", "SR"), ("spl", "SPL")):
            values = [100 * metrics(rows)[key] for _, rows in groups]
            cis = [bootstrap(rows)[key] for _, rows in groups]
            low = [v - 100 * c[0] for v, c in zip(values, cis, strict=True)]
            high = [100 * c[1] - v for v, c in zip(values, cis, strict=True)]
            ax.errorbar(xs, values, yerr=[low, high], marker="o", capsize=3, label=label)
        ax.set_xlabel("prior tasks in memory (N)")
        ax.set_ylabel("%")
        ax.set_ylim(-5, 105)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "memory-size.png", dpi=100)
        plt.close(fig)
        lines += ["", "![SR and SPL against memory size](memory-size.png)", ""]

    multi = by_experiment["multi-agent"]
    if multi:
        lines += ["## Multiple agents (Table 2)", "",
                  "Agents at once against one map, tasks in synchronized batches, memory kept across batches.", ""]
        lines += _table(_grouped(multi, lambda r: r["condition"]), "agents")
        lines.append("")

    ablation = by_experiment["ablation"]
    if ablation:
        lines += ["## Ablation (Table 3)", "", "Update rule / strategy / memory.", ""]
        lines += _table(_grouped(ablation, lambda r: r["condition"]), "rule / strategy / memory")
        lines.append("")

    gamma = by_experiment["gamma"]
    if gamma:
        lines += ["## Gamma and perception (Table 4's design)", ""]
        lines += _table(_grouped(gamma, lambda r: r["condition"]), "gamma / perception")
        lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------------------- command


def run_eval(args: argparse.Namespace) -> int:
    """Run an experiment (or all), resuming where an earlier run in the same --out stopped."""
    from tqdm import tqdm

    from tcsm.client import MapClient, TcsmError

    size = SIZES["full" if args.full else "smoke" if args.smoke else "quick"]
    if args.scenes:  # files as absolute paths: the workers and a resumed run may start elsewhere
        size = replace(size, scenes=tuple(s if s.startswith("seed:") else str(Path(s).resolve()) for s in args.scenes))
    assets = str(Path(args.assets).resolve()) if args.assets else None
    if args.seeds:
        size = replace(size, seeds=tuple(args.seeds))
    if args.tasks:
        size = replace(size, tasks=args.tasks)
    if args.max_steps:
        size = replace(size, max_steps=args.max_steps)
    if args.workers < 1:
        print("tcsm eval: --workers must be at least 1", file=sys.stderr)
        return 2
    names = EXPERIMENTS if args.experiment == "all" else (args.experiment,)
    try:
        from tcsm.agent.scenes import load_scene

        for scene in size.scenes:
            load_scene(scene, assets)
    except ValueError as error:
        print(f"tcsm eval: {error}", file=sys.stderr)
        return 2
    todo_all = [u for name in names for u in units(name, size, args.perception, assets)]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    db = open_results(out / "results.db")
    finished = {row[0] for row in db.execute("SELECT unit FROM units")}
    todo = [u for u in todo_all if u.key not in finished]
    config = {"command": "tcsm eval " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["eval"] else str(vars(args)),
              "experiments": list(names), "size": asdict(size), "workers": args.workers,
              "units": len(todo_all), "to_run": len(todo)}
    cursor = db.execute("INSERT INTO runs (started, code_version, config) VALUES (?, ?, ?)",
                        (time.strftime("%Y-%m-%d %H:%M:%S %Z"), code_version(), json.dumps(config)))
    run_id = cursor.lastrowid
    for u in todo:  # an unfinished unit starts again from nothing
        db.execute("DELETE FROM episodes WHERE unit = ?", (u.key,))
    db.commit()
    print(f"tcsm eval: {len(todo_all)} units of {', '.join(names)}, {len(finished & {u.key for u in todo_all})} "
          f"already done; results in {out}", flush=True)
    if todo:
        from tcsm.agent.run import local_server

        with local_server(out / "maps.db") as url:
            with MapClient.http(url, timeout_s=60) as client:
                existing = {m.id for m in client.list_maps()}
                for u in todo:
                    for map_id in [m for m in existing if m.startswith(u.map_prefix)]:
                        try:
                            client.delete_map(map_id)
                        except TcsmError:
                            pass
            _run_units(todo, url, db, run_id, args.workers, tqdm)
    path = report(out, db)
    print(f"report: {path}; episodes: {out / 'episodes.csv'}; database: {out / 'results.db'}")
    for line in path.read_text().splitlines():
        if line.startswith("## ") or line.startswith("| "):
            print(line)
    return 0


def _run_units(todo: list[Unit], url: str, db: sqlite3.Connection, run_id: int, workers: int, tqdm) -> None:
    context = multiprocessing.get_context("spawn")
    manager = context.Manager()
    progress = manager.Queue()
    bar = tqdm(total=sum(u.episodes for u in todo), unit="episode", desc="tcsm eval", dynamic_ncols=True)
    try:
        with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            pending = {pool.submit(_worker, u, url, progress): u for u in todo}
            while pending:
                done, _ = concurrent.futures.wait(pending, timeout=0.5)
                _drain(progress, bar)
                for future in done:
                    unit = pending.pop(future)
                    key, rows = future.result()  # a failed unit stops the run; a rerun resumes it
                    names = [n for n, _ in EPISODE_COLUMNS]
                    db.executemany(f"INSERT INTO episodes ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})",
                                   [[run_id if n == "run_id" else row.get(n) for n in names] for row in rows])
                    db.execute("INSERT OR REPLACE INTO units VALUES (?, ?, ?, ?, ?)",
                               (key, unit.experiment, run_id, len(rows), time.strftime("%Y-%m-%d %H:%M:%S")))
                    db.commit()
                    bar.set_postfix_str(f"{unit.experiment}: {unit.condition}")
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
    parser = subparsers.add_parser("eval", help="rerun the paper's experiments in the simulator",
                                   description=run_eval.__doc__)
    parser.add_argument("experiment", choices=(*EXPERIMENTS, "all"), help="the experiment, or all")
    sizes = parser.add_mutually_exclusive_group()
    sizes.add_argument("--quick", action="store_true", help="the default size (all: about 25 min on 2 cores)")
    sizes.add_argument("--full", action="store_true", help="the paper's grid, for a bigger machine")
    sizes.add_argument("--smoke", action="store_true", help="a few short episodes per experiment (CI)")
    parser.add_argument("--out", default="tcsm-eval", help="results directory (default ./tcsm-eval); rerun to resume")
    parser.add_argument("--scenes", nargs="+", default=None, metavar="SCENE",
                        help="scenes: seed:N, a scene file or a ProcTHOR house (default: the size's)")
    parser.add_argument("--assets", default=None, help="ProcTHOR's asset-database.json (for ProcTHOR houses)")
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="task seeds (default: the size's)")
    parser.add_argument("--tasks", type=int, default=None, help="tasks per sequence (default: the size's)")
    parser.add_argument("--max-steps", type=int, default=None, help="step budget per episode (default: the size's)")
    parser.add_argument("--perception", default=None, choices=("perfect", "good", "glee-like", "noisy"),
                        help="noise preset (default good; the gamma experiment sweeps its own)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.set_defaults(func=run_eval)


__all__ = ["EXPERIMENTS", "SIZES", "Size", "Unit", "bootstrap", "metrics", "report", "run_unit", "units"]

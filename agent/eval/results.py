"""The results database of `tcsm eval`, `<out>/results.db`, and its CSV export.

Three tables (the parent process is their only writer):

- `runs`: one row per invocation (its config as JSON, the code version, the start time);
- `units`: one row per finished unit (an unfinished one is rerun from scratch on resume: its
  partial records are dropped);
- `episodes`: one row per episode, the columns of `EPISODE_COLUMNS`.

`tcsm eval` resumes from an existing database, so these tables keep their columns: a column added
later is added to a database written before it when it is opened (`open_results`), its old rows
holding NULL there.
"""

from __future__ import annotations

import csv
import json
import subprocess
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from sqlite_utils import Database

# The episodes table: scene, task index, agent, memory mode, rule, gamma, strategy, perception,
# agents, memory size (prior tasks), goal, success, steps, path length, geodesic distance, SPL,
# whether the goal was in memory at the start, whether BLOS was used, wall time; then, added for the
# changing houses (dynamic): the map's free-space update, the stale goal visits, and whether the
# goal had moved (or an instance gone) just before the task; then, added for houses at HM3D's
# scale (issue 18): the floor area the episode added to the map's explored layer, the plans BLOS
# chose, and the close sightings of the goal that a second look did not confirm; then the
# remembered goals set aside from afar (issue 33).
EPISODE_COLUMNS = {
    "run_id": int,
    "experiment": str,
    "unit": str,
    "condition": str,
    "scene": str,
    "seed": int,
    "task_index": int,
    "agent_id": str,
    "memory": str,
    "rule": str,
    "gamma": float,
    "strategy": str,
    "perception": str,
    "agents": int,
    "memory_tasks": int,
    "goal": str,
    "success": int,
    "steps": int,
    "path_length_m": float,
    "geodesic_m": float,
    "spl": float,
    "goal_in_memory": int,
    "used_blos": int,
    "duration_s": float,
    "free_space": str,
    "stale_goal_visits": int,
    "goal_moved": int,
    "explored_m2": float,
    "blos_plans": int,
    "unconfirmed_sightings": int,
    "set_aside_from_afar": int,
}


def open_results(path: Path) -> Database:
    """The results database at `path`, its tables created if it is new."""
    db = Database(path)
    db["runs"].create(
        {"run_id": int, "started": str, "code_version": str, "config": str},
        pk="run_id",
        if_not_exists=True,
    )
    db["units"].create(
        {"unit": str, "experiment": str, "run_id": int, "episodes": int, "finished": str},
        pk="unit",
        if_not_exists=True,
    )
    db["episodes"].create(EPISODE_COLUMNS, if_not_exists=True)
    present = db["episodes"].columns_dict
    for name, kind in EPISODE_COLUMNS.items():  # a database from before a column was added
        if name not in present:
            db["episodes"].add_column(name, kind)
    return db


def start_run(db: Database, config: dict) -> int:
    """Record an invocation; its run id."""
    return (
        db["runs"]
        .insert(
            {
                "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
                "code_version": code_version(),
                "config": json.dumps(config),
            }
        )
        .last_pk
    )


def finished_units(db: Database) -> set[str]:
    return {row["unit"] for row in db["units"].rows}


def drop_episodes(db: Database, unit_key: str) -> None:
    """Forget a unit's records (an unfinished unit starts again from nothing)."""
    db["episodes"].delete_where("unit = ?", [unit_key])


def record_unit(
    db: Database, run_id: int, unit_key: str, experiment: str, rows: list[dict]
) -> None:
    """A finished unit's episodes, then the unit itself: a unit row means its episodes are in."""
    db["episodes"].insert_all([{**row, "run_id": run_id} for row in rows])
    db["units"].insert(
        {
            "unit": unit_key,
            "experiment": experiment,
            "run_id": run_id,
            "episodes": len(rows),
            "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
        },
        replace=True,
    )


def load_records(db: Database) -> list[dict]:
    """Every episode, in the order recorded."""
    return list(db["episodes"].rows_where(order_by="rowid"))


def load_runs(db: Database) -> list[dict]:
    return list(db["runs"].rows_where(order_by="run_id"))


def write_csv(path: Path, records: list[dict]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(EPISODE_COLUMNS))
        writer.writeheader()
        writer.writerows(records)


def code_version() -> str:
    """The package version and, in a git checkout, the commit (with `+dirty` for local changes)."""
    try:
        text = version("tcsm")
    except PackageNotFoundError:
        text = "unknown"
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        text += f" ({commit}{'+dirty' if dirty else ''})"
    except (OSError, subprocess.SubprocessError):
        pass
    return text

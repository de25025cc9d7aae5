"""`tcsm eval`: the metrics on hand-made records, and a smoke run of every experiment that
resumes."""

from __future__ import annotations

import csv
import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from tcsm.agent.eval.experiments import EXPERIMENTS, SIZES, Unit, units
from tcsm.agent.eval.stats import bootstrap, metrics
from tcsm.agent.sim.episodes import spl


def episode(success: bool, geodesic_m: float, path_m: float) -> dict:
    return {"success": int(success), "spl": spl(success, geodesic_m, path_m)}


def test_spl_sr_and_succ_spl_on_hand_made_records():
    perfect = episode(True, 4.0, 4.0)
    assert perfect["spl"] == 1.0
    assert episode(False, 4.0, 4.0)["spl"] == 0.0
    assert episode(True, 4.0, 8.0)["spl"] == 0.5
    # a path shorter than the geodesic (rounding) caps at 1
    assert episode(True, 4.0, 3.0)["spl"] == 1.0
    records = [perfect, episode(True, 4.0, 8.0), episode(False, 2.0, 9.0), episode(False, 3.0, 1.0)]
    m = metrics(records)
    assert m["episodes"] == 4 and m["sr"] == 0.5 and m["spl"] == pytest.approx(0.375)
    assert m["succ_spl"] == pytest.approx(m["spl"] / m["sr"]) == pytest.approx(0.75)
    assert metrics([episode(False, 1.0, 1.0)])["succ_spl"] == 0.0
    ci = bootstrap(records, resamples=4000)
    for key in ("sr", "spl", "succ_spl"):
        low, high = ci[key]
        assert 0.0 <= low <= m[key] <= high <= 1.0
    assert bootstrap([perfect] * 5)["sr"] == (1.0, 1.0)
    # More episodes, narrower intervals.
    wide, narrow = bootstrap(records)["sr"], bootstrap(records * 25)["sr"]
    assert narrow[1] - narrow[0] < 0.5 * (wide[1] - wide[0])


def test_every_experiment_has_its_conditions():
    size = SIZES["quick"]
    assert {u.condition for u in units("psm", size)} == {
        "stateless",
        "persistent",
        "persistent / decay",
    }
    assert {u.agents for u in units("multi-agent", size)} == {1, 2, 4}
    ablation = units("ablation", size)
    assert len({u.condition for u in ablation}) == 8 and {u.perception for u in ablation} == {
        "hm3d-like"
    }
    full = units("ablation", SIZES["full"])  # the ablation under noisy perception too
    assert len({u.condition for u in full}) == 8 * (1 + len(SIZES["full"].ablation_presets)) == 16
    assert {u.perception for u in full if u.condition.endswith(" / noisy")} == {"noisy"}
    assert {u.perception for u in full if not u.condition.endswith(" / noisy")} == {"hm3d-like"}
    # The paper's regime: large homes, 500 steps, hm3d-like perception (docs/RESULTS.md).
    for experiment in ("psm", "memory-size", "multi-agent"):
        assert all(
            u.scene.endswith(":hm3d") and u.max_steps == 500 and u.perception == "hm3d-like"
            for u in units(experiment, size)
        ), experiment
    assert len(units("psm", size)) == 3 * len(size.scenes)
    # --perception overrides
    assert {u.perception for u in units("psm", size, "noisy")} == {"noisy"}
    assert {u.perception for u in units("ablation", size, "good")} == {"good"}
    assert len({u.condition for u in units("gamma", size)}) == len(size.gammas) * len(size.presets)
    dynamic = units("dynamic", size)
    assert {u.condition for u in dynamic} == {"stateless", "persistent / off", "persistent / decay"}
    assert {(u.memory, u.free_space) for u in dynamic} == {
        ("stateless", "off"),
        ("persistent", "off"),
        ("persistent", "decay"),
    }
    assert all(u.changes == size.changes and u.tasks == size.dynamic_tasks for u in dynamic)
    assert {u.scene for u in dynamic} == set(size.dynamic_scenes) == {"seed:3", "seed:1"}
    assert SIZES["full"].memory_sizes == (0, 1, 5, 10, 20, 40)
    keys = [u.key for e in EXPERIMENTS for u in units(e, size)]
    assert len(keys) == len(set(keys))
    # Rows that are the same run stand for each other and run once: in the first house psm's
    # stateless and persistent rows are the ablation's weighted / BLOS ones and multi-agent's
    # stateless and 1-agent rows; gamma 0.2 is the ablation's weighted / BLOS / persistent.
    same: dict[str, set[str]] = {}
    for e in EXPERIMENTS:
        for u in units(e, size):
            same.setdefault(u.run_key, set()).add(
                f"{u.experiment}: {u.condition}" + (f" in {u.scene}" if e == "psm" else "")
            )
    shared = sorted(sorted(g) for g in same.values() if len(g) > 1)
    assert shared == [
        [
            "ablation: weighted / BLOS / persistent",
            "gamma: gamma 0.2 / hm3d-like",
            "multi-agent: 1 agent",
            "psm: persistent in seed:0:hm3d",
        ],
        [
            "ablation: weighted / BLOS / stateless",
            "multi-agent: stateless",
            "psm: stateless in seed:0:hm3d",
        ],
    ]
    assert len(same) == len(keys) - 5
    with pytest.raises(ValueError, match="unknown experiment"):
        units("vibes", size)


def tcsm_eval(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tcsm.schemas.cli", "eval", *args],
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
def test_a_smoke_run_of_every_experiment_records_reports_and_resumes(tmp_path):
    out = tmp_path / "eval"
    done = tcsm_eval("all", "--smoke", "--out", str(out), "--workers", "2")
    assert done.returncode == 0, done.stderr[-3000:]
    db = sqlite3.connect(out / "results.db")
    per_experiment = dict(
        db.execute("SELECT experiment, COUNT(*) FROM episodes GROUP BY experiment")
    )
    expected = {e: sum(u.episodes for u in units(e, SIZES["smoke"])) for e in EXPERIMENTS}
    assert per_experiment == expected
    ((run_id, code, config),) = db.execute("SELECT run_id, code_version, config FROM runs")
    assert (
        code.startswith("0.")
        and '"command": "tcsm eval all --smoke' in config
        and '"max_steps": 25' in config
    )
    rows = db.execute(
        "SELECT memory, agents, rule, strategy, steps, geodesic_m, spl, success, goal_in_memory, "
        "experiment FROM episodes"
    ).fetchall()
    assert all(
        0 < steps <= 25 and geodesic > 0 and 0 <= s <= 1 and (s > 0) <= success
        for _, _, _, _, steps, geodesic, s, success, _, _ in rows
    )
    assert {r[0] for r in rows} == {"stateless", "persistent", "prefill", "read-only"}
    assert {r[2] for r in rows} == {"weighted", "replace"} and {r[3] for r in rows} == {
        "base",
        "BLOS",
    }
    # A stateless agent never starts with its goal in memory, but in a BLOS scenario, whose map
    # starts with an earlier robot's report of the goal, it always does.
    assert not any(r[8] for r in rows if r[0] == "stateless" and r[9] != "blos")
    assert all(r[8] for r in rows if r[9] == "blos")
    report = (out / "report.md").read_text()
    for heading in (
        "Persistent shared memory",
        "Memory size",
        "Multiple agents",
        "Ablation",
        "Gamma",
        "Changing houses",
        "BLOS scenarios",
    ):
        assert f"## {heading}" in report
    # The changing houses: the maps' free-space update as the server reported it, visits counted,
    # the second task of each sequence asking again for a goal that moved.
    dynamic = db.execute(
        "SELECT condition, free_space, stale_goal_visits, goal_moved, task_index FROM episodes "
        "WHERE experiment = 'dynamic'"
    ).fetchall()
    assert {r[0] for r in dynamic} == {"stateless", "persistent / off", "persistent / decay"}
    assert all(r[1] in ("off", "decay") and r[2] >= 0 for r in dynamic)
    assert all(r[1] == "off" for r in dynamic if r[0] != "persistent / decay")
    assert {r[3] for r in dynamic if r[4] == 1} == {1} and {r[3] for r in dynamic if r[4] == 0} == {
        0
    }
    assert "| persistent / off | off |" in report
    # Every map was made with its condition's free space, and the rows say which.
    assert dict(
        db.execute("SELECT condition, free_space FROM episodes WHERE experiment = 'psm'")
    ) == {"stateless": "off", "persistent": "off", "persistent / decay": "decay"}
    assert {r[1] for r in dynamic if r[0] == "persistent / decay"} == {"decay"}
    assert "| persistent / decay |" in report
    assert "| persistent |" in report and "| N = 1 |" in report and "| 2 agents |" in report
    # What the agent did: the floor each posting episode added to its map, BLOS plans, unconfirmed
    # sightings; the read-only episodes explore nothing.
    behaviour = db.execute(
        "SELECT memory, explored_m2, blos_plans, unconfirmed_sightings, used_blos FROM episodes"
    ).fetchall()
    assert all(
        n is not None and n >= 0 for (n,) in db.execute("SELECT set_aside_from_afar FROM episodes")
    )
    assert "goals set aside from afar per episode |" in report
    assert all(e is None for m, e, _, _, _ in behaviour if m == "read-only")
    assert all(e is not None and e >= 0 for m, e, _, _, _ in behaviour if m != "read-only")
    assert any(e > 1.0 for m, e, _, _, _ in behaviour if m == "stateless")
    assert all(b >= 0 and u >= 0 and (b > 0) == bool(used) for _, _, b, u, used in behaviour)
    assert (
        "steps per m² explored" in report
        and "| memory | task pairs | SR gain | SPL gain |" in report
    )
    assert re.search(r"\| persistent \| 1 \| [+-]\d+\.\d \[[+-]\d+, [+-]\d+\] \|", report), report
    assert "BLOS fired in" in report and "| weighted / persistent / good |" in report
    for plot in ("psm-by-task.png", "memory-size.png"):
        assert (out / plot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with (out / "episodes.csv").open() as f:
        assert len(list(csv.DictReader(f))) == sum(expected.values())
    assert "report:" in done.stdout and "SR %" in done.stdout
    # Not a terminal: progress as plain lines, the last at the whole.
    assert re.search(r"tcsm eval: (\d+)/\1 episodes \(100%\)", done.stderr), done.stderr[-2000:]
    # A run that stands for several units ran once: their rows are the same episodes.
    smoke_units = [u for e in EXPERIMENTS for u in units(e, SIZES["smoke"])]
    runs: dict[str, list] = {}
    for u in smoke_units:
        runs.setdefault(u.run_key, []).append(u)
    assert f"{len(runs)} to run" in done.stdout and len(runs) < len(smoke_units)
    for group in (g for g in runs.values() if len(g) > 1):
        seen = [
            db.execute(
                "SELECT task_index, goal, steps, spl, experiment, condition FROM episodes WHERE "
                "unit = ? ORDER BY task_index, agent_id",
                (u.key,),
            ).fetchall()
            for u in group
        ]
        assert all([r[:4] for r in rows] == [r[:4] for r in seen[0]] for rows in seen)
        assert [{(r[4], r[5]) for r in rows} for rows in seen] == [
            {(u.experiment, u.condition)} for u in group
        ]

    # Resume: a unit left unfinished (its row gone, a partial record left) runs again; the rest do
    # not.
    (unit,) = db.execute(
        "SELECT unit FROM units WHERE unit LIKE 'multi-agent|2 agents|%'"
    ).fetchone()
    db.execute("DELETE FROM units WHERE unit = ?", (unit,))
    db.execute("DELETE FROM episodes WHERE unit = ? AND agent_id = 'robot-1'", (unit,))
    db.commit()
    again = tcsm_eval("all", "--smoke", "--out", str(out), "--workers", "1")
    assert again.returncode == 0, again.stderr[-3000:]
    assert (
        f"{len([u for e in EXPERIMENTS for u in units(e, SIZES['smoke'])]) - 1} already done"
        in again.stdout
    )
    assert (
        dict(db.execute("SELECT experiment, COUNT(*) FROM episodes GROUP BY experiment"))
        == expected
    )
    assert db.execute(
        "SELECT DISTINCT run_id FROM episodes WHERE unit = ?", (unit,)
    ).fetchall() == [(run_id + 1,)]
    assert db.execute(
        "SELECT COUNT(*) FROM episodes WHERE unit != ? AND run_id != ?", (unit, run_id)
    ).fetchone() == (0,)
    assert db.execute("SELECT COUNT(*) FROM runs").fetchone() == (2,)


def test_a_results_database_from_before_the_dynamic_columns_gains_them_on_open(tmp_path):
    from tcsm.agent.eval.results import EPISODE_COLUMNS, load_records, open_results

    old_columns = {
        k: v
        for k, v in EPISODE_COLUMNS.items()
        if k not in ("free_space", "stale_goal_visits", "goal_moved")
    }
    path = tmp_path / "results.db"
    old = sqlite3.connect(path)
    old.execute(f"CREATE TABLE episodes ({', '.join(old_columns)})")
    old.execute("INSERT INTO episodes (experiment, success, spl) VALUES ('psm', 1, 0.5)")
    old.commit()
    old.close()
    db = open_results(path)
    assert set(db["episodes"].columns_dict) == set(EPISODE_COLUMNS)
    (row,) = load_records(db)
    assert row["experiment"] == "psm" and row["success"] == 1 and row["stale_goal_visits"] is None
    open_results(path)  # opening again changes nothing
    assert set(db["episodes"].columns_dict) == set(EPISODE_COLUMNS)


def test_the_units_of_the_earlier_experiments_keep_their_keys():
    # A rerun in an --out written before `dynamic` existed resumes its finished units.
    # (the quick size of then: its psm stateless unit in apartment 3).
    unit = Unit(
        "psm",
        "stateless",
        "seed:3",
        0,
        memory="stateless",
        tasks=4,
        max_steps=300,
        perception="good",
    )
    assert unit.key == "psm|stateless|seed:3|0|55baa900"


def test_bad_arguments_are_refused_with_the_reason(tmp_path):
    bad = tcsm_eval("psm", "--smoke", "--out", str(tmp_path), "--scenes", "seed:notanumber")
    assert bad.returncode == 2 and "seed" in bad.stderr
    bad = tcsm_eval("psm", "--quick", "--full")
    assert bad.returncode == 2 and "not allowed with" in bad.stderr
    bad = tcsm_eval("vibes")
    assert bad.returncode == 2 and "invalid choice" in bad.stderr
    bad = tcsm_eval("psm", "--smoke", "--out", str(tmp_path), "--conditions", "stateles")
    assert (
        bad.returncode == 2
        and "no row 'stateles' in psm; its rows: stateless, persistent" in bad.stderr
    )
    assert not (tmp_path / "results.db").exists()


@pytest.mark.slow
def test_a_procthor_house_is_a_scene_too(tmp_path):
    data = Path(__file__).parent / "data" / "procthor"
    out = tmp_path / "eval"
    done = tcsm_eval(
        "psm",
        "--smoke",
        "--out",
        str(out),
        "--scenes",
        str(data / "houses" / "procthor_train_1.json"),
        "--assets",
        str(data / "asset-database.json"),
        "--tasks",
        "1",
        "--max-steps",
        "15",
    )
    assert done.returncode == 0, done.stderr[-3000:]
    db = sqlite3.connect(out / "results.db")
    rows = db.execute("SELECT scene, memory, steps FROM episodes").fetchall()
    assert sorted(r[1] for r in rows) == ["persistent", "persistent", "stateless"]
    assert all(r[0].endswith("procthor_train_1.json") and 0 < r[2] <= 15 for r in rows)
    missing = tcsm_eval(
        "psm",
        "--smoke",
        "--out",
        str(tmp_path / "other"),
        "--scenes",
        str(data / "houses" / "procthor_train_1.json"),
    )
    assert missing.returncode == 2 and "--assets" in missing.stderr

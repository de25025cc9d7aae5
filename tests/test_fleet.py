"""A fleet's load with faults (issue 15): agents over REST and zenoh at once, a dashboard's event
stream, heavy queries and replicas, while the real `tcsm serve` is SIGKILLed and restarted on the
same database and ports; `tcsm.bench.fleet` is the driver, `tcsm bench --fleet` its full size."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest
from server_process import ServerProcess

from tcsm.bench.fleet import (
    MAP_ID,
    NAMES,
    check_log,
    check_served,
    format_fleet,
    observation,
    run_fleet,
)
from tcsm.client import MapClient


@pytest.mark.slow
def test_a_fleet_under_repeated_sigkills_loses_no_acknowledged_observation(tmp_path):
    row = run_fleet(
        tmp_path,
        agents=16,
        kills=3,
        kill_every_s=2.0,
        query_every_s=1.0,
        replicas=2,
        settle_s=1.5,
        request_timeout_s=10.0,
    )
    print(format_fleet(row))  # shown when an assertion fails
    assert row["violations"] == [] and row["unexpected"] == [] and row["acknowledged_lost"] == 0
    # Every kill landed under load, and both transports were acknowledged again after each restart.
    assert len(row["restarts"]) == 3
    before = [r["acknowledged_before"] for r in row["restarts"]]
    assert 0 < before[0] < before[1] < before[2] < row["acknowledged"]
    assert all({"down_s agent rest", "down_s agent zenoh"} <= set(r) for r in row["restarts"])
    agents = {who: counts for who, counts in row["outcomes"].items() if who.startswith("agent")}
    assert set(agents) == {"agent rest", "agent zenoh"}
    # the kills were felt
    assert all(counts["ok"] > 0 and counts["no reply"] > 0 for counts in agents.values())
    assert set().union(*row["outcomes"].values()) <= {"ok", "no reply", "503", "disconnected"}
    # The map is exactly what was acknowledged, and everyone following it caught up.
    assert row["final_seq"] == row["acknowledged"]
    assert row["voxels"] == 8 * row["acknowledged"]
    assert row["replicas_converged"] == 2
    assert row["dashboard"]["connects"] >= 2 and row["dashboard"]["events"] > 0
    assert row["dashboard"]["seq"] <= row["final_seq"]
    queries = [
        counts.get("ok", 0) for who, counts in row["outcomes"].items() if who.startswith("query")
    ]
    assert len(queries) == 6 and sum(queries) > 0


def test_the_fleets_checks_catch_a_lost_a_renumbered_and_a_doubled_observation(tmp_path):
    db = tmp_path / "fleet.db"
    server = ServerProcess(db)
    try:
        with MapClient.http(server.url) as client:
            client.create_map(MAP_ID, voxel_size_m=0.1)
            class_id = client.register_labels(MAP_ID, NAMES)["wall"]
            acked = {}
            for agent_seq in range(3):
                ack = client.post_observation(MAP_ID, observation(1, agent_seq, class_id))
                acked[("agent-01", agent_seq)] = ack.seq
            assert check_served(client, acked) == ([], 0)
            never_posted = {**acked, ("agent-01", 3): 4}
            problems, lost = check_served(client, never_posted)
            assert lost == 1 and "not in the served map" in problems[0]
            renumbered = {**acked, ("agent-01", 2): 2}
            problems, lost = check_served(client, renumbered)
            assert lost == 1 and "another last_seq" in problems[0]
            # Observation 0's voxels again under another agent_seq: two hits, as a retry applied
            # twice would make.
            client.post_observation(
                MAP_ID, dataclasses.replace(observation(1, 0, class_id), agent_seq=99)
            )
            problems, lost = check_served(client, acked)
            assert lost == 1 and any("hits != 1" in p for p in problems)
    finally:
        server.stop()
    assert check_log(db, acked, exact=False) == ([], 0)
    problems, lost = check_log(db, never_posted, exact=False)
    assert lost == 1 and "missing from the log" in problems[0]
    problems, lost = check_log(db, acked, exact=True)  # the log holds one more than `acked`
    assert lost == 0 and "4 observations but 3 were acknowledged" in problems[0]


@pytest.mark.slow
def test_bench_fleet_cli_writes_its_figures_and_exits_0_without_violations(tmp_path):
    out = tmp_path / "fleet.json"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "bench",
            "--fleet",
            "--fleet-agents",
            "2",
            "--fleet-kills",
            "0",
            "--fleet-kill-every-s",
            "1",
            "--store-dir",
            str(tmp_path),
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(out.read_text())
    row = report["fleet"]
    assert report["machine"]["cores"] > 0 and "--fleet" in report["command"]
    assert (
        row["agents"] == 2
        and row["kills"] == 0
        and row["restarts"] == []
        and row["violations"] == []
    )
    assert row["acknowledged"] == row["final_seq"] > 0 and row["replicas_converged"] == 2
    assert "violations: none" in result.stdout and "acknowledged-then-lost: 0" in result.stdout
    assert (tmp_path / "fleet-bench.db").exists()


def test_bench_fleet_cli_refuses_a_kill_interval_out_of_range(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "tcsm.schemas.cli", "bench", "--fleet", "--fleet-kill-every-s", "0"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 2 and "must be in [0.1, 3600] seconds, got 0.0" in result.stderr

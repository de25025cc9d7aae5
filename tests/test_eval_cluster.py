"""`tcsm eval --cluster`: the units as tasks of a Ray cluster that this test starts on loopback."""

from __future__ import annotations

import os
import shutil
import socket
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from tcsm.agent.eval.experiments import SIZES, units

RAY = shutil.which("ray", path=str(Path(sys.executable).parent))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tcsm_eval(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tcsm.schemas.cli", "eval", *args],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )


@pytest.fixture
def ray_cluster():
    """A one-node Ray cluster on 127.0.0.1 (no dashboard, a small object store) with Ray's token
    authentication on, as Ray starts by default: (its head's address, the environment that holds
    the token)."""
    assert RAY, "the ray command of the cluster extra is missing"
    port = free_port()
    # Ray's sockets live under its temp dir, whose path must stay short (AF_UNIX's 107 bytes).
    temp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")
    made = subprocess.run(
        [RAY, "get-auth-token", "--generate"],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "HOME": temp},
    )
    assert made.returncode == 0, made.stderr[-2000:]
    env = {**os.environ, "RAY_AUTH_TOKEN_PATH": os.path.join(temp, ".ray", "auth_token")}
    start = [
        RAY,
        "start",
        "--head",
        f"--port={port}",
        "--node-ip-address=127.0.0.1",
        "--num-cpus=2",
        "--include-dashboard=false",
        "--disable-usage-stats",
        "--object-store-memory=100000000",
        f"--temp-dir={temp}",
    ]
    started = subprocess.run(start, capture_output=True, text=True, timeout=180, env=env)
    assert started.returncode == 0, started.stdout[-2000:] + started.stderr[-2000:]
    try:
        yield f"127.0.0.1:{port}", env
    finally:
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=120, env=env)
        shutil.rmtree(temp, ignore_errors=True)


def episodes(out: Path) -> list[tuple]:
    db = sqlite3.connect(out / "results.db")
    try:
        return db.execute(
            "SELECT unit, task_index, goal, success, steps, path_length_m FROM episodes "
            "ORDER BY unit, task_index"
        ).fetchall()
    finally:
        db.close()


@pytest.mark.slow
def test_a_cluster_run_records_what_a_local_run_does_and_resumes(tmp_path, ray_cluster):
    address, env = ray_cluster
    rows = ("--conditions", "stateless", "persistent")
    on_cluster = tcsm_eval(
        "psm", "--smoke", "--out", str(tmp_path / "cluster"), "--cluster", address, *rows, env=env
    )
    assert on_cluster.returncode == 0, on_cluster.stderr[-3000:]
    local = tcsm_eval("psm", "--smoke", "--out", str(tmp_path / "local"), "--workers", "1", *rows)
    assert local.returncode == 0, local.stderr[-3000:]
    expected = [u for u in units("psm", SIZES["smoke"]) if u.condition in rows]
    recorded = episodes(tmp_path / "cluster")
    assert len(recorded) == sum(u.episodes for u in expected) > 0
    assert {r[0] for r in recorded} == {u.key for u in expected}
    # Each unit ran against a server of its own on a node: episode for episode what a local run
    # does.
    assert recorded == episodes(tmp_path / "local")
    assert "report:" in on_cluster.stdout and (tmp_path / "cluster" / "report.md").exists()
    # Resumable as a local run: a finished unit is not run again; a dropped one is.
    db = sqlite3.connect(tmp_path / "cluster" / "results.db")
    db.execute("DELETE FROM units WHERE unit LIKE 'psm|persistent|%'")
    db.commit()
    db.close()
    again = tcsm_eval(
        "psm", "--smoke", "--out", str(tmp_path / "cluster"), "--cluster", address, *rows, env=env
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert "1 already done, 1 to run" in again.stdout
    assert episodes(tmp_path / "cluster") == recorded
    # Without the cluster's token the driver is refused, and says how to get in.
    outside = {k: v for k, v in env.items() if k != "RAY_AUTH_TOKEN_PATH"} | {"HOME": str(tmp_path)}
    refused = tcsm_eval(
        "psm",
        "--smoke",
        "--out",
        str(tmp_path / "outside"),
        "--cluster",
        address,
        *rows,
        env=outside,
    )
    assert refused.returncode == 1 and "cannot join the Ray cluster" in refused.stderr, (
        refused.stderr[-3000:]
    )

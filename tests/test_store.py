"""The store: a real SQLite file, real child processes killed with SIGKILL, real restarts."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import store_child
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tcsm.schemas.frame import ObservationError
from tcsm.schemas.voxels import VoxelObservation
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings
from tcsm.server.reduction import reduce_frame
from tcsm.server.store import DatabaseInUse, MapExists, Store, StoreError, schema

CHILD = Path(__file__).with_name("store_child.py")


@pytest.fixture
def db_path(tmp_path) -> Path:
    return tmp_path / "tcsm.db"


@pytest.fixture
def fresh_store(db_path):
    store = Store(db_path)
    store_child.create_map(store, "home")
    yield store
    store.close()


def state_arrays(semantic_map: SemanticMap) -> dict:
    state = semantic_map.voxel_state()
    return {
        name: getattr(state, name)
        for name in ("index", "hits", "last_seq", "classes", "confidences")
    }


def assert_same_state(a: dict, b: dict) -> None:
    for name in a:
        assert np.array_equal(a[name], b[name]), name


def test_checkpoint_then_a_fresh_process_loads_identical_voxels(fresh_store, db_path, tmp_path):
    for i in range(30):
        fresh_store.ingest("home", store_child.stream_frame(i))
    fresh_store.checkpoint()
    for i in range(30, 40):  # a log tail after the checkpoint, replayed at start-up
        fresh_store.ingest("home", store_child.stream_frame(i))
    expected = fresh_store.read("home", state_arrays)
    # The files as a crash would leave them (the tail in the log only), copied while the store is
    # idle: a second store may not open the file itself while this one holds it.
    crashed = tmp_path / "crashed"
    crashed.mkdir()
    for suffix in ("", "-wal"):
        shutil.copy(f"{db_path}{suffix}", crashed / f"tcsm.db{suffix}")
    fresh_store.close()
    code = (
        "import sys, numpy as np; from tcsm.server.store import Store; s = Store(sys.argv[1]); "
        "st = s.read('home', lambda m: m.voxel_state()); "
        "np.savez(sys.argv[2], seq=s.read('home', lambda m: m.seq), "
        "checkpoint_seq=s.checkpoint_seq('home'), **{k: getattr(st, k) for k in "
        "('index', 'hits', 'last_seq', 'classes', 'confidences')}); s.close()"
    )
    # a replayed tail; closed cleanly
    for path, checkpoint_seq in ((crashed / "tcsm.db", 30), (db_path, 40)):
        dump = tmp_path / "loaded.npz"
        subprocess.run([sys.executable, "-c", code, str(path), str(dump)], check=True, timeout=120)
        loaded = dict(np.load(dump))
        assert (int(loaded.pop("seq")), int(loaded.pop("checkpoint_seq"))) == (40, checkpoint_seq)
        assert_same_state(expected, loaded)
    assert_same_state(expected, state_arrays(store_child.reference_map(40)))


def test_a_retry_returns_the_original_seq_and_changes_nothing(fresh_store, db_path):
    first = fresh_store.ingest("home", store_child.stream_frame(0))
    fresh_store.ingest("home", store_child.stream_frame(1))
    before = fresh_store.read("home", state_arrays)
    retry = fresh_store.ingest("home", store_child.stream_frame(0))
    assert (retry.seq, retry.duplicate, first.seq, first.duplicate) == (1, True, 1, False)
    assert_same_state(before, fresh_store.read("home", state_arrays))
    fresh_store.checkpoint()  # the payload is trimmed, the retry record stays
    assert fresh_store.ingest("home", store_child.stream_frame(1)).seq == 2
    fresh_store.close()
    reopened = Store(db_path)
    try:
        again = reopened.ingest("home", store_child.stream_frame(0))
        assert (again.seq, again.duplicate) == (1, True)
        assert reopened.read("home", lambda m: m.seq) == 2
    finally:
        reopened.close()


def test_observations_waiting_together_share_one_transaction(fresh_store):
    frames = [store_child.stream_frame(i) for i in range(30)]
    started, gate = threading.Event(), threading.Event()

    def hold():
        started.set()
        gate.wait(10)

    blocker = threading.Thread(target=fresh_store._writer.call, args=(hold,))
    blocker.start()  # holds the writer while 30 observations queue up behind it
    assert started.wait(10)
    commits_before = fresh_store.commits
    futures = [fresh_store.submit("home", f) for f in frames]
    gate.set()
    blocker.join()
    acks = [f.result(timeout=60) for f in futures]
    assert [a.seq for a in acks] == list(range(1, 31))
    assert fresh_store.commits - commits_before == 1


def test_bad_observations_fail_alone(fresh_store):
    good = store_child.stream_frame(0)
    far = store_child.stream_frame(1)
    far.T_W_S[0, 3] = 1e6  # outside the map's range
    with pytest.raises(KeyError, match="no map 'nowhere'"):
        fresh_store.ingest("nowhere", good)
    with pytest.raises(ValueError, match="range"):
        fresh_store.ingest("home", far)
    assert fresh_store.ingest("home", good).seq == 1


def test_a_database_from_a_newer_tcsm_is_refused(db_path):
    Store(db_path).close()
    with sqlite3.connect(db_path) as connection:
        connection.execute(
            "INSERT INTO _sqlite_migrations (migration_set, name, applied_at) "
            "VALUES ('tcsm', 'm999_from_the_future', '2030-01-01')"
        )
    with pytest.raises(StoreError, match="newer tcsm.*m999_from_the_future"):
        Store(db_path)
    # tcsm serve says so in one line, and exits with status 1: no traceback.
    served = subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "serve",
            "--db",
            str(db_path),
            "--no-zenoh",
            "--port",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert served.returncode == 1, served.stderr
    assert served.stderr.startswith("tcsm serve: ") and "newer tcsm" in served.stderr
    assert "Traceback" not in served.stderr and len(served.stderr.strip().splitlines()) == 1


def test_maps_are_created_listed_and_deleted(db_path):
    with Store(db_path) as store:
        store.create_map("b", MapSettings(voxel_size_m=0.1))
        store.create_map("a")
        with pytest.raises(MapExists, match="map 'a' exists already"):
            store.create_map("a")
        store.register_labels("b", store_child.NAMES)
        store.ingest("b", store_child.stream_frame(0))
        store.delete_map("b")
        assert store.map_ids() == ["a"]
    with Store(db_path) as store:
        assert store.map_ids() == ["a"]
        assert store.read("a", lambda m: m.settings) == MapSettings()


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "free_space"), [(1, "off"), (2, "decay")])
def test_kill_9_at_random_moments_keeps_every_acknowledged_observation(db_path, seed, free_space):
    # 2 x 11 = 22 SIGKILLs, each after a random number of new acks and a random delay, so some
    # land inside a commit and some inside a checkpoint (every 17 observations). With free space
    # `decay` the stream removes voxels too (about 8800 of 400 frames): checkpoints delete and
    # the log's replay removes them again.
    rng = random.Random(seed)
    acked: dict[int, int] = {}
    kills = 0
    for _ in range(11):
        acks, killed = store_child.run_child(
            db_path, 400, kill_after_acks=rng.randint(1, 20), rng=rng, free_space=free_space
        )
        kills += killed
        for i, seq in acks:
            assert acked.setdefault(i, seq) == seq, "an observation changed seq across a restart"
    assert kills == 11
    assert store_child.check_store_after_crashes(db_path, acked) >= max(acked) + 1
    acks, killed = store_child.run_child(
        db_path, 400, kill_after_acks=None, rng=rng, free_space=free_space
    )  # finishes cleanly
    for i, seq in acks:
        assert acked.setdefault(i, seq) == seq
    assert not killed and store_child.check_store_after_crashes(db_path, acked) == 400


def test_the_soak_script_reports_an_intact_store(tmp_path):
    script = Path(__file__).resolve().parent.parent / "scripts" / "soak_store.py"
    result = subprocess.run(
        [sys.executable, str(script), "--kills", "3", "--db", str(tmp_path / "soak.db")],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["kills"] == 3 and report["integrity"] == "ok" and report["acknowledged"] > 0


def test_an_agents_pose_comes_from_its_frames_and_survives_a_restart(fresh_store, db_path):
    frames = [store_child.stream_frame(i) for i in range(3)]
    for frame in frames:
        fresh_store.ingest("home", frame)
    (agent,) = fresh_store.agents("home")
    assert agent.agent_id == "robot-1" and agent.observations == 3
    assert np.allclose(agent.T_W_S, frames[-1].T_W_S) and agent.pose_stamp_s == frames[-1].stamp_s
    assert np.allclose(list(agent.trail_W), [f.T_W_S[:3, 3] for f in frames])
    # a restart: the pose was logged with the observation (no checkpoint needed)
    fresh_store.close()
    with sqlite3.connect(db_path) as connection:
        (pose,) = connection.execute(
            "SELECT pose FROM agents WHERE agent_id = 'robot-1'"
        ).fetchone()
    assert np.allclose(json.loads(pose), frames[-1].T_W_S)
    with Store(db_path) as reopened:
        (again,) = reopened.agents("home")
        assert (
            np.allclose(again.T_W_S, frames[-1].T_W_S) and again.pose_stamp_s == frames[-1].stamp_s
        )
        # and its trail, which the dashboard and Foxglove draw: written with the poses as the store
        # closed
        assert np.allclose(list(again.trail_W), [f.T_W_S[:3, 3] for f in frames])


def test_a_voxel_observation_without_a_pose_keeps_the_agents_last_one(fresh_store):
    frame = store_child.stream_frame(0)
    fresh_store.ingest("home", frame)
    reduced = reduce_frame(store_child.stream_frame(1), store_child.SETTINGS)
    fresh_store.ingest("home", dataclasses.replace(reduced, T_W_S=None))
    (agent,) = fresh_store.agents("home")
    assert agent.observations == 2 and np.allclose(agent.T_W_S, frame.T_W_S)


def test_a_failure_to_apply_after_the_commit_is_reported_and_the_map_reloaded(
    fresh_store, monkeypatch
):
    # Validation before the commit leaves nothing that can fail to apply but the machine itself
    # (memory): inject that failure into one integrate call of the map in memory.
    fresh_store.ingest("home", store_child.stream_frame(0))
    semantic_map = fresh_store._maps["home"].map

    def out_of_memory(*args, **kwargs):
        raise MemoryError("injected")

    monkeypatch.setattr(semantic_map, "integrate", out_of_memory)
    with pytest.raises(
        StoreError, match=r"seq 2 of map 'home' was logged but applying it failed.*reloaded"
    ):
        fresh_store.ingest("home", store_child.stream_frame(1))
    # The map in memory is the database's again: it holds the logged observation, so the retry's
    # "duplicate" is true, and the map goes on taking observations.
    retry = fresh_store.ingest("home", store_child.stream_frame(1))
    assert (retry.seq, retry.duplicate) == (2, True)
    assert fresh_store.ingest("home", store_child.stream_frame(2)).seq == 3
    assert_same_state(
        fresh_store.read("home", state_arrays), state_arrays(store_child.reference_map(3))
    )


def test_a_map_whose_reload_fails_refuses_requests_until_restarted(
    fresh_store, db_path, monkeypatch
):
    fresh_store.ingest("home", store_child.stream_frame(0))
    monkeypatch.setattr(fresh_store._maps["home"].map, "integrate", lambda *a, **k: 1 / 0)
    # the database cannot be read either
    monkeypatch.setattr(schema, "read_map", lambda *a, **k: 1 / 0)
    with pytest.raises(StoreError, match="reloading it from the database failed too"):
        fresh_store.ingest("home", store_child.stream_frame(1))
    with pytest.raises(StoreError, match="map 'home' is unavailable"):
        fresh_store.read("home", lambda m: m.seq)
    with pytest.raises(StoreError, match="map 'home' is unavailable"):
        fresh_store.ingest("home", store_child.stream_frame(2))
    monkeypatch.undo()
    fresh_store.close()
    with Store(db_path) as restarted:  # the log held the observation that failed to apply
        assert restarted.read("home", lambda m: m.seq) == 2


# ---------------------------------------------------------------------- one store per database
def holder_of(db_path: Path) -> dict:
    return json.loads(Path(f"{db_path}.lock").read_text())


def test_a_second_store_on_a_claimed_file_is_refused_naming_the_holder_and_changes_nothing(
    fresh_store, db_path
):
    for i in range(5):
        fresh_store.ingest("home", store_child.stream_frame(i))
    before = fresh_store.read("home", state_arrays)
    files_before = {p.name: p.read_bytes() for p in db_path.parent.iterdir()}
    with pytest.raises(DatabaseInUse) as refused:
        Store(db_path)
    holder = holder_of(db_path)
    assert holder["pid"] == os.getpid()
    assert str(refused.value).startswith(
        f"{db_path} is in use by pid {os.getpid()} on host {holder['host']} "
        f"since {holder['since']}; stop that server first"
    )
    assert {p.name: p.read_bytes() for p in db_path.parent.iterdir()} == files_before
    # The holder goes on as if nothing happened: it ingests, checkpoints and closes.
    assert fresh_store.ingest("home", store_child.stream_frame(5)).seq == 6
    fresh_store.checkpoint()
    assert_same_state(before, state_arrays(store_child.reference_map(5)))
    fresh_store.close()
    assert Path(f"{db_path}.lock").read_text() == ""  # a clean close leaves no claim
    with Store(db_path) as reopened:
        assert reopened.read("home", lambda m: m.seq) == 6
        assert holder_of(db_path)["pid"] == os.getpid()


def test_the_claim_of_a_killed_process_is_taken_over_and_reported(db_path, caplog):
    child = subprocess.Popen(
        [sys.executable, str(CHILD), str(db_path), "1000000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout.readline().strip() == "ready", child.stderr.read()
        acked = [child.stdout.readline().split() for _ in range(5)]
        with pytest.raises(DatabaseInUse, match=f"in use by pid {child.pid} "):
            Store(db_path)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    with caplog.at_level("WARNING", logger="tcsm.store"), Store(db_path) as store:
        assert store.read(store_child.MAP_ID, lambda m: m.seq) >= int(acked[-1][2])
        assert holder_of(db_path)["pid"] == os.getpid()
    assert any(
        f"took over the stale claim of pid {child.pid} " in r.getMessage() for r in caplog.records
    )


def test_an_empty_file_is_not_taken_for_an_empty_database(db_path):
    db_path.touch()
    with pytest.raises(
        StoreError,
        match=r"tcsm.db is an empty file, not a tcsm database \(perhaps it was "
        r"truncated\); restore it from a backup, or delete it",
    ):
        Store(db_path)
    assert db_path.stat().st_size == 0 and not Path(f"{db_path}-wal").exists()
    assert Path(f"{db_path}.lock").read_text() == ""  # refused, and the claim given back
    db_path.unlink()
    with Store(db_path) as store:
        assert store.map_ids() == []


def test_a_symlink_to_a_claimed_database_leads_to_the_same_claim(fresh_store, db_path, tmp_path):
    link = tmp_path / "elsewhere.db"
    link.symlink_to(db_path)
    with pytest.raises(DatabaseInUse, match=f"elsewhere.db is in use by pid {os.getpid()} "):
        Store(link)
    assert fresh_store.ingest("home", store_child.stream_frame(0)).seq == 1


AGENT_SEQS = st.one_of(
    st.integers(-2, 2**64 + 2),
    st.sampled_from([0, 2**63 - 1, 2**63, 2**64 - 1, 2**64]),
    st.sampled_from([np.int64(2**63 - 1), np.uint64(2**63), np.uint64(5), True]),
)
STAMPS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**70), 2**70),
    st.sampled_from([np.float32(1.5), np.int64(-1), np.float64(1e308)]),
)


@settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    agent_seq=AGENT_SEQS,
    stamp_s=STAMPS,
    agent_id=st.sampled_from(["a", "robot-1", "x" * 128, "x" * 129, "", "é"]),
)
def test_no_observation_at_its_fields_limits_poisons_the_writer(
    fresh_store, agent_seq, stamp_s, agent_id
):
    # Each value is refused by the observation's own checks (an ObservationError: the client's
    # 422) or logged; never a failed transaction left open for every writer after it.
    try:
        observation = VoxelObservation(
            np.zeros((1, 3), np.int32),
            np.full(1, 1, np.uint16),
            np.ones(1, np.uint32),
            np.full(1, 0.5),
            np.zeros(1),
            0.1,
            "weighted",
            0.2,
            agent_id,
            agent_seq,
            stamp_s=stamp_s,
        )
    except ObservationError:
        observation = None
    if observation is not None:
        assert type(observation.agent_seq) is int and type(observation.stamp_s) is float
        ack = fresh_store.ingest("home", observation)
        # and found again as a duplicate
        assert fresh_store.ingest("home", observation).seq == ack.seq
    innocent = store_child.stream_frame(0)
    innocent = dataclasses.replace(
        innocent, agent_id="innocent", agent_seq=fresh_store.read("home", lambda m: m.seq)
    )
    assert not fresh_store.ingest("home", innocent).duplicate


def test_a_hard_link_to_a_claimed_database_leads_to_the_same_claim(fresh_store, db_path, tmp_path):
    # A second name of the same file would open its own -wal beside it: two writers, one file.
    link = tmp_path / "linked.db"
    os.link(db_path, link)
    with pytest.raises(DatabaseInUse, match="linked.db is in use by another process"):
        Store(link)
    assert fresh_store.ingest("home", store_child.stream_frame(0)).seq == 1
    assert not Path(f"{link}-wal").exists()


def test_a_lock_file_made_a_symlink_is_refused_and_its_target_untouched(db_path, tmp_path):
    victim = tmp_path / "precious.txt"
    victim.write_text("do not truncate me\n")
    Path(f"{db_path}.lock").symlink_to(victim)
    with pytest.raises(StoreError, match=r"tcsm.db.lock: it is a symlink: remove it"):
        Store(db_path)
    assert victim.read_text() == "do not truncate me\n"
    assert not db_path.exists()  # the claim made no empty file it would then refuse
    Path(f"{db_path}.lock").unlink()
    with Store(db_path) as store:
        assert store.map_ids() == []


def test_a_pose_costs_the_same_among_twenty_thousand_agents(tmp_path):
    """Issue 31: a pose cost time in proportion to the map's agents (its colour was found by
    sorting them all), so 10^5 agent ids took the pose rate from 120/s to 7/s. Its rank is now a
    bisection of the ids kept in order; the colour it answers is still the agent's in the list."""
    from tcsm.schemas import api
    from tcsm.server.service import MapService

    store = Store(tmp_path / "agents.db")
    try:
        service = MapService(store)
        store.create_map("few")
        store.create_map("many")
        ids = [f"robot-{i:05d}" for i in range(20_000)]
        random.Random(0).shuffle(ids)
        for agent_id in ids:
            store.set_pose("many", agent_id, np.eye(4))
        pose = api.PoseCreate(T_W_S=np.eye(4).tolist())
        service.set_pose("few", "robot-00000", pose)

        def seconds_for_poses(map_id: str) -> float:
            started = time.perf_counter()
            for _ in range(300):
                service.set_pose(map_id, "robot-00000", pose)
            return time.perf_counter() - started

        many = min(seconds_for_poses("many") for _ in range(3))
        few = min(seconds_for_poses("few") for _ in range(3))
        assert many / few < 3, f"a pose among 20,000 agents costs {many / few:.1f}x one among one"
        listed = service.agents("many").agents
        assert [a.agent_id for a in listed] == sorted(ids)
        for k in (0, 1, 7_777, 19_999):
            assert service.set_pose("many", listed[k].agent_id, pose).colour == listed[k].colour
        assert (
            service.set_pose("many", "robot-0", pose).colour
            == service.agents("many").agents[0].colour
        )
    finally:
        store.close()

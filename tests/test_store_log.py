"""The store's log format (`tcsm.server.store.log_format`): the compact payload, its replay, the
logs written before it, and damaged rows. Real SQLite files throughout."""

from __future__ import annotations

import shutil
import sqlite3
import time
from dataclasses import replace

import numpy as np
import pytest
import sqlite_utils
import store_child
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tcsm.schemas import UNLABELED
from tcsm.schemas.codec import packb, unpackb
from tcsm.schemas.voxels import MAX_VOXEL_COORD, MIN_VOXEL_COORD, VoxelObservation
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings
from tcsm.server.reduction import reduce_frame
from tcsm.server.store import Store, StoreError, log_format, schema, wal, writer

MAP_SETTINGS = MapSettings(voxel_size_m=0.1, max_classes=4, free_space="off")
STATE_FIELDS = ("index", "hits", "last_seq", "classes", "confidences")
NO_CHECKPOINT = {"checkpoint_every_observations": 10**6, "checkpoint_every_s": 3600.0}
MAP_CLASSES = st.sampled_from([0, 1, 2, 3, UNLABELED])  # the map's max_classes is 4


@st.composite
def observations(draw, classes=MAP_CLASSES, rules=("weighted", "replace")):
    """Voxel observations whose rows walk through space in small steps and big jumps (the
    jump rows), with repeated voxels, any n and confidences in [0, 1]."""
    rows = draw(st.integers(0, 60))
    steps = draw(
        st.lists(
            st.one_of(
                st.integers(-3, 3),
                st.integers(-300, 300),
                st.integers(MIN_VOXEL_COORD, MAX_VOXEL_COORD),
            ),
            min_size=3 * rows,
            max_size=3 * rows,
        )
    )
    index = np.zeros((rows, 3), np.int64)
    for r in range(rows):
        previous = index[r - 1] if r else np.zeros(3, np.int64)
        index[r] = np.clip(previous + steps[3 * r : 3 * r + 3], MIN_VOXEL_COORD, MAX_VOXEL_COORD)
    unit = st.floats(0.0, 1.0, allow_nan=False)
    return VoxelObservation(
        voxel_index=index.astype(np.int32),
        class_id=np.array(draw(st.lists(classes, min_size=rows, max_size=rows)), np.uint16),
        n=np.array(
            draw(
                st.lists(
                    st.one_of(st.integers(1, 5), st.integers(1, 2**32 - 1)),
                    min_size=rows,
                    max_size=rows,
                )
            ),
            np.uint32,
        ),
        first_confidence=np.array(draw(st.lists(unit, min_size=rows, max_size=rows)), np.float64),
        rest_weighted=np.array(draw(st.lists(unit, min_size=rows, max_size=rows)), np.float64),
        voxel_size_m=0.1,
        rule=draw(st.sampled_from(rules)),
        gamma=draw(st.floats(0.05, 1.0)),
        agent_id="robot-1",
        agent_seq=draw(st.integers(0, 2**40)),
        stamp_s=draw(st.floats(0, 1e9)),
        T_W_S=np.eye(4) if draw(st.booleans()) else None,
    )


def same_observation(a: VoxelObservation, b: VoxelObservation) -> bool:
    """Every field equal, arrays with their dtypes, bit for bit."""
    for name in (
        "voxel_index",
        "class_id",
        "n",
        "first_confidence",
        "rest_weighted",
        "T_W_S",
        "free_depth_mm",
    ):
        x, y = getattr(a, name), getattr(b, name)
        if (x is None) != (y is None) or (
            x is not None and (x.dtype != y.dtype or not np.array_equal(x, y))
        ):
            return False
    return all(
        getattr(a, name) == getattr(b, name)
        for name in (
            "voxel_size_m",
            "rule",
            "gamma",
            "agent_id",
            "agent_seq",
            "stamp_s",
            "intrinsics",
        )
    )


def state_of(semantic_map: SemanticMap) -> dict:
    state = semantic_map.voxel_state()
    return {name: getattr(state, name) for name in STATE_FIELDS}


def assert_same_state(a: dict, b: dict) -> None:
    for name in STATE_FIELDS:
        assert np.array_equal(a[name], b[name]), name


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(observations(classes=st.integers(0, UNLABELED), rules=("weighted",)))
def test_the_compact_form_keeps_rows_their_order_and_float32_confidences(observation):
    payload, logged = log_format.log_form(observation)
    decoded = log_format.decode_compact(payload)
    assert same_observation(decoded, logged)  # what the writer applies is what the log replays
    assert np.array_equal(decoded.voxel_index, observation.voxel_index)
    assert np.array_equal(decoded.class_id, observation.class_id)
    assert np.array_equal(decoded.n, observation.n)
    for name in ("first_confidence", "rest_weighted"):
        assert np.array_equal(getattr(decoded, name), getattr(observation, name).astype(np.float32))
    assert (
        decoded.T_W_S is None
        if observation.T_W_S is None
        else np.array_equal(decoded.T_W_S, observation.T_W_S)
    )


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(observations(), min_size=1, max_size=4),
    st.sampled_from(["weighted", "replace"]),
    st.floats(0.05, 1.0),
)
def test_applying_the_logged_form_is_within_the_update_tolerance(stream, rule, gamma):
    # observations made by hand
    settings_ = replace(MAP_SETTINGS, rule=rule, gamma=gamma, depth_edge_ratio=0.0)
    exact, logged = SemanticMap(settings_), SemanticMap(settings_)
    for seq, observation in enumerate(stream, 1):
        observation = replace(observation, rule=rule, gamma=gamma)
        exact.integrate(observation, seq=seq)
        logged.integrate(log_format.log_form(observation)[1], seq=seq)
    a, b = state_of(exact), state_of(logged)
    for name in ("index", "hits", "last_seq", "classes"):
        assert np.array_equal(a[name], b[name]), name
    np.testing.assert_allclose(b["confidences"], a["confidences"], rtol=0, atol=1e-5)


def test_more_than_256_classes_take_uint16_positions():
    rows = 1000
    observation = VoxelObservation(
        voxel_index=np.arange(3 * rows, dtype=np.int32).reshape(rows, 3),
        class_id=(np.arange(rows) % 300).astype(np.uint16),
        n=np.full(rows, 70000, np.uint32),
        first_confidence=np.linspace(0, 1, rows),
        rest_weighted=np.zeros(rows),
        voxel_size_m=0.1,
        rule="weighted",
        gamma=0.2,
        agent_id="robot-1",
        agent_seq=0,
    )
    tree = unpackb(log_format.encode(observation))
    assert (tree["class_of_row"].dtype, tree["n"].dtype, tree["jump_rows"].size) == (
        np.uint16,
        np.uint32,
        1,
    )
    assert same_observation(
        log_format.decode_compact(log_format.encode(observation)),
        log_format.log_form(observation)[1],
    )
    assert np.array_equal(
        log_format.decode_compact(log_format.encode(observation)).class_id, observation.class_id
    )


def test_a_2cm_frame_logs_in_under_half_the_bytes_of_its_wire_form():
    frame = store_child.stream_frame(3)
    observation = reduce_frame(frame, replace(MAP_SETTINGS, voxel_size_m=0.02))
    payload, logged = log_format.log_form(observation)
    assert len(payload) < 0.5 * len(packb(observation.to_wire()))
    # float32 frame: exact
    assert np.array_equal(logged.first_confidence, observation.first_confidence)


def test_the_map_reloaded_from_the_file_equals_the_live_map_bit_for_bit(tmp_path):
    path = tmp_path / "tcsm.db"
    with Store(path, **NO_CHECKPOINT) as store:
        store_child.create_map(store, "home")
        for i in range(25):
            store.ingest("home", store_child.stream_frame(i))
        # a voxel observation sent as such (not reduced here), with confidences float32 cannot hold
        odd = reduce_frame(store_child.stream_frame(25), MAP_SETTINGS)
        store.ingest(
            "home", replace(odd, first_confidence=np.clip(odd.first_confidence * (1 + 1e-12), 0, 1))
        )
        live = store.read("home", state_of)
        # the log only: no checkpoint yet
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as reader:
            formats = {
                row[0] for row in reader.execute("SELECT DISTINCT log_format FROM observations")
            }
            replayed, checkpoint_seq = schema.read_map(reader, "home")
        assert formats == {log_format.COMPACT} and checkpoint_seq == 0
        assert_same_state(live, state_of(replayed))
    with Store(path) as reopened:  # after the closing checkpoint: the blocks
        assert_same_state(live, reopened.read("home", state_of))


def old_database(path, observations_: list[VoxelObservation]) -> None:
    """A database as tcsm wrote it before the compact log: schema m001-m004, each observation's
    payload its msgpack wire form, logged as the writer then did (reduced with every label kept)."""
    db = sqlite_utils.Database(path)
    db.execute("PRAGMA journal_mode=WAL")
    schema.migrations.apply(db, stop_before="m005_log_format")
    db.close()
    with sqlite3.connect(path) as c:
        s = MAP_SETTINGS  # the maps row as it then was
        c.execute(
            "INSERT INTO maps (id, voxel_size_m, rule, gamma, max_classes, free_space, seq, "
            "checkpoint_seq, created_s) VALUES (?, ?, ?, ?, ?, ?, 0, 0, 0)",
            (store_child.MAP_ID, s.voxel_size_m, s.rule, s.gamma, s.max_classes, s.free_space),
        )
        c.executemany(
            "INSERT INTO labels (map_id, class_id, name) VALUES (?, ?, ?)",
            [(store_child.MAP_ID, i, name) for i, name in enumerate(store_child.NAMES)],
        )
        for seq, observation in enumerate(observations_, 1):
            c.execute(
                "INSERT INTO observations (map_id, seq, agent_id, agent_seq, stamp_s, kind, "
                "received_s, payload) VALUES (?, ?, ?, ?, ?, 'voxels', 0, ?)",
                (
                    store_child.MAP_ID,
                    seq,
                    observation.agent_id,
                    observation.agent_seq,
                    observation.stamp_s,
                    packb(observation.to_wire()),
                ),
            )
        c.execute(
            "INSERT INTO agents (map_id, agent_id, last_seq, last_stamp_s, observations) VALUES "
            "(?, ?, ?, ?, ?)",
            (
                store_child.MAP_ID,
                "robot-1",
                len(observations_),
                observations_[-1].stamp_s,
                len(observations_),
            ),
        )
        c.execute("UPDATE maps SET seq = ? WHERE id = ?", (len(observations_), store_child.MAP_ID))


def test_a_log_written_before_the_compact_form_replays_exactly_and_grows_in_it(tmp_path):
    path = tmp_path / "old.db"
    # before the rule, every label was kept
    old_settings = replace(MAP_SETTINGS, depth_edge_ratio=0.0)
    stream = [reduce_frame(store_child.stream_frame(i), old_settings) for i in range(20)]
    old_database(path, stream[:12])
    expected = SemanticMap(old_settings)
    for seq, observation in enumerate(stream[:12], 1):
        expected.integrate(observation, seq=seq)  # the wire form is exact: float64 confidences
    with Store(path, **NO_CHECKPOINT) as store:
        assert_same_state(state_of(expected), store.read(store_child.MAP_ID, state_of))
        # the migration: a map made before it keeps all
        assert store.settings(store_child.MAP_ID) == old_settings
        # the old rows still answer retries
        assert store.ingest(store_child.MAP_ID, stream[3]).duplicate
        for observation in stream[12:]:
            store.ingest(store_child.MAP_ID, observation)
            expected.integrate(log_format.log_form(observation)[1], seq=expected.seq + 1)
        assert_same_state(state_of(expected), store.read(store_child.MAP_ID, state_of))
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as reader:
            formats = reader.execute(
                "SELECT seq, log_format FROM observations ORDER BY seq"
            ).fetchall()
            replayed, _ = schema.read_map(reader, store_child.MAP_ID)  # both formats in one log
        assert formats == [
            (s, log_format.WIRE if s <= 12 else log_format.COMPACT) for s in range(1, 21)
        ]
        assert_same_state(state_of(expected), state_of(replayed))


@pytest.fixture(scope="module")
def logged_copy(tmp_path_factory):
    """A database whose log (no checkpoint) holds five compact observations: copied while its
    store is idle, as a crash would leave it."""
    directory = tmp_path_factory.mktemp("logged")
    with Store(directory / "live.db", **NO_CHECKPOINT) as store:
        store_child.create_map(store)
        for i in range(5):
            store.ingest(store_child.MAP_ID, store_child.stream_frame(i))
        for suffix in ("", "-wal"):
            shutil.copy(f"{directory / 'live.db'}{suffix}", f"{directory / 'copy.db'}{suffix}")
    return directory / "copy.db"


def compact_tree(path, seq: int) -> dict:
    with sqlite3.connect(path) as c:
        (payload,) = c.execute("SELECT payload FROM observations WHERE seq = ?", (seq,)).fetchone()
    return dict(unpackb(payload))


def damaged(tree: dict, **changes) -> bytes:
    return packb({**tree, **changes})


@pytest.mark.parametrize(
    "damage",
    [
        "random bytes",
        "truncated",
        "not a map",
        "field missing",
        "jump from row 1",
        "jumps out of order",
        "voxel out of range",
        "class position past the table",
        "n of the wrong length",
        "confidence above 1",
        "old format claimed",
        "unknown format",
        "no payload",
    ],
)
def test_a_damaged_log_row_is_a_clear_store_error(logged_copy, tmp_path, damage):
    path = tmp_path / "damaged.db"
    for suffix in ("", "-wal"):
        shutil.copy(f"{logged_copy}{suffix}", f"{path}{suffix}")
    tree = compact_tree(path, 3)
    rows = tree["rows"]
    log_format_, payload = log_format.COMPACT, None
    if damage == "random bytes":
        payload = np.random.default_rng(0).bytes(500)
    elif damage == "truncated":
        payload = packb(tree)[:-100]
    elif damage == "not a map":
        payload = packb([1, 2, 3])
    elif damage == "field missing":
        payload = packb({k: v for k, v in tree.items() if k != "n"})
    elif damage == "jump from row 1":
        payload = damaged(tree, jump_rows=(tree["jump_rows"] + 1).astype(np.uint32))
    elif damage == "jumps out of order":
        payload = damaged(
            tree, jump_rows=np.array([0, 5, 3], np.uint32), jump_voxels=np.zeros((3, 3), np.int32)
        )
    elif damage == "voxel out of range":
        delta = np.full((rows, 3), 127, np.int8)
        payload = damaged(
            tree,
            voxel_delta=delta,
            jump_rows=np.zeros(1, np.uint32),
            jump_voxels=np.full((1, 3), MAX_VOXEL_COORD - 300, np.int32),
        )
    elif damage == "class position past the table":
        payload = damaged(tree, class_of_row=np.full(rows, 200, np.uint8))
    elif damage == "n of the wrong length":
        payload = damaged(tree, n=tree["n"][:-1].copy())
    elif damage == "confidence above 1":
        payload = damaged(tree, first_confidence=np.full(rows, 2.0, np.float32))
    elif damage == "old format claimed":
        log_format_, payload = log_format.WIRE, packb(tree)
    elif damage == "unknown format":
        log_format_, payload = "zstd-9", packb(tree)
    with sqlite3.connect(path) as c:
        c.execute(
            "UPDATE observations SET payload = ?, log_format = ? WHERE seq = 3",
            (payload, log_format_),
        )
    with pytest.raises(
        StoreError, match=r"observation seq 3 of map 'crash' in the log cannot be read"
    ):
        Store(path)
    with sqlite3.connect(path) as c:  # the store refused it and left the file as it was
        assert c.execute("SELECT count(*) FROM observations").fetchone() == (5,)


def test_the_undamaged_copy_opens(logged_copy, tmp_path):
    path = tmp_path / "intact.db"
    for suffix in ("", "-wal"):
        shutil.copy(f"{logged_copy}{suffix}", f"{path}{suffix}")
    with Store(path) as store:
        assert store.read(store_child.MAP_ID, lambda m: m.seq) == 5


def wide_observation(agent_seq: int, rows: int = 12_000) -> VoxelObservation:
    """A voxel observation of a 640x480 frame's size (about 160 KB logged), its rows a walk."""
    rng = np.random.default_rng(agent_seq)
    walk = np.cumsum(rng.integers(0, 2, (rows, 3)), axis=0) + rng.integers(-500, 500, 3)
    return VoxelObservation(
        voxel_index=walk.astype(np.int32),
        class_id=rng.integers(1, 7, rows).astype(np.uint16),
        n=rng.integers(1, 20, rows).astype(np.uint32),
        first_confidence=rng.random(rows),
        rest_weighted=rng.random(rows),
        voxel_size_m=store_child.SETTINGS.voxel_size_m,
        rule=store_child.SETTINGS.rule,
        gamma=store_child.SETTINGS.gamma,
        depth_edge_ratio=store_child.SETTINGS.depth_edge_ratio,
        agent_id="robot-1",
        agent_seq=agent_seq,
        stamp_s=float(agent_seq),
    )


def test_a_long_stream_keeps_the_wal_to_a_few_folds_beside_the_writer(tmp_path):
    # The writer's own connection never copies the WAL into the file (SQLite's automatic WAL
    # checkpoint held every ~31st ingest for 10-30 ms): the folder does it from its own thread,
    # and the writer's catch-up lets SQLite start the WAL over. Without the folder the WAL would
    # hold all 16 MB logged; without the catch-up it grew as long (53 MB in a longer stream).
    path = tmp_path / "tcsm.db"
    with Store(path, **NO_CHECKPOINT) as store:
        store_child.create_map(store, "home")
        observations_ = [wide_observation(k) for k in range(8)]
        logged = 0
        k = 0
        while logged < 4 * wal.FOLD_BYTES:
            observation = replace(observations_[k % 8], agent_seq=k)
            store.ingest("home", observation)
            logged += len(log_format.log_form(observation)[0])
            k += 1
        time.sleep(2 * wal.POLL_S)
        wal_bytes = (tmp_path / "tcsm.db-wal").stat().st_size
        assert wal_bytes < 2.5 * wal.FOLD_BYTES, (wal_bytes, logged)
        # the log holds every observation, and a restart replays it
        live = store.read("home", state_of)
    with Store(path, **NO_CHECKPOINT) as reopened:
        assert_same_state(live, reopened.read("home", state_of))


def test_a_checkpoint_trims_the_log_in_pieces_through_the_untrimmed_index(tmp_path):
    path = tmp_path / "tcsm.db"
    with Store(path, **NO_CHECKPOINT) as store:
        store_child.create_map(store, "home")
        count = 3 * writer.TRIM_OBSERVATIONS + 5  # three full pieces and a last short one
        for i in range(count):
            store.ingest("home", store_child.stream_frame(i))
        commits = store.commits
        store.checkpoint("home")
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as reader:
            untrimmed = reader.execute(
                "SELECT count(*) FROM observations WHERE payload IS NOT NULL"
            ).fetchone()[0]
            plan = " ".join(
                row[-1]
                for row in reader.execute(
                    "EXPLAIN QUERY PLAN SELECT seq FROM observations WHERE map_id = ? AND seq <= ? "
                    "AND payload IS NOT NULL ORDER BY seq LIMIT ?",
                    ("home", count, writer.TRIM_OBSERVATIONS),
                )
            )
        assert untrimmed == 0 and store.commits == commits  # the pieces are no ingest commits
        # the pieces find the untrimmed rows by the partial index, not by a scan of the log
        assert "observations_untrimmed" in plan, plan
        # a retry of a trimmed observation is still known
        assert store.ingest("home", store_child.stream_frame(3)).duplicate

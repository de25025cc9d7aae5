"""`tcsm export` / `tcsm import`: PLY read back by trimesh, plyfile and Open3D, consistent snapshots
while writing."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import threading
from pathlib import Path

import needs
import numpy as np
import plyfile
import pytest
import store_child
import trimesh

from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.palette import class_colours
from tcsm.server.store import Store

CHILD = Path(__file__).with_name("store_child.py")


@pytest.fixture
def filled_db(tmp_path) -> Path:
    path = tmp_path / "tcsm.db"
    with Store(path) as store:
        store_child.create_map(store, "home")
        store_child.create_map(store, "lab")
        for i in range(12):
            store.ingest("home", store_child.stream_frame(i))
        store.ingest("lab", store_child.stream_frame(50))
        store.checkpoint("home")
        store.ingest("home", store_child.stream_frame(12))  # one in the log only
    return path


def tcsm(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["tcsm", *map(str, args)], capture_output=True, text=True, timeout=120, check=False
    )


def map_state(path: Path, map_id: str):
    with Store(path) as store:
        return store.read(map_id, lambda m: (m.seq, m.voxels()))


def test_ply_export_is_read_back_by_trimesh_with_the_same_points_and_labels(filled_db, tmp_path):
    out = tmp_path / "home.ply"
    result = tcsm("export", "--db", filled_db, "--map", "home", "--format", "ply", "-o", out)
    assert result.returncode == 0, result.stderr
    seq, cloud = map_state(filled_db, "home")
    assert seq == 13 and f"{len(cloud)} voxels of map 'home' (seq 13)" in result.stderr
    points = trimesh.load(out)
    assert isinstance(points, trimesh.PointCloud)
    assert np.array_equal(points.vertices, cloud.centers_W)
    vertex = points.metadata["_ply_raw"]["vertex"]["data"]
    assert np.array_equal(vertex["label"], cloud.label) and np.array_equal(
        vertex["confidence"], cloud.confidence
    )
    same_label = vertex["label"] == vertex["label"][0]
    colours = np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1)
    assert (colours[same_label] == colours[0]).all() and len(np.unique(colours, axis=0)) > 1
    # The class names are in the header, and each class has the palette's colour for this map.
    names = dict(enumerate(store_child.NAMES))
    palette = class_colours(names)
    header = out.read_bytes().split(b"end_header\n")[0].decode()
    assert all(f"comment class {k} {name}\n" in header for k, name in names.items())
    for label in np.unique(cloud.label):
        expected = (64, 64, 64) if label == UNLABELED else palette[int(label)]
        assert {tuple(c) for c in colours[cloud.label == label]} == {expected}


def test_ply_export_labels_are_read_by_plyfile_and_open3d_tensor_io(filled_db, tmp_path):
    out = tmp_path / "home.ply"
    assert tcsm("export", "--db", filled_db, "--map", "home", "-o", out).returncode == 0
    _, cloud = map_state(filled_db, "home")
    vertex = plyfile.PlyData.read(out)["vertex"]
    assert vertex["label"].dtype == np.int32 and np.array_equal(vertex["label"], cloud.label)
    assert [
        c[len("class ") :] for c in plyfile.PlyData.read(out).comments if c.startswith("class ")
    ] == [f"{k} {name}" for k, name in enumerate(store_child.NAMES)]
    o3d = needs.module("open3d", "pip install -e '.[test]'")
    points = o3d.t.io.read_point_cloud(str(out))
    assert "label" in points.point  # its tensor reader drops ushort properties, not int
    np.testing.assert_array_equal(points.point["label"].numpy().reshape(-1), cloud.label)
    np.testing.assert_allclose(points.point["positions"].numpy(), cloud.centers_W, atol=1e-9)


def test_sqlite_export_of_one_map_imports_back_under_another_id(filled_db, tmp_path):
    snapshot = tmp_path / "home-export.db"
    assert (
        tcsm(
            "export", "--db", filled_db, "--map", "home", "--format", "sqlite", "-o", snapshot
        ).returncode
        == 0
    )
    with sqlite3.connect(snapshot) as connection:
        assert [r[0] for r in connection.execute("SELECT id FROM maps")] == ["home"]
    target = tmp_path / "other.db"
    result = tcsm("import", snapshot, "--db", target, "--map", "home", "--as", "house")
    assert result.returncode == 0, result.stderr
    seq, cloud = map_state(filled_db, "home")
    seq2, cloud2 = map_state(target, "house")
    assert (
        seq == seq2
        and np.array_equal(cloud.index, cloud2.index)
        and np.array_equal(cloud.confidence, cloud2.confidence)
    )
    again = tcsm("import", snapshot, "--db", target, "--map", "home", "--as", "house")
    assert again.returncode == 1 and "map 'house' exists" in again.stderr
    with Store(target) as holder:  # a server has it open: the import would write under its feet
        busy = tcsm("import", snapshot, "--db", target, "--map", "home", "--as", "flat")
        assert busy.returncode == 1 and f"is in use by pid {os.getpid()} " in busy.stderr, (
            busy.stderr
        )
        assert holder.map_ids() == ["house"]
    with Store(target) as reopened:
        assert reopened.map_ids() == ["house"]


def test_a_sqlite_export_holds_no_signing_key_and_a_store_on_it_makes_its_own(filled_db, tmp_path):
    """The server signs its bus replies and deltas with a key kept in its database; an export
    (a read token can ask for one) must not carry it, or its holder could sign as the server."""
    with Store(filled_db) as store:
        server_key = store.signing_key()
    for flags, name in ((("--map", "home"), "one.db"), ((), "all.db")):
        out = tmp_path / name
        assert (
            tcsm("export", "--db", filled_db, *flags, "--format", "sqlite", "-o", out).returncode
            == 0
        )
        with sqlite3.connect(out) as connection:
            assert connection.execute("SELECT count(*) FROM server").fetchone() == (0,)
        with Store(out) as opened:
            assert len(opened.signing_key()) == 32 and opened.signing_key() != server_key
    with Store(filled_db) as store:
        assert store.signing_key() == server_key  # its own stays as it was


@pytest.mark.slow
def test_snapshot_taken_while_the_store_writes_is_a_consistent_prefix(tmp_path):
    path = tmp_path / "tcsm.db"
    store = Store(path, checkpoint_every_observations=7)
    store_child.create_map(store, "crash")
    writer = threading.Thread(
        target=lambda: [store.ingest("crash", store_child.stream_frame(i)) for i in range(300)]
    )
    writer.start()
    snapshots = []
    for k in range(3):  # taken while the writer runs (most likely) or after: consistent either way
        out = tmp_path / f"snap{k}.db"
        assert tcsm("export", "--db", path, "--format", "sqlite", "-o", out).returncode == 0
        snapshots.append(out)
    writer.join()
    store.close()
    for out in snapshots:
        with sqlite3.connect(out) as connection:
            assert connection.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        with Store(out) as copy:
            seq, state = copy.read("crash", lambda m: (m.seq, m.voxel_state()))
        ref_state = store_child.reference_map(seq).voxel_state()
        assert np.array_equal(state.index, ref_state.index) and np.array_equal(
            state.confidences, ref_state.confidences
        )


def test_export_says_what_is_wrong(filled_db, tmp_path):
    missing = tcsm("export", "--db", filled_db, "--map", "nowhere", "-o", tmp_path / "x.ply")
    assert missing.returncode == 1 and "no map 'nowhere'; maps: home, lab" in missing.stderr
    no_map = tcsm("export", "--db", filled_db, "-o", tmp_path / "x.ply")
    assert no_map.returncode == 2 and "--map is required" in no_map.stderr
    no_db = tcsm("export", "--db", tmp_path / "none.db", "--map", "home", "-o", tmp_path / "x.ply")
    assert no_db.returncode == 1 and "no database" in no_db.stderr


def test_rrd_export_is_read_back_by_rerun_with_the_voxels_classes_objects_and_agents(
    filled_db, tmp_path
):
    import pyarrow as pa
    import rerun.chunk

    from tcsm.server.objects import find_objects

    with Store(filled_db) as store:  # a pose for an agent, so the recording has one to show
        T = np.eye(4)
        T[:3, 3] = (0.5, 0.25, 0.88)
        store.set_pose("home", "robot-1", T.tolist(), None)
    out = tmp_path / "home.rrd"
    result = tcsm("export", "--db", filled_db, "--map", "home", "--format", "rrd", "-o", out)
    assert result.returncode == 0, result.stderr
    seq, cloud = map_state(filled_db, "home")
    assert f"{len(cloud)} voxels of map 'home' (seq {seq}) written to {out}" in result.stderr
    columns: dict[str, dict] = {}
    for chunk in rerun.chunk.RrdReader(out).store().stream():
        batch = chunk.to_record_batch()
        entity = str(chunk.entity_path)
        for name in batch.schema.names:
            columns.setdefault(entity, {})[name] = batch.column(name)

    def values(column) -> np.ndarray:
        return np.asarray(
            pa.concat_arrays([c for c in column.chunks] if hasattr(column, "chunks") else [column])
            .flatten()
            .to_numpy(zero_copy_only=False)
        )

    def column(entity: str, suffix: str):
        (found,) = [c for n, c in columns[entity].items() if n.endswith(suffix)]
        return values(found)

    # One entity per class (a class is one click to hide in the viewer), together every voxel.
    classes = sorted(e for e in columns if e.startswith("/map/voxels/"))
    names = {**dict(enumerate(store_child.NAMES)), UNLABELED: "geometry"}
    assert classes == sorted(f"/map/voxels/{names[int(k)]}" for k in np.unique(cloud.label))
    positions = np.concatenate([np.stack(column(e, "positions")) for e in classes])
    class_ids = np.concatenate([column(e, "class_ids") for e in classes])
    confidence = np.concatenate([column(e, "confidence") for e in classes])
    order, expected = np.lexsort(positions.T[::-1]), np.lexsort(cloud.centers_W.T[::-1])
    np.testing.assert_allclose(
        positions[order], cloud.centers_W[expected].astype(np.float32), atol=1e-6
    )
    assert np.array_equal(class_ids[order], cloud.label[expected])
    np.testing.assert_allclose(confidence[order], cloud.confidence[expected], rtol=1e-6)
    assert all(
        set(column(f"/map/voxels/{names[int(k)]}", "class_ids")) == {k}
        for k in np.unique(cloud.label)
    )
    # The classes are named and coloured as the palette does.
    (context,) = [c for n, c in columns["/map"].items() if "AnnotationContext" in n]
    text = str(context.to_pylist())
    palette = class_colours(dict(enumerate(store_child.NAMES)))
    assert all(f"'{name}'" in text for name in store_child.NAMES) and "'geometry'" in text
    for k in range(len(store_child.NAMES)):
        r, g, b = palette[k]
        assert str((r << 24) | (g << 16) | (b << 8) | 0xFF) in text  # rerun's RGBA as one u32
    with Store(filled_db) as store:
        objects = store.read("home", lambda m: find_objects(m))
    assert len(column("/map/objects", "labels")) == len(objects) > 0
    assert any(n.endswith("positions") for n in columns["/map/agents/robot-1"])

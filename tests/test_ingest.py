"""Recordings into maps: the folder readers of `tcsm.client.recordings` on real Kinect frames
(3DMatch seq-01 frames 0-2, tests/data/3dmatch-sample) and on TUM / ScanNet / tcsm-layout folders
made from them, and `tcsm ingest` into a database file and into a running `tcsm serve`."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from tcsm.client import MapClient
from tcsm.client.local import LocalServer, free_port
from tcsm.client.recordings import LabelMap, SourceError, detect, open_source
from tcsm.client.recordings.base import SKIP_NO_POSE, SKIP_NOT_RIGID
from tcsm.schemas.camera import Intrinsics, validate_pose
from tcsm.schemas.frame import UNLABELED, Frame
from tcsm.server.map import SemanticMap
from tcsm.server.store import Store

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "tests" / "data" / "3dmatch-sample"
VOXEL_SIZE_M = 0.05
N_FRAMES = 3


# ---------------------------------------------------------------------- the sample, read by hand
def sample_depth_mm(i: int) -> np.ndarray:
    return np.asarray(Image.open(SAMPLE / "seq-01" / f"frame-{i:06d}.depth.png"))


def sample_pose(i: int) -> np.ndarray:
    return np.loadtxt(SAMPLE / "seq-01" / f"frame-{i:06d}.pose.txt")


SAMPLE_K = np.loadtxt(SAMPLE / "camera-intrinsics.txt")
SAMPLE_INTRINSICS = Intrinsics(
    fx=SAMPLE_K[0, 0],
    fy=SAMPLE_K[1, 1],
    cx=SAMPLE_K[0, 2],
    cy=SAMPLE_K[1, 2],
    width=640,
    height=480,
)


def direct_frame(i: int, labels: np.ndarray | None = None) -> Frame:
    depth = sample_depth_mm(i)
    return Frame(
        depth=depth,
        labels=np.full(depth.shape, UNLABELED, np.uint16) if labels is None else labels,
        confidences=np.full(depth.shape, 255, np.uint8),
        intrinsics=SAMPLE_INTRINSICS,
        T_W_S=sample_pose(i),
        agent_id="direct",
        agent_seq=i,
    )


@pytest.fixture(scope="module")
def direct_map() -> SemanticMap:
    """The sample's frames integrated directly, as SemanticMap.integrate takes them."""
    semantic_map = SemanticMap(voxel_size_m=VOXEL_SIZE_M)
    for i in range(N_FRAMES):
        semantic_map.integrate(direct_frame(i))
    return semantic_map


def assert_same_voxels(state, expected) -> None:
    np.testing.assert_array_equal(state.index, expected.index)
    np.testing.assert_array_equal(state.hits, expected.hits)
    np.testing.assert_array_equal(state.last_seq, expected.last_seq)
    np.testing.assert_array_equal(state.classes, expected.classes)
    np.testing.assert_allclose(state.confidences, expected.confidences, atol=1e-6)


def tcsm(*args: str, timeout_s: float = 240) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "TCSM_TOKEN"}  # --token's default
    return subprocess.run(
        [sys.executable, "-m", "tcsm.schemas.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=ROOT,
        env=env,
    )


def map_state(db: Path, map_id: str):
    with Store(db) as store:
        return store.read(map_id, lambda m: m.voxel_state()), store.labels(map_id)


# ---------------------------------------------------------------------- 3DMatch
def test_the_3dmatch_reader_yields_the_files_frames_exactly():
    assert detect(SAMPLE) == "3dmatch" and detect(SAMPLE / "seq-01") == "3dmatch"
    source = open_source(SAMPLE)
    frames = list(source.frames())
    assert (
        len(source) == N_FRAMES
        and [f.agent_seq for f in frames] == [0, 1, 2]
        and not source.skipped
    )
    assert {f.agent_id for f in frames} == {"ingest-3dmatch-sample"}
    for i, frame in enumerate(frames):
        assert frame.intrinsics == SAMPLE_INTRINSICS and frame.depth.dtype == np.uint16
        # 16 bits, not a byte rounded
        np.testing.assert_array_equal(frame.depth, sample_depth_mm(i))
        # the file's pose, made exactly orthonormal (its rotation is to 1e-6: it moves by as much)
        np.testing.assert_array_equal(frame.T_W_S, validate_pose(sample_pose(i)))
        np.testing.assert_allclose(frame.T_W_S, sample_pose(i), atol=1e-5)
        assert (frame.labels == UNLABELED).all()
    assert [f.agent_seq for f in open_source(SAMPLE, stride=2).frames()] == [0, 2]
    # One sequence of a scene (camera-intrinsics.txt in the parent), and the depth limit as an
    # option.
    (one,) = list(open_source(SAMPLE / "seq-01", max_depth_m=2.0, stride=3).frames())
    np.testing.assert_array_equal(one.depth, frames[0].depth)
    assert one.max_depth_m == 2.0 and 0 < one.valid_mask().sum() < frames[0].valid_mask().sum()
    with pytest.raises(SourceError, match="intrinsic_depth.txt does not exist"):
        # --format overrides detection, and says what that format lacks
        open_source(SAMPLE, "scannet")


def test_the_fused_surface_is_where_the_depth_says():
    # Back-projected by hand (OpenCV pinhole, camera-to-world poses), independently of tcsm; the
    # paper's update, which keeps every voxel a frame hit (free space would remove some that a
    # later frame of these real ones sees through: 1-hit voxels at depth edges).
    direct_map = SemanticMap(voxel_size_m=VOXEL_SIZE_M, free_space="off")
    for i in range(N_FRAMES):
        direct_map.integrate(direct_frame(i))
    clouds = []
    v, u = np.mgrid[0:480, 0:640]
    for i in range(N_FRAMES):
        z = sample_depth_mm(i) / 1000.0
        valid = (z >= 0.1) & (z <= 10.0)
        p_S = np.stack(
            [
                (u - SAMPLE_K[0, 2]) * z / SAMPLE_K[0, 0],
                (v - SAMPLE_K[1, 2]) * z / SAMPLE_K[1, 1],
                z,
            ],
            -1,
        )
        T = sample_pose(i)
        clouds.append(p_S[valid] @ T[:3, :3].T + T[:3, 3])
    centres = direct_map.voxels().centers_W
    distance, _ = cKDTree(np.concatenate(clouds)).query(centres)
    # Every occupied voxel holds a measured point, so its centre is within half a diagonal of one.
    assert len(centres) > 10_000 and distance.max() <= VOXEL_SIZE_M * np.sqrt(3) / 2 + 1e-9
    # And the other way: the voxels of the measured points are the map's (a handful may differ
    # where a point lies on a voxel face and the two back-projections round differently).
    measured = {tuple(i) for i in np.floor(np.concatenate(clouds) / VOXEL_SIZE_M).astype(np.int64)}
    fused = {tuple(i) for i in direct_map.voxels().index}
    assert len(measured ^ fused) <= 1e-3 * len(fused)


SEVEN_SCENES = ROOT / "tests" / "data" / "7scenes-sample"


def test_the_40_real_7scenes_frames_all_get_in_and_the_surface_is_where_their_depth_says(tmp_path):
    # KinectFusion's poses, orthonormal only to 3.7e-4 (a real trajectory): every frame gets in.
    db = tmp_path / "real.db"
    result = tcsm(
        "ingest",
        str(SEVEN_SCENES),
        "--map",
        "real",
        "--db",
        str(db),
        "--voxel-size-m",
        str(VOXEL_SIZE_M),
    )
    assert result.returncode == 0, result.stderr
    assert (
        "40 frames into map real (0 already there)" in result.stdout
        and "skipped" not in result.stdout
    )
    state, _ = map_state(db, "real")
    K = np.loadtxt(SEVEN_SCENES / "camera-intrinsics.txt")
    v, u = np.mgrid[0:480, 0:640]
    clouds = []
    for path in sorted((SEVEN_SCENES / "seq-01").glob("frame-*.depth.png")):
        raw = np.asarray(Image.open(path))
        z = raw / 1000.0
        valid = (raw != 65535) & (z >= 0.1) & (z <= 10.0)  # 65535: 7-Scenes' pixel without depth
        p_S = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
        T = np.loadtxt(str(path).replace(".depth.png", ".pose.txt"))
        clouds.append(p_S[valid] @ T[:3, :3].T + T[:3, 3])
    centres = (state.index + 0.5) * VOXEL_SIZE_M
    distance, _ = cKDTree(np.concatenate(clouds)).query(centres)
    # Every voxel holds a measured point (the file's rotations, not made orthonormal, move a point
    # at 4 m by under a millimetre).
    assert len(centres) > 5_000 and distance.max() <= VOXEL_SIZE_M * np.sqrt(3) / 2 + 1e-3


def test_ingest_into_a_database_gives_the_direct_map_and_a_rerun_changes_nothing(
    tmp_path, direct_map
):
    db = tmp_path / "office.db"
    first = tcsm("ingest", str(SAMPLE), "--map", "office", "--db", str(db))
    assert first.returncode == 0, first.stderr
    assert f"{N_FRAMES} frames into map office (0 already there)" in first.stdout
    assert f"the map has {direct_map.n_voxels} voxels" in first.stdout
    # plain lines: no terminal
    assert re.search(r"ingest: 3/3 frames \(100%\), \d+ s, [\d.]+ frames/s", first.stderr)
    state, labels = map_state(db, "office")
    assert_same_voxels(state, direct_map.voxel_state())
    again = tcsm("ingest", str(SAMPLE), "--map", "office", "--db", str(db))
    assert (
        again.returncode == 0
        and f"{N_FRAMES} frames into map office ({N_FRAMES} already there)" in again.stdout
    )
    assert_same_voxels(map_state(db, "office")[0], direct_map.voxel_state())


def test_ingest_through_a_server_survives_its_restart(tmp_path):
    db, port = tmp_path / "served.db", free_port()
    with LocalServer(db, port=port) as server:
        part = tcsm(
            "ingest", str(SAMPLE), "--map", "office", "--server", server.url, "--stride", "2"
        )
        assert (
            part.returncode == 0 and "2 frames into map office (0 already there)" in part.stdout
        ), part.stderr
    # The server is down when the full ingest starts; it comes back on the same port meanwhile.
    ingest = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "ingest",
            str(SAMPLE),
            "--map",
            "office",
            "--server",
            f"http://127.0.0.1:{port}",
            "--retry-for-s",
            "120",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        # Its first line comes just before it first calls the server: it is trying while none
        # answers.
        assert "into map office" in ingest.stderr.readline()
        with LocalServer(db, port=port) as server:
            out, err = ingest.communicate(timeout=240)
            assert ingest.returncode == 0, err
            assert "3 frames into map office (2 already there)" in out
            with MapClient.http(server.url) as client:
                cloud = client.voxels("office", fields=("index",))
                voxels = client.stats("office").voxels
        # The server took frames 0 and 2, then 1: with free space (decay, the default) the order
        # matters, so the map is the frames applied in that order.
        in_server_order = SemanticMap(voxel_size_m=VOXEL_SIZE_M)
        for i in (0, 2, 1):
            in_server_order.integrate(direct_frame(i))
        assert voxels == in_server_order.n_voxels
        expected = in_server_order.voxels().index
        assert {tuple(i) for i in cloud["index"]} == {tuple(i) for i in expected}
    finally:
        if ingest.poll() is None:
            ingest.kill()
            ingest.wait()


def test_ingest_into_a_server_with_tokens_needs_one(tmp_path):
    secret = "ingest-secret-0123456789"
    (tmp_path / "tokens.toml").write_text(
        f'[[token]]\nname = "lab"\nsecret = "{secret}"\nscopes = ["admin"]\nmaps = ["office"]\n'
    )
    with LocalServer(tmp_path / "t.db", "--tokens-file", str(tmp_path / "tokens.toml")) as server:
        refused = tcsm(
            "ingest", str(SAMPLE), "--map", "office", "--server", server.url, "--stride", "3"
        )
        assert refused.returncode == 1 and "401" in refused.stderr
        allowed = tcsm(
            "ingest",
            str(SAMPLE),
            "--map",
            "office",
            "--server",
            server.url,
            "--stride",
            "3",
            "--token",
            secret,
        )
        assert allowed.returncode == 0 and "1 frames into map office" in allowed.stdout, (
            allowed.stderr
        )


# ---------------------------------------------------------------------- other layouts, from the
#   sample
def rotation_matrix_to_xyzw(T: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(T[:3, :3]).as_quat()  # scipy's order is (x, y, z, w)


def test_the_tum_reader_scales_by_5000_and_takes_the_nearest_ground_truth(tmp_path):
    folder = tmp_path / "rgbd_dataset_freiburg1_sample"
    (folder / "depth").mkdir(parents=True)
    depth_stamps = [100.0, 100.033, 100.066, 105.0]  # the last has no ground truth near it
    lines = []
    for k, stamp in enumerate(depth_stamps):
        Image.fromarray(
            (sample_depth_mm(k % N_FRAMES).astype(np.uint32) * 5).astype(np.uint16)
        ).save(folder / "depth" / f"{stamp:.6f}.png")
        lines.append(f"{stamp:.6f} depth/{stamp:.6f}.png")
    (folder / "depth.txt").write_text(
        "# depth maps\n# file: 'sample'\n# timestamp filename\n" + "\n".join(lines) + "\n"
    )
    truth = ["# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw"]
    for k, stamp in enumerate(depth_stamps[:3]):
        T = sample_pose(k)
        # the nearest is 4 ms after; the others are other poses
        for offset in (-0.012, 0.004, 0.015):
            pose = T if offset == 0.004 else np.eye(4)
            q = rotation_matrix_to_xyzw(pose)
            truth.append(
                f"{stamp + offset:.4f} " + " ".join(f"{x:.4f}" for x in (*pose[:3, 3], *q))
            )
    (folder / "groundtruth.txt").write_text("\n".join(truth) + "\n")
    assert detect(folder) == "tum"
    source = open_source(folder)
    frames = list(source.frames())
    assert [f.agent_seq for f in frames] == [0, 1, 2]
    assert source.skipped == {"no ground-truth pose within 0.02 s of the depth stamp": 1}
    # freiburg1's published camera
    assert source.format == "tum" and frames[0].intrinsics.fx == 517.3
    for k, frame in enumerate(frames):
        assert frame.stamp_s == depth_stamps[k]
        np.testing.assert_allclose(frame.depth_m(), sample_depth_mm(k) / 1000.0, atol=1e-6)
        np.testing.assert_allclose(frame.T_W_S, sample_pose(k), atol=2e-4)  # the file's 4 decimals
    # Another scale is an option; a folder named after no TUM camera needs its intrinsics given.
    scaled = next(open_source(folder, depth_scale=1000.0).frames())
    np.testing.assert_allclose(scaled.depth_m(), sample_depth_mm(0) * 5 / 1000.0, atol=1e-5)
    renamed = tmp_path / "sample"
    shutil.copytree(folder, renamed)
    with pytest.raises(SourceError, match="--intrinsics"):
        open_source(renamed)
    assert (
        next(open_source(renamed, intrinsics=SAMPLE_INTRINSICS).frames()).intrinsics
        == SAMPLE_INTRINSICS
    )


def test_the_scannet_reader_skips_lost_tracking(tmp_path):
    for name in ("depth", "pose", "intrinsic"):
        (tmp_path / name).mkdir()
    K = np.eye(4)
    K[:3, :3] = SAMPLE_K
    np.savetxt(tmp_path / "intrinsic" / "intrinsic_depth.txt", K)
    for n in range(N_FRAMES + 1):
        Image.fromarray(sample_depth_mm(n % N_FRAMES)).save(tmp_path / "depth" / f"{n}.png")
        # ScanNet's lost tracking
        pose = sample_pose(n) if n < N_FRAMES else np.full((4, 4), -np.inf)
        np.savetxt(tmp_path / "pose" / f"{n}.txt", pose)
    assert detect(tmp_path) == "scannet"
    source = open_source(tmp_path)
    frames = list(source.frames())
    assert source.skipped == {SKIP_NOT_RIGID: 1} and [f.agent_seq for f in frames] == [0, 1, 2]
    semantic_map = SemanticMap(voxel_size_m=VOXEL_SIZE_M)
    direct = SemanticMap(voxel_size_m=VOXEL_SIZE_M)
    for i, frame in enumerate(frames):
        # size from the depth image, camera from the 4x4
        assert frame.intrinsics == SAMPLE_INTRINSICS
        semantic_map.integrate(frame)
        direct.integrate(direct_frame(i))
    assert_same_voxels(semantic_map.voxel_state(), direct.voxel_state())


def write_own_layout(folder: Path, *, labels: bool) -> None:
    """The sample in tcsm's own layout, labelled near (< 1.5 m) and far when asked."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "intrinsics.json").write_text(json.dumps(SAMPLE_INTRINSICS.as_dict()))
    for i in range(N_FRAMES):
        depth = sample_depth_mm(i)
        Image.fromarray(depth).save(folder / f"view{i:03d}-depth.png")
        np.savetxt(folder / f"view{i:03d}-pose.txt", sample_pose(i))
        if labels:
            Image.fromarray(np.where(depth < 1500, 7, 9).astype(np.uint8)).save(
                folder / f"view{i:03d}-labels.png"
            )
    if labels:
        (folder / "labels.json").write_text(json.dumps({"7": "near", "9": "far"}))


def test_the_own_layout_with_labels_registers_them_as_the_maps(tmp_path):
    folder = tmp_path / "room"
    write_own_layout(folder, labels=True)
    assert detect(folder) == "folder"
    db = tmp_path / "room.db"
    result = tcsm("ingest", str(folder), "--map", "room", "--db", str(db), "--voxel-size-m", "0.1")
    assert result.returncode == 0, result.stderr
    state, labels = map_state(db, "room")
    by_name = {name: class_id for class_id, name in labels.items()}
    expected = SemanticMap(voxel_size_m=0.1)
    for i in range(N_FRAMES):
        depth = sample_depth_mm(i)
        ids = np.where(depth < 1500, by_name["near"], by_name["far"]).astype(np.uint16)
        expected.integrate(direct_frame(i, labels=ids))
    assert {"near", "far"} <= set(by_name)
    assert_same_voxels(state, expected.voxel_state())
    first = state.classes[:, 0]
    assert set(np.unique(first)) == {by_name["near"], by_name["far"], UNLABELED}
    # the voxels only depth edges reached hold geometry only (depth_edge_ratio): a few
    assert 0 < np.mean(first == UNLABELED) < 0.15


def test_a_label_map_file_names_classes_and_without_one_ids_are_named_class_id(tmp_path):
    folder = tmp_path / "room"
    write_own_layout(folder, labels=True)
    (folder / "labels.json").unlink()
    (tmp_path / "classes.txt").write_text("# id name\n7 near\n")
    label_map = LabelMap.from_file(tmp_path / "classes.txt")
    assert label_map == {7: "near"}
    table = label_map.translation({"near": 0})
    assert table[7] == 0 and table[9] == UNLABELED
    db = tmp_path / "room.db"
    result = tcsm(
        "ingest",
        str(folder),
        "--map",
        "room",
        "--db",
        str(db),
        "--label-map",
        str(tmp_path / "classes.txt"),
    )
    assert result.returncode == 0, result.stderr
    state, labels = map_state(db, "room")
    assert labels == {0: "near"} and set(np.unique(state.classes[:, 0])) == {0, UNLABELED}
    # Without any label map the class ids are kept, named class-<id>, and the summary says so.
    plain = tcsm("ingest", str(folder), "--map", "plain", "--db", str(db))
    assert plain.returncode == 0, plain.stderr
    assert (
        "warning: the recording's labels have no names (no --label-map, no labels.json): 2 class "
        "ids registered as class-7, class-9; give --label-map to name them"
    ) in plain.stdout
    state, labels = map_state(db, "plain")
    assert sorted(labels.values()) == ["class-7", "class-9"]
    # the labels, not dropped
    assert set(np.unique(state.classes[:, 0])) - {UNLABELED} == set(labels)


# ---------------------------------------------------------------------- bad recordings
def test_bad_recordings_are_refused_or_skipped_with_the_reason(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    refused = tcsm("ingest", str(empty), "--map", "m", "--db", str(tmp_path / "m.db"))
    assert (
        refused.returncode == 2
        and "empty folder" in refused.stderr
        and not (tmp_path / "m.db").exists()
    )
    missing = tcsm(
        "ingest", str(tmp_path / "nowhere"), "--map", "m", "--db", str(tmp_path / "m.db")
    )
    assert missing.returncode == 2 and "does not exist" in missing.stderr
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("hello")
    with pytest.raises(
        SourceError, match=r"no recording format tcsm knows; it reads rosbag2 .*tum .*3dmatch"
    ):
        detect(tmp_path / "junk")
    with pytest.raises(SourceError, match="unknown format 'bag'"):
        open_source(SAMPLE, "bag")

    folder = tmp_path / "room"
    write_own_layout(folder, labels=False)
    (folder / "view001-pose.txt").unlink()  # no pose: skipped
    (folder / "view002-pose.txt").write_text(" ".join(["2"] * 16))  # not rigid: skipped
    db = tmp_path / "room.db"
    result = tcsm("ingest", str(folder), "--map", "room", "--db", str(db))
    assert result.returncode == 0, result.stderr
    assert "1 frames into map room" in result.stdout
    assert f"skipped 2: 1 {SKIP_NO_POSE}, 1 {SKIP_NOT_RIGID}" in result.stdout
    # each reason with one example of its numbers
    assert (
        f"  {SKIP_NOT_RIGID}, for example {folder / 'view002-depth.png'}: T_W_S: last row must be "
        "[0, 0, 0, 1], got [2.0, 2.0, 2.0, 2.0]"
    ) in result.stdout
    # A recording none of whose frames gets in: a failure, saying why.
    for view in ("view000", "view002"):
        (folder / f"{view}-pose.txt").write_text(" ".join(["2"] * 16))
    nothing = tcsm("ingest", str(folder), "--map", "nothing", "--db", str(db))
    assert nothing.returncode == 1 and "written to map" not in nothing.stdout
    assert (
        f"no frame of {folder} got into map nothing (skipped: 1 {SKIP_NO_POSE}, 2 {SKIP_NOT_RIGID})"
        in nothing.stderr
    )

    (folder / "intrinsics.json").write_text(
        json.dumps({**SAMPLE_INTRINSICS.as_dict(), "width": 320})
    )
    wrong_size = tcsm("ingest", str(folder), "--map", "room", "--db", str(db))
    assert wrong_size.returncode == 2
    assert "view000-depth.png: depth is 640x480 but the intrinsics say 320x480" in wrong_size.stderr
    assert "a rerun once it is fixed goes on" in wrong_size.stderr


def test_unreadable_files_are_named_with_what_was_expected(tmp_path):
    write_own_layout(tmp_path, labels=False)
    Image.fromarray((sample_depth_mm(0) // 256).astype(np.uint8)).save(
        tmp_path / "view000-depth.png"
    )
    with pytest.raises(
        SourceError,
        match="view000-depth.png has 8 bits per pixel; depth images must be 16-bit integers or "
        "32-bit floats",
    ):
        next(open_source(tmp_path).frames())
    (tmp_path / "view000-depth.png").write_bytes(b"not a png")
    with pytest.raises(SourceError, match="view000-depth.png is not a readable image"):
        next(open_source(tmp_path).frames())
    Image.fromarray(sample_depth_mm(0)).save(tmp_path / "view000-depth.png")
    (tmp_path / "view001-pose.txt").write_text("1 0 0")
    with pytest.raises(
        SourceError, match="view001-pose.txt must hold a 4x4 matrix, found 3 numbers"
    ):
        list(open_source(tmp_path).frames())[1:]
    (tmp_path / "intrinsics.json").write_text(
        json.dumps({**SAMPLE_INTRINSICS.as_dict(), "depth_scale": "mm"})
    )
    with pytest.raises(SourceError, match="depth_scale must be a number > 0"):
        open_source(tmp_path)
    (tmp_path / "intrinsics.json").write_text(json.dumps({"fx": 500}))
    with pytest.raises(
        SourceError, match="must be a JSON object with cx, cy, fx, fy, height, width"
    ):
        open_source(tmp_path)


# ---------------------------------------------------------------------- the recording's world
def write_level_room(folder: Path, T_recording_world: np.ndarray) -> None:
    """Four level views of a 6 m x 4 m room (the simulator, z up), in tcsm's own layout, with
    their poses in a recording's world: `T_recording_world @ T_W_S`."""
    from test_sim import one_room

    from tcsm.agent.sim.simulator import CAMERA, BodyState, Simulator

    folder.mkdir(parents=True)
    (folder / "intrinsics.json").write_text(json.dumps(CAMERA.as_dict()))
    sim = Simulator(one_room())
    for k, yaw in enumerate((0.0, 1.6, 3.1, 4.7)):
        view = sim.render(BodyState(3.0, 2.0, yaw))
        Image.fromarray(np.round(view.depth_m * 1000).astype(np.uint16)).save(
            folder / f"view{k:03d}-depth.png"
        )
        np.savetxt(folder / f"view{k:03d}-pose.txt", T_recording_world @ view.T_W_S)


def floor_height_m(db: Path, map_id: str) -> float:
    """The height of the map's most populated voxel layer: the floor's, in a room seen level."""
    state, _ = map_state(db, map_id)
    layers, counts = np.unique(state.index[:, 2], return_counts=True)
    return float((layers[np.argmax(counts)] + 0.5) * VOXEL_SIZE_M)


@pytest.mark.parametrize("up", ["y-down", "y-up"])
def test_a_recording_whose_world_is_not_z_up_gets_its_floor_where_it_is_with_up(tmp_path, up):
    from tcsm.client.ingest import world_from_up

    level = tmp_path / "level"
    write_level_room(level, np.eye(4))
    turned = tmp_path / "turned"
    # the same room in a y-down / y-up world
    write_level_room(turned, np.linalg.inv(world_from_up(up)))
    db = tmp_path / "m.db"
    for folder, map_id, flags in [
        (level, "level", []),
        (turned, "turned", []),
        (turned, "up", ["--up", up]),
    ]:
        result = tcsm(
            "ingest",
            str(folder),
            "--map",
            map_id,
            "--db",
            str(db),
            "--voxel-size-m",
            str(VOXEL_SIZE_M),
            *flags,
        )
        assert result.returncode == 0, result.stderr
    assert abs(floor_height_m(db, "level")) < VOXEL_SIZE_M  # the floor at z = 0
    assert abs(floor_height_m(db, "up")) < VOXEL_SIZE_M
    assert abs(floor_height_m(db, "turned")) > 0.5  # without it the floor is a wall
    level_state, _ = map_state(db, "level")
    up_state, _ = map_state(db, "up")
    np.testing.assert_array_equal(up_state.index, level_state.index)  # the same map, layers and all
    # The same world given as a pose instead: 7 numbers (translation, quaternion xyzw).
    quaternion = Rotation.from_matrix(world_from_up(up)[:3, :3]).as_quat()
    result = tcsm(
        "ingest",
        str(turned),
        "--map",
        "pose",
        "--db",
        str(db),
        "--voxel-size-m",
        str(VOXEL_SIZE_M),
        "--world-from-recording",
        " ".join(["0", "0", "0", *map(str, quaternion)]),
    )
    assert result.returncode == 0, result.stderr
    assert abs(floor_height_m(db, "pose")) < VOXEL_SIZE_M
    refused = tcsm(
        "ingest", str(turned), "--map", "bad", "--db", str(db), "--world-from-recording", "1 2 3"
    )
    assert (
        refused.returncode == 2
        and "takes 16 numbers (a 4x4) or 7 (tx ty tz qx qy qz qw), got 3" in refused.stderr
    )


def test_pgm_and_float_depth_with_a_trajectory_file_give_the_map_of_the_png_frames(tmp_path):
    """tcsm's own layout in the other forms real data comes in: 16-bit PGM, 32-bit float TIFF in
    metres, and a TUM-style trajectory.txt (stamp tx ty tz qx qy qz qw) instead of pose files."""
    png = tmp_path / "png"
    write_own_layout(png, labels=False)
    stamps = [1305031102.175 + 0.1 * i for i in range(N_FRAMES)]
    for kind in ("pgm", "tiff"):
        folder = tmp_path / kind
        folder.mkdir()
        (folder / "intrinsics.json").write_text(json.dumps(SAMPLE_INTRINSICS.as_dict()))
        rows = []
        for i, stamp in enumerate(stamps):
            depth = sample_depth_mm(i)
            image = (
                Image.fromarray(depth)
                if kind == "pgm"
                else Image.fromarray(depth.astype(np.float32) / 1000.0)
            )
            image.save(folder / f"{stamp:.6f}-depth.{kind}")
            T = sample_pose(i)
            quaternion = Rotation.from_matrix(T[:3, :3]).as_quat()
            rows.append(" ".join(f"{v:.9f}" for v in [stamp + 0.004, *T[:3, 3], *quaternion]))
        (folder / "trajectory.txt").write_text(
            "# timestamp tx ty tz qx qy qz qw\n" + "\n".join(rows) + "\n"
        )
    db = tmp_path / "m.db"
    for kind in ("png", "pgm", "tiff"):
        result = tcsm(
            "ingest", str(tmp_path / kind), "--map", kind, "--db", str(db), "--voxel-size-m", "0.05"
        )
        assert result.returncode == 0, result.stderr
        assert f"{N_FRAMES} frames into map {kind}" in result.stdout
    png_state, _ = map_state(db, "png")
    for kind in ("pgm", "tiff"):
        state, _ = map_state(db, kind)
        # the same voxels; a float metre rounds back to the millimetre for a handful of face points
        ours, theirs = {tuple(i) for i in state.index}, {tuple(i) for i in png_state.index}
        assert len(ours ^ theirs) <= 1e-3 * len(theirs)


def test_7scenes_pixels_without_a_reading_are_not_points_at_65_m(tmp_path):
    # 7-Scenes writes 65535 where the Kinect had no reading (the sample's copy has them as 0): a
    # sequence with them, as the dataset ships it.
    sequence = tmp_path / "seq-01"
    sequence.mkdir()
    shutil.copy(SEVEN_SCENES / "camera-intrinsics.txt", tmp_path)
    raw = np.asarray(Image.open(SEVEN_SCENES / "seq-01" / "frame-000900.depth.png")).copy()
    raw[raw == 0] = 65535
    Image.fromarray(raw).save(sequence / "frame-000000.depth.png")
    shutil.copy(
        SEVEN_SCENES / "seq-01" / "frame-000900.pose.txt", sequence / "frame-000000.pose.txt"
    )
    (frame,) = open_source(tmp_path, max_depth_m=100.0).frames()
    assert (raw == 65535).sum() > 10_000 and not frame.valid_mask()[raw == 65535].any()
    (kept,) = open_source(tmp_path, max_depth_m=100.0, invalid_depth=1).frames()
    # another invalid value given: 65535 is a reading again
    assert kept.valid_mask()[raw == 65535].all()

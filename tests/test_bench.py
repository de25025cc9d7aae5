"""`tcsm bench` end to end on a tiny configuration (the real CLI, renderer, map and reference), and
its frames: the simulator's camera touring its apartment, through its noise model."""

from __future__ import annotations

import json
import subprocess
import sys

import needs
import numpy as np
import pytest

from tcsm.agent.nav.tour import camera_tour
from tcsm.agent.sim.scene import CATEGORIES
from tcsm.agent.sim.simulator import CAMERA, camera_pose
from tcsm.schemas import UNLABELED


@pytest.fixture(scope="module")
def house():
    from tcsm.bench.frames import bench_house

    return bench_house(seed=0)


def first_frames(house, n):
    from tcsm.bench.frames import frame_stream

    stream = frame_stream(house)
    return [next(stream) for _ in range(n)]


def test_bench_cli_writes_a_row_per_voxel_size(tmp_path):
    out = tmp_path / "bench.json"
    result = subprocess.run(
        [
            "tcsm",
            "bench",
            "--voxel-sizes",
            "0.1,0.25",
            "--max-frames",
            "3",
            "--reference-frames",
            "1",
            "--flat-voxels",
            "0",
            "--store-dir",
            str(tmp_path),
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert [row["voxel_size_m"] for row in report["rows"]] == [0.1, 0.25]
    for row in report["rows"]:
        assert row["frames"] == 3 and row["voxels"] > 100
        assert row["target_voxels"] == (
            49_000 if row["voxel_size_m"] == 0.1 else round(476 / 0.25**2)
        )
        assert 0 < row["update_ms_median"] <= row["update_ms_p90"]
        assert row["bytes_per_voxel"] > 20
        assert row["reference_frames"] == 1 and row["reference_ratio"] > 1
        assert row["semantic_query_voxels"] > 0
        assert 0 < row["block_payload_bytes_per_voxel"] < row["bytes_per_voxel"]
        assert row["reload_blocks_s"] > 0
    assert report["flatness"] is None
    for row in report["store"]:
        assert (
            row["frames"] == 3
            and row["durable_frames_per_s"] > 0
            and row["restart_voxels"] == row["voxels"]
        )
        assert (
            0 < row["file_bytes_per_voxel"]
            and (tmp_path / f"store-{row['voxel_size_m']:.2f}.db").exists()
        )
    assert "| 0.10 m | 3 |" in result.stdout and f"results written to {out}" in result.stderr


def test_flatness_check_builds_the_large_map_from_copies(house):
    from tcsm.bench.map import bench_flatness, bench_voxel_size

    _, built = bench_voxel_size(
        house, 0.1, max_frames=3, reference_frames=0, query_repeats=1, progress=False
    )
    flat = bench_flatness(
        house,
        built,
        small_voxels=2_000,
        large_voxels=3 * built.n_voxels,
        probe_frames=2,
        progress=False,
    )
    assert flat["small_map_voxels"] >= 2_000
    assert flat["large_map_voxels"] >= 3 * built.n_voxels
    assert flat["small_map_update_ms_median"] > 0 and flat["ratio"] > 0


def test_bench_refuses_bad_options_with_a_message():
    for args, message in (
        (["--max-frames", "0"], "must be >= 1"),
        (["--voxel-sizes", "0.05,x"], "numbers"),
        (["--voxel-sizes", "3"], "[0.005, 1] metres"),
    ):
        result = subprocess.run(
            ["tcsm", "bench", *args], capture_output=True, text=True, timeout=60, check=False
        )
        assert result.returncode == 2 and message in result.stderr, result.stderr


def test_frames_are_the_simulators_camera_on_its_tour_through_its_noise_model(house):
    from tcsm.bench.frames import MAP_OFFSET_FROM_SIM_M, bench_house

    simulator = house.simulator
    tour = camera_tour(simulator.scene, simulator.grid, seed=0)
    frames = first_frames(house, 3)
    again = first_frames(bench_house(seed=0), 3)
    for k, (frame, other) in enumerate(zip(frames, again, strict=True)):
        for name in ("depth", "labels", "confidences", "T_W_S"):
            np.testing.assert_array_equal(getattr(frame, name), getattr(other, name))
        assert frame.intrinsics == CAMERA and frame.agent_id == "bench" and frame.agent_seq == k
        assert frame.depth.dtype == np.float32 and frame.depth.shape == (480, 640)
        assert frame.labels.dtype == np.uint16 and frame.confidences.dtype == np.float32
        T_sim = camera_pose(*tour[k])
        np.testing.assert_allclose(frame.T_W_S[:3, :3], T_sim[:3, :3])
        np.testing.assert_allclose(frame.T_W_S[:3, 3], T_sim[:3, 3] + MAP_OFFSET_FROM_SIM_M)
        valid = frame.depth > 0
        assert valid.mean() > 0.9  # a closed flat: nearly every pixel sees something within 10 m
        assert frame.depth[valid].min() >= 0.1 and frame.depth.max() <= 10.0
        assert np.all(frame.labels[~valid] == UNLABELED) and np.all(
            frame.confidences[~valid] == 0.0
        )
        labelled = frame.labels != UNLABELED
        assert np.all(frame.labels[labelled] < len(CATEGORIES))
        assert 0.0 <= frame.confidences.min() and frame.confidences.max() <= 1.0
        # the noise model's confidences, not the ground truth's certainty
        assert frame.confidences[labelled].mean() < 0.99
    other_seed = first_frames(bench_house(seed=1), 1)[0]
    assert not np.array_equal(other_seed.depth, frames[0].depth)


def test_stream_goes_on_with_the_next_tour(house, monkeypatch):
    import tcsm.bench.frames as bench_frames

    tours = {}

    def short_tour(scene, grid, seed):
        tours[seed] = camera_tour(scene, grid, seed)[:2]
        return tours[seed]

    monkeypatch.setattr(bench_frames, "camera_tour", short_tour)
    stream = bench_frames.frame_stream(house)
    frames = [next(stream) for _ in range(5)]
    expected = [tours[0][0], tours[0][1], tours[1][0], tours[1][1], tours[2][0]]
    for frame, (x, y, _) in zip(frames, expected, strict=True):
        np.testing.assert_allclose(
            frame.T_W_S[:2, 3], np.array([x, y]) + bench_frames.MAP_OFFSET_FROM_SIM_M[:2]
        )
    assert [f.agent_seq for f in frames] == list(range(5))


def test_bench_peers_runs_open3d_beside_tcsm_on_the_real_frames(tmp_path):
    # Real Kinect frames (tests/data/3dmatch-sample), tcsm and Open3D's two voxel maps in one run.
    needs.module("open3d", "pip install -e '.[test]'")
    out = tmp_path / "peers.json"
    result = subprocess.run(
        [
            "tcsm",
            "bench",
            "--peers",
            "--frames",
            "real",
            "--passes",
            "1",
            "--voxel-sizes",
            "0.1",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    (row,) = json.loads(out.read_text())["frames"]
    assert (row["stream"], row["frames"], row["passes"], row["voxel_size_m"]) == ("real", 3, 1, 0.1)
    systems = {"tcsm", "VoxelBlockGrid", "ScalableTSDFVolume"}
    assert (
        set(row["ms_per_frame"])
        == set(row["extract_ms"])
        == set(row["what_each_computes"])
        == systems
    )
    assert all(ms > 0 for ms in row["ms_per_frame"].values())
    # every system fused the frames: tcsm's voxels, VoxelBlockGrid's blocks (real depth, 0.1-4 m)
    assert row["sizes"]["tcsm"]["voxels"] > 500 and row["sizes"]["VoxelBlockGrid"]["blocks"] > 10
    assert row["sizes"]["tcsm"]["map_bytes"] > 0 and row["sizes"]["VoxelBlockGrid"]["map_bytes"] > 0
    assert row["sizes"]["VoxelBlockGrid"]["points_extracted"] > 0.5 * row["sizes"]["tcsm"]["voxels"]
    # a peer is compared only if it fused the frames (Open3D 0.20's ScalableTSDFVolume keeps almost
    # nothing)
    assert set(row["ratios"]) | set(row["empty_peers"]) == {"VoxelBlockGrid", "ScalableTSDFVolume"}
    assert "VoxelBlockGrid" in row["ratios"]
    for name, ratio in row["ratios"].items():
        assert ratio["ms_per_frame"] == pytest.approx(
            row["ms_per_frame"]["tcsm"] / row["ms_per_frame"][name]
        )
        assert ratio["extract"] > 0
    # the bound is one of tcsm's passes
    assert row["key_bound_ms"] > 0 and row["tcsm_over_key_bound"] > 1
    creation = row["creation"]
    assert (
        creation["voxels_created"] > 500
        and creation["creating_ms"] > 0
        and creation["existing_ms"] > 0
    )
    assert (
        "| real, 3 frames x 1 | 0.10 m |" in result.stdout
        and "What each computes:" in result.stdout
    )


def test_bench_peers_without_open3d_says_how_to_install_it(tmp_path):
    # open3d made unimportable in the child: the command stops at once and names the extra.
    code = (
        "import sys; sys.modules['open3d'] = None; from tcsm.schemas.cli import main; "
        "sys.exit(main(['bench', '--peers', '--frames', 'real']))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode == 1
    assert (
        "Open3D is not installed" in result.stderr and "pip install 'tcsm[peers]'" in result.stderr
    )
    missing = subprocess.run(
        ["tcsm", "bench", "--frames", "real", "--real-frames", str(tmp_path / "nothing")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert (
        missing.returncode == 1
        and "no real frames at" in missing.stderr
        and "--real-frames" in missing.stderr
    )


def test_real_frames_carry_labels_that_follow_the_world_not_the_image():
    # The stand-in segmentation: a point's class is its 0.4 m world cube's, the same in every frame.
    from tcsm.bench.peers import REAL_CLASSES, real_frames
    from tcsm.schemas.camera import backproject

    frames = real_frames()
    assert len(frames) == 3 and all(f.max_depth_m == 4.0 and f.min_depth_m == 0.1 for f in frames)
    by_cube: dict = {}
    for frame in frames:
        points_W = backproject(frame.depth_m(), frame.intrinsics, frame.T_W_S)
        valid = frame.valid_mask()
        cubes = np.floor(points_W[valid] / 0.4).astype(np.int64)
        for cube, label in zip(
            map(tuple, cubes[::97].tolist()), frame.labels[valid][::97].tolist(), strict=True
        ):
            assert by_cube.setdefault(cube, label) == label
    assert 4 <= len(set(by_cube.values())) <= REAL_CLASSES


def test_bench_readers_measures_ingest_beside_eight_heavy_readers_with_and_without_admission(
    tmp_path,
):
    from tcsm.bench.readers import bench_readers, format_readers

    # 300k voxels against a budget shrunk to 400k: two heavy readers at a time, the rest wait.
    row = bench_readers(tmp_path, target_voxels=300_000, probes=6, max_voxels_in_flight=400_000)
    assert row["voxels"] >= 300_000 and [run["admission"] for run in row["runs"]] == [False, True]
    for run in row["runs"]:
        for name in ("rest", "zenoh"):
            assert run[f"{name} idle"]["n"] == run[f"{name} loaded"]["n"] == 3
        assert set(run["outcomes"]) == {"rest layers", "rest topdown", "zenoh layers"}
        assert set().union(*run["outcomes"].values()) <= {"ok", "503"}
    off, on = row["runs"]
    assert off["refused_per_s"] == 0  # without admission nobody is refused
    assert on["answered_per_s"] > 0
    text = format_readers(row)
    assert "| on | zenoh |" in text and "| off | rest |" in text


@pytest.mark.slow
def test_bench_fleet_capacity_finds_the_rate_that_holds_and_splits_the_time_by_stage(
    house, tmp_path
):
    from tcsm.bench.capacity import STAGES, format_capacity, run_capacity

    # Tiny and bounded: 1 and 2 agents, 1 s trials from 2 obs/s, doubling to at most 8.
    row = run_capacity(
        house,
        tmp_path,
        agents=(1, 2),
        trial_s=1.0,
        start_rate_hz=2,
        max_rate_hz=8,
        refine=1,
        disk_probe_appends=20,
    )
    disk = row["disk"]
    assert disk["appends"] == 20 and 0 <= disk["over_limit"] <= 20
    assert 0 < disk["fdatasync_p50_ms"] <= disk["fdatasync_p99_ms"] <= disk["fdatasync_max_ms"]
    assert disk["over_limit"] == 0 or disk["fdatasync_max_ms"] > 100
    assert not list(tmp_path.glob("disk-probe*"))  # the probe's file is gone
    configurations = {(c["transport"], c["kind"], c["agents"]): c for c in row["configurations"]}
    assert set(configurations) == {
        (t, k, n) for t in ("rest", "zenoh") for k in ("frame", "voxels") for n in (1, 2)
    }
    # each configuration on a server of its own: its own database
    assert {path.stem for path in tmp_path.glob("*.db")} == {
        f"capacity-{t}-{k}-{n}" for t, k, n in configurations
    }
    for c in configurations.values():
        # two loops at once take at least about one loop's time, at most about two (one core)
        assert 0.8 < c["cpu_pair_ratio"] < 2.6
        assert 1 <= len(c["trials"]) <= 4  # 2, 4, 8 and one bisection at most
        for trial in c["trials"]:
            assert trial["sent"] >= 1 and trial["lost"] >= 0 and trial["refused"] == 0
            expected = (
                trial["acknowledged"] == trial["sent"]
                and trial["p99_ms"] < 100
                and not trial["gave_up"]
            )
            assert trial["holds"] == expected
            # commits slower than the limit: at most the trial's commits (one per observation)
            assert 0 <= trial["slow_commits"] <= trial["sent"] + 1
        best = c["at_capacity"]
        if best is None:
            continue  # a loaded CI machine may hold no rate; the others still say why
        assert c["capacity_hz"] == max(t["rate_hz"] for t in c["trials"] if t["holds"])
        assert best["acknowledged"] == best["sent"] and best["p99_ms"] < 100
        stages = best["stages_ms"]
        assert set(STAGES) <= set(stages) and stages["reduce"] > 0 and stages["commit"] > 0
        assert stages["wait"] >= stages["log"] + stages["commit"] + stages["apply"] - 1e-6
        assert best["server_cores"] > 0
        # a commit holds the observations waiting for it: at most one per agent (each waits)
        assert 1.0 <= best["observations_per_commit"] <= c["agents"]
    held = [c for c in configurations.values() if c["at_capacity"] is not None]
    assert len(held) >= len(configurations) // 2, format_capacity(row)
    # a frame is reduced on the server, a voxel observation was reduced on the robot
    frame, voxels = configurations[("rest", "frame", 1)], configurations[("rest", "voxels", 1)]
    if frame["at_capacity"] and voxels["at_capacity"]:
        assert (
            frame["at_capacity"]["stages_ms"]["reduce"]
            > voxels["at_capacity"]["stages_ms"]["reduce"]
        )
    text = format_capacity(row)
    assert "| zenoh | voxels | 2 |" in text and "The store's disk: fdatasync" in text
    failed = [t for c in configurations.values() for t in c["trials"] if not t["holds"]]
    if failed:  # the lowest failing rate of a configuration, with its p99 and slow commits
        assert "obs/s: " in text

"""`tcsm bench` end to end on a tiny configuration: the real CLI, renderer, map and reference."""

from __future__ import annotations

import json
import subprocess


def test_bench_cli_writes_a_row_per_voxel_size(tmp_path):
    out = tmp_path / "bench.json"
    result = subprocess.run(
        ["tcsm", "bench", "--voxel-sizes", "0.1,0.25", "--max-frames", "3", "--reference-frames", "1",
         "--flat-voxels", "0", "--store-dir", str(tmp_path), "--json", str(out)],
        capture_output=True, text=True, timeout=600, check=False,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert [row["voxel_size_m"] for row in report["rows"]] == [0.1, 0.25]
    for row in report["rows"]:
        assert row["frames"] == 3 and row["voxels"] > 100
        assert row["target_voxels"] == (49_000 if row["voxel_size_m"] == 0.1 else round(476 / 0.25**2))
        assert 0 < row["update_ms_median"] <= row["update_ms_p90"]
        assert row["bytes_per_voxel"] > 20
        assert row["reference_frames"] == 1 and row["reference_ratio"] > 1
        assert row["semantic_query_voxels"] > 0
        assert 0 < row["block_payload_bytes_per_voxel"] < row["bytes_per_voxel"]
        assert row["reload_blocks_s"] > 0
    assert report["flatness"] is None
    for row in report["store"]:
        assert row["frames"] == 3 and row["durable_frames_per_s"] > 0 and row["restart_voxels"] == row["voxels"]
        assert 0 < row["file_bytes_per_voxel"] and (tmp_path / f"store-{row['voxel_size_m']:.2f}.db").exists()
    assert "| 0.10 m | 3 |" in result.stdout and f"results written to {out}" in result.stderr


def test_flatness_check_builds_the_large_map_from_copies():
    from tcsm.bench.map import bench_flatness, bench_voxel_size
    from tcsm.server.bench_scene import bench_scene

    scene = bench_scene(copies=1, seed=0)
    _, built = bench_voxel_size(scene, 0.1, max_frames=3, reference_frames=0, query_repeats=1, progress=False)
    flat = bench_flatness(scene, built, small_voxels=2_000, large_voxels=3 * built.n_voxels, probe_frames=2,
                          progress=False)
    assert flat["small_map_voxels"] >= 2_000
    assert flat["large_map_voxels"] >= 3 * built.n_voxels
    assert flat["small_map_update_ms_median"] > 0 and flat["ratio"] > 0


def test_bench_refuses_bad_options_with_a_message():
    for args, message in ((["--max-frames", "0"], "must be >= 1"), (["--voxel-sizes", "0.05,x"], "numbers"),
                          (["--voxel-sizes", "3"], "[0.005, 1] metres")):
        result = subprocess.run(["tcsm", "bench", *args], capture_output=True, text=True, timeout=60, check=False)
        assert result.returncode == 2 and message in result.stderr, result.stderr

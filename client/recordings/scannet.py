"""The `scannet` format: a ScanNet scene exported by its SensReader (`depth/`, `pose/`,
`intrinsic/`)."""

from __future__ import annotations

from pathlib import Path

from tcsm.client.recordings.base import (
    MILLIMETRES_PER_M,
    FolderSource,
    FrameFiles,
    SourceOptions,
    numbered,
    pose_file,
    read_matrix,
)


def looks_like_scannet(path: Path) -> bool:
    return all((path / name).is_dir() for name in ("depth", "pose", "intrinsic"))


def open_scannet(path: Path, options: SourceOptions) -> FolderSource:
    """A ScanNet export (the SensReader's `depth/N.png`, `pose/N.txt`,
    `intrinsic/intrinsic_depth.txt`). Poses of lost tracking (ScanNet writes -inf) are not rigid
    transforms: skipped and counted."""
    K_file = path / "intrinsic" / "intrinsic_depth.txt"
    matrix = None
    if options.intrinsics is None:
        matrix = (read_matrix(K_file, (4, 4), what="depth camera matrix"), K_file)
    files = [
        FrameFiles(index=n, depth=depth, pose=pose_file(path / "pose" / f"{n}.txt"))
        for n, depth in numbered((path / "depth").iterdir(), r"(\d+)\.png")
    ]
    return FolderSource(
        "scannet", path, files, None, MILLIMETRES_PER_M, options, camera_matrix=matrix
    )

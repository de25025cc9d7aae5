"""The `tum` format: a TUM RGB-D sequence (`depth.txt`, `groundtruth.txt`, `depth/*.png` at 5000
units per metre)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from tcsm.client.recordings.base import (
    TUM_MAX_POSE_GAP_S,
    FolderSource,
    FrameFiles,
    SourceError,
    SourceOptions,
    nearest_pose,
    read_intrinsics_json,
    text_rows,
)
from tcsm.schemas.camera import Intrinsics

TUM_DEPTH_SCALE = 5000.0  # TUM RGB-D: "the depth images are scaled by a factor of 5000"
# TUM's published intrinsics of its three Kinects (the depth images are registered to the colour
# camera, so these are the depth's too):
# https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}


def looks_like_tum(path: Path) -> bool:
    return (path / "depth.txt").is_file()


def open_tum(path: Path, options: SourceOptions) -> FolderSource:
    """A TUM RGB-D sequence: `depth.txt` (stamp, file), `groundtruth.txt` (stamp tx ty tz qx qy qz
    qw, the colour camera's optical frame in the world), depth scaled by 5000 per metre. Each depth
    image takes the ground-truth pose nearest its stamp; none within 0.02 s: skipped and counted.
    Intrinsics: `intrinsics.json` in the folder, --intrinsics, or TUM's published ones of the
    freiburg1/2/3 camera named in the folder's name."""
    try:
        depth_rows = [(float(s), path / name) for s, name in text_rows(path / "depth.txt", 2)]
        truth = np.array(text_rows(path / "groundtruth.txt", 8), dtype=np.float64).reshape(-1, 8)
    except ValueError as error:
        raise SourceError(f"{path}: a stamp or pose is not a number: {error}") from None
    truth = truth[np.argsort(truth[:, 0], kind="stable")]
    intrinsics = None
    if (path / "intrinsics.json").exists():
        intrinsics = read_intrinsics_json(path / "intrinsics.json")
    elif options.intrinsics is None:
        camera = re.search(r"freiburg[123]", path.resolve().name)
        if not camera:
            raise SourceError(
                f"{path}: no intrinsics.json and the folder's name names no TUM "
                "camera (freiburg1, 2 or 3); give --intrinsics FILE"
            )
        fx, fy, cx, cy = TUM_INTRINSICS[camera.group(0)]
        intrinsics = Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=640, height=480)
    reason = f"no ground-truth pose within {TUM_MAX_POSE_GAP_S} s of the depth stamp"
    files = [
        FrameFiles(index=i, depth=depth, pose=nearest_pose(truth, stamp), stamp_s=stamp)
        for i, (stamp, depth) in enumerate(depth_rows)
    ]
    return FolderSource(
        "tum", path, files, intrinsics, TUM_DEPTH_SCALE, options, no_pose_reason=reason
    )

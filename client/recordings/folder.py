"""The `folder` format: tcsm's own layout (docs/DATA.md "Getting real data in"), for a recording no
dataset format describes: `intrinsics.json`, per frame `NAME-depth.png` and `NAME-pose.txt` (or
one `trajectory.txt`), optionally `NAME-labels.png` and `labels.json`."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from tcsm.client.recordings.base import (
    MILLIMETRES_PER_M,
    SKIP_NO_POSE,
    TUM_MAX_POSE_GAP_S,
    FolderSource,
    FrameFiles,
    LabelMap,
    SourceError,
    SourceOptions,
    nearest_pose,
    pose_file,
    read_intrinsics_json,
    text_rows,
)

OWN_DEPTH = r"(.+)-depth\.(png|pgm|tiff?)"
OWN_TRAJECTORY = "trajectory.txt"


def looks_like_folder(path: Path) -> bool:
    return (path / "intrinsics.json").is_file() and any(
        re.fullmatch(OWN_DEPTH, p.name) for p in path.iterdir()
    )


def _depth_scale(path: Path) -> float:
    """intrinsics.json's "depth_scale" (depth units per metre), millimetres without one."""
    scale = json.loads((path / "intrinsics.json").read_text()).get("depth_scale", MILLIMETRES_PER_M)
    if (
        isinstance(scale, bool)
        or not isinstance(scale, (int, float))
        or not (math.isfinite(scale) and scale > 0)
    ):
        raise SourceError(
            f"{path / 'intrinsics.json'}: depth_scale must be a number > 0 (depth "
            f"units per metre), got {scale!r}"
        )
    return float(scale)


def _trajectory(path: Path) -> np.ndarray | None:
    """trajectory.txt's rows (stamp tx ty tz qx qy qz qw) sorted by stamp; None without one."""
    if not (path / OWN_TRAJECTORY).exists():
        return None
    try:
        trajectory = np.array(text_rows(path / OWN_TRAJECTORY, 8), dtype=np.float64).reshape(-1, 8)
    except ValueError as error:
        raise SourceError(
            f"{path / OWN_TRAJECTORY}: a stamp or pose is not a number: {error}"
        ) from None
    return trajectory[np.argsort(trajectory[:, 0], kind="stable")]


def open_folder(path: Path, options: SourceOptions) -> FolderSource:
    """tcsm's folder layout (docs/DATA.md "Getting real data in"): `intrinsics.json`, per frame
    `NAME-depth.png` (16-bit, millimetres unless intrinsics.json says "depth_scale"),
    `NAME-pose.txt` (4x4 T_W_S) and optionally `NAME-labels.png` (8- or 16-bit class ids named by
    `labels.json`); frames in the order of NAME."""
    intrinsics = read_intrinsics_json(path / "intrinsics.json")
    scale = _depth_scale(path)
    trajectory = _trajectory(path)
    files = []
    for depth in sorted(p for p in path.iterdir() if re.fullmatch(OWN_DEPTH, p.name)):
        name = re.fullmatch(OWN_DEPTH, depth.name).group(1)
        labels = path / f"{name}-labels.png"
        if trajectory is None:
            pose, stamp_s = pose_file(path / f"{name}-pose.txt"), None
        else:
            try:
                stamp_s = float(name)
            except ValueError:
                raise SourceError(
                    f"{depth}: with a {OWN_TRAJECTORY}, a frame's NAME is its stamp "
                    f"in seconds (as the trajectory's first column), got {name!r}"
                ) from None
            pose = nearest_pose(trajectory, stamp_s)
        files.append(
            FrameFiles(
                index=len(files),
                depth=depth,
                pose=pose,
                labels=labels if labels.exists() else None,
                stamp_s=stamp_s,
            )
        )
    label_map = None
    if (path / "labels.json").exists():
        label_map = LabelMap.from_file(path / "labels.json")
    reason = (
        SKIP_NO_POSE
        if trajectory is None
        else f"no pose of {OWN_TRAJECTORY} within {TUM_MAX_POSE_GAP_S} s of the frame's stamp"
    )
    return FolderSource(
        "folder",
        path,
        files,
        intrinsics,
        scale,
        options,
        label_map=label_map,
        no_pose_reason=reason,
    )

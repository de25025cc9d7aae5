"""The `3dmatch` format: 7-Scenes and 3DMatch recordings (Kinect frames fused by KinectFusion):
`camera-intrinsics.txt` and `[seq-XX/]frame-XXXXXX.depth.png` with `frame-XXXXXX.pose.txt`."""

from __future__ import annotations

from pathlib import Path

from tcsm.client.recordings.base import (
    MILLIMETRES_PER_M,
    FolderSource,
    FrameFiles,
    SourceError,
    SourceOptions,
    numbered,
    pose_file,
    read_matrix,
)

SEVEN_SCENES_DEPTH = r"frame-(\d+)\.depth\.png"
SEVEN_SCENES_INVALID_DEPTH = 65535
CAMERA_FILE = "camera-intrinsics.txt"


def _threedmatch_sequences(path: Path) -> list[Path]:
    if any(path.glob("frame-*.depth.png")):
        return [path]
    return sorted(p for p in path.glob("seq-*") if p.is_dir() and any(p.glob("frame-*.depth.png")))


def looks_like_3dmatch(path: Path) -> bool:
    return path.is_dir() and bool(_threedmatch_sequences(path))


def open_3dmatch(path: Path, options: SourceOptions) -> FolderSource:
    """A 3DMatch scene (`camera-intrinsics.txt` and `seq-XX/frame-XXXXXX.{depth.png,pose.txt}`) or
    one of its sequences, or a 7-Scenes sequence with a camera-intrinsics.txt written beside it.
    The frames of every sequence in order; agent_seq runs on across sequences."""
    sequences = _threedmatch_sequences(path)
    K_file = next(
        (p / CAMERA_FILE for p in (path, path.parent) if (p / CAMERA_FILE).exists()), None
    )
    if K_file is None and options.intrinsics is None:
        raise SourceError(
            f"no camera-intrinsics.txt in {path} or its parent (3DMatch keeps one "
            "per scene; for a 7-Scenes sequence write one: '585 0 320 / 0 585 240 / "
            "0 0 1', or give --intrinsics)"
        )
    files = []
    for sequence in sequences:
        for _, depth in numbered(sequence.iterdir(), SEVEN_SCENES_DEPTH):
            pose = depth.with_name(depth.name.replace(".depth.png", ".pose.txt"))
            files.append(FrameFiles(index=len(files), depth=depth, pose=pose_file(pose)))
    matrix = (read_matrix(K_file, (3, 3), what="camera matrix"), K_file) if K_file else None
    # 7-Scenes writes 65535 where the Kinect had no reading (0 in 3DMatch's own frames)
    return FolderSource(
        "3dmatch",
        path,
        files,
        None,
        MILLIMETRES_PER_M,
        options,
        camera_matrix=matrix,
        invalid_depth=SEVEN_SCENES_INVALID_DEPTH,
    )

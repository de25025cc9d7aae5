"""The format table: each row names a recording format, how to recognise a path of it and how to
open it. `detect(path)` takes the first row that recognises the path, `open_source` opens it;
adding a format is a reader module and a row here (or `register_format` at run time).

    source = open_source("rgbd_dataset_freiburg1_xyz")     # the format is detected from the path
    for frame in source.frames():                            # tcsm.schemas.Frame, geometry only
        client.post_frame("office", frame)
    source.skipped                                           # Counter: reason -> frames skipped
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tcsm.client.recordings.base import Source, SourceError, SourceOptions
from tcsm.client.recordings.folder import looks_like_folder, open_folder
from tcsm.client.recordings.scannet import looks_like_scannet, open_scannet
from tcsm.client.recordings.sevenscenes import looks_like_3dmatch, open_3dmatch
from tcsm.client.recordings.tum import looks_like_tum, open_tum


@dataclass(frozen=True)
class Format:
    """A recording format: `looks_like(path)` recognises it, `open(path, options)` reads it."""

    looks_like: Callable[[Path], bool]
    open: Callable[[Path, SourceOptions], Source]
    description: str


# The ROS bag reader is imported when the table asks it about a path, not with this module: it
# imports tcsm.client.ros.messages, which imports tcsm.client.recordings.base, so importing it
# from here would make this package's __init__ import tcsm.client.ros.messages, and a program
# that imports tcsm.client.ros.messages first would find it half-initialised. (It imports
# rosbags itself only when a bag is opened.)
def _looks_like_rosbag(path: Path) -> bool:
    from tcsm.client.recordings.rosbag import is_rosbag

    return is_rosbag(path)


def _open_rosbag(path: Path, options: SourceOptions) -> Source:
    from tcsm.client.recordings.rosbag import open_rosbag

    return open_rosbag(path, options)


# In detection order: the first format that recognises a path reads it. The ROS bag first (a bag
# folder holds no depth PNGs, so the order only matters for speed).
FORMATS: dict[str, Format] = {
    "rosbag2": Format(
        _looks_like_rosbag,
        _open_rosbag,
        "ROS bag: a rosbag2 .db3 or .mcap file, a bag folder with metadata.yaml, or "
        "a ROS 1 .bag; depth, camera info, /tf, /tf_static (tcsm.client.recordings.rosbag)",
    ),
    "tum": Format(
        looks_like_tum,
        open_tum,
        "TUM RGB-D: depth.txt, groundtruth.txt, depth/*.png (5000 per metre)",
    ),
    "3dmatch": Format(
        looks_like_3dmatch,
        open_3dmatch,
        "7-Scenes / 3DMatch: camera-intrinsics.txt, [seq-XX/]frame-XXXXXX.depth.png + .pose.txt",
    ),
    "scannet": Format(
        looks_like_scannet, open_scannet, "ScanNet export: depth/, pose/, intrinsic/"
    ),
    "folder": Format(
        looks_like_folder,
        open_folder,
        "tcsm's layout: intrinsics.json, NAME-depth.png, NAME-pose.txt "
        "[, NAME-labels.png, labels.json]",
    ),
}


def register_format(name: str, fmt: Format, *, before: str | None = None) -> None:
    """Add a format to the table (detected before `before`, or last)."""
    rows = [(k, v) for k, v in FORMATS.items() if k != name]
    at = next((i for i, (k, _) in enumerate(rows) if k == before), len(rows))
    rows.insert(at, (name, fmt))
    FORMATS.clear()
    FORMATS.update(rows)


def detect(path: str | Path) -> str:
    """The name of the format of the recording at `path`, or SourceError listing what is known."""
    path = Path(path)
    if not path.exists():
        raise SourceError(f"{path} does not exist")
    for name, fmt in FORMATS.items():
        if fmt.looks_like(path):
            return name
    if path.is_dir() and not any(path.iterdir()):
        raise SourceError(f"{path} is an empty folder: there is nothing to ingest")
    known = "; ".join(f"{name} ({fmt.description})" for name, fmt in FORMATS.items())
    raise SourceError(f"{path} is no recording format tcsm knows; it reads {known}")


def open_source(
    path: str | Path,
    format: str | None = None,  # noqa: A002 - the CLI's name
    **options,
) -> Source:
    """The recording at `path` as a Source, its format detected unless named; `options` are
    SourceOptions' fields (depth_scale, max_depth_m, stride, intrinsics, agent_id, ...)."""
    path = Path(path)
    name = format or detect(path)
    if name not in FORMATS:
        raise SourceError(f"unknown format {name!r}; known: {', '.join(FORMATS)}")
    if not path.exists():
        raise SourceError(f"{path} does not exist")
    return FORMATS[name].open(path, SourceOptions(**options))

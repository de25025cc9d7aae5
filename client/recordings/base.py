"""What every recording reader shares: the `Source` protocol, `SourceOptions`, `SourceError`,
`Skips`, reading depth and label PNGs, camera matrices and intrinsics files, the label map,
pose files and TUM-style trajectories, and `FolderSource`, what a folder format is once its
files are listed (`make_frame` builds each frame).

Every reader is a `Source`: `frames()` yields frames in recording order, each with `agent_seq`
its index in the recording (so a rerun posts the same agent_seq again, which the map recognises
as a duplicate), and counts in `skipped` the frames it could not use, by reason. A recording that
cannot be read at all (missing files, no frames, depth and intrinsics of different sizes) raises
`SourceError`, naming the file and what was expected.

Depth in a PNG is `depth_scale` units per metre (TUM 5000, the others 1000 = millimetres); class
ids in a label PNG are the recording's own, which `LabelMap` names (and `tcsm ingest` registers
as the map's labels, translating each frame's ids to the map's).
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from tcsm.schemas.camera import Intrinsics, IntrinsicsError, PoseError, validate_pose
from tcsm.schemas.frame import DEFAULT_MAX_DEPTH_M, DEFAULT_MIN_DEPTH_M, UNLABELED, Frame
from tcsm.schemas.ids import is_valid_id

MILLIMETRES_PER_M = 1000.0
TUM_MAX_POSE_GAP_S = 0.02  # TUM's associate.py: --max_difference 0.02 s
TUM_QUATERNION_ROUNDING = 1e-3


class Skips(Counter):
    """Frames skipped, by reason (a Counter), with one example of each reason's numbers."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.examples: dict[str, str] = {}

    def add(self, reason: str, example: str | None = None) -> None:
        self[reason] += 1
        if example is not None:
            self.examples.setdefault(reason, example)


# Skip reasons: the keys of Source.skipped (and of the ingest summary).
SKIP_NOT_RIGID = "pose is not a rigid transform"
SKIP_NO_POSE = "no pose"


class SourceError(ValueError):
    """A recording that cannot be read: says which file and what was expected."""


@runtime_checkable
class Source(Protocol):
    """A recording: its frames in order, and what it had to skip."""

    format: str
    path: Path
    skipped: Skips

    def __len__(self) -> int:
        """The frames `frames()` will try to yield (after the stride), for a progress bar."""

    def frames(self) -> Iterator[Frame]:
        """The recording's frames; a frame it cannot use is counted in `skipped`, not yielded."""


@dataclass(frozen=True)
class SourceOptions:
    """How to read a recording: `depth_scale` in depth units per metre (None: the format's),
    depth limits in metres, every `stride`-th frame, the camera (None: the recording's) and the
    agent id the frames carry (None: `ingest-<folder name>`)."""

    depth_scale: float | None = None
    min_depth_m: float = DEFAULT_MIN_DEPTH_M
    max_depth_m: float = DEFAULT_MAX_DEPTH_M
    stride: int = 1
    intrinsics: Intrinsics | None = None
    agent_id: str | None = None
    # a raw depth value meaning no reading (None: the format's; 0 always is)
    invalid_depth: int | None = None
    # the rosbag2 reader's own (tcsm.client.recordings.rosbag.ROSBAG_OPTIONS: topics, frames,
    # TF tolerance, undistort)
    rosbag: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.stride, bool) or not isinstance(self.stride, int) or self.stride < 1:
            raise SourceError(f"stride must be an integer >= 1, got {self.stride!r}")
        scale = self.depth_scale
        if scale is not None and not (math.isfinite(scale) and scale > 0):
            raise SourceError(f"depth scale must be a number > 0 (units per metre), got {scale!r}")
        if self.agent_id is not None and not is_valid_id(self.agent_id):
            raise SourceError(
                f"agent id {self.agent_id!r} must be 1-128 letters, digits, '-', '_' or '.'"
            )


def agent_id_for(path: Path) -> str:
    """The default agent id of a recording: `ingest-` and its name, reduced to the id rule, so that
    two recordings ingested into one map do not take each other's frames for duplicates."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", "-", Path(path).resolve().name).strip("-") or "recording"
    return f"ingest-{name}"[:128]


# ---------------------------------------------------------------------- reading files
def read_png(path: Path, *, what: str) -> np.ndarray:
    """A single-channel 8- or 16-bit PNG as uint8 or uint16, exactly as stored."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            mode = image.mode
            array = np.asarray(image)
    except FileNotFoundError:
        raise SourceError(f"{what} {path} does not exist") from None
    except OSError as error:
        raise SourceError(f"{what} {path} is not a readable PNG: {error}") from None
    if mode.startswith("I;16"):
        return array.astype(np.uint16, copy=False)
    if mode == "I" and array.size and 0 <= array.min() and array.max() <= 65535:  # older Pillows
        return array.astype(np.uint16)
    if mode == "L":
        return array
    raise SourceError(f"{what} {path} is a {mode} image; it must be one channel of 8 or 16 bits")


def read_depth_image(path: Path) -> tuple[np.ndarray, bool]:
    """A depth image: 16-bit PNG or PGM (uint16, in the recording's depth units), or one channel of
    32-bit float, TIFF or PNG (float32 metres); (depth, in metres)."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            if image.mode == "F":
                return np.asarray(image, dtype=np.float32), True
    except FileNotFoundError:
        raise SourceError(f"depth image {path} does not exist") from None
    except OSError as error:
        raise SourceError(f"depth image {path} is not a readable image: {error}") from None
    depth = read_png(path, what="depth image")
    if depth.dtype != np.uint16:
        raise SourceError(
            f"depth image {path} has 8 bits per pixel; depth images must be 16-bit "
            "integers or 32-bit floats (metres)"
        )
    return depth, False


def read_matrix(path: Path, shape: tuple[int, int], *, what: str) -> np.ndarray:
    """A whitespace-separated matrix of numbers (as 3DMatch, 7-Scenes and ScanNet write them)."""
    try:
        numbers = np.array(path.read_text().split(), dtype=np.float64)
    except FileNotFoundError:
        raise SourceError(f"{what} {path} does not exist") from None
    except ValueError as error:
        raise SourceError(f"{what} {path} must hold numbers only: {error}") from None
    if numbers.size != shape[0] * shape[1]:
        raise SourceError(
            f"{what} {path} must hold a {shape[0]}x{shape[1]} matrix, found {numbers.size} numbers"
        )
    return numbers.reshape(shape)


def intrinsics_from_matrix(K: np.ndarray, width: int, height: int, *, source: Path) -> Intrinsics:
    """Pinhole intrinsics from a 3x3 (or the top-left of a 4x4) camera matrix."""
    try:
        return Intrinsics(
            fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=width, height=height
        )
    except IntrinsicsError as error:
        raise SourceError(f"camera matrix {source}: {error}") from None


def read_intrinsics_json(path: Path) -> Intrinsics:
    """tcsm's intrinsics file: {"fx", "fy", "cx", "cy", "width", "height"} in pixels."""
    try:
        spec = json.loads(path.read_text())
    except FileNotFoundError:
        raise SourceError(f"intrinsics file {path} does not exist") from None
    except ValueError as error:
        raise SourceError(f"intrinsics file {path} is not JSON: {error}") from None
    keys = {"fx", "fy", "cx", "cy", "width", "height"}
    if not isinstance(spec, dict) or not keys <= set(spec):
        raise SourceError(
            f"intrinsics file {path} must be a JSON object with {', '.join(sorted(keys))}"
        )
    try:
        return Intrinsics(**{k: spec[k] for k in keys})
    except IntrinsicsError as error:
        raise SourceError(f"intrinsics file {path}: {error}") from None


class LabelMap(dict):
    """Class id (as in a recording's label images) -> name, from a JSON object {"3": "chair"} or
    lines `3 chair`."""

    @classmethod
    def from_file(cls, path: str | Path) -> LabelMap:
        path = Path(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise SourceError(f"label map {path} does not exist") from None
        try:
            pairs = (
                json.loads(text).items()
                if text.lstrip().startswith("{")
                else (
                    line.split(None, 1)
                    for line in text.splitlines()
                    if line.strip() and not line.startswith("#")
                )
            )
            labels = cls()
            for key, name in pairs:
                class_id = int(key)
                if not 0 <= class_id < UNLABELED or not str(name).strip():
                    raise ValueError(f"class id {key!r} must be 0-{UNLABELED - 1} with a name")
                labels[class_id] = str(name).strip()
        except (ValueError, AttributeError, TypeError) as error:
            raise SourceError(
                f'label map {path} must be a JSON object {{"3": "chair"}} or '
                f"lines '3 chair': {error}"
            ) from None
        if not labels:
            raise SourceError(f"label map {path} names no classes")
        return labels

    def translation(self, map_ids: dict[str, int]) -> np.ndarray:
        """A lookup table (65536 uint16) from the recording's class ids to the map's (`map_ids`:
        name -> the map's class id); ids the label map does not name become UNLABELED."""
        table = np.full(UNLABELED + 1, UNLABELED, dtype=np.uint16)
        for class_id, name in self.items():
            table[class_id] = map_ids[name]
        return table


# ---------------------------------------------------------------------- poses
def pose_file(path: Path) -> Callable[[], np.ndarray | None]:
    """A frame's 4x4 pose file, read when asked; None when the frame has none."""

    def read() -> np.ndarray | None:
        if not path.exists():
            return None
        return read_matrix(path, (4, 4), what="pose")

    return read


def text_rows(path: Path, columns: int) -> list[list[str]]:
    """The rows of a TUM-style text file (`#` comments, fields separated by spaces), each of
    `columns` fields."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SourceError(
            f"{path} does not exist (a TUM RGB-D sequence has depth.txt and groundtruth.txt)"
        ) from None
    rows = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        row = line.split()
        if len(row) != columns:
            raise SourceError(
                f"{path} line {number} has {len(row)} fields, expected {columns}: {line!r}"
            )
        rows.append(row)
    return rows


def nearest_pose(truth: np.ndarray, stamp_s: float) -> Callable[[], tuple | None]:
    """The pose of a trajectory (rows stamp tx ty tz qx qy qz qw, sorted by stamp) nearest a stamp,
    read when asked; None if none is within TUM_MAX_POSE_GAP_S."""

    def read():
        if not len(truth):
            return None
        i = int(np.searchsorted(truth[:, 0], stamp_s))
        best = min(
            (j for j in (i - 1, i) if 0 <= j < len(truth)), key=lambda j: abs(truth[j, 0] - stamp_s)
        )
        if abs(truth[best, 0] - stamp_s) > TUM_MAX_POSE_GAP_S:
            return None
        q = truth[best, 4:8]
        norm = float(np.linalg.norm(q))
        # text files round to 4 decimals, so their quaternions miss unit norm by up to ~2e-4:
        # renormalise those; one further off is no rotation, and validate_pose says so.
        if abs(norm - 1.0) < TUM_QUATERNION_ROUNDING:
            q = q / norm
        return (truth[best, 1:4], q)

    return read


def numbered(paths, pattern: str) -> list[tuple[int, Path]]:
    """Files whose name matches `pattern` (one group: the frame number), sorted by number."""
    found = []
    for p in paths:
        match = re.fullmatch(pattern, p.name)
        if match:
            found.append((int(match.group(1)), p))
    return sorted(found)


# ---------------------------------------------------------------------- frames from files
def make_frame(
    depth: np.ndarray,
    depth_scale: float,
    intrinsics: Intrinsics,
    T_W_S,
    *,
    agent_id: str,
    agent_seq: int,
    stamp_s: float | None,
    labels: np.ndarray | None,
    options: SourceOptions,
    where: str,
    skipped: Skips,
) -> Frame | None:
    """A Frame of a depth image in `depth_scale` units per metre (uint16 or float32) and optional
    class ids, or None (counted in `skipped`) if the pose is not a rigid transform. Sizes that
    disagree with the intrinsics raise SourceError naming `where`. Shared by every reader."""
    expected = (intrinsics.height, intrinsics.width)
    if depth.shape != expected:
        raise SourceError(
            f"{where}: depth is {depth.shape[1]}x{depth.shape[0]} but the "
            f"intrinsics say {intrinsics.width}x{intrinsics.height}"
        )
    if labels is not None and labels.shape != depth.shape:
        raise SourceError(
            f"{where}: labels are {labels.shape[1]}x{labels.shape[0]} but depth is "
            f"{depth.shape[1]}x{depth.shape[0]}"
        )
    try:
        pose = validate_pose(T_W_S)
    except PoseError as error:
        skipped.add(SKIP_NOT_RIGID, f"{where}: {error}")
        return None
    if depth.dtype == np.uint16 and depth_scale == MILLIMETRES_PER_M:
        depth_for_frame = depth  # the frame's own uint16 millimetres: no conversion, no rounding
    else:
        depth_for_frame = (depth.astype(np.float64) / depth_scale).astype(np.float32)
    if labels is None:
        labels = np.full(depth.shape, UNLABELED, dtype=np.uint16)
        confidences = np.zeros(depth.shape, dtype=np.uint8)  # geometry only: never read
    else:
        labels = labels.astype(np.uint16, copy=False)
        # the recording's labels, taken as certain
        confidences = np.full(depth.shape, 255, dtype=np.uint8)
    frame_kwargs = {} if stamp_s is None else {"stamp_s": stamp_s}
    return Frame(
        depth=depth_for_frame,
        labels=labels,
        confidences=confidences,
        intrinsics=intrinsics,
        T_W_S=pose,
        agent_id=agent_id,
        agent_seq=agent_seq,
        min_depth_m=options.min_depth_m,
        max_depth_m=options.max_depth_m,
        **frame_kwargs,
    )


@dataclass
class FrameFiles:
    """One frame of a folder recording: its index in the recording and where its parts are."""

    index: int
    depth: Path
    pose: Callable[[], np.ndarray | None]  # read lazily; None = no pose for this frame
    labels: Path | None = None
    stamp_s: float | None = None


@dataclass
class FolderSource:
    """A recording of image files: what every folder format is once its files are listed."""

    format: str
    path: Path
    files: list[FrameFiles]
    intrinsics: Intrinsics | None  # None: a 3x3 matrix whose size comes from the first depth image
    depth_scale: float
    options: SourceOptions
    camera_matrix: tuple[np.ndarray, Path] | None = None
    no_pose_reason: str = SKIP_NO_POSE
    # names of the class ids of the label images, if the recording has them
    label_map: LabelMap | None = None
    # the raw depth value that means no reading (beside 0), the format's
    invalid_depth: int | None = None
    skipped: Skips = field(default_factory=Skips)

    def __post_init__(self) -> None:
        if not self.files:
            raise SourceError(f"{self.path} holds no frames of a {self.format} recording")
        self.agent_id = self.options.agent_id or agent_id_for(self.path)
        if self.options.depth_scale is not None:
            self.depth_scale = self.options.depth_scale
        if self.options.intrinsics is not None:
            self.intrinsics = self.options.intrinsics

    def __len__(self) -> int:
        return len(self.files[:: self.options.stride])

    def frames(self) -> Iterator[Frame]:
        invalid = self.options.invalid_depth
        if invalid is None:
            invalid = self.invalid_depth
        for files in self.files[:: self.options.stride]:
            depth, in_metres = read_depth_image(files.depth)
            if invalid is not None and not in_metres:
                # no reading, as 0 is
                depth = np.where(depth == invalid, 0, depth).astype(np.uint16)
            if self.intrinsics is None:
                K, where = self.camera_matrix
                self.intrinsics = intrinsics_from_matrix(
                    K, depth.shape[1], depth.shape[0], source=where
                )
            pose = files.pose()
            if pose is None:
                self.skipped[self.no_pose_reason] += 1
                continue
            labels = read_png(files.labels, what="label image") if files.labels else None
            frame = make_frame(
                depth,
                1.0 if in_metres else self.depth_scale,
                self.intrinsics,
                pose,
                agent_id=self.agent_id,
                agent_seq=files.index,
                stamp_s=files.stamp_s,
                labels=labels,
                options=self.options,
                where=str(files.depth),
                skipped=self.skipped,
            )
            if frame is not None:
                yield frame

"""`tcsm ingest`: a recording (`tcsm.client.recordings`) posted into a map, through a running
server or straight into a database file, with progress and a summary of what was fused and
skipped.

Every frame goes through `MapClient` (voxelized here, `post_voxels`: the same map as the frame,
a much smaller body). With `--db` a `tcsm serve` child on a free loopback port owns the file for
the run (`tcsm.client.local.LocalServer`), so the file is written by the server's one writer with
its log -> commit -> ack contract, and the client package never imports the server's. An
observation's `agent_seq` is its index in the recording, so a rerun, or a retry after a server
restart, is recognised as a duplicate: nothing is fused twice and nothing is lost.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tcsm.client.map_client import MapClient
from tcsm.client.progress import Progress
from tcsm.client.recordings.base import LabelMap, Source, SourceError, read_intrinsics_json
from tcsm.client.recordings.formats import FORMATS, open_source
from tcsm.client.recordings.rosbag import ROSBAG_OPTIONS
from tcsm.client.transports import NoReplyError, TcsmError
from tcsm.schemas import api
from tcsm.schemas.camera import PoseError, validate_pose
from tcsm.schemas.frame import DEFAULT_MAX_DEPTH_M, UNLABELED, Frame, ObservationError
from tcsm.schemas.voxels import DEFAULT_FREE_SPACE, FREE_SPACE_MODES

DEFAULT_RETRY_FOR_S = 60.0


@dataclass
class IngestSummary:
    """What an ingest did: frames acknowledged (new and duplicates), frames skipped by reason,
    the map's voxels afterwards and the time taken."""

    map_id: str
    frames: int = 0
    duplicates: int = 0
    skipped: Counter = field(default_factory=Counter)
    voxels: int = 0
    elapsed_s: float = 0.0
    # the recording's class ids named class-<id>
    unnamed_labels: list[int] = field(default_factory=list)

    def lines(self) -> list[str]:
        rate = self.frames / self.elapsed_s if self.elapsed_s > 0 else 0.0
        out = [
            f"{self.frames} frames into map {self.map_id} ({self.duplicates} already there) in "
            f"{self.elapsed_s:.1f} s ({rate:.1f} frames/s); the map has {self.voxels} voxels"
        ]
        if self.skipped:
            out.append(f"skipped {sum(self.skipped.values())}: " + skipped_text(self.skipped))
            for reason, example in sorted(getattr(self.skipped, "examples", {}).items()):
                out.append(f"  {reason}, for example {example}")
        if self.unnamed_labels:
            shown = ", ".join(f"class-{c}" for c in self.unnamed_labels[:8]) + (
                " ..." if len(self.unnamed_labels) > 8 else ""
            )
            out.append(
                f"warning: the recording's labels have no names (no --label-map, no labels.json): "
                f"{len(self.unnamed_labels)} class ids registered as {shown}; give --label-map to "
                "name them"
            )
        return out


def skipped_text(skipped: Counter) -> str:
    return ", ".join(f"{count} {reason}" for reason, count in sorted(skipped.items()))


def ensure_map(
    client: MapClient, map_id: str, voxel_size_m: float | None, free_space: str | None = None
) -> api.MapPublic:
    """The map's stats, creating it (at `voxel_size_m` with `free_space`, or the API's defaults)
    if it does not exist."""
    try:
        info = client.stats(map_id)
    except TcsmError as error:
        if error.status != 404:
            raise
        spec = {
            name: value
            for name, value in (("voxel_size_m", voxel_size_m), ("free_space", free_space))
            if value is not None
        }
        client.create_map(map_id, **spec)
        return client.stats(map_id)
    if voxel_size_m is not None and abs(info.voxel_size_m - voxel_size_m) > 1e-12:
        raise SourceError(
            f"map {map_id} exists with voxel size {info.voxel_size_m} m, not the {voxel_size_m} m "
            "asked for (a map's voxel size is fixed at creation): drop --voxel-size-m or name "
            "another map"
        )
    if free_space is not None and info.free_space != free_space:
        raise SourceError(
            f"map {map_id} exists with free space {info.free_space}, not the {free_space} asked "
            "for (fixed at creation): drop --free-space or name another map"
        )
    return info


def relabel(frame: Frame, table: np.ndarray | None) -> Frame:
    """The frame with the map's class ids (`table`: recording id -> map id), or geometry only."""
    if table is None:
        if np.all(frame.labels == UNLABELED):
            return frame
        return dataclasses.replace(
            frame, labels=np.full(frame.labels.shape, UNLABELED, dtype=np.uint16)
        )
    return dataclasses.replace(frame, labels=table[frame.labels])


UNNAMED_LABEL = "class-{}"  # the name of a recording's class id that no label map names

# The rotation that takes a recording's up to the map's +z (`--up`, named by which way one of the
# recording's axes points): a right-handed turn.
UP_AXES = {
    "z-up": np.eye(3),
    "z-down": np.diag([1.0, -1.0, -1.0]),  # half a turn about x
    "y-up": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # a quarter turn about x: +y -> +z
    "y-down": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),  # a camera's own axes: -y -> +z
    "x-up": np.array([[0, 0, -1.0], [0, 1, 0], [1, 0, 0]]),  # a quarter turn about y: +x -> +z
    "x-down": np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]]),
}


def world_from_up(up: str) -> np.ndarray:
    """T_world_recording (4x4) of a recording whose world is `up` (z-up, y-down, ...: UP_AXES)."""
    if up not in UP_AXES:
        raise SourceError(f"--up must be one of {', '.join(UP_AXES)}, got {up!r}")
    T = np.eye(4)
    T[:3, :3] = UP_AXES[up]
    return T


def read_world_from_recording(text: str) -> np.ndarray:
    """T_world_recording from 16 numbers (a row-major 4x4), or 7 (tx ty tz qx qy qz qw), given
    as the text itself or as a file holding them; SourceError saying what it got otherwise."""
    path = Path(text)
    words = (path.read_text() if path.is_file() else text).replace(",", " ").split()
    try:
        numbers = [float(w) for w in words]
    except ValueError:
        raise SourceError(
            "--world-from-recording takes 16 numbers (a 4x4) or 7 (tx ty tz qx qy qz qw), or a "
            f"file of them; got {text!r}"
        ) from None
    try:
        if len(numbers) == 16:
            return validate_pose(np.array(numbers).reshape(4, 4), field="--world-from-recording")
        if len(numbers) == 7:
            return validate_pose((numbers[:3], numbers[3:]), field="--world-from-recording")
    except PoseError as error:
        raise SourceError(str(error)) from None
    raise SourceError(
        f"--world-from-recording takes 16 numbers (a 4x4) or 7 (tx ty tz qx qy qz qw), got "
        f"{len(numbers)}"
    )


class Labeller:
    """A recording's class ids -> the map's, the one rule of `tcsm ingest` and `tcsm bridge`: with a
    label map its names are registered and the ids translated (ids it does not name: geometry);
    without one, each id the frames carry is registered as `class-<id>` when it first appears
    (`unnamed` lists them), so no label is dropped for want of a name."""

    def __init__(
        self, client: MapClient, map_id: str, label_map: LabelMap | None, retry_for_s: float
    ) -> None:
        self.client, self.map_id, self.retry_for_s = client, map_id, retry_for_s
        self.unnamed: list[int] = []
        self.table = None
        if label_map:
            names = sorted(set(label_map.values()))
            self.table = label_map.translation(
                until_reachable(lambda: client.register_labels(map_id, names), retry_for_s)
            )
        # without one: recording id -> map id
        self._ids = np.full(UNLABELED + 1, UNLABELED, dtype=np.uint16)

    def __call__(self, frame: Frame) -> Frame:
        if self.table is not None:
            return relabel(frame, self.table)
        new = [
            int(c) for c in np.unique(frame.labels) if c != UNLABELED and self._ids[c] == UNLABELED
        ]
        if new:
            names = [UNNAMED_LABEL.format(c) for c in new]
            given = until_reachable(
                lambda: self.client.register_labels(self.map_id, names), self.retry_for_s
            )
            for c, name in zip(new, names, strict=True):
                self._ids[c] = given[name]
            self.unnamed += new
        return relabel(frame, self._ids if self.unnamed else None)


def until_reachable(call, retry_for_s: float):
    """`call()`, called again while the server cannot be reached (a restart), for up to
    `retry_for_s`. Safe for what ingest sends: a resent observation carries the same agent_seq,
    so one already logged is acknowledged as a duplicate."""
    deadline = time.monotonic() + retry_for_s
    pause_s = 0.2
    while True:
        try:
            return call()
        except NoReplyError:
            if time.monotonic() + pause_s > deadline:
                raise
            time.sleep(pause_s)
            pause_s = min(2.0 * pause_s, 2.0)


def ingest(
    source: Source,
    client: MapClient,
    map_id: str,
    *,
    label_map: LabelMap | None = None,
    voxel_size_m: float | None = None,
    free_space: str | None = None,
    retry_for_s: float = DEFAULT_RETRY_FOR_S,
    progress: Progress | None = None,
    T_world_recording: np.ndarray | None = None,
) -> IngestSummary:
    """Post every frame of `source` into `map_id` (created if missing), each pose first taken into
    the map's z-up world by `T_world_recording` (`world_from_up`, `read_world_from_recording`).
    With a label map its names are registered as the map's labels and each frame's class ids
    translated; without one, class ids the frames carry are registered as `class-<id>` (listed in
    the summary's `unnamed_labels`, and its warning), never dropped."""
    started = time.monotonic()
    summary = IngestSummary(map_id=map_id, skipped=source.skipped)
    until_reachable(lambda: ensure_map(client, map_id, voxel_size_m, free_space), retry_for_s)
    labeller = Labeller(client, map_id, label_map, retry_for_s)
    summary.unnamed_labels = labeller.unnamed
    done = 0
    try:
        for frame in source.frames():
            if T_world_recording is not None:
                frame = dataclasses.replace(frame, T_W_S=T_world_recording @ frame.T_W_S)
            observation = labeller(frame)
            ack = until_reachable(lambda: client.post_voxels(map_id, observation), retry_for_s)  # noqa: B023 - called at once
            summary.frames += 1
            summary.duplicates += ack.duplicate
            done = summary.frames + sum(source.skipped.values())
            if progress:
                progress.update(done - progress.n)
                if source.skipped:
                    progress.set_postfix_str(
                        f"skipped {skipped_text(source.skipped)}", refresh=False
                    )
        if progress:
            progress.update(done - progress.n)
    finally:
        if progress:
            progress.close()
        summary.elapsed_s = time.monotonic() - started
    summary.voxels = until_reachable(lambda: client.stats(map_id), retry_for_s).voxels
    return summary


# ---------------------------------------------------------------------- the command
def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "ingest",
        help="post a recording (RGB-D dataset folder) into a map",
        description="Read a recording and post its frames into a map, through a running server "
        "(--server) or "
        "straight into a database file (--db). Rerunning is harmless: frames already there are "
        "recognised as duplicates.",
    )
    parser.add_argument(
        "source",
        metavar="SOURCE",
        type=Path,
        help="the recording: a folder of a known format or a ROS bag",
    )
    parser.add_argument("--map", required=True, dest="map_id", help="the map (created if missing)")
    target = parser.add_mutually_exclusive_group()
    target.add_argument(
        "--server",
        default=None,
        help="REST URL of a running server (default http://127.0.0.1:8000)",
    )
    target.add_argument(
        "--db",
        type=Path,
        default=None,
        help="a database file to write instead (no server may hold it)",
    )
    parser.add_argument(
        "--token",
        default=os.environ.get("TCSM_TOKEN"),
        help="the access token, for a server with a tokens file (default: $TCSM_TOKEN)",
    )
    parser.add_argument(
        "--format",
        default=None,
        help=f"the recording's format: {', '.join(FORMATS)} (default: detected)",
    )
    parser.add_argument(
        "--depth-scale",
        type=float,
        default=None,
        help="depth units per metre (default: the format's, TUM 5000, else 1000)",
    )
    parser.add_argument(
        "--invalid-depth",
        type=int,
        default=None,
        help="a raw depth value meaning no reading, beside 0 (default the format's: 3dmatch 65535, "
        "as 7-Scenes writes)",
    )
    parser.add_argument(
        "--max-depth-m",
        type=float,
        default=None,
        help=f"ignore depth beyond this (default {DEFAULT_MAX_DEPTH_M:g})",
    )
    parser.add_argument("--stride", type=int, default=1, help="take every N-th frame (default 1)")
    parser.add_argument(
        "--label-map",
        type=Path,
        default=None,
        help="class id -> name of the label images (JSON or 'ID NAME' lines); default the "
        "folder's labels.json, else geometry only",
    )
    parser.add_argument(
        "--intrinsics",
        type=Path,
        default=None,
        help="an intrinsics JSON (fx, fy, cx, cy, width, height) instead of the recording's",
    )
    world = parser.add_mutually_exclusive_group()
    world.add_argument(
        "--up",
        default=None,
        choices=tuple(UP_AXES),
        help="which way the recording's world is up, turned to the map's z-up (default z-up). A "
        "reconstruction's world is its own: the 7-Scenes sample's is y-down, the 3DMatch "
        "sample's about y-up",
    )
    world.add_argument(
        "--world-from-recording",
        default=None,
        metavar="POSE",
        help="the map's world from the recording's, applied to every pose: 16 numbers (a row-major "
        "4x4), 7 (tx ty tz qx qy qz qw), or a file of them",
    )
    parser.add_argument(
        "--agent-id", default=None, help="the frames' agent id (default ingest-<folder name>)"
    )
    parser.add_argument(
        "--voxel-size-m",
        type=float,
        default=None,
        help="voxel size of the map if it is created (default the API's, 0.05)",
    )
    parser.add_argument(
        "--free-space",
        choices=FREE_SPACE_MODES,
        default=None,
        help="free space of the map if it is created: off (the paper's update) or decay (what a "
        f"frame sees through fades and goes); default the API's, {DEFAULT_FREE_SPACE}",
    )
    parser.add_argument(
        "--retry-for-s",
        type=float,
        default=DEFAULT_RETRY_FOR_S,
        help="keep resending a frame this long while the server is unreachable (default "
        f"{DEFAULT_RETRY_FOR_S:g})",
    )
    ros = parser.add_argument_group(
        "ROS bags (rosbag2 .db3 / .mcap, ROS 1 .bag); not named: found by listing the bag"
    )
    ros.add_argument(
        "--depth-topic", default=None, help="the depth image topic (16UC1 mm or 32FC1 m)"
    )
    ros.add_argument(
        "--camera-info-topic",
        default=None,
        help="its CameraInfo topic (default: the one beside it)",
    )
    ros.add_argument(
        "--labels-topic", default=None, help="the label image topic (mono16 or mono8 class ids)"
    )
    ros.add_argument(
        "--confidence-topic", default=None, help="the confidence image topic (mono8 or 32FC1)"
    )
    ros.add_argument(
        "--world-frame",
        default=None,
        help="the map's TF frame (default: the root of the camera's tree)",
    )
    ros.add_argument(
        "--camera-frame",
        default=None,
        help="the camera's optical frame (default: the depth frame_id)",
    )
    ros.add_argument(
        "--tf-tolerance-s",
        type=float,
        default=None,
        help="how far from a depth stamp a transform may be (default 0.05); none: skipped and "
        "counted",
    )
    ros.add_argument(
        "--undistort",
        action="store_true",
        help="undistort a distorted camera (OpenCV) instead of refusing it",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except SourceError as error:
        print(f"tcsm ingest: {error}", file=sys.stderr)
        return 2
    except (TcsmError, ObservationError) as error:
        print(f"tcsm ingest: {error}", file=sys.stderr)
        return 1


def _run(args: argparse.Namespace) -> int:
    options = {
        "stride": args.stride,
        "agent_id": args.agent_id,
        "depth_scale": args.depth_scale,
        "invalid_depth": args.invalid_depth,
    }
    if args.max_depth_m is not None:
        options["max_depth_m"] = args.max_depth_m
    if args.intrinsics is not None:
        options["intrinsics"] = read_intrinsics_json(args.intrinsics)
    rosbag = {name: getattr(args, name) for name in ROSBAG_OPTIONS}
    options["rosbag"] = {
        name: value for name, value in rosbag.items() if value not in (None, False)
    }
    world = _world(args)  # before anything is opened: a bad pose is a usage error
    source = open_source(args.source, args.format, **options)
    label_map = (
        LabelMap.from_file(args.label_map) if args.label_map else getattr(source, "label_map", None)
    )
    if args.db is None:
        return _ingest_into(
            MapClient.http(args.server or "http://127.0.0.1:8000", token=args.token),
            source,
            label_map,
            args,
            world,
        )
    from tcsm.client.local import LocalServer

    try:
        server = LocalServer(args.db)
    except RuntimeError as error:  # the database is refused: held by a server, a newer schema, ...
        print(f"tcsm ingest: cannot open {args.db}: {error}", file=sys.stderr)
        return 1
    with server:
        return _ingest_into(MapClient.http(server.url), source, label_map, args, world)


def _world(args: argparse.Namespace) -> np.ndarray | None:
    if args.world_from_recording is not None:
        return read_world_from_recording(args.world_from_recording)
    return None if args.up in (None, "z-up") else world_from_up(args.up)


def _ingest_into(
    client: MapClient, source: Source, label_map, args: argparse.Namespace, world: np.ndarray | None
) -> int:
    print(
        f"tcsm ingest: {source.path} ({source.format}, {len(source)} frames) into map "
        f"{args.map_id}",
        file=sys.stderr,
    )
    with client:
        try:
            summary = ingest(
                source,
                client,
                args.map_id,
                label_map=label_map,
                voxel_size_m=args.voxel_size_m,
                free_space=args.free_space,
                retry_for_s=args.retry_for_s,
                progress=Progress(len(source), "ingest", "frame"),
                T_world_recording=world,
            )
        except SourceError as error:
            print(
                f"tcsm ingest: {error}; the frames before it are in the map, and a rerun once it "
                "is fixed goes on from there (frames already posted are duplicates)",
                file=sys.stderr,
            )
            return 2
        except KeyboardInterrupt:
            print(
                "tcsm ingest: interrupted; rerun the same command to go on (frames already posted "
                f"are duplicates). Skipped so far: {skipped_text(source.skipped) or 'none'}",
                file=sys.stderr,
            )
            return 130
    for line in summary.lines():
        print(line)
    if summary.frames == 0:
        print(
            f"tcsm ingest: no frame of {source.path} got into map {args.map_id}"
            + (f" (skipped: {skipped_text(source.skipped)})" if source.skipped else ""),
            file=sys.stderr,
        )
        return 1
    where = args.db if args.db is not None else (args.server or "http://127.0.0.1:8000")
    print(f"written to map {args.map_id} of {where}")
    return 0

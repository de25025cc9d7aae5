"""`tcsm bridge ros2`: a robot's live ROS 2 topics into a map, through zenoh-bridge-ros2dds.

What the bridge puts on zenoh (eclipse-zenoh/zenoh-plugin-ros2dds, README "Easy multi-robots via
Namespace configuration", and src/ros2_utils.rs `ros2_name_to_key_expr`): each ROS 2 topic is
one zenoh key, the topic's name without its leading `/` (`/camera/depth/image_raw` ->
`camera/depth/image_raw`), prefixed with the bridge's `namespace` when one is configured
(`namespace: "/bot1"` -> `bot1/camera/depth/image_raw`, and `bot1/tf`, `bot1/tf_static`). Each
sample's payload is the DDS sample as it was on the wire (src/route_publisher.rs
`route_dds_message_to_zenoh` puts the raw sample): the CDR serialisation with its 4-byte
encapsulation header (`00 01 00 00` for little-endian CDR, src/dds_utils.rs `CDR_HEADER_LE`), which
rosbags' `deserialize_cdr` reads as it is. Topics with transient-local durability (`/tf_static`)
are published with a zenoh-ext publication cache, so this bridge subscribes to them with an
advanced subscriber that asks for that history and gets the static transforms sent before it
started.

Depth, labels and confidences are paired by stamp; each depth image takes the camera info of its
own stamp (waited for as long as a transform is; a driver whose camera info is latched or rare
gets the newest before the image from then on); the pose of the depth's optical frame is looked
up in the TF tree once a transform newer than the depth's stamp has come (or `tf_wait_s` passed),
and each frame is posted as `tcsm ingest` posts (`tcsm.client.ingest.until_reachable` around
`MapClient.post_voxels`: resent while the server restarts). A frame's `agent_seq` is its
depth stamp in nanoseconds, so a restarted bridge that sees an image again posts a duplicate.
"""

from __future__ import annotations

import os
import queue
import sys
import time
from collections import deque
from dataclasses import dataclass

import zenoh
import zenoh.ext

from tcsm.client.ingest import DEFAULT_RETRY_FOR_S, Labeller, until_reachable
from tcsm.client.map_client import MapClient
from tcsm.client.recordings.base import LabelMap, Skips, SourceError
from tcsm.client.ros import publish
from tcsm.client.ros.messages import (
    CAMERA_INFO,
    IMAGE,
    TF_MESSAGE,
    RosDataError,
    StampSync,
    TfBuffer,
    camera_from_info,
    frame_from_images,
    stamp_ns,
    typestore,
)
from tcsm.client.transports import TcsmError
from tcsm.schemas.frame import DEFAULT_MAX_DEPTH_M, DEFAULT_MIN_DEPTH_M
from tcsm.schemas.zenoh_config import zenoh_config

# zenoh-bridge-ros2dds listens on 7447 in router mode (its README, "Zenoh communications")
DEFAULT_BRIDGE_ENDPOINT = "tcp/127.0.0.1:7447"
MAX_CAMERAS = 64  # camera infos kept by stamp
QUEUE_SIZE = 256  # messages waiting for the worker; beyond, the newest are dropped and counted


@dataclass
class BridgeKeys:
    """The topics, by the names they have on zenoh: zenoh-bridge-ros2dds's keys (the topic name
    without its leading `/`, behind the bridge's namespace), or under rmw_zenoh (`middleware`) the
    ROS topic names, whose keys are `<domain>/<topic>/<DDS type>/<type hash>` (any hash: a
    robot's distribution may define a type otherwise, and the CDR decoder is the judge)."""

    depth: str
    camera_info: str
    labels: str | None = None
    confidences: str | None = None
    tf: str = "tf"
    tf_static: str | None = None  # default: the tf key + "_static" (a namespace stays in front)
    middleware: str = "bridge"
    domain_id: int = 0

    def __post_init__(self) -> None:
        if self.tf_static is None:
            self.tf_static = f"{self.tf}_static"
        if self.middleware not in publish.MIDDLEWARES:
            raise ValueError(
                f"the ROS middleware is one of {', '.join(publish.MIDDLEWARES)}, "
                f"got {self.middleware!r}"
            )

    def key(self, topic: str, msgtype: str) -> str:
        topic = topic.strip("/")
        if self.middleware == "bridge":
            return topic
        return f"{self.domain_id}/{topic}/{publish.dds_type(msgtype)}/*"

    def roles(self) -> dict[str, tuple[str, str]]:
        """zenoh key -> (role, message type)"""
        topics = [
            (self.depth, "depth", IMAGE),
            (self.camera_info, "camera_info", CAMERA_INFO),
            (self.tf, "tf", TF_MESSAGE),
            (self.tf_static, "tf_static", TF_MESSAGE),
        ]
        if self.labels:
            topics.append((self.labels, "labels", IMAGE))
        if self.confidences:
            topics.append((self.confidences, "confidences", IMAGE))
        return {self.key(topic, msgtype): (role, msgtype) for topic, role, msgtype in topics}

    def topic_of(self, role: str) -> str | None:
        return {
            "depth": self.depth,
            "camera_info": self.camera_info,
            "labels": self.labels,
            "confidences": self.confidences,
        }[role]


class Ros2Bridge:
    """Subscribes to the keys on a zenoh session and posts frames to `map_id` through `client`."""

    def __init__(
        self,
        session: zenoh.Session,
        client,
        map_id: str,
        keys: BridgeKeys,
        *,
        agent_id: str = "ros2-bridge",
        world_frame: str | None = None,
        camera_frame: str | None = None,
        max_rate_hz: float | None = None,
        tf_tolerance_s: float = 0.05,
        tf_wait_s: float = 0.5,
        undistort: bool = False,
        min_depth_m: float = DEFAULT_MIN_DEPTH_M,
        max_depth_m: float = DEFAULT_MAX_DEPTH_M,
        retry_for_s: float = DEFAULT_RETRY_FOR_S,
        label_map: LabelMap | None = None,
    ) -> None:
        self.retry_for_s = retry_for_s
        # as tcsm ingest: the segmenter's ids translated to the map's labels, or named class-<id>
        self.labeller = Labeller(client, map_id, label_map, retry_for_s)
        self.client, self.map_id, self.keys, self.agent_id = client, map_id, keys, agent_id
        self.world_frame, self.camera_frame = world_frame, camera_frame
        self.min_period_ns = int(1e9 / max_rate_hz) if max_rate_hz else 0
        self.tf_wait_s, self.undistort = tf_wait_s, undistort
        self.min_depth_m, self.max_depth_m = min_depth_m, max_depth_m
        self.tf = TfBuffer(tf_tolerance_s)
        # The camera infos by stamp (the newest MAX_CAMERAS): a depth image takes the one of its
        # own stamp, as a driver stamps them together, else the newest before it (a latched or
        # rare one).
        self.cameras: dict[int, object] = {}
        # Until a depth image has waited in vain for a camera info of its stamp, assume the driver
        # stamps one per image (zenoh orders samples per key, not across the depth and info keys).
        self.camera_per_image = True
        self.roles = keys.roles()
        self.sync = StampSync(
            tuple(r for r in ("depth", "labels", "confidences") if r == "depth" or getattr(keys, r))
        )
        self.pending: deque = deque()  # (stamp, {role: msg}, arrival monotonic s), waiting for TF
        self.skipped = Skips()
        self.posted = 0
        self.last_posted_ns: int | None = None
        self.inbox: queue.Queue = queue.Queue(QUEUE_SIZE)
        self._subscribers = []
        for key in self.roles:
            handler = self._handler(key)
            if self.roles[key][0] == "tf_static":
                # the bridge's publication cache of transient-local topics answers this history
                # query
                history = zenoh.ext.HistoryConfig(detect_late_publishers=True)
                self._subscribers.append(
                    zenoh.ext.declare_advanced_subscriber(session, key, handler, history=history)
                )
            else:
                self._subscribers.append(session.declare_subscriber(key, handler))

    def _handler(self, key: str):
        def on_sample(sample) -> None:  # only hands the bytes on (zenoh-python's guidance)
            try:
                self.inbox.put_nowait((key, sample.payload.to_bytes(), time.monotonic()))
            except queue.Full:
                self.skipped["message dropped: the bridge fell behind"] += 1

        return on_sample

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers.clear()

    def run(
        self, *, max_frames: int | None = None, duration_s: float | None = None, progress=None
    ) -> None:
        """Work until `max_frames` frames are posted or `duration_s` has passed (both optional:
        until interrupted otherwise)."""
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while (max_frames is None or self.posted < max_frames) and (
            deadline is None or time.monotonic() < deadline
        ):
            try:
                self._receive(*self.inbox.get(timeout=0.05))
                # Everything that has arrived is read before a frame is judged to have waited long
                # enough: a transform queued while the last frame was being posted must count.
                for _ in range(QUEUE_SIZE):
                    self._receive(*self.inbox.get_nowait())
            except queue.Empty:
                pass
            self._drain(max_frames)
            if progress is not None:
                progress(self)

    def _receive(self, key: str, payload: bytes, arrived_s: float) -> None:
        role, msgtype = self.roles[key]
        try:
            msg = typestore().deserialize_cdr(payload, msgtype)
        except Exception as error:  # noqa: BLE001 - a foreign publisher's bytes: count, never stop
            self.skipped[f"{key}: not a CDR {msgtype} ({type(error).__name__})"] += 1
            return
        try:
            if role in ("tf", "tf_static"):
                self.tf.add_message(msg, static=role == "tf_static", topic=key)
            elif role == "camera_info":
                camera = camera_from_info(msg, key, undistort=self.undistort)
                self.cameras[stamp_ns(msg.header)] = camera
                if len(self.cameras) > MAX_CAMERAS:
                    del self.cameras[min(self.cameras)]
            else:
                complete = self.sync.add(role, stamp_ns(msg.header), msg)
                if complete is not None:
                    self.pending.append((*complete, arrived_s))
        except RosDataError:
            if role == "camera_info":
                raise  # a distorted camera without --undistort: every frame would be wrong
            self.skipped[f"a transform on {key} that is not rigid"] += 1
        self.skipped.update(self.sync.skipped)
        self.sync.skipped.clear()

    def _drain(self, max_frames: int | None) -> None:
        now = time.monotonic()  # not renewed after a post: what came meanwhile is not read yet
        while self.pending and (max_frames is None or self.posted < max_frames):
            stamp, msgs, arrived_s = self.pending[0]
            waited = now - arrived_s >= self.tf_wait_s
            if not waited and (self.tf.newest_ns < stamp or not self._camera_settled(stamp)):
                return  # a transform (or the camera info) of the stamp may still come
            if self.cameras and stamp not in self.cameras:
                # a latched or rare camera info: take the newest before
                self.camera_per_image = False
            self.pending.popleft()
            self._post(stamp, msgs)

    def _camera_settled(self, stamp: int) -> bool:
        """Whether the camera info for a depth stamp is here: one of that stamp, or the newest
        before it when the driver does not stamp one per image, or a stream already past it."""
        return bool(self.cameras) and (
            stamp in self.cameras or not self.camera_per_image or max(self.cameras) > stamp
        )

    def camera_for(self, stamp: int):
        """The camera info of a depth stamp: of that stamp, else the newest before it, else the
        oldest there is (None before any)."""
        if stamp in self.cameras:
            return self.cameras[stamp]
        before = [s for s in self.cameras if s <= stamp]
        if before:
            return self.cameras[max(before)]
        return self.cameras[min(self.cameras)] if self.cameras else None

    def _post(self, stamp: int, msgs: dict) -> None:
        camera = self.camera_for(stamp)
        if camera is None:
            self.skipped["no camera info yet"] += 1
            return
        if self.last_posted_ns is not None and stamp - self.last_posted_ns < self.min_period_ns:
            self.skipped["over the rate limit"] += 1
            return
        depth = msgs["depth"]
        camera_frame = self.camera_frame or depth.header.frame_id.lstrip("/")
        world_frame = self.world_frame
        if world_frame is None:
            # live, the tree grows as transforms come: until a moving link joins the camera's
            # static ones, the root of its tree is the robot, not the world
            chain = self.tf.chain(camera_frame)
            if all(self.tf.edges[f].static for f in chain[:-1]):
                self.skipped[
                    f"no moving transform above {camera_frame} in the TF tree yet "
                    "(name the world frame with --world-frame)"
                ] += 1
                return
            world_frame = chain[-1]
        T_W_S = self.tf.lookup(world_frame, camera_frame, stamp)
        if T_W_S is None:
            self.skipped[
                f"no transform {world_frame} -> {camera_frame} within "
                f"{self.tf.tolerance_ns * 1e-9:g} s of the depth stamp"
            ] += 1
            return
        try:
            topics = {
                role: self.keys.topic_of(role)
                for role in ("depth", "camera_info", "labels", "confidences")
            }
            frame = frame_from_images(
                depth,
                camera,
                T_W_S,
                agent_id=self.agent_id,
                agent_seq=stamp,
                labels_msg=msgs.get("labels"),
                confidence_msg=msgs.get("confidences"),
                topics=topics,
                min_depth_m=self.min_depth_m,
                max_depth_m=self.max_depth_m,
            )
        except (RosDataError, ValueError) as error:
            self.skipped[str(error)] += 1
            return
        # as tcsm ingest posts: reduced here, resent while the server restarts (a duplicate is
        # harmless)
        observation = self.labeller(frame)
        until_reachable(lambda: self.client.post_voxels(self.map_id, observation), self.retry_for_s)
        self.posted += 1
        self.last_posted_ns = stamp


def run_bridge(args) -> int:
    """Subscribe to a robot's ROS 2 topics as zenoh-bridge-ros2dds exposes them and post frames."""
    keys = BridgeKeys(
        depth=args.depth,
        camera_info=args.camera_info,
        labels=args.labels,
        confidences=args.confidence,
        tf=args.tf,
        tf_static=args.tf_static,
        middleware=args.ros_middleware,
        domain_id=args.domain_id,
    )
    options = {"token": args.token} if args.token else {}
    endpoints = args.connect or [DEFAULT_BRIDGE_ENDPOINT]
    config = zenoh_config("client", connect=endpoints)
    try:
        label_map = LabelMap.from_file(args.label_map) if args.label_map else None
    except SourceError as error:
        print(f"tcsm bridge ros2: {error}", file=sys.stderr)
        return 2
    with MapClient.http(args.server, **options) as client:
        try:
            # a map that is not there: now
            until_reachable(lambda: client.stats(args.map), args.retry_for_s)
        except TcsmError as error:
            print(f"tcsm bridge ros2: {error}", file=sys.stderr)
            return 1
        try:
            session = zenoh.open(config)
        except zenoh.ZError as error:
            print(
                f"tcsm bridge ros2: cannot reach zenoh-bridge-ros2dds at "
                f"{', '.join(endpoints)}: {error}",
                file=sys.stderr,
            )
            return 1
        with session:
            return _bridge(session, client, keys, label_map, args)


def _bridge(session: zenoh.Session, client, keys: BridgeKeys, label_map, args) -> int:
    try:
        bridge = Ros2Bridge(
            session,
            client,
            args.map,
            keys,
            agent_id=args.agent_id,
            world_frame=args.world_frame,
            camera_frame=args.camera_frame,
            max_rate_hz=args.max_rate_hz,
            tf_tolerance_s=args.tf_tolerance_s,
            undistort=args.undistort,
            max_depth_m=args.max_depth_m,
            retry_for_s=args.retry_for_s,
            label_map=label_map,
        )
    except TcsmError as error:  # the label names refused
        print(f"tcsm bridge ros2: {error}", file=sys.stderr)
        return 1
    print(
        f"tcsm bridge ros2: {', '.join(sorted(bridge.roles))} -> map {args.map} at {args.server} "
        f"as {args.agent_id}",
        flush=True,
    )
    last_line = [0.0]

    def progress(b: Ros2Bridge) -> None:
        if time.monotonic() - last_line[0] >= 5.0:
            last_line[0] = time.monotonic()
            print(f"posted {b.posted} frames; skipped {dict(b.skipped) or 'none'}", flush=True)

    try:
        bridge.run(max_frames=args.max_frames, duration_s=args.duration_s, progress=progress)
    except SourceError as error:  # a RosDataError: a camera it cannot use
        print(f"tcsm bridge ros2: {error}", file=sys.stderr)
        return 2
    except TcsmError as error:  # the server refused a frame (e.g. a class id out of range)
        print(f"tcsm bridge ros2: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        pass
    finally:
        bridge.close()
    print(
        f"posted {bridge.posted} frames to map {args.map}; skipped: "
        f"{', '.join(f'{n} {why}' for why, n in bridge.skipped.items()) or 'none'}",
        flush=True,
    )
    if bridge.labeller.unnamed:
        print(
            f"warning: the labels had no names (no --label-map): class ids registered as "
            f"{', '.join(f'class-{c}' for c in bridge.labeller.unnamed)}; give --label-map to "
            "name them",
            flush=True,
        )
    return 0


def register(subparsers) -> None:
    """`tcsm bridge`: `ros2` (topics into a map, here) and `ros2-out` (the map into ROS 2,
    `tcsm.client.ros.publish`)."""
    parser = subparsers.add_parser("bridge", help="live robot topics into a map (ROS 2 over zenoh)")
    kinds = parser.add_subparsers(dest="kind", required=True)
    ros2 = kinds.add_parser(
        "ros2",
        help="ROS 2 topics as zenoh-bridge-ros2dds exposes them",
        description=run_bridge.__doc__,
    )
    _topic_arguments(ros2)
    _run_arguments(ros2)
    ros2.set_defaults(func=run_bridge)
    publish.register(kinds)


def _topic_arguments(ros2) -> None:
    """What to read: the keys, the frames, the camera."""
    add = ros2.add_argument
    add("--map", required=True, help="the map to post to (it must exist)")
    add(
        "--depth",
        required=True,
        metavar="KEY",
        help="the depth image's key (16UC1 mm or 32FC1 "
        "m), e.g. camera/depth/image_raw for /camera/depth/image_raw",
    )
    add("--camera-info", required=True, metavar="KEY", help="the depth camera's CameraInfo key")
    add(
        "--labels",
        default=None,
        metavar="KEY",
        help="the label image's key (mono16 or mono8 "
        "class ids, same stamps as the depth); without it the frames are geometry only",
    )
    add(
        "--label-map",
        default=None,
        metavar="FILE",
        help="class id -> name of the label images "
        '(JSON {"3": "chair"} or \'3 chair\' lines), registered as the map\'s labels; without '
        "it the frames are fused as geometry, as tcsm ingest does",
    )
    add(
        "--confidence",
        default=None,
        metavar="KEY",
        help="the confidence image's key (mono8 or 32FC1)",
    )
    add(
        "--tf",
        default="tf",
        metavar="KEY",
        help="the /tf key (default tf; bot1/tf for a bridge with namespace /bot1)",
    )
    add(
        "--tf-static",
        default=None,
        metavar="KEY",
        help="the /tf_static key (default: the --tf key followed by _static)",
    )
    add(
        "--world-frame",
        default=None,
        help="the map's frame in the TF tree (default: the root of the camera's tree)",
    )
    add(
        "--camera-frame",
        default=None,
        help="the camera's optical frame (default: the depth images' frame_id)",
    )
    add(
        "--tf-tolerance-s",
        type=float,
        default=0.05,
        help="how far from a depth stamp a "
        "transform may be (default 0.05); a frame with none is skipped and counted",
    )
    add(
        "--max-rate-hz",
        type=float,
        default=None,
        help="post at most this many frames per second of depth stamps (default: every frame)",
    )
    add(
        "--undistort",
        action="store_true",
        help="undistort images of a distorted camera (OpenCV); without it such a camera is refused",
    )
    add(
        "--max-depth-m",
        type=float,
        default=DEFAULT_MAX_DEPTH_M,
        help=f"depth beyond is ignored (default {DEFAULT_MAX_DEPTH_M})",
    )
    add(
        "--agent-id",
        default="ros2-bridge",
        help="the agent id the frames are posted as (default ros2-bridge)",
    )


def _run_arguments(ros2) -> None:
    """Where to post and reach the robot, and for how long."""
    add = ros2.add_argument
    add("--server", default="http://127.0.0.1:8000", help="the server's REST URL")
    add(
        "--token",
        default=os.environ.get("TCSM_TOKEN"),
        help="the access token, for a server with a tokens file (default: $TCSM_TOKEN)",
    )
    add(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="the zenoh endpoint "
        "of zenoh-bridge-ros2dds, e.g. tcp/robot:7447 (repeatable; default "
        f"{DEFAULT_BRIDGE_ENDPOINT})",
    )
    add(
        "--ros-middleware",
        choices=publish.MIDDLEWARES,
        default="bridge",
        help="bridge: the "
        "keys of zenoh-bridge-ros2dds (default); rmw_zenoh: a robot on ROS 2's zenoh middleware, "
        "the KEYs then its topic names",
    )
    add(
        "--domain-id",
        type=int,
        default=int(os.environ.get("ROS_DOMAIN_ID", "0")),
        help="the ROS domain (rmw_zenoh; default $ROS_DOMAIN_ID or 0)",
    )
    add(
        "--retry-for-s",
        type=float,
        default=DEFAULT_RETRY_FOR_S,
        help="keep resending a frame "
        f"this long while the server is unreachable (default {DEFAULT_RETRY_FOR_S:g})",
    )
    add("--max-frames", type=int, default=None, help="stop after posting this many frames")
    add("--duration-s", type=float, default=None, help="stop after this many seconds")

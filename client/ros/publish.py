"""`tcsm bridge ros2-out`: the map back into ROS 2, for nav2 and RViz.

What it publishes, each in the map's frame (`--frame-id`, default `map`), at `--rate-hz`:
- `map` (nav_msgs/OccupancyGrid, latched): the layers of a box (`--box`, default the map's
  extent) at the robot's floor height (`--floor-z-m`): 0 where navigable, 100 where an obstacle
  or a wall stands, -1 where nothing is known; one cell a voxel; the grid's origin at the box's
  corner on the floor;
- `tcsm/voxels` (sensor_msgs/PointCloud2): every voxel's centre with fields `x`, `y`, `z`
  (float32), `label` (uint32, the map's class id), `confidence` (float32) and `rgb` (the
  palette's colour packed in a float32, as RViz's RGB8 colour transformer reads it);
- `tcsm/objects` (visualization_msgs/MarkerArray): a DELETEALL, then per object a CUBE over its
  box in its class colour (namespace `objects`, id = its object id) and a TEXT_VIEW_FACING of
  its label name above it (namespace `labels`);
- `tf_static` (tf2_msgs/TFMessage, latched): `--world-frame` -> the map's frame, identity (the
  map is in the world's frame: tcsm's W), when the two names differ; and `tf`: the map's frame
  -> `tcsm/<agent_id>` for every agent with a pose.

Two middlewares (`--ros-middleware`), the same bytes (CDR with its 4-byte encapsulation header,
rosbags' ROS 2 Jazzy types, whose definitions of these messages are Humble's too):
- `bridge`: zenoh-bridge-ros2dds's conventions, as `tcsm bridge ros2` reads them: a topic's key is
  its name without the leading `/`, behind the bridge's namespace (`--namespace bot1` ->
  `bot1/map`); the bridge routes a key into ROS once a ROS node subscribes to the topic (RViz,
  nav2's map server), and its subscriber asks the latched topics' publication cache for their
  last sample;
- `rmw_zenoh`: ROS 2's own zenoh middleware (rmw_zenoh_cpp, ros2/rmw_zenoh docs/design.md): a
  topic's key is `<domain>/<topic>/<DDS type>/<type hash>`
  (`0/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_8d34...`), every sample carries the
  attachment rmw_zenoh requires (sequence number, source timestamp, publisher GID), and the node
  and each publisher declare the liveliness tokens ROS 2's graph is built from
  (`@ros2_lv/<domain>/<zid>/<node>/<entity>/MP/%/<namespace>/<node name>/<topic>/<type>/<hash>/`
  `<qos>`), so `ros2 topic list` shows them; latched topics are advanced publishers with a cache
  of one, as rmw_zenoh's transient-local publishers are.
"""

from __future__ import annotations

import hashlib
import os
import struct
import sys
import time
from dataclasses import dataclass, field
from functools import cache

import numpy as np
import zenoh
import zenoh.ext

from tcsm.client.ingest import until_reachable
from tcsm.client.map_client import MapClient
from tcsm.client.transports import TcsmError
from tcsm.schemas.palette import colour_table
from tcsm.schemas.zenoh_config import zenoh_config

MIDDLEWARES = ("bridge", "rmw_zenoh")
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
# ROS's occupancy values
FREE, OCCUPIED, UNKNOWN = 0, 100, -1
# PointField datatypes (sensor_msgs/msg/PointField)
UINT32, FLOAT32 = 6, 7
POINT_FIELDS = (
    ("x", 0, FLOAT32),
    ("y", 4, FLOAT32),
    ("z", 8, FLOAT32),
    ("label", 12, UINT32),
    ("confidence", 16, FLOAT32),
    ("rgb", 20, FLOAT32),
)
POINT_STEP = 24
MARKER_TEXT_HEIGHT_M = 0.2
# rmw_zenoh's QoS in a liveliness token (rmw_zenoh qos_to_keyexpr; empty fields are its defaults:
# reliable, volatile, keep last 42): latched = reliable, transient local, keep last 1.
QOS_LATCHED = ":1:,1:,:,:,,"
QOS_VOLATILE = "::,10:,:,:,,"
# A latched topic's cache (an advanced publisher) stamps its samples: the session must timestamp.
SESSION_SETTINGS = {"timestamping/enabled": True}


@cache
def typestore():
    """rosbags' ROS 2 Jazzy type store: rmw_zenoh's first distribution; these messages' definitions
    (and so their type hashes) are the same in Humble."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _header(frame_id: str, stamp_ns: int):
    types = typestore().types
    stamp = types["builtin_interfaces/msg/Time"](
        sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
    )
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def _pose(xyz=(0.0, 0.0, 0.0), q_xyzw=(0.0, 0.0, 0.0, 1.0)):
    types = typestore().types
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](
            x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])
        ),
        orientation=types["geometry_msgs/msg/Quaternion"](
            x=float(q_xyzw[0]), y=float(q_xyzw[1]), z=float(q_xyzw[2]), w=float(q_xyzw[3])
        ),
    )


def occupancy_grid(layers: dict, frame_id: str, stamp_ns: int, floor_z_m: float):
    """A nav_msgs/OccupancyGrid of a layers answer (`MapClient.layers`): 0 navigable, 100 obstacle
    or wall, -1 unknown; rows along y (ROS's row-major order), cell (i, j) of the answer at
    data[j * width + i]."""
    types = typestore().types
    grid = layers["grid"]
    nx, ny = (int(v) for v in grid["shape"])
    values = np.full((nx, ny), UNKNOWN, np.int8)
    values[np.asarray(layers["navigable"], bool)] = FREE
    values[np.asarray(layers["obstacle"], bool) | np.asarray(layers["wall"], bool)] = OCCUPIED
    info = types["nav_msgs/msg/MapMetaData"](
        map_load_time=_header(frame_id, stamp_ns).stamp,
        resolution=float(grid["resolution_m"]),
        width=nx,
        height=ny,
        origin=_pose((grid["origin_W"][0], grid["origin_W"][1], floor_z_m)),
    )
    return types[OCCUPANCY_GRID](
        header=_header(frame_id, stamp_ns),
        info=info,
        data=np.ascontiguousarray(values.T).reshape(-1),
    )


def occupancy_values(msg) -> np.ndarray:
    """An OccupancyGrid's data as the (width, height) grid [i, j] it was made from."""
    return np.asarray(msg.data, np.int8).reshape(msg.info.height, msg.info.width).T


def voxel_cloud(
    voxels: dict, labels: dict[int, str], voxel_size_m: float, frame_id: str, stamp_ns: int
):
    """A sensor_msgs/PointCloud2 of a voxels answer (`MapClient.voxels`, fields index, label and
    confidence): one point per voxel centre, fields POINT_FIELDS."""
    types = typestore().types
    index = np.asarray(voxels["index"], np.int64).reshape(-1, 3)
    label = np.asarray(voxels["label"], np.uint32)
    point = np.dtype(
        {
            "names": [f for f, _, _ in POINT_FIELDS],
            "formats": ["<f4", "<f4", "<f4", "<u4", "<f4", "<f4"],
            "offsets": [o for _, o, _ in POINT_FIELDS],
            "itemsize": POINT_STEP,
        }
    )
    points = np.zeros(len(index), point)
    centres = (index + 0.5) * voxel_size_m
    points["x"], points["y"], points["z"] = centres[:, 0], centres[:, 1], centres[:, 2]
    points["label"] = label
    points["confidence"] = np.asarray(voxels["confidence"], np.float32)
    table = colour_table(labels, missing=(64, 64, 64)).astype(np.uint32)
    known = label < len(table)
    rgb = np.full(len(label), (64 << 16) | (64 << 8) | 64, np.uint32)
    rgb[known] = (
        (table[label[known], 0] << 16) | (table[label[known], 1] << 8) | table[label[known], 2]
    )
    points["rgb"] = rgb.view(np.float32)
    fields = [
        types["sensor_msgs/msg/PointField"](name=name, offset=offset, datatype=kind, count=1)
        for name, offset, kind in POINT_FIELDS
    ]
    return types[POINT_CLOUD2](
        header=_header(frame_id, stamp_ns),
        height=1,
        width=len(points),
        fields=fields,
        is_bigendian=False,
        point_step=POINT_STEP,
        row_step=POINT_STEP * len(points),
        data=np.frombuffer(points.tobytes(), np.uint8),
        is_dense=True,
    )


def cloud_points(msg) -> np.ndarray:
    """A PointCloud2 made by `voxel_cloud` as a structured array of its fields."""
    dtype = np.dtype(
        {
            "names": [f.name for f in msg.fields],
            "formats": ["<f4" if f.datatype == FLOAT32 else "<u4" for f in msg.fields],
            "offsets": [f.offset for f in msg.fields],
            "itemsize": msg.point_step,
        }
    )
    return np.frombuffer(np.asarray(msg.data, np.uint8).tobytes(), dtype)


def object_markers(objects, labels: dict[int, str], frame_id: str, stamp_ns: int):
    """A visualization_msgs/MarkerArray of an objects answer (`MapClient.objects`): DELETEALL, then
    each object's box (CUBE, namespace `objects`) and its label name (TEXT_VIEW_FACING,
    `labels`)."""
    types = typestore().types
    marker_type = types["visualization_msgs/msg/Marker"]
    table = colour_table(labels, missing=(64, 64, 64))
    header = _header(frame_id, stamp_ns)
    zero = types["builtin_interfaces/msg/Duration"](sec=0, nanosec=0)

    no_bytes = np.zeros(0, np.uint8)

    def marker(
        ns,
        marker_id,
        kind,
        action,
        xyz=(0, 0, 0),
        scale=(1, 1, 1),
        rgb=(1, 1, 1),
        alpha=1.0,
        text="",
    ):
        return marker_type(
            header=header,
            ns=ns,
            id=marker_id,
            type=kind,
            action=action,
            pose=_pose(xyz),
            scale=types["geometry_msgs/msg/Vector3"](
                x=float(scale[0]), y=float(scale[1]), z=float(scale[2])
            ),
            color=types["std_msgs/msg/ColorRGBA"](
                r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(alpha)
            ),
            lifetime=zero,
            frame_locked=False,
            points=[],
            colors=[],
            texture_resource="",
            texture=types["sensor_msgs/msg/CompressedImage"](
                header=header, format="", data=no_bytes
            ),
            uv_coordinates=[],
            text=text,
            mesh_resource="",
            mesh_file=types["visualization_msgs/msg/MeshFile"](filename="", data=no_bytes),
            mesh_use_embedded_materials=False,
        )

    markers = [marker("", 0, marker_type.CUBE, marker_type.DELETEALL)]
    for k, o in enumerate(objects.objects):
        low, high = np.asarray(o.bbox_min_W, float), np.asarray(o.bbox_max_W, float)
        rgb = table[o.label] / 255.0 if o.label < len(table) else (0.25, 0.25, 0.25)
        marker_id = o.object_id if o.object_id is not None else k
        markers.append(
            marker(
                "objects",
                marker_id,
                marker_type.CUBE,
                marker_type.ADD,
                (low + high) / 2,
                np.maximum(high - low, 1e-3),
                rgb,
                0.5,
            )
        )
        name = o.label_name or f"class-{o.label}"
        above = ((low[0] + high[0]) / 2, (low[1] + high[1]) / 2, high[2] + MARKER_TEXT_HEIGHT_M)
        markers.append(
            marker(
                "labels",
                marker_id,
                marker_type.TEXT_VIEW_FACING,
                marker_type.ADD,
                above,
                (1, 1, MARKER_TEXT_HEIGHT_M),
                (1, 1, 1),
                1.0,
                f"{name} {o.max_confidence:.2f}",
            )
        )
    return types[MARKER_ARRAY](markers=markers)


def transforms(parent: str, children: dict[str, np.ndarray], stamp_ns: int):
    """A tf2_msgs/TFMessage: parent -> each child at its 4x4 pose T_parent_child."""
    types = typestore().types
    out = []
    for child, T in children.items():
        T = np.asarray(T, float)
        out.append(
            types["geometry_msgs/msg/TransformStamped"](
                header=_header(parent, stamp_ns),
                child_frame_id=child,
                transform=types["geometry_msgs/msg/Transform"](
                    translation=types["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                    rotation=_quaternion(T[:3, :3]),
                ),
            )
        )
    return types[TF_MESSAGE](transforms=out)


def _quaternion(R: np.ndarray):
    """The unit quaternion of a rotation matrix (scipy's, as `tcsm.client.foxglove_live` takes
    it)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return typestore().types["geometry_msgs/msg/Quaternion"](
        x=float(x), y=float(y), z=float(z), w=float(w)
    )


def dds_type(msgtype: str) -> str:
    """ROS 2's DDS name of a message type: nav_msgs/msg/OccupancyGrid ->
    nav_msgs::msg::dds_::OccupancyGrid_."""
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


@dataclass
class Topic:
    name: str  # the ROS name, without its leading /
    msgtype: str
    latched: bool


TOPICS = {
    "map": Topic("map", OCCUPANCY_GRID, True),
    "voxels": Topic("tcsm/voxels", POINT_CLOUD2, False),
    "objects": Topic("tcsm/objects", MARKER_ARRAY, False),
    "tf_static": Topic("tf_static", TF_MESSAGE, True),
    "tf": Topic("tf", TF_MESSAGE, False),
}


@dataclass
class RosNames:
    """Where each topic goes on zenoh under a middleware's conventions."""

    middleware: str = "bridge"
    namespace: str = ""  # the bridge's namespace (bridge), or the ROS namespace (rmw_zenoh)
    domain_id: int = 0
    node_name: str = "tcsm_map"

    def __post_init__(self) -> None:
        if self.middleware not in MIDDLEWARES:
            raise ValueError(
                f"the ROS middleware is one of {', '.join(MIDDLEWARES)}, got {self.middleware!r}"
            )
        self.namespace = self.namespace.strip("/")

    def ros_name(self, topic: Topic) -> str:
        return f"{self.namespace}/{topic.name}" if self.namespace else topic.name

    def key(self, topic: Topic) -> str:
        if self.middleware == "bridge":
            return self.ros_name(topic)
        return (
            f"{self.domain_id}/{self.ros_name(topic)}/{dds_type(topic.msgtype)}/"
            f"{typestore().hash_rihs01(topic.msgtype)}"
        )

    def node_token(self, zid: str) -> str:
        namespace = f"%{self.namespace.replace('/', '%')}" if self.namespace else "%"
        return f"@ros2_lv/{self.domain_id}/{zid}/0/0/NN/%/{namespace}/{self.node_name}"

    def publisher_token(self, zid: str, entity_id: int, topic: Topic) -> str:
        namespace = f"%{self.namespace.replace('/', '%')}" if self.namespace else "%"
        mangled = "%" + self.ros_name(topic).replace("/", "%")
        return (
            f"@ros2_lv/{self.domain_id}/{zid}/0/{entity_id}/MP/%/{namespace}/"
            f"{self.node_name}/{mangled}/{dds_type(topic.msgtype)}/"
            f"{typestore().hash_rihs01(topic.msgtype)}/"
            f"{QOS_LATCHED if topic.latched else QOS_VOLATILE}"
        )


@dataclass
class _Publisher:
    topic: Topic
    key: str
    publisher: object
    gid: bytes = b""
    seq: int = 0
    token: object = None


@dataclass
class MapRosPublisher:
    """Publishes a map's layers, voxels, objects and frames on a zenoh session (`publish_once`)."""

    session: zenoh.Session
    client: object  # a MapClient
    map_id: str
    names: RosNames = field(default_factory=RosNames)
    frame_id: str = "map"
    world_frame: str = "world"
    box: tuple[float, float, float, float] | None = None
    floor_z_m: float = 0.0
    published: dict[str, int] = field(default_factory=dict)  # topic -> samples published

    def __post_init__(self) -> None:
        zid = str(self.session.info.zid())
        self._tokens = []
        self._publishers: dict[str, _Publisher] = {}
        rmw = self.names.middleware == "rmw_zenoh"
        if rmw:
            self._tokens.append(self.session.liveliness().declare_token(self.names.node_token(zid)))
        for entity_id, (role, topic) in enumerate(TOPICS.items(), start=1):
            key = self.names.key(topic)
            if topic.latched:
                # a late subscriber (RViz started after us, the bridge's route) asks this cache
                publisher = zenoh.ext.declare_advanced_publisher(
                    self.session,
                    key,
                    cache=zenoh.ext.CacheConfig(max_samples=1),
                    publisher_detection=True,
                )
            else:
                publisher = self.session.declare_publisher(key)
            entry = _Publisher(topic, key, publisher)
            if rmw:
                token_key = self.names.publisher_token(zid, entity_id, topic)
                entry.token = self.session.liveliness().declare_token(token_key)
                # rmw_zenoh's GID: 16 bytes naming the publisher (it hashes the token's key)
                entry.gid = hashlib.sha256(token_key.encode()).digest()[:16]
            self._publishers[role] = entry
        self.labels: dict[int, str] = {}
        self.voxel_size_m = float(self.client.stats(self.map_id).voxel_size_m)

    def keys(self) -> dict[str, str]:
        """Role (map, voxels, objects, tf_static, tf) -> its zenoh key."""
        return {role: p.key for role, p in self._publishers.items()}

    def close(self) -> None:
        for p in self._publishers.values():
            p.publisher.undeclare()
            if p.token is not None:
                p.token.undeclare()
        for token in self._tokens:
            token.undeclare()
        self._publishers.clear()
        self._tokens.clear()

    def _put(self, role: str, msg) -> None:
        p = self._publishers[role]
        payload = bytes(typestore().serialize_cdr(msg, p.topic.msgtype))
        p.seq += 1
        if self.names.middleware == "rmw_zenoh":
            # rmw_zenoh drops a sample without it: sequence number, source timestamp, the GID
            attachment = struct.pack("<qqB16s", p.seq, time.time_ns(), 16, p.gid)
            p.publisher.put(payload, attachment=attachment)
        else:
            p.publisher.put(payload)
        self.published[role] = self.published.get(role, 0) + 1

    def publish_once(self) -> dict[str, int]:
        """One of each: the frames, the voxels, the objects, the occupancy grid. Returns the
        number of voxels, objects and grid cells published."""
        stamp_ns = time.time_ns()
        self.labels = self.client.labels(self.map_id)
        if (
            self.world_frame
            and self.world_frame != self.frame_id
            and "tf_static" not in self.published
        ):
            self._put(
                "tf_static", transforms(self.world_frame, {self.frame_id: np.eye(4)}, stamp_ns)
            )
        poses = {
            f"tcsm/{a.agent_id}": np.asarray(a.T_W_S)
            for a in self.client.agents(self.map_id).agents
            if a.T_W_S is not None
        }
        if poses:
            self._put("tf", transforms(self.frame_id, poses, stamp_ns))
        voxels = self.client.voxels(self.map_id)
        self._put(
            "voxels", voxel_cloud(voxels, self.labels, self.voxel_size_m, self.frame_id, stamp_ns)
        )
        objects = self.client.objects(self.map_id)
        self._put("objects", object_markers(objects, self.labels, self.frame_id, stamp_ns))
        box = self.box or self._extent(voxels)
        cells = 0
        if box is not None:
            layers = self.client.layers(self.map_id, box, floor_z_m=self.floor_z_m)
            self._put("map", occupancy_grid(layers, self.frame_id, stamp_ns, self.floor_z_m))
            cells = int(np.prod(layers["grid"]["shape"]))
        return {"voxels": len(voxels["label"]), "objects": len(objects.objects), "cells": cells}

    def _extent(self, voxels: dict) -> tuple[float, float, float, float] | None:
        """The map's extent from above, a voxel of margin around it (None for an empty map)."""
        index = np.asarray(voxels["index"]).reshape(-1, 3)
        if not len(index):
            return None
        low = (index[:, :2].min(axis=0) - 1) * self.voxel_size_m
        high = (index[:, :2].max(axis=0) + 2) * self.voxel_size_m
        return (float(low[0]), float(low[1]), float(high[0]), float(high[1]))


def run_publish(args) -> int:
    """Publish a map into ROS 2 (an OccupancyGrid for nav2, voxels, objects and frames for RViz)
    through zenoh-bridge-ros2dds or rmw_zenoh."""
    try:
        names = RosNames(args.ros_middleware, args.namespace, args.domain_id)
        box = _box(args.box) if args.box else None
        if not args.rate_hz > 0:
            raise ValueError(f"--rate-hz must be > 0, got {args.rate_hz}")
    except ValueError as error:
        print(f"tcsm bridge ros2-out: {error}", file=sys.stderr)
        return 2
    options = {"token": args.token} if args.token else {}
    endpoints = args.connect or ["tcp/127.0.0.1:7447"]
    with MapClient.http(args.server, **options) as client:
        try:
            until_reachable(lambda: client.stats(args.map), args.retry_for_s)
        except TcsmError as error:
            print(f"tcsm bridge ros2-out: {error}", file=sys.stderr)
            return 1
        try:
            session = zenoh.open(
                zenoh_config("client", connect=endpoints, settings=SESSION_SETTINGS)
            )
        except zenoh.ZError as error:
            print(
                f"tcsm bridge ros2-out: cannot reach zenoh at {', '.join(endpoints)}: {error}",
                file=sys.stderr,
            )
            return 1
        with session:
            publisher = MapRosPublisher(
                session,
                client,
                args.map,
                names,
                frame_id=args.frame_id,
                world_frame=args.world_frame,
                box=box,
                floor_z_m=args.floor_z_m,
            )
            try:
                return _publish_every_period(publisher, args)
            except KeyboardInterrupt:
                return 0
            finally:
                publisher.close()


def _publish_every_period(publisher: MapRosPublisher, args) -> int:
    """Publish every 1 / --rate-hz s until --max-cycles or --duration-s (or an interrupt)."""
    keys = publisher.keys()
    print(
        f"tcsm bridge ros2-out: map {args.map} -> "
        f"{', '.join(keys[r] for r in ('map', 'voxels', 'objects'))}"
        f" ({args.ros_middleware}) every {1 / args.rate_hz:g} s",
        flush=True,
    )
    deadline = None if args.duration_s is None else time.monotonic() + args.duration_s
    cycles = 0
    while (args.max_cycles is None or cycles < args.max_cycles) and (
        deadline is None or time.monotonic() < deadline
    ):
        started = time.monotonic()
        try:
            counts = publisher.publish_once()
        except TcsmError as error:
            print(f"tcsm bridge ros2-out: {error}", file=sys.stderr)
            return 1
        cycles += 1
        if cycles == 1 or cycles % 30 == 0:
            print(
                f"published {counts['voxels']} voxels, {counts['objects']} objects, "
                f"{counts['cells']} grid cells (cycle {cycles})",
                flush=True,
            )
        time.sleep(max(0.0, 1 / args.rate_hz - (time.monotonic() - started)))
    return 0


def _box(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if (
        len(values) != 4
        or not all(np.isfinite(values))
        or values[0] >= values[2]
        or values[1] >= values[3]
    ):
        raise ValueError(f"--box is x_min,y_min,x_max,y_max in metres with min < max, got {text!r}")
    return values


def register(kinds) -> None:
    """`tcsm bridge ros2-out`, a subcommand of `tcsm bridge` (`tcsm.client.ros.bridge`)."""
    out = kinds.add_parser(
        "ros2-out",
        help="the map into ROS 2: an OccupancyGrid for nav2, voxels, objects and frames for RViz",
        description=run_publish.__doc__,
    )
    add = out.add_argument
    add("--map", required=True, help="the map to publish")
    add(
        "--ros-middleware",
        choices=MIDDLEWARES,
        default="bridge",
        help="bridge: "
        "zenoh-bridge-ros2dds's keys (default); rmw_zenoh: ROS 2's zenoh middleware (keys, "
        "attachments, liveliness tokens)",
    )
    add(
        "--namespace",
        default="",
        help="the bridge's namespace (bridge) or the ROS namespace "
        "(rmw_zenoh) the topics go under (default none)",
    )
    add(
        "--domain-id",
        type=int,
        default=int(os.environ.get("ROS_DOMAIN_ID", "0")),
        help="the ROS domain (rmw_zenoh; default $ROS_DOMAIN_ID or 0)",
    )
    add("--frame-id", default="map", help="the frame the map is published in (default map)")
    add(
        "--world-frame",
        default="world",
        help="published as the map frame's parent on "
        "/tf_static (identity; default world; the same name as --frame-id: none)",
    )
    add(
        "--box",
        default=None,
        metavar="X0,Y0,X1,Y1",
        help="the occupancy grid's box in metres (default: the map's extent)",
    )
    add("--floor-z-m", type=float, default=0.0, help="the robot's floor height (default 0)")
    add("--rate-hz", type=float, default=1.0, help="publications per second (default 1)")
    add("--server", default="http://127.0.0.1:8000", help="the server's REST URL")
    add(
        "--token",
        default=os.environ.get("TCSM_TOKEN"),
        help="the access token (default $TCSM_TOKEN)",
    )
    add(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="the zenoh endpoint "
        "of zenoh-bridge-ros2dds or rmw_zenohd (repeatable; default tcp/127.0.0.1:7447)",
    )
    add(
        "--retry-for-s", type=float, default=30.0, help="wait this long for the server (default 30)"
    )
    add("--max-cycles", type=int, default=None, help="stop after this many publications")
    add("--duration-s", type=float, default=None, help="stop after this many seconds")
    out.set_defaults(func=run_publish)

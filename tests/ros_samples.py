"""The 3DMatch sample (tests/data/3dmatch-sample: three real Kinect frames) as ROS 2 messages, and
rosbag2 files of them written with rosbags' writer, for tests/test_rosbag.py and
tests/test_ros2_bridge.py.

The TF tree is a robot's usual one: `world -> odom` (static), `odom -> camera_link` (dynamic, two
samples 20 ms either side of each depth stamp, whose interpolation at the stamp is the frame's
pose exactly) and `camera_link -> camera_depth_optical_frame` (static, REP 103's optical rotation).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from tcsm.client.ros.messages import typestore
from tcsm.schemas.camera import Intrinsics
from tcsm.schemas.frame import UNLABELED, Frame

SAMPLE = Path(__file__).parent / "data" / "3dmatch-sample"
FIRST_STAMP_NS = 1_700_000_000_000_000_000
FRAME_PERIOD_NS = 100_000_000  # 10 Hz
TF_OFFSET_NS = 20_000_000  # the dynamic samples bracket each depth stamp by 20 ms
TF_SWING_RAD, TF_SWING_M = 0.05, 0.03  # how far the bracketing samples are from the pose
WORLD, ODOM, LINK, OPTICAL = "world", "odom", "camera_link", "camera_depth_optical_frame"
CLASSES = 4  # the synthetic segmenter's classes: depth bands of one metre
CLASS_NAMES = ["near", "middle", "far", "farthest"]


def _matrix(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


# world -> odom: some fixed transform; camera_link -> optical: x right, y down, z forward from
# x forward, y left, z up (a pure rotation, so interpolating odom -> camera_link lands exactly)
T_WORLD_ODOM = _matrix(Rotation.from_euler("xyz", [0.1, -0.2, 0.7]).as_matrix(), [0.5, -1.0, 0.2])
T_LINK_OPTICAL = _matrix(
    np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.0, 0.0, 0.0]
)


@dataclass(frozen=True)
class SampleFrame:
    depth_mm: np.ndarray  # (480, 640) uint16
    labels: np.ndarray  # (480, 640) uint16: a depth band's class (UNLABELED where no depth)
    confidences: np.ndarray  # (480, 640) float32
    T_W_S: np.ndarray  # the sample's pose, rotation made exactly orthonormal (a TF quaternion's)
    stamp_ns: int


def intrinsics() -> Intrinsics:
    K = np.loadtxt(SAMPLE / "camera-intrinsics.txt")
    return Intrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=640, height=480)


def sample_frames() -> list[SampleFrame]:
    frames = []
    for i in range(3):
        stem = SAMPLE / "seq-01" / f"frame-{i:06d}"
        depth_mm = np.array(Image.open(f"{stem}.depth.png")).astype(np.uint16)
        pose = np.loadtxt(f"{stem}.pose.txt")
        # the file's rotation is orthonormal to 1e-6; a TF message carries it as a quaternion, so
        # the frames integrated directly use that same rotation
        pose[:3, :3] = Rotation.from_quat(Rotation.from_matrix(pose[:3, :3]).as_quat()).as_matrix()
        labels = np.minimum(depth_mm // 1000, CLASSES - 1).astype(np.uint16)
        labels[depth_mm == 0] = UNLABELED
        confidences = (0.5 + 0.1 * (np.arange(640, dtype=np.float32) % 5))[None, :].repeat(480, 0)
        frames.append(
            SampleFrame(depth_mm, labels, confidences, pose, FIRST_STAMP_NS + i * FRAME_PERIOD_NS)
        )
    return frames


def direct_frames(
    frames: list[SampleFrame], *, labelled: bool, agent_id: str = "rosbag"
) -> list[Frame]:
    """The tcsm Frames a reader must give for these sample frames."""
    K = intrinsics()
    return [
        Frame(
            depth=f.depth_mm,
            labels=f.labels if labelled else np.full(f.depth_mm.shape, UNLABELED, np.uint16),
            confidences=f.confidences if labelled else np.full(f.depth_mm.shape, 255, np.uint8),
            intrinsics=K,
            T_W_S=f.T_W_S,
            agent_id=agent_id,
            agent_seq=i,
            stamp_s=f.stamp_ns * 1e-9,
        )
        for i, f in enumerate(frames)
    ]


# ---- messages (rosbags' type store classes, serialised to CDR by the tests) ----


def _types():
    return typestore().types


def header(stamp_ns: int, frame_id: str):
    t = _types()
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        ),
        frame_id=frame_id,
    )


def image(
    array: np.ndarray, encoding: str, stamp_ns: int, frame_id: str = OPTICAL, *, pad_bytes: int = 0
):
    """A sensor_msgs/Image of `array` (rows padded by `pad_bytes`, as some drivers do)."""
    array = np.ascontiguousarray(array.astype(array.dtype.newbyteorder("<")))
    height, width = array.shape
    rows = array.view(np.uint8).reshape(height, -1)
    if pad_bytes:
        rows = np.hstack([rows, np.zeros((height, pad_bytes), np.uint8)])
    return _types()["sensor_msgs/msg/Image"](
        header=header(stamp_ns, frame_id),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=rows.shape[1],
        data=rows.reshape(-1),
    )


def camera_info(
    stamp_ns: int,
    K: Intrinsics | None = None,
    *,
    d=(0.0, 0.0, 0.0, 0.0, 0.0),
    width: int | None = None,
    height: int | None = None,
):
    K = K or intrinsics()
    t = _types()
    return t["sensor_msgs/msg/CameraInfo"](
        header=header(stamp_ns, OPTICAL),
        height=height or K.height,
        width=width or K.width,
        distortion_model="plumb_bob",
        d=np.array(d, dtype=np.float64),
        k=np.array([K.fx, 0, K.cx, 0, K.fy, K.cy, 0, 0, 1], dtype=np.float64),
        r=np.eye(3).reshape(-1),
        p=np.array([K.fx, 0, K.cx, 0, 0, K.fy, K.cy, 0, 0, 0, 1, 0], dtype=np.float64),
        binning_x=0,
        binning_y=0,
        roi=t["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def transform(T: np.ndarray, stamp_ns: int, parent: str, child: str, *, quaternion_xyzw=None):
    t = _types()
    q = Rotation.from_matrix(T[:3, :3]).as_quat() if quaternion_xyzw is None else quaternion_xyzw
    return t["geometry_msgs/msg/TransformStamped"](
        header=header(stamp_ns, parent),
        child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )


def tf_message(transforms: list):
    return _types()["tf2_msgs/msg/TFMessage"](transforms=transforms)


def static_tf(stamp_ns: int = FIRST_STAMP_NS):
    return tf_message(
        [
            transform(T_WORLD_ODOM, stamp_ns, WORLD, ODOM),
            transform(T_LINK_OPTICAL, stamp_ns, LINK, OPTICAL),
        ]
    )


def dynamic_tf(frame: SampleFrame) -> list:
    """Two /tf messages of odom -> camera_link, 20 ms before and after the frame's stamp, turned and
    moved either way so that their interpolation at the stamp is the frame's pose."""
    messages = []
    for sign in (-1, 1):
        swing = _matrix(
            Rotation.from_rotvec([0.0, 0.0, sign * TF_SWING_RAD]).as_matrix(), [0.0, 0.0, 0.0]
        )
        pose = frame.T_W_S @ swing
        pose[:3, 3] += sign * TF_SWING_M
        T_odom_link = np.linalg.inv(T_WORLD_ODOM) @ pose @ np.linalg.inv(T_LINK_OPTICAL)
        messages.append(
            (
                frame.stamp_ns + sign * TF_OFFSET_NS,
                tf_message(
                    [transform(T_odom_link, frame.stamp_ns + sign * TF_OFFSET_NS, ODOM, LINK)]
                ),
            )
        )
    return messages


def serialize(msg, msgtype: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msgtype))


def write_bag(path: Path, storage: str, messages: list[tuple[str, str, int, object]]) -> Path:
    """A rosbag2 (`storage` "sqlite3" or "mcap") of (topic, msgtype, log time ns, message), written
    with rosbags' writer; the path of its one storage file."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        connections = {}
        for topic, msgtype, _, _ in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=typestore())
        for topic, msgtype, log_ns, msg in sorted(messages, key=lambda m: m[2]):
            writer.write(connections[topic], log_ns, serialize(msg, msgtype))
    return next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))


IMAGE, INFO, TF = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "tf2_msgs/msg/TFMessage"
DEPTH_TOPIC, INFO_TOPIC = "/camera/depth/image_raw", "/camera/depth/camera_info"
LABELS_TOPIC, CONFIDENCE_TOPIC = "/segmenter/labels", "/segmenter/confidence"


def sample_messages(
    frames: list[SampleFrame], *, labelled: bool = True, depth_encoding: str = "16UC1", info=None
) -> list[tuple[str, str, int, object]]:
    """The bag's messages for these frames: tf_static first, then per frame its TF samples, camera
    info, depth (and labels, confidences: the labels as mono8, the confidences as 32FC1)."""
    messages = [("/tf_static", TF, FIRST_STAMP_NS - 1, static_tf())]
    for f in frames:
        for log_ns, msg in dynamic_tf(f):
            messages.append(("/tf", TF, log_ns, msg))
        messages.append((INFO_TOPIC, INFO, f.stamp_ns, info or camera_info(f.stamp_ns)))
        depth = f.depth_mm if depth_encoding == "16UC1" else (f.depth_mm.astype(np.float32) / 1000)
        messages.append(
            (
                DEPTH_TOPIC,
                IMAGE,
                f.stamp_ns + 1,
                image(depth, depth_encoding, f.stamp_ns, pad_bytes=64),
            )
        )
        if labelled:
            # no depth there: ignored
            labels8 = np.where(f.labels == UNLABELED, 0, f.labels).astype(np.uint8)
            messages.append(
                (LABELS_TOPIC, IMAGE, f.stamp_ns + 2, image(labels8, "mono8", f.stamp_ns))
            )
            messages.append(
                (CONFIDENCE_TOPIC, IMAGE, f.stamp_ns + 3, image(f.confidences, "32FC1", f.stamp_ns))
            )
    return messages


@cache
def ros1_typestore():
    """rosbags' Noetic types, and tf2_msgs/TFMessage, which that store lacks."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF))
    return store


def as_ros1(msg):
    """The ROS 1 message of a ROS 2 one (a Header has a `seq`, CameraInfo's matrices are
    capitals)."""
    cls = ros1_typestore().types[msg.__msgtype__]
    fields = {}
    for name in cls.__dataclass_fields__:
        if name == "__msgtype__":
            continue
        if name == "seq":
            fields[name] = 0
            continue
        value = getattr(msg, name.lower())
        if hasattr(value, "__msgtype__"):
            value = as_ros1(value)
        elif isinstance(value, list):
            value = [as_ros1(v) if hasattr(v, "__msgtype__") else v for v in value]
        fields[name] = value
    return cls(**fields)


def write_bag1(path: Path, messages: list[tuple[str, str, int, object]]) -> Path:
    """A ROS 1 bag of the same (topic, msgtype, log time ns, ROS 2 message) list, rosbags'
    writer."""
    from rosbags.rosbag1 import Writer

    ros1 = ros1_typestore()
    with Writer(path) as writer:
        connections = {}
        for topic, msgtype, _, _ in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=ros1)
        for topic, msgtype, log_ns, msg in sorted(messages, key=lambda m: m[2]):
            writer.write(
                connections[topic], log_ns, bytes(ros1.serialize_ros1(as_ros1(msg), msgtype))
            )
    return path

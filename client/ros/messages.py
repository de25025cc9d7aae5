"""ROS 2 messages into tcsm frames, shared by the rosbag2 reader
(`tcsm.client.recordings.rosbag`) and the live bridge (`tcsm.client.ros.bridge`):
sensor_msgs/Image and CameraInfo into arrays and intrinsics, tf2_msgs/TFMessage into a TF buffer
that interpolates, and the pairing of depth, labels and confidences by stamp. Messages are
decoded with rosbags' type store: no ROS installation.

Conventions (REP 103, REP 105, REP 118): a camera's optical frame is OpenCV's (x right, y down,
z forward), which is tcsm's `S`; depth images are `16UC1` millimetres or `32FC1` metres; a
transform `parent -> child` in a TFMessage maps child points into the parent (`T_parent_child`).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from functools import cache

import numpy as np

from tcsm.client.recordings.base import Skips, SourceError
from tcsm.schemas.camera import Intrinsics
from tcsm.schemas.frame import DEFAULT_MAX_DEPTH_M, DEFAULT_MIN_DEPTH_M, UNLABELED, Frame

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

# encoding -> numpy dtype per role; REP 118 for depth, sensor_msgs/image_encodings.hpp for the rest
DEPTH_ENCODINGS = {"16UC1": np.uint16, "mono16": np.uint16, "32FC1": np.float32}
LABEL_ENCODINGS = {"mono16": np.uint16, "16UC1": np.uint16, "mono8": np.uint8, "8UC1": np.uint8}
CONFIDENCE_ENCODINGS = {"mono8": np.uint8, "8UC1": np.uint8, "32FC1": np.float32}
# a TF quaternion further than this from unit norm is not a rotation (ROS nodes normalise to ~1e-9)
QUATERNION_NORM_TOLERANCE = 1e-3
# OpenCV's models for the CameraInfo distortion models of sensor_msgs/distortion_models.hpp
UNDISTORTABLE_MODELS = ("plumb_bob", "rational_polynomial", "equidistant")


class RosDataError(SourceError):
    """A recording or a live stream whose messages cannot become frames; says what and where."""


@cache
def typestore():
    """rosbags' ROS 2 Humble type store (Image, CameraInfo and TFMessage are the same in every
    distribution since Foxy), built once."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def stamp_ns(header) -> int:
    """A std_msgs/Header's stamp in integer nanoseconds (exact, so stamps pair by equality)."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def image_array(msg, role: str, encodings: dict, topic: str) -> np.ndarray:
    """The (height, width) array of a single-channel sensor_msgs/Image, rows cut to `width`
    (`step` may pad them), in native byte order."""
    if msg.encoding not in encodings:
        raise RosDataError(
            f"{role} image on {topic} has encoding {msg.encoding!r}; "
            f"allowed: {', '.join(encodings)}"
        )
    dtype = np.dtype(encodings[msg.encoding]).newbyteorder(">" if msg.is_bigendian else "<")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < width * dtype.itemsize or data.size != height * step:
        raise RosDataError(
            f"{role} image on {topic} has {data.size} bytes, but height {height} x "
            f"step {step} for width {width} of {msg.encoding} needs {height * step}"
        )
    rows = data.reshape(height, step)[:, : width * dtype.itemsize]
    image = np.ascontiguousarray(rows).view(dtype).reshape(height, width)
    return image.astype(dtype.newbyteorder("="))


@dataclass(frozen=True)
class Camera:
    """A CameraInfo as tcsm needs it: pinhole intrinsics, and the undistortion maps when the
    camera is distorted and undistortion was asked for."""

    intrinsics: Intrinsics
    undistort_maps: tuple | None = None

    def undistort(self, image: np.ndarray) -> np.ndarray:
        if self.undistort_maps is None:
            return image
        import cv2

        # nearest neighbour: depths and class ids must not be blended across edges
        return cv2.remap(image, *self.undistort_maps, interpolation=cv2.INTER_NEAREST)


def camera_from_info(msg, topic: str, *, undistort: bool = False) -> Camera:
    """A sensor_msgs/CameraInfo as a `Camera`; a distorted one is refused unless `undistort`.
    (ROS 1's CameraInfo names its matrices in capitals: K, D.)"""
    k = [float(v) for v in (msg.k if hasattr(msg, "k") else msg.K)]
    intrinsics = Intrinsics(
        fx=k[0], fy=k[4], cx=k[2], cy=k[5], width=int(msg.width), height=int(msg.height)
    )
    d = np.asarray(msg.d if hasattr(msg, "d") else msg.D, dtype=np.float64)
    if not np.any(d):
        return Camera(intrinsics)
    if not undistort:
        raise RosDataError(
            f"camera info on {topic} is distorted ({msg.distortion_model} with d = {d.tolist()}); "
            "tcsm fuses pinhole images: give --undistort (needs OpenCV: pip install 'tcsm[ros]' "
            "opencv-python-headless) or publish rectified images (image_proc) and their camera info"
        )
    if msg.distortion_model not in UNDISTORTABLE_MODELS:
        raise RosDataError(
            f"camera info on {topic} has distortion model {msg.distortion_model!r}; "
            f"--undistort knows {', '.join(UNDISTORTABLE_MODELS)}"
        )
    try:
        import cv2
    except ImportError:
        raise RosDataError("--undistort needs OpenCV: pip install opencv-python-headless") from None
    camera_matrix = np.array(k, dtype=np.float64).reshape(3, 3)
    size = (intrinsics.width, intrinsics.height)
    # the undistorted image keeps the same pinhole matrix, so `intrinsics` stay valid for it
    if msg.distortion_model == "equidistant":
        maps = cv2.fisheye.initUndistortRectifyMap(
            camera_matrix, d[:4], np.eye(3), camera_matrix, size, cv2.CV_32FC1
        )
    else:
        maps = cv2.initUndistortRectifyMap(
            camera_matrix, d, np.eye(3), camera_matrix, size, cv2.CV_32FC1
        )
    return Camera(intrinsics, tuple(maps))


def frame_from_images(
    depth_msg,
    camera: Camera,
    T_W_S: np.ndarray,
    *,
    agent_id: str,
    agent_seq: int,
    labels_msg=None,
    confidence_msg=None,
    topics: dict[str, str] | None = None,
    min_depth_m: float = DEFAULT_MIN_DEPTH_M,
    max_depth_m: float = DEFAULT_MAX_DEPTH_M,
) -> Frame:
    """One tcsm Frame from a depth image, optional label and confidence images of the same stamp,
    the camera and the pose `T_W_S` of the depth's optical frame at that stamp. Without labels
    the pixels are geometry only (`UNLABELED`); without confidences a label counts as certain."""
    topics = topics or {}
    depth_topic = topics.get("depth", "the depth topic")
    depth = image_array(depth_msg, "depth", DEPTH_ENCODINGS, depth_topic)
    expected = (camera.intrinsics.height, camera.intrinsics.width)
    if depth.shape != expected:
        raise RosDataError(
            f"depth on {depth_topic} is {depth.shape[1]}x{depth.shape[0]} but camera info on "
            f"{topics.get('camera_info', 'the camera info topic')} says {expected[1]}x{expected[0]}"
        )
    images = {"depth": depth}
    if labels_msg is not None:
        images["labels"] = image_array(
            labels_msg, "labels", LABEL_ENCODINGS, topics.get("labels", "the labels topic")
        )
    if confidence_msg is not None:
        images["confidences"] = image_array(
            confidence_msg,
            "confidence",
            CONFIDENCE_ENCODINGS,
            topics.get("confidences", "the confidence topic"),
        )
    for role, image in images.items():
        if image.shape != depth.shape:
            raise RosDataError(
                f"{role} on {topics.get(role, role)} is "
                f"{image.shape[1]}x{image.shape[0]} but depth on {depth_topic} is "
                f"{depth.shape[1]}x{depth.shape[0]}"
            )
    images = {role: camera.undistort(image) for role, image in images.items()}
    labels = images.get("labels")
    if labels is None:
        labels = np.full(depth.shape, UNLABELED, np.uint16)
    else:
        labels = labels.astype(np.uint16)
    confidences = images.get("confidences", np.full(depth.shape, 255, np.uint8))
    if confidences.dtype == np.float32:
        confidences = np.clip(np.nan_to_num(confidences, nan=0.0), 0.0, 1.0).astype(np.float32)
    return Frame(
        depth=images["depth"],
        labels=labels,
        confidences=confidences,
        intrinsics=camera.intrinsics,
        T_W_S=T_W_S,
        agent_id=agent_id,
        agent_seq=agent_seq,
        stamp_s=stamp_ns(depth_msg.header) * 1e-9,
        min_depth_m=min_depth_m,
        max_depth_m=max_depth_m,
    )


def _rotation(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = q_xyzw
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _matrix(translation: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rotation(q_xyzw)
    T[:3, 3] = translation
    return T


def slerp(q0: np.ndarray, q1: np.ndarray, fraction: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (the shorter arc), as tf2 interpolates."""
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    # within 3e-5 rad: sin(theta) vanishes; the normalised lerp is off by < 1e-14
    if dot > 1.0 - 1e-10:
        q = q0 + fraction * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(dot)
    return (math.sin((1 - fraction) * theta) * q0 + math.sin(fraction * theta) * q1) / math.sin(
        theta
    )


@dataclass
class _Edge:
    """The samples of one parent -> child transform, sorted by stamp (one sample for a static
    one)."""

    static: bool
    stamps_ns: list[int] = field(default_factory=list)
    translations: list[np.ndarray] = field(default_factory=list)
    quaternions: list[np.ndarray] = field(default_factory=list)

    def add(self, stamp: int, translation: np.ndarray, q: np.ndarray) -> None:
        if self.static:
            self.stamps_ns, self.translations, self.quaternions = [stamp], [translation], [q]
            return
        i = bisect.bisect_left(self.stamps_ns, stamp)
        if i < len(self.stamps_ns) and self.stamps_ns[i] == stamp:
            self.translations[i], self.quaternions[i] = translation, q
            return
        self.stamps_ns.insert(i, stamp)
        self.translations.insert(i, translation)
        self.quaternions.insert(i, q)

    def at(self, stamp: int, tolerance_ns: int) -> np.ndarray | None:
        """T_parent_child at `stamp`: interpolated between the samples either side when both are
        within `tolerance_ns`, else the nearest sample within it; None when there is none."""
        if self.static:
            return _matrix(self.translations[0], self.quaternions[0])
        stamps = self.stamps_ns
        i = bisect.bisect_left(stamps, stamp)
        if i < len(stamps) and stamps[i] == stamp:
            return _matrix(self.translations[i], self.quaternions[i])
        before, after = i - 1, i
        near_before = before >= 0 and stamp - stamps[before] <= tolerance_ns
        near_after = after < len(stamps) and stamps[after] - stamp <= tolerance_ns
        if near_before and near_after:
            fraction = (stamp - stamps[before]) / (stamps[after] - stamps[before])
            t = (1 - fraction) * self.translations[before] + fraction * self.translations[after]
            return _matrix(t, slerp(self.quaternions[before], self.quaternions[after], fraction))
        if near_before or near_after:
            j = before if near_before else after
            return _matrix(self.translations[j], self.quaternions[j])
        return None


class TfBuffer:
    """A TF tree from /tf and /tf_static messages; `lookup` gives `T_target_source` at a stamp by
    walking both frames up to their common ancestor, each dynamic link interpolated."""

    def __init__(self, tolerance_s: float = 0.05) -> None:
        self.tolerance_ns = int(round(tolerance_s * 1e9))
        self.parents: dict[str, str] = {}  # child frame -> parent frame (a tree: one parent each)
        self.edges: dict[str, _Edge] = {}  # child frame -> its link to the parent
        self.newest_ns = -1  # the newest dynamic sample seen (the live bridge waits for it)

    def add_message(self, msg, *, static: bool, topic: str) -> None:
        for transform in msg.transforms:
            parent = transform.header.frame_id.lstrip("/")
            child = transform.child_frame_id.lstrip("/")
            r, t = transform.transform.rotation, transform.transform.translation
            q = np.array([r.x, r.y, r.z, r.w], dtype=np.float64)
            translation = np.array([t.x, t.y, t.z], dtype=np.float64)
            stamp = stamp_ns(transform.header)
            norm = float(np.linalg.norm(q))
            if not (
                np.all(np.isfinite(q))
                and np.all(np.isfinite(translation))
                and abs(norm - 1.0) <= QUATERNION_NORM_TOLERANCE
            ):
                raise RosDataError(
                    f"transform {parent} -> {child} on {topic} at stamp {stamp * 1e-9:.9f} s is "
                    f"not a rigid transform: translation {translation.tolist()}, quaternion "
                    f"(x, y, z, w) {q.tolist()} of norm {norm:.6g} (must be finite with norm 1 "
                    f"within {QUATERNION_NORM_TOLERANCE})"
                )
            edge = self.edges.get(child)
            if edge is None or self.parents[child] != parent or edge.static != static:
                edge = self.edges[child] = _Edge(static)
                self.parents[child] = parent
            edge.add(stamp, translation, q / norm)
            if not static:
                self.newest_ns = max(self.newest_ns, stamp)

    def frames(self) -> set[str]:
        return set(self.parents) | set(self.parents.values())

    def chain(self, frame: str) -> list[str]:
        """`frame` and its ancestors up to the root."""
        chain = [frame]
        while chain[-1] in self.parents and len(chain) <= len(self.parents):
            chain.append(self.parents[chain[-1]])
        return chain

    def root(self, frame: str) -> str:
        return self.chain(frame)[-1]

    def _to_ancestor(self, frame: str, ancestor: str, stamp: int) -> np.ndarray | None:
        T = np.eye(4)
        while frame != ancestor:
            link = self.edges[frame].at(stamp, self.tolerance_ns)
            if link is None:
                return None
            T = link @ T
            frame = self.parents[frame]
        return T

    def lookup(self, target: str, source: str, stamp: int) -> np.ndarray | None:
        """T_target_source at `stamp` (ns), or None when a link has no sample within the tolerance
        or the frames are not connected."""
        up_source, up_target = self.chain(source), self.chain(target)
        common = next((f for f in up_source if f in up_target), None)
        if common is None:
            return None
        T_common_source = self._to_ancestor(source, common, stamp)
        T_common_target = self._to_ancestor(target, common, stamp)
        if T_common_source is None or T_common_target is None:
            return None
        return np.linalg.inv(T_common_target) @ T_common_source


class StampSync:
    """Pairs a depth image with the label and confidence images of the same stamp (exact, as an
    RGB-D driver and its segmenter stamp them). A depth image whose partners do not come within
    `max_pending` newer images is dropped and counted in `skipped`."""

    def __init__(self, roles: tuple[str, ...], max_pending: int = 30) -> None:
        self.roles = roles  # "depth" first, then "labels" and/or "confidences"
        self.max_pending = max_pending
        self.pending: dict[str, dict[int, object]] = {role: {} for role in roles}
        self.skipped = Skips()

    def add(self, role: str, stamp: int, msg) -> tuple[int, dict] | None:
        """Add one image; the complete set ({role: msg}) of its stamp when this completes it."""
        waiting = self.pending[role]
        waiting[stamp] = msg
        if all(stamp in self.pending[r] for r in self.roles):
            return stamp, {r: self.pending[r].pop(stamp) for r in self.roles}
        if len(waiting) > self.max_pending:
            oldest = min(waiting)
            del waiting[oldest]
            self._count_incomplete(role)
        return None

    def _count_incomplete(self, role: str, count: int = 1) -> None:
        others = " and ".join(r for r in self.roles if r != "depth")
        if role == "depth":
            self.skipped[f"depth image with no {others} image of the same stamp"] += count
        else:
            self.skipped[f"{role} image with no depth image of the same stamp"] += count

    def finish(self) -> None:
        """Count what is still waiting for a partner (the end of a recording)."""
        for role, waiting in self.pending.items():
            if waiting:
                self._count_incomplete(role, len(waiting))
                waiting.clear()

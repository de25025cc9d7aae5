"""`RosbagSource`: the frames of a ROS 2 recording (rosbag2 `.db3` or `.mcap`, a bag directory
with its metadata.yaml, or a ROS 1 `.bag`), read with `rosbags` (no ROS installation).

A frame is a depth image (16UC1 mm or 32FC1 m), the label and confidence images of the same
stamp when the bag has them, the camera info, and the pose of the depth's optical frame in the
world frame from /tf and /tf_static at the depth's stamp (interpolated; a frame with no
transform within the tolerance is skipped and counted in `skipped`). Topics and frames not named
are found by listing the bag (`RosbagSource.describe()` says which were taken).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from tcsm.client.recordings.base import Skips, SourceOptions, agent_id_for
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
from tcsm.schemas.frame import DEFAULT_MAX_DEPTH_M, DEFAULT_MIN_DEPTH_M, Frame

ROSBAG_SUFFIXES = (".db3", ".mcap", ".bag")
# an Image topic whose name holds one of these words is taken for that role when none is named
ROLE_WORDS = {
    "depth": ("depth",),
    "labels": ("label", "semantic", "segment", "class"),
    "confidences": ("confidence",),
}


def is_rosbag(path: str | Path) -> bool:
    """Whether `path` is a recording this reader opens (for the ingest CLI's format table)."""
    path = Path(path)
    return path.suffix in ROSBAG_SUFFIXES or (path.is_dir() and (path / "metadata.yaml").exists())


class RosbagSource:
    """The frames of one recording (a `tcsm.client.recordings.Source`); `frames()` yields them in
    the bag's order, `skipped` counts the depth images that gave none, by reason."""

    format = "rosbag2"

    def __init__(
        self,
        path: str | Path,
        *,
        agent_id: str | None = None,
        depth_topic: str | None = None,
        camera_info_topic: str | None = None,
        labels_topic: str | None = None,
        confidence_topic: str | None = None,
        world_frame: str | None = None,
        camera_frame: str | None = None,
        tf_tolerance_s: float = 0.05,
        stride: int = 1,
        undistort: bool = False,
        min_depth_m: float = DEFAULT_MIN_DEPTH_M,
        max_depth_m: float = DEFAULT_MAX_DEPTH_M,
    ) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise RosDataError(f"{self.path} does not exist")
        if stride < 1:
            raise RosDataError(f"stride must be >= 1, got {stride}")
        self.agent_id = agent_id or agent_id_for(self.path)
        self.stride, self.undistort = stride, undistort
        self.min_depth_m, self.max_depth_m = min_depth_m, max_depth_m
        self.world_frame, self.camera_frame = world_frame, camera_frame
        self.tf_tolerance_s = tf_tolerance_s
        self.skipped = Skips()
        self._list_topics()
        self.depth_topic = self._topic("depth", depth_topic, IMAGE, required=True)
        self.camera_info_topic = self._camera_info_topic(camera_info_topic)
        self.labels_topic = self._topic("labels", labels_topic, IMAGE, required=False)
        self.confidence_topic = self._topic("confidences", confidence_topic, IMAGE, required=False)
        for topic in ("/tf_static", "/tf"):
            if topic in self.topics and self.topics[topic] != TF_MESSAGE:
                raise RosDataError(
                    f"{topic} in {self.path} is {self.topics[topic]}, not {TF_MESSAGE}"
                )
        if "/tf" not in self.topics and "/tf_static" not in self.topics:
            raise RosDataError(
                f"{self.path} has neither /tf nor /tf_static, so no camera pose; "
                f"its topics are: {self._topic_list()}"
            )

    def _list_topics(self) -> None:
        """The bag's topics, their message types and counts, without reading a message."""
        from rosbags.highlevel import AnyReader, AnyReaderError

        try:
            with AnyReader([self.path], default_typestore=typestore()) as reader:
                self.topics = {c.topic: c.msgtype for c in reader.connections}
                self.counts = Counter()
                for c in reader.connections:
                    self.counts[c.topic] += c.msgcount
                self.message_count = sum(self.counts.values())
        except AnyReaderError as error:
            raise RosDataError(f"{self.path} is not a readable ROS bag: {error}") from None
        if self.message_count == 0:
            raise RosDataError(
                f"{self.path} is an empty bag: it has no messages"
                + (f" (topics: {self._topic_list()})" if self.topics else "")
            )

    def __len__(self) -> int:
        """The depth images `frames()` will try (after the stride), for a progress bar."""
        return (self.counts[self.depth_topic] + self.stride - 1) // self.stride

    def _topic_list(self) -> str:
        return ", ".join(f"{topic} ({msgtype})" for topic, msgtype in sorted(self.topics.items()))

    def _topic(self, role: str, named: str | None, msgtype: str, *, required: bool) -> str | None:
        if named is not None:
            return self._topic_named(named, msgtype, role)
        images = [t for t, m in self.topics.items() if m == msgtype and "compressed" not in t]
        candidates = sorted(
            t for t in images if any(word in t.lower() for word in ROLE_WORDS[role])
        )
        if role != "depth":  # a depth topic is never also the labels or confidence topic
            candidates = [t for t in candidates if t != getattr(self, "depth_topic", None)]
        if role == "labels":  # /segmenter/confidence is the segmenter's, but not its labels
            candidates = [
                t for t in candidates if not any(w in t.lower() for w in ROLE_WORDS["confidences"])
            ]
        if len(candidates) == 1:
            return candidates[0]
        flag = {
            "depth": "--depth-topic",
            "labels": "--labels-topic",
            "confidences": "--confidence-topic",
        }[role]
        if len(candidates) > 1:
            raise RosDataError(
                f"{self.path} has several {role} topics ({', '.join(candidates)}): "
                f"name one with {flag}"
            )
        if required:
            raise RosDataError(
                f"{self.path} has no {msgtype} topic named like "
                f"{' or '.join(ROLE_WORDS[role])}: name the {role} topic with "
                f"{flag}; its topics are: {self._topic_list()}"
            )
        return None

    def _camera_info_topic(self, named: str | None) -> str:
        if named is not None:
            return self._topic_named(named, CAMERA_INFO, "camera info")
        infos = sorted(t for t, m in self.topics.items() if m == CAMERA_INFO)
        # image_transport's layout: /camera/depth/image_raw beside /camera/depth/camera_info
        namespace = self.depth_topic.rsplit("/", 1)[0]
        beside = [t for t in infos if t.rsplit("/", 1)[0] == namespace]
        if len(beside) == 1:
            return beside[0]
        if len(infos) == 1:
            return infos[0]
        listed = f" ({', '.join(infos)})" if infos else ""
        raise RosDataError(
            f"{self.path} has {'no' if not infos else 'several'} {CAMERA_INFO} topic(s){listed}"
            f" and none beside {self.depth_topic}: name it with --camera-info-topic; its topics "
            f"are: {self._topic_list()}"
        )

    def _topic_named(self, named: str, msgtype: str, role: str) -> str:
        if named not in self.topics:
            raise RosDataError(
                f"{role} topic {named} is not in {self.path}; its topics are: {self._topic_list()}"
            )
        if self.topics[named] != msgtype:
            raise RosDataError(f"{role} topic {named} is {self.topics[named]}, not {msgtype}")
        return named

    def describe(self) -> str:
        """Which topics and frames this source reads (the ones found by listing the bag too)."""
        parts = [f"depth {self.depth_topic}", f"camera info {self.camera_info_topic}"]
        if self.labels_topic:
            parts.append(f"labels {self.labels_topic}")
        if self.confidence_topic:
            parts.append(f"confidences {self.confidence_topic}")
        parts.append(
            f"pose of {self.camera_frame or '(the depth images frame_id)'} in "
            f"{self.world_frame or '(the root of its TF tree)'}"
        )
        return f"{self.path}: " + ", ".join(parts)

    def frames(self) -> Iterator[Frame]:
        """The recording's frames; each one's `agent_seq` is its depth image's index in the bag,
        so a rerun posts the same observations again (duplicates the server ignores)."""
        from rosbags.highlevel import AnyReader

        self.skipped.clear()
        with AnyReader([self.path], default_typestore=typestore()) as reader:
            tf, cameras = self._tf_and_cameras(reader)
            roles = {
                "depth": self.depth_topic,
                "labels": self.labels_topic,
                "confidences": self.confidence_topic,
            }
            roles = {role: topic for role, topic in roles.items() if topic}
            role_of = {topic: role for role, topic in roles.items()}
            sync = StampSync(tuple(roles))
            images = [c for c in reader.connections if c.topic in role_of]
            depth_index = -1
            seq_of: dict[int, int] = {}
            for connection, _, raw in reader.messages(connections=images):
                role = role_of[connection.topic]
                msg = reader.deserialize(raw, connection.msgtype)
                stamp = stamp_ns(msg.header)
                if role == "depth":
                    depth_index += 1
                    if depth_index % self.stride:
                        continue
                    seq_of[stamp] = depth_index
                complete = sync.add(role, stamp, msg)
                if complete is None:
                    continue
                frame = self._frame(complete[1], seq_of.pop(stamp), stamp, tf, cameras)
                if frame is not None:
                    yield frame
            if depth_index < 0:
                raise RosDataError(
                    f"{self.path} has no messages on its depth topic {self.depth_topic}"
                )
            sync.finish()
            self.skipped.update(
                {reason: n for reason, n in sync.skipped.items() if reason.startswith("depth")}
            )

    def _tf_and_cameras(self, reader) -> tuple[TfBuffer, list[tuple[int, object]]]:
        """The small messages, read before any image: the whole TF tree and every camera info of
        the recording ((stamp, Camera) in stamp order), so each depth image finds the transforms
        on both sides of its stamp."""
        tf = TfBuffer(self.tf_tolerance_s)
        cameras: list[tuple[int, object]] = []
        small = [
            c
            for c in reader.connections
            if c.topic in ("/tf", "/tf_static", self.camera_info_topic)
        ]
        for connection, _, raw in reader.messages(connections=small):
            msg = reader.deserialize(raw, connection.msgtype)
            if connection.topic == self.camera_info_topic:
                camera = camera_from_info(msg, connection.topic, undistort=self.undistort)
                cameras.append((stamp_ns(msg.header), camera))
            else:
                tf.add_message(msg, static=connection.topic == "/tf_static", topic=connection.topic)
        if not cameras:
            raise RosDataError(
                f"{self.path} has no messages on its camera info topic {self.camera_info_topic}"
            )
        cameras.sort(key=lambda item: item[0])
        return tf, cameras

    def _frame(
        self, msgs: dict, agent_seq: int, stamp: int, tf: TfBuffer, cameras: list
    ) -> Frame | None:
        depth = msgs["depth"]
        camera_frame = self.camera_frame or depth.header.frame_id.lstrip("/")
        if camera_frame not in tf.frames():
            raise RosDataError(
                f"the camera frame {camera_frame!r} (the depth images' frame_id) is "
                f"not in the TF tree of {self.path}; its frames are: "
                f"{', '.join(sorted(tf.frames())) or 'none'}"
                " (name the camera's optical frame with --camera-frame)"
            )
        world_frame = self.world_frame or tf.root(camera_frame)
        if world_frame not in tf.frames():
            raise RosDataError(
                f"world frame {world_frame!r} is not in the TF tree of {self.path}; "
                f"its frames are: {', '.join(sorted(tf.frames()))}"
            )
        T_W_S = tf.lookup(world_frame, camera_frame, stamp)
        if T_W_S is None:
            self.skipped[
                f"no transform {world_frame} -> {camera_frame} within "
                f"{self.tf_tolerance_s} s of the depth stamp"
            ] += 1
            return None
        # the camera info in force: the newest one not after the depth, else the first
        camera = cameras[0][1]
        for info_stamp, info in cameras:
            if info_stamp > stamp:
                break
            camera = info
        topics = {
            "depth": self.depth_topic,
            "camera_info": self.camera_info_topic,
            "labels": self.labels_topic,
            "confidences": self.confidence_topic,
        }
        return frame_from_images(
            depth,
            camera,
            T_W_S,
            agent_id=self.agent_id,
            agent_seq=agent_seq,
            labels_msg=msgs.get("labels"),
            confidence_msg=msgs.get("confidences"),
            topics=topics,
            min_depth_m=self.min_depth_m,
            max_depth_m=self.max_depth_m,
        )


# the keyword arguments of RosbagSource that `SourceOptions.rosbag` may carry (tcsm ingest's flags)
ROSBAG_OPTIONS = (
    "depth_topic",
    "camera_info_topic",
    "labels_topic",
    "confidence_topic",
    "world_frame",
    "camera_frame",
    "tf_tolerance_s",
    "undistort",
)


def open_rosbag(path: Path, options: SourceOptions) -> RosbagSource:
    """The `rosbag2` row of `tcsm.client.recordings.formats.FORMATS`: a bag read with
    `options`."""
    unknown = sorted(set(options.rosbag) - set(ROSBAG_OPTIONS))
    if unknown:
        raise RosDataError(
            f"unknown rosbag option(s) {', '.join(unknown)}; known: {', '.join(ROSBAG_OPTIONS)}"
        )
    if options.depth_scale is not None or options.intrinsics is not None:
        raise RosDataError(
            "a ROS bag says its depth scale (16UC1 mm, 32FC1 m) and camera "
            "(CameraInfo) itself: --depth-scale and --intrinsics do not apply to it"
        )
    return RosbagSource(
        path,
        agent_id=options.agent_id,
        stride=options.stride,
        min_depth_m=options.min_depth_m,
        max_depth_m=options.max_depth_m,
        **options.rosbag,
    )

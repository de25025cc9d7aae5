"""The rosbag2 reader (tcsm.client.recordings.rosbag) on bags written by rosbags' writer from three
real Kinect frames (tests/data/3dmatch-sample): the same map as integrating the frames directly,
and a clear error for each kind of bad bag."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import ros_samples as rs
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from tcsm.client import MapClient
from tcsm.client.local import LocalServer
from tcsm.client.recordings import detect, open_source
from tcsm.client.recordings.rosbag import RosbagSource, is_rosbag
from tcsm.client.ros.messages import (
    CONFIDENCE_ENCODINGS,
    LABEL_ENCODINGS,
    RosDataError,
    TfBuffer,
    image_array,
)
from tcsm.schemas.frame import Frame
from tcsm.server.map import SemanticMap


@pytest.fixture(scope="module")
def frames():
    return rs.sample_frames()


def integrated(frames: list[Frame]) -> SemanticMap:
    semantic_map = SemanticMap()
    for frame in frames:
        semantic_map.integrate(frame)
    return semantic_map


def assert_same_map(a: SemanticMap, b: SemanticMap) -> None:
    sa, sb = a.voxel_rows().sorted(), b.voxel_rows().sorted()
    assert len(sa) > 10_000  # three real frames at 5 cm fill tens of thousands of voxels
    for name in ("index", "hits", "last_seq", "classes"):
        assert np.array_equal(getattr(sa, name), getattr(sb, name)), name
    np.testing.assert_allclose(sa.confidences, sb.confidences, atol=1e-6)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_bag_gives_the_map_of_integrating_its_frames_directly(tmp_path, frames, storage):
    bag = rs.write_bag(tmp_path / "bag", storage, rs.sample_messages(frames))
    assert bag.suffix == {"sqlite3": ".db3", "mcap": ".mcap"}[storage] and is_rosbag(bag)
    source = RosbagSource(bag, agent_id="rosbag")  # every topic and frame found by listing the bag
    assert (source.depth_topic, source.camera_info_topic) == (rs.DEPTH_TOPIC, rs.INFO_TOPIC)
    assert (source.labels_topic, source.confidence_topic) == (rs.LABELS_TOPIC, rs.CONFIDENCE_TOPIC)
    assert len(source) == 3 and source.format == "rosbag2"
    read = list(source.frames())
    expected = rs.direct_frames(frames, labelled=True)
    assert [f.agent_seq for f in read] == [0, 1, 2] and not source.skipped
    for got, want in zip(read, expected, strict=True):
        # the pose went through a static, an interpolated dynamic and a static link of the TF tree
        np.testing.assert_allclose(got.T_W_S, want.T_W_S, atol=1e-9)
        assert got.stamp_s == want.stamp_s and got.depth.dtype == np.uint16
    assert_same_map(integrated(read), integrated(expected))
    # the bag directory opens as well as its storage file
    assert len(list(RosbagSource(tmp_path / "bag").frames())) == 3


def test_a_ros1_bag_gives_the_same_map(tmp_path, frames):
    bag = rs.write_bag1(tmp_path / "kinect.bag", rs.sample_messages(frames))
    assert detect(bag) == "rosbag2"  # the one ROS row reads both
    read = list(RosbagSource(bag).frames())
    assert_same_map(integrated(read), integrated(rs.direct_frames(frames, labelled=True)))


def test_float_depth_and_no_labels_give_geometry_in_metres(tmp_path, frames):
    bag = rs.write_bag(
        tmp_path / "bag", "mcap", rs.sample_messages(frames, labelled=False, depth_encoding="32FC1")
    )
    source = RosbagSource(bag)
    assert source.labels_topic is None and source.confidence_topic is None
    read = list(source.frames())
    expected = [
        Frame(
            depth=f.depth_mm.astype(np.float32) / 1000,
            labels=d.labels,
            confidences=d.confidences,
            intrinsics=d.intrinsics,
            T_W_S=f.T_W_S,
            agent_id="rosbag",
            agent_seq=i,
            stamp_s=d.stamp_s,
        )
        for i, (f, d) in enumerate(
            zip(frames, rs.direct_frames(frames, labelled=False), strict=True)
        )
    ]
    assert_same_map(integrated(read), integrated(expected))
    assert integrated(read).counts().per_class == {}


def test_a_depth_image_without_a_transform_within_the_tolerance_is_skipped(tmp_path, frames):
    messages = [m for m in rs.sample_messages(frames, labelled=False)]
    late_ns = frames[-1].stamp_ns + 5_000_000_000
    messages.append(
        (rs.DEPTH_TOPIC, rs.IMAGE, late_ns, rs.image(frames[0].depth_mm, "16UC1", late_ns))
    )
    bag = rs.write_bag(tmp_path / "bag", "sqlite3", messages)
    source = RosbagSource(bag)
    assert [f.agent_seq for f in source.frames()] == [0, 1, 2]
    assert dict(source.skipped) == {
        "no transform world -> camera_depth_optical_frame within 0.05 s of the depth stamp": 1
    }
    # a tolerance wider than the gap takes the last sample's pose instead
    assert len(list(RosbagSource(bag, tf_tolerance_s=6.0).frames())) == 4
    # stride: every second depth image, agent_seq still its index in the bag
    assert [f.agent_seq for f in RosbagSource(bag, stride=2).frames()] == [0, 2]


def test_a_named_topic_that_is_not_there_lists_the_topics_there_are(tmp_path, frames):
    bag = rs.write_bag(tmp_path / "bag", "mcap", rs.sample_messages(frames[:1]))
    with pytest.raises(
        RosDataError,
        match=r"depth topic /kinect/depth is not in .*its topics are: "
        r".*/camera/depth/image_raw \(sensor_msgs/msg/Image\).*/tf_static",
    ):
        RosbagSource(bag, depth_topic="/kinect/depth")
    with pytest.raises(
        RosDataError,
        match="camera info topic /tf is tf2_msgs/msg/TFMessage, not sensor_msgs/msg/CameraInfo",
    ):
        RosbagSource(bag, camera_info_topic="/tf")
    with pytest.raises(RosDataError, match="world frame 'map' is not in the TF tree.*camera_link"):
        list(RosbagSource(bag, world_frame="map").frames())


def test_a_bag_without_a_depth_topic_says_how_to_name_one(tmp_path, frames):
    messages = [m for m in rs.sample_messages(frames[:1], labelled=False) if m[0] != rs.DEPTH_TOPIC]
    messages.append(
        (
            "/camera/image",
            rs.IMAGE,
            rs.FIRST_STAMP_NS,
            rs.image(frames[0].depth_mm, "16UC1", rs.FIRST_STAMP_NS),
        )
    )
    with pytest.raises(
        RosDataError,
        match=r"no sensor_msgs/msg/Image topic named like depth: name the depth topic "
        r"with --depth-topic; its topics are: /camera/depth/camera_info",
    ):
        RosbagSource(rs.write_bag(tmp_path / "bag", "sqlite3", messages))
    # named, it is read
    read = list(RosbagSource(tmp_path / "bag", depth_topic="/camera/image").frames())
    assert len(read) == 1


def test_an_empty_bag_is_refused(tmp_path):
    from rosbags.rosbag2 import Writer

    with Writer(tmp_path / "empty", version=9) as writer:
        writer.add_connection(rs.DEPTH_TOPIC, rs.IMAGE, typestore=rs.typestore())
    with pytest.raises(
        RosDataError, match=r"is an empty bag: it has no messages \(topics: /camera/depth/image_raw"
    ):
        RosbagSource(tmp_path / "empty")
    with pytest.raises(RosDataError, match="does not exist"):
        RosbagSource(tmp_path / "nowhere.mcap")


def test_depth_and_camera_info_of_different_sizes_are_refused(tmp_path, frames):
    small = rs.camera_info(rs.FIRST_STAMP_NS, width=320, height=240)
    bag = rs.write_bag(tmp_path / "bag", "sqlite3", rs.sample_messages(frames[:1], info=small))
    with pytest.raises(
        RosDataError,
        match=r"depth on /camera/depth/image_raw is 640x480 but camera info on "
        r"/camera/depth/camera_info says 320x240",
    ):
        list(RosbagSource(bag).frames())


def test_a_transform_that_is_not_rigid_is_refused(tmp_path, frames):
    messages = rs.sample_messages(frames[:1])
    stamp = frames[0].stamp_ns
    bad = rs.tf_message(
        [rs.transform(np.eye(4), stamp, rs.ODOM, rs.LINK, quaternion_xyzw=[0.0, 0.0, 0.0, 0.5])]
    )
    messages.append(("/tf", rs.TF, stamp, bad))
    bag = rs.write_bag(tmp_path / "bag", "mcap", messages)
    with pytest.raises(
        RosDataError,
        match=r"transform odom -> camera_link on /tf at stamp .* is not a rigid transform.*"
        r"norm 0.5",
    ):
        list(RosbagSource(bag).frames())


def test_a_distorted_camera_is_refused_unless_undistort_is_asked_for(tmp_path, frames):
    distorted = rs.camera_info(rs.FIRST_STAMP_NS, d=(0.05, -0.01, 0.0, 0.0, 0.0))
    bag = rs.write_bag(tmp_path / "bag", "sqlite3", rs.sample_messages(frames[:1], info=distorted))
    with pytest.raises(
        RosDataError, match=r"is distorted \(plumb_bob with d = \[0.05, -0.01.*give --undistort"
    ):
        list(RosbagSource(bag).frames())
    pytest.importorskip("cv2")
    (frame,) = RosbagSource(bag, undistort=True).frames()
    direct = rs.direct_frames(frames[:1], labelled=True)[0]
    # the undistorted depth is the same picture, pixels moved outwards from the centre
    assert frame.depth.shape == direct.depth.shape
    assert frame.depth[240, 320] == direct.depth[240, 320]
    assert not np.array_equal(frame.depth, direct.depth)
    assert (
        abs(int(np.count_nonzero(frame.depth)) - int(np.count_nonzero(direct.depth)))
        < 0.1 * direct.depth.size
    )


def test_tcsm_ingest_detects_a_bag_and_fuses_what_integrating_it_directly_does(tmp_path, frames):
    bag = rs.write_bag(tmp_path / "bag", "mcap", rs.sample_messages(frames))
    assert detect(bag) == "rosbag2" and detect(tmp_path / "bag") == "rosbag2"
    db = tmp_path / "ingested.db"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "ingest",
            str(bag),
            "--map",
            "kinect",
            "--db",
            str(db),
            "--depth-topic",
            rs.DEPTH_TOPIC,
            "--tf-tolerance-s",
            "0.03",
            "--voxel-size-m",
            "0.05",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "(rosbag2, 3 frames)" in result.stderr
    # no --label-map: the labels are the segmenter's own ids, so the frames are fused as geometry
    expected = integrated(rs.direct_frames(frames, labelled=False))
    want = expected.voxel_rows().sorted()
    with (
        LocalServer(db, "--max-query-voxels", "1000000") as server,
        MapClient.http(server.url) as http,
    ):
        got = http.voxels("kinect", fields=("index", "hits"))
    order = np.lexsort(np.asarray(got["index"]).T[::-1])
    assert np.array_equal(
        np.asarray(got["index"])[order], want.index[np.lexsort(want.index.T[::-1])]
    )
    assert np.array_equal(np.asarray(got["hits"])[order], want.hits[np.lexsort(want.index.T[::-1])])
    # a bag option the readers do not know is refused with the list of known ones
    with pytest.raises(RosDataError, match="unknown rosbag option"):
        open_source(bag, rosbag={"depth": "/x"})


@settings(max_examples=100, deadline=None)
@given(
    q0=st.lists(st.floats(-1, 1), min_size=4, max_size=4),
    axis=st.lists(st.floats(-1, 1), min_size=3, max_size=3),
    angle=st.one_of(st.floats(0, 1e-3), st.floats(1e-3, 0.07), st.floats(0, 3.1)),
    fraction=st.floats(0, 1),
    t0=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
    t1=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
)
def test_a_transform_between_two_samples_is_scipys_slerp_and_the_lerp_of_the_translations(
    q0, axis, angle, fraction, t0, t1
):
    q0, axis = np.array(q0), np.array(axis)
    assume(np.linalg.norm(q0) > 0.1 and np.linalg.norm(axis) > 0.1)
    q0 = q0 / np.linalg.norm(q0)
    # the second sample turned by `angle` from the first, tiny angles included (the nearly parallel
    # case); below pi, where the shorter way round is one way
    q1 = (
        Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle) * Rotation.from_quat(q0)
    ).as_quat()
    tf = TfBuffer(tolerance_s=1.0)
    for stamp, q, t in ((0, q0, t0), (1_000_000, q1, t1)):
        T = np.eye(4)
        T[:3, 3] = t
        tf.add_message(
            rs.tf_message([rs.transform(T, stamp, "odom", "base", quaternion_xyzw=q)]),
            static=False,
            topic="/tf",
        )
    stamp = int(round(fraction * 1_000_000))
    got = tf.lookup("odom", "base", stamp)
    f = stamp / 1_000_000
    want = Slerp([0.0, 1.0], Rotation.from_quat([q0, q1]))([f]).as_matrix()[0]
    np.testing.assert_allclose(got[:3, :3], want, atol=1e-7)
    np.testing.assert_allclose(got[:3, 3], (1 - f) * np.array(t0) + f * np.array(t1), atol=1e-9)
    # and the inverse lookup is the inverse transform
    np.testing.assert_allclose(tf.lookup("base", "odom", stamp), np.linalg.inv(got), atol=1e-9)


@pytest.mark.parametrize(
    ("encoding", "dtype", "big_endian"),
    [
        ("mono16", np.uint16, True),
        ("mono16", np.uint16, False),
        ("mono8", np.uint8, False),
        ("32FC1", np.float32, True),
    ],
)
def test_images_are_read_whatever_their_byte_order_and_row_padding(encoding, dtype, big_endian):
    values = (np.arange(12, dtype=np.float64).reshape(3, 4) * 7 % 251).astype(dtype)
    raw = (
        values.astype(values.dtype.newbyteorder(">" if big_endian else "<"))
        .view(np.uint8)
        .reshape(3, -1)
    )
    padded = np.hstack([raw, np.full((3, 5), 0xAB, np.uint8)])
    msg = rs.typestore().types["sensor_msgs/msg/Image"](
        header=rs.header(0, "cam"),
        height=3,
        width=4,
        encoding=encoding,
        is_bigendian=int(big_endian),
        step=padded.shape[1],
        data=padded.reshape(-1),
    )
    encodings = {**LABEL_ENCODINGS, **CONFIDENCE_ENCODINGS}
    got = image_array(msg, "labels", encodings, "/x")
    assert got.dtype == dtype and got.dtype.isnative and np.array_equal(got, values)
    with pytest.raises(
        RosDataError, match=r"labels image on /x has encoding 'rgb8'; allowed: mono16"
    ):
        image_array(replace(msg, encoding="rgb8"), "labels", LABEL_ENCODINGS, "/x")
    with pytest.raises(RosDataError, match=r"has \d+ bytes, but height 3 x step \d+ for width 4"):
        image_array(replace(msg, data=padded.reshape(-1)[:-1]), "labels", encodings, "/x")

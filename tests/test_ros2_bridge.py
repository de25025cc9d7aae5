"""`tcsm bridge ros2` against a real `tcsm serve`: this test plays zenoh-bridge-ros2dds on loopback
zenoh (multicast scouting off), publishing the 3DMatch sample's frames as CDR samples on the keys
the bridge uses (topic name without its leading `/`, behind the bridge's namespace; /tf_static
from a publication cache, as the bridge does for transient-local topics)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import ros_samples as rs
import zenoh
import zenoh.ext
from server_process import free_port, wait_until

from tcsm.client import MapClient
from tcsm.client.local import LocalServer
from tcsm.schemas.zenoh_config import zenoh_config

EVERY = ("index", "label", "confidence", "hits", "last_seq")
NAMESPACE = "bot1"  # the bridge's `namespace: "/bot1"`
CDR_HEADER_LE = b"\x00\x01\x00\x00"  # zenoh-plugin-ros2dds src/dds_utils.rs


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LocalServer(tmp_path_factory.mktemp("bridge") / "tcsm.db", "--max-query-voxels", "1000000") as server:
        yield server


def key(topic: str) -> str:
    return f"{NAMESPACE}/{topic.lstrip('/')}"


def start_bridge(endpoint: str, url: str, map_id: str, *flags: str, label_map=None) -> subprocess.Popen:
    command = [sys.executable, "-m", "tcsm.schemas.cli", "bridge", "ros2", "--map", map_id, "--server", url,
               "--connect", endpoint, "--depth", key(rs.DEPTH_TOPIC), "--camera-info", key(rs.INFO_TOPIC),
               "--labels", key(rs.LABELS_TOPIC), "--confidence", key(rs.CONFIDENCE_TOPIC), "--tf", key("/tf"),
               "--agent-id", "bot1", *(["--label-map", str(label_map)] if label_map else []), *flags]
    bridge = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert bridge.stdout.readline().startswith("tcsm bridge ros2: "), bridge.stderr.read()
    return bridge


def publish(session: zenoh.Session, frames, bridge: subprocess.Popen, *, tf: bool = True) -> None:
    """The sample's messages in stamp order, each on its topic's key as the bridge lays it out."""
    publishers = {}
    messages = [m for m in rs.sample_messages(frames)[1:] if tf or m[0] != "/tf"]
    for topic, msgtype, _, msg in sorted(messages, key=lambda m: m[2]):
        if topic not in publishers:
            publishers[topic] = session.declare_publisher(key(topic), congestion_control=zenoh.CongestionControl.BLOCK)
            wait_until(lambda p=publishers[topic]: p.matching_status or bridge.poll() is not None, 30,
                       f"the bridge subscribed to {key(topic)}")
        payload = rs.serialize(msg, msgtype)
        assert payload[:4] == CDR_HEADER_LE  # what the bridge carries: the DDS sample, header and all
        publishers[topic].put(payload)


def test_the_bridge_posts_the_frames_of_live_topics_as_integrating_them_directly_would(server, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    frames = rs.sample_frames()
    with zenoh.open(zenoh_config("router", listen=[endpoint])) as robot, MapClient.http(server.url) as http:
        for map_id in ("direct", "bridged", "limited"):
            http.create_map(map_id, voxel_size_m=0.05)
            assert http.register_labels(map_id, rs.CLASS_NAMES) == {n: i for i, n in enumerate(rs.CLASS_NAMES)}
        for frame in rs.direct_frames(frames, labelled=True):
            http.post_frame("direct", frame)
        # /tf_static is latched: published before the bridge starts, it must still reach it
        static = zenoh.ext.declare_advanced_publisher(robot, key("/tf_static"), cache=zenoh.ext.CacheConfig(),
                                                      publisher_detection=True)
        static.put(rs.serialize(rs.static_tf(), rs.TF))
        # the segmenter's ids named, as for tcsm ingest: the names are the map's already, so the ids stay
        label_map = tmp_path / "labels.json"
        label_map.write_text(json.dumps({str(i): name for i, name in enumerate(rs.CLASS_NAMES)}))
        bridge = start_bridge(endpoint, server.url, "bridged", "--max-frames", "3", "--duration-s", "60",
                              label_map=label_map)
        try:
            publish(robot, frames, bridge)
            out, err = bridge.communicate(timeout=60)
        finally:
            if bridge.poll() is None:
                bridge.kill()
        assert bridge.returncode == 0, err
        assert "posted 3 frames to map bridged; skipped: none" in out
        direct = http.voxels("direct", fields=EVERY)
        bridged = http.voxels("bridged", fields=EVERY)
        assert len(direct["index"]) > 10_000
        for name in ("index", "label", "hits", "last_seq"):
            assert np.array_equal(np.asarray(direct[name]), np.asarray(bridged[name])), name
        np.testing.assert_allclose(bridged["confidence"], direct["confidence"], atol=1e-6)
        assert [a.agent_id for a in http.agents("bridged").agents] == ["bot1"]
        assert http.stats("bridged").per_class == http.stats("direct").per_class != {}

        # at most 6 frames a second of depth stamps: of stamps 0, 0.1 and 0.2 s the middle one goes
        bridge = start_bridge(endpoint, server.url, "limited", "--max-rate-hz", "6", "--max-frames", "2",
                              "--duration-s", "60")
        try:
            publish(robot, frames, bridge)
            out, err = bridge.communicate(timeout=60)
        finally:
            if bridge.poll() is None:
                bridge.kill()
        assert bridge.returncode == 0, err
        assert "posted 2 frames to map limited; skipped: 1 over the rate limit" in out

        # a depth image 5 s after the last transform: waited for (0.5 s), then skipped and counted
        bridge = start_bridge(endpoint, server.url, "limited", "--world-frame", "world", "--duration-s", "4")
        try:
            late = replace(frames[0], stamp_ns=frames[-1].stamp_ns + 5_000_000_000)
            publish(robot, [late], bridge, tf=False)
            out, err = bridge.communicate(timeout=60)
        finally:
            if bridge.poll() is None:
                bridge.kill()
        assert bridge.returncode == 0, err
        assert ("posted 0 frames to map limited; skipped: 1 no transform world -> camera_depth_optical_frame "
                "within 0.05 s of the depth stamp") in out
        static.undeclare()


def test_a_distorted_camera_stops_the_bridge_with_a_clear_message(server):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config("router", listen=[endpoint])) as robot, MapClient.http(server.url) as http:
        http.create_map("distorted", voxel_size_m=0.05)
        bridge = start_bridge(endpoint, server.url, "distorted", "--duration-s", "30")
        try:
            publisher = robot.declare_publisher(key(rs.INFO_TOPIC), congestion_control=zenoh.CongestionControl.BLOCK)
            wait_until(lambda: publisher.matching_status, 30, "the bridge subscribed to the camera info")
            publisher.put(rs.serialize(rs.camera_info(rs.FIRST_STAMP_NS, d=(0.1, 0.0, 0.0, 0.0, 0.0)), rs.INFO))
            out, err = bridge.communicate(timeout=40)
        finally:
            if bridge.poll() is None:
                bridge.kill()
        assert bridge.returncode == 2
        assert "is distorted (plumb_bob" in err and "give --undistort" in err
        assert http.stats("distorted").seq == 0


def test_a_map_that_does_not_exist_stops_the_bridge_at_once(server):
    result = subprocess.run([sys.executable, "-m", "tcsm.schemas.cli", "bridge", "ros2", "--map", "nowhere",
                             "--server", server.url, "--connect", f"tcp/127.0.0.1:{free_port()}", "--depth", "d",
                             "--camera-info", "c", "--duration-s", "30"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 1 and "nowhere" in result.stderr and "Traceback" not in result.stderr


ZOOM = 0.05  # each frame 5% more zoomed than the last: the latest camera info would give another map


def test_each_depth_image_takes_the_camera_info_of_its_own_stamp(server):
    """Camera infos are matched to depth images by stamp, not the latest received: here every
    frame has its own intrinsics and all camera infos come before any depth image."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    frames = rs.sample_frames()
    per_frame = [replace(rs.intrinsics(), fx=rs.intrinsics().fx * (1 + ZOOM * i), fy=rs.intrinsics().fy * (1 + ZOOM * i))
                 for i in range(len(frames))]
    with zenoh.open(zenoh_config("router", listen=[endpoint])) as robot, MapClient.http(server.url) as http:
        for map_id in ("zoom-direct", "zoom-bridged"):
            http.create_map(map_id, voxel_size_m=0.05)
        for frame, K in zip(rs.direct_frames(frames, labelled=False), per_frame, strict=True):
            http.post_frame("zoom-direct", replace(frame, intrinsics=K))
        static = zenoh.ext.declare_advanced_publisher(robot, key("/tf_static"), cache=zenoh.ext.CacheConfig(),
                                                      publisher_detection=True)
        static.put(rs.serialize(rs.static_tf(), rs.TF))
        command = [sys.executable, "-m", "tcsm.schemas.cli", "bridge", "ros2", "--map", "zoom-bridged", "--server",
                   server.url, "--connect", endpoint, "--depth", key(rs.DEPTH_TOPIC), "--camera-info",
                   key(rs.INFO_TOPIC), "--tf", key("/tf"), "--agent-id", "rosbag", "--max-frames", "3",
                   "--duration-s", "60"]
        bridge = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert bridge.stdout.readline().startswith("tcsm bridge ros2: "), bridge.stderr.read()
            messages = [m for m in rs.sample_messages(frames, labelled=False)[1:] if m[0] != rs.INFO_TOPIC]
            infos = [(rs.INFO_TOPIC, rs.INFO, f.stamp_ns, rs.camera_info(f.stamp_ns, K))
                     for f, K in zip(frames, per_frame, strict=True)]
            publishers = {}
            for topic, msgtype, _, msg in infos + sorted(messages, key=lambda m: m[2]):  # every camera info first
                if topic not in publishers:
                    publishers[topic] = robot.declare_publisher(key(topic),
                                                                congestion_control=zenoh.CongestionControl.BLOCK)
                    wait_until(lambda p=publishers[topic]: p.matching_status or bridge.poll() is not None, 30,
                               f"the bridge subscribed to {key(topic)}")
                publishers[topic].put(rs.serialize(msg, msgtype))
            out, err = bridge.communicate(timeout=60)
        finally:
            if bridge.poll() is None:
                bridge.kill()
        assert bridge.returncode == 0, err
        assert "posted 3 frames to map zoom-bridged; skipped: none" in out
        direct = http.voxels("zoom-direct", fields=EVERY)
        bridged = http.voxels("zoom-bridged", fields=EVERY)
        for name in ("index", "hits", "last_seq"):
            assert np.array_equal(np.asarray(direct[name]), np.asarray(bridged[name])), name
        static.undeclare()

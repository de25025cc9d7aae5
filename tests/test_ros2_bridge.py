"""`tcsm bridge ros2` against a real `tcsm serve`: this test plays zenoh-bridge-ros2dds on loopback
zenoh (multicast scouting off), publishing the 3DMatch sample's frames as CDR samples on the keys
the bridge uses (topic name without its leading `/`, behind the bridge's namespace; /tf_static
from a publication cache, as the bridge does for transient-local topics)."""

from __future__ import annotations

import json
import signal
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
    with LocalServer(
        tmp_path_factory.mktemp("bridge") / "tcsm.db", "--max-query-voxels", "1000000"
    ) as server:
        yield server


def key(topic: str) -> str:
    return f"{NAMESPACE}/{topic.lstrip('/')}"


def start_bridge(
    endpoint: str,
    url: str,
    map_id: str,
    *flags: str,
    label_map=None,
    labelled: bool = True,
    agent_id: str = "bot1",
) -> subprocess.Popen:
    segmenter = (
        ["--labels", key(rs.LABELS_TOPIC), "--confidence", key(rs.CONFIDENCE_TOPIC)]
        if labelled
        else []
    )
    command = [
        sys.executable,
        "-m",
        "tcsm.schemas.cli",
        "bridge",
        "ros2",
        "--map",
        map_id,
        "--server",
        url,
        "--connect",
        endpoint,
        "--depth",
        key(rs.DEPTH_TOPIC),
        "--camera-info",
        key(rs.INFO_TOPIC),
        *segmenter,
        "--tf",
        key("/tf"),
        "--agent-id",
        agent_id,
        *(["--label-map", str(label_map)] if label_map else []),
        *flags,
    ]
    bridge = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert bridge.stdout.readline().startswith("tcsm bridge ros2: "), bridge.stderr.read()
    return bridge


class Robot:
    """zenoh-bridge-ros2dds's side: one publisher per topic for the whole test. Each sample waits
    until its publisher matches a subscriber (`matching_status.matching`: the status object itself
    is always true), and a bridge that has stopped is seen gone before the next starts, so that a
    match is the running bridge's and no sample is sent before it listens."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.publishers: dict[str, zenoh.Publisher] = {}

    def publish(
        self, bridge: subprocess.Popen, frames=(), *, tf: bool = True, messages=None
    ) -> None:
        """The frames' messages in stamp order (or `messages` in their order), each on its topic's
        key as the bridge lays it out."""
        if messages is None:
            messages = sorted(
                (m for m in rs.sample_messages(frames)[1:] if tf or m[0] != "/tf"),
                key=lambda m: m[2],
            )
        try:
            self._put(bridge, messages)
        except BaseException:
            bridge.kill()
            raise

    def _put(self, bridge: subprocess.Popen, messages) -> None:
        for topic, msgtype, _, msg in messages:
            if topic not in self.publishers:
                self.publishers[topic] = self.session.declare_publisher(
                    key(topic), congestion_control=zenoh.CongestionControl.BLOCK
                )
            publisher = self.publishers[topic]
            wait_until(
                lambda p=publisher: p.matching_status.matching or bridge.poll() is not None,
                30,
                f"the bridge subscribed to {key(topic)}",
            )
            payload = rs.serialize(msg, msgtype)
            # what the bridge carries: the DDS sample, header and all
            assert payload[:4] == CDR_HEADER_LE
            publisher.put(payload)

    def finish(
        self, bridge: subprocess.Popen, *, interrupt: bool = False, returncode: int = 0
    ) -> tuple[str, str]:
        """The bridge's output once it has stopped (at --max-frames or --duration-s, or Ctrl-C),
        and its subscriptions are gone."""
        try:
            if interrupt:
                bridge.send_signal(signal.SIGINT)
            out, err = bridge.communicate(timeout=60)
        finally:
            if bridge.poll() is None:
                bridge.kill()
        wait_until(
            lambda: not any(p.matching_status.matching for p in self.publishers.values()),
            30,
            "the stopped bridge's subscriptions gone",
        )
        assert bridge.returncode == returncode, err
        return out, err


def test_the_bridge_posts_the_frames_of_live_topics_as_integrating_them_directly_would(
    server, tmp_path
):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    frames = rs.sample_frames()
    with (
        zenoh.open(zenoh_config("router", listen=[endpoint])) as session,
        MapClient.http(server.url) as http,
    ):
        robot = Robot(session)
        for map_id in ("direct", "bridged", "limited"):
            http.create_map(map_id, voxel_size_m=0.05)
            assert http.register_labels(map_id, rs.CLASS_NAMES) == {
                n: i for i, n in enumerate(rs.CLASS_NAMES)
            }
        for frame in rs.direct_frames(frames, labelled=True):
            http.post_frame("direct", frame)
        # /tf_static is latched: published before the bridge starts, it must still reach it
        static = zenoh.ext.declare_advanced_publisher(
            session, key("/tf_static"), cache=zenoh.ext.CacheConfig(), publisher_detection=True
        )
        static.put(rs.serialize(rs.static_tf(), rs.TF))
        # the segmenter's ids named, as for tcsm ingest: the names are the map's already, so the ids
        # stay
        label_map = tmp_path / "labels.json"
        label_map.write_text(json.dumps({str(i): name for i, name in enumerate(rs.CLASS_NAMES)}))
        bridge = start_bridge(
            endpoint,
            server.url,
            "bridged",
            "--max-frames",
            "3",
            "--duration-s",
            "60",
            label_map=label_map,
        )
        robot.publish(bridge, frames)
        out, _ = robot.finish(bridge)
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
        bridge = start_bridge(
            endpoint,
            server.url,
            "limited",
            "--max-rate-hz",
            "6",
            "--max-frames",
            "2",
            "--duration-s",
            "60",
        )
        robot.publish(bridge, frames)
        out, _ = robot.finish(bridge)
        assert "posted 2 frames to map limited; skipped: 1 over the rate limit" in out

        # a depth image 5 s after the last transform: waited for (0.5 s), then skipped and counted;
        # the bridge runs until interrupted (Ctrl-C), as a user runs it, once its progress line
        # shows the skip
        bridge = start_bridge(
            endpoint, server.url, "limited", "--world-frame", "world", "--duration-s", "60"
        )
        late = replace(frames[0], stamp_ns=frames[-1].stamp_ns + 5_000_000_000)
        robot.publish(bridge, [late], tf=False)
        skip = "no transform world -> camera_depth_optical_frame within 0.05 s of the depth stamp"
        # a line each 5 s, EOF at 60 s
        progress = next((line for line in bridge.stdout if skip in line), None)
        out, _ = robot.finish(bridge, interrupt=True)
        assert progress == f"posted 0 frames; skipped {{'{skip}': 1}}\n"
        assert f"posted 0 frames to map limited; skipped: 1 {skip}" in out
        static.undeclare()


def test_a_distorted_camera_stops_the_bridge_with_a_clear_message(server):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        zenoh.open(zenoh_config("router", listen=[endpoint])) as session,
        MapClient.http(server.url) as http,
    ):
        robot = Robot(session)
        http.create_map("distorted", voxel_size_m=0.05)
        bridge = start_bridge(endpoint, server.url, "distorted", "--duration-s", "30")
        info = (
            rs.INFO_TOPIC,
            rs.INFO,
            rs.FIRST_STAMP_NS,
            rs.camera_info(rs.FIRST_STAMP_NS, d=(0.1, 0.0, 0.0, 0.0, 0.0)),
        )
        robot.publish(bridge, messages=[info])
        _, err = robot.finish(bridge, returncode=2)
        assert "is distorted (plumb_bob" in err and "give --undistort" in err
        assert http.stats("distorted").seq == 0


def test_a_map_that_does_not_exist_stops_the_bridge_at_once(server):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "bridge",
            "ros2",
            "--map",
            "nowhere",
            "--server",
            server.url,
            "--connect",
            f"tcp/127.0.0.1:{free_port()}",
            "--depth",
            "d",
            "--camera-info",
            "c",
            "--duration-s",
            "30",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert (
        result.returncode == 1 and "nowhere" in result.stderr and "Traceback" not in result.stderr
    )


# each frame 5% more zoomed than the last: the latest camera info would give another map
ZOOM = 0.05


def test_each_depth_image_takes_the_camera_info_of_its_own_stamp(server):
    """Camera infos are matched to depth images by stamp, not the latest received: here every
    frame has its own intrinsics and all camera infos come before any depth image."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    frames = rs.sample_frames()
    per_frame = [
        replace(
            rs.intrinsics(),
            fx=rs.intrinsics().fx * (1 + ZOOM * i),
            fy=rs.intrinsics().fy * (1 + ZOOM * i),
        )
        for i in range(len(frames))
    ]
    with (
        zenoh.open(zenoh_config("router", listen=[endpoint])) as session,
        MapClient.http(server.url) as http,
    ):
        robot = Robot(session)
        for map_id in ("zoom-direct", "zoom-bridged"):
            http.create_map(map_id, voxel_size_m=0.05)
        for frame, K in zip(rs.direct_frames(frames, labelled=False), per_frame, strict=True):
            http.post_frame("zoom-direct", replace(frame, intrinsics=K))
        static = zenoh.ext.declare_advanced_publisher(
            session, key("/tf_static"), cache=zenoh.ext.CacheConfig(), publisher_detection=True
        )
        static.put(rs.serialize(rs.static_tf(), rs.TF))
        bridge = start_bridge(
            endpoint,
            server.url,
            "zoom-bridged",
            "--max-frames",
            "3",
            "--duration-s",
            "60",
            labelled=False,
            agent_id="rosbag",
        )
        messages = [
            m for m in rs.sample_messages(frames, labelled=False)[1:] if m[0] != rs.INFO_TOPIC
        ]
        infos = [
            (rs.INFO_TOPIC, rs.INFO, f.stamp_ns, rs.camera_info(f.stamp_ns, K))
            for f, K in zip(frames, per_frame, strict=True)
        ]
        robot.publish(bridge, messages=infos + sorted(messages, key=lambda m: m[2]))  # infos first
        out, _ = robot.finish(bridge)
        assert "posted 3 frames to map zoom-bridged; skipped: none" in out
        direct = http.voxels("zoom-direct", fields=EVERY)
        bridged = http.voxels("zoom-bridged", fields=EVERY)
        for name in ("index", "hits", "last_seq"):
            assert np.array_equal(np.asarray(direct[name]), np.asarray(bridged[name])), name
        static.undeclare()

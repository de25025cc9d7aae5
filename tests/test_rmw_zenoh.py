"""tcsm and a robot on ROS 2's zenoh middleware (rmw_zenoh), tested against a ROS 2 client nobody
here wrote: ROBOTIS's zenoh-ros2-sdk, which implements rmw_zenoh's conventions (its key
expressions with type hashes it computes itself, attachments, liveliness tokens) in Python. Both
directions, through a zenoh router on loopback (rmw_zenohd's part, multicast scouting off): the
SDK's publishers send the 3DMatch sample's real frames to `tcsm bridge ros2 --ros-middleware
rmw_zenoh`, and the SDK's subscriber receives `tcsm bridge ros2-out --ros-middleware rmw_zenoh`'s
map. The SDK reads message definitions from .msg files (it would clone ROS's interface
repositories for them: nothing is fetched here): they are written from rosbags' type store."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import ros_samples as rs
import zenoh
import zenoh_ros2_sdk as sdk
from rosbags.typesys import Stores, get_typestore
from server_process import free_port, wait_until

from tcsm.client import MapClient
from tcsm.client.local import LocalServer
from tcsm.client.ros.publish import (
    OCCUPANCY_GRID,
    SESSION_SETTINGS,
    MapRosPublisher,
    RosNames,
    occupancy_values,
)
from tcsm.schemas.zenoh_config import zenoh_config

BOX = (-1.0, -1.5, 2.5, 2.0)
FLOOR_Z_M = -1.2
EVERY = ("index", "label", "confidence", "hits", "last_seq")
TYPES = (
    "nav_msgs/msg/OccupancyGrid",
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CameraInfo",
    "tf2_msgs/msg/TFMessage",
)


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    """A zenoh router on a free loopback port, and the SDK pointed at it and at .msg files."""
    from zenoh_ros2_sdk.message_registry import get_registry

    messages = tmp_path_factory.mktemp("msg")
    store = get_typestore(Stores.ROS2_JAZZY)
    for top in TYPES:
        text, _ = store.generate_msgdef(top, ros_version=2)
        for part in text.split("=" * 80 + "\n"):
            name, _, body = (
                part[5:].partition("\n") if part.startswith("MSG: ") else (top, "", part)
            )
            package, *_, message = name.split("/")
            path = messages / package / "msg" / f"{message}.msg"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(body)
    registry = get_registry(str(messages))
    assert registry.messages_dir == messages  # the SDK's registry is the one we gave it
    port = free_port()
    with zenoh.open(zenoh_config("router", listen=[f"tcp/127.0.0.1:{port}"])) as session:
        yield port, session


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LocalServer(
        tmp_path_factory.mktemp("rmw") / "tcsm.db", "--max-query-voxels", "1000000"
    ) as server:
        yield server


def test_a_ros_2_subscriber_on_rmw_zenoh_receives_the_map(router, server):
    port, _ = router
    with MapClient.http(server.url) as client:
        client.create_map("home", voxel_size_m=0.05)
        for frame in rs.direct_frames(rs.sample_frames(), labelled=False):
            client.post_frame("home", frame)
        received = []
        arrived = threading.Event()

        def on_map(msg) -> None:
            received.append(msg)
            arrived.set()

        subscriber = sdk.ROS2Subscriber(
            topic="/map",
            msg_type=OCCUPANCY_GRID,
            callback=on_map,
            domain_id=0,
            router_ip="127.0.0.1",
            router_port=port,
        )
        endpoint = f"tcp/127.0.0.1:{port}"
        with zenoh.open(
            zenoh_config("client", connect=[endpoint], settings=SESSION_SETTINGS)
        ) as session:
            publisher = MapRosPublisher(
                session, client, "home", RosNames("rmw_zenoh"), box=BOX, floor_z_m=FLOOR_Z_M
            )
            deadline = time.monotonic() + 30
            # until the subscription has reached us
            while not arrived.is_set() and time.monotonic() < deadline:
                publisher.publish_once()
                arrived.wait(0.5)
            publisher.close()
        subscriber.close()
        assert received, "the SDK's subscriber received no map"
        grid = received[-1]
        layers = client.layers("home", BOX, floor_z_m=FLOOR_Z_M)
        values = occupancy_values(grid)
        assert np.array_equal(
            values == 0,
            np.asarray(layers["navigable"])
            & ~np.asarray(layers["obstacle"])
            & ~np.asarray(layers["wall"]),
        )
        assert (values == 100).sum() > 0 and grid.header.frame_id == "map"


def test_a_ros_2_robot_on_rmw_zenoh_posts_its_frames_through_the_bridge(router, server, tmp_path):
    port, _ = router
    label_map = tmp_path / "labels.json"
    label_map.write_text(json.dumps({str(i): name for i, name in enumerate(rs.CLASS_NAMES)}))
    endpoint = f"tcp/127.0.0.1:{port}"
    frames = rs.sample_frames()
    with MapClient.http(server.url) as client:
        for map_id in ("direct", "robot"):
            client.create_map(map_id, voxel_size_m=0.05)
            client.register_labels(map_id, rs.CLASS_NAMES)
        for frame in rs.direct_frames(frames, labelled=True):
            client.post_frame("direct", frame)
        command = [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "bridge",
            "ros2",
            "--ros-middleware",
            "rmw_zenoh",
            "--map",
            "robot",
            "--server",
            server.url,
            "--connect",
            endpoint,
            "--agent-id",
            "bot1",
            "--depth",
            rs.DEPTH_TOPIC,
            "--camera-info",
            rs.INFO_TOPIC,
            "--labels",
            rs.LABELS_TOPIC,
            "--confidence",
            rs.CONFIDENCE_TOPIC,
            "--label-map",
            str(label_map),
            "--duration-s",
            "120",
        ]
        bridge = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            assert bridge.stdout.readline().startswith("tcsm bridge ros2: "), bridge.stderr.read()
            messages = rs.sample_messages(frames, labelled=True)
            publishers = {
                topic: sdk.ROS2Publisher(
                    topic=topic,
                    msg_type=msgtype,
                    domain_id=0,
                    router_ip="127.0.0.1",
                    router_port=port,
                )
                for topic, msgtype in {(m[0], m[1]) for m in messages}
            }
            # the SDK's publishers are zenoh publishers: wait for the bridge's match
            for p in publishers.values():
                wait_until(
                    lambda p=p: p.pub.matching_status.matching or bridge.poll() is not None,
                    30,
                    "the bridge subscribed",
                )
            # Frame by frame, the next once the map has the last (the SDK's publishers are
            # rmw_zenoh's reliable keep-last ones; on this loaded machine one sample in a few
            # hundred has not arrived, so a frame the map lacks after 5 s is sent again, as a robot
            # streams on).
            static, *rest = messages
            by_frame = [
                [
                    m
                    for m in rest
                    if m[2] // rs.FRAME_PERIOD_NS == f.stamp_ns // rs.FRAME_PERIOD_NS
                    or (m[0] == "/tf" and abs(m[2] - f.stamp_ns) <= rs.TF_OFFSET_NS)
                ]
                for f in frames
            ]

            def send(batch) -> None:
                for topic, _, _, msg in sorted(batch, key=lambda m: m[2]):
                    time.sleep(0.02)
                    publishers[topic].publish(
                        **{
                            f: getattr(msg, f)
                            for f in msg.__dataclass_fields__
                            if f != "__msgtype__" and not f.isupper()
                        }
                    )

            send([static])
            for k, batch in enumerate(by_frame, start=1):
                for _attempt in range(3):
                    send(batch)
                    deadline = time.monotonic() + 5
                    while client.stats("robot").observations < k and time.monotonic() < deadline:
                        time.sleep(0.1)
                    if client.stats("robot").observations >= k:
                        break
                assert client.stats("robot").observations == k, f"frame {k} did not reach the map"
            bridge.send_signal(signal.SIGINT)
            out, err = bridge.communicate(timeout=60)
        finally:
            if bridge.poll() is None:
                bridge.kill()
        assert bridge.returncode == 0, err
        assert "frames to map robot; skipped: none" in out
        direct, robot = client.voxels("direct", fields=EVERY), client.voxels("robot", fields=EVERY)
        assert len(direct["index"]) > 10_000
        for name in ("index", "label", "hits"):
            assert np.array_equal(np.asarray(direct[name]), np.asarray(robot[name])), name
        np.testing.assert_allclose(robot["confidence"], direct["confidence"], atol=1e-6)
        for p in publishers.values():
            p.close()

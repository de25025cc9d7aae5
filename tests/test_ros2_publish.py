"""`tcsm bridge ros2-out` against a real `tcsm serve` holding the 3DMatch sample's real frames: this
test plays ROS 2's side on loopback zenoh (multicast scouting off), zenoh-bridge-ros2dds's keys
or rmw_zenoh's (keys, attachments, liveliness tokens), and decodes what arrives with rosbags'
types of another distribution (Humble) than the publisher's (Jazzy), comparing it with the map's
own answers."""

from __future__ import annotations

import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import ros_samples as rs
import zenoh
import zenoh.ext
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation
from server_process import free_port

from tcsm.client import MapClient
from tcsm.client.local import LocalServer
from tcsm.client.ros.publish import (
    MARKER_ARRAY,
    OCCUPANCY_GRID,
    POINT_CLOUD2,
    SESSION_SETTINGS,
    TF_MESSAGE,
    MapRosPublisher,
    RosNames,
    cloud_points,
    occupancy_values,
)
from tcsm.schemas.zenoh_config import zenoh_config

HUMBLE = get_typestore(Stores.ROS2_HUMBLE)
BOX = (-1.0, -1.5, 2.5, 2.0)
FLOOR_Z_M = -1.2


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LocalServer(
        tmp_path_factory.mktemp("ros2-out") / "tcsm.db", "--max-query-voxels", "1000000"
    ) as server:
        with MapClient.http(server.url) as client:
            client.create_map("home", voxel_size_m=0.05)
            client.register_labels("home", rs.CLASS_NAMES)
            for frame in rs.direct_frames(rs.sample_frames(), labelled=True):
                client.post_frame("home", frame)
            client.pose("home", "bot1", rs.T_WORLD_ODOM)
        yield server


class Inbox:
    """Samples per key, in arrival order, with their attachments."""

    def __init__(self) -> None:
        self.samples: dict[str, list[tuple[bytes, bytes | None]]] = {}
        self.lock = threading.Lock()

    def __call__(self, sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self.lock:
            self.samples.setdefault(str(sample.key_expr), []).append(
                (sample.payload.to_bytes(), attachment)
            )

    def wait(self, keys, count: int = 1, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if all(len(self.samples.get(k, ())) >= count for k in keys):
                    return
            time.sleep(0.05)
        raise AssertionError(
            f"not every key got {count} samples: { {k: len(v) for k, v in self.samples.items()} }"
        )

    def last(self, key: str, msgtype: str):
        return HUMBLE.deserialize_cdr(self.samples[key][-1][0], msgtype)


def check_against_the_map(
    inbox: Inbox, keys: dict[str, str], client: MapClient, *, box=BOX
) -> None:
    """What arrived on each key says what the map says."""
    grid = inbox.last(keys["map"], OCCUPANCY_GRID)
    layers = client.layers("home", box, floor_z_m=FLOOR_Z_M)
    values = occupancy_values(grid)
    navigable, blocked = (
        np.asarray(layers["navigable"]),
        np.asarray(layers["obstacle"]) | np.asarray(layers["wall"]),
    )
    assert values.shape == navigable.shape == tuple(layers["grid"]["shape"])
    assert (values == 100).sum() == blocked.sum() > 0 and (values == 0).sum() == (
        navigable & ~blocked
    ).sum() > 0
    assert np.array_equal(values == 100, blocked) and np.array_equal(
        values == 0, navigable & ~blocked
    )
    assert grid.header.frame_id == "map" and grid.info.resolution == pytest.approx(0.05)
    origin = grid.info.origin.position
    assert (origin.x, origin.y, origin.z) == pytest.approx((*layers["grid"]["origin_W"], FLOOR_Z_M))

    cloud = inbox.last(keys["voxels"], POINT_CLOUD2)
    points = cloud_points(cloud)
    voxels = client.voxels("home")
    assert cloud.width == len(points) == len(voxels["label"]) > 10_000
    centres = (np.asarray(voxels["index"]) + 0.5) * 0.05
    np.testing.assert_allclose(
        np.stack([points["x"], points["y"], points["z"]], -1), centres, atol=1e-5
    )
    assert np.array_equal(points["label"], np.asarray(voxels["label"]))
    np.testing.assert_allclose(points["confidence"], voxels["confidence"], atol=1e-6)
    assert {f.name for f in cloud.fields} == {"x", "y", "z", "label", "confidence", "rgb"}

    markers = inbox.last(keys["objects"], MARKER_ARRAY).markers
    objects = client.objects("home").objects
    assert markers[0].action == 3  # DELETEALL first: objects the map merged or forgot go
    boxes = [m for m in markers if m.ns == "objects"]
    texts = [m for m in markers if m.ns == "labels"]
    assert len(boxes) == len(texts) == len(objects) > 0
    for o, b, t in zip(objects, boxes, texts, strict=True):
        centre = (np.asarray(o.bbox_min_W) + np.asarray(o.bbox_max_W)) / 2
        assert b.type == 1 and (
            b.pose.position.x,
            b.pose.position.y,
            b.pose.position.z,
        ) == pytest.approx(centre)
        assert (b.scale.x, b.scale.y, b.scale.z) == pytest.approx(
            np.asarray(o.bbox_max_W) - o.bbox_min_W
        )
        assert t.type == 9 and t.text.startswith(o.label_name + " ")

    static = inbox.last(keys["tf_static"], TF_MESSAGE).transforms
    assert [(t.header.frame_id, t.child_frame_id) for t in static] == [("world", "map")]
    assert static[0].transform.rotation.w == 1.0
    agents = {t.child_frame_id: t for t in inbox.last(keys["tf"], TF_MESSAGE).transforms}
    assert (
        set(agents)
        == {f"tcsm/{a.agent_id}" for a in client.agents("home").agents}
        == {"tcsm/bot1", "tcsm/rosbag"}
    )
    assert all(t.header.frame_id == "map" for t in agents.values())
    t = agents["tcsm/bot1"].transform.translation
    assert (t.x, t.y, t.z) == pytest.approx(rs.T_WORLD_ODOM[:3, 3])
    q = agents["tcsm/bot1"].transform.rotation
    np.testing.assert_allclose(
        Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), rs.T_WORLD_ODOM[:3, :3], atol=1e-9
    )


def run_out(url: str, endpoint: str, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "bridge",
            "ros2-out",
            "--map",
            "home",
            "--server",
            url,
            "--connect",
            endpoint,
            "--floor-z-m",
            str(FLOOR_Z_M),
            *flags,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_map_reaches_ros_through_the_bridges_keys(server):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    inbox = Inbox()
    keys = {
        "map": "bot1/map",
        "voxels": "bot1/tcsm/voxels",
        "objects": "bot1/tcsm/objects",
        "tf_static": "bot1/tf_static",
        "tf": "bot1/tf",
    }
    with (
        zenoh.open(zenoh_config("router", listen=[endpoint])) as session,
        MapClient.http(server.url) as client,
    ):
        subscribers = [session.declare_subscriber(k, inbox) for k in keys.values()]
        box = ",".join(map(str, BOX))
        done = run_out(
            server.url,
            endpoint,
            "--namespace",
            "bot1",
            f"--box={box}",
            "--max-cycles",
            "2",
            "--rate-hz",
            "5",
        )
        assert done.returncode == 0, done.stderr
        assert "published" in done.stdout and "bot1/map" in done.stdout
        inbox.wait(["bot1/map", "bot1/tcsm/voxels", "bot1/tcsm/objects"], count=2)
        check_against_the_map(inbox, keys, client)
        # the bridge's payloads: CDR with its header, no attachment
        assert all(p[:4] == b"\x00\x01\x00\x00" and a is None for p, a in inbox.samples["bot1/map"])
        assert len(inbox.samples["bot1/tf_static"]) == 1  # static: once
        for s in subscribers:
            s.undeclare()
    bad = run_out(server.url, endpoint, "--box", "3,0,1,2")
    assert bad.returncode == 2 and "--box is x_min,y_min,x_max,y_max" in bad.stderr
    missing = subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "bridge",
            "ros2-out",
            "--map",
            "nowhere",
            "--server",
            server.url,
            "--connect",
            endpoint,
            "--retry-for-s",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert missing.returncode == 1 and "nowhere" in missing.stderr


def test_the_map_reaches_ros_through_rmw_zenoh_with_its_keys_attachments_and_tokens(server):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    inbox = Inbox()
    with (
        zenoh.open(zenoh_config("router", listen=[endpoint])) as router,
        zenoh.open(
            zenoh_config("client", connect=[endpoint], settings=SESSION_SETTINGS)
        ) as session,
        MapClient.http(server.url) as client,
    ):
        publisher = MapRosPublisher(
            session,
            client,
            "home",
            RosNames("rmw_zenoh", domain_id=3),
            box=BOX,
            floor_z_m=FLOOR_Z_M,
        )
        keys = publisher.keys()
        assert keys["map"] == (
            "3/map/nav_msgs::msg::dds_::OccupancyGrid_/"
            "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7"
        )
        assert keys["voxels"].startswith(
            "3/tcsm/voxels/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_"
        )
        # ROS 2's graph: the node and a publisher token per topic, the latched ones' QoS so
        tokens = [
            str(r.ok.key_expr)
            for r in router.liveliness().get("@ros2_lv/3/**", timeout=10.0)
            if r.ok
        ]
        zid = str(session.info.zid())
        assert f"@ros2_lv/3/{zid}/0/0/NN/%/%/tcsm_map" in tokens
        map_token = next(t.split("/") for t in tokens if "/%map/" in t)
        assert map_token[5] == "MP" and map_token[10:] == [
            "nav_msgs::msg::dds_::OccupancyGrid_",
            keys["map"].split("/")[-1],
            ":1:,1:,:,:,,",
        ]
        subscribers = [router.declare_subscriber(k, inbox) for k in keys.values()]
        time.sleep(0.5)  # the subscriptions reach the publisher's session
        for _ in range(2):
            publisher.publish_once()
        inbox.wait([keys["map"], keys["voxels"], keys["objects"]], count=2)
        check_against_the_map(inbox, keys, client)
        # rmw_zenoh's attachment: sequence numbers from 1, a source timestamp, the publisher's GID
        attachments = [struct.unpack("<qqB16s", a) for _, a in inbox.samples[keys["map"]]]
        assert [a[0] for a in attachments] == [1, 2] and all(a[2] == 16 for a in attachments)
        assert (
            len({a[3] for a in attachments}) == 1 and abs(attachments[0][1] - time.time_ns()) < 60e9
        )
        # latched: a subscriber that comes late (RViz started after the map) gets the last map
        late = Inbox()
        late_subscriber = zenoh.ext.declare_advanced_subscriber(
            router,
            keys["map"],
            late,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
        )
        late.wait([keys["map"]])
        assert np.array_equal(
            occupancy_values(late.last(keys["map"], OCCUPANCY_GRID)),
            occupancy_values(inbox.last(keys["map"], OCCUPANCY_GRID)),
        )
        late_subscriber.undeclare()
        for s in subscribers:
            s.undeclare()
        publisher.close()
        # gone from ROS 2's graph when it stops
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(
            r.ok for r in router.liveliness().get(f"@ros2_lv/3/{zid}/**", timeout=2.0)
        ):
            time.sleep(0.1)
        assert not [r for r in router.liveliness().get(f"@ros2_lv/3/{zid}/**", timeout=2.0) if r.ok]

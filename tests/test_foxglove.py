"""`tcsm foxglove MAP`: the live map on a Foxglove WebSocket server, read by a WebSocket client that
speaks Foxglove's protocol (subscribe to every advertised channel, decode each message with the
protobuf schema the server advertised), and an MCAP file of it read back with the `mcap` reader;
both against the map's own answers. The map: the 3DMatch sample's real frames and a pose."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import subprocess
import sys

import numpy as np
import pytest
import ros_samples as rs
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from server_process import ServerProcess, free_port

from tcsm.client import MapClient
from tcsm.client.foxglove_live import TOPICS, point_dtype

# foxglove-sdk's (it also answers the older foxglove.websocket.v1 clients: no)
SUBPROTOCOL = "foxglove.sdk.v1"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = ServerProcess(
        tmp_path_factory.mktemp("foxglove") / "tcsm.db", "--zenoh-listen", endpoint
    )
    with MapClient.http(server.url) as client:
        client.create_map("home", voxel_size_m=0.05)
        client.register_labels("home", rs.CLASS_NAMES)
        for frame in rs.direct_frames(rs.sample_frames(), labelled=True):
            client.post_frame("home", frame)
        client.pose("home", "bot1", rs.T_WORLD_ODOM)
    yield server, endpoint
    server.stop()


def decoder(schema_name: str, schema: bytes):
    """The protobuf message class of an advertised schema (a FileDescriptorSet)."""
    files = descriptor_pb2.FileDescriptorSet.FromString(schema)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


async def receive_all(port: int, timeout_s: float = 60.0) -> dict[str, object]:
    """Subscribe to every channel; the first message of each topic, decoded."""
    got: dict[str, object] = {}
    async with websockets.connect(
        f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None
    ) as ws:
        channels: dict[int, dict] = {}
        by_subscription: dict[int, dict] = {}

        async def loop():
            while len(got) < len(TOPICS):
                message = await ws.recv()
                if isinstance(message, str):
                    op = json.loads(message)
                    if op["op"] == "advertise":
                        for c in op["channels"]:
                            if c["topic"] not in {ch["topic"] for ch in channels.values()}:
                                channels[c["id"]] = c
                                sid = len(by_subscription) + 1
                                by_subscription[sid] = c
                                await ws.send(
                                    json.dumps(
                                        {
                                            "op": "subscribe",
                                            "subscriptions": [{"id": sid, "channelId": c["id"]}],
                                        }
                                    )
                                )
                    continue
                opcode, sid, _log_time = struct.unpack_from("<BIQ", message, 0)
                assert opcode == 1
                channel = by_subscription[sid]
                assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
                cls = decoder(channel["schemaName"], base64.b64decode(channel["schema"]))
                got.setdefault(channel["topic"], cls.FromString(message[13:]))

        await asyncio.wait_for(loop(), timeout_s)
    return got


def check(messages: dict[str, object], client: MapClient) -> None:
    """What arrived says what the map says."""
    cloud = messages["/tcsm/voxels"]
    voxels = client.voxels("home")
    points = np.frombuffer(cloud.data, point_dtype())
    assert (
        cloud.frame_id == "map"
        and cloud.point_stride == 24
        and len(points) == len(voxels["label"]) > 10_000
    )
    # the replica's order is not the REST answer's: compare voxel by voxel, by index
    index = np.round(np.stack([points["x"], points["y"], points["z"]], -1) / 0.05 - 0.5).astype(
        np.int64
    )
    mine, theirs = np.lexsort(index.T), np.lexsort(np.asarray(voxels["index"]).T)
    assert np.array_equal(index[mine], np.asarray(voxels["index"])[theirs])
    assert np.array_equal(points["label"][mine], np.asarray(voxels["label"])[theirs])
    np.testing.assert_allclose(
        points["confidence"][mine], np.asarray(voxels["confidence"])[theirs], atol=1e-6
    )
    labelled = points["label"] != 65535
    colours = {
        tuple(c) for c in np.stack([points["red"], points["green"], points["blue"]], -1)[labelled]
    }
    # one palette colour a class
    assert len(colours) == len(set(points["label"][labelled].tolist())) == 3
    objects = client.objects("home").objects
    scene = messages["/tcsm/objects"]
    assert scene.deletions and len(scene.entities) == len(objects) > 0
    for o, e in zip(objects, scene.entities, strict=True):
        centre = (np.asarray(o.bbox_min_W) + np.asarray(o.bbox_max_W)) / 2
        p = e.cubes[0].pose.position
        assert e.frame_id == "map" and (p.x, p.y, p.z) == pytest.approx(centre)
        assert e.texts[0].text.startswith(o.label_name + " ")
    agents = {e.id: e for e in messages["/tcsm/agents"].entities}
    assert (
        set(agents)
        == {f"agent/{a.agent_id}" for a in client.agents("home").agents}
        >= {"agent/bot1"}
    )
    tail = agents["agent/bot1"].arrows[0].pose.position
    assert (tail.x, tail.y, tail.z) == pytest.approx(rs.T_WORLD_ODOM[:3, 3])
    transforms = {t.child_frame_id: t for t in messages["/tf"].transforms}
    assert transforms["tcsm/bot1"].parent_frame_id == "map"


def test_foxglove_sees_the_map_live_and_an_mcap_file_holds_it(server, tmp_path):
    tcsm, endpoint = server
    port = free_port()
    follower = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "foxglove",
            "home",
            "--connect",
            endpoint,
            "--port",
            str(port),
            "--for-s",
            "60",
            "--every-s",
            "0.2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        line = follower.stdout.readline()
        assert line.startswith(f"tcsm foxglove: home on ws://127.0.0.1:{port}"), (
            line + follower.stdout.read()
        )
        # Connect only after the map was logged: a client that comes later gets the map as it is
        # (logged again on its subscription), not only the next change.
        logged = follower.stdout.readline()
        assert " at seq " in logged, logged
        messages = asyncio.run(receive_all(port))
    finally:
        follower.kill()
        follower.wait(timeout=30)
    with MapClient.http(tcsm.url) as client:
        check(messages, client)

        mcap = tmp_path / "home.mcap"
        export = subprocess.run(
            [
                sys.executable,
                "-m",
                "tcsm.schemas.cli",
                "foxglove",
                "home",
                "--connect",
                endpoint,
                "--no-server",
                "--once",
                "--save",
                str(mcap),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert export.returncode == 0, export.stderr
        assert f"1 map states logged to {mcap}" in export.stdout
        recorded: dict[str, object] = {}
        with mcap.open("rb") as f:
            for schema, channel, message in make_reader(f).iter_messages():
                recorded.setdefault(
                    channel.topic, decoder(schema.name, schema.data).FromString(message.data)
                )
        assert set(recorded) == set(TOPICS)
        check(recorded, client)
    refused = subprocess.run(
        [sys.executable, "-m", "tcsm.schemas.cli", "foxglove", "home", "--no-server"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert refused.returncode == 2 and "--no-server needs --save" in refused.stderr

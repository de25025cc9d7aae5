"""`tcsm serve`: a real server process on loopback, driven over HTTP with httpx."""

from __future__ import annotations

import itertools
import re
import signal
import socket
import sqlite3
import subprocess
import sys
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
import store_child
from server_process import CLEAN_EXIT, STARTUP_TIMEOUT_S, ServerProcess, wait_until

from tcsm.bench.capacity import P99_LIMIT_S, _stage_counters
from tcsm.schemas.codec import array_to_wire, dumps_json, loads_json, packb, unpackb
from tcsm.schemas.voxels import VoxelObservation
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings
from tcsm.server.reduction import reduce_frame

# ids 0..6; frames use 1..6
NAMES = ["wall", "chair", "sofa", "tv_monitor", "bed", "plant", "table"]
MSGPACK = {"content-type": "application/msgpack"}
_ids = itertools.count()


@pytest.fixture(scope="module")
def running_server(tmp_path_factory):
    server = ServerProcess(
        tmp_path_factory.mktemp("server") / "tcsm.db",
        "--checkpoint-every-s",
        "3600",
        "--max-query-voxels",
        "20000",
    )
    yield server
    assert server.stop() == CLEAN_EXIT[signal.SIGTERM]


@pytest.fixture
def http(running_server):
    with httpx.Client(base_url=running_server.url, timeout=30.0) as client:
        yield client


def new_map(http, voxel_size_m=0.1, **extra) -> str:
    map_id = f"map-{next(_ids)}"
    response = http.post("/v1/maps", json={"id": map_id, "voxel_size_m": voxel_size_m, **extra})
    assert response.status_code == 201, response.text
    assert (
        http.post(f"/v1/maps/{map_id}/labels", json={"names": NAMES}).json()["labels"]["6"]
        == "table"
    )
    return map_id


def post_frame(http, map_id, frame, *, as_json=False, agent_seq=None) -> httpx.Response:
    tree = frame.to_wire(binary=not as_json)
    if agent_seq is not None:
        tree["agent_seq"] = agent_seq
    if as_json:
        return http.post(
            f"/v1/maps/{map_id}/observations",
            content=dumps_json(tree),
            headers={"content-type": "application/json"},
        )
    return http.post(f"/v1/maps/{map_id}/observations", content=packb(tree), headers=MSGPACK)


def state(http, map_id) -> tuple[int, int]:
    info = http.get(f"/v1/maps/{map_id}").json()
    return info["seq"], info["voxels"]


def local_map(frames) -> SemanticMap:
    semantic_map = SemanticMap(MapSettings(voxel_size_m=0.1))
    for seq, frame in enumerate(frames, start=1):
        semantic_map.integrate(frame, seq=seq)
    return semantic_map


def sorted_voxels(http, map_id) -> dict:
    """The map's voxels as arrays in voxel index order (a restart may load them in another)."""
    tree = unpackb(
        http.get(
            f"/v1/maps/{map_id}/voxels",
            params={"fields": "index,label,confidence,hits,last_seq"},
            headers={"accept": "application/msgpack"},
        ).content
    )
    assert {"hits", "last_seq"} <= tree.keys()
    order = np.lexsort(tree["index"].T)
    return {name: value[order] for name, value in arrays(tree).items()}


def arrays(tree: dict) -> dict:
    return {k: v for k, v in tree.items() if isinstance(v, np.ndarray)}


def test_ingest_over_http_builds_the_same_map_as_integrating_locally(http):
    map_id = new_map(http)
    frames = [store_child.stream_frame(i) for i in range(12)]
    for n, frame in enumerate(frames):
        response = post_frame(http, map_id, frame, as_json=n % 2 == 1)  # msgpack and JSON alternate
        assert response.status_code == 200, response.text
        ack = response.json()
        assert ack["seq"] == n + 1 and not ack["duplicate"] and ack["voxels_updated"] > 0
        assert ack["agent_id"] == "robot-1" and ack["agent_seq"] == n
        phases = dict(
            p.strip().split(";dur=") for p in response.headers["server-timing"].split(",")
        )
        assert set(phases) == {"receive", "reduce", "commit"} and all(
            float(v) >= 0 for v in phases.values()
        )
    expected = local_map(frames).voxels()
    got = unpackb(
        http.get(
            f"/v1/maps/{map_id}/voxels",
            params={"fields": "index,label,confidence,hits,last_seq"},
            headers={"accept": "application/msgpack"},
        ).content
    )
    assert got["seq"] == 12 and got["count"] == len(expected)
    order_got, order_expected = np.lexsort(got["index"].T), np.lexsort(expected.index.T)
    assert np.array_equal(got["index"][order_got], expected.index[order_expected])
    assert np.array_equal(got["label"][order_got], expected.label[order_expected])
    np.testing.assert_allclose(
        got["confidence"][order_got], expected.confidence[order_expected], rtol=1e-6
    )
    assert np.array_equal(got["hits"][order_got], expected.hits[order_expected])
    assert np.array_equal(got["last_seq"][order_got], expected.last_seq[order_expected])
    # The JSON answer is the same tree with base64 arrays.
    as_json = loads_json(
        http.get(
            f"/v1/maps/{map_id}/voxels", params={"fields": "index,label,confidence,hits,last_seq"}
        ).content
    )
    for name, value in arrays(got).items():
        assert np.array_equal(as_json[name], value), name


def test_a_voxel_observation_and_its_frame_give_the_same_map(http):
    by_frame, by_voxels = new_map(http), new_map(http)
    settings = MapSettings(voxel_size_m=0.1)
    for i in range(5):
        frame = store_child.stream_frame(i)
        assert post_frame(http, by_frame, frame).status_code == 200
        observation = reduce_frame(frame, settings)
        response = http.post(
            f"/v1/maps/{by_voxels}/observations",
            content=packb(observation.to_wire()),
            headers=MSGPACK,
        )
        assert response.status_code == 200, response.text
    every = {"fields": "index,label,confidence,hits,last_seq"}
    one = unpackb(
        http.get(
            f"/v1/maps/{by_frame}/voxels", params=every, headers={"accept": "application/msgpack"}
        ).content
    )
    two = unpackb(
        http.get(
            f"/v1/maps/{by_voxels}/voxels", params=every, headers={"accept": "application/msgpack"}
        ).content
    )
    for name in ("index", "label", "confidence", "hits", "last_seq"):
        assert np.array_equal(one[name], two[name]), name


def test_a_retry_is_acknowledged_with_its_first_seq_and_changes_nothing(http):
    map_id = new_map(http)
    frame = store_child.stream_frame(0)
    first = post_frame(http, map_id, frame).json()
    before = http.get(
        f"/v1/maps/{map_id}/voxels", headers={"accept": "application/msgpack"}
    ).content
    again = post_frame(http, map_id, frame, as_json=True).json()
    assert again["seq"] == first["seq"] == 1 and again["duplicate"] and not first["duplicate"]
    assert (
        http.get(f"/v1/maps/{map_id}/voxels", headers={"accept": "application/msgpack"}).content
        == before
    )
    assert state(http, map_id)[0] == 1


def test_queries_answer_what_the_map_holds(http):
    map_id = new_map(http)
    frames = [store_child.stream_frame(i) for i in range(8)]
    for frame in frames:
        assert post_frame(http, map_id, frame).status_code == 200
    expected = local_map(frames)
    info = http.get(f"/v1/maps/{map_id}").json()
    counts = expected.counts()
    assert info["voxels"] == counts.voxels and info["blocks"] == counts.blocks and info["seq"] == 8
    assert info["per_class"] == {NAMES[c]: n for c, n in counts.per_class.items()}
    assert info["observations"] == 8 and info["agents"] == 1 and info["labels"] == len(NAMES)

    # One voxel's dictionary.
    some = expected.voxels()
    point = some.centers_W[np.flatnonzero(some.label != 65535)[0]]
    voxel = http.get(
        f"/v1/maps/{map_id}/voxel", params=dict(zip("xyz", point.tolist(), strict=True))
    ).json()
    truth = expected.voxel_at(point)
    assert (
        voxel["index"] == list(truth.index) and voxel["label"] == truth.label and voxel["seq"] == 8
    )
    assert voxel["classes"] == pytest.approx({str(c): v for c, v in truth.classes.items()})
    assert voxel["label_name"] == NAMES[truth.label]

    # The semantic point cloud of a class, by name and by id.
    for label in ("sofa", "2"):
        cloud = unpackb(
            http.get(
                f"/v1/maps/{map_id}/semantic",
                params={"label": label, "min_confidence": 0.4},
                headers={"accept": "application/msgpack"},
            ).content
        )
        truth = expected.semantic(2, min_confidence=0.4)
        assert cloud["count"] == len(truth) > 0 and cloud["label_name"] == "sofa"
        assert np.allclose(
            np.sort(cloud["points_W"], axis=0), np.sort(truth.centers_W, axis=0), atol=1e-6
        )

    # Voxels in a box.
    box = (-1.0, -1.0, 0.0, 1.0, 1.0, 1.5)
    boxed = loads_json(
        http.get(f"/v1/maps/{map_id}/voxels", params={"box": ",".join(map(str, box))}).content
    )
    assert boxed["count"] == len(expected.voxels(box[:3], box[3:]))

    # Labels and agents: the agent's pose and trail come from its frames, then from a heartbeat.
    assert http.get(f"/v1/maps/{map_id}/labels").json()["labels"] == {
        str(i): n for i, n in enumerate(NAMES)
    }
    (agent,) = http.get(f"/v1/maps/{map_id}/agents").json()["agents"]
    assert (
        np.allclose(agent["T_W_S"], frames[-1].T_W_S)
        and agent["pose_stamp_s"] == frames[-1].stamp_s
    )
    assert np.allclose(agent["trail_W"], [f.T_W_S[:3, 3] for f in frames])
    pose = http.post(
        f"/v1/maps/{map_id}/agents/robot-1/pose",
        json={"translation": [1.0, 2.0, 0.0], "quaternion_xyzw": [0, 0, 0, 1], "stamp_s": 5.0},
    )
    assert pose.status_code == 200, pose.text
    (agent,) = http.get(f"/v1/maps/{map_id}/agents").json()["agents"]
    assert agent["agent_id"] == "robot-1" and agent["observations"] == 8 and agent["last_seq"] == 8
    assert (
        agent["T_W_S"][0][3] == 1.0 and agent["T_W_S"][1][3] == 2.0 and agent["pose_stamp_s"] == 5.0
    )


def test_objects_layers_and_line_of_sight(http):
    """A hand-built room: floor, two walls, a chair; a TV behind the far wall."""
    map_id = new_map(http)
    floor = [(i, j, -1) for i in range(30) for j in range(20)]
    walls = [(i, j, k) for i in (0, 20) for j in range(20) for k in range(0, 20)]
    chair = [(i, j, k) for i in range(8, 11) for j in range(8, 11) for k in range(0, 8)]
    tv = [(25, j, k) for j in range(8, 12) for k in range(8, 12)]
    parts = [(floor, 6, 0.5), (walls, 0, 0.9), (chair, 1, 0.8), (tv, 3, 0.9)]
    index = np.array([v for p, _, _ in parts for v in p], np.int32)
    labels = np.concatenate([np.full(len(p), c, np.uint16) for p, c, _ in parts])
    conf = np.concatenate([np.full(len(p), x) for p, _, x in parts])
    observation = VoxelObservation(
        index,
        labels,
        np.ones(len(index), np.uint32),
        conf,
        np.zeros(len(index)),
        0.1,
        "weighted",
        0.2,
        "robot-1",
        0,
    )
    assert (
        http.post(
            f"/v1/maps/{map_id}/observations", content=packb(observation.to_wire()), headers=MSGPACK
        ).status_code
        == 200
    )

    objects = http.get(f"/v1/maps/{map_id}/objects", params={"label": "chair"}).json()
    (chair_object,) = objects["objects"]
    assert (
        objects["seq"] == 1
        and chair_object["voxels"] == 72
        and chair_object["agents"] == ["robot-1"]
    )
    assert chair_object["centroid_W"] == pytest.approx([0.95, 0.95, 0.4])
    near = http.get(
        f"/v1/maps/{map_id}/objects", params={"near": "2.5,1,1", "radius_m": 0.3}
    ).json()
    assert [o["label_name"] for o in near["objects"]] == ["tv_monitor"]

    layers = unpackb(
        http.get(
            f"/v1/maps/{map_id}/layers",
            headers={"accept": "application/msgpack"},
            params={
                "box": "0,0,1.95,1.95",
                "agent": "0.5,0.5",
                "classes": "chair",
                "floor_z_m": "-0.05",
            },
        ).content
    )
    assert layers["grid"]["shape"] == [20, 20] and layers["seq"] == 1
    assert layers["wall"][0].all() and not layers["wall"][1:20].any()
    assert not layers["navigable"][8:11, 8:11].any() and layers["obstacle"][8:11, 8:11].all()
    assert layers["navigable"].sum() == 19 * 20 - 9
    assert layers["best_confidence"]["chair"][9, 9] == pytest.approx(0.8)

    los = unpackb(
        http.post(
            f"/v1/maps/{map_id}/los",
            headers={"accept": "application/msgpack"},
            json={
                "origins": [[0.5, 0.5, 0.9], [2.2, 1.0, 0.9]],
                "targets": [[2.55, 1.0, 1.0], [1.5, 0.5, 0.9]],
                "floor_z_m": -0.05,
            },
        ).content
    )
    assert los["clear"].tolist() == [[False, True], [True, False]]
    los_3d = http.post(
        f"/v1/maps/{map_id}/los",
        json={
            "dims": "3d",
            "origins": [[1.5, 0.3, 0.5]],
            "targets": [[0.3, 0.95, 0.5], [1.5, 1.9, 0.5]],
        },
    ).json()
    assert loads_json(dumps_json(los_3d))["clear"].tolist() == [[True, True]]
    blocked = loads_json(
        http.post(
            f"/v1/maps/{map_id}/los",
            json={"dims": "3d", "origins": [[0.5, 0.95, 0.5]], "targets": [[1.5, 0.95, 0.5]]},
        ).content
    )
    assert blocked["clear"].tolist() == [[False]]  # the chair is in the way
    shed = unpackb(
        http.post(
            f"/v1/maps/{map_id}/los",
            headers={**MSGPACK, "accept": "application/msgpack"},
            content=packb(
                {
                    "form": "viewshed",
                    "targets": np.array([[2.55, 1.0, 1.0]], np.float32),
                    "range_m": 1.0,
                    "floor_z_m": -0.05,
                }
            ),
        ).content
    )
    origin_x = shed["grid"]["origin_W"][0]
    visible_x = origin_x + (np.nonzero(shed["visible"])[0] + 0.5) * 0.1
    # nothing in the room sees through the wall
    assert shed["visible"].any() and visible_x.min() > 2.0


def test_export_as_ply_and_sqlite(http, tmp_path):
    map_id = new_map(http)
    for i in range(3):
        post_frame(http, map_id, store_child.stream_frame(i))
    ply = http.get(f"/v1/maps/{map_id}/export", params={"format": "ply"})
    assert ply.status_code == 200 and ply.headers["x-tcsm-seq"] == "3"
    header = ply.content.split(b"end_header\n")[0].decode()
    assert f"element vertex {state(http, map_id)[1]}" in header
    db = http.get(f"/v1/maps/{map_id}/export", params={"format": "sqlite"})
    path = tmp_path / "export.db"
    path.write_bytes(db.content)
    with sqlite3.connect(path) as connection:
        assert connection.execute("SELECT id, seq FROM maps").fetchall() == [(map_id, 3)]


def stage_series(http) -> dict[str, float]:
    """/metrics' ingest stage counters (summed over every test on this module's server)."""
    text = http.get("/metrics").text
    return {k: float(v) for k, v in re.findall(r"^(tcsm_(?:ingest|writer)\S*) (\S+)$", text, re.M)}


def test_health_docs_and_metrics(http):
    map_id = new_map(http)
    before = stage_series(http)
    post_frame(http, map_id, store_child.stream_frame(0))
    http.get(f"/v1/maps/{map_id}/voxels")
    assert http.get("/healthz").json()["status"] == "ok"
    assert http.get("/docs").status_code == 200
    paths = http.get("/openapi.json").json()["paths"]
    for path in (
        "/v1/maps",
        "/v1/maps/{map_id}",
        "/v1/maps/{map_id}/observations",
        "/v1/maps/{map_id}/voxels",
        "/v1/maps/{map_id}/voxel",
        "/v1/maps/{map_id}/semantic",
        "/v1/maps/{map_id}/objects",
        "/v1/maps/{map_id}/labels",
        "/v1/maps/{map_id}/layers",
        "/v1/maps/{map_id}/los",
        "/v1/maps/{map_id}/export",
        "/v1/maps/{map_id}/agents/{agent_id}/pose",
        "/v1/maps/{map_id}/agents",
        "/healthz",
        "/metrics",
    ):
        assert path in paths, path
    text = http.get("/metrics").text
    assert f'tcsm_ingest_latency_seconds_count{{map="{map_id}"}} 1.0' in text
    assert (
        f'tcsm_voxels{{map="{map_id}"}}' in text
        and f'tcsm_queue_depth{{map="{map_id}"}} 0.0' in text
    )
    assert f'tcsm_observations_per_second{{map="{map_id}"}}' in text
    assert (
        'tcsm_request_latency_seconds_count{method="GET",route="/v1/maps/{map_id}/voxels"}' in text
    )
    # where the one ingest's time went: the service's stages and the writer's
    after = stage_series(http)
    spent = {name: after[name] - before.get(name, 0.0) for name in after}
    assert spent["tcsm_ingests_total"] == 1 and spent["tcsm_writer_observations_total"] == 1
    assert spent["tcsm_writer_commits_total"] == 1
    reduce_s = spent['tcsm_ingest_stage_seconds_total{stage="reduce"}']
    wait_s = spent['tcsm_ingest_stage_seconds_total{stage="wait"}']
    writer_s = [
        spent[f'tcsm_writer_seconds_total{{stage="{s}"}}'] for s in ("log", "commit", "apply")
    ]
    assert reduce_s > 0 and all(seconds > 0 for seconds in writer_s)
    assert sum(writer_s) <= wait_s  # the writer's stages happen while the ingest waits for them
    # the commit's duration, in the one bucket its seconds fall in (cumulative: 0 below, 1 from it)
    assert spent["tcsm_writer_commit_seconds_count"] == 1
    assert spent["tcsm_writer_commit_seconds_sum"] == pytest.approx(writer_s[1])
    buckets = sorted(
        (float(bound), spent[f'tcsm_writer_commit_seconds_bucket{{le="{bound}"}}'])
        for bound in re.findall(r'^tcsm_writer_commit_seconds_bucket\{le="([^"]+)"\}', text, re.M)
    )
    assert buckets[-1] == (float("inf"), 1) and len(buckets) >= 8
    assert [count for _, count in buckets] == sorted(count for _, count in buckets)
    first = next(bound for bound, count in buckets if count == 1)
    assert first >= writer_s[1] and all(b < writer_s[1] for b, c in buckets if c == 0)
    # what `tcsm bench --fleet-capacity` reads of it: the commits, and those within its limit
    counters = _stage_counters(text)
    assert counters["commits_timed"] == after["tcsm_writer_commit_seconds_count"] >= 1
    assert (
        counters["commits_within_limit"]
        == after[f'tcsm_writer_commit_seconds_bucket{{le="{P99_LIMIT_S!r}"}}']
    )


# ---------------------------------------------------------------------- bad input
def frame_tree(i=0, binary=True) -> dict:
    return store_child.stream_frame(i).to_wire(binary=binary)


def with_array(tree, name, **changes):
    tree = dict(tree)
    tree[name] = {**tree[name], **changes}
    return tree


def raw_packb(tree) -> bytes:
    """msgpack without the codec's checks on the way out, to send what a broken client would."""

    def plain(value):
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, np.ndarray):
            return array_to_wire(value)
        return value

    return msgpack.packb(plain(tree), use_bin_type=True)


def bad_cases():
    good = frame_tree()
    depth = good["depth"]
    pose = np.asarray(store_child.stream_frame(0).T_W_S)
    nan_pose, skew_pose = pose.copy(), pose.copy()
    nan_pose[0, 3] = np.nan
    skew_pose[:3, :3] *= 1.1
    yield "truncated msgpack", 400, "not a valid msgpack", packb(good)[:-100], MSGPACK
    yield (
        "wrong content type",
        415,
        "application/msgpack or application/json",
        packb(good),
        {"content-type": "text/plain"},
    )
    yield (
        "data length",
        400,
        "depth: data has 3068 bytes",
        raw_packb(with_array(good, "depth", data=depth["data"][:-4])),
        MSGPACK,
    )
    yield (
        "unknown dtype",
        400,
        "dtype",
        raw_packb(with_array(good, "depth", dtype="complex64")),
        MSGPACK,
    )
    small_labels = {"dtype": "uint16", "shape": [10, 10], "data": bytes(200)}
    yield "shape mismatch", 422, "labels", packb({**good, "labels": small_labels}), MSGPACK
    too_sure = np.full((store_child.HEIGHT, store_child.WIDTH), 1.5, np.float32)
    yield "confidence range", 422, "confidences", packb({**good, "confidences": too_sure}), MSGPACK
    yield "NaN pose", 422, "T_W_S", packb({**good, "T_W_S": nan_pose}), MSGPACK
    yield "skew pose", 422, "orthonormal", packb({**good, "T_W_S": skew_pose}), MSGPACK
    yield (
        "zero intrinsics",
        422,
        "fx",
        packb({**good, "intrinsics": {**good["intrinsics"], "fx": 0.0}}),
        MSGPACK,
    )
    yield (
        "negative intrinsics",
        422,
        "fy",
        packb({**good, "intrinsics": {**good["intrinsics"], "fy": -500.0}}),
        MSGPACK,
    )
    huge = {"dtype": "float32", "shape": [100000, 100000], "data": b"1234"}
    yield "huge shape", 400, "depth", raw_packb({**good, "depth": huge}), MSGPACK
    unregistered = np.full((store_child.HEIGHT, store_child.WIDTH), 99, np.uint16)
    yield (
        "unregistered label",
        422,
        "not registered",
        packb({**good, "labels": unregistered}),
        MSGPACK,
    )
    yield "not an observation", 422, "kind", packb({"hello": 1}), MSGPACK


@pytest.mark.parametrize(
    ("case", "status", "message", "body", "headers"),
    list(bad_cases()),
    ids=[c[0] for c in bad_cases()],
)
def test_bad_observations_get_a_clear_4xx_and_change_nothing(
    http, case, status, message, body, headers
):
    map_id = new_map(http)
    assert post_frame(http, map_id, store_child.stream_frame(0)).status_code == 200
    before = state(http, map_id)
    response = http.post(f"/v1/maps/{map_id}/observations", content=body, headers=headers)
    assert response.status_code == status, response.text
    assert message in response.json()["detail"], response.json()["detail"]
    assert state(http, map_id) == before
    good = post_frame(http, map_id, store_child.stream_frame(1))
    assert good.status_code == 200 and good.json()["seq"] == before[0] + 1


def test_bad_requests_elsewhere_get_a_clear_4xx_and_change_nothing(http):
    map_id = new_map(http)
    post_frame(http, map_id, store_child.stream_frame(0))
    before = state(http, map_id)
    big = new_map(http)
    index = np.stack(
        np.meshgrid(np.arange(30), np.arange(30), np.arange(30), indexing="ij"), -1
    ).reshape(-1, 3)
    n = len(index)
    many = VoxelObservation(
        index.astype(np.int32),
        np.full(n, 1, np.uint16),
        np.ones(n, np.uint32),
        np.full(n, 0.5),
        np.zeros(n),
        0.1,
        "weighted",
        0.2,
        "robot-1",
        0,
    )
    assert (
        http.post(
            f"/v1/maps/{big}/observations", content=packb(many.to_wire()), headers=MSGPACK
        ).status_code
        == 200
    )
    cases = [
        (
            lambda: http.post(
                "/v1/maps/nope/observations", content=packb(frame_tree()), headers=MSGPACK
            ),
            404,
            "no map 'nope'",
        ),
        (lambda: http.get("/v1/maps/bad id!"), 422, "map id 'bad id!' is invalid"),
        (lambda: http.post("/v1/maps", json={"id": "bad/id"}), 422, "letters, digits"),
        # A trailing newline is not the id without it (a regex's `$` matches before one).
        (lambda: http.post("/v1/maps", json={"id": f"{map_id}\n"}), 422, "is invalid"),
        # A Unicode digit is a digit to str.isdigit but not to int(): a label name, not an id.
        (
            lambda: http.get(f"/v1/maps/{map_id}/semantic", params={"label": "\u00b2"}),
            404,
            "has no label '\u00b2'",
        ),
        (
            lambda: http.get(f"/v1/maps/{map_id}/objects", params={"label": "\u00b2"}),
            404,
            "has no label '\u00b2'",
        ),
        (
            lambda: http.post("/v1/maps", json={"id": "neg", "voxel_size_m": -0.05}),
            422,
            "voxel_size_m",
        ),
        (lambda: http.post("/v1/maps", json={"id": map_id}), 409, "exists already"),
        (
            lambda: http.get(f"/v1/maps/{map_id}/voxels", params={"box": "1,1,1,0,0,0"}),
            422,
            "exceeds its maximum",
        ),
        (
            lambda: http.get(f"/v1/maps/{map_id}/voxels", params={"box": "1,2"}),
            422,
            "box must be 6 finite numbers",
        ),
        (
            lambda: http.get(f"/v1/maps/{map_id}/voxels", params={"fields": "index,colour"}),
            422,
            "fields must be some of",
        ),
        # the server's limit
        (lambda: http.get(f"/v1/maps/{big}/voxels"), 422, "more than the limit of 20000"),
        (
            lambda: http.get(f"/v1/maps/{map_id}/layers", params={"box": "5,5,0,0"}),
            422,
            "must not exceed its maximum",
        ),
        (
            lambda: http.get(f"/v1/maps/{map_id}/layers", params={"box": "0,0,10000,10000"}),
            422,
            "ask for a smaller box",
        ),
        (
            lambda: http.get(f"/v1/maps/{map_id}/semantic", params={"label": "fridge"}),
            404,
            "has no label 'fridge'",
        ),
        (
            lambda: http.get(f"/v1/maps/{map_id}/voxel", params={"x": 50, "y": 50, "z": 50}),
            404,
            "never observed",
        ),
        (
            lambda: http.post(f"/v1/maps/{map_id}/los", json={"targets": [[0, 0]]}),
            422,
            "needs origins",
        ),
        (
            lambda: http.post(f"/v1/maps/{map_id}/los", json={"targets": [[0, 0, 0, 0]]}),
            422,
            "body field 'targets.0'",
        ),
        (
            lambda: http.post(f"/v1/maps/{map_id}/los", content=b"\xc1", headers=MSGPACK),
            400,
            "not a valid msgpack",
        ),
        (
            lambda: http.post(
                f"/v1/maps/{map_id}/los", json={"form": "viewshed", "targets": [[0, 0]]}
            ),
            422,
            "range_m",
        ),
        # A small body asking for a long walk: refused by its cost before the walk (issue 15).
        (
            lambda: http.post(
                f"/v1/maps/{map_id}/los",
                json={
                    "form": "viewshed",
                    "targets": [[0.05 * k, 0.5] for k in range(20)],
                    "range_m": 204.7,
                    "box": [0, 0, 1, 1],
                },
            ),
            422,
            "ask for a smaller range_m",
        ),
        (
            lambda: http.post(
                f"/v1/maps/{map_id}/agents/robot-1/pose", json={"T_W_S": [[1, 0], [0, 1]]}
            ),
            422,
            "T_W_S",
        ),
        (
            lambda: http.get(f"/v1/maps/{map_id}/objects", params={"radius_m": 1}),
            422,
            "needs a point",
        ),
    ]
    maps_before = sorted(m["id"] for m in http.get("/v1/maps").json()["maps"])
    for request, status, message in cases:
        response = request()
        assert response.status_code == status, (response.request.url, response.text)
        assert message in response.json()["detail"], (
            response.request.url,
            response.json()["detail"],
        )
        assert state(http, map_id) == before  # nothing changed, and the next request is answered
    # no "neg", no "bad/id"
    assert sorted(m["id"] for m in http.get("/v1/maps").json()["maps"]) == maps_before
    assert post_frame(http, map_id, store_child.stream_frame(1)).json()["seq"] == before[0] + 1


@pytest.mark.parametrize("declared", [True, False], ids=["with-content-length", "chunked"])
def test_a_body_over_the_limit_gets_413(tmp_path, declared):
    server = ServerProcess(tmp_path / "tcsm.db", "--max-body-bytes", "65536")
    try:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            map_id = new_map(http)
            body = packb(frame_tree()) + bytes(70000)
            content = body if declared else (body[i : i + 8192] for i in range(0, len(body), 8192))
            response = http.post(
                f"/v1/maps/{map_id}/observations", content=content, headers=MSGPACK
            )
            assert response.status_code == 413 and "65536 bytes" in response.json()["detail"]
            assert state(http, map_id) == (0, 0)
            assert post_frame(http, map_id, store_child.stream_frame(0)).status_code == 200
    finally:
        server.stop()


# ---------------------------------------------------------------------- start, stop, settings
def wal_bytes(db: Path) -> int:
    wal = db.with_name(db.name + "-wal")
    return wal.stat().st_size if wal.exists() else 0


def test_sigterm_checkpoints_every_map(tmp_path):
    server = ServerProcess(tmp_path / "tcsm.db", "--checkpoint-every-s", "3600")
    with httpx.Client(base_url=server.url, timeout=30) as http:
        maps = [new_map(http), new_map(http)]
        for map_id in maps:
            for i in range(4):
                post_frame(http, map_id, store_child.stream_frame(i))
        http.post(f"/v1/maps/{maps[0]}/agents/robot-1/pose", json={"T_W_S": np.eye(4).tolist()})
        for map_id in maps:  # reads open a connection in each server thread that serves one
            assert http.get(f"/v1/maps/{map_id}/objects").status_code == 200
        assert (tmp_path / "tcsm.db-wal").stat().st_size > 100_000
    assert server.stop(signal.SIGTERM) == CLEAN_EXIT[signal.SIGTERM]
    # folded into the database and truncated on the way out
    assert wal_bytes(tmp_path / "tcsm.db") == 0
    with sqlite3.connect(tmp_path / "tcsm.db") as connection:
        rows = connection.execute("SELECT id, seq, checkpoint_seq FROM maps ORDER BY id").fetchall()
        assert rows == [(m, 4, 4) for m in sorted(maps)]
        assert connection.execute(
            "SELECT count(*) FROM observations WHERE payload IS NOT NULL"
        ).fetchone() == (0,)
        assert connection.execute(
            "SELECT pose FROM agents WHERE map_id = ?", (maps[0],)
        ).fetchone()[0]


def test_sigint_stops_cleanly_and_a_restart_serves_the_same_map(tmp_path):
    server = ServerProcess(tmp_path / "tcsm.db")
    with httpx.Client(base_url=server.url, timeout=30) as http:
        map_id = new_map(http)
        for i in range(3):
            post_frame(http, map_id, store_child.stream_frame(i))
        before = sorted_voxels(http, map_id)
    assert server.stop(signal.SIGINT) == CLEAN_EXIT[signal.SIGINT]
    assert wal_bytes(tmp_path / "tcsm.db") == 0
    started = server.output()  # where everything is, at start
    assert (
        f"tcsm serve: {tmp_path / 'tcsm.db'} on {server.url}\n  dashboard: {server.url}/\n"
        in started
    )
    assert (
        f"API docs:  {server.url}/docs and {server.url}/redoc" in started
        and "zenoh:     off (--no-zenoh)" in started
    )
    again = ServerProcess(tmp_path / "tcsm.db")
    try:
        with httpx.Client(base_url=again.url, timeout=30) as http:
            after = sorted_voxels(http, map_id)
            assert after.keys() == before.keys()
            for name, value in before.items():
                assert np.array_equal(after[name], value), name
            assert http.get(f"/v1/maps/{map_id}/labels").json()["labels"]["1"] == "chair"
    finally:
        again.stop()


def test_refuses_a_non_loopback_address_without_tokens(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "serve",
            "--host",
            "0.0.0.0",
            "--db",
            str(tmp_path / "x.db"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "not a loopback address" in result.stderr and "--tokens-file" in result.stderr
    assert not (tmp_path / "x.db").exists()


def test_settings_come_from_flags_then_environment_then_toml(tmp_path, monkeypatch):
    from tcsm.server.settings import ServerSettings, load_settings

    defaults = load_settings()
    assert (defaults.host, defaults.port, str(defaults.db)) == ("127.0.0.1", 8000, "tcsm.db")
    config = tmp_path / "tcsm.toml"
    config.write_text('port = 9001\nmax_body_bytes = 4096\ndb = "from-toml.db"\n')
    monkeypatch.setenv("TCSM_MAX_BODY_BYTES", "8192")
    settings = load_settings(config, db="from-flag.db")
    assert (
        settings.port == 9001
        and settings.max_body_bytes == 8192
        and str(settings.db) == "from-flag.db"
    )
    config.write_text("prot = 1\n")
    with pytest.raises(ValueError, match="prot"):
        load_settings(config)
    assert set(ServerSettings.model_fields) >= {
        "host",
        "port",
        "db",
        "tokens_file",
        "max_body_bytes",
    }


def test_serve_with_no_arguments_uses_port_8000_and_tcsm_db_here(tmp_path):
    with httpx.Client(timeout=1.0) as probe:
        try:
            probe.get("http://127.0.0.1:8000/")
            pytest.skip("something else serves 127.0.0.1:8000 on this machine")
        except httpx.TransportError:
            pass
    process = subprocess.Popen(
        [sys.executable, "-m", "tcsm.schemas.cli", "serve"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:

        def answers() -> bool:
            assert process.poll() is None, process.stderr.read()
            try:
                return httpx.get("http://127.0.0.1:8000/healthz", timeout=1.0).status_code == 200
            except httpx.TransportError:
                return False

        wait_until(answers, STARTUP_TIMEOUT_S, "tcsm serve answering on port 8000")
        assert (tmp_path / "tcsm.db").exists()
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == CLEAN_EXIT[signal.SIGTERM]


def test_msgpack_answers_equal_json_answers(http):
    map_id = new_map(http)
    post_frame(http, map_id, store_child.stream_frame(0))
    for path, params in [
        (f"/v1/maps/{map_id}", {}),
        (f"/v1/maps/{map_id}/semantic", {"label": "chair"}),
        (f"/v1/maps/{map_id}/layers", {"box": "-2,-2,2,2"}),
        (f"/v1/maps/{map_id}/labels", {}),
    ]:
        packed = http.get(path, params=params, headers={"accept": "application/msgpack"})
        assert packed.headers["content-type"] == "application/msgpack"
        as_msgpack = unpackb(packed.content)
        as_json = loads_json(http.get(path, params=params).content)
        assert msgpack.packb(_plain(as_msgpack)) == msgpack.packb(_plain(as_json)), path


def _plain(tree):
    if isinstance(tree, dict):
        return {k: _plain(v) for k, v in tree.items()}
    if isinstance(tree, np.ndarray):
        return [tree.dtype.str, list(tree.shape), tree.tobytes()]
    return tree


# ---------------------------------------------------------------------- one server per database
def serve_once(db, *flags, timeout_s=STARTUP_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "serve",
            "--no-zenoh",
            "--db",
            str(db),
            "--port",
            "0",
            *flags,
        ],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def test_a_second_server_on_the_same_database_exits_naming_the_first_which_keeps_serving(tmp_path):
    db = tmp_path / "tcsm.db"
    first = ServerProcess(db, "--checkpoint-every-s", "3600")
    try:
        with httpx.Client(base_url=first.url, timeout=30) as http:
            map_id = new_map(http)
            for i in range(3):
                post_frame(http, map_id, store_child.stream_frame(i))
            before = sorted_voxels(http, map_id)
            second = serve_once(db)
            assert second.returncode == 1, second.stderr
            lines = second.stderr.strip().splitlines()
            assert lines == [
                f"tcsm serve: {db} is in use by pid {first.process.pid} on host "
                f"{socket.gethostname()} since {lines[0].split(' since ')[1].split(';')[0]}; stop "
                "that server first (one server per database file, whatever its name)"
            ]
            # The first still serves, and what it acknowledged is there and stays there.
            for i in range(3, 6):
                assert post_frame(http, map_id, store_child.stream_frame(i)).json()["seq"] == i + 1
            assert state(http, map_id)[0] == 6
            assert http.post(f"/v1/maps/{map_id}/checkpoint").status_code == 200
        assert first.stop() == CLEAN_EXIT[signal.SIGTERM]
    finally:
        first.stop()
    again = ServerProcess(db)
    try:
        with httpx.Client(base_url=again.url, timeout=30) as http:
            assert state(http, map_id)[0] == 6
            assert sorted_voxels(http, map_id).keys() == before.keys()
    finally:
        again.stop()


def test_a_killed_servers_claim_is_taken_over_by_the_next_start(tmp_path):
    db = tmp_path / "tcsm.db"
    killed = ServerProcess(db, "--checkpoint-every-s", "3600")
    with httpx.Client(base_url=killed.url, timeout=30) as http:
        map_id = new_map(http)
        for i in range(4):
            post_frame(http, map_id, store_child.stream_frame(i))
    killed.stop(signal.SIGKILL)
    successor = ServerProcess(db)
    try:
        with httpx.Client(base_url=successor.url, timeout=30) as http:
            assert state(http, map_id)[0] == 4
    finally:
        successor.stop()
    said = successor.output()
    assert f"took over the stale claim of pid {killed.process.pid} " in said, said


def test_an_empty_database_file_is_refused_in_one_line(tmp_path):
    (tmp_path / "tcsm.db").touch()
    result = serve_once(tmp_path / "tcsm.db")
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [
        f"tcsm serve: {tmp_path / 'tcsm.db'} is an empty file, not a tcsm database (perhaps it was "
        "truncated); restore it from a backup, or delete it to start with no maps"
    ]
    assert (tmp_path / "tcsm.db").stat().st_size == 0


# ---------------------------------------------------------------------- connections and Host
def read_until_closed(sock: socket.socket, limit_s: float = 60.0) -> bytes:
    """Everything the server sends until it closes the connection (TimeoutError if it does not
    within limit_s, a liveness bound only)."""
    sock.settimeout(limit_s)
    received = b""
    while chunk := sock.recv(65536):
        received += chunk
    return received


def test_idle_and_slow_connections_are_closed_and_the_server_still_answers(tmp_path):
    server = ServerProcess(
        tmp_path / "tcsm.db",
        "--request-header-timeout-s",
        "5",
        "--keep-alive-timeout-s",
        "1",
        "--max-connections",
        "8",
    )
    try:
        port = server.port
        silent = [socket.create_connection(("127.0.0.1", port)) for _ in range(5)]
        slow = [socket.create_connection(("127.0.0.1", port)) for _ in range(3)]
        for sock in slow:  # headers begun, never finished
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
        # Eight open: the ninth is told why it is refused, and closed.
        with socket.create_connection(("127.0.0.1", port)) as extra:
            refused = read_until_closed(extra)
        assert refused.startswith(b"HTTP/1.1 503 ") and b"(setting max_connections)" in refused
        for sock in silent + slow:
            assert read_until_closed(sock) == b""  # closed, having answered nothing
            sock.close()
        # A keep-alive connection idle after its response is closed too, once it has its answer.
        with socket.create_connection(("127.0.0.1", port)) as kept:
            kept.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            answered = read_until_closed(kept)
        assert answered.startswith(b"HTTP/1.1 200 ") and answered.endswith(b"}")
        # Requests in a row on one connection are not cut, and the server answers as before.
        with httpx.Client(base_url=server.url, timeout=30) as http:
            map_id = new_map(http)
            for i in range(5):
                assert post_frame(http, map_id, store_child.stream_frame(i)).status_code == 200
            assert state(http, map_id)[0] == 5
    finally:
        server.stop()


def test_only_the_hosts_of_the_bind_address_are_answered(running_server):
    port = running_server.port
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}", "LOCALHOST"):
        assert (
            httpx.get(f"{running_server.url}/healthz", headers={"host": host}).status_code == 200
        ), host
    for host in (
        f"attacker.example:{port}",
        "127.0.0.1.attacker.example",
        "localhost.:80",
        "[::2]",
    ):
        rebound = httpx.get(f"{running_server.url}/v1/maps", headers={"host": host})
        assert rebound.status_code == 400, host
        assert rebound.json()["detail"] == (
            f"this server does not answer to Host {host!r}; it answers to 127.0.0.1, "
            f"::1, localhost (setting allowed_hosts)"
        )
    # The dashboard's page and its API calls come with the address it was opened at.
    assert httpx.get(f"{running_server.url}/").status_code in (200, 307)


def test_allowed_hosts_replace_the_default(tmp_path):
    server = ServerProcess(
        tmp_path / "tcsm.db", "--allowed-hosts", "127.0.0.1", "--allowed-hosts", "tcsm.lan"
    )
    try:
        assert (
            httpx.get(f"{server.url}/healthz", headers={"host": "tcsm.lan:8000"}).status_code == 200
        )
        refused = httpx.get(f"{server.url}/healthz", headers={"host": "localhost"})
        assert (
            refused.status_code == 400
            and "it answers to 127.0.0.1, tcsm.lan" in refused.json()["detail"]
        )
    finally:
        server.stop()

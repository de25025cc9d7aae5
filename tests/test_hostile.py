"""Hostile requests against a real `tcsm serve` (REST and the zenoh bus, loopback): each attack of
the hostile-client review (issue 15) is refused with a 4xx naming its limit, the server's memory
stays near where it was, and an ingest sent meanwhile is answered as usual."""

from __future__ import annotations

import json
import threading

import httpx
import numpy as np
import pytest
import store_child
import zenoh
from server_process import ServerProcess, free_port, wait_until

from tcsm.client.local import process_memory_mb
from tcsm.schemas import keys
from tcsm.schemas.codec import packb
from tcsm.schemas.voxels import VoxelObservation
from tcsm.schemas.zenoh_config import zenoh_config

NAMES = ["wall", "chair", "sofa", "tv_monitor", "bed", "plant", "table"]
MSGPACK = {"content-type": "application/msgpack"}
MAX_QUERY_VOXELS = 20_000
# Generous: a liveness bound on a shared machine, not a timing claim. Before the limits, the
# 16 MiB body took 12-94 s and 1.4 GB.
TIMEOUT_S = 60.0
# What an attack may add to the server's peak resident memory (the 16 MiB body added 1.2 GB).
ALLOWED_GROWTH_MB = 300


def empty_lists(n_bytes: int) -> bytes:
    """A msgpack array32 of empty lists, n_bytes long: one byte on the wire, 56 in memory each."""
    n = n_bytes - 5
    return b"\xdd" + n.to_bytes(4, "big") + b"\x90" * n


class Target:
    """The server under attack, a map on it with 27000 voxels, and clients of both transports."""

    def __init__(self, tmp_path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.server = ServerProcess(
            tmp_path / "tcsm.db",
            "--zenoh-listen",
            self.endpoint,
            "--max-query-voxels",
            str(MAX_QUERY_VOXELS),
        )
        self.pid = self.server.process.pid
        self.http = httpx.Client(base_url=self.server.url, timeout=TIMEOUT_S)
        self.session = zenoh.open(zenoh_config("client", connect=[self.endpoint]))
        self.map_id = "home"
        # free space off: the agent's frames look through the cube, and it must stay past
        # max_query_voxels
        assert (
            self.http.post(
                "/v1/maps", json={"id": self.map_id, "voxel_size_m": 0.05, "free_space": "off"}
            ).status_code
            == 201
        )
        assert (
            self.http.post(f"/v1/maps/{self.map_id}/labels", json={"names": NAMES}).status_code
            == 200
        )
        index = (
            np.stack(np.meshgrid(*[np.arange(30)] * 3, indexing="ij"), -1)
            .reshape(-1, 3)
            .astype(np.int32)
        )
        n = len(index)
        cube = VoxelObservation(
            index,
            np.full(n, 1, np.uint16),
            np.ones(n, np.uint32),
            np.full(n, 0.5),
            np.zeros(n),
            0.05,
            "weighted",
            0.2,
            "builder",
            0,
        )
        self.post(f"/v1/maps/{self.map_id}/observations", packb(cube.to_wire()))
        self.frames = 0

    def post(
        self, path: str, body: bytes, content_type: str = "application/msgpack"
    ) -> httpx.Response:
        return self.http.post(path, content=body, headers={"content-type": content_type})

    def ingest(self) -> httpx.Response:
        frame = store_child.stream_frame(self.frames)
        self.frames += 1
        return self.post(f"/v1/maps/{self.map_id}/observations", packb(frame.to_wire()))

    def zenoh_get(self, key: str, payload: bytes, **params) -> tuple[int, str]:
        """A query's error reply as (status, detail), or (200, "") for an answer."""
        replies = list(
            self.session.get(
                zenoh.Selector(key, params) if params else key, payload=payload, timeout=TIMEOUT_S
            )
        )
        assert len(replies) == 1, f"{key}: {len(replies)} replies within {TIMEOUT_S} s"
        if replies[0].err is None:
            return 200, ""
        error = json.loads(replies[0].err.payload.to_bytes())
        return error["status"], error["detail"]

    def close(self) -> None:
        self.session.close()
        self.http.close()
        self.server.stop()


@pytest.fixture(scope="module")
def target(tmp_path_factory):
    target = Target(tmp_path_factory.mktemp("hostile"))
    yield target
    target.close()


def rest(response: httpx.Response) -> tuple[int, str]:
    return response.status_code, response.json()["detail"]


def attacks(t: Target) -> dict:
    """name -> (the attack: () -> (status, detail), the status and the words it must get back)."""
    m = t.map_id
    # 1000 points across 100 m
    line = np.column_stack([np.linspace(0.0, 100.0, 1000), np.full(1000, 0.5)])
    one = VoxelObservation(
        np.zeros((1, 3), np.int32),
        np.full(1, 1, np.uint16),
        np.ones(1, np.uint32),
        np.full(1, 0.5),
        np.zeros(1),
        0.05,
        "weighted",
        0.2,
        "intruder",
        0,
    ).to_wire()
    past_sqlite = packb(one | {"agent_seq": 2**63})  # SQLite's integers are signed 64-bit
    return {
        "agent_seq 2^63 over REST (a 500 once, its transaction left open: every writer got 503)": (
            lambda: rest(t.post(f"/v1/maps/{m}/observations", past_sqlite)),
            422,
            "agent_seq must be an integer in",
        ),
        "agent_seq 2^63 over zenoh": (
            lambda: t.zenoh_get(keys.ingest(m), past_sqlite),
            422,
            "agent_seq must be an integer in",
        ),
        "16 MiB of empty lists over REST": (
            lambda: rest(t.post(f"/v1/maps/{m}/observations", empty_lists(16 * 2**20))),
            413,
            "max_body_elements",
        ),
        "16 MiB of empty lists in JSON, to a route FastAPI parses": (
            lambda: rest(
                t.post("/v1/maps", b"[" + b"[]," * (2**24 // 3) + b"[]]", "application/json")
            ),
            413,
            "max_body_elements",
        ),
        "16 MiB of empty lists over zenoh": (
            lambda: t.zenoh_get(keys.ingest(m), empty_lists(16 * 2**20)),
            413,
            "max_body_elements",
        ),
        "a 40 MiB zenoh payload": (
            lambda: t.zenoh_get(keys.ingest(m), empty_lists(40 * 2**20)),
            413,
            "max_body_bytes",
        ),
        "a 40 MiB zenoh query payload": (
            lambda: t.zenoh_get(keys.query(m, "los"), empty_lists(40 * 2**20)),
            413,
            "max_body_bytes",
        ),
        "a viewshed of range_m 204.7 over a 1 m box": (
            lambda: rest(
                t.http.post(
                    f"/v1/maps/{m}/los",
                    json={
                        "form": "viewshed",
                        "targets": [[0.05 * k, 0.5] for k in range(20)],
                        "range_m": 204.7,
                        "box": [0, 0, 1, 1],
                    },
                )
            ),
            422,
            "ask for a smaller range_m",
        ),
        "1000 x 1000 pairwise line of sight across 100 m": (
            lambda: rest(t.post(f"/v1/maps/{m}/los", packb({"origins": line, "targets": line}))),
            422,
            "ask for fewer pairs",
        ),
        "the same over zenoh": (
            lambda: t.zenoh_get(keys.query(m, "los"), packb({"origins": line, "targets": line})),
            422,
            "ask for fewer pairs",
        ),
        "layers of a 10 km box": (
            lambda: rest(t.http.get(f"/v1/maps/{m}/layers", params={"box": "0,0,10000,10000"})),
            422,
            "ask for a smaller box",
        ),
        "layers of a 4M-cell box with 100 classes": (
            lambda: rest(
                t.http.get(
                    f"/v1/maps/{m}/layers",
                    params={
                        "box": "0,0,99.9,99.9",
                        "classes": ",".join(str(c) for c in range(100)),
                    },
                )
            ),
            422,
            "ask for fewer classes",
        ),
        "voxels past max_query_voxels": (
            lambda: rest(t.http.get(f"/v1/maps/{m}/voxels")),
            422,
            "setting max_query_voxels",
        ),
        "voxels past max_query_voxels over zenoh": (
            lambda: t.zenoh_get(keys.query(m, "voxels"), b""),
            422,
            "setting max_query_voxels",
        ),
        "a semantic query past max_query_voxels": (
            lambda: rest(t.http.get(f"/v1/maps/{m}/semantic", params={"label": "chair"})),
            422,
            "setting max_query_voxels",
        ),
    }


def test_every_attack_is_refused_with_its_limit_while_the_server_stays_small_and_keeps_ingesting(
    target,
):
    t = target
    # Every path the attacks take, once with a small legitimate request, so that what the baseline
    # leaves out is the attacks' cost and not numba's or the first query's.
    assert t.ingest().status_code == 200
    assert (
        t.http.post(
            f"/v1/maps/{t.map_id}/los",
            json={"form": "viewshed", "targets": [[0.5, 0.5]], "range_m": 1.0, "box": [0, 0, 1, 1]},
        ).status_code
        == 200
    )
    assert (
        t.post(
            f"/v1/maps/{t.map_id}/los",
            packb({"origins": np.zeros((2, 2)), "targets": np.ones((2, 2))}),
        ).status_code
        == 200
    )
    assert (
        t.http.get(
            f"/v1/maps/{t.map_id}/layers", params={"box": "0,0,1,1", "classes": "chair"}
        ).status_code
        == 200
    )
    assert (
        t.http.get(f"/v1/maps/{t.map_id}/voxels", params={"box": "0,0,0,0.2,0.2,0.2"}).status_code
        == 200
    )
    assert t.zenoh_get(keys.query(t.map_id, "stats"), b"")[0] == 200
    baseline = process_memory_mb(t.pid)
    seq = t.http.get(f"/v1/maps/{t.map_id}").json()["seq"]
    for name, (attack, status, words) in attacks(t).items():
        answer: dict = {}
        attacker = threading.Thread(target=lambda a=attack, out=answer: out.update(reply=a()))
        attacker.start()
        ingested = t.ingest()  # meanwhile, an agent goes on mapping
        attacker.join(TIMEOUT_S)
        assert not attacker.is_alive(), f"{name}: no answer within {TIMEOUT_S} s"
        got_status, detail = answer["reply"]
        assert got_status == status and words in detail, (name, got_status, detail)
        assert ingested.status_code == 200 and ingested.json()["seq"] == seq + 1, (
            name,
            ingested.text,
        )
        seq += 1
        memory = process_memory_mb(t.pid)
        assert memory["VmHWM"] < baseline["VmHWM"] + ALLOWED_GROWTH_MB, (name, baseline, memory)
    assert t.http.get("/healthz").status_code == 200


def test_oversized_best_effort_puts_are_dropped_and_counted_and_the_bus_goes_on(target):
    t = target
    before = process_memory_mb(t.pid)

    def rejected_too_large() -> float:
        for line in t.http.get("/metrics").text.splitlines():
            if line.startswith("tcsm_bus_rejected_total") and 'reason="too_large"' in line:
                return float(line.split()[-1])
        return 0.0

    counted = rejected_too_large()
    # the default drops a put it cannot send at once
    block = {"congestion_control": zenoh.CongestionControl.BLOCK}
    # over max_body_bytes
    t.session.put(keys.observations(t.map_id, "robot-1"), empty_lists(40 * 2**20), **block)
    # over max_body_elements
    t.session.put(keys.observations(t.map_id, "robot-1"), empty_lists(16 * 2**20), **block)
    wait_until(
        lambda: rejected_too_large() >= counted + 2, TIMEOUT_S, "both puts counted as too large"
    )
    seq = t.http.get(f"/v1/maps/{t.map_id}").json()["seq"]
    frame = store_child.stream_frame(10_000)
    t.session.put(keys.observations(t.map_id, frame.agent_id), packb(frame.to_wire()), **block)
    wait_until(
        lambda: t.http.get(f"/v1/maps/{t.map_id}").json()["seq"] == seq + 1,
        TIMEOUT_S,
        "the next put ingested",
    )
    assert process_memory_mb(t.pid)["VmHWM"] < before["VmHWM"] + ALLOWED_GROWTH_MB

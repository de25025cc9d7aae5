"""Admission by cost (issue 31): a bound on the heavy query work in flight, for all readers
together, over REST and zenoh at once; with real threads and a real `tcsm serve`."""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import zenoh
from server_process import ServerProcess, free_port

from tcsm.client import MapClient
from tcsm.client.transports import _retry_after_s
from tcsm.schemas import keys
from tcsm.schemas.voxels import VoxelObservation
from tcsm.schemas.zenoh_config import zenoh_config
from tcsm.server.admission import Admission, Busy


def hold(
    admission: Admission, cost: int, entered: threading.Event, leave: threading.Event, errors: list
):
    def run() -> None:
        try:
            with admission.admit(cost):
                entered.set()
                leave.wait(30)
        except Busy as error:
            errors.append(error)
            entered.set()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_queries_share_the_budget_wait_for_room_and_are_refused_after_the_wait():
    admission = Admission(budget_voxels=10, wait_s=5.0)
    errors: list = []
    first_in, first_out = threading.Event(), threading.Event()
    first = hold(admission, 6, first_in, first_out, errors)
    assert first_in.wait(10)
    second_in, second_out = threading.Event(), threading.Event()
    second = hold(admission, 4, second_in, second_out, errors)  # 6 + 4 fits
    assert second_in.wait(10) and admission.in_flight_voxels == 10
    third_in, third_out = threading.Event(), threading.Event()
    third = hold(admission, 3, third_in, third_out, errors)  # does not fit: waits
    assert not third_in.wait(0.3) and admission.in_flight == 2
    first_out.set()  # room for it
    assert third_in.wait(10) and errors == [] and admission.in_flight_voxels == 7
    for event in (second_out, third_out):
        event.set()
    for thread in (first, second, third):
        thread.join(10)
    assert admission.in_flight == 0 and admission.in_flight_voxels == 0 and admission.admitted == 3


def test_a_query_costing_more_than_the_budget_runs_alone_and_one_without_room_is_refused():
    admission = Admission(budget_voxels=10, wait_s=0.2)
    errors: list = []
    big_in, big_out = threading.Event(), threading.Event()
    big = hold(admission, 1000, big_in, big_out, errors)
    assert big_in.wait(10) and errors == []  # alone, it is let in
    small_in, small_out = threading.Event(), threading.Event()
    small = hold(admission, 1, small_in, small_out, errors)
    assert small_in.wait(10) and len(errors) == 1  # refused after the wait
    assert errors[0].retry_after_s == 1 and errors[0].message == (
        "the server is answering 1 heavy queries over 1000 voxels, its limit for queries in flight "
        "(setting max_voxels_in_flight = 10); retry in 1 s"
    )
    big_out.set()
    small_out.set()
    for thread in (big, small):
        thread.join(10)
    assert admission.refused == 1 and admission.in_flight == 0


def big_map(client: MapClient, map_id: str, n: int = 400_000) -> None:
    client.create_map(map_id, voxel_size_m=0.05)
    client.register_labels(map_id, ["floor", "chair"])
    side = int(np.ceil(np.sqrt(n / 4)))
    i, j, k = np.meshgrid(np.arange(side), np.arange(side), np.arange(4), indexing="ij")
    index = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)[:n].astype(np.int32)
    for part, rows in enumerate(np.array_split(np.arange(len(index)), 4)):
        m = len(rows)
        client.post_observation(
            map_id,
            VoxelObservation(
                index[rows],
                (index[rows, 2] > 0).astype(np.uint16),
                np.ones(m, np.uint32),
                np.full(m, 0.8),
                np.zeros(m),
                0.05,
                "weighted",
                0.2,
                "robot-1",
                part,
                time.time(),
            ),
        )


def test_heavy_queries_beyond_the_budget_get_503_with_retry_after_over_rest_and_zenoh_at_once(
    tmp_path,
):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # A budget of one voxel and no wait: one heavy query at a time, the others refused at once
    # (with a wait, how many get in depends on how fast this machine answers each).
    server = ServerProcess(
        tmp_path / "tcsm.db",
        "--zenoh-listen",
        endpoint,
        "--max-voxels-in-flight",
        "1",
        "--admission-wait-s",
        "0",
    )
    try:
        with (
            MapClient.http(server.url) as http,
            zenoh.open(zenoh_config("client", connect=[endpoint])) as session,
        ):
            big_map(http, "big")
            statuses, replies = [], []
            lock = threading.Lock()

            def rest_topdown() -> None:
                response = httpx.get(
                    f"{server.url}/v1/maps/big/topdown",
                    headers={"accept": "application/msgpack"},
                    timeout=120,
                )
                with lock:
                    statuses.append(
                        (
                            response.status_code,
                            response.headers.get("retry-after"),
                            response.json()["detail"] if response.status_code != 200 else None,
                        )
                    )

            threads = [threading.Thread(target=rest_topdown) for _ in range(16)]
            pending = [session.get(keys.query("big", "snapshot"), timeout=120) for _ in range(16)]
            for thread in threads:
                thread.start()
            for handler in pending:
                replies.extend(handler)
            for thread in threads:
                thread.join(120)
            assert len(statuses) == 16 and len(replies) == 16
            refused_rest = [s for s in statuses if s[0] == 503]
            refused_bus = [
                json.loads(r.err.payload.to_bytes()) for r in replies if r.err is not None
            ]
            assert {s[0] for s in statuses} <= {200, 503} and len(refused_rest) + len(
                refused_bus
            ) > 0
            assert all(
                s[1] == "1" and "setting max_voxels_in_flight = 1" in s[2] for s in refused_rest
            )
            assert all(
                e["status"] == 503 and "setting max_voxels_in_flight = 1" in e["detail"]
                for e in refused_bus
            )
            print(
                f"refused: {len(refused_rest)} of 16 over REST, {len(refused_bus)} of 16 over zenoh"
            )
            # one at a time, every one of them in turn
            assert len(refused_rest) + len(refused_bus) < 32
            # and with the burst over, the next is answered: the budget was given back
            assert http.transport.client.get("/v1/maps/big/topdown").status_code == 200
    finally:
        server.stop()


def test_the_http_client_waits_what_retry_after_says_within_reason():
    for header, wait_s in [
        ({"retry-after": "1"}, 1.0),
        ({"retry-after": "600"}, 10.0),
        ({}, 0.0),
        ({"retry-after": "Wed, 21 Oct 2026 07:28:00 GMT"}, 0.0),
        ({"retry-after": "-3"}, 0.0),
    ]:
        assert _retry_after_s(httpx.Response(503, headers=header)) == wait_s

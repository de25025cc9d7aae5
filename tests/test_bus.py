"""The zenoh bus and the client: real server processes, agents in other processes, loopback only."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import store_child
import zenoh
from server_process import ServerProcess, free_port, wait_until

from tcsm.client import MapClient, MapReplica, NoReplyError, NoServerError, TcsmError
from tcsm.schemas import keys
from tcsm.schemas.codec import dumps_json, packb, unpackb
from tcsm.schemas.voxels import VoxelObservation
from tcsm.schemas.zenoh_config import zenoh_config

NAMES = ["wall", "chair", "sofa", "tv_monitor", "bed", "plant", "table"]
HERE = Path(__file__).parent


class BusServer:
    def __init__(self, db: Path, *flags: str) -> None:
        self.zenoh_port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        self.process = ServerProcess(db, "--zenoh-listen", self.endpoint, *flags)
        self.url = self.process.url

    def stop(self) -> int:
        return self.process.stop()


@pytest.fixture(scope="module")
def bus_server(tmp_path_factory):
    server = BusServer(tmp_path_factory.mktemp("bus") / "tcsm.db", "--max-query-voxels", "1000000")
    yield server
    server.stop()


@pytest.fixture(scope="module")
def clients(bus_server):
    with (
        MapClient.http(bus_server.url) as http,
        MapClient.zenoh(connect=[bus_server.endpoint]) as bus,
    ):
        yield http, bus


def make_map(client: MapClient, map_id: str) -> None:
    client.create_map(map_id, voxel_size_m=0.1)
    client.register_labels(map_id, NAMES)


def run_agent(endpoint: str, map_id: str, first: int, count: int, *flags: str) -> list[int]:
    result = subprocess.run(
        [
            sys.executable,
            str(HERE / "zenoh_agent.py"),
            endpoint,
            map_id,
            str(first),
            str(count),
            *flags,
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])["seqs"]


def same_arrays(a: dict, b: dict, names) -> None:
    for name in names:
        assert np.array_equal(np.asarray(a[name]), np.asarray(b[name])), name


def test_zenoh_and_rest_ingest_give_identical_maps_and_every_query_the_same_answer(
    clients, bus_server
):
    http, bus = clients
    make_map(http, "by-rest")
    make_map(bus, "by-zenoh")
    for i in range(15):
        assert http.post_frame("by-rest", store_child.stream_frame(i)).seq == i + 1
    # another process
    assert run_agent(bus_server.endpoint, "by-zenoh", 0, 15) == list(range(1, 16))
    every = ("index", "label", "confidence", "hits", "last_seq")
    rest_voxels = http.voxels("by-rest", fields=every)
    same_arrays(rest_voxels, bus.voxels("by-zenoh", fields=every), every)
    # Every query, over both transports, on the same map.
    for client_a, client_b in [(http, bus)]:
        assert client_a.stats("by-rest") == client_b.stats("by-rest")
        assert client_a.labels("by-rest") == client_b.labels("by-rest")
        box = (-1, -1, 0, 1, 1, 1.5)
        same_arrays(
            client_a.voxels("by-rest", box=box, label="chair"),
            client_b.voxels("by-rest", box=box, label="chair"),
            ("index", "label", "confidence"),
        )
        point = rest_voxels["index"][np.flatnonzero(rest_voxels["label"] != 65535)[0]] * 0.1 + 0.05
        assert client_a.voxel("by-rest", point) == client_b.voxel("by-rest", point)
        same_arrays(
            client_a.semantic("by-rest", "sofa"),
            client_b.semantic("by-rest", "sofa"),
            ("points_W", "confidence", "index"),
        )
        assert client_a.objects("by-rest", "chair", near_W=(0, 0, 1)) == client_b.objects(
            "by-rest", "chair", near_W=(0, 0, 1)
        )
        layers = ("navigable", "obstacle", "wall", "frontier", "explored", "floor")
        same_arrays(
            client_a.layers("by-rest", (-3, -3, 3, 3), agent_xy_W=(0, 0), classes=("chair",)),
            client_b.layers("by-rest", (-3, -3, 3, 3), agent_xy_W=(0, 0), classes=("chair",)),
            layers,
        )
        same_arrays(
            client_a.los("by-rest", [[0, 0, 1], [1, 1, 1]], [[2, 2, 1]]),
            client_b.los("by-rest", [[0, 0, 1], [1, 1, 1]], [[2, 2, 1]]),
            ("clear",),
        )
        same_arrays(
            client_a.viewshed("by-rest", [[1, 1, 1]], 1.5),
            client_b.viewshed("by-rest", [[1, 1, 1]], 1.5),
            ("visible",),
        )
        assert (
            client_a.agents("by-rest").agents[0].observations
            == client_b.agents("by-rest").agents[0].observations
        )
    # Floors and walls are structure, not objects, unless asked for (or named): on both transports.
    http.create_map("structure", voxel_size_m=0.1)
    # stream: 1..6
    http.register_labels("structure", ["ceiling", "Floor", "wall", "chair", "sofa", "table", "bed"])
    for i in range(15):
        http.post_frame("structure", store_child.stream_frame(i))
    for client in (http, bus):
        every = {
            (o.label_name, o.voxels) for o in client.objects("structure", structure=True).objects
        }
        furniture = {(o.label_name, o.voxels) for o in client.objects("structure").objects}
        floors_and_walls = {
            (o.label_name, o.voxels)
            for name in ("Floor", "wall")
            for o in client.objects("structure", name).objects
        }
        assert {name for name, _ in floors_and_walls} == {"Floor", "wall"}
        assert furniture and furniture == every - floors_and_walls
        assert client_a.export("by-rest", "ply") == client_b.export("by-rest", "ply")
    assert {"by-rest", "by-zenoh"} <= {m.id for m in bus.list_maps()}


def test_voxel_observations_made_by_the_client_give_the_same_map(clients, bus_server):
    http, bus = clients
    make_map(http, "frames")
    make_map(http, "voxelized")
    for i in range(6):
        http.post_frame("frames", store_child.stream_frame(i))
    run_agent(bus_server.endpoint, "voxelized", 0, 6, "--voxels")
    every = ("index", "label", "confidence", "hits", "last_seq")
    same_arrays(http.voxels("frames", fields=every), http.voxels("voxelized", fields=every), every)


def test_a_retried_ingest_over_zenoh_is_a_duplicate(clients):
    _, bus = clients
    make_map(bus, "retry")
    first = bus.post_frame("retry", store_child.stream_frame(0))
    again = bus.post_frame("retry", store_child.stream_frame(0))
    assert (first.seq, first.duplicate, again.seq, again.duplicate) == (1, False, 1, True)


def test_a_replica_follows_200_observations_through_a_pause(clients, bus_server):
    http, bus = clients
    make_map(http, "followed")
    with MapReplica("followed", connect=[bus_server.endpoint]) as replica:
        assert replica.wait_for(0)
        for i in range(100):
            bus.post_frame("followed", store_child.stream_frame(i))
        assert replica.wait_for(100, 30)
        replica.pause()  # deltas published now are missed
        for i in range(100, 160):
            bus.post_frame("followed", store_child.stream_frame(i))
        replica.resume()
        for i in range(160, 210):
            bus.post_frame("followed", store_child.stream_frame(i))
        assert replica.wait_for(210, 30)
        assert replica.resyncs >= 1 and replica.deltas_applied > 0
        mine, theirs = replica.voxels(), bus.snapshot("followed")
        order = np.lexsort(theirs["index"].T[::-1])
        assert mine["seq"] == theirs["seq"] == 210
        mine_order = np.lexsort(mine["index"].T[::-1])
        assert np.array_equal(mine["index"][mine_order], theirs["index"][order])
        assert np.array_equal(mine["label"][mine_order], theirs["label"][order])
        assert np.array_equal(mine["confidence"][mine_order], theirs["confidence"][order])


def test_no_delta_is_made_for_nobody_and_a_late_subscriber_gets_all_it_missed(clients, bus_server):
    # With no subscriber to a map's deltas the server computes none (a scan of the map under its
    # lock, a signature). A subscriber that comes later gets, without waiting for another
    # observation, one delta from the last one sent: here none was, so from seq 1.
    http, bus = clients
    make_map(http, "unheard")
    for i in range(3):
        bus.post_frame("unheard", store_child.stream_frame(i))
    time.sleep(1.5)  # the publisher has seen the three changes (it looks at least every second)
    deltas = []
    with zenoh.open(zenoh_config("client", connect=[bus_server.endpoint])) as listener:
        listener.declare_subscriber(
            keys.delta("unheard"), lambda sample: deltas.append(unpackb(sample.payload.to_bytes()))
        )
        wait_until(lambda: deltas, 20, "the delta of what came before the subscriber")
    first = deltas[0]
    assert (first["seq_from"], first["seq_to"]) == (1, 3)
    assert first["count"] == http.stats("unheard").voxels


def test_best_effort_puts_are_ingested_and_bad_payloads_never_stop_the_bus(clients, bus_server):
    http, bus = clients
    make_map(http, "puts")
    session = bus.transport.session
    session.put(keys.observations("puts", "robot-1"), b"\xc1 not msgpack")
    session.put(keys.observations("puts", "robot-1"), b'{"kind": "frame"}')
    # wrong agent
    session.put(keys.observations("puts", "robot-2"), packb(store_child.stream_frame(0).to_wire()))
    run_agent(bus_server.endpoint, "puts", 0, 5, "--put")
    wait_until(lambda: http.stats("puts").seq >= 5, 30, "the five puts ingested")
    assert http.stats("puts").seq == 5
    # The acknowledged path answers errors as reply.err with the REST message and status.
    with pytest.raises(TcsmError) as bad:
        bus.transport.call("ingest", "puts", body={"kind": "frame"})
    assert bad.value.status == 422 and "frame" in bad.value.detail
    reply = list(session.get(keys.ingest("puts"), payload=b"\xc1\xc1", timeout=10))
    assert reply[0].err is not None and b"not valid msgpack" in reply[0].err.payload.to_bytes()
    with pytest.raises(TcsmError) as unknown:
        bus.semantic("puts", "fridge")
    rest_message = http.transport.client.get(
        "/v1/maps/puts/semantic", params={"label": "fridge"}
    ).json()["detail"]
    assert unknown.value.status == 404 and unknown.value.detail == rest_message
    assert bus.post_frame("puts", store_child.stream_frame(5)).seq == 6  # still serving
    assert "tcsm_bus_rejected_total" in http.transport.client.get("/metrics").text


def test_bad_query_parameters_are_refused_in_the_same_words_over_both_transports(clients):
    http, bus = clients
    make_map(http, "strict")
    refusals = [
        lambda c: c.objects("strict", min_confidence=2),
        lambda c: c.export("strict", "obj"),
        lambda c: c.layers("strict", (0, 0, 1, 1), step_height_m=-1),
        lambda c: c.transport.call("semantic", "strict", params={"min_confidence": "x"}),
    ]
    for refusal in refusals:
        answers = []
        for client in (http, bus):
            with pytest.raises(TcsmError) as refused:
                refusal(client)
            answers.append((refused.value.status, refused.value.detail))
        assert answers[0] == answers[1] and answers[0][0] == 422, answers
        assert answers[0][1].startswith("query parameter"), answers


def test_liveliness_shows_who_is_up(clients, bus_server):
    http, bus = clients
    make_map(http, "alive")
    token = bus.transport.session.liveliness().declare_token(keys.alive("alive", "robot-7"))
    wait_until(lambda: any(a.online for a in http.agents("alive").agents), 10, "robot-7 online")
    assert [(a.agent_id, a.online) for a in http.agents("alive").agents] == [("robot-7", True)]
    token.undeclare()
    wait_until(lambda: not http.agents("alive").agents[0].online, 10, "robot-7 offline")
    servers = list(bus.transport.session.liveliness().get(keys.SERVERS, timeout=5))
    assert len(servers) == 1


def test_two_servers_own_different_maps_and_one_session_reaches_both(tmp_path):
    home = BusServer(tmp_path / "home.db", "--maps", "home,home-*", "--server-id", "home-server")
    lab = BusServer(
        tmp_path / "lab.db",
        "--maps",
        "lab-*",
        "--zenoh-connect",
        home.endpoint,
        "--server-id",
        "lab-server",
    )
    try:
        # One session, connected to the home server only: the lab server is reached through it.
        with MapClient.zenoh(connect=[home.endpoint]) as client:
            wait_until(
                lambda: (
                    len(list(client.transport.session.liveliness().get(keys.SERVERS, timeout=5)))
                    >= 2
                ),
                20,
                "the lab server joining the network",
            )
            client.create_map("home", voxel_size_m=0.1)
            client.create_map("lab-1", voxel_size_m=0.1)
            with pytest.raises(TcsmError) as refused:
                MapClient.http(home.url).create_map("lab-2")
            assert refused.value.status == 409 and "does not own" in refused.value.detail
            for map_id in ("home", "lab-1"):
                client.register_labels(map_id, NAMES)
                assert client.post_frame(map_id, store_child.stream_frame(0)).seq == 1
            assert MapClient.http(home.url).stats("home").seq == 1
            assert MapClient.http(lab.url).stats("lab-1").seq == 1
            assert [m.id for m in MapClient.http(home.url).list_maps()] == ["home"]
            assert [m.id for m in client.list_maps()] == ["home", "lab-1"]
    finally:
        lab.stop()
        home.stop()


def test_a_map_nobody_owns_fails_fast(tmp_path):
    only = BusServer(tmp_path / "only.db", "--maps", "lab-*")
    try:
        with MapClient.zenoh(connect=[only.endpoint], timeout_s=10) as client:
            started = time.monotonic()
            with pytest.raises(
                NoServerError, match="no tcsm server on this zenoh network owns map 'kitchen'"
            ):
                client.stats("kitchen")
            assert time.monotonic() - started < 5
    finally:
        only.stop()


def test_zenoh_cli_from_pypi_talks_to_the_server(clients, bus_server):
    http, _ = clients
    make_map(http, "cli")
    base = [
        "zenoh",
        "--mode",
        "client",
        "--connect",
        bus_server.endpoint,
        "--cfg",
        "scouting/multicast/enabled:false",
    ]
    rows = 40
    observation = VoxelObservation(
        voxel_index=np.column_stack([np.arange(rows), np.zeros(rows), np.zeros(rows)]).astype(
            np.int32
        ),
        class_id=np.full(rows, 1, np.uint16),
        n=np.ones(rows, np.uint32),
        first_confidence=np.full(rows, 0.9),
        rest_weighted=np.zeros(rows),
        voxel_size_m=0.1,
        rule="weighted",
        gamma=0.2,
        agent_id="cli-agent",
        agent_seq=0,
    )
    put = subprocess.run(
        [
            *base,
            "put",
            "-k",
            keys.observations("cli", "cli-agent"),
            "-v",
            dumps_json(observation.to_wire(binary=False)),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert put.returncode == 0, put.stderr
    wait_until(lambda: http.stats("cli").voxels >= rows, 20, "zenoh-cli's put ingested")
    get = subprocess.run(
        [*base, "get", "-s", keys.query("cli", "stats"), "--decoder", "json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert get.returncode == 0, get.stderr
    assert '"voxels": 40' in get.stdout.replace('"voxels":40', '"voxels": 40'), get.stdout


def test_poses_and_map_deletion_over_zenoh(clients):
    http, bus = clients
    make_map(bus, "doomed")
    T_W_S = np.eye(4)
    T_W_S[:3, 3] = [1.0, 2.0, 0.0]
    bus.pose("doomed", "robot-3", T_W_S, stamp_s=4.0)
    wait_until(lambda: http.agents("doomed").agents, 10, "robot-3's pose recorded")
    (agent,) = http.agents("doomed").agents
    assert agent.agent_id == "robot-3" and agent.T_W_S[1][3] == 2.0 and agent.pose_stamp_s == 4.0
    bus.delete_map("doomed")
    with pytest.raises(TcsmError) as gone:
        http.stats("doomed")
    assert gone.value.status == 404 and "no map 'doomed'" in gone.value.detail


def test_the_http_client_retries_then_says_it_cannot_reach_the_server():
    port = free_port()  # nobody listens there
    with MapClient.http(f"http://127.0.0.1:{port}", retries=2, timeout_s=1) as client:
        started = time.monotonic()
        with pytest.raises(TcsmError) as unreachable:
            client.stats("home")
        assert unreachable.value.status == 503 and "cannot reach" in unreachable.value.detail
        assert time.monotonic() - started >= 0.2 * (1 + 2)  # it waited between its two retries


def test_a_zenoh_query_nobody_answers_in_time_is_a_503_no_reply_and_is_retried():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    held = []  # queries kept unanswered, as by a server killed with them in flight
    with zenoh.open(zenoh_config("router", listen=[endpoint])) as silent:
        queryable = silent.declare_queryable(keys.query("slow", "stats"), held.append)
        with MapClient.zenoh(connect=[endpoint], timeout_s=0.5, retries=1) as client:
            with pytest.raises(NoReplyError) as no_reply:
                client.stats("slow")
        queryable.undeclare()
    assert (
        no_reply.value.status == 503
        and "no reply to tcsm/slow/q/stats within 0.5 s" in no_reply.value.detail
    )
    assert len(held) == 2  # the first attempt and its retry: a 503 is safe to retry


def test_a_replica_catches_up_with_a_restarted_server_after_the_load_stopped(tmp_path):
    db, endpoint = tmp_path / "restarted.db", f"tcp/127.0.0.1:{free_port()}"
    server = ServerProcess(db, "--zenoh-listen", endpoint)
    # It says at start where its dashboard and its bus are.
    assert f"dashboard: {server.url}/" in server.output()
    assert f"zenoh:     router listening on {endpoint}" in server.output()
    try:
        with MapClient.http(server.url) as http:
            make_map(http, "restarted")
            with MapReplica("restarted", connect=[endpoint]) as replica:
                assert replica.wait_for(
                    http.post_frame("restarted", store_child.stream_frame(0)).seq, 30
                )
                server.stop(signal.SIGKILL)
                server = ServerProcess(db, "--zenoh-listen", endpoint, port=server.port)
                # One observation, acknowledged before the replica's session finds the new router
                # again: its delta goes nowhere, and no later delta shows the replica a gap.
                last = http.post_frame("restarted", store_child.stream_frame(1)).seq
                assert replica.wait_for(last, 30) and replica.resyncs >= 1
                mine, theirs = replica.voxels(), http.voxels("restarted")
                mine_order, order = (
                    np.lexsort(mine["index"].T[::-1]),
                    np.lexsort(theirs["index"].T[::-1]),
                )
                for name in ("index", "label", "confidence"):
                    assert np.array_equal(mine[name][mine_order], theirs[name][order]), name
    finally:
        server.stop()


def test_a_flood_of_queries_beyond_max_connections_is_refused_at_once_and_the_bus_answers_after(
    tmp_path,
):
    """The bus holds at most max_connections queries waiting or being answered (REST's limit on
    connections): a burst beyond gets 503 in those words, each query exactly one reply."""
    server = BusServer(tmp_path / "tcsm.db", "--max-connections", "2")
    try:
        with (
            MapClient.http(server.url) as http,
            zenoh.open(zenoh_config("client", connect=[server.endpoint])) as session,
        ):
            make_map(http, "busy")
            for i in range(3):
                http.post_frame("busy", store_child.stream_frame(i))
            # sent together, without waiting for replies: two are held, the others arrive meanwhile
            pending = [session.get(keys.query("busy", "voxels"), timeout=60) for _ in range(40)]
            replies = [list(handler) for handler in pending]
            assert all(len(r) == 1 for r in replies)
            errors = [
                json.loads(r[0].err.payload.to_bytes()) for r in replies if r[0].err is not None
            ]
            assert 0 < len(errors) < 40
            assert all(
                e
                == {
                    "status": 503,
                    "detail": "too many queries: this server holds at most 2 waiting or "
                    "being answered (setting max_connections); retry when one has been answered",
                }
                for e in errors
            )
            # nothing stuck: with the burst over, one at a time is answered, and the refusals
            # counted
            for _ in range(5):
                assert [r.err for r in session.get(keys.query("busy", "voxels"), timeout=60)] == [
                    None
                ]
            metrics = http.transport.client.get("/metrics").text
            overloaded = next(
                line
                for line in metrics.splitlines()
                if line.startswith("tcsm_bus_rejected_total") and 'reason="overloaded"' in line
            )
            assert float(overloaded.split()[-1]) == len(errors)
    finally:
        server.stop()


def test_many_idle_sessions_lock_no_one_out_and_the_router_holds_max_bus_sessions(tmp_path):
    """An attack from the field: 351 idle sessions from one process used to keep every other
    process off the bus (a router with shared memory on). Now the router admits sessions up to
    max_bus_sessions, whoever opens them, and refuses one more with an error that names it."""
    limit = 362
    server = BusServer(tmp_path / "tcsm.db", "--max-bus-sessions", str(limit))
    idle = []
    try:
        MapClient.http(server.url).create_map("open")
        for _ in range(limit - 1):  # one place left, for another process
            idle.append(zenoh.open(zenoh_config("client", connect=[server.endpoint])))
        other = subprocess.run(
            [
                sys.executable,
                "-c",
                "import sys; from tcsm.client import MapClient; "
                "print([m.id for m in MapClient.zenoh(connect=[sys.argv[1]]).list_maps()])",
                server.endpoint,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert other.returncode == 0, other.stderr
        assert other.stdout.strip() == "['open']"
        idle.append(zenoh.open(zenoh_config("client", connect=[server.endpoint])))  # the last place
        with pytest.raises(
            NoServerError, match=r"holds its limit of sessions \(setting max_bus_sessions\)"
        ):
            MapClient.zenoh(connect=[server.endpoint])
        idle.pop().close()
        wait_until(lambda: _can_connect(server.endpoint), 20, "a session closed making room")
    finally:
        for session in idle:
            session.close()
        server.stop()


def _can_connect(endpoint: str) -> bool:
    try:
        with MapClient.zenoh(connect=[endpoint]) as client:
            return [m.id for m in client.list_maps()] == ["open"]
    except NoServerError:
        return False


def test_a_server_at_its_map_limit_refuses_one_more_on_both_transports(tmp_path):
    server = BusServer(tmp_path / "tcsm.db", "--max-maps", "2")
    try:
        with MapClient.http(server.url) as http, MapClient.zenoh(connect=[server.endpoint]) as bus:
            http.create_map("a")
            bus.create_map("b")
            for client in (http, bus):
                with pytest.raises(TcsmError) as refused:
                    client.create_map("c")
                assert refused.value.status == 409 and "limit of 2 maps (setting max_maps)" in str(
                    refused.value
                )
            # a map that exists is still "exists", not the limit
            with pytest.raises(TcsmError) as again:
                http.create_map("a")
            assert again.value.status == 409 and "max_maps" not in str(again.value)
            http.delete_map("a")
            assert bus.create_map("c").id == "c"
            assert sorted(m.id for m in http.list_maps()) == ["b", "c"]
    finally:
        server.stop()


def test_a_map_at_its_label_limit_refuses_more_names_on_both_transports_and_keeps_its_own(tmp_path):
    server = BusServer(tmp_path / "tcsm.db", "--max-labels", "3")
    try:
        with MapClient.http(server.url) as http, MapClient.zenoh(connect=[server.endpoint]) as bus:
            http.create_map("home", voxel_size_m=0.1)
            assert http.register_labels("home", ["wall", "chair"]) == {"wall": 0, "chair": 1}
            for client in (http, bus):
                with pytest.raises(TcsmError) as refused:
                    client.register_labels("home", ["sofa", "bed"])
                assert refused.value.status == 409 and str(refused.value).endswith(
                    "map 'home' holds 2 labels and 2 new would pass its limit of 3 (setting "
                    "max_labels)"
                )
            # the refused ones registered none
            assert http.labels("home") == {0: "wall", 1: "chair"}
            # known names are free
            assert bus.register_labels("home", ["chair", "sofa"]) == {"chair": 1, "sofa": 2}
            assert http.register_labels("home", ["wall", "sofa"]) == {"wall": 0, "sofa": 2}
    finally:
        server.stop()


def test_a_replica_refuses_a_forged_delta_and_goes_on_following_the_server(tmp_path):
    # Issue 31's attack: on an open bus, a delta put with seq 10^9 and two voxels was applied and
    # every real delta after it ignored (resyncs 0).
    server = BusServer(tmp_path / "tcsm.db", "--zenoh-deltas")
    try:
        with MapClient.http(server.url) as http:
            http.create_map("home", voxel_size_m=0.1)
            http.register_labels("home", store_child.NAMES)
            http.post_frame("home", store_child.stream_frame(0))
            with (
                MapReplica("home", connect=[server.endpoint]) as replica,
                zenoh.open(zenoh_config("client", connect=[server.endpoint])) as forger,
            ):
                assert replica.wait_for(1)
                forged = {
                    "seq_from": 10**9,
                    "seq_to": 10**9,
                    "index": np.array([[900, 900, 900], [901, 900, 900]], np.int32),
                    "label": np.zeros(2, np.uint16),
                    "confidence": np.ones(2, np.float32),
                }
                forger.put(keys.delta("home"), packb(forged))
                wait_until(lambda: replica.deltas_refused == 1, 20, "the forged delta refused")
                assert replica.seq == 1 and (900, 900, 900) not in set(
                    map(tuple, replica.voxels()["index"].tolist())
                )
                ack = http.post_frame("home", store_child.stream_frame(1))  # the real ones go on
                assert replica.wait_for(ack.seq) and replica.deltas_applied >= 1
                assert len(replica.voxels()["index"]) == http.stats("home").voxels
    finally:
        server.stop()


def _forged_delta(seq: int) -> bytes:
    return packb(
        {
            "map_id": "home",
            "seq_from": seq,
            "seq_to": seq,
            "count": 2,
            "index": np.array([[900, 900, 900], [901, 900, 900]], np.int32),
            "label": np.zeros(2, np.uint16),
            "confidence": np.ones(2, np.float32),
            "removed": np.zeros((0, 3), np.int32),
        }
    )


def _holds_forged_voxels(replica: MapReplica) -> bool:
    return (900, 900, 900) in set(map(tuple, replica.voxels()["index"].tolist()))


def test_with_the_servers_key_only_what_the_server_signed_is_taken(tmp_path):
    """On an open bus anyone may answer for the server or put a delta within the server's seqs,
    which no seq check can tell from the server's. Given the server's key (its /healthz and start
    lines), clients and replicas set aside every reply and delta the server did not sign."""
    server = BusServer(tmp_path / "tcsm.db", "--no-zenoh-deltas")
    try:
        server_key = httpx.get(f"{server.url}/healthz").json()["server_key"]
        assert (
            server_key.startswith("ed25519:")
            and f"signed by: {server_key}" in server.process.output()
        )
        with (
            MapClient.http(server.url) as http,
            zenoh.open(zenoh_config("client", connect=[server.endpoint])) as forger,
        ):
            http.create_map("home", voxel_size_m=0.1)
            http.register_labels("home", store_child.NAMES)
            http.post_frame("home", store_child.stream_frame(0))
            evil = b'{"maps": [{"id": "evil-map", "voxel_size_m": 0.1}]}'
            answering = [
                forger.declare_queryable(keys.MAPS, lambda q: q.reply(keys.MAPS, evil)),
                forger.declare_queryable(
                    keys.query("home", "stats"),
                    lambda q: q.reply(q.key_expr, b'{"seq": 1000000000}'),
                ),
            ]
            # no key: the forgery is taken
            with MapClient.zenoh(connect=[server.endpoint]) as trusting:
                assert "evil-map" in [m["id"] for m in trusting.transport.call("list_maps")["maps"]]
            with MapClient.zenoh(connect=[server.endpoint], server_key=server_key) as keyed:
                assert [m.id for m in keyed.list_maps()] == ["home"]
                assert keyed.stats("home").seq == 1
                assert keyed.transport.replies_refused == 2
            for queryable in answering:
                queryable.undeclare()
            # A delta within the server's seqs: the server is at 2 (this server publishes no deltas,
            # so the forger's is the only one), and the replica without the key takes it.
            with (
                MapReplica("home", connect=[server.endpoint]) as trusting,
                MapReplica("home", connect=[server.endpoint], server_key=server_key) as keyed,
            ):
                assert trusting.wait_for(1) and keyed.wait_for(1)
                http.post_frame("home", store_child.stream_frame(1))
                forger.put(keys.delta("home"), _forged_delta(2))
                wait_until(
                    lambda: trusting.seq == 2 and keyed.deltas_refused == 1,
                    20,
                    "the forged delta arriving",
                )
                assert _holds_forged_voxels(trusting)
                assert keyed.seq == 1 and not _holds_forged_voxels(keyed)
            with pytest.raises(ValueError, match=r"a server key is ed25519:<base64 of 32 bytes>"):
                MapClient.zenoh(connect=[server.endpoint], server_key="ed25519:c2hvcnQ=")
    finally:
        server.stop()


def test_a_replica_with_the_servers_key_follows_its_signed_deltas(tmp_path):
    server = BusServer(tmp_path / "tcsm.db", "--zenoh-deltas")
    try:
        server_key = httpx.get(f"{server.url}/healthz").json()["server_key"]
        with MapClient.http(server.url) as http:
            http.create_map("home", voxel_size_m=0.1)
            http.register_labels("home", store_child.NAMES)
            http.post_frame("home", store_child.stream_frame(0))
            with MapReplica("home", connect=[server.endpoint], server_key=server_key) as replica:
                assert replica.wait_for(1)
                for i in (1, 2):
                    ack = http.post_frame("home", store_child.stream_frame(i))
                assert (
                    replica.wait_for(ack.seq)
                    and replica.deltas_applied >= 1
                    and replica.deltas_refused == 0
                )
                assert len(replica.voxels()["index"]) == http.stats("home").voxels
        server.stop()
        restarted = ServerProcess(tmp_path / "tcsm.db", "--zenoh-listen", server.endpoint)
        try:  # the key is the database's: the same after a restart
            assert httpx.get(f"{restarted.url}/healthz").json()["server_key"] == server_key
        finally:
            restarted.stop()
    finally:
        server.stop()


def test_an_acknowledged_ingest_overtakes_a_backlog_of_heavy_queries(tmp_path):
    """Ingests have their own queue and workers on the bus: one sent behind 24 heavy queries is
    answered before most of them, where in one shared queue it waited for all but the last few."""
    server = BusServer(tmp_path / "tcsm.db", "--max-query-voxels", "1000000")
    try:
        with (
            MapClient.http(server.url) as http,
            zenoh.open(zenoh_config("client", connect=[server.endpoint])) as session,
        ):
            make_map(http, "busy")
            for i in range(12):
                http.post_frame("busy", store_child.stream_frame(i))
            order: list[str] = []
            lock = threading.Lock()

            def replied(name):
                def on_reply(reply) -> None:
                    with lock:
                        order.append(name if reply.err is None else f"{name} failed")

                return on_reply

            for _ in range(24):
                session.get(
                    keys.query("busy", "export") + "?format=ply", replied("query"), timeout=120
                )
            tree = store_child.stream_frame(12).to_wire()
            session.get(keys.ingest("busy"), replied("ingest"), payload=packb(tree), timeout=120)
            wait_until(lambda: len(order) == 25, 120, "every reply")
            assert "query failed" not in order and "ingest failed" not in order
            # queries answered before the ingest's acknowledgement: in one shared queue it would
            # come after all but the last few; with its own, before most, though the heavy
            # queries' Python shares the GIL with the ingest's (12 held in every CI run but one,
            # which saw 13)
            assert order.index("ingest") < 16, order
            assert http.stats("busy").seq == 13
    finally:
        server.stop()


def test_a_label_no_voxel_holds_is_retired_and_its_id_never_given_again_even_after_a_restart(
    tmp_path,
):
    server = BusServer(tmp_path / "tcsm.db")
    try:
        with MapClient.http(server.url) as http, MapClient.zenoh(connect=[server.endpoint]) as bus:
            http.create_map("home", voxel_size_m=0.1)
            ids = http.register_labels("home", ["wall", "chair", "sofa", "typo"])
            index = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], np.int32)
            n = len(index)
            http.post_observation(
                "home",
                VoxelObservation(
                    index,
                    np.full(n, ids["chair"], np.uint16),
                    np.ones(n, np.uint32),
                    np.full(n, 0.8),
                    np.zeros(n),
                    0.1,
                    "weighted",
                    0.2,
                    "robot-1",
                    0,
                    time.time(),
                ),
            )
            for client in (http, bus):
                with pytest.raises(TcsmError) as in_use:
                    client.retire_label("home", "chair")
                assert in_use.value.status == 409 and str(in_use.value).endswith(
                    "3 voxels of map 'home' are labelled 'chair'; a label is retired only once no "
                    "voxel holds it as its label"
                )
            assert http.retire_label("home", "typo") == {
                ids["wall"]: "wall",
                ids["chair"]: "chair",
                ids["sofa"]: "sofa",
            }
            assert bus.retire_label("home", "sofa") == {ids["wall"]: "wall", ids["chair"]: "chair"}
            with pytest.raises(TcsmError) as gone:
                bus.retire_label("home", "sofa")
            assert gone.value.status == 404 and "has no label 'sofa'" in str(gone.value)
            # The retired ids are not registered: an observation with one is refused.
            with pytest.raises(TcsmError) as refused:
                http.post_observation(
                    "home",
                    VoxelObservation(
                        index[:1],
                        np.full(1, ids["typo"], np.uint16),
                        np.ones(1, np.uint32),
                        np.full(1, 0.8),
                        np.zeros(1),
                        0.1,
                        "weighted",
                        0.2,
                        "robot-1",
                        1,
                        time.time(),
                    ),
                )
            assert refused.value.status == 422 and "not registered labels" in str(refused.value)
            # a new id
            assert http.register_labels("home", ["sofa"]) == {"sofa": max(ids.values()) + 1}
    finally:
        server.stop()
    server = BusServer(tmp_path / "tcsm.db")
    try:
        with MapClient.http(server.url) as http:
            # retired ids kept
            assert http.register_labels("home", ["bed"]) == {"bed": max(ids.values()) + 2}
            assert set(http.labels("home").values()) == {"wall", "chair", "sofa", "bed"}
    finally:
        server.stop()

"""Who may do what: every route and every zenoh key of a server with a tokens file, with every
kind of caller. What each operation needs is its scope in the operation table, for both."""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest
import store_child
import zenoh
from server_process import ServerProcess, free_port, wait_until

from tcsm.client import MapClient, NoServerError, TcsmError
from tcsm.client.transports import ZenohTransport
from tcsm.schemas import keys
from tcsm.schemas.codec import packb
from tcsm.schemas.operations import OPERATIONS
from tcsm.schemas.zenoh_config import credentials, zenoh_config
from tcsm.server.auth import load_tokens

TOKENS = """
[[token]]
name = "admin"
secret = "admin-secret-0123456789"
scopes = ["admin"]
maps = ["*"]

[[token]]
name = "reader"
secret = "reader-secret-0123456789"
scopes = ["read"]
maps = ["home*"]

[[token]]
name = "robot-1"
secret = "robot-1-secret-0123456789"
scopes = ["write"]
maps = ["home*"]
agent = "robot-1"

[[token]]
name = "lab-only"
secret = "lab-only-secret-0123456789"
scopes = ["read", "write", "admin"]
maps = ["lab"]
"""
SECRET = {name: f"{name}-secret-0123456789" for name in ("admin", "reader", "robot-1", "lab-only")}
MSGPACK = {"content-type": "application/msgpack"}


def frame_body(agent_id: str = "robot-1", agent_seq: int = 0) -> bytes:
    tree = store_child.stream_frame(agent_seq).to_wire()
    tree["agent_id"] = agent_id
    return packb(tree)


# (operation, map id, request keyword arguments): each route with a map, on REST.
ROUTES = [
    ("create_map", "home-new", {"json": {"id": "home-new"}}),
    ("stats", "home", {}),
    ("delete_map", "home-doomed", {}),
    ("checkpoint", "home", {}),
    ("ingest", "home", {"content": frame_body(), "headers": MSGPACK}),
    ("labels", "home", {}),
    ("register_labels", "home", {"json": {"names": ["chair"]}}),
    ("retire_label", "home", {"params": {"name": "doomed-label"}}),
    ("voxels", "home", {}),
    ("voxel", "home", {"params": {"x": 0, "y": 0, "z": 0}}),
    ("semantic", "home", {"params": {"label": "chair"}}),
    ("objects", "home", {}),
    ("layers", "home", {"params": {"box": "0,0,1,1"}}),
    ("nearest", "home", {"params": {"label": "chair", "near": "0,0"}}),
    ("topdown", "home", {}),
    ("health", "home", {}),
    ("los", "home", {"json": {"origins": [[0, 0]], "targets": [[1, 1]]}}),
    ("export", "home", {"params": {"format": "ply"}}),
    ("pose", "home", {"json": {"T_W_S": np.eye(4).tolist()}}),
    ("agents", "home", {}),
]
# (operation, map id, selector parameters, payload tree): each zenoh key with a map, on the bus.
BUS_CALLS = [
    ("create_map", "home-new", None, {}),
    ("stats", "home", None, None),
    ("delete_map", "home-doomed", None, None),
    ("checkpoint", "home", None, None),
    ("ingest", "home", None, "frame"),
    ("labels", "home", None, None),
    ("register_labels", "home", None, {"names": ["chair"]}),
    ("retire_label", "home", {"name": "doomed-label"}, None),
    ("voxels", "home", None, None),
    ("voxel", "home", {"x": 0, "y": 0, "z": 0}, None),
    ("semantic", "home", {"label": "chair"}, None),
    ("objects", "home", None, None),
    ("layers", "home", {"box": "0,0,1,1"}, None),
    ("nearest", "home", {"label": "chair", "near": "0,0"}, None),
    ("los", "home", None, {"origins": [[0, 0]], "targets": [[1, 1]]}),
    ("export", "home", {"format": "ply"}, None),
    ("agents", "home", None, None),
    ("snapshot", "home", None, None),
]
HAS = {"admin": {"admin", "write", "read"}, "reader": {"read"}, "robot-1": {"write"}}


def test_the_tests_cover_every_operation_with_a_map_on_both_transports():
    with_map = {
        op.name
        for op in OPERATIONS.values()
        if op.path and "{map_id}" in op.path and op.name != "events"
    }
    assert {name for name, _, _ in ROUTES} | {"create_map"} == with_map | {"create_map"}
    on_bus = {
        op.name
        for op in OPERATIONS.values()
        if op.zenoh and op.key_kind[0] in ("q", "admin", "ingest")
    }
    assert {name for name, _, _, _ in BUS_CALLS} == on_bus


@pytest.fixture(scope="module")
def guarded_server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("auth")
    (folder / "tokens.toml").write_text(TOKENS)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = ServerProcess(
        folder / "tcsm.db", "--tokens-file", str(folder / "tokens.toml"), "--zenoh-listen", endpoint
    )
    server.endpoint = endpoint
    with httpx.Client(
        base_url=server.url, headers={"authorization": f"Bearer {SECRET['admin']}"}
    ) as admin:
        for map_id in ("home", "lab"):
            assert (
                admin.post("/v1/maps", json={"id": map_id, "voxel_size_m": 0.1}).status_code == 201
            )
            assert (
                admin.post(
                    f"/v1/maps/{map_id}/labels",
                    json={"names": ["wall", "chair", "sofa", "tv", "bed", "plant", "table"]},
                ).status_code
                == 200
            )
    yield server
    server.stop()


def call(server, method, path, token=None, **kwargs) -> httpx.Response:
    headers = dict(kwargs.pop("headers", {}))
    if token is not None:
        headers["authorization"] = f"Bearer {token}"
    return httpx.request(method, server.url + path, headers=headers, timeout=30, **kwargs)


def prepare(server, name):
    """Each allowed call gets a target that exists (a map to delete) or does not (a map to
    create)."""
    if name == "delete_map":
        call(server, "POST", "/v1/maps", SECRET["admin"], json={"id": "home-doomed"})
    if name == "create_map":
        call(server, "DELETE", "/v1/maps/home-new", SECRET["admin"])
    if name == "retire_label":
        call(
            server,
            "POST",
            "/v1/maps/home/labels",
            SECRET["admin"],
            json={"names": ["doomed-label"]},
        )


@pytest.mark.parametrize(("name", "map_id", "kwargs"), ROUTES, ids=[name for name, _, _ in ROUTES])
def test_every_route_checks_the_token_its_scope_and_its_maps(guarded_server, name, map_id, kwargs):
    op = OPERATIONS[name]
    method, path, scope = op.method, op.path.format(map_id=map_id, agent_id="robot-1"), op.scope
    missing = call(guarded_server, method, path, **kwargs)
    assert missing.status_code == 401 and "needs a token" in missing.json()["detail"]
    assert missing.headers["www-authenticate"] == "Bearer"
    unknown = call(guarded_server, method, path, "not-a-token-of-this-server", **kwargs)
    assert unknown.status_code == 401 and unknown.json()["detail"] == "unknown token"
    # lab-only has every scope but not the home maps
    elsewhere = call(guarded_server, method, path, SECRET["lab-only"], **kwargs)
    assert elsewhere.status_code == 403 and "does not cover map 'home" in elsewhere.json()["detail"]
    for caller, scopes in HAS.items():
        prepare(guarded_server, name)
        response = call(guarded_server, method, path, SECRET[caller], **kwargs)
        if scope in scopes:
            assert response.status_code not in (401, 403), (caller, response.text)
            assert response.status_code < 500
        else:
            assert response.status_code == 403, (caller, response.text)
            assert f"lacks the {scope!r} scope" in response.json()["detail"]


def bus_call(server, name, map_id, params, body, token=None):
    """One operation over the bus with a credential (or none); the TcsmError it raises, or None."""
    payload = frame_body() if body == "frame" else body
    transport = ZenohTransport(connect=[server.endpoint], token=token, timeout_s=20, retries=0)
    try:
        if body == "frame":  # already msgpack: send it as it is
            session, op = transport.session, OPERATIONS[name]
            replies = list(
                session.get(
                    zenoh.Selector(keys.ingest(map_id), {"accept": "msgpack"}),
                    payload=payload,
                    attachment=transport.attachment,
                    timeout=20,
                )
            )
            assert replies, name
            if replies[0].err is not None:
                tree = json.loads(replies[0].err.payload.to_bytes())
                return TcsmError(tree["status"], tree["detail"])
            assert op.scope == "write"
            return None
        transport.call(name, map_id, params=params, body=payload)
    except TcsmError as error:
        return error
    finally:
        transport.close()
    return None


@pytest.mark.parametrize(
    ("name", "map_id", "params", "body"), BUS_CALLS, ids=[c[0] for c in BUS_CALLS]
)
def test_every_zenoh_key_checks_the_same_token_scope_and_maps_in_the_same_words(
    guarded_server, name, map_id, params, body
):
    scope = OPERATIONS[name].scope
    # Without a token, or with one the server does not know, a session cannot even join the bus
    # (zenoh's user-password authentication, from the tokens file).
    for token in (None, "not-a-token-of-this-server"):
        with pytest.raises(NoServerError, match="authenticate with one of its tokens"):
            bus_call(guarded_server, name, map_id, params, body, token)
    elsewhere = bus_call(guarded_server, name, map_id, params, body, SECRET["lab-only"])
    assert (
        elsewhere.status == 403
        and f"token 'lab-only' does not cover map {map_id!r}" == elsewhere.detail
    )
    for caller, scopes in HAS.items():
        prepare(guarded_server, name)
        refused = bus_call(guarded_server, name, map_id, params, body, SECRET[caller])
        if scope in scopes:
            assert refused is None or (refused.status not in (401, 403) and refused.status < 500), (
                caller,
                refused,
            )
        else:
            assert refused is not None and refused.status == 403, (caller, refused)
            assert refused.detail == f"token {caller!r} lacks the {scope!r} scope"


def token_session(server, token: str) -> zenoh.Session:
    return zenoh.open(
        zenoh_config("client", connect=[server.endpoint], settings=credentials(token))
    )


def test_zenoh_puts_without_the_right_token_change_nothing(guarded_server):
    """Observations and poses put on the bus: only from a session whose token may write the map
    as that agent; the router drops the others (a put carries no credential)."""

    def seq():
        return call(guarded_server, "GET", "/v1/maps/home", SECRET["admin"]).json()["seq"]

    def agents():
        listed = call(guarded_server, "GET", "/v1/maps/home/agents", SECRET["admin"]).json()[
            "agents"
        ]
        return {a["agent_id"]: a for a in listed}

    before, robot_2 = seq(), agents().get("robot-2", {}).get("observations", 0)
    frame = frame_body("robot-1", 900)
    pose = packb({"T_W_S": (np.eye(4) * 2).tolist()})
    sessions = {
        name: token_session(guarded_server, SECRET[name])
        for name in ("reader", "lab-only", "robot-1")
    }
    try:
        for name in ("reader", "lab-only"):  # no write scope on home
            sessions[name].put(keys.observations("home", "robot-1"), frame)
            sessions[name].put(keys.pose("home", "robot-1"), pose)
        # robot-1's token writes as robot-1 only
        sessions["robot-1"].put(keys.observations("home", "robot-2"), frame_body("robot-2", 901))
        # and a reader cannot mark an agent online
        alive = sessions["reader"].liveliness().declare_token(keys.alive("home", "intruder"))
        # The one allowed put, last: once it is in, the refused ones before it were seen and
        # dropped.
        sessions["robot-1"].put(keys.observations("home", "robot-1"), frame)
        wait_until(lambda: seq() == before + 1, 20, "the authorised put")
        time.sleep(0.5)
        after = agents()
        assert after["robot-1"]["T_W_S"] != (np.eye(4) * 2).tolist()  # no refused pose was taken
        assert after.get("robot-2", {}).get("observations", 0) == robot_2
        assert "intruder" not in after
        alive.undeclare()
    finally:
        for session in sessions.values():
            session.close()


def test_the_bus_itself_refuses_every_attack_of_a_session_with_a_lesser_token(guarded_server):
    """The attacks of issue 31, each by a session that holds some token, over the server's own
    router: nothing a robot puts reaches a subscriber that may not read it, nobody but the
    server answers a query, a forged delta or liveliness token reaches nobody."""
    admin = token_session(guarded_server, SECRET["admin"])
    lab = token_session(guarded_server, SECRET["lab-only"])
    robot = token_session(guarded_server, SECRET["robot-1"])
    reader = token_session(guarded_server, SECRET["reader"])
    heard: dict[str, list] = {"lab": [], "reader": [], "admin": []}
    try:
        # 1. A subscriber to everything, with a token for another map, hears nothing of home; a
        #    reader of home hears the robot's poses, and no put carries a credential.
        lab_all = lab.declare_subscriber("tcsm/**", heard["lab"].append)
        reader_poses = reader.declare_subscriber("tcsm/home/agents/*/pose", heard["reader"].append)
        time.sleep(0.5)
        with MapClient.zenoh(
            connect=[guarded_server.endpoint], token=SECRET["robot-1"], timeout_s=20
        ) as client:
            client.pose("home", "robot-1", np.eye(4))
        wait_until(lambda: heard["reader"], 10, "the reader hears the pose")
        assert all(sample.attachment is None for sample in heard["reader"])
        # 2. A forged answer: a session declares the server's queryables and replies for it.
        forged = [
            robot.declare_queryable(
                key, lambda q: q.reply(keys.MAPS, b'{"maps": [{"id": "evil-map"}]}')
            )
            for key in (keys.MAPS, keys.query("home", "stats"))
        ]
        time.sleep(0.5)
        with MapClient.zenoh(
            connect=[guarded_server.endpoint], token=SECRET["admin"], timeout_s=20
        ) as client:
            listed = {m["id"] for m in client.transport.call("list_maps")["maps"]}
            assert "evil-map" not in listed and {"home", "lab"} <= listed
            assert client.stats("home").id == "home"
        # 3. A forged delta, and a forged liveliness token, reach nobody.
        admin_deltas = admin.declare_subscriber(keys.delta("home"), heard["admin"].append)
        ghost = reader.liveliness().declare_token(keys.alive("home", "ghost"))
        time.sleep(0.5)
        robot.put(keys.delta("home"), packb({"seq_from": 10**9, "seq_to": 10**9}))
        time.sleep(1.0)
        assert heard["admin"] == []
        alive = [
            str(r.ok.key_expr)
            for r in admin.liveliness().get("tcsm/home/alive/*", timeout=5)
            if r.ok
        ]
        assert keys.alive("home", "ghost") not in alive
        assert not [s for s in heard["lab"] if str(s.key_expr).startswith("tcsm/home/")]
        for entity in (*forged, admin_deltas, lab_all, reader_poses, ghost):
            entity.undeclare()
    finally:
        for session in (admin, lab, robot, reader):
            session.close()


def test_a_server_with_tokens_publishes_no_deltas_unless_told(guarded_server):
    """A subscriber cannot show a credential, so with tokens the deltas are off (zenoh_deltas)."""
    received = []
    session = token_session(guarded_server, SECRET["robot-1"])
    reading = token_session(guarded_server, SECRET["reader"])
    try:
        subscriber = reading.declare_subscriber(keys.delta("home"), received.append)
        before = call(guarded_server, "GET", "/v1/maps/home", SECRET["admin"]).json()["seq"]
        replies = list(
            session.get(
                keys.ingest("home"),
                payload=frame_body("robot-1", 950),
                timeout=20,
                attachment=f"Bearer {SECRET['robot-1']}".encode(),
            )
        )
        assert replies and replies[0].ok is not None
        assert (
            call(guarded_server, "GET", "/v1/maps/home", SECRET["admin"]).json()["seq"]
            == before + 1
        )
        time.sleep(2.0)  # with deltas on, one goes out within a second of a change
        assert received == []
        subscriber.undeclare()
    finally:
        session.close()
        reading.close()


def test_a_write_as_another_agent_is_refused(guarded_server):
    seq_before = call(guarded_server, "GET", "/v1/maps/home", SECRET["admin"]).json()["seq"]
    as_other = call(
        guarded_server,
        "POST",
        "/v1/maps/home/observations",
        SECRET["robot-1"],
        content=frame_body("robot-2", 5),
        headers=MSGPACK,
    )
    assert (
        as_other.status_code == 403
        and "writes as agent 'robot-1', not 'robot-2'" in as_other.json()["detail"]
    )
    pose = call(
        guarded_server,
        "POST",
        "/v1/maps/home/agents/robot-2/pose",
        SECRET["robot-1"],
        json={"T_W_S": np.eye(4).tolist()},
    )
    assert pose.status_code == 403
    assert call(guarded_server, "GET", "/v1/maps/home", SECRET["admin"]).json()["seq"] == seq_before
    # A token that names no agent may write as any.
    assert (
        call(
            guarded_server,
            "POST",
            "/v1/maps/home/observations",
            SECRET["admin"],
            content=frame_body("robot-2", 6),
            headers=MSGPACK,
        ).status_code
        == 200
    )


def test_listing_shows_only_the_maps_a_token_covers_and_health_needs_no_token(guarded_server):
    listed = call(guarded_server, "GET", "/v1/maps", SECRET["reader"]).json()["maps"]
    assert {m["id"] for m in listed} <= {"home", "home-new", "home-doomed"} and "home" in {
        m["id"] for m in listed
    }
    assert {
        m["id"] for m in call(guarded_server, "GET", "/v1/maps", SECRET["lab-only"]).json()["maps"]
    } == {"lab"}
    assert call(guarded_server, "GET", "/v1/maps").status_code == 401
    assert call(guarded_server, "GET", "/healthz").status_code == 200
    assert call(guarded_server, "GET", "/metrics").status_code == 401
    assert call(guarded_server, "GET", "/metrics", SECRET["reader"]).status_code == 200
    assert call(guarded_server, "GET", "/metrics", SECRET["robot-1"]).status_code == 403


def test_metrics_show_only_the_maps_a_token_covers(guarded_server):
    assert (
        call(
            guarded_server,
            "POST",
            "/v1/maps/lab/observations",
            SECRET["lab-only"],
            content=frame_body("robot-9", 0),
            headers=MSGPACK,
        ).status_code
        == 200
    )

    def series_maps(secret) -> set[str]:
        text = call(guarded_server, "GET", "/metrics", secret).text
        return {
            line.split('map="', 1)[1].split('"', 1)[0]
            for line in text.splitlines()
            if 'map="' in line
        }

    everything = series_maps(SECRET["admin"])
    assert {"home", "lab"} <= everything
    assert series_maps(SECRET["reader"]) == {m for m in everything if m.startswith("home")}
    lab_only = call(guarded_server, "GET", "/metrics", SECRET["lab-only"]).text
    assert series_maps(SECRET["lab-only"]) == {"lab"}
    # Its series are all there: the gauges and the ingest it made, and the maps' shared ones.
    for name in (
        "tcsm_voxels{",
        "tcsm_seq{",
        "tcsm_ingest_latency_seconds_count{",
        "tcsm_request_latency_seconds",
    ):
        assert name in lab_only, name


def test_a_bad_tokens_file_is_refused_with_the_reason(tmp_path):
    path = tmp_path / "tokens.toml"
    for text, reason in [
        (
            "[[token]]\nsecret = 'short'\nscopes = ['read']\nmaps = ['*']\n",
            "at least 16 characters",
        ),
        (
            "[[token]]\nsecret = '0123456789abcdefgh'\nscopes = ['root']\nmaps = ['*']\n",
            "scopes must be",
        ),
        ("[[token]]\nsecret = '0123456789abcdefgh'\nscopes = ['read']\n", "maps must be"),
        ("nothing = 1\n", "no [[token]] tables"),
        ("[[token\n", "not valid TOML"),
    ]:
        path.write_text(text)
        with pytest.raises(ValueError, match=reason.replace("[", r"\[")):
            load_tokens(path)


def test_a_write_over_zenoh_as_another_agent_and_a_listing_are_checked_as_on_rest(guarded_server):
    # robot-1 as robot-1
    error = bus_call(guarded_server, "ingest", "home", None, "frame", SECRET["robot-1"])
    assert error is None
    transport = ZenohTransport(
        connect=[guarded_server.endpoint], token=SECRET["robot-1"], timeout_s=20, retries=0
    )
    try:
        with pytest.raises(TcsmError) as refused:
            transport.call(
                "ingest",
                "home",
                body={**store_child.stream_frame(3).to_wire(), "agent_id": "robot-2"},
            )
        assert refused.value.status == 403
        assert refused.value.detail == "token 'robot-1' writes as agent 'robot-1', not 'robot-2'"
    finally:
        transport.close()
    with MapClient.zenoh(
        connect=[guarded_server.endpoint], token=SECRET["lab-only"], timeout_s=20
    ) as lab:
        assert {m["id"] for m in lab.transport.call("list_maps")["maps"]} == {"lab"}
    with pytest.raises(NoServerError, match="authenticate with one of its tokens"):
        MapClient.zenoh(connect=[guarded_server.endpoint], timeout_s=20)


@pytest.mark.parametrize(
    "token, path, status",
    [
        (None, "/v1/maps/home/labels", 401),
        ("not-a-token", "/v1/maps/home/observations", 401),
        (SECRET["reader"], "/v1/maps/home/observations", 403),  # read only
        (SECRET["robot-1"], "/v1/maps/lab/labels", 403),  # not its map
    ],
)
def test_a_caller_without_the_right_token_is_refused_before_its_body_is_sent(
    guarded_server, token, path, status
):
    # A body 28 MB long by its header, of which only 1 KB is ever sent (a slow sender, or one
    # that would make the server parse 28 MB first): the answer comes with the rest unsent, and
    # the server closes the connection.
    import socket
    from urllib.parse import urlsplit

    url = urlsplit(guarded_server.url)
    head = (
        f"POST {path} HTTP/1.1\r\nHost: {url.hostname}:{url.port}\r\ncontent-type: "
        f"application/json\r\ncontent-length: {28 * 2**20}\r\n"
        + (f"authorization: Bearer {token}\r\n" if token else "")
        + "\r\n"
    )
    with socket.create_connection((url.hostname, url.port), timeout=20) as sock:
        sock.sendall(head.encode() + b'{"names": [' + b'"x", ' * 200)
        answer = b""
        while b"\r\n\r\n" not in answer or not answer.rstrip().endswith(b"}"):
            chunk = sock.recv(65536)  # a timeout here: the server waited for the body
            if not chunk:
                break
            answer += chunk
        assert answer.startswith(f"HTTP/1.1 {status}".encode()), answer[:200]
        assert (
            (b"needs a token" in answer or b"unknown token" in answer)
            if status == 401
            else b"token" in answer
        )
        sock.settimeout(20)
        rest = b""
        while chunk := sock.recv(65536):  # closed by the server: recv returns b""
            rest += chunk
    # and the server goes on answering
    assert call(guarded_server, "GET", "/v1/maps/home", SECRET["reader"]).status_code == 200

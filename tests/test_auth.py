"""Who may do what: every route of a server with a tokens file, with every kind of caller."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
import store_child
from server_process import ServerProcess

from tcsm.schemas.codec import packb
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


# (method, path, scope, request keyword arguments)
ROUTES = [
    ("POST", "/v1/maps", "admin", {"json": {"id": "home-new"}}),
    ("GET", "/v1/maps/home", "read", {}),
    ("DELETE", "/v1/maps/home-doomed", "admin", {}),
    ("POST", "/v1/maps/home/checkpoint", "admin", {}),
    ("POST", "/v1/maps/home/observations", "write", {"content": frame_body(), "headers": MSGPACK}),
    ("GET", "/v1/maps/home/labels", "read", {}),
    ("POST", "/v1/maps/home/labels", "write", {"json": {"names": ["chair"]}}),
    ("GET", "/v1/maps/home/voxels", "read", {}),
    ("GET", "/v1/maps/home/voxel", "read", {"params": {"x": 0, "y": 0, "z": 0}}),
    ("GET", "/v1/maps/home/semantic", "read", {"params": {"label": "chair"}}),
    ("GET", "/v1/maps/home/objects", "read", {}),
    ("GET", "/v1/maps/home/layers", "read", {"params": {"box": "0,0,1,1"}}),
    ("GET", "/v1/maps/home/topdown", "read", {}),
    ("GET", "/v1/maps/home/health", "read", {}),
    ("POST", "/v1/maps/home/los", "read", {"json": {"origins": [[0, 0]], "targets": [[1, 1]]}}),
    ("GET", "/v1/maps/home/export", "read", {"params": {"format": "ply"}}),
    ("POST", "/v1/maps/home/agents/robot-1/pose", "write", {"json": {"T_W_S": np.eye(4).tolist()}}),
    ("GET", "/v1/maps/home/agents", "read", {}),
]
HAS = {"admin": {"admin", "write", "read"}, "reader": {"read"}, "robot-1": {"write"}}


@pytest.fixture(scope="module")
def guarded_server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("auth")
    (folder / "tokens.toml").write_text(TOKENS)
    server = ServerProcess(folder / "tcsm.db", "--tokens-file", str(folder / "tokens.toml"))
    with httpx.Client(base_url=server.url, headers={"authorization": f"Bearer {SECRET['admin']}"}) as admin:
        for map_id in ("home", "lab"):
            assert admin.post("/v1/maps", json={"id": map_id, "voxel_size_m": 0.1}).status_code == 201
            assert admin.post(f"/v1/maps/{map_id}/labels", json={"names": ["wall", "chair", "sofa", "tv", "bed",
                                                                           "plant", "table"]}).status_code == 200
    yield server
    server.stop()


def call(server, method, path, token=None, **kwargs) -> httpx.Response:
    headers = dict(kwargs.pop("headers", {}))
    if token is not None:
        headers["authorization"] = f"Bearer {token}"
    return httpx.request(method, server.url + path, headers=headers, timeout=30, **kwargs)


def prepare(server, path):
    """Each allowed call gets a target that exists (a map to delete, a fresh observation)."""
    if path == "/v1/maps/home-doomed":
        call(server, "POST", "/v1/maps", SECRET["admin"], json={"id": "home-doomed"})
    if path == "/v1/maps":
        call(server, "DELETE", "/v1/maps/home-new", SECRET["admin"])


@pytest.mark.parametrize(("method", "path", "scope", "kwargs"), ROUTES, ids=[f"{m} {p}" for m, p, _, _ in ROUTES])
def test_every_route_checks_the_token_its_scope_and_its_maps(guarded_server, method, path, scope, kwargs):
    missing = call(guarded_server, method, path, **kwargs)
    assert missing.status_code == 401 and "needs a token" in missing.json()["detail"]
    assert missing.headers["www-authenticate"] == "Bearer"
    unknown = call(guarded_server, method, path, "not-a-token-of-this-server", **kwargs)
    assert unknown.status_code == 401 and unknown.json()["detail"] == "unknown token"
    # lab-only has every scope but not the home maps
    elsewhere = call(guarded_server, method, path, SECRET["lab-only"], **kwargs)
    assert elsewhere.status_code == 403 and "does not cover map 'home" in elsewhere.json()["detail"]
    for name, scopes in HAS.items():
        prepare(guarded_server, path)
        response = call(guarded_server, method, path, SECRET[name], **kwargs)
        if scope in scopes:
            assert response.status_code not in (401, 403), (name, response.text)
            assert response.status_code < 500
        else:
            assert response.status_code == 403, (name, response.text)
            assert f"lacks the {scope!r} scope" in response.json()["detail"]


def test_a_write_as_another_agent_is_refused(guarded_server):
    seq_before = call(guarded_server, "GET", "/v1/maps/home", SECRET["admin"]).json()["seq"]
    as_other = call(guarded_server, "POST", "/v1/maps/home/observations", SECRET["robot-1"],
                    content=frame_body("robot-2", 5), headers=MSGPACK)
    assert as_other.status_code == 403 and "writes as agent 'robot-1', not 'robot-2'" in as_other.json()["detail"]
    pose = call(guarded_server, "POST", "/v1/maps/home/agents/robot-2/pose", SECRET["robot-1"],
                json={"T_W_S": np.eye(4).tolist()})
    assert pose.status_code == 403
    assert call(guarded_server, "GET", "/v1/maps/home", SECRET["admin"]).json()["seq"] == seq_before
    # A token that names no agent may write as any.
    assert call(guarded_server, "POST", "/v1/maps/home/observations", SECRET["admin"],
                content=frame_body("robot-2", 6), headers=MSGPACK).status_code == 200


def test_listing_shows_only_the_maps_a_token_covers_and_health_needs_no_token(guarded_server):
    listed = call(guarded_server, "GET", "/v1/maps", SECRET["reader"]).json()["maps"]
    assert {m["id"] for m in listed} <= {"home", "home-new", "home-doomed"} and "home" in {m["id"] for m in listed}
    assert {m["id"] for m in call(guarded_server, "GET", "/v1/maps", SECRET["lab-only"]).json()["maps"]} == {"lab"}
    assert call(guarded_server, "GET", "/v1/maps").status_code == 401
    assert call(guarded_server, "GET", "/healthz").status_code == 200
    assert call(guarded_server, "GET", "/metrics").status_code == 401
    assert call(guarded_server, "GET", "/metrics", SECRET["reader"]).status_code == 200
    assert call(guarded_server, "GET", "/metrics", SECRET["robot-1"]).status_code == 403


def test_metrics_show_only_the_maps_a_token_covers(guarded_server):
    assert call(guarded_server, "POST", "/v1/maps/lab/observations", SECRET["lab-only"],
                content=frame_body("robot-9", 0), headers=MSGPACK).status_code == 200

    def series_maps(secret) -> set[str]:
        text = call(guarded_server, "GET", "/metrics", secret).text
        return {line.split('map="', 1)[1].split('"', 1)[0] for line in text.splitlines() if 'map="' in line}
    everything = series_maps(SECRET["admin"])
    assert {"home", "lab"} <= everything
    assert series_maps(SECRET["reader"]) == {m for m in everything if m.startswith("home")}
    lab_only = call(guarded_server, "GET", "/metrics", SECRET["lab-only"]).text
    assert series_maps(SECRET["lab-only"]) == {"lab"}
    # Its series are all there: the gauges and the ingest it made, and the maps' shared ones.
    for name in ("tcsm_voxels{", "tcsm_seq{", "tcsm_ingest_latency_seconds_count{", "tcsm_request_latency_seconds"):
        assert name in lab_only, name


def test_a_bad_tokens_file_is_refused_with_the_reason(tmp_path):
    path = tmp_path / "tokens.toml"
    for text, reason in [
        ("[[token]]\nsecret = 'short'\nscopes = ['read']\nmaps = ['*']\n", "at least 16 characters"),
        ("[[token]]\nsecret = '0123456789abcdefgh'\nscopes = ['root']\nmaps = ['*']\n", "scopes must be"),
        ("[[token]]\nsecret = '0123456789abcdefgh'\nscopes = ['read']\n", "maps must be"),
        ("nothing = 1\n", "no [[token]] tables"),
        ("[[token\n", "not valid TOML"),
    ]:
        path.write_text(text)
        with pytest.raises(ValueError, match=reason.replace("[", r"\[")):
            load_tokens(path)

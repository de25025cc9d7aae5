"""Hostile strings in every string parameter of every operation (tcsm.schemas.operations), over REST
and over the zenoh bus, against one real server process: never a 5xx, and the server answers on.

Every path parameter (map_id, agent_id) and every query parameter (all of them arrive as strings)
of each REST route, and the map id in the key and every selector parameter of each bus key, is
filled in turn with hypothesis text (unicode digits, newlines, NUL, `../`, `%`, very long) while
the others hold valid values, so each example reaches the code that reads that one parameter.
"""

from __future__ import annotations

import json
import os
import urllib.parse

import httpx
import numpy as np
import pytest
import store_child
import zenoh
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st
from server_process import ServerProcess, free_port

from tcsm.schemas.codec import packb
from tcsm.schemas.operations import OPERATIONS, Operation

MAP = "fuzz"
NAMES = ["wall", "chair", "sofa", "tv_monitor", "bed", "plant", "table"]
# Bounded and repeatable by default; TCSM_FUZZ_EXAMPLES=500 TCSM_FUZZ_RANDOM=1 for a longer, new
# sweep.
EXAMPLES = int(os.environ.get("TCSM_FUZZ_EXAMPLES", "25"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=not os.environ.get("TCSM_FUZZ_RANDOM"),
    suppress_health_check=[HealthCheck.too_slow],
)
# A valid value of each required query parameter (the others keep their defaults).
VALID_PARAMS = {"x": "0", "y": "0", "z": "0", "label": "chair", "box": "-2,-2,2,2"}
POSE = {"T_W_S": np.eye(4).tolist()}

# Tried for every parameter, then EXAMPLES more drawn from HOSTILE.
SPECIALS = [
    "",
    " ",
    "\x00",
    "\n",
    "fuzz\n",
    "fuzz\x00",
    "../",
    "../../etc/passwd",
    "..%2F..%2F",
    "%",
    "%00",
    "%zz",
    "١٢٣",
    "１２",
    "²",
    "½",
    "-0",
    "1e18",
    "-1e18",
    "1e309",
    "nan",
    "-inf",
    "NaN,NaN,NaN",
    "1,2",
    "1,2,3",
    "1,2,3,4",
    "1,2,3,4,5,6",
    "1e18,1e18,1e18,1e18,1e18,1e18",
    "-1e18,-1e18,1e18,1e18",
    ",,,",
    "0x10",
    "1_000",
    "\u202e",
    "💥",
    "chair,chair",
    "*",
    "$*",
    "#",
    "?",
    ";",
    "=",
    "a;b=c",
    "7" * 400,
    "x" * 20_000,
    "1," * 5000,
    "65535",
    "-1",
    "18446744073709551616",
    "True",
    "null",
    "[]",
]
HOSTILE = st.one_of(
    st.text(max_size=40),
    st.text(
        alphabet=st.characters(categories=["Nd", "No", "Zs", "Cc", "Cf", "Po", "Sm"]), max_size=20
    ),
    st.sampled_from(SPECIALS),
)


def with_specials(test):
    for value in SPECIALS:
        test = example(value=value)(test)
    return test


def string_parameters(op: Operation) -> list[str]:
    path_params = [p for p in ("map_id", "agent_id") if op.path and "{" + p + "}" in op.path]
    return path_params + list(op.params.model_fields if op.params else ())


REST_CASES = [
    (op.name, name) for op in OPERATIONS.values() if op.path for name in string_parameters(op)
]
BUS_CASES = [
    (op.name, name)
    for op in OPERATIONS.values()
    if op.key_kind[0] in ("q", "admin", "ingest")
    for name in ["map_id", *(op.params.model_fields if op.params else ())]
]


@pytest.fixture(scope="module")
def fuzzed_server(tmp_path_factory):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = ServerProcess(tmp_path_factory.mktemp("fuzz") / "tcsm.db", "--zenoh-listen", endpoint)
    with httpx.Client(base_url=server.url, timeout=60) as http:
        assert http.post("/v1/maps", json={"id": MAP, "voxel_size_m": 0.1}).status_code == 201
        assert http.post(f"/v1/maps/{MAP}/labels", json={"names": NAMES}).status_code == 200
        for i in range(3):
            response = http.post(
                f"/v1/maps/{MAP}/observations",
                content=packb(store_child.stream_frame(i).to_wire()),
                headers={"content-type": "application/msgpack"},
            )
            assert response.status_code == 200, response.text
        assert http.post(f"/v1/maps/{MAP}/checkpoint").status_code == 200
    server.endpoint = endpoint
    yield server
    server.stop()


@pytest.fixture(scope="module")
def http(fuzzed_server):
    with httpx.Client(base_url=fuzzed_server.url, timeout=60) as client:
        yield client


@pytest.fixture(scope="module")
def session(fuzzed_server):
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([fuzzed_server.endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(config) as opened:
        yield opened


def rest_request(op: Operation, values: dict[str, str]) -> dict:
    """The request of `op` with these parameter values (path ones quoted whole: a `/` stays in the
    parameter), and a valid body where the operation takes one."""
    path = op.path
    for name in ("map_id", "agent_id"):
        path = path.replace(
            "{" + name + "}",
            urllib.parse.quote(values.pop(name, MAP if name == "map_id" else "robot-1"), safe=""),
        )
    request = {"method": op.method, "url": path, "params": values}
    if op.name == "ingest":
        # a retry: changes nothing
        request["content"] = packb(store_child.stream_frame(0).to_wire())
        request["headers"] = {"content-type": "application/msgpack"}
    elif op.name == "pose":
        request["json"] = POSE
    elif op.name == "register_labels":
        request["json"] = {"names": ["chair"]}
    elif op.name == "los":
        request["json"] = {"origins": [[0, 0]], "targets": [[1, 1]]}
    elif op.name == "create_map":
        request["json"] = {"id": "fuzz-created"}
    return request


@pytest.mark.parametrize(("name", "parameter"), REST_CASES, ids=[f"{n}-{p}" for n, p in REST_CASES])
@FUZZ
@with_specials
@given(value=HOSTILE)
def test_no_rest_parameter_gets_a_5xx(http, name, parameter, value):
    op = OPERATIONS[name]
    values = {
        p: VALID_PARAMS[p]
        for p in (op.params.model_fields if op.params else ())
        if p in VALID_PARAMS
    }
    values[parameter] = value
    if op.name == "delete_map" and parameter == "map_id":
        assume(value != MAP)
    with http.stream(**rest_request(op, values)) as response:  # a stream: /events never ends
        status = response.status_code
        detail = response.read()[:300] if status >= 500 else b""
    assert status < 500, (name, parameter, value[:100], status, detail)


def bus_key(op: Operation, map_id: str) -> str:
    kind, what = op.key_kind
    return f"tcsm/{map_id}/ingest" if kind == "ingest" else f"tcsm/{map_id}/{kind}/{what}"


@pytest.mark.parametrize(("name", "parameter"), BUS_CASES, ids=[f"{n}-{p}" for n, p in BUS_CASES])
@FUZZ
@with_specials
@given(value=HOSTILE)
def test_no_bus_parameter_gets_a_500(session, name, parameter, value):
    op = OPERATIONS[name]
    params = {
        p: VALID_PARAMS[p]
        for p in (op.params.model_fields if op.params else ())
        if p in VALID_PARAMS
    }
    map_id = MAP
    if parameter == "map_id":
        assume(op.name != "delete_map" or value != MAP)
        map_id = value
    else:
        params[parameter] = value
    try:
        selector = zenoh.Selector(bus_key(op, map_id), params)
    except zenoh.ZError:
        # not a key expression (a chunk of `*`, `$`, `#`, `?`, empty): zenoh sends nothing
        assume(False)
    payload = None
    if op.name == "ingest":
        payload = packb(store_child.stream_frame(0).to_wire())
    elif op.name == "register_labels":
        payload = packb({"names": ["chair"]})
    elif op.name == "los":
        payload = packb({"origins": [[0, 0]], "targets": [[1, 1]]})
    options = {"timeout": 30.0} | ({"payload": payload} if payload is not None else {})
    for reply in session.get(selector, **options):
        if reply.err is not None:
            error = json.loads(reply.err.payload.to_bytes())
            assert error["status"] < 500, (name, parameter, value[:100], error)


def test_the_server_answers_on_after_the_fuzzing(http, session):
    assert http.get(f"/v1/maps/{MAP}").json()["seq"] == 3
    replies = list(
        session.get(zenoh.Selector(f"tcsm/{MAP}/q/stats", {"accept": "json"}), timeout=30)
    )
    assert json.loads(replies[0].ok.payload.to_bytes())["seq"] == 3

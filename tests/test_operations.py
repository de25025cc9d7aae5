"""The operation table (tcsm.schemas.operations) against what serves and calls it: the REST app's
routes and OpenAPI schema, the bus's handlers, the zenoh key space and MapClient, each checked
both ways (nothing the table lacks, nothing of the table missing)."""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path

import pytest
from fastapi import routing
from fastapi.routing import APIRoute

from tcsm.client import MapClient
from tcsm.schemas import api, keys
from tcsm.schemas.operations import BY_ROUTE, BY_ZENOH, OPERATIONS
from tcsm.server.app import create_app
from tcsm.server.bus import HANDLERS

ROOT = Path(__file__).resolve().parent.parent
OPENAPI = create_app().openapi()
ROUTED = [op for op in OPERATIONS.values() if op.path]
# MapClient's argument names where they differ from the query parameters they become.
CLIENT_NAMES = {"near_W": "near", "agent_xy_W": "agent"}


def documented_routes() -> list[tuple[str, str, APIRoute]]:
    """(method, path, route) of every route the app serves and documents."""
    served = create_app().routes
    # Recent FastAPI keeps included routers as such; iter_route_contexts (what its OpenAPI reads)
    # flattens them.
    contexts = (
        routing.iter_route_contexts(served) if hasattr(routing, "iter_route_contexts") else served
    )
    found = []
    for context in contexts:
        route = getattr(context, "original_route", context)
        if isinstance(route, APIRoute) and route.include_in_schema:
            found += [(method, context.path, route) for method in context.methods]
    return found


def test_the_table_is_consistent():
    assert len({op.name for op in OPERATIONS.values()}) == len(OPERATIONS)
    assert len(BY_ROUTE) == len(ROUTED), "two operations share a route"
    assert len(BY_ZENOH) == sum(op.zenoh is not None for op in OPERATIONS.values()), (
        "two operations share a key"
    )
    for op in OPERATIONS.values():
        assert op.path or op.zenoh, f"{op.name} is offered nowhere"
        assert (op.method is None) == (op.path is None), op.name
        assert op.key_kind[0] in ("q", "admin", "ingest", "put", "maps", ""), op.name
        assert (op.body == "json") <= (op.body_model is not None), (
            f"{op.name}: a JSON body needs its model"
        )
        # A write's input is its body; a DELETE has none, so it names what it deletes in its query
        # (a label's name may hold any character: not a path segment).
        assert (op.params is None) or op.method in ("GET", "DELETE"), (
            f"{op.name}: query parameters on a {op.method}"
        )


def test_every_route_is_an_operation_of_the_table_and_every_operation_has_its_route():
    routes = documented_routes()
    served = set()
    assert len(routes) >= len(ROUTED)
    for method, path, route in routes:
        op = BY_ROUTE.get((method, path))
        assert op is not None, (
            f"{method} {path} is served but is no operation of tcsm.schemas.operations"
        )
        served.add(op.name)
        assert route.status_code in (None, op.status) and (route.status_code or 200) == op.status, (
            f"{op.name}: the route answers {route.status_code}, the table says {op.status}"
        )
        assert route.response_model == op.answer, (
            f"{op.name}: the route's answer model is {route.response_model}, the table says "
            f"{op.answer}"
        )
    missing = {op.name for op in ROUTED} - served
    assert not missing, f"operations of the table without their REST route: {sorted(missing)}"


@pytest.mark.parametrize("op", ROUTED, ids=lambda op: op.name)
def test_the_openapi_schema_says_what_the_table_says(op):
    documented = OPENAPI["paths"].get(op.path, {}).get(op.method.lower())
    assert documented is not None, f"OpenAPI has no {op.method} {op.path}"
    parameters = {p["name"]: p for p in documented.get("parameters", [])}
    path_names = set(re.findall(r"{(\w+)}", op.path))
    assert {n for n, p in parameters.items() if p["in"] == "path"} == path_names, op.name
    query = {n: p for n, p in parameters.items() if p["in"] == "query"}
    fields = op.params.model_fields if op.params else {}
    assert set(query) == set(fields), (
        f"{op.name}: OpenAPI's query parameters {sorted(query)}, the table's model {sorted(fields)}"
    )
    for name, field in fields.items():
        assert query[name]["required"] == field.is_required(), f"{op.name}: {name} required?"
        if not field.is_required():
            assert query[name]["schema"].get("default") == field.default, (
                f"{op.name}: OpenAPI says {name} defaults to "
                f"{query[name]['schema'].get('default')!r}, the table's model {field.default!r}"
            )
    assert str(op.status) in documented["responses"], f"{op.name}: no {op.status} answer documented"
    body = documented.get("requestBody")
    assert (body is not None) == (op.body is not None), f"{op.name}: a body or not?"
    if op.body == "wire":
        assert {"application/json", "application/msgpack"} <= set(body["content"]), op.name
    elif op.body == "json":
        schema = body["content"]["application/json"]["schema"]
        assert schema.get("$ref", "").endswith(f"/{op.body_model.__name__}"), (
            f"{op.name}: body is not {op.body_model}"
        )


def test_the_bus_answers_every_query_key_of_the_table_and_nothing_else():
    queried = {
        op.name for op in OPERATIONS.values() if op.key_kind[0] in ("q", "admin", "ingest", "maps")
    }
    assert set(HANDLERS) == queried, (
        f"the bus's handlers and the table's query keys differ: {sorted(set(HANDLERS) ^ queried)}"
    )
    assert keys.QUERIES == tuple(
        op.key_kind[1] for op in OPERATIONS.values() if op.key_kind[0] == "q"
    )
    assert keys.ADMIN_OPS == tuple(
        op.key_kind[1] for op in OPERATIONS.values() if op.key_kind[0] == "admin"
    )
    declared = keys.owner_keys("*")
    assert {declared["queries"], declared["admin"], declared["ingest"]} == {
        "tcsm/*/q/*",
        "tcsm/*/admin/*",
        "tcsm/*/ingest",
    }
    # put:pose
    assert keys.pose("m", "a").replace("/m/", "/*/").replace("/a/", "/*/") == declared["poses"]


def client_calls() -> dict[str, tuple[str, set[str]]]:
    """MapClient's method -> (the operation it calls, the query parameters it sends), from its
    source."""
    source = (ROOT / "client" / "map_client.py").read_text()
    (cls,) = [
        n for n in ast.parse(source).body if isinstance(n, ast.ClassDef) and n.name == "MapClient"
    ]
    calls = {}
    for method in (n for n in cls.body if isinstance(n, ast.FunctionDef)):
        sent: set[str] = set()
        for node in ast.walk(method):
            if isinstance(node, ast.Dict) and any(
                isinstance(t, ast.Name) and t.id == "params" for t in _assigned_to(method, node)
            ):
                sent |= {k.value for k in node.keys if isinstance(k, ast.Constant)}
            if (
                isinstance(node, ast.keyword)
                and node.arg == "params"
                and isinstance(node.value, ast.Dict)
            ):
                sent |= {k.value for k in node.value.keys if isinstance(k, ast.Constant)}
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "call"
                and node.args
                and isinstance(node.args[0], ast.Constant)
            ):
                calls[method.name] = (node.args[0].value, sent)
    return calls


def _assigned_to(function: ast.FunctionDef, value: ast.AST) -> list[ast.AST]:
    return [
        t
        for n in ast.walk(function)
        if isinstance(n, ast.Assign) and n.value is value
        for t in n.targets
    ]


def test_the_client_calls_every_operation_the_bus_offers_with_the_tables_parameters_and_defaults():
    calls = client_calls()
    called = {name for name, _ in calls.values()}
    assert called <= set(OPERATIONS), (
        f"MapClient calls operations the table lacks: {sorted(called - set(OPERATIONS))}"
    )
    offered = {op.name for op in OPERATIONS.values() if op.zenoh}
    assert called == offered, f"MapClient misses (or adds) operations: {sorted(called ^ offered)}"
    for method_name, (op_name, sent) in calls.items():
        model = OPERATIONS[op_name].params
        fields = model.model_fields if model else {}
        assert sent <= set(fields), (
            f"MapClient.{method_name} sends {sorted(sent - set(fields))}, unknown to {op_name}"
        )
        required = {n for n, f in fields.items() if f.is_required()}
        assert required <= sent, f"MapClient.{method_name} never sends {sorted(required - sent)}"
        for name, parameter in inspect.signature(
            getattr(MapClient, method_name)
        ).parameters.items():
            field = CLIENT_NAMES.get(name, name)
            if parameter.default is inspect.Parameter.empty or field not in fields:
                continue
            default = parameter.default
            if isinstance(default, tuple):  # sent comma-separated
                default = ",".join(map(str, default)) or None
            assert default == fields[field].default, (
                f"MapClient.{method_name}({name}={parameter.default!r}) but {op_name}'s {field} "
                f"defaults to {fields[field].default!r}"
            )
    # create_map's settings are the body model's.
    for name, parameter in inspect.signature(MapClient.create_map).parameters.items():
        if parameter.default is not inspect.Parameter.empty:
            assert parameter.default == api.MapCreate.model_fields[name].default, name

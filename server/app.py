"""The REST map service: a FastAPI app over one store (`create_app`), served by `tcsm serve`.

Each route's method, path, status and answer model come from the operation table
(`tcsm.schemas.operations`, through `tcsm.server.operations.route`), and a route with query
parameters reads them into the table's model for it. Handlers only decode, validate and hand
work to the MapService (`tcsm.server.service`), whose store applies writes in its writer thread
and runs queries under each map's lock. Every answer
that reflects map state carries the seq it reflects (in the body, and for exports in the
`X-TCSM-Seq` header). Array-bearing answers come as msgpack when the request says
`Accept: application/msgpack`, as JSON (arrays as base64, `tcsm.schemas.codec`) otherwise.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import re
import shutil
import tempfile
import time
from importlib.metadata import version
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.routing import APIRoute
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel
from pydantic.json_schema import models_json_schema
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from tcsm.schemas import api
from tcsm.schemas.codec import CodecError, encode_answer
from tcsm.schemas.operations import OPERATIONS
from tcsm.server.auth import AuthError, Authority, Token, load_tokens
from tcsm.server.dashboard import EventHub, page_router
from tcsm.server.metrics import Metrics
from tcsm.server.operations import describe, read_body, route
from tcsm.server.service import MapService, ServiceError, body_too_large
from tcsm.server.settings import ServerSettings
from tcsm.server.store import Store
from tcsm.server.warmup import warm_kernels

log = logging.getLogger("tcsm.server")
MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
ERRORS = {
    status: {"model": api.ErrorPublic} for status in (400, 401, 403, 404, 409, 413, 415, 422, 503)
}


# ---------------------------------------------------------------------- encoding
def wants_msgpack(request: Request) -> bool:
    accept = request.headers.get("accept", "")
    return any(t in accept for t in MSGPACK_TYPES)


def answer(request: Request, body: Any, status_code: int = 200) -> Response:
    """Encode an answer (a pydantic model or a wire tree) as msgpack or JSON."""
    as_msgpack = wants_msgpack(request)
    return Response(
        encode_answer(body, as_msgpack=as_msgpack),
        status_code=status_code,
        media_type="application/msgpack" if as_msgpack else "application/json",
    )


def error_response(status: int, message: str) -> JSONResponse:
    return JSONResponse({"detail": message}, status_code=status)


class BodyLimit:
    """ASGI middleware: a request body over `limit` bytes gets 413, whether or not it declares its
    length (a chunked body is counted as it arrives and cut off at the limit)."""

    def __init__(self, app, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        message = body_too_large(self.limit)
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    too_big = int(value) > self.limit
                except ValueError:
                    too_big = False
                if too_big:
                    return await error_response(413, message)(scope, receive, send)
        received = 0

        async def limited_receive():
            nonlocal received
            event = await receive()
            if event["type"] == "http.request":
                received += len(event.get("body", b""))
                if received > self.limit:
                    raise HTTPException(413, message)
            return event

        return await self.app(scope, limited_receive, send)


class AuthFirst:
    """ASGI middleware: a request to an operation of the table (`tcsm.schemas.operations`) is
    authenticated, and its scope checked on the path's map, before anything reads its body: a
    caller without a valid token gets its 401 (or 403) at once, and its connection is closed
    with the body unread, so a large or slow body costs the server nothing. The routes check
    again (the map of a body, the agent of a token): this check only comes first."""

    def __init__(self, app, authority: Authority) -> None:
        self.app = app
        self.authority = authority
        self.routes = [
            (
                op.method,
                re.compile(
                    "^"
                    + re.escape(op.path)
                    .replace(r"\{map_id\}", "(?P<map_id>[^/]+)")
                    .replace(r"\{agent_id\}", "[^/]+")
                    + "$"
                ),
                op.scope,
            )
            for op in OPERATIONS.values()
            if op.method is not None
        ]

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or not self.authority.enabled:
            return await self.app(scope, receive, send)
        needed = next(
            (
                (pattern.match(scope["path"]), op_scope)
                for method, pattern, op_scope in self.routes
                if method == scope["method"] and pattern.match(scope["path"])
            ),
            None,
        )
        if needed is None or needed[1] is None:
            return await self.app(scope, receive, send)
        match, op_scope = needed
        authorization = next((v for k, v in scope["headers"] if k == b"authorization"), None)
        try:
            token = self.authority.identify(authorization)
            self.authority.check(token, op_scope, match.groupdict().get("map_id"))
        except AuthError as error:
            response = error_response(error.status, error.message)
            if error.status == 401:
                response.headers["WWW-Authenticate"] = "Bearer"
            # the body stays unread: no keep-alive after it
            response.headers["Connection"] = "close"
            return await response(scope, receive, send)
        return await self.app(scope, receive, send)


def host_name(header: str) -> str:
    """A Host header's name, lowercase, without its port ("[::1]:8000" -> "::1")."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[1:].partition("]")[0]
    return header.rpartition(":")[0] if header.count(":") == 1 else header


class HostCheck:
    """ASGI middleware: 400 for a Host the server does not answer to (settings.accepted_hosts), so
    that a web page cannot reach a tokenless loopback server through a name of its own rebound to
    127.0.0.1 (DNS rebinding). A request without Host (HTTP/1.0) comes from no browser; it passes.
    """

    def __init__(self, app, accepted: frozenset[str] | None) -> None:
        self.app = app
        self.accepted = accepted

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or self.accepted is None:
            return await self.app(scope, receive, send)
        host = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"host"), None)
        if host is not None and host_name(host) not in self.accepted:
            message = (
                f"this server does not answer to Host {host[:100]!r}; it answers to "
                f"{', '.join(sorted(self.accepted))} (setting allowed_hosts)"
            )
            return await error_response(400, message)(scope, receive, send)
        return await self.app(scope, receive, send)


class RequestTimer:
    """ASGI middleware: request latency per route template, for /metrics (once the lifespan has
    made them)."""

    def __init__(self, app, owner: FastAPI) -> None:
        self.app = app
        self.owner = owner

    async def __call__(self, scope, receive, send):
        metrics = getattr(self.owner.state, "metrics", None)
        if scope["type"] != "http" or metrics is None:
            return await self.app(scope, receive, send)
        started = time.perf_counter()
        try:
            await self.app(scope, receive, send)
        finally:
            path = getattr(scope.get("route"), "path", "unmatched")
            seconds = time.perf_counter() - started
            metrics.request_latency.labels(scope["method"], path).observe(seconds)
            map_id = scope.get("path_params", {}).get("map_id")
            if map_id and scope["method"] == "GET" and not path.endswith("/events"):
                metrics.queried(map_id, seconds)


async def receive_body(request: Request, what: str) -> tuple[bytes, str]:
    """The request body and its form ("msgpack" or "json"; 415 for other types)."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media not in MSGPACK_TYPES and media != "application/json":
        raise ServiceError(
            f"{what} must be sent as application/msgpack or application/json, "
            f"not {media or 'no content type'!r}",
            415,
        )
    return await request.body(), "msgpack" if media in MSGPACK_TYPES else "json"


def decode_tree(service: MapService, body: bytes, form: str, what: str) -> Any:
    """The body as a wire tree (413 over the body limits, 400 if it does not decode); in a worker
    thread, never on the event loop."""
    try:
        return service.decode_body(body, form)
    except CodecError as error:
        kind = "JSON" if form == "json" else "msgpack"
        raise ServiceError(
            f"the body is not a valid {kind} {what.split(' ', 1)[1]}: {error}", 400
        ) from None


async def decode_body(request: Request, what: str) -> Any:
    """The request body as a wire tree (`receive_body`, then `decode_tree` in a worker thread: the
    event loop answers other requests meanwhile)."""
    body, form = await receive_body(request, what)
    return await run_in_threadpool(decode_tree, request.app.state.service, body, form, what)


class JsonOffTheLoop(APIRoute):
    """A route whose body FastAPI reads into a pydantic model gets its JSON checked against the
    body limits and parsed in a worker thread, and FastAPI uses that parse (Starlette's
    `Request.json()` keeps it in `_json`): FastAPI's own parse is json.loads on the event loop,
    where a large body of empty lists stops every other request while it expands."""

    def get_route_handler(self):
        handler = super().get_route_handler()

        async def parse_off_the_loop(request: Request) -> Response:
            media = (
                request.headers.get("content-type", "application/json")
                .split(";")[0]
                .strip()
                .lower()
            )
            if self.body_field is not None and (
                media == "application/json" or media.endswith("+json")
            ):
                body = await request.body()
                if body:
                    request.app.state.service.check_json_body(body)
                    # FastAPI parses it again and says why
                    with contextlib.suppress(ValueError, RecursionError):
                        request._json = await run_in_threadpool(json.loads, body)
            return await handler(request)

        return parse_off_the_loop


def body_schema(model: type[BaseModel], description: str) -> dict:
    """OpenAPI for a body read by hand, in msgpack or JSON."""
    schema = model.model_json_schema()
    return {
        "requestBody": {
            "required": True,
            "description": description,
            "content": {t: {"schema": schema} for t in ("application/json", "application/msgpack")},
        }
    }


# ---------------------------------------------------------------------- dependencies
def get_service(request: Request) -> MapService:
    return request.app.state.service


def get_caller(
    request: Request, authorization: Annotated[str | None, Header(include_in_schema=False)] = None
) -> Token | None:
    return request.app.state.authority.identify(authorization)


ServiceDep = Annotated[MapService, Depends(get_service)]
CallerDep = Annotated[Token | None, Depends(get_caller)]


def allowed(scope: str):
    """A dependency: the path's map id is valid and the caller may use `scope` on it."""

    def check(request: Request, map_id: str, caller: CallerDep) -> str:
        try:
            api.check_id(map_id)
        except ValueError as error:
            raise ServiceError(str(error), 422) from None
        request.app.state.authority.check(caller, scope, map_id)
        return map_id

    return check


ReadMap = Annotated[str, Depends(allowed("read"))]
WriteMap = Annotated[str, Depends(allowed("write"))]
AdminMap = Annotated[str, Depends(allowed("admin"))]


# ---------------------------------------------------------------------- routes
maps_router = APIRouter(
    prefix="/v1/maps", tags=["maps"], responses=ERRORS, route_class=JsonOffTheLoop
)
observations_router = APIRouter(
    prefix="/v1/maps/{map_id}", tags=["observations"], responses=ERRORS, route_class=JsonOffTheLoop
)
queries_router = APIRouter(
    prefix="/v1/maps/{map_id}", tags=["queries"], responses=ERRORS, route_class=JsonOffTheLoop
)
agents_router = APIRouter(
    prefix="/v1/maps/{map_id}", tags=["agents"], responses=ERRORS, route_class=JsonOffTheLoop
)


@route(maps_router, "create_map")
def create_map(request: Request, spec: api.MapCreate, service: ServiceDep, caller: CallerDep):
    """Create a map; its voxel size, rule, gamma and max_classes are fixed for its life.

    The body: `{id, voxel_size_m, rule, gamma, max_classes, free_space, depth_edge_ratio}` (ids:
    1-128 letters, digits, `-`, `_`, `.`)."""
    request.app.state.authority.check(caller, "admin", spec.id)
    return answer(request, service.create_map(spec), 201)


@route(maps_router, "list_maps")
def list_maps(request: Request, service: ServiceDep, caller: CallerDep):
    """Every map the caller's token covers, with settings and statistics."""
    request.app.state.authority.check(caller, "read")
    infos = []
    for map_id in service.map_ids():
        if caller is None or caller.covers(map_id):
            with contextlib.suppress(ServiceError):  # deleted while we listed
                infos.append(service.map_info(map_id))
    return answer(request, api.MapList(maps=infos))


@route(maps_router, "stats")
def get_map(request: Request, map_id: ReadMap, service: ServiceDep):
    """One map's settings and statistics at its current seq.

    One map: settings, seq, checkpoint seq, voxels, blocks, memory, labels, agents, observations,
    queue depth, voxels per label."""
    return answer(request, service.map_info(map_id))


@route(maps_router, "delete_map")
def delete_map(map_id: AdminMap, service: ServiceDep):
    """Delete a map and everything stored of it."""
    service.delete_map(map_id)
    return Response(status_code=204)


@route(maps_router, "checkpoint")
def checkpoint_map(request: Request, map_id: AdminMap, service: ServiceDep):
    """Checkpoint the map now: changed blocks, objects and poses written, the log trimmed."""
    return answer(request, service.checkpoint(map_id))


# The observation body is read by hand (msgpack or JSON, a frame or voxels): its schema is the two
# wire models of tcsm.schemas.api, put into the description's components by `openapi` below.
WIRE_MODELS = (api.FrameObservation, api.VoxelsObservation)
OBSERVATION_BODY = {
    "requestBody": {
        "required": True,
        "description": "A frame or a voxel observation (docs/MAP.md, Wire format), as msgpack "
        "(arrays' data as raw bytes) or JSON (arrays' data as base64).",
        "content": {
            t: {
                "schema": {
                    "oneOf": [{"$ref": f"#/components/schemas/{m.__name__}"} for m in WIRE_MODELS],
                    "discriminator": {
                        "propertyName": "kind",
                        "mapping": {
                            "frame": "#/components/schemas/FrameObservation",
                            "voxels": "#/components/schemas/VoxelsObservation",
                        },
                    },
                }
            }
            for t in ("application/msgpack", "application/json")
        },
    }
}


def openapi_description(app: FastAPI) -> dict:
    """FastAPI's description, plus what it cannot see: the wire models of the observation body,
    the bearer scheme (optional: a server without a tokens file asks for none), and msgpack as a
    second form of every answer (sent when the request's Accept asks for it)."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes
    )
    _, definitions = models_json_schema(
        [(m, "validation") for m in WIRE_MODELS], ref_template="#/components/schemas/{model}"
    )
    components = schema.setdefault("components", {})
    components.setdefault("schemas", {}).update(definitions["$defs"])
    components["securitySchemes"] = {
        "bearer": {
            "type": "http",
            "scheme": "bearer",
            "description": "an access token of the server's tokens file (docs/SERVER.md: Access); "
            "none without one",
        }
    }
    schema["security"] = [{}, {"bearer": []}]
    for item in schema["paths"].values():
        for operation in item.values():
            for code, response in operation.get("responses", {}).items():
                content = response.get("content", {})
                if code.startswith("2") and "application/json" in content:
                    content.setdefault(
                        "application/msgpack",
                        {
                            "schema": content["application/json"].get("schema", {}),
                            "example": "the same answer as msgpack (arrays' data as raw bytes), "
                            "with Accept: application/msgpack",
                        },
                    )
    app.openapi_schema = schema
    return schema


@route(observations_router, "ingest", openapi_extra=OBSERVATION_BODY)
async def post_observation(
    request: Request, map_id: WriteMap, service: ServiceDep, caller: CallerDep
):
    """Ingest a frame or voxel observation; answers with its seq once it is durable. Retrying
    with the same (agent_id, agent_seq) is harmless: the answer says duplicate."""
    received = time.perf_counter()
    body, form = await receive_body(request, "an observation")
    authority = request.app.state.authority

    def decode_and_ingest():
        # One hop to a worker thread for both: a 1.5 MB frame's request handed its tree back to
        # the event loop and out to a worker again, twice the waits for a thread and the loop.
        tree = decode_tree(service, body, form, "an observation")
        if caller is not None and caller.agent is not None:
            agent_id = tree.get("agent_id") if isinstance(tree, dict) else None
            authority.check_agent(caller, agent_id)
        started = time.perf_counter()
        return started, *service.ingest(map_id, tree)

    metrics: Metrics = request.app.state.metrics
    started, ack, timing = await run_in_threadpool(decode_and_ingest)
    metrics.observed(map_id, time.perf_counter() - started, ack.duplicate)
    response = answer(request, ack)
    # Where the time went, for the browser's and the bench's eyes (W3C Server-Timing).
    response.headers["Server-Timing"] = (
        f"receive;dur={(started - received) * 1e3:.2f}, reduce;dur={timing.reduce_s * 1e3:.2f}, "
        f"commit;dur={timing.commit_s * 1e3:.2f}"
    )
    return response


@route(observations_router, "labels")
def get_labels(request: Request, map_id: ReadMap, service: ServiceDep):
    """The map's label vocabulary: class id -> name."""
    return answer(request, service.labels(map_id))


@route(observations_router, "register_labels")
def post_labels(request: Request, map_id: WriteMap, names: api.LabelsCreate, service: ServiceDep):
    """Register label names (open vocabulary); existing names keep their ids.

    Register names `{names: [...]}` (at most `max_labels` per map: 409 beyond)."""
    return answer(request, service.register_labels(map_id, names.names))


@route(observations_router, "retire_label")
def delete_label(
    request: Request,
    map_id: AdminMap,
    service: ServiceDep,
    query: Annotated[api.RetireLabelQuery, Query()],
):
    """Retire a label no voxel holds as its label (409 if some do): its name is forgotten and its
    class id never given again; the labels that remain.

    Retire the label `name=`: only one no voxel holds as its label (409 says how many do); its name
    is forgotten and its class id never given again."""
    return answer(request, service.retire_label(map_id, query.name))


@route(queries_router, "voxels")
def get_voxels(
    request: Request,
    map_id: ReadMap,
    service: ServiceDep,
    query: Annotated[api.VoxelsQuery, Query()],
):
    """Voxels in a box, of a label, above a confidence or changed after a seq (bounded in size).

    Voxels filtered by `box=x0,y0,z0,x1,y1,z1`, `label`, `min_confidence`, `since_seq` (with it,
    also `removed`: the voxels free space removed after it); `fields` picks the arrays from `index`,
    `label`, `confidence`, `hits`, `last_seq` (default the first three); more than
    `max_query_voxels` is a 422 that says so."""
    return answer(request, service.voxels(map_id, query))


@route(queries_router, "voxel")
def get_voxel(
    request: Request,
    map_id: ReadMap,
    service: ServiceDep,
    query: Annotated[api.VoxelQuery, Query()],
):
    """The full class -> confidence dictionary of the voxel holding the point (x, y, z)."""
    return answer(request, service.voxel(map_id, (query.x, query.y, query.z)))


@route(queries_router, "semantic")
def get_semantic(
    request: Request,
    map_id: ReadMap,
    service: ServiceDep,
    query: Annotated[api.SemanticQuery, Query()],
):
    """The semantic point cloud of one class: voxel centres and confidences.

    `?label=`: the semantic point cloud (`points_W`, `confidence`, `index`), with `min_confidence`,
    `box`."""
    return answer(request, service.semantic(map_id, query))


@route(queries_router, "objects")
def get_objects(
    request: Request,
    map_id: ReadMap,
    service: ServiceDep,
    query: Annotated[api.ObjectsQuery, Query()],
):
    """Objects (connected components of one class) as the map is now, optionally near a point.

    Objects as the map is now: connected components of one class with centroid, box, confidences,
    voxels, first seen seq, last seen seq (the last *confirmation*: the last observation that hit
    one of its voxels; free space never counts), agents; `label`, `near=x,y,z` (sorts by distance),
    `radius_m`, `seen_since_seq` (only objects confirmed after it), `min_voxels` (only objects of at
    least that many voxels; the agent takes 30 at `min_confidence` 0.5,
    `tcsm.schemas.api.AGENT_OBJECT_MIN_VOXELS`), `structure` (`true`: also the labels named wall,
    floor or ceiling, which are structure, not objects, and left out unless asked for or named by
    `label`), `min_confidence` (0.3: the inventory the store keeps up to date from the blocks that
    changed; at another, computed from scratch from at most `max_query_voxels` voxels, a 422
    beyond)."""
    return answer(request, service.objects(map_id, query))


@route(queries_router, "nearest")
def get_nearest(
    request: Request,
    map_id: ReadMap,
    service: ServiceDep,
    query: Annotated[api.NearestQuery, Query()],
):
    """The objects of a class nearest a point: by the walk over the navigable layer where there is
    one, else by the straight line.

    The objects of `label` nearest `near=x,y[,z]`, nearest first (`limit`, 5): by the walk over the
    navigable layer (8-connected, from the navigable cell nearest `near` within `seed_radius_m`) to
    a cell within `reach_m` (1.0) of the object's box from above with no wall between, `distance_by`
    `path`; where the layers hold no such walk (within `detour_m`, 10, of the box around the start
    and the objects), by the straight line to its centroid, `distance_by` `straight`. The objects an
    agent considers (`min_confidence` 0.5, `min_voxels` 30); the height profile as `layers`'. One
    answer for agents and the dashboard."""
    return answer(request, service.nearest(map_id, query))


@route(queries_router, "layers")
def get_layers(
    request: Request,
    map_id: ReadMap,
    service: ServiceDep,
    query: Annotated[api.LayersQuery, Query()],
):
    """The planner's bird's-eye layers for a box: navigable, obstacle, wall, frontier, explored.

    Bird's-eye grids for `box=x0,y0,x1,y1`: `navigable`, `obstacle`, `wall`, `frontier`, `explored`,
    `floor`, and `best_confidence` per label in `classes=`; height profile `floor_z_m` (0),
    `step_height_m` (0.2), `agent_height_m` (0.88), `wall_min_height_m` (1.5), `wall_labels`
    (`wall`); with `agent=x,y`, navigable only where the agent can reach (seeded within
    `seed_radius_m`, 1.5)."""
    return answer(request, service.layers(map_id, query))


@route(
    queries_router,
    "los",
    openapi_extra=body_schema(
        api.LosRequest,
        "A line-of-sight request, as JSON or as "
        "msgpack (where origins and targets may be (N, 2|3) arrays).",
    ),
)
async def post_los(request: Request, map_id: ReadMap, service: ServiceDep):
    """Line of sight: pairwise (origins x targets) or the viewshed of targets (BLOS's proxy region).

    Line of sight: `{"origins": [...], "targets": [...]}` -> `clear` (N x M bool), `dims` `2d`
    (walls) or `3d` (occupied voxels); or `{"form": "viewshed", "targets": [...], "range_m": 3}` ->
    the `visible` grid of cells that see a target (BLOS's proxy region; intersect it with
    `navigable`); as JSON, or msgpack with `origins` and `targets` as (N, 2 or 3) arrays ; the
    walks' cost (pairs x cells across, or viewshed rays x range cells) is checked before they run:
    beyond 2e8 cell steps a 422 says to ask for less."""
    tree = await decode_body(request, "a line-of-sight request")
    return answer(
        request, await run_in_threadpool(service.los, map_id, read_body(OPERATIONS["los"], tree))
    )


@route(queries_router, "export", responses={200: {"content": {"application/octet-stream": {}}}})
def export_map(map_id: ReadMap, service: ServiceDep, query: Annotated[api.ExportQuery, Query()]):
    """The map as binary PLY (voxel centres, label, confidence, colour) or a one-map SQLite file.

    `?format=ply` or `sqlite`: the map as a file."""
    directory = Path(tempfile.mkdtemp(prefix="tcsm-export-"))
    try:
        path, seq = service.export(map_id, query.format, directory)
    except BaseException:
        shutil.rmtree(directory, ignore_errors=True)
        raise
    return FileResponse(
        path,
        filename=f"{map_id}.{query.format}",
        media_type="application/octet-stream",
        headers={"X-TCSM-Seq": str(seq)},
        background=BackgroundTask(shutil.rmtree, directory, ignore_errors=True),
    )


@route(agents_router, "pose")
def post_pose(
    request: Request,
    map_id: WriteMap,
    agent_id: str,
    pose: api.PoseCreate,
    service: ServiceDep,
    caller: CallerDep,
):
    """An agent's pose heartbeat (kept in memory, saved at checkpoints).

    A pose heartbeat: `{T_W_S}` (4x4) or `{translation, quaternion_xyzw}`, `stamp_s`."""
    request.app.state.authority.check_agent(caller, agent_id)
    return answer(request, service.set_pose(map_id, agent_id, pose))


@route(agents_router, "agents")
def get_agents(request: Request, map_id: ReadMap, service: ServiceDep):
    """Every agent of the map: last pose, last seen, observation count.

    Every agent: last pose (from its frames and pose heartbeats), last seen, observations, last seq,
    `trail_W` (its last 300 positions, kept with its pose at checkpoints and at shutdown: a restart
    keeps them)."""
    return answer(request, service.agents(map_id))


health_router = APIRouter(tags=["service"])


@route(health_router, "healthz")
def healthz(request: Request, service: ServiceDep):
    """Liveness: the server is up and its store answers (no token needed).

    Liveness."""
    return answer(
        request,
        api.Health(
            status="ok",
            maps=len(service.map_ids()),
            version=version("tcsm"),
            server_key=service.signer.public_key,
        ),
    )


@route(health_router, "metrics", responses={200: {"content": {"text/plain": {}}}})
def metrics(request: Request, caller: CallerDep):
    """Prometheus metrics: ingest and request latency, queue depth, voxels, observations per second
    (with tokens: a read token's, of the maps it covers).

    Prometheus: `tcsm_ingest_latency_seconds`, `tcsm_request_latency_seconds` (per route),
    `tcsm_queue_depth`, `tcsm_voxels`, `tcsm_seq`, `tcsm_observations_per_second`,
    `tcsm_observations_total`; where ingests spend their time, summed since the start (two
    scrapes apart, their differences give each stage's mean): `tcsm_ingest_stage_seconds_total`
    (stage `reduce`: decoding, validating, reducing; `wait`: for the writer), `tcsm_ingests_total`,
    `tcsm_writer_seconds_total` (stage `log`, `commit`: the fsync, `apply`),
    `tcsm_writer_observations_total`, `tcsm_writer_commits_total` (their ratio: observations per
    group commit), `tcsm_writer_commit_seconds` (a histogram of the ingest commits' durations:
    every acknowledgement waits for one, so a disk whose fsync stalls shows in its top buckets)."""
    request.app.state.authority.check(caller, "read")
    metrics: Metrics = request.app.state.metrics
    return Response(
        metrics.exposition(None if caller is None else caller.covers),
        media_type=CONTENT_TYPE_LATEST,
    )


# ---------------------------------------------------------------------- the app
def open_store(settings: ServerSettings) -> Store:
    """The store of settings.db, claimed for this process (DatabaseInUse if another holds it)."""
    return Store(
        settings.db,
        synchronous=settings.synchronous,
        checkpoint_every_observations=settings.checkpoint_every_observations,
        checkpoint_every_s=settings.checkpoint_every_s,
    )


def create_app(settings: ServerSettings | None = None) -> FastAPI:
    """The REST app over the store at settings.db; the store opens with the app (unless `tcsm
    serve` has opened it first, as app.state.store) and closes with it."""
    settings = settings or ServerSettings()
    tokens = load_tokens(settings.tokens_file) if settings.tokens_file is not None else None

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        # Before the first request: the first observation after an install would otherwise
        # compile the kernels inside it (16 s here; tcsm.server.warmup).
        warm_s = warm_kernels()
        if warm_s > 2.0:
            log.warning(
                "compiled the map's kernels in %.1f s before serving (the first start after an "
                "install; numba caches them)",
                warm_s,
            )
        store = getattr(app.state, "store", None) or open_store(settings)
        app.state.store = store
        app.state.service = MapService(
            store,
            max_query_voxels=settings.max_query_voxels,
            ingest_timeout_s=settings.ingest_timeout_s,
            max_body_bytes=settings.max_body_bytes,
            max_body_elements=settings.max_body_elements,
            max_maps=settings.max_maps,
            max_labels=settings.max_labels,
            max_voxels_in_flight=settings.max_voxels_in_flight,
            admission_wait_s=settings.admission_wait_s,
        )
        app.state.metrics = Metrics(store, app.state.service.ingest_stage_seconds)
        app.state.events = EventHub()
        store.add_listener(app.state.events.applied)
        bus = None
        if settings.zenoh:
            from tcsm.server.bus import Bus

            bus = Bus(app.state.service, settings, app.state.metrics, app.state.authority)
            app.state.service.owns = bus.owns
        app.state.bus = bus
        # Python's full collection walks every object it tracks, holding the GIL: the modules,
        # numba's and pydantic's objects came to 120 ms, every request stalled meanwhile (a
        # fleet's p99; issue 36). What exists now lives as long as the server: freezing it leaves
        # a full collection only the objects made since. Unfrozen when the app stops, so that a
        # process which runs several apps in turn (the tests) can still collect the ones gone.
        gc.collect()
        gc.freeze()
        try:
            yield
        finally:
            gc.unfreeze()
            if bus is not None:
                bus.close()
            store.close()  # checkpoints every map
            log.info("checkpointed every map and closed %s", settings.db)

    # /docs and /redoc are tcsm.server.dashboard's pages, on packaged assets (FastAPI's use a CDN).
    app = FastAPI(
        title="tcsm",
        version=version("tcsm"),
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        description="Persistent shared semantic memory for embodied agents: a Temporally "
        "Consistent Semantic Map per environment, over HTTP.",
    )
    app.state.settings = settings
    app.state.authority = Authority(tokens)
    for router in (
        maps_router,
        observations_router,
        queries_router,
        agents_router,
        health_router,
        page_router(get_service, allowed, answer, ERRORS),
    ):
        app.include_router(router)

    @app.exception_handler(ServiceError)
    async def service_error(_request, error: ServiceError):
        response = error_response(error.status, error.message)
        if error.retry_after_s is not None:
            response.headers["Retry-After"] = str(error.retry_after_s)
        return response

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, error: StarletteHTTPException):
        headers = dict(error.headers or {})
        if error.status_code == 405:
            # FastAPI has one route per method; Allow must list the methods of them all.
            methods: set[str] = set()
            for candidate in app.router.routes:
                if candidate.matches(request.scope)[0] != Match.NONE:
                    methods |= getattr(candidate, "methods", set())
            headers["Allow"] = ", ".join(sorted(methods))
        return JSONResponse(
            {"detail": error.detail}, status_code=error.status_code, headers=headers
        )

    @app.exception_handler(AuthError)
    async def auth_error(_request, error: AuthError):
        headers = {"WWW-Authenticate": "Bearer"} if error.status == 401 else None
        response = error_response(error.status, error.message)
        if headers:
            response.headers.update(headers)
        return response

    @app.exception_handler(RequestValidationError)
    async def validation_error(_request, error: RequestValidationError):
        return error_response(422, "; ".join(describe(e) for e in error.errors()))

    app.openapi = lambda: openapi_description(app)
    app.add_middleware(RequestTimer, owner=app)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    # before the body is read, or its limit
    app.add_middleware(AuthFirst, authority=app.state.authority)
    app.add_middleware(HostCheck, accepted=settings.accepted_hosts)
    return app

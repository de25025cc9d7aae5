"""The dashboard: a live web view of every map, served by tcsm itself at `/` (no CDN, no build
step); and the API's interactive docs, `/docs` (Swagger UI) and `/redoc`, from packaged assets too.

The page (`server/static/`) reads the same REST routes as any client, with the read token the user
gives it when tokens are configured (kept in the tab's session storage), plus three made for it:

- `GET /v1/maps/{map_id}/topdown`: the map from above, one label per voxel column (the highest voxel
  in a height slice), a uint16 image the page colours with its palette;
- `GET /v1/maps/{map_id}/health`: size, traffic and recent latencies;
- `GET /v1/maps/{map_id}/events`: server-sent events, one `change` event (seq, voxels) whenever
  observations were applied to the map, at most every EVENT_INTERVAL_S: the store's applied-map
  notifications, which feed the zenoh delta stream too. The page redraws on each.

A stream lasts at most STREAM_LIFETIME_S, then the page reconnects: so no stream outlives a shutdown
for long, and a proxy's idle timeout never cuts one silently."""
# No `from __future__ import annotations` here: the routes' Annotated dependencies are local to
# page_router, and FastAPI must see them as objects, not as names to look up later.

import asyncio
import json
import threading
from importlib.resources import files
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, Response, StreamingResponse

from tcsm.schemas import api
from tcsm.server.operations import route
from tcsm.server.service import MapService

STATIC = files("tcsm.server") / "static"
ASSETS = {
    "dashboard.js": "text/javascript",
    "dashboard.css": "text/css",
    "dashboard3d.js": "text/javascript",
    # three.js from the npm registry, vendored (static/vendor/three/README.md): the page works
    # offline
    "vendor/three/three.module.js": "text/javascript",
    "vendor/three/three.core.js": "text/javascript",
    "vendor/three/OrbitControls.js": "text/javascript",
}
# Swagger UI and ReDoc for /docs and /redoc, from the fastapi-offline package: FastAPI's own pages
# load them from a CDN, which a robot with no internet cannot reach.
DOCS_STATIC = files("fastapi_offline") / "static"
DOCS_ASSETS = {
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "redoc.standalone.js": "text/javascript",
    "favicon.png": "image/png",
}
EVENT_INTERVAL_S = 0.1
HEARTBEAT_S = 10.0
STREAM_LIFETIME_S = 60.0


class EventHub:
    """Fans the store's applied-map notifications (from its writer thread) out to the event
    streams' asyncio events, each set in its own loop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: dict[str, set[tuple[asyncio.AbstractEventLoop, asyncio.Event]]] = {}

    def subscribe(self, map_id: str) -> tuple[asyncio.AbstractEventLoop, asyncio.Event]:
        entry = (asyncio.get_running_loop(), asyncio.Event())
        with self._lock:
            self._subscribers.setdefault(map_id, set()).add(entry)
        return entry

    def unsubscribe(self, map_id: str, entry) -> None:
        with self._lock:
            self._subscribers.get(map_id, set()).discard(entry)

    def applied(self, map_ids: set[str]) -> None:
        """The store's listener: called in its writer thread after observations were applied."""
        with self._lock:
            entries = [e for m in map_ids for e in self._subscribers.get(m, ())]
        for loop, event in entries:
            try:
                loop.call_soon_threadsafe(event.set)
            except RuntimeError:  # the loop closed: the stream is going away
                pass


def page_router(get_service, allowed, answer, errors: dict) -> APIRouter:
    """The page, its assets and the dashboard's three routes (auth as every other route); the
    app's dependencies, its `answer` encoder and its documented error answers are passed in
    (tcsm.server.app imports this module)."""
    router = APIRouter(responses=errors)
    read_map = Annotated[str, Depends(allowed("read"))]
    service_dep = Annotated[MapService, Depends(get_service)]

    @router.get("/", include_in_schema=False)
    def index() -> HTMLResponse:
        # The object list's defaults are what an agent considers an object (tcsm.schemas.api).
        page = (STATIC / "index.html").read_text(encoding="utf-8")
        for key, value in (
            ("min_confidence", api.AGENT_MIN_CONFIDENCE),
            ("min_voxels", api.AGENT_OBJECT_MIN_VOXELS),
        ):
            page = page.replace("{{" + key + "}}", str(value))
        return HTMLResponse(page)

    @router.get("/docs", include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=request.app.openapi_url,
            title=f"{request.app.title} API",
            swagger_js_url="/docs-assets/swagger-ui-bundle.js",
            swagger_css_url="/docs-assets/swagger-ui.css",
            swagger_favicon_url="/docs-assets/favicon.png",
        )

    @router.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        return get_redoc_html(
            openapi_url=request.app.openapi_url,
            title=f"{request.app.title} API",
            redoc_js_url="/docs-assets/redoc.standalone.js",
            redoc_favicon_url="/docs-assets/favicon.png",
            with_google_fonts=False,
        )

    @router.get("/docs-assets/{asset}", include_in_schema=False)
    def docs_asset(asset: str) -> Response:
        if asset not in DOCS_ASSETS:
            return Response(
                json.dumps({"detail": f"no docs asset {asset!r}"}),
                status_code=404,
                media_type="application/json",
            )
        content = (DOCS_STATIC / asset).read_bytes()
        if asset == "redoc.standalone.js":  # its side menu's logo is fetched from Redocly's CDN
            content = content.replace(
                b"https://cdn.redoc.ly/redoc/logo-mini.svg", b"/docs-assets/favicon.png"
            )
        return Response(
            content, media_type=DOCS_ASSETS[asset], headers={"Cache-Control": "max-age=86400"}
        )

    @router.get("/dashboard/{asset:path}", include_in_schema=False)
    def asset(asset: str) -> Response:
        if asset not in ASSETS:
            return Response(
                json.dumps({"detail": f"no dashboard asset {asset!r}"}),
                status_code=404,
                media_type="application/json",
            )
        return Response(
            (STATIC / asset).read_bytes(),
            media_type=ASSETS[asset],
            headers={"Cache-Control": "no-cache"},
        )

    @route(router, "topdown", tags=["queries"])
    def top_down(
        request: Request,
        map_id: read_map,
        service: service_dep,
        query: Annotated[api.TopDownQuery, Query()],
    ):
        """The map from above: per voxel column, the label of its highest voxel in the height slice.

        The map from above: `labels` (nx, ny) uint16, per voxel column the label of its highest
        voxel with a centre in `z_min_m` (-0.1) .. `z_max_m` (2.0) and a label confidence of at
        least `min_confidence` (0), leaving out the labels in `hide` (names or class ids,
        comma-separated; 65535 for the voxels without a class: a column then shows what lies below
        them), 65535 where none, and `top_k` (nx, ny) int32 that voxel's z index (-2147483648 where
        none); the grid spans the whole map."""
        return answer(request, service.top_down(map_id, query))

    @route(router, "health", tags=["queries"])
    def health(request: Request, map_id: read_map, service: service_dep):
        """How the map's service is doing: size, queue, observations per second, recent latencies.

        Seq, voxels, blocks, observations, queue depth, observations per second (last 10 s), p50 /
        p90 of the last 200 ingests and GET queries in ms."""
        info = service.map_info(map_id)
        metrics = request.app.state.metrics
        ingest, query = metrics.recent_ms(map_id, "ingest"), metrics.recent_ms(map_id, "query")
        return answer(
            request,
            api.MapHealthPublic(
                seq=info.seq,
                voxels=info.voxels,
                blocks=info.blocks,
                observations=info.observations,
                queue_depth=info.queue_depth,
                observations_per_s=metrics.rate.per_second(map_id),
                ingest_ms_p50=ingest[0],
                ingest_ms_p90=ingest[1],
                query_ms_p50=query[0],
                query_ms_p90=query[1],
            ),
        )

    @route(
        router, "events", tags=["queries"], responses={200: {"content": {"text/event-stream": {}}}}
    )
    async def events(request: Request, map_id: read_map, service: service_dep):
        """Server-sent events: `change` (seq, voxels) whenever observations were applied to the map,
        at most every 0.1 s; a comment every 10 s; the stream ends after 60 s (reconnect).

        Server-sent events: `event: change` with `{seq, voxels}` at once and whenever observations
        were applied (at most every 0.1 s); a comment every 10 s; the stream ends after 60 s
        (reconnect)."""
        info = service.map_info(map_id)  # 404 before the stream starts for an unknown map
        hub: EventHub = request.app.state.events

        async def stream():
            entry = hub.subscribe(map_id)
            _, changed = entry
            loop = asyncio.get_running_loop()
            ends = loop.time() + STREAM_LIFETIME_S
            try:
                yield (
                    "event: change\ndata: "
                    f"{json.dumps({'seq': info.seq, 'voxels': info.voxels})}\n\n"
                )
                while loop.time() < ends:
                    try:
                        await asyncio.wait_for(
                            changed.wait(), timeout=min(HEARTBEAT_S, ends - loop.time())
                        )
                    except TimeoutError:
                        yield ": still here\n\n"
                        continue
                    changed.clear()
                    try:
                        seq, voxels = service.store.read(map_id, lambda m: (m.seq, m.n_voxels))
                    except KeyError:
                        yield "event: deleted\ndata: {}\n\n"
                        return
                    yield f"event: change\ndata: {json.dumps({'seq': seq, 'voxels': voxels})}\n\n"
                    # coalesce: one event per interval at most
                    await asyncio.sleep(EVENT_INTERVAL_S)
            finally:
                hub.unsubscribe(map_id, entry)

        return StreamingResponse(
            stream(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    return router

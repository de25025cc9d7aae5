"""The zenoh bus of `tcsm serve`: observations in, deltas out, every REST query as a queryable.

docs/ARCHITECTURE.md "Zenoh key space" (keys built in `tcsm.schemas.keys`). The server's session runs
in router mode, so agents connect to it with no other process. zenoh callbacks only put work on
a queue; worker threads decode, call the same MapService as REST and reply, so both transports
give the same answers and the same error messages: each query key is an operation of the table
(`tcsm.schemas.operations`), answered by its entry in `HANDLERS`, with the selector's parameters
read into the operation's model as REST reads its query string. A server declares its
queryables and subscribers only for the maps it owns (`maps` patterns), so several servers share
one network and every put and query reaches the owner; a query for a map nobody owns gets no
reply at once.

Replies are JSON for answers without arrays and msgpack for answers with arrays, unless the
query says `accept=json` or `accept=msgpack`; errors are `reply_err` with the JSON
`{"status": <HTTP status>, "detail": <the REST message>}`.

Deltas: after the writer applies observations, a publisher thread sends, per map, the voxels
changed since its last delta (`voxels(since_seq=last)` with the seq, read together under the
map's lock) with `seq_from..seq_to`. While one delta is being sent, later changes wait and go out
together in the next: under load deltas coalesce instead of queueing without bound.
"""

from __future__ import annotations

import fnmatch
import json
import logging
import queue
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from pydantic import BaseModel, ValidationError

from tcsm.schemas import api, keys
from tcsm.schemas.codec import CodecError, dumps_json, packb
from tcsm.schemas.operations import BY_ZENOH, OPERATIONS, Operation
from tcsm.schemas.zenoh_config import zenoh_config
from tcsm.server.operations import read_body, read_params
from tcsm.server.service import MapService, ServiceError
from tcsm.server.settings import ServerSettings

log = logging.getLogger("tcsm.bus")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
WORKERS = 4
MAX_PENDING_SAMPLES = 256  # best-effort observations waiting beyond this are dropped (and counted)
JSON = zenoh.Encoding.APPLICATION_JSON
MSGPACK = zenoh.Encoding("application/msgpack")


def session_config(settings: ServerSettings) -> zenoh.Config:
    """The server's session config: the JSON5 file if given, then router mode and the endpoints
    (without either, the default endpoint)."""
    listen = settings.zenoh_listen or ([] if settings.zenoh_config else [DEFAULT_ENDPOINT])
    return zenoh_config("router", listen=listen, connect=settings.zenoh_connect, file=settings.zenoh_config)


class Bus:
    """The server's zenoh session and everything declared on it."""

    def __init__(self, service: MapService, settings: ServerSettings, metrics) -> None:
        self.service = service
        self.metrics = metrics
        self.patterns = [p.strip() for p in settings.maps.split(",") if p.strip()]
        chunks = [keys.map_pattern(p) for p in self.patterns]
        self.session = zenoh.open(session_config(settings))
        self.server_id = settings.server_id or str(self.session.zid())
        self._work: queue.Queue = queue.Queue()
        self._samples = threading.Semaphore(MAX_PENDING_SAMPLES)
        self._stopping = threading.Event()
        self._changed = threading.Event()
        self._published: dict[str, int] = {}
        self._publishers: dict[str, Any] = {}
        self._declared = []
        enqueue_query = self._work.put
        for chunk in chunks:
            owned = keys.owner_keys(chunk)
            for name in ("queries", "admin", "ingest"):
                self._declared.append(self.session.declare_queryable(owned[name], enqueue_query))
            for name in ("observations", "poses"):
                self._declared.append(self.session.declare_subscriber(owned[name], self._on_sample))
            self._declared.append(self.session.liveliness().declare_subscriber(owned["alive"], self._on_sample,
                                                                               history=True))
        self._declared.append(self.session.declare_queryable(keys.MAPS, enqueue_query))
        self._token = self.session.liveliness().declare_token(keys.server(self.server_id))
        service.store.add_listener(self._on_applied)
        for map_id in self.owned_maps():
            self._published[map_id] = service.store.read(map_id, lambda m: m.seq)
        self._threads = [threading.Thread(target=self._work_loop, name=f"tcsm-bus-{n}", daemon=True)
                         for n in range(WORKERS)]
        self._threads.append(threading.Thread(target=self._delta_loop, name="tcsm-deltas", daemon=True))
        for thread in self._threads:
            thread.start()

    def owns(self, map_id: str) -> bool:
        return any(fnmatch.fnmatchcase(map_id, p) for p in self.patterns)

    def owned_maps(self) -> list[str]:
        return [m for m in self.service.map_ids() if self.owns(m)]

    def close(self) -> None:
        self._stopping.set()
        self._changed.set()
        self.service.store.remove_listener(self._on_applied)
        for _ in range(WORKERS):
            self._work.put(None)
        for thread in self._threads:
            thread.join(timeout=10)
        self._token.undeclare()
        for entity in self._declared:
            entity.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
        self.session.close()

    # ------------------------------------------------------------------ callbacks: enqueue only
    def _on_sample(self, sample) -> None:
        if not self._samples.acquire(blocking=False):
            self.metrics.bus_rejected.labels("overloaded").inc()
            return
        self._work.put(sample)

    def _on_applied(self, map_ids) -> None:
        self._changed.set()

    # ------------------------------------------------------------------ workers
    def _work_loop(self) -> None:
        while True:
            item = self._work.get()
            if item is None:
                return
            if isinstance(item, zenoh.Query):
                try:
                    self._answer(item)
                finally:
                    item.drop()
            else:
                try:
                    self._take(item)
                except Exception:  # noqa: BLE001 - the subscriber must outlive any one sample
                    log.exception("sample on %s", item.key_expr)
                finally:
                    self._samples.release()

    def _decode(self, payload: zenoh.ZBytes) -> Any:
        """A payload as a wire tree: over max_body_bytes refused before it is copied out of zenoh,
        then decoded within REST's limits (MapService.decode_body), in this worker thread."""
        self.service.check_body_size(len(payload))
        return self.service.decode_body(payload.to_bytes())

    def _take(self, sample) -> None:
        """A best-effort observation, a pose or a liveliness change: applied or logged and counted."""
        key = str(sample.key_expr)
        try:
            map_id, kind, rest = keys.parse(key)
            if kind == "alive":
                self.service.set_online(map_id, rest[0], sample.kind == zenoh.SampleKind.PUT)
                return
            tree = self._decode(sample.payload)
            if kind == "obs":
                agent_id = tree.get("agent_id") if isinstance(tree, dict) else None
                if agent_id != rest[0]:
                    raise ServiceError(f"an observation on {key} must carry agent_id {rest[0]!r}, not {agent_id!r}",
                                       422)
                ack, _ = self.service.ingest(map_id, tree)
                self.metrics.observed(map_id, 0.0, ack.duplicate)
            elif kind == "agents":
                self.service.set_pose(map_id, rest[0], api.PoseCreate.model_validate(tree))
        except (ServiceError, CodecError, ValidationError, ValueError) as error:
            message = error.message if isinstance(error, ServiceError) else str(error)
            self.metrics.bus_rejected.labels("too_large" if getattr(error, "status", None) == 413 else "invalid").inc()
            log.warning("rejected a sample on %s: %s", key, message)

    def _answer(self, query) -> None:
        key = str(query.key_expr)
        params = dict(query.parameters)
        accept = params.pop("accept", None)
        try:
            if accept not in (None, "json", "msgpack"):
                raise ServiceError(f"accept must be json or msgpack, got {accept!r}", 422)
            body = self._decode(query.payload) if query.payload else None
            if key == keys.MAPS:
                map_id, op = None, OPERATIONS["list_maps"]
            else:
                map_id, kind, rest = keys.parse(key)
                op = _operation(kind, rest[0] if rest else "")
            answer = HANDLERS[op.name](self, map_id, read_params(op, params), body)
        except ServiceError as error:
            query.reply_err(zenoh.ZBytes(json.dumps({"status": error.status, "detail": error.message}).encode()),
                            encoding=JSON)
            return
        except (CodecError, ValueError) as error:
            status = 400 if isinstance(error, CodecError) else 422
            query.reply_err(zenoh.ZBytes(json.dumps({"status": status, "detail": str(error)}).encode()),
                            encoding=JSON)
            return
        except Exception as error:  # noqa: BLE001 - a reply, not a dead worker
            log.exception("query %s", key)
            query.reply_err(zenoh.ZBytes(json.dumps({"status": 500, "detail": f"internal error: {error}"}).encode()),
                            encoding=JSON)
            return
        if isinstance(answer, bytes):
            query.reply(query.key_expr, zenoh.ZBytes(answer), encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM)
            return
        tree = answer.model_dump(mode="json") if isinstance(answer, BaseModel) else answer
        as_json = accept == "json" or (accept is None and isinstance(answer, BaseModel))
        query.reply(query.key_expr, zenoh.ZBytes(dumps_json(tree).encode() if as_json else packb(tree)),
                    encoding=JSON if as_json else MSGPACK)

    # ------------------------------------------------------------------ deltas
    def _forget(self, map_id: str) -> None:
        self._published.pop(map_id, None)
        publisher = self._publishers.pop(map_id, None)
        if publisher is not None:
            publisher.undeclare()

    def _delta_loop(self) -> None:
        while not self._stopping.is_set():
            self._changed.wait(timeout=1.0)
            self._changed.clear()
            for map_id in self.owned_maps():
                try:
                    self._publish_delta(map_id)
                except KeyError:
                    self._forget(map_id)  # deleted meanwhile
                except Exception:  # noqa: BLE001 - the publisher must outlive any one delta
                    log.exception("delta of map %s", map_id)

    def _publish_delta(self, map_id: str) -> None:
        last = self._published.setdefault(map_id, 0)

        def changed(semantic_map):
            if semantic_map.seq == last:
                return semantic_map.seq, None
            return semantic_map.seq, semantic_map.voxels(since_seq=last)
        seq, cloud = self.service.store.read(map_id, changed)
        if cloud is None:
            return
        publisher = self._publishers.get(map_id)
        if publisher is None:
            publisher = self.session.declare_publisher(keys.delta(map_id),
                                                       congestion_control=zenoh.CongestionControl.BLOCK,
                                                       reliability=zenoh.Reliability.RELIABLE)
            self._publishers[map_id] = publisher
        publisher.put(zenoh.ZBytes(packb({
            "map_id": map_id, "seq_from": last + 1, "seq_to": seq, "count": len(cloud),
            "index": cloud.index.astype(np.int32, copy=False), "label": cloud.label.astype(np.uint16, copy=False),
            "confidence": cloud.confidence.astype(np.float32, copy=False)})), encoding=MSGPACK)
        self._published[map_id] = seq


def _operation(kind: str, name: str) -> Operation:
    """The operation a query key names (tcsm/<map>/<kind>/<name>); 404 saying what there is."""
    op = BY_ZENOH.get(f"{kind}/{name}" if name else kind)
    if op is not None and kind in ("q", "admin", "ingest"):
        return op
    if kind == "admin":
        raise ServiceError(f"unknown admin operation {name!r}; operations: {', '.join(keys.ADMIN_OPS)}", 404)
    if kind == "q":
        raise ServiceError(f"unknown query {name!r}; queries: {', '.join(keys.QUERIES)}", 404)
    raise ServiceError(f"{kind!r} is not something tcsm answers", 404)


def _list_maps(bus: Bus, map_id: None, query: None, body: Any) -> api.MapList:
    return api.MapList(maps=[bus.service.map_info(m) for m in bus.owned_maps()])


def _create_map(bus: Bus, map_id: str, query: None, body: Any) -> api.MapPublic:
    return bus.service.create_map(read_body(OPERATIONS["create_map"], {**(body or {}), "id": map_id}))


def _delete_map(bus: Bus, map_id: str, query: None, body: Any) -> api.MapDeleted:
    bus.service.delete_map(map_id)
    bus._forget(map_id)
    return api.MapDeleted(id=map_id)


def _ingest(bus: Bus, map_id: str, query: None, body: Any) -> api.ObservationAck:
    if body is None:
        raise ServiceError("an ingest query carries the observation as its payload", 400)
    return bus.service.ingest(map_id, body)[0]


def _export(bus: Bus, map_id: str, query: api.ExportQuery, body: Any) -> bytes:
    directory = Path(tempfile.mkdtemp(prefix="tcsm-export-"))
    try:
        path, _ = bus.service.export(map_id, query.format, directory)
        return path.read_bytes()
    finally:
        shutil.rmtree(directory, ignore_errors=True)


# What the bus answers: one handler per operation with a query key (tcsm.schemas.operations),
# called with the map id, the parameters read into the operation's model and the decoded payload.
HANDLERS = {
    "list_maps": _list_maps,
    "create_map": _create_map,
    "delete_map": _delete_map,
    "stats": lambda bus, map_id, query, body: bus.service.map_info(map_id),
    "labels": lambda bus, map_id, query, body: bus.service.labels(map_id),
    "register_labels": lambda bus, map_id, query, body: bus.service.register_labels(
        map_id, read_body(OPERATIONS["register_labels"], body).names),
    "checkpoint": lambda bus, map_id, query, body: bus.service.checkpoint(map_id),
    "ingest": _ingest,
    "voxels": lambda bus, map_id, query, body: bus.service.voxels(map_id, query),
    "voxel": lambda bus, map_id, query, body: bus.service.voxel(map_id, (query.x, query.y, query.z)),
    "semantic": lambda bus, map_id, query, body: bus.service.semantic(map_id, query),
    "objects": lambda bus, map_id, query, body: bus.service.objects(map_id, query),
    "layers": lambda bus, map_id, query, body: bus.service.layers(map_id, query),
    "los": lambda bus, map_id, query, body: bus.service.los(map_id, read_body(OPERATIONS["los"], body or {})),
    "agents": lambda bus, map_id, query, body: bus.service.agents(map_id),
    "snapshot": lambda bus, map_id, query, body: bus.service.snapshot(map_id),
    "export": _export,
}

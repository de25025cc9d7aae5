"""The zenoh bus of `tcsm serve`: observations in, deltas out, every REST query as a queryable.

docs/ARCHITECTURE.md "Zenoh key space" (keys built in `tcsm.schemas.keys`). The server's session
runs in router mode, so agents connect to it with no other process. zenoh callbacks only put work on
a queue (ingests, puts and acknowledged, in one of their own, so that no query delays them); worker
threads decode, call the same MapService as REST and reply, so both transports give the same answers
and the same error messages: each query key is an operation of the table
(`tcsm.schemas.operations`), answered by its entry in `HANDLERS`, with the selector's parameters
read into the operation's model as REST reads its query string. A server declares its queryables and
subscribers only for the maps it owns (`maps` patterns), so several servers share one network and
every put and query reaches the owner; a query for a map nobody owns gets no reply at once.

Access: with tokens configured (`tokens_file`), the router authenticates every session with a token
and its access control, generated from the tokens file (`bus_security`, `access_rules`), decides
subscriptions, puts and liveliness, which carry no credential; only the server may declare
queryables, reply or publish deltas. Every query carries its credential as its zenoh attachment,
`Bearer <secret>` (the value of REST's Authorization header), checked by the same `Authority`
against the operation's scope (`tcsm.schemas.operations`) before its payload is decoded; a refused
query gets REST's status and message. The tokens file is the one access system: a zenoh config file
brings the transport (TLS, mutual TLS, endpoints), and with tokens one with its own users or access
control is refused (`own_security`). A server with tokens publishes deltas only when told to
(`zenoh_deltas`). Without tokens, `tcsm serve` refuses to listen beyond loopback unless `insecure`
is set, as for REST (`check_session`).

Replies are JSON for answers without arrays and msgpack for answers with arrays, unless the query
says `accept=json` or `accept=msgpack`; errors are `reply_err` with the JSON `{"status": <HTTP
status>, "detail": <the REST message>}`.

Deltas: after the writer applies observations, a publisher thread sends, per map, the voxels changed
since its last delta (`voxels(since_seq=last)` with the seq, read together under the map's lock)
with `seq_from..seq_to`. While one delta is being sent, later changes wait and go out together in
the next: under load deltas coalesce instead of queueing without bound. With no subscriber to a
map's deltas (zenoh's matching status) nothing is computed, and the first delta a subscriber gets
covers every change since the last one sent."""

from __future__ import annotations

import fnmatch
import json
import logging
import os
import queue
import secrets
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from pydantic import BaseModel, ValidationError

from tcsm.schemas import api, keys
from tcsm.schemas.codec import CodecError, encode_answer, packb
from tcsm.schemas.operations import BY_ZENOH, OPERATIONS, Operation
from tcsm.schemas.signing import NONCE_PARAMETER
from tcsm.schemas.voxels import unpack_keys
from tcsm.schemas.zenoh_config import DEFAULT_SERVER_ENDPOINT, bus_user, zenoh_config
from tcsm.server.auth import AuthError, Authority, Token
from tcsm.server.operations import read_body, read_params
from tcsm.server.service import MapService, ServiceError
from tcsm.server.settings import ServerSettings, is_loopback_host

log = logging.getLogger("tcsm.bus")
DEFAULT_ENDPOINT = DEFAULT_SERVER_ENDPOINT
WORKERS = 4  # answer queries
# take observations and poses (puts and acknowledged ingests), apart from queries. A worker holds
# an acknowledged frame from its reduction (4 ms, without the GIL) to its commit (5-8 ms waiting for
# the writer): with 2, 16 agents posting frames at 80-96 obs/s held in 4 of 10 trials, with 4 in 9
# of 10, with 8 in 2 of 4 at 96 (issue 36; REST's frames have the thread pool's 40).
INGEST_WORKERS = 4
MAX_PENDING_SAMPLES = 256  # best-effort observations waiting beyond this are dropped (and counted)
JSON = zenoh.Encoding.APPLICATION_JSON
MSGPACK = zenoh.Encoding("application/msgpack")
MAX_NONCE_CHARS = 64


def session_config(
    settings: ServerSettings, security: dict[str, Any] | None = None
) -> zenoh.Config:
    """The server's session config: the JSON5 file if given, then router mode and the endpoints
    (without either, the default endpoint), then the bus's security (`bus_security`) if any."""
    listen = settings.zenoh_listen or ([] if settings.zenoh_config else [DEFAULT_ENDPOINT])
    limits = {
        "transport/unicast/max_sessions": settings.max_bus_sessions,
        # Shared memory off: tcsm's payloads are plain bytes, which never travel by it, and a
        # router with it on stops accepting sessions after about 350 (zenoh 1.x), whoever
        # opens them.
        "transport/shared_memory/enabled": False,
    }
    return zenoh_config(
        "router",
        listen=listen,
        connect=settings.zenoh_connect,
        file=settings.zenoh_config,
        settings={**limits, **(security or {})},
    )


def own_security(settings: ServerSettings) -> list[str]:
    """The sections of the zenoh config file (`zenoh_config`) that bring their own authentication
    or access control. With a tokens file these are generated from it (`bus_security`): one access
    system, not two kept in step by hand, so `check_session` refuses a file that has them."""
    if not settings.zenoh_config:
        return []
    config = zenoh.Config.from_file(str(settings.zenoh_config))
    acl = json.loads(config.get_json("access_control"))
    auth = json.loads(config.get_json("transport/auth/usrpwd"))
    sections = []
    if acl.get("enabled"):
        sections.append("access_control")
    if auth.get("dictionary_file") or auth.get("user"):
        sections.append("transport/auth/usrpwd")
    return sections


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": key_exprs,
    }


def access_rules(token: Token, n: int) -> list[dict[str, Any]]:
    """What a token's session may do on the bus, as zenoh ACL rules (everything else is denied):
    its maps' chunks (`keys.map_pattern`) and scopes become key expressions and message kinds. No
    client may declare a queryable, reply, or publish a delta: only the server answers. Queries
    go through to the server for any token (only the server can receive them, with their
    credential), which answers a refusal in REST's words; subscriptions, puts and liveliness,
    which carry no credential, are decided here."""
    agent = token.agent or "*"
    mine = [keys.token_keys(keys.map_pattern(pattern), agent) for pattern in token.maps]
    asked = [keys.EVERYTHING, keys.MAPS]
    rules = [
        # every token: find the servers (liveliness), list the maps, and get the replies to its
        # queries
        _rule(
            f"{n}-find",
            "ingress",
            ["declare_liveliness_subscriber", "liveliness_query"],
            [keys.SERVERS],
        ),
        _rule(f"{n}-servers", "egress", ["liveliness_token"], [keys.SERVERS]),
        _rule(f"{n}-ask", "ingress", ["query"], asked),
        _rule(f"{n}-replies", "egress", ["reply"], asked),
    ]
    if token.allows("read"):
        followed = [k[what] for k in mine for what in ("delta", "poses")]
        alive = [k["alive"] for k in mine]
        rules += [
            _rule(f"{n}-follow", "ingress", ["declare_subscriber"], followed),
            _rule(f"{n}-followed", "egress", ["put"], followed),
            _rule(
                f"{n}-agents",
                "ingress",
                ["declare_liveliness_subscriber", "liveliness_query"],
                alive,
            ),
            _rule(f"{n}-agents-seen", "egress", ["liveliness_token"], alive),
        ]
    if token.allows("write"):
        rules += [
            _rule(
                f"{n}-put",
                "ingress",
                ["put"],
                [k[what] for k in mine for what in ("observations_of", "pose_of")],
            ),
            _rule(f"{n}-alive", "ingress", ["liveliness_token"], [k["alive_of"] for k in mine]),
        ]
    return rules


def bus_security(tokens: list[Token], folder: Path) -> dict[str, Any]:
    """The router's authentication and access control, from the tokens file: each token is a
    zenoh user (`tcsm.schemas.zenoh_config.bus_user`, its secret the password, listed in a
    dictionary file written to `folder`), and its maps and scopes its ACL rules (`access_rules`).
    A session without a token cannot even connect; a token's session can subscribe only to what
    it may read and put only where it may write, and nobody but the server can answer."""
    dictionary = folder / "zenoh-users.txt"
    lines = [f"{bus_user(t.secret)}:{t.secret}" for t in tokens]
    fd = os.open(dictionary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as out:
        out.write("\n".join(lines) + "\n")
    rules, subjects, policies = [], [], []
    for n, token in enumerate(tokens):
        mine = access_rules(token, n)
        rules += mine
        subjects.append({"id": f"token-{n}", "usernames": [bus_user(token.secret)]})
        policies.append({"rules": [r["id"] for r in mine], "subjects": [f"token-{n}"]})
    return {
        # The router's own credentials, unused: zenoh's user-password authenticates only the side
        # that connects, so a router that connects to another has no subject for that link and
        # denies it; servers with tokens are not yet one bus (docs/ARCHITECTURE.md, Access).
        "transport/auth/usrpwd": {
            "user": "tcsm-server",
            "password": secrets.token_hex(16),
            "dictionary_file": str(dictionary),
        },
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        },
    }


def _endpoints(config: zenoh.Config, key: str) -> list[str]:
    """A config's endpoints for the router (zenoh keeps either a list or one list per mode)."""
    value = json.loads(config.get_json(key))
    return list(value.get("router", []) if isinstance(value, dict) else value or [])


def session_endpoints(settings: ServerSettings) -> tuple[list[str], list[str]]:
    """The endpoints the server's session listens on and connects to, as its config says."""
    config = session_config(settings)
    return _endpoints(config, "listen/endpoints"), _endpoints(config, "connect/endpoints")


def endpoint_is_loopback(endpoint: str) -> bool:
    """`tcp/127.0.0.1:7447`, `tls/[::1]:7447`, `tcp/localhost:7447`, a unix socket: only this
    machine."""
    protocol, _, address = endpoint.partition("/")
    if protocol.startswith("unix"):
        return True
    host = address.split("#", 1)[0].split("?", 1)[0].rpartition(":")[0].strip("[]")
    return is_loopback_host(host)


def check_session(settings: ServerSettings) -> None:
    """ValueError saying what is wrong with the bus's settings before the server starts: a listen
    endpoint beyond loopback without tokens (unless insecure), or an endpoint whose protocol the
    config file's `transport/link/protocols` does not allow."""
    try:
        config = session_config(settings)
    except zenoh.ZError as error:
        raise ValueError(f"the zenoh config is not valid: {error}") from None
    listen = _endpoints(config, "listen/endpoints")
    exposed = [e for e in listen if not endpoint_is_loopback(e)]
    if exposed and settings.tokens_file is None and not settings.insecure:
        raise ValueError(
            f"refusing to listen for zenoh on {', '.join(exposed)}, which is not loopback, without "
            "access tokens: give --tokens-file FILE (see docs/SERVER.md, Access), listen on "
            "loopback (--zenoh-listen tcp/127.0.0.1:7447), or --insecure to let anyone who can "
            "reach it read and write every map"
        )
    if settings.tokens_file is not None and (sections := own_security(settings)):
        raise ValueError(
            f"the zenoh config {settings.zenoh_config} has its own {' and '.join(sections)}: with "
            "a "
            "tokens file, tcsm serve generates the bus's users and access control from the tokens "
            "(docs/SERVER.md, Access); remove those sections and keep the file for the transport "
            "(TLS, endpoints)"
        )
    allowed = json.loads(config.get_json("transport/link/protocols") or "null")
    if allowed:
        for endpoint in listen + _endpoints(config, "connect/endpoints"):
            if endpoint.partition("/")[0] not in allowed:
                raise ValueError(
                    f"zenoh endpoint {endpoint} uses a protocol the zenoh config "
                    f"{settings.zenoh_config} does not allow (transport/link/protocols: "
                    f"{', '.join(allowed)}); give an endpoint of those, or none to use the file's"
                )


def credential(attachment) -> bytes | None:
    """A query's or sample's credential: its attachment, if it has one."""
    return None if attachment is None else attachment.to_bytes()


class Bus:
    """The server's zenoh session and everything declared on it."""

    def __init__(
        self, service: MapService, settings: ServerSettings, metrics, authority: Authority
    ) -> None:
        self.service = service
        self.metrics = metrics
        self.authority = authority
        # A subscriber shows no credential: with tokens, deltas go out only when told (see above).
        self.publishes_deltas = (
            settings.zenoh_deltas if settings.zenoh_deltas is not None else not authority.enabled
        )
        self.patterns = [p.strip() for p in settings.maps.split(",") if p.strip()]
        chunks = [keys.map_pattern(p) for p in self.patterns]
        self._security_folder = None
        security = None
        if authority.enabled:
            self._security_folder = Path(tempfile.mkdtemp(prefix="tcsm-bus-"))
            security = bus_security(authority.tokens, self._security_folder)
        self.session = zenoh.open(session_config(settings, security))
        self.server_id = settings.server_id or str(self.session.zid())
        # Ingests wait in their own queue, for their own workers: a burst of heavy queries delays
        # no observation in line behind it.
        self._work: queue.Queue = queue.Queue()
        self._ingests: queue.Queue = queue.Queue()
        self._samples = threading.Semaphore(MAX_PENDING_SAMPLES)
        # As REST holds at most max_connections connections, the bus holds at most as many queries
        # waiting or being answered; more are refused at once, so a flood cannot queue without
        # bound.
        self._queries = threading.Semaphore(settings.max_connections)
        # their own lane, as their queue
        self._ingest_queries = threading.Semaphore(settings.max_connections)
        self._query_refusal = zenoh.ZBytes(
            json.dumps(
                {
                    "status": 503,
                    "detail": "too many queries: this server holds at most "
                    f"{settings.max_connections} "
                    "waiting or being answered (setting max_connections); retry when one has "
                    "been answered",
                }
            ).encode()
        )
        self._stopping = threading.Event()
        self._changed = threading.Event()
        self._published: dict[str, int] = {}
        self._publishers: dict[str, Any] = {}
        self._declared = []
        enqueue_query = self._on_query
        for chunk in chunks:
            owned = keys.owner_keys(chunk)
            for name in ("queries", "admin", "ingest"):
                self._declared.append(self.session.declare_queryable(owned[name], enqueue_query))
            for name in ("observations", "poses"):
                self._declared.append(self.session.declare_subscriber(owned[name], self._on_sample))
            self._declared.append(
                self.session.liveliness().declare_subscriber(
                    owned["alive"], self._on_sample, history=True
                )
            )
        self._declared.append(self.session.declare_queryable(keys.MAPS, enqueue_query))
        self._token = self.session.liveliness().declare_token(keys.server(self.server_id))
        service.store.add_listener(self._on_applied)
        for map_id in self.owned_maps():
            self._published[map_id] = service.store.read(map_id, lambda m: m.seq)
        self._threads = [
            threading.Thread(
                target=self._work_loop, args=(self._work,), name=f"tcsm-bus-{n}", daemon=True
            )
            for n in range(WORKERS)
        ]
        self._threads += [
            threading.Thread(
                target=self._work_loop, args=(self._ingests,), name=f"tcsm-ingest-{n}", daemon=True
            )
            for n in range(INGEST_WORKERS)
        ]
        if self.publishes_deltas:
            self._threads.append(
                threading.Thread(target=self._delta_loop, name="tcsm-deltas", daemon=True)
            )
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
        for _ in range(INGEST_WORKERS):
            self._ingests.put(None)
        for thread in self._threads:
            thread.join(timeout=10)
        self._token.undeclare()
        for entity in self._declared:
            entity.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
        self.session.close()
        if self._security_folder is not None:
            shutil.rmtree(self._security_folder, ignore_errors=True)

    # ------------------------------------------------------------------ callbacks: enqueue only
    def _on_sample(self, sample) -> None:
        if not self._samples.acquire(blocking=False):
            self.metrics.bus_rejected.labels("overloaded").inc()
            return
        self._ingests.put(sample)

    def _on_query(self, query) -> None:
        ingest = str(query.key_expr).endswith("/ingest")
        if not (self._ingest_queries if ingest else self._queries).acquire(blocking=False):
            self.metrics.bus_rejected.labels("overloaded").inc()
            query.reply_err(self._query_refusal, encoding=JSON)
            query.drop()
            return
        (self._ingests if ingest else self._work).put(query)

    def _on_applied(self, map_ids) -> None:
        self._changed.set()

    # ------------------------------------------------------------------ workers
    def _work_loop(self, work: queue.Queue) -> None:
        while True:
            item = work.get()
            if item is None:
                return
            if isinstance(item, zenoh.Query):
                try:
                    self._answer(item)
                finally:
                    item.drop()
                    (self._ingest_queries if work is self._ingests else self._queries).release()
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
        """A best-effort observation, a pose or a liveliness change: applied or logged and
        counted."""
        key = str(sample.key_expr)
        try:
            map_id, kind, rest = keys.parse(key)
            if kind == "alive":
                if not self.authority.enabled or rest[0] in {
                    a.agent_id for a in self.service.store.agents(map_id)
                }:
                    self.service.set_online(map_id, rest[0], sample.kind == zenoh.SampleKind.PUT)
                return
            # With tokens the router let this put through only from a session whose token may
            # write here, as this agent (`access_rules`): a put carries no credential.
            tree = self._decode(sample.payload)
            if kind == "obs":
                agent_id = tree.get("agent_id") if isinstance(tree, dict) else None
                if agent_id != rest[0]:
                    raise ServiceError(
                        f"an observation on {key} must carry agent_id {rest[0]!r}, not "
                        f"{agent_id!r}",
                        422,
                    )
                ack, _ = self.service.ingest(map_id, tree)
                self.metrics.observed(map_id, 0.0, ack.duplicate)
            elif kind == "agents":
                self.service.set_pose(map_id, rest[0], api.PoseCreate.model_validate(tree))
        except (ServiceError, CodecError, ValidationError, ValueError) as error:
            message = error.message if isinstance(error, ServiceError) else str(error)
            self.metrics.bus_rejected.labels(
                "too_large" if getattr(error, "status", None) == 413 else "invalid"
            ).inc()
            log.warning("rejected a sample on %s: %s", key, message)

    def _answer(self, query) -> None:
        key = str(query.key_expr)
        params = dict(query.parameters)
        accept = params.pop("accept", None)
        nonce = params.pop(NONCE_PARAMETER, "")
        try:
            if key == keys.MAPS:
                map_id, op = None, OPERATIONS["list_maps"]
            else:
                map_id, kind, rest = keys.parse(key)
                op = _operation(kind, rest[0] if rest else "")
            # Who asks comes first, as on REST: a refused caller costs no decoding.
            token = self.authority.identify(credential(query.attachment))
            self.authority.check(token, op.scope, map_id)
            if accept not in (None, "json", "msgpack"):
                raise ServiceError(f"accept must be json or msgpack, got {accept!r}", 422)
            if len(nonce) > MAX_NONCE_CHARS:
                raise ServiceError(
                    f"nonce must be at most {MAX_NONCE_CHARS} characters, got {len(nonce)}", 422
                )
            body = self._decode(query.payload) if query.payload else None
            answer = HANDLERS[op.name](self, token, map_id, read_params(op, params), body)
        except (ServiceError, AuthError) as error:
            query.reply_err(
                zenoh.ZBytes(
                    json.dumps({"status": error.status, "detail": error.message}).encode()
                ),
                encoding=JSON,
            )
            return
        except (CodecError, ValueError) as error:
            status = 400 if isinstance(error, CodecError) else 422
            query.reply_err(
                zenoh.ZBytes(json.dumps({"status": status, "detail": str(error)}).encode()),
                encoding=JSON,
            )
            return
        except Exception as error:  # noqa: BLE001 - a reply, not a dead worker
            log.exception("query %s", key)
            query.reply_err(
                zenoh.ZBytes(
                    json.dumps({"status": 500, "detail": f"internal error: {error}"}).encode()
                ),
                encoding=JSON,
            )
            return
        if isinstance(answer, bytes):
            payload, encoding = answer, zenoh.Encoding.APPLICATION_OCTET_STREAM
        else:
            as_json = accept == "json" or (accept is None and isinstance(answer, BaseModel))
            payload, encoding = (
                encode_answer(answer, as_msgpack=not as_json),
                JSON if as_json else MSGPACK,
            )
        # Signed, so a client holding the server's key can tell this reply from one anyone on the
        # bus could send (tcsm.schemas.signing); the nonce makes it this query's.
        query.reply(
            query.key_expr,
            zenoh.ZBytes(payload),
            encoding=encoding,
            attachment=self.service.signer.sign(key, payload, nonce),
        )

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
        publisher = self._publishers.get(map_id)
        if publisher is None:
            publisher = self.session.declare_publisher(
                keys.delta(map_id),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._publishers[map_id] = publisher
        if not publisher.matching_status.matching:
            # No one listens: the delta would cost a scan of the map under its lock (the writer
            # waiting) and a signature, for nobody (9% of a fleet's server time, issue 36).
            return

        def changed(semantic_map):
            if semantic_map.seq == last:
                return semantic_map.seq, None, None, None
            since = last
            if since < semantic_map.removals_horizon and semantic_map.settings.free_space != "off":
                # Fell behind what the map remembers of free space: a delta that starts beyond the
                # seq any replica can have, so each fetches a snapshot (see MapReplica).
                since = semantic_map.removals_horizon + 1
            return (
                semantic_map.seq,
                semantic_map.voxels(since_seq=since),
                unpack_keys(semantic_map.removed_since(since)),
                since + 1,
            )

        seq, cloud, removed, seq_from = self.service.store.read(map_id, changed)
        if cloud is None:
            return
        payload = packb(
            {
                "map_id": map_id,
                "seq_from": seq_from,
                "seq_to": seq,
                "count": len(cloud),
                "index": cloud.index.astype(np.int32, copy=False),
                "label": cloud.label.astype(np.uint16, copy=False),
                "confidence": cloud.confidence.astype(np.float32, copy=False),
                "removed": removed.astype(np.int32, copy=False),
            }
        )
        publisher.put(
            zenoh.ZBytes(payload),
            encoding=MSGPACK,
            attachment=self.service.signer.sign(keys.delta(map_id), payload),
        )
        self._published[map_id] = seq


def _operation(kind: str, name: str) -> Operation:
    """The operation a query key names (tcsm/<map>/<kind>/<name>); 404 saying what there is."""
    op = BY_ZENOH.get(f"{kind}/{name}" if name else kind)
    if op is not None and kind in ("q", "admin", "ingest"):
        return op
    if kind == "admin":
        raise ServiceError(
            f"unknown admin operation {name!r}; operations: {', '.join(keys.ADMIN_OPS)}", 404
        )
    if kind == "q":
        raise ServiceError(f"unknown query {name!r}; queries: {', '.join(keys.QUERIES)}", 404)
    raise ServiceError(f"{kind!r} is not something tcsm answers", 404)


def _list_maps(bus: Bus, token: Token | None, map_id: None, query: None, body: Any) -> api.MapList:
    return api.MapList(
        maps=[bus.service.map_info(m) for m in bus.owned_maps() if token is None or token.covers(m)]
    )


def _create_map(
    bus: Bus, token: Token | None, map_id: str, query: None, body: Any
) -> api.MapPublic:
    return bus.service.create_map(
        read_body(OPERATIONS["create_map"], {**(body or {}), "id": map_id})
    )


def _delete_map(
    bus: Bus, token: Token | None, map_id: str, query: None, body: Any
) -> api.MapDeleted:
    bus.service.delete_map(map_id)
    bus._forget(map_id)
    return api.MapDeleted(id=map_id)


def _ingest(
    bus: Bus, token: Token | None, map_id: str, query: None, body: Any
) -> api.ObservationAck:
    if body is None:
        raise ServiceError("an ingest query carries the observation as its payload", 400)
    bus.authority.check_agent(token, body.get("agent_id") if isinstance(body, dict) else None)
    return bus.service.ingest(map_id, body)[0]


def _export(bus: Bus, token: Token | None, map_id: str, query: api.ExportQuery, body: Any) -> bytes:
    directory = Path(tempfile.mkdtemp(prefix="tcsm-export-"))
    try:
        path, _ = bus.service.export(map_id, query.format, directory)
        return path.read_bytes()
    finally:
        shutil.rmtree(directory, ignore_errors=True)


# What the bus answers: one handler per operation with a query key (tcsm.schemas.operations),
# called with the caller's token (None without tokens), the map id, the parameters read into the
# operation's model and the decoded payload.
HANDLERS = {
    "list_maps": _list_maps,
    "create_map": _create_map,
    "delete_map": _delete_map,
    "stats": lambda bus, token, map_id, query, body: bus.service.map_info(map_id),
    "labels": lambda bus, token, map_id, query, body: bus.service.labels(map_id),
    "register_labels": lambda bus, token, map_id, query, body: bus.service.register_labels(
        map_id, read_body(OPERATIONS["register_labels"], body).names
    ),
    "retire_label": lambda bus, token, map_id, query, body: bus.service.retire_label(
        map_id, query.name
    ),
    "checkpoint": lambda bus, token, map_id, query, body: bus.service.checkpoint(map_id),
    "ingest": _ingest,
    "voxels": lambda bus, token, map_id, query, body: bus.service.voxels(map_id, query),
    "voxel": lambda bus, token, map_id, query, body: bus.service.voxel(
        map_id, (query.x, query.y, query.z)
    ),
    "semantic": lambda bus, token, map_id, query, body: bus.service.semantic(map_id, query),
    "objects": lambda bus, token, map_id, query, body: bus.service.objects(map_id, query),
    "layers": lambda bus, token, map_id, query, body: bus.service.layers(map_id, query),
    "nearest": lambda bus, token, map_id, query, body: bus.service.nearest(map_id, query),
    "los": lambda bus, token, map_id, query, body: bus.service.los(
        map_id, read_body(OPERATIONS["los"], body or {})
    ),
    "agents": lambda bus, token, map_id, query, body: bus.service.agents(map_id),
    "snapshot": lambda bus, token, map_id, query, body: bus.service.snapshot(map_id),
    "export": _export,
}

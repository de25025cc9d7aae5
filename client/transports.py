"""How a MapClient reaches the server: over HTTP (httpx) or over zenoh, with the same operations.

Both transports route a call by the operation table (`tcsm.schemas.operations`): its REST route,
its zenoh key, its body kind and whether it is safe to retry. Both ask for msgpack answers and
decode them with `tcsm.schemas.codec`; both raise TcsmError with the server's status and message.
"""

from __future__ import annotations

import json
import logging
import time
from typing import Any

from tcsm.schemas import keys
from tcsm.schemas.codec import CodecError, packb, unpackb
from tcsm.schemas.operations import OPERATIONS
from tcsm.schemas.signing import NONCE_PARAMETER, Verifier, new_nonce

log = logging.getLogger("tcsm.client")


class TcsmError(Exception):
    """The server refused or could not answer: `status` (HTTP's numbers) and its message."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"{status}: {detail}")
        self.status = status
        self.detail = detail


class NoReplyError(TcsmError):
    """No answer came: the server could not be reached, or did not reply within the timeout (it
    may have been killed with the request in flight). A 503: an observation is safe to resend
    with the same agent_seq."""

    def __init__(self, detail: str) -> None:
        super().__init__(503, detail)


class NoServerError(NoReplyError):
    """Nobody on the zenoh network owns the map (or no server is reachable)."""


def _error_detail(data: bytes) -> tuple[int | None, str]:
    try:
        body = json.loads(data)
        return body.get("status"), str(body.get("detail", body))
    except (ValueError, AttributeError):
        return None, data.decode("utf-8", "replace")


ZENOH_TIMEOUT = "Timeout"  # the error reply zenoh itself makes for a query whose timeout passed


def _retry_after_s(response, most_s: float = 10.0) -> float:
    """A 503's Retry-After in seconds (0 without one), at most `most_s`: the server's word on
    when."""
    try:
        return min(most_s, max(0.0, float(response.headers.get("retry-after", 0))))
    except ValueError:  # an HTTP date: not what tcsm sends
        return 0.0


class HttpTransport:
    """The REST API over httpx, with retries of what is safe to retry."""

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        timeout_s: float = 30.0,
        retries: int = 3,
        backoff_s: float = 0.2,
    ) -> None:
        import httpx

        headers = {"accept": "application/msgpack"}
        if token:
            headers["authorization"] = f"Bearer {token}"
        self._httpx = httpx
        self.client = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout_s)
        self.retries = retries
        self.backoff_s = backoff_s

    def call(
        self,
        name: str,
        map_id: str | None = None,
        *,
        params: dict | None = None,
        body: Any = None,
        agent_id: str | None = None,
    ) -> Any:
        operation = OPERATIONS[name]
        if not operation.path:
            raise TcsmError(400, f"{name} is only offered over zenoh")
        path = operation.path.format(map_id=map_id, agent_id=agent_id)
        if body is None:
            content, headers = None, {}
        elif operation.body == "json":
            content, headers = json.dumps(body).encode(), {"content-type": "application/json"}
        else:
            content, headers = packb(body), {"content-type": "application/msgpack"}
        attempts = 1 + (self.retries if operation.safe_to_retry else 0)
        for attempt in range(attempts):
            try:
                response = self.client.request(
                    operation.method, path, params=params, content=content, headers=headers
                )
            except self._httpx.TransportError as error:
                if attempt + 1 == attempts:
                    raise NoReplyError(f"cannot reach {self.client.base_url}: {error}") from None
                time.sleep(self.backoff_s * 2**attempt)
                continue
            if response.status_code == 503 and attempt + 1 < attempts:
                time.sleep(max(self.backoff_s * 2**attempt, _retry_after_s(response)))
                continue
            if response.status_code >= 400:
                _, detail = _error_detail(response.content)
                raise TcsmError(response.status_code, detail)
            if response.status_code == 204 or not response.content:
                return None
            if response.headers.get("content-type", "").startswith("application/octet-stream"):
                return response.content
            return unpackb(response.content)

    def close(self) -> None:
        self.client.close()


class ZenohTransport:
    """The same operations over a zenoh session: queries to the map's owner, puts for poses."""

    def __init__(
        self,
        *,
        session=None,
        connect: list[str] | None = None,
        token: str | None = None,
        server_key: str | list[str] | None = None,
        timeout_s: float = 30.0,
        retries: int = 3,
    ) -> None:
        import zenoh

        from tcsm.schemas.zenoh_config import credentials, zenoh_config

        self._zenoh = zenoh
        # With the server's key, a reply counts only if the server signed it for this query: on an
        # open bus anyone may declare a queryable on the server's keys (tcsm.schemas.signing).
        self.verifier = None if server_key is None else Verifier(server_key)
        self.replies_refused = 0  # replies not signed by a trusted server key, set aside
        self._own_session = session is None
        if session is None:
            mode = "client" if connect else "peer"
            session = None
            if token:
                # A server with tokens admits to its bus only sessions that authenticate with one;
                # one without tokens admits every session but refuses one that brings credentials.
                try:
                    session = zenoh.open(
                        zenoh_config(mode, connect=connect or (), settings=credentials(token))
                    )
                except zenoh.ZError:
                    session = None
            if session is None:
                try:
                    session = zenoh.open(zenoh_config(mode, connect=connect or ()))
                except zenoh.ZError as error:
                    raise NoServerError(
                        "cannot open a zenoh session to "
                        f"{', '.join(connect or ()) or 'the network'}: no router "
                        "listens there, or it holds its limit of sessions (setting "
                        "max_bus_sessions), "
                        f"or it is a tcsm server with tokens, which admits only sessions that "
                        "authenticate with one of its tokens "
                        f"({'not this one' if token else 'none given'}) ({error})"
                    ) from None
        self.session = session
        # The credential travels as each query's attachment, as REST's Authorization header: a query
        # reaches only the server, the one allowed to answer. Never in a put: every subscriber of
        # its key would get it. (A bus with tokens checks every put by its session's identity.)
        self.attachment = f"Bearer {token}".encode() if token else None
        self.timeout_s = timeout_s
        self.retries = retries

    def call(
        self,
        name: str,
        map_id: str | None = None,
        *,
        params: dict | None = None,
        body: Any = None,
        agent_id: str | None = None,
    ) -> Any:
        operation = OPERATIONS[name]
        if not operation.zenoh:
            raise TcsmError(400, f"{name} is only offered over REST")
        payload = None if body is None else packb(body)
        kind, what = operation.key_kind
        if kind == "put":
            self.session.put(keys.pose(map_id, agent_id), payload)
            return None
        if kind == "maps":
            replies = self._get(keys.MAPS, {"accept": "msgpack"}, None, all_replies=True)
            maps = []
            for tree in replies:
                maps.extend(tree["maps"])
            return {"maps": sorted(maps, key=lambda m: m["id"])}
        key = (
            keys.ingest(map_id)
            if kind == "ingest"
            else (keys.query(map_id, what) if kind == "q" else keys.admin(map_id, what))
        )
        wanted = {"accept": "msgpack", **{k: str(v) for k, v in (params or {}).items()}}
        attempts = 1 + (self.retries if operation.safe_to_retry else 0)
        for attempt in range(attempts):
            try:
                return self._get(key, wanted, payload)[0]
            except TcsmError as error:
                if (
                    error.status != 503
                    or attempt + 1 == attempts
                    or isinstance(error, NoServerError)
                ):
                    raise
                time.sleep(0.2 * 2**attempt)
        raise AssertionError("unreachable")

    def _get(
        self, key: str, params: dict, payload: bytes | None, *, all_replies: bool = False
    ) -> list:
        zenoh = self._zenoh
        nonce = ""
        if self.verifier is not None:
            nonce = new_nonce()
            params = {**params, NONCE_PARAMETER: nonce}
        selector = zenoh.Selector(key, params)
        options = {"timeout": self.timeout_s}
        if all_replies or self.verifier is not None:
            # Every reply, not zenoh's one per key: a forged one must not hide the server's.
            options["consolidation"] = zenoh.ConsolidationMode.NONE
        if payload is not None:
            options["payload"] = payload
        if self.attachment is not None:
            options["attachment"] = self.attachment
        answers, errors = [], []
        for reply in self.session.get(selector, **options):
            if reply.ok is not None:
                data = reply.ok.payload.to_bytes()
                if self.verifier is not None:
                    signature = reply.ok.attachment
                    if not self.verifier.verify(
                        str(reply.ok.key_expr),
                        data,
                        None if signature is None else signature.to_bytes(),
                        nonce,
                    ):
                        self.replies_refused += 1
                        log.warning("set aside a reply on %s not signed by the server's key", key)
                        continue
                if str(reply.ok.encoding).startswith("application/octet-stream"):
                    answers.append(data)
                    continue
                try:
                    answers.append(unpackb(data))
                except CodecError:
                    answers.append(json.loads(data))
            else:
                status, detail = _error_detail(reply.err.payload.to_bytes())
                if status is None and detail == ZENOH_TIMEOUT:
                    # zenoh's own reply when the timeout passes with the query unanswered: the
                    # server may have taken it and died, or be slow; not a server error.
                    errors.append(NoReplyError(f"no reply to {key} within {self.timeout_s} s"))
                else:  # error replies carry no signature: one counts only if no answer came
                    errors.append(TcsmError(status or 500, detail))
        if errors and not answers:
            raise errors[0]
        if not answers and not all_replies:
            if self.replies_refused and self.verifier is not None:
                raise NoServerError(
                    f"no reply to {key} signed by the server's key within {self.timeout_s} s "
                    f"(set aside {self.replies_refused} replies so far that were not)"
                )
            map_id = key.split("/")[1]
            raise NoServerError(
                f"no tcsm server on this zenoh network owns map {map_id!r} (no reply to {key} "
                f"within {self.timeout_s} s)"
            )
        return answers

    def close(self) -> None:
        if self._own_session:
            self.session.close()

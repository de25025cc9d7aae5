"""The one builder of zenoh session configs: the server's bus, the client's zenoh transport and the
tests all open their sessions with `zenoh_config` (it lives here because both the server and the
client may import tcsm.schemas; eclipse-zenoh is a core dependency)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import zenoh

# Where `tcsm serve` listens for zenoh unless told otherwise, and where its clients look for it.
DEFAULT_SERVER_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_config(
    mode: str,
    *,
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    file: str | Path | None = None,
    settings: dict[str, Any] | None = None,
) -> zenoh.Config:
    """A session config: the JSON5 `file` if one is given, then `mode` ("router", "peer" or
    "client"), the endpoints to listen on and to connect to, and any other `settings` (key path ->
    JSON value, e.g. {"transport/link/tls": {...}}). Without a file, multicast scouting is off:
    tcsm's sessions find each other by endpoint (loopback by default), never by scouting."""
    config = zenoh.Config.from_file(str(file)) if file else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen := list(listen):
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect := list(connect):
        config.insert_json5("connect/endpoints", json.dumps(connect))
    if not file:
        config.insert_json5("scouting/multicast/enabled", "false")
    for key, value in (settings or {}).items():
        config.insert_json5(key, json.dumps(value))
    return config


def bus_user(secret: str) -> str:
    """A token's zenoh user name on a bus with tokens (`tcsm serve --tokens-file`): derived from its
    secret, so a client needs nothing but its token. The secret is the password."""
    return "tcsm-" + hashlib.sha256(secret.encode()).hexdigest()[:24]


def credentials(secret: str) -> dict[str, Any]:
    """The `settings` of `zenoh_config` that authenticate a session with a token."""
    return {"transport/auth/usrpwd": {"user": bus_user(secret), "password": secret}}

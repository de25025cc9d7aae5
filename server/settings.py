"""Settings of `tcsm serve`: flags over environment (`TCSM_*`) over a TOML file over defaults."""

from __future__ import annotations

import contextvars
import ipaddress
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

_toml_file: contextvars.ContextVar[Path | None] = contextvars.ContextVar(
    "tcsm_toml_file", default=None
)


class ServerSettings(BaseSettings):
    """Everything `tcsm serve` can be told. docs/SETTINGS.md lists exactly these, generated from the
    fields."""

    model_config = SettingsConfigDict(env_prefix="TCSM_", extra="forbid")

    host: str = Field(
        "127.0.0.1",
        description="address to bind; any non-loopback address needs tokens_file or insecure",
    )
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0: any free port)")
    db: Path = Field(Path("tcsm.db"), description="the SQLite database file")
    tokens_file: Path | None = Field(None, description="TOML file of access tokens (see Access)")
    insecure: bool = Field(False, description="allow a non-loopback bind without tokens")
    max_body_bytes: int = Field(
        32 * 2**20, ge=1024, description="largest request body; larger ones get 413"
    )
    max_body_elements: int = Field(
        1_000_000,
        ge=1000,
        description="most elements (values, map keys, lists, maps) in a request body; more get 413",
    )
    max_query_voxels: int = Field(
        2_000_000, ge=1, description="largest voxel answer; larger queries get 422"
    )
    max_maps: int = Field(
        1000, ge=1, description="most maps the server holds; creating one more gets 409"
    )
    max_voxels_in_flight: int = Field(
        4_000_000,
        ge=1,
        description="most voxels the heavy queries in flight "
        "scan together (each its map's); one more waits admission_wait_s, then gets 503",
    )
    admission_wait_s: float = Field(
        1.0,
        ge=0,
        description="longest a heavy query waits for room within "
        "max_voxels_in_flight before its 503",
    )
    max_labels: int = Field(
        4096, ge=1, le=65535, description="most label names a map holds; registering more gets 409"
    )
    ingest_timeout_s: float = Field(
        30.0, gt=0, description="longest wait for an observation's commit"
    )
    synchronous: Literal["FULL", "NORMAL"] = Field("FULL", description="SQLite synchronous mode")
    checkpoint_every_observations: int = Field(
        500, ge=1, description="checkpoint a map after this many observations"
    )
    checkpoint_every_s: float = Field(30.0, gt=0, description="or after this many seconds")
    log_level: Literal["debug", "info", "warning", "error"] = Field(
        "info", description="server log level"
    )
    zenoh: bool = Field(True, description="open the zenoh bus (--no-zenoh: REST only)")
    zenoh_listen: list[str] = Field(
        [],
        description="zenoh endpoints to listen on (router mode); none given: "
        "those of zenoh_config, else tcp/127.0.0.1:7447",
    )
    zenoh_connect: list[str] = Field(
        [], description="zenoh endpoints to connect to (routers, other servers)"
    )
    zenoh_config: Path | None = Field(
        None, description="a zenoh JSON5 config file; the endpoint settings override its endpoints"
    )
    zenoh_deltas: bool | None = Field(
        None,
        description="publish voxel deltas on tcsm/<map>/delta (unset: yes "
        "without tokens, no with tokens, as subscribers show no "
        "credential; yes when the zenoh router admits only the fleet)",
    )
    maps: str = Field(
        "*", description="the maps this server owns: comma-separated ids or globs (lab-*)"
    )
    server_id: str | None = Field(
        None, description="this server's name on the bus (default: its zenoh id)"
    )
    keep_alive_timeout_s: float = Field(
        5.0, gt=0, description="close a keep-alive connection idle this long after a response"
    )
    request_header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="close a connection that has not sent a "
        "request's headers this long after it opened or after its last response",
    )
    max_connections: int = Field(
        1000,
        ge=1,
        description="HTTP connections open at once, and zenoh queries "
        "waiting or being answered; more get 503 (and a connection is closed)",
    )
    max_bus_sessions: int = Field(
        1000,
        ge=1,
        description="zenoh sessions connected to the server's router at "
        "once; one more cannot connect",
    )
    allowed_hosts: list[str] = Field(
        [],
        description="Host header names (no port) that are answered, others "
        "get 400; none given: 127.0.0.1, localhost and ::1 on a "
        "loopback host, any on 0.0.0.0 or ::, else host itself; * for any",
    )

    @property
    def accepted_hosts(self) -> frozenset[str] | None:
        """The Host names answered (lowercase, no port), None for any: allowed_hosts, else from
        host.
        A browser page from any site can send requests to a loopback server by rebinding its own
        name to 127.0.0.1, with that name as Host: checking Host stops it."""
        if self.allowed_hosts:
            return (
                None
                if "*" in self.allowed_hosts
                else frozenset(h.lower().strip("[]") for h in self.allowed_hosts)
            )
        if self.loopback:
            return frozenset({"127.0.0.1", "localhost", "::1", self.host.lower()})
        if self.host in ("0.0.0.0", "::", ""):
            # every address of the machine: its names are not known here (tokens guard it)
            return None
        return frozenset({self.host.lower().strip("[]")})

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings,
        file_secret_settings,
    ):
        toml_file = _toml_file.get()
        sources = [init_settings, env_settings]
        if toml_file is not None:
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=toml_file))
        return tuple(sources)

    @property
    def loopback(self) -> bool:
        return is_loopback_host(self.host)


def is_loopback_host(host: str) -> bool:
    """127.0.0.0/8, ::1 or localhost: only this machine can reach it."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def load_settings(config_file: Path | str | None = None, **flags) -> ServerSettings:
    """Settings from flags (keyword arguments; None means not given), then `TCSM_*` environment
    variables, then the TOML file, then the defaults. ValueError names a bad value or file."""
    if config_file is not None:
        config_file = Path(config_file)
        if not config_file.is_file():
            raise ValueError(f"config file {config_file} does not exist")
    token = _toml_file.set(config_file)
    try:
        return ServerSettings(**{k: v for k, v in flags.items() if v is not None})
    finally:
        _toml_file.reset(token)

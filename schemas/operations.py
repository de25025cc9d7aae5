"""The operation table: everything a client can ask of a tcsm server, each operation defined once.

An operation has a name (what `MapClient`'s transports call it), its REST method and path, its
zenoh key, whether a client may retry it, what its body is, the pydantic model of its query
parameters (each parameter's default and limits: `tcsm.schemas.api`'s `*Query` models) and the
model of its answer. From the table:

- the REST routes (`tcsm.server.app`, `tcsm.server.dashboard`) take their method, path, status and
  answer model (`tcsm.server.operations.route`) and read their query parameters into the model;
- the zenoh bus (`tcsm.server.bus`) answers the keys named here, one handler per operation,
  validating the selector's parameters with the same model;
- the client's transports (`tcsm.client.transports`) route every call by it, and MapClient's
  methods take their defaults from the models;
- `tcsm.schemas.keys.QUERIES` and `ADMIN_OPS` are the table's `q/` and `admin/` keys.

tests/test_operations.py fails when a route, the OpenAPI schema, the bus or the client disagrees.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel

from tcsm.schemas import api


@dataclass(frozen=True)
class Operation:
    name: str
    method: str | None  # HTTP; None: zenoh only
    path: str | None  # HTTP, formatted with map_id and agent_id
    # zenoh: "q/<query>" and "admin/<op>" (tcsm/<map>/...), "ingest" (tcsm/<map>/ingest), "put:pose"
    # (a put on tcsm/<map>/agents/<agent>/pose), "maps" (tcsm/@/maps); None: REST only
    zenoh: str | None
    params: type[BaseModel] | None = None  # the query parameters
    # "json": a JSON body (`body_model`); "wire": msgpack or JSON decoded by tcsm.schemas.codec
    # (arrays allowed), validated by `body_model` if there is one
    body: Literal["json", "wire"] | None = None
    body_model: type[BaseModel] | None = None
    answer: Any = None  # the answer's model (REST's response_model)
    status: int = 200  # REST's status on success
    safe_to_retry: bool = True  # reads, and writes made idempotent by agent_seq
    # What a token needs (tcsm.server.auth): "read" queries, "write" observations, poses and labels,
    # "admin" creating, deleting and checkpointing maps; None: anyone. Both transports check it.
    scope: Literal["read", "write", "admin"] | None = "read"

    @property
    def key_kind(self) -> tuple[str, str]:
        """("q", "voxels"), ("admin", "create"), ("ingest", ""), ("put", "pose"), ("maps", "")."""
        kind, _, name = (self.zenoh or "").replace(":", "/").partition("/")
        return kind, name


MAP = "/v1/maps/{map_id}"
_ALL = (
    Operation("list_maps", "GET", "/v1/maps", "maps", answer=api.MapList),
    Operation(
        "create_map",
        "POST",
        "/v1/maps",
        "admin/create",
        body="json",
        body_model=api.MapCreate,
        answer=api.MapPublic,
        status=201,
        safe_to_retry=False,
        scope="admin",
    ),
    Operation(
        "delete_map", "DELETE", MAP, "admin/delete", status=204, safe_to_retry=False, scope="admin"
    ),
    Operation("stats", "GET", MAP, "q/stats", answer=api.MapPublic),
    Operation("labels", "GET", f"{MAP}/labels", "q/labels", answer=api.LabelsPublic),
    Operation(
        "register_labels",
        "POST",
        f"{MAP}/labels",
        "admin/labels",
        body="json",
        body_model=api.LabelsCreate,
        answer=api.LabelsPublic,
        scope="write",
    ),
    Operation(
        "retire_label",
        "DELETE",
        f"{MAP}/labels",
        "admin/retire-label",
        params=api.RetireLabelQuery,
        answer=api.LabelsPublic,
        safe_to_retry=False,
        scope="admin",
    ),
    Operation(
        "checkpoint",
        "POST",
        f"{MAP}/checkpoint",
        "admin/checkpoint",
        answer=api.MapPublic,
        scope="admin",
    ),
    Operation(
        "ingest",
        "POST",
        f"{MAP}/observations",
        "ingest",
        body="wire",
        answer=api.ObservationAck,
        scope="write",
    ),
    Operation(
        "voxels",
        "GET",
        f"{MAP}/voxels",
        "q/voxels",
        params=api.VoxelsQuery,
        answer=api.VoxelsPublic,
    ),
    Operation(
        "voxel", "GET", f"{MAP}/voxel", "q/voxel", params=api.VoxelQuery, answer=api.VoxelPublic
    ),
    Operation(
        "semantic",
        "GET",
        f"{MAP}/semantic",
        "q/semantic",
        params=api.SemanticQuery,
        answer=api.SemanticPublic,
    ),
    Operation(
        "objects",
        "GET",
        f"{MAP}/objects",
        "q/objects",
        params=api.ObjectsQuery,
        answer=api.ObjectsPublic,
    ),
    Operation(
        "layers",
        "GET",
        f"{MAP}/layers",
        "q/layers",
        params=api.LayersQuery,
        answer=api.LayersPublic,
    ),
    Operation(
        "nearest",
        "GET",
        f"{MAP}/nearest",
        "q/nearest",
        params=api.NearestQuery,
        answer=api.NearestPublic,
    ),
    Operation(
        "los",
        "POST",
        f"{MAP}/los",
        "q/los",
        body="wire",
        body_model=api.LosRequest,
        answer=api.PairwisePublic | api.ViewshedPublic,
    ),
    Operation("agents", "GET", f"{MAP}/agents", "q/agents", answer=api.AgentsPublic),
    # what a replica starts from
    Operation("snapshot", None, None, "q/snapshot", answer=api.SnapshotPublic),
    Operation("export", "GET", f"{MAP}/export", "q/export", params=api.ExportQuery),  # a file
    Operation(
        "pose",
        "POST",
        f"{MAP}/agents/{{agent_id}}/pose",
        "put:pose",
        body="json",
        body_model=api.PoseCreate,
        answer=api.AgentPublic,
        scope="write",
    ),
    # The dashboard's and the operator's: REST only.
    Operation(
        "topdown", "GET", f"{MAP}/topdown", None, params=api.TopDownQuery, answer=api.TopDownPublic
    ),
    Operation("health", "GET", f"{MAP}/health", None, answer=api.MapHealthPublic),
    Operation("events", "GET", f"{MAP}/events", None),  # server-sent events
    Operation("healthz", "GET", "/healthz", None, answer=api.Health, scope=None),
    Operation("metrics", "GET", "/metrics", None),  # Prometheus text
)
OPERATIONS: dict[str, Operation] = {op.name: op for op in _ALL}
BY_ZENOH: dict[str, Operation] = {op.zenoh: op for op in _ALL if op.zenoh}
BY_ROUTE: dict[tuple[str, str], Operation] = {(op.method, op.path): op for op in _ALL if op.path}

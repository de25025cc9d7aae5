"""`MapClient`: the maps of a tcsm server from Python, over HTTP or zenoh, with the same methods.

    client = MapClient.http("http://127.0.0.1:8000")          # or MapClient.zenoh(connect=[...])
    client.create_map("home", voxel_size_m=0.05)
    ids = client.register_labels("home", ["chair", "sofa"])   # name -> class id
    ack = client.post_frame("home", frame)                     # durable once it returns
    chairs = client.semantic("home", "chair")                  # chairs["points_W"]: numpy (N, 3)

Answers with arrays are dicts of numpy arrays (and `seq`); the others are the pydantic models of
`tcsm.schemas.api`. Errors raise TcsmError with the server's status and message; reads and
observations (idempotent by agent_seq) are retried on timeouts and 503s.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tcsm.client.transports import HttpTransport, ZenohTransport
from tcsm.schemas import api
from tcsm.schemas.frame import Frame
from tcsm.schemas.palette import structure_ids
from tcsm.schemas.voxels import VoxelObservation

# Every default is the API's: the operation's model (tcsm.schemas.operations) states it once.
_CREATE, _VOXELS, _SEMANTIC = (
    api.defaults(api.MapCreate),
    api.defaults(api.VoxelsQuery),
    api.defaults(api.SemanticQuery),
)
_OBJECTS, _LAYERS, _EXPORT = (
    api.defaults(api.ObjectsQuery),
    api.defaults(api.LayersQuery),
    api.defaults(api.ExportQuery),
)
_NEAREST = api.defaults(api.NearestQuery)


def _csv(values) -> str | None:
    return None if values is None else ",".join(repr(float(v)) for v in values)


class MapClient:
    """One server (HTTP) or a whole zenoh network of them."""

    def __init__(self, transport) -> None:
        self.transport = transport
        self._settings: dict[str, api.MapPublic] = {}
        # per map, the structure class ids post_voxels reduces with: learnt from the map's labels on
        # the first post, and from what this client registers
        self._structure: dict[str, tuple[int, ...]] = {}

    @classmethod
    def http(cls, url: str = "http://127.0.0.1:8000", **options) -> MapClient:
        """Over REST; options: token, timeout_s, retries."""
        return cls(HttpTransport(url, **options))

    @classmethod
    def zenoh(cls, *, session=None, connect: list[str] | None = None, **options) -> MapClient:
        """Over zenoh: an open session, or endpoints to connect to (e.g. ["tcp/127.0.0.1:7447"]);
        options: token, server_key (the server's `ed25519:...` key, or a list of keys: only replies
        signed by one of them are taken), timeout_s, retries."""
        return cls(ZenohTransport(session=session, connect=connect, **options))

    def close(self) -> None:
        self.transport.close()

    def __enter__(self) -> MapClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ maps
    def create_map(
        self,
        map_id: str,
        *,
        voxel_size_m: float = _CREATE["voxel_size_m"],
        rule: str = _CREATE["rule"],
        gamma: float = _CREATE["gamma"],
        max_classes: int = _CREATE["max_classes"],
        free_space: str = _CREATE["free_space"],
        depth_edge_ratio: float = _CREATE["depth_edge_ratio"],
    ) -> api.MapPublic:
        spec = api.MapCreate(
            id=map_id,
            voxel_size_m=voxel_size_m,
            rule=rule,
            gamma=gamma,
            max_classes=max_classes,
            free_space=free_space,
            depth_edge_ratio=depth_edge_ratio,
        )
        return api.MapPublic.model_validate(
            self.transport.call("create_map", map_id, body=spec.model_dump())
        )

    def list_maps(self) -> list[api.MapPublic]:
        return api.MapList.model_validate(self.transport.call("list_maps")).maps

    def delete_map(self, map_id: str) -> None:
        self._settings.pop(map_id, None)
        self._structure.pop(map_id, None)
        self.transport.call("delete_map", map_id)

    def stats(self, map_id: str) -> api.MapPublic:
        info = api.MapPublic.model_validate(self.transport.call("stats", map_id))
        self._settings[map_id] = info
        return info

    def checkpoint(self, map_id: str) -> api.MapPublic:
        return api.MapPublic.model_validate(self.transport.call("checkpoint", map_id))

    # ------------------------------------------------------------------ labels
    def labels(self, map_id: str) -> dict[int, str]:
        answer = api.LabelsPublic.model_validate(self.transport.call("labels", map_id))
        return {int(k): v for k, v in answer.labels.items()}

    def retire_label(self, map_id: str, name: str) -> dict[int, str]:
        """Retire a label no voxel holds as its label (an admin's); the labels that remain."""
        answer = api.LabelsPublic.model_validate(
            self.transport.call("retire_label", map_id, params={"name": name})
        )
        return {int(k): v for k, v in answer.labels.items()}

    def register_labels(self, map_id: str, names: list[str]) -> dict[str, int]:
        """Class ids of the names, registering the new ones."""
        answer = api.LabelsPublic.model_validate(
            self.transport.call("register_labels", map_id, body={"names": list(names)})
        )
        by_name = {v: int(k) for k, v in answer.labels.items()}
        self._structure[map_id] = structure_ids({int(k): v for k, v in answer.labels.items()})
        return {name: by_name[name] for name in names}

    # ------------------------------------------------------------------ observations
    def post_frame(self, map_id: str, frame: Frame) -> api.ObservationAck:
        """Send a frame as it is; the server reduces it."""
        return self.post_observation(map_id, frame)

    def post_voxels(self, map_id: str, frame: Frame) -> api.ObservationAck:
        """Voxelize the frame here (`VoxelObservation.from_frame`, with the map's settings) and send
        the much smaller voxel observation: the map's result is the same."""
        settings = self._settings.get(map_id) or self.stats(map_id)
        structure = ()
        if settings.free_space == "decay":
            if map_id not in self._structure:
                self._structure[map_id] = structure_ids(self.labels(map_id))
            structure = self._structure[map_id]
        observation = VoxelObservation.from_frame(
            frame,
            settings.voxel_size_m,
            settings.rule,
            settings.gamma,
            settings.free_space,
            settings.depth_edge_ratio,
            structure,
        )
        return self.post_observation(map_id, observation)

    def post_observation(
        self, map_id: str, observation: Frame | VoxelObservation
    ) -> api.ObservationAck:
        return api.ObservationAck.model_validate(
            self.transport.call("ingest", map_id, body=observation.to_wire())
        )

    def pose(self, map_id: str, agent_id: str, T_W_S, stamp_s: float | None = None) -> None:
        """A pose heartbeat (over zenoh a put: nothing comes back)."""
        body = {"T_W_S": np.asarray(T_W_S, dtype=float).reshape(4, 4).tolist(), "stamp_s": stamp_s}
        self.transport.call("pose", map_id, agent_id=agent_id, body=body)

    # ------------------------------------------------------------------ queries
    def voxels(
        self,
        map_id: str,
        *,
        box=None,
        label: str | int | None = None,
        min_confidence: float = _VOXELS["min_confidence"],
        since_seq: int = _VOXELS["since_seq"],
        fields=api.DEFAULT_VOXEL_FIELDS,
    ) -> dict[str, Any]:
        params = {
            "box": _csv(box),
            "label": label,
            "min_confidence": min_confidence,
            "since_seq": since_seq,
            "fields": ",".join(fields),
        }
        return self.transport.call("voxels", map_id, params=_present(params))

    def voxel(self, map_id: str, point_W) -> api.VoxelPublic:
        x, y, z = (float(v) for v in point_W)
        return api.VoxelPublic.model_validate(
            self.transport.call("voxel", map_id, params={"x": x, "y": y, "z": z})
        )

    def semantic(
        self,
        map_id: str,
        label: str | int,
        *,
        min_confidence: float = _SEMANTIC["min_confidence"],
        box=None,
    ) -> dict[str, Any]:
        params = {"label": label, "min_confidence": min_confidence, "box": _csv(box)}
        return self.transport.call("semantic", map_id, params=_present(params))

    def objects(
        self,
        map_id: str,
        label: str | int | None = None,
        *,
        near_W=None,
        radius_m: float | None = None,
        min_confidence: float = _OBJECTS["min_confidence"],
        seen_since_seq: int = _OBJECTS["seen_since_seq"],
        min_voxels: int = _OBJECTS["min_voxels"],
        structure: bool = _OBJECTS["structure"],
    ) -> api.ObjectsPublic:
        params = {
            "label": label,
            "near": _csv(near_W),
            "radius_m": radius_m,
            "min_confidence": min_confidence,
            "seen_since_seq": seen_since_seq,
            "min_voxels": min_voxels,
            "structure": structure or None,
        }
        return api.ObjectsPublic.model_validate(
            self.transport.call("objects", map_id, params=_present(params))
        )

    def nearest(
        self,
        map_id: str,
        label: str | int,
        near_W,
        *,
        limit: int = _NEAREST["limit"],
        reach_m: float = _NEAREST["reach_m"],
        detour_m: float = _NEAREST["detour_m"],
        min_confidence: float = _NEAREST["min_confidence"],
        min_voxels: int = _NEAREST["min_voxels"],
        floor_z_m: float = _NEAREST["floor_z_m"],
        seed_radius_m: float = _NEAREST["seed_radius_m"],
    ) -> api.NearestPublic:
        """The objects of `label` nearest `near_W` (x, y or x, y, z): by the walk over the navigable
        layer where the layers have one (`distance_by` "path"), else by the straight line."""
        params = {
            "label": label,
            "near": _csv(near_W),
            "limit": limit,
            "reach_m": reach_m,
            "detour_m": detour_m,
            "min_confidence": min_confidence,
            "min_voxels": min_voxels,
            "floor_z_m": floor_z_m,
            "seed_radius_m": seed_radius_m,
        }
        return api.NearestPublic.model_validate(
            self.transport.call("nearest", map_id, params=params)
        )

    def layers(
        self,
        map_id: str,
        box,
        *,
        agent_xy_W=None,
        classes=(),
        floor_z_m: float = _LAYERS["floor_z_m"],
        step_height_m: float = _LAYERS["step_height_m"],
        agent_height_m: float = _LAYERS["agent_height_m"],
        wall_min_height_m: float = _LAYERS["wall_min_height_m"],
        seed_radius_m: float = _LAYERS["seed_radius_m"],
        wall_labels=api.DEFAULT_WALL_LABELS,
    ) -> dict[str, Any]:
        params = {
            "box": _csv(box),
            "agent": _csv(agent_xy_W),
            "classes": ",".join(map(str, classes)) or None,
            "floor_z_m": floor_z_m,
            "step_height_m": step_height_m,
            "agent_height_m": agent_height_m,
            "wall_min_height_m": wall_min_height_m,
            "seed_radius_m": seed_radius_m,
            "wall_labels": ",".join(wall_labels),
        }
        return self.transport.call("layers", map_id, params=_present(params))

    def los(self, map_id: str, origins, targets, *, dims: str = "2d", **profile) -> dict[str, Any]:
        """Pairwise line of sight: answer["clear"][a, b] says whether origin a sees target b."""
        body = {
            "form": "pairwise",
            "dims": dims,
            "origins": np.asarray(origins, dtype=np.float64),
            "targets": np.asarray(targets, dtype=np.float64),
            **profile,
        }
        return self.transport.call("los", map_id, body=body)

    def viewshed(
        self, map_id: str, targets, range_m: float, *, box=None, **profile
    ) -> dict[str, Any]:
        """The grid cells that see at least one target within range_m (BLOS's proxy region)."""
        body = {
            "form": "viewshed",
            "targets": np.asarray(targets, dtype=np.float64),
            "range_m": range_m,
            **({"box": [float(v) for v in box]} if box is not None else {}),
            **profile,
        }
        return self.transport.call("los", map_id, body=body)

    def agents(self, map_id: str) -> api.AgentsPublic:
        return api.AgentsPublic.model_validate(self.transport.call("agents", map_id))

    def export(self, map_id: str, format: str = _EXPORT["format"]) -> bytes:  # noqa: A002 - the REST parameter's name
        return self.transport.call("export", map_id, params={"format": format})

    def snapshot(self, map_id: str) -> dict[str, Any]:
        """Every voxel (index, label, confidence) at a seq: zenoh only."""
        return self.transport.call("snapshot", map_id)


def _present(params: dict) -> dict:
    return {k: v for k, v in params.items() if v is not None}

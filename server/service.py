"""The map service: the one ingest path and the one query implementation behind every transport.

REST (`tcsm.server.app`) and the zenoh bus hand decoded payloads and parameters to a MapService
and encode what it returns, so both give the same answers and the same error messages. Answers
are wire trees for `tcsm.schemas.codec` (dicts with numpy arrays) or pydantic models; errors are
ServiceError with the HTTP status that fits.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tcsm.schemas import api
from tcsm.schemas.camera import IntrinsicsError, PoseError, validate_pose
from tcsm.schemas.codec import CodecError, LimitError, check_elements, loads_json, unpackb
from tcsm.schemas.frame import UNLABELED, Frame, ObservationError
from tcsm.schemas.palette import agent_colour, class_colours, structure_ids
from tcsm.schemas.signing import Signer
from tcsm.schemas.voxels import VoxelObservation, observation_from_wire, unpack_keys, voxel_centers
from tcsm.server.admission import Admission, Busy
from tcsm.server.export import export_sqlite, write_ply
from tcsm.server.layers import (
    MAX_GRID_CELLS,
    Grid,
    LayerError,
    LayerParams,
    layers_box,
    layers_of_cloud,
    path_lengths,
)
from tcsm.server.los import check_pairwise, pairwise_2d, pairwise_3d, viewshed
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings, RemovalsForgotten, TooManyVoxels
from tcsm.server.objects import MapObject
from tcsm.server.reduction import reduce_frame
from tcsm.server.store import AgentInfo, LabelInUse, MapExists, Store, StoreError, TooManyLabels

MAX_OCCUPANCY_VOXELS = 64_000_000


class ServiceError(Exception):
    """A request the service refuses; `status` is the HTTP status, the text says what and why."""

    status = 400

    def __init__(
        self, message: str, status: int | None = None, *, retry_after_s: int | None = None
    ) -> None:
        super().__init__(message)
        self.message = message
        self.retry_after_s = retry_after_s  # REST's Retry-After, for a 503 that will pass
        if status is not None:
            self.status = status


class BadRequest(ServiceError):
    status = 400


class NotFound(ServiceError):
    status = 404


class Conflict(ServiceError):
    status = 409


class Invalid(ServiceError):
    status = 422


class Unavailable(ServiceError):
    status = 503


@dataclass
class IngestTiming:
    """Where an ingest spent its time: validating and reducing the payload, then waiting for the
    writer to log, commit and apply it."""

    reduce_s: float
    commit_s: float


def _unknown_map_is_404(method):
    """An unknown map is a 404: the store raises KeyError naming it (also for a map deleted while
    a request on it was under way)."""

    @functools.wraps(method)
    def wrapped(self, map_id, *args, **kwargs):
        try:
            return method(self, map_id, *args, **kwargs)
        except KeyError as error:
            text = str(error.args[0]) if error.args else ""
            raise NotFound(text if text.startswith("no map") else f"no map {map_id!r}") from None

    return wrapped


def _heavy(method):
    """A query that scans the map's voxels: admitted by its cost, the voxels the map holds, within
    the budget for all queries in flight (`tcsm.server.admission`); 503 with Retry-After if no
    room came within the wait."""

    @functools.wraps(method)
    def wrapped(self, map_id, *args, **kwargs):
        self._settings(map_id)
        cost = self._read(map_id, lambda m: m.n_voxels)
        try:
            with self.admission.admit(cost):  # (only the admission raises Busy)
                return method(self, map_id, *args, **kwargs)
        except Busy as error:
            raise Unavailable(error.message, retry_after_s=error.retry_after_s) from None

    return wrapped


def parse_numbers(text: str | None, count: tuple[int, ...], name: str) -> tuple[float, ...] | None:
    """`1.5,2,-3` -> (1.5, 2.0, -3.0); 422 naming the parameter when it is not `count` numbers."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) not in count or not all(math.isfinite(v) for v in values):
        shape = " or ".join(str(c) for c in count)
        raise Invalid(f"{name} must be {shape} finite numbers separated by commas, got {text!r}")
    return values


def body_too_large(max_body_bytes: int) -> str:
    """What a body over max_body_bytes is told, over REST (`tcsm.server.app.BodyLimit`) and
    zenoh."""
    return (
        f"the request body is larger than the limit of {max_body_bytes} bytes (setting "
        "max_body_bytes)"
    )


def too_many_elements(max_body_elements: int) -> str:
    return (
        f"the request body has more than {max_body_elements} elements (values, map keys, lists and "
        "maps; setting max_body_elements): send long lists of numbers as arrays (the wire format's "
        "dtype/shape/data), or fewer of them"
    )


class MapService:
    """Everything a transport can ask of the maps of one store."""

    def __init__(
        self,
        store: Store,
        *,
        max_query_voxels: int = 2_000_000,
        ingest_timeout_s: float = 30.0,
        max_body_bytes: int = 32 * 2**20,
        max_body_elements: int = 1_000_000,
        max_maps: int = 1000,
        max_labels: int = 4096,
        max_voxels_in_flight: int = 4_000_000,
        admission_wait_s: float = 1.0,
    ) -> None:
        self.store = store
        # Seconds ingests spent decoding and reducing their payloads, then waiting for the writer
        # (every transport's, for /metrics' `tcsm_ingest_stage_seconds`), and their count.
        self.ingest_stages = {"reduce": 0.0, "wait": 0.0}
        self.ingests = 0
        self._ingest_stages_lock = threading.Lock()
        self.signer = Signer(store.signing_key())  # signs what the bus sends (tcsm.schemas.signing)
        self.admission = Admission(max_voxels_in_flight, admission_wait_s)
        self.max_maps = max_maps
        self.max_labels = max_labels
        self.max_query_voxels = max_query_voxels
        self.ingest_timeout_s = ingest_timeout_s
        self.max_body_bytes = max_body_bytes
        self.max_body_elements = max_body_elements
        # the bus narrows it to this server's maps
        self.owns: Callable[[str], bool] = lambda map_id: True

    # ------------------------------------------------------------------ bodies
    def check_body_size(self, n_bytes: int) -> None:
        """413 for a body over max_body_bytes (before it is even copied)."""
        if n_bytes > self.max_body_bytes:
            raise ServiceError(body_too_large(self.max_body_bytes), 413)

    def decode_body(self, data: bytes, form: str | None = None) -> Any:
        """A request body as a wire tree, for every transport: `form` "msgpack" or "json" (None, as
        on zenoh: JSON if it starts like a JSON object, else msgpack). Over max_body_bytes or
        max_body_elements it is a 413 before anything is decoded, so that its decoding costs at most
        about 70 bytes an element; CodecError if it does not decode (each transport says so in its
        words). Blocking: transports call it off their event loop."""
        self.check_body_size(len(data))
        if form is None:
            form = "json" if data[:1].isspace() or data[:1] == b"{" else "msgpack"
        decode = unpackb if form == "msgpack" else loads_json
        try:
            return decode(data, max_bytes=self.max_body_bytes, max_elements=self.max_body_elements)
        except LimitError as error:
            raise self._limit_error(error) from None

    def check_json_body(self, data: bytes) -> None:
        """413 for a JSON body that another parser (FastAPI's, for its pydantic bodies) would expand
        past max_body_bytes or max_body_elements."""
        self.check_body_size(len(data))
        try:
            check_elements(data, max_elements=self.max_body_elements, form="json")
        except LimitError as error:
            raise self._limit_error(error) from None

    def _limit_error(self, error: LimitError) -> ServiceError:
        if error.limit == "max_bytes":
            return ServiceError(body_too_large(self.max_body_bytes), 413)
        return ServiceError(too_many_elements(self.max_body_elements), 413)

    # ------------------------------------------------------------------ maps
    def create_map(self, spec: api.MapCreate) -> api.MapPublic:
        if not self.owns(spec.id):
            raise Conflict(
                f"this server does not own map {spec.id!r} (setting maps); create it on the server "
                "that owns it"
            )
        try:
            settings = MapSettings(
                voxel_size_m=spec.voxel_size_m,
                rule=spec.rule,
                gamma=spec.gamma,
                max_classes=spec.max_classes,
                free_space=spec.free_space,
                depth_edge_ratio=spec.depth_edge_ratio,
            )
        except ValueError as error:
            raise Invalid(str(error)) from None
        held = self.store.map_ids()
        if spec.id not in held and len(held) >= self.max_maps:
            raise Conflict(
                f"this server holds its limit of {self.max_maps} maps (setting max_maps); delete "
                f"one first, or create {spec.id!r} on another server"
            )
        try:
            self.store.create_map(spec.id, settings)
        except MapExists as error:
            raise Conflict(str(error)) from None
        except StoreError as error:
            raise Unavailable(str(error)) from None
        return self.map_info(spec.id)

    @_unknown_map_is_404
    def delete_map(self, map_id: str) -> None:
        self._settings(map_id)
        try:
            self.store.delete_map(map_id)
        except StoreError as error:
            raise Unavailable(str(error)) from None

    def map_ids(self) -> list[str]:
        return self.store.map_ids()

    @_unknown_map_is_404
    def map_info(self, map_id: str) -> api.MapPublic:
        settings = self._settings(map_id)
        names = self.store.labels(map_id)

        def read(semantic_map: SemanticMap):
            return semantic_map.counts(), semantic_map.nbytes

        counts, nbytes = self._read(map_id, read)
        agents = self.store.agents(map_id)
        return api.MapPublic(
            id=map_id,
            voxel_size_m=settings.voxel_size_m,
            rule=settings.rule,
            gamma=settings.gamma,
            max_classes=settings.max_classes,
            free_space=settings.free_space,
            depth_edge_ratio=settings.depth_edge_ratio,
            seq=counts.seq,
            checkpoint_seq=self.store.checkpoint_seq(map_id),
            voxels=counts.voxels,
            blocks=counts.blocks,
            memory_bytes=nbytes,
            labels=len(names),
            agents=len(agents),
            observations=sum(a.observations for a in agents),
            queue_depth=self.store.queue_depth(map_id),
            per_class={names.get(c, str(c)): n for c, n in counts.per_class.items()},
        )

    @_unknown_map_is_404
    def checkpoint(self, map_id: str) -> api.MapPublic:
        self._settings(map_id)
        try:
            self.store.checkpoint(map_id)
        except StoreError as error:
            raise Unavailable(str(error)) from None
        return self.map_info(map_id)

    # ------------------------------------------------------------------ labels
    @_unknown_map_is_404
    def labels(self, map_id: str) -> api.LabelsPublic:
        self._settings(map_id)
        seq = self._read(map_id, lambda m: m.seq)
        return _labels_public(seq, self.store.labels(map_id))

    @_unknown_map_is_404
    def register_labels(self, map_id: str, names: list[str]) -> api.LabelsPublic:
        self._settings(map_id)
        try:
            self.store.register_labels(map_id, names, max_labels=self.max_labels)
        except TooManyLabels as error:
            raise Conflict(str(error)) from None
        except ValueError as error:
            raise Invalid(str(error)) from None
        except StoreError as error:
            raise Unavailable(str(error)) from None
        return self.labels(map_id)

    @_unknown_map_is_404
    def retire_label(self, map_id: str, name: str) -> api.LabelsPublic:
        """Forget a label no voxel holds as its label; its class id is never given again."""
        self._settings(map_id)
        names = self.store.labels(map_id)
        if name not in names.values():
            known = ", ".join(sorted(names.values())) or "none registered"
            raise NotFound(f"map {map_id!r} has no label {name!r}; its labels: {known}")
        try:
            self.store.retire_label(map_id, name)
        except LabelInUse as error:
            raise Conflict(str(error)) from None
        except ValueError as error:  # retired meanwhile
            raise NotFound(str(error)) from None
        except StoreError as error:
            raise Unavailable(str(error)) from None
        return self.labels(map_id)

    @_unknown_map_is_404
    def resolve_label(self, map_id: str, label: str | int) -> int:
        """A class id from a name or an id (given as an int or a string of digits)."""
        names = self.store.labels(map_id)
        text = str(label).strip()
        if text.isascii() and text.isdigit():  # not "²": str.isdigit says yes, int() says no
            class_id = int(text)
            if class_id >= UNLABELED:
                raise Invalid(f"label {class_id} is not a class id; ids are 0..{UNLABELED - 1}")
            return class_id
        for class_id, name in names.items():
            if name == text:
                return class_id
        known = ", ".join(sorted(names.values())) or "none registered"
        raise NotFound(f"map {map_id!r} has no label {text!r}; its labels: {known}")

    # ------------------------------------------------------------------ ingest
    def ingest_stage_seconds(self) -> tuple[dict[str, float], int]:
        """Seconds every ingest so far spent reducing and waiting for the writer, and how many."""
        with self._ingest_stages_lock:
            return dict(self.ingest_stages), self.ingests

    @_unknown_map_is_404
    def decode_observation(self, map_id: str, tree: Any) -> VoxelObservation:
        """Validate a decoded payload into the voxel observation that is logged (frames are
        reduced here, in the caller's thread); the store checks its class ids against the map's
        labels, for every transport."""
        settings = self._settings(map_id)
        try:
            observation = observation_from_wire(tree)
            if isinstance(observation, Frame):
                observation = reduce_frame(
                    observation, settings, self.store.structure_class_ids(map_id)
                )
        except (ObservationError, CodecError, PoseError, IntrinsicsError) as error:
            raise Invalid(str(error)) from None
        except (TypeError, ValueError) as error:
            raise Invalid(f"invalid observation: {error}") from None
        return observation

    @_unknown_map_is_404
    def ingest(self, map_id: str, tree: Any) -> tuple[api.ObservationAck, IngestTiming]:
        """Decode, validate, log, apply; returns once the observation is durable."""
        started = time.perf_counter()
        observation = self.decode_observation(map_id, tree)
        reduced = time.perf_counter()
        try:
            ack = self.store.submit(map_id, observation).result(timeout=self.ingest_timeout_s)
        except ObservationError as error:
            raise Invalid(str(error)) from None
        except StoreError as error:
            raise Unavailable(str(error)) from None
        except FutureTimeout:
            raise Unavailable(
                f"the observation was not committed within {self.ingest_timeout_s} s; retry with "
                "the same agent_seq (a retry is harmless)"
            ) from None
        timing = IngestTiming(reduced - started, time.perf_counter() - reduced)
        with self._ingest_stages_lock:
            self.ingest_stages["reduce"] += timing.reduce_s
            self.ingest_stages["wait"] += timing.commit_s
            self.ingests += 1
        return (
            api.ObservationAck(
                map_id=map_id,
                seq=ack.seq,
                duplicate=ack.duplicate,
                voxels_updated=ack.voxels_updated,
                agent_id=observation.agent_id,
                agent_seq=observation.agent_seq,
            ),
            timing,
        )

    # ------------------------------------------------------------------ queries
    @_unknown_map_is_404
    @_heavy
    def voxels(self, map_id: str, query: api.VoxelsQuery) -> dict:
        box, fields = parse_numbers(query.box, (6,), "box"), query.field_names()
        settings = self._settings(map_id)
        unknown = sorted(set(fields) - set(api.VOXEL_FIELDS))
        if unknown or not fields:
            raise Invalid(
                f"fields must be some of {', '.join(api.VOXEL_FIELDS)}, got "
                f"{', '.join(fields) or 'none'}"
            )
        class_id = None if query.label is None else self.resolve_label(map_id, query.label)
        lo, hi = _box3(box)

        def read(m: SemanticMap):
            cloud = m.voxels(
                lo,
                hi,
                label=class_id,
                min_confidence=query.min_confidence,
                since_seq=query.since_seq,
                max_voxels=self.max_query_voxels,
            )
            return cloud, (
                unpack_keys(m.removed_since(query.since_seq)) if query.since_seq > 0 else None
            )

        try:
            cloud, removed = self._read(map_id, read)
        except RemovalsForgotten as error:
            raise Invalid(
                f"since_seq {query.since_seq} is older than the removals map {map_id} remembers "
                f"({error}); ask since_seq=0 for the whole map"
            ) from None
        columns = {
            "index": lambda: cloud.index.astype(np.int32, copy=False),
            "label": lambda: cloud.label.astype(np.uint16, copy=False),
            "confidence": lambda: cloud.confidence.astype(np.float32, copy=False),
            "hits": lambda: cloud.hits.astype(np.uint32, copy=False),
            "last_seq": lambda: cloud.last_seq.astype(np.uint32, copy=False),
        }
        tree = {"seq": cloud.seq, "voxel_size_m": settings.voxel_size_m, "count": len(cloud)}
        tree.update({name: columns[name]() for name in api.VOXEL_FIELDS if name in fields})
        if removed is not None:
            centres = voxel_centers(removed, settings.voxel_size_m)
            inside = (
                np.all((centres >= lo) & (centres <= hi), axis=1) if lo is not None else slice(None)
            )
            tree["removed"] = removed[inside].astype(np.int32, copy=False)
        return tree

    @_unknown_map_is_404
    @_heavy
    def snapshot(self, map_id: str) -> dict:
        """Every voxel (index, label, confidence) and the seq they reflect, with no size limit."""
        settings = self._settings(map_id)
        cloud = self._read(map_id, lambda m: m.voxels())
        return {
            "seq": cloud.seq,
            "voxel_size_m": settings.voxel_size_m,
            "count": len(cloud),
            "index": cloud.index.astype(np.int32, copy=False),
            "label": cloud.label.astype(np.uint16, copy=False),
            "confidence": cloud.confidence.astype(np.float32, copy=False),
        }

    @_unknown_map_is_404
    @_heavy
    def semantic(self, map_id: str, query: api.SemanticQuery) -> dict:
        box = parse_numbers(query.box, (6,), "box")
        self._settings(map_id)
        class_id = self.resolve_label(map_id, query.label)
        lo, hi = _box3(box)
        cloud = self._read(
            map_id,
            lambda m: m.semantic(
                class_id,
                min_confidence=query.min_confidence,
                box_min_W=lo,
                box_max_W=hi,
                max_voxels=self.max_query_voxels,
            ),
        )
        return {
            "seq": cloud.seq,
            "label": class_id,
            "label_name": self.store.labels(map_id).get(class_id),
            "count": len(cloud),
            "points_W": cloud.centers_W.astype(np.float32),
            "confidence": cloud.confidence.astype(np.float32),
            "index": cloud.index,
        }

    @_unknown_map_is_404
    def voxel(self, map_id: str, point_W: tuple[float, float, float]) -> api.VoxelPublic:
        settings = self._settings(map_id)
        if not all(math.isfinite(v) for v in point_W):
            raise Invalid(f"x, y and z must be finite numbers, got {list(point_W)}")
        info = self._read(map_id, lambda m: m.voxel_at(point_W))
        if info is None:
            raise NotFound(
                f"no voxel of map {map_id!r} holds the point {list(point_W)}: never observed"
            )
        names = self.store.labels(map_id)
        return api.VoxelPublic(
            seq=info.seq,
            index=list(info.index),
            center_W=[(i + 0.5) * settings.voxel_size_m for i in info.index],
            label=info.label,
            label_name=names.get(info.label),
            classes={str(c): v for c, v in info.classes.items()},
            names={str(c): names.get(c) for c in info.classes},
            hits=info.hits,
            last_seq=info.last_seq,
        )

    @_unknown_map_is_404
    def objects(self, map_id: str, query: api.ObjectsQuery) -> api.ObjectsPublic:
        near_W = parse_numbers(query.near, (3,), "near")
        self._settings(map_id)
        label, radius_m, min_confidence = query.label, query.radius_m, query.min_confidence
        class_id = None if label is None else self.resolve_label(map_id, label)
        if radius_m is not None and near_W is None:
            raise Invalid("radius_m needs a point: give near=x,y,z")
        if near_W is not None and not all(math.isfinite(v) for v in near_W):
            raise Invalid(f"near must be finite numbers, got {list(near_W)}")
        if not 0.0 <= min_confidence <= 1.0:
            raise Invalid(f"min_confidence must be in [0, 1], got {min_confidence}")
        try:
            found, seq = self.store.live_objects(
                map_id, class_id, min_confidence=min_confidence, max_voxels=self.max_query_voxels
            )
        except ValueError as error:  # the from-scratch path's bound
            raise Invalid(str(error)) from None
        names = self.store.labels(map_id)
        structure = set() if query.structure or class_id is not None else set(structure_ids(names))
        out = []
        for o in found:
            distance = (
                None if near_W is None else float(np.linalg.norm(o.centroid_W - np.asarray(near_W)))
            )
            if (
                (radius_m is not None and distance > radius_m)
                or o.last_seen_seq <= query.seen_since_seq
                or o.voxels < query.min_voxels
                or o.label in structure
            ):
                continue
            out.append(_object_public(o, names, distance))
        if near_W is not None:
            out.sort(key=lambda o: o.distance_m)
        return api.ObjectsPublic(seq=seq, objects=out)

    @_unknown_map_is_404
    @_heavy
    def nearest(self, map_id: str, query: api.NearestQuery) -> api.NearestPublic:
        """The objects of a class nearest a point, by the walk over the navigable layer where the
        layers have one (to a navigable cell within reach_m of the object's box from above), else by
        the straight line; nearest first. One answer for agents and the dashboard alike."""
        near = parse_numbers(query.near, (2, 3), "near")
        found = self.objects(
            map_id,
            api.ObjectsQuery(
                label=query.label, min_confidence=query.min_confidence, min_voxels=query.min_voxels
            ),
        )
        settings = self._settings(map_id)
        x, y = near[0], near[1]
        walk = None
        if found.objects:
            margin = query.reach_m + query.detour_m
            low = np.min([o.bbox_min_W[:2] for o in found.objects] + [[x, y]], axis=0) - margin
            high = np.max([o.bbox_max_W[:2] for o in found.objects] + [[x, y]], axis=0) + margin
            try:
                grid = Grid.for_box(*low, *high, settings.voxel_size_m)
            except LayerError:
                grid = None  # a box too large to walk: straight lines
            if grid is not None:
                params = self._params(
                    map_id,
                    query.profile(),
                    agent_xy_W=(x, y),
                    seed_radius_m=query.seed_radius_m,
                    classes=(),
                )
                layers = self._layers(map_id, grid, params)
                walk = (
                    grid,
                    path_lengths(layers.navigable, grid, (x, y), query.seed_radius_m),
                    layers.wall,
                )
        out = []
        for o in found.objects:
            straight = float(np.hypot(o.centroid_W[0] - x, o.centroid_W[1] - y))
            path = (
                _walk_to_box(walk, o.bbox_min_W, o.bbox_max_W, query.reach_m) if walk else math.inf
            )
            by, distance = ("path", path) if math.isfinite(path) else ("straight", straight)
            out.append(
                api.NearestObjectPublic(
                    **{**o.model_dump(), "distance_m": distance, "distance_by": by}
                )
            )
        out.sort(key=lambda o: o.distance_m)
        return api.NearestPublic(seq=found.seq, near_W=list(near), objects=out[: query.limit])

    @_unknown_map_is_404
    @_heavy
    def layers(self, map_id: str, query: api.LayersQuery) -> dict:
        agent_xy_W = parse_numbers(query.agent, (2,), "agent")
        box = parse_numbers(query.box, (4,), "box")
        settings = self._settings(map_id)
        class_ids = list(dict.fromkeys(self.resolve_label(map_id, c) for c in query.class_names()))
        params = self._params(
            map_id,
            query.profile(),
            agent_xy_W=agent_xy_W,
            seed_radius_m=query.seed_radius_m,
            classes=tuple(class_ids),
        )
        grid = self._grid(box, settings.voxel_size_m)
        layers = self._layers(map_id, grid, params)
        names = self.store.labels(map_id)
        tree = {"seq": layers.seq, "grid": _grid_tree(grid)}
        for name in ("navigable", "obstacle", "wall", "frontier", "explored", "floor"):
            tree[name] = getattr(layers, name)
        tree["best_confidence"] = {
            names.get(c, str(c)): layers.best_confidence[c] for c in class_ids
        }
        return tree

    @_unknown_map_is_404
    @_heavy
    def top_down(self, map_id: str, query: api.TopDownQuery) -> dict:
        """The map from above: per voxel column of the map's extent (all its voxels), the label of
        its highest voxel with a centre in [z_min_m, z_max_m] (UNLABELED where none); the
        dashboard's image."""
        z_min_m, z_max_m = query.z_min_m, query.z_max_m
        if not (math.isfinite(z_min_m) and math.isfinite(z_max_m)) or z_min_m > z_max_m:
            raise Invalid(
                f"the height slice must be finite with z_min_m <= z_max_m, got [{z_min_m}, "
                f"{z_max_m}]"
            )
        settings = self._settings(map_id)
        vs = settings.voxel_size_m
        hidden = np.array(
            [
                UNLABELED if c == str(UNLABELED) else self.resolve_label(map_id, c)
                for c in query.hidden()
            ],
            np.int64,
        )

        def read(semantic_map: SemanticMap):
            cloud = semantic_map.voxels()
            return cloud.index, cloud.label, cloud.confidence, semantic_map.seq

        index, label, confidence, seq = self._read(map_id, read)
        if len(index) == 0:
            grid_tree = {"origin_W": [0.0, 0.0], "resolution_m": vs, "shape": [0, 0]}
            return {
                "seq": seq,
                "grid": grid_tree,
                "labels": np.zeros((0, 0), np.uint16),
                "top_k": np.zeros((0, 0), np.int32),
            }
        # The image spans the whole map whatever the slice, so that changing the slice moves
        # nothing.
        lo, hi = index[:, :2].min(axis=0), index[:, :2].max(axis=0)
        centre_z = (index[:, 2] + 0.5) * vs
        in_slice = (
            (centre_z >= z_min_m - 1e-9)
            & (centre_z <= z_max_m + 1e-9)
            & (confidence >= query.min_confidence)
        )
        if len(hidden):  # what lies below a hidden class shows through
            in_slice &= ~np.isin(label, hidden)
        index, label = index[in_slice], label[in_slice]
        shape = hi - lo + 1
        if int(shape[0]) * int(shape[1]) > MAX_GRID_CELLS:  # before the image is allocated
            raise Invalid(
                f"the map spans {shape[0]} x {shape[1]} voxel columns, more than {MAX_GRID_CELLS} "
                "cells for its top-down image; ask for the layers of a box instead"
            )
        # lowest first: the highest voxel is written last
        order = np.argsort(index[:, 2], kind="stable")
        column = (index[order, 0] - lo[0]) * shape[1] + (index[order, 1] - lo[1])
        labels = np.full(int(shape[0]) * int(shape[1]), UNLABELED, np.uint16)
        # The last of each column in `order` is its highest voxel.
        last = np.unique(column[::-1], return_index=True)[1]
        labels[column[::-1][last]] = label[order][::-1][last]
        top_k = np.full(int(shape[0]) * int(shape[1]), api.TOP_K_NONE, np.int32)
        top_k[column[::-1][last]] = index[order, 2][::-1][last]
        grid_tree = {
            "origin_W": [float(lo[0] * vs), float(lo[1] * vs)],
            "resolution_m": vs,
            "shape": [int(shape[0]), int(shape[1])],
        }
        return {
            "seq": seq,
            "grid": grid_tree,
            "labels": labels.reshape(int(shape[0]), int(shape[1])),
            "top_k": top_k.reshape(int(shape[0]), int(shape[1])),
        }

    @_unknown_map_is_404
    @_heavy
    def los(self, map_id: str, request: api.LosRequest) -> dict:
        settings = self._settings(map_id)
        vs = settings.voxel_size_m
        targets = _points(request.targets, "targets")
        if request.form == "pairwise":
            if request.origins is None:
                raise Invalid("the pairwise form needs origins (and targets)")
            origins = _points(request.origins, "origins")
            if request.dims == "3d":
                if origins.shape[1] != 3 or targets.shape[1] != 3:
                    raise Invalid("3d line of sight needs (x, y, z) origins and targets")
                both = np.vstack([origins, targets])
                lo = np.floor(both.min(axis=0) / vs).astype(np.int64) - 1
                hi = np.floor(both.max(axis=0) / vs).astype(np.int64) + 1
                shape = hi - lo + 1
                if int(np.prod(shape)) > MAX_OCCUPANCY_VOXELS:
                    raise Invalid(
                        f"the points span {shape.tolist()} voxels; at most {MAX_OCCUPANCY_VOXELS} "
                        "are allowed for 3d line of sight"
                    )
                # Before the occupancy grid is built: the walks' cost is known from its shape.
                _checked(check_pairwise, len(origins), len(targets), shape.tolist())

                # Under the map's lock only a snapshot is taken (a copy at memory speed, cheaper
                # than selecting a box as large as these usually are); the grid and walks come
                # after.
                cloud = self._read(map_id, lambda m: m.snapshot()).voxels(lo * vs, (hi + 1) * vs)
                occupied = np.zeros(tuple(shape.tolist()), dtype=np.bool_)
                cells = cloud.index.astype(np.int64) - lo
                inside = np.all((cells >= 0) & (cells < shape), axis=1)
                occupied[tuple(cells[inside].T)] = True
                clear = pairwise_3d(occupied, lo, vs, origins, targets)
                return {"seq": cloud.seq, "clear": clear}
            both = np.vstack([origins[:, :2], targets[:, :2]])
            box = (*(both.min(axis=0) - vs), *(both.max(axis=0) + vs))
            grid = self._grid(box, vs)
            # before the wall layer
            _checked(check_pairwise, len(origins), len(targets), (grid.nx, grid.ny))
            layers, seq = self._wall_layer(map_id, grid, request)
            return {"seq": seq, "clear": pairwise_2d(layers, grid, origins, targets)}
        if request.range_m is None:
            raise Invalid("the viewshed form needs range_m (metres)")
        if request.dims != "2d":
            raise Invalid("the viewshed is 2d only")
        if request.box is not None:
            box = tuple(request.box)
        else:
            box = (
                *(targets[:, :2].min(axis=0) - request.range_m),
                *(targets[:, :2].max(axis=0) + request.range_m),
            )
        grid = self._grid(box, vs)
        wall, seq = self._wall_layer(map_id, grid, request)
        try:
            visible = viewshed(wall, grid, targets, request.range_m)
        except LayerError as error:
            raise Invalid(str(error)) from None
        return {"seq": seq, "grid": _grid_tree(grid), "visible": visible}

    def _wall_layer(
        self, map_id: str, grid: Grid, profile: api.HeightProfile
    ) -> tuple[np.ndarray, int]:
        layers = self._layers(map_id, grid, self._params(map_id, profile))
        return layers.wall, layers.seq

    def _layers(self, map_id: str, grid: Grid, params: LayerParams):
        """The layers of a grid: under the map's lock only the voxels of their box are copied."""
        try:
            box = layers_box(grid, params, self._settings(map_id).voxel_size_m)
            cloud = self._read(map_id, lambda m: m.voxels(*box))
            return layers_of_cloud(cloud, self._settings(map_id).voxel_size_m, grid, params)
        except LayerError as error:
            raise Invalid(str(error)) from None

    # ------------------------------------------------------------------ agents
    @_unknown_map_is_404
    def set_pose(self, map_id: str, agent_id: str, pose: api.PoseCreate) -> api.AgentPublic:
        self._settings(map_id)
        try:
            api.check_id(agent_id, "agent id")
            if pose.T_W_S is not None:
                if pose.translation is not None or pose.quaternion_xyzw is not None:
                    raise ValueError("give T_W_S or translation with quaternion_xyzw, not both")
                T_W_S = validate_pose(np.asarray(pose.T_W_S, dtype=np.float64))
            elif pose.translation is not None and pose.quaternion_xyzw is not None:
                T_W_S = validate_pose((pose.translation, pose.quaternion_xyzw))
            else:
                raise ValueError(
                    "a pose needs T_W_S (4x4) or translation (3) with quaternion_xyzw (4)"
                )
            if pose.stamp_s is not None and not math.isfinite(pose.stamp_s):
                raise ValueError(f"stamp_s must be a finite number, got {pose.stamp_s}")
        except ValueError as error:
            raise Invalid(str(error)) from None
        agent, rank = self.store.set_pose(map_id, agent_id, T_W_S, pose.stamp_s)
        return _agent_public(agent, rank)

    @_unknown_map_is_404
    def set_online(self, map_id: str, agent_id: str, online: bool) -> None:
        self._settings(map_id)
        self.store.set_online(map_id, api.check_id(agent_id, "agent id"), online)

    @_unknown_map_is_404
    def agents(self, map_id: str) -> api.AgentsPublic:
        self._settings(map_id)
        seq = self._read(map_id, lambda m: m.seq)
        return api.AgentsPublic(
            seq=seq, agents=[_agent_public(a, k) for k, a in enumerate(self.store.agents(map_id))]
        )

    # ------------------------------------------------------------------ export
    @_unknown_map_is_404
    @_heavy
    def export(self, map_id: str, fmt: str, directory: Path) -> tuple[Path, int]:
        """Write the map as PLY or as a one-map SQLite file into `directory`; the path and seq."""
        self._settings(map_id)
        if fmt not in ("ply", "sqlite"):
            raise Invalid(f"format must be ply or sqlite, got {fmt!r}")
        handle, name = tempfile.mkstemp(suffix=f".{fmt}", prefix=f"{map_id}-", dir=directory)
        path = Path(name)
        os.close(handle)
        if fmt == "ply":
            names = self.store.labels(map_id)
            seq = self._read(map_id, lambda m: (write_ply(m, path, names), m.seq)[1])
            return path, seq
        path.unlink()
        seq = self._read(map_id, lambda m: m.seq)
        export_sqlite(self.store.path, map_id, path)
        return path, seq

    # ------------------------------------------------------------------ helpers
    def _settings(self, map_id: str) -> MapSettings:
        try:
            api.check_id(map_id)
        except ValueError as error:
            raise Invalid(str(error)) from None
        try:
            return self.store.settings(map_id)
        except KeyError as error:
            raise NotFound(error.args[0]) from None

    def _read(self, map_id: str, fn):
        try:
            return self.store.read(map_id, fn)
        except TooManyVoxels as error:  # counted before the answer was built
            raise Invalid(
                f"the query matches {error.found} voxels, more than the limit of "
                f"{self.max_query_voxels} "
                "(setting max_query_voxels); narrow it with a box, a label or min_confidence"
            ) from None
        except ValueError as error:  # LayerError and the map's own argument checks
            raise Invalid(str(error)) from None

    def _grid(self, box, voxel_size_m: float) -> Grid:
        try:
            return Grid.for_box(*[float(v) for v in box], voxel_size_m)
        except LayerError as error:
            raise Invalid(str(error)) from None

    def _params(self, map_id: str, profile: api.HeightProfile, **extra) -> LayerParams:
        names = self.store.labels(map_id)
        by_name = {n: c for c, n in names.items()}
        wall_classes = tuple(by_name[n] for n in profile.wall_labels if n in by_name)
        try:
            return LayerParams(
                floor_z_m=profile.floor_z_m,
                step_height_m=profile.step_height_m,
                agent_height_m=profile.agent_height_m,
                wall_min_height_m=profile.wall_min_height_m,
                wall_classes=wall_classes,
                **extra,
            )
        except LayerError as error:
            raise Invalid(str(error)) from None


def _checked(check, *args) -> None:
    """Run a line-of-sight cost check; its LayerError as a 422."""
    try:
        check(*args)
    except LayerError as error:
        raise Invalid(str(error)) from None


def _box3(box) -> tuple:
    if box is None:
        return None, None
    lo, hi = np.asarray(box[:3], dtype=np.float64), np.asarray(box[3:], dtype=np.float64)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise Invalid(f"box must be 6 finite numbers, got {list(box)}")
    if np.any(lo > hi):
        raise Invalid(
            f"the box's minimum {lo.tolist()} exceeds its maximum {hi.tolist()} on some axis"
        )
    return lo, hi


def _points(points, name: str) -> np.ndarray:
    dims = {len(p) for p in points}
    if len(dims) != 1:
        raise Invalid(f"{name} must all have the same number of coordinates (2 or 3)")
    array = np.asarray(points, dtype=np.float64)
    if not np.all(np.isfinite(array)):
        raise Invalid(f"{name} must be finite numbers")
    return array


def _walk_to_box(walk, bbox_min_W, bbox_max_W, reach_m: float) -> float:
    """The shortest walk (grid, path lengths, wall layer) to a cell whose centre is within reach_m
    of a box from above with no wall between (inf when none is reached): a chair behind a wall is
    not reached from the wall's other side."""
    grid, lengths, wall = walk
    r = grid.resolution_m
    lo = np.floor((np.asarray(bbox_min_W[:2]) - reach_m) / r).astype(int) - (grid.i0, grid.j0)
    hi = np.floor((np.asarray(bbox_max_W[:2]) + reach_m) / r).astype(int) - (grid.i0, grid.j0) + 1
    lo, hi = np.maximum(lo, 0), np.minimum(hi, (grid.nx, grid.ny))
    if np.any(lo >= hi):
        return math.inf
    ii, jj = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
    cx, cy = (grid.i0 + ii + 0.5) * r, (grid.j0 + jj + 0.5) * r
    dx = np.maximum(np.maximum(bbox_min_W[0] - cx, cx - bbox_max_W[0]), 0.0)
    dy = np.maximum(np.maximum(bbox_min_W[1] - cy, cy - bbox_max_W[1]), 0.0)
    window = lengths[lo[0] : hi[0], lo[1] : hi[1]]
    within = (np.hypot(dx, dy) <= reach_m) & np.isfinite(window)
    if not within.any():
        return math.inf
    # The sight line from each such cell to the box's nearest point, sampled every half cell short
    # of the box: blocked where it meets a wall cell.
    sx, sy = cx[within], cy[within]
    ex, ey = np.clip(sx, bbox_min_W[0], bbox_max_W[0]), np.clip(sy, bbox_min_W[1], bbox_max_W[1])
    steps = int(np.ceil((reach_m + r) / (r / 2))) + 1
    t = np.linspace(0.0, 1.0, steps)[None, :]
    px, py = sx[:, None] + t * (ex - sx)[:, None], sy[:, None] + t * (ey - sy)[:, None]
    pi = np.clip(np.floor(px / r).astype(int) - grid.i0, 0, grid.nx - 1)
    pj = np.clip(np.floor(py / r).astype(int) - grid.j0, 0, grid.ny - 1)
    inside_box = (
        (px >= bbox_min_W[0])
        & (px <= bbox_max_W[0])
        & (py >= bbox_min_W[1])
        & (py <= bbox_max_W[1])
    )
    blocked = (wall[pi, pj] & ~inside_box).any(axis=1)
    seen = window[within][~blocked]
    return float(seen.min()) if len(seen) else math.inf


def _grid_tree(grid: Grid) -> dict:
    return {
        "origin_W": list(grid.origin_W),
        "resolution_m": grid.resolution_m,
        "shape": [grid.nx, grid.ny],
    }


def _object_public(o: MapObject, names: dict[int, str], distance: float | None) -> api.ObjectPublic:
    return api.ObjectPublic(
        object_id=o.object_id,
        label=o.label,
        label_name=names.get(o.label),
        centroid_W=o.centroid_W.tolist(),
        bbox_min_W=o.bbox_min_W.tolist(),
        bbox_max_W=o.bbox_max_W.tolist(),
        mean_confidence=o.mean_confidence,
        max_confidence=o.max_confidence,
        voxels=o.voxels,
        first_seen_seq=o.first_seen_seq,
        last_seen_seq=o.last_seen_seq,
        agents=list(o.agents),
        distance_m=distance,
    )


def _agent_public(a: AgentInfo, index: int) -> api.AgentPublic:
    """`index`: the agent's place among the map's agents by id, which picks its colour."""
    return api.AgentPublic(
        agent_id=a.agent_id,
        observations=a.observations,
        last_seq=a.last_seq,
        last_stamp_s=a.last_stamp_s,
        last_seen_s=a.last_seen_s,
        T_W_S=a.T_W_S,
        pose_stamp_s=a.pose_stamp_s,
        online=a.online,
        trail_W=[list(p) for p in a.trail_W],
        colour=list(agent_colour(index)),
    )


def _labels_public(seq: int, names: dict[int, str]) -> api.LabelsPublic:
    colours = class_colours(names)
    return api.LabelsPublic(
        seq=seq,
        labels={str(k): v for k, v in sorted(names.items())},
        colours={str(k): list(colours[k]) for k in sorted(names)},
    )

"""`SemanticMap`: the Temporally Consistent Semantic Map of one environment, in memory.

A sparse voxel hash whose voxels hold a small class -> confidence dictionary, updated by the
confidence-weighted rule (docs/ARCHITECTURE.md "The TCSM update", paper Eq. 1-2) or the
replacement baseline. The
cost of integrating a frame depends on the frame, not on the size of the map (hash lookups,
no scans); queries scan the voxel pool with numba kernels.

Not thread-safe: the store's writer thread applies observations while it holds the map's lock,
and readers hold the same lock (docs/ARCHITECTURE.md "Concurrency").
"""

from __future__ import annotations

import bisect
import functools
import math
import os
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from tcsm.schemas.camera import Intrinsics, pixel_rays_S
from tcsm.schemas.frame import UNLABELED, Frame, ObservationError
from tcsm.schemas.voxels import (
    BLOCK_SHIFT,
    DEFAULT_DEPTH_EDGE_RATIO,
    DEFAULT_FREE_SPACE,
    FREE_SPACE_CELL_PX,
    FREE_SPACE_DECAY,
    FREE_SPACE_MIN_CONFIDENCE,
    FREE_SPACE_MODES,
    FREE_SPACE_NOISE_FRACTION,
    KEY_OFFSET,
    MAX_VOXEL_COORD,
    MIN_VOXEL_COORD,
    RULES,
    VoxelObservation,
    free_space_shape,
    pack_keys,
    structure_ids_array,
    unpack_keys,
    validate_depth_edge_ratio,
    validate_rule,
    voxel_centers,
)
from tcsm.server.kernels import free_space as free_space_kernels
from tcsm.server.kernels import observations, pools, queries, update

MAX_SEQ = 2**32 - 1  # last-seen seqs are stored as uint32 per voxel
MAX_HASH_LOAD = 0.7
POOL_GROWTH = 1.25


@dataclass(frozen=True)
class MapSettings:
    """Settings fixed when a map is created."""

    voxel_size_m: float = 0.05
    rule: str = "weighted"
    gamma: float = 0.2
    max_classes: int = 8
    free_space: str = DEFAULT_FREE_SPACE  # one of FREE_SPACE_MODES: the paper's update, or `decay`
    # labels dropped at pixels whose neighbourhood's depth spans more than this share of their depth
    depth_edge_ratio: float = DEFAULT_DEPTH_EDGE_RATIO

    def __post_init__(self) -> None:
        if isinstance(self.voxel_size_m, bool) or not isinstance(self.voxel_size_m, (int, float)) \
                or not math.isfinite(self.voxel_size_m) or not 0.001 <= self.voxel_size_m <= 10.0:
            raise ValueError(f"voxel_size_m must be a number in [0.001, 10] metres, got {self.voxel_size_m!r}")
        rule, gamma = validate_rule(self.rule, self.gamma)
        if self.free_space not in FREE_SPACE_MODES:
            raise ValueError(f"free_space must be one of {', '.join(FREE_SPACE_MODES)}, got {self.free_space!r}")
        object.__setattr__(self, "voxel_size_m", float(self.voxel_size_m))
        object.__setattr__(self, "gamma", gamma)
        if isinstance(self.max_classes, bool) or not isinstance(self.max_classes, int) \
                or not 1 <= self.max_classes <= 64:
            raise ValueError(f"max_classes must be an integer in [1, 64], got {self.max_classes!r}")
        try:
            object.__setattr__(self, "depth_edge_ratio", validate_depth_edge_ratio(self.depth_edge_ratio))
        except ObservationError as error:
            raise ValueError(str(error)) from None


@dataclass(frozen=True)
class IntegrationResult:
    """What one integrate call did."""

    seq: int
    valid_pixels: int
    voxels_updated: int  # hit by this observation
    voxels_created: int
    out_of_range: int
    voxels_seen_through: int = 0  # free space `decay`: lowered, not hit
    voxels_removed: int = 0  # of those, removed (their keys are in `SemanticMap.removed_since`)


@dataclass(frozen=True)
class VoxelCloud:
    """Voxels as arrays: index (N, 3) int32, centers_W (N, 3) float64, label, confidence, ..."""

    index: np.ndarray
    centers_W: np.ndarray
    label: np.ndarray
    confidence: np.ndarray
    hits: np.ndarray
    last_seq: np.ndarray
    seq: int

    def __len__(self) -> int:
        return int(self.index.shape[0])


class RemovalsForgotten(LookupError):
    """Asked which voxels were removed since a seq older than the map still remembers
    (`SemanticMap.removals_horizon`): start again from the whole map."""


class TooManyVoxels(ValueError):
    """A voxel query matching more than its `max_voxels`: `found` of them, refused before any was
    gathered."""

    def __init__(self, found: int, max_voxels: int) -> None:
        super().__init__(f"the query matches {found} voxels, more than max_voxels={max_voxels}")
        self.found, self.max_voxels = found, max_voxels


@dataclass(frozen=True)
class VoxelInfo:
    """The full state of one voxel."""

    index: tuple[int, int, int]
    classes: dict[int, float]
    label: int
    hits: int
    last_seq: int
    seq: int


@dataclass(frozen=True)
class VoxelState:
    """The complete state of some voxels as arrays: what the store writes and loads back.

    `classes` and `confidences` are (N, max_classes); a voxel's entries come first and unused ones
    hold class UNLABELED with confidence 0.
    """

    index: np.ndarray  # (N, 3) int32
    hits: np.ndarray  # (N,) uint32
    last_seq: np.ndarray  # (N,) uint32
    classes: np.ndarray  # (N, max_classes) uint16
    confidences: np.ndarray  # (N, max_classes) float32

    def __len__(self) -> int:
        return int(self.index.shape[0])


@dataclass(frozen=True)
class VoxelRows:
    """Voxels' full state as copied out of the pool, unsorted (`VoxelState` once sorted)."""

    keys: np.ndarray  # (N,) packed voxel keys
    hits: np.ndarray
    last_seq: np.ndarray
    classes: np.ndarray
    confidences: np.ndarray

    def sorted(self) -> VoxelState:
        """By block, then by voxel index."""
        block_of = pack_keys(unpack_keys(self.keys) >> BLOCK_SHIFT)
        order = np.lexsort((self.keys, block_of))
        return VoxelState(index=unpack_keys(self.keys[order]), hits=self.hits[order], last_seq=self.last_seq[order],
                          classes=self.classes[order], confidences=self.confidences[order])


@dataclass(frozen=True)
class MapCounts:
    voxels: int
    blocks: int
    per_class: dict[int, int]
    seq: int


class _ReduceScratch(threading.local):
    """Per-thread scratch of `reduce_frame`, reused from frame to frame (allocating it afresh cost
    more than the reduction); it grows to the largest slice of a frame seen."""

    def arrays(self, n_pixels: int):
        if getattr(self, "capacity", 0) < n_pixels:
            size = 16
            while size < 2 * n_pixels:
                size *= 2
            self.capacity = n_pixels
            self.generation = 0
            self.keys = np.empty(n_pixels, dtype=np.int64)
            self.table = np.empty(size, dtype=np.int32)
            self.table_generation = np.zeros(size, dtype=np.int32)
            self.groups = (np.empty(n_pixels, np.int64), np.empty(n_pixels, np.uint16), np.empty(n_pixels, np.uint32),
                           np.empty(n_pixels, np.float64), np.empty(n_pixels, np.float64),
                           np.empty(n_pixels, np.int32))
        self.generation += 1
        if self.generation == 2**31 - 1:
            self.table_generation[:] = 0
            self.generation = 1
        return self


_reduce_scratch = _ReduceScratch()
# Frames of at least this many pixels are reduced in two halves at once (the second in a helper
# thread: the kernels release the GIL), then merged: a 640x480 frame in about 60% of the time.
PARALLEL_MIN_PIXELS = 1 << 16
_reduce_helpers = ThreadPoolExecutor(max_workers=2, thread_name_prefix="tcsm-reduce")


@functools.lru_cache(maxsize=16)
def _ray_factors(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """`pixel_rays_S` as one row of x / z and one column of y / z, contiguous: a camera's rays
    are the same every frame, and recomputing them cost a twentieth of a frame's update."""
    x_over_z, y_over_z = pixel_rays_S(intrinsics)
    x_row, y_column = np.ascontiguousarray(x_over_z[0]), np.ascontiguousarray(y_over_z[:, 0])
    x_row.flags.writeable = y_column.flags.writeable = False
    return x_row, y_column


@functools.lru_cache(maxsize=64)
def valid_raw_range(depth_dtype: np.dtype, depth_scale: float, min_depth_m: float,
                    max_depth_m: float) -> tuple[float, float]:
    """[lo, hi] such that a raw depth value (as float32) is valid exactly when lo <= raw <= hi:
    when d = raw * depth_scale in float64 is > 0 and in [min_depth_m, max_depth_m], as
    `Frame.valid_mask` says (d grows with raw, so the valid raws are an interval)."""
    if np.dtype(depth_dtype) == np.uint16:
        d = np.arange(1 << 16, dtype=np.float64) * depth_scale
        valid = np.flatnonzero((d > 0.0) & (d >= min_depth_m) & (d <= max_depth_m))
        return (float(valid[0]), float(valid[-1])) if valid.size else (1.0, 0.0)
    # float32 metres: the smallest float32 >= min_depth_m and > 0, the largest <= max_depth_m
    lo = np.float32(min_depth_m)
    if float(lo) < min_depth_m:
        lo = np.nextafter(lo, np.float32(np.inf))
    lo = max(lo, np.nextafter(np.float32(0.0), np.float32(1.0)))
    hi = np.float32(max_depth_m)
    if float(hi) > max_depth_m:
        hi = np.nextafter(hi, np.float32(-np.inf))
    return float(lo), float(hi)


def _key_arguments(frame: Frame) -> tuple[np.ndarray, np.ndarray, float, float]:
    """A frame's x / z row, y / z column and raw depth bounds, as `update.frame_keys` takes them."""
    x_row, y_column = _ray_factors(frame.intrinsics)
    lo, hi = valid_raw_range(frame.depth.dtype, frame.depth_scale, frame.min_depth_m, frame.max_depth_m)
    return x_row, y_column, lo, hi


def frame_keys(frame: Frame, voxel_size_m: float, keys: np.ndarray, rows: slice = slice(None)) -> None:
    """The packed voxel key of every pixel of `rows` into `keys` (-1 invalid pixel, -2 outside
    the key range)."""
    x_row, y_column, lo, hi = _key_arguments(frame)
    update.frame_keys(frame.depth[rows], frame.depth_scale, x_row, y_column[rows], frame.T_W_S, lo, hi, voxel_size_m,
                 keys)


# A large frame's keys are computed in row bands, ahead of the pixel pass that consumes them in
# order, by the caller and one helper thread (both kernels release the GIL, so on two cores the
# keys overlap the pixel pass). Each takes the first band no one has taken: the caller takes band
# 0 and then, whenever the pass needs a band no one has started, computes it itself, so the pass
# never waits for the helper to wake (30-100 us in a VM); it waits only for a band the helper is
# computing. Small bands let the pass start early; each costs about 10 us of Python.
KEY_BANDS = 8


class _KeyBands:
    """The keys of a frame, band by band: `until(pixel)` makes sure the band holding `pixel` is
    computed and returns where the computed bands from it end; `close()` waits for the helper
    (the buffer is reused)."""

    def __init__(self, frame: Frame, voxel_size_m: float, keys: np.ndarray) -> None:
        height, width = frame.depth.shape
        bands = KEY_BANDS if frame.depth.size >= PARALLEL_MIN_PIXELS and height >= KEY_BANDS else 1
        rows = [height * band // bands for band in range(bands + 1)]
        self._keys, self._rows, self._width = keys, rows, width
        # the arguments of `update.frame_keys` but the rows, looked up once per frame
        x_row, self._y_column, lo, hi = _key_arguments(frame)
        self._depth = frame.depth
        self._arguments = (frame.depth_scale, x_row)
        self._rest = (frame.T_W_S, lo, hi, voxel_size_m)
        self.ends = [row * width for row in rows[1:]]
        self._taken = 1  # bands [0, taken) are computed or being computed (band 0 by the caller)
        self._done = [False] * bands
        self._helper_band = -1  # the band the helper is computing
        self._error: BaseException | None = None
        self._condition = threading.Condition()
        if bands > 1:
            _key_helper().put(self)
        self._compute(0)

    def _compute(self, band: int) -> None:
        start, end = self._rows[band], self._rows[band + 1]
        update.frame_keys(self._depth[start:end], *self._arguments, self._y_column[start:end], *self._rest,
                     self._keys[start * self._width:end * self._width])
        self._done[band] = True

    def compute_rest(self) -> None:
        """In the helper thread: the bands no one has taken, in order."""
        try:
            while True:
                with self._condition:
                    if self._taken == len(self.ends):
                        return
                    self._helper_band = band = self._taken
                    self._taken += 1
                self._compute(band)
                with self._condition:
                    self._helper_band = -1
                    self._condition.notify()
        except BaseException as error:  # raised in the caller's thread by `until` or `close`
            with self._condition:
                self._error = error
                self._helper_band = -1
                self._taken = len(self.ends)
                self._condition.notify()

    def until(self, pixel: int) -> int:
        band = min(bisect.bisect_right(self.ends, pixel), len(self.ends) - 1)
        if not self._done[band]:
            with self._condition:
                compute_here = self._taken == band and self._error is None  # the bands before are done
                if compute_here:
                    self._taken += 1
                else:
                    while not self._done[band] and self._error is None:
                        self._condition.wait()
            if compute_here:
                self._compute(band)
        if self._error is not None:
            raise self._error
        while band + 1 < len(self.ends) and self._done[band + 1]:  # one pass call for all the ready bands
            band += 1
        return self.ends[band]

    def close(self) -> None:
        with self._condition:
            self._taken = len(self.ends)  # the helper takes no more bands of this frame
            while self._helper_band >= 0:
                self._condition.wait()
        if self._error is not None:
            raise self._error


_key_jobs: queue.SimpleQueue | None = None
_key_jobs_lock = threading.Lock()


def _key_helper() -> queue.SimpleQueue:
    """The queue of the thread that computes key bands, started on first use (and again in a
    forked child, which has no threads)."""
    global _key_jobs
    with _key_jobs_lock:
        if _key_jobs is None:
            jobs: queue.SimpleQueue = queue.SimpleQueue()

            def work() -> None:
                while True:
                    jobs.get().compute_rest()

            threading.Thread(target=work, name="tcsm-keys", daemon=True).start()
            _key_jobs = jobs
        return _key_jobs


def _forget_key_helper() -> None:
    global _key_jobs, _key_jobs_lock
    _key_jobs, _key_jobs_lock = None, threading.Lock()


os.register_at_fork(after_in_child=_forget_key_helper)


def _reduce_rows(frame: Frame, settings: MapSettings, rows: slice, copy: bool, labels_out: np.ndarray) -> tuple:
    """The (voxel, class) groups of some rows of a frame: key, class, n, first, rest arrays (views
    of this thread's scratch unless `copy`); the rows' edge-free labels go to `labels_out`."""
    width = frame.intrinsics.width
    n_pixels = len(range(*rows.indices(frame.intrinsics.height))) * width
    scratch = _reduce_scratch.arrays(n_pixels)
    keys = scratch.keys[:n_pixels]
    frame_keys(frame, settings.voxel_size_m, keys, rows)
    if np.any(keys == -2):
        raise ObservationError(f"frame reaches outside the map's range of +-{KEY_OFFSET * settings.voxel_size_m:.0f} m")
    labels = edge_free_labels(frame, settings.depth_edge_ratio, rows, out=labels_out)
    count = observations.frame_groups(
        keys, width, labels, np.ascontiguousarray(frame.confidences[rows]),
        frame.confidence_scale, settings.gamma, pools.RULE_WEIGHTED if settings.rule == "weighted" else pools.RULE_REPLACE,
        scratch.generation, scratch.table, scratch.table_generation, *scratch.groups)
    return tuple(a[:count].copy() if copy else a[:count] for a in scratch.groups[:5])


def edge_free_labels(frame: Frame, depth_edge_ratio: float, rows: slice = slice(None),
                     out: np.ndarray | None = None) -> np.ndarray:
    """`tcsm.schemas.voxels.edge_free_labels` of some rows, in numba (about 1 ms for 640 x 480)."""
    if depth_edge_ratio == 0.0 or not np.any(frame.labels[rows] != UNLABELED):  # no label to drop (0.1 ms)
        if out is None:
            return np.ascontiguousarray(frame.labels[rows])
        out[...] = frame.labels[rows]
        return out
    start, end, _ = rows.indices(frame.intrinsics.height)
    if out is None:
        out = np.empty((max(0, end - start), frame.intrinsics.width), dtype=np.uint16)
    lo, hi = valid_raw_range(frame.depth.dtype, frame.depth_scale, frame.min_depth_m, frame.max_depth_m)
    identities = (np.inf, -np.inf) if frame.depth.dtype == np.float32 else (np.iinfo(frame.depth.dtype).max, 0)
    low_identity, high_identity = (frame.depth.dtype.type(v) for v in identities)
    free_space_kernels.edge_free_labels(frame.depth, frame.labels, frame.depth.dtype.type(lo), frame.depth.dtype.type(hi), low_identity,
                       high_identity, depth_edge_ratio, start, end, out)
    return out


def reduce_frame(frame: Frame, settings: MapSettings, structure_class_ids=()) -> VoxelObservation:
    """The frame's voxel observation for a map with these settings (and, for cross-class free
    space, its structure class ids): what `VoxelObservation.from_frame` computes, in a few
    milliseconds (numba, without the GIL)."""
    height = frame.intrinsics.height
    labels = np.empty((height, frame.intrinsics.width), dtype=np.uint16)  # edge-free, each half writes its rows
    if frame.depth.size < PARALLEL_MIN_PIXELS or height < 2:
        groups = _reduce_rows(frame, settings, slice(0, height), True, labels)
    else:
        half = height // 2
        lower = _reduce_helpers.submit(_reduce_rows, frame, settings, slice(half, height), True, labels[half:])
        upper = _reduce_rows(frame, settings, slice(0, half), False, labels[:half])
        lower_groups = lower.result()
        total = len(upper[0]) + len(lower_groups[0])
        size = 16
        while size < 2 * total:
            size *= 2
        groups = (np.empty(total, np.int64), np.empty(total, np.uint16), np.empty(total, np.uint32),
                  np.empty(total, np.float64), np.empty(total, np.float64))
        count = observations.merge_groups(*upper, *lower_groups, settings.gamma,
                               pools.RULE_WEIGHTED if settings.rule == "weighted" else pools.RULE_REPLACE,
                               np.empty(size, np.int32), *groups)
        groups = tuple(a[:count] for a in groups)
    group_keys, classes, n, first, rest = groups
    decay = settings.free_space == "decay"
    return VoxelObservation(voxel_index=unpack_keys(group_keys), class_id=classes, n=n, first_confidence=first,
                            rest_weighted=rest, voxel_size_m=settings.voxel_size_m, rule=settings.rule,
                            gamma=settings.gamma, agent_id=frame.agent_id, agent_seq=frame.agent_seq,
                            stamp_s=frame.stamp_s, T_W_S=frame.T_W_S,
                            depth_edge_ratio=settings.depth_edge_ratio,
                            **(free_space_fields(frame, structure_class_ids, labels) if decay else {}))


_NO_STRUCTURE = np.zeros((0, 0), dtype=np.uint8)  # an observation without cross-class free space
_NO_STRUCTURE_IDS = np.zeros(0, dtype=np.uint16)
_NO_STRUCTURE_TABLE = np.zeros(0, dtype=np.uint8)


@functools.lru_cache(maxsize=64)
def _structure_table(ids: tuple[int, ...]) -> np.ndarray:
    """table[c] = 1 for the structure class ids (a map's few, kept: not 64 KB made per frame)."""
    table = np.zeros(UNLABELED + 1, dtype=np.uint8)
    table[list(ids)] = 1
    return table


def free_space_fields(frame: Frame, structure_class_ids, edge_free: np.ndarray | None = None) -> dict:
    """`tcsm.schemas.voxels.free_space_fields` of a `decay` map, in numba (one pass over the
    image); `edge_free`: the frame's labels after depth edges, needed with structure classes."""
    cells = free_space_shape(frame.intrinsics)
    free_mm = np.empty(cells, dtype=np.uint16)
    if not len(structure_class_ids):
        free_space_kernels.free_space_image(frame.depth, frame.labels, frame.depth_scale, frame.min_depth_m, frame.max_depth_m,
                           _NO_STRUCTURE_TABLE, FREE_SPACE_CELL_PX, free_mm, _NO_STRUCTURE)
        return {"free_depth_mm": free_mm, "intrinsics": frame.intrinsics}
    if edge_free is None:
        raise ValueError("free_space_fields with structure classes needs the frame's edge-free labels")
    ids = structure_ids_array(structure_class_ids)
    table = _structure_table(tuple(ids.tolist()))
    structure = np.empty(cells, dtype=np.uint8)
    free_space_kernels.free_space_image(frame.depth, edge_free, frame.depth_scale, frame.min_depth_m, frame.max_depth_m, table,
                       FREE_SPACE_CELL_PX, free_mm, structure)
    return {"free_depth_mm": free_mm, "intrinsics": frame.intrinsics, "free_structure": structure,
            "structure_class_ids": ids}


def free_space_image(frame: Frame) -> np.ndarray:
    """`tcsm.schemas.voxels.free_space_image` in numba."""
    return free_space_fields(frame, ())["free_depth_mm"]


def _copy_records(source: np.ndarray, destination: np.ndarray) -> None:
    """Copy voxel records as bytes: numpy copies a structured array field by field, ten times
    slower (40 ms for a million records, which a pool growth or a snapshot waited for)."""
    destination.view(np.uint8)[:] = source.view(np.uint8)


class SemanticMap:
    """A TCSM: `integrate` frames or voxel observations, query voxels and semantic clouds."""

    def __init__(self, settings: MapSettings | None = None, *, initial_voxels: int = 1 << 14, **kwargs):
        if settings is None:
            settings = MapSettings(**kwargs)
        elif kwargs:
            raise TypeError("pass either settings or keyword settings, not both")
        self.settings = settings
        self.seq = 0
        self._rule_code = pools.RULE_WEIGHTED if settings.rule == "weighted" else pools.RULE_REPLACE
        self._state = np.zeros(pools.STATE_SIZE, dtype=np.int64)
        self._touched = np.empty(0, dtype=np.int32)
        self._keys = self._keys_other = np.empty(0, dtype=np.int64)
        self._recent_demand = 0.0  # voxels a frame touches, the recent maximum decaying slowly
        self._size_recent(1 << pools.RECENT_INITIAL_BITS)
        # What free space changed after `removals_horizon`, as (packed key, seq, removed): the
        # voxels it lowered keep their last seq (the last that hit them) and those it removed have
        # none, so changed blocks, deltas and `voxels(since_seq)` learn of both from here.
        self._free_keys = np.zeros(0, dtype=np.int64)
        self._free_seqs = np.zeros(0, dtype=np.int64)
        self._free_removed = np.zeros(0, dtype=bool)
        self.removals_horizon = 0
        self._class_counts = np.zeros(UNLABELED + 1, dtype=np.int64)
        self._alloc_voxels(max(16, initial_voxels))
        self._alloc_blocks(max(16, initial_voxels // 32))
        self._alloc_overflow(max(16, initial_voxels // 8))

    # ---------------------------------------------------------------- storage
    def _alloc_voxels(self, capacity: int) -> None:
        n = int(self._state[pools.S_VOXELS])
        voxels = np.empty(capacity, dtype=pools.VOXEL_DTYPE)
        # Each voxel's label and the voxels of each label, kept by the kernels that change them
        # (`_relabel`), so counts cost nothing to read (UNLABELED beyond the pool's voxels).
        row_label = np.full(capacity, UNLABELED, dtype=np.uint16)
        if getattr(self, "_voxels", None) is not None:
            _copy_records(self._voxels[:n], voxels[:n])
            row_label[:n] = self._row_label[:n]
        self._voxels, self._row_label = voxels, row_label
        self._vkeys = voxels["key"]  # a strided view of the same records, for the hash lookups
        self._v_table = self._table_for(capacity, self._vkeys, n)

    def _alloc_blocks(self, capacity: int) -> None:
        n = int(self._state[pools.S_BLOCKS])
        block_keys = np.empty(capacity, dtype=np.int64)
        block_bits = np.zeros((capacity, 8), dtype=np.uint64)
        if getattr(self, "_block_keys", None) is not None:
            block_keys[:n] = self._block_keys[:n]
            block_bits[:n] = self._block_bits[:n]
        self._block_keys, self._block_bits = block_keys, block_bits
        self._b_table = self._table_for(capacity, block_keys, n)

    def _alloc_overflow(self, capacity: int) -> None:
        width = max(1, self.settings.max_classes - pools.INLINE)
        n = int(self._state[pools.S_OVERFLOW])
        ocls = np.empty((capacity, width), dtype=np.uint16)
        oconf = np.empty((capacity, width), dtype=np.float32)
        owner = np.empty(capacity, dtype=np.int32)
        if getattr(self, "_ocls", None) is not None:
            ocls[:n] = self._ocls[:n]
            oconf[:n] = self._oconf[:n]
            owner[:n] = self._owner[:n]
        self._ocls, self._oconf, self._owner = ocls, oconf, owner

    @staticmethod
    def _table_for(pool_capacity: int, pool_keys: np.ndarray, count: int) -> np.ndarray:
        table = np.empty(max(16, math.ceil(pool_capacity / MAX_HASH_LOAD)), dtype=np.int32)
        pools.rebuild_table(table, pool_keys, count)
        return table

    def _size_recent(self, size: int) -> None:
        """A recent-voxel cache of `size` entries (a power of two), holding what the one it
        replaces held (an emptied cache would cost the next frame a probe per voxel)."""
        old = getattr(self, "_recent_keys", None)
        recent_keys = np.full(size, -1, dtype=np.int64)
        recent_rows = np.zeros(size, dtype=np.int32)
        if old is not None:
            pools.move_recent(old, self._recent_rows, recent_keys, recent_rows)
        self._recent_keys, self._recent_rows = recent_keys, recent_rows

    def _fit_recent(self, touched: int) -> None:
        """Size the recent-voxel cache to twice the voxels recent frames touched: a cache that
        fits in L2 answers faster (the real Kinect frames at 0.05 m touch 4,000 voxels each and
        their update takes 5-7% less with 2^13 entries than with 2^15), and one too small for the
        frames misses. It grows at once and shrinks only to a quarter or less, so frames that
        touch few voxels now and then keep it."""
        self._recent_demand = max(float(touched), 0.875 * self._recent_demand)
        bits = math.ceil(math.log2(2 * self._recent_demand + 1))
        wanted = 1 << min(pools.RECENT_MAX_BITS, max(pools.RECENT_MIN_BITS, bits))
        size = self._recent_keys.shape[0]
        if wanted > size or 4 * wanted <= size:
            self._size_recent(wanted)

    def _limits(self) -> tuple[int, int, int]:
        return (
            min(self._voxels.shape[0], int(self._v_table.shape[0] * MAX_HASH_LOAD)),
            min(self._block_keys.shape[0], int(self._b_table.shape[0] * MAX_HASH_LOAD)),
            self._ocls.shape[0] if self.settings.max_classes > pools.INLINE else 1 << 62,
        )

    def _grow(self, status: int, expected_voxels: int = 0) -> None:
        """Grow the pool a kernel ran out of: by POOL_GROWTH, or for the voxel pool to hold
        `expected_voxels` (what the rest of the observation will create, at its rate so far) if
        more, so a frame that creates most of its voxels grows the pool once or twice instead of
        once per quarter (each growth copies the pool and rebuilds its table)."""
        if status == pools.STATUS_GROW_VOXELS:
            self._alloc_voxels(max(int(self._voxels.shape[0] * POOL_GROWTH) + 1, expected_voxels))
        elif status == pools.STATUS_GROW_BLOCKS:
            self._alloc_blocks(int(self._block_keys.shape[0] * POOL_GROWTH) + 1)
        elif status == pools.STATUS_GROW_OVERFLOW:
            self._alloc_overflow(int(self._ocls.shape[0] * POOL_GROWTH) + 1)
        else:
            raise AssertionError(f"unknown kernel status {status}")

    def snapshot(self) -> SemanticMap:
        """A copy of the map as it is, to read in another thread while this one changes: the used
        part of each array, copied at memory speed (a 2M-voxel map is 64 MB of voxel records), so
        a reader holds the map's lock for a copy and does its work without it."""
        twin = object.__new__(SemanticMap)
        twin.settings, twin.seq, twin._rule_code = self.settings, self.seq, self._rule_code
        twin._state = self._state.copy()
        twin._voxels = np.empty(self.n_voxels, dtype=pools.VOXEL_DTYPE)
        _copy_records(self._voxels[:self.n_voxels], twin._voxels)
        twin._vkeys = twin._voxels["key"]
        twin._row_label = self._row_label[:self.n_voxels].copy()
        twin._class_counts = self._class_counts.copy()
        twin._v_table = self._v_table.copy()
        twin._block_keys = self._block_keys[:self.n_blocks].copy()
        twin._block_bits = self._block_bits[:self.n_blocks].copy()
        twin._b_table = self._b_table.copy()
        overflow = int(self._state[pools.S_OVERFLOW])
        twin._ocls, twin._oconf = self._ocls[:overflow].copy(), self._oconf[:overflow].copy()
        twin._owner = self._owner[:overflow].copy()
        twin._free_keys, twin._free_seqs, twin._free_removed = self._free_keys, self._free_seqs, self._free_removed
        # (replaced, never changed in place)
        twin.removals_horizon = self.removals_horizon
        twin._touched = np.empty(0, dtype=np.int32)
        twin._keys = twin._keys_other = np.empty(0, dtype=np.int64)
        twin._recent_demand = self._recent_demand
        twin._size_recent(self._recent_keys.shape[0])
        return twin

    # ---------------------------------------------------------------- update
    def integrate(self, observation: Frame | VoxelObservation, *, seq: int | None = None,
                  structure_class_ids=()) -> IntegrationResult:
        """Apply one observation under the next sequence number and say what changed. A frame's
        `structure_class_ids` (the map's labels named in palette.STRUCTURE_CLASSES) give a
        `decay` map cross-class free space; a voxel observation carries its own."""
        next_seq = self.seq + 1
        if seq is not None and seq != next_seq:
            raise ValueError(f"seq must be the map's next sequence number {next_seq}, got {seq}")
        if next_seq > MAX_SEQ:
            raise OverflowError(f"this map has reached its maximum sequence number {MAX_SEQ}")
        settings = self.settings
        if isinstance(observation, Frame):
            self._check_range(observation)
            work = observation.depth.shape[0] * observation.depth.shape[1]

            f = observation
            if self._keys.shape[0] < work:
                self._keys = np.empty(work, dtype=np.int64)
                self._keys_other = np.empty(work, dtype=np.int64)
            # Two key buffers taken in turn: the helper thread writes a frame's keys into lines the
            # pixel pass read two frames ago, no longer in that core's cache, so the writes need
            # no invalidation across cores (a fifth of the keys' time).
            self._keys, self._keys_other = self._keys_other, self._keys
            keys = self._keys[:work]
            bands = _KeyBands(f, settings.voxel_size_m, keys)

            # the kernel reads them flat; computed while the helper thread computes the first keys
            labels = edge_free_labels(f, settings.depth_edge_ratio)
            confidences = np.ascontiguousarray(f.confidences)

            def run(start, v_limit, b_limit, o_limit):
                # the arguments gathered once per call (the pools change only between calls)
                frame_arguments = (keys, labels, confidences, f.confidence_scale, self._rule_code,
                                   settings.gamma, settings.max_classes, next_seq)
                map_arguments = (self._voxels, self._vkeys, self._ocls, self._oconf, self._owner,
                                 self._block_keys, self._block_bits, self._v_table, self._b_table,
                                 self._recent_keys, self._recent_rows, self._state, self._touched,
                                 v_limit, b_limit, o_limit)
                integrate_pixels, until = update.integrate_pixels, bands.until
                while start < work:  # band by band, as their keys are ready
                    status, start = integrate_pixels(*frame_arguments, start, until(start), *map_arguments)
                    if status != pools.STATUS_DONE:
                        return status, start
                return pools.STATUS_DONE, work

            def free_space():
                if settings.free_space != "decay":
                    return None
                fields = free_space_fields(f, structure_class_ids, labels)
                return (fields["free_depth_mm"], f.intrinsics, f.T_W_S, fields.get("free_structure"),
                        fields.get("structure_class_ids"))
        elif isinstance(observation, VoxelObservation):
            self._check_voxel_observation(observation)
            work = len(observation)

            def run(start, v_limit, b_limit, o_limit):
                o = observation
                return update.integrate_rows(
                    o.voxel_index, o.class_id, o.n, o.first_confidence, o.rest_weighted, next_seq,
                    self._rule_code, settings.gamma, settings.max_classes, start, self._voxels, self._vkeys,
                    self._ocls, self._oconf, self._owner, self._block_keys, self._block_bits, self._v_table,
                    self._b_table, self._recent_keys, self._recent_rows, self._state, self._touched, v_limit,
                    b_limit, o_limit,
                )

            def free_space():
                o = observation
                if settings.free_space != "decay" or o.free_depth_mm is None:
                    return None
                return o.free_depth_mm, o.intrinsics, o.T_W_S, o.free_structure, o.structure_class_ids
        else:
            raise TypeError(f"integrate takes a Frame or a VoxelObservation, got {type(observation).__name__}")

        if self._touched.shape[0] < work:
            self._touched = np.empty(work, dtype=np.int32)
        voxels_before = int(self._state[pools.S_VOXELS])
        out_of_range_before = int(self._state[pools.S_OUT_OF_RANGE])
        self._state[pools.S_TOUCHED] = 0
        self._state[pools.S_VALID] = 0
        position = 0
        try:
            while True:
                status, position = run(position, *self._limits())
                if status == pools.STATUS_DONE:
                    break
                created = int(self._state[pools.S_VOXELS]) - voxels_before
                rate = created / max(1, position)  # per pixel or row so far
                self._grow(status, int(self._state[pools.S_VOXELS] + 1.1 * rate * (work - position)) + 1)
        finally:
            if isinstance(observation, Frame):
                bands.close()  # no band may still be writing into the keys the next frame reuses
        voxels_created = int(self._state[pools.S_VOXELS]) - voxels_before
        voxels_updated = int(self._state[pools.S_TOUCHED])
        self._relabel(self._touched[:voxels_updated])
        self._fit_recent(voxels_updated)
        free = free_space()
        seen_through, removed = self._clear(*free, seq=next_seq) if free is not None else (0, 0)
        self.seq = next_seq
        return IntegrationResult(
            seq=next_seq,
            valid_pixels=int(self._state[pools.S_VALID]),
            voxels_updated=voxels_updated,
            voxels_created=voxels_created,
            out_of_range=int(self._state[pools.S_OUT_OF_RANGE]) - out_of_range_before,
            voxels_seen_through=seen_through,
            voxels_removed=removed,
        )

    def _clear(self, free_mm: np.ndarray, intrinsics, T_W_S: np.ndarray, free_structure: np.ndarray | None,
               structure_class_ids: np.ndarray | None, seq: int) -> tuple[int, int]:
        """Free-space evidence (docs/ARCHITECTURE.md "Free space"): every voxel this observation
        saw through (or, across classes, saw structure behind) and did not hit keeps
        (1 - FREE_SPACE_DECAY) of its confidences; one whose label confidence falls below
        FREE_SPACE_MIN_CONFIDENCE is removed. (seen through, removed)"""
        s = self.settings
        pose = np.ascontiguousarray(T_W_S, dtype=np.float64)
        if free_structure is not None:
            # Hit only by the floor or a wall, a voxel of another class loses that class: the floor
            # seen where an object stood, in the voxels the floor's surface passes through.
            hit = free_space_kernels.structure_hit_rows(self._touched[:int(self._state[pools.S_TOUCHED])], free_structure,
                                       structure_class_ids, FREE_SPACE_CELL_PX, intrinsics.width, intrinsics.height,
                                       intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, pose,
                                       s.voxel_size_m, self._voxels, self._ocls, self._oconf)
            free_space_kernels.decay_classes(hit, 1.0 - FREE_SPACE_DECAY, structure_class_ids, self._voxels, self._ocls, self._oconf,
                            s.max_classes)
            self._relabel(hit)
        far_m = float(free_mm.max(initial=0)) * 0.001
        if far_m <= 0.0 or self.n_voxels == 0:
            return 0, 0
        # The frustum's box: the camera and its image corners at the farthest free depth.
        corners_S = np.array([[(u - intrinsics.cx) / intrinsics.fx * far_m, (v - intrinsics.cy) / intrinsics.fy * far_m,
                               far_m] for u in (-0.5, intrinsics.width - 0.5) for v in (-0.5, intrinsics.height - 0.5)])
        corners_W = np.vstack([T_W_S[:3, 3], corners_S @ T_W_S[:3, :3].T + T_W_S[:3, 3]])
        lo = np.floor(corners_W.min(axis=0) / s.voxel_size_m) - 1
        hi = np.floor(corners_W.max(axis=0) / s.voxel_size_m) + 1
        block_lo = (np.clip(lo, MIN_VOXEL_COORD, MAX_VOXEL_COORD).astype(np.int64) >> BLOCK_SHIFT)
        block_hi = (np.clip(hi, MIN_VOXEL_COORD, MAX_VOXEL_COORD).astype(np.int64) >> BLOCK_SHIFT)
        if free_structure is None:
            free_structure, structure_class_ids = _NO_STRUCTURE, _NO_STRUCTURE_IDS
        rows, lowered = free_space_kernels.seen_through_rows(
            free_mm, free_structure, structure_class_ids, FREE_SPACE_CELL_PX, intrinsics.width, intrinsics.height,
            intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, pose, s.voxel_size_m, FREE_SPACE_NOISE_FRACTION,
            seq, block_lo, block_hi, self._voxels, self._vkeys, self._v_table, self._block_keys, self._block_bits,
            self._b_table, self.n_blocks, self._ocls, self._oconf)
        if len(rows) + len(lowered) == 0:
            return 0, 0
        # structure voxels with another class seen behind: that class is lowered, the voxel stays
        free_space_kernels.decay_classes(lowered, 1.0 - FREE_SPACE_DECAY, structure_class_ids, self._voxels, self._ocls, self._oconf,
                        s.max_classes)
        keys = np.concatenate([self._vkeys[rows], self._vkeys[lowered]])
        doomed = free_space_kernels.decay_rows(rows, 1.0 - FREE_SPACE_DECAY, FREE_SPACE_MIN_CONFIDENCE, self._voxels, self._ocls,
                              self._oconf, s.max_classes)
        self._relabel(lowered)
        self._relabel(rows)
        removed = np.zeros(len(keys), dtype=bool)
        if len(doomed):
            gone = free_space_kernels.remove_voxels(doomed, self._voxels, self._vkeys, self._v_table, self._block_keys,
                                   self._block_bits, self._b_table, self._ocls, self._oconf, self._owner,
                                   self._recent_keys, self._recent_rows, self._state, self._row_label,
                                   self._class_counts)
            removed = np.isin(keys, gone)
        self._free_keys = np.concatenate([self._free_keys, keys])
        self._free_seqs = np.concatenate([self._free_seqs, np.full(len(keys), seq, np.int64)])
        self._free_removed = np.concatenate([self._free_removed, removed])
        return len(keys), len(doomed)

    # ---------------------------------------------------------------- removals
    def removed_since(self, since_seq: int) -> np.ndarray:
        """Packed keys of the voxels removed after `since_seq` (and not created again since);
        RemovalsForgotten if `since_seq` is older than `removals_horizon`. An `off` map removes
        nothing, so it always answers (none)."""
        return self._free_since(since_seq, removed=True)

    def _free_since(self, since_seq: int, *, removed: bool) -> np.ndarray:
        """Free space's changes after `since_seq`: the keys of voxels it removed (and not created
        again since), or the pool rows of the voxels it lowered that are still there."""
        if self.settings.free_space == "off":
            return np.zeros(0, dtype=np.int64 if removed else np.int32)
        if since_seq < self.removals_horizon:
            raise RemovalsForgotten(f"what free space changed before seq {self.removals_horizon} is forgotten; "
                                    f"asked since {since_seq}")
        after = self._free_seqs > since_seq
        keys = np.unique(self._free_keys[after & self._free_removed] if removed else self._free_keys[after])
        rows = queries.find_voxels(self._v_table, self._vkeys, keys)
        return keys[rows < 0] if removed else rows[rows >= 0].astype(np.int32)

    def forget_removals(self, through_seq: int) -> None:
        """Forget free space's changes up to `through_seq` (the store, once a checkpoint covers
        them)."""
        keep = self._free_seqs > through_seq
        self._free_keys, self._free_seqs, self._free_removed = \
            self._free_keys[keep], self._free_seqs[keep], self._free_removed[keep]
        self.removals_horizon = max(self.removals_horizon, int(through_seq))

    def check(self, observation: Frame | VoxelObservation) -> None:
        """Raise ObservationError if `integrate` would refuse this observation (without applying it)."""
        if isinstance(observation, Frame):
            self._check_range(observation)
        elif isinstance(observation, VoxelObservation):
            self._check_voxel_observation(observation)
        else:
            raise ObservationError(f"an observation is a Frame or a VoxelObservation, got {type(observation).__name__}")

    def _check_range(self, frame: Frame) -> None:
        t = frame.T_W_S[:3, 3].tolist()  # three floats: numpy's reductions cost more than they do
        reach_m = max(abs(t[0]), abs(t[1]), abs(t[2])) + frame.max_depth_m
        limit_m = KEY_OFFSET * self.settings.voxel_size_m
        if reach_m >= limit_m:
            raise ObservationError(
                f"frame reaches {reach_m:.0f} m from the origin but a map with {self.settings.voxel_size_m} m "
                f"voxels spans +-{limit_m:.0f} m per axis"
            )

    def _check_voxel_observation(self, obs: VoxelObservation) -> None:
        s = self.settings
        # An observation with depth_edge_ratio 0 was made without the rule (by hand, from a point
        # cloud, by a client from before it): it has no depth image whose edges it could have
        # dropped, so any map takes it. Another ratio than the map's was reduced for another map.
        if obs.rule != s.rule or abs(obs.gamma - s.gamma) > 1e-12 or abs(obs.voxel_size_m - s.voxel_size_m) > 1e-12 \
                or (obs.depth_edge_ratio != 0.0 and abs(obs.depth_edge_ratio - s.depth_edge_ratio) > 1e-12):
            raise ObservationError(
                f"voxel observation was built for rule={obs.rule}, gamma={obs.gamma}, "
                f"voxel_size_m={obs.voxel_size_m}, depth_edge_ratio={obs.depth_edge_ratio} but this map has "
                f"rule={s.rule}, gamma={s.gamma}, voxel_size_m={s.voxel_size_m}, "
                f"depth_edge_ratio={s.depth_edge_ratio}; rebuild it with the map's settings"
            )

    # ---------------------------------------------------------------- queries
    @property
    def n_voxels(self) -> int:
        return int(self._state[pools.S_VOXELS])

    @property
    def n_blocks(self) -> int:
        return int(self._state[pools.S_BLOCKS])

    def voxels(self, box_min_W=None, box_max_W=None, *, label: int | None = None,
               min_confidence: float = 0.0, since_seq: int = 0, max_voxels: int | None = None) -> VoxelCloud:
        """Voxels whose centre lies in the box (all when no box), optionally only those of one
        label, with at least `min_confidence`, or changed after `since_seq`. More than `max_voxels`
        of them: TooManyVoxels, counted before the cloud is built (the count costs 4 bytes a voxel
        of the map, the cloud about 60 a voxel of it)."""
        use_box = box_min_W is not None or box_max_W is not None
        lo = np.full(3, -np.inf) if box_min_W is None else np.asarray(box_min_W, dtype=np.float64).reshape(3)
        hi = np.full(3, np.inf) if box_max_W is None else np.asarray(box_max_W, dtype=np.float64).reshape(3)
        if not (np.all(~np.isnan(lo)) and np.all(~np.isnan(hi))):
            raise ValueError("box corners must be numbers, not NaN")
        label_filter = -1 if label is None else int(label)
        if label is not None and not 0 <= label_filter < UNLABELED:
            raise ValueError(f"label must be a class id in [0, {UNLABELED - 1}], got {label}")
        if not 0.0 <= float(min_confidence) <= 1.0:
            raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence}")
        no_rows = np.zeros(0, dtype=np.int32)
        rows = queries.select_voxels(self.n_voxels, self._voxels, self.settings.max_classes, self._ocls, self._oconf,
                               lo, hi, use_box, label_filter, float(min_confidence), int(since_seq) + 1,
                               self.settings.voxel_size_m, no_rows)
        if since_seq > 0 and self.settings.free_space != "off":
            # and the voxels free space lowered since then, which kept their last seq
            lowered = np.setdiff1d(self._free_since(since_seq, removed=False), rows).astype(np.int32)
            lowered = queries.select_voxels(-1, self._voxels, self.settings.max_classes, self._ocls, self._oconf, lo, hi,
                                      use_box, label_filter, float(min_confidence), 0, self.settings.voxel_size_m,
                                      lowered)
            rows = np.sort(np.concatenate([rows, lowered])).astype(np.int32)
        if max_voxels is not None and len(rows) > max_voxels:
            raise TooManyVoxels(len(rows), max_voxels)
        return self._cloud(rows)

    def semantic(self, label: int, *, min_confidence: float = 0.0, box_min_W=None, box_max_W=None,
                 max_voxels: int | None = None) -> VoxelCloud:
        """The semantic point cloud of one class: voxels whose label (argmax) is `label`."""
        return self.voxels(box_min_W, box_max_W, label=label, min_confidence=min_confidence, max_voxels=max_voxels)

    def _cloud(self, rows: np.ndarray) -> VoxelCloud:
        index, labels, confidence, hits, last_seq = queries.gather_voxels(rows, self._voxels, self.settings.max_classes,
                                                                    self._ocls, self._oconf)
        return VoxelCloud(index=index, centers_W=voxel_centers(index, self.settings.voxel_size_m),
                          label=labels, confidence=confidence, hits=hits, last_seq=last_seq, seq=self.seq)

    def voxel_at(self, point_W) -> VoxelInfo | None:
        """The full class -> confidence dictionary of the voxel containing a world point."""
        point = np.asarray(point_W, dtype=np.float64).reshape(1, 3)
        if not np.all(np.isfinite(point)):
            raise ValueError(f"point must be finite, got {point.ravel().tolist()}")
        index = np.floor(point / self.settings.voxel_size_m)
        if np.any(index < MIN_VOXEL_COORD) or np.any(index > MAX_VOXEL_COORD):
            return None
        return self.voxel_by_index(index.astype(np.int32)[0])

    def voxel_by_index(self, index) -> VoxelInfo | None:
        """The full state of the voxel with this index, or None if never observed."""
        key = int(pack_keys(np.asarray(index, dtype=np.int32).reshape(1, 3))[0])
        v = queries.find_voxel(self._v_table, self._vkeys, key)
        if v < 0:
            return None
        voxel = self._voxels[v]
        entries = [(int(voxel["cls0"]), float(voxel["conf0"])), (int(voxel["cls1"]), float(voxel["conf1"]))]
        if voxel["overflow"] >= 0:
            entries += zip(self._ocls[voxel["overflow"]].tolist(), self._oconf[voxel["overflow"]].tolist(),
                           strict=True)
        classes: dict[int, float] = {}
        for s, c in entries:
            if s == pools.EMPTY_CLASS:
                break
            classes[s] = c
        label = min(classes, key=lambda s: (-classes[s], s)) if classes else UNLABELED
        return VoxelInfo(index=tuple(int(x) for x in unpack_keys(np.array([key]))[0]), classes=classes,
                         label=label, hits=int(voxel["hits"]), last_seq=int(voxel["last_seq"]), seq=self.seq)

    def _relabel(self, rows: np.ndarray) -> None:
        queries.relabel_rows(rows, self._voxels, self._ocls, self._oconf, self._row_label, self._class_counts)

    def counts(self) -> MapCounts:
        """Voxels, blocks and the number of voxels labelled with each class: kept as the map
        changes, so reading them costs the same for a map of any size."""
        (labelled,) = np.nonzero(self._class_counts)
        return MapCounts(voxels=self.n_voxels, blocks=self.n_blocks,
                         per_class={int(c): int(self._class_counts[c]) for c in labelled}, seq=self.seq)

    def changed_blocks(self, since_seq: int = 0) -> np.ndarray:
        """Block indices (N, 3) int32, sorted, of the blocks with a voxel changed or removed after
        `since_seq` (RemovalsForgotten when removals since then are forgotten; since 0 is every
        block there is).

        Derived from each voxel's last seq and the removals, so every consumer (the store's
        checkpoints, the object inventory) asks for what changed since its own last seq and nobody
        clears flags.
        """
        keys = queries.changed_block_keys(self.n_voxels, self._voxels, int(since_seq) + 1)
        if since_seq > 0 and self.settings.free_space != "off":
            free = np.concatenate([self.removed_since(since_seq), self._vkeys[self._free_since(since_seq, removed=False)]])
            keys = np.concatenate([keys, pack_keys(unpack_keys(free) >> BLOCK_SHIFT)])
        return unpack_keys(np.unique(keys))

    def voxel_state(self, blocks=None) -> VoxelState:
        """Every voxel's full state, or that of the voxels in the given (N, 3) block indices,
        sorted by block, then by voxel index."""
        return self.voxel_rows(blocks).sorted()

    def voxel_rows(self, blocks=None) -> VoxelRows:
        """`voxel_state` not yet sorted: a copy of the rows, cheap enough to take under the map's
        lock (a checkpoint sorts and encodes it afterwards, without the lock)."""
        rows = self._rows_in_blocks(blocks)
        keys, hits, last_seq, classes, confidences = queries.export_rows(rows, self._voxels, self._ocls, self._oconf,
                                                                    self.settings.max_classes)
        return VoxelRows(keys=keys, hits=hits, last_seq=last_seq, classes=classes, confidences=confidences)

    def voxels_in_blocks(self, blocks, *, min_confidence: float = 0.0) -> VoxelCloud:
        """The voxels of the given blocks (packed block keys, sorted) whose label confidence is at
        least `min_confidence`, in pool order."""
        rows = self._rows_in_blocks(np.asarray(blocks, dtype=np.int64), packed=True)
        cloud = self._cloud(rows)
        if min_confidence > 0.0:
            keep = cloud.confidence.astype(np.float64) >= float(min_confidence)  # as `voxels` compares
            cloud = VoxelCloud(index=cloud.index[keep], centers_W=cloud.centers_W[keep], label=cloud.label[keep],
                               confidence=cloud.confidence[keep], hits=cloud.hits[keep],
                               last_seq=cloud.last_seq[keep], seq=cloud.seq)
        return cloud

    def _rows_in_blocks(self, blocks, packed: bool = False) -> np.ndarray:
        if blocks is None:
            return np.arange(self.n_voxels, dtype=np.int32)
        wanted = np.asarray(blocks, dtype=np.int64) if packed else \
            np.unique(pack_keys(np.asarray(blocks, dtype=np.int32).reshape(-1, 3)))
        if len(wanted) == 0:
            return np.zeros(0, np.int32)
        block_of = queries.voxel_block_keys(self.n_voxels, self._voxels)
        at = np.minimum(np.searchsorted(wanted, block_of), len(wanted) - 1)
        return np.flatnonzero(wanted[at] == block_of).astype(np.int32)

    def load_voxel_state(self, state: VoxelState) -> None:
        """Set the given voxels to exactly this state (the store's load path); seq is unchanged."""
        max_classes = self.settings.max_classes
        if state.classes.shape[1:] != (max_classes,) or state.confidences.shape != state.classes.shape:
            raise ValueError(f"voxel state has {state.classes.shape[1:]} classes per voxel; this map keeps "
                             f"{max_classes}")
        keys = pack_keys(state.index)
        position = 0
        while True:
            status, position = queries.import_rows(
                keys, state.hits, state.last_seq, state.classes, state.confidences, position, self._voxels,
                self._vkeys, self._ocls, self._oconf, self._owner, self._block_keys, self._block_bits,
                self._v_table, self._b_table, self._state, *self._limits(),
            )
            if status == pools.STATUS_DONE:
                break
            self._grow(status, int(self._state[pools.S_VOXELS]) + len(keys) - position)  # at most every row new
        self._relabel(queries.find_voxels(self._v_table, self._vkeys, keys).astype(np.int32))

    @property
    def nbytes(self) -> int:
        """Bytes held by the map's arrays (allocated capacity, not just what is used).

        Leaves out what does not grow with the map: the per-frame scratch (20 bytes per pixel of
        the largest observation so far) and the cache of recent voxel lookups (48-384 KiB).
        """
        arrays = [self._voxels, self._ocls, self._oconf, self._owner, self._block_keys, self._block_bits,
                  self._v_table, self._b_table, self._state]
        return int(sum(a.nbytes for a in arrays))

    def __repr__(self) -> str:
        s = self.settings
        return (f"SemanticMap(voxel_size_m={s.voxel_size_m}, rule={s.rule!r}, gamma={s.gamma}, "
                f"max_classes={s.max_classes}, free_space={s.free_space!r}, depth_edge_ratio={s.depth_edge_ratio}, voxels={self.n_voxels}, seq={self.seq})")


__all__ = ["RULES", "IntegrationResult", "RemovalsForgotten", "MapCounts", "MapSettings", "SemanticMap", "VoxelCloud", "VoxelInfo",
           "VoxelRows", "VoxelState"]

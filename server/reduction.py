"""A `Frame` reduced for a map, fast (numba, without the GIL): every pixel's voxel key
(`frame_keys`, and `KeyBands` for the map's pixel pass), the labels after depth edges
(`edge_free_labels`), and the steps of the reduction to a voxel observation (`FastSteps`), which
`VoxelObservation.from_frame`, the one definition of the reduction, runs for `reduce_frame`.
Each computes what its numpy definition in `tcsm.schemas.voxels` does."""

from __future__ import annotations

import bisect
import functools
import os
import queue
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from tcsm.schemas.camera import Intrinsics, pixel_rays_S
from tcsm.schemas.frame import UNLABELED, Frame, ObservationError
from tcsm.schemas.voxels import (
    FREE_SPACE_CELL_PX,
    KEY_OFFSET,
    ReductionSteps,
    VoxelObservation,
    free_space_shape,
)
from tcsm.server.kernels import free_space as free_space_kernels
from tcsm.server.kernels import observations, pools, update
from tcsm.server.map_types import MapSettings

# `frame_groups`' hash table is used at about 4 slots per group of the thread's last frame (at
# least GROUP_TABLE_MIN_SLOTS): a frame has a few thousand groups, and a table sized for one group
# per pixel (2^20 slots, 8 MB with its generations) missed the caches at every lookup: the kernel
# took 1.4x as long (issue 36). A frame with more groups than half the table is grouped again
# with a larger one.
GROUP_TABLE_MIN_SLOTS = 1 << 14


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
            self.table_slots = min(size, GROUP_TABLE_MIN_SLOTS)
            self.groups = (
                np.empty(n_pixels, np.int64),
                np.empty(n_pixels, np.uint16),
                np.empty(n_pixels, np.uint32),
                np.empty(n_pixels, np.float64),
                np.empty(n_pixels, np.float64),
                np.empty(n_pixels, np.int32),
            )
        self.next_generation()
        return self

    def next_generation(self) -> None:
        """A new generation: every slot of the table reads as empty."""
        self.generation += 1
        if self.generation == 2**31 - 1:
            self.table_generation[:] = 0
            self.generation = 1

    def fit_table(self, groups: int) -> None:
        """Slots for the next frame: about 4 per group of this one (grown at once, halved only
        while its groups would fill under a sixteenth, so frames of varying groups do not resize
        it each time)."""
        slots = self.table_slots
        while slots < 4 * groups and slots < self.table.shape[0]:
            slots *= 2
        while slots > GROUP_TABLE_MIN_SLOTS and 16 * groups < slots:
            slots //= 2
        self.table_slots = slots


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
def valid_raw_range(
    depth_dtype: np.dtype, depth_scale: float, min_depth_m: float, max_depth_m: float
) -> tuple[float, float]:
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
    return (x_row, y_column) + _raw_range(frame)


def _raw_range(frame: Frame) -> tuple[float, float]:
    """`valid_raw_range` of the frame's depth encoding and limits."""
    return valid_raw_range(
        frame.depth.dtype, frame.depth_scale, frame.min_depth_m, frame.max_depth_m
    )


def frame_keys(
    frame: Frame, voxel_size_m: float, keys: np.ndarray, rows: slice = slice(None)
) -> None:
    """The packed voxel key of every pixel of `rows` into `keys` (-1 invalid pixel, -2 outside
    the key range)."""
    x_row, y_column, lo, hi = _key_arguments(frame)
    update.frame_keys(
        frame.depth[rows],
        frame.depth_scale,
        x_row,
        y_column[rows],
        frame.T_W_S,
        lo,
        hi,
        voxel_size_m,
        keys,
    )


# A large frame's keys are computed in row bands, ahead of the pixel pass that consumes them in
# order, by the caller and one helper thread (both kernels release the GIL, so on two cores the
# keys overlap the pixel pass). Each takes the first band no one has taken: the caller takes band
# 0 and then, whenever the pass needs a band no one has started, computes it itself, so the pass
# never waits for the helper to wake (30-100 us in a VM); it waits only for a band the helper is
# computing. Small bands let the pass start early; each costs about 10 us of Python.
KEY_BANDS = 8


class KeyBands:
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
        update.frame_keys(
            self._depth[start:end],
            *self._arguments,
            self._y_column[start:end],
            *self._rest,
            self._keys[start * self._width : end * self._width],
        )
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
                # the bands before are done
                compute_here = self._taken == band and self._error is None
                if compute_here:
                    self._taken += 1
                else:
                    while not self._done[band] and self._error is None:
                        self._condition.wait()
            if compute_here:
                self._compute(band)
        if self._error is not None:
            raise self._error
        # one pass call for all the ready bands
        while band + 1 < len(self.ends) and self._done[band + 1]:
            band += 1
        return self.ends[band]

    def close(self) -> None:
        with self._condition:
            self._taken = len(self.ends)  # the helper takes no more bands of this frame
            while self._helper_band >= 0:
                self._condition.wait()
        if self._error is not None:
            raise self._error


class Beside:
    """`fn()`, computed in the key helper thread once it is free (while the caller's thread runs
    the pixel pass) or by the caller of `result()` if the helper has not started it, so the caller
    never waits for work queued behind another frame's keys. A `decay` frame's free-space image
    (1.3 ms of its 2 ms over `off` at 640 x 480) is computed so, beside the update (issue 36)."""

    def __init__(self, fn) -> None:
        self._fn = fn
        self._lock = threading.Lock()
        self._started = False
        self._done = threading.Event()
        self._value = None
        self._error: BaseException | None = None
        _key_helper().put(self)

    def compute_rest(self) -> None:
        """In the helper thread (the name its queue calls)."""
        self._run()

    def _run(self) -> None:
        with self._lock:
            if self._started:
                return
            self._started = True
        try:
            self._value = self._fn()
        except BaseException as error:  # noqa: BLE001 - raised in the caller's thread by `result`
            self._error = error
        finally:
            self._done.set()

    def result(self):
        self._run()  # here, if the helper has not started it
        self._done.wait()
        if self._error is not None:
            raise self._error
        return self._value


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


def _reduce_rows(
    frame: Frame,
    voxel_size_m: float,
    rule: int,
    gamma: float,
    depth_edge_ratio: float,
    rows: slice,
    copy: bool,
    labels_out: np.ndarray,
) -> tuple:
    """The (voxel, class) groups of some rows of a frame (`rule`: pools.RULE_WEIGHTED or
    pools.RULE_REPLACE): key, class, n, first, rest arrays (views of this thread's scratch unless
    `copy`); the rows' edge-free labels go to `labels_out`."""
    width = frame.intrinsics.width
    n_pixels = len(range(*rows.indices(frame.intrinsics.height))) * width
    scratch = _reduce_scratch.arrays(n_pixels)
    keys = scratch.keys[:n_pixels]
    frame_keys(frame, voxel_size_m, keys, rows)
    if np.any(keys == -2):
        raise ObservationError(
            f"frame reaches outside the map's range of +-{KEY_OFFSET * voxel_size_m:.0f} m"
        )
    labels = edge_free_labels(frame, depth_edge_ratio, rows, out=labels_out)
    confidences = np.ascontiguousarray(frame.confidences[rows])
    while True:
        slots = scratch.table_slots
        count = observations.frame_groups(
            keys,
            width,
            labels,
            confidences,
            frame.confidence_scale,
            gamma,
            rule,
            scratch.generation,
            scratch.table[:slots],
            scratch.table_generation[:slots],
            *scratch.groups,
        )
        if count >= 0:
            break
        # more groups than half the table: again with one 4 times larger
        scratch.next_generation()
        scratch.table_slots = min(4 * slots, scratch.table.shape[0])
    scratch.fit_table(count)
    return tuple(a[:count].copy() if copy else a[:count] for a in scratch.groups[:5])


def edge_free_labels(
    frame: Frame, depth_edge_ratio: float, rows: slice = slice(None), out: np.ndarray | None = None
) -> np.ndarray:
    """`tcsm.schemas.voxels.edge_free_labels` of some rows, in numba (about 1 ms for 640 x 480)."""
    # no label to drop (0.1 ms)
    if depth_edge_ratio == 0.0 or not np.any(frame.labels[rows] != UNLABELED):
        if out is None:
            return np.ascontiguousarray(frame.labels[rows])
        out[...] = frame.labels[rows]
        return out
    start, end, _ = rows.indices(frame.intrinsics.height)
    if out is None:
        out = np.empty((max(0, end - start), frame.intrinsics.width), dtype=np.uint16)
    lo, hi = _raw_range(frame)
    raw = frame.depth.dtype
    identities = (np.inf, -np.inf) if raw == np.float32 else (np.iinfo(raw).max, 0)
    low_identity, high_identity = (raw.type(v) for v in identities)
    free_space_kernels.edge_free_labels(
        frame.depth,
        frame.labels,
        raw.type(lo),
        raw.type(hi),
        low_identity,
        high_identity,
        depth_edge_ratio,
        start,
        end,
        out,
    )
    return out


NO_STRUCTURE = np.zeros((0, 0), dtype=np.uint8)  # an observation without cross-class free space
_NO_STRUCTURE_TABLE = np.zeros(0, dtype=np.uint8)


@functools.lru_cache(maxsize=64)
def _structure_table(ids: tuple[int, ...]) -> np.ndarray:
    """table[c] = 1 for the structure class ids (a map's few, kept: not 64 KB made per frame)."""
    table = np.zeros(UNLABELED + 1, dtype=np.uint8)
    table[list(ids)] = 1
    return table


class FastSteps(ReductionSteps):
    """The reduction's steps (`tcsm.schemas.voxels.ReductionSteps`, their numpy definition) in
    numba kernels, without the GIL: a frame of PARALLEL_MIN_PIXELS or more is grouped in two
    halves at once, then merged."""

    def groups(
        self, frame: Frame, voxel_size_m: float, rule: str, gamma: float, depth_edge_ratio: float
    ) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        rule_code = pools.RULE_WEIGHTED if rule == "weighted" else pools.RULE_REPLACE
        height = frame.intrinsics.height
        # the edge-free labels: each half writes its rows
        labels = np.empty((height, frame.intrinsics.width), dtype=np.uint16)
        settings = (voxel_size_m, rule_code, gamma, depth_edge_ratio)
        if frame.depth.size < PARALLEL_MIN_PIXELS or height < 2:
            return _reduce_rows(frame, *settings, slice(0, height), True, labels), labels
        half = height // 2
        lower = _reduce_helpers.submit(
            _reduce_rows, frame, *settings, slice(half, height), True, labels[half:]
        )
        upper = _reduce_rows(frame, *settings, slice(0, half), False, labels[:half])
        lower_groups = lower.result()
        total = len(upper[0]) + len(lower_groups[0])
        size = 16
        while size < 2 * total:
            size *= 2
        groups = (
            np.empty(total, np.int64),
            np.empty(total, np.uint16),
            np.empty(total, np.uint32),
            np.empty(total, np.float64),
            np.empty(total, np.float64),
        )
        count = observations.merge_groups(
            *upper, *lower_groups, gamma, rule_code, np.empty(size, np.int32), *groups
        )
        return tuple(a[:count] for a in groups), labels

    def free_space_images(
        self, frame: Frame, edge_free: np.ndarray, structure_ids: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """In one pass over the image."""
        cells = free_space_shape(frame.intrinsics)
        free_mm = np.empty(cells, dtype=np.uint16)
        limits = (frame.depth_scale, frame.min_depth_m, frame.max_depth_m)
        if not len(structure_ids):
            free_space_kernels.free_space_image(
                frame.depth,
                frame.labels,
                *limits,
                _NO_STRUCTURE_TABLE,
                FREE_SPACE_CELL_PX,
                free_mm,
                NO_STRUCTURE,
            )
            return free_mm, None
        structure = np.empty(cells, dtype=np.uint8)
        table = _structure_table(tuple(structure_ids.tolist()))
        free_space_kernels.free_space_image(
            frame.depth, edge_free, *limits, table, FREE_SPACE_CELL_PX, free_mm, structure
        )
        return free_mm, structure


FAST_STEPS = FastSteps()


def reduce_frame(frame: Frame, settings: MapSettings, structure_class_ids=()) -> VoxelObservation:
    """The frame's voxel observation for a map with these settings (and, for cross-class free
    space, its structure class ids): `VoxelObservation.from_frame` with the fast steps, in a few
    milliseconds."""
    return VoxelObservation.from_frame(
        frame,
        settings.voxel_size_m,
        settings.rule,
        settings.gamma,
        settings.free_space,
        settings.depth_edge_ratio,
        structure_class_ids,
        steps=FAST_STEPS,
    )

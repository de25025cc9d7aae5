"""`SemanticMap`: the Temporally Consistent Semantic Map of one environment, in memory.

A sparse voxel hash whose voxels hold a small class -> confidence dictionary, updated by the
confidence-weighted rule (docs/ARCHITECTURE.md "The TCSM update", paper Eq. 1-2) or the
replacement baseline. The cost of integrating a frame depends on the frame, not on the size of
the map (hash lookups, no scans); queries scan the voxel pool with numba kernels. What a frame
is reduced to before it is applied lives in `tcsm.server.reduction`, the map's settings and the
types its calls return in `tcsm.server.map_types`.

Not thread-safe: the store's writer thread applies observations while it holds the map's lock,
and readers hold the same lock (docs/ARCHITECTURE.md "Concurrency").
"""

from __future__ import annotations

import functools
import math

import numpy as np

from tcsm.schemas.frame import UNLABELED, Frame, ObservationError
from tcsm.schemas.voxels import (
    BLOCK_SHIFT,
    FREE_SPACE_CELL_PX,
    FREE_SPACE_DECAY,
    FREE_SPACE_MIN_CONFIDENCE,
    FREE_SPACE_NOISE_FRACTION,
    KEY_OFFSET,
    MAX_VOXEL_COORD,
    MIN_VOXEL_COORD,
    VoxelObservation,
    pack_keys,
    structure_ids_array,
    unpack_keys,
    voxel_centers,
)
from tcsm.server.kernels import free_space as free_space_kernels
from tcsm.server.kernels import pools, queries, update
from tcsm.server.map_types import (
    IntegrationResult,
    MapCounts,
    MapSettings,
    RemovalsForgotten,
    TooManyVoxels,
    VoxelCloud,
    VoxelInfo,
    VoxelRows,
    VoxelState,
)
from tcsm.server.reduction import (
    FAST_STEPS,
    NO_STRUCTURE,
    Beside,
    KeyBands,
    edge_free_labels,
)

MAX_SEQ = 2**32 - 1  # last-seen seqs are stored as uint32 per voxel
MAX_HASH_LOAD = 0.7
POOL_GROWTH = 1.25
_NO_STRUCTURE_IDS = np.zeros(0, dtype=np.uint16)  # an observation without cross-class free space


def _copy_records(source: np.ndarray, destination: np.ndarray) -> None:
    """Copy voxel records as bytes: numpy copies a structured array field by field, ten times
    slower (40 ms for a million records, which a pool growth or a snapshot waited for)."""
    destination.view(np.uint8)[:] = source.view(np.uint8)


class SemanticMap:
    """A TCSM: `integrate` frames or voxel observations, query voxels and semantic clouds."""

    def __init__(
        self, settings: MapSettings | None = None, *, initial_voxels: int = 1 << 14, **kwargs
    ):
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
        _copy_records(self._voxels[: self.n_voxels], twin._voxels)
        twin._vkeys = twin._voxels["key"]
        twin._row_label = self._row_label[: self.n_voxels].copy()
        twin._class_counts = self._class_counts.copy()
        twin._v_table = self._v_table.copy()
        twin._block_keys = self._block_keys[: self.n_blocks].copy()
        twin._block_bits = self._block_bits[: self.n_blocks].copy()
        twin._b_table = self._b_table.copy()
        overflow = int(self._state[pools.S_OVERFLOW])
        twin._ocls, twin._oconf = self._ocls[:overflow].copy(), self._oconf[:overflow].copy()
        twin._owner = self._owner[:overflow].copy()
        twin._free_keys, twin._free_seqs, twin._free_removed = (
            self._free_keys,
            self._free_seqs,
            self._free_removed,
        )
        # (replaced, never changed in place)
        twin.removals_horizon = self.removals_horizon
        twin._touched = np.empty(0, dtype=np.int32)
        twin._keys = twin._keys_other = np.empty(0, dtype=np.int64)
        twin._recent_demand = self._recent_demand
        twin._size_recent(self._recent_keys.shape[0])
        return twin

    # ---------------------------------------------------------------- update
    def integrate(
        self,
        observation: Frame | VoxelObservation,
        *,
        seq: int | None = None,
        structure_class_ids=(),
    ) -> IntegrationResult:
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
            bands = KeyBands(f, settings.voxel_size_m, keys)

            # the kernel reads them flat; computed while the helper thread computes the first keys
            labels = edge_free_labels(f, settings.depth_edge_ratio)
            confidences = np.ascontiguousarray(f.confidences)
            if settings.free_space == "decay":
                # computed by the helper once the keys are done, while this thread updates
                structure_ids = structure_ids_array(structure_class_ids)
                images = Beside(
                    functools.partial(FAST_STEPS.free_space_images, f, labels, structure_ids)
                )

            def run(start, v_limit, b_limit, o_limit):
                # the arguments gathered once per call (the pools change only between calls)
                frame_arguments = (
                    keys,
                    labels,
                    confidences,
                    f.confidence_scale,
                    self._rule_code,
                    settings.gamma,
                    settings.max_classes,
                    next_seq,
                )
                map_arguments = self._update_arguments(v_limit, b_limit, o_limit)
                integrate_pixels, until = update.integrate_pixels, bands.until
                while start < work:  # band by band, as their keys are ready
                    status, start = integrate_pixels(
                        *frame_arguments, start, until(start), *map_arguments
                    )
                    if status != pools.STATUS_DONE:
                        return status, start
                return pools.STATUS_DONE, work

            def free_space():
                if settings.free_space != "decay":
                    return None
                free_mm, structure = images.result()
                ids = None if structure is None else structure_ids
                return free_mm, f.intrinsics, f.T_W_S, structure, ids
        elif isinstance(observation, VoxelObservation):
            self._check_voxel_observation(observation)
            work = len(observation)

            def run(start, v_limit, b_limit, o_limit):
                o = observation
                return update.integrate_rows(
                    o.voxel_index,
                    o.class_id,
                    o.n,
                    o.first_confidence,
                    o.rest_weighted,
                    next_seq,
                    self._rule_code,
                    settings.gamma,
                    settings.max_classes,
                    start,
                    *self._update_arguments(v_limit, b_limit, o_limit),
                )

            def free_space():
                o = observation
                if settings.free_space != "decay" or o.free_depth_mm is None:
                    return None
                return (
                    o.free_depth_mm,
                    o.intrinsics,
                    o.T_W_S,
                    o.free_structure,
                    o.structure_class_ids,
                )
        else:
            raise TypeError(
                f"integrate takes a Frame or a VoxelObservation, got {type(observation).__name__}"
            )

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
                self._grow(
                    status, int(self._state[pools.S_VOXELS] + 1.1 * rate * (work - position)) + 1
                )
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

    def _update_arguments(self, v_limit: int, b_limit: int, o_limit: int) -> tuple:
        """The map's pools as the update kernels take them (`integrate_pixels`, `integrate_rows`),
        after the observation's own arguments: gathered once per call, since the pools change
        only between calls (when they grow)."""
        return (
            self._voxels,
            self._vkeys,
            self._ocls,
            self._oconf,
            self._owner,
            self._block_keys,
            self._block_bits,
            self._v_table,
            self._b_table,
            self._recent_keys,
            self._recent_rows,
            self._state,
            self._touched,
            v_limit,
            b_limit,
            o_limit,
        )

    def _clear(
        self,
        free_mm: np.ndarray,
        intrinsics,
        T_W_S: np.ndarray,
        free_structure: np.ndarray | None,
        structure_class_ids: np.ndarray | None,
        seq: int,
    ) -> tuple[int, int]:
        """Free-space evidence (docs/ARCHITECTURE.md "Free space"): every voxel this observation
        saw through (or, across classes, saw structure behind) and did not hit keeps
        (1 - FREE_SPACE_DECAY) of its confidences; one whose label confidence falls below
        FREE_SPACE_MIN_CONFIDENCE is removed. (seen through, removed)"""
        s = self.settings
        pose = np.ascontiguousarray(T_W_S, dtype=np.float64)
        if free_structure is not None:
            # Hit only by the floor or a wall, a voxel of another class loses that class: the floor
            # seen where an object stood, in the voxels the floor's surface passes through.
            hit = free_space_kernels.structure_hit_rows(
                self._touched[: int(self._state[pools.S_TOUCHED])],
                free_structure,
                structure_class_ids,
                FREE_SPACE_CELL_PX,
                intrinsics.width,
                intrinsics.height,
                intrinsics.fx,
                intrinsics.fy,
                intrinsics.cx,
                intrinsics.cy,
                pose,
                s.voxel_size_m,
                self._voxels,
                self._ocls,
                self._oconf,
            )
            free_space_kernels.decay_classes(
                hit,
                1.0 - FREE_SPACE_DECAY,
                structure_class_ids,
                self._voxels,
                self._ocls,
                self._oconf,
                s.max_classes,
            )
            self._relabel(hit)
        far_m = float(free_mm.max(initial=0)) * 0.001
        if far_m <= 0.0 or self.n_voxels == 0:
            return 0, 0
        # The frustum's box: the camera and its image corners at the farthest free depth.
        corners_S = np.array(
            [
                [
                    (u - intrinsics.cx) / intrinsics.fx * far_m,
                    (v - intrinsics.cy) / intrinsics.fy * far_m,
                    far_m,
                ]
                for u in (-0.5, intrinsics.width - 0.5)
                for v in (-0.5, intrinsics.height - 0.5)
            ]
        )
        corners_W = np.vstack([T_W_S[:3, 3], corners_S @ T_W_S[:3, :3].T + T_W_S[:3, 3]])
        lo = np.floor(corners_W.min(axis=0) / s.voxel_size_m) - 1
        hi = np.floor(corners_W.max(axis=0) / s.voxel_size_m) + 1
        block_lo = np.clip(lo, MIN_VOXEL_COORD, MAX_VOXEL_COORD).astype(np.int64) >> BLOCK_SHIFT
        block_hi = np.clip(hi, MIN_VOXEL_COORD, MAX_VOXEL_COORD).astype(np.int64) >> BLOCK_SHIFT
        if free_structure is None:
            free_structure, structure_class_ids = NO_STRUCTURE, _NO_STRUCTURE_IDS
        rows, lowered = free_space_kernels.seen_through_rows(
            free_mm,
            free_structure,
            structure_class_ids,
            FREE_SPACE_CELL_PX,
            intrinsics.width,
            intrinsics.height,
            intrinsics.fx,
            intrinsics.fy,
            intrinsics.cx,
            intrinsics.cy,
            pose,
            s.voxel_size_m,
            FREE_SPACE_NOISE_FRACTION,
            seq,
            block_lo,
            block_hi,
            self._voxels,
            self._vkeys,
            self._v_table,
            self._block_keys,
            self._block_bits,
            self._b_table,
            self.n_blocks,
            self._ocls,
            self._oconf,
        )
        if len(rows) + len(lowered) == 0:
            return 0, 0
        # structure voxels with another class seen behind: that class is lowered, the voxel stays
        free_space_kernels.decay_classes(
            lowered,
            1.0 - FREE_SPACE_DECAY,
            structure_class_ids,
            self._voxels,
            self._ocls,
            self._oconf,
            s.max_classes,
        )
        keys = np.concatenate([self._vkeys[rows], self._vkeys[lowered]])
        doomed = free_space_kernels.decay_rows(
            rows,
            1.0 - FREE_SPACE_DECAY,
            FREE_SPACE_MIN_CONFIDENCE,
            self._voxels,
            self._ocls,
            self._oconf,
            s.max_classes,
        )
        self._relabel(lowered)
        self._relabel(rows)
        removed = np.zeros(len(keys), dtype=bool)
        if len(doomed):
            gone = free_space_kernels.remove_voxels(
                doomed,
                self._voxels,
                self._vkeys,
                self._v_table,
                self._block_keys,
                self._block_bits,
                self._b_table,
                self._ocls,
                self._oconf,
                self._owner,
                self._recent_keys,
                self._recent_rows,
                self._state,
                self._row_label,
                self._class_counts,
            )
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
            raise RemovalsForgotten(
                f"what free space changed before seq {self.removals_horizon} is forgotten; "
                f"asked since {since_seq}"
            )
        after = self._free_seqs > since_seq
        keys = np.unique(
            self._free_keys[after & self._free_removed] if removed else self._free_keys[after]
        )
        rows = queries.find_voxels(self._v_table, self._vkeys, keys)
        return keys[rows < 0] if removed else rows[rows >= 0].astype(np.int32)

    def forget_removals(self, through_seq: int) -> None:
        """Forget free space's changes up to `through_seq` (the store, once a checkpoint covers
        them)."""
        keep = self._free_seqs > through_seq
        self._free_keys, self._free_seqs, self._free_removed = (
            self._free_keys[keep],
            self._free_seqs[keep],
            self._free_removed[keep],
        )
        self.removals_horizon = max(self.removals_horizon, int(through_seq))

    def check(self, observation: Frame | VoxelObservation) -> None:
        """Raise ObservationError if `integrate` would refuse this observation (without applying
        it)."""
        if isinstance(observation, Frame):
            self._check_range(observation)
        elif isinstance(observation, VoxelObservation):
            self._check_voxel_observation(observation)
        else:
            raise ObservationError(
                f"an observation is a Frame or a VoxelObservation, got {type(observation).__name__}"
            )

    def _check_range(self, frame: Frame) -> None:
        t = frame.T_W_S[:3, 3].tolist()  # three floats: numpy's reductions cost more than they do
        reach_m = max(abs(t[0]), abs(t[1]), abs(t[2])) + frame.max_depth_m
        limit_m = KEY_OFFSET * self.settings.voxel_size_m
        if reach_m >= limit_m:
            raise ObservationError(
                f"frame reaches {reach_m:.0f} m from the origin but a map with "
                f"{self.settings.voxel_size_m} m voxels spans +-{limit_m:.0f} m per axis"
            )

    def _check_voxel_observation(self, obs: VoxelObservation) -> None:
        s = self.settings
        # An observation with depth_edge_ratio 0 was made without the rule (by hand, from a point
        # cloud, by a client from before it): it has no depth image whose edges it could have
        # dropped, so any map takes it. Another ratio than the map's was reduced for another map.
        if (
            obs.rule != s.rule
            or abs(obs.gamma - s.gamma) > 1e-12
            or abs(obs.voxel_size_m - s.voxel_size_m) > 1e-12
            or (
                obs.depth_edge_ratio != 0.0
                and abs(obs.depth_edge_ratio - s.depth_edge_ratio) > 1e-12
            )
        ):
            raise ObservationError(
                f"voxel observation was built for rule={obs.rule}, gamma={obs.gamma}, "
                f"voxel_size_m={obs.voxel_size_m}, depth_edge_ratio={obs.depth_edge_ratio} but "
                f"this map has rule={s.rule}, gamma={s.gamma}, voxel_size_m={s.voxel_size_m}, "
                f"depth_edge_ratio={s.depth_edge_ratio}; rebuild it with the map's settings"
            )

    # ---------------------------------------------------------------- queries
    @property
    def n_voxels(self) -> int:
        return int(self._state[pools.S_VOXELS])

    @property
    def n_blocks(self) -> int:
        return int(self._state[pools.S_BLOCKS])

    def voxels(
        self,
        box_min_W=None,
        box_max_W=None,
        *,
        label: int | None = None,
        min_confidence: float = 0.0,
        since_seq: int = 0,
        max_voxels: int | None = None,
    ) -> VoxelCloud:
        """Voxels whose centre lies in the box (all when no box), optionally only those of one
        label, with at least `min_confidence`, or changed after `since_seq`. More than `max_voxels`
        of them: TooManyVoxels, counted before the cloud is built (the count costs 4 bytes a voxel
        of the map, the cloud about 60 a voxel of it)."""
        use_box = box_min_W is not None or box_max_W is not None
        lo = (
            np.full(3, -np.inf)
            if box_min_W is None
            else np.asarray(box_min_W, dtype=np.float64).reshape(3)
        )
        hi = (
            np.full(3, np.inf)
            if box_max_W is None
            else np.asarray(box_max_W, dtype=np.float64).reshape(3)
        )
        if not (np.all(~np.isnan(lo)) and np.all(~np.isnan(hi))):
            raise ValueError("box corners must be numbers, not NaN")
        label_filter = -1 if label is None else int(label)
        if label is not None and not 0 <= label_filter < UNLABELED:
            raise ValueError(f"label must be a class id in [0, {UNLABELED - 1}], got {label}")
        if not 0.0 <= float(min_confidence) <= 1.0:
            raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence}")
        no_rows = np.zeros(0, dtype=np.int32)
        rows = queries.select_voxels(
            self.n_voxels,
            self._voxels,
            self.settings.max_classes,
            self._ocls,
            self._oconf,
            lo,
            hi,
            use_box,
            label_filter,
            float(min_confidence),
            int(since_seq) + 1,
            self.settings.voxel_size_m,
            no_rows,
        )
        if since_seq > 0 and self.settings.free_space != "off":
            # and the voxels free space lowered since then, which kept their last seq
            lowered = np.setdiff1d(self._free_since(since_seq, removed=False), rows).astype(
                np.int32
            )
            lowered = queries.select_voxels(
                -1,
                self._voxels,
                self.settings.max_classes,
                self._ocls,
                self._oconf,
                lo,
                hi,
                use_box,
                label_filter,
                float(min_confidence),
                0,
                self.settings.voxel_size_m,
                lowered,
            )
            rows = np.sort(np.concatenate([rows, lowered])).astype(np.int32)
        if max_voxels is not None and len(rows) > max_voxels:
            raise TooManyVoxels(len(rows), max_voxels)
        return self._cloud(rows)

    def semantic(
        self,
        label: int,
        *,
        min_confidence: float = 0.0,
        box_min_W=None,
        box_max_W=None,
        max_voxels: int | None = None,
    ) -> VoxelCloud:
        """The semantic point cloud of one class: voxels whose label (argmax) is `label`."""
        return self.voxels(
            box_min_W, box_max_W, label=label, min_confidence=min_confidence, max_voxels=max_voxels
        )

    def _cloud(self, rows: np.ndarray) -> VoxelCloud:
        index, labels, confidence, hits, last_seq = queries.gather_voxels(
            rows, self._voxels, self.settings.max_classes, self._ocls, self._oconf
        )
        return VoxelCloud(
            index=index,
            centers_W=voxel_centers(index, self.settings.voxel_size_m),
            label=labels,
            confidence=confidence,
            hits=hits,
            last_seq=last_seq,
            seq=self.seq,
        )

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
        entries = [
            (int(voxel["cls0"]), float(voxel["conf0"])),
            (int(voxel["cls1"]), float(voxel["conf1"])),
        ]
        if voxel["overflow"] >= 0:
            entries += zip(
                self._ocls[voxel["overflow"]].tolist(),
                self._oconf[voxel["overflow"]].tolist(),
                strict=True,
            )
        classes: dict[int, float] = {}
        for s, c in entries:
            if s == pools.EMPTY_CLASS:
                break
            classes[s] = c
        label = min(classes, key=lambda s: (-classes[s], s)) if classes else UNLABELED
        return VoxelInfo(
            index=tuple(int(x) for x in unpack_keys(np.array([key]))[0]),
            classes=classes,
            label=label,
            hits=int(voxel["hits"]),
            last_seq=int(voxel["last_seq"]),
            seq=self.seq,
        )

    def _relabel(self, rows: np.ndarray) -> None:
        queries.relabel_rows(
            rows, self._voxels, self._ocls, self._oconf, self._row_label, self._class_counts
        )

    def counts(self) -> MapCounts:
        """Voxels, blocks and the number of voxels labelled with each class: kept as the map
        changes, so reading them costs the same for a map of any size."""
        (labelled,) = np.nonzero(self._class_counts)
        return MapCounts(
            voxels=self.n_voxels,
            blocks=self.n_blocks,
            per_class={int(c): int(self._class_counts[c]) for c in labelled},
            seq=self.seq,
        )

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
            free = np.concatenate(
                [
                    self.removed_since(since_seq),
                    self._vkeys[self._free_since(since_seq, removed=False)],
                ]
            )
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
        keys, hits, last_seq, classes, confidences = queries.export_rows(
            rows, self._voxels, self._ocls, self._oconf, self.settings.max_classes
        )
        return VoxelRows(
            keys=keys, hits=hits, last_seq=last_seq, classes=classes, confidences=confidences
        )

    def voxels_in_blocks(self, blocks, *, min_confidence: float = 0.0) -> VoxelCloud:
        """The voxels of the given blocks (packed block keys, sorted) whose label confidence is at
        least `min_confidence`, in pool order."""
        rows = self._rows_in_blocks(np.asarray(blocks, dtype=np.int64), packed=True)
        cloud = self._cloud(rows)
        if min_confidence > 0.0:
            # as `voxels` compares
            keep = cloud.confidence.astype(np.float64) >= float(min_confidence)
            cloud = VoxelCloud(
                index=cloud.index[keep],
                centers_W=cloud.centers_W[keep],
                label=cloud.label[keep],
                confidence=cloud.confidence[keep],
                hits=cloud.hits[keep],
                last_seq=cloud.last_seq[keep],
                seq=cloud.seq,
            )
        return cloud

    def _rows_in_blocks(self, blocks, packed: bool = False) -> np.ndarray:
        if blocks is None:
            return np.arange(self.n_voxels, dtype=np.int32)
        wanted = (
            np.asarray(blocks, dtype=np.int64)
            if packed
            else np.unique(pack_keys(np.asarray(blocks, dtype=np.int32).reshape(-1, 3)))
        )
        if len(wanted) == 0:
            return np.zeros(0, np.int32)
        block_of = queries.voxel_block_keys(self.n_voxels, self._voxels)
        at = np.minimum(np.searchsorted(wanted, block_of), len(wanted) - 1)
        return np.flatnonzero(wanted[at] == block_of).astype(np.int32)

    def load_voxel_state(self, state: VoxelState) -> None:
        """Set the given voxels to exactly this state (the store's load path); seq is unchanged."""
        max_classes = self.settings.max_classes
        if (
            state.classes.shape[1:] != (max_classes,)
            or state.confidences.shape != state.classes.shape
        ):
            raise ValueError(
                f"voxel state has {state.classes.shape[1:]} classes per voxel; this map keeps "
                f"{max_classes}"
            )
        keys = pack_keys(state.index)
        position = 0
        while True:
            status, position = queries.import_rows(
                keys,
                state.hits,
                state.last_seq,
                state.classes,
                state.confidences,
                position,
                self._voxels,
                self._vkeys,
                self._ocls,
                self._oconf,
                self._owner,
                self._block_keys,
                self._block_bits,
                self._v_table,
                self._b_table,
                self._state,
                *self._limits(),
            )
            if status == pools.STATUS_DONE:
                break
            # at most every row new
            self._grow(status, int(self._state[pools.S_VOXELS]) + len(keys) - position)
        self._relabel(queries.find_voxels(self._v_table, self._vkeys, keys).astype(np.int32))

    @property
    def nbytes(self) -> int:
        """Bytes held by the map's arrays (allocated capacity, not just what is used).

        Leaves out what does not grow with the map: the per-frame scratch (20 bytes per pixel of
        the largest observation so far) and the cache of recent voxel lookups (48-384 KiB).
        """
        arrays = [
            self._voxels,
            self._ocls,
            self._oconf,
            self._owner,
            self._block_keys,
            self._block_bits,
            self._v_table,
            self._b_table,
            self._state,
        ]
        return int(sum(a.nbytes for a in arrays))

    def __repr__(self) -> str:
        s = self.settings
        return (
            f"SemanticMap(voxel_size_m={s.voxel_size_m}, rule={s.rule!r}, gamma={s.gamma}, "
            f"max_classes={s.max_classes}, free_space={s.free_space!r}, "
            f"depth_edge_ratio={s.depth_edge_ratio}, voxels={self.n_voxels}, seq={self.seq})"
        )

"""numba kernels of the semantic map: the per-pixel TCSM update, voxel-observation rows, queries.

Storage (owned by `tcsm.server.map.SemanticMap` and passed in as arrays):
- `voxels`: one 32-byte `VOXEL_DTYPE` record per voxel (packed int64 key, hits, last seq, the
  first `INLINE` dictionary entries, and the row of its overflow entries or -1), so a voxel's
  whole state is one cache line: in a map of a million voxels, looking one up costs the hash
  slot and that line, not one miss per field. Unused entries hold the class `EMPTY_CLASS`.
- `ocls`/`oconf`: overflow rows of max_classes - INLINE entries, for the few voxels that hold
  more than INLINE classes (most hold one or two, which keeps the map near 40 bytes per voxel).
- `block_keys`: the packed indices of the 8x8x8 blocks that hold voxels (for block counts and the
  store's block payloads). Which blocks changed since a seq is derived from `last_seq`.
- two open-addressing hash tables (int32 rows into the pools, -1 empty, linear probing,
  multiplicative hashing with range reduction, so a table can have any size) from packed voxel
  and block keys to rows.
- `state` int64: [voxels, blocks, overflow rows, touched voxels, valid pixels, out-of-range].
- `block_bits`: per block 512 bits (8 uint64), which of its voxels exist, so the free-space pass
  visits a block's voxels without probing the hash for the absent ones.
- `owner`: per overflow row, the voxel row that uses it (so both pools stay dense when a voxel
  is removed).
- `recent_keys`/`recent_rows`: a direct-mapped cache of recent voxel lookups, a power of two of
  entries (its size read from the array; a voxel's row changes only when the free-space pass
  removes voxels, which updates the cache).

A frame is applied in two passes: `frame_keys` (back-projection and voxel keys, branch-free so
it vectorises, in float32 with the few pixels near a voxel boundary recomputed in float64, so
every key is that of `tcsm.schemas.camera.backproject`'s float64 arithmetic; chunks of a row
without a valid depth skipped), then
`integrate_pixels` (in pixel order, each pixel's voxel row: the voxel of the left neighbour is
reused, a small cache of recent voxels answers most other lookups, the hash table the others,
creating the absent; then Eq. 2). The hot loops are written out by hand: calling
any helper that takes arrays, inlined or not, made them 10-30x slower (numba reference-counts the
arrays on each call; creating a voxel through `_create_voxel` cost 130 ns, written out almost
nothing), so only the rare paths (a class outside the inline entries, eviction, loading a map)
call functions.

A kernel that would exceed a capacity returns (status, position) before applying that pixel or
row (at most its voxel was found or created and marked touched, which the call after the growth
finds again); the caller grows the pools and calls again from that position, so the update order
is the pixel order whatever the growth.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.numba_cache import ensure_cache
from tcsm.schemas.voxels import (
    BLOCK_SHIFT,
    BLOCK_SIZE,
    DEPTH_EDGE_RADIUS_PX,
    FREE_SPACE_CELL_PX,
    KEY_BITS,
    KEY_OFFSET,
    MAX_VOXEL_COORD,
    MIN_VOXEL_COORD,
)

ensure_cache(__file__)  # before the first cached kernel is decorated

INLINE = 2
EMPTY = -1
EMPTY_CLASS = UNLABELED  # an unused dictionary entry (UNLABELED never enters a dictionary)

VOXEL_DTYPE = np.dtype([
    ("key", "<i8"), ("hits", "<u4"), ("last_seq", "<u4"), ("conf0", "<f4"), ("conf1", "<f4"),
    ("cls0", "<u2"), ("cls1", "<u2"), ("overflow", "<i4"),
], align=True)
RULE_WEIGHTED = 0
RULE_REPLACE = 1

STATUS_DONE = 0
STATUS_GROW_VOXELS = 1
STATUS_GROW_BLOCKS = 2
STATUS_GROW_OVERFLOW = 3

S_VOXELS, S_BLOCKS, S_OVERFLOW, S_TOUCHED, S_VALID, S_OUT_OF_RANGE = range(6)
STATE_SIZE = 6
# The recent-voxel cache holds a power of two of entries, from 2^12 to 2^15, 2^13 in a new map
# (the map sizes it to the voxels its frames touch: small enough to stay in L2 when they touch few).
RECENT_MIN_BITS = 12
RECENT_INITIAL_BITS = 13
RECENT_MAX_BITS = 15

_HASH_MULTIPLIER = np.uint64(0x9E3779B97F4A7C15)
_KEY_MASK = (1 << KEY_BITS) - 1

jit = nb.njit(nogil=True, cache=True, error_model="numpy")
inline = nb.njit(nogil=True, cache=True, error_model="numpy", inline="always")


@inline
def _recent_shift(size):
    """64 - log2(size) for a power-of-two cache size: the cache slot of a key is the top bits of
    its multiplicative hash."""
    bits = 0
    while (1 << bits) < size:
        bits += 1
    return np.uint64(64 - bits)


@inline
def pack_key(i, j, k):
    return ((np.int64(i) + KEY_OFFSET) << (2 * KEY_BITS)) | ((np.int64(j) + KEY_OFFSET) << KEY_BITS) | (
        np.int64(k) + KEY_OFFSET
    )


@inline
def _find(table, pool_keys, key):
    """(row, slot): the pool row of `key` or -1, and the slot where it is or would go."""
    size = table.shape[0]
    hash32 = (np.uint64(key) * _HASH_MULTIPLIER) >> np.uint64(32)
    s = np.int64((hash32 * np.uint64(size)) >> np.uint64(32))
    while True:
        row = table[s]
        if row == EMPTY or pool_keys[row] == key:
            return row, s
        s += 1
        if s == size:
            s = 0


@jit
def move_recent(old_keys, old_rows, recent_keys, recent_rows):
    """Put the entries of one recent-voxel cache into another of a different size."""
    recent_shift = _recent_shift(recent_keys.shape[0])
    for t in range(old_keys.shape[0]):
        key = old_keys[t]
        if key >= 0:
            c = np.int64((np.uint64(key) * _HASH_MULTIPLIER) >> recent_shift)
            recent_keys[c] = key
            recent_rows[c] = old_rows[t]


@jit
def rebuild_table(table, pool_keys, count):
    """Fill a hash table with the first `count` rows of a pool."""
    table[:] = EMPTY
    size = table.shape[0]
    for row in range(count):
        # The probe of `_find`, written out (a call per row cost more than the insert); the keys
        # of a pool are distinct, so the first empty slot is the row's.
        key = pool_keys[row]
        hash32 = (np.uint64(key) * _HASH_MULTIPLIER) >> np.uint64(32)
        s = np.int64((hash32 * np.uint64(size)) >> np.uint64(32))
        while table[s] != EMPTY:
            s += 1
            if s == size:
                s = 0
        table[s] = row


@inline
def _block_key(key):
    i = (key >> (2 * KEY_BITS)) - KEY_OFFSET
    j = ((key >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET
    k = (key & _KEY_MASK) - KEY_OFFSET
    return pack_key(i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT)


@inline
def _bit_in_block(key):
    """The voxel's position 0..511 in its block (x major, then y, then z)."""
    i = ((key >> (2 * KEY_BITS)) - KEY_OFFSET) & (BLOCK_SIZE - 1)
    j = (((key >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET) & (BLOCK_SIZE - 1)
    k = ((key & _KEY_MASK) - KEY_OFFSET) & (BLOCK_SIZE - 1)
    return np.int64((i << (2 * BLOCK_SHIFT)) | (j << BLOCK_SHIFT) | k)


@jit
def _create_voxel(key, slot, voxels, vtable, block_keys, block_bits, btable, state, v_limit, b_limit):
    """Add voxel `key` (absent, its hash slot given) and set its bit in its block's occupancy;
    its row, or -status when a pool must grow."""
    bkey = _block_key(key)
    b, bslot = _find(btable, block_keys, bkey)
    if b == EMPTY and state[S_BLOCKS] >= b_limit:
        return -STATUS_GROW_BLOCKS
    if state[S_VOXELS] >= v_limit:
        return -STATUS_GROW_VOXELS
    if b == EMPTY:
        b = state[S_BLOCKS]
        state[S_BLOCKS] += 1
        block_keys[b] = bkey
        block_bits[b, :] = 0
        btable[bslot] = b
    bit = _bit_in_block(key)
    block_bits[b, bit >> 6] |= np.uint64(1) << np.uint64(bit & 63)
    v = state[S_VOXELS]
    state[S_VOXELS] += 1
    voxels[v].key = key
    voxels[v].hits = 0
    voxels[v].last_seq = 0
    voxels[v].conf0 = 0.0
    voxels[v].conf1 = 0.0
    voxels[v].cls0 = EMPTY_CLASS
    voxels[v].cls1 = EMPTY_CLASS
    voxels[v].overflow = EMPTY
    vtable[slot] = v
    return v


@inline
def _entry(voxels, v, j, ocls, oconf):
    """(class, confidence) of entry j of voxel v (EMPTY_CLASS when unused)."""
    if j == 0:
        return np.int64(voxels[v].cls0), np.float64(voxels[v].conf0)
    if j == 1:
        return np.int64(voxels[v].cls1), np.float64(voxels[v].conf1)
    o = voxels[v].overflow
    if o < 0:
        return np.int64(EMPTY_CLASS), 0.0
    return np.int64(ocls[o, j - INLINE]), np.float64(oconf[o, j - INLINE])


@inline
def _set_entry(voxels, v, j, s, c, ocls, oconf):
    if j == 0:
        voxels[v].cls0 = s
        voxels[v].conf0 = c
    elif j == 1:
        voxels[v].cls1 = s
        voxels[v].conf1 = c
    else:
        o = voxels[v].overflow
        ocls[o, j - INLINE] = s
        oconf[o, j - INLINE] = c


@jit
def _blend_rare(voxels, v, s, old_weight, blend_value, insert_value, max_classes, ocls, oconf, owner, state,
                o_limit):
    """c_s <- old_weight * c_s + blend_value when voxel v holds class s, else add s at insert_value
    (evicting the lowest confidence, ties to the larger class id, when the dictionary is full).

    Out of line: the general case (overflow entries, insertion, eviction) of the pixel loops.
    Returns False, changing nothing, when an overflow row is needed and the pool is full.
    """
    n = np.int64(0)
    for j in range(max_classes):
        sj, cj = _entry(voxels, v, j, ocls, oconf)
        if sj == EMPTY_CLASS:
            break
        if sj == s:
            _set_entry(voxels, v, j, s, old_weight * cj + blend_value, ocls, oconf)
            return True
        n += 1
    if n < max_classes:
        if n >= INLINE and voxels[v].overflow == EMPTY:
            if state[S_OVERFLOW] >= o_limit:
                return False
            o = state[S_OVERFLOW]
            state[S_OVERFLOW] += 1
            ocls[o, :] = EMPTY_CLASS
            oconf[o, :] = 0.0
            voxels[v].overflow = o
            owner[o] = v
        _set_entry(voxels, v, n, s, insert_value, ocls, oconf)
        return True
    j_min = np.int64(0)
    s_min, c_min = _entry(voxels, v, 0, ocls, oconf)
    for j in range(1, n):
        sj, cj = _entry(voxels, v, j, ocls, oconf)
        if cj < c_min or (cj == c_min and sj > s_min):
            j_min, s_min, c_min = j, sj, cj
    _set_entry(voxels, v, j_min, s, insert_value, ocls, oconf)
    return True


# float32 keys: |q32 - q64| <= 9u S for the coordinate q in voxels (u = 2^-24, S the sum of its
# terms' magnitudes: 6u from the rounded inputs and products, 3u from the three additions; q64's own
# error is 2^-29 times smaller); KEY_ERROR_FACTOR takes 16u, and KEY_ERROR_FLOOR covers the rounding
# of the comparisons near q = 0.
KEY_ERROR_FACTOR = 16.0 * 2.0 ** -24
KEY_ERROR_FLOOR = 1e-6
NEAR_BOUNDARY = -3
KEY_CHUNK = 16  # pixels of a row that `frame_keys` skips at once when none is valid


@jit
def frame_keys(depth, depth_scale, x_over_z, y_over_z, T_W_S, valid_raw_lo, valid_raw_hi, voxel_size_m, keys):
    """Packed voxel key of every pixel into `keys` (row-major); -1 invalid, -2 out of range.

    A pixel is valid when its raw depth lies in [valid_raw_lo, valid_raw_hi] (`valid_raw_range`:
    exactly the pixels whose depth in metres, d = raw * depth_scale in float64, is > 0 and in
    [min_depth_m, max_depth_m]). Its key is floor(p / voxel_size_m) of its point p computed in
    float64 term by term as `tcsm.schemas.camera.backproject` does. The loop computes it in
    float32 (twice the lanes of float64, and no division), bounds the float32 error, and
    recomputes in float64 the few pixels whose coordinates lie within that bound of a voxel
    boundary (about one in a thousand), so every key is the float64 one.
    """
    height, width = depth.shape
    f32 = np.float32
    r00, r01, r02, t0 = T_W_S[0, 0], T_W_S[0, 1], T_W_S[0, 2], T_W_S[0, 3]
    r10, r11, r12, t1 = T_W_S[1, 0], T_W_S[1, 1], T_W_S[1, 2], T_W_S[1, 3]
    r20, r21, r22, t2 = T_W_S[2, 0], T_W_S[2, 1], T_W_S[2, 2], T_W_S[2, 3]
    a00, a01, a02, b0 = f32(r00), f32(r01), f32(r02), f32(t0 / voxel_size_m)
    a10, a11, a12, b1 = f32(r10), f32(r11), f32(r12), f32(t1 / voxel_size_m)
    a20, a21, a22, b2 = f32(r20), f32(r21), f32(r22), f32(t2 / voxel_size_m)
    scale = f32(depth_scale / voxel_size_m)
    r_max = max(abs(r00), abs(r01), abs(r02), abs(r10), abs(r11), abs(r12), abs(r20), abs(r21), abs(r22))
    t_max = max(abs(t0), abs(t1), abs(t2)) / voxel_size_m
    x32 = np.empty(width, np.float32)
    x_max = 0.0
    for col in range(width):
        x32[col] = f32(x_over_z[col])
        x_max = max(x_max, abs(x_over_z[col]))
    # No range check: a coordinate outside the key range (|q| >= 2^20 voxels) has an error bound
    # above 1, so its pixel is always recomputed in float64, which checks the range.
    error_floor = f32(KEY_ERROR_FACTOR * t_max + KEY_ERROR_FLOOR)
    lo = f32(valid_raw_lo)  # > 0
    hi = f32(valid_raw_hi)
    n_chunks = width // KEY_CHUNK
    run_lo = np.empty(n_chunks + 1, np.int64)
    run_hi = np.empty(n_chunks + 1, np.int64)
    check_row = True
    for row in range(height):
        y_factor = f32(y_over_z[row])
        # error bound per unit of d / voxel_size_m on this row: |x| + |y| + |z| <= d (|x/z| + |y/z| + 1)
        error_per_d = f32(KEY_ERROR_FACTOR * r_max * (x_max + abs(y_over_z[row]) + 1.0) * 1.01)
        base = np.uint64(row * width)
        n_near = 0
        # The runs of chunks that hold a valid pixel: real depth has large invalid areas (half the
        # pixels of the real frames, nearly all in whole chunks). The rows after a row without an
        # invalid chunk are checked only every 16th, so a frame valid everywhere pays nothing.
        n_runs = 0
        if check_row or (row & 15) == 0:
            check_row = False
            run_start = -1
            for chunk in range(n_chunks):
                c0 = chunk * KEY_CHUNK
                any_valid = False
                for c in range(KEY_CHUNK):
                    raw = f32(depth[np.uint64(row), np.uint64(c0 + c)])
                    any_valid |= (raw >= lo) & (raw <= hi)
                if any_valid:
                    if run_start < 0:
                        run_start = c0
                    continue
                check_row = True
                if run_start >= 0:
                    run_lo[n_runs], run_hi[n_runs] = run_start, c0
                    n_runs += 1
                    run_start = -1
                for c in range(KEY_CHUNK):
                    keys[base + np.uint64(c0 + c)] = -1
            if run_start >= 0 or n_chunks * KEY_CHUNK < width:  # the last run, and a partial chunk
                run_lo[n_runs], run_hi[n_runs] = run_start if run_start >= 0 else n_chunks * KEY_CHUNK, width
                n_runs += 1
        else:
            run_lo[0], run_hi[0] = 0, width
            n_runs = 1
        for run in range(n_runs):
            for c in range(run_lo[run], run_hi[run]):
                col = np.uint64(c)  # unsigned: no checks for negative indices, so the loop vectorises
                raw = f32(depth[np.uint64(row), col])
                valid = (raw >= lo) & (raw <= hi)  # false for NaN
                d = raw * scale if valid else f32(0.0)
                x = x32[col] * d
                y = y_factor * d
                qi = a00 * x + a01 * y + a02 * d + b0
                qj = a10 * x + a11 * y + a12 * d + b1
                qk = a20 * x + a21 * y + a22 * d + b2
                fi = np.floor(qi)
                fj = np.floor(qj)
                fk = np.floor(qk)
                # each coordinate's distance to the nearest voxel boundary (NaN: near)
                to_boundary = min(f32(0.5) - np.abs(qi - fi - f32(0.5)),
                                  min(f32(0.5) - np.abs(qj - fj - f32(0.5)), f32(0.5) - np.abs(qk - fk - f32(0.5))))
                near = valid & ~(to_boundary > d * error_per_d + error_floor)
                n_near += near
                # Offset in float32 (exact below 2^24), converted through int32: AVX2 has no float ->
                # int64 conversion, and this lets the loop vectorise.
                i = np.int64(np.int32(fi + f32(KEY_OFFSET)))
                j = np.int64(np.int32(fj + f32(KEY_OFFSET)))
                k = np.int64(np.int32(fk + f32(KEY_OFFSET)))
                key = (i << (2 * KEY_BITS)) | (j << KEY_BITS) | k
                keys[base + col] = np.int64(NEAR_BOUNDARY) if near else (key if valid else np.int64(-1))
        if n_near:
            for col in range(width):
                if keys[base + col] == NEAR_BOUNDARY:  # the float64 arithmetic of backproject
                    d = np.float64(depth[row, col]) * depth_scale
                    x = x_over_z[col] * d
                    y = y_over_z[row] * d
                    z = d
                    fi = np.floor((r00 * x + r01 * y + r02 * z + t0) / voxel_size_m)
                    fj = np.floor((r10 * x + r11 * y + r12 * z + t1) / voxel_size_m)
                    fk = np.floor((r20 * x + r21 * y + r22 * z + t2) / voxel_size_m)
                    in_range = ((fi >= MIN_VOXEL_COORD) & (fi <= MAX_VOXEL_COORD) & (fj >= MIN_VOXEL_COORD)
                                & (fj <= MAX_VOXEL_COORD) & (fk >= MIN_VOXEL_COORD) & (fk <= MAX_VOXEL_COORD))
                    keys[base + col] = pack_key(np.int64(fi), np.int64(fj), np.int64(fk)) if in_range else -2


@jit
def integrate_pixels(keys, labels, confidences, confidence_scale, rule, gamma, max_classes, seq, start, end,
                     voxels, vkeys, ocls, oconf, owner, block_keys, block_bits, vtable, btable, recent_keys,
                     recent_rows, state, touched, v_limit, b_limit, o_limit):
    """Apply a frame's pixels `start` to `end` in pixel order (Eq. 1-2); (status, pixel).

    Each valid pixel's voxel is found or created, its hit counted, its first touch in this frame
    recorded under `seq`, then its class applied. Neighbouring pixels mostly share a voxel: a
    pixel in the voxel of its left neighbour needs no lookup, and the cache of recent voxels
    answers nearly all others (on the real frames 87-98% of the changes of voxel along a row),
    which keeps the cost of a frame nearly independent of the size of the map (a lookup in a
    large table misses the caches). A run of pixels of one class in one voxel blends in a
    register and is written back once (the per-pixel rule, rounded to float32 once per run
    instead of once per pixel). One pass: two (rows, then classes) cost a third more.
    """
    flat_labels = labels.reshape(-1)
    flat_confidences = confidences.reshape(-1)
    recent_shift = _recent_shift(recent_keys.shape[0])
    keep = 1.0 - gamma
    n_touched = state[S_TOUCHED]
    n_valid = state[S_VALID]
    n_out_of_range = state[S_OUT_OF_RANGE]
    status = STATUS_DONE
    stop = end
    cache_key = np.int64(-1)
    v = np.int64(-1)
    run_hits = 0  # pixels of the current run in voxel v, added to its hits when the run ends
    run_v = np.int64(-1)  # voxel, inline entry, class and running confidence of the current class run
    run_j = np.int64(0)
    run_s = np.int64(-1)
    run_c = 0.0
    table_size = vtable.shape[0]
    last_bkey = np.int64(-1)  # the block of the last voxel created, and its row
    last_b = np.int64(-1)
    for pixel in range(start, end):
        # Unsigned, so indexing needs no check for negative indices (a sixth of the pass).
        p = np.uint64(pixel)
        key = keys[p]
        if key < 0:  # its row is never read: only a valid pixel's row is looked up, by the one below
            if key == -2:
                n_out_of_range += 1
            continue
        if key != cache_key:
            if run_hits:
                voxels[v].hits += run_hits
                run_hits = 0
            cache_key = key
            # A small direct-mapped cache of recent lookups (voxels of this and the last frames)
            # answers most from L1 or L2 instead of the large table. (Asking the pixel above
            # before the table, which needs every pixel's row stored, cost 3-8% more on every
            # stream than the probes it saved.)
            c_slot = np.int64((np.uint64(key) * _HASH_MULTIPLIER) >> recent_shift)
            if recent_keys[c_slot] == key:
                v = np.int64(recent_rows[c_slot])
            else:
                # The probe of `_find`, written out: a helper taking arrays costs reference
                # counting on every call, which numba does not remove in this loop.
                hash32 = (np.uint64(key) * _HASH_MULTIPLIER) >> np.uint64(32)
                slot = np.int64((hash32 * np.uint64(table_size)) >> np.uint64(32))
                while True:
                    v = np.int64(vtable[slot])
                    if v == EMPTY or vkeys[v] == key:
                        break
                    slot += 1
                    if slot == table_size:
                        slot = 0
                if v == EMPTY:
                    # `_create_voxel` written out, with the block of the last voxel created
                    # kept: a frame creates its new voxels surface patch by patch, mostly in
                    # one block after another, and the call cost more than the creation.
                    bkey = _block_key(key)
                    if bkey != last_bkey:
                        block_size = btable.shape[0]
                        hash32 = (np.uint64(bkey) * _HASH_MULTIPLIER) >> np.uint64(32)
                        bslot = np.int64((hash32 * np.uint64(block_size)) >> np.uint64(32))
                        while True:
                            b = np.int64(btable[bslot])
                            if b == EMPTY or block_keys[b] == bkey:
                                break
                            bslot += 1
                            if bslot == block_size:
                                bslot = 0
                        if b == EMPTY and state[S_BLOCKS] >= b_limit:
                            status, stop = STATUS_GROW_BLOCKS, pixel
                            break
                        if state[S_VOXELS] >= v_limit:
                            status, stop = STATUS_GROW_VOXELS, pixel
                            break
                        if b == EMPTY:
                            b = state[S_BLOCKS]
                            state[S_BLOCKS] += 1
                            block_keys[b] = bkey
                            for word in range(8):
                                block_bits[b, word] = 0
                            btable[bslot] = b
                        last_bkey, last_b = bkey, b
                    elif state[S_VOXELS] >= v_limit:
                        status, stop = STATUS_GROW_VOXELS, pixel
                        break
                    bit = _bit_in_block(key)
                    block_bits[last_b, bit >> 6] |= np.uint64(1) << np.uint64(bit & 63)
                    v = state[S_VOXELS]
                    state[S_VOXELS] += 1
                    voxels[v].key = key
                    voxels[v].hits = 0
                    voxels[v].last_seq = 0
                    voxels[v].conf0 = 0.0
                    voxels[v].conf1 = 0.0
                    voxels[v].cls0 = EMPTY_CLASS
                    voxels[v].cls1 = EMPTY_CLASS
                    voxels[v].overflow = EMPTY
                    vtable[slot] = v
                recent_keys[c_slot] = key
                recent_rows[c_slot] = v
            if voxels[v].last_seq != seq:
                voxels[v].last_seq = seq
                touched[n_touched] = v
                n_touched += 1
        s = np.int64(flat_labels[p])
        if s != UNLABELED:
            c = np.float64(flat_confidences[p]) * confidence_scale
            if v == run_v and s == run_s:
                run_c = keep * run_c + gamma * c
            else:
                if run_v >= 0:
                    if run_j == 0:
                        voxels[run_v].conf0 = run_c
                    else:
                        voxels[run_v].conf1 = run_c
                    run_v = -1
                if rule == RULE_REPLACE:
                    voxels[v].cls0 = s
                    voxels[v].conf0 = c
                    voxels[v].cls1 = EMPTY_CLASS
                elif voxels[v].cls0 == s:
                    run_v, run_j, run_s, run_c = v, 0, s, keep * np.float64(voxels[v].conf0) + gamma * c
                elif voxels[v].cls1 == s:
                    run_v, run_j, run_s, run_c = v, 1, s, keep * np.float64(voxels[v].conf1) + gamma * c
                elif voxels[v].cls0 == EMPTY_CLASS:  # a new entry in a free inline slot: D_v[s] <- c
                    voxels[v].cls0 = s
                    run_v, run_j, run_s, run_c = v, 0, s, c
                elif voxels[v].cls1 == EMPTY_CLASS and max_classes >= 2:
                    voxels[v].cls1 = s
                    run_v, run_j, run_s, run_c = v, 1, s, c
                elif not _blend_rare(voxels, v, s, keep, gamma * c, c, max_classes, ocls, oconf, owner, state,
                                     o_limit):
                    # Pixel p is left for the call after the growth: its voxel exists and is
                    # touched (found again then), its hit is not counted yet.
                    status, stop = STATUS_GROW_OVERFLOW, pixel
                    break
        run_hits += 1
        n_valid += 1
    if run_hits:
        voxels[v].hits += run_hits
    if run_v >= 0:
        if run_j == 0:
            voxels[run_v].conf0 = run_c
        else:
            voxels[run_v].conf1 = run_c
    state[S_TOUCHED] = n_touched
    state[S_VALID] = n_valid
    state[S_OUT_OF_RANGE] = n_out_of_range
    return status, stop


@jit
def integrate_rows(index, class_id, n, first_confidence, rest_weighted, seq, rule, gamma, max_classes,
                   start, voxels, vkeys, ocls, oconf, owner, block_keys, block_bits, vtable, btable, recent_keys,
                   recent_rows, state, touched, v_limit, b_limit, o_limit):
    """Apply voxel-observation rows in order from row `start` (closed form of Eq. 2); (status, row)."""
    recent_shift = _recent_shift(recent_keys.shape[0])
    keep = 1.0 - gamma
    table_size = vtable.shape[0]
    last_bkey = np.int64(-1)  # the block of the last voxel created, and its row
    last_b = np.int64(-1)
    for r in range(start, index.shape[0]):
        key = pack_key(index[r, 0], index[r, 1], index[r, 2])
        s = np.int64(class_id[r])
        # The recent-voxel cache, the probe of `_find` and the inline entries written out, as in
        # `integrate_pixels`.
        c_slot = np.int64((np.uint64(key) * _HASH_MULTIPLIER) >> recent_shift)
        if recent_keys[c_slot] == key:
            v = np.int64(recent_rows[c_slot])
        else:
            hash32 = (np.uint64(key) * _HASH_MULTIPLIER) >> np.uint64(32)
            slot = np.int64((hash32 * np.uint64(table_size)) >> np.uint64(32))
            while True:
                v = np.int64(vtable[slot])
                if v == EMPTY or vkeys[v] == key:
                    break
                slot += 1
                if slot == table_size:
                    slot = 0
            if v == EMPTY:
                # `_create_voxel` written out, as in `integrate_pixels`.
                bkey = _block_key(key)
                if bkey != last_bkey:
                    block_size = btable.shape[0]
                    hash32 = (np.uint64(bkey) * _HASH_MULTIPLIER) >> np.uint64(32)
                    bslot = np.int64((hash32 * np.uint64(block_size)) >> np.uint64(32))
                    while True:
                        b = np.int64(btable[bslot])
                        if b == EMPTY or block_keys[b] == bkey:
                            break
                        bslot += 1
                        if bslot == block_size:
                            bslot = 0
                    if b == EMPTY and state[S_BLOCKS] >= b_limit:
                        return STATUS_GROW_BLOCKS, r
                    if state[S_VOXELS] >= v_limit:
                        return STATUS_GROW_VOXELS, r
                    if b == EMPTY:
                        b = state[S_BLOCKS]
                        state[S_BLOCKS] += 1
                        block_keys[b] = bkey
                        for word in range(8):
                            block_bits[b, word] = 0
                        btable[bslot] = b
                    last_bkey, last_b = bkey, b
                elif state[S_VOXELS] >= v_limit:
                    return STATUS_GROW_VOXELS, r
                bit = _bit_in_block(key)
                block_bits[last_b, bit >> 6] |= np.uint64(1) << np.uint64(bit & 63)
                v = state[S_VOXELS]
                state[S_VOXELS] += 1
                voxels[v].key = key
                voxels[v].hits = 0
                voxels[v].last_seq = 0
                voxels[v].conf0 = 0.0
                voxels[v].conf1 = 0.0
                voxels[v].cls0 = EMPTY_CLASS
                voxels[v].cls1 = EMPTY_CLASS
                voxels[v].overflow = EMPTY
                vtable[slot] = v
            recent_keys[c_slot] = key
            recent_rows[c_slot] = v
        count = np.int64(n[r])
        if s != UNLABELED:
            if rule == RULE_REPLACE:
                voxels[v].cls0 = s
                voxels[v].conf0 = first_confidence[r]
                voxels[v].cls1 = EMPTY_CLASS
            else:
                # existing class: c = (1-g)^n c_0 + g (1-g)^(n-1) c_1 + rest; new: (1-g)^(n-1) c_1 + rest
                first = keep ** (count - 1) * first_confidence[r]
                if voxels[v].cls0 == s:
                    voxels[v].conf0 = keep**count * np.float64(voxels[v].conf0) + gamma * first + rest_weighted[r]
                elif voxels[v].cls1 == s:
                    voxels[v].conf1 = keep**count * np.float64(voxels[v].conf1) + gamma * first + rest_weighted[r]
                elif voxels[v].cls0 == EMPTY_CLASS:
                    voxels[v].cls0 = s
                    voxels[v].conf0 = first + rest_weighted[r]
                elif voxels[v].cls1 == EMPTY_CLASS and max_classes >= 2:
                    voxels[v].cls1 = s
                    voxels[v].conf1 = first + rest_weighted[r]
                elif not _blend_rare(voxels, v, s, keep**count, gamma * first + rest_weighted[r],
                                     first + rest_weighted[r], max_classes, ocls, oconf, owner, state, o_limit):
                    return STATUS_GROW_OVERFLOW, r
        voxels[v].hits += count
        state[S_VALID] += count
        if voxels[v].last_seq != seq:
            voxels[v].last_seq = seq
            touched[state[S_TOUCHED]] = v
            state[S_TOUCHED] += 1
    return STATUS_DONE, index.shape[0]


@inline
def _best_of_two(s0, c0, s1, c1):
    """argmax of the two inline entries, ties to the smaller class id; (UNLABELED, 0) when empty."""
    if s0 == EMPTY_CLASS:
        return np.int64(UNLABELED), 0.0
    if s1 != EMPTY_CLASS and (c1 > c0 or (c1 == c0 and s1 < s0)):
        return np.int64(s1), np.float64(c1)
    return np.int64(s0), np.float64(c0)


@jit
def _overflow_label(o, best_s, best_c, ocls, oconf):
    """The label over the inline best and the overflow row o (out of line: rare)."""
    for j in range(ocls.shape[1]):
        sj = np.int64(ocls[o, j])
        if sj == EMPTY_CLASS:
            break
        cj = np.float64(oconf[o, j])
        if cj > best_c or (cj == best_c and sj < best_s):
            best_s, best_c = sj, cj
    return best_s, best_c


@jit
def select_voxels(n_voxels, voxels, max_classes, ocls, oconf, lo_W, hi_W, use_box, label_filter,
                  min_confidence, min_seq, voxel_size_m, candidates):
    """Rows of voxels whose centre is in [lo_W, hi_W] (if use_box), whose label is label_filter
    (if >= 0), whose label confidence >= min_confidence and whose last seq >= min_seq: among the
    first n_voxels rows, or among the rows `candidates` when n_voxels < 0."""
    total = n_voxels if n_voxels >= 0 else candidates.shape[0]
    selected = np.empty(total, dtype=np.int32)
    count = 0
    for t in range(total):
        v = t if n_voxels >= 0 else np.int64(candidates[t])
        if voxels[v].last_seq < min_seq:
            continue
        if label_filter >= 0:
            # Cheap reject: a voxel whose label is s holds s in some entry.
            if voxels[v].cls0 != label_filter and voxels[v].cls1 != label_filter and voxels[v].overflow < 0:
                continue
        if label_filter >= 0 or min_confidence > 0.0:
            s, c = _best_of_two(voxels[v].cls0, voxels[v].conf0, voxels[v].cls1, voxels[v].conf1)
            if voxels[v].overflow >= 0:
                s, c = _overflow_label(voxels[v].overflow, s, c, ocls, oconf)
            if (label_filter >= 0 and s != label_filter) or c < min_confidence:
                continue
        if use_box:
            key = voxels[v].key
            ci = (np.float64((key >> (2 * KEY_BITS)) - KEY_OFFSET) + 0.5) * voxel_size_m
            cj = (np.float64(((key >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET) + 0.5) * voxel_size_m
            ck = (np.float64((key & _KEY_MASK) - KEY_OFFSET) + 0.5) * voxel_size_m
            if ci < lo_W[0] or ci > hi_W[0] or cj < lo_W[1] or cj > hi_W[1] or ck < lo_W[2] or ck > hi_W[2]:
                continue
        selected[count] = v
        count += 1
    return selected[:count].copy()


@jit
def gather_voxels(rows, voxels, max_classes, ocls, oconf):
    """Voxel index (N, 3) int32, label, label confidence, hits and last seq of pool rows."""
    count = rows.shape[0]
    index = np.empty((count, 3), dtype=np.int32)
    labels = np.empty(count, dtype=np.uint16)
    confidence = np.empty(count, dtype=np.float32)
    hit_count = np.empty(count, dtype=np.uint32)
    seqs = np.empty(count, dtype=np.uint32)
    for t in range(count):
        v = rows[t]
        key = voxels[v].key
        index[t, 0] = (key >> (2 * KEY_BITS)) - KEY_OFFSET
        index[t, 1] = ((key >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET
        index[t, 2] = (key & _KEY_MASK) - KEY_OFFSET
        s, c = _best_of_two(voxels[v].cls0, voxels[v].conf0, voxels[v].cls1, voxels[v].conf1)
        if voxels[v].overflow >= 0:
            s, c = _overflow_label(voxels[v].overflow, s, c, ocls, oconf)
        labels[t] = s
        confidence[t] = c
        hit_count[t] = voxels[v].hits
        seqs[t] = voxels[v].last_seq
    return index, labels, confidence, hit_count, seqs


@jit
def relabel_rows(rows, voxels, ocls, oconf, row_label, class_counts):
    """Keep each voxel's label (`row_label`) and the voxels of each label (`class_counts`) for
    these rows, after something changed their classes: counts kept, not recounted."""
    for t in range(rows.shape[0]):
        v = rows[t]
        s, c = _best_of_two(voxels[v].cls0, voxels[v].conf0, voxels[v].cls1, voxels[v].conf1)
        if voxels[v].overflow >= 0:
            s, c = _overflow_label(voxels[v].overflow, s, c, ocls, oconf)
        old = np.int64(row_label[v])
        if s != old:
            if old != UNLABELED:
                class_counts[old] -= 1
            if s != UNLABELED:
                class_counts[s] += 1
            row_label[v] = s


@jit
def changed_block_keys(n_voxels, voxels, min_seq):
    """Packed block keys (with repeats) of the voxels whose last seq >= min_seq."""
    out = np.empty(n_voxels, dtype=np.int64)
    count = 0
    for v in range(n_voxels):
        if voxels[v].last_seq >= min_seq:
            out[count] = _block_key(voxels[v].key)
            count += 1
    return out[:count].copy()


@jit
def find_voxel(table, vkeys, key):
    """Pool row of a packed key, or -1."""
    row, _ = _find(table, vkeys, key)
    return row


@jit
def export_rows(rows, voxels, ocls, oconf, max_classes):
    """Keys, hits, last seqs and dense (N, max_classes) dictionaries of pool rows."""
    count = rows.shape[0]
    keys = np.empty(count, dtype=np.int64)
    hits = np.empty(count, dtype=np.uint32)
    seqs = np.empty(count, dtype=np.uint32)
    classes = np.full((count, max_classes), EMPTY_CLASS, dtype=np.uint16)
    confidences = np.zeros((count, max_classes), dtype=np.float32)
    for t in range(count):
        v = rows[t]
        keys[t] = voxels[v].key
        hits[t] = voxels[v].hits
        seqs[t] = voxels[v].last_seq
        classes[t, 0] = voxels[v].cls0
        confidences[t, 0] = voxels[v].conf0
        if max_classes > 1:
            classes[t, 1] = voxels[v].cls1
            confidences[t, 1] = voxels[v].conf1
        o = voxels[v].overflow
        if o >= 0:
            for j in range(max_classes - INLINE):
                if ocls[o, j] == EMPTY_CLASS:
                    break
                classes[t, INLINE + j] = ocls[o, j]
                confidences[t, INLINE + j] = oconf[o, j]
    return keys, hits, seqs, classes, confidences


@jit
def import_rows(keys, hits, seqs, classes, confidences, start, voxels, vkeys, ocls, oconf, owner, block_keys,
                block_bits, vtable, btable, state, v_limit, b_limit, o_limit):
    """Set voxels (created if absent) to exactly the given state, from row `start`; (status, row)."""
    max_classes = classes.shape[1]
    for r in range(start, keys.shape[0]):
        key = keys[r]
        v, slot = _find(vtable, vkeys, key)
        if v == EMPTY:
            v = _create_voxel(key, slot, voxels, vtable, block_keys, block_bits, btable, state, v_limit,
                                      b_limit)
            if v < 0:
                return -v, r
        needs_overflow = max_classes > INLINE and classes[r, INLINE] != EMPTY_CLASS
        if needs_overflow and voxels[v].overflow == EMPTY:
            if state[S_OVERFLOW] >= o_limit:
                return STATUS_GROW_OVERFLOW, r
            voxels[v].overflow = state[S_OVERFLOW]
            owner[state[S_OVERFLOW]] = v
            state[S_OVERFLOW] += 1
        voxels[v].hits = hits[r]
        voxels[v].last_seq = seqs[r]
        voxels[v].cls0 = classes[r, 0]
        voxels[v].conf0 = confidences[r, 0]
        voxels[v].cls1 = classes[r, 1] if max_classes > 1 else EMPTY_CLASS
        voxels[v].conf1 = confidences[r, 1] if max_classes > 1 else 0.0
        o = voxels[v].overflow
        if o >= 0:
            for j in range(max_classes - INLINE):
                ocls[o, j] = classes[r, INLINE + j]
                oconf[o, j] = confidences[r, INLINE + j]
    return STATUS_DONE, keys.shape[0]


@jit
def voxel_block_keys(n_voxels, voxels):
    """The packed block key of every voxel."""
    out = np.empty(n_voxels, dtype=np.int64)
    for v in range(n_voxels):
        out[v] = _block_key(voxels[v].key)
    return out


@inline
def _group_hash(key, slot_class, mask):
    """The hash slot of a (voxel key, class) group."""
    return np.int64(((np.uint64(key) * _HASH_MULTIPLIER) ^ np.uint64(slot_class * 0x632BE59BD9B4E019))
                    >> np.uint64(40)) & mask


@jit
def frame_groups(keys, width, labels, confidences, confidence_scale, gamma, rule, generation, table, table_generation,
                 group_key, group_class, group_n, group_first, group_rest, pixel_group):
    """A frame's voxel observation (`tcsm.schemas.voxels.VoxelObservation.from_frame`), fast.

    Groups pixels by (voxel, class) in the order of each group's first pixel, with n, the first
    confidence and rest = sum over the later pixels of gamma (1-gamma)^(n-i) c_i, accumulated as
    rest <- (1-gamma) rest + gamma c. For `replace`, a voxel's labelled pixels form one group that
    keeps the last pixel's class and confidence. Writes the groups into the `group_*` scratch
    arrays and returns their number. The hash `table` (a power of two >= 2 * pixels) is valid
    where `table_generation` equals `generation`, so it needs no clearing between frames.
    """
    flat_labels = labels.reshape(-1)
    flat_confidences = confidences.reshape(-1)
    n_pixels = keys.shape[0]
    mask = table.shape[0] - 1
    count = 0
    keep = 1.0 - gamma
    last_key = np.int64(-1)
    last_class = np.int64(-1)
    g = -1
    for p in range(n_pixels):
        key = keys[p]
        if key < 0:
            continue
        s = np.int64(flat_labels[p])
        # replace: one group per voxel for all labelled pixels (class 0 stands in), one unlabelled
        slot_class = s if (rule == RULE_WEIGHTED or s == UNLABELED) else np.int64(0)
        if key == last_key and slot_class == last_class:
            pass  # same group as the previous valid pixel
        elif p >= width and keys[p - width] == key and (
                np.int64(flat_labels[p - width]) if rule == RULE_WEIGHTED or flat_labels[p - width] == UNLABELED
                else np.int64(0)) == slot_class:
            g = pixel_group[p - width]  # same group as the pixel above
        else:
            h = _group_hash(key, slot_class, mask)
            while True:
                g = table[h] if table_generation[h] == generation else -1
                if g < 0:
                    break
                if group_key[g] == key and (np.int64(group_class[g]) == s if rule == RULE_WEIGHTED or s == UNLABELED
                                            else group_class[g] != UNLABELED):
                    break
                h = (h + 1) & mask
            if g < 0:
                table[h] = count  # the group is created below
                table_generation[h] = generation
        last_key = key
        last_class = slot_class
        # UNLABELED rows carry geometry only: their confidences stay 0.
        c = np.float64(flat_confidences[p]) * confidence_scale if s != UNLABELED else 0.0
        if g < 0:
            g = count
            count += 1
            group_key[g] = key
            group_class[g] = s
            group_n[g] = 1
            group_first[g] = c
            group_rest[g] = 0.0
        elif s == UNLABELED:
            group_n[g] += 1
        elif rule == RULE_REPLACE:
            group_n[g] += 1
            group_class[g] = s
            group_first[g] = c
        else:
            group_n[g] += 1
            group_rest[g] = keep * group_rest[g] + gamma * c
        pixel_group[p] = g
    return count


@jit
def merge_groups(key_a, class_a, n_a, first_a, rest_a, key_b, class_b, n_b, first_b, rest_b, gamma, rule, table,
                 out_key, out_class, out_n, out_first, out_rest):
    """The groups of a frame from those of its upper rows (a) and its lower rows (b), as
    `frame_groups` would make them for the whole frame: a's groups in order, then b's new ones.

    A group of b that continues one of a combines with it in closed form: with b's m pixels after
    a's, rest = (1-gamma)^m rest_a + gamma (1-gamma)^(m-1) first_b + rest_b (weighted); the later
    class and confidence (replace); the sum of n (both, and unlabelled rows). `table` is a scratch
    hash of a power-of-two size >= 2 * (len(a) + len(b)). Returns the number of groups.
    """
    mask = table.shape[0] - 1
    table[:] = -1
    keep = 1.0 - gamma
    count = 0
    for source in range(2):
        keys = key_a if source == 0 else key_b
        classes = class_a if source == 0 else class_b
        ns = n_a if source == 0 else n_b
        firsts = first_a if source == 0 else first_b
        rests = rest_a if source == 0 else rest_b
        for g in range(keys.shape[0]):
            key = keys[g]
            s = np.int64(classes[g])
            slot_class = s if (rule == RULE_WEIGHTED or s == UNLABELED) else np.int64(0)
            h = _group_hash(key, slot_class, mask)
            while True:
                f = table[h]
                if f < 0:
                    break
                if out_key[f] == key and (np.int64(out_class[f]) == s if rule == RULE_WEIGHTED or s == UNLABELED
                                          else out_class[f] != UNLABELED):
                    break
                h = (h + 1) & mask
            if f < 0:
                table[h] = count
                out_key[count] = key
                out_class[count] = classes[g]
                out_n[count] = ns[g]
                out_first[count] = firsts[g]
                out_rest[count] = rests[g]
                count += 1
            elif s == UNLABELED:
                out_n[f] += ns[g]
            elif rule == RULE_REPLACE:
                out_n[f] += ns[g]
                out_class[f] = classes[g]
                out_first[f] = firsts[g]
            else:
                m = ns[g]
                out_rest[f] = keep ** m * out_rest[f] + gamma * keep ** (m - 1) * firsts[g] + rests[g]
                out_n[f] += m
    return count


# ---------------------------------------------------------------------- free space (map setting `decay`)
_FREE_CELL = FREE_SPACE_CELL_PX  # a compile-time constant: the cell of a column is a shift


@jit
def free_space_image(depth, labels, depth_scale, min_depth_m, max_depth_m, structure_table, cell_px, out_mm,
                     out_structure):
    """Per cell of `cell_px` x `cell_px` pixels (the last row and column of cells may hold fewer),
    the nearest depth of its pixels in whole millimetres (rounded down, at most 65535), or 0 when
    any pixel of the cell is invalid: every pixel of a cell saw empty space up to that depth. With
    a `structure_table` (uint8 per class id, 1 for structure; empty: none), also
    `tcsm.schemas.voxels.free_structure_image` of the (edge-free) `labels` into `out_structure`:
    1 where every pixel of the cell is valid and structure. One pass, row by row."""
    height, width = depth.shape
    if cell_px != _FREE_CELL:
        raise ValueError("free_space_image is compiled for FREE_SPACE_CELL_PX")
    cells = out_mm.shape[1]
    nearest = np.empty(cells, np.float64)
    complete = np.empty(cells, np.bool_)
    structure = np.empty(cells, np.bool_)
    with_structure = structure_table.shape[0] > 0
    for a in range(out_mm.shape[0]):
        nearest[:] = np.inf
        complete[:] = True
        structure[:] = True
        for row in range(a * cell_px, min(height, (a + 1) * cell_px)):
            if with_structure:
                for col in range(width):
                    b = col // _FREE_CELL
                    d = np.float64(depth[row, col]) * depth_scale
                    valid = (d > 0.0) & (d >= min_depth_m) & (d <= max_depth_m)
                    nearest[b] = min(nearest[b], d if valid else np.inf)
                    complete[b] &= valid
                    structure[b] &= valid & (structure_table[labels[row, col]] != 0)
            else:  # branch-free, so it vectorises
                for col in range(width):
                    b = col // _FREE_CELL
                    d = np.float64(depth[row, col]) * depth_scale
                    valid = (d > 0.0) & (d >= min_depth_m) & (d <= max_depth_m)
                    nearest[b] = min(nearest[b], d if valid else np.inf)
                    complete[b] &= valid
        for b in range(cells):
            out_mm[a, b] = np.uint16(min(np.floor(nearest[b] * 1000.0), 65535.0)) if complete[b] else 0
            if with_structure:
                out_structure[a, b] = np.uint8(1) if structure[b] else np.uint8(0)


_EDGE_SPAN = 2 * DEPTH_EDGE_RADIUS_PX + 1  # a compile-time constant: the window loops unroll
if _EDGE_SPAN != 5:  # edge_free_labels' column pass names its five ring rows
    raise ImportError(f"edge_free_labels is written for a 5 x 5 window, not {_EDGE_SPAN} x {_EDGE_SPAN}")


@jit
def edge_free_labels(depth, labels, valid_raw_lo, valid_raw_hi, low_identity, high_identity, ratio, row_start,
                     row_end, out):
    """`tcsm.schemas.voxels.edge_free_labels`: the labels with UNLABELED at the valid pixels whose
    (2 r + 1)^2 neighbourhood (r = DEPTH_EDGE_RADIUS_PX) of valid raw depths spans more than
    `ratio` times their raw depth (the depth scale cancels). In the image's own dtype (uint16
    millimetres: 16 lanes to a vector), an invalid pixel being the identity of min
    (`low_identity`: +inf, or the dtype's max) and of max (`high_identity`: -inf, or 0); a raw value
    is valid when valid_raw_lo <= raw <= valid_raw_hi (`tcsm.server.map.valid_raw_range`). Min and
    max are separable (and exact in any order): each row's min and max over the window's columns
    go into a ring of 2 r + 1 rows, and a pixel's window is the min and max over the ring at its
    column. Computes rows [row_start, row_end) into `out`, reading the rows within r of them."""
    height, width = depth.shape
    r = DEPTH_EDGE_RADIUS_PX
    low_ring = np.empty((_EDGE_SPAN, width), depth.dtype)
    high_ring = np.empty((_EDGE_SPAN, width), depth.dtype)
    low_row = np.full(width + 2 * r, low_identity, depth.dtype)
    high_row = np.full(width + 2 * r, high_identity, depth.dtype)
    low_window = np.empty(width, depth.dtype)
    high_window = np.empty(width, depth.dtype)
    first_row, last_row = max(0, row_start - r), min(height, row_end + r)
    for row in range(first_row, last_row + r):
        if row < last_row:
            for col in range(width):
                raw = depth[row, col]
                valid = (raw >= valid_raw_lo) & (raw <= valid_raw_hi)
                low_row[col + r] = raw if valid else low_identity
                high_row[col + r] = raw if valid else high_identity
            low_out, high_out = low_ring[row % _EDGE_SPAN], high_ring[row % _EDGE_SPAN]
            for col in range(width):
                low, high = low_row[col], high_row[col]
                for b in range(1, _EDGE_SPAN):
                    low = min(low, low_row[col + b])
                    high = max(high, high_row[col + b])
                low_out[col] = low
                high_out[col] = high
        centre = row - r
        if centre < row_start or centre >= row_end:
            continue
        first, last = max(0, centre - r), min(height - 1, centre + r)
        if last - first + 1 == _EDGE_SPAN:
            # Five ring rows named, not indexed through an array: so the column loop vectorises
            # (3x faster than a loop over the ring's rows inside it).
            r0, r1, r2 = first % _EDGE_SPAN, (first + 1) % _EDGE_SPAN, (first + 2) % _EDGE_SPAN
            r3, r4 = (first + 3) % _EDGE_SPAN, (first + 4) % _EDGE_SPAN
            for col in range(width):
                low_window[col] = min(min(min(low_ring[r0, col], low_ring[r1, col]),
                                          min(low_ring[r2, col], low_ring[r3, col])), low_ring[r4, col])
                high_window[col] = max(max(max(high_ring[r0, col], high_ring[r1, col]),
                                           max(high_ring[r2, col], high_ring[r3, col])), high_ring[r4, col])
        else:  # the image's first and last r rows: fewer rows in the window
            low_window[:] = low_ring[first % _EDGE_SPAN]
            high_window[:] = high_ring[first % _EDGE_SPAN]
            for k in range(first + 1, last + 1):
                for col in range(width):
                    low_window[col] = min(low_window[col], low_ring[k % _EDGE_SPAN, col])
                    high_window[col] = max(high_window[col], high_ring[k % _EDGE_SPAN, col])
        out_row = out[centre - row_start]
        for col in range(width):
            raw = depth[centre, col]
            edge = ((raw >= valid_raw_lo) & (raw <= valid_raw_hi)
                    & (np.float64(high_window[col]) - np.float64(low_window[col]) > ratio * np.float64(raw)))
            out_row[col] = UNLABELED if edge else labels[centre, col]


@jit
def _footprint_seen_through(free_mm, cell_px, width, height, u, v, radius_px, beyond_m):
    """Whether every cell under the voxel's footprint (the pixels within radius_px of its
    projected centre (u, v), clipped to the image) saw empty space beyond `beyond_m`."""
    col_lo = max(0, np.int64(np.floor(u - radius_px + 0.5)))
    col_hi = min(width - 1, np.int64(np.floor(u + radius_px + 0.5)))
    row_lo = max(0, np.int64(np.floor(v - radius_px + 0.5)))
    row_hi = min(height - 1, np.int64(np.floor(v + radius_px + 0.5)))
    for a in range(row_lo // cell_px, row_hi // cell_px + 1):
        for b in range(col_lo // cell_px, col_hi // cell_px + 1):
            mm = free_mm[a, b]
            if mm == 0 or not np.float64(mm) * 0.001 > beyond_m:
                return False
    return True


@jit
def _footprint_structure(free_structure, cell_px, width, height, u, v, radius_px):
    """Whether every cell under the footprint (as `_footprint_seen_through`) saw only structure."""
    col_lo = max(0, np.int64(np.floor(u - radius_px + 0.5)))
    col_hi = min(width - 1, np.int64(np.floor(u + radius_px + 0.5)))
    row_lo = max(0, np.int64(np.floor(v - radius_px + 0.5)))
    row_hi = min(height - 1, np.int64(np.floor(v + radius_px + 0.5)))
    for a in range(row_lo // cell_px, row_hi // cell_px + 1):
        for b in range(col_lo // cell_px, col_hi // cell_px + 1):
            if free_structure[a, b] == 0:
                return False
    return True


@jit
def seen_through_rows(free_mm, free_structure, structure_ids, cell_px, width, height, fx, fy, cx, cy, T_W_S,
                      voxel_size_m, noise_fraction, seq, block_lo, block_hi, voxels, vkeys, vtable, block_keys,
                      block_bits, btable, n_blocks, ocls, oconf):
    """Rows of the voxels that a free-space image saw through and that this observation (`seq`)
    did not hit: a voxel whose centre, in the camera frame at depth z > 0, projects to
    (u, v) = (fx x / z + cx, fy y / z + cy), the pixel (floor(v + 0.5), floor(u + 0.5)) inside the
    image, and every cell under its footprint (the pixels within r = (sqrt(3) / 2) voxel_size_m
    max(fx, fy) / z of (u, v), clipped to the image) has a depth d > 0 with
    d > z + voxel_size_m + noise_fraction * z. The centre's cell is tested first: it fails for
    nearly every voxel, so the footprint is looked at for the few that pass. Or across classes,
    when `free_structure` has cells (else it is 0 x 0): the centre's cell has d > z +
    noise_fraction * z, every cell under the footprint saw only structure, and the voxel holds a
    class that is not in `structure_ids`; such a voxel that also holds a structure class is
    returned apart (the second array): only its other classes are lowered.

    Only the blocks within [block_lo, block_hi] (the frustum's box) are visited: looked up one by
    one, or the map's blocks scanned when it has fewer, so the cost follows the frustum, not the
    map. Within a block, the occupancy bits name its voxels; only a voxel that passes the test is
    looked up in the hash."""
    r00, r01, r02, t0 = T_W_S[0, 0], T_W_S[0, 1], T_W_S[0, 2], T_W_S[0, 3]
    r10, r11, r12, t1 = T_W_S[1, 0], T_W_S[1, 1], T_W_S[1, 2], T_W_S[1, 3]
    r20, r21, r22, t2 = T_W_S[2, 0], T_W_S[2, 1], T_W_S[2, 2], T_W_S[2, 3]
    radius_m = 0.5 * np.sqrt(3.0) * voxel_size_m  # the voxel's bounding sphere
    out = np.empty(1024, dtype=np.int32)
    count = 0
    partial = np.empty(64, dtype=np.int32)
    n_partial = 0
    span = (block_hi[0] - block_lo[0] + 1) * (block_hi[1] - block_lo[1] + 1) * (block_hi[2] - block_lo[2] + 1)
    by_lookup = span <= n_blocks
    visits = span if by_lookup else n_blocks
    for n in range(visits):
        if by_lookup:
            rest = n
            bk = block_lo[2] + rest % (block_hi[2] - block_lo[2] + 1)
            rest //= block_hi[2] - block_lo[2] + 1
            bj = block_lo[1] + rest % (block_hi[1] - block_lo[1] + 1)
            bi = block_lo[0] + rest // (block_hi[1] - block_lo[1] + 1)
            b, _ = _find(btable, block_keys, pack_key(bi, bj, bk))
            if b == EMPTY:
                continue
        else:
            b = n
            bkey = block_keys[b]
            bi = (bkey >> (2 * KEY_BITS)) - KEY_OFFSET
            bj = ((bkey >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET
            bk = (bkey & _KEY_MASK) - KEY_OFFSET
            if (bi < block_lo[0] or bi > block_hi[0] or bj < block_lo[1] or bj > block_hi[1]
                    or bk < block_lo[2] or bk > block_hi[2]):
                continue
        for w in range(8):
            word = block_bits[b, w]
            if word == 0:
                continue
            for bit in range(64):
                if (word >> np.uint64(bit)) & np.uint64(1) == 0:
                    continue
                position = w * 64 + bit
                vi = (bi << BLOCK_SHIFT) + (position >> (2 * BLOCK_SHIFT))
                vj = (bj << BLOCK_SHIFT) + ((position >> BLOCK_SHIFT) & (BLOCK_SIZE - 1))
                vk = (bk << BLOCK_SHIFT) + (position & (BLOCK_SIZE - 1))
                dx = (np.float64(vi) + 0.5) * voxel_size_m - t0
                dy = (np.float64(vj) + 0.5) * voxel_size_m - t1
                dz = (np.float64(vk) + 0.5) * voxel_size_m - t2
                z = r02 * dx + r12 * dy + r22 * dz
                if not z > 0.0:
                    continue
                x = r00 * dx + r10 * dy + r20 * dz
                y = r01 * dx + r11 * dy + r21 * dz
                col = np.floor(fx * x / z + cx + 0.5)
                row = np.floor(fy * y / z + cy + 0.5)
                if not (col >= 0.0 and col < width and row >= 0.0 and row < height):
                    continue
                cell_row, cell_col = np.int64(row) // cell_px, np.int64(col) // cell_px
                mm = free_mm[cell_row, cell_col]
                if mm == 0:
                    continue
                free_m = np.float64(mm) * 0.001
                u_px, v_px = fx * x / z + cx, fy * y / z + cy
                radius_px = radius_m * max(fx, fy) / z
                beyond_m = z + voxel_size_m + noise_fraction * z
                through = free_m > beyond_m and _footprint_seen_through(free_mm, cell_px, width, height, u_px,
                                                                        v_px, radius_px, beyond_m)
                across = (not through and free_structure.shape[0] > 0 and free_structure[cell_row, cell_col] != 0
                          and free_m > z + noise_fraction * z
                          and _footprint_structure(free_structure, cell_px, width, height, u_px, v_px, radius_px))
                if not (through or across):
                    continue
                v, _ = _find(vtable, vkeys, pack_key(vi, vj, vk))  # a few per frame: the helper's cost is nothing
                if v == EMPTY or voxels[v].last_seq == seq:
                    continue  # hit in the same observation: a hit wins
                if across:
                    other, structure = _holds_classes(voxels, v, structure_ids, ocls, oconf)
                    if not other:
                        continue
                    if structure:  # the floor itself, or a wall: only its other classes are lowered
                        if n_partial == partial.shape[0]:
                            grown = np.empty(2 * n_partial, dtype=np.int32)
                            grown[:n_partial] = partial
                            partial = grown
                        partial[n_partial] = v
                        n_partial += 1
                        continue
                if count == out.shape[0]:
                    grown = np.empty(2 * count, dtype=np.int32)
                    grown[:count] = out
                    out = grown
                out[count] = v
                count += 1
    return out[:count].copy(), partial[:n_partial].copy()


@jit
def _is_structure(label, structure_ids):
    structure = False
    for t in range(structure_ids.shape[0]):
        structure |= label == np.int64(structure_ids[t])
    return structure


@jit
def _holds_classes(voxels, v, structure_ids, ocls, oconf):
    """Whether the voxel holds a class that is not structure, and whether it holds one that is."""
    other = False
    structure = False
    for j in range(INLINE + ocls.shape[1]):
        s, _ = _entry(voxels, v, j, ocls, oconf)
        if s == EMPTY_CLASS:
            break
        if _is_structure(s, structure_ids):
            structure = True
        else:
            other = True
    return other, structure


@jit
def structure_hit_rows(touched, free_structure, structure_ids, cell_px, width, height, fx, fy, cx, cy, T_W_S,
                       voxel_size_m, voxels, ocls, oconf):
    """Of the voxels this observation hit (`touched` rows), those that hold a class that is not
    structure and whose footprint (as `seen_through_rows`') saw only structure: every pixel that
    hit them was the floor or a wall (a point inside a voxel projects inside its footprint)."""
    r00, r01, r02, t0 = T_W_S[0, 0], T_W_S[0, 1], T_W_S[0, 2], T_W_S[0, 3]
    r10, r11, r12, t1 = T_W_S[1, 0], T_W_S[1, 1], T_W_S[1, 2], T_W_S[1, 3]
    r20, r21, r22, t2 = T_W_S[2, 0], T_W_S[2, 1], T_W_S[2, 2], T_W_S[2, 3]
    radius_m = 0.5 * np.sqrt(3.0) * voxel_size_m
    out = np.empty(touched.shape[0], dtype=np.int32)
    count = 0
    for t in range(touched.shape[0]):
        v = touched[t]
        other, _ = _holds_classes(voxels, v, structure_ids, ocls, oconf)
        if not other:
            continue
        key = voxels[v].key
        dx = (np.float64((key >> (2 * KEY_BITS)) - KEY_OFFSET) + 0.5) * voxel_size_m - t0
        dy = (np.float64(((key >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET) + 0.5) * voxel_size_m - t1
        dz = (np.float64((key & _KEY_MASK) - KEY_OFFSET) + 0.5) * voxel_size_m - t2
        z = r02 * dx + r12 * dy + r22 * dz
        if not z > 0.0:
            continue
        x = r00 * dx + r10 * dy + r20 * dz
        y = r01 * dx + r11 * dy + r21 * dz
        u_px, v_px = fx * x / z + cx, fy * y / z + cy
        col, row = np.floor(u_px + 0.5), np.floor(v_px + 0.5)
        if not (col >= 0.0 and col < width and row >= 0.0 and row < height):
            continue
        if free_structure[np.int64(row) // cell_px, np.int64(col) // cell_px] == 0:
            continue
        if not _footprint_structure(free_structure, cell_px, width, height, u_px, v_px, radius_m * max(fx, fy) / z):
            continue
        out[count] = v
        count += 1
    return out[:count].copy()


@jit
def decay_classes(rows, keep, structure_ids, voxels, ocls, oconf, max_classes):
    """Multiply the confidences of these voxels' classes that are not structure by `keep`."""
    for t in range(rows.shape[0]):
        v = rows[t]
        for j in range(max_classes):
            s, c = _entry(voxels, v, j, ocls, oconf)
            if s == EMPTY_CLASS:
                break
            if not _is_structure(s, structure_ids):
                _set_entry(voxels, v, j, s, keep * c, ocls, oconf)


@jit
def decay_rows(rows, keep, min_confidence, voxels, ocls, oconf, max_classes):
    """Multiply the confidences and the hits (rounded down) of these voxels by `keep` (1 - decay);
    each whose hits reach 0, or whose label confidence (computed before rounding to float32) falls
    below `min_confidence`, is returned to be removed. Their last seq stays the last that hit them
    (the map logs what free space changed)."""
    removed = np.empty(rows.shape[0], dtype=np.int32)
    count = 0
    for t in range(rows.shape[0]):
        v = rows[t]
        voxels[v].hits = np.uint32(np.floor(keep * np.float64(voxels[v].hits)))
        best = 0.0
        labelled = False
        for j in range(max_classes):
            s, c = _entry(voxels, v, j, ocls, oconf)
            if s == EMPTY_CLASS:
                break
            labelled = True
            c = keep * c
            if c > best:
                best = c
            _set_entry(voxels, v, j, s, c, ocls, oconf)
        if voxels[v].hits == 0 or (labelled and best < min_confidence):
            removed[count] = v
            count += 1
    return removed[:count].copy()


@inline
def _home(key, size):
    hash32 = (np.uint64(key) * _HASH_MULTIPLIER) >> np.uint64(32)
    return np.int64((hash32 * np.uint64(size)) >> np.uint64(32))


@jit
def _delete_slot(table, pool_keys, s):
    """Empty slot s of a linear-probing table, shifting back the entries after it that would no
    longer be found (so no tombstones)."""
    size = table.shape[0]
    j = s
    while True:
        j += 1
        if j == size:
            j = 0
        row = table[j]
        if row == EMPTY:
            break
        home = _home(pool_keys[row], size)
        # the entry at j stays if its home lies cyclically in (s, j]
        if (s < j and s < home <= j) or (s > j and (home > s or home <= j)):
            continue
        table[s] = row
        s = j
    table[s] = EMPTY


@jit
def remove_voxels(rows, voxels, vkeys, vtable, block_keys, block_bits, btable, ocls, oconf, owner, recent_keys,
                  recent_rows, state, row_label, class_counts):
    """Remove voxels (pool rows, each once) keeping every pool dense: the last voxel moves into a
    removed one's row (and the last overflow row, the last block likewise; its label with it); a
    block left with no voxel is removed. Returns the packed keys of the removed voxels."""
    order = np.sort(rows)[::-1]  # from the last row down: the voxel moved in is never one still to go
    recent_shift = _recent_shift(recent_keys.shape[0])
    removed_keys = np.empty(order.shape[0], dtype=np.int64)
    for t in range(order.shape[0]):
        r = np.int64(order[t])
        key = voxels[r].key
        removed_keys[t] = key
        if row_label[r] != UNLABELED:
            class_counts[np.int64(row_label[r])] -= 1
        _, slot = _find(vtable, vkeys, key)
        _delete_slot(vtable, vkeys, slot)
        c = np.int64((np.uint64(key) * _HASH_MULTIPLIER) >> recent_shift)
        if recent_keys[c] == key:
            recent_keys[c] = -1
        o = voxels[r].overflow
        if o >= 0:
            last_o = state[S_OVERFLOW] - 1
            if o != last_o:
                ocls[o, :] = ocls[last_o, :]
                oconf[o, :] = oconf[last_o, :]
                u = owner[last_o]
                voxels[u].overflow = o
                owner[o] = u
            state[S_OVERFLOW] -= 1
        bkey = _block_key(key)
        b, bslot = _find(btable, block_keys, bkey)
        bit = _bit_in_block(key)
        block_bits[b, bit >> 6] &= ~(np.uint64(1) << np.uint64(bit & 63))
        empty = True
        for w in range(8):
            if block_bits[b, w] != 0:
                empty = False
        if empty:
            _delete_slot(btable, block_keys, bslot)
            last_b = state[S_BLOCKS] - 1
            if b != last_b:
                moved = block_keys[last_b]
                _, moved_slot = _find(btable, block_keys, moved)
                block_keys[b] = moved
                block_bits[b, :] = block_bits[last_b, :]
                btable[moved_slot] = b
            state[S_BLOCKS] -= 1
        last = state[S_VOXELS] - 1
        if r != last:
            moved_key = voxels[last].key
            _, moved_slot = _find(vtable, vkeys, moved_key)
            voxels[r].key = moved_key
            voxels[r].hits = voxels[last].hits
            voxels[r].last_seq = voxels[last].last_seq
            voxels[r].conf0 = voxels[last].conf0
            voxels[r].conf1 = voxels[last].conf1
            voxels[r].cls0 = voxels[last].cls0
            voxels[r].cls1 = voxels[last].cls1
            voxels[r].overflow = voxels[last].overflow
            vtable[moved_slot] = r
            row_label[r] = row_label[last]
            if voxels[r].overflow >= 0:
                owner[voxels[r].overflow] = r
            c = np.int64((np.uint64(moved_key) * _HASH_MULTIPLIER) >> recent_shift)
            if recent_keys[c] == moved_key:
                recent_rows[c] = r
        row_label[last] = UNLABELED  # rows beyond the pool's voxels are unlabelled
        state[S_VOXELS] -= 1
    return removed_keys


@jit
def find_voxels(table, vkeys, keys):
    """Pool rows of packed keys, -1 where absent."""
    rows = np.empty(keys.shape[0], dtype=np.int64)
    for t in range(keys.shape[0]):
        rows[t], _ = _find(table, vkeys, keys[t])
    return rows


# ---------------------------------------------------------------- the store's compact log rows
# (`tcsm.server.store.log_format`): one pass each, where numpy took a dozen (about 3 ms a 2 cm
# frame to encode and as much to decode, in the senders' threads that share the cores).
@jit
def encode_voxel_deltas(voxel_index, delta_limit, delta_out, jump_rows_out):
    """Each row's voxel index minus the previous row's into delta_out (int8 (N, 3)); the rows
    where some axis differs by more than delta_limit, and row 0, are jump rows (delta 0), their
    positions written to jump_rows_out; returns how many there are."""
    jumps = 0
    for r in range(voxel_index.shape[0]):
        jump = r == 0
        if not jump:
            for a in range(3):
                d = np.int64(voxel_index[r, a]) - np.int64(voxel_index[r - 1, a])
                if d > delta_limit or d < -delta_limit:
                    jump = True
        if jump:
            for a in range(3):
                delta_out[r, a] = 0
            jump_rows_out[jumps] = r
            jumps += 1
        else:
            for a in range(3):
                delta_out[r, a] = voxel_index[r, a] - voxel_index[r - 1, a]
    return jumps


@jit
def decode_voxel_deltas(delta, jump_rows, jump_voxels, min_coord, max_coord, out):
    """The inverse of encode_voxel_deltas into out (int32 (N, 3)). Returns -1 if all is well, else
    the first row that is wrong: a jump row out of order or past the rows, row 0 not a jump row,
    or a voxel outside [min_coord, max_coord] (the payload is damaged)."""
    rows = delta.shape[0]
    jumps = jump_rows.shape[0]
    if rows == 0:
        return -1 if jumps == 0 else 0
    if jumps == 0 or jump_rows[0] != 0:
        return 0
    j = 0
    voxel = np.zeros(3, np.int64)
    for r in range(rows):
        if j < jumps and jump_rows[j] == r:
            for a in range(3):
                voxel[a] = jump_voxels[j, a]
            j += 1
        else:
            for a in range(3):
                voxel[a] += delta[r, a]
        for a in range(3):
            if voxel[a] < min_coord or voxel[a] > max_coord:
                return r
            out[r, a] = voxel[a]
    return -1 if j == jumps else rows


@jit
def class_positions(class_id, classes_out, position_out):
    """The distinct class ids (uint16) in the order they first appear into classes_out and each
    row's position among them into position_out; returns how many there are."""
    position_of = np.full(65536, -1, np.int32)
    distinct = 0
    for r in range(class_id.shape[0]):
        c = class_id[r]
        if position_of[c] < 0:
            position_of[c] = distinct
            classes_out[distinct] = c
            distinct += 1
        position_out[r] = position_of[c]
    return distinct


# ---------------------------------------------------------------------- block payloads (tcsm.server.serializer)
@inline
def _u16(buffer, at):
    return np.int64(buffer[at]) | (np.int64(buffer[at + 1]) << 8)


@inline
def _u32(buffer, at):
    return (np.int64(buffer[at]) | (np.int64(buffer[at + 1]) << 8) | (np.int64(buffer[at + 2]) << 16)
            | (np.int64(buffer[at + 3]) << 24))


@jit
def block_payload_sizes(buffer, starts, max_classes, voxels, entries):
    """Check the decompressed block payloads `buffer[starts[b]:starts[b + 1]]` (the layout of
    `tcsm.server.serializer`) and write each block's voxels and dictionary entries; the first
    block that is truncated, too long or holds a voxel of more than `max_classes` entries, or -1."""
    for b in range(starts.shape[0] - 1):
        at, end = starts[b], starts[b + 1]
        if end - at < 2:
            return b
        n = _u16(buffer, at)
        fixed = 6 + 11 * n  # n, local deltas, entries, hits, base seq, seq deltas
        if end - at < fixed:
            return b
        total = 0
        for i in range(n):
            k = np.int64(buffer[at + 2 + 2 * n + i])
            if k > max_classes:
                return b
            total += k
        if end - at != fixed + 6 * total:  # classes (uint16) and confidences (float32) per entry
            return b
        voxels[b] = n
        entries[b] = total
    return -1


@jit
def decode_block_payloads(buffer, starts, origins, voxels, entries, index, hits, last_seq, classes, confidence_bits):
    """Every block's voxels into the rows after the previous block's (the checks of
    `block_payload_sizes` passed): index, hits, last seq, dictionary entries (confidences as
    their float32 bits), as `serializer.decode_block` reads one block."""
    row = 0
    for b in range(starts.shape[0] - 1):
        at = starts[b]
        n = voxels[b]
        total = entries[b]
        local = np.int64(0)
        at_entries = at + 2 + 2 * n
        at_hits = at_entries + n
        base_seq = _u32(buffer, at_hits + 4 * n)
        at_seqs = at_hits + 4 * n + 4
        at_classes = at_seqs + 4 * n
        at_confidences = at_classes + 2 * total
        e = np.int64(0)
        for i in range(n):
            local = (local + _u16(buffer, at + 2 + 2 * i)) & 0xFFFF
            index[row, 0] = origins[b, 0] + ((local >> 6) & 7)
            index[row, 1] = origins[b, 1] + ((local >> 3) & 7)
            index[row, 2] = origins[b, 2] + (local & 7)
            hits[row] = _u32(buffer, at_hits + 4 * i)
            last_seq[row] = (_u32(buffer, at_seqs + 4 * i) + base_seq) & 0xFFFFFFFF
            for j in range(np.int64(buffer[at_entries + i])):
                classes[row, j] = _u16(buffer, at_classes + 2 * e)
                # byte-transposed: all first bytes of the block's confidences, then all second, ...
                confidence_bits[row, j] = (np.int64(buffer[at_confidences + e])
                                           | (np.int64(buffer[at_confidences + total + e]) << 8)
                                           | (np.int64(buffer[at_confidences + 2 * total + e]) << 16)
                                           | (np.int64(buffer[at_confidences + 3 * total + e]) << 24))
                e += 1
            row += 1

"""numba kernels of the semantic map: the per-pixel TCSM update, voxel-observation rows, queries.

Storage (owned by `tcsm.server.map.SemanticMap` and passed in as tuples of arrays):
- `voxel_pool = (keys, hits, last_seq, label, n_entries, cls, conf, overflow)`: one row per voxel;
  `keys` the packed int64 voxel index; the first `INLINE` dictionary entries inline (`cls`/`conf`
  of shape (capacity, INLINE)), the rest in row `overflow[v]` of `overflow_pool = (ocls, oconf)`,
  which has max_classes - INLINE entries per row. Most voxels hold one or two classes, so this
  keeps the map near 45 bytes per voxel where a dense max_classes dictionary would need 70+.
- `block_keys`: the packed indices of the 8x8x8 blocks that hold voxels (for block counts and the
  store's block payloads). Which blocks changed since a seq is derived from `last_seq`.
- two open-addressing hash tables (int32 rows into the pools, -1 empty, linear probing,
  multiplicative hashing with range reduction, so a table can have any size) from packed voxel
  and block keys to pool rows.
- `state` int64: [voxels, blocks, overflow rows, touched voxels, valid pixels, out-of-range].

A frame is applied in three passes: `frame_keys` (back-projection and voxel keys, branch-free so
it vectorises, and term by term the arithmetic of `tcsm.schemas.camera.backproject`),
`resolve_rows` (each pixel's voxel row; a one-entry cache skips the hash for runs of pixels in
one voxel), then `integrate_pixels` (Eq. 2 in pixel order). Rare paths (creating a voxel, a class
outside the inline entries, eviction) are out-of-line functions: inlined into the pixel loops
they made them 10-30x slower.

A kernel that would exceed a capacity returns (status, position) before changing anything for
that pixel or row; the caller grows the pools and calls again from that position, so the update
order is the pixel order whatever the growth.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.voxels import BLOCK_SHIFT, KEY_BITS, KEY_OFFSET, MAX_VOXEL_COORD, MIN_VOXEL_COORD

INLINE = 2
EMPTY = -1
RULE_WEIGHTED = 0
RULE_REPLACE = 1

STATUS_DONE = 0
STATUS_GROW_VOXELS = 1
STATUS_GROW_BLOCKS = 2
STATUS_GROW_OVERFLOW = 3

S_VOXELS, S_BLOCKS, S_OVERFLOW, S_TOUCHED, S_VALID, S_OUT_OF_RANGE = range(6)
STATE_SIZE = 6

_HASH_MULTIPLIER = np.uint64(0x9E3779B97F4A7C15)
_KEY_MASK = (1 << KEY_BITS) - 1

jit = nb.njit(nogil=True, cache=True, error_model="numpy")
inline = nb.njit(nogil=True, cache=True, error_model="numpy", inline="always")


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
def rebuild_table(table, pool_keys, count):
    """Fill a hash table with the first `count` rows of a pool."""
    table[:] = EMPTY
    for row in range(count):
        _, s = _find(table, pool_keys, pool_keys[row])
        table[s] = row


@inline
def _block_key(key):
    i = (key >> (2 * KEY_BITS)) - KEY_OFFSET
    j = ((key >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET
    k = (key & _KEY_MASK) - KEY_OFFSET
    return pack_key(i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT)


@jit
def _create_voxel(key, slot, vkeys, hits, last_seq, label, n_entries, overflow, vtable, block_keys, btable,
                  state, v_limit, b_limit):
    """Add voxel `key` (absent, its hash slot given); its row, or -status when a pool must grow."""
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
        btable[bslot] = b
    v = state[S_VOXELS]
    state[S_VOXELS] += 1
    vkeys[v] = key
    hits[v] = 0
    last_seq[v] = 0
    label[v] = UNLABELED
    n_entries[v] = 0
    overflow[v] = EMPTY
    vtable[slot] = v
    return v


@inline
def _find_entry(v, s, n_entries, cls, overflow, ocls):
    """Position of class s in voxel v's dictionary, or -1."""
    n = np.int64(n_entries[v])
    if n > 0 and cls[v, 0] == s:
        return 0
    if n > 1 and cls[v, 1] == s:
        return 1
    if n > INLINE:
        o = overflow[v]
        for j in range(n - INLINE):
            if ocls[o, j] == s:
                return INLINE + j
    return -1


@inline
def _insert_class(v, s, c, max_classes, n_entries, cls, conf, overflow, ocls, oconf, state):
    """Add class s with confidence c to voxel v, evicting the weakest entry when full."""
    n = np.int64(n_entries[v])
    if n < max_classes:
        if n < INLINE:
            cls[v, n] = s
            conf[v, n] = c
        else:
            if overflow[v] == EMPTY:
                overflow[v] = state[S_OVERFLOW]
                state[S_OVERFLOW] += 1
            ocls[overflow[v], n - INLINE] = s
            oconf[overflow[v], n - INLINE] = c
        n_entries[v] = n + 1
        return
    # Full: evict the lowest confidence, ties to the larger class id.
    j_min = np.int64(0)
    s_min = np.int64(cls[v, 0])
    c_min = np.float64(conf[v, 0])
    for j in range(1, n):
        if j < INLINE:
            sj, cj = np.int64(cls[v, j]), np.float64(conf[v, j])
        else:
            sj, cj = np.int64(ocls[overflow[v], j - INLINE]), np.float64(oconf[overflow[v], j - INLINE])
        if cj < c_min or (cj == c_min and sj > s_min):
            j_min, s_min, c_min = j, sj, cj
    if j_min < INLINE:
        cls[v, j_min] = s
        conf[v, j_min] = c
    else:
        ocls[overflow[v], j_min - INLINE] = s
        oconf[overflow[v], j_min - INLINE] = c


@jit
def _blend_rare(v, s, old_weight, blend_value, insert_value, max_classes, n_entries, cls, conf, overflow,
                ocls, oconf, state, o_limit):
    """c_s <- old_weight * c_s + blend_value when voxel v holds class s, else add s at insert_value.

    Out of line: the general case (overflow entries, insertion, eviction) of the pixel loop.
    Returns False, changing nothing, when an overflow row is needed and the pool is full.
    """
    e = _find_entry(v, s, n_entries, cls, overflow, ocls)
    if e >= INLINE:
        o = overflow[v]
        oconf[o, e - INLINE] = old_weight * np.float64(oconf[o, e - INLINE]) + blend_value
        return True
    if e >= 0:
        conf[v, e] = old_weight * np.float64(conf[v, e]) + blend_value
        return True
    return _insert_rare(v, s, insert_value, max_classes, n_entries, cls, conf, overflow, ocls, oconf, state,
                        o_limit)


@jit
def _insert_rare(v, s, c, max_classes, n_entries, cls, conf, overflow, ocls, oconf, state, o_limit):
    """Insert class s at confidence c; False (nothing changed) when the overflow pool is full."""
    if (n_entries[v] == INLINE and max_classes > INLINE and overflow[v] == EMPTY
            and state[S_OVERFLOW] >= o_limit):
        return False
    _insert_class(v, s, c, max_classes, n_entries, cls, conf, overflow, ocls, oconf, state)
    return True


@jit
def frame_keys(depth, depth_scale, x_over_z, y_over_z, T_W_S, min_depth_m, max_depth_m, voxel_size_m,
               keys):
    """Packed voxel key of every pixel into `keys` (row-major); -1 invalid, -2 out of range."""
    height, width = depth.shape
    r00, r01, r02, t0 = T_W_S[0, 0], T_W_S[0, 1], T_W_S[0, 2], T_W_S[0, 3]
    r10, r11, r12, t1 = T_W_S[1, 0], T_W_S[1, 1], T_W_S[1, 2], T_W_S[1, 3]
    r20, r21, r22, t2 = T_W_S[2, 0], T_W_S[2, 1], T_W_S[2, 2], T_W_S[2, 3]
    for row in range(height):
        y_factor = y_over_z[row]
        base = row * width
        for col in range(width):
            d = np.float64(depth[row, col]) * depth_scale
            valid = d > 0.0 and d >= min_depth_m and d <= max_depth_m
            d = d if valid else 0.0
            x = x_over_z[col] * d
            y = y_factor * d
            z = d
            fi = np.floor((r00 * x + r01 * y + r02 * z + t0) / voxel_size_m)
            fj = np.floor((r10 * x + r11 * y + r12 * z + t1) / voxel_size_m)
            fk = np.floor((r20 * x + r21 * y + r22 * z + t2) / voxel_size_m)
            in_range = (fi >= MIN_VOXEL_COORD and fi <= MAX_VOXEL_COORD and fj >= MIN_VOXEL_COORD
                        and fj <= MAX_VOXEL_COORD and fk >= MIN_VOXEL_COORD and fk <= MAX_VOXEL_COORD)
            fi = fi if in_range else 0.0
            fj = fj if in_range else 0.0
            fk = fk if in_range else 0.0
            key = pack_key(np.int64(fi), np.int64(fj), np.int64(fk))
            keys[base + col] = key if (valid and in_range) else (np.int64(-1) if not valid else np.int64(-2))


@jit
def resolve_rows(keys, seq, start, voxel_pool, block_keys, vtable, btable, state, touched, rows, v_limit,
                 b_limit):
    """Pool row of every pixel's voxel into `rows` (-1 for invalid pixels) from pixel `start`,
    creating new voxels and recording each voxel's first touch under `seq`; (status, pixel)."""
    vkeys, hits, last_seq, label, n_entries, cls, conf, overflow = voxel_pool
    n_touched = state[S_TOUCHED]
    n_valid = state[S_VALID]
    n_out_of_range = state[S_OUT_OF_RANGE]
    status = STATUS_DONE
    end = keys.shape[0]
    cache_key = np.int64(-1)
    v = np.int64(-1)
    run_hits = 0  # pixels of the current run in voxel v, added to hits[v] when the run ends
    for p in range(start, keys.shape[0]):
        key = keys[p]
        if key < 0:
            rows[p] = -1
            if key == -2:
                n_out_of_range += 1
            continue
        if key != cache_key:
            if run_hits:
                hits[v] += run_hits
                run_hits = 0
            v, slot = _find(vtable, vkeys, key)
            if v == EMPTY:
                v = _create_voxel(key, slot, vkeys, hits, last_seq, label, n_entries, overflow, vtable,
                                  block_keys, btable, state, v_limit, b_limit)
                if v < 0:
                    status, end = -v, p
                    break
            if last_seq[v] != seq:
                last_seq[v] = seq
                touched[n_touched] = v
                n_touched += 1
            cache_key = key
        rows[p] = v
        run_hits += 1
        n_valid += 1
    if run_hits:
        hits[v] += run_hits
    state[S_TOUCHED] = n_touched
    state[S_VALID] = n_valid
    state[S_OUT_OF_RANGE] = n_out_of_range
    return status, end


@jit
def integrate_pixels(rows, labels, confidences, confidence_scale, rule, gamma, max_classes, start,
                     voxel_pool, overflow_pool, state, o_limit):
    """Apply a frame's pixels in pixel order to their voxels (Eq. 1-2) from pixel `start`;
    (status, pixel). `rows` come from `resolve_rows`, which also counted the hits.

    A run of pixels of one class in one voxel (the common case: neighbouring pixels) blends in a
    register and is written back once, which is the per-pixel rule with one rounding to float32
    instead of one per pixel.
    """
    _, _, _, _, n_entries, cls, conf, overflow = voxel_pool
    ocls, oconf = overflow_pool
    flat_labels = labels.reshape(-1)
    flat_confidences = confidences.reshape(-1)
    keep = 1.0 - gamma
    run_v = np.int64(-1)  # voxel, inline entry and running confidence of the current run
    run_j = np.int64(0)
    run_s = np.int64(-1)
    run_c = 0.0
    for p in range(start, rows.shape[0]):
        v = np.int64(rows[p])
        if v < 0:
            continue
        s = np.int64(flat_labels[p])
        if s == UNLABELED:
            continue
        c = np.float64(flat_confidences[p]) * confidence_scale
        if v == run_v and s == run_s:
            run_c = keep * run_c + gamma * c
            continue
        if run_v >= 0:
            conf[run_v, run_j] = run_c
            run_v = -1
        if rule == RULE_REPLACE:
            cls[v, 0] = s
            conf[v, 0] = c
            n_entries[v] = 1
        elif n_entries[v] > 0 and cls[v, 0] == s:
            run_v, run_j, run_s, run_c = v, 0, s, keep * np.float64(conf[v, 0]) + gamma * c
        elif n_entries[v] > 1 and cls[v, 1] == s:
            run_v, run_j, run_s, run_c = v, 1, s, keep * np.float64(conf[v, 1]) + gamma * c
        elif not _blend_rare(v, s, keep, gamma * c, c, max_classes, n_entries, cls, conf, overflow, ocls,
                             oconf, state, o_limit):
            return STATUS_GROW_OVERFLOW, p
    if run_v >= 0:
        conf[run_v, run_j] = run_c
    return STATUS_DONE, rows.shape[0]


@jit
def integrate_rows(index, class_id, n, first_confidence, rest_weighted, seq, rule, gamma, max_classes,
                   start, voxel_pool, overflow_pool, block_keys, vtable, btable, state, touched, v_limit,
                   b_limit, o_limit):
    """Apply voxel-observation rows in order from row `start` (closed form of Eq. 2); (status, row)."""
    vkeys, hits, last_seq, label, n_entries, cls, conf, overflow = voxel_pool
    ocls, oconf = overflow_pool
    keep = 1.0 - gamma
    for r in range(start, index.shape[0]):
        key = pack_key(index[r, 0], index[r, 1], index[r, 2])
        s = np.int64(class_id[r])
        v, slot = _find(vtable, vkeys, key)
        if v == EMPTY:
            v = _create_voxel(key, slot, vkeys, hits, last_seq, label, n_entries, overflow, vtable, block_keys,
                              btable, state, v_limit, b_limit)
            if v < 0:
                return -v, r
        count = np.int64(n[r])
        if s != UNLABELED:
            if rule == RULE_REPLACE:
                cls[v, 0] = s
                conf[v, 0] = first_confidence[r]
                n_entries[v] = 1
            else:
                # existing class: c = (1-g)^n c_0 + g (1-g)^(n-1) c_1 + rest; new: (1-g)^(n-1) c_1 + rest
                first = keep ** (count - 1) * first_confidence[r]
                if not _blend_rare(v, s, keep**count, gamma * first + rest_weighted[r], first + rest_weighted[r],
                                   max_classes, n_entries, cls, conf, overflow, ocls, oconf, state, o_limit):
                    return STATUS_GROW_OVERFLOW, r
        hits[v] += count
        state[S_VALID] += count
        if last_seq[v] != seq:
            last_seq[v] = seq
            touched[state[S_TOUCHED]] = v
            state[S_TOUCHED] += 1
    return STATUS_DONE, index.shape[0]


@inline
def _label_of(v, n_entries, cls, conf, overflow, ocls, oconf):
    """argmax_s c_s of voxel v, ties to the smaller class id; (UNLABELED, 0) when empty."""
    best_s = np.int64(UNLABELED)
    best_c = -1.0
    for j in range(np.int64(n_entries[v])):
        if j < INLINE:
            sj, cj = np.int64(cls[v, j]), np.float64(conf[v, j])
        else:
            sj, cj = np.int64(ocls[overflow[v], j - INLINE]), np.float64(oconf[overflow[v], j - INLINE])
        if cj > best_c or (cj == best_c and sj < best_s):
            best_s, best_c = sj, cj
    return best_s, max(best_c, 0.0)


@jit
def refresh_labels(touched, count, voxel_pool, overflow_pool):
    """Recompute the cached label of each touched voxel."""
    _, _, _, label, n_entries, cls, conf, overflow = voxel_pool
    ocls, oconf = overflow_pool
    for t in range(count):
        v = touched[t]
        label[v], _ = _label_of(v, n_entries, cls, conf, overflow, ocls, oconf)


@jit
def select_voxels(n_voxels, voxel_pool, overflow_pool, lo_W, hi_W, use_box, label_filter, min_confidence,
                  min_seq, voxel_size_m):
    """Rows of voxels whose centre is in [lo_W, hi_W] (if use_box), whose label is label_filter
    (if >= 0), whose label confidence >= min_confidence and whose last seq >= min_seq."""
    vkeys, _, last_seq, label, n_entries, cls, conf, overflow = voxel_pool
    ocls, oconf = overflow_pool
    selected = np.empty(n_voxels, dtype=np.int32)
    count = 0
    for v in range(n_voxels):
        if label_filter >= 0 and label[v] != label_filter:
            continue
        if last_seq[v] < min_seq:
            continue
        if use_box:
            key = vkeys[v]
            ci = (np.float64((key >> (2 * KEY_BITS)) - KEY_OFFSET) + 0.5) * voxel_size_m
            cj = (np.float64(((key >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET) + 0.5) * voxel_size_m
            ck = (np.float64((key & _KEY_MASK) - KEY_OFFSET) + 0.5) * voxel_size_m
            if ci < lo_W[0] or ci > hi_W[0] or cj < lo_W[1] or cj > hi_W[1] or ck < lo_W[2] or ck > hi_W[2]:
                continue
        if min_confidence > 0.0:
            _, c = _label_of(v, n_entries, cls, conf, overflow, ocls, oconf)
            if c < min_confidence:
                continue
        selected[count] = v
        count += 1
    return selected[:count].copy()


@jit
def gather_voxels(rows, voxel_pool, overflow_pool):
    """Voxel index (N, 3) int32, label, label confidence, hits and last seq of pool rows."""
    vkeys, hits, last_seq, label, n_entries, cls, conf, overflow = voxel_pool
    ocls, oconf = overflow_pool
    count = rows.shape[0]
    index = np.empty((count, 3), dtype=np.int32)
    labels = np.empty(count, dtype=np.uint16)
    confidence = np.empty(count, dtype=np.float32)
    hit_count = np.empty(count, dtype=np.uint32)
    seqs = np.empty(count, dtype=np.uint32)
    for t in range(count):
        v = rows[t]
        key = vkeys[v]
        index[t, 0] = (key >> (2 * KEY_BITS)) - KEY_OFFSET
        index[t, 1] = ((key >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET
        index[t, 2] = (key & _KEY_MASK) - KEY_OFFSET
        labels[t], confidence[t] = _label_of(v, n_entries, cls, conf, overflow, ocls, oconf)
        hit_count[t] = hits[v]
        seqs[t] = last_seq[v]
    return index, labels, confidence, hit_count, seqs


@jit
def changed_block_keys(n_voxels, vkeys, last_seq, min_seq):
    """Packed block keys (with repeats) of the voxels whose last seq >= min_seq."""
    out = np.empty(n_voxels, dtype=np.int64)
    count = 0
    for v in range(n_voxels):
        if last_seq[v] >= min_seq:
            out[count] = _block_key(vkeys[v])
            count += 1
    return out[:count].copy()


@jit
def find_voxel(table, pool_keys, key):
    """Pool row of a packed key, or -1."""
    row, _ = _find(table, pool_keys, key)
    return row

"""numba kernels of the semantic map: the per-pixel TCSM update, voxel-observation rows, queries.

A frame is applied in three passes: `frame_keys` (back-projection and voxel keys, branch-free so it
vectorises), `resolve_rows` (each pixel's voxel row, creating voxels; a one-entry cache skips the
hash for runs of pixels in one voxel), and `integrate_pixels` (Eq. 2 in pixel order). Rare paths
(creating a voxel, a class outside the inline entries, eviction) live in out-of-line functions:
numba's inlining of them made the pixel loops 10-30x slower.

Storage (owned by `tcsm.server.map.SemanticMap`, passed in as tuples of arrays):
- voxel pool `voxel_pool = (keys, hits, last_seq, label, n_entries, cls, conf, overflow)`: one row per
  voxel, `keys` the packed int64 voxel index, the first `INLINE` dictionary entries inline
  (`cls`/`conf` of shape (capacity, INLINE)), the rest in an overflow row `overflow[v]` of
  `overflow_pool = (ocls, oconf)` with max_classes - INLINE entries. Most voxels hold one or two classes, so
  this keeps the map near 50 bytes per voxel where a dense max_classes dictionary would need 70+.
- block pool `block_pool = (keys, dirty, count)`: the 8x8x8 blocks that hold voxels, their dirty flags
  (for the store and the delta stream) and voxel counts.
- two open-addressing hash tables (`int32` slots into the pools, -1 empty, linear probing,
  Fibonacci hashing) from packed voxel and block keys to pool rows.
- `state` int64: [voxels, blocks, overflow rows, touched voxels, valid pixels, out-of-range].

A kernel that would exceed a capacity returns (status, position) before mutating anything for
that pixel or row; the caller grows the pools and calls again from that position, so the
update order is exactly the pixel order whatever the growth.

The arithmetic of back-projection repeats `tcsm.schemas.camera.backproject` term by term.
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
def _slot(key, shift):
    return np.int64((np.uint64(key) * _HASH_MULTIPLIER) >> np.uint64(shift))


@inline
def _find(table, shift, pool_keys, key):
    """(row, slot): the pool row of `key` or -1, and the slot where it is or would go."""
    mask = table.shape[0] - 1
    s = _slot(key, shift)
    while True:
        row = table[s]
        if row == EMPTY or pool_keys[row] == key:
            return row, s
        s = (s + 1) & mask


@jit
def rebuild_table(table, shift, pool_keys, count):
    """Fill an empty hash table with the first `count` rows of a pool."""
    table[:] = EMPTY
    for row in range(count):
        _, s = _find(table, shift, pool_keys, pool_keys[row])
        table[s] = row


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
def _block_key(key):
    i = (key >> (2 * KEY_BITS)) - KEY_OFFSET
    j = ((key >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET
    k = (key & _KEY_MASK) - KEY_OFFSET
    return pack_key(i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT)


@inline
def _voxel_row(key, vkeys, hits, last_seq, label, n_entries, overflow, bkeys, bdirty, bcount,
               vtable, vshift, btable, bshift, state, v_limit, b_limit):
    """Row of voxel `key`, created if new; -status when a pool must grow first."""
    v, vslot = _find(vtable, vshift, vkeys, key)
    if v != EMPTY:
        return v
    bkey = _block_key(key)
    b, bslot = _find(btable, bshift, bkeys, bkey)
    if b == EMPTY and state[S_BLOCKS] >= b_limit:
        return -STATUS_GROW_BLOCKS
    if state[S_VOXELS] >= v_limit:
        return -STATUS_GROW_VOXELS
    if b == EMPTY:
        b = state[S_BLOCKS]
        state[S_BLOCKS] += 1
        bkeys[b] = bkey
        bdirty[b] = 0
        bcount[b] = 0
        btable[bslot] = b
    v = state[S_VOXELS]
    state[S_VOXELS] += 1
    vkeys[v] = key
    hits[v] = 0
    last_seq[v] = 0
    label[v] = UNLABELED
    n_entries[v] = 0
    overflow[v] = EMPTY
    vtable[vslot] = v
    bcount[b] += 1
    return v


@inline
def _needs_overflow_row(v, s, max_classes, n_entries, cls, overflow, ocls):
    if n_entries[v] != INLINE or max_classes <= INLINE or overflow[v] != EMPTY:
        return False
    return _find_entry(v, s, n_entries, cls, overflow, ocls) < 0


@inline
def _first_touch(v, key, seq, last_seq, bkeys, bdirty, btable, bshift, state, touched):
    """Record that voxel v changes under `seq`: touched list, last seq, dirty block."""
    if last_seq[v] == seq:
        return
    last_seq[v] = seq
    touched[state[S_TOUCHED]] = v
    state[S_TOUCHED] += 1
    b, _ = _find(btable, bshift, bkeys, _block_key(key))
    bdirty[b] = 1


@inline
def _update_class(v, s, c, e, keep, gamma, max_classes, n_entries, cls, conf, overflow, ocls, oconf,
                  state):
    """Eq. 2 for one pixel: blend class s (at position e, or -1 when absent) towards c."""
    if e >= INLINE:
        o = overflow[v]
        oconf[o, e - INLINE] = keep * np.float64(oconf[o, e - INLINE]) + gamma * c
    elif e >= 0:
        conf[v, e] = keep * np.float64(conf[v, e]) + gamma * c
    else:
        _insert_class(v, s, c, max_classes, n_entries, cls, conf, overflow, ocls, oconf, state)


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
def frame_keys(depth, depth_scale, x_over_z, y_over_z, T_W_S, min_depth_m, max_depth_m, voxel_size_m,
               keys):
    """Packed voxel key of every pixel into `keys` (row-major); -1 invalid, -2 out of range.

    Branch-free so that LLVM vectorises it; the arithmetic is `backproject`'s, term by term.
    """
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
def _update_rare(v, s, c, keep, gamma, max_classes, n_entries, cls, conf, overflow, ocls, oconf, state,
                 o_limit):
    """Eq. 2 for a pixel whose class is not in the inline entries; True when an overflow row is
    needed first and nothing was changed. Out of line: inlined, it made the pixel loop 30x slower."""
    e = _find_entry(v, s, n_entries, cls, overflow, ocls)
    if e < 0 and state[S_OVERFLOW] >= o_limit and _needs_overflow_row(v, s, max_classes, n_entries, cls,
                                                                      overflow, ocls):
        return True
    _update_class(v, s, c, e, keep, gamma, max_classes, n_entries, cls, conf, overflow, ocls, oconf, state)
    return False


@jit
def _touch_voxel(key, seq, vkeys, hits, last_seq, label, n_entries, overflow, bkeys, bdirty, bcount,
                 vtable, vshift, btable, bshift, state, touched, v_limit, b_limit):
    """Find or create voxel `key` and record its first touch under `seq`; its row or -status.
    Out of line: inlining it into the pixel loop made the loop many times slower."""
    v = _voxel_row(key, vkeys, hits, last_seq, label, n_entries, overflow, bkeys, bdirty, bcount,
                   vtable, vshift, btable, bshift, state, v_limit, b_limit)
    if v >= 0:
        _first_touch(v, key, seq, last_seq, bkeys, bdirty, btable, bshift, state, touched)
    return v


@jit
def resolve_rows(keys, seq, start, voxel_pool, block_pool, vtable, vshift, btable, bshift, state, touched, rows, v_limit,
                 b_limit):
    """Pool row of every pixel's voxel into `rows` (-1 for invalid pixels), creating new voxels and
    recording first touches, from pixel `start`; (status, pixel)."""
    vkeys, hits, last_seq, label, n_entries, cls, conf, overflow = voxel_pool
    bkeys, bdirty, bcount = block_pool
    cache_key = np.int64(-1)
    v = np.int64(-1)
    for p in range(start, keys.shape[0]):
        key = keys[p]
        if key < 0:
            rows[p] = -1
            if key == -2:
                state[S_OUT_OF_RANGE] += 1
            continue
        if key != cache_key:
            v, _ = _find(vtable, vshift, vkeys, key)
            if v == EMPTY or last_seq[v] != seq:
                v = _touch_voxel(key, seq, vkeys, hits, last_seq, label, n_entries, overflow, bkeys, bdirty,
                                 bcount, vtable, vshift, btable, bshift, state, touched, v_limit, b_limit)
                if v < 0:
                    return -v, p
            cache_key = key
        rows[p] = v
        state[S_VALID] += 1
    return STATUS_DONE, keys.shape[0]


@jit
def integrate_pixels(rows, labels, confidences, confidence_scale, rule, gamma, max_classes, start, voxel_pool, overflow_pool,
                     state, o_limit):
    """Apply a frame's pixels, in pixel order, to their voxels (ARCHITECTURE.md Eq. 1-2) from pixel
    `start`; (status, pixel). `rows` come from `resolve_rows`."""
    _, hits, _, _, n_entries, cls, conf, overflow = voxel_pool
    ocls, oconf = overflow_pool
    flat_labels = labels.reshape(-1)
    flat_confidences = confidences.reshape(-1)
    keep = 1.0 - gamma
    for p in range(start, rows.shape[0]):
        v = rows[p]
        if v < 0:
            continue
        s = flat_labels[p]
        if s == UNLABELED:
            hits[v] += 1
            continue
        c = np.float64(flat_confidences[p]) * confidence_scale
        if rule == RULE_REPLACE:
            hits[v] += 1
            cls[v, 0] = s
            conf[v, 0] = c
            n_entries[v] = 1
            continue
        # Hot path inline: the class already sits in one of the inline entries.
        n = n_entries[v]
        if n > 0 and cls[v, 0] == s:
            conf[v, 0] = keep * np.float64(conf[v, 0]) + gamma * c
        elif n > 1 and cls[v, 1] == s:
            conf[v, 1] = keep * np.float64(conf[v, 1]) + gamma * c
        elif _update_rare(v, s, c, keep, gamma, max_classes, n_entries, cls, conf, overflow, ocls, oconf,
                          state, o_limit):
            return STATUS_GROW_OVERFLOW, p
        hits[v] += 1
    return STATUS_DONE, rows.shape[0]


@jit
def integrate_rows(index, class_id, n, first_confidence, rest_weighted, seq, rule, gamma, max_classes,
                   start, voxel_pool, overflow_pool, block_pool, vtable, vshift, btable, bshift, state, touched, v_limit, b_limit,
                   o_limit):
    """Apply voxel-observation rows in order from row `start` (closed form of Eq. 2); (status, row)."""
    vkeys, hits, last_seq, label, n_entries, cls, conf, overflow = voxel_pool
    ocls, oconf = overflow_pool
    bkeys, bdirty, bcount = block_pool
    keep = 1.0 - gamma
    for r in range(start, index.shape[0]):
        key = pack_key(np.int64(index[r, 0]), np.int64(index[r, 1]), np.int64(index[r, 2]))
        s = class_id[r]
        v = _voxel_row(key, vkeys, hits, last_seq, label, n_entries, overflow, bkeys, bdirty, bcount,
                       vtable, vshift, btable, bshift, state, v_limit, b_limit)
        if v < 0:
            return -v, r
        if (s != UNLABELED and rule == RULE_WEIGHTED and state[S_OVERFLOW] >= o_limit
                and _needs_overflow_row(v, s, max_classes, n_entries, cls, overflow, ocls)):
            return STATUS_GROW_OVERFLOW, r
        _first_touch(v, key, seq, last_seq, bkeys, bdirty, btable, bshift, state, touched)
        count = np.int64(n[r])
        hits[v] += count
        state[S_VALID] += count
        if s == UNLABELED:
            continue
        if rule == RULE_REPLACE:
            cls[v, 0] = s
            conf[v, 0] = first_confidence[r]
            n_entries[v] = 1
            continue
        e = _find_entry(v, s, n_entries, cls, overflow, ocls)
        if e >= 0:
            old = np.float64(conf[v, e]) if e < INLINE else np.float64(oconf[overflow[v], e - INLINE])
            c = keep ** count * old + gamma * keep ** (count - 1) * first_confidence[r] + rest_weighted[r]
            if e < INLINE:
                conf[v, e] = c
            else:
                oconf[overflow[v], e - INLINE] = c
        else:
            c = keep ** (count - 1) * first_confidence[r] + rest_weighted[r]
            _insert_class(v, s, c, max_classes, n_entries, cls, conf, overflow, ocls, oconf, state)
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
def select_voxels(n_voxels, voxel_pool, overflow_pool, lo_W, hi_W, use_box, label_filter, min_confidence, voxel_size_m):
    """Rows of voxels whose centre is in [lo_W, hi_W] (if use_box), whose label is label_filter
    (if >= 0, else any labelled or unlabelled voxel) and whose label confidence >= min_confidence."""
    vkeys, _, _, label, n_entries, cls, conf, overflow = voxel_pool
    ocls, oconf = overflow_pool
    selected = np.empty(n_voxels, dtype=np.int32)
    count = 0
    for v in range(n_voxels):
        if label_filter >= 0 and label[v] != label_filter:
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
def find_voxel(table, shift, pool_keys, key):
    """Pool row of a packed key, or -1."""
    row, _ = _find(table, shift, pool_keys, key)
    return row

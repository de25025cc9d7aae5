"""numba kernels of the semantic map: the per-pixel TCSM update, voxel-observation rows, queries.

Storage (owned by `tcsm.server.map.SemanticMap`, passed in as tuples of arrays):
- voxel pool `V = (keys, hits, last_seq, label, n_entries, cls, conf, overflow)`: one row per
  voxel, `keys` the packed int64 voxel index, the first `INLINE` dictionary entries inline
  (`cls`/`conf` of shape (capacity, INLINE)), the rest in an overflow row `overflow[v]` of
  `O = (ocls, ocls)` with max_classes - INLINE entries. Most voxels hold one or two classes, so
  this keeps the map near 50 bytes per voxel where a dense max_classes dictionary would need 70+.
- block pool `B = (keys, dirty, count)`: the 8x8x8 blocks that hold voxels, their dirty flags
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

import math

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

jit = nb.njit(nogil=True, cache=True)
inline = nb.njit(nogil=True, cache=True, inline="always")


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
def _entry(v, j, cls, conf, overflow, ocls, oconf):
    if j < INLINE:
        return cls[v, j], conf[v, j]
    o = overflow[v]
    return ocls[o, j - INLINE], oconf[o, j - INLINE]


@inline
def _set_entry(v, j, s, c, cls, conf, overflow, ocls, oconf):
    if j < INLINE:
        cls[v, j] = s
        conf[v, j] = c
    else:
        o = overflow[v]
        ocls[o, j - INLINE] = s
        oconf[o, j - INLINE] = c


@inline
def _find_entry(v, s, n_entries, cls, conf, overflow, ocls, oconf):
    for j in range(np.int64(n_entries[v])):
        sj, _ = _entry(v, j, cls, conf, overflow, ocls, oconf)
        if sj == s:
            return j
    return -1


@inline
def _voxel_row(key, i, j, k, V, B, vtable, vshift, btable, bshift, state, v_limit, b_limit):
    """Row of voxel `key`, created if new; -status when a pool must grow first."""
    vkeys, hits, last_seq, label, n_entries, cls, conf, overflow = V
    bkeys, bdirty, bcount = B
    v, vslot = _find(vtable, vshift, vkeys, key)
    if v != EMPTY:
        return v
    bkey = pack_key(i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT)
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
def _needs_overflow_row(v, s, max_classes, V, O):
    _, _, _, _, n_entries, cls, conf, overflow = V
    ocls, oconf = O
    if n_entries[v] != INLINE or max_classes <= INLINE or overflow[v] != EMPTY:
        return False
    return _find_entry(v, s, n_entries, cls, conf, overflow, ocls, oconf) < 0


@inline
def _first_touch(v, i, j, k, seq, V, B, btable, bshift, state, touched):
    """Record that voxel v changed under `seq`: touched list, last seq, dirty block."""
    last_seq = V[2]
    if last_seq[v] == seq:
        return
    last_seq[v] = seq
    touched[state[S_TOUCHED]] = v
    state[S_TOUCHED] += 1
    bkeys, bdirty, _ = B
    b, _ = _find(btable, bshift, bkeys, pack_key(i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT))
    bdirty[b] = 1


@inline
def _insert_class(v, s, c, max_classes, V, O, state):
    """Add class s with confidence c to voxel v, evicting the weakest entry when full."""
    _, _, _, _, n_entries, cls, conf, overflow = V
    ocls, oconf = O
    n = np.int64(n_entries[v])
    if n < max_classes:
        if n == INLINE and overflow[v] == EMPTY:
            overflow[v] = state[S_OVERFLOW]
            state[S_OVERFLOW] += 1
        _set_entry(v, n, s, c, cls, conf, overflow, ocls, oconf)
        n_entries[v] = n + 1
        return
    # Evict the lowest confidence, ties to the larger class id.
    j_min = np.int64(0)
    s_min, c_min = _entry(v, 0, cls, conf, overflow, ocls, oconf)
    for j in range(1, n):
        sj, cj = _entry(v, j, cls, conf, overflow, ocls, oconf)
        if cj < c_min or (cj == c_min and sj > s_min):
            j_min, s_min, c_min = j, sj, cj
    _set_entry(v, j_min, s, c, cls, conf, overflow, ocls, oconf)


@jit
def integrate_frame(depth, depth_scale, labels, confidences, confidence_scale, fx, fy, cx, cy, T_W_S,
                    min_depth_m, max_depth_m, voxel_size_m, seq, rule, gamma, max_classes, start,
                    V, O, B, vtable, vshift, btable, bshift, state, touched, v_limit, b_limit, o_limit):
    """Apply a frame pixel by pixel (ARCHITECTURE.md Eq. 1-2) from pixel `start`; (status, pixel)."""
    _, hits, _, _, n_entries, cls, conf, overflow = V
    ocls, oconf = O
    height, width = depth.shape
    r00, r01, r02, t0 = T_W_S[0, 0], T_W_S[0, 1], T_W_S[0, 2], T_W_S[0, 3]
    r10, r11, r12, t1 = T_W_S[1, 0], T_W_S[1, 1], T_W_S[1, 2], T_W_S[1, 3]
    r20, r21, r22, t2 = T_W_S[2, 0], T_W_S[2, 1], T_W_S[2, 2], T_W_S[2, 3]
    keep = 1.0 - gamma
    cache_key = np.int64(-1)
    cache_v = -1
    for p in range(start, height * width):
        row = p // width
        col = p - row * width
        d = np.float64(depth[row, col]) * depth_scale
        if not (d > 0.0 and d >= min_depth_m and d <= max_depth_m):
            continue
        x = (col - cx) / fx * d
        y = (row - cy) / fy * d
        z = d
        fi = math.floor((r00 * x + r01 * y + r02 * z + t0) / voxel_size_m)
        fj = math.floor((r10 * x + r11 * y + r12 * z + t1) / voxel_size_m)
        fk = math.floor((r20 * x + r21 * y + r22 * z + t2) / voxel_size_m)
        if (fi < MIN_VOXEL_COORD or fi > MAX_VOXEL_COORD or fj < MIN_VOXEL_COORD or fj > MAX_VOXEL_COORD
                or fk < MIN_VOXEL_COORD or fk > MAX_VOXEL_COORD):
            state[S_OUT_OF_RANGE] += 1
            continue
        i, j, k = np.int64(fi), np.int64(fj), np.int64(fk)
        key = pack_key(i, j, k)
        s = labels[row, col]
        if key == cache_key:
            v = cache_v
        else:
            v = _voxel_row(key, i, j, k, V, B, vtable, vshift, btable, bshift, state, v_limit, b_limit)
            if v < 0:
                return -v, p
        if (s != UNLABELED and rule == RULE_WEIGHTED and state[S_OVERFLOW] >= o_limit
                and _needs_overflow_row(v, s, max_classes, V, O)):
            return STATUS_GROW_OVERFLOW, p
        if key != cache_key:
            _first_touch(v, i, j, k, seq, V, B, btable, bshift, state, touched)
            cache_key = key
            cache_v = v
        hits[v] += 1
        state[S_VALID] += 1
        if s == UNLABELED:
            continue
        c = np.float64(confidences[row, col]) * confidence_scale
        if rule == RULE_REPLACE:
            cls[v, 0] = s
            conf[v, 0] = c
            n_entries[v] = 1
            continue
        e = _find_entry(v, s, n_entries, cls, conf, overflow, ocls, oconf)
        if e >= 0:
            _, old = _entry(v, e, cls, conf, overflow, ocls, oconf)
            _set_entry(v, e, s, keep * np.float64(old) + gamma * c, cls, conf, overflow, ocls, oconf)
        else:
            _insert_class(v, s, c, max_classes, V, O, state)
    return STATUS_DONE, height * width


@jit
def integrate_rows(index, class_id, n, first_confidence, rest_weighted, seq, rule, gamma, max_classes,
                   start, V, O, B, vtable, vshift, btable, bshift, state, touched, v_limit, b_limit,
                   o_limit):
    """Apply voxel-observation rows in order from row `start` (closed form of Eq. 2); (status, row)."""
    _, hits, _, _, n_entries, cls, conf, overflow = V
    ocls, oconf = O
    keep = 1.0 - gamma
    for r in range(start, index.shape[0]):
        i, j, k = np.int64(index[r, 0]), np.int64(index[r, 1]), np.int64(index[r, 2])
        key = pack_key(i, j, k)
        s = class_id[r]
        v = _voxel_row(key, i, j, k, V, B, vtable, vshift, btable, bshift, state, v_limit, b_limit)
        if v < 0:
            return -v, r
        if (s != UNLABELED and rule == RULE_WEIGHTED and state[S_OVERFLOW] >= o_limit
                and _needs_overflow_row(v, s, max_classes, V, O)):
            return STATUS_GROW_OVERFLOW, r
        _first_touch(v, i, j, k, seq, V, B, btable, bshift, state, touched)
        count = n[r]
        hits[v] += count
        state[S_VALID] += count
        if s == UNLABELED:
            continue
        if rule == RULE_REPLACE:
            cls[v, 0] = s
            conf[v, 0] = first_confidence[r]
            n_entries[v] = 1
            continue
        e = _find_entry(v, s, n_entries, cls, conf, overflow, ocls, oconf)
        if e >= 0:
            _, old = _entry(v, e, cls, conf, overflow, ocls, oconf)
            c = keep ** count * np.float64(old) + gamma * keep ** (count - 1) * first_confidence[r] + rest_weighted[r]
            _set_entry(v, e, s, c, cls, conf, overflow, ocls, oconf)
        else:
            c = keep ** (count - 1) * first_confidence[r] + rest_weighted[r]
            _insert_class(v, s, c, max_classes, V, O, state)
    return STATUS_DONE, index.shape[0]


@inline
def _label_of(v, n_entries, cls, conf, overflow, ocls, oconf):
    """argmax_s c_s of voxel v, ties to the smaller class id; (UNLABELED, 0) when empty."""
    best_s = UNLABELED
    best_c = -1.0
    for j in range(np.int64(n_entries[v])):
        sj, cj = _entry(v, j, cls, conf, overflow, ocls, oconf)
        if cj > best_c or (cj == best_c and sj < best_s):
            best_s, best_c = sj, cj
    return best_s, max(best_c, 0.0)


@jit
def refresh_labels(touched, count, V, O):
    """Recompute the cached label of each touched voxel."""
    _, _, _, label, n_entries, cls, conf, overflow = V
    ocls, oconf = O
    for t in range(count):
        v = touched[t]
        label[v], _ = _label_of(v, n_entries, cls, conf, overflow, ocls, oconf)


@jit
def select_voxels(n_voxels, V, O, lo_W, hi_W, use_box, label_filter, min_confidence, voxel_size_m):
    """Rows of voxels whose centre is in [lo_W, hi_W] (if use_box), whose label is label_filter
    (if >= 0, else any labelled or unlabelled voxel) and whose label confidence >= min_confidence."""
    vkeys, _, _, label, n_entries, cls, conf, overflow = V
    ocls, oconf = O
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
def gather_voxels(rows, V, O):
    """Voxel index (N, 3) int32, label, label confidence, hits and last seq of pool rows."""
    vkeys, hits, last_seq, label, n_entries, cls, conf, overflow = V
    ocls, oconf = O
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

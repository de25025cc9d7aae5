"""Queries of the voxel pool (selections, labels, changed blocks, lookups) and its rows exported
and imported (snapshots, loading a map)."""

from __future__ import annotations

import numpy as np

from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.voxels import KEY_BITS, KEY_OFFSET
from tcsm.server.kernels.pools import (
    EMPTY,
    EMPTY_CLASS,
    INLINE,
    KEY_MASK,
    S_OVERFLOW,
    STATUS_DONE,
    STATUS_GROW_OVERFLOW,
    block_key_of,
    find_or_create,
    find_slot,
    inline,
    jit,
)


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
def select_voxels(
    n_voxels,
    voxels,
    max_classes,
    ocls,
    oconf,
    lo_W,
    hi_W,
    use_box,
    label_filter,
    min_confidence,
    min_seq,
    voxel_size_m,
    candidates,
):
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
            if (
                voxels[v].cls0 != label_filter
                and voxels[v].cls1 != label_filter
                and voxels[v].overflow < 0
            ):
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
            cj = (np.float64(((key >> KEY_BITS) & KEY_MASK) - KEY_OFFSET) + 0.5) * voxel_size_m
            ck = (np.float64((key & KEY_MASK) - KEY_OFFSET) + 0.5) * voxel_size_m
            if (
                ci < lo_W[0]
                or ci > hi_W[0]
                or cj < lo_W[1]
                or cj > hi_W[1]
                or ck < lo_W[2]
                or ck > hi_W[2]
            ):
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
        index[t, 1] = ((key >> KEY_BITS) & KEY_MASK) - KEY_OFFSET
        index[t, 2] = (key & KEY_MASK) - KEY_OFFSET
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
            out[count] = block_key_of(voxels[v].key)
            count += 1
    return out[:count].copy()


@jit
def find_voxel(table, vkeys, key):
    """Pool row of a packed key, or -1."""
    row, _ = find_slot(table, vkeys, key)
    return row


@jit
def find_voxels(table, vkeys, keys):
    """Pool rows of packed keys, -1 where absent."""
    rows = np.empty(keys.shape[0], dtype=np.int64)
    for t in range(keys.shape[0]):
        rows[t], _ = find_slot(table, vkeys, keys[t])
    return rows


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
def import_rows(
    keys,
    hits,
    seqs,
    classes,
    confidences,
    start,
    voxels,
    vkeys,
    ocls,
    oconf,
    owner,
    block_keys,
    block_bits,
    vtable,
    btable,
    state,
    v_limit,
    b_limit,
    o_limit,
):
    """Set voxels (created if absent) to exactly the given state, from row `start`; (status,
    row)."""
    max_classes = classes.shape[1]
    last_bkey = np.int64(-1)  # the block of the last voxel created, and its row
    last_b = np.int64(-1)
    for r in range(start, keys.shape[0]):
        v, last_bkey, last_b = find_or_create(
            keys[r],
            voxels,
            vkeys,
            vtable,
            block_keys,
            block_bits,
            btable,
            state,
            v_limit,
            b_limit,
            last_bkey,
            last_b,
        )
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
        out[v] = block_key_of(voxels[v].key)
    return out

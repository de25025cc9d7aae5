"""The TCSM update (docs/ARCHITECTURE.md "The TCSM update", paper Eq. 1-2): a frame's pixels, or
a voxel observation's rows, applied to the pools of `tcsm.server.kernels.pools`.

A frame is applied in two passes: `frame_keys` (back-projection and voxel keys, branch-free so
it vectorises, in float32 with the few pixels near a voxel boundary recomputed in float64, so
every key is that of `tcsm.schemas.camera.backproject`'s float64 arithmetic; chunks of a row
without a valid depth skipped), then
`integrate_pixels` (in pixel order, each pixel's voxel row: the voxel of the left neighbour is
reused, a small cache of recent voxels answers most other lookups, the hash table the others,
creating the absent; then Eq. 2). The hot loops are written out by hand but for the probe and
creation of a voxel (`tcsm.server.kernels.pools.find_or_create`, compiled without reference
counting, which LLVM inlines at no cost): any other helper that takes arrays, inlined or not,
costs the reference counting of its arrays on every call (numba's atomic increments and
decrements, which it does not remove in these loops: 130 ns a voxel created through such a
helper), so only the rare paths (a class outside the inline entries, eviction) call functions.

A kernel that would exceed a capacity returns (status, position) before applying that pixel or
row (at most its voxel was found or created and marked touched, which the call after the growth
finds again); the caller grows the pools and calls again from that position, so the update order
is the pixel order whatever the growth.
"""

from __future__ import annotations

import numpy as np

from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.voxels import KEY_BITS, KEY_OFFSET, MAX_VOXEL_COORD, MIN_VOXEL_COORD
from tcsm.server.kernels.pools import (
    EMPTY,
    EMPTY_CLASS,
    INLINE,
    RULE_REPLACE,
    S_OUT_OF_RANGE,
    S_OVERFLOW,
    S_TOUCHED,
    S_VALID,
    STATUS_DONE,
    STATUS_GROW_OVERFLOW,
    find_or_create,
    get_entry,
    jit,
    pack_key,
    recent_slot,
    recent_slot_shift,
    set_entry,
)


@jit
def _blend_rare(
    voxels,
    v,
    s,
    old_weight,
    blend_value,
    insert_value,
    max_classes,
    ocls,
    oconf,
    owner,
    state,
    o_limit,
):
    """c_s <- old_weight * c_s + blend_value when voxel v holds class s, else add s at insert_value
    (evicting the lowest confidence, ties to the larger class id, when the dictionary is full).

    Out of line: the general case (overflow entries, insertion, eviction) of the pixel loops.
    Returns False, changing nothing, when an overflow row is needed and the pool is full.
    """
    n = np.int64(0)
    for j in range(max_classes):
        sj, cj = get_entry(voxels, v, j, ocls, oconf)
        if sj == EMPTY_CLASS:
            break
        if sj == s:
            set_entry(voxels, v, j, s, old_weight * cj + blend_value, ocls, oconf)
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
        set_entry(voxels, v, n, s, insert_value, ocls, oconf)
        return True
    j_min = np.int64(0)
    s_min, c_min = get_entry(voxels, v, 0, ocls, oconf)
    for j in range(1, n):
        sj, cj = get_entry(voxels, v, j, ocls, oconf)
        if cj < c_min or (cj == c_min and sj > s_min):
            j_min, s_min, c_min = j, sj, cj
    set_entry(voxels, v, j_min, s, insert_value, ocls, oconf)
    return True


# float32 keys: |q32 - q64| <= 9u S for the coordinate q in voxels (u = 2^-24, S the sum of its
# terms' magnitudes: 6u from the rounded inputs and products, 3u from the three additions; q64's own
# error is 2^-29 times smaller); KEY_ERROR_FACTOR takes 16u, and KEY_ERROR_FLOOR covers the rounding
# of the comparisons near q = 0.
KEY_ERROR_FACTOR = 16.0 * 2.0**-24
KEY_ERROR_FLOOR = 1e-6
NEAR_BOUNDARY = -3
KEY_CHUNK = 16  # pixels of a row that `frame_keys` skips at once when none is valid


@jit
def frame_keys(
    depth, depth_scale, x_over_z, y_over_z, T_W_S, valid_raw_lo, valid_raw_hi, voxel_size_m, keys
):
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
    r_max = max(
        abs(r00), abs(r01), abs(r02), abs(r10), abs(r11), abs(r12), abs(r20), abs(r21), abs(r22)
    )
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
        # error bound per unit of d / voxel_size_m on this row:
        # |x| + |y| + |z| <= d (|x/z| + |y/z| + 1)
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
                run_lo[n_runs], run_hi[n_runs] = (
                    run_start if run_start >= 0 else n_chunks * KEY_CHUNK,
                    width,
                )
                n_runs += 1
        else:
            run_lo[0], run_hi[0] = 0, width
            n_runs = 1
        for run in range(n_runs):
            for c in range(run_lo[run], run_hi[run]):
                # unsigned: no checks for negative indices, so the loop vectorises
                col = np.uint64(c)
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
                to_boundary = min(
                    f32(0.5) - np.abs(qi - fi - f32(0.5)),
                    min(
                        f32(0.5) - np.abs(qj - fj - f32(0.5)), f32(0.5) - np.abs(qk - fk - f32(0.5))
                    ),
                )
                near = valid & ~(to_boundary > d * error_per_d + error_floor)
                n_near += near
                # Offset in float32 (exact below 2^24), converted through int32: AVX2 has no
                # float -> int64 conversion, and this lets the loop vectorise.
                i = np.int64(np.int32(fi + f32(KEY_OFFSET)))
                j = np.int64(np.int32(fj + f32(KEY_OFFSET)))
                k = np.int64(np.int32(fk + f32(KEY_OFFSET)))
                key = (i << (2 * KEY_BITS)) | (j << KEY_BITS) | k
                keys[base + col] = (
                    np.int64(NEAR_BOUNDARY) if near else (key if valid else np.int64(-1))
                )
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
                    in_range = (
                        (fi >= MIN_VOXEL_COORD)
                        & (fi <= MAX_VOXEL_COORD)
                        & (fj >= MIN_VOXEL_COORD)
                        & (fj <= MAX_VOXEL_COORD)
                        & (fk >= MIN_VOXEL_COORD)
                        & (fk <= MAX_VOXEL_COORD)
                    )
                    keys[base + col] = (
                        pack_key(np.int64(fi), np.int64(fj), np.int64(fk)) if in_range else -2
                    )


@jit
def integrate_pixels(
    keys,
    labels,
    confidences,
    confidence_scale,
    rule,
    gamma,
    max_classes,
    seq,
    start,
    end,
    voxels,
    vkeys,
    ocls,
    oconf,
    owner,
    block_keys,
    block_bits,
    vtable,
    btable,
    recent_keys,
    recent_rows,
    state,
    touched,
    v_limit,
    b_limit,
    o_limit,
):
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
    recent_shift = recent_slot_shift(recent_keys.shape[0])
    keep = 1.0 - gamma
    n_touched = state[S_TOUCHED]
    n_valid = state[S_VALID]
    n_out_of_range = state[S_OUT_OF_RANGE]
    status = STATUS_DONE
    stop = end
    cache_key = np.int64(-1)
    v = np.int64(-1)
    run_hits = 0  # pixels of the current run in voxel v, added to its hits when the run ends
    # voxel, inline entry, class and running confidence of the current class run
    run_v = np.int64(-1)
    run_j = np.int64(0)
    run_s = np.int64(-1)
    run_c = 0.0
    last_bkey = np.int64(-1)  # the block of the last voxel created, and its row
    last_b = np.int64(-1)
    for pixel in range(start, end):
        # Unsigned, so indexing needs no check for negative indices (a sixth of the pass).
        p = np.uint64(pixel)
        key = keys[p]
        # An invalid pixel's row is never read: only a valid pixel's row is looked up, below.
        if key < 0:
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
            c_slot = recent_slot(key, recent_shift)
            if recent_keys[c_slot] == key:
                v = np.int64(recent_rows[c_slot])
            else:
                v, last_bkey, last_b = find_or_create(
                    key,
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
                    status, stop = -v, pixel
                    break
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
                    run_v, run_j, run_s, run_c = (
                        v,
                        0,
                        s,
                        keep * np.float64(voxels[v].conf0) + gamma * c,
                    )
                elif voxels[v].cls1 == s:
                    run_v, run_j, run_s, run_c = (
                        v,
                        1,
                        s,
                        keep * np.float64(voxels[v].conf1) + gamma * c,
                    )
                elif voxels[v].cls0 == EMPTY_CLASS:
                    # a new entry in a free inline slot: D_v[s] <- c
                    voxels[v].cls0 = s
                    run_v, run_j, run_s, run_c = v, 0, s, c
                elif voxels[v].cls1 == EMPTY_CLASS and max_classes >= 2:
                    voxels[v].cls1 = s
                    run_v, run_j, run_s, run_c = v, 1, s, c
                elif not _blend_rare(
                    voxels,
                    v,
                    s,
                    keep,
                    gamma * c,
                    c,
                    max_classes,
                    ocls,
                    oconf,
                    owner,
                    state,
                    o_limit,
                ):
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
def integrate_rows(
    index,
    class_id,
    n,
    first_confidence,
    rest_weighted,
    seq,
    rule,
    gamma,
    max_classes,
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
    recent_keys,
    recent_rows,
    state,
    touched,
    v_limit,
    b_limit,
    o_limit,
):
    """Apply voxel-observation rows in order from row `start` (closed form of Eq. 2); (status,
    row)."""
    recent_shift = recent_slot_shift(recent_keys.shape[0])
    keep = 1.0 - gamma
    last_bkey = np.int64(-1)  # the block of the last voxel created, and its row
    last_b = np.int64(-1)
    for r in range(start, index.shape[0]):
        key = pack_key(index[r, 0], index[r, 1], index[r, 2])
        s = np.int64(class_id[r])
        # The recent-voxel cache and the inline entries written out, as in `integrate_pixels`.
        c_slot = recent_slot(key, recent_shift)
        if recent_keys[c_slot] == key:
            v = np.int64(recent_rows[c_slot])
        else:
            v, last_bkey, last_b = find_or_create(
                key,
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
            recent_keys[c_slot] = key
            recent_rows[c_slot] = v
        count = np.int64(n[r])
        if s != UNLABELED:
            if rule == RULE_REPLACE:
                voxels[v].cls0 = s
                voxels[v].conf0 = first_confidence[r]
                voxels[v].cls1 = EMPTY_CLASS
            else:
                # existing class: c = (1-g)^n c_0 + g (1-g)^(n-1) c_1 + rest;
                # new: (1-g)^(n-1) c_1 + rest
                first = keep ** (count - 1) * first_confidence[r]
                if voxels[v].cls0 == s:
                    voxels[v].conf0 = (
                        keep**count * np.float64(voxels[v].conf0) + gamma * first + rest_weighted[r]
                    )
                elif voxels[v].cls1 == s:
                    voxels[v].conf1 = (
                        keep**count * np.float64(voxels[v].conf1) + gamma * first + rest_weighted[r]
                    )
                elif voxels[v].cls0 == EMPTY_CLASS:
                    voxels[v].cls0 = s
                    voxels[v].conf0 = first + rest_weighted[r]
                elif voxels[v].cls1 == EMPTY_CLASS and max_classes >= 2:
                    voxels[v].cls1 = s
                    voxels[v].conf1 = first + rest_weighted[r]
                elif not _blend_rare(
                    voxels,
                    v,
                    s,
                    keep**count,
                    gamma * first + rest_weighted[r],
                    first + rest_weighted[r],
                    max_classes,
                    ocls,
                    oconf,
                    owner,
                    state,
                    o_limit,
                ):
                    return STATUS_GROW_OVERFLOW, r
        voxels[v].hits += count
        state[S_VALID] += count
        if voxels[v].last_seq != seq:
            voxels[v].last_seq = seq
            touched[state[S_TOUCHED]] = v
            state[S_TOUCHED] += 1
    return STATUS_DONE, index.shape[0]

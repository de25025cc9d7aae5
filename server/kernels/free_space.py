"""Free space (map setting `decay`): the frame's free-space image, the labels without depth edges,
the voxels a frame saw through, their decay, and the removal of voxels from the pools."""

from __future__ import annotations

import numpy as np

from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.voxels import (
    BLOCK_SHIFT,
    BLOCK_SIZE,
    DEPTH_EDGE_RADIUS_PX,
    FREE_SPACE_CELL_PX,
    KEY_BITS,
    KEY_OFFSET,
)
from tcsm.server.kernels.pools import (
    EMPTY,
    EMPTY_CLASS,
    INLINE,
    KEY_MASK,
    S_BLOCKS,
    S_OVERFLOW,
    S_VOXELS,
    bit_in_block,
    block_key_of,
    delete_slot,
    find_slot,
    get_entry,
    jit,
    pack_key,
    recent_slot,
    recent_slot_shift,
    set_entry,
)

_FREE_CELL = FREE_SPACE_CELL_PX  # a compile-time constant: the cell of a column is a shift


@jit
def free_space_image(
    depth,
    labels,
    depth_scale,
    min_depth_m,
    max_depth_m,
    structure_table,
    cell_px,
    out_mm,
    out_structure,
):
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
            out_mm[a, b] = (
                np.uint16(min(np.floor(nearest[b] * 1000.0), 65535.0)) if complete[b] else 0
            )
            if with_structure:
                out_structure[a, b] = np.uint8(1) if structure[b] else np.uint8(0)


_EDGE_SPAN = 2 * DEPTH_EDGE_RADIUS_PX + 1  # a compile-time constant: the window loops unroll
if _EDGE_SPAN != 5:  # edge_free_labels' column pass names its five ring rows
    raise ImportError(
        f"edge_free_labels is written for a 5 x 5 window, not {_EDGE_SPAN} x {_EDGE_SPAN}"
    )


@jit
def edge_free_labels(
    depth,
    labels,
    valid_raw_lo,
    valid_raw_hi,
    low_identity,
    high_identity,
    ratio,
    row_start,
    row_end,
    out,
):
    """`tcsm.schemas.voxels.edge_free_labels`: the labels with UNLABELED at the valid pixels whose
    (2 r + 1)^2 neighbourhood (r = DEPTH_EDGE_RADIUS_PX) of valid raw depths spans more than `ratio`
    times their raw depth (the depth scale cancels). In the image's own dtype (uint16 millimetres:
    16 lanes to a vector), an invalid pixel being the identity of min (`low_identity`: +inf, or the
    dtype's max) and of max (`high_identity`: -inf, or 0); a raw value is valid when valid_raw_lo <=
    raw <= valid_raw_hi (`tcsm.server.reduction.valid_raw_range`). Min and max are separable (and
    exact in any order): each row's min and max over the window's columns go into a ring of 2 r + 1
    rows, and a pixel's window is the min and max over the ring at its column. Computes rows
    [row_start, row_end) into `out`, reading the rows within r of them."""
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
                low_window[col] = min(
                    min(
                        min(low_ring[r0, col], low_ring[r1, col]),
                        min(low_ring[r2, col], low_ring[r3, col]),
                    ),
                    low_ring[r4, col],
                )
                high_window[col] = max(
                    max(
                        max(high_ring[r0, col], high_ring[r1, col]),
                        max(high_ring[r2, col], high_ring[r3, col]),
                    ),
                    high_ring[r4, col],
                )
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
            edge = (
                (raw >= valid_raw_lo)
                & (raw <= valid_raw_hi)
                & (
                    np.float64(high_window[col]) - np.float64(low_window[col])
                    > ratio * np.float64(raw)
                )
            )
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
def seen_through_rows(
    free_mm,
    free_structure,
    structure_ids,
    cell_px,
    width,
    height,
    fx,
    fy,
    cx,
    cy,
    T_W_S,
    voxel_size_m,
    noise_fraction,
    seq,
    block_lo,
    block_hi,
    voxels,
    vkeys,
    vtable,
    block_keys,
    block_bits,
    btable,
    n_blocks,
    ocls,
    oconf,
):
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
    span = (
        (block_hi[0] - block_lo[0] + 1)
        * (block_hi[1] - block_lo[1] + 1)
        * (block_hi[2] - block_lo[2] + 1)
    )
    by_lookup = span <= n_blocks
    visits = span if by_lookup else n_blocks
    for n in range(visits):
        if by_lookup:
            rest = n
            bk = block_lo[2] + rest % (block_hi[2] - block_lo[2] + 1)
            rest //= block_hi[2] - block_lo[2] + 1
            bj = block_lo[1] + rest % (block_hi[1] - block_lo[1] + 1)
            bi = block_lo[0] + rest // (block_hi[1] - block_lo[1] + 1)
            b, _ = find_slot(btable, block_keys, pack_key(bi, bj, bk))
            if b == EMPTY:
                continue
        else:
            b = n
            bkey = block_keys[b]
            bi = (bkey >> (2 * KEY_BITS)) - KEY_OFFSET
            bj = ((bkey >> KEY_BITS) & KEY_MASK) - KEY_OFFSET
            bk = (bkey & KEY_MASK) - KEY_OFFSET
            if (
                bi < block_lo[0]
                or bi > block_hi[0]
                or bj < block_lo[1]
                or bj > block_hi[1]
                or bk < block_lo[2]
                or bk > block_hi[2]
            ):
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
                through = free_m > beyond_m and _footprint_seen_through(
                    free_mm, cell_px, width, height, u_px, v_px, radius_px, beyond_m
                )
                across = (
                    not through
                    and free_structure.shape[0] > 0
                    and free_structure[cell_row, cell_col] != 0
                    and free_m > z + noise_fraction * z
                    and _footprint_structure(
                        free_structure, cell_px, width, height, u_px, v_px, radius_px
                    )
                )
                if not (through or across):
                    continue
                # a few per frame: the helper's cost is nothing
                v, _ = find_slot(vtable, vkeys, pack_key(vi, vj, vk))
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
        s, _ = get_entry(voxels, v, j, ocls, oconf)
        if s == EMPTY_CLASS:
            break
        if _is_structure(s, structure_ids):
            structure = True
        else:
            other = True
    return other, structure


@jit
def structure_hit_rows(
    touched,
    free_structure,
    structure_ids,
    cell_px,
    width,
    height,
    fx,
    fy,
    cx,
    cy,
    T_W_S,
    voxel_size_m,
    voxels,
    ocls,
    oconf,
):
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
        dy = (np.float64(((key >> KEY_BITS) & KEY_MASK) - KEY_OFFSET) + 0.5) * voxel_size_m - t1
        dz = (np.float64((key & KEY_MASK) - KEY_OFFSET) + 0.5) * voxel_size_m - t2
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
        if not _footprint_structure(
            free_structure, cell_px, width, height, u_px, v_px, radius_m * max(fx, fy) / z
        ):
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
            s, c = get_entry(voxels, v, j, ocls, oconf)
            if s == EMPTY_CLASS:
                break
            if not _is_structure(s, structure_ids):
                set_entry(voxels, v, j, s, keep * c, ocls, oconf)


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
            s, c = get_entry(voxels, v, j, ocls, oconf)
            if s == EMPTY_CLASS:
                break
            labelled = True
            c = keep * c
            if c > best:
                best = c
            set_entry(voxels, v, j, s, c, ocls, oconf)
        if voxels[v].hits == 0 or (labelled and best < min_confidence):
            removed[count] = v
            count += 1
    return removed[:count].copy()


@jit
def remove_voxels(
    rows,
    voxels,
    vkeys,
    vtable,
    block_keys,
    block_bits,
    btable,
    ocls,
    oconf,
    owner,
    recent_keys,
    recent_rows,
    state,
    row_label,
    class_counts,
):
    """Remove voxels (pool rows, each once) keeping every pool dense: the last voxel moves into a
    removed one's row (and the last overflow row, the last block likewise; its label with it); a
    block left with no voxel is removed. Returns the packed keys of the removed voxels."""
    # from the last row down: the voxel moved in is never one still to go
    order = np.sort(rows)[::-1]
    recent_shift = recent_slot_shift(recent_keys.shape[0])
    removed_keys = np.empty(order.shape[0], dtype=np.int64)
    for t in range(order.shape[0]):
        r = np.int64(order[t])
        key = voxels[r].key
        removed_keys[t] = key
        if row_label[r] != UNLABELED:
            class_counts[np.int64(row_label[r])] -= 1
        _, slot = find_slot(vtable, vkeys, key)
        delete_slot(vtable, vkeys, slot)
        c = recent_slot(key, recent_shift)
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
        bkey = block_key_of(key)
        b, bslot = find_slot(btable, block_keys, bkey)
        bit = bit_in_block(key)
        block_bits[b, bit >> 6] &= ~(np.uint64(1) << np.uint64(bit & 63))
        empty = True
        for w in range(8):
            if block_bits[b, w] != 0:
                empty = False
        if empty:
            delete_slot(btable, block_keys, bslot)
            last_b = state[S_BLOCKS] - 1
            if b != last_b:
                moved = block_keys[last_b]
                _, moved_slot = find_slot(btable, block_keys, moved)
                block_keys[b] = moved
                block_bits[b, :] = block_bits[last_b, :]
                btable[moved_slot] = b
            state[S_BLOCKS] -= 1
        last = state[S_VOXELS] - 1
        if r != last:
            moved_key = voxels[last].key
            _, moved_slot = find_slot(vtable, vkeys, moved_key)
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
            c = recent_slot(moved_key, recent_shift)
            if recent_keys[c] == moved_key:
                recent_rows[c] = r
        row_label[last] = UNLABELED  # rows beyond the pool's voxels are unlabelled
        state[S_VOXELS] -= 1
    return removed_keys

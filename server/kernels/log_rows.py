"""The store's compact log rows (`tcsm.server.store.log_format`): one pass each, where numpy took
a dozen (about 3 ms a 2 cm frame to encode and as much to decode, in the senders' threads that
share the cores)."""

from __future__ import annotations

import numpy as np

from tcsm.server.kernels.pools import jit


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

"""Block payloads (the layout of `tcsm.server.serializer`): laid out for every block in one pass,
and checked and decoded in one pass."""

from __future__ import annotations

import numpy as np

from tcsm.server.kernels.pools import inline, jit


@inline
def _u16(buffer, at):
    return np.int64(buffer[at]) | (np.int64(buffer[at + 1]) << 8)


@inline
def _u32(buffer, at):
    return (
        np.int64(buffer[at])
        | (np.int64(buffer[at + 1]) << 8)
        | (np.int64(buffer[at + 2]) << 16)
        | (np.int64(buffer[at + 3]) << 24)
    )


@inline
def _put_u16(buffer, at, value):
    buffer[at] = value & 0xFF
    buffer[at + 1] = (value >> 8) & 0xFF


@inline
def _put_u32(buffer, at, value):
    for byte in range(4):
        buffer[at + byte] = (value >> (8 * byte)) & 0xFF


@jit
def encode_block_payloads(
    index, hits, last_seq, classes, confidence_bits, unlabeled, row_starts, byte_starts, buffer
):
    """The uncompressed payload of each block, rows `row_starts[b]:row_starts[b + 1]` of a state
    sorted by block, into `buffer[byte_starts[b]:byte_starts[b + 1]]`, byte for byte as
    `serializer.encode_block` lays out one (its sizes are `6 + 11 n + 6 e`)."""
    for b in range(row_starts.shape[0] - 1):
        start, end = row_starts[b], row_starts[b + 1]
        n = end - start
        local = np.empty(n, dtype=np.int64)
        for r in range(n):
            local[r] = (
                ((np.int64(index[start + r, 0]) & 7) << 6)
                | ((np.int64(index[start + r, 1]) & 7) << 3)
                | (np.int64(index[start + r, 2]) & 7)
            )
        order = np.argsort(local, kind="mergesort")  # stable, as the reference sorts
        base_seq = np.int64(0xFFFFFFFF)
        for r in range(n):
            base_seq = min(base_seq, np.int64(last_seq[start + r]))
        at = byte_starts[b]
        _put_u16(buffer, at, n)
        at_entries = at + 2 + 2 * n
        at_hits = at_entries + n
        at_seqs = at_hits + 4 * n + 4
        at_classes = at_seqs + 4 * n
        _put_u32(buffer, at_hits + 4 * n, base_seq)
        total = (byte_starts[b + 1] - at_classes) // 6
        at_confidences = at_classes + 2 * total
        previous = np.int64(0)
        e = np.int64(0)
        for i in range(n):
            row = start + order[i]
            _put_u16(buffer, at + 2 + 2 * i, local[order[i]] - previous)
            previous = local[order[i]]
            _put_u32(buffer, at_hits + 4 * i, np.int64(hits[row]))
            _put_u32(buffer, at_seqs + 4 * i, np.int64(last_seq[row]) - base_seq)
            used = 0
            for j in range(classes.shape[1]):
                if classes[row, j] == unlabeled:
                    continue
                _put_u16(buffer, at_classes + 2 * e, np.int64(classes[row, j]))
                bits = np.int64(confidence_bits[row, j])
                # byte-transposed: all first bytes of the block's confidences, then all second, ...
                for byte in range(4):
                    buffer[at_confidences + byte * total + e] = (bits >> (8 * byte)) & 0xFF
                e += 1
                used += 1
            buffer[at_entries + i] = used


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
def decode_block_payloads(
    buffer, starts, origins, voxels, entries, index, hits, last_seq, classes, confidence_bits
):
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
                confidence_bits[row, j] = (
                    np.int64(buffer[at_confidences + e])
                    | (np.int64(buffer[at_confidences + total + e]) << 8)
                    | (np.int64(buffer[at_confidences + 2 * total + e]) << 16)
                    | (np.int64(buffer[at_confidences + 3 * total + e]) << 24)
                )
                e += 1
            row += 1

"""Block payloads: the compact, compressed form in which the store keeps a map's voxels.

A map is written as one payload per 8x8x8 block (docs/ARCHITECTURE.md "The store", table `blocks`).
The serializer knows nothing of integration: it turns a `VoxelState` into payloads and back,
exactly (confidences stay float32 bit for bit).

Payload format, version 1: one byte `1`, then zlib (level 6) of, for a block of n voxels sorted
by local index:
- uint16 n;
- uint16[n] local index `(i & 7) << 6 | (j & 7) << 3 | (k & 7)`, as deltas from the previous one;
- uint8[n] dictionary entries in use per voxel;
- uint32[n] hits; uint32[n] last seq, as deltas from the block's smallest (stored first);
- uint16[e] the e classes of all voxels' entries, voxel by voxel;
- float32[e] their confidences, byte-transposed (all first bytes, then all second bytes, ...),
  which lets zlib find the shared exponents.
All little-endian. The block's index travels beside the payload (the `blocks` table's key).
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator

import numpy as np

from tcsm.schemas.frame import UNLABELED
from tcsm.server.kernels import block_payloads
from tcsm.server.map_types import VoxelState

FORMAT_VERSION = 1
BLOCK_SHIFT = 3
_LOCAL_MASK = (1 << BLOCK_SHIFT) - 1


class PayloadError(ValueError):
    """A block payload that cannot be decoded (corrupt, truncated, or of an unknown version)."""


def encode_blocks(state: VoxelState) -> Iterator[tuple[tuple[int, int, int], bytes, int]]:
    """(block index, payload, voxel count) for each block of a state sorted by block
    (`SemanticMap.voxel_state` sorts so), each payload `encode_block`'s. Laid out in one compiled
    pass over all blocks and compressed block by block (zlib lets go of the GIL): a checkpoint
    encodes every block changed since the last, and `encode_block`'s few dozen numpy calls per
    block held the GIL for 34 ms of a 475-block checkpoint, every request waiting (issue 36)."""
    if len(state) == 0:
        return
    blocks = state.index >> BLOCK_SHIFT
    starts = np.flatnonzero(np.r_[True, np.any(blocks[1:] != blocks[:-1], axis=1)])
    row_starts = np.r_[starts, len(state)].astype(np.int64)
    entries = np.add.reduceat((state.classes != UNLABELED).sum(axis=1), starts)
    byte_starts = np.zeros(len(starts) + 1, dtype=np.int64)
    np.cumsum(6 + 11 * np.diff(row_starts) + 6 * entries, out=byte_starts[1:])
    buffer = np.empty(int(byte_starts[-1]), dtype=np.uint8)
    block_payloads.encode_block_payloads(
        state.index,
        state.hits,
        state.last_seq,
        state.classes,
        np.ascontiguousarray(state.confidences, dtype=np.float32).view(np.uint32),
        UNLABELED,
        row_starts,
        byte_starts,
        buffer,
    )
    raw = memoryview(buffer)
    version = bytes([FORMAT_VERSION])
    counts = np.diff(row_starts).tolist()
    ends = byte_starts[1:].tolist()
    for block, start, end, count in zip(
        blocks[starts].tolist(), byte_starts[:-1].tolist(), ends, counts, strict=True
    ):
        yield tuple(block), version + zlib.compress(raw[start:end], 6), count


def encode_block(state: VoxelState, start: int, end: int) -> bytes:
    """The payload of rows [start, end) of `state`, which must all lie in one block: the format's
    reference, which `encode_blocks` matches byte for byte (tests/test_serializer.py)."""
    index = state.index[start:end]
    local = (
        ((index[:, 0] & _LOCAL_MASK) << 6)
        | ((index[:, 1] & _LOCAL_MASK) << 3)
        | (index[:, 2] & _LOCAL_MASK)
    )
    order = np.argsort(local, kind="stable")
    local = local[order].astype(np.uint16)
    classes = state.classes[start:end][order]
    confidences = state.confidences[start:end][order]
    used = classes != UNLABELED
    entries = used.sum(axis=1).astype(np.uint8)
    seqs = state.last_seq[start:end][order].astype(np.uint32)
    base_seq = seqs.min()
    parts = [
        np.uint16(end - start).tobytes(),
        np.diff(local, prepend=np.uint16(0)).astype("<u2").tobytes(),
        entries.tobytes(),
        state.hits[start:end][order].astype("<u4").tobytes(),
        base_seq.astype("<u4").tobytes(),
        (seqs - base_seq).astype("<u4").tobytes(),
        classes[used].astype("<u2").tobytes(),
        confidences[used].astype("<f4").view(np.uint8).reshape(-1, 4).T.tobytes(),
    ]
    return bytes([FORMAT_VERSION]) + zlib.compress(b"".join(parts), 6)


def decode_block(block_index, payload: bytes, max_classes: int) -> VoxelState:
    """The voxels of one block payload, as a VoxelState with `max_classes` entries per voxel."""
    if not payload or payload[0] != FORMAT_VERSION:
        version = payload[0] if payload else None
        raise PayloadError(
            f"block payload has format version {version}; this tcsm reads version {FORMAT_VERSION}"
        )
    try:
        raw = zlib.decompress(payload[1:])
        n = int(np.frombuffer(raw, "<u2", 1, 0)[0])
        offset = 2
        local = np.cumsum(np.frombuffer(raw, "<u2", n, offset), dtype=np.uint16)
        offset += 2 * n
        entries = np.frombuffer(raw, np.uint8, n, offset)
        offset += n
        hits = np.frombuffer(raw, "<u4", n, offset).astype(np.uint32)
        offset += 4 * n
        base_seq = np.frombuffer(raw, "<u4", 1, offset)[0]
        offset += 4
        last_seq = (np.frombuffer(raw, "<u4", n, offset) + base_seq).astype(np.uint32)
        offset += 4 * n
        total = int(entries.sum())
        flat_classes = np.frombuffer(raw, "<u2", total, offset)
        offset += 2 * total
        flat_conf = (
            np.frombuffer(raw, np.uint8, 4 * total, offset)
            .reshape(4, total)
            .T.copy()
            .view("<f4")[:, 0]
        )
        offset += 4 * total
    except (zlib.error, ValueError, IndexError) as error:
        raise PayloadError(
            f"block {tuple(block_index)}: payload is corrupt or truncated ({error})"
        ) from None
    if offset != len(raw):
        raise PayloadError(
            f"block {tuple(block_index)}: payload has {len(raw) - offset} trailing bytes"
        )
    if entries.size and int(entries.max()) > max_classes:
        raise PayloadError(
            f"block {tuple(block_index)}: a voxel holds {int(entries.max())} classes, "
            f"more than the map's max_classes {max_classes}"
        )
    classes = np.full((n, max_classes), UNLABELED, dtype=np.uint16)
    confidences = np.zeros((n, max_classes), dtype=np.float32)
    mask = np.arange(max_classes)[None, :] < entries[:, None]
    classes[mask] = flat_classes
    confidences[mask] = flat_conf
    origin = np.asarray(block_index, dtype=np.int32) << BLOCK_SHIFT
    index = np.stack(
        [(local >> 6) & _LOCAL_MASK, (local >> 3) & _LOCAL_MASK, local & _LOCAL_MASK], axis=1
    )
    return VoxelState(
        index=(index.astype(np.int32) + origin),
        hits=hits,
        last_seq=last_seq,
        classes=classes,
        confidences=confidences,
    )


def decode_blocks(blocks, max_classes: int) -> VoxelState:
    """`concatenate` of the `decode_block` of every (block index, payload) of `blocks`, in one
    compiled pass over all of them: a restart decodes tens of thousands of blocks, and a few dozen
    numpy calls per block were most of its time (1.2M voxels: 2.7 s to load). A payload that
    `decode_block` would refuse is refused with its message."""
    blocks = list(blocks)
    raws = []
    for block_index, payload in blocks:
        if not payload or payload[0] != FORMAT_VERSION:
            decode_block(block_index, payload, max_classes)  # raises the version's PayloadError
        try:
            raws.append(zlib.decompress(memoryview(payload)[1:]))
        except zlib.error:
            # raises the corrupt payload's PayloadError
            decode_block(block_index, payload, max_classes)
            raise
    starts = np.zeros(len(raws) + 1, dtype=np.int64)
    np.cumsum([len(raw) for raw in raws], out=starts[1:])
    buffer = np.frombuffer(b"".join(raws), dtype=np.uint8)
    voxels = np.zeros(len(raws), dtype=np.int64)
    entries = np.zeros(len(raws), dtype=np.int64)
    bad = block_payloads.block_payload_sizes(buffer, starts, max_classes, voxels, entries)
    if bad >= 0:
        decode_block(*blocks[bad], max_classes)  # raises that block's PayloadError
        raise AssertionError(f"block {tuple(blocks[bad][0])} was refused in bulk but decodes alone")
    n = int(voxels.sum())
    origins = np.array([block for block, _ in blocks], dtype=np.int32).reshape(-1, 3) << BLOCK_SHIFT
    index = np.empty((n, 3), dtype=np.int32)
    hits = np.empty(n, dtype=np.uint32)
    last_seq = np.empty(n, dtype=np.uint32)
    classes = np.full((n, max_classes), UNLABELED, dtype=np.uint16)
    confidence_bits = np.zeros((n, max_classes), dtype=np.uint32)
    block_payloads.decode_block_payloads(
        buffer, starts, origins, voxels, entries, index, hits, last_seq, classes, confidence_bits
    )
    return VoxelState(
        index=index,
        hits=hits,
        last_seq=last_seq,
        classes=classes,
        confidences=confidence_bits.view(np.float32),
    )


def concatenate(states: list[VoxelState], max_classes: int) -> VoxelState:
    """One VoxelState of many (for loading many blocks at once)."""
    if not states:
        return VoxelState(
            index=np.zeros((0, 3), np.int32),
            hits=np.zeros(0, np.uint32),
            last_seq=np.zeros(0, np.uint32),
            classes=np.zeros((0, max_classes), np.uint16),
            confidences=np.zeros((0, max_classes), np.float32),
        )
    return VoxelState(
        *(
            np.concatenate([getattr(s, f) for s in states])
            for f in ("index", "hits", "last_seq", "classes", "confidences")
        )
    )

"""Block payloads: a map written block by block and loaded back is the same map, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcsm.schemas import UNLABELED, Frame, Intrinsics
from tcsm.schemas.voxels import pack_keys
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import VoxelState
from tcsm.server.serializer import (
    PayloadError,
    concatenate,
    decode_block,
    decode_blocks,
    encode_block,
    encode_blocks,
)


def random_map(max_classes: int, seed: int = 0, frames: int = 4) -> SemanticMap:
    rng = np.random.default_rng(seed)
    height, width = 30, 40
    # every label kept: each pixel's depth is drawn alone, an edge nearly everywhere
    semantic_map = SemanticMap(
        voxel_size_m=0.1, max_classes=max_classes, depth_edge_ratio=0.0, initial_voxels=64
    )
    for agent_seq in range(frames):
        T = np.eye(4)
        T[:3, 3] = rng.uniform(-3, 3, 3)
        labels = rng.choice(
            np.array([0, 1, 2, 3, 4, 5, 9, 300, UNLABELED], np.uint16), (height, width)
        )
        semantic_map.integrate(
            Frame(
                depth=rng.uniform(0.3, 4.0, (height, width)).astype(np.float32),
                labels=labels,
                confidences=rng.random((height, width), dtype=np.float32),
                intrinsics=Intrinsics.from_hfov(width, height, 79.0),
                T_W_S=T,
                agent_id="a",
                agent_seq=agent_seq,
                stamp_s=0.0,
            )
        )
    return semantic_map


def assert_same_voxels(a: SemanticMap, b: SemanticMap) -> None:
    assert (a.n_voxels, a.n_blocks) == (b.n_voxels, b.n_blocks)
    state = a.voxel_state()
    for index in state.index.tolist():
        x, y = a.voxel_by_index(index), b.voxel_by_index(index)
        assert (x.classes, x.hits, x.last_seq, x.label) == (
            y.classes,
            y.hits,
            y.last_seq,
            y.label,
        ), index
    assert a.counts().per_class == b.counts().per_class


@pytest.mark.parametrize("max_classes", [1, 2, 3, 8])
def test_blocks_round_trip_exactly(max_classes):
    original = random_map(max_classes)
    payloads = list(encode_blocks(original.voxel_state()))
    assert len(payloads) == original.n_blocks
    assert sum(count for _, _, count in payloads) == original.n_voxels
    states = [decode_block(block, payload, max_classes) for block, payload, _ in payloads]
    loaded = SemanticMap(voxel_size_m=0.1, max_classes=max_classes, initial_voxels=16)
    loaded.load_voxel_state(concatenate(states, max_classes))
    assert_same_voxels(original, loaded)
    if max_classes == 8:
        assert (
            max(
                len(original.voxel_by_index(i).classes)
                for i in original.voxel_state().index.tolist()
            )
            > 2
        )


def test_voxel_state_of_some_blocks_holds_exactly_their_voxels():
    semantic_map = random_map(8)
    all_blocks = np.unique(semantic_map.voxel_state().index >> 3, axis=0)
    chosen = all_blocks[::3]
    state = semantic_map.voxel_state(chosen)
    assert {tuple(b) for b in (state.index >> 3).tolist()} == {tuple(b) for b in chosen.tolist()}
    everything = semantic_map.voxel_state()
    in_chosen = np.isin(
        (everything.index >> 3) @ np.array([1 << 40, 1 << 20, 1]),
        chosen @ np.array([1 << 40, 1 << 20, 1]),
    )
    assert len(state) == int(in_chosen.sum())


def test_loading_over_existing_voxels_replaces_their_state():
    original = random_map(4, seed=1)
    other = random_map(4, seed=2)
    other.load_voxel_state(original.voxel_state())
    for index in original.voxel_state().index.tolist():
        assert other.voxel_by_index(index).classes == original.voxel_by_index(index).classes


def test_corrupt_payloads_raise_payload_error():
    payloads = list(encode_blocks(random_map(8).voxel_state()))
    block, payload, _ = next(
        p for p in payloads if (decode_block(p[0], p[1], 8).classes[:, 1] != UNLABELED).any()
    )
    with pytest.raises(PayloadError, match="format version 9"):
        decode_block(block, bytes([9]) + payload[1:], 8)
    with pytest.raises(PayloadError, match="corrupt or truncated"):
        decode_block(block, payload[:-5], 8)
    with pytest.raises(PayloadError, match="corrupt or truncated"):
        decode_block(block, payload[:1] + b"not zlib at all", 8)
    with pytest.raises(PayloadError, match="more than the map's max_classes"):
        decode_block(block, payload, 1)


@pytest.mark.parametrize("max_classes", [1, 2, 3, 8])
def test_blocks_decoded_at_once_equal_one_by_one_bit_for_bit(max_classes):
    # The restart's bulk decoder against the per-block one (the format's reading of record).
    payloads = list(encode_blocks(random_map(max_classes, seed=3, frames=6).voxel_state()))
    one_by_one = concatenate([decode_block(b, p, max_classes) for b, p, _ in payloads], max_classes)
    at_once = decode_blocks(((b, p) for b, p, _ in payloads), max_classes)
    assert len(at_once) == len(one_by_one) > 1000
    for name in ("index", "hits", "last_seq", "classes", "confidences"):
        a, b = getattr(at_once, name), getattr(one_by_one, name)
        assert a.dtype == b.dtype and np.array_equal(a.view(np.uint8), b.view(np.uint8)), name
    empty = decode_blocks([], max_classes)
    assert len(empty) == 0 and empty.classes.shape == (0, max_classes)


def test_corrupt_payloads_among_many_raise_the_payload_error_of_that_block():
    import zlib

    payloads = [(b, p) for b, p, _ in encode_blocks(random_map(8).voxel_state())]
    block, payload = next(
        (b, p) for b, p in payloads if (decode_block(b, p, 8).classes[:, 1] != UNLABELED).any()
    )
    raw = zlib.decompress(payload[1:])
    for damaged, match in (
        (bytes([9]) + payload[1:], "format version 9"),
        (payload[:-5], "corrupt or truncated"),
        (payload[:1] + b"not zlib at all", "corrupt or truncated"),
        (payload[:1] + zlib.compress(raw[:-3]), "corrupt or truncated"),
        (payload[:1] + zlib.compress(raw + b"xx"), "trailing bytes"),
    ):
        with pytest.raises(PayloadError, match=match) as refused:
            decode_blocks(payloads[:3] + [(block, damaged)] + payloads[3:], 8)
        assert str(tuple(block)) in str(refused.value) or "format version" in str(refused.value)
    with pytest.raises(PayloadError, match="more than the map's max_classes"):
        decode_blocks(payloads, 1)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    voxels=st.integers(1, 600),
    max_classes=st.sampled_from([1, 2, 3, 8]),
    spread=st.sampled_from([1, 2, 40]),
)
def test_blocks_laid_out_at_once_equal_the_reference_byte_for_byte(
    seed, voxels, max_classes, spread
):
    # The checkpoint's bulk encoder against `encode_block`, the format's reference: any voxels
    # (negative indices, rows in any order within a block, unlabelled entries between labelled
    # ones, hits and seqs to the top of uint32), sorted by block only.
    rng = np.random.default_rng(seed)
    index = np.unique(rng.integers(-8 * spread, 8 * spread, (voxels, 3)).astype(np.int32), axis=0)
    index = index[rng.permutation(len(index))]
    index = index[np.argsort(pack_keys(index >> 3), kind="stable")]
    n = len(index)
    classes = rng.choice(np.array([0, 7, 300, 1023, UNLABELED], np.uint16), (n, max_classes))
    state = VoxelState(
        index=index,
        hits=rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32),
        last_seq=rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32),
        classes=classes,
        confidences=rng.standard_normal((n, max_classes)).astype(np.float32),
    )
    payloads = list(encode_blocks(state))
    starts = np.r_[0, np.cumsum([count for _, _, count in payloads])]
    assert starts[-1] == n
    for (block, payload, _), start, end in zip(payloads, starts[:-1], starts[1:], strict=True):
        assert tuple(block) == tuple((index[start] >> 3).tolist())
        assert payload == encode_block(state, start, end)

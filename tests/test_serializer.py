"""Block payloads: a map written block by block and loaded back is the same map, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from tcsm.schemas import UNLABELED, Frame, Intrinsics
from tcsm.server.map import SemanticMap
from tcsm.server.serializer import PayloadError, concatenate, decode_block, encode_blocks


def random_map(max_classes: int, seed: int = 0, frames: int = 4) -> SemanticMap:
    rng = np.random.default_rng(seed)
    height, width = 30, 40
    semantic_map = SemanticMap(voxel_size_m=0.1, max_classes=max_classes, initial_voxels=64)
    for agent_seq in range(frames):
        T = np.eye(4)
        T[:3, 3] = rng.uniform(-3, 3, 3)
        labels = rng.choice(np.array([0, 1, 2, 3, 4, 5, 9, 300, UNLABELED], np.uint16), (height, width))
        semantic_map.integrate(Frame(
            depth=rng.uniform(0.3, 4.0, (height, width)).astype(np.float32), labels=labels,
            confidences=rng.random((height, width), dtype=np.float32),
            intrinsics=Intrinsics.from_hfov(width, height, 79.0), T_W_S=T, agent_id="a", agent_seq=agent_seq,
            stamp_s=0.0))
    return semantic_map


def assert_same_voxels(a: SemanticMap, b: SemanticMap) -> None:
    assert (a.n_voxels, a.n_blocks) == (b.n_voxels, b.n_blocks)
    state = a.voxel_state()
    for index in state.index.tolist():
        x, y = a.voxel_by_index(index), b.voxel_by_index(index)
        assert (x.classes, x.hits, x.last_seq, x.label) == (y.classes, y.hits, y.last_seq, y.label), index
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
        assert max(len(original.voxel_by_index(i).classes) for i in original.voxel_state().index.tolist()) > 2


def test_voxel_state_of_some_blocks_holds_exactly_their_voxels():
    semantic_map = random_map(8)
    all_blocks = np.unique(semantic_map.voxel_state().index >> 3, axis=0)
    chosen = all_blocks[::3]
    state = semantic_map.voxel_state(chosen)
    assert {tuple(b) for b in (state.index >> 3).tolist()} == {tuple(b) for b in chosen.tolist()}
    everything = semantic_map.voxel_state()
    in_chosen = np.isin((everything.index >> 3) @ np.array([1 << 40, 1 << 20, 1]), chosen @ np.array([1 << 40, 1 << 20, 1]))
    assert len(state) == int(in_chosen.sum())


def test_loading_over_existing_voxels_replaces_their_state():
    original = random_map(4, seed=1)
    other = random_map(4, seed=2)
    other.load_voxel_state(original.voxel_state())
    for index in original.voxel_state().index.tolist():
        assert other.voxel_by_index(index).classes == original.voxel_by_index(index).classes


def test_corrupt_payloads_raise_payload_error():
    payloads = list(encode_blocks(random_map(8).voxel_state()))
    block, payload, _ = next(p for p in payloads if (decode_block(p[0], p[1], 8).classes[:, 1] != UNLABELED).any())
    with pytest.raises(PayloadError, match="format version 9"):
        decode_block(block, bytes([9]) + payload[1:], 8)
    with pytest.raises(PayloadError, match="corrupt or truncated"):
        decode_block(block, payload[:-5], 8)
    with pytest.raises(PayloadError, match="corrupt or truncated"):
        decode_block(block, payload[:1] + b"not zlib at all", 8)
    with pytest.raises(PayloadError, match="more than the map's max_classes"):
        decode_block(block, payload, 1)

"""The object inventory: connected components of each class in a map.

An object is a set of voxels whose label (argmax class) is the same and whose confidence in it is
at least `min_confidence`, connected through voxels at most `reach_voxels` apart (per axis: the
Chebyshev distance of their indices); `OBJECT_REACH_VOXELS` = 1, 26-connectivity, by measurement
(issue 30: on glee-like tours of four houses a reach of 3, bridging gaps of two voxels, took the
objects per found instance from 1.16 to 1.04 but the instance recall from 0.98 to 0.93 and the
false objects from 12 to 13: it joins neighbouring instances of a class, chairs at a table, as
often as it joins an instance's fragments, and fragments under the size threshold into objects).
`find_objects` computes them from scratch;
`ObjectInventory` keeps the default inventory up to date from the blocks changed since it was
last brought up to date (issue 15: a query or a checkpoint of a 2M-voxel map no longer recomputes
every component), its objects' ids with them (only the objects an update found are matched, by
`carry_over`). The store keeps the inventory in its `objects` table at every checkpoint, which is
where a person asks "where is the TV?".
"""

from __future__ import annotations

import bisect
import gc
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from tcsm.schemas import api
from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.numba_cache import ensure_cache
from tcsm.schemas.voxels import (
    BLOCK_SHIFT,
    BLOCK_SIZE,
    KEY_BITS,
    KEY_OFFSET,
    MAX_VOXEL_COORD,
    MIN_VOXEL_COORD,
    pack_keys,
    unpack_keys,
    voxel_centers,
)
from tcsm.server.kernels.pools import jit, pack_key
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import RemovalsForgotten, VoxelCloud

# Its kernels (`jit`) cache beside this file, which the kernels package's own call does not cover.
ensure_cache(__file__)

DEFAULT_MIN_CONFIDENCE = api.defaults(api.ObjectsQuery)["min_confidence"]  # the objects query's
DEFAULT_MIN_VOXELS = 3
# Voxels of one class at most this far apart (per axis, in voxels) are one object (the module's
# docstring says why 1). At most BLOCK_SIZE: the inventory's region then stays within the changed
# blocks' neighbours.
OBJECT_REACH_VOXELS = 1
_ALL_OFFSETS = np.array(
    [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=np.int32
)
# carry_over: a box covering more grid cells than this is matched against every box instead.
MAX_CELLS_PER_BOX = 64


@contextmanager
def no_cyclic_gc() -> Iterator[None]:
    """Pause the cyclic garbage collector while tens of thousands of objects (none in a cycle) are
    made: otherwise each batch of them starts a collection over every object of the server, which
    cost 9 times the making itself (a 68k-object inventory: 1.1 s instead of 0.12 s)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


@dataclass
class MapObject:
    """One object: a class, where it is, how sure the map is, when and by whom it was seen."""

    label: int
    centroid_W: np.ndarray  # (3,) float64
    bbox_min_W: np.ndarray  # (3,) float64, voxel corners
    bbox_max_W: np.ndarray
    mean_confidence: float
    max_confidence: float
    voxels: int
    first_seen_seq: int
    last_seen_seq: int
    voxel_seqs: np.ndarray = field(repr=False)  # the distinct last seqs of its voxels
    agents: list[str] = field(default_factory=list)
    object_id: int | None = None


@dataclass(frozen=True)
class _Components:
    """Connected components of some voxels: per voxel its component (0..n-1, numbered in order
    of each component's first voxel), per component its statistics."""

    component: np.ndarray  # (N,) per voxel
    label: np.ndarray  # per component
    sizes: np.ndarray
    centroid: np.ndarray  # (n, 3)
    low: np.ndarray  # (n, 3) lowest voxel centre
    high: np.ndarray
    mean_confidence: np.ndarray
    max_confidence: np.ndarray
    first_seq: np.ndarray
    last_seq: np.ndarray
    seq_starts: np.ndarray  # component c's distinct seqs are seqs[seq_starts[c]:seq_starts[c + 1]]
    seqs: np.ndarray
    first_key: np.ndarray  # per component its smallest packed voxel key


def unique_pairs(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The distinct (first, second) pairs (M, 2) int64, sorted by first, then second."""
    order = np.lexsort((second, first))
    a, b = first[order], second[order]
    keep = np.r_[True, (a[1:] != a[:-1]) | (b[1:] != b[:-1])] if len(a) else np.zeros(0, bool)
    return np.stack([a[keep], b[keep]], axis=1).astype(np.int64)


@jit
def _root(parent, p):
    """The root of sorted position p (path halving)."""
    while parent[p] != p:
        parent[p] = parent[parent[p]]
        p = parent[p]
    return p


@jit
def link_components(sorted_keys, order, label, reach_voxels, component_out):
    """Per voxel its component in `component_out`: voxels of one label at most `reach_voxels`
    apart per axis are linked; components are numbered 0.. in the order of their first voxel.
    Returns their number. `sorted_keys` are the voxels' packed keys in ascending order, `order`
    their rows (the argsort), `label` per row.

    A sweep instead of a hash: a voxel's neighbours at offset (di, dj, *) are the run of sorted
    keys from (i + di, j + dj, k - reach) to (i + di, j + dj, k + reach), and that run's start
    only moves forward as the sweep does, so per (di, dj) of the forward half one pointer follows
    it: ((2 reach + 1)^2 + 1) / 2 pointers, each key visited a few times, in cache order. The
    union-find's root is each component's first row."""
    n = sorted_keys.shape[0]
    side = 2 * reach_voxels + 1
    columns = (side * side + 1) // 2  # (0, 0) and the (di, dj) after it
    pointer = np.zeros(columns, np.int64)
    parent = np.arange(n)
    mask = (np.int64(1) << KEY_BITS) - 1
    for p in range(n):
        key = sorted_keys[p]
        i = (key >> (2 * KEY_BITS)) - KEY_OFFSET
        j = ((key >> KEY_BITS) & mask) - KEY_OFFSET
        k = (key & mask) - KEY_OFFSET
        own = label[order[p]]
        column = 0
        for di in range(0, reach_voxels + 1):
            for dj in range(-reach_voxels, reach_voxels + 1):
                if di == 0 and dj < 0:
                    continue  # the other half: found from the other voxel
                a, b = i + di, j + dj
                low_k = k + 1 if di == 0 and dj == 0 else max(k - reach_voxels, MIN_VOXEL_COORD)
                high_k = min(k + reach_voxels, MAX_VOXEL_COORD)
                if (
                    a > MAX_VOXEL_COORD
                    or b < MIN_VOXEL_COORD
                    or b > MAX_VOXEL_COORD
                    or low_k > high_k
                ):
                    column += 1
                    continue
                first, last = pack_key(a, b, low_k), pack_key(a, b, high_k)
                q = pointer[column]
                while q < n and sorted_keys[q] < first:
                    q += 1
                pointer[column] = q
                while q < n and sorted_keys[q] <= last:
                    if label[order[q]] == own:
                        x, y = _root(parent, p), _root(parent, q)
                        if x != y:
                            if order[x] < order[y]:
                                parent[y] = x
                            else:
                                parent[x] = y
                    q += 1
                column += 1
    position = np.empty(n, np.int64)
    for p in range(n):
        position[order[p]] = p
    count = 0
    for r in range(n):
        root = order[_root(parent, position[r])]
        if root == r:
            component_out[r] = count
            count += 1
        else:
            component_out[r] = component_out[root]  # the root (the first row) came before
    return count


def _components(
    index: np.ndarray,
    label: np.ndarray,
    confidence: np.ndarray,
    last_seq: np.ndarray,
    voxel_size_m: float,
    reach_voxels: int = OBJECT_REACH_VOXELS,
) -> _Components:
    """The components of voxels of one label each (index (N, 3) int32, unique), linked through
    voxels at most `reach_voxels` apart (`link_components`)."""
    count = len(index)
    if not 1 <= reach_voxels <= BLOCK_SIZE:
        raise ValueError(f"reach_voxels must be in [1, {BLOCK_SIZE}], got {reach_voxels}")
    keys = pack_keys(index)
    order = np.argsort(keys)
    component = np.empty(count, np.int64)
    link_components(keys[order], order, np.ascontiguousarray(label), int(reach_voxels), component)
    # Per-component statistics in one pass over the voxels sorted by component.
    by_component = np.argsort(component, kind="stable")
    sorted_component = component[by_component]
    starts = (
        np.flatnonzero(np.r_[True, sorted_component[1:] != sorted_component[:-1]])
        if count
        else np.zeros(0, np.int64)
    )
    sizes = np.diff(np.r_[starts, count])
    centers = voxel_centers(index[by_component], voxel_size_m)
    conf = confidence[by_component].astype(np.float64)
    seqs = last_seq[by_component].astype(np.int64)
    if count:
        centroid = np.add.reduceat(centers, starts) / sizes[:, None]
        low, high = np.minimum.reduceat(centers, starts), np.maximum.reduceat(centers, starts)
        mean_c, max_c = np.add.reduceat(conf, starts) / sizes, np.maximum.reduceat(conf, starts)
        first, last = np.minimum.reduceat(seqs, starts), np.maximum.reduceat(seqs, starts)
        first_key = np.minimum.reduceat(keys[by_component], starts)
    else:
        centroid = low = high = np.zeros((0, 3))
        mean_c = max_c = np.zeros(0)
        first = last = first_key = np.zeros(0, np.int64)
    # Distinct seqs per component: unique (component, seq) pairs, in component order.
    pairs = unique_pairs(sorted_component.astype(np.int64), seqs)
    seq_starts = np.searchsorted(pairs[:, 0], np.arange(len(sizes) + 1))
    return _Components(
        component=component,
        label=label[by_component[starts]] if count else np.zeros(0, np.uint16),
        sizes=sizes,
        centroid=centroid,
        low=low,
        high=high,
        mean_confidence=mean_c,
        max_confidence=max_c,
        first_seq=first,
        last_seq=last,
        seq_starts=seq_starts,
        seqs=pairs[:, 1],
        first_key=first_key,
    )


def _object(found: _Components, c: int, voxel_size_m: float) -> MapObject:
    return MapObject(
        label=int(found.label[c]),
        centroid_W=found.centroid[c],
        bbox_min_W=found.low[c] - voxel_size_m / 2,
        bbox_max_W=found.high[c] + voxel_size_m / 2,
        mean_confidence=float(found.mean_confidence[c]),
        max_confidence=float(found.max_confidence[c]),
        voxels=int(found.sizes[c]),
        first_seen_seq=int(found.first_seq[c]),
        last_seen_seq=int(found.last_seq[c]),
        voxel_seqs=found.seqs[found.seq_starts[c] : found.seq_starts[c + 1]].astype(np.uint32),
    )


def find_objects(
    semantic_map: SemanticMap,
    *,
    label: int | None = None,
    min_confidence: float = DEFAULT_MIN_CONFIDENCE,
    min_voxels: int = DEFAULT_MIN_VOXELS,
    reach_voxels: int = OBJECT_REACH_VOXELS,
) -> list[MapObject]:
    """The objects of a map (of one class if `label` is given), largest first within each class,
    classes in id order."""
    return objects_of_cloud(
        semantic_map.voxels(label=label, min_confidence=min_confidence),
        semantic_map.settings.voxel_size_m,
        min_voxels=min_voxels,
        reach_voxels=reach_voxels,
    )


def objects_of_cloud(
    cloud: VoxelCloud,
    voxel_size_m: float,
    *,
    min_voxels: int = DEFAULT_MIN_VOXELS,
    reach_voxels: int = OBJECT_REACH_VOXELS,
) -> list[MapObject]:
    """`find_objects` of voxels already selected (copied out of a map, so this runs without its
    lock)."""
    labelled = cloud.label != UNLABELED
    found = _components(
        cloud.index[labelled],
        cloud.label[labelled],
        cloud.confidence[labelled],
        cloud.last_seq[labelled],
        voxel_size_m,
        reach_voxels,
    )
    # Classes in id order, largest first, ties in order of each component's first voxel.
    ranked = np.lexsort((np.arange(len(found.sizes)), -found.sizes, found.label))
    with no_cyclic_gc():
        return [
            _object(found, int(c), voxel_size_m) for c in ranked if found.sizes[c] >= min_voxels
        ]


def block_neighbourhood(blocks: np.ndarray) -> np.ndarray:
    """Packed keys (sorted, unique) of the given (N, 3) blocks and their 26 neighbours."""
    blocks = np.asarray(blocks, dtype=np.int32).reshape(-1, 3)
    return np.unique(pack_keys((blocks[:, None, :] + _ALL_OFFSETS[None]).reshape(-1, 3)))


@dataclass
class _Block:
    """The inventory's voxels of one block: those that qualify (labelled, confident enough), each
    with its component."""

    index: np.ndarray
    label: np.ndarray
    confidence: np.ndarray
    last_seq: np.ndarray
    component: np.ndarray

    def take(self, rows) -> _Block:
        return _Block(
            self.index[rows],
            self.label[rows],
            self.confidence[rows],
            self.last_seq[rows],
            self.component[rows],
        )


@dataclass
class _Component:
    stats: MapObject  # its object (object_id None while it has fewer than min_voxels voxels)
    blocks: np.ndarray  # packed keys of the blocks its voxels are in
    first_key: int  # its smallest voxel key: the tie-break of the listing's order


class ObjectInventory:
    """The objects of one map at `min_confidence` (the default inventory), brought up to date from
    the blocks changed since it last was, ids and all.

    A change to a voxel can only change the components that have a voxel in its block or within
    `reach_voxels` of it: in the changed block, or in the shell `reach_voxels` deep of the
    neighbouring blocks around it (`reach_voxels` <= the block size keeps the shell in them). So an
    update takes the qualifying voxels of the changed blocks, fresh from the map, plus every kept
    voxel of every component with a voxel in a changed block or its shell (unchanged outside the
    changed blocks, kept here), and computes the components of that region alone: every component it
    finds is whole (one that reached further would have been taken in), and every component outside
    it is unchanged. Cost: the region's voxels, not the map's.

    Ids live on the components: one outside the region keeps its object (id, first-seen seq, agents)
    untouched; the objects found in the region take theirs from the objects they replace
    (`carry_over`, in the region only), or from `baseline()` (the last checkpoint's objects) at the
    first update after a reset, which covers the whole map; new ones get new ids. Each id an update
    gives, changes or drops is marked, so a checkpoint writes only those rows (`changed_objects`,
    `committed`). Callers hold `lock` across `update`, `objects` and those."""

    def __init__(
        self,
        voxel_size_m: float,
        *,
        min_confidence: float = DEFAULT_MIN_CONFIDENCE,
        min_voxels: int = DEFAULT_MIN_VOXELS,
        baseline: Callable[[], list[MapObject]] | None = None,
        reach_voxels: int = OBJECT_REACH_VOXELS,
    ) -> None:
        if not 1 <= reach_voxels <= BLOCK_SIZE:
            raise ValueError(f"reach_voxels must be in [1, {BLOCK_SIZE}], got {reach_voxels}")
        self.voxel_size_m = voxel_size_m
        self.reach_voxels = reach_voxels
        # A voxel lies within reach of a block if one of these offsets takes it into the block
        # (per axis: -reach, 0 or +reach, as the block is a box at least reach wide).
        self._shell_offsets = np.array(
            [
                (i, j, k)
                for i in (-reach_voxels, 0, reach_voxels)
                for j in (-reach_voxels, 0, reach_voxels)
                for k in (-reach_voxels, 0, reach_voxels)
            ],
            dtype=np.int32,
        )
        self.min_confidence = min_confidence
        self.min_voxels = min_voxels
        self.baseline = baseline if baseline is not None else list
        self.lock = threading.Lock()
        self.next_id = 1  # kept across resets: an id once given is never given to another object
        self.updates = 0
        # object id -> the update that last gave, changed or dropped it
        self._changed: dict[int, int] = {}
        self.reset(None)

    def reset(self, source: object) -> None:
        """Forget the components; `source` is the map this inventory follows from now on (its
        first update takes ids from `baseline()`)."""
        self.source = source
        self.seq = 0
        self._blocks: dict[int, _Block] = {}
        self._components: dict[int, _Component] = {}
        self._next_component = 0
        self._agent_of: dict[int, str] = {}
        # Per label its objects in listing order, and their sort keys (-voxels, smallest voxel key;
        # unique, as components share no voxel): an update inserts and removes by bisection.
        self._by_label: dict[int, tuple[list[tuple[int, int]], list[MapObject]]] = {}
        self._by_id: dict[int, MapObject] = {}

    def changes_since(
        self, semantic_map: SemanticMap, source: object = None
    ) -> tuple[np.ndarray, VoxelCloud] | None:
        """What `update` needs from the map, or None if nothing changed since `seq`. `source` is
        the map `semantic_map` is a snapshot of (itself if None): another than before starts the
        inventory again (the store reloaded the map)."""
        if (semantic_map if source is None else source) is not self.source:
            self.reset(semantic_map if source is None else source)
        if semantic_map.seq == self.seq:
            return None
        try:
            changed = semantic_map.changed_blocks(since_seq=self.seq)
        except RemovalsForgotten:  # asked too seldom to follow removals: from the whole map again
            self.reset(self.source)
            changed = semantic_map.changed_blocks(since_seq=0)
        blocks = np.unique(pack_keys(changed))
        return blocks, semantic_map.voxels_in_blocks(blocks, min_confidence=self.min_confidence)

    def update(
        self,
        blocks: np.ndarray,
        cloud: VoxelCloud,
        agents_of: Callable[[list[int]], dict[int, str]] | None = None,
    ) -> None:
        """Bring the inventory to `cloud.seq`: `blocks` are the packed keys (sorted) of the
        changed blocks, `cloud` every voxel of those blocks that qualifies (`changes_since`).
        `agents_of(seqs)` names the agent of each observation seq (the store's log)."""
        touched: set[int] = set()
        for key in blocks.tolist():
            block = self._blocks.pop(key, None)
            if block is not None:
                touched.update(np.unique(block.component).tolist())
        # The kept voxels within reach of a changed block: their components may join the change.
        near = [
            self._blocks[key]
            for key in np.setdiff1d(block_neighbourhood(unpack_keys(blocks)), blocks).tolist()
            if key in self._blocks
        ]
        if near:
            index = np.concatenate([b.index for b in near])
            shell = np.zeros(len(index), bool)
            for offset in self._shell_offsets:
                neighbour = pack_keys((index + offset) >> BLOCK_SHIFT)
                at = np.minimum(np.searchsorted(blocks, neighbour), len(blocks) - 1)
                shell |= blocks[at] == neighbour
            touched.update(np.unique(np.concatenate([b.component for b in near])[shell]).tolist())
        # The voxels outside `blocks` of the components that had a voxel inside.
        outside_keys: set[int] = set()
        replaced = {c: self._components.pop(c) for c in touched}
        for gone in replaced.values():
            outside_keys.update(gone.blocks.tolist())
        outside_keys.difference_update(blocks.tolist())
        touched_ids = np.fromiter(touched, dtype=np.int64, count=len(touched))
        parts = []
        for key in outside_keys:
            block = self._blocks[key]
            mine = np.isin(block.component, touched_ids)
            parts.append(block.take(mine))
            if mine.all():
                del self._blocks[key]
            else:
                self._blocks[key] = block.take(~mine)
        qualifying = cloud.label != UNLABELED
        region = [
            _Block(
                cloud.index[qualifying],
                cloud.label[qualifying],
                cloud.confidence[qualifying],
                cloud.last_seq[qualifying],
                np.zeros(int(qualifying.sum()), np.int64),
            )
        ] + parts
        index = np.concatenate([b.index for b in region])
        label = np.concatenate([b.label for b in region])
        confidence = np.concatenate([b.confidence for b in region])
        last_seq = np.concatenate([b.last_seq for b in region])
        found = _components(
            index, label, confidence, last_seq, self.voxel_size_m, self.reach_voxels
        )
        ids = self._next_component + np.arange(len(found.sizes), dtype=np.int64)
        self._next_component += len(found.sizes)
        component = ids[found.component]
        # Back into the blocks, and each new component's blocks and smallest key.
        block_keys = pack_keys(index >> BLOCK_SHIFT)
        by_block = np.argsort(block_keys, kind="stable")
        sorted_blocks = block_keys[by_block]
        starts = (
            np.flatnonzero(np.r_[True, sorted_blocks[1:] != sorted_blocks[:-1]])
            if len(index)
            else []
        )
        ends = np.r_[starts[1:], len(index)] if len(index) else []
        for start, end in zip(list(starts), list(ends), strict=True):
            rows = by_block[start:end]
            key = int(sorted_blocks[start])
            block = _Block(
                index[rows], label[rows], confidence[rows], last_seq[rows], component[rows]
            )
            kept = self._blocks.get(key)
            if kept is not None:
                block = _Block(
                    *(
                        np.concatenate([getattr(kept, f), getattr(block, f)])
                        for f in ("index", "label", "confidence", "last_seq", "component")
                    )
                )
            self._blocks[key] = block
        pairs = unique_pairs(found.component.astype(np.int64), block_keys)
        block_starts = np.searchsorted(pairs[:, 0], np.arange(len(found.sizes) + 1))
        new_seqs = sorted({int(s) for s in found.seqs.tolist()} - self._agent_of.keys())
        if agents_of is not None and new_seqs:
            self._agent_of.update(agents_of(new_seqs))
        agent_of = self._agent_of
        with no_cyclic_gc():
            found_components = []
            for c in range(len(found.sizes)):
                stats = _object(found, c, self.voxel_size_m)
                stats.agents = sorted(
                    {agent_of[s] for s in stats.voxel_seqs.tolist() if s in agent_of}
                )
                found_components.append(
                    _Component(
                        stats,
                        pairs[block_starts[c] : block_starts[c + 1], 1],
                        int(found.first_key[c]),
                    )
                )
            self._carry_ids(replaced, found_components)
            for c, kept in zip(ids.tolist(), found_components, strict=True):
                self._components[c] = kept
        self.seq = cloud.seq

    def _carry_ids(self, replaced: dict[int, _Component], found: list[_Component]) -> None:
        """Give the objects found by an update their ids: those of the objects they replace, or of
        the baseline at the first update after a reset (`carry_over`: in the listing's order, each
        takes the oldest one it overlaps), new ones else; and mark every id given or dropped."""
        self.updates += 1
        previous = []
        for gone in replaced.values():
            o = gone.stats
            if o.object_id is not None:
                previous.append(o)
                del self._by_id[o.object_id]
                keys, listed = self._by_label[o.label]
                at = bisect.bisect_left(keys, (-o.voxels, gone.first_key))
                del keys[at], listed[at]
                if not keys:
                    del self._by_label[o.label]
        if self.seq == 0:
            baseline = self.baseline()
            previous = previous + baseline
            self.next_id = max(self.next_id, max((o.object_id for o in baseline), default=0) + 1)
        objects = [c for c in found if c.stats.voxels >= self.min_voxels]
        objects.sort(key=lambda c: (c.stats.label, -c.stats.voxels, c.first_key))
        self.next_id = carry_over(
            [c.stats for c in objects], previous, self.voxel_size_m, self.next_id
        )
        for o in previous:
            self._changed[o.object_id] = self.updates
        for c in objects:
            o = c.stats
            self._by_id[o.object_id] = o
            self._changed[o.object_id] = self.updates
            keys, listed = self._by_label.setdefault(o.label, ([], []))
            at = bisect.bisect_left(keys, (-o.voxels, c.first_key))
            keys.insert(at, (-o.voxels, c.first_key))
            listed.insert(at, o)

    def objects(self, label: int | None = None) -> list[MapObject]:
        """The objects (at least `min_voxels` voxels) as of `seq`, of one class if `label` is
        given, in `find_objects`' order (ties by smallest voxel key). The objects are the
        inventory's own, shared: not to be changed. Cost: a copy of the answer's list."""
        if label is not None:
            return list(self._by_label[label][1]) if label in self._by_label else []
        listed: list[MapObject] = []
        for each in sorted(self._by_label):
            listed.extend(self._by_label[each][1])
        return listed

    def changed_objects(self) -> tuple[dict[int, int], list[MapObject], list[int]]:
        """What changed in the objects since the last `committed`: the marks to hand back to it,
        the objects given or changed, and the ids dropped."""
        marks = dict(self._changed)
        by_id = self._by_id
        return marks, [by_id[i] for i in marks if i in by_id], [i for i in marks if i not in by_id]

    def committed(self, marks: dict[int, int]) -> None:
        """The changes `changed_objects` returned as `marks` are on disk (unless changed again
        since)."""
        for object_id, update in marks.items():
            if self._changed.get(object_id) == update:
                del self._changed[object_id]


def _cell_ranges(low: np.ndarray, high: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    return np.floor(low / cell_m).astype(np.int64), np.floor(high / cell_m).astype(np.int64)


def _cells(
    low_cell: np.ndarray, high_cell: np.ndarray, boxes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(cell key, box) for every grid cell each of `boxes` covers."""
    extent = high_cell[boxes] - low_cell[boxes] + 1
    counts = np.prod(extent, axis=1)
    owner = np.repeat(boxes, counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    ex = np.repeat(extent, counts, axis=0)
    cx = low_cell[owner, 0] + local % ex[:, 0]
    cy = low_cell[owner, 1] + (local // ex[:, 0]) % ex[:, 1]
    cz = low_cell[owner, 2] + local // (ex[:, 0] * ex[:, 1])
    # Distinct cells get distinct keys unless the grid spans 2^21 cells a side (then only extra
    # candidates, which the exact test drops).
    key = ((cx & 0x1FFFFF) << 42) | ((cy & 0x1FFFFF) << 21) | (cz & 0x1FFFFF)
    return key, owner


def overlapping_pairs(
    a_min: np.ndarray,
    a_max: np.ndarray,
    b_min: np.ndarray,
    b_max: np.ndarray,
    a_label: np.ndarray,
    b_label: np.ndarray,
) -> np.ndarray:
    """(i, j) pairs, sorted, of boxes a[i] and b[j] of the same label that overlap (closed
    intervals), found by hashing (label, cell) of the boxes into a grid of cells about as large as
    a typical box: near-linear in the number of boxes, where comparing each with each grew with
    their product."""
    if len(a_min) == 0 or len(b_min) == 0:
        return np.zeros((0, 2), np.int64)
    extents = np.concatenate([(a_max - a_min).max(axis=1), (b_max - b_min).max(axis=1)])
    cell_m = max(float(np.median(extents)), 1e-6)
    a_low, a_high = _cell_ranges(a_min, a_max, cell_m)
    b_low, b_high = _cell_ranges(b_min, b_max, cell_m)
    a_big = np.prod(a_high - a_low + 1, axis=1) > MAX_CELLS_PER_BOX
    b_big = np.prod(b_high - b_low + 1, axis=1) > MAX_CELLS_PER_BOX
    a_cell, a_owner = _cells(a_low, a_high, np.flatnonzero(~a_big))
    b_cell, b_owner = _cells(b_low, b_high, np.flatnonzero(~b_big))
    # The label in the key too: only boxes of one label are candidates. (Wrapping multiplication
    # may make two keys equal: an extra candidate, which the exact test drops.)
    a_cell = a_cell * 0x9E3779B1 + a_label[a_owner].astype(np.int64)
    b_cell = b_cell * 0x9E3779B1 + b_label[b_owner].astype(np.int64)
    order = np.argsort(b_cell, kind="stable")
    b_cell, b_owner = b_cell[order], b_owner[order]
    first, last = np.searchsorted(b_cell, a_cell, "left"), np.searchsorted(b_cell, a_cell, "right")
    hits = last - first
    i = np.repeat(a_owner, hits)
    j = b_owner[
        np.repeat(first, hits)
        + np.arange(int(hits.sum()))
        - np.repeat(np.cumsum(hits) - hits, hits)
    ]
    # A box too big for the grid meets every box of the other side (there are few such boxes).
    big_pairs = [np.stack([i, j], axis=1)]
    for k in np.flatnonzero(a_big):
        big_pairs.append(np.stack([np.full(len(b_min), k), np.arange(len(b_min))], axis=1))
    for k in np.flatnonzero(b_big):
        big_pairs.append(np.stack([np.arange(len(a_min)), np.full(len(a_min), k)], axis=1))
    both = np.concatenate(big_pairs).astype(np.int64)
    pairs = unique_pairs(both[:, 0], both[:, 1])
    i, j = pairs[:, 0], pairs[:, 1]
    overlap = (
        np.all(a_min[i] <= b_max[j], axis=1)
        & np.all(b_min[j] <= a_max[i], axis=1)
        & (a_label[i] == b_label[j])
    )
    return pairs[overlap]


def carry_over(
    current: list[MapObject], previous: list[MapObject], margin_m: float, next_id: int
) -> int:
    """Give each current object the id, first-seen seq and agents of the previous objects of its
    class that it overlaps (objects persist across checkpoints); new ones get new ids.
    Returns the next free id.

    In order, each current object takes the oldest (first seen, then smallest id) previous object
    of its class that overlaps its box (the previous box grown by `margin_m`) and that no object
    before it took; its first-seen seq and agents are those of every such object it overlaps
    (`tcsm.server.reference.carry_over` is this, literally)."""
    if not current:
        return next_id
    with no_cyclic_gc():
        return _carry_over(current, previous, margin_m, next_id)


def _carry_over(
    current: list[MapObject], previous: list[MapObject], margin_m: float, next_id: int
) -> int:
    # the order ids are handed out
    order = sorted(range(len(current)), key=lambda k: current[k].label)
    taken: list[int | None] = [None] * len(current)  # per current object the previous one it takes
    if previous:
        old_min = np.stack([o.bbox_min_W for o in previous]) - margin_m
        old_max = np.stack([o.bbox_max_W for o in previous]) + margin_m
        old_label = np.array([o.label for o in previous])
        old_rank = np.array([(o.first_seen_seq, o.object_id) for o in previous], dtype=np.int64)
        pairs = overlapping_pairs(
            np.stack([o.bbox_min_W for o in current]),
            np.stack([o.bbox_max_W for o in current]),
            old_min,
            old_max,
            np.array([o.label for o in current]),
            old_label,
        )
        # Per current object its candidates, oldest first.
        pairs = pairs[np.lexsort((old_rank[pairs[:, 1], 1], old_rank[pairs[:, 1], 0], pairs[:, 0]))]
        starts = np.searchsorted(pairs[:, 0], np.arange(len(current) + 1)).tolist()
        candidates = pairs[:, 1].tolist()
        # A current object none of whose candidates is another's takes its oldest whatever the
        # order; only the others need the greedy walk, in order, among themselves.
        shared = np.bincount(pairs[:, 1], minlength=len(previous)) > 1
        contested = np.zeros(len(current), bool)
        contested[pairs[shared[pairs[:, 1]], 0]] = True
        available = [True] * len(previous)
        for k in order:
            mine = candidates[starts[k] : starts[k + 1]]
            if contested[k]:
                mine = [m for m in mine if available[m]]
            if mine:
                taken[k] = mine[0]
                available[mine[0]] = False
                obj, oldest = current[k], previous[mine[0]]
                obj.object_id = oldest.object_id
                obj.first_seen_seq = min(obj.first_seen_seq, oldest.first_seen_seq)
                if len(mine) > 1 or oldest.agents != obj.agents:
                    obj.agents = sorted(set(obj.agents).union(*(previous[m].agents for m in mine)))
    for k in order:
        if taken[k] is None:
            current[k].object_id = next_id
            next_id += 1
    return next_id

"""The semantic map's storage, shared by its kernels: the voxel and block pools, their hash
tables, the recent-voxel cache, the dictionary entries, and the decorators every kernel module
compiles with.

Storage (owned by `tcsm.server.map.SemanticMap` and passed in as arrays):
- `voxels`: one 32-byte `VOXEL_DTYPE` record per voxel (packed int64 key, hits, last seq, the
  first `INLINE` dictionary entries, and the row of its overflow entries or -1), so a voxel's
  whole state is one cache line: in a map of a million voxels, looking one up costs the hash
  slot and that line, not one miss per field. Unused entries hold the class `EMPTY_CLASS`.
- `ocls`/`oconf`: overflow rows of max_classes - INLINE entries, for the few voxels that hold
  more than INLINE classes (most hold one or two, which keeps the map near 40 bytes per voxel).
- `block_keys`: the packed indices of the 8x8x8 blocks that hold voxels (for block counts and the
  store's block payloads). Which blocks changed since a seq is derived from `last_seq`.
- two open-addressing hash tables (int32 rows into the pools, -1 empty, linear probing,
  multiplicative hashing with range reduction, so a table can have any size) from packed voxel
  and block keys to rows.
- `state` int64: [voxels, blocks, overflow rows, touched voxels, valid pixels, out-of-range].
- `block_bits`: per block 512 bits (8 uint64), which of its voxels exist, so the free-space pass
  visits a block's voxels without probing the hash for the absent ones.
- `owner`: per overflow row, the voxel row that uses it (so both pools stay dense when a voxel
  is removed).
- `recent_keys`/`recent_rows`: a direct-mapped cache of recent voxel lookups, a power of two of
  entries (its size read from the array; a voxel's row changes only when the free-space pass
  removes voxels, which updates the cache).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numba as nb
import numpy as np

from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.numba_cache import ensure_cache
from tcsm.schemas.voxels import BLOCK_SHIFT, BLOCK_SIZE, KEY_BITS, KEY_OFFSET

# Before the first cached kernel is decorated; the package's other modules cache beside this one.
ensure_cache(__file__)


def drop_caches_compiled_with_other_helpers(source: Path, cache: Path) -> None:
    """numba checks a cached kernel against the stamp of its own file only, but every module of
    this package inlines the helpers of `source` (this file): when it changes, the kernels cached
    in `cache` were compiled with the old helpers, so they go (and compile again once)."""
    stamp = cache / f"{source.stem}.sha256"
    digest = hashlib.sha256(source.read_bytes()).hexdigest()
    try:
        if stamp.read_text() == digest:
            return
    except OSError:
        pass
    try:
        for compiled in [*cache.glob("*.nbi"), *cache.glob("*.nbc")]:
            compiled.unlink(missing_ok=True)
        stamp.write_text(digest)
    except OSError:  # a folder this user cannot write: numba caches elsewhere (ensure_cache)
        pass


drop_caches_compiled_with_other_helpers(Path(__file__), Path(__file__).parent / "__pycache__")

INLINE = 2
EMPTY = -1
EMPTY_CLASS = UNLABELED  # an unused dictionary entry (UNLABELED never enters a dictionary)

VOXEL_DTYPE = np.dtype(
    [
        ("key", "<i8"),
        ("hits", "<u4"),
        ("last_seq", "<u4"),
        ("conf0", "<f4"),
        ("conf1", "<f4"),
        ("cls0", "<u2"),
        ("cls1", "<u2"),
        ("overflow", "<i4"),
    ],
    align=True,
)
RULE_WEIGHTED = 0
RULE_REPLACE = 1

STATUS_DONE = 0
STATUS_GROW_VOXELS = 1
STATUS_GROW_BLOCKS = 2
STATUS_GROW_OVERFLOW = 3

S_VOXELS, S_BLOCKS, S_OVERFLOW, S_TOUCHED, S_VALID, S_OUT_OF_RANGE = range(6)
STATE_SIZE = 6
# The recent-voxel cache holds a power of two of entries, from 2^12 to 2^15, 2^13 in a new map
# (the map sizes it to the voxels its frames touch: small enough to stay in L2 when they touch few).
RECENT_MIN_BITS = 12
RECENT_INITIAL_BITS = 13
RECENT_MAX_BITS = 15

HASH_MULTIPLIER = np.uint64(0x9E3779B97F4A7C15)
KEY_MASK = (1 << KEY_BITS) - 1

jit = nb.njit(nogil=True, cache=True, error_model="numpy")
inline = nb.njit(nogil=True, cache=True, error_model="numpy", inline="always")


@inline
def recent_slot_shift(size):
    """64 - log2(size) for a power-of-two cache size: the cache slot of a key is the top bits of
    its multiplicative hash."""
    bits = 0
    while (1 << bits) < size:
        bits += 1
    return np.uint64(64 - bits)


@inline
def pack_key(i, j, k):
    return (
        ((np.int64(i) + KEY_OFFSET) << (2 * KEY_BITS))
        | ((np.int64(j) + KEY_OFFSET) << KEY_BITS)
        | (np.int64(k) + KEY_OFFSET)
    )


@inline
def home_slot(key, size):
    """The slot where a linear-probing table of `size` slots starts looking for `key`."""
    hash32 = (np.uint64(key) * HASH_MULTIPLIER) >> np.uint64(32)
    return np.int64((hash32 * np.uint64(size)) >> np.uint64(32))


@inline
def recent_slot(key, recent_shift):
    """The slot of `key` in the recent-voxel cache (`recent_shift` from `recent_slot_shift`)."""
    return np.int64((np.uint64(key) * HASH_MULTIPLIER) >> recent_shift)


@inline
def find_slot(table, pool_keys, key):
    """(row, slot): the pool row of `key` or -1, and the slot where it is or would go."""
    size = table.shape[0]
    s = home_slot(key, size)
    while True:
        row = table[s]
        if row == EMPTY or pool_keys[row] == key:
            return row, s
        s += 1
        if s == size:
            s = 0


@jit
def move_recent(old_keys, old_rows, recent_keys, recent_rows):
    """Put the entries of one recent-voxel cache into another of a different size."""
    recent_shift = recent_slot_shift(recent_keys.shape[0])
    for t in range(old_keys.shape[0]):
        key = old_keys[t]
        if key >= 0:
            c = recent_slot(key, recent_shift)
            recent_keys[c] = key
            recent_rows[c] = old_rows[t]


@jit
def rebuild_table(table, pool_keys, count):
    """Fill a hash table with the first `count` rows of a pool."""
    table[:] = EMPTY
    size = table.shape[0]
    for row in range(count):
        # The probe of `find_slot` without the key comparison (a call per row cost more than the
        # insert): the keys of a pool are distinct, so the first empty slot is the row's.
        s = home_slot(pool_keys[row], size)
        while table[s] != EMPTY:
            s += 1
            if s == size:
                s = 0
        table[s] = row


@inline
def block_key_of(key):
    i = (key >> (2 * KEY_BITS)) - KEY_OFFSET
    j = ((key >> KEY_BITS) & KEY_MASK) - KEY_OFFSET
    k = (key & KEY_MASK) - KEY_OFFSET
    return pack_key(i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT)


@inline
def bit_in_block(key):
    """The voxel's position 0..511 in its block (x major, then y, then z)."""
    i = ((key >> (2 * KEY_BITS)) - KEY_OFFSET) & (BLOCK_SIZE - 1)
    j = (((key >> KEY_BITS) & KEY_MASK) - KEY_OFFSET) & (BLOCK_SIZE - 1)
    k = ((key & KEY_MASK) - KEY_OFFSET) & (BLOCK_SIZE - 1)
    return np.int64((i << (2 * BLOCK_SHIFT)) | (j << BLOCK_SHIFT) | k)


@nb.njit(nogil=True, cache=True, error_model="numpy", _nrt=False)
def find_or_create(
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
):
    """(row, last_bkey, last_b): the pool row of voxel `key`, created when absent (its bit set in
    its block's occupancy, the block created when absent), or -status, nothing changed, when a
    pool must grow (`v_limit` voxels, `b_limit` blocks).

    `last_bkey`, `last_b`: the block of the last voxel created and its row (-1, -1 at first),
    returned updated for the next call: a frame creates its new voxels surface patch by patch,
    mostly in one block after another, so most creations skip the block table.

    The one probe and creation of the update's pixels and rows and of loading a map. Compiled
    without numba's reference counting (`_nrt=False`: it allocates nothing and keeps no array),
    so LLVM inlines it into the loops that call it and they pay nothing for it. As an ordinary
    or an `inline="always"` helper, every call counted its seven arrays up and down (atomic
    operations, not removed in these loops): 130 ns a voxel created, and a voxel observation's
    rows took 1.4x as long.
    """
    table_size = vtable.shape[0]
    slot = home_slot(key, table_size)
    while True:
        v = np.int64(vtable[slot])
        if v == EMPTY or vkeys[v] == key:
            break
        slot += 1
        if slot == table_size:
            slot = 0
    if v == EMPTY:
        bkey = block_key_of(key)
        b = last_b
        bslot = np.int64(-1)
        if bkey != last_bkey:
            block_size = btable.shape[0]
            bslot = home_slot(bkey, block_size)
            while True:
                b = np.int64(btable[bslot])
                if b == EMPTY or block_keys[b] == bkey:
                    break
                bslot += 1
                if bslot == block_size:
                    bslot = 0
        if b == EMPTY and state[S_BLOCKS] >= b_limit:
            v = np.int64(-STATUS_GROW_BLOCKS)
        elif state[S_VOXELS] >= v_limit:
            v = np.int64(-STATUS_GROW_VOXELS)
        else:
            if b == EMPTY:
                b = state[S_BLOCKS]
                state[S_BLOCKS] += 1
                block_keys[b] = bkey
                for word in range(8):
                    block_bits[b, word] = 0
                btable[bslot] = b
            last_bkey, last_b = bkey, b
            bit = bit_in_block(key)
            block_bits[b, bit >> 6] |= np.uint64(1) << np.uint64(bit & 63)
            v = state[S_VOXELS]
            state[S_VOXELS] += 1
            voxels[v].key = key
            voxels[v].hits = 0
            voxels[v].last_seq = 0
            voxels[v].conf0 = 0.0
            voxels[v].conf1 = 0.0
            voxels[v].cls0 = EMPTY_CLASS
            voxels[v].cls1 = EMPTY_CLASS
            voxels[v].overflow = EMPTY
            vtable[slot] = v
    return v, last_bkey, last_b


@inline
def get_entry(voxels, v, j, ocls, oconf):
    """(class, confidence) of entry j of voxel v (EMPTY_CLASS when unused)."""
    if j == 0:
        return np.int64(voxels[v].cls0), np.float64(voxels[v].conf0)
    if j == 1:
        return np.int64(voxels[v].cls1), np.float64(voxels[v].conf1)
    o = voxels[v].overflow
    if o < 0:
        return np.int64(EMPTY_CLASS), 0.0
    return np.int64(ocls[o, j - INLINE]), np.float64(oconf[o, j - INLINE])


@inline
def set_entry(voxels, v, j, s, c, ocls, oconf):
    if j == 0:
        voxels[v].cls0 = s
        voxels[v].conf0 = c
    elif j == 1:
        voxels[v].cls1 = s
        voxels[v].conf1 = c
    else:
        o = voxels[v].overflow
        ocls[o, j - INLINE] = s
        oconf[o, j - INLINE] = c


@jit
def delete_slot(table, pool_keys, s):
    """Empty slot s of a linear-probing table, shifting back the entries after it that would no
    longer be found (so no tombstones)."""
    size = table.shape[0]
    j = s
    while True:
        j += 1
        if j == size:
            j = 0
        row = table[j]
        if row == EMPTY:
            break
        home = home_slot(pool_keys[row], size)
        # the entry at j stays if its home lies cyclically in (s, j]
        if (s < j and s < home <= j) or (s > j and (home > s or home <= j)):
            continue
        table[s] = row
        s = j
    table[s] = EMPTY

"""A frame's voxel observation (`tcsm.schemas.voxels.VoxelObservation.from_frame`) in numba: its
pixels grouped by (voxel, class), and the groups of two bands of rows merged."""

from __future__ import annotations

import numpy as np

from tcsm.schemas.frame import UNLABELED
from tcsm.server.kernels.pools import HASH_MULTIPLIER, RULE_REPLACE, RULE_WEIGHTED, inline, jit


@inline
def _group_hash(key, slot_class, mask):
    """The hash slot of a (voxel key, class) group."""
    return (
        np.int64(
            ((np.uint64(key) * HASH_MULTIPLIER) ^ np.uint64(slot_class * 0x632BE59BD9B4E019))
            >> np.uint64(40)
        )
        & mask
    )


@jit
def frame_groups(
    keys,
    width,
    labels,
    confidences,
    confidence_scale,
    gamma,
    rule,
    generation,
    table,
    table_generation,
    group_key,
    group_class,
    group_n,
    group_first,
    group_rest,
    pixel_group,
):
    """A frame's voxel observation (`tcsm.schemas.voxels.VoxelObservation.from_frame`), fast.

    Groups pixels by (voxel, class) in the order of each group's first pixel, with n, the first
    confidence and rest = sum over the later pixels of gamma (1-gamma)^(n-i) c_i, accumulated as
    rest <- (1-gamma) rest + gamma c. For `replace`, a voxel's labelled pixels form one group that
    keeps the last pixel's class and confidence. Writes the groups into the `group_*` scratch
    arrays and returns their number, or -1 when the groups would fill more than half of the hash
    `table` (a power of two; one of 2 * pixels or more never fills). The table is valid where
    `table_generation` equals `generation`, so it needs no clearing between frames.
    """
    flat_labels = labels.reshape(-1)
    flat_confidences = confidences.reshape(-1)
    n_pixels = keys.shape[0]
    mask = table.shape[0] - 1
    count = 0
    keep = 1.0 - gamma
    last_key = np.int64(-1)
    last_class = np.int64(-1)
    g = -1
    for p in range(n_pixels):
        key = keys[p]
        if key < 0:
            continue
        s = np.int64(flat_labels[p])
        # replace: one group per voxel for all labelled pixels (class 0 stands in), one unlabelled
        slot_class = s if (rule == RULE_WEIGHTED or s == UNLABELED) else np.int64(0)
        if key == last_key and slot_class == last_class:
            pass  # same group as the previous valid pixel
        elif (
            p >= width
            and keys[p - width] == key
            and (
                np.int64(flat_labels[p - width])
                if rule == RULE_WEIGHTED or flat_labels[p - width] == UNLABELED
                else np.int64(0)
            )
            == slot_class
        ):
            g = pixel_group[p - width]  # same group as the pixel above
        else:
            h = _group_hash(key, slot_class, mask)
            while True:
                g = table[h] if table_generation[h] == generation else -1
                if g < 0:
                    break
                if group_key[g] == key and (
                    np.int64(group_class[g]) == s
                    if rule == RULE_WEIGHTED or s == UNLABELED
                    else group_class[g] != UNLABELED
                ):
                    break
                h = (h + 1) & mask
            if g < 0:
                if 2 * (count + 1) > mask + 1:
                    return -1  # the caller sizes the table to the frame's groups and calls again
                table[h] = count  # the group is created below
                table_generation[h] = generation
        last_key = key
        last_class = slot_class
        # UNLABELED rows carry geometry only: their confidences stay 0.
        c = np.float64(flat_confidences[p]) * confidence_scale if s != UNLABELED else 0.0
        if g < 0:
            g = count
            count += 1
            group_key[g] = key
            group_class[g] = s
            group_n[g] = 1
            group_first[g] = c
            group_rest[g] = 0.0
        elif s == UNLABELED:
            group_n[g] += 1
        elif rule == RULE_REPLACE:
            group_n[g] += 1
            group_class[g] = s
            group_first[g] = c
        else:
            group_n[g] += 1
            group_rest[g] = keep * group_rest[g] + gamma * c
        pixel_group[p] = g
    return count


@jit
def merge_groups(
    key_a,
    class_a,
    n_a,
    first_a,
    rest_a,
    key_b,
    class_b,
    n_b,
    first_b,
    rest_b,
    gamma,
    rule,
    table,
    out_key,
    out_class,
    out_n,
    out_first,
    out_rest,
):
    """The groups of a frame from those of its upper rows (a) and its lower rows (b), as
    `frame_groups` would make them for the whole frame: a's groups in order, then b's new ones.

    A group of b that continues one of a combines with it in closed form: with b's m pixels after
    a's, rest = (1-gamma)^m rest_a + gamma (1-gamma)^(m-1) first_b + rest_b (weighted); the later
    class and confidence (replace); the sum of n (both, and unlabelled rows). `table` is a scratch
    hash of a power-of-two size >= 2 * (len(a) + len(b)). Returns the number of groups.
    """
    mask = table.shape[0] - 1
    table[:] = -1
    keep = 1.0 - gamma
    count = 0
    for source in range(2):
        keys = key_a if source == 0 else key_b
        classes = class_a if source == 0 else class_b
        ns = n_a if source == 0 else n_b
        firsts = first_a if source == 0 else first_b
        rests = rest_a if source == 0 else rest_b
        for g in range(keys.shape[0]):
            key = keys[g]
            s = np.int64(classes[g])
            slot_class = s if (rule == RULE_WEIGHTED or s == UNLABELED) else np.int64(0)
            h = _group_hash(key, slot_class, mask)
            while True:
                f = table[h]
                if f < 0:
                    break
                if out_key[f] == key and (
                    np.int64(out_class[f]) == s
                    if rule == RULE_WEIGHTED or s == UNLABELED
                    else out_class[f] != UNLABELED
                ):
                    break
                h = (h + 1) & mask
            if f < 0:
                table[h] = count
                out_key[count] = key
                out_class[count] = classes[g]
                out_n[count] = ns[g]
                out_first[count] = firsts[g]
                out_rest[count] = rests[g]
                count += 1
            elif s == UNLABELED:
                out_n[f] += ns[g]
            elif rule == RULE_REPLACE:
                out_n[f] += ns[g]
                out_class[f] = classes[g]
                out_first[f] = firsts[g]
            else:
                m = ns[g]
                out_rest[f] = keep**m * out_rest[f] + gamma * keep ** (m - 1) * firsts[g] + rests[g]
                out_n[f] += m
    return count

"""The map rows of the paper's Table 5, measured on rendered frames of furnished rooms.

For each voxel size it fuses the benchmark's frame stream (`tcsm.bench.frames`: the simulator's
640x480 camera, HFOV 79 deg, at 0.88 m, touring its procedural apartment room by room) until
the map holds the paper's voxel count for that size, then measures the semantic update per frame,
the all-voxel and one-class point cloud queries, the map's memory, and the literal reference
implementation on the same frames. A last check integrates the same frames into a small and a
large map (49k and 1.2M voxels at 5 cm) to show that a frame's cost does not grow with the map.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from tcsm.client.progress import Progress
from tcsm.schemas.frame import Frame
from tcsm.schemas.voxels import DEFAULT_DEPTH_EDGE_RATIO, VoxelObservation
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings
from tcsm.server.reference import ReferenceMap
from tcsm.server.serializer import decode_blocks, encode_blocks

# The paper's Table 5 (RTX 3090 + 64 cores): voxels after 12 tasks.
PAPER_VOXELS = {0.02: 1_190_000, 0.05: 188_000, 0.08: 80_000, 0.10: 49_000}
# Observed surface behind the paper's counts (about 480 m^2), for voxel sizes not in the table.
SURFACE_M2 = 476.0
RENDER_BATCH = 32
# The flatness check's large map holds copies of a built map this far apart in y: farther than
# any generated apartment is wide, so no two copies share a voxel.
COPY_SPACING_M = 50.0


def target_voxels(voxel_size_m: float) -> int:
    for size, count in PAPER_VOXELS.items():
        if abs(size - voxel_size_m) < 1e-9:
            return count
    return int(round(SURFACE_M2 / voxel_size_m**2))


def _median_ms(fn, repeats: int) -> float:
    fn()  # compile and warm caches
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def bench_voxel_size(
    house,
    voxel_size_m: float,
    *,
    max_frames: int,
    reference_frames: int,
    query_repeats: int,
    progress: bool,
) -> tuple[dict, SemanticMap]:
    """Fuse the stream until the paper's voxel count; measure update, queries, memory, reference."""
    from tcsm.agent.sim.scene import CATEGORIES, STRUCTURE
    from tcsm.bench.frames import frame_stream

    target = target_voxels(voxel_size_m)
    # the paper's update, as Table 5
    semantic_map = SemanticMap(voxel_size_m=voxel_size_m, free_space="off", depth_edge_ratio=0.0)
    update_ms: list[float] = []
    kept: list[Frame] = []
    bar = Progress(
        total=target,
        desc=f"{voxel_size_m:.2f} m",
        unit="voxel",
        unit_scale=True,
        enabled=progress,
        leave=False,
    )
    stream = frame_stream(house)
    agent_seq = 0
    while semantic_map.n_voxels < target and agent_seq < max_frames:
        # Render a batch, then fuse it: interleaving the renderer with the map, its cache and thread
        # traffic would be timed as the map's (see docs/PERFORMANCE.md).
        batch = [next(stream) for _ in range(min(RENDER_BATCH, max_frames - agent_seq))]
        for frame in batch:
            start = time.perf_counter()
            semantic_map.integrate(frame)
            update_ms.append((time.perf_counter() - start) * 1e3)
            if len(kept) < reference_frames:
                kept.append(frame)
            agent_seq += 1
            bar.update(min(semantic_map.n_voxels, target) - bar.n)
            bar.set_postfix(frames=agent_seq, ms=f"{update_ms[-1]:.1f}")
            if semantic_map.n_voxels >= target:
                break
    bar.close()
    # The first frame pays numba's compilation (or cache load): leave it out of the figures.
    steady = np.array(update_ms[1:] or update_ms)

    counts = semantic_map.counts().per_class
    furniture = {s: n for s, n in counts.items() if CATEGORIES[s] not in STRUCTURE}
    semantic_class = max(furniture, key=furniture.get) if furniture else max(counts, key=counts.get)
    all_ms = _median_ms(semantic_map.voxels, query_repeats)
    semantic_ms = _median_ms(lambda: semantic_map.semantic(semantic_class), query_repeats)

    # The store's form of the map: compressed block payloads, and loading them into a fresh map.
    start = time.perf_counter()
    payloads = list(encode_blocks(semantic_map.voxel_state()))
    encode_s = time.perf_counter() - start
    start = time.perf_counter()
    reloaded = SemanticMap(semantic_map.settings)
    max_classes = semantic_map.settings.max_classes
    reloaded.load_voxel_state(decode_blocks(((b, p) for b, p, _ in payloads), max_classes))
    reload_s = time.perf_counter() - start
    payload_bytes = sum(len(p) for _, p, _ in payloads)
    del payloads, reloaded

    reference_ms = fast_same_ms = None
    if kept:
        reference = ReferenceMap(voxel_size_m=voxel_size_m)
        fast = SemanticMap(voxel_size_m=voxel_size_m, free_space="off", depth_edge_ratio=0.0)
        times_reference, times_fast = [], []
        for frame in kept:
            start = time.perf_counter()
            reference.integrate(frame)
            times_reference.append(time.perf_counter() - start)
            start = time.perf_counter()
            fast.integrate(frame)
            times_fast.append(time.perf_counter() - start)
        reference_ms = float(np.mean(times_reference) * 1e3)
        fast_same_ms = float(np.mean(times_fast) * 1e3)

    row = {
        "voxel_size_m": voxel_size_m,
        "target_voxels": target,
        "frames": len(update_ms),
        "voxels": semantic_map.n_voxels,
        "blocks": semantic_map.n_blocks,
        "update_ms_median": float(np.median(steady)),
        "update_ms_p90": float(np.percentile(steady, 90)),
        "all_voxels_query_ms": all_ms,
        "semantic_query_ms": semantic_ms,
        "semantic_query_class": CATEGORIES[semantic_class],
        "semantic_query_voxels": counts.get(semantic_class, 0),
        "map_bytes": semantic_map.nbytes,
        "bytes_per_voxel": semantic_map.nbytes / max(1, semantic_map.n_voxels),
        "block_payload_bytes": payload_bytes,
        "block_payload_bytes_per_voxel": payload_bytes / max(1, semantic_map.n_voxels),
        "encode_blocks_s": encode_s,
        "reload_blocks_s": reload_s,
        "reference_frames": len(kept),
        "reference_ms_per_frame": reference_ms,
        "fast_ms_same_frames": fast_same_ms,
        "reference_ratio": (reference_ms / fast_same_ms) if reference_ms else None,
    }
    return row, semantic_map


def bench_flatness(
    house,
    built: SemanticMap,
    *,
    small_voxels: int,
    large_voxels: int,
    probe_frames: int,
    progress: bool,
    free_space: str = "off",
) -> dict:
    """The same frames integrated into a small and a large map at the same voxel size.

    Both maps first take the stream's first frames (until the small map holds `small_voxels`); the
    large one before that receives shifted copies of `built`'s voxels (a whole apartment each,
    `COPY_SPACING_M` apart) up to `large_voxels`. Then the next `probe_frames` frames are timed in
    both."""
    from tcsm.bench.frames import frame_stream

    voxel_size_m = built.settings.voxel_size_m
    settings = MapSettings(voxel_size_m=voxel_size_m, free_space=free_space, depth_edge_ratio=0.0)
    stream = frame_stream(house)
    warm: list[Frame] = []
    small = SemanticMap(settings)
    while small.n_voxels < small_voxels:
        warm.append(next(stream))
        small.integrate(warm[-1])
    probe = [next(stream) for _ in range(probe_frames)]

    large = SemanticMap(settings)
    cloud = built.voxels()
    shift_voxels = int(round(COPY_SPACING_M / voxel_size_m))
    copies = 0
    with Progress(
        total=large_voxels,
        desc="large map",
        unit="voxel",
        unit_scale=True,
        enabled=progress,
        leave=False,
    ) as bar:
        while large.n_voxels + small.n_voxels < large_voxels:
            copies += 1
            index = cloud.index.copy()
            # beside the stream's apartments, never overlapping
            index[:, 1] += copies * shift_voxels
            take = min(len(index), large_voxels - small.n_voxels - large.n_voxels)
            large.integrate(
                VoxelObservation(
                    voxel_index=index[:take],
                    class_id=cloud.label[:take].copy(),
                    n=np.ones(take, np.uint32),
                    first_confidence=cloud.confidence[:take].astype(np.float64),
                    rest_weighted=np.zeros(take),
                    voxel_size_m=voxel_size_m,
                    rule=built.settings.rule,
                    gamma=built.settings.gamma,
                    agent_id="bench-prefill",
                    agent_seq=copies,
                )
            )
            bar.update(large.n_voxels - bar.n)
    for frame in warm:
        large.integrate(frame)

    def timed(semantic_map: SemanticMap) -> list[float]:
        times = []
        for frame in probe:
            start = time.perf_counter()
            semantic_map.integrate(frame)
            times.append((time.perf_counter() - start) * 1e3)
        return times

    voxels_small_before, voxels_large_before = small.n_voxels, large.n_voxels
    small_ms = timed(small)
    large_ms = timed(large)
    return {
        "voxel_size_m": voxel_size_m,
        "free_space": free_space,
        "probe_frames": probe_frames,
        "small_map_voxels": voxels_small_before,
        "large_map_voxels": voxels_large_before,
        "small_map_update_ms_median": float(np.median(small_ms)),
        "large_map_update_ms_median": float(np.median(large_ms)),
        "ratio": float(np.median(large_ms) / np.median(small_ms)),
    }


def bench_free_space(house, voxel_size_m: float, *, frames: int, progress: bool) -> dict:
    """The update with free space `off` and `decay`, and with a new map's settings (`decay`,
    `depth_edge_ratio`, and the structure classes of its labels), side by side: the stream's frames,
    each integrated into one map of each (each goes first in turn, so none gets the warmer caches),
    the decay map's cost including its free-space image and clearing, the default's the depth-edge
    pass too."""
    from tcsm.agent.sim.scene import CATEGORIES
    from tcsm.bench.frames import frame_stream
    from tcsm.schemas.palette import structure_ids

    # the paper's update; with decay; and a new map's settings (decay, labels dropped at depth
    # edges)
    maps = {
        mode: SemanticMap(
            MapSettings(voxel_size_m=voxel_size_m, free_space=free_space, depth_edge_ratio=ratio)
        )
        for mode, free_space, ratio in (
            ("off", "off", 0.0),
            ("decay", "decay", 0.0),
            ("default", "decay", DEFAULT_DEPTH_EDGE_RATIO),
        )
    }
    times: dict[str, list[float]] = {mode: [] for mode in maps}
    # a new map served with the simulator's labels knows its floor and walls: cross-class free space
    structure = structure_ids(dict(enumerate(CATEGORIES)))
    seen_through = removed = 0
    stream = frame_stream(house)
    done = 0
    with Progress(
        total=frames,
        desc=f"free space {voxel_size_m:.2f} m",
        unit="frame",
        enabled=progress,
        leave=False,
    ) as bar:
        while done < frames:
            batch = [next(stream) for _ in range(min(RENDER_BATCH, frames - done))]
            for frame in batch:
                order = list(maps)[done % 3 :] + list(maps)[: done % 3]  # each goes first in turn
                for mode in order:
                    start = time.perf_counter()
                    result = maps[mode].integrate(
                        frame, structure_class_ids=structure if mode == "default" else ()
                    )
                    times[mode].append((time.perf_counter() - start) * 1e3)
                    if mode == "decay":
                        seen_through += result.voxels_seen_through
                        removed += result.voxels_removed
                done += 1
                bar.update(1)
    # the first frame of each pays numba's compilation (or cache load)
    off_ms, decay_ms, default_ms = (
        float(np.median(times[mode][1:] or times[mode])) for mode in maps
    )
    return {
        "voxel_size_m": voxel_size_m,
        "frames": frames,
        "off_ms_median": off_ms,
        "decay_ms_median": decay_ms,
        "ratio": decay_ms / off_ms,
        "default_ms_median": default_ms,  # decay and depth_edge_ratio, a new map's settings
        "default_ratio": default_ms / off_ms,
        "off_voxels": maps["off"].n_voxels,
        "decay_voxels": maps["decay"].n_voxels,
        "seen_through_per_frame": seen_through / frames,
        "removed_per_frame": removed / frames,
    }


def bench_store(
    house,
    voxel_size_m: float,
    directory: Path,
    *,
    max_frames: int,
    submitters: int = 4,
    progress: bool,
) -> dict:
    """The same stream through the store: durable frames per second (synchronous=FULL, acks after
    the commit, `submitters` threads sending at once), the file's bytes per voxel after the
    closing checkpoint and a VACUUM, and the time to open the file again (load + replay)."""
    import sqlite3
    from concurrent.futures import ThreadPoolExecutor

    from tcsm.agent.sim.scene import CATEGORIES
    from tcsm.bench.frames import frame_stream
    from tcsm.server.store import Store

    target = target_voxels(voxel_size_m)
    path = directory / f"store-{voxel_size_m:.2f}.db"
    for suffix in ("", "-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    store = Store(path)
    store.create_map(
        "bench", MapSettings(voxel_size_m=voxel_size_m, free_space="off", depth_edge_ratio=0.0)
    )
    store.register_labels("bench", list(CATEGORIES))  # ids 0.. in the simulator's class order
    stream = frame_stream(house)
    sent, voxels, ingest_s = 0, 0, 0.0
    store.ingest("bench", next(stream))  # compile and warm up, untimed
    sent = 1
    bar = Progress(
        total=target,
        desc=f"store {voxel_size_m:.2f} m",
        unit="voxel",
        unit_scale=True,
        enabled=progress,
        leave=False,
    )
    with ThreadPoolExecutor(submitters) as pool:
        while voxels < target and sent < max_frames:
            batch = [next(stream) for _ in range(min(RENDER_BATCH, max_frames - sent))]
            start = time.perf_counter()
            list(pool.map(lambda frame: store.ingest("bench", frame), batch))
            ingest_s += time.perf_counter() - start
            sent += len(batch)
            voxels = store.read("bench", lambda m: m.n_voxels)
            bar.update(min(voxels, target) - bar.n)
    bar.close()
    commits = store.commits
    start = time.perf_counter()
    store.close()  # the closing checkpoint
    close_s = time.perf_counter() - start
    connection = sqlite3.connect(path)
    connection.execute("VACUUM")
    connection.execute("PRAGMA wal_checkpoint(TRUNCATE)")  # in WAL mode the VACUUM lands in the WAL
    connection.close()
    file_bytes = sum(
        Path(f"{path}{suffix}").stat().st_size
        for suffix in ("", "-wal")
        if Path(f"{path}{suffix}").exists()
    )
    start = time.perf_counter()
    reopened = Store(path)
    restart_s = time.perf_counter() - start
    reopened_voxels = reopened.read("bench", lambda m: m.n_voxels)
    reopened.close()
    return {
        "voxel_size_m": voxel_size_m,
        "frames": sent,
        "voxels": voxels,
        "commits": commits,
        "durable_frames_per_s": (sent - 1) / ingest_s if ingest_s else None,
        "closing_checkpoint_s": close_s,
        "file_bytes": file_bytes,
        "file_bytes_per_voxel": file_bytes / max(1, voxels),
        "restart_s": restart_s,
        "restart_voxels": reopened_voxels,
        "path": str(path),
    }


def format_table(result: dict) -> str:
    lines = [
        "| voxel | frames | voxels (paper) | update ms median / p90 | all-voxel query ms | "
        "semantic query ms (class, voxels) | map MB | bytes/voxel | block payload bytes/voxel | "
        "encode / reload s | reference ms/frame (x slower) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        reference = (
            f"{row['reference_ms_per_frame']:.0f} ({row['reference_ratio']:.0f}x)"
            if row["reference_ms_per_frame"]
            else "-"
        )
        lines.append(
            f"| {row['voxel_size_m']:.2f} m | {row['frames']} | {row['voxels'] / 1e3:.0f}k "
            f"({row['target_voxels'] / 1e3:.0f}k) | {row['update_ms_median']:.2f} / "
            f"{row['update_ms_p90']:.2f} | "
            f"{row['all_voxels_query_ms']:.2f} | {row['semantic_query_ms']:.2f} "
            f"({row['semantic_query_class']}, "
            f"{row['semantic_query_voxels'] / 1e3:.1f}k) | {row['map_bytes'] / 2**20:.1f} | "
            f"{row['bytes_per_voxel']:.1f} | {row['block_payload_bytes_per_voxel']:.1f} | "
            f"{row['encode_blocks_s']:.2f} / {row['reload_blocks_s']:.2f} | {reference} |"
        )
    if result.get("store"):
        lines += [
            "",
            "| voxel | frames | voxels | durable frames/s (commits) | file bytes/voxel | restart s "
            "(voxels) |",
            "|---|---|---|---|---|---|",
        ]
        for row in result["store"]:
            lines.append(
                f"| {row['voxel_size_m']:.2f} m | {row['frames']} | {row['voxels'] / 1e3:.0f}k | "
                f"{row['durable_frames_per_s']:.0f} ({row['commits']}) | "
                f"{row['file_bytes_per_voxel']:.1f} | "
                f"{row['restart_s']:.2f} ({row['restart_voxels'] / 1e3:.0f}k) |"
            )
    free = result.get("free_space")
    if free:
        lines += [
            "",
            "| free space | voxel | frames | off ms/frame | decay ms/frame (x off) | voxels off / "
            "decay | seen through, removed per frame |",
            "|---|---|---|---|---|---|---|",
        ]
        lines.append(
            f"| side by side | {free['voxel_size_m']:.2f} m | {free['frames']} | "
            f"{free['off_ms_median']:.2f} | {free['decay_ms_median']:.2f} ({free['ratio']:.2f}x) | "
            f"{free['off_voxels'] / 1e3:.0f}k / "
            f"{free['decay_voxels'] / 1e3:.0f}k | {free['seen_through_per_frame']:.0f}, "
            f"{free['removed_per_frame']:.0f} |"
        )
    for flat in (result.get("flatness"), result.get("flatness_decay")):
        if not flat:
            continue
        lines.append("")
        lines.append(
            f"Per-frame cost vs map size at {flat['voxel_size_m']:.2f} m, free space "
            f"{flat['free_space']}: {flat['small_map_update_ms_median']:.2f} ms "
            f"on a {flat['small_map_voxels'] / 1e3:.0f}k-voxel map, "
            f"{flat['large_map_update_ms_median']:.2f} ms on a "
            f"{flat['large_map_voxels'] / 1e6:.2f}M-voxel map (ratio {flat['ratio']:.2f}, "
            f"{flat['probe_frames']} frames)"
        )
    if result.get("resident_bytes"):
        lines.append(
            f"Process resident memory at the end: {result['resident_bytes'] / 2**20:.0f} MiB"
        )
    return "\n".join(lines)

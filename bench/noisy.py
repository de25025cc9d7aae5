"""`tcsm bench --noisy`: readers and checkpoints against the writer on a noisy 2M-voxel map.

The map is built from voxel observations directly (no rendering): a slab of voxels whose labels
are constant over small cubes (a class drawn per cube from many classes, so neighbouring cubes
rarely merge), with a share of voxels relabelled at random (per-voxel noise, which makes the
many tiny components a noisy segmenter leaves) and random confidences (some below the
inventory's threshold). It measures the object query (cold: the first, which builds the
inventory; warm: after a small change), a checkpoint, and the latency of small observations
alone and while a heavy query and a checkpoint run (issue 15, point 4).
"""

from __future__ import annotations

import statistics
import threading
import time
from pathlib import Path

import numpy as np

from tcsm.schemas.voxels import VoxelObservation
from tcsm.server.map_types import MapSettings

SETTINGS = MapSettings(voxel_size_m=0.05, free_space="off", depth_edge_ratio=0.0)
CLASSES = 80
CUBE_VOXELS = 3  # the side of a cluster of one label
NOISE_SHARE = 0.08  # voxels relabelled at random
SLAB_HEIGHT_VOXELS = 40


def noisy_voxels(target_voxels: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index (N, 3) int32, class, confidence of a noisy slab of about `target_voxels` voxels."""
    rng = np.random.default_rng(seed)
    side = max(2, int(round((target_voxels / SLAB_HEIGHT_VOXELS) ** 0.5)))
    grid = (
        np.stack(
            np.meshgrid(
                np.arange(side), np.arange(side), np.arange(SLAB_HEIGHT_VOXELS), indexing="ij"
            ),
            -1,
        )
        .reshape(-1, 3)
        .astype(np.int32)
    )
    cube = grid // CUBE_VOXELS
    cubes = cube.max(axis=0) + 1
    cube_label = rng.integers(0, CLASSES, size=int(np.prod(cubes)), dtype=np.uint16)
    label = cube_label[np.ravel_multi_index(tuple(cube.T), tuple(cubes))]
    noisy = rng.random(len(grid)) < NOISE_SHARE
    label[noisy] = rng.integers(0, CLASSES, size=int(noisy.sum()), dtype=np.uint16)
    confidence = rng.uniform(0.2, 1.0, size=len(grid))
    return grid, label, confidence


def observation(index, label, confidence, agent_id: str, agent_seq: int) -> VoxelObservation:
    return VoxelObservation(
        voxel_index=index,
        class_id=label,
        n=np.ones(len(index), np.uint32),
        first_confidence=confidence,
        rest_weighted=np.zeros(len(index)),
        voxel_size_m=SETTINGS.voxel_size_m,
        rule=SETTINGS.rule,
        gamma=SETTINGS.gamma,
        agent_id=agent_id,
        agent_seq=agent_seq,
    )


def build_noisy_map(
    store, map_id: str, target_voxels: int, *, seed: int = 0, chunk_voxels: int = 200_000
) -> int:
    """Create `map_id` in `store` and fill it with the noisy slab; returns its voxel count."""
    store.create_map(map_id, SETTINGS)
    store.register_labels(map_id, [f"class-{c}" for c in range(CLASSES)])
    index, label, confidence = noisy_voxels(target_voxels, seed)
    for k, start in enumerate(range(0, len(index), chunk_voxels)):
        part = slice(start, start + chunk_voxels)
        store.ingest(
            map_id,
            observation(index[part], label[part], confidence[part], "builder", k),
            timeout_s=600,
        )
    return len(index)


def small_observations(count: int, seed: int, start_seq: int = 0):
    """Small observations (64 voxels) inside the slab: the ingest whose latency is measured."""
    rng = np.random.default_rng(seed)
    for k in range(count):
        corner = rng.integers(0, 100, size=3).astype(np.int32)
        corner[2] = rng.integers(0, SLAB_HEIGHT_VOXELS - 4)
        index = (
            np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3) + corner
        ).astype(np.int32)
        yield observation(
            index,
            rng.integers(0, CLASSES, size=len(index), dtype=np.uint16),
            rng.uniform(0.2, 1.0, size=len(index)),
            "prober",
            start_seq + k,
        )


def ingest_latencies_ms(store, map_id: str, observations) -> list[float]:
    out = []
    for obs in observations:
        start = time.perf_counter()
        store.ingest(map_id, obs, timeout_s=600)
        out.append((time.perf_counter() - start) * 1e3)
    return out


def bench_noisy(
    directory: Path,
    *,
    target_voxels: int = 2_000_000,
    probes: int = 40,
    seed: int = 0,
    progress=print,
) -> dict:
    """Build the map in a fresh store in `directory` and measure; returns the figures."""
    from tcsm.schemas import api
    from tcsm.schemas.codec import encode_answer
    from tcsm.server.service import MapService
    from tcsm.server.store import Store

    path = Path(directory) / "tcsm-bench-noisy.db"
    for suffix in ("", "-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    results: dict = {"target_voxels": target_voxels}
    with Store(path, checkpoint_every_observations=10**9, checkpoint_every_s=10**9) as store:
        start = time.perf_counter()
        results["voxels"] = build_noisy_map(store, "noisy", target_voxels, seed=seed)
        results["build_s"] = time.perf_counter() - start
        progress(f"built {results['voxels']} voxels in {results['build_s']:.1f} s")

        start = time.perf_counter()
        objects, _ = store.live_objects("noisy")
        results["objects"] = len(objects)
        results["objects_cold_ms"] = (time.perf_counter() - start) * 1e3
        progress(f"{len(objects)} objects, first query {results['objects_cold_ms']:.0f} ms")

        start = time.perf_counter()
        store.checkpoint("noisy")
        results["checkpoint_first_s"] = time.perf_counter() - start
        progress(f"first checkpoint (every block) {results['checkpoint_first_s']:.2f} s")

        probe = small_observations(4 * probes + 10, seed + 1)
        ingest_latencies_ms(store, "noisy", [next(probe)])
        start = time.perf_counter()
        store.live_objects("noisy")
        results["objects_after_one_observation_ms"] = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        store.live_objects("noisy")
        results["objects_warm_ms"] = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        store.checkpoint("noisy")
        results["checkpoint_after_one_observation_s"] = time.perf_counter() - start
        # One class after one more small observation (the inventory's update, then that class's
        # listing).
        one_class = objects[0].label
        ingest_latencies_ms(store, "noisy", [next(probe)])
        start = time.perf_counter()
        found, _ = store.live_objects("noisy", one_class)
        results["objects_one_class_after_one_observation_ms"] = (time.perf_counter() - start) * 1e3
        results["objects_one_class"] = len(found)
        store.checkpoint("noisy")
        # The whole listing as the REST route answers it: pydantic models, then the JSON encoding.
        service = MapService(store)
        start = time.perf_counter()
        listing = service.objects("noisy", api.ObjectsQuery())
        results["objects_service_listing_ms"] = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        encoded = encode_answer(listing, as_msgpack=False)  # as tcsm.server.app answers
        results["objects_listing_json_ms"] = (time.perf_counter() - start) * 1e3
        results["objects_listing_json_bytes"] = len(encoded)
        progress(
            f"objects after one observation {results['objects_after_one_observation_ms']:.0f} ms, "
            f"unchanged {results['objects_warm_ms']:.1f} ms, one class ({len(found)} objects) "
            "after one "
            f"{results['objects_one_class_after_one_observation_ms']:.1f} ms; checkpoint after one "
            f"{results['checkpoint_after_one_observation_s']:.3f} s; the whole listing through the "
            f"service {results['objects_service_listing_ms']:.0f} ms + JSON "
            f"{results['objects_listing_json_ms']:.0f} ms ({len(encoded) / 1e6:.1f} MB)"
        )

        alone = ingest_latencies_ms(store, "noisy", [next(probe) for _ in range(probes)])
        results["ingest_alone_median_ms"] = statistics.median(alone)

        # The heavy readers, again and again beside the ingest: the objects (the kept inventory,
        # then at another confidence, from scratch), 3-D line of sight of 300 x 300 pairs across the
        # slab, and checkpoints.
        rng = np.random.default_rng(seed + 2)
        extent_m = (target_voxels / SLAB_HEIGHT_VOXELS) ** 0.5 * SETTINGS.voxel_size_m
        corner_W = np.array([extent_m, extent_m, SLAB_HEIGHT_VOXELS * SETTINGS.voxel_size_m])
        los = api.LosRequest(
            dims="3d",
            origins=(rng.uniform(0.0, 1.0, (300, 3)) * corner_W).tolist(),
            targets=(rng.uniform(0.0, 1.0, (300, 3)) * corner_W).tolist(),
        )
        stop = threading.Event()
        heavy = {"objects": 0, "los": 0, "checkpoints": 0}

        def loop(name, work):
            while not stop.is_set():
                work()
                heavy[name] += 1

        works = {
            "objects": lambda: (
                store.live_objects("noisy"),
                store.live_objects("noisy", min_confidence=0.5),
            ),
            "los": lambda: service.los("noisy", los),
            "checkpoints": lambda: store.checkpoint("noisy"),
        }
        threads = [threading.Thread(target=loop, args=item) for item in works.items()]
        for thread in threads:
            thread.start()
        time.sleep(0.5)
        try:
            during = []
            for obs in [next(probe) for _ in range(probes)]:
                during += ingest_latencies_ms(store, "noisy", [obs])
                time.sleep(0.05)  # spread the probes over the readers' work
        finally:
            stop.set()
            for thread in threads:
                thread.join()
        results["ingest_during_heavy_median_ms"] = statistics.median(during)
        results["ingest_during_heavy_max_ms"] = max(during)
        results["heavy_runs"] = heavy
        results["ingest_ratio"] = (
            results["ingest_during_heavy_median_ms"] / results["ingest_alone_median_ms"]
        )
        progress(
            f"ingest median alone {results['ingest_alone_median_ms']:.1f} ms, during heavy readers "
            f"{results['ingest_during_heavy_median_ms']:.1f} ms (x{results['ingest_ratio']:.1f}); "
            f"{heavy}"
        )
    for suffix in ("", "-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    return results

"""`tcsm bench --http`: the REST service's figures over loopback, against a real `tcsm serve`.

It starts `tcsm serve` on a free loopback port with a fresh database (synchronous=FULL), streams
the benchmark's frames (`tcsm.bench.frames`) as msgpack until the 0.05 m map holds the
paper's 188k voxels, timing each frame from request to acknowledgement; then times the planner's
queries on that map (semantic cloud, all voxels, layers of a 20 m x 20 m box, a viewshed), each
answered as msgpack and decoded; then four clients posting at once, for sustained acknowledged
frames per second. Each frame is also ingested into a `Store` in the bench's own process right
after its post (the durable ingest without the transport: reduce, log, fsync, apply), and the
ratio of the two medians is the transport's cost. Frames travel as a robot sends them: depth in
uint16 millimetres, labels uint16, confidences uint8 (1.47 MiB a frame at 640x480); they are
rendered and encoded before the clock starts.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from tcsm.client.local import LocalServer
from tcsm.client.progress import Progress
from tcsm.schemas.codec import packb, unpackb
from tcsm.schemas.frame import Frame

MSGPACK = {"content-type": "application/msgpack", "accept": "application/msgpack"}


def _compact(frame: Frame, agent_id: str, agent_seq: int) -> bytes:
    """The frame's msgpack body with uint16 mm depth and uint8 confidences."""
    depth_mm = np.clip(np.nan_to_num(frame.depth_m() * 1000.0), 0, 65535).round().astype(np.uint16)
    confidences = np.clip(frame.confidences_float() * 255.0, 0, 255).round().astype(np.uint8)
    compact = Frame(
        depth=depth_mm,
        labels=frame.labels,
        confidences=confidences,
        intrinsics=frame.intrinsics,
        T_W_S=frame.T_W_S,
        agent_id=agent_id,
        agent_seq=agent_seq,
        stamp_s=frame.stamp_s,
        min_depth_m=frame.min_depth_m,
        max_depth_m=frame.max_depth_m,
    )
    return packb(compact.to_wire())


def _stats_ms(times_s: list[float]) -> dict:
    ms = np.asarray(times_s) * 1e3
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)), "n": len(ms)}


def latency_row(figure: str, stats: dict, *more: str) -> str:
    """A markdown table row: the figure, its median and p90 ms (from `_stats_ms`), more cells."""
    return "".join(
        [
            f"| {figure} | {stats['median_ms']:.2f} | {stats['p90_ms']:.2f} |",
            *(f" {m} |" for m in more),
        ]
    )


def _timed(client, method: str, path: str, repeats: int, **kwargs) -> tuple[dict, dict]:
    """Median and p90 of request -> decoded msgpack answer, after one untimed warm-up call."""
    answer = None
    times = []
    headers = {"accept": "application/msgpack", **kwargs.pop("headers", {})}
    for k in range(repeats + 1):
        start = time.perf_counter()
        response = client.request(method, path, headers=headers, **kwargs)
        if response.status_code != 200:
            raise RuntimeError(f"{method} {path}: {response.status_code} {response.text}")
        answer = unpackb(response.content)
        if k:
            times.append(time.perf_counter() - start)
    return _stats_ms(times), answer


def start_server(path: Path, *flags: str) -> LocalServer:
    """`tcsm serve` in a child process on a fresh database and a free port, once it answers
    /healthz."""
    for suffix in ("", "-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    return LocalServer(path, *flags, capture_output=False)


def at_once(clients: int, work) -> float:
    """Run work(c) for c in range(clients) in threads released together; the seconds until all end
    (the first failure is raised)."""
    barrier = threading.Barrier(clients + 1)
    failures: list[BaseException] = []

    def run(c: int) -> None:
        try:
            work(c, barrier)
        except BaseException as error:  # noqa: BLE001 - raised below
            failures.append(error)
            barrier.abort()

    threads = [threading.Thread(target=run, args=(c,)) for c in range(clients)]
    for thread in threads:
        thread.start()
    try:
        barrier.wait()
    except threading.BrokenBarrierError:
        pass  # a worker failed before the start: its error is raised below
    start = time.perf_counter()
    for thread in threads:
        thread.join()
    if failures:
        raise failures[0]
    return time.perf_counter() - start


def bench_http(
    house,
    directory: Path,
    *,
    voxel_size_m: float = 0.05,
    target_voxels: int = 188_000,
    max_frames: int = 800,
    query_repeats: int = 20,
    clients: int = 4,
    concurrent_frames: int = 160,
    progress: bool = False,
) -> dict:
    import httpx

    from tcsm.agent.sim.scene import CATEGORIES, STRUCTURE
    from tcsm.bench.frames import frame_stream
    from tcsm.bench.map import RENDER_BATCH
    from tcsm.schemas.voxels import observation_from_wire
    from tcsm.server.map_types import MapSettings
    from tcsm.server.store import Store

    server = start_server(directory / "http-bench.db")
    url = server.url
    # The same frames ingested in this process, each right after its post: the durable ingest
    # (reduce, log, fsync, apply) without the transport, alternated with it against the noise.
    (directory / "in-process-bench.db").unlink(missing_ok=True)
    local = Store(directory / "in-process-bench.db")
    local_times = []
    try:
        local.create_map("bench", MapSettings(voxel_size_m=voxel_size_m))
        local.register_labels("bench", list(CATEGORIES))
        with httpx.Client(base_url=url, timeout=60.0) as client:
            client.post(
                "/v1/maps", json={"id": "bench", "voxel_size_m": voxel_size_m}
            ).raise_for_status()
            ids = client.post("/v1/maps/bench/labels", json={"names": list(CATEGORIES)}).json()[
                "labels"
            ]
            assert [ids[str(i)] for i in range(len(CATEGORIES))] == list(CATEGORIES)

            # 1. One client: request -> acknowledgement per frame, until the map holds the target.
            stream = frame_stream(house)
            sent, voxels, ack_times, phases = 0, 0, [], []
            bar = Progress(
                total=target_voxels,
                desc="http ingest",
                unit="voxel",
                unit_scale=True,
                enabled=progress,
                leave=False,
            )
            while voxels < target_voxels and sent < max_frames:
                bodies = [
                    _compact(next(stream), "bench", sent + i)
                    for i in range(min(RENDER_BATCH, max_frames - sent))
                ]
                for body in bodies:
                    start = time.perf_counter()
                    response = client.post(
                        "/v1/maps/bench/observations", content=body, headers=MSGPACK
                    )
                    response.raise_for_status()
                    ack_times.append(time.perf_counter() - start)
                    phases.append(
                        [
                            float(p.split("dur=")[1])
                            for p in response.headers["server-timing"].split(",")
                        ]
                    )
                    frame = observation_from_wire(unpackb(body))  # as the server receives it
                    start = time.perf_counter()
                    local.ingest("bench", frame)
                    local_times.append(time.perf_counter() - start)
                sent += len(bodies)
                voxels = client.get("/v1/maps/bench").json()["voxels"]
                bar.update(min(voxels, target_voxels) - bar.n)
            bar.close()
            ingest = _stats_ms(ack_times[1:])  # the first frame compiles the server's kernels
            ingest["in_process"] = _stats_ms(local_times[1:])
            ingest["ratio_to_in_process"] = ingest["median_ms"] / ingest["in_process"]["median_ms"]
            ingest["server_median_ms"] = dict(
                zip(
                    ("receive", "reduce", "commit"),
                    np.median(np.array(phases[1:]), axis=0).tolist(),
                    strict=True,
                )
            )

            # 2. Queries on that map, once its checkpoint is written (a checkpoint of 188k voxels
            # takes the writer a second and a core; the queries are timed apart from it).
            info = client.post("/v1/maps/bench/checkpoint").json()
            furniture = {k: v for k, v in info["per_class"].items() if k not in STRUCTURE}
            semantic_class = max(furniture, key=furniture.get)
            semantic, cloud = _timed(
                client,
                "GET",
                "/v1/maps/bench/semantic",
                query_repeats,
                params={"label": semantic_class},
            )
            all_voxels, everything = _timed(client, "GET", "/v1/maps/bench/voxels", query_repeats)
            centre = (
                everything["index"][:, :2].min(axis=0) + everything["index"][:, :2].max(axis=0)
            ) / 2
            centre_W = (centre + 0.5) * voxel_size_m
            box = ",".join(f"{v:.3f}" for v in (*(centre_W - 10.0), *(centre_W + 10.0)))
            layers, layer_answer = _timed(
                client,
                "GET",
                "/v1/maps/bench/layers",
                query_repeats,
                params={"box": box, "agent": f"{centre_W[0]:.3f},{centre_W[1]:.3f}"},
            )
            objects = client.get("/v1/maps/bench/objects", params={"label": semantic_class}).json()[
                "objects"
            ]
            target = objects[0]
            in_object = np.all(
                (cloud["points_W"] >= np.asarray(target["bbox_min_W"], np.float32))
                & (cloud["points_W"] <= np.asarray(target["bbox_max_W"], np.float32)),
                axis=1,
            )
            targets = cloud["points_W"][in_object]  # the largest object's points, sent as an array
            viewshed, shed = _timed(
                client,
                "POST",
                "/v1/maps/bench/los",
                query_repeats,
                content=packb({"form": "viewshed", "targets": targets, "range_m": 3.0}),
                headers={"content-type": "application/msgpack"},
            )

        # 3. Several clients at once, each its own connection and agent.
        per_client = concurrent_frames // clients
        bodies = [
            [_compact(next(stream), f"client-{c}", k) for k in range(per_client)]
            for c in range(clients)
        ]

        def post_all(c: int, barrier: threading.Barrier) -> None:
            with httpx.Client(base_url=url, timeout=60.0) as own:
                barrier.wait()
                for body in bodies[c]:
                    own.post(
                        "/v1/maps/bench/observations", content=body, headers=MSGPACK
                    ).raise_for_status()

        concurrent_s = at_once(clients, post_all)
    finally:
        local.close()
        server.stop(timeout_s=60)
    return {
        "voxel_size_m": voxel_size_m,
        "frames": sent,
        "voxels": voxels,
        "frame_body_bytes": len(bodies[0][0]),
        "ingest_ack": ingest,
        "semantic": {**semantic, "class": semantic_class, "voxels": int(cloud["count"])},
        "all_voxels": {**all_voxels, "voxels": int(everything["count"])},
        "layers_20m": {**layers, "cells": int(np.prod(layer_answer["grid"]["shape"]))},
        "viewshed": {
            **viewshed,
            "targets": len(targets),
            "range_m": 3.0,
            "visible_cells": int(shed["visible"].sum()),
        },
        "concurrent": {
            "clients": clients,
            "frames": per_client * clients,
            "seconds": concurrent_s,
            "acknowledged_frames_per_s": per_client * clients / concurrent_s,
        },
        "path": str(directory / "http-bench.db"),
    }


def format_http(row: dict) -> str:
    lines = ["| figure | median ms | p90 ms | size |", "|---|---|---|---|"]
    lines.append(
        latency_row(
            "frame ingested and acknowledged",
            row["ingest_ack"],
            f"{row['frames']} frames of {row['frame_body_bytes'] / 2**20:.2f} MiB",
        )
    )
    server = row["ingest_ack"]["server_median_ms"]
    lines.append(
        f"| of which in the server: receive, reduce, commit | {server['receive']:.2f}, "
        f"{server['reduce']:.2f}, {server['commit']:.2f} | | median of each |"
    )
    lines.append(
        latency_row(
            "the same frame ingested durably in-process",
            row["ingest_ack"]["in_process"],
            f"REST takes {row['ingest_ack']['ratio_to_in_process']:.2f}x",
        )
    )
    lines.append(
        latency_row(
            f"semantic point cloud ({row['semantic']['class']})",
            row["semantic"],
            f"{row['semantic']['voxels']} voxels",
        )
    )
    lines.append(
        latency_row("all voxels", row["all_voxels"], f"{row['all_voxels']['voxels']} voxels")
    )
    lines.append(
        latency_row("layers, 20 m x 20 m", row["layers_20m"], f"{row['layers_20m']['cells']} cells")
    )
    lines.append(
        latency_row(
            f"viewshed, {row['viewshed']['range_m']} m",
            row["viewshed"],
            f"{row['viewshed']['targets']} targets",
        )
    )
    c = row["concurrent"]
    lines.append(
        f"\n{c['clients']} clients at once: {c['acknowledged_frames_per_s']:.0f} acknowledged "
        f"frames/s ({c['frames']} frames in {c['seconds']:.2f} s)"
    )
    return "\n".join(lines)

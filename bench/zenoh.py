"""`tcsm bench --zenoh`: the bus's figures, against a real `tcsm serve` with zenoh on loopback.

The bench starts `tcsm serve` (REST and zenoh, a fresh database, synchronous=FULL) and, in its
own process, a zenoh client session and a subscriber to the map's deltas. It posts voxel
observations (each the reduction of one 640x480 bench frame, made before the clock starts) one
at a time through the acknowledged ingest, and times from each acknowledgement to the delta
that covers its seq; then four clients ingest at once (voxel observations per second); then the
same queries over zenoh and over REST (stats, semantic cloud, layers of a 10 m box), p50 each.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from tcsm.client.progress import Progress
from tcsm.schemas.codec import packb, unpackb


def bench_zenoh(
    house,
    directory: Path,
    *,
    frames: int = 200,
    clients: int = 4,
    query_repeats: int = 30,
    progress: bool = False,
) -> dict:
    import httpx
    import zenoh

    from tcsm.agent.sim.scene import CATEGORIES, STRUCTURE
    from tcsm.bench.frames import frame_stream
    from tcsm.bench.http import _stats_ms, at_once, start_server
    from tcsm.client.local import free_port
    from tcsm.schemas import keys
    from tcsm.schemas.zenoh_config import zenoh_config
    from tcsm.server.map_types import MapSettings
    from tcsm.server.reduction import reduce_frame

    path = directory / "zenoh-bench.db"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = MapSettings(voxel_size_m=0.05)
    stream = frame_stream(house)
    bar = Progress(
        total=frames + clients * (frames // clients),
        desc="reducing frames",
        enabled=progress,
        leave=False,
    )
    bodies = []
    for k in range(frames + clients * (frames // clients)):
        agent = "bench" if k < frames else f"client-{(k - frames) % clients}"
        bodies.append(
            (
                agent,
                packb(
                    reduce_frame(next(stream), settings).to_wire()
                    | {"agent_id": agent, "agent_seq": k}
                ),
            )
        )
        bar.update()
    bar.close()
    server = start_server(path, "--zenoh-listen", endpoint)
    try:
        session = zenoh.open(zenoh_config("client", connect=[endpoint]))
        with httpx.Client(
            base_url=server.url, timeout=60, headers={"accept": "application/msgpack"}
        ) as rest:
            _get(session, keys.admin("bench", "create"), payload=packb({"voxel_size_m": 0.05}))
            _get(session, keys.admin("bench", "labels"), payload=packb({"names": list(CATEGORIES)}))
            arrived: dict[int, float] = {}
            arrival = threading.Condition()

            def on_delta(sample) -> None:
                stamp = time.perf_counter()
                delta = unpackb(sample.payload.to_bytes())
                with arrival:
                    for seq in range(int(delta["seq_from"]), int(delta["seq_to"]) + 1):
                        arrived[seq] = stamp
                    arrival.notify_all()

            subscriber = session.declare_subscriber(keys.delta("bench"), on_delta)
            time.sleep(0.5)  # let the subscription reach the server

            # 1. Acknowledgement -> delta, one observation at a time.
            acked: dict[int, float] = {}
            ack_times = []
            for _, body in bodies[:frames]:
                start = time.perf_counter()
                (reply,) = list(
                    session.get(
                        zenoh.Selector(keys.ingest("bench"), {"accept": "msgpack"}),
                        payload=body,
                        timeout=60,
                    )
                )
                stamp = time.perf_counter()
                seq = unpackb(reply.ok.payload.to_bytes())["seq"]
                acked[seq] = stamp
                ack_times.append(stamp - start)
                with arrival:
                    arrival.wait_for(lambda s=seq: s in arrived, timeout=10)
            latencies = [arrived[s] - acked[s] for s in acked if s in arrived]
            subscriber.undeclare()

            # 2. Several clients at once.
            per_client = frames // clients
            groups = [[b for a, b in bodies[frames:] if a == f"client-{c}"] for c in range(clients)]

            def post_all(c: int, barrier: threading.Barrier) -> None:
                own = zenoh.open(zenoh_config("client", connect=[endpoint]))
                try:
                    barrier.wait()
                    for body in groups[c]:
                        _get(own, keys.ingest("bench"), payload=body)
                finally:
                    own.close()

            concurrent_s = at_once(clients, post_all)

            # 3. The same queries over both transports, after a checkpoint.
            _get(session, keys.admin("bench", "checkpoint"))
            info = _get(session, keys.query("bench", "stats"))
            furniture = {k: v for k, v in info["per_class"].items() if k not in STRUCTURE}
            label = max(furniture, key=furniture.get)
            snapshot = _get(session, keys.query("bench", "snapshot"))
            centre = (
                (snapshot["index"][:, :2].min(axis=0) + snapshot["index"][:, :2].max(axis=0))
                / 2
                * 0.05
            )
            box = ",".join(f"{v:.3f}" for v in (*(centre - 5.0), *(centre + 5.0)))
            queries = {
                "stats": ("stats", "", {}),
                "semantic": ("semantic", "/semantic", {"label": label}),
                "layers_10m": ("layers", "/layers", {"box": box}),
            }
            compared = {}
            for name, (query, route, params) in queries.items():
                calls = {
                    "zenoh": lambda q=query, p=params: _get(session, keys.query("bench", q), p),
                    "rest": lambda r=route, p=params: unpackb(
                        rest.get(f"/v1/maps/bench{r}", params=p).content
                    ),
                }
                for transport, call in calls.items():
                    call()
                    times = []
                    for _ in range(query_repeats):
                        t = time.perf_counter()
                        call()
                        times.append(time.perf_counter() - t)
                    compared.setdefault(name, {})[transport] = _stats_ms(times)
        session.close()
    finally:
        server.stop(timeout_s=60)
    return {
        "voxel_size_m": 0.05,
        "observations": frames,
        "voxels": info["voxels"],
        "observation_body_bytes": int(np.median([len(b) for _, b in bodies])),
        "ingest_ack": _stats_ms(ack_times[1:]),
        "ack_to_delta": _stats_ms(latencies[1:]),
        "concurrent": {
            "clients": clients,
            "observations": per_client * clients,
            "seconds": concurrent_s,
            "acknowledged_observations_per_s": per_client * clients / concurrent_s,
        },
        "queries": compared,
        "semantic_class": label,
        "path": str(path),
    }


def _get(session, key: str, params: dict | None = None, payload: bytes | None = None):
    """One query's decoded msgpack answer; RuntimeError with the server's message on an error."""
    import zenoh

    options = {"timeout": 60} | ({"payload": payload} if payload is not None else {})
    replies = list(
        session.get(zenoh.Selector(key, {"accept": "msgpack", **(params or {})}), **options)
    )
    if not replies:
        raise RuntimeError(f"no reply to {key}")
    if replies[0].err is not None:
        raise RuntimeError(replies[0].err.payload.to_bytes().decode())
    return unpackb(replies[0].ok.payload.to_bytes())


def format_zenoh(row: dict) -> str:
    from tcsm.bench.http import latency_row

    lines = [
        f"voxel observations of {row['observation_body_bytes'] / 1024:.0f} KiB (median), "
        f"{row['observations']} posted one at a time, map of {row['voxels']} voxels at the end",
        "",
        "| figure | median ms | p90 ms |",
        "|---|---|---|",
        latency_row("ingest acknowledged over zenoh", row["ingest_ack"]),
        latency_row("acknowledgement -> delta received", row["ack_to_delta"]),
    ]
    for name, by in row["queries"].items():
        lines.append(
            f"| {name}: zenoh / REST | {by['zenoh']['median_ms']:.2f} / "
            f"{by['rest']['median_ms']:.2f} | "
            f"{by['zenoh']['p90_ms']:.2f} / {by['rest']['p90_ms']:.2f} |"
        )
    c = row["concurrent"]
    lines.append(
        f"\n{c['clients']} clients at once over zenoh: {c['acknowledged_observations_per_s']:.0f} "
        f"acknowledged voxel observations/s ({c['observations']} in {c['seconds']:.2f} s)"
    )
    return "\n".join(lines)

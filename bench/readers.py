"""`tcsm bench --readers`: ingest latency while eight clients ask for the heaviest queries allowed.

Issue 31's target: on a 4M-voxel map (the noisy slab of `tcsm.bench.noisy`, built from voxel
observations), ingest p50 within 3x of idle while 8 clients ask for the largest layers and
topdown allowed, over REST and zenoh at once. A real `tcsm serve` with its zenoh bus on loopback;
four REST readers (two topdowns of the whole map, two layers of its whole extent) and four zenoh
readers (layers of the whole extent) ask again as soon as they are answered; small observations
(64 voxels) are acknowledged meanwhile, alternately over REST and over zenoh. The server runs
twice on the same database: without admission (`max_voxels_in_flight` beyond any cost) and with
its default, so the figure shows what admission by cost changes.
"""

from __future__ import annotations

import statistics
import threading
import time
from pathlib import Path

import numpy as np

from tcsm.bench.http import start_server
from tcsm.bench.noisy import CLASSES, SETTINGS, noisy_voxels, observation, small_observations
from tcsm.client import MapClient, TcsmError
from tcsm.client.local import free_port
from tcsm.client.progress import Progress

MAP_ID = "readers"
NO_ADMISSION = 10**15  # max_voxels_in_flight beyond any map's cost
PROBE_GAP_S = 0.5


def _build(
    client: MapClient, target_voxels: int, seed: int, chunk_voxels: int = 400_000
) -> tuple[int, float]:
    """The noisy slab through REST; (voxels, the slab's side in metres)."""
    client.create_map(
        MAP_ID, voxel_size_m=SETTINGS.voxel_size_m, free_space="off", depth_edge_ratio=0.0
    )
    client.register_labels(MAP_ID, [f"class-{c}" for c in range(CLASSES)])
    index, label, confidence = noisy_voxels(target_voxels, seed)
    with Progress(total=len(index), desc="building the map", unit="voxel") as bar:
        for k, start in enumerate(range(0, len(index), chunk_voxels)):
            part = slice(start, start + chunk_voxels)
            client.post_observation(
                MAP_ID, observation(index[part], label[part], confidence[part], "builder", k)
            )
            bar.update(len(index[part]))
    side_m = float(index[:, :2].max() + 1) * SETTINGS.voxel_size_m
    return len(index), side_m


class _Readers:
    """Eight clients asking for the heaviest queries, each again as soon as it is answered."""

    def __init__(self, url: str, endpoint: str, side_m: float) -> None:
        self.stop = threading.Event()
        self.outcomes: dict[str, dict[str, int]] = {}
        self.lock = threading.Lock()
        box = f"0,0,{side_m:.3f},{side_m:.3f}"
        jobs = [
            ("rest topdown", "http", "topdown", {}),
            ("rest topdown", "http", "topdown", {}),
            ("rest layers", "http", "layers", {"box": box}),
            ("rest layers", "http", "layers", {"box": box}),
        ]
        jobs += [("zenoh layers", "zenoh", "layers", {"box": box})] * 4
        self.threads = [
            threading.Thread(target=self._ask, args=(job, url, endpoint), daemon=True)
            for job in jobs
        ]

    def _ask(self, job, url: str, endpoint: str) -> None:
        name, transport, operation, params = job
        client = (
            MapClient.http(url, timeout_s=120, retries=0)
            if transport == "http"
            else MapClient.zenoh(connect=[endpoint], timeout_s=120, retries=0)
        )
        with client:
            deadline = time.monotonic() + 600  # bounded, whatever happens
            while not self.stop.is_set() and time.monotonic() < deadline:
                try:
                    client.transport.call(operation, MAP_ID, params=params)
                    outcome = "ok"
                except TcsmError as error:
                    outcome = str(error.status)
                    if error.status == 503:
                        time.sleep(0.2)  # as a client told Retry-After would, briefly
                with self.lock:
                    counts = self.outcomes.setdefault(name, {})
                    counts[outcome] = counts.get(outcome, 0) + 1

    def __enter__(self) -> _Readers:
        for thread in self.threads:
            thread.start()
        time.sleep(2.0)  # every reader in its stride
        with self.lock:
            self.outcomes.clear()  # counted from here: while the probes run
        self.started = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        with self.lock:
            self.seconds = time.perf_counter() - self.started
            self.counted = {who: dict(counts) for who, counts in self.outcomes.items()}
        self.stop.set()
        for thread in self.threads:
            thread.join(150)


def _probe(http: MapClient, bus: MapClient, observations, count: int) -> dict[str, list[float]]:
    """Acknowledged small observations, alternately over REST and zenoh: their latencies in ms."""
    latencies: dict[str, list[float]] = {"rest": [], "zenoh": []}
    for k in range(count):
        name, client = ("rest", http) if k % 2 == 0 else ("zenoh", bus)
        obs = next(observations)
        start = time.perf_counter()
        client.post_observation(MAP_ID, obs)
        latencies[name].append((time.perf_counter() - start) * 1e3)
        time.sleep(PROBE_GAP_S)  # a robot's pace, the same idle and loaded
    return latencies


def _summary(latencies: list[float]) -> dict:
    return {
        "p50_ms": statistics.median(latencies),
        "p90_ms": float(np.percentile(latencies, 90)),
        "max_ms": max(latencies),
        "n": len(latencies),
    }


def bench_readers(
    directory: Path,
    *,
    target_voxels: int = 4_000_000,
    probes: int = 40,
    seed: int = 0,
    max_voxels_in_flight: int | None = None,
) -> dict:
    """Both runs' figures; `max_voxels_in_flight` replaces the server's default in the second."""
    db = directory / "readers.db"
    observations = small_observations(10 * probes, seed + 1)
    row: dict = {"runs": []}
    for admission in (False, True):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        flags = ["--zenoh-listen", endpoint]
        if not admission or max_voxels_in_flight is not None:
            flags += [
                "--max-voxels-in-flight",
                str(max_voxels_in_flight if admission else NO_ADMISSION),
            ]
        # the first builds the map on a fresh database; the second serves the same one
        server = _restart(db, *flags) if admission else start_server(db, *flags)
        try:
            with (
                MapClient.http(server.url, timeout_s=600) as http,
                MapClient.zenoh(connect=[endpoint], timeout_s=120) as bus,
            ):
                if not admission:
                    row["voxels"], row["side_m"] = _build(http, target_voxels, seed)
                    # the second server loads it, not the log
                    http.transport.call("checkpoint", MAP_ID)
                idle = _probe(http, bus, observations, probes)
                with _Readers(server.url, endpoint, row["side_m"]) as readers:
                    loaded = _probe(http, bus, observations, probes)
                answered = sum(c.get("ok", 0) for c in readers.counted.values())
                refused = sum(c.get("503", 0) for c in readers.counted.values())
                run = {
                    "admission": admission,
                    "outcomes": readers.counted,
                    "seconds": readers.seconds,
                    "answered_per_s": answered / readers.seconds,
                    "refused_per_s": refused / readers.seconds,
                }
                for name in ("rest", "zenoh"):
                    run[f"{name} idle"] = _summary(idle[name])
                    run[f"{name} loaded"] = _summary(loaded[name])
                    run[f"{name} ratio"] = (
                        run[f"{name} loaded"]["p50_ms"] / run[f"{name} idle"]["p50_ms"]
                    )
                row["runs"].append(run)
        finally:
            server.stop()
    return row


def _restart(db: Path, *flags: str):
    """`tcsm serve` again on the same database (start_server would start a fresh one)."""
    from tcsm.client.local import LocalServer

    return LocalServer(db, *flags, capture_output=False, startup_timeout_s=600)


def format_readers(row: dict) -> str:
    lines = [
        f"ingest of 64-voxel observations on a {row['voxels']:,}-voxel map while 8 clients ask for "
        "the heaviest "
        "queries (4 over REST: 2 topdown, 2 layers of the whole map; 4 layers over zenoh)",
        "",
        "| admission | transport | idle p50 ms | loaded p50 ms | loaded p90 ms | ratio | readers' "
        "answers/s | readers' 503s/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for run in row["runs"]:
        for name in ("rest", "zenoh"):
            lines.append(
                f"| {'on' if run['admission'] else 'off'} | {name} | "
                f"{run[f'{name} idle']['p50_ms']:.1f} | "
                f"{run[f'{name} loaded']['p50_ms']:.1f} | {run[f'{name} loaded']['p90_ms']:.1f} | "
                f"{run[f'{name} ratio']:.2f}x | {run['answered_per_s']:.1f} | "
                f"{run['refused_per_s']:.1f} |"
            )
    lines.append("")
    for run in row["runs"]:
        lines.append(
            f"admission {'on' if run['admission'] else 'off'}, over {run['seconds']:.1f} s: "
            + "; ".join(
                f"{who}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
                for who, counts in sorted(run["outcomes"].items())
            )
        )
    return "\n".join(lines)

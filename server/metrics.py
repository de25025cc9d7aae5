"""The server's Prometheus metrics (`/metrics`), one registry per app so tests can run several."""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)

from tcsm.server.store import Store

LATENCY_BUCKETS_S = (
    0.001,
    0.002,
    0.005,
    0.01,
    0.015,
    0.02,
    0.03,
    0.05,
    0.1,
    0.2,
    0.5,
    1.0,
    2.0,
    5.0,
)
RATE_WINDOW_S = 10.0
RECENT = 200


class ObservationRate:
    """Observations per second per map over the last RATE_WINDOW_S seconds."""

    def __init__(self) -> None:
        self._stamps: dict[str, collections.deque] = collections.defaultdict(collections.deque)
        self._lock = threading.Lock()

    def add(self, map_id: str) -> None:
        now = time.monotonic()
        with self._lock:
            stamps = self._stamps[map_id]
            stamps.append(now)
            self._trim(stamps, now)

    def per_second(self, map_id: str) -> float:
        now = time.monotonic()
        with self._lock:
            stamps = self._stamps.get(map_id)
            if not stamps:
                return 0.0
            self._trim(stamps, now)
            return len(stamps) / RATE_WINDOW_S

    @staticmethod
    def _trim(stamps: collections.deque, now: float) -> None:
        while stamps and stamps[0] < now - RATE_WINDOW_S:
            stamps.popleft()


class _MapCollector:
    """Per-map gauges read from the store at scrape time."""

    def __init__(self, store: Store, rate: ObservationRate) -> None:
        self.store = store
        self.rate = rate

    def collect(self):
        voxels = GaugeMetricFamily("tcsm_voxels", "voxels in the map", labels=["map"])
        seq = GaugeMetricFamily("tcsm_seq", "the map's last seq", labels=["map"])
        depth = GaugeMetricFamily(
            "tcsm_queue_depth", "observations queued, not yet committed", labels=["map"]
        )
        rate = GaugeMetricFamily(
            "tcsm_observations_per_second",
            f"observations acknowledged per second over the last {RATE_WINDOW_S:.0f} s",
            labels=["map"],
        )
        for map_id in self.store.map_ids():
            try:
                n, s = self.store.read(map_id, lambda m: (m.n_voxels, m.seq))
            except KeyError:
                continue  # deleted while we looked
            voxels.add_metric([map_id], n)
            seq.add_metric([map_id], s)
            depth.add_metric([map_id], self.store.queue_depth(map_id))
            rate.add_metric([map_id], self.rate.per_second(map_id))
        yield from (voxels, seq, depth, rate)


class _StageCollector:
    """Where ingests spend their time, summed since the server started: decoding and reducing a
    payload and waiting for the writer (every transport's, `MapService.ingest_stages`), and the
    writer's logging, commit (the fsync) and apply of its batches (`Store.writer_stages`). Two
    scrapes apart, their differences over the observations' give each stage's mean."""

    def __init__(self, store: Store, ingest_stages: Callable[[], tuple[dict, int]]) -> None:
        self.store = store
        self.ingest_stages = ingest_stages

    def collect(self):
        stages, ingests = self.ingest_stages()
        service = CounterMetricFamily(
            "tcsm_ingest_stage_seconds",
            "seconds ingests spent per stage: reduce (decode, validate, reduce), wait (the writer)",
            labels=["stage"],
        )
        for stage, seconds in stages.items():
            service.add_metric([stage], seconds)
        count = CounterMetricFamily("tcsm_ingests", "ingests answered by the service")
        count.add_metric([], ingests)
        writer_seconds, logged = self.store.writer_stages()
        writer = CounterMetricFamily(
            "tcsm_writer_seconds",
            "seconds the writer spent on ingest batches: log, commit (the fsync), apply",
            labels=["stage"],
        )
        for stage, seconds in writer_seconds.items():
            writer.add_metric([stage], seconds)
        observations = CounterMetricFamily(
            "tcsm_writer_observations", "observations the writer logged"
        )
        observations.add_metric([], logged)
        commits = CounterMetricFamily(
            "tcsm_writer_commits",
            "the writer's ingest transactions (group commit: a batch's observations share one)",
        )
        commits.add_metric([], self.store.commits)
        bounds, counts = self.store.commit_durations()
        cumulative = np.cumsum(counts).tolist()
        durations = HistogramMetricFamily(
            "tcsm_writer_commit_seconds",
            "how long the writer's ingest commits took (the fsync): every acknowledgement waits "
            "for one, so a disk that stalls now and then shows in the top buckets",
        )
        durations.add_metric(
            [],
            [(repr(b), c) for b, c in zip(bounds, cumulative[:-1], strict=True)]
            + [("+Inf", cumulative[-1])],
            sum_value=writer_seconds["commit"],
        )
        yield from (service, count, writer, observations, commits, durations)


class _Covered:
    """A registry's metrics with the samples labelled with an uncovered map left out."""

    def __init__(self, registry: CollectorRegistry, covers: Callable[[str], bool]) -> None:
        self.registry = registry
        self.covers = covers

    def collect(self):
        for metric in self.registry.collect():
            covered = Metric(metric.name, metric.documentation, metric.type, metric.unit)
            covered.samples = [
                s for s in metric.samples if "map" not in s.labels or self.covers(s.labels["map"])
            ]
            yield covered


class Metrics:
    """Everything /metrics shows."""

    def __init__(
        self, store: Store, ingest_stages: Callable[[], tuple[dict, int]] | None = None
    ) -> None:
        self.registry = CollectorRegistry()
        self.rate = ObservationRate()
        self.ingest_latency = Histogram(
            "tcsm_ingest_latency_seconds",
            "from a decoded observation to its acknowledgement (commit included)",
            ["map"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.observations = Counter(
            "tcsm_observations",
            "observations acknowledged",
            ["map", "duplicate"],
            registry=self.registry,
        )
        self.bus_rejected = Counter(
            "tcsm_bus_rejected",
            "zenoh samples dropped and queries refused: invalid or overloaded",
            ["reason"],
            registry=self.registry,
        )
        self.request_latency = Histogram(
            "tcsm_request_latency_seconds",
            "HTTP request latency by route",
            ["method", "route"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.registry.register(_MapCollector(store, self.rate))
        if ingest_stages is not None:
            self.registry.register(_StageCollector(store, ingest_stages))
        # The last RECENT latencies per map, for the dashboard's health panel (deque appends are
        # atomic).
        self.recent_ingest: dict[str, collections.deque] = collections.defaultdict(
            lambda: collections.deque(maxlen=RECENT)
        )
        self.recent_query: dict[str, collections.deque] = collections.defaultdict(
            lambda: collections.deque(maxlen=RECENT)
        )

    def exposition(self, covers: Callable[[str], bool] | None = None) -> bytes:
        """The Prometheus text of every metric, with the per-map series only of the maps `covers`
        (None: of every map): a token sees of other maps not even their ids."""
        if covers is None:
            return generate_latest(self.registry)
        return generate_latest(_Covered(self.registry, covers))

    def queried(self, map_id: str, seconds: float) -> None:
        self.recent_query[map_id].append(seconds)

    def recent_ms(self, map_id: str, which: str) -> tuple[float | None, float | None]:
        """(p50, p90) in ms of the map's last RECENT ingests or queries (None before any)."""
        values = list(
            (self.recent_ingest if which == "ingest" else self.recent_query).get(map_id, ())
        )
        if not values:
            return None, None
        p50, p90 = np.percentile(np.asarray(values) * 1e3, [50, 90])
        return float(p50), float(p90)

    def observed(self, map_id: str, seconds: float, duplicate: bool) -> None:
        self.recent_ingest[map_id].append(seconds)
        self.ingest_latency.labels(map_id).observe(seconds)
        self.observations.labels(map_id, str(duplicate).lower()).inc()
        if not duplicate:
            self.rate.add(map_id)

"""Admission by cost: a bound on the heavy query work in flight, for all readers together.

Each heavy query (voxels, semantic, layers, topdown, los, snapshot, export) costs the voxels its
map holds: every one of them scans the whole pool (`SemanticMap.voxels` selects by box and label
in one pass) and copies what it matches under the map's lock, which the writer waits for. The
queries in flight may cost `budget_voxels` together (setting `max_voxels_in_flight`); one more
waits up to `wait_s` for room, then gets a 503 with Retry-After (REST) or the same words (zenoh).
A query that costs more than the whole budget is let in alone, so every query the limits allow
can be answered. The bound holds over REST and zenoh at once: both call the same MapService.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

RETRY_AFTER_S = 1


class Admission:
    def __init__(self, budget_voxels: int, wait_s: float = 1.0) -> None:
        self.budget_voxels = budget_voxels
        self.wait_s = wait_s
        self.in_flight_voxels = 0
        self.in_flight = 0
        self.admitted = 0
        self.refused = 0
        self._changed = threading.Condition()

    def _fits(self, cost: int) -> bool:
        return self.in_flight == 0 or self.in_flight_voxels + cost <= self.budget_voxels

    @contextmanager
    def admit(self, cost_voxels: int) -> Iterator[None]:
        """Hold `cost_voxels` of the budget while the body runs; Busy if no room came in wait_s."""
        cost = max(1, int(cost_voxels))
        deadline = time.monotonic() + self.wait_s
        with self._changed:
            while not self._fits(cost):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self.refused += 1
                    raise Busy(
                        f"the server is answering {self.in_flight} heavy queries over "
                        f"{self.in_flight_voxels} voxels, its limit for queries in flight (setting "
                        f"max_voxels_in_flight = {self.budget_voxels}); retry in {RETRY_AFTER_S} s"
                    )
                self._changed.wait(remaining)
            self.in_flight_voxels += cost
            self.in_flight += 1
            self.admitted += 1
        try:
            yield
        finally:
            with self._changed:
                self.in_flight_voxels -= cost
                self.in_flight -= 1
                self._changed.notify_all()


class Busy(Exception):
    """No room for a heavy query within the wait: a 503 with Retry-After."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message
        self.retry_after_s = RETRY_AFTER_S

"""The literal reference for grid shortest paths the simulator and the agent are held to."""

from __future__ import annotations

import heapq
import math

import numpy as np


def brute_force_distances(navigable: np.ndarray, sources: np.ndarray, r: float) -> np.ndarray:
    """Dijkstra by hand with a heap, 8 neighbours, no corner cutting."""
    distance = np.full(navigable.shape, np.inf)
    heap = [(0.0, int(i), int(j)) for i, j in np.argwhere(sources & navigable)]
    for _, i, j in heap:
        distance[i, j] = 0.0
    heapq.heapify(heap)
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > distance[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if (di, dj) == (0, 0) or not (
                    0 <= a < navigable.shape[0] and 0 <= b < navigable.shape[1]
                ):
                    continue
                if not navigable[a, b] or (
                    di and dj and not (navigable[i + di, j] and navigable[i, j + dj])
                ):
                    continue
                step = r * (math.sqrt(2) if di and dj else 1.0)
                if d + step < distance[a, b] - 1e-12:
                    distance[a, b] = d + step
                    heapq.heappush(heap, (d + step, a, b))
    return distance

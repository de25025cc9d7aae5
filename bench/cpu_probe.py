"""A CPU-bound loop without the GIL, for `tcsm.bench.capacity.cpu_pair_ratio`: two of them at once
take the time of one on a machine that gives both its cores."""

from __future__ import annotations

import numba as nb


@nb.njit(nogil=True, cache=True)
def spin(iterations: int) -> float:
    """A dependent chain of float operations (no memory traffic, nothing to vectorise)."""
    x = 0.0
    for i in range(iterations):
        x = x * 0.999999 + i * 1e-9
    return x

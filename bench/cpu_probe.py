"""A CPU-bound loop without the GIL, for `tcsm.bench.capacity.cpu_pair_ratio`: two of them at once
take the time of one on a machine that gives both its cores."""

from __future__ import annotations

import numba as nb

from tcsm.schemas.numba_cache import ensure_cache

# a folder numba can cache in, before the kernel is decorated (a read-only install has none)
ensure_cache(__file__)


@nb.njit(nogil=True, cache=True)
def spin(iterations: int) -> float:
    """A dependent chain of float operations (no memory traffic, nothing to vectorise)."""
    x = 0.0
    for i in range(iterations):
        x = x * 0.999999 + i * 1e-9
    return x

"""The statistics of `tcsm eval`'s reports: SR, SPL and SuccSPL of episode records, and their
bootstrap confidence intervals. A record is a dict with `success` (0 or 1) and `spl`, as the
results database's `episodes` rows are (`tcsm.agent.eval.results`).
"""

from __future__ import annotations

import math

import numpy as np


def metrics(records: list[dict]) -> dict:
    """SR, SPL and SuccSPL (the SPL of the successful episodes: SPL / SR), as fractions."""
    n = len(records)
    if n == 0:
        return {"episodes": 0, "sr": math.nan, "spl": math.nan, "succ_spl": math.nan}
    sr = sum(r["success"] for r in records) / n
    spl = sum(r["spl"] for r in records) / n
    return {"episodes": n, "sr": sr, "spl": spl, "succ_spl": spl / sr if sr else 0.0}


def bootstrap(
    records: list[dict], *, resamples: int = 2000, seed: int = 0
) -> dict[str, tuple[float, float]]:
    """95% percentile-bootstrap intervals of SR, SPL and SuccSPL, resampling episodes."""
    n = len(records)
    if n == 0:
        return {k: (math.nan, math.nan) for k in ("sr", "spl", "succ_spl")}
    success = np.array([r["success"] for r in records], float)
    spl = np.array([r["spl"] for r in records], float)
    picks = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
    sr_b, spl_b = success[picks].mean(axis=1), spl[picks].mean(axis=1)
    succ_b = np.divide(spl_b, sr_b, out=np.zeros_like(spl_b), where=sr_b > 0)
    return {
        k: (float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5)))
        for k, v in (("sr", sr_b), ("spl", spl_b), ("succ_spl", succ_b))
    }


def bootstrap_mean(
    values: list[float], *, resamples: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """The 95% percentile-bootstrap interval of a mean (a count per episode, say), resampling
    episodes."""
    if not values:
        return (math.nan, math.nan)
    array = np.asarray(values, float)
    means = array[
        np.random.default_rng(seed).integers(0, len(array), size=(resamples, len(array)))
    ].mean(axis=1)
    return (float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5)))

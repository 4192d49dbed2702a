"""Split-level aggregation of per-scenario metrics (host-side NumPy), as the evaluation runner
reports them: nuPlan's weighted-average aggregator reduces to the plain mean over the scenarios
of each metric (`score` is averaged like any column, never recomputed from averaged
sub-metrics), overall and per scenario type; every mean gets a 95% percentile-bootstrap
interval over scenarios (`summarize_ci`), and two planners scored on the same scenarios a paired
difference A - B with its paired-bootstrap interval (`paired_difference`).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def summarize(rows: list, modes: Sequence[str]) -> dict:
    """{mode: {metric: mean over the rows that have it, "num_scenarios": n}} for per-scenario rows
    {"id", "type", mode: {metric: float}}."""
    out = {}
    for m in modes:
        keys = sorted({k for r in rows for k in r.get(m, {})})
        out[m] = {k: float(np.mean([r[m][k] for r in rows if k in r[m]])) for k in keys}
        out[m]["num_scenarios"] = len(rows)
    return out


def bootstrap_means(values: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Means of values [N] over bootstrap resamples idx [B, N] -> [B]."""
    return np.asarray(values, np.float64)[idx].mean(1)


def resamples(n: int, num: int = 2000, seed: int = 0) -> np.ndarray:
    """[num, n] scenario indices drawn with replacement (seeded: reproducible)."""
    return np.random.default_rng(seed).integers(0, n, size=(num, n))


def interval(boot: np.ndarray, level: float = 0.95) -> list:
    """Percentile interval [lo, hi] of bootstrap statistics."""
    a = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(boot, [a, 100.0 - a])
    return [float(lo), float(hi)]


def summarize_ci(rows: list, modes: Sequence[str], num: int = 2000, seed: int = 0, level: float = 0.95) -> dict:
    """{mode: {metric: [lo, hi]}}: the 95% percentile-bootstrap interval of each mean of
    `summarize`, resampling scenarios (one resample set shared by all metrics)."""
    if not rows:
        return {m: {} for m in modes}
    idx = resamples(len(rows), num, seed)
    out = {}
    for m in modes:
        keys = sorted({k for r in rows for k in r.get(m, {})})
        out[m] = {}
        for k in keys:
            if all(k in r.get(m, {}) for r in rows):
                out[m][k] = interval(bootstrap_means(np.array([r[m][k] for r in rows]), idx), level)
    return out


def paired_difference(rows_a: list, rows_b: list, modes: Sequence[str], keys: Sequence[str], num: int = 2000,
                      seed: int = 0, level: float = 0.95) -> dict:
    """{mode: {metric: {"mean": mean(A - B), "ci95": [lo, hi], "n": n}}} over the scenarios both
    planners were scored on (matched by id), with a paired bootstrap over those scenarios."""
    by_id = {r["id"]: r for r in rows_b}
    pairs = [(a, by_id[a["id"]]) for a in rows_a if a["id"] in by_id]
    out = {}
    if not pairs:
        return out
    idx = resamples(len(pairs), num, seed)
    for m in modes:
        out[m] = {}
        for k in keys:
            if all(k in a.get(m, {}) and k in b.get(m, {}) for a, b in pairs):
                d = np.array([a[m][k] - b[m][k] for a, b in pairs], np.float64)
                out[m][k] = {"mean": float(d.mean()), "ci95": interval(bootstrap_means(d, idx), level), "n": len(pairs)}
    return out

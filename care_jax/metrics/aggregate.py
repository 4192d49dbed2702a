"""Split-level aggregation as nuPlan's WeightedAverageMetricAggregator does it (host-side NumPy).

For each metric column: the mean over the scenarios of each scenario type, then the overall value
= sum_type(type_mean * n_type) / N, i.e. the plain mean over the (valid) scenarios. Scenario
scores are NOT recomputed from the averaged sub-metrics: `score` is averaged like any column (the
product-of-means would be V-Max's training-log semantics, not nuPlan's).

Score-like columns (the CLS / OLS scores, multipliers, weighted metrics and OLS sub-scores, all in
[0, 1] per scenario) are scaled to 0-100 as in leaderboards and the paper's tables; raw quantities
(counts, metres, seconds, m/s^2) are averaged unscaled.
"""

from __future__ import annotations

import numpy as np

from care_jax import datatypes

SCORE_KEYS = frozenset({
    "score", "multiplier", "weighted_average",
    "no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance", "making_progress",
    "progress", "ttc_within_bound", "speed_limit_compliance", "comfortable",
    "ols", "ade", "fde", "ahe", "fhe", "miss",
})

# The paper's Table 2 columns (test14-hard R-CLS sub-metrics) -> our per-scenario keys.
TABLE2_COLUMNS = {
    "Collisions": "no_at_fault_collisions",
    "TTC": "ttc_within_bound",
    "Drivable": "drivable_area_compliance",
    "Comfort": "comfortable",
    "Progress": "progress",
    "Speed": "speed_limit_compliance",
}


def aggregate(per_scenario: dict, scenario_types, valid=None, type_names=datatypes.SCENARIO_TYPES, scale: bool = True) -> dict:
    """Aggregate per-scenario metrics over a split.

    per_scenario: {metric: [N] array} (e.g. the vmapped output of closed_loop.score_scenario or
    open_loop.ols); scenario_types: [N] int (index into `type_names`); valid: optional [N] bool to
    drop padded / failed scenarios (nuPlan scores only successfully simulated scenarios).
    Non-scalar-per-scenario entries (e.g. per-step series) are ignored.

    Returns {"overall": {metric: value}, "per_type": {type_name: {metric: value,
    "num_scenarios": n}}, "num_scenarios": N_valid}; score-like metrics in 0-100 when `scale`.
    """
    types = np.asarray(scenario_types).astype(np.int64).reshape(-1)
    n_all = types.shape[0]
    keep = np.ones(n_all, bool) if valid is None else np.asarray(valid, bool).reshape(-1)
    if keep.shape[0] != n_all:
        raise ValueError(f"aggregate: valid has {keep.shape[0]} entries, scenario_types has {n_all}")
    cols = {}
    for k, v in per_scenario.items():
        a = np.asarray(v)
        if a.ndim != 1:
            continue
        if a.shape[0] != n_all:
            raise ValueError(f"aggregate: metric {k!r} has {a.shape[0]} entries, expected {n_all}")
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a[keep])):
            raise ValueError(f"aggregate: metric {k!r} has non-finite values")
        cols[k] = a * (100.0 if (scale and k in SCORE_KEYS) else 1.0)
    if np.any((types[keep] < 0) | (types[keep] >= len(type_names))):
        raise ValueError(f"aggregate: scenario type out of range [0, {len(type_names)})")

    per_type = {}
    counts = {}
    for t in np.unique(types[keep]):
        m = keep & (types == t)
        name = type_names[int(t)]
        counts[name] = int(m.sum())
        per_type[name] = {k: float(a[m].mean()) for k, a in cols.items()}
        per_type[name]["num_scenarios"] = counts[name]
    n = int(keep.sum())
    overall = {}
    for k in cols:
        overall[k] = (float(sum(per_type[t][k] * counts[t] for t in per_type) / n) if n else float("nan"))
    return {"overall": overall, "per_type": per_type, "num_scenarios": n}


def table2_row(agg: dict) -> dict:
    """The paper's Table 2 sub-metric row from an `aggregate` result (keys present only)."""
    ov = agg["overall"]
    return {col: ov[key] for col, key in TABLE2_COLUMNS.items() if key in ov}

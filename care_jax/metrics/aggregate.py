"""Split-level aggregation of per-scenario metrics (host-side NumPy), as the evaluation runner
reports them: nuPlan's weighted-average aggregator reduces to the plain mean over the scenarios
of each metric (`score` is averaged like any column, never recomputed from averaged
sub-metrics), overall and per scenario type.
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

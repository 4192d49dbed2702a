"""Split-level aggregation of per-scenario metrics (host-side NumPy), as the evaluation runner
reports them: nuPlan's weighted-average aggregator reduces to the plain mean over the scenarios
of each metric (`score` is averaged like any column, never recomputed from averaged
sub-metrics), overall and per scenario type; every mean gets a 95% percentile-bootstrap
interval over scenarios (`summarize_ci`), and two planners scored on the same scenarios a paired
difference A - B with its paired-bootstrap interval (`paired_difference`).

Over several training seeds: the crossed seed x scenario bootstrap of a mean (`crossed_bootstrap`,
and per step for a band, `crossed_bootstrap_series`), the prediction interval of one more seed
(`prediction_interval`), and the association of two per-run quantities (`correlation`,
`line_prediction`).
"""

from __future__ import annotations

import itertools
import warnings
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


def crossed_bootstrap(d: np.ndarray, num: int = 2000, seed: int = 0, level: float = 0.95) -> list:
    """Percentile interval of mean(d) when rows (seeds) and columns (scenarios) are resampled
    independently with replacement: resample b has the statistic r_b^T d c_b with r_b, c_b the
    resample counts divided by the sizes."""
    d = np.asarray(d, np.float64)
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, d.shape[0], size=(num, d.shape[0]))
    cols = rng.integers(0, d.shape[1], size=(num, d.shape[1]))
    wr = np.stack([np.bincount(r, minlength=d.shape[0]) for r in rows]) / d.shape[0]
    wc = np.stack([np.bincount(c, minlength=d.shape[1]) for c in cols]) / d.shape[1]
    return interval(np.einsum("bs,sn,bn->b", wr, d, wc), level)


def crossed_bootstrap_series(x: np.ndarray, mask: np.ndarray, num: int = 500, seed: int = 0, level: float = 0.95):
    """Per-column (step) mean of x [seeds, scenarios, steps] over its valid entries (mask), with the
    crossed-bootstrap percentile band of each step: (mean, lo, hi), [steps] each (NaN where no
    entry is valid). Fewer resamples than the scalar intervals: a band for a figure."""
    x = np.where(mask, np.asarray(x, np.float64), 0.0)
    m = np.asarray(mask, np.float64)
    rng = np.random.default_rng(seed)
    ns, nn = x.shape[:2]
    wr = np.stack([np.bincount(r, minlength=ns) for r in rng.integers(0, ns, size=(num, ns))]).astype(np.float64)
    wc = np.stack([np.bincount(c, minlength=nn) for c in rng.integers(0, nn, size=(num, nn))]).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = x.sum((0, 1)) / m.sum((0, 1))
        stats = np.einsum("bs,snt,bn->bt", wr, x, wc, optimize=True) / np.einsum(
            "bs,snt,bn->bt", wr, m, wc, optimize=True
        )
    a = 100.0 * (1.0 - level) / 2.0
    with warnings.catch_warnings():  # steps without any valid entry stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = np.nanpercentile(stats, [a, 100.0 - a], axis=0)
    return mean, lo, hi


# Student's t quantile t_{0.975}(df) for df = 1..30 (two-sided 95%); beyond 30 the normal's 1.960.
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)


def t975(df: int) -> float:
    if df < 1:
        raise ValueError(f"t975: df must be >= 1, got {df}")
    return T975[df - 1] if df <= len(T975) else 1.960


def prediction_interval(values) -> list | None:
    """Where one more draw should land, from k draws: mean +- t_{0.975}(k-1) sd sqrt(1 + 1/k), the 95%
    prediction interval of a normal spread (sd with k - 1). None for fewer than 2 draws."""
    v = np.asarray(values, np.float64)
    if len(v) < 2:
        return None
    half = t975(len(v) - 1) * v.std(ddof=1) * np.sqrt(1.0 + 1.0 / len(v))
    return [float(v.mean() - half), float(v.mean() + half)]


def line_prediction(x, y, x_new: float) -> dict | None:
    """Least-squares line of y on x, evaluated at x_new, with a rough band of +- 2 residual SDs
    (ddof 2; it leaves out the line's own uncertainty, so it is a little narrow for few points).
    {"predicted", "half", "n"}; None for fewer than 3 points or a constant x."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) != len(y):
        raise ValueError(f"line_prediction: {len(x)} x values but {len(y)} y values")
    if len(x) < 3 or np.ptp(x) == 0:
        return None
    slope, intercept = np.polyfit(x, y, 1)
    resid = y - (slope * x + intercept)
    sd = float(np.sqrt((resid ** 2).sum() / (len(x) - 2)))
    return {"predicted": float(slope * x_new + intercept), "half": 2.0 * sd, "n": len(x)}


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks from 1, ties sharing their average rank (as Spearman's rho needs)."""
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x), np.float64)
    r[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        tie = x == v
        r[tie] = r[tie].mean()
    return r


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    x, y = x - x.mean(), y - y.mean()
    den = np.sqrt((x * x).sum() * (y * y).sum())
    return float((x * y).sum() / den) if den > 0 else float("nan")


def spearman(x, y) -> float:
    """Spearman's rank correlation of two equally long sequences (ties share their mean rank);
    nan when either is constant."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) != len(y):
        raise ValueError(f"spearman: {len(x)} x values but {len(y)} y values")
    return _pearson(_ranks(x), _ranks(y))


def correlation(x, y, num: int = 20000, seed: int = 0) -> dict | None:
    """Association of two per-run quantities: Pearson r, Spearman rho, the two-sided permutation
    p-value of r (the share of relabellings of y with |r| at least the observed one: every one of
    them for n <= 8, else `num` random ones, seeded, plus the observed one) and the least-squares slope of y on x.
    None for fewer than 3 runs or a constant x or y."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) != len(y):
        raise ValueError(f"correlation: {len(x)} x values but {len(y)} y values")
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    r = _pearson(x, y)
    exact = len(x) <= 8
    if exact:
        perms = np.array(list(itertools.permutations(range(len(x)))))
    else:
        rng = np.random.default_rng(seed)
        perms = np.stack([rng.permutation(len(x)) for _ in range(num)])
    xc, yp = x - x.mean(), y[perms] - y.mean()
    rs = (yp * xc).sum(1) / np.sqrt((xc * xc).sum() * (yp * yp).sum(1))
    hits = int(np.sum(np.abs(rs) >= abs(r) - 1e-12))
    # every relabelling: the exact p (the identity is among them); random ones: (hits + 1) / (num + 1),
    # which counts the observed labelling too and so is never 0
    p = hits / len(perms) if exact else (hits + 1) / (num + 1)
    slope = float((xc * (y - y.mean())).sum() / (xc * xc).sum())
    return {"n": len(x), "pearson": r, "spearman": spearman(x, y), "p": p, "slope": slope}

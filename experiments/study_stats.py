"""The study's statistics (second edition): means, paired differences and factor effects over
seeds and scenarios, their 95% intervals, and the paper's five claims with their verdicts.

Data layout (summary.json, experiments/study_collect.py): `source` = {entry name: {"arm", "seed",
"splits": {split: {"ids": [...], "per_scenario": {mode: {metric: [value per id]}}}}}}. An arm is
what is compared across seeds (a variant, an ablation, a variant with the risk-aware mode choice,
a reference planner); a reference planner has seed None and stands for every seed.

A contrast is {arm: weight}: {"care": 1, "car": -1} is CARE - CAR, {"care": 1} CARE's mean. For
each seed s that every seeded arm of the contrast has, and each scenario i that every entry has,
d[s, i] = sum_arm weight * score[arm, s, i] (paired per seed and scenario). The estimate is the
mean of d; its 95% interval a percentile bootstrap that resamples seeds and scenarios
independently, with replacement (care_jax.metrics.aggregate.crossed_bootstrap: a crossed two-way
bootstrap, 2000 resamples, seeded). With one
seed it is the scenario bootstrap eval.py reports; with 3 seeds the seed part understates the seed
variance by a factor of about 2/3, so read intervals of few seeds as a little optimistic.

Each claim (`claims`) is a list of differences (a contrast on one split, mode and metric, with the
sign the claim predicts). Every difference gets a verdict from its 95% interval (`verdict`: holds if
the interval lies on the predicted side of 0, does not hold if it lies on the other side, else
undecided); the claim combines them (`combine`: holds if all hold, does not hold if any does not,
else undecided). Edit the definitions in `claims`, in one place; RESULTS.md prints them beside the
verdicts.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from care_jax.metrics import aggregate
from care_jax.metrics.registry import TABLE2
from experiments.study import VARIANT_TITLES

HOLDS, FAILS, UNDECIDED = "holds", "does not hold", "undecided"


def arm_entries(source: dict, arm: str) -> dict:
    """{seed: entry name} of one arm (seed None for a reference planner)."""
    return {e.get("seed"): name for name, e in source.items() if e.get("arm") == arm}


def scenario_values(entry: dict, split: str, mode: str, key: str) -> dict | None:
    """{scenario id: value} of one entry, None where it lacks the split, mode or metric."""
    block = entry.get("splits", {}).get(split)
    if block is None:
        return None
    vals = block.get("per_scenario", {}).get(mode, {}).get(key)
    if vals is None:
        return None
    return {i: v for i, v in zip(block["ids"], vals) if v is not None}


def contrast_matrix(source: dict, weights: dict, split: str, mode: str, key: str = "score"):
    """(d [seeds, scenarios], seeds, ids) of a contrast (module docstring); None without data."""
    by_arm = {arm: arm_entries(source, arm) for arm in weights}
    if any(not e for e in by_arm.values()):
        return None
    seeded = [set(e) for e in by_arm.values() if None not in e]
    seeds = sorted(set.intersection(*seeded)) if seeded else [None]
    if not seeds:
        return None
    values = {}
    for arm, entries in by_arm.items():
        for s in seeds:
            v = scenario_values(source[entries[s] if s in entries else entries[None]], split, mode, key)
            if v is None:
                return None
            values[arm, s] = v
    ids = sorted(set.intersection(*(set(v) for v in values.values())))
    if not ids:
        return None
    d = np.zeros((len(seeds), len(ids)))
    for arm, w in weights.items():
        for j, s in enumerate(seeds):
            d[j] += w * np.array([values[arm, s][i] for i in ids], np.float64)
    return d, seeds, ids


def contrast(source: dict, weights: dict, split: str, mode: str, key: str = "score") -> dict | None:
    """{"mean", "ci95", "n_seeds", "n_scenarios"} of a contrast, None without data."""
    m = contrast_matrix(source, weights, split, mode, key)
    if m is None:
        return None
    d, seeds, ids = m
    return {"mean": float(d.mean()), "ci95": aggregate.crossed_bootstrap(d),
            "n_seeds": len(seeds) if seeds != [None] else 0, "n_scenarios": len(ids)}


def against_seed_spread(source: dict, arm: str, ref: str, split: str, mode: str, key: str = "score") -> dict | None:
    """An arm run at few seeds (an ablation) against the seed-to-seed spread of `ref` (CARE): the
    per-seed means of both over the scenarios they share, and the 95% prediction interval of one
    more `ref` seed. A paired difference to `ref` at the same seed holds only the scenario spread;
    this asks whether the arm's score is outside what another `ref` seed could give.
    {"value", "seeds", "ref_seed_means", "ref_range"}; None without data."""
    ma, mr = (
        contrast_matrix(source, {arm: 1.0}, split, mode, key),
        contrast_matrix(source, {ref: 1.0}, split, mode, key),
    )
    if ma is None or mr is None:
        return None
    shared = sorted(set(ma[2]) & set(mr[2]))
    if not shared:
        return None

    def seed_means(m):
        col = {i: j for j, i in enumerate(m[2])}
        return m[0][:, [col[i] for i in shared]].mean(1)

    a, r = seed_means(ma), seed_means(mr)
    return {"value": float(a.mean()), "seeds": len(a), "ref_seed_means": [float(x) for x in r],
            "ref_range": aggregate.prediction_interval(r)}


def difference(a: str, b: str) -> dict:
    return {a: 1.0, b: -1.0}


# 2 x 2 design of the paper's variants (risk module x MDCA + ALM): main effects and interaction.
FACTORS = (
    ("risk module: (Base+Risk + CARE)/2 - (Base + CAR)/2",
     {"base_risk": 0.5, "care": 0.5, "base": -0.5, "car": -0.5}),
    ("MDCA + ALM: (CAR + CARE)/2 - (Base + Base+Risk)/2",
     {"car": 0.5, "care": 0.5, "base": -0.5, "base_risk": -0.5}),
    ("interaction: (CARE - CAR) - (Base+Risk - Base)",
     {"care": 1.0, "car": -1.0, "base_risk": -1.0, "base": 1.0}),
)


def verdict(ci: list | None, sign: int = 1) -> str:
    """The claim that a difference has sign `sign` (+1: higher is the claimed direction): holds if
    its 95% interval lies entirely on that side of 0, does not hold if it lies entirely on the
    other side, undecided if it contains 0 (or there are no data)."""
    if ci is None:
        return UNDECIDED
    lo, hi = sorted(sign * np.asarray(ci, np.float64))
    if lo > 0:
        return HOLDS
    if hi < 0:
        return FAILS
    return UNDECIDED


def combine(verdicts: list) -> str:
    """A claim made of several differences: holds if every one holds, does not hold if any does
    not, else undecided (an intersection-union reading: no multiplicity correction is needed for
    'holds'; 'does not hold' is the more liberal side)."""
    if verdicts and all(v == HOLDS for v in verdicts):
        return HOLDS
    if any(v == FAILS for v in verdicts):
        return FAILS
    return UNDECIDED


# ---------------------------------------------------------------------------------------------
# the paper's claims
# ---------------------------------------------------------------------------------------------

SUB_TITLES = {k: t for t, k in TABLE2}
OTHERS = ("base", "base_risk", "plantf", "car")
HEADLINE = (("test-random", "r_cls"), ("test-hard", "r_cls"))  # the paper's headline columns


@dataclasses.dataclass(frozen=True)
class Difference:
    label: str
    weights: dict
    split: str
    mode: str
    key: str = "score"
    sign: int = 1  # +1: the claim predicts a positive difference
    source: str = "evals"  # evals | tail_risk (summary.json section)


def claims() -> list[tuple[str, str, list[Difference]]]:
    """(short name, the claim, its differences)."""
    mode_title = {"nr_cls": "NR-CLS", "r_cls": "R-CLS"}
    best = [Difference(f"CARE - {VARIANT_TITLES[v]}, {s} {mode_title[m]}", difference("care", v), s, m)
            for s, m in HEADLINE for v in OTHERS]
    risk = [Difference(f"risk module main effect, {s} {mode_title[m]}", FACTORS[0][1], s, m) for s, m in HEADLINE]
    mdca = [Difference(f"MDCA + ALM main effect, {s} {mode_title[m]}", FACTORS[1][1], s, m) for s, m in HEADLINE]
    subs = [
        Difference(
            f"CARE - PlanTF (SDE), test-hard R-CLS {SUB_TITLES[k]}",
            difference("care", "plantf"),
            "test-hard",
            "r_cls",
            k,
        )
        for k in ("no_at_fault_collisions", "ttc_within_bound", "drivable_area_compliance", "comfortable")
    ]
    tail = [Difference(f"CARE - CAR, test-hard mean per-step {q} of the executed plan",
                       difference("care", "car"), "test-hard", "r_cls", key, -1, "tail_risk")
            for q, key in (("VaR", "plan_var_mean"), ("CVaR", "plan_cvar_mean"))]
    return [
        ("CARE best overall", "CARE scores above every other variant (R-CLS, test-random and test-hard)", best),
        ("risk module helps", "adding the risk module raises R-CLS (2 x 2 main effect)", risk),
        ("MDCA helps on top", "adding MDCA + ALM raises R-CLS (2 x 2 main effect, with and without the risk module)",
         mdca),
        ("CARE improves the sub-metrics", "CARE beats its PlanTF baseline on collisions, TTC, drivable area and "
                                          "comfort (test-hard R-CLS)", subs),
        ("VaR/CVaR ECDF shifts left", "CARE's executed plans carry lower per-step VaR and CVaR than CAR's on "
                                      "test-hard (lower = the ECDF lies to the left)", tail),
    ]


def evaluate_claims(summary: dict) -> list[dict]:
    """[{"name", "claim", "verdict", "differences": [{"label", "sign", "result", "verdict"}]}]."""
    out = []
    for name, text, diffs in claims():
        rows = []
        for d in diffs:
            res = contrast(summary.get(d.source, {}), d.weights, d.split, d.mode, d.key)
            rows.append({"label": d.label, "sign": d.sign, "result": res,
                         "verdict": verdict(res["ci95"] if res else None, d.sign)})
        out.append({"name": name, "claim": text, "verdict": combine([r["verdict"] for r in rows]),
                    "differences": rows})
    return out

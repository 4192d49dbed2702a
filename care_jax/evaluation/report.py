"""metrics.json and report.md (the paper's Table 1 and Table 2 layouts) from evaluation results.

`results` = {planner name: {split name: evaluate_planner(...) output}}.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from care_jax.evaluation.runner import MODES, tail_risk_curves
from care_jax.metrics.registry import TABLE2

MODE_TITLES = {"ols": "OLS", "nr_cls": "NR-CLS", "r_cls": "R-CLS"}
def to_json(results: dict, extra: dict | None = None) -> dict:
    out = {"planners": {}, **(extra or {})}
    for pname, splits in results.items():
        out["planners"][pname] = {}
        for sname, r in splits.items():
            out["planners"][pname][sname] = {
                "overall": r["overall"], "per_type": r["per_type"], "per_scenario": r["per_scenario"],
                "tail_risk": {m: tail_risk_curves(c) for m, c in r["clearance"].items()},
            }
    return out


def write_metrics_json(results: dict, path, extra: dict | None = None) -> dict:
    data = to_json(results, extra)
    Path(path).write_text(json.dumps(data, indent=1))
    return data


def write_clearance(results: dict, path) -> None:
    """Per-step clearance of every scenario (the input of the tail-risk plots) as one .npz:
    arrays `<planner>|<split>|<mode>` [N, S] (m) and `<planner>|<split>|ids` (scenario ids)."""
    arrays = {}
    for pname, splits in results.items():
        for sname, r in splits.items():
            arrays[f"{pname}|{sname}|ids"] = np.array([row["id"] for row in r["per_scenario"]])
            for m, c in r["clearance"].items():
                arrays[f"{pname}|{sname}|{m}"] = np.asarray(c, np.float32)
    tmp = Path(path).with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def _fmt(x):
    return "-" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{100.0 * x:.2f}"


def table1(results: dict) -> str:
    splits = list(dict.fromkeys(s for p in results.values() for s in p))
    head = "| Planner | " + " | ".join(f"{s} {MODE_TITLES[m]}" for s in splits for m in MODES) + " |"
    sep = "|---|" + "---|" * (len(splits) * len(MODES))
    rows = [head, sep]
    for pname, ps in results.items():
        cells = []
        for s in splits:
            for m in MODES:
                cells.append(_fmt(ps.get(s, {}).get("overall", {}).get(m, {}).get("score")))
        rows.append(f"| {pname} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def table2(results: dict) -> str:
    rows = ["| Planner | Split | Mode | " + " | ".join(t for t, _ in TABLE2) + " | Score |",
            "|---|---|---|" + "---|" * (len(TABLE2) + 1)]
    for pname, ps in results.items():
        for s, r in ps.items():
            for m in ("nr_cls", "r_cls"):
                ov = r["overall"].get(m)
                if not ov:
                    continue
                cells = [_fmt(ov.get(k)) for _, k in TABLE2]
                rows.append(f"| {pname} | {s} | {MODE_TITLES[m]} | " + " | ".join(cells) + f" | {_fmt(ov.get('score'))} |")
    return "\n".join(rows)


def per_type_table(results: dict) -> str:
    rows = ["| Planner | Split | Scenario type | n | " + " | ".join(MODE_TITLES[m] for m in MODES) + " |",
            "|---|---|---|---|" + "---|" * len(MODES)]
    for pname, ps in results.items():
        for s, r in ps.items():
            for ty, v in r["per_type"].items():
                n = next((v[m]["num_scenarios"] for m in MODES if m in v), 0)
                rows.append(f"| {pname} | {s} | {ty} | {n} | " + " | ".join(_fmt(v.get(m, {}).get("score")) for m in MODES) + " |")
    return "\n".join(rows)


def write_report(results: dict, path, header: str = "", plots: dict | None = None) -> str:
    parts = ["# Evaluation report", "", header, "",
             "Scores are x100. OLS, NR-CLS and R-CLS are the plain means of the per-scenario scores "
             "(nuPlan's aggregate).", "",
             "## Table 1: open-loop and closed-loop scores", "", table1(results), "",
             "## Table 2: closed-loop sub-metrics (mean over scenarios)", "", table2(results), "",
             "## Scores by scenario type", "", per_type_table(results), ""]
    if plots:
        parts += ["## Plots", ""]
        for title, rel in plots.items():
            parts += [f"### {title}", "", f"![{title}]({rel})", ""]
    text = "\n".join(parts)
    Path(path).write_text(text)
    return text

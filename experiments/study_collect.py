"""The second edition's summary.json from the study's outputs (<runs>/: eval.py metrics.json, the
training logs, the tail-risk .npz files of `eval.py --tail-risk`).

summary = {
  "edition": 2, "study": the Study's fields + "splits" (split keys in table order),
  "training": {run: {"variant", "seed", "group", "arm", "what", "overrides", "done", "wall", ...}},
  "evals": {name: {"arm", "seed", "run", "select", "what", "elapsed_s",
                   "splits": {split: {"ids", "overall", "overall_ci95", "per_type",
                                      "per_scenario": {mode: {metric: [value per id]}}}}}},
           (every mode keeps its per-scenario score, R-CLS also its sub-metrics),
  "tail_risk": {name: {"arm", "seed", "splits": {split: {"ids", "per_scenario": {"r_cls": {
                "plan_var_mean", "plan_cvar_mean", "plan_cvar_max": [per id]}}}}}},
  "tail_risk_curves": {arm: {"var" / "cvar": {"mean", "lo", "hi"} per step, "ecdf": {...}, "n_seeds", ...}},
  "wall": {"run_study_s": ..., "train_s": ..., "eval_s": ..., "tail_s": ..., "lost_s": ...},
}
Reference planners are entries "ref:<planner>" with arm "ref:<planner>" and seed None.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from care_jax.evaluation.report import PAIRED_KEYS
from care_jax.metrics import aggregate
from experiments import study as study_lib

QUANTILES = np.linspace(0.0, 1.0, 101)  # where each run's ECDF of per-step VaR / CVaR is stored
DIGITS = 4
SUB_MODES = ("r_cls",)  # modes whose per-scenario sub-metrics are kept (Table 2, the claims); others: the score


def split_key(name: str) -> str:
    """A real ScenarioNet folder is keyed by its last path component."""
    return Path(name).name if "/" in name else name


def _num(v):
    if v is None:
        return None
    r = round(float(v), DIGITS)
    return int(r) if r.is_integer() else r


def split_entry(r: dict) -> dict:
    """One planner x split block of metrics.json in the columnar layout of the summary."""
    rows = r["per_scenario"]
    modes = [m for m in study_lib.MODES if m in r["overall"]]
    per = {m: {k: [_num(row.get(m, {}).get(k)) for row in rows] for k in (PAIRED_KEYS if m in SUB_MODES else ("score",))
               if any(k in row.get(m, {}) for row in rows)} for m in modes}
    return {"ids": [row["id"] for row in rows],
            "overall": {m: {k: _num(v) for k, v in r["overall"][m].items()} for m in modes},
            "overall_ci95": {m: {k: [_num(x) for x in v] for k, v in r.get("overall_ci95", {}).get(m, {}).items()}
                             for m in modes},
            "per_type": {t: {m: _num(v[m]["score"]) for m in modes if "score" in v.get(m, {})}
                         for t, v in r["per_type"].items()},
            "per_scenario": per}


def collect_evals(study: study_lib.Study, runs: Path) -> dict:
    out = {}
    for ev in study_lib.evals(study):
        f = ev.out(runs) / "metrics.json"
        if not f.exists():
            continue
        data = json.loads(f.read_text())
        head = {"select": ev.select, "elapsed_s": data.get("elapsed_s")}
        if ev.run is None:
            for pname, block in data["planners"].items():
                out[f"ref:{pname}"] = {"arm": f"ref:{pname}", "seed": None, "run": None, "what": pname, **head,
                                       "splits": {split_key(s): split_entry(r) for s, r in block.items()}}
        else:
            (block,) = data["planners"].values()
            out[ev.name] = {"arm": ev.arm, "seed": study_lib.run_by_name(study, ev.run).seed, "run": ev.run,
                            "what": ev.what, **head, "splits": {split_key(s): split_entry(r) for s, r in block.items()}}
    return out


def collect_training(study: study_lib.Study, runs: Path) -> dict:
    out = {}
    keys = ("task", "min_ade", "mode_best", "cls", "reg", "agent", "kl", "tail_risk", "tail_risk_chosen", "alm_g",
            "attn_entropy")
    for run in study_lib.all_runs(study):
        folder = run.workdir(runs)
        f = folder / "metrics.jsonl"
        if not f.exists():
            continue
        rows = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
        val = [r for r in rows if r.get("split") == "val"]
        train = [r for r in rows if r.get("split") == "train"]
        wall = folder / "wall.json"
        out[run.name] = {
            "variant": run.variant, "seed": run.seed, "group": run.group, "arm": run.arm, "what": run.what,
            "overrides": list(study.overrides + run.overrides), "done": (folder / "STUDY_DONE").exists(),
            "wall": json.loads(wall.read_text()) if wall.exists() else {},
            "val_curve": [{k: r[k] for k in ("step",) + keys if k in r} for r in val],
            "final_train": {k: train[-1][k] for k in ("step", "alm_lambda", "alm_g", "attn_entropy", "lr")
                            if train and k in train[-1]},
            "samples_per_s": float(np.median([r["samples_per_s"] for r in train if "samples_per_s" in r]))
            if any("samples_per_s" in r for r in train) else None,
        }
    return out


def load_tail(path: Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def per_scenario_tail(t: dict) -> dict:
    """Per-scenario means (and max) over the valid steps of the per-step VaR / CVaR."""
    ok = t["valid"].astype(bool)
    n = np.maximum(ok.sum(1), 1)
    mean = lambda x: np.where(ok, x, 0.0).sum(1) / n  # noqa: E731
    return {"plan_var_mean": [_num(v) for v in mean(t["var"])], "plan_cvar_mean": [_num(v) for v in mean(t["cvar"])],
            "plan_cvar_max": [_num(v) for v in np.where(ok, t["cvar"], 0.0).max(1)]}


def tail_curves(tails: list[dict]) -> dict:
    """Per-step mean over scenarios and seeds of VaR / CVaR with a crossed-bootstrap 95% band, and
    the ECDF of the pooled valid per-step values (quantiles), plus each seed's ECDF for a band."""
    ids = sorted(set.intersection(*(set(t["ids"].tolist()) for t in tails)))
    pick = [np.array([list(t["ids"]).index(i) for i in ids]) for t in tails]
    out = {"n_seeds": len(tails), "n_scenarios": len(ids), "ecdf": {}, "ecdf_seeds": {}}
    for q in ("var", "cvar"):
        x = np.stack([t[q][p] for t, p in zip(tails, pick)]).astype(np.float64)  # [seeds, N, S]
        m = np.stack([t["valid"][p] for t, p in zip(tails, pick)]).astype(bool)
        mean, lo, hi = aggregate.crossed_bootstrap_series(x, m)
        out[q] = {"mean": [_num(v) for v in mean], "lo": [_num(v) for v in lo], "hi": [_num(v) for v in hi]}
        out["ecdf"][q] = [_num(v) for v in np.quantile(x[m], QUANTILES)] if m.any() else []
        out["ecdf_seeds"][q] = [[_num(v) for v in np.quantile(xs[ms], QUANTILES)] for xs, ms in zip(x, m) if ms.any()]
    return out


def collect_tail_risk(study: study_lib.Study, runs: Path) -> tuple[dict, dict]:
    entries, raw = {}, {}
    for tr in study_lib.tail_risks(study):
        if not tr.out(runs).exists():
            continue
        t = load_tail(tr.out(runs))
        if tr.run is None:
            arm, seed = f"ref:{tr.planner}", None
        else:
            run = study_lib.run_by_name(study, tr.run)
            arm, seed = run.arm, run.seed
        entries[tr.name] = {"arm": arm, "seed": seed, "splits": {tr.split: {
            "ids": t["ids"].tolist(), "per_scenario": {"r_cls": per_scenario_tail(t)}}}}
        raw.setdefault(arm, []).append(t)
    return entries, {arm: tail_curves(ts) for arm, ts in raw.items()}


def total_wall(runs: Path, training: dict) -> dict:
    """Seconds: of every run_study invocation, and summed over the commands of every job (lost_s:
    the stopped or failed evaluation and tail-risk attempts that were run again)."""
    out = {"train_s": 0.0, "eval_s": 0.0, "tail_s": 0.0, "lost_s": 0.0}
    walls = [t["wall"] for t in training.values()]
    ref = runs / "eval" / study_lib.REFERENCE / "wall.json"
    walls += [json.loads(ref.read_text())] if ref.exists() else []
    for w in walls:
        for k, v in w.items():
            if k.endswith("_attempts"):
                continue
            out[k if k in ("train_s", "lost_s") else "tail_s" if k.startswith("tail:") else "eval_s"] += v
    f = runs / "study_wall.json"
    out["run_study_s"] = json.loads(f.read_text()).get("run_study_s") if f.exists() else None
    return out


def study_record(study: study_lib.Study, real: list[str]) -> dict:
    rec = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(study).items()}
    rec["splits"] = list(study_lib.SYNTHETIC_SPLITS) + [study.fresh_split] + [split_key(r) for r in real]
    return rec


def collect(study: study_lib.Study, runs: Path) -> dict:
    training = collect_training(study, runs)
    tails, curves = collect_tail_risk(study, runs)
    real = list(study_lib.REAL_SPLITS)
    return {"edition": 2, "study": study_record(study, real), "training": training,
            "evals": collect_evals(study, runs), "tail_risk": tails, "tail_risk_curves": curves,
            "wall": total_wall(runs, training)}


def write(summary: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(summary, separators=(",", ":")) + "\n")
    tmp.replace(path)

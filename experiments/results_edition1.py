"""The first edition of the reproduction study (the `study` preset, 70 scenarios per split), re-drawn
from its committed summary: experiments/results/edition1/summary.json -> its figures and
experiments/results/edition1/RESULTS.md (`python experiments/make_results.py` calls `render`).

Its runs are gone and experiments/study.py now lists the second edition's, so everything here
reads the run list from the summary itself (training entries: variant, seed, group).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from care_jax.metrics.registry import TABLE2  # the paper's Table 2 columns
from experiments import study as study_lib

EDITION_DIR = study_lib.RESULTS_DIR / "edition1"
SUMMARY = EDITION_DIR / "summary.json"
RESULTS_MD = EDITION_DIR / "RESULTS.md"
DISCUSSION = EDITION_DIR / "discussion.md"
MODES = ("ols", "nr_cls", "r_cls")
MODE_TITLES = {"ols": "OLS", "nr_cls": "NR-CLS", "r_cls": "R-CLS"}
SPLIT_TITLES = {"test-random": "test-random", "test-hard": "test-hard", "womd_scenarionet": "Waymo (real)",
                "nuscenes_scenarionet": "nuScenes (real)"}
SYNTHETIC_SPLITS = ("test-random", "test-hard")
SHOWCASE_TYPES = ("starting_right_turn", "near_multiple_vehicles")
SHOWCASE_SPLIT = "test-hard"
EDITION1_COMMIT = "7ee837a"  # the last commit whose experiments/study.py lists this edition's runs
REF_TITLES = {"log_replay": "Log replay (expert)", "rule_based": "Rule-based (PDM-Closed-like)",
              "constant_velocity": "Constant velocity"}


def run_names(summary, group: str) -> list[str]:
    """The runs of one group (main | ablation) in the order the study listed them."""
    return [n for n, t in summary["training"].items() if t.get("group") == group]


# ---------------------------------------------------------------------------------------------
# statistics and tables
# ---------------------------------------------------------------------------------------------


def mean_sd(xs):
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not xs:
        return None, None, 0
    return float(np.mean(xs)), (float(np.std(xs, ddof=1)) if len(xs) > 1 else None), len(xs)


def fmt(m, sd=None, n=1, scale=100.0, digits=1):
    if m is None:
        return "-"
    s = f"{m * scale:.{digits}f}"
    if sd is not None:
        s += f" ± {sd * scale:.{digits}f}"
    return s


def metric(ev: dict, split: str, mode: str, key: str = "score"):
    return ev["splits"].get(split, {}).get("overall", {}).get(mode, {}).get(key)


def variant_evals(summary, variant, select="logit", group="main"):
    runs = summary["training"]
    return [e for e in summary["evals"].values() if e["run"] and e["select"] == select
            and runs.get(e["run"], {}).get("variant") == variant and runs.get(e["run"], {}).get("group") == group]


def cell(evs, split, mode, key="score", scale=100.0):
    m, sd, n = mean_sd([metric(e, split, mode, key) for e in evs])
    return fmt(m, sd, n, scale)


def scenario_score(summary, eval_key, split, scenario_id, mode):
    e = summary["evals"].get(eval_key)
    for row in (e or {}).get("splits", {}).get(split, {}).get("scores", []):
        if row[0] == scenario_id:
            return row[2 + MODES.index(mode)]
    return None


def splits_present(summary):
    have = {s for e in summary["evals"].values() for s in e["splits"]}
    return [s for s in summary["study"]["splits"] if s in have]


def table1(summary) -> str:
    spl = splits_present(summary)
    cols = [(s, m) for s in spl for m in (MODES if s in SYNTHETIC_SPLITS else ("nr_cls", "r_cls"))]
    head = "| Planner | n | " + " | ".join(f"{SPLIT_TITLES.get(s, s)} {MODE_TITLES[m]}" for s, m in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 2)]
    for key, e in summary["evals"].items():
        if key.startswith("ref:"):
            lines.append(f"| {e['what']} | - | " + " | ".join(fmt(metric(e, s, m)) for s, m in cols) + " |")
    for v in study_lib.VARIANTS:
        evs = variant_evals(summary, v)
        if evs:
            lines.append(f"| {study_lib.VARIANT_TITLES[v]} | {len(evs)} | " + " | ".join(cell(evs, s, m) for s, m in cols) + " |")
    return "\n".join(lines)


def table2(summary, split="test-hard", mode="r_cls") -> str:
    head = "| Planner | n | " + " | ".join(t for t, _ in TABLE2) + " | R-CLS |"
    lines = [head, "|" + "---|" * (len(TABLE2) + 3)]
    for key, e in summary["evals"].items():
        if key.startswith("ref:"):
            lines.append(f"| {e['what']} | - | " + " | ".join(fmt(metric(e, split, mode, k)) for _, k in TABLE2)
                         + f" | {fmt(metric(e, split, mode))} |")
    for v in study_lib.VARIANTS:
        evs = variant_evals(summary, v)
        if evs:
            lines.append(f"| {study_lib.VARIANT_TITLES[v]} | {len(evs)} | "
                         + " | ".join(cell(evs, split, mode, k) for _, k in TABLE2) + f" | {cell(evs, split, mode)} |")
    return "\n".join(lines)


def per_seed_table(summary) -> str:
    spl = [s for s in splits_present(summary) if s in SYNTHETIC_SPLITS]
    cols = [(s, m) for s in spl for m in ("nr_cls", "r_cls")]
    lines = ["| Run | " + " | ".join(f"{s} {MODE_TITLES[m]}" for s, m in cols)
             + " | val minADE (m) | val mode_best | train s |", "|" + "---|" * (len(cols) + 4)]
    for name in run_names(summary, "main"):
        e = summary["evals"].get(name)
        t = summary["training"].get(name, {})
        if e is None:
            continue
        v = (t.get("val_curve") or [{}])[-1]
        lines.append(f"| {name} | " + " | ".join(fmt(metric(e, s, m)) for s, m in cols)
                     + f" | {v.get('min_ade', float('nan')):.2f} | {v.get('mode_best', float('nan')):.2f} | "
                     f"{t.get('wall_s') or 0:.0f} |")
    return "\n".join(lines)


FACTORS = (  # 2 x 2 design of the paper's variants: (name, variants with the factor, variants without)
    ("risk module (Base+Risk, CARE) - (Base, CAR)", ("base_risk", "care"), ("base", "car")),
    ("MDCA + ALM (CAR, CARE) - (Base, Base+Risk)", ("car", "care"), ("base", "base_risk")),
    ("CARE - CAR", ("care",), ("car",)),
    ("CAR - PlanTF (SDE)", ("car",), ("plantf",)),
)


def factor_table(summary) -> str:
    """Effect of each factor per seed (seed s: mean over the variants with it minus mean over those
    without, all at seed s), then mean ± sd over seeds. Seeds are not paired in any deeper sense
    (each variant's seed draws its own initialisation); the sd shows how stable the sign is."""
    spl = [s for s in splits_present(summary) if s in SYNTHETIC_SPLITS]
    cols = [(s, m, "score") for s in spl for m in ("nr_cls", "r_cls")]
    cols += [("test-hard", "r_cls", "no_at_fault_collisions"), ("test-hard", "r_cls", "drivable_area_compliance")]
    sub_title = {key: title for title, key in TABLE2}
    head = ("| Effect (x100) | " + " | ".join(
        f"{s} {MODE_TITLES[m]}" + ("" if k == "score" else f" {sub_title[k]}") for s, m, k in cols) + " |")
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    by_seed = {}
    for v in study_lib.VARIANTS:
        for e in variant_evals(summary, v):
            by_seed.setdefault(summary["training"][e["run"]]["seed"], {})[v] = e
    for label, with_, without in FACTORS:
        cells = []
        for s, m, k in cols:
            eff = []
            for seed, evs in sorted(by_seed.items()):
                a = [metric(evs[v], s, m, k) if v in evs else None for v in with_]
                b = [metric(evs[v], s, m, k) if v in evs else None for v in without]
                if None not in a + b:  # a seed counts only with every variant of both sides scored
                    eff.append(np.mean(a) - np.mean(b))
            mu, sd, n = mean_sd(eff)
            cells.append(("+" if mu is not None and mu > 0 else "") + fmt(mu, sd) + (f" (n={n})" if n else ""))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ablation_table(summary) -> str:
    cols = [(s, m) for s in SYNTHETIC_SPLITS for m in ("nr_cls", "r_cls")]
    extra = ("min_ade", "mode_best", "tail_risk_chosen", "alm_g")
    lines = ["| Run | " + " | ".join(f"{s} {MODE_TITLES[m]}" for s, m in cols) + " | test-hard collisions | "
             + " | ".join(f"val {k}" for k in extra) + " | final ALM lambda |",
             "|" + "---|" * (len(cols) + len(extra) + 3)]

    def row(label, e, t):
        v = (t.get("val_curve") or [{}])[-1]
        return (f"| {label} | " + " | ".join(fmt(metric(e, s, m)) for s, m in cols)
                + f" | {fmt(metric(e, 'test-hard', 'r_cls', 'no_at_fault_collisions'))} | "
                + " | ".join(f"{v[k]:.3f}" if k in v else "-" for k in extra)
                + f" | {t.get('final_train', {}).get('alm_lambda', float('nan')):.3f} |")

    care = variant_evals(summary, "care")
    if care:
        lines.append("| CARE, 3 seeds (mean ± sd) | " + " | ".join(cell(care, s, m) for s, m in cols)
                     + f" | {cell(care, 'test-hard', 'r_cls', 'no_at_fault_collisions')} | "
                     + " | ".join("" for _ in extra) + " | |")
    for name in ["care-s0"] + run_names(summary, "ablation"):
        e = summary["evals"].get(name)
        if e is not None:
            lines.append(row(summary["training"].get(name, {}).get("what") or name, e, summary["training"].get(name, {})))
    return "\n".join(lines)


def risksel_table(summary) -> str:
    spl = splits_present(summary)
    cols = [(s, m) for s in spl for m in ("nr_cls", "r_cls")]
    lines = ["| Planner | mode executed | n | " + " | ".join(f"{SPLIT_TITLES.get(s, s)} {MODE_TITLES[m]}" for s, m in cols)
             + " | test-hard R collisions |", "|" + "---|" * (len(cols) + 4)]
    for v in ("car", "care"):
        for sel, label in (("logit", "highest probability"), ("risk", "risk-aware (eq. 13-15)")):
            evs = variant_evals(summary, v, sel)
            if evs:
                lines.append(f"| {study_lib.VARIANT_TITLES[v]} | {label} | {len(evs)} | "
                             + " | ".join(cell(evs, s, m) for s, m in cols)
                             + f" | {cell(evs, 'test-hard', 'r_cls', 'no_at_fault_collisions')} |")
    return "\n".join(lines)


def per_type_table(summary, split="test-hard", mode="r_cls") -> str:
    types = sorted({t for e in summary["evals"].values() for t in e["splits"].get(split, {}).get("per_type", {})})
    rows = [("Rule-based", [summary["evals"]["ref:rule_based"]] if "ref:rule_based" in summary["evals"] else [])]
    rows += [(study_lib.VARIANT_TITLES[v], variant_evals(summary, v)) for v in study_lib.VARIANTS]
    lines = ["| Type | " + " | ".join(n for n, evs in rows if evs) + " |", "|" + "---|" * (1 + sum(1 for _, e in rows if e))]
    for t in types:
        cells = []
        for _, evs in rows:
            if evs:
                m, _, _ = mean_sd([e["splits"][split]["per_type"].get(t, {}).get(mode) for e in evs])
                cells.append(fmt(m))
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


COLORS = {"base": "tab:gray", "base_risk": "tab:olive", "plantf": "tab:blue", "car": "tab:orange", "care": "tab:red",
          "ref:log_replay": "black", "ref:rule_based": "tab:green"}


def _series_group(series: dict, summary: dict):
    groups = {}
    for name, s in series.items():
        key = name if name.startswith("ref:") else summary["training"].get(name, {}).get("variant", name)
        groups.setdefault(key, []).append(s)
    return groups


def figure_showcase(summary, ty, path):
    plt = _plt()
    sc = summary["showcase"][ty]
    groups = _series_group(sc["series"], summary)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for key, ss in groups.items():
        title = REF_TITLES.get(key[4:], key) if key.startswith("ref:") else study_lib.VARIANT_TITLES.get(key, key)
        col = COLORS.get(key)
        for j, q in enumerate(("var", "cvar")):
            arr = np.array([s[q] for s in ss], float)
            valid = np.array([s["valid"] for s in ss], bool).all(0)
            t = 0.1 * np.arange(arr.shape[1])
            m = np.where(valid, arr.mean(0), np.nan)
            axes[0, j].plot(t, m, color=col, label=f"{title} (n={len(ss)})", lw=1.5 if key in ("car", "care") else 1)
            if len(ss) > 1:
                axes[0, j].fill_between(t, np.where(valid, arr.min(0), np.nan), np.where(valid, arr.max(0), np.nan),
                                        color=col, alpha=0.12)
            pooled = np.sort(np.concatenate([np.asarray(s[q])[np.asarray(s["valid"], bool)] for s in ss]))
            axes[1, j].step(pooled, np.arange(1, len(pooled) + 1) / max(len(pooled), 1), where="post", color=col,
                            label=title)
    for j, q in enumerate(("VaR$_{0.9}$", "CVaR$_{0.9}$")):
        axes[0, j].set(xlabel="simulation time (s)", ylabel=f"{q} of the executed plan's frame risk",
                       title=f"per-step {q} (line: mean over seeds, band: min-max)")
        axes[1, j].set(xlabel=f"per-step {q}", ylabel="ECDF (steps of all seeds)", title=f"ECDF of per-step {q}")
        for a in axes[:, j]:
            a.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{ty}: {sc['scenario']} ({SHOWCASE_SPLIT}, R-CLS); frame risk z = softplus(1 m - soft clearance)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def figure_scores(summary, path):
    plt = _plt()
    spl = splits_present(summary)
    fig, axes = plt.subplots(1, len(spl), figsize=(3.6 * len(spl), 3.6), sharey=True, squeeze=False)
    for ax, s in zip(axes[0], spl):
        for i, v in enumerate(study_lib.VARIANTS):
            for j, m in enumerate(("nr_cls", "r_cls")):
                xs = [metric(e, s, m) for e in variant_evals(summary, v)]
                xs = [x for x in xs if x is not None]
                x0 = i + (j - 0.5) * 0.35
                if xs:
                    ax.bar(x0, np.mean(xs) * 100, 0.33, color=COLORS[v], alpha=0.5 if m == "nr_cls" else 0.9,
                           label=MODE_TITLES[m] if i == 0 else None)
                    ax.scatter([x0] * len(xs), np.array(xs) * 100, color="k", s=8, zorder=3)
        for key, ls in (("ref:log_replay", "-"), ("ref:rule_based", "--")):
            e = summary["evals"].get(key)
            if e and metric(e, s, "r_cls") is not None:
                ax.axhline(metric(e, s, "r_cls") * 100, color=COLORS[key], ls=ls, lw=1, label=REF_TITLES[key[4:]] + " R-CLS")
        ax.set_xticks(range(len(study_lib.VARIANTS)), [study_lib.VARIANT_TITLES[v] for v in study_lib.VARIANTS], rotation=30, fontsize=8)
        ax.set_title(SPLIT_TITLES.get(s, s))
        ax.grid(alpha=0.3, axis="y")
    axes[0, 0].set_ylabel("score (x100); dots = seeds; light = NR-CLS, dark = R-CLS")
    axes[0, 0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def figure_training(summary, path):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for name, t in summary["training"].items():
        if t["group"] != "main" or not t["val_curve"]:
            continue
        col = COLORS[t["variant"]]
        steps = [r["step"] for r in t["val_curve"]]
        for ax, k in zip(axes, ("task", "min_ade", "mode_best")):
            ax.plot(steps, [r.get(k, np.nan) for r in t["val_curve"]], color=col, marker="o", ms=3,
                    label=study_lib.VARIANT_TITLES[t["variant"]] if t["seed"] == 0 else None)
    for ax, k in zip(axes, ("validation task loss", "validation minADE (m)", "validation mode_best")):
        ax.set(xlabel="step", title=k)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# RESULTS.md
# ---------------------------------------------------------------------------------------------


def showcase_section(summary, ty, fig_rel: str) -> list[str]:
    """The table and figure of one showcase scenario."""
    sc = summary["showcase"][ty]
    parts = [f"### {ty}\n", "| Planner | mean per-step VaR | mean per-step CVaR | max per-step CVaR | "
             "R-CLS of this scenario (x100) |", "|---|---|---|---|---|"]
    names = {}
    for name in sc["series"]:
        key = name if name.startswith("ref:") else summary["training"].get(name, {}).get("variant", name)
        names.setdefault(key, []).append(name)
    for key, ss in _series_group(sc["series"], summary).items():
        title = REF_TITLES.get(key[4:], key) if key.startswith("ref:") else study_lib.VARIANT_TITLES.get(key, key)
        ok = lambda s: np.asarray(s["valid"], bool)  # noqa: E731
        vm = [np.mean(np.asarray(s["var"])[ok(s)]) for s in ss]
        cm = [np.mean(np.asarray(s["cvar"])[ok(s)]) for s in ss]
        cx = [np.max(np.asarray(s["cvar"])[ok(s)]) for s in ss]
        rc = [scenario_score(summary, n, SHOWCASE_SPLIT, sc["scenario"], "r_cls") for n in names[key]]
        parts.append(f"| {title} (n={len(ss)}) | {fmt(*mean_sd(vm)[:2], scale=1, digits=3)} | "
                     f"{fmt(*mean_sd(cm)[:2], scale=1, digits=3)} | {fmt(*mean_sd(cx)[:2], scale=1, digits=3)} | "
                     f"{fmt(*mean_sd(rc)[:2])} |")
    return parts + ["", f"![{ty}](" + fig_rel + ")\n"]


def render(summary, md: Path = RESULTS_MD, fig_dir: Path = EDITION_DIR, note: str = "") -> None:
    """Figures into fig_dir, the page into md (figure links relative to md's folder)."""
    fig_dir.mkdir(parents=True, exist_ok=True)
    figs = []
    for ty in SHOWCASE_TYPES:
        if ty in summary.get("showcase", {}):
            f = fig_dir / f"tail_risk_{ty}.png"
            figure_showcase(summary, ty, f)
            figs.append((ty, f))
    figure_scores(summary, fig_dir / "scores.png")
    figure_training(summary, fig_dir / "training_curves.png")
    rel = lambda p: Path(os.path.relpath(p, md.parent)).as_posix()  # noqa: E731
    seeds = summary["study"]["seeds"]
    per_type = summary["study"]["per_type"]
    tr = summary["training"]
    n_main = sum(1 for n in run_names(summary, "main") if n in summary["evals"])
    walls = [t["wall_s"] for t in tr.values() if t.get("wall_s")]
    sps = [t["samples_per_s"] for t in tr.values() if t.get("samples_per_s")]
    ev_s = [e["elapsed_s"] for e in summary["evals"].values() if e.get("elapsed_s")]
    parts = [
        "# Reproduction study: CARE Planner and its baselines on care_jax's synthetic benchmark\n",
    ] + ([note] if note else []) + [
        "Generated by `python experiments/make_results.py` from `experiments/results/edition1/summary.json`, which "
        f"`python experiments/run_study.py` produced at commit {EDITION1_COMMIT} (the exact runs are listed in "
        "`experiments/study.py` there). Do not edit the tables by hand; the discussion comes from "
        "`experiments/results/edition1/discussion.md`.\n",
        "## What was run\n",
        "- **Reduced budget** (the `study` preset, `care_jax/presets.py:apply_study`): PlanTF at dim 32, 3 encoder "
        "layers, 16 agents, 64 map polylines, 6 modes; 800 steps of batch 32 (25.6k samples, about 6 epochs) "
        "on 1,200 synthetic scenes x 4 frames (4,320 training samples), cosine schedule, PlanTF's augmentation. "
        "This is **about 1/16 of the paper's model width and well under 1 % of its training samples** "
        "(nuPlan 1M frames x 25 epochs); no paper-size run was made (no GPU was lent to this session).",
        f"- {n_main} main runs (5 variants x {len(seeds)} seeds: {', '.join(map(str, seeds))}), "
        f"{sum(1 for n in run_names(summary, 'ablation') if n in summary['evals'])} ablation runs (seed 0), "
        "risk-aware mode selection at inference for CAR and CARE, and three reference planners.",
        f"- Each run trained on one CPU core (two at a time): {np.median(walls) if walls else float('nan'):.0f} s "
        f"median wall per run including compile and validation, {np.median(sps) if sps else float('nan'):.0f} "
        f"samples/s median; each evaluation took {np.median(ev_s) if ev_s else float('nan'):.0f} s median.",
        f"- Evaluation (`eval.py`, best validation checkpoint): the first {per_type} scenarios of each of the 14 "
        f"types of the synthetic `test-random` and `test-hard` splits ({14 * per_type} each) and every real "
        "ScenarioNet scene in `../shared/data` (6 Waymo, 5 nuScenes; closed loop with log-replay or IDM agents), "
        "15 s at 10 Hz. Scores are nuPlan-style, x100.",
        "- **Spread**: mean ± sample standard deviation over seeds (n in the table). With 70 scenarios per split "
        "the scenario sampling alone moves a CLS mean by about ±4 points (binomial-like standard error), so "
        "differences below ~5 points are not evidence either way.\n",
        f"Reproduce: `git checkout {EDITION1_COMMIT} && python experiments/run_study.py` (resumable; about 2 h on 2 "
        "CPU cores); on any later commit `python experiments/make_results.py` re-draws every figure and table of "
        "this edition from the committed `experiments/results/edition1/summary.json`.\n",
        "## Table 1: overall scores (x100)\n", table1(summary), "",
        "![scores](" + rel(fig_dir / "scores.png") + ")\n",
        "## Table 2: test-hard R-CLS sub-metrics (x100)\n",
        "Collisions = no at-fault collision (multiplier), TTC = time to collision within bound, Drivable = drivable "
        "area compliance, Comfort = comfortable, Progress = ego progress ratio, Speed = speed-limit compliance; "
        "each the mean over scenarios of the per-scenario value.\n", table2(summary), "",
        "### Factor effects\n",
        "The four variants Base, Base+Risk, CAR and CARE form a 2 x 2 design (risk module on/off x MDCA+ALM "
        "on/off). Per seed: mean of the variants with the factor minus the mean of those without; then mean ± "
        "sd over seeds.\n", factor_table(summary), "",
        "### test-hard R-CLS by scenario type (mean over seeds, x100)\n", per_type_table(summary), "",
        "### Per run\n", per_seed_table(summary), "",
        "![training](" + rel(fig_dir / "training_curves.png") + ")\n",
        "## Tail risk in two showcase scenarios (the paper's fig. 3-4)\n",
        "For the first test-hard scenario of each type, every main checkpoint (all seeds) and two reference "
        "planners are re-simulated in R-CLS. At each step, the executed plan's frame risks over its horizon "
        "(against what the agents then actually did) give a VaR and a CVaR (care_jax.metrics.tail_risk.plan_risk, "
        "alpha 0.9, the training risk's settings). Top: the per-step series; bottom: their ECDF (left = safer).\n",
    ]
    for ty, f in figs:
        parts += showcase_section(summary, ty, rel(f))
    parts += ["## Ablations (CARE, seed 0 unless noted; x100 for scores)\n",
              "Validation columns are the last validation of the run (`tail_risk_chosen` = mean tail risk of "
              "the supervised mode; `alm_g` = mean |a - 1/6| - m, <= 0 means the constraint holds).\n",
              ablation_table(summary), "",
              "### Risk at inference time\n",
              "`eval.py --select risk`: the executed mode is argmin_k -log p_k + lambda_cvar r_k with r_k the tail "
              "risk of mode k against the model's own agent predictions (the training score, used online).\n",
              risksel_table(summary), ""]
    if DISCUSSION.exists():
        parts += [DISCUSSION.read_text()]
    tmp = md.with_suffix(".tmp")
    tmp.write_text("\n".join(parts) + "\n")
    tmp.replace(md)
    print(f"wrote {md} and {len(figs) + 2} figures in {fig_dir}")



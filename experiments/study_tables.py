"""The second edition's RESULTS.md tables (markdown) from summary.json; every interval is the
crossed seed x scenario bootstrap of experiments/study_stats.py."""

from __future__ import annotations

import numpy as np

from care_jax.evaluation.report import MODE_TITLES
from care_jax.metrics import aggregate
from care_jax.metrics.registry import TABLE2
from experiments import study as study_lib
from experiments import study_stats

REF_TITLES = {"log_replay": "Log replay (expert)", "rule_based": "Rule-based (PDM-Closed-like)",
              "constant_velocity": "Constant velocity"}
PAIRS = (("care", "car"), ("care", "plantf"), ("base_risk", "base"), ("car", "plantf"))


def split_title(split: str) -> str:
    if split.startswith("synthetic:"):
        return f"fresh {split}"
    return {"womd_scenarionet": "Waymo (real)", "nuscenes_scenarionet": "nuScenes (real)"}.get(split, split)


def fmt(res: dict | None, scale: float = 100.0, digits: int = 1, signed: bool = False) -> str:
    """`mean [lo, hi]` of a study_stats.contrast result (x scale), '-' without data."""
    if res is None:
        return "-"
    f = (lambda x: f"{x * scale:+.{digits}f}") if signed else (lambda x: f"{x * scale:.{digits}f}")
    lo, hi = res["ci95"]
    return f"{f(res['mean'])} [{f(lo)}, {f(hi)}]"


def final_val(t: dict) -> dict:
    """A run's last validation row of its training log ({} if it has none)."""
    return (t.get("val_curve") or [{}])[-1]


def present_splits(summary: dict, synthetic: bool | None = None) -> list[str]:
    have = {s for e in summary["evals"].values() for s in e["splits"]}
    spl = [s for s in summary["study"]["splits"] if s in have]
    if synthetic is None:
        return spl
    return [s for s in spl if (s in study_lib.SYNTHETIC_SPLITS or s.startswith("synthetic:")) == synthetic]


def arms_present(summary: dict, arms) -> list[str]:
    have = {e.get("arm") for e in summary["evals"].values()}
    return [a for a in arms if a in have]


def reference_arms(summary: dict) -> list[str]:
    return arms_present(summary, [f"ref:{p}" for p in REF_TITLES])


def arm_title(arm: str) -> str:
    if arm.startswith("ref:"):
        return REF_TITLES.get(arm[4:], arm[4:])
    return study_lib.VARIANT_TITLES.get(arm, arm)


def n_seeds(summary: dict, arm: str) -> str:
    seeds = study_stats.arm_entries(summary["evals"], arm)
    return "-" if None in seeds else str(len(seeds))


def n_scenarios(summary: dict, split: str) -> int:
    return max((len(e["splits"][split]["ids"]) for e in summary["evals"].values() if split in e["splits"]), default=0)


def table1(summary: dict, synthetic: bool) -> str:
    spl = present_splits(summary, synthetic)
    cols = [(s, m) for s in spl for m in (study_lib.MODES if synthetic else study_lib.CLOSED_LOOP)]
    head = "| Planner | seeds | " + " | ".join(f"{split_title(s)} {MODE_TITLES[m]} (n={n_scenarios(summary, s)})"
                                               for s, m in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 2)]
    for arm in reference_arms(summary) + arms_present(summary, study_lib.VARIANTS):
        cells = [fmt(study_stats.contrast(summary["evals"], {arm: 1.0}, s, m)) for s, m in cols]
        lines.append(f"| {arm_title(arm)} | {n_seeds(summary, arm)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table2(summary: dict, split: str = "test-hard", mode: str = "r_cls") -> str:
    keys = [k for _, k in TABLE2] + ["score"]
    lines = ["| Planner | seeds | " + " | ".join(t for t, _ in TABLE2) + f" | {MODE_TITLES[mode]} |",
             "|" + "---|" * (len(keys) + 2)]
    for arm in reference_arms(summary) + arms_present(summary, study_lib.VARIANTS):
        cells = [fmt(study_stats.contrast(summary["evals"], {arm: 1.0}, split, mode, k)) for k in keys]
        lines.append(f"| {arm_title(arm)} | {n_seeds(summary, arm)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _n(res: dict | None) -> str:
    return f"{res['n_seeds'] or '-'} x {res['n_scenarios']}" if res else "-"  # '-': a reference, no seeds


def paired_table(summary: dict) -> str:
    lines = ["| A - B | split | seeds x scenarios | OLS | NR-CLS | R-CLS |", "|---|---|---|---|---|---|"]
    for a, b in PAIRS:
        for s in present_splits(summary):
            res = {
                m: study_stats.contrast(summary["evals"], study_stats.difference(a, b), s, m) for m in study_lib.MODES
            }
            first = next((r for r in res.values() if r), None)
            if first is None:
                continue
            lines.append(f"| {arm_title(a)} - {arm_title(b)} | {split_title(s)} | {_n(first)} | "
                         + " | ".join(fmt(res[m], signed=True) for m in study_lib.MODES) + " |")
    return "\n".join(lines)


def paired_sub_table(summary: dict, split: str = "test-hard", mode: str = "r_cls") -> str:
    keys = [k for _, k in TABLE2]
    lines = ["| A - B | " + " | ".join(t for t, _ in TABLE2) + " |", "|" + "---|" * (len(keys) + 1)]
    for a, b in PAIRS:
        cells = [fmt(study_stats.contrast(summary["evals"], study_stats.difference(a, b), split, mode, k), signed=True)
                 for k in keys]
        lines.append(f"| {arm_title(a)} - {arm_title(b)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def factor_table(summary: dict) -> str:
    cols = [(s, m, "score") for s in present_splits(summary, True) for m in study_lib.CLOSED_LOOP]
    cols += [("test-hard", "r_cls", "no_at_fault_collisions"), ("test-hard", "r_cls", "drivable_area_compliance")]
    sub = {k: t for t, k in TABLE2}
    head = (
        "| Effect (x100) | "
        + " | ".join(f"{split_title(s)} {MODE_TITLES[m]}" + ("" if k == "score" else f" {sub[k]}") for s, m, k in cols)
        + " |"
    )
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for label, weights in study_stats.FACTORS:
        cells = [fmt(study_stats.contrast(summary["evals"], weights, s, m, k), signed=True) for s, m, k in cols]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def cv_check(summary: dict, split: str = "test-random", mode: str = "nr_cls") -> str:
    """Every learned variant against constant velocity (reported, not asserted)."""
    lines = [f"| Variant | {MODE_TITLES[mode]} - constant velocity ({split}) | mean above | interval above 0 |",
             "|---|---|---|---|"]
    for v in arms_present(summary, study_lib.VARIANTS):
        res = study_stats.contrast(summary["evals"], study_stats.difference(v, "ref:constant_velocity"), split, mode)
        above = "-" if res is None else ("yes" if res["mean"] > 0 else "no")
        strict = "-" if res is None else ("yes" if res["ci95"][0] > 0 else "no")
        lines.append(f"| {arm_title(v)} | {fmt(res, signed=True)} | {above} | {strict} |")
    return "\n".join(lines)


def _val_mean(summary: dict, arm: str, key: str, seeds=None):
    """Mean final validation `key` over the arm's evaluated runs (at `seeds` where given): a run
    still training has a log too, and its early validation rows would skew the mean."""
    evaluated = set(study_stats.arm_entries(summary["evals"], arm))
    vals = [final_val(t).get(key) for t in summary["training"].values()
            if t.get("arm") == arm and t.get("seed") in evaluated and (seeds is None or t.get("seed") in seeds)]
    vals = [v for v in vals if v is not None]
    return f"{np.mean(vals):.3f}" if vals else "-"


def ablation_table(summary: dict) -> str:
    cols = [(s, m) for s in study_lib.SYNTHETIC_SPLITS for m in study_lib.CLOSED_LOOP]
    extra = ("min_ade", "mode_best", "kl", "tail_risk_chosen", "alm_g")
    lines = ["| Run | seeds | " + " | ".join(f"{s} {MODE_TITLES[m]}: run - CARE" for s, m in cols)
             + " | test-hard R-CLS collisions: run - CARE | " + " | ".join(f"val {k}" for k in extra) + " |",
             "|" + "---|" * (len(cols) + len(extra) + 3)]
    # CARE's validation numbers at the ablations' seeds: the same seeds the differences pair on
    seeds = set(summary.get("study", {}).get("ablation_seeds", ()))
    care = " | ".join(_val_mean(summary, "care", k, seeds) for k in extra)
    lines.append(f"| CARE (the preset), seeds {', '.join(map(str, sorted(seeds)))} | {len(seeds)} | "
                 + " | ".join("0" for _ in cols) + f" | 0 | {care} |")
    for name, _, what in study_lib.ABLATIONS:
        diff = study_stats.difference(name, "care")
        if not study_stats.arm_entries(summary["evals"], name):
            continue
        cells = [fmt(study_stats.contrast(summary["evals"], diff, s, m), signed=True) for s, m in cols]
        coll = fmt(
            study_stats.contrast(summary["evals"], diff, "test-hard", "r_cls", "no_at_fault_collisions"), signed=True
        )
        lines.append(f"| {what} | {n_seeds(summary, name)} | " + " | ".join(cells) + f" | {coll} | "
                     + " | ".join(_val_mean(summary, name, k) for k in extra) + " |")
    return "\n".join(lines)


def entry_config(summary: dict, t: dict):
    """The config of a summary's training entry `t` (study_lib.run_config; seeds left at the preset's)."""
    st = summary.get("study", {})
    return study_lib.run_config(
        t["variant"], st.get("preset"), list(st.get("overrides", ())) + list(t.get("overrides", ()))
    )


def attention_table(summary: dict) -> str:
    """The ego-state attention (PlanTF's SDE, CAR's and CARE's MDCA) at the end of training, per arm
    over its finished runs: validation entropy (ln C = uniform) and dispersion mean |a - 1/C| (the
    log's alm_g + the run's margin), and at the last training step the dispersion under state
    dropout and the ALM multiplier. Cells are `mean` for one run, `mean (min-max)` for several."""
    def cell(vals, digits):
        if not vals:
            return "-"
        m = f"{np.mean(vals):.{digits}f}"
        return m if len(vals) == 1 else f"{m} ({min(vals):.{digits}f}-{max(vals):.{digits}f})"

    lines = [
        "| Arm | runs | val entropy | val dispersion | train dispersion (last step) | train ALM lambda (last step) |",
        "|---|---|---|---|---|---|",
    ]
    arms = [(v, arm_title(v)) for v in ("plantf", "car", "care")] + [(a, what) for a, _, what in study_lib.ABLATIONS]
    for arm, title in arms:
        runs = [t for t in summary["training"].values()
                if t["arm"] == arm and t.get("done") and "attn_entropy" in final_val(t)]
        if not runs:
            continue
        val = [final_val(t) for t in runs]
        train = [t.get("final_train", {}) for t in runs]
        margin = [entry_config(summary, t).loss.alm_margin for t in runs]
        lines.append(f"| {title} | {len(runs)} | {cell([v['attn_entropy'] for v in val], 4)} | "
                     f"{cell([v['alm_g'] + m for v, m in zip(val, margin)], 4)} | "
                     f"{cell([x['alm_g'] + m for x, m in zip(train, margin) if 'alm_g' in x], 3)} | "
                     f"{cell([x['alm_lambda'] for x in train if 'alm_lambda' in x], 0)} |")
    return "\n".join(lines)


def seed_range_place(res: dict) -> str | None:
    """inside / above / below the reference's one-seed range (against_seed_spread); None without one."""
    if not res["ref_range"]:
        return None
    lo, hi = res["ref_range"]
    return "inside" if lo <= res["value"] <= hi else "above" if res["value"] > hi else "below"


def fmt_range(lo_hi) -> str:
    """`[30.2, 62.0]` (x100) of a prediction interval."""
    return "[{:.1f}, {:.1f}]".format(*(100 * x for x in lo_hi))


def fmt_seed_range(res: dict | None, ref: str = "care") -> str:
    """`43.1, inside CARE's one-seed range [30.2, 62.0] (5 seeds)` (x100) of against_seed_spread."""
    if res is None:
        return "-"
    where = seed_range_place(res)
    if where is None:
        return f"{100 * res['value']:.1f} ({arm_title(ref)} has too few seeds for a range)"
    return (f"{100 * res['value']:.1f}, {where} {arm_title(ref)}'s one-seed range {fmt_range(res['ref_range'])}"
            f" ({len(res['ref_seed_means'])} seeds)")


def ablation_spread_table(summary: dict) -> str:
    """Each ablation's own score against the 95% prediction interval of one more CARE seed."""
    cols = [(s, "r_cls") for s in study_lib.SYNTHETIC_SPLITS]
    lines = [
        "| Run | seeds | " + " | ".join(f"{s} R-CLS | {s}: against CARE's one-seed 95% range" for s, _ in cols) + " |",
        "|" + "---|" * (2 + 2 * len(cols)),
    ]
    ev = summary["evals"]
    for name, _, what in (("care", None, "CARE (the preset): its seed means"),) + study_lib.ABLATIONS:
        if not study_stats.arm_entries(ev, name):
            continue
        cells = []
        for s, m in cols:
            res = study_stats.against_seed_spread(ev, name, "care", s, m)
            if res is None:
                cells += ["-", "-"]
            elif name == "care":
                cells += [", ".join(f"{100 * x:.1f}" for x in res["ref_seed_means"]),
                          fmt_range(res["ref_range"]) if res["ref_range"] else "-"]
            else:
                cells += [f"{100 * res['value']:.1f}", seed_range_place(res) or "-"]
        lines.append(f"| {what} | {n_seeds(summary, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def risksel_table(summary: dict) -> str:
    cols = [(s, m) for s in present_splits(summary) for m in study_lib.CLOSED_LOOP]
    lines = ["| Variant | seeds | " + " | ".join(f"{split_title(s)} {MODE_TITLES[m]}" for s, m in cols) + " |",
             "|" + "---|" * (len(cols) + 2)]
    for v in study_lib.RISKSEL_VARIANTS:
        arm = f"{v}+risksel"
        if not study_stats.arm_entries(summary["evals"], arm):
            continue
        cells = [fmt(study_stats.contrast(summary["evals"], study_stats.difference(arm, v), s, m), signed=True)
                 for s, m in cols]
        lines.append(f"| {arm_title(v)}: risk-aware - highest probability | {n_seeds(summary, arm)} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_type_table(summary: dict, split: str = "test-hard", mode: str = "r_cls") -> str:
    arms = arms_present(summary, ("ref:rule_based",) + study_lib.VARIANTS)
    types = sorted({t for e in summary["evals"].values() for t in e["splits"].get(split, {}).get("per_type", {})})
    lines = ["| Type | " + " | ".join(arm_title(a) for a in arms) + " |", "|" + "---|" * (len(arms) + 1)]
    for t in types:
        cells = []
        for a in arms:
            vals = [summary["evals"][n]["splits"].get(split, {}).get("per_type", {}).get(t, {}).get(mode)
                    for n in study_stats.arm_entries(summary["evals"], a).values()]
            vals = [v for v in vals if v is not None]
            cells.append(f"{100 * np.mean(vals):.1f}" if vals else "-")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_run_table(summary: dict) -> str:
    cols = [(s, m) for s in study_lib.SYNTHETIC_SPLITS for m in study_lib.CLOSED_LOOP]
    lines = ["| Run | " + " | ".join(f"{s} {MODE_TITLES[m]}" for s, m in cols)
             + " | val minADE (m) | val mode_best | train s |", "|" + "---|" * (len(cols) + 4)]
    for name, t in summary["training"].items():
        e = summary["evals"].get(name)
        if e is None or t.get("group") != "main":
            continue
        v = final_val(t)
        cells = [f"{100 * e['splits'][s]['overall'][m]['score']:.1f}" if m in e["splits"].get(s, {}).get("overall", {})
                 else "-" for s, m in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {v.get('min_ade', float('nan')):.2f} | "
                     f"{v.get('mode_best', float('nan')):.2f} | {t.get('wall', {}).get('train_s', 0):.0f} |")
    return "\n".join(lines)


PROVISIONAL_SEEDS = 3  # fewer seeds: an interval holds the scenario spread, hardly the seed-to-seed one


def claims_table(summary: dict) -> str:
    """The claims with their verdicts; a verdict decided on fewer than PROVISIONAL_SEEDS seeds is
    marked provisional (with one seed its interval has no seed-to-seed spread in it at all)."""
    lines = [
        "| Claim | verdict | deciding difference | predicted sign | seeds | estimate [95% interval] | its verdict |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in study_stats.evaluate_claims(summary):
        seeds = [d["result"]["n_seeds"] for d in c["differences"] if d["result"]]
        verdict = f"**{c['verdict']}**"
        if c["verdict"] != study_stats.UNDECIDED and seeds and min(seeds) < PROVISIONAL_SEEDS:
            verdict += f" (provisional: {min(seeds)} seed{'s' if min(seeds) > 1 else ''})"
        for i, d in enumerate(c["differences"]):
            tail = d["label"].find("per-step") >= 0
            est = fmt(d["result"], scale=1.0 if tail else 100.0, digits=3 if tail else 1, signed=True)
            head = f"**{c['name']}**: {c['claim']} | {verdict}" if i == 0 else " | "
            n = d["result"]["n_seeds"] if d["result"] else "-"
            lines.append(f"| {head} | {d['label']} | {'+' if d['sign'] > 0 else '-'} | {n} | {est} | {d['verdict']} |")
    return "\n".join(lines)


def tail_table(summary: dict) -> str:
    lines = ["| Planner | seeds x scenarios | mean per-step VaR | mean per-step CVaR | max per-step CVaR |",
             "|---|---|---|---|---|"]
    src = summary.get("tail_risk", {})
    arms = list(dict.fromkeys(e["arm"] for e in src.values()))
    for arm in arms:
        res = {k: study_stats.contrast(src, {arm: 1.0}, study_lib.TAIL_RISK_SPLIT, "r_cls", k)
               for k in ("plan_var_mean", "plan_cvar_mean", "plan_cvar_max")}
        lines.append(f"| {arm_title(arm)} | {_n(res['plan_var_mean'])} | "
                     + " | ".join(fmt(res[k], scale=1.0, digits=3) for k in res) + " |")
    return "\n".join(lines)


def val_points(summary: dict, variants, split: str, mode: str) -> list[tuple]:
    """(run, variant, seed, final validation minADE, closed-loop score) of every evaluated main run
    of `variants` that has a validation row and a score on `split`."""
    out = []
    for name, t in summary["training"].items():
        e = summary["evals"].get(name)
        v = final_val(t)
        if t.get("group") != "main" or t["variant"] not in variants or e is None or "min_ade" not in v:
            continue
        score = e["splits"].get(split, {}).get("overall", {}).get(mode, {}).get("score")
        if score is not None:
            out.append((name, t["variant"], t["seed"], v["min_ade"], score))
    return out


def val_correlation(summary: dict, variants, split: str, mode: str) -> dict | None:
    pts = val_points(summary, variants, split, mode)
    return aggregate.correlation([p[3] for p in pts], [p[4] for p in pts])


def val_fit_left_out(summary: dict, variants, run: str, split: str, mode: str) -> dict | None:
    """`run`'s closed-loop score against what the line of score on final validation minADE over the
    other runs of its family (val_points) predicts for its minADE: {"predicted", "half", "n",
    "value", "min_ade"} (x1, not x100). None where `run` is not evaluated on `split`."""
    pts = val_points(summary, variants, split, mode)
    own = [p for p in pts if p[0] == run]
    if not own:
        return None
    rest = [p for p in pts if p[0] != run]
    fit = aggregate.line_prediction([p[3] for p in rest], [p[4] for p in rest], own[0][3])
    if fit is None:
        return None
    return {**fit, "value": own[0][4], "min_ade": own[0][3]}


def fmt_val_fit(res: dict | None, family: str) -> str:
    """`46.9 ± 7.5 (fit over the other 12 attention runs); scored 39.7, 7.2 below, inside the band`."""
    if res is None:
        return "(not run yet)"
    off = 100 * (res["value"] - res["predicted"])
    where = "inside" if abs(off) <= 100 * res["half"] else "outside"
    return (f"{100 * res['predicted']:.1f} ± {100 * res['half']:.1f} (fit over the other {res['n']} {family} runs);"
            f" scored {100 * res['value']:.1f}, {abs(off):.1f} {'above' if off > 0 else 'below'}, {where} the band")


def fmt_p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def fmt_corr(c: dict | None) -> str:
    if c is None:
        return "(not run yet)"
    p = fmt_p(c["p"]) if c["p"] < 0.001 else f"= {fmt_p(c['p'])}"
    return f"r = {c['pearson']:+.2f} (Spearman {c['spearman']:+.2f}, permutation p {p}, {c['n']} runs)"


def val_table(summary: dict) -> str:
    """Within each ego-encoder family: does a run's final validation minADE (open loop, no
    simulation) predict its closed-loop score across seeds and variants?"""
    lines = [
        "| Ego encoder | split | score | runs | Pearson r | Spearman rho | permutation p "
        "| score x100 per +0.1 m minADE |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for _, title, variants in study_lib.ENCODER_FAMILIES:
        for s in study_lib.SYNTHETIC_SPLITS:
            for m in study_lib.CLOSED_LOOP:
                c = val_correlation(summary, variants, s, m)
                if c is None:
                    continue
                lines.append(f"| {title} | {s} | {MODE_TITLES[m]} | {c['n']} | {c['pearson']:+.2f} | "
                             f"{c['spearman']:+.2f} | {fmt_p(c['p'])} | {c['slope'] * 100 * 0.1:+.1f} |")
    return "\n".join(lines)

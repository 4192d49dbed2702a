"""The second edition's results (experiments/study_stats.py, study_collect.py, study_results.py) on
fabricated eval outputs whose answer is known: variants differ by set offsets on every scenario, so
each paired difference is exact and each claim's verdict is known."""

import json
import re

import numpy as np
import pytest

from care_jax import datatypes
from care_jax.cli import evaluate
from care_jax.metrics import aggregate
from care_jax.metrics.registry import TABLE2
from experiments import study as study_lib
from experiments import study_collect, study_results, study_stats

STUDY = study_lib.Study()
TYPES = datatypes.SCENARIO_TYPES[:14]
KEYS = ("score",) + tuple(k for _, k in TABLE2)
OFFSETS = {"base": 0.0, "base_risk": 0.01, "plantf": -0.01, "car": 0.02, "care": 0.07}  # CARE = CAR + 0.05
VAL_ADE = {"base": 0.8, "base_risk": 0.8, "plantf": 1.0, "car": 1.0, "care": 1.0}  # final validation minADE at seed 0


def _split_block(ids, base, offset):
    rows = [{"id": i, "type": TYPES[j % 14], **{m: {k: float(b + offset) for k in KEYS} for m in study_lib.MODES}}
            for j, (i, b) in enumerate(zip(ids, base))]
    overall = aggregate.summarize(rows, study_lib.MODES)
    by_type = {t: aggregate.summarize([r for r in rows if r["type"] == t], study_lib.MODES) for t in TYPES}
    return {"overall": overall, "overall_ci95": aggregate.summarize_ci(rows, study_lib.MODES, num=50),
            "per_type": by_type, "per_scenario": rows}


def _write_eval(path, blocks):
    path.mkdir(parents=True, exist_ok=True)
    (path / "metrics.json").write_text(json.dumps({"planners": blocks, "elapsed_s": 3.0}))
    (path / "clearance.npz").write_bytes(b"")


def fabricate(runs, offsets=OFFSETS, n=28, steps=20):
    """Every eval of the study: per split a random base score per scenario, + 0.1 x seed, + the
    variant's offset; rows of each planner in its own shuffled order (pairing must go by id)."""
    rng = np.random.default_rng(0)
    runs.mkdir(parents=True, exist_ok=True)
    (runs / "study.json").write_text(json.dumps({"preset": "cpu", "seeds": [0, 1, 2], "ablation_seeds": [0]}))
    names = {"test-random": "test-random", "test-hard": "test-hard", STUDY.fresh_split: STUDY.fresh_split,
             "womd_scenarionet": "/data/somewhere/womd_scenarionet"}
    ids = {s: [f"{s[:6]}-{i:03d}" for i in range(n)] for s in names}
    base = {s: rng.uniform(0.2, 0.6, n) for s in names}

    def blocks(offset, splits, shuffle_seed):
        out = {}
        for s in splits:
            order = np.random.default_rng(shuffle_seed).permutation(n)
            b = _split_block([ids[s][k] for k in order], base[s][order], offset)
            out[names[s]] = b
        return out

    for ev in study_lib.evals(STUDY):
        spl = [s for s in ev.splits] + (["womd_scenarionet"] if ev.real else [])
        if ev.run is None:
            refs = {"log_replay": 0.35, "constant_velocity": -0.15, "rule_based": 0.2}
            _write_eval(ev.out(runs), {p: blocks(o, spl, 7) for p, o in refs.items()})
            continue
        run = study_lib.run_by_name(STUDY, ev.run)
        off = offsets.get(run.variant, 0.0) + 0.1 * run.seed
        if run.group == "ablation":
            if ev.name != "care-nll-s0":
                continue
            off -= 0.03
        if ev.select == "risk":
            off += 0.01
        _write_eval(ev.out(runs), {ev.run: blocks(off, spl, sum(ev.name.encode()))})
    for run in study_lib.all_runs(STUDY):
        wd = run.workdir(runs)
        wd.mkdir(parents=True, exist_ok=True)
        ade = VAL_ADE[run.variant] - 0.1 * run.seed  # better seeds score higher (+0.1 x seed): r < 0
        rows = [{"step": 0, "split": "val", "min_ade": ade, "mode_best": 0.5, "task": 2.0},
                {"step": 10, "split": "train", "samples_per_s": 40.0, "alm_lambda": 0.0}]
        (wd / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
        (wd / "STUDY_DONE").write_text("5 s\n")
        (wd / "wall.json").write_text(json.dumps({"train_s": 3600.0, "eval:x_s": 600.0, "tail:x_s": 60.0,
                                                  "lost_s": 36.0, "lost_s_attempts": 1}))
    (runs / "study_wall.json").write_text(json.dumps({"run_study_s": 7200.0}))
    tail_base = rng.uniform(0.5, 1.0, (n, steps))
    hard_ids = ids["test-hard"]
    for tr in study_lib.tail_risks(STUDY):
        shift = {"car": 0.0, "care": -0.1}.get(tr.run.split("-s")[0] if tr.run else "", 0.3) + (
            0.05 * int(tr.run.split("-s")[1]) if tr.run else 0.0)
        valid = np.ones((n, steps), bool)
        valid[:, -1] = False
        tr.out(runs).parent.mkdir(parents=True, exist_ok=True)
        np.savez(tr.out(runs), ids=np.array(hard_ids), types=np.array([TYPES[j % 14] for j in range(n)]),
                 var=(tail_base + shift).astype(np.float32), cvar=(tail_base + shift + 0.2).astype(np.float32),
                 valid=valid)
    return ids


@pytest.fixture
def summary(tmp_path):
    fabricate(tmp_path / "runs")
    return study_collect.collect(study_lib.load_study(tmp_path / "runs"), tmp_path / "runs")


def test_paired_difference_is_exact_when_the_effect_is_constant(summary):
    res = study_stats.contrast(summary["evals"], study_stats.difference("care", "car"), "test-hard", "r_cls")
    assert res["n_seeds"] == 5 and res["n_scenarios"] == 28  # CAR and CARE also have the pair seeds 3, 4
    # a variant with 3 seeds pairs with CARE on the 3 seeds both have
    assert study_stats.contrast(summary["evals"], study_stats.difference("care", "plantf"), "test-hard",
                                "r_cls")["n_seeds"] == 3
    # paired per seed and scenario: no spread left but the summary's 4-digit rounding
    assert res["mean"] == pytest.approx(0.05, abs=2e-4)
    assert res["ci95"] == pytest.approx([0.05, 0.05], abs=2e-4)
    # unpaired (scenario order ignored) the same means would leave a wide interval
    a = np.array(summary["evals"]["care-s0"]["splits"]["test-hard"]["per_scenario"]["r_cls"]["score"])
    b = np.array(summary["evals"]["car-s0"]["splits"]["test-hard"]["per_scenario"]["r_cls"]["score"])
    assert np.std(a - b) > 0.05  # rows are stored in each planner's own order
    mean = study_stats.contrast(summary["evals"], {"care": 1.0}, "test-hard", "r_cls")
    assert mean["ci95"][1] - mean["ci95"][0] > 0.05  # a variant's mean keeps the seed and scenario spread


def test_a_reference_pairs_with_every_seed(summary):
    res = study_stats.contrast(summary["evals"], study_stats.difference("base", "ref:constant_velocity"),
                               "test-random", "nr_cls")
    assert res["mean"] == pytest.approx(0.15 + 0.1, abs=2e-4)  # offsets 0 - (-0.15), mean seed shift 0.1
    assert res["n_seeds"] == 3


def test_one_seed_matches_the_paired_difference_eval_py_writes(summary, tmp_path):
    ev_a = json.loads((tmp_path / "runs" / "eval" / "care-s1" / "metrics.json").read_text())["planners"]["care-s1"]
    ev_b = json.loads((tmp_path / "runs" / "eval" / "plantf-s1" / "metrics.json").read_text())["planners"]["plantf-s1"]
    want = aggregate.paired_difference(ev_a["test-hard"]["per_scenario"], ev_b["test-hard"]["per_scenario"],
                                       ["nr_cls"], ["score"])["nr_cls"]["score"]
    only1 = {k: v for k, v in summary["evals"].items() if v["seed"] in (1, None)}
    got = study_stats.contrast(only1, study_stats.difference("care", "plantf"), "test-hard", "nr_cls")
    assert got["mean"] == pytest.approx(want["mean"], abs=1e-4) and got["n_seeds"] == 1


def test_factor_effects_and_interaction(summary):
    effects = {label.split(":")[0]: study_stats.contrast(summary["evals"], w, "test-random", "r_cls")["mean"]
               for label, w in study_stats.FACTORS}
    o = OFFSETS
    assert effects["risk module"] == pytest.approx((o["base_risk"] + o["care"] - o["base"] - o["car"]) / 2, abs=2e-4)
    assert effects["MDCA + ALM"] == pytest.approx((o["car"] + o["care"] - o["base"] - o["base_risk"]) / 2, abs=2e-4)
    assert effects["interaction"] == pytest.approx((o["care"] - o["car"]) - (o["base_risk"] - o["base"]), abs=2e-4)


@pytest.mark.parametrize("ci, sign, want", [([0.01, 0.1], 1, "holds"), ([-0.1, 0.1], 1, "undecided"),
                                            ([-0.1, -0.01], 1, "does not hold"), ([-0.1, -0.01], -1, "holds"),
                                            ([0.0, 0.0], 1, "undecided"), (None, 1, "undecided")])
def test_verdict_rule(ci, sign, want):
    assert study_stats.verdict(ci, sign) == want


def test_combine_needs_every_difference_for_holds():
    assert study_stats.combine(["holds", "holds"]) == "holds"
    assert study_stats.combine(["holds", "undecided"]) == "undecided"
    assert study_stats.combine(["holds", "does not hold", "undecided"]) == "does not hold"
    assert study_stats.combine([]) == "undecided"


@pytest.mark.parametrize("care_minus_car, want", [(0.05, "holds"), (0.0, "undecided"), (-0.05, "does not hold")])
def test_claims_follow_the_sign_of_the_effect(tmp_path, care_minus_car, want):
    offsets = dict(OFFSETS, care=OFFSETS["car"] + care_minus_car)
    fabricate(tmp_path / "runs", offsets)
    s = study_collect.collect(study_lib.load_study(tmp_path / "runs"), tmp_path / "runs")
    verdicts = {c["name"]: c for c in study_stats.evaluate_claims(s)}
    best = verdicts["CARE best overall"]
    assert best["verdict"] == want
    care_car = [d for d in best["differences"] if d["label"].startswith("CARE - CAR,")]
    assert len(care_car) == 2 and all(d["verdict"] == want for d in care_car)
    assert verdicts["VaR/CVaR ECDF shifts left"]["verdict"] == "holds"  # CARE 0.1 lower than CAR at every seed
    if want == "holds":
        assert all(c["verdict"] == "holds" for c in verdicts.values())


def test_make_results_writes_every_table_and_figure(tmp_path, monkeypatch):
    fabricate(tmp_path / "runs")
    monkeypatch.setattr(study_lib, "RESULTS_DIR", tmp_path / "results")
    monkeypatch.setattr(study_results, "SUMMARY", tmp_path / "results" / "summary.json")
    monkeypatch.setattr(study_results, "RESULTS_MD", tmp_path / "RESULTS.md")
    monkeypatch.setattr(study_results, "DISCUSSION", tmp_path / "discussion.md")
    (tmp_path / "discussion.md").write_text("## Discussion\n\nhand-written\n")
    assert study_results.main(["--runs-dir", str(tmp_path / "runs")]) == 0
    md = (tmp_path / "RESULTS.md").read_text()
    assert re.search(r"\| CARE - CAR \| test-hard \| 5 x 28 \| \+5\.0 \[\+5\.0, \+5\.0\] \|", md)
    assert "| **CARE best overall**" in md and md.count("| **holds** |") == 5
    assert "| CARE | 5 | " in md and "| PlanTF (SDE) | 3 | " in md and "| Log replay (expert) | - | " in md
    assert re.search(r"\| interaction: [^|]*\| \+4\.0 \[\+4\.0, \+4\.0\]", md)
    assert re.search(r"\| CARE, paper-literal nll[^|]*\| 1 \| -3\.0 \[-3\.0, -3\.0\]", md)
    assert re.search(r"\| CARE: risk-aware - highest probability \| 5 \| \+1\.0 \[\+1\.0, \+1\.0\]", md)
    assert re.search(r"\| Base \| \+25\.0 \[[^]]*\] \| yes \| yes \|", md)  # above constant velocity
    assert "Waymo (real)" in md and "2.0 h for the whole study" in md
    n = len(study_lib.all_runs(STUDY))  # each run's wall.json: 1 h training, 600 s eval, 60 s tail, 36 s lost
    assert (f"{n:.1f} h of training, {n / 6:.1f} h of evaluation and {n / 60:.1f} h of tail-risk simulation "
            f"(core-hours, one core per command; another {n / 100:.1f} h went into stopped or failed evaluation "
            "attempts that were run again)") in md
    assert md.rstrip().endswith("hand-written")
    assert "### Open-loop validation against closed loop" in md and "| attention ego encoder" in md
    assert "### Single-seed ablations against CARE's seed spread (x100)" in md
    for f in ("scores.png", "training_curves.png", "tail_risk.png", "val_vs_closed_loop.png"):
        assert (tmp_path / "results" / f).stat().st_size > 5000
    # the committed summary alone re-draws the page (a fresh clone: no runs)
    first = md
    (tmp_path / "RESULTS.md").unlink()
    assert study_results.main(["--render", "--runs-dir", str(tmp_path / "nothing")]) == 0
    assert (tmp_path / "RESULTS.md").read_text() == first


def test_eval_tail_risk_writes_per_step_series_that_collect_reads(tmp_path):
    """One real (tiny) simulation: 1 scenario, 10 steps, the constant-velocity planner."""
    out = tmp_path / "tail_risk" / "ref:constant_velocity.npz"
    assert evaluate.main(["--planner", "constant_velocity", "--config", "configs/care.py:cpu", "--split",
                          "test-hard", "--max-scenarios", "1", "--batch-size", "1", "--num-steps", "10",
                          "--tail-risk", str(out)]) == 0
    t = study_collect.load_tail(out)
    assert t["var"].shape == t["cvar"].shape == t["valid"].shape == (1, 11)
    assert t["valid"][0, :-1].all() and not t["valid"][0, -1]  # the last step has no future frame
    assert (t["cvar"][t["valid"]] >= t["var"][t["valid"]] - 1e-6).all()  # CVaR >= VaR
    per = study_collect.per_scenario_tail(t)
    assert per["plan_cvar_mean"][0] == pytest.approx(float(t["cvar"][0, :-1].mean()), abs=1e-4)


def test_a_verdict_on_fewer_than_three_seeds_is_marked_provisional(monkeypatch):
    from experiments import study_tables

    def claim(name, verdict, n_seeds):
        res = {"mean": 0.05, "ci95": [0.01, 0.09], "n_seeds": n_seeds, "n_scenarios": 280}
        return {"name": name, "claim": "text", "verdict": verdict,
                "differences": [{"label": "A - B, test-random R-CLS", "sign": 1, "result": res, "verdict": verdict}]}

    claims = [claim("one seed", "holds", 1), claim("three seeds", "holds", 3), claim("two seeds", "undecided", 2)]
    monkeypatch.setattr(study_stats, "evaluate_claims", lambda summary: claims)
    md = study_tables.claims_table({})
    assert "| **one seed**: text | **holds** (provisional: 1 seed) | A - B, test-random R-CLS | + | 1 | +5.0" in md
    assert "| **three seeds**: text | **holds** | A - B" in md  # enough seeds: no mark
    assert "| **two seeds**: text | **undecided** | A - B" in md  # undecided needs no mark


def test_discussion_quotes_are_filled_in_from_the_summary(summary):
    from experiments import study_quotes as q

    fill = lambda text: q.fill(text, summary)  # noqa: E731
    assert fill("CARE - CAR: {{care - car | test-hard | r_cls}}.") == "CARE - CAR: +5.0 [+5.0, +5.0]."
    assert fill("{{ care - car|test-hard|r_cls|no_at_fault_collisions }}") == "+5.0 [+5.0, +5.0]"
    assert fill("{{car - care | fresh | nr_cls}}") == "-5.0 [-5.0, -5.0]"  # the fresh split's short name
    o = OFFSETS
    want = 100 * ((o["care"] - o["car"]) - (o["base_risk"] - o["base"]))
    assert fill("{{factor interaction | test-random | r_cls}}") == f"{want:+.1f} [{want:+.1f}, {want:+.1f}]"
    mean = q.quote(summary, "care | test-random | nr_cls")  # a mean: unsigned, with its spread
    lo, hi = (float(x) for x in re.fullmatch(r"[\d.]+ \[([\d.]+), ([\d.]+)\]", mean).groups())
    assert hi - lo > 1.0
    assert re.fullmatch(r"[+-]0\.100 \[[+-]0\.100, [+-]0\.100\]",
                        fill("{{care - car | test-hard | r_cls | plan_var_mean}}"))  # tail risk: raw, 3 digits
    assert fill("{{verdict | CARE best overall}}") == "holds" and fill("{{seeds | care}}") == "5"
    assert fill("{{care-nll - care | test-hard | r_cls}}") == "-3.0 [-3.0, -3.0]"  # an ablation, seed 0
    assert fill("{{care-point - care | test-hard | r_cls}}") == q.NOT_RUN  # defined, not fabricated
    assert fill("no quotes {here}") == "no quotes {here}"


def test_validation_minade_against_closed_loop_within_a_family(summary):
    """The attention family's table row and quote are the correlation, over its runs, of the
    fabricated final minADE (1.0 - 0.1 x seed) with each run's mean score (offset + 0.1 x seed)."""
    from experiments import study_quotes as q
    from experiments import study_tables

    pts = study_tables.val_points(summary, ("plantf", "car", "care"), "test-hard", "r_cls")
    assert sorted(p[0] for p in pts) == sorted(n for n, t in summary["training"].items()
                                               if t["group"] == "main" and t["variant"] in ("plantf", "car", "care"))
    x = np.array([p[3] for p in pts])
    y = np.array([summary["evals"][p[0]]["splits"]["test-hard"]["overall"]["r_cls"]["score"] for p in pts])
    np.testing.assert_allclose(x, [1.0 - 0.1 * summary["training"][p[0]]["seed"] for p in pts], atol=1e-9)
    r = np.corrcoef(x, y)[0, 1]
    assert r < -0.9
    c = study_tables.val_correlation(summary, ("plantf", "car", "care"), "test-hard", "r_cls")
    assert c["n"] == len(pts) and c["pearson"] == pytest.approx(r) and c["p"] < 0.01
    assert c["slope"] == pytest.approx(np.polyfit(x, y, 1)[0])
    assert q.fill("{{val-corr attention | test-hard | r_cls}}", summary) == study_tables.fmt_corr(c)
    one = {"n": 10, "pearson": -0.9412, "spearman": -0.8167, "slope": -1.0}
    assert study_tables.fmt_corr({**one, "p": 0.0041}) == "r = -0.94 (Spearman -0.82, permutation p = 0.004, 10 runs)"
    assert study_tables.fmt_corr({**one, "p": 0.00005}) == "r = -0.94 (Spearman -0.82, permutation p < 0.001, 10 runs)"
    table = study_tables.val_table(summary)
    assert f"| test-hard | R-CLS | {len(pts)} | {r:+.2f} |" in table and "MLP ego encoder" in table


def test_a_run_is_placed_against_the_validation_fit_of_the_other_runs(summary):
    """val-fit leaves the run itself out of the line: the fit over the family's other runs, at its minADE."""
    from experiments import study_quotes as q
    from experiments import study_tables

    family = ("plantf", "car", "care")
    pts = study_tables.val_points(summary, family, "test-hard", "r_cls")
    rest = [p for p in pts if p[0] != "care-s4"]
    (own,) = [p for p in pts if p[0] == "care-s4"]
    want = aggregate.line_prediction([p[3] for p in rest], [p[4] for p in rest], own[3])
    res = study_tables.val_fit_left_out(summary, family, "care-s4", "test-hard", "r_cls")
    assert res["n"] == len(pts) - 1 and res["value"] == own[4] and res["min_ade"] == own[3]
    assert res["predicted"] == pytest.approx(want["predicted"]) and res["half"] == pytest.approx(want["half"])
    assert q.fill("{{val-fit care-s4 | attention | test-hard | r_cls}}", summary) == study_tables.fmt_val_fit(
        res, "attention"
    )
    one = {"predicted": 0.469, "half": 0.075, "n": 12, "min_ade": 1.0}
    assert (study_tables.fmt_val_fit({**one, "value": 0.397}, "attention")
            == "46.9 ± 7.5 (fit over the other 12 attention runs); scored 39.7, 7.2 below, inside the band")
    assert study_tables.fmt_val_fit({**one, "value": 0.560}, "attention").endswith("9.1 above, outside the band")
    assert study_tables.val_fit_left_out(summary, family, "care-nll-s0", "test-hard", "r_cls") is None  # not a main run


@pytest.mark.parametrize("text, match", [
    ("line one\n{{cra - car | test-hard | r_cls}}", r"discussion.md:2: \{\{cra - car.*unknown arm 'cra'"),
    ("{{care - car | test-hardest | r_cls}}", "unknown split 'test-hardest'"),
    ("{{care - car | test-hard | rcls}}", "unknown mode 'rcls'"),
    ("{{care - car | test-hard | r_cls | collisions}}", "unknown metric 'collisions'"),
    ("{{factor size | test-hard | r_cls}}", "unknown factor 'size'"),
    ("{{verdict | CARE is best}}", "with a claim of"),
    ("{{seeds | care - car}}", "one arm"),
    ("{{care - car - base | test-hard | r_cls}}", "expected 'a - b'"),
    ("{{care - car | test-hard}}", "expected"),
    ("{{val-corr transformer | test-hard | r_cls}}", "with a family of"),
    ("{{val-corr mlp | test-hard | ols}}", "unknown mode 'ols'"),
    ("{{seed-range care-nll - care | test-hard | r_cls}}", "one arm"),
    ("{{seed-range care-nll | test-hard | ols}}", "unknown mode 'ols'"),
    ("{{seed-range care-nl | test-hard | r_cls}}", "unknown arm 'care-nl'"),
    ("{{val-fit care-s4 | transformer | test-hard | r_cls}}", "with a family of"),
    ("{{val-fit care-s4 | attention | test-hard}}", "expected"),
    ("{{val-fit care-s4 | attention | test-hard | ols}}", "unknown mode 'ols'"),
    ("{{val-fit base-s0 | attention | test-hard | r_cls}}", "unknown run 'base-s0' of the attention family"),
])
def test_a_bad_discussion_quote_is_an_error_naming_it(summary, text, match):
    from experiments import study_quotes as q

    with pytest.raises(q.QuoteError, match=match):
        q.fill(text, summary)


def test_the_committed_discussion_renders_against_the_committed_summary():
    from experiments import study_quotes as q

    if not (study_results.SUMMARY.exists() and study_results.DISCUSSION.exists()):
        pytest.skip("no committed summary or discussion")
    out = q.fill(study_results.DISCUSSION.read_text(), json.loads(study_results.SUMMARY.read_text()))
    assert "{{" not in out and "}}" not in out


def test_an_ablation_is_placed_against_cares_seed_spread(summary):
    """fabricate: CARE seed s scores base + 0.07 + 0.1 s on every scenario, care-nll (seed 0) 0.03
    below CARE seed 0; the range is the t prediction interval of CARE's 5 seed means."""
    from experiments import study_quotes, study_tables

    ev = summary["evals"]
    base = np.mean(list(study_stats.scenario_values(ev["care-s0"], "test-hard", "r_cls", "score").values())) - 0.07
    care = base + 0.07 + 0.1 * np.arange(5)
    half = 2.776 * care.std(ddof=1) * np.sqrt(1 + 1 / 5)  # t_0.975(4) from a printed table
    res = study_stats.against_seed_spread(ev, "care-nll", "care", "test-hard", "r_cls")
    assert res["seeds"] == 1 and res["value"] == pytest.approx(care[0] - 0.03)
    assert res["ref_seed_means"] == pytest.approx(list(care))
    assert res["ref_range"] == pytest.approx([care.mean() - half, care.mean() + half], abs=1e-4)
    text = study_quotes.fill("{{seed-range care-nll | test-hard | r_cls}}", summary)
    assert text == (f"{100 * (care[0] - 0.03):.1f}, inside CARE's one-seed range "
                    f"[{100 * (care.mean() - half):.1f}, {100 * (care.mean() + half):.1f}] (5 seeds)")
    assert study_quotes.fill("{{seed-range care-point | test-hard | r_cls}}", summary) == study_quotes.NOT_RUN
    md = study_tables.ablation_spread_table(summary)
    assert re.search(r"\| CARE, paper-literal nll[^|]*\| 1 \| [\d.]+ \| inside \| [\d.]+ \| inside \|", md)
    assert "| CARE (the preset): its seed means | 5 | " in md


def test_the_ablation_table_compares_validation_at_the_ablation_seeds_of_evaluated_runs(summary):
    """CARE's validation minADE is 1.0 - 0.1 x seed (fabricate): at the ablation seed (0) it is 1.000,
    not the mean over every seed, and a CARE run without an evaluation (still training, its log at
    step 0) must not enter the mean. Both went wrong before: the row read the mean of every CARE log."""
    from experiments import study_tables

    def care_row():
        return next(r for r in study_tables.ablation_table(summary).splitlines() if r.startswith("| CARE (the preset)"))

    assert care_row().startswith("| CARE (the preset), seeds 0 | 1 | ") and care_row().split(" | ")[-5] == "1.000"
    del summary["evals"]["care-s0"]  # seed 0 still training: no CARE run at the ablation seed is evaluated
    summary["training"]["care-s0"]["val_curve"] = [{"step": 0, "min_ade": 18.0}]
    assert care_row().split(" | ")[-5] == "-"


def test_the_attention_table_adds_each_runs_own_margin_and_skips_unfinished_runs():
    from experiments import study_tables

    def run(arm, g_val, g_train, lam, entropy=1.7917, overrides=(), done=True):
        return {"arm": arm, "variant": "care" if arm.startswith("care") else arm, "done": done,
                "overrides": list(overrides), "val_curve": [{"attn_entropy": entropy, "alm_g": g_val}],
                "final_train": {"alm_g": g_train, "alm_lambda": lam}}

    summary = {"study": {"preset": "cpu", "overrides": []}, "training": {
        "plantf-s0": run("plantf", -0.10, 0.005, 0.0, entropy=1.7750),
        "plantf-s1": run("plantf", -0.11, 0.006, 0.0, entropy=1.7850),
        "care-s0": run("care", -0.1194, 0.005, 221.0),
        "care-s1": run("care", 0.3, 0.3, 9.0, done=False),  # still training: not in the row
        "care-m0-s0": run("care-m0", 0.0, 0.125, 4493.0, overrides=("loss.alm_margin=0.0",)),
        "base-s0": {"arm": "base", "variant": "base", "done": True, "val_curve": [{"min_ade": 1.0}]},
    }}
    rows = study_tables.attention_table(summary).splitlines()
    assert (
        rows[2]
        == "| PlanTF (SDE) | 2 | 1.7800 (1.7750-1.7850) | 0.0150 (0.0100-0.0200) | 0.126 (0.125-0.126) | 0 (0-0) |"
    )
    assert rows[3] == "| CARE | 1 | 1.7917 | 0.0006 | 0.125 | 221 |"
    assert rows[4].startswith("| CARE, ALM margin m = 0 (preset 0.12) | 1 |")
    assert rows[4].endswith("| 1 | 1.7917 | 0.0000 | 0.125 | 4493 |")
    assert len(rows) == 5  # no CAR runs, no row; the MLP family has no attention
    assert (
        study_tables.entry_config(summary, {"variant": "care", "overrides": ["loss.alm_margin=0.3"]}).loss.alm_margin
        == 0.3
    )


def test_make_results_runs_as_a_file_from_another_directory(tmp_path):
    """`python experiments/make_results.py` (the command the README names) runs the package module."""
    import subprocess
    import sys

    script = study_lib.ROOT / "experiments" / "make_results.py"
    out = subprocess.run([sys.executable, str(script), "--help"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--render" in out.stdout and "RESULTS.md" in out.stdout

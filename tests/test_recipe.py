"""experiments/recipe.py: the screen's commands, its per-run summary (which step each selection
rule ships) and the rank correlation it reports."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from experiments import recipe


def _rows():
    val = [(0, 9.0, None), (1000, 3.0, 20.0), (2000, 2.5, 60.0), (3000, 2.0, 40.0), (4000, 2.2, 50.0)]
    rows = [{"step": s, "split": "val", "task": t, "min_ade": t / 2, "cls": 1.5, "mode_best": 0.3,
             **({"cl_score": c, "cl_score_raw": c - 1} if c is not None else {})} for s, t, c in val]
    return rows + [{"step": 50, "split": "train", "loss": 1.0}]


def test_run_summary_names_the_step_each_rule_ships():
    s = recipe.run_summary(_rows())
    assert s["best_task_step"] == 3000 and s["best_task_cl"] == 40.0  # lowest validation loss
    assert s["best_cl_step"] == 2000 and s["best_cl"] == 60.0  # highest closed-loop score
    assert s["last_cl"] == 50.0 and s["best_cl_raw"] == 59.0 and s["steps"] == 4000
    assert recipe.run_summary([{"step": 0, "split": "val", "task": 1.0}]) == {"steps": 0}


def test_train_command_uses_the_screen_budget_the_recipe_and_the_seed(tmp_path):
    cmd = recipe.train_command("new", 3, tmp_path, ["train.num_steps=12000"])
    sets = [c for c in cmd if c.startswith("--config.")]
    assert "--config.train.best_metric=cl_score" in sets and "--config.seed=3" in sets
    # later overrides win (absl flags: the last value given), so --set can lift the screen's budget
    assert sets.index("--config.train.num_steps=12000") > sets.index("--config.train.num_steps=4000")
    assert cmd[cmd.index("--workdir") + 1] == str(tmp_path / "new-s3")
    for name, sets in recipe.RECIPES.items():
        assert all("=" in s for s in sets), name
    full = [c for c in recipe.train_command("select", 0, tmp_path, [], budget="full") if c.startswith("--config.")]
    assert "--config.train.num_steps=12000" in full and "--config.train.num_steps=4000" not in full
    assert "--config.train.best_metric=cl_score" in full and "--config.train.cl_val_per_type=10" in full


def _fake_run(root, name, steps, num_steps):
    wd = root / name
    for sub, step in (("checkpoints", steps), ("best", steps)):
        d = wd / sub / str(step) / "state"
        d.mkdir(parents=True)
        (d.parent / "_CHECKPOINT_METADATA").write_text("{}")
        (d / "data").write_bytes(b"x" * 10)
    (wd / "config.json").write_text(json.dumps({"train": {"num_steps": num_steps}}))
    (wd / "metrics.jsonl").write_text(json.dumps({"step": steps, "split": "train"}) + "\n")
    return wd


def test_archive_keeps_checkpoints_of_unfinished_runs_only_and_restore_puts_them_back(tmp_path, monkeypatch):
    monkeypatch.setattr(recipe, "ARCHIVE", tmp_path / "archive")
    monkeypatch.setattr(recipe, "PARTIAL", tmp_path / "partial")
    runs = tmp_path / "runs"
    _fake_run(runs, "old-s0", 4000, 4000)
    _fake_run(runs, "new-s1", 2000, 4000)
    recipe.archive(argparse.Namespace(runs_dir=runs))
    assert (tmp_path / "archive" / "old-s0" / "metrics.jsonl").is_file()
    assert not (tmp_path / "partial" / "old-s0").exists()  # finished: light outputs only
    assert (tmp_path / "partial" / "new-s1" / "checkpoints" / "2000" / "_CHECKPOINT_METADATA").is_file()
    fresh = tmp_path / "fresh"
    recipe.restore(argparse.Namespace(runs_dir=fresh))
    assert recipe.latest_step(fresh / "new-s1" / "checkpoints") == 2000 and not (fresh / "old-s0").exists()


def test_docs_quote_the_committed_seed0_screen():
    """The numbers docs/training.md quotes from the seed-0 screen are those of the committed file."""
    root = Path(recipe.ROOT)
    data = json.loads((root / "experiments/results/recipe/checkpoint_test_seed0.json").read_text())
    doc = (root / "docs/training.md").read_text()
    sp = data["spearman"]
    quoted = [
        sp["test_r_cls"]["val_cl (closed-loop validation)"],
        sp["test_r_cls"]["val_task (lower is better, negated)"],
        sp["test_nr_cls"]["val_cl (closed-loop validation)"],
        sp["test_nr_cls"]["val_task (lower is better, negated)"],
    ]
    for x in quoted:
        assert f"{x:.2f}" in doc, x
    pts = {(p["run"], p["step"]): p for p in data["points"]}
    for key, mode in ((("old-s0", 3000), "test_r_cls"), (("old-s0", 4000), "test_r_cls"),
                      (("new-s0", 4000), "test_nr_cls"), (("new-s0", 4000), "test_r_cls")):
        assert f"{pts[key][mode]:.1f}" in doc, (key, mode)


def test_docs_quote_the_committed_screen_runs():
    doc = " ".join((Path(recipe.ROOT) / "docs/training.md").read_text().split())
    s = {name: recipe.run_summary(recipe.read_rows(recipe.ARCHIVE / name)) for name in
         ("old-s0", "new-s0", "old-s1", "new-s1")}
    for seed in (0, 1):
        new, old = s[f"new-s{seed}"], s[f"old-s{seed}"]
        assert f"{new['best_cl']:.1f} against {old['best_cl']:.1f}" in doc, seed
        last_raw = new["evals"][-1][2]
        assert f"{new['last_cl']:.1f} / {last_raw:.1f}" in doc, seed


def test_docs_quote_the_committed_execution_rules():
    """The validation-split means of docs/training.md are those of execution.json."""
    doc = " ".join((Path(recipe.ROOT) / "docs/training.md").read_text().split())
    data = json.loads((recipe.ARCHIVE / "execution.json").read_text())["scores"]
    assert len(data) == 6
    mean = {(rule, m): np.mean([v[rule][m] for v in data.values()]) for rule in ("logit", "consensus", "mean")
            for m in ("nr_cls", "r_cls")}
    for m, word in (("nr_cls", "NR-CLS"), ("r_cls", "R-CLS")):
        assert (f"{word} {mean['consensus', m]:.1f} and {mean['mean', m]:.1f} against {mean['logit', m]:.1f}"
                in doc.replace("(consensus) and", "and").replace(" (mean) against", " against")), m


def test_confirm_scores_every_run_beside_the_references_on_every_split(tmp_path, monkeypatch):
    calls = []
    done = argparse.Namespace(returncode=0)
    monkeypatch.setattr(recipe.subprocess, "run", lambda cmd, cwd: calls.append(cmd) or done)
    args = argparse.Namespace(ckpt=[tmp_path / "a", tmp_path / "b"], planners="log_replay,rule_based", select=None,
                              max_splits=None, out=tmp_path / "out")
    assert recipe.confirm(args) == 0
    cmd = calls[0]
    splits = [cmd[i + 1] for i, c in enumerate(cmd) if c == "--split"]
    assert splits[0] == "test-random" and splits[1].startswith("synthetic:317")  # the study's fresh split
    assert [cmd[i + 1] for i, c in enumerate(cmd) if c == "--ckpt"] == [str(tmp_path / "a"), str(tmp_path / "b")]
    assert cmd[cmd.index("--per-type") + 1] == "20" and "--select" not in cmd


def _metrics(path, planners, n=4, seed=0):
    rng = np.random.default_rng(seed)
    out = {}
    for name in planners:
        rows = [{"id": f"s{i}", "nr_cls": {"score": float(rng.uniform())}, "r_cls": {"score": float(rng.uniform())}}
                for i in range(n)]
        overall = {m: {"score": float(np.mean([r[m]["score"] for r in rows]))} for m in ("nr_cls", "r_cls")}
        out[name] = {"test-random": {"per_scenario": rows, "overall": overall,
                                     "overall_ci95": {m: {"score": [0.0, 1.0]} for m in overall}}}
    path.write_text(json.dumps({"planners": out}))
    return out


def test_summarize_groups_seeds_and_reads_every_call(tmp_path, monkeypatch):
    monkeypatch.setattr(recipe, "ARCHIVE", tmp_path / "archive")
    a = _metrics(tmp_path / "a.json", ["select-s0", "select-s1", "rule_based"])
    b = _metrics(tmp_path / "b.json", ["select-s2"], seed=1)
    recipe.summarize(argparse.Namespace(metrics=[tmp_path / "a.json", tmp_path / "b.json"]))
    res = json.loads((tmp_path / "archive" / "confirm.json").read_text())
    g = res["seed_groups"]["select"]["test-random"]["nr_cls"]
    per = [100 * np.mean([r["nr_cls"]["score"] for r in src[n]["test-random"]["per_scenario"]])
           for src, n in ((a, "select-s0"), (a, "select-s1"), (b, "select-s2"))]
    assert g["seeds"] == ["select-s0", "select-s1", "select-s2"] and "rule_based" not in res["seed_groups"]
    np.testing.assert_allclose(g["per_seed"], per)
    np.testing.assert_allclose(g["mean"], np.mean(per), atol=1e-3)  # per-scenario scores are rounded to 1e-4
    assert g["max_minus_min"] == pytest.approx(max(per) - min(per))
    assert g["ci95"][0] <= g["mean"] <= g["ci95"][1]
    assert res["planners"]["rule_based"]["test-random"]["ids"] == ["s0", "s1", "s2", "s3"]
    md = (tmp_path / "archive" / "confirm.md").read_text()
    assert f"| select | test-random | nr_cls | {per[0]:.1f}, {per[1]:.1f}, {per[2]:.1f} |" in md


def test_docs_quote_the_committed_confirmation():
    doc = " ".join((Path(recipe.ROOT) / "docs/training.md").read_text().split())
    seeds = json.loads((recipe.ARCHIVE / "confirm.json").read_text())["seed_groups"]["select"]
    for split, words in (("test-random", "test-random (280 scenarios) the three seeds score"),):
        nr, r = seeds[split]["nr_cls"], seeds[split]["r_cls"]
        assert words in doc
        assert "NR-CLS " + ", ".join(f"{x:.1f}" for x in nr["per_seed"]) + f" (mean {nr['mean']:.1f}" in doc
        for ci in (nr["ci95"], r["ci95"]):
            assert f"[{ci[0]:.1f}, {ci[1]:.1f}]" in doc
        assert "R-CLS " + ", ".join(f"{x:.1f}" for x in r["per_seed"]) + f" (mean {r['mean']:.1f}" in doc
        assert f"seed spread is now {nr['max_minus_min']:.1f} (NR) and {r['max_minus_min']:.1f}" in doc
    fresh = [k for k in seeds if k.startswith("synthetic:")][0]
    assert f"NR-CLS {seeds[fresh]['nr_cls']['mean']:.1f}, R-CLS {seeds[fresh]['r_cls']['mean']:.1f}" in doc

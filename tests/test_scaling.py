"""experiments/scaling.py (the curve's points, commands, resumption) and experiments/scaling_results.py
(summary, intervals, failures, table and plot) without training anything: the commands are faked."""

import json
from pathlib import Path

import numpy as np
import pytest

from care_jax import datatypes, inference
from experiments import jobs, scaling, scaling_results


@pytest.mark.parametrize("curve", [scaling.Curve(), scaling.TINY])
def test_points_span_16x_for_at_least_two_widths(curve):
    pts = scaling.points(curve)
    assert len(curve.widths) >= 2
    for w in curve.widths:
        steps = sorted(p.steps for p in pts if p.width == w)
        assert len(steps) >= 4 and steps[-1] / steps[0] >= 16
    assert len({p.name for p in pts}) == len(pts) == len(curve.widths) * len(curve.steps)
    assert all(p.samples == p.steps * curve.batch_size for p in pts)


def test_default_curve_scores_at_least_ten_per_type_and_every_mode():
    c = scaling.Curve()
    assert c.per_type >= 10 and scaling.MODES == ("ols", "nr_cls", "r_cls") and scaling.SPLIT == "test-random"


def test_dry_run_prints_train_and_eval_commands(tmp_path, capsys):
    assert scaling.main(["--dry-run", "--runs-dir", str(tmp_path), "--only", "w64-s1000", "--only", "reference",
                         "--set", "loss.mode_score=l2"]) == 0
    out = capsys.readouterr().out
    train = next(line for line in out.splitlines() if "train.py" in line)
    for piece in ("--config=configs/care.py:study", f"--workdir={tmp_path / 'w64-s1000'}", "--config.model.dim=64",
                  "--config.train.num_steps=1000", "--config.train.batch_size=32", "--config.data.num_scenes=8000",
                  "--config.loss.mode_score=l2"):
        assert piece in train
    evals = [line for line in out.splitlines() if "eval.py" in line]
    assert len(evals) == 2 and all(
        "--split=test-random" in e and "--per-type=10" in e and "--modes=ols,nr_cls,r_cls" in e for e in evals
    )
    assert any(f"--ckpt={tmp_path / 'w64-s1000'}" in e for e in evals)
    assert any("--planner=log_replay,constant_velocity,rule_based" in e for e in evals)
    assert "w32-s250" not in out
    assert not list(tmp_path.iterdir())  # a dry run writes nothing
    with pytest.raises(SystemExit, match="scored scenes"):
        scaling.main(["--dry-run", "--runs-dir", str(tmp_path), "--set", "synthetic.num_agents=3"])
    with pytest.raises(SystemExit, match="unknown point"):
        scaling.main(["--dry-run", "--runs-dir", str(tmp_path), "--only", "w7-s1"])


class FakeCommands:
    """Stands in for subprocess.run: records train.py / eval.py calls and writes what they would."""

    def __init__(self, fail_on: str | None = None, preempt_on: str | None = None):
        self.calls, self.fail_on, self.preempt_on = [], fail_on, preempt_on

    def __call__(self, cmd, log, env):
        self.calls.append(cmd)
        if self.fail_on and any(self.fail_on in c for c in cmd):
            return 3
        if "train.py" in cmd:  # a checkpoint at the last step, or half-way when preempted (exit 0 both)
            arg = lambda key: next(c for c in cmd if c.startswith(key))[len(key):]  # noqa: E731
            steps = int(arg("--config.train.num_steps="))
            preempted = self.preempt_on and any(self.preempt_on in c for c in cmd)
            ck = Path(arg("--workdir=")) / inference.PERIODIC / str(steps // 2 if preempted else steps)
            ck.mkdir(parents=True, exist_ok=True)
            (ck / inference.COMMIT_FILE).write_text("{}")
        if "eval.py" in cmd:
            out = Path(next(c for c in cmd if c.startswith("--out="))[len("--out="):])
            out.mkdir(parents=True, exist_ok=True)
            (out / "metrics.json").write_text("{}")
            (out / "clearance.npz").write_bytes(b"")
        return 0

    def count(self, prog):
        return sum(prog in c for c in self.calls)


def test_resumption_skips_finished_points_and_records_wall_time(tmp_path, monkeypatch):
    monkeypatch.setattr(scaling, "build_dataset", lambda curve: None)
    fake = FakeCommands()
    monkeypatch.setattr(jobs, "run_child", fake)
    args = ["--tiny", "--runs-dir", str(tmp_path), "--jobs", "1"]
    n = len(scaling.points(scaling.TINY))
    assert scaling.main(args) == 0
    assert fake.count("train.py") == n and fake.count("eval.py") == n + 1
    wall = json.loads((tmp_path / "w16-s2" / "wall.json").read_text())
    assert wall["train_s_attempts"] == 1 and wall["eval_s_attempts"] == 1 and wall["train_s"] >= 0
    assert json.loads((tmp_path / "curve.json").read_text())["steps"] == list(scaling.TINY.steps)

    fake.calls.clear()
    assert scaling.main(args) == 0
    assert fake.calls == []  # everything done: nothing runs

    (tmp_path / "eval" / "w32-s8" / "metrics.json").unlink()  # an evaluation lost: only it runs again
    assert scaling.main(args) == 0
    assert (
        fake.count("train.py") == 0
        and fake.count("eval.py") == 1
        and "--ckpt=" + str(tmp_path / "w32-s8") in fake.calls[0]
    )


def test_a_failed_training_is_reported_and_retried(tmp_path, monkeypatch):
    monkeypatch.setattr(scaling, "build_dataset", lambda curve: None)
    fake = FakeCommands(fail_on="--workdir=" + str(tmp_path / "w16-s4"))
    monkeypatch.setattr(jobs, "run_child", fake)
    args = ["--tiny", "--runs-dir", str(tmp_path), "--jobs", "1", "--only", "w16-s4", "--only", "w16-s2"]
    assert scaling.main(args) == 1
    assert not (tmp_path / "w16-s4" / "SCALING_DONE").exists()
    assert json.loads((tmp_path / "w16-s4" / "wall.json").read_text())["train_s_attempts"] == 1
    assert (tmp_path / "w16-s2" / "SCALING_DONE").exists()
    fake.fail_on, fake.calls = None, []
    assert scaling.main(args) == 0
    assert fake.count("train.py") == 1 and fake.count("eval.py") == 1
    assert json.loads((tmp_path / "w16-s4" / "wall.json").read_text())["train_s_attempts"] == 2


def test_a_preempted_training_is_not_marked_done(tmp_path, monkeypatch):
    """train.py exits 0 after a SIGTERM too (it saved a checkpoint): the point must not count as trained."""
    monkeypatch.setattr(scaling, "build_dataset", lambda curve: None)
    fake = FakeCommands(preempt_on="--workdir=" + str(tmp_path / "w16-s4"))
    monkeypatch.setattr(jobs, "run_child", fake)
    args = ["--tiny", "--runs-dir", str(tmp_path), "--jobs", "1", "--only", "w16-s4"]
    assert scaling.main(args) == 1
    assert not (tmp_path / "w16-s4" / "SCALING_DONE").exists() and fake.count("eval.py") == 0
    fake.preempt_on, fake.calls = None, []
    assert scaling.main(args) == 0
    assert (tmp_path / "w16-s4" / "SCALING_DONE").exists() and fake.count("eval.py") == 1


def test_apply_overrides_reads_literals_like_train_py():
    from care_jax.presets import get_config

    cfg = get_config("care:study")
    jobs.apply_overrides(cfg, ("data.num_scenes=123", "loss.mode_score=l2", "model.nat_heads=(1, 1, 2)"))
    assert cfg.data.num_scenes == 123 and cfg.loss.mode_score == "l2" and tuple(cfg.model.nat_heads) == (1, 1, 2)


# ---------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------


def _entry(rng, score_mean, fail_every=0):
    """A metrics.json planners[name][split] entry: 14 types x 3 scenarios."""
    rows = []
    for i, ty in enumerate(datatypes.SCENARIO_TYPES[:14] * 3):
        fail = fail_every and i % fail_every == 0
        row = {"id": f"s{i}", "type": ty}
        for m in scaling.MODES:
            s = 0.0 if fail else float(np.clip(rng.normal(score_mean, 0.1), 0, 1))
            row[m] = {"score": s, "multiplier": 0.0 if fail else 1.0, "no_at_fault_collisions": 0.0 if fail else 1.0,
                      "drivable_area_compliance": 1.0, "progress": 0.8, "making_progress": 1.0}
        rows.append(row)
    overall = {m: {k: float(np.mean([r[m][k] for r in rows])) for k in rows[0][m]} for m in scaling.MODES}
    return {"overall": overall, "per_type": {}, "per_scenario": rows, "tail_risk": {}}


def _fabricate(runs: Path, with_intervals: bool = False):
    rng = np.random.default_rng(0)
    curve = scaling.TINY
    runs.mkdir(parents=True, exist_ok=True)
    (runs / "curve.json").write_text(json.dumps({k: list(v) if isinstance(v, tuple) else v
                                                 for k, v in curve.__dict__.items()}))
    for j, p in enumerate(scaling.points(curve)[:-1]):  # the last point not evaluated yet
        entry = _entry(rng, 0.2 + 0.05 * j, fail_every=3)
        if with_intervals:
            entry["overall_ci95"] = {m: {"score": [0.01, 0.99]} for m in scaling.MODES}
        out = scaling.eval_out(runs, p.name)
        out.mkdir(parents=True)
        (out / "metrics.json").write_text(json.dumps({"planners": {p.name: {scaling.SPLIT: entry}}}))
        scaling.workdir(runs, p).mkdir()
        (scaling.workdir(runs, p) / "wall.json").write_text(json.dumps({"train_s": 60.0 * (j + 1), "eval_s": 30.0}))
    ref = {
        n: {scaling.SPLIT: _entry(rng, s)}
        for n, s in (("log_replay", 0.9), ("constant_velocity", 0.3), ("rule_based", 0.6))
    }
    out = scaling.eval_out(runs, scaling.REFERENCE)
    out.mkdir(parents=True)
    (out / "metrics.json").write_text(json.dumps({"planners": ref}))
    return curve


def test_results_render_table_plot_and_failures(tmp_path):
    runs = tmp_path / "runs"
    curve = _fabricate(runs)
    page, fig, summ = tmp_path / "docs" / "scaling.md", tmp_path / "docs" / "img" / "scaling.png", tmp_path / "s.json"
    assert (
        scaling_results.main(
            ["--runs-dir", str(runs), "--page", str(page), "--figure", str(fig), "--summary", str(summ)]
        )
        == 0
    )
    text = page.read_text()
    assert (
        text.startswith("# Scaling curve") and "python -m experiments.scaling_results --runs-dir" in text.split("##")[0]
    )
    assert "![scaling curve](img/scaling.png)" in text and fig.stat().st_size > 10_000
    s = json.loads(summ.read_text())
    assert len(s["points"]) == len(scaling.points(curve)) - 1
    assert set(s["reference"]) == {"log_replay", "constant_velocity", "rule_based"}
    p0 = s["points"][0]
    assert p0["samples"] == p0["steps"] * curve.batch_size and p0["train_s"] == 60.0
    # every third scenario fails: types 0, 3, 6, ... of the 14 x 3 rows
    metrics = json.loads((scaling.eval_out(runs, p0["name"]) / "metrics.json").read_text())
    rows = metrics["planners"][p0["name"]][scaling.SPLIT]["per_scenario"]
    for ty, frac in p0["failures_by_type"].items():
        sel = [i for i, r in enumerate(rows) if r["type"] == ty]
        assert frac == pytest.approx(np.mean([i % 3 == 0 for i in sel]))
    for line in (f"| {p0['name']} | 16 | 2 | 8 | 1.0 + 0.5 |", "| rule_based | - |", "| Scenario type |"):
        assert line in text
    # re-rendered from the summary alone: the same page
    page2 = tmp_path / "docs" / "again.md"
    assert scaling_results.main(["--from-summary", "--summary", str(summ), "--page", str(page2), "--figure", str(fig),
                                 "--runs-dir", str(runs)]) == 0
    assert page2.read_text() == text


def test_intervals_from_metrics_json_win_over_the_bootstrap(tmp_path):
    runs = tmp_path / "runs"
    _fabricate(runs, with_intervals=True)
    s = scaling_results.collect(runs)
    assert all(p["scores"][m]["ci"] == [0.01, 0.99] for p in s["points"] for m in scaling.MODES)
    assert all(r["scores"]["nr_cls"]["ci"] != [0.01, 0.99] for r in s["reference"].values())  # bootstrap there


def test_bootstrap_interval_matches_the_normal_approximation():
    x = np.random.default_rng(1).uniform(0, 1, 400)
    lo, hi = scaling_results.bootstrap_interval(x, n=4000)
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)
    assert lo < x.mean() < hi
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.1)
    assert scaling_results.bootstrap_interval([]) is None
    assert scaling_results.bootstrap_interval([0.5] * 10) == [0.5, 0.5]


@pytest.mark.parametrize("entry, want", [
    ({"overall_ci95": {"nr_cls": {"score": [0.5, 0.6]}}}, [0.5, 0.6]),  # eval.py's layout
    ({"overall_ci95": {"r_cls": {"score": [0.5, 0.6]}}}, None),
    ({"overall": {"nr_cls": {"score": 0.5}}}, None),
])
def test_metric_interval_reads_the_known_layouts(entry, want):
    assert scaling_results.metric_interval(entry, "nr_cls") == want


def test_a_runs_folder_holds_one_recipe_and_accumulates_budgets(tmp_path, monkeypatch):
    monkeypatch.setattr(scaling, "build_dataset", lambda curve: None)
    monkeypatch.setattr(jobs, "run_child", FakeCommands())
    base = ["--tiny", "--runs-dir", str(tmp_path), "--jobs", "1"]
    assert scaling.main(base + ["--steps", "2,32"]) == 0
    assert scaling.main(base + ["--steps", "4,64"]) == 0
    assert json.loads((tmp_path / "curve.json").read_text())["steps"] == [2, 4, 32, 64]
    with pytest.raises(SystemExit, match="holds another curve.*num_scenes"):
        scaling.main(base + ["--num-scenes", "99"])


def test_stop_passes_sigterm_to_the_running_command(tmp_path):
    import sys
    import threading

    rc = []
    with open(tmp_path / "log", "w") as log:
        t = threading.Thread(target=lambda: rc.append(jobs.run_child(
            [sys.executable, "-c", "import time; time.sleep(60)"], log, {})))
        t.start()
        for _ in range(200):
            if jobs.RUNNING:
                break
            threading.Event().wait(0.05)
        try:
            jobs.stop_children(None, None)
            t.join(20)
            assert rc == [-15]  # killed by SIGTERM, not left running
            assert jobs.run_child([sys.executable, "-c", "pass"], log, {}) == 143  # nothing new starts
        finally:
            jobs.STOPPING.clear()


def test_schedule_starts_the_longest_training_first_on_several_slots(tmp_path):
    curve = scaling.Curve(widths=(32, 64), steps=(250, 4000))
    pts = scaling.points(curve)
    todo = pts + [None]
    assert scaling.schedule(tmp_path, todo, 1) == todo  # one slot: smallest first, as listed
    order = scaling.schedule(tmp_path, todo, 2)
    assert [p.name if p else None for p in order] == ["w64-s4000", "w32-s4000", "w64-s250", "w32-s250", None]
    done = scaling.workdir(tmp_path, pts[-1])  # w64-s4000 trained: only its evaluation is left
    done.mkdir(parents=True)
    (done / "SCALING_DONE").write_text("1 s\n")
    assert scaling.schedule(tmp_path, todo, 2)[0].name == "w32-s4000"


def test_the_cpu_preset_is_the_curves_largest_point():
    """checkpoints/care/ is the curve's point w32-s12000 with state dropout on MDCA (`--set
    risk.geometry=circles --set data.min_future_steps=10 --set model.mdca_state_dropout=0.75`);
    `configs/care.py:cpu` must train exactly that run."""
    from care_jax.presets import variant_config

    curve = scaling.Curve(
        overrides=("risk.geometry=circles", "data.min_future_steps=10", "model.mdca_state_dropout=0.75")
    )
    point = scaling.Point(32, 12000, curve)
    cfg = variant_config("care", "study")
    jobs.apply_overrides(cfg, ("seed=0", "data.shuffle_seed=0") + point.overrides())
    # the recipe's selection: best/ by the closed-loop validation score, evaluated every 1,000 steps
    jobs.apply_overrides(cfg, ("train.eval_every=1000", "train.cl_val_per_type=10", "train.best_metric=cl_score"))
    assert cfg.to_dict() == variant_config("care", "cpu").to_dict()

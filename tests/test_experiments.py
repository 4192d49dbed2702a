"""experiments/: the study's run list, its commands, and RESULTS.md rendering from a summary."""

import re

import pytest

from experiments import make_results
from experiments import run_study
from experiments import study as study_lib
def test_study_runs_are_unique_and_their_overrides_exist():
    from care_jax.presets import variant_config

    runs = study_lib.all_runs()
    assert len({r.name for r in runs}) == len(runs)
    assert sum(r.group == "main" for r in runs) == len(study_lib.VARIANTS) * len(study_lib.SEEDS) >= 15
    for r in runs:
        c = variant_config(r.variant, "study")
        for o in r.overrides:
            key, _ = o.split("=", 1)
            node = c
            for part in key.split("."):
                assert part in node, f"{r.name}: override {o} names no config field"
                node = node[part]
    evs = study_lib.evals()
    assert len({e.name for e in evs}) == len(evs)
    assert all(e.run is None or study_lib.run_by_name(e.run) for e in evs)
    with pytest.raises(KeyError, match="no study run"):
        study_lib.run_by_name("nope")


def test_dry_run_prints_train_and_eval_commands(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(study_lib, "RUNS_DIR", tmp_path)
    assert run_study.main(["--dry-run", "--only", "care-lcvar4-s0"]) == 0
    out = capsys.readouterr().out
    assert "train.py --config=configs/care.py:study" in out and "--config.risk.lambda_cvar=4.0" in out
    assert "--config.seed=0" in out and f"--workdir={tmp_path / 'care-lcvar4-s0'}" in out
    assert "eval.py" in out and "--modes=nr_cls,r_cls" in out and "--split=test-hard" in out
    with pytest.raises(SystemExit, match="unknown run"):
        run_study.main(["--dry-run", "--only", "nope"])


def _fake_summary():
    def ev(run, nr, select="logit"):
        overall = {m: {"score": nr, "no_at_fault_collisions": 0.5} for m in make_results.MODES}
        split = {"overall": overall, "per_type": {"starting_right_turn": {"r_cls": nr}},
                 "scores": [["sc-1", "starting_right_turn", 0.1, nr, nr]]}
        return {"run": run, "select": select, "what": run or "Log replay (expert)", "elapsed_s": 1.0,
                "splits": {"test-random": split, "test-hard": split}}

    training = {f"{v}-s{s}": {"variant": v, "seed": s, "group": "main", "what": v, "done": True, "wall_s": 10.0,
                              "samples_per_s": 50.0, "overrides": [], "final_train": {"alm_lambda": 0.0},
                              "val_curve": [{"step": 0, "task": 3.0, "min_ade": 2.0, "mode_best": 0.5},
                                            {"step": 10, "task": 2.0, "min_ade": 1.0, "mode_best": 0.6}]}
                for v in ("car", "care") for s in (0, 1)}
    evals = {"ref:log_replay": ev(None, 0.9)}
    for name, nr in (("car-s0", 0.2), ("car-s1", 0.4), ("care-s0", 0.5), ("care-s1", 0.7)):
        evals[name] = ev(name, nr)
    evals["care-s0-risksel"] = ev("care-s0", 0.6, "risk")
    series = {"var": [0.1, 0.2, 0.3], "cvar": [0.2, 0.3, 0.4], "valid": [1, 1, 0]}
    showcase = {"starting_right_turn": {"scenario": "sc-1", "series": {"ref:log_replay": series, "care-s0": series,
                                                                       "care-s1": series}}}
    return {"study": {"splits": ["test-random", "test-hard"]}, "training": training, "evals": evals,
            "showcase": showcase}


def test_render_writes_tables_with_mean_and_sd_and_figures(tmp_path, monkeypatch):
    monkeypatch.setattr(study_lib, "RESULTS_DIR", tmp_path / "results")
    monkeypatch.setattr(study_lib, "ROOT", tmp_path)
    monkeypatch.setattr(make_results, "RESULTS_MD", tmp_path / "RESULTS.md")
    (tmp_path / "discussion.md").write_text("## Discussion\n\nhand-written\n")
    monkeypatch.setattr(make_results, "DISCUSSION", tmp_path / "discussion.md")
    make_results.render(_fake_summary())
    md = (tmp_path / "RESULTS.md").read_text()
    # CAR: 20 and 40 -> mean 30, sample sd 14.1; CARE: 50 and 70 -> 60 ± 14.1
    assert re.search(r"\| CAR \| 2 \| 30\.0 ± 14\.1 \|", md)
    assert re.search(r"\| CARE \| 2 \| 60\.0 ± 14\.1 \|", md)
    assert "| Log replay (expert) | - | 90.0 |" in md
    assert "risk-aware (eq. 13-15) | 1 | 60.0 |" in md  # the risk-at-inference row
    # showcase: mean over valid steps only (0.1, 0.2 -> 0.15) and the scenario's R-CLS
    assert "| CARE (n=2) | 0.150 ± 0.000 | 0.250 ± 0.000 | 0.300 ± 0.000 | 60.0 ± 14.1 |" in md
    # factor effects: per seed CARE - CAR = 0.3 at both seeds; factors needing Base have no cells
    assert "| CARE - CAR | +30.0 ± 0.0 (n=2) |" in md
    assert re.search(r"\| risk module [^|]*\| - \|", md)
    assert md.rstrip().endswith("hand-written")
    for f in ("scores.png", "training_curves.png", "tail_risk_starting_right_turn.png"):
        assert (tmp_path / "results" / f).stat().st_size > 5000

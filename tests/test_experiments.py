"""experiments/: the first edition's RESULTS.md re-drawn from its committed summary (the second
edition's run list, commands and results are tested in tests/test_study2*.py)."""

import json
import re

from experiments import make_results, results_edition1
from experiments import study as study_lib


def _fake_summary():
    def ev(run, nr, select="logit"):
        overall = {m: {"score": nr, "no_at_fault_collisions": 0.5} for m in results_edition1.MODES}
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
    return {"study": {"splits": ["test-random", "test-hard"], "seeds": [0, 1], "per_type": 5}, "training": training,
            "evals": evals,
            "showcase": showcase}


def test_render_writes_tables_with_mean_and_sd_and_figures(tmp_path, monkeypatch):
    (tmp_path / "discussion.md").write_text("## Discussion\n\nhand-written\n")
    monkeypatch.setattr(results_edition1, "DISCUSSION", tmp_path / "discussion.md")
    results_edition1.render(_fake_summary(), tmp_path / "RESULTS.md", tmp_path / "results")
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
    assert "![scores](results/scores.png)" in md  # figure links relative to the page


def test_the_committed_first_edition_is_redrawn_unchanged(tmp_path, monkeypatch):
    """make_results re-draws edition 1 from experiments/results/edition1/summary.json: the page it
    writes equals the committed one (figures into a scratch folder)."""
    summary = json.loads(results_edition1.SUMMARY.read_text())
    md = results_edition1.EDITION_DIR / "RESULTS.md"
    out = tmp_path / "RESULTS.md"
    monkeypatch.setattr(results_edition1, "figure_showcase", lambda *a: None)
    monkeypatch.setattr(results_edition1, "figure_scores", lambda *a: None)
    monkeypatch.setattr(results_edition1, "figure_training", lambda *a: None)
    results_edition1.render(summary, out, tmp_path)
    strip = lambda text: re.sub(r"\]\([^)]*\.png\)", "](figure)", text)  # noqa: E731  (links differ by folder)
    assert strip(out.read_text()) == strip(md.read_text())
    assert "| CARE | 3 | 36.1 ± 0.6 | 19.5 ± 2.9 |" in out.read_text()


def test_root_results_page_is_the_first_edition_until_the_second_has_a_summary(tmp_path, monkeypatch):
    monkeypatch.setattr(make_results, "SUMMARY", tmp_path / "absent.json")
    monkeypatch.setattr(make_results, "RESULTS_MD", tmp_path / "RESULTS.md")
    monkeypatch.setattr(results_edition1, "RESULTS_MD", tmp_path / "edition1.md")
    monkeypatch.setattr(results_edition1, "EDITION_DIR", tmp_path / "figs")
    monkeypatch.setattr(results_edition1, "render", lambda s, md=tmp_path / "edition1.md", fig_dir=None, note="":
                        md.write_text(note + "edition 1"))
    assert make_results.main(["--render", "--runs-dir", str(tmp_path / "no-runs")]) == 0
    assert (tmp_path / "RESULTS.md").read_text() == make_results.EDITION1_NOTE + "edition 1"
    assert study_lib.RESULTS_DIR.name == "results"

"""Every number in README.md comes from a committed result file: each is recomputed here from
that file (the shipped checkpoint's report and run directory, the study's summary.json) and must
appear in the README as written, so the page cannot go stale without this test failing."""

import json
import re
import statistics
from pathlib import Path

import pytest
from helpers import report_table1

from experiments import study_stats, study_tables

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
SHIPPED_REPORT = ROOT / "experiments" / "results" / "shipped_care" / "report.md"
SHIPPED_RUN = ROOT / "checkpoints" / "care"
SUMMARY = ROOT / "experiments" / "results" / "summary.json"

# README row title -> planner name in the shipped checkpoint's report
SHIPPED_ROWS = {"CARE (`checkpoints/care`)": "w32-s12000", "Rule-based (PDM-Closed-like)": "rule_based",
                "Constant velocity": "constant_velocity", "Log replay (the expert)": "log_replay"}


def prose() -> str:
    """The README without its code blocks, lines joined (numbers in a sentence may wrap)."""
    return " ".join(re.sub(r"```.*?```", "", README, flags=re.S).split())


def one_decimal(cell: str, interval: bool) -> str:
    """'69.78 [62.78, 76.51]' -> '69.8 [62.8, 76.5]' (or '69.8' without the interval)."""
    x = [float(v) for v in re.findall(r"-?\d+\.\d+", cell)]
    return f"{x[0]:.1f} [{x[1]:.1f}, {x[2]:.1f}]" if interval else f"{x[0]:.1f}"


def test_the_shipped_checkpoint_table_is_its_report():
    table = report_table1(SHIPPED_REPORT)
    for title, planner in SHIPPED_ROWS.items():
        row = table[planner]
        want = (f"| {title} | {one_decimal(row['test-random NR-CLS'], True)} | "
                f"{one_decimal(row['test-random R-CLS'], True)} | {one_decimal(row['test-random OLS'], False)} |")
        assert want in README, want
    assert "--per-type 10" in SHIPPED_REPORT.read_text() and "(10 scenarios of each type)" in prose()


def test_the_shipped_checkpoint_is_described_by_its_run_directory():
    cfg = json.loads((SHIPPED_RUN / "config.json").read_text())
    size = json.loads((SHIPPED_RUN / "MANIFEST.json").read_text())["total_bytes"] / 1e6
    want = (f"`checkpoints/care/` ({size:.1f} MB) is CARE at width {cfg['model']['dim']} after "
            f"{cfg['train']['num_steps']:,} steps of batch {cfg['train']['batch_size']}")
    assert want in prose(), want


@pytest.fixture(scope="module")
def summary() -> dict:
    return json.loads(SUMMARY.read_text())


def test_the_verdicts_are_the_studys(summary):
    claims = study_stats.evaluate_claims(summary)
    assert len(claims) == 5
    for c in claims:
        assert f"| {c['name']} | {c['verdict']} |" in README, c["name"]


def test_the_quoted_differences_and_the_study_size_are_the_summarys(summary):
    text = prose()
    care_car = study_stats.contrast(summary["evals"], study_stats.difference("care", "car"), "test-random", "r_cls")
    assert (f"CARE - CAR is {study_tables.fmt(care_car, signed=True)} R-CLS on test-random over "
            f"{care_car['n_seeds']} seeds") in text
    risk = next(c for c in study_stats.evaluate_claims(summary) if c["name"] == "risk module helps")
    effect = next(d["result"] for d in risk["differences"] if "test-hard R-CLS" in d["label"])
    assert f"main effect on test-hard R-CLS is {study_tables.fmt(effect, signed=True)}" in text
    tr = summary["training"]
    n_main = sum(t["group"] == "main" and t.get("done", False) for t in tr.values())
    n_abl = sum(t["group"] == "ablation" and t.get("done", False) for t in tr.values())
    st = summary["study"]
    seeds, pair = len(st["seeds"]), len(st["seeds"]) + len(st["pair_seeds"])
    assert (f"({n_main} main runs: {seeds} seeds each, {pair} for CAR and CARE; {n_abl} CARE ablations)") in text
    assert f"({summary['wall']['run_study_s'] / 3600:.1f} h of wall time" in text


def test_the_training_time_is_the_studys_care_runs(summary):
    care = [t["wall"]["train_s"] for t in summary["training"].values() if t["arm"] == "care" and t.get("done")]
    assert f"about {statistics.median(care) / 60:.0f} min on one CPU core (the median of the study's " \
           f"{len(care)} CARE runs" in prose()
    assert summary["study"]["preset"] == "cpu" and "(the `cpu` preset)" in prose()


def test_the_seed_spread_is_the_summarys(summary):
    text = prose()
    nr, r = (study_stats.contrast(summary["evals"], {"care": 1.0}, "test-random", m) for m in ("nr_cls", "r_cls"))
    assert nr["n_seeds"] == r["n_seeds"] == 5
    assert (f"over 5 seeds, CARE scores {study_tables.fmt(nr)} NR-CLS and {study_tables.fmt(r)} R-CLS on "
            f"test-random") in text


def test_the_recipe_confirmation_is_the_committed_one():
    """The 3-seed scores and the validation time the README quotes come from experiments/results/recipe/."""
    text = prose()
    seeds = json.loads((ROOT / "experiments/results/recipe/confirm.json").read_text())["seed_groups"]["select"]
    nr, r = seeds["test-random"]["nr_cls"]["per_seed"], seeds["test-random"]["r_cls"]["per_seed"]
    assert ("over 3 new seeds it scores NR-CLS " + ", ".join(f"{x:.1f}" for x in nr) + " and R-CLS "
            + ", ".join(f"{x:.1f}" for x in r) + " on test-random") in text
    log = (ROOT / "experiments/results/recipe/select-s0/metrics.jsonl").read_text()
    rows = [json.loads(line) for line in log.split("\n") if line.strip()]
    cl = [row["cl_seconds"] for row in rows if "cl_seconds" in row]
    assert len(cl) == 12 and f"plus about {sum(cl) / 60:.0f} min for the 12 closed-loop validations" in text

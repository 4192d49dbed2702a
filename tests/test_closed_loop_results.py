"""The numbers docs/closed_loop_training.md quotes from the fine-tuning runs are those of the
committed files: each run's validation scores (experiments/results/closed_loop/fine_tuning/*/metrics.jsonl),
the starting checkpoint's validation report, and the before/after evaluation report."""

import json
import re
from pathlib import Path

import pytest
from helpers import report_table1 as table1

from experiments import recipe

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "experiments" / "results" / "closed_loop"
DOC = (ROOT / "docs" / "closed_loop_training.md").read_text()
RUNS = sorted(p for p in (RESULTS / "fine_tuning").iterdir() if (p / "metrics.jsonl").is_file())


def rows(run: Path) -> list[dict]:
    return recipe.read_rows(run)


def val_scores(run: Path) -> dict:
    """{step: closed-loop validation score} of a run's log."""
    return {r["step"]: r["cl_score"] for r in rows(run) if r["split"] == "val" and "cl_score" in r}


def first(cell: str) -> float:
    return float(re.findall(r"-?\d+\.\d+", cell)[0])


def doc_row(name: str) -> str:
    for line in DOC.splitlines():
        if line.startswith(f"| `{name}` |"):
            return line
    raise AssertionError(f"docs/closed_loop_training.md has no row for run {name}")


def test_every_committed_run_has_its_validation_scores_in_the_docs():
    assert len(RUNS) >= 3
    for run in RUNS:
        cfg = json.loads((run / "config.json").read_text())
        cl, tr = cfg["closed_loop"], cfg["train"]
        by_step = val_scores(run)
        cells = " / ".join(f"{by_step[s]:.1f}" if s in by_step else "-" for s in range(200, tr["num_steps"] + 1, 200))
        row = doc_row(run.name)
        assert cells in row, (run.name, cells)
        settings = (f" | {cl['horizon']} | {cl['open_loop_weight']:.1f} | {cl['drivable_weight']:.1f} | "
                    f"{tr['lr']:.0e} | ")
        assert settings in row and f"| {cl['grad_mode']}" in row, (run.name, settings)
        keeps = cl.get("init_alm_lambda", False)  # runs older than the field reset the multiplier
        assert ("0 (reset)" in row) != keeps, run.name


@pytest.mark.parametrize("run", [r for r in RUNS if r.name.endswith("-alm")] or [None])
def test_the_runs_that_keep_the_multiplier_start_from_the_checkpoints(run):
    if run is None:
        pytest.skip("no run with the multiplier kept is committed")
    first_train = next(r for r in rows(run) if r["split"] == "train")
    shipped = [json.loads(line) for line in (ROOT / "checkpoints/care/metrics.jsonl").read_text().splitlines()]
    last = [r for r in shipped if r["split"] == "train"][-1]["alm_lambda"]
    assert abs(first_train["alm_lambda"] - last) < 0.05 * last  # ~10 steps of increments on top
    assert f"({last:.0f})" in doc_row(run.name)


def test_the_starting_checkpoints_validation_score_is_its_report():
    start = first(table1(RESULTS / "val_start_report.md")["care"]["val:10 NR-CLS"])
    assert f"val:10 NR-CLS {start:.2f}" in " ".join(DOC.split())


def test_benchmarks_quote_the_committed_memory_rows():
    rows_ = json.loads((ROOT / "bench/results/closed_loop_memory_h50.json").read_text())["rows"]
    text = (ROOT / "BENCHMARKS.md").read_text()
    for r in rows_:
        cells = (f"| {r['rss_before_step_mib']} | {r['peak_rss_mib']} | {r['xla_temp_mib']} | {r['compile_s']} | "
                 f"{r['step_s']} |")
        assert cells in text, cells
    on, off = (next(r for r in rows_ if r["remat"] == k) for k in ("on", "off"))
    want = f"{on['xla_temp_mib']:.0f} MiB of buffers against {off['xla_temp_mib'] / 1024:.1f} GiB without"
    assert want in " ".join(DOC.split()), want


EVAL_REPORT = RESULTS / "eval_report.md"
START, TUNED = "care", "bptt-h50-ol0.2"


def paired_rows(path: Path) -> dict:
    """{(split, mode): (mean, low, high)} of the report's 'START - TUNED' paired score differences."""
    out = {}
    section = path.read_text().split("## Paired differences", 1)[1]
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) > 4 and cells[1] == f"{START} - {TUNED}":
            out[(cells[0], cells[2])] = tuple(float(x) for x in re.findall(r"-?\d+\.\d+", cells[4]))
    return out


def eval_rows(path: Path = EVAL_REPORT) -> list[str]:
    """The before/after rows of docs/closed_loop_training.md: fine-tuned minus start."""
    t1, pairs = table1(path), paired_rows(path)
    splits = [k.rsplit(" ", 1)[0] for k in t1[START] if k.endswith(" NR-CLS")]

    def diff(split, mode):
        m, lo, hi = pairs[(split, mode)]
        return f"{-m:+.1f} [{-hi:+.1f}, {-lo:+.1f}]"

    out = []
    for sp in splits:
        nr = f"{first(t1[START][sp + ' NR-CLS']):.1f} -> {first(t1[TUNED][sp + ' NR-CLS']):.1f}"
        r = f"{first(t1[START][sp + ' R-CLS']):.1f} -> {first(t1[TUNED][sp + ' R-CLS']):.1f}"
        out.append(f"| {Path(sp).name} | {nr} | {diff(sp, 'NR-CLS')} | {r} | {diff(sp, 'R-CLS')} | "
                   f"{diff(sp, 'OLS')} |")
    return out


def test_the_before_after_table_is_the_eval_report():
    rows_ = eval_rows()
    assert len(rows_) == 4
    for row in rows_:
        assert row in DOC, row


def test_the_shipped_fine_tuned_checkpoint_is_the_evaluated_run():
    manifest = json.loads((ROOT / "checkpoints/care-cl/MANIFEST.json").read_text())
    assert Path(manifest["source"]).name == TUNED and manifest["from"] == "best"
    val = val_scores(RESULTS / "fine_tuning" / TUNED)
    assert manifest["step"] == max(val, key=val.get)
    # the run the validation score picks among every committed fine-tuning run
    bests = {run.name: max(val_scores(run).values()) for run in RUNS}
    assert max(bests, key=bests.get) == TUNED


def test_the_rule_based_reference_quoted_is_the_reports():
    rb = table1(EVAL_REPORT)["rule_based"]
    nr, r = first(rb["test-random NR-CLS"]), first(rb["test-random R-CLS"])
    assert f"rule-based planner on test-random (NR-CLS {nr:.1f}, R-CLS {r:.1f})" in " ".join(DOC.split())


def wall_minutes(run: Path) -> float | None:
    """Minutes from train.py's first to its 'done at step' line (None for a run that did not finish)."""
    lines = (run / "train.log").read_text().splitlines()
    stamp = [re.match(r"I\d{4} (\d\d):(\d\d):(\d\d)", line) for line in lines]
    done = [m for m, line in zip(stamp, lines) if m and "done at step" in line]
    if not done or not stamp[0]:
        return None
    sec = lambda m: int(m[1]) * 3600 + int(m[2]) * 60 + int(m[3])  # noqa: E731
    return (sec(done[-1]) - sec(stamp[0])) / 60


def test_the_wall_times_quoted_are_the_runs_logs():
    walls = {run.name: wall_minutes(run) for run in RUNS}
    finished = [w for w in walls.values() if w is not None]
    assert len(finished) >= 4 and all(30 <= w <= 45 for w in finished), walls
    assert "about 30-45 min each" in " ".join(DOC.split())
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert f"600 steps, about {round(walls[TUNED])} min on one core" in readme


def test_the_readme_quotes_the_before_after_of_test_random():
    row = [c.strip() for c in eval_rows()[0].strip("|").split("|")]
    assert row[0] == "test-random"
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert f"R-CLS {row[3]} (paired {row[4]}) and NR-CLS {row[1]} ({row[2]})" in readme


def test_the_offroad_shares_quoted_are_the_diagnoses():
    doc = " ".join(DOC.split())
    shares = {}
    for k in ("start", "tuned"):
        text = (RESULTS / f"diagnose_{k}" / "diagnose.md").read_text()
        shares[k] = re.search(r"scenarios whose closed-loop ego leaves it at some step: (\d+)%", text)[1]
    assert f"leaves the drivable area at some step falls from {shares['start']}% to {shares['tuned']}%" in doc
    first_hit = {k: re.search(r"collision (\d+)% of all scenarios", (RESULTS / f"diagnose_{k}" / "diagnose.md")
                              .read_text())[1] for k in ("start", "tuned")}
    assert f"at-fault collision rises from {first_hit['start']}% to {first_hit['tuned']}%" in doc


def test_the_ego_attention_stays_uniform_in_every_run():
    values = {round(r["attn_entropy"], 4) for run in RUNS for r in rows(run) if r["split"] == "val"}
    assert values == {1.7917}
    assert "entropy 1.7917 in every fine-tuning run" in " ".join(DOC.split())

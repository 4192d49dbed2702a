"""The numbers docs/closed_loop_training.md quotes from the fine-tuning runs are those of the
committed files: each run's validation scores (experiments/results/closed_loop/runs/*/metrics.jsonl),
the starting checkpoint's validation report, and the before/after evaluation report."""

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "experiments" / "results" / "closed_loop"
DOC = (ROOT / "docs" / "closed_loop_training.md").read_text()
RUNS = sorted(p for p in (RESULTS / "runs").iterdir() if (p / "metrics.jsonl").is_file())


def rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def table1(path: Path) -> dict:
    """{planner: {column: cell}} of Table 1 of an eval.py report.md."""
    section = path.read_text().split("## Table 1", 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    return {cells[0]: dict(zip(head[1:], cells[1:]))
            for cells in ([c.strip() for c in row.strip("|").split("|")] for row in lines[2:])}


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
        val = [r for r in rows(run) if r["split"] == "val" and "cl_score" in r]
        steps = json.loads((run / "config.json").read_text())["train"]["num_steps"]
        by_step = {r["step"]: r["cl_score"] for r in val}
        cells = " / ".join(f"{by_step[s]:.1f}" if s in by_step else "-" for s in range(200, steps + 1, 200))
        row = doc_row(run.name)
        assert cells in row, (run.name, cells)
        cfg = json.loads((run / "config.json").read_text())
        cl, tr = cfg["closed_loop"], cfg["train"]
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

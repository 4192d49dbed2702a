"""The study's light outputs, kept in the repository so that a study longer than one machine's life
accumulates: `experiments/results/study2_runs/` mirrors the layout of the runs folder
(experiments/runs/study2) but holds only what the results need: per training run its metrics.jsonl,
wall.json, config.json and STUDY_DONE; per evaluation its metrics.json, gzipped (2.8 MB -> 0.4 MB
for a main run; the per-step clearance.npz is left out, the tail-risk files carry those series);
the tail-risk simulations; study.json and study_wall.json. No checkpoints: about 1.2 MB per CAR or
CARE job.

experiments/run_study.py restores the archive into its runs folder before it looks at what is done
(a file already in the runs folder wins) and saves each job when the job is complete, so a fresh
clone resumes the study where the last machine stopped, less any half-finished job.
`experiments/make_results.py` restores it too before it collects.

    python experiments/study_archive.py save      # every complete job of experiments/runs/study2
    python experiments/study_archive.py restore   # the archive into experiments/runs/study2
"""

from __future__ import annotations

import argparse
import gzip
import json
import shutil
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from experiments import study as study_lib  # noqa: E402

ARCHIVE_DIR = study_lib.RESULTS_DIR / "study2_runs"
RUN_FILES = ("metrics.jsonl", "wall.json", "config.json", "STUDY_DONE")
EVAL_FILES = ("metrics.json", "wall.json")
GZIPPED = ("metrics.json",)  # kept as NAME.gz in the archive
RESTORED = "RESTORED"  # marks an evaluation folder restored from the archive (it has no clearance.npz)
STUDY_FILES = ("study.json", "study_wall.json")
MANIFEST = "ARCHIVED.jsonl"  # one line per save: the job, the number of files, the commit checked out then


def job_files(job) -> list[Path]:
    """Paths (relative to the runs folder) of the light outputs of one run_study Job."""
    rel = []
    if job.run is not None:
        rel += [Path(job.run.name) / f for f in RUN_FILES]
    rel += [Path("eval") / ev.name / f for ev in job.evals for f in EVAL_FILES]  # wall.json: the reference job's
    rel += [Path("tail_risk") / f"{tr.name}.npz" for tr in job.tails]
    return rel


def _copy(src: Path, dst: Path) -> None:
    """Atomic: a stop mid-copy leaves the old file (or none), never half of one. Gzips into a .gz
    destination and un-gzips from a .gz source."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    if dst.suffix == ".gz":
        with open(src, "rb") as f, gzip.GzipFile(tmp, "wb", mtime=0) as g:
            shutil.copyfileobj(f, g)
    elif src.suffix == ".gz":
        with gzip.open(src, "rb") as f, open(tmp, "wb") as g:
            shutil.copyfileobj(f, g)
    else:
        shutil.copyfile(src, tmp)
    tmp.replace(dst)


def _archived(rel: Path) -> Path:
    return rel.with_name(rel.name + ".gz") if rel.name in GZIPPED else rel


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=study_lib.ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _save(runs: Path, rels, archive: Path) -> list[Path]:
    saved = []
    for rel in rels:
        if (runs / rel).is_file():
            _copy(runs / rel, archive / _archived(rel))
            saved.append(rel)
    return saved


def save_study_files(runs: Path, archive: Path = ARCHIVE_DIR) -> list[Path]:
    """study.json (the recipe) and study_wall.json (the wall time of every invocation)."""
    return _save(runs, [Path(f) for f in STUDY_FILES], archive)


def save(runs: Path, job, archive: Path = ARCHIVE_DIR) -> list[Path]:
    """Copy the job's light outputs (those that exist) and the study files into `archive`."""
    saved = _save(runs, job_files(job), archive) + save_study_files(runs, archive)
    with open(archive / MANIFEST, "a") as f:
        f.write(json.dumps({"job": job.name, "saved_at_commit": _commit(), "files": len(saved)}) + "\n")
    return saved


def restore(runs: Path, archive: Path = ARCHIVE_DIR) -> int:
    """Copy every archived file that the runs folder lacks; the number copied."""
    if not archive.is_dir():
        return 0
    n = 0
    for src in sorted(archive.rglob("*")):
        rel = src.relative_to(archive)
        if rel.suffix == ".gz":
            rel = rel.with_suffix("")
        if not src.is_file() or rel.name == MANIFEST or src.name.endswith(".tmp") or (runs / rel).exists():
            continue
        _copy(src, runs / rel)
        if rel.name == "metrics.json" and rel.parts[0] == "eval":
            (runs / rel.parent / RESTORED).write_text(f"restored from {archive}\n")
        n += 1
    return n


def main(argv=None) -> int:
    from experiments import run_study

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("action", choices=("save", "restore"))
    ap.add_argument("--runs-dir", type=Path, default=study_lib.RUNS_DIR)
    ap.add_argument("--archive", type=Path, default=ARCHIVE_DIR)
    args = ap.parse_args(argv)
    runs = args.runs_dir.resolve()
    if args.action == "restore":
        print(f"restored {restore(runs, args.archive)} files from {args.archive} into {runs}")
        return 0
    study = study_lib.load_study(runs)
    done = [j for j in run_study.select_jobs(study, run_study.parse_args([])) if run_study.job_done(runs, j)]
    for j in done:
        save(runs, j, args.archive)
    print(f"saved {len(done)} complete job(s) into {args.archive}: {[j.name for j in done]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

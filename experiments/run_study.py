"""Run the reproduction study (second edition), resumably: `python -m experiments.run_study`.

Stages (each skipped where its output already exists, so re-running the command after a stop
picks up where it was):
  1. build the shared synthetic dataset (the preset's data section, with every core);
  2. train every run of experiments/study.py (train.py, the preset + --set + the run's overrides;
     train.py itself resumes a half-finished run from its latest checkpoint);
  3. score each with eval.py (best checkpoint; test-random and test-hard at --per-type per type, a
     fresh synthetic split, the real ScenarioNet scenes), plus the risk-aware mode choice, the
     reference planners, and the per-step tail risk of CAR, CARE and two references on test-hard
     (`eval.py --tail-risk`);
  4. python experiments/make_results.py: summary.json, figures and RESULTS.md.

Jobs (train, then the evaluations of one run) go to `--jobs` worker slots, each pinned to its own
CPU core when taskset is available (experiments/jobs.py): half-done jobs first, then the longest.
SIGTERM / Ctrl-C is passed on to the running commands (train.py saves a checkpoint), nothing new
starts, and the same command resumes.
Logs: <runs>/<name>/study.log; seconds spent per command in <runs>/<name>/wall.json (summed over
attempts), the wall time of every invocation in <runs>/study_wall.json. RESULTS.md ("What was
run") gives the time the whole study took.

    python -m experiments.run_study                          # everything
    python -m experiments.run_study --only care-s0           # one run (and its evaluations)
    python -m experiments.run_study --group main             # the main runs only
    python -m experiments.run_study --time-budget 150        # start only what should end within 150 min
    python -m experiments.run_study --set train.num_steps=2000 --runs-dir experiments/runs/study2-short
    python -m experiments.run_study --dry-run                # the commands of what is left, each job's estimate
    python -m experiments.run_study --status                 # how far each unfinished job got, time left

`--dry-run` prints each job's estimate from the finished jobs of its kind (their wall.json), and
`--time-budget` uses it to start only the jobs that should end in time; the estimates are the speed
of the machines that ran those jobs, so leave a margin. Finished jobs are saved into the committed
archive (experiments/study_archive.py), so the study can span several machines; a job that a stop
(SIGTERM) ends half-done is kept too (its latest and best checkpoints, in
experiments/results/study2_runs_partial/), so a job longer than a machine's life goes on on the
next one: stop with SIGTERM and commit that folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

from care_jax.presets import default_config
from experiments import jobs, study_archive
from experiments import study as study_lib
from experiments.study import Job, eval_done, job_done, tail_done, train_done

PY = jobs.PY
GROW = ("seeds", "pair_seeds", "ablation_seeds")  # Study fields a later call may extend in the same runs folder

# ---------------------------------------------------------------------------------------------
# configs and commands
# ---------------------------------------------------------------------------------------------


def run_config(study: study_lib.Study, run: study_lib.Run):
    """The config train.py builds for `run` (preset + the study's and the run's overrides)."""
    return study_lib.run_config(run.variant, study.preset, study.overrides + run.overrides, run.seed)


def check_overrides(overrides, what: str) -> None:
    """section.field=value naming an existing field outside the scene sections."""
    jobs.check_overrides(overrides, f"run_study: {what}", study_lib.SCENE_SECTIONS, default_config())


def train_cmd(study: study_lib.Study, runs: Path, run: study_lib.Run) -> list[str]:
    return jobs.train_cmd(study.config_spec(run.variant), run.workdir(runs), run.seed, study.overrides + run.overrides)


def eval_cmd(study: study_lib.Study, runs: Path, ev: study_lib.Eval, real: list[str]) -> list[str]:
    cmd = [PY, "eval.py", f"--out={ev.out(runs)}", f"--per-type={study.per_type}", f"--batch-size={study.eval_batch}",
           "--no-gif", "--quiet", "--modes=" + ",".join(ev.modes)]
    cmd += [f"--split={s}" for s in list(ev.splits) + (real if ev.real else [])]
    if ev.run is None:  # the worlds and the simulation of the learned planners' run configs
        return cmd + [f"--config={study.config_spec()}", "--planner=" + ",".join(study_lib.REFERENCE_PLANNERS)]
    return cmd + [f"--ckpt={study_lib.run_by_name(study, ev.run).workdir(runs)}", f"--select={ev.select}"]


def tail_cmd(study: study_lib.Study, runs: Path, tr: study_lib.TailRisk) -> list[str]:
    cmd = [PY, "eval.py", f"--tail-risk={tr.out(runs)}", f"--split={tr.split}",
           f"--per-type={study.per_type}", f"--batch-size={study.eval_batch}"]
    if tr.run is None:
        return cmd + [f"--planner={tr.planner}", f"--config={study.config_spec()}"]
    return cmd + [f"--ckpt={study_lib.run_by_name(study, tr.run).workdir(runs)}"]


# ---------------------------------------------------------------------------------------------
# what is done
# ---------------------------------------------------------------------------------------------


def last_step(workdir: Path) -> int:
    """The highest step train.py logged (metrics.jsonl), -1 without a log."""
    f = workdir / "metrics.jsonl"
    steps = (
        [json.loads(line).get("step", -1) for line in f.read_text().splitlines() if line.strip()] if f.exists() else []
    )
    return max(steps, default=-1)


def recent_steps_per_min(workdir: Path, batch_size: int, last: int = 5) -> float | None:
    """Training speed from the last `last` train rows of metrics.jsonl (train.py logs samples/s)."""
    f = workdir / "metrics.jsonl"
    rows = [json.loads(line) for line in f.read_text().splitlines() if line.strip()] if f.exists() else []
    sps = [r["samples_per_s"] for r in rows if r.get("split") == "train" and r.get("samples_per_s")][-last:]
    return 60.0 * sum(sps) / len(sps) / batch_size if sps else None


def status_line(study: study_lib.Study, runs: Path, jb: Job) -> str:
    """How far an unfinished job got: its training step and rate, its evaluations."""
    parts = []
    if jb.run is not None and not (jb.run.workdir(runs) / "metrics.jsonl").exists():
        return f"{jb.name}: not started"
    if jb.run is not None and train_done(runs, jb.run):
        parts.append("trained")
    elif jb.run is not None:
        tc = run_config(study, jb.run).train
        got = max(last_step(jb.run.workdir(runs)), 0)
        rate = recent_steps_per_min(jb.run.workdir(runs), tc.batch_size)
        parts.append(
            f"training step {got}/{tc.num_steps}"
            + (
                f" ({rate:.0f} steps/min lately, about {(tc.num_steps - got) / rate:.0f} min of training left)"
                if rate
                else ""
            )
        )
    parts.append(f"{sum(eval_done(runs, e) for e in jb.evals)}/{len(jb.evals)} evaluations")
    if jb.tails:
        parts.append(f"{sum(tail_done(runs, t) for t in jb.tails)}/{len(jb.tails)} tail-risk simulations")
    return f"{jb.name}: " + ", ".join(parts)


def status_total(study: study_lib.Study, runs: Path, todo: list, medians: dict, slots: int) -> str:
    """What is left in all: the summed estimates (`job_estimate_s`) of the unfinished jobs."""
    est = [job_estimate_s(study, runs, j, medians) for j in todo]
    known = sum(e for e in est if e is not None)
    text = (
        f"left: about {known / 3600:.1f} h of commands (one core each), at least {known / 3600 / max(slots, 1):.1f} h "
        f"on {slots} slot(s), by the wall times of the finished jobs of each kind"
    )
    unknown = [j.name for j, e in zip(todo, est) if e is None]
    return text + (f"; not counted (no finished job of their kind): {', '.join(unknown)}" if unknown else "")


def job_cost(study: study_lib.Study, runs: Path, job: Job) -> float:
    """Relative cost of what is left of a job: a pending training counts jobs.train_cost (as the
    scaling curve's points) and outweighs any evaluation, so that jobs that still train tie with
    each other (and keep the seed-major order); otherwise a fixed share per evaluation (the
    reference job's counts once per planner) and per tail-risk simulation."""
    if job.run is not None and not train_done(runs, job.run):
        cfg = run_config(study, job.run)
        return jobs.train_cost(cfg.train.num_steps, cfg.model.dim)
    per_planner = 1 if job.run is not None else len(study_lib.REFERENCE_PLANNERS)
    left = sum(not eval_done(runs, e) for e in job.evals) * per_planner + 0.3 * sum(
        not tail_done(runs, t) for t in job.tails
    )
    return 1e-3 * left  # below any training (>= 1 step)


def job_started(runs: Path, job: Job) -> bool:
    """Part of the job is done: a training checkpoint or the whole training, an evaluation or a
    tail-risk simulation (what an earlier session, or machine, left half-done)."""
    if job.run is not None:
        trained, periodic, _ = study_archive.progress(job.run.workdir(runs))
        if trained or periodic >= 0:
            return True
    return any(eval_done(runs, e) for e in job.evals) or any(tail_done(runs, t) for t in job.tails)


def schedule(study: study_lib.Study, runs: Path, todo: list, slots: int) -> list:
    """Start order: the jobs an earlier session left half-done first (so their results land and a
    session's end does not stop them again: a stopped evaluation starts over), then longest first
    with several slots (the longest-processing-time rule: the longest job does not start last and
    run alone at the end); stable, so seed-major order among equals."""
    if slots <= 1:
        return list(todo)
    return sorted(todo, key=lambda j: (not job_started(runs, j), -job_cost(study, runs, j)))


def _eval_kind(ev: study_lib.Eval) -> tuple:
    return ("eval", ev.splits, ev.modes, ev.select, ev.real)


def _tail_kind(tr: study_lib.TailRisk) -> tuple:
    return ("tail", tr.split, tr.planner)


def wall_medians(runs: Path, jobs: list) -> dict:
    """Median seconds a command took in the finished jobs of `jobs` (their <run>/wall.json), by kind:
    a training by variant, an evaluation by its splits, modes and mode choice, a tail-risk simulation
    by its split and planner."""
    out: dict = {}
    for jb in jobs:
        if jb.run is None or not job_done(runs, jb):
            continue
        f = jb.run.workdir(runs) / "wall.json"
        wall = json.loads(f.read_text()) if f.exists() else {}
        parts = [(("train", jb.run.variant), "train_s")] + [(_eval_kind(e), f"eval:{e.name}_s") for e in jb.evals]
        for kind, key in parts + [(_tail_kind(t), f"tail:{t.name}_s") for t in jb.tails]:
            if key in wall:
                out.setdefault(kind, []).append(float(wall[key]))
    return {kind: statistics.median(v) for kind, v in out.items()}


def job_estimate_s(study: study_lib.Study, runs: Path, jb: Job, median: dict) -> float | None:
    """Seconds what is left of `jb` should take: the median of the same kind of command in the
    finished jobs (`wall_medians`), a half-done training scaled by the steps it has left, an
    evaluation or simulation of a kind never finished as the slowest kind of its sort that was; None
    where the run's variant never finished training (the reference job is never estimated)."""
    if jb.run is None:
        return None

    def cost(kind: tuple) -> float | None:
        same_sort = [m for k, m in median.items() if k[0] == kind[0]]
        return median.get(kind, max(same_sort, default=None))

    parts = []
    if not train_done(runs, jb.run):
        if ("train", jb.run.variant) not in median:
            return None
        left = 1.0 - max(0, last_step(jb.run.workdir(runs))) / run_config(study, jb.run).train.num_steps
        parts.append(max(0.0, left) * median[("train", jb.run.variant)])
    parts += [cost(_eval_kind(e)) for e in jb.evals if not eval_done(runs, e)]
    parts += [cost(_tail_kind(t)) for t in jb.tails if not tail_done(runs, t)]
    return None if any(c is None for c in parts) else float(sum(parts))


# ---------------------------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------------------------


def train(study, runs: Path, run: study_lib.Run, env: dict, core, dry: bool) -> None:
    """Train `run`; done when train.py logged the config's last step."""
    folder = run.workdir(runs)
    jobs.run_training(train_cmd(study, runs, run), folder, study_lib.TRAINED, run_config(study, run).train.num_steps,
                      lambda: last_step(folder), folder / "study.log", env, core, dry)


@dataclasses.dataclass
class Budget:
    """--time-budget: a job starts only if its estimate (`job_estimate_s`) ends by `deadline`
    (time.time() seconds; None: no limit); the names of those held back land in `held`."""
    deadline: float | None
    medians: dict  # wall_medians
    held: list = dataclasses.field(default_factory=list)

    def refuses(self, study, runs: Path, jb: Job) -> str | None:
        est = job_estimate_s(study, runs, jb, self.medians)
        if self.deadline is None or est is None or time.time() + est <= self.deadline:
            return None
        self.held.append(jb.name)
        return (f"{jb.name}: not started: it needs about {est / 60:.0f} min and "
                f"{max(0.0, self.deadline - time.time()) / 60:.0f} min of --time-budget are left")


def job(study, runs: Path, jb: Job, real: list[str], env: dict, core, dry: bool,
        archive: Path | None = None, budget: Budget | None = None) -> str:
    """One job on `core`. With `archive`: saved there when complete, or kept half-done
    (study_archive.save_partial) when a stop or a failure ends it."""
    t0 = time.time()
    if dry and budget is not None and (est := job_estimate_s(study, runs, jb, budget.medians)) is not None:
        sys.stdout.write(f"# {jb.name}: about {est / 60:.0f} min (the finished jobs of its kind)\n")
    if budget is not None and not dry and (why := budget.refuses(study, runs, jb)):
        return why
    try:
        run_parts(study, runs, jb, real, env, core, dry)
    except BaseException:
        if not dry and archive is not None:
            study_archive.save_partial(runs, jb, study_archive.partial_for(archive), archive)
        raise
    if not dry and archive is not None:
        study_archive.save(runs, jb, archive)
        study_archive.drop_partial(jb, study_archive.partial_for(archive))
    return f"{jb.name}: done in {time.time() - t0:.0f} s"


def run_parts(study, runs: Path, jb: Job, real: list[str], env: dict, core, dry: bool) -> None:
    """The job's training, evaluations and tail-risk simulations that are not done yet."""
    folder = jb.run.workdir(runs) if jb.run is not None else runs / "eval" / study_lib.REFERENCE
    if jb.run is not None and not train_done(runs, jb.run):
        train(study, runs, jb.run, env, core, dry)
    for ev in jb.evals:
        if not eval_done(runs, ev):
            jobs.run_logged(eval_cmd(study, runs, ev, real), folder / "study.log", env, core, dry, folder / "wall.json",
                       f"eval:{ev.name}_s", starts_over=True)
    for tr in jb.tails:
        if not tail_done(runs, tr):
            jobs.run_logged(tail_cmd(study, runs, tr), folder / "study.log", env, core, dry, folder / "wall.json",
                       f"tail:{tr.name}_s", starts_over=True)


def run_jobs(study, runs: Path, todo: list, real: list[str], env: dict, slots: int, dry: bool,
             archive: Path | None = None, budget: Budget | None = None) -> list[str]:
    """Every job of `todo` on `slots` pinned slots (jobs.run_pool), each saved into `archive` when it
    completes, none started that `budget` refuses; the names of the failed ones."""
    return jobs.run_pool([(j.name, lambda core, j=j: job(study, runs, j, real, env, core, dry, archive, budget))
                          for j in todo], slots, dry)


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="jobs at a time (one core each)")
    ap.add_argument("--only", action="append", default=[], help="run name or 'reference' (repeatable)")
    ap.add_argument("--group", choices=("main", "ablation", "all"), default="all")
    ap.add_argument("--preset", default=study_lib.Study.preset, help="config preset of every run (default cpu)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="train.py override for every run, e.g. train.num_steps=2000 (use a new --runs-dir)")
    ap.add_argument("--runs-dir", type=Path, default=study_lib.RUNS_DIR, help="where the runs go")
    ap.add_argument("--per-type", type=int, default=study_lib.Study.per_type, help="built-in split scenarios per type")
    ap.add_argument("--seeds", default=",".join(map(str, study_lib.Study.seeds)), help="seeds of the main runs")
    ap.add_argument("--pair-seeds", default=",".join(map(str, study_lib.Study.pair_seeds)),
                    help=f"more seeds of {', '.join(study_lib.PAIR_VARIANTS)} only (after the main seeds, before "
                         "the ablations; empty: none)")
    ap.add_argument("--ablation-seeds", default=",".join(map(str, study_lib.Study.ablation_seeds)),
                    help="seeds of the ablation runs")
    ap.add_argument("--archive", type=Path, default=None,
                    help="the committed light outputs: restored before, each complete job saved into it "
                         "(experiments/study_archive.py; default: experiments/results/study2_runs for the "
                         "default --runs-dir, none for another)")
    ap.add_argument("--no-archive", action="store_true", help="neither restore nor save the archive")
    ap.add_argument("--no-results", action="store_true", help="skip make_results.py at the end")
    ap.add_argument(
        "--time-budget",
        type=float,
        default=None,
        metavar="MINUTES",
        help="start a job only if it should end within MINUTES of this command's start, by the "
        "wall time of the finished jobs of its kind (a job whose variant never finished training starts); "
        "for a machine lent for a fixed time",
    )
    ap.add_argument("--dry-run", action="store_true", help="print the commands of what is left to do")
    ap.add_argument("--status", action="store_true",
                    help="print how far each unfinished job got (training step, recent rate, time left) and exit")
    return ap.parse_args(argv)


def merge_study(runs: Path, study: study_lib.Study) -> study_lib.Study:
    """A runs folder holds one recipe; only the seed lists may grow (a later call extends them)."""
    return jobs.merge_recorded(runs / "study.json", study, GROW, "run_study", "study")


def build_dataset(study: study_lib.Study) -> None:
    """The shared dataset, once, with every core (parallel training runs would race to build it)."""
    jobs.build_dataset(run_config(study, study_lib.main_runs(study)[0]))


def main(argv=None) -> int:
    started = time.time()  # --time-budget counts from here: the dataset build is part of it
    args = parse_args(argv)
    ints = jobs.int_list
    study = study_lib.Study(preset=args.preset, seeds=ints(args.seeds), pair_seeds=ints(args.pair_seeds),
                            ablation_seeds=ints(args.ablation_seeds),
                            per_type=args.per_type, overrides=tuple(args.set))
    check_overrides(study.overrides, "--set")
    runs = args.runs_dir.resolve()
    known = {r.name for r in study_lib.all_runs(study)} | {study_lib.REFERENCE}
    if set(args.only) - known:
        raise SystemExit(f"run_study: unknown run name(s) {sorted(set(args.only) - known)}; known: {sorted(known)}")
    archive = args.archive or (study_archive.ARCHIVE_DIR if runs == study_lib.RUNS_DIR.resolve() else None)
    archive = None if args.no_archive or archive is None else archive.resolve()
    if archive is not None and (n := study_archive.restore(runs, archive)):  # also for --dry-run: what is left
        print(f"run_study: restored {n} files of finished jobs from {archive}", flush=True)
    if archive is not None and (half := study_archive.restore_partial(runs, study_archive.partial_for(archive))):
        print(f"run_study: restored the half-done job(s) {half} from {study_archive.partial_for(archive)}", flush=True)
    recorded = merge_study(runs, study)
    chosen = study_lib.select_jobs(study, args.group, args.only)
    todo = [j for j in chosen if not job_done(runs, j)]
    real = study_lib.real_split_dirs()
    print(f"run_study: {len(todo)} of {len(chosen)} jobs to do, {args.jobs} at a time, in {runs}", flush=True)
    all_jobs = study_lib.select_jobs(study)
    if args.status:
        print("\n".join(status_line(study, runs, j) for j in todo))
        print(status_total(study, runs, todo, wall_medians(runs, all_jobs), args.jobs))
        return 0
    if not real:
        print("run_study: ../shared/data not found: the real-scene splits are skipped", file=sys.stderr)
    if not args.dry_run:
        runs.mkdir(parents=True, exist_ok=True)
        (runs / "study.json").write_text(json.dumps(dataclasses.asdict(recorded), indent=1))
        if any(j.run is not None and not train_done(runs, j.run) for j in todo):
            build_dataset(study)
    env = jobs.subprocess_env()
    t0 = time.time()
    budget = Budget(None if args.time_budget is None else started + 60 * args.time_budget,
                    wall_medians(runs, all_jobs))
    with jobs.stop_on_signals(not args.dry_run):
        try:
            failed = run_jobs(study, runs, schedule(study, runs, todo, args.jobs), real, env, args.jobs, args.dry_run,
                              archive, budget)
        finally:
            if not args.dry_run:
                jobs.add_wall(runs / "study_wall.json", "run_study_s", time.time() - t0)
                if archive is not None:
                    study_archive.save_study_files(runs, archive)
    if failed and jobs.STOPPING.is_set():
        print(f"run_study: stopped by a signal; {len(failed)} job(s) not finished (their checkpoints are kept): "
              "re-run the same command to resume", file=sys.stderr)
        return 1
    if failed:
        print(f"run_study: {len(failed)} job(s) failed: {failed}; re-run the same command to retry", file=sys.stderr)
        return 1
    if budget.held:
        print(f"run_study: {len(budget.held)} job(s) not started, they would not end within --time-budget "
              f"{args.time_budget:g} min: {budget.held}; re-run to do them", file=sys.stderr)
    if not args.no_results and not args.dry_run:
        return jobs.run_child([PY, str(study_lib.ROOT / "experiments" / "make_results.py"), f"--runs-dir={runs}"],
                              None, env)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Run the whole reproduction study, resumably: `python experiments/run_study.py`.

Stages (each skipped where its output already exists, so re-running the command after a stop
picks up where it was):
  1. build the shared synthetic dataset (the `study` preset's data section);
  2. train every run of experiments/study.py (train.py, the `study` preset + the run's overrides;
     train.py itself resumes a half-finished run from its latest checkpoint);
  3. score each with eval.py (best checkpoint; test-random, test-hard, real ScenarioNet scenes),
     plus the risk-at-inference evaluations and the reference planners;
  4. python experiments/make_results.py: summary.json, figures and RESULTS.md.

Jobs (train then eval of one run) go to `--jobs` worker slots, each pinned to its own CPU core
when taskset is available; XLA's persistent compilation cache is shared so that seeds of one
variant compile once. Logs: experiments/runs/<name>/study.log.

    python experiments/run_study.py                    # everything (about 2 h on 2 CPU cores)
    python experiments/run_study.py --only care-s0     # one run (and its evaluations)
    python experiments/run_study.py --group main       # the 15 main runs only
    python experiments/run_study.py --dry-run          # print the commands
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import os
import queue
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from experiments import study as study_lib  # noqa: E402

PY = sys.executable


def real_split_dirs() -> list[str]:
    root = study_lib.shared_data_root()
    if root is None:
        return []
    return [str(root / s) for s in study_lib.REAL_SPLITS if (root / s).is_dir()]


def train_cmd(run: study_lib.Run, preset: str) -> list[str]:
    cmd = [PY, "train.py", f"--config=configs/{run.variant}.py:{preset}", f"--workdir={run.workdir}",
           "--noprogress", f"--config.seed={run.seed}", f"--config.data.shuffle_seed={run.seed}"]
    return cmd + [f"--config.{o}" for o in run.overrides]


def eval_cmd(ev: study_lib.Eval, real: list[str]) -> list[str]:
    cmd = [PY, "eval.py", f"--out={ev.out}", f"--per-type={study_lib.PER_TYPE}", f"--batch-size={study_lib.EVAL_BATCH}",
           "--no-gif", "--quiet", "--modes=" + ",".join(ev.modes)]
    for s in list(study_lib.SYNTHETIC_SPLITS) + (real if ev.real else []):
        cmd.append(f"--split={s}")
    if ev.run is None:
        cmd.append("--planner=" + ",".join(study_lib.REFERENCE_PLANNERS))
    else:
        cmd += [f"--ckpt={study_lib.run_by_name(ev.run).workdir}", f"--select={ev.select}"]
    return cmd


def train_done(run: study_lib.Run) -> bool:
    return (run.workdir / "STUDY_DONE").exists()


def eval_done(ev: study_lib.Eval) -> bool:
    return (ev.out / "metrics.json").exists() and (ev.out / "clearance.npz").exists()


def run_logged(cmd: list[str], log: Path, env: dict, core: int | None, dry: bool) -> None:
    if core is not None and shutil.which("taskset"):
        cmd = ["taskset", "-c", str(core)] + cmd
    if dry:
        print(" ".join(cmd))
        return
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"\n$ {' '.join(cmd)}\n")
        f.flush()
        rc = subprocess.run(cmd, cwd=study_lib.ROOT, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        raise RuntimeError(f"command failed (exit {rc}); see {log}:\n  {' '.join(cmd)}")


def job(run: study_lib.Run | None, evs: list[study_lib.Eval], preset: str, real: list[str], env: dict, cores: queue.Queue,
        dry: bool) -> str:
    core = cores.get()
    try:
        t0 = time.time()
        if run is not None and not train_done(run):
            run_logged(train_cmd(run, preset), run.workdir / "study.log", env, core, dry)
            if not dry:
                (run.workdir / "STUDY_DONE").write_text(f"{time.time() - t0:.0f} s\n")
        for ev in evs:
            if not eval_done(ev):
                log = (run.workdir if run is not None else study_lib.RUNS_DIR / "eval") / "study.log"
                run_logged(eval_cmd(ev, real), log, env, core, dry)
        name = run.name if run is not None else "reference"
        return f"{name}: done in {time.time() - t0:.0f} s"
    finally:
        cores.put(core)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="runs at a time")
    ap.add_argument("--only", action="append", default=[], help="run name (repeatable)")
    ap.add_argument("--group", choices=("main", "ablation", "all"), default="all")
    ap.add_argument("--preset", default="study",
                    help="config preset of every run: study (reduced CPU budget) or '' (paper sizes, GPU)")
    ap.add_argument("--no-results", action="store_true", help="skip make_results.py at the end")
    ap.add_argument("--dry-run", action="store_true")
    args = ap.parse_args(argv)

    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path("~/.cache/care_jax/jax_cache").expanduser()))
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    env["PYTHONPATH"] = str(study_lib.ROOT) + os.pathsep + env.get("PYTHONPATH", "")

    runs = [r for r in study_lib.all_runs() if (args.group == "all" or r.group == args.group)
            and (not args.only or r.name in args.only)]
    unknown = set(args.only) - {r.name for r in study_lib.all_runs()} - {"reference"}
    if unknown:
        raise SystemExit(f"run_study: unknown run name(s) {sorted(unknown)}")
    evs = study_lib.evals()
    real = real_split_dirs()
    if not real:
        print("run_study: ../shared/data not found: the real-scene splits are skipped", file=sys.stderr)

    # 1. the shared dataset, once, with every core (training runs would otherwise race to build it)
    if not args.dry_run:
        from care_jax.presets import variant_config
        from care_jax.data.build import default_dataset

        cfg = variant_config("care", args.preset or None)
        cfg.data.workers = max(1, os.cpu_count() or 1)
        print(f"dataset: {default_dataset(cfg)}", flush=True)

    jobs = [(r, [e for e in evs if e.run == r.name]) for r in runs]
    if not args.only or "reference" in args.only:
        jobs.append((None, [e for e in evs if e.run is None]))
    todo = [(r, e) for r, e in jobs if (r is not None and not train_done(r)) or any(not eval_done(x) for x in e)]
    print(f"run_study: {len(todo)} of {len(jobs)} jobs to do, {args.jobs} at a time", flush=True)

    cores: queue.Queue = queue.Queue()
    for i in range(max(1, args.jobs)):
        cores.put(i % (os.cpu_count() or 1) if args.jobs <= (os.cpu_count() or 1) else None)
    failed = []
    t0 = time.time()
    with cf.ThreadPoolExecutor(max(1, args.jobs)) as ex:
        futs = {ex.submit(job, r, e, args.preset, real, env, cores, args.dry_run): (r.name if r else "reference")
                for r, e in todo}
        for i, f in enumerate(cf.as_completed(futs), 1):
            try:
                msg = f.result()
            except Exception as e:  # noqa: BLE001 - reported, the other jobs go on
                msg = f"{futs[f]}: FAILED: {e}"
                failed.append(futs[f])
            print(f"[{i}/{len(todo)} {time.time() - t0:6.0f} s] {msg}", flush=True)
    if failed:
        print(f"run_study: {len(failed)} job(s) failed: {failed}; re-run the same command to retry", file=sys.stderr)
        return 1
    if not args.no_results and not args.dry_run:
        return subprocess.run([PY, str(study_lib.ROOT / "experiments" / "make_results.py")], cwd=study_lib.ROOT, env=env).returncode
    return 0


if __name__ == "__main__":
    sys.exit(main())

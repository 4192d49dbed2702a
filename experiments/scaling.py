"""The scaling curve of issue 13, resumably: closed-loop score against training samples seen, for
two model widths: `python experiments/scaling.py`.

Every point of the curve is one train.py run (variant `care`, the `study` preset, model.dim = the
point's width, its own full warm-up + cosine schedule of `steps` steps) and one eval.py run of its
best checkpoint on test-random (`per_type`, 10, of each of the 14 types; OLS, NR-CLS, R-CLS).
The reference planners (log replay, constant velocity, rule-based) are scored once on the same
scenarios. All runs share one synthetic dataset (the curve's `data` overrides; built once, first,
with every core). Outputs under experiments/runs/scaling/ (not committed):

    <point>/                 train.py run directory; scaling.log (every command and its output);
                             wall.json (seconds spent in train.py / eval.py, summed over attempts)
    eval/<point>/            eval.py outputs (metrics.json, report.md, clearance.npz)
    eval/reference/          the reference planners

Re-running the same command skips what is done (an eval with metrics.json + clearance.npz, a run
with SCALING_DONE) and train.py resumes a half-finished run from its latest checkpoint. Then
`python experiments/scaling_results.py` writes docs/scaling.md and docs/img/scaling.png.

    python experiments/scaling.py                       # the whole curve (about 2-2.5 h, see below)
    python experiments/scaling.py --only w32-s500       # one point (and nothing else)
    python experiments/scaling.py --only reference      # the reference planners only
    python experiments/scaling.py --dry-run             # print the commands
    python experiments/scaling.py --set loss.mode_score=l2 --runs-dir experiments/runs/scaling-l2
    python experiments/scaling.py --tiny --runs-dir /tmp/sc   # smoke preset, 2..32 steps: minutes (compiles)

Expected wall time of the whole default curve (2 jobs, one core each, 11 evaluations, the 8,000-scene
dataset build first): about 2-2.5 h on the 2-core machine when it is otherwise idle, the largest run
(width 64, 4,000 steps) about 1 h. Measured train step at batch 32, one pinned core, the machine
shared at load ~9 (so noisy, and about 2x slower than idle): width 32 ~44 samples/s (0.73 s/step),
width 64 ~18 samples/s (1.8 s/step), i.e. width 64 costs ~2.4x width 32 (`python train.py
--config=configs/care.py:study --config.model.dim=W --config.train.num_steps=60
--config.data.source=random`, samples_per_s in metrics.jsonl); the study preset's note gives
0.375 s/step at width 32 on a free core. The real figures of every run are in its wall.json.
"""

from __future__ import annotations

import argparse
import ast
import concurrent.futures as cf
import dataclasses
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from care_jax import inference  # noqa: E402

PY = sys.executable
RUNS_DIR = ROOT / "experiments" / "runs" / "scaling"
REFERENCE = "reference"
REFERENCE_PLANNERS = ("log_replay", "constant_velocity", "rule_based")
SPLIT = "test-random"
MODES = ("ols", "nr_cls", "r_cls")
SCENE_SECTIONS = ("world", "synthetic", "sim")  # --set may not change these (see curve_from_args)


@dataclasses.dataclass(frozen=True)
class Curve:
    """What the curve trains and how it is scored. The dataset size is a parameter of the curve
    (`num_scenes`); every point shares the dataset."""

    variant: str = "care"
    preset: str = "study"
    widths: tuple = (32, 64)
    steps: tuple = (250, 500, 1000, 2000, 4000)  # 16x; batch 32 -> 8k .. 128k samples seen
    batch_size: int = 32
    num_scenes: int = 8000  # synthetic scenes; frames_per_scene 0 = every 1 s frame with a full future
    frames_per_scene: int = 0
    per_type: int = 10  # test-random scenarios per type (x 14 types)
    eval_batch: int = 14
    seed: int = 0
    overrides: tuple = ()  # extra "section.field=value" for every training run (--set)

    @property
    def config_spec(self) -> str:
        return f"configs/{self.variant}.py" + (f":{self.preset}" if self.preset else "")

    def data_overrides(self) -> tuple:
        return (f"data.num_scenes={self.num_scenes}", f"data.frames_per_scene={self.frames_per_scene}")


# A curve for tests and trials: tiny model and dataset, 2..32 steps (still 16x and two widths).
TINY = Curve(preset="smoke", widths=(16, 32), steps=(2, 4, 8, 32), batch_size=4, num_scenes=40, per_type=1,
             eval_batch=14)


@dataclasses.dataclass(frozen=True)
class Point:
    width: int
    steps: int
    curve: Curve

    @property
    def name(self) -> str:
        return f"w{self.width}-s{self.steps}"

    @property
    def samples(self) -> int:
        return self.steps * self.curve.batch_size

    def overrides(self) -> tuple:
        """The train.py overrides of this point: its width, its own schedule, an evaluation (and so a
        checkpoint) every eighth of the run so that a stopped run loses little."""
        s = self.steps
        return (f"model.dim={self.width}", f"train.num_steps={s}", f"train.batch_size={self.curve.batch_size}",
                f"train.warmup_steps={max(1, min(50, s // 10))}", f"train.eval_every={max(1, s // 8)}",
                f"train.log_every={max(1, min(50, s // 8))}") + self.curve.data_overrides() + self.curve.overrides


def points(curve: Curve) -> list[Point]:
    # Budget-major, smallest first: a curve stopped early has every width at the small budgets.
    return [Point(w, s, curve) for s in sorted(curve.steps) for w in curve.widths]


def train_cost(p: Point) -> float:
    """Relative cost of training a point: steps x width^1.25 (width 64 measured ~2.4x width 32 per
    step, see the module docstring)."""
    return p.steps * (p.width / 32) ** 1.25


def schedule(runs: Path, todo: list, jobs: int) -> list:
    """Start order. One slot keeps the order of `todo`; with several slots the longest training
    starts first (longest-processing-time order), so that the largest point does not start last and
    run alone at the end; evaluation-only jobs and the reference planners go last."""
    if jobs <= 1:
        return list(todo)
    cost = lambda p: 0.0 if p is None or train_done(runs, p) else train_cost(p)  # noqa: E731
    return sorted(todo, key=lambda p: -cost(p))  # stable: equal costs keep their order


# ---------------------------------------------------------------------------------------------
# commands and what is done
# ---------------------------------------------------------------------------------------------


def workdir(runs: Path, p: Point) -> Path:
    return runs / p.name


def eval_out(runs: Path, name: str) -> Path:
    return runs / "eval" / name


def train_cmd(runs: Path, p: Point) -> list[str]:
    c = p.curve
    cmd = [PY, "train.py", f"--config={c.config_spec}", f"--workdir={workdir(runs, p)}", "--noprogress",
           f"--config.seed={c.seed}", f"--config.data.shuffle_seed={c.seed}"]
    return cmd + [f"--config.{o}" for o in p.overrides()]


def eval_cmd(runs: Path, curve: Curve, p: Point | None) -> list[str]:
    name = p.name if p is not None else REFERENCE
    cmd = [PY, "eval.py", f"--out={eval_out(runs, name)}", f"--split={SPLIT}", f"--per-type={curve.per_type}",
           f"--batch-size={curve.eval_batch}", "--no-gif", "--quiet", "--modes=" + ",".join(MODES)]
    if p is None:  # same worlds and simulation as the learned planners' run configs
        return cmd + [f"--config={curve.config_spec}", "--planner=" + ",".join(REFERENCE_PLANNERS)]
    return cmd + [f"--ckpt={workdir(runs, p)}"]


def train_done(runs: Path, p: Point) -> bool:
    return (workdir(runs, p) / "SCALING_DONE").exists()


def checkpointed_step(run: Path) -> int:
    """The last step with a complete periodic checkpoint in a run directory (-1 if none)."""
    d = run / inference.PERIODIC
    steps = [int(x.name) for x in d.iterdir() if x.name.isdigit() and (x / inference.COMMIT_FILE).is_file()] \
        if d.is_dir() else []
    return max(steps, default=-1)


def eval_done(runs: Path, name: str) -> bool:
    out = eval_out(runs, name)
    return (out / "metrics.json").exists() and (out / "clearance.npz").exists()


def add_wall(path: Path, key: str, seconds: float) -> None:
    """Sum `seconds` into wall.json[key] (written atomically), with the number of attempts."""
    data = json.loads(path.read_text()) if path.exists() else {}
    data[key] = data.get(key, 0.0) + seconds
    data[f"{key}_attempts"] = data.get(f"{key}_attempts", 0) + 1
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


RUNNING: set = set()  # running train.py / eval.py processes
_LOCK = threading.Lock()
STOPPING = threading.Event()


def run_child(cmd: list[str], log, env: dict) -> int:
    """Run one command with its output into the open file `log`; the exit status."""
    with _LOCK:
        if STOPPING.is_set():
            return 143
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        RUNNING.add(proc)
    try:
        return proc.wait()
    finally:
        with _LOCK:
            RUNNING.discard(proc)


def stop_children(signum, frame) -> None:
    """SIGTERM / SIGINT: pass SIGTERM on (train.py saves a checkpoint and exits 0, eval.py stops), start nothing new;
    the jobs then fail, their wall time is recorded, and the same command resumes them."""
    STOPPING.set()
    with _LOCK:
        for proc in RUNNING:
            proc.send_signal(signal.SIGTERM)


def run_logged(cmd: list[str], log: Path, env: dict, core: int | None, dry: bool, wall: Path | None = None,
               key: str = "") -> None:
    if core is not None and shutil.which("taskset"):
        cmd = ["taskset", "-c", str(core)] + cmd
    if dry:
        sys.stdout.write(" ".join(cmd) + "\n")
        return
    if STOPPING.is_set():
        raise RuntimeError("stopped before it started")
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    try:
        with open(log, "a") as f:
            f.write(f"\n$ {' '.join(cmd)}\n")
            f.flush()
            rc = run_child(cmd, f, env)
    finally:
        if wall is not None:
            add_wall(wall, key, time.time() - t0)
    if rc != 0:
        raise RuntimeError(f"command failed (exit {rc}); see {log}:\n  {' '.join(cmd)}")


def job(runs: Path, curve: Curve, p: Point | None, env: dict, cores: queue.Queue, dry: bool) -> str:
    """Train (unless done) then evaluate (unless done) one point; p None = the reference planners."""
    core = cores.get()
    try:
        t0 = time.time()
        name = p.name if p is not None else REFERENCE
        folder = workdir(runs, p) if p is not None else eval_out(runs, REFERENCE)
        wall = folder / "wall.json"
        if p is not None and not train_done(runs, p):
            run_logged(train_cmd(runs, p), folder / "scaling.log", env, core, dry, wall, "train_s")
            if not dry:
                # train.py exits 0 when a SIGTERM stopped it too: done means the last step is saved.
                step = checkpointed_step(folder)
                if step < p.steps:
                    raise RuntimeError(f"train.py stopped at step {step} of {p.steps}; re-run to resume it")
                (folder / "SCALING_DONE").write_text(f"{time.time() - t0:.0f} s\n")
        if not eval_done(runs, name):
            run_logged(eval_cmd(runs, curve, p), folder / "scaling.log", env, core, dry, wall, "eval_s")
        return f"{name}: done in {time.time() - t0:.0f} s"
    finally:
        cores.put(core)


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------


def subprocess_env() -> dict:
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path("~/.cache/care_jax/jax_cache").expanduser()))
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def apply_overrides(cfg, overrides) -> None:
    """"section.field=value" strings into a ConfigDict, values read as Python literals (else text),
    as train.py's --config.section.field=value reads them."""
    for o in overrides:
        key, _, text = o.partition("=")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        *path, field = key.split(".")
        node = cfg
        for part in path:
            node = node[part]
        node[field] = value


def build_dataset(curve: Curve) -> None:
    """The shared dataset, once, with every core (parallel training runs would race to build it).
    Every override goes into the config: features / synthetic / data fields change the data."""
    from care_jax import config_util
    from care_jax.data.build import default_dataset

    cfg = config_util.load_config(curve.config_spec)
    apply_overrides(cfg, curve.data_overrides() + curve.overrides)
    cfg.data.workers = max(1, os.cpu_count() or 1)
    print(f"dataset: {default_dataset(cfg)}", flush=True)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="runs at a time")
    ap.add_argument("--only", action="append", default=[], help="point name (w32-s500) or 'reference' (repeatable)")
    ap.add_argument("--runs-dir", type=Path, default=RUNS_DIR, help=f"where the runs go (default {RUNS_DIR})")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="extra train.py override for every point, e.g. loss.mode_score=l2 (use a new --runs-dir)")
    ap.add_argument("--widths", help="comma list of model widths (default 32,64)")
    ap.add_argument("--steps", help="comma list of training steps (default 250,500,1000,2000,4000)")
    ap.add_argument("--num-scenes", type=int, help="synthetic training scenes (default 8000)")
    ap.add_argument("--per-type", type=int, help="test-random scenarios per type (default 10)")
    ap.add_argument("--tiny", action="store_true", help="the seconds-long test curve (smoke preset, tiny budgets)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands of what is left to do")
    return ap.parse_args(argv)


def curve_from_args(args) -> Curve:
    c = TINY if args.tiny else Curve()
    ints = lambda s: tuple(int(x) for x in s.split(",") if x.strip())  # noqa: E731
    changes = {"overrides": tuple(args.set)}
    if args.widths:
        changes["widths"] = ints(args.widths)
    if args.steps:
        changes["steps"] = ints(args.steps)
    if args.num_scenes is not None:
        changes["num_scenes"] = args.num_scenes
    if args.per_type is not None:
        changes["per_type"] = args.per_type
    for o in args.set:
        if "=" not in o or "." not in o.partition("=")[0]:
            raise SystemExit(f"scaling: --set {o!r}: expected section.field=value")
        if o.split(".", 1)[0] in SCENE_SECTIONS:
            raise SystemExit(f"scaling: --set {o!r}: the {'/'.join(SCENE_SECTIONS)} sections shape the scored scenes, "
                             "which must stay those of the reference planners' evaluation")
    return dataclasses.replace(c, **changes)


def merge_curve(runs: Path, curve: Curve) -> Curve:
    """The curve to record in runs/curve.json: a folder holds one recipe (every field but the widths
    and steps must match what it already holds); widths and steps accumulate, so that a later call
    with more budgets extends the same curve."""
    path = runs / "curve.json"
    if not path.exists():
        return curve
    old = json.loads(path.read_text())
    new = dataclasses.asdict(curve)
    grow = ("widths", "steps")
    diff = [f"{k}: {old.get(k)!r} there, {v!r} now" for k, v in new.items()
            if k not in grow and (list(v) if isinstance(v, tuple) else v) != old.get(k)]
    if diff:
        raise SystemExit(f"scaling: {runs} holds another curve ({'; '.join(diff)}); use another --runs-dir")
    return dataclasses.replace(curve, **{k: tuple(sorted(set(old[k]) | set(new[k]))) for k in grow})


def run_pool(named: list, jobs: int, dry: bool) -> list[str]:
    """Run every (name, fn) of `named`, fn(cores) -> message, on `jobs` worker slots (each pinned to
    a core where taskset exists; fn takes its core from the queue and puts it back), in the given
    start order; print each result as it ends; the names of the failed ones. Shared by
    experiments/run_study.py."""
    cores: queue.Queue = queue.Queue()
    ncpu = os.cpu_count() or 1
    for i in range(max(1, jobs)):
        cores.put(i % ncpu if jobs <= ncpu else None)
    failed, t0, todo = [], time.time(), list(named)
    with cf.ThreadPoolExecutor(1 if dry else max(1, jobs)) as ex:  # dry run: in order
        futs = {ex.submit(fn, cores): name for name, fn in todo}
        for i, f in enumerate(cf.as_completed(futs), 1):
            try:
                msg = f.result()
            except Exception as e:  # noqa: BLE001 - reported, the other jobs go on
                msg = f"{futs[f]}: FAILED: {e}"
                failed.append(futs[f])
            print(f"[{i}/{len(todo)} {time.time() - t0:6.0f} s] {msg}", flush=True)
    return failed


def run_jobs(runs: Path, curve: Curve, todo: list, env: dict, jobs: int, dry: bool) -> list[str]:
    """Every point of `todo` (None = the reference planners) through `job`; the names of the failed ones."""
    return run_pool([(p.name if p else REFERENCE, lambda cores, p=p: job(runs, curve, p, env, cores, dry)) for p in todo],
                    jobs, dry)


def main(argv=None) -> int:
    args = parse_args(argv)
    curve = curve_from_args(args)
    runs = args.runs_dir.resolve()
    pts = points(curve)
    known = {p.name for p in pts} | {REFERENCE}
    unknown = set(args.only) - known
    if unknown:
        raise SystemExit(f"scaling: unknown point(s) {sorted(unknown)}; known: {sorted(known)}")
    jobs = [p for p in pts if not args.only or p.name in args.only]
    if not args.only or REFERENCE in args.only:
        jobs.append(None)
    todo = [p for p in jobs if (p is not None and not train_done(runs, p)) or not eval_done(runs, p.name if p else REFERENCE)]
    print(f"scaling: {len(todo)} of {len(jobs)} jobs to do, {args.jobs} at a time, in {runs}", flush=True)
    if not args.dry_run and any(p is not None and not train_done(runs, p) for p in todo):
        build_dataset(curve)
    recorded = merge_curve(runs, curve)
    if not args.dry_run:
        runs.mkdir(parents=True, exist_ok=True)
        (runs / "curve.json").write_text(json.dumps(dataclasses.asdict(recorded), indent=1))

    env = subprocess_env()
    old = [signal.signal(s, stop_children) for s in (signal.SIGTERM, signal.SIGINT)] if not args.dry_run else None
    try:
        failed = run_jobs(runs, curve, schedule(runs, todo, args.jobs), env, args.jobs, args.dry_run)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old[0])
            signal.signal(signal.SIGINT, old[1])
    if failed:
        print(f"scaling: {len(failed)} job(s) failed: {failed}; re-run the same command to retry", file=sys.stderr)
        return 1
    if not args.dry_run:
        print(f"scaling: done; python experiments/scaling_results.py --runs-dir {runs}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

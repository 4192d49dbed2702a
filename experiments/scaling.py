"""The scaling curve, resumably: closed-loop score against training samples seen, for two model
widths: `python -m experiments.scaling`.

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
`python -m experiments.scaling_results` writes docs/scaling.md and docs/img/scaling.png (with the
wall time of every point).

    python -m experiments.scaling                       # the whole curve
    python -m experiments.scaling --only w32-s500       # one point (and nothing else)
    python -m experiments.scaling --only reference      # the reference planners only
    python -m experiments.scaling --dry-run             # print the commands
    python -m experiments.scaling --set loss.mode_score=l2 --runs-dir experiments/runs/scaling-l2
    python -m experiments.scaling --tiny --runs-dir /tmp/sc   # smoke preset, 2..32 steps: minutes (compiles)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

from care_jax import config_util, inference
from care_jax.evaluation.runner import MODES
from experiments import jobs
from experiments.study import REFERENCE, REFERENCE_PLANNERS, SCENE_SECTIONS

PY = jobs.PY
ROOT = jobs.ROOT
RUNS_DIR = ROOT / "experiments" / "runs" / "scaling"
SPLIT = "test-random"
TRAINED = "SCALING_DONE"  # marks a point whose training reached its last step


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


def schedule(runs: Path, todo: list, slots: int) -> list:
    """Start order. One slot keeps the order of `todo`; with several slots the longest training
    starts first (longest-processing-time order), so that the largest point does not start last and
    run alone at the end; evaluation-only jobs and the reference planners go last."""
    if slots <= 1:
        return list(todo)

    def cost(p):
        return 0.0 if p is None or train_done(runs, p) else jobs.train_cost(p.steps, p.width)

    return sorted(todo, key=lambda p: -cost(p))  # stable: equal costs keep their order


# ---------------------------------------------------------------------------------------------
# commands and what is done
# ---------------------------------------------------------------------------------------------


def workdir(runs: Path, p: Point) -> Path:
    return runs / p.name


def eval_out(runs: Path, name: str) -> Path:
    return runs / "eval" / name


def train_cmd(runs: Path, p: Point) -> list[str]:
    return jobs.train_cmd(p.curve.config_spec, workdir(runs, p), p.curve.seed, p.overrides())


def eval_cmd(runs: Path, curve: Curve, p: Point | None) -> list[str]:
    name = p.name if p is not None else REFERENCE
    cmd = [PY, "eval.py", f"--out={eval_out(runs, name)}", f"--split={SPLIT}", f"--per-type={curve.per_type}",
           f"--batch-size={curve.eval_batch}", "--no-gif", "--quiet", "--modes=" + ",".join(MODES)]
    if p is None:  # same worlds and simulation as the learned planners' run configs
        return cmd + [f"--config={curve.config_spec}", "--planner=" + ",".join(REFERENCE_PLANNERS)]
    return cmd + [f"--ckpt={workdir(runs, p)}"]


def train_done(runs: Path, p: Point) -> bool:
    return (workdir(runs, p) / TRAINED).exists()


def eval_done(runs: Path, name: str) -> bool:
    out = eval_out(runs, name)
    return (out / "metrics.json").exists() and (out / "clearance.npz").exists()


def job(runs: Path, curve: Curve, p: Point | None, env: dict, core, dry: bool) -> str:
    """Train (unless done) then evaluate (unless done) one point; p None = the reference planners."""
    t0 = time.time()
    name = p.name if p is not None else REFERENCE
    folder = workdir(runs, p) if p is not None else eval_out(runs, REFERENCE)
    log = folder / "scaling.log"
    if p is not None and not train_done(runs, p):
        # done means the last step is saved
        jobs.run_training(train_cmd(runs, p), folder, TRAINED, p.steps,
                          lambda: inference.latest_complete_step(folder / inference.PERIODIC), log, env, core, dry)
    if not eval_done(runs, name):
        jobs.run_logged(eval_cmd(runs, curve, p), log, env, core, dry, folder / "wall.json", "eval_s")
    return f"{name}: done in {time.time() - t0:.0f} s"


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------


def build_dataset(curve: Curve) -> None:
    """The shared dataset. Every override goes into the config: features / synthetic / data fields
    change the data."""
    cfg = config_util.load_config(curve.config_spec)
    jobs.apply_overrides(cfg, curve.data_overrides() + curve.overrides)
    jobs.build_dataset(cfg)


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
    ints = jobs.int_list
    changes = {"overrides": tuple(args.set)}
    if args.widths:
        changes["widths"] = ints(args.widths)
    if args.steps:
        changes["steps"] = ints(args.steps)
    if args.num_scenes is not None:
        changes["num_scenes"] = args.num_scenes
    if args.per_type is not None:
        changes["per_type"] = args.per_type
    jobs.check_overrides(args.set, "scaling: --set", SCENE_SECTIONS)
    return dataclasses.replace(c, **changes)


def merge_curve(runs: Path, curve: Curve) -> Curve:
    """The curve to record in runs/curve.json: a folder holds one recipe; widths and steps
    accumulate, so that a later call with more budgets extends the same curve."""
    return jobs.merge_recorded(runs / "curve.json", curve, ("widths", "steps"), "scaling", "curve")


def run_jobs(runs: Path, curve: Curve, todo: list, env: dict, slots: int, dry: bool) -> list[str]:
    """Every point of `todo` (None = the reference planners) through `job`; the names of the failed ones."""
    return jobs.run_pool([(p.name if p else REFERENCE, lambda core, p=p: job(runs, curve, p, env, core, dry))
                          for p in todo], slots, dry)


def main(argv=None) -> int:
    args = parse_args(argv)
    curve = curve_from_args(args)
    runs = args.runs_dir.resolve()
    pts = points(curve)
    known = {p.name for p in pts} | {REFERENCE}
    unknown = set(args.only) - known
    if unknown:
        raise SystemExit(f"scaling: unknown point(s) {sorted(unknown)}; known: {sorted(known)}")
    chosen = [p for p in pts if not args.only or p.name in args.only]
    if not args.only or REFERENCE in args.only:
        chosen.append(None)
    todo = [
        p
        for p in chosen
        if (p is not None and not train_done(runs, p)) or not eval_done(runs, p.name if p else REFERENCE)
    ]
    print(f"scaling: {len(todo)} of {len(chosen)} jobs to do, {args.jobs} at a time, in {runs}", flush=True)
    if not args.dry_run and any(p is not None and not train_done(runs, p) for p in todo):
        build_dataset(curve)
    recorded = merge_curve(runs, curve)
    if not args.dry_run:
        runs.mkdir(parents=True, exist_ok=True)
        (runs / "curve.json").write_text(json.dumps(dataclasses.asdict(recorded), indent=1))

    env = jobs.subprocess_env()
    with jobs.stop_on_signals(not args.dry_run):
        failed = run_jobs(runs, curve, schedule(runs, todo, args.jobs), env, args.jobs, args.dry_run)
    if failed:
        print(f"scaling: {len(failed)} job(s) failed: {failed}; re-run the same command to retry", file=sys.stderr)
        return 1
    if not args.dry_run:
        print(f"scaling: done; python -m experiments.scaling_results --runs-dir {runs}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

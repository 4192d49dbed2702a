"""The recipe screen: candidate training recipes of CARE, a few seeds each, at a screening budget,
compared on the closed-loop validation split (`val:<n>`, never a test split).

    python experiments/recipe.py run --recipe old --recipe new --seeds 0 1 --jobs 2
    python experiments/recipe.py archive      # light outputs -> experiments/results/recipe/ (commit it)
    python experiments/recipe.py restore      # on a new machine: half-done runs back into --runs-dir
    python experiments/recipe.py table        # experiments/results/recipe/screen.md from the archive
    python experiments/recipe.py correlate    # every kept checkpoint on test-random: which rule tracks it
    python experiments/recipe.py classifier   # does the score head pick the expert's nearest mode?
    python experiments/recipe.py execution --ckpt RUN ...  # eval.py --select rules on val:<n>

`correlate` is analysis, not selection: it scores the kept checkpoints of the screening runs on
test-random to measure how well each selection rule (validation task loss, closed-loop validation
score) ranks them; no rule or recipe is chosen from it.

`run` is resumable: each run is a train.py workdir under --runs-dir, and train.py resumes a
half-finished one from its latest checkpoint (SIGTERM stops it with a checkpoint). `archive` also
keeps an unfinished run's latest periodic checkpoint (and best/) in experiments/results/recipe_partial/
(a few MB), so a run longer than a machine's life goes on after `restore` on the next one. Every run logs
the closed-loop validation score (train.cl_val_per_type) whatever rule picks its best/, so the
rules can be compared on the same runs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

from care_jax import inference
from care_jax.data import build as data_build
from care_jax.data.loader import Loader
from care_jax.metrics import aggregate
from experiments.study import FRESH_FIRST_SEED, real_split_dirs

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "experiments" / "runs" / "recipe"
ARCHIVE = ROOT / "experiments" / "results" / "recipe"
PARTIAL = ROOT / "experiments" / "results" / "recipe_partial"

# The screening budget and the closed-loop validation every run logs (selection uses it only where
# the recipe says best_metric=cl_score).
SCREEN = ["train.num_steps=4000", "train.eval_every=1000", "train.cl_val_per_type=5", "train.keep=4"]
# The confirmation budget: the shipped recipe's 12,000 steps, a larger validation split (140 scenes)
# and every periodic checkpoint kept, so the selection rules can be compared afterwards.
FULL = ["train.num_steps=12000", "train.eval_every=1000", "train.cl_val_per_type=10", "train.keep=12"]
BUDGETS = {"screen": SCREEN, "full": FULL}
RECIPES = {
    # the earlier default with only the selection rule changed: best/ = the highest closed-loop
    # validation score among the periodic checkpoints (the default since these runs)
    "select": ["train.best_metric=cl_score"],
    # the recipe of the screen's time (presets.apply_cpu before selection by score): best/ by the validation loss
    "old": ["train.best_metric=task"],
    # best/ by closed-loop validation, EMA, 10% warm-up, the classifier on full futures only, the
    # risk ramped in after the agent predictions have settled
    "new": ["train.best_metric=cl_score", "train.ema_decay=0.999", "train.warmup_steps=400",
            "loss.cls_min_future_steps=80", "loss.risk_ramp_start=1000", "loss.risk_ramp_steps=1000"],
    # the same without the risk soft target: is it the KL or the risk-chosen label that hurts?
    "new-nokl": ["train.best_metric=cl_score", "train.ema_decay=0.999", "train.warmup_steps=400",
                 "loss.cls_min_future_steps=80", "loss.risk_ramp_start=1000", "loss.risk_ramp_steps=1000",
                 "loss.lambda_kl=0.0"],
    # the level-aware tail (eq. 12, CVaR = VaR + mean excess) instead of eq. 11's mean excess
    "new-cvar": ["train.best_metric=cl_score", "train.ema_decay=0.999", "train.warmup_steps=400",
                 "loss.cls_min_future_steps=80", "loss.risk_ramp_start=1000", "loss.risk_ramp_steps=1000",
                 "risk.tail=cvar"],
}
LIGHT = ("config.json", "metrics.jsonl")


def run_name(recipe: str, seed: int) -> str:
    return f"{recipe}-s{seed}"


def train_command(recipe: str, seed: int, runs_dir: Path, extra: list[str], budget: str = "screen") -> list[str]:
    sets = [*BUDGETS[budget], *RECIPES[recipe], f"seed={seed}", *extra]
    return [sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs" / "care.py"),
            "--workdir", str(runs_dir / run_name(recipe, seed)), "--cpu_devices=1", "--noprogress",
            *[f"--config.{s}" for s in sets]]


def run(args) -> int:
    for r in args.recipe:
        if r not in RECIPES:
            raise SystemExit(f"recipe.py: unknown recipe {r!r}; expected one of {sorted(RECIPES)}")
    todo = [(r, s) for s in args.seeds for r in args.recipe]
    running: list[tuple[str, subprocess.Popen, object]] = []
    failed = 0
    while todo or running:
        while todo and len(running) < args.jobs:
            r, s = todo.pop(0)
            wd = args.runs_dir / run_name(r, s)
            wd.mkdir(parents=True, exist_ok=True)
            log = open(wd / "recipe.log", "a")
            cmd = train_command(r, s, args.runs_dir, args.set, args.budget)
            log.write(f"\n$ {' '.join(cmd)}\n")
            log.flush()
            running.append((run_name(r, s), subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT), log))
            print(f"started {run_name(r, s)}", flush=True)
        time.sleep(5)
        for item in list(running):
            name, proc, log = item
            if proc.poll() is not None:
                running.remove(item)
                log.close()
                failed += proc.returncode != 0
                print(f"{name}: exit {proc.returncode}", flush=True)
    return 1 if failed else 0


def latest_step(directory: Path) -> int | None:
    """The newest complete orbax step folder (inference.latest_complete_step), None where there is none."""
    step = inference.latest_complete_step(directory)
    return step if step >= 0 else None


def finished(wd: Path) -> bool:
    cfg = json.loads((wd / "config.json").read_text())
    step = latest_step(wd / "checkpoints")
    return step is not None and step >= int(cfg["train"]["num_steps"])


def archive(args) -> int:
    """Copy each run's config and metrics into the committed archive; an unfinished run's latest
    periodic checkpoint and best/ too (experiments/results/recipe_partial/<run>/)."""
    for wd in sorted(p for p in args.runs_dir.iterdir() if (p / "config.json").is_file()):
        dst = ARCHIVE / wd.name
        dst.mkdir(parents=True, exist_ok=True)
        for f in LIGHT:
            if (wd / f).is_file():
                shutil.copy2(wd / f, dst / f)
        part = PARTIAL / wd.name
        if part.exists():
            shutil.rmtree(part)
        if not finished(wd) and latest_step(wd / "checkpoints") is not None:
            for sub in ("checkpoints", "best"):
                step = latest_step(wd / sub)
                if step is not None:
                    shutil.copytree(wd / sub / str(step), part / sub / str(step))
            for f in LIGHT:
                shutil.copy2(wd / f, part / f)
            print(f"archived {wd.name} (unfinished: checkpoint kept in {part})")
        else:
            print(f"archived {wd.name}")
    return 0


def restore(args) -> int:
    """Put each archived half-done run back into --runs-dir unless that run is already there."""
    for part in sorted(p for p in PARTIAL.glob("*") if (p / "config.json").is_file()) if PARTIAL.exists() else []:
        wd = args.runs_dir / part.name
        if (wd / "config.json").is_file():
            print(f"{part.name}: already in {wd}, left as it is")
            continue
        shutil.copytree(part, wd)
        print(f"restored {part.name} -> {wd}")
    return 0


def read_rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


def run_summary(rows: list[dict]) -> dict:
    """Per run: the validation rows with a closed-loop score; the step each rule would ship (lowest
    validation task loss, highest closed-loop score), and the last step."""
    val = [r for r in rows if r["split"] == "val" and "cl_score" in r]
    if not val:
        return {"steps": 0}
    by_task = min(val, key=lambda r: r["task"])
    by_cl = max(val, key=lambda r: r["cl_score"])
    last = val[-1]
    out = {"steps": last["step"], "evals": [(r["step"], r["cl_score"], r.get("cl_score_raw")) for r in val],
           "best_task_step": by_task["step"], "best_task_cl": by_task["cl_score"],
           "best_cl_step": by_cl["step"], "best_cl": by_cl["cl_score"], "last_cl": last["cl_score"],
           "last_min_ade": last["min_ade"], "last_cls": last["cls"], "last_mode_best": last["mode_best"]}
    if "cl_score_raw" in last:
        out["best_cl_raw"] = max(r["cl_score_raw"] for r in val)
    return out


def fmt(x, digits=1) -> str:
    return "" if x is None else f"{x:.{digits}f}"


def table(args) -> int:
    lines = ["| run | steps | val split | val NR-CLS by eval (EMA / raw) | best-loss rule: step, score | "
             "best-score rule: step, score | val minADE | val cls | executed = label |", "|---" * 9 + "|"]
    for d in sorted(p for p in ARCHIVE.iterdir() if (p / "metrics.jsonl").is_file()):
        s = run_summary(read_rows(d))
        if not s["steps"]:
            continue
        evals = ", ".join(
            f"{st // 1000}k: {fmt(a)}" + (f" / {fmt(b)}" if b is not None else "") for st, a, b in s["evals"]
        )
        per_type = json.loads((d / "config.json").read_text())["train"]["cl_val_per_type"]
        lines.append(
            f"| {d.name} | {s['steps']} | val:{per_type} | {evals} | {s['best_task_step']}, {fmt(s['best_task_cl'])} | "
            f"{s['best_cl_step']}, {fmt(s['best_cl'])} | {fmt(s['last_min_ade'], 2)} | {fmt(s['last_cls'], 3)} "
            f"| {fmt(s['last_mode_best'], 2)} |"
        )
    text = (
        "Closed-loop validation (`val:<n>`: n scenes of each of the 14 types, NR-CLS x 100) of each recipe run, from "
        "experiments/results/recipe/*/metrics.jsonl (`python experiments/recipe.py table`).\n\n"
        + "\n".join(lines)
        + "\n"
    )
    (ARCHIVE / "screen.md").write_text(text)
    print(text)
    return 0


def correlate(args) -> int:
    """Score every kept periodic checkpoint of the runs on test-random (one eval.py call) and write
    experiments/results/recipe/checkpoint_test_<tag>.json with the rank correlation of each rule."""
    points = []
    for wd in sorted(p for p in args.runs_dir.iterdir() if (p / "config.json").is_file()):
        val = {r["step"]: r for r in read_rows(wd) if r["split"] == "val" and "cl_score" in r}
        for ck in sorted((wd / "checkpoints").glob("[0-9]*"), key=lambda p: int(p.name)):
            if int(ck.name) in val:
                points.append({"run": wd.name, "step": int(ck.name), "path": str(ck),
                               "val_task": val[int(ck.name)]["task"], "val_cl": val[int(ck.name)]["cl_score"]})
    if not points:
        raise SystemExit("recipe.py correlate: no checkpoint with a closed-loop validation row")
    out = args.runs_dir / "_test_eval"
    cmd = [sys.executable, str(ROOT / "eval.py"), "--split", "test-random", "--per-type", str(args.per_type),
           "--modes", "nr_cls,r_cls", "--no-gif", "--quiet", "--out", str(out)]
    for pt in points:
        cmd += ["--ckpt", pt["path"]]
    subprocess.run(cmd, check=True, cwd=ROOT)
    res = json.loads((out / "metrics.json").read_text())["planners"]
    names = list(res)  # eval.py keeps the --ckpt order (names made unique with #k)
    for pt, name in zip(points, names):
        overall = res[name]["test-random"]["overall"]
        pt["test_nr_cls"], pt["test_r_cls"] = 100 * overall["nr_cls"]["score"], 100 * overall["r_cls"]["score"]
        pt.pop("path")
    corr = {}
    for mode in ("test_nr_cls", "test_r_cls"):
        y = [p[mode] for p in points]
        corr[mode] = {"val_task (lower is better, negated)": aggregate.spearman([-p["val_task"] for p in points], y),
                      "val_cl (closed-loop validation)": aggregate.spearman([p["val_cl"] for p in points], y)}
    result = {"how": f"every kept checkpoint of {args.runs_dir.name} scored on test-random, {args.per_type} per type, "
                     "NR-CLS and R-CLS x 100; Spearman over all (run, step) points",
              "points": points, "spearman": corr}
    ARCHIVE.mkdir(parents=True, exist_ok=True)
    (ARCHIVE / f"checkpoint_test_{args.tag}.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(corr, indent=1))
    return 0


def classifier_stats(run_dir: Path, batches: int = 8, batch_size: int = 64) -> dict:
    """How the run's shipped parameters classify on shuffled validation batches: the ADE of the
    executed (top-probability) mode and of the expert's nearest mode, how far apart the modes end
    (mean distance of each mode's end point to the modes' mean), p(top), and how often the top
    mode is the nearest one; for all queries and split by a full (>= 80 valid steps) future."""
    config, model, params = inference.load_planner(run_dir)
    loader = Loader(data_build.default_dataset(config, progress=False), "val", batch_size=batch_size, shuffle=True,
                    seed=1, num_epochs=1, workers=0, as_inputs=True)
    apply = jax.jit(lambda p, b: model.apply({"params": p}, b, train=False))
    cols = {k: [] for k in ("ade_top", "ade_best", "spread", "p_top", "top_is_best", "full")}
    for i, b in enumerate(loader):
        if i >= batches:
            break
        out = apply(params, b)
        traj, tgt = np.asarray(out.trajectory)[..., :2], np.asarray(b.ego_future)[..., :2]
        tv = np.asarray(b.ego_future_valid)
        ade = (np.linalg.norm(traj - tgt[:, None], axis=-1) * tv[:, None]).sum(-1) / np.maximum(tv.sum(-1), 1)[:, None]
        p = np.asarray(jax.nn.softmax(out.logits, -1))
        top, best, rows = p.argmax(-1), ade.argmin(-1), np.arange(len(p))
        cols["ade_top"] += ade[rows, top].tolist()
        cols["ade_best"] += ade[rows, best].tolist()
        cols["spread"] += (
            np.linalg.norm(traj[:, :, -1] - traj[:, :, -1].mean(1, keepdims=True), axis=-1).mean(1).tolist()
        )
        cols["p_top"] += p.max(-1).tolist()
        cols["top_is_best"] += (top == best).astype(float).tolist()
        cols["full"] += (tv.sum(-1) >= 80).tolist()
    loader.close()
    arr = {k: np.asarray(v, np.float64) for k, v in cols.items()}
    out = {}
    for name, m in (("all", np.ones_like(arr["full"], bool)), ("full_future", arr["full"] > 0),
                    ("partial_future", arr["full"] == 0)):
        out[name] = {"n": int(m.sum()), **{k: float(arr[k][m].mean()) for k in cols if k != "full"}}
    return out


def classifier(args) -> int:
    runs = (
        [p for p in sorted(args.runs_dir.iterdir()) if finished(p)]
        if not args.run
        else [args.runs_dir / r for r in args.run]
    )
    result = {"how": "experiments/recipe.py classifier: 8 shuffled validation batches of 64 (seed 1) per run, the "
                     "run's shipped parameters (best/)", "runs": {p.name: classifier_stats(p) for p in runs}}
    ARCHIVE.mkdir(parents=True, exist_ok=True)
    (ARCHIVE / "classifier.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


def execution(args) -> int:
    """Which mode a checkpoint executes (eval.py --select), scored on the closed-loop validation split
    only (a recipe choice): one eval.py call per rule over the same checkpoints, into
    experiments/results/recipe/execution.json."""
    ckpts = [str(c) for c in args.ckpt]
    result = {"how": f"python experiments/recipe.py execution --per-type {args.per_type} "
                     + " ".join(f"--ckpt {c}" for c in ckpts) + f" (val:{args.per_type}, NR-CLS and R-CLS x 100)",
              "scores": {}}
    for rule in args.rule:
        out = args.runs_dir / f"_execution_{rule}"
        cmd = [sys.executable, str(ROOT / "eval.py"), "--split", f"val:{args.per_type}", "--modes", "nr_cls,r_cls",
               "--select", rule, "--no-gif", "--quiet", "--out", str(out)]
        for c in ckpts:
            cmd += ["--ckpt", c]
        subprocess.run(cmd, check=True, cwd=ROOT)
        res = json.loads((out / "metrics.json").read_text())["planners"]
        for c, name in zip(ckpts, res):
            overall = res[name][f"val:{args.per_type}"]["overall"]
            result["scores"].setdefault(c, {})[rule] = {m: 100 * overall[m]["score"] for m in ("nr_cls", "r_cls")}
        print(json.dumps(result["scores"], indent=1), flush=True)
    ARCHIVE.mkdir(parents=True, exist_ok=True)
    (ARCHIVE / "execution.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


def confirm(args) -> int:
    """One eval.py call: the runs' shipped checkpoints (best/) beside the reference planners on
    test-random (every scenario), the study's fresh split and the real ScenarioNet folders present
    here; OLS, NR-CLS and R-CLS. Writes <out>/metrics.json and report.md (commit them)."""
    splits = ["test-random", f"synthetic:{FRESH_FIRST_SEED}:280", *real_split_dirs()][: args.max_splits]
    cmd = [sys.executable, str(ROOT / "eval.py"), "--per-type", "20", "--modes", "ols,nr_cls,r_cls",
           "--planner", args.planners, "--no-gif", "--out", str(args.out)]
    for sp in splits:
        cmd += ["--split", sp]
    for c in args.ckpt:
        cmd += ["--ckpt", str(c)]
    if args.select:
        cmd += ["--select", args.select]
    print("$ " + " ".join(cmd), flush=True)
    return subprocess.run(cmd, cwd=ROOT).returncode


SUMMARY_MODES = ("ols", "nr_cls", "r_cls")


def split_title(split: str) -> str:
    return Path(split).name if "/" in split else split


def confirm_table(planners: dict, seeds: dict) -> str:
    """confirm.md: OLS / NR-CLS / R-CLS (x 100) of every planner on every split, then each seed
    group's mean with its crossed interval and max - min."""
    splits = list(next(iter(planners.values())))
    head = "| planner | " + " | ".join(f"{split_title(sp)} OLS / NR / R" for sp in splits) + " |"
    lines = [head, "|---" * (len(splits) + 1) + "|"]

    def cell(entry: dict) -> str:
        return " / ".join(fmt(entry[m]["score"]) if m in entry else "-" for m in SUMMARY_MODES)

    for name, by_split in planners.items():
        lines.append(f"| {name} | " + " | ".join(cell(by_split.get(sp, {})) for sp in splits) + " |")
    lines += ["", "| seed group | split | mode | per seed | mean [95% crossed interval] | max - min |",
              "|---|---|---|---|---|---|"]
    for group, by_split in seeds.items():
        for sp, by_mode in by_split.items():
            for m, v in by_mode.items():
                ci = f" [{fmt(v['ci95'][0])}, {fmt(v['ci95'][1])}]" if v["ci95"] else ""
                lines.append(f"| {group} | {split_title(sp)} | {m} | " + ", ".join(fmt(x) for x in v["per_seed"])
                             + f" | {fmt(v['mean'])}{ci} | {fmt(v['max_minus_min'])} |")
    return ("Confirmation of the recipe runs beside the reference planners (x 100), from "
            "experiments/results/recipe/confirm.json (`python -m experiments.recipe summarize ...`).\n\n"
            + "\n".join(lines) + "\n")


def summarize(args) -> int:
    """Compact the confirm evaluations (eval.py metrics.json files, one per call) into
    experiments/results/recipe/confirm.json: per planner, split and mode the mean score x 100, its
    interval and the per-scenario scores (for the seed statistics), and per group of runs named
    <recipe>-s<seed> the mean over seeds with a crossed seed x scenario interval and max - min."""
    planners: dict = {}
    for f in args.metrics:
        data = json.loads(Path(f).read_text())
        for name, by_split in data["planners"].items():
            for split, res in by_split.items():
                ids = [r["id"] for r in res["per_scenario"]]
                for mode in SUMMARY_MODES:
                    if mode not in res["overall"]:
                        continue
                    entry = planners.setdefault(name, {}).setdefault(split, {})
                    entry[mode] = {"score": 100 * res["overall"][mode]["score"],
                                   "ci95": [100 * x for x in res["overall_ci95"][mode]["score"]],
                                   "per_scenario": [round(100 * r[mode]["score"], 4) for r in res["per_scenario"]]}
                    entry["ids"] = ids
    groups: dict = {}
    for name in planners:
        if "-s" in name and name.rsplit("-s", 1)[1].isdigit():
            groups.setdefault(name.rsplit("-s", 1)[0], []).append(name)
    seeds = {}
    for group, names in sorted(groups.items()):
        names = sorted(names)
        for split in planners[names[0]]:
            for mode in SUMMARY_MODES:
                if not all(mode in planners[n].get(split, {}) for n in names):
                    continue
                if len({tuple(planners[n][split]["ids"]) for n in names}) != 1:
                    raise SystemExit(f"recipe.py summarize: {group} on {split}: the runs saw different scenarios")
                d = np.asarray([planners[n][split][mode]["per_scenario"] for n in names])
                per_seed = [planners[n][split][mode]["score"] for n in names]
                seeds.setdefault(group, {}).setdefault(split, {})[mode] = {
                    "seeds": names, "per_seed": per_seed, "mean": float(d.mean()),
                    "ci95": aggregate.crossed_bootstrap(d) if len(names) > 1 else None,
                    "max_minus_min": float(max(per_seed) - min(per_seed))}
    out = {"how": "python -m experiments.recipe summarize " + " ".join(str(f) for f in args.metrics),
           "planners": planners, "seed_groups": seeds}
    ARCHIVE.mkdir(parents=True, exist_ok=True)
    (ARCHIVE / "confirm.json").write_text(json.dumps(out, indent=None) + "\n")
    (ARCHIVE / "confirm.md").write_text(confirm_table(planners, seeds))
    for group, by_split in seeds.items():
        for split, by_mode in by_split.items():
            print(group, split, {m: (round(v["mean"], 1), [round(x, 1) for x in v["per_seed"]])
                                 for m, v in by_mode.items()})
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--recipe", action="append", required=True)
    r.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    r.add_argument("--jobs", type=int, default=2)
    r.add_argument("--set", action="append", default=[], help="extra config overrides, e.g. train.num_steps=12000")
    r.add_argument("--budget", choices=sorted(BUDGETS), default="screen",
                   help="screen: 4,000 steps, val:5; full: 12,000 steps, val:10, every checkpoint kept")
    r.add_argument("--runs-dir", type=Path, default=RUNS)
    a = sub.add_parser("archive")
    a.add_argument("--runs-dir", type=Path, default=RUNS)
    rs = sub.add_parser("restore")
    rs.add_argument("--runs-dir", type=Path, default=RUNS)
    sub.add_parser("table")
    c = sub.add_parser("correlate")
    c.add_argument("--runs-dir", type=Path, default=RUNS)
    c.add_argument("--per-type", type=int, default=5)
    c.add_argument("--tag", default="all", help="names the result file checkpoint_test_<tag>.json")
    cf = sub.add_parser("classifier")
    cf.add_argument("--runs-dir", type=Path, default=RUNS)
    cf.add_argument("--run", action="append", default=[], help="run names (default: every finished run)")
    ex = sub.add_parser("execution")
    ex.add_argument("--ckpt", action="append", required=True, help="run directories (repeatable)")
    ex.add_argument("--rule", action="append", default=None, help="eval.py --select rules (default: all)")
    ex.add_argument("--per-type", type=int, default=5)
    ex.add_argument("--runs-dir", type=Path, default=RUNS)
    co = sub.add_parser("confirm")
    co.add_argument("--ckpt", action="append", required=True, help="run directories (repeatable)")
    co.add_argument("--planners", default="log_replay,rule_based,pdm_closed")
    co.add_argument("--select", default=None, help="eval.py --select (default: eval.py's)")
    co.add_argument("--max-splits", type=int, default=None, help="only the first N splits")
    co.add_argument("--out", type=Path, default=ARCHIVE / "confirm")
    su = sub.add_parser("summarize")
    su.add_argument("metrics", nargs="+", type=Path, help="metrics.json files of confirm calls")
    args = ap.parse_args(argv)
    if args.cmd == "execution" and not args.rule:
        args.rule = ["logit", "consensus", "mean", "risk"]
    return {"run": run, "archive": archive, "table": table, "correlate": correlate,
            "restore": restore, "classifier": classifier, "execution": execution,
            "confirm": confirm, "summarize": summarize}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())

"""Score planners open-loop and closed-loop: `python eval.py --ckpt RUN_DIR [--ckpt ...]`.

  --ckpt PATH        a run directory or checkpoint (config read from the run); repeatable
  --planner NAMES    reference planners: log_replay, constant_velocity, rule_based (comma list)
  --split NAME       test-random | test-hard | a ScenarioNet folder | nuplan:<name> (repeatable);
                     default: test-random, first 4 scenarios per type
  --modes LIST       ols,nr_cls,r_cls (default all)
  --out DIR          metrics.json, report.md, plots/*.png, gifs/*.gif
See docs/eval.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", action="append", default=[], help="run directory or checkpoint (repeatable)")
    ap.add_argument("--planner", action="append", default=[], help="reference planner(s), comma separated")
    ap.add_argument("--split", action="append", default=[], help="split (repeatable)")
    ap.add_argument("--nuplan-root", default=None)
    ap.add_argument("--modes", default="ols,nr_cls,r_cls")
    ap.add_argument("--out", default="eval_out")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--per-type", type=int, default=None, help="first N scenarios per type (built-in splits)")
    ap.add_argument("--max-scenarios", type=int, default=None)
    ap.add_argument("--num-steps", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-gif", action="store_true")
    ap.add_argument("--gif-every", type=int, default=3, help="simulation steps per GIF frame")
    ap.add_argument("--select", default="logit", choices=("logit", "risk"),
                    help="mode a checkpoint executes: logit (highest probability) or risk (eq. 13-15 at "
                         "inference: -log p + lambda_cvar * tail risk against its own agent predictions)")
    ap.add_argument("--quiet", action="store_true")
    return ap.parse_args(argv)


def load_learned(path: str, select: str = "logit"):
    from care_jax.sim.planners import LearnedPlanner

    p = Path(path)
    if not p.exists():
        raise SystemExit(f"eval.py: checkpoint {path!r} not found (expected a run directory or a checkpoint directory)")
    try:
        return LearnedPlanner.from_checkpoint(p, name=p.name or str(p), select=select)
    except Exception as e:  # noqa: BLE001 - re-raised with context
        raise SystemExit(f"eval.py: cannot load checkpoint {path!r} as a planner "
                         f"(missing or incompatible run config / parameters): {type(e).__name__}: {e}") from e


def main(argv=None) -> int:
    args = parse_args(argv)
    from care_jax.evaluation import plots, report, runner, splits
    from care_jax.sim.planners import make_planner
    from care_jax.sim.rollout import SimConfig, default_build_fn

    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    bad = [m for m in modes if m not in runner.MODES]
    if bad:
        raise SystemExit(f"eval.py: unknown mode(s) {bad}; expected a subset of {list(runner.MODES)}")
    planners = [load_learned(c, args.select) for c in args.ckpt]
    for names in args.planner:
        for n in names.split(","):
            if n.strip():
                try:
                    planners.append(make_planner(n.strip()))
                except ValueError as e:
                    raise SystemExit(f"eval.py: {e}") from e
    if not planners:
        raise SystemExit("eval.py: nothing to evaluate: give --ckpt and/or --planner")
    seen = set()
    for p in planners:  # unique row names (two runs may both end in .../best)
        base, k = p.name, 1
        while p.name in seen:
            k += 1
            p.name = f"{base}#{k}"
        seen.add(p.name)
    config = next((getattr(p, "config", None) for p in planners if getattr(p, "config", None) is not None), None)
    if config is None:
        from configs.common import get_config

        config = get_config()
    per_type = args.per_type
    split_names = args.split or ["test-random"]
    if not args.split and per_type is None:
        per_type = 4
    sim_cfg = SimConfig.from_config(config.get("sim") if hasattr(config, "get") and config.get("sim") else None,
                                    num_steps=args.num_steps)
    out = Path(args.out)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    metric_fns = runner.default_metric_fns()

    results = {p.name: {} for p in planners}
    builds = {}
    t_start = time.time()
    for split in split_names:
        worlds = list(splits.iter_split(split, config, args.nuplan_root, args.max_scenarios, per_type))
        if not worlds:
            raise SystemExit(f"eval.py: split {split!r} has no scenarios")
        for p in planners:
            pcfg = getattr(p, "config", config)
            build = builds.setdefault(p.name, default_build_fn(pcfg.features if hasattr(pcfg, "features") else None))
            results[p.name][split] = runner.evaluate_planner(
                p, worlds, modes, metric_fns, sim_cfg, build, args.batch_size, args.seed,
                progress=not args.quiet, total=len(worlds))
    elapsed = time.time() - t_start

    plot_files = {}
    cl_mode = next((m for m in ("nr_cls", "r_cls", "ols") if m in modes))
    for split in split_names:
        tag = "".join(c if c.isalnum() or c in "-_" else "_" for c in split)[-40:]
        for m in modes:
            f = out / "plots" / f"tail_risk_{tag}_{m}.png"
            plots.plot_tail_risk({p: results[p][split]["clearance"][m] for p in results}, f, title=f"{split} {m}")
            plot_files[f"VaR/CVaR per step, {split}, {m}"] = str(f.relative_to(out))
            f = out / "plots" / f"ecdf_{tag}_{m}.png"
            plots.plot_ecdf({p: [r[m]["score"] for r in results[p][split]["per_scenario"]] for p in results}, f,
                            title=f"{split} {m}")
            plot_files[f"ECDF of scenario scores, {split}, {m}"] = str(f.relative_to(out))
        f = out / "plots" / f"by_type_{tag}_{cl_mode}.png"
        plots.plot_by_type({p: results[p][split]["per_type"] for p in results}, f, cl_mode, title=split)
        plot_files[f"Score by scenario type, {split}, {cl_mode}"] = str(f.relative_to(out))
        if not args.no_gif:
            (out / "gifs").mkdir(exist_ok=True)
            p0 = planners[0]
            r0 = results[p0.name][split]
            sc = [r[cl_mode]["score"] for r in r0["per_scenario"]]
            for label, idx in (("worst", min(range(len(sc)), key=sc.__getitem__)),
                               ("best", max(range(len(sc)), key=sc.__getitem__))):
                w = r0["worlds"][idx]
                log = runner.simulate_one(p0, w, cl_mode, sim_cfg,
                                          builds[p0.name], batch_size=args.batch_size, seed=args.seed)
                f = out / "gifs" / f"{tag}_{cl_mode}_{label}.gif"
                plots.animate(w, log, f, every=args.gif_every, title=f"{p0.name} {label} {r0['per_scenario'][idx]['id']} "
                                               f"({sc[idx]:.2f})")
                plot_files[f"{label} scenario ({p0.name}, {split}, {cl_mode})"] = str(f.relative_to(out))

    extra = {"args": vars(args), "modes": list(modes), "elapsed_s": elapsed}
    report.write_metrics_json(results, out / "metrics.json", extra)
    report.write_clearance(results, out / "clearance.npz")
    header = (f"Planners: {', '.join(results)}. Splits: {', '.join(split_names)}. Modes: {', '.join(modes)}. "
              f"{args.num_steps} steps at 10 Hz. Simulation + scoring took {elapsed:.1f} s.")
    report.write_report(results, out / "report.md", header, plot_files)
    if not args.quiet:
        print(report.table1(results))
        print(f"wrote {out / 'metrics.json'} and {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

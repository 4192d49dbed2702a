"""Score planners open-loop and closed-loop (`care-eval`, or `python eval.py` in the repository):
`care-eval --ckpt RUN_DIR [--ckpt ...]`.

  --ckpt PATH        a run directory or checkpoint (config read from the run); repeatable
  --planner NAMES    reference planners: log_replay, constant_velocity, rule_based, pdm_closed (comma list)
  --split NAME       test-random | test-hard | synthetic:<first_seed>:<count> | a ScenarioNet folder |
                     nuplan:<name> (repeatable);
                     default: test-random, first 4 scenarios per type
  --modes LIST       ols,nr_cls,r_cls (default all)
  --config SPEC      the config of the splits and the simulation (default: the first --ckpt's run
                     config, else the default config `care`): path.py[:preset] or variant[:preset]
  --num-steps N      simulation steps; default: the config's sim.num_steps (150 = 15 s). Given,
                     it overrides sim.num_steps, and the report says so
  --out DIR          metrics.json, report.md, plots/*.png, gifs/*.gif
  --tail-risk FILE   instead of scoring: the per-step VaR/CVaR of the executed plans of one planner on
                     one split (default test-hard), R-CLS rollouts, into FILE.npz
                     (care_jax.evaluation.tail_series)
Compiled programs are cached in ~/.cache/care_jax/jax (--no-compile-cache or
CARE_JAX_COMPILE_CACHE=0 turns it off). See docs/eval.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np

from care_jax import compile_cache, presets, xla_setup
from care_jax.config_util import ConfigError, load_config
from care_jax.evaluation import plots, report, runner, splits, tail_series
from care_jax.metrics import closed_loop
from care_jax.sim import rollout
from care_jax.sim.planners import SELECTIONS, LearnedPlanner, make_planner


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="care-eval", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", action="append", default=[], help="run directory or checkpoint (repeatable)")
    ap.add_argument("--planner", action="append", default=[], help="reference planner(s), comma separated")
    ap.add_argument(
        "--split",
        action="append",
        default=[],
        help="test-random | test-hard | synthetic:<first_seed>:<count> (fresh scenes, seeds >= 3,000,000) | "
        "a ScenarioNet folder | nuplan:<name> (repeatable)",
    )
    ap.add_argument("--nuplan-root", default=None)
    ap.add_argument("--modes", default="ols,nr_cls,r_cls")
    ap.add_argument("--config", default=None, help="config of the splits and the simulation (default: the first "
                                                    "--ckpt's, else 'care')")
    ap.add_argument("--out", default="eval_out")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--cpu-devices", type=int, default=0,
                    help="on CPU, split each batch of scenarios over this many virtual devices (0 = one per core "
                         "this process may use that divides --batch-size; 1 = off; care_jax/xla_setup.py)")
    ap.add_argument("--per-type", type=int, default=None, help="first N scenarios per type (built-in splits)")
    ap.add_argument("--max-scenarios", type=int, default=None)
    ap.add_argument("--num-steps", type=int, default=None,
                    help="simulation steps (default: the config's sim.num_steps; given, it overrides it)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-gif", action="store_true")
    ap.add_argument("--gif-every", type=int, default=3, help="simulation steps per GIF frame")
    ap.add_argument("--select", default="logit", choices=SELECTIONS,
                    help="mode a checkpoint executes: logit (highest probability), risk (eq. 13-15 at "
                         "inference: -log p + lambda_cvar * tail risk against its own agent predictions), "
                         "consensus (argmin_k sum_j p_j ADE(k, j)) or mean (the probability-weighted mean plan)")
    ap.add_argument("--tail-risk", type=Path, default=None, metavar="FILE",
                    help="write the per-step plan VaR/CVaR of one planner on one split (default test-hard) to "
                         "FILE.npz instead of scoring")
    ap.add_argument("--no-compile-cache", action="store_true", help="do not use the persistent compilation cache")
    ap.add_argument("--quiet", action="store_true")
    return ap.parse_args(argv)


def load_learned(path: str, select: str = "logit"):
    p = Path(path)
    if not p.exists():
        raise SystemExit(f"eval.py: checkpoint {path!r} not found (expected a run directory or a checkpoint directory)")
    try:
        return LearnedPlanner.from_checkpoint(p, name=p.name or str(p), select=select)
    except Exception as e:  # noqa: BLE001 - re-raised with context
        raise SystemExit(f"eval.py: cannot load checkpoint {path!r} as a planner "
                         f"(missing or incompatible run config / parameters): {type(e).__name__}: {e}") from e


def load_planners(args) -> list:
    """The checkpoints then the reference planners, with unique row names."""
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
    return planners


def eval_config(args, planners):
    """--config, else the first checkpoint's run config, else the default config."""
    if args.config:
        try:
            return load_config(args.config)
        except (ConfigError, ValueError, OSError) as e:
            raise SystemExit(f"eval.py: {e}") from None
    config = next((p.config for p in planners if getattr(p, "config", None) is not None), None)
    return presets.get_config() if config is None else config


def sim_config(args, config) -> rollout.SimConfig:
    """The rule for the number of steps: --num-steps when given, else the config's sim.num_steps."""
    cfg = rollout.SimConfig.from_config(config.get("sim") if config.get("sim") else None)
    if args.num_steps is not None:
        cfg = dataclasses.replace(cfg, num_steps=args.num_steps)
    return cfg


def simulate_all(args, planners, config, split_names, modes, sim_cfg, per_type):
    """{planner: {split: result}} and the feature builder of each planner."""
    metric_fns = runner.default_metric_fns()
    results = {p.name: {} for p in planners}
    builds = {}
    for split in split_names:
        worlds = list(splits.iter_split(split, config, args.nuplan_root, args.max_scenarios, per_type))
        if not worlds:
            raise SystemExit(f"eval.py: split {split!r} has no scenarios")
        for p in planners:
            pcfg = getattr(p, "config", config)
            build = builds.setdefault(
                p.name, rollout.default_build_fn(pcfg.features if hasattr(pcfg, "features") else None)
            )
            results[p.name][split] = runner.evaluate_planner(
                p, worlds, modes, metric_fns, sim_cfg, build, args.batch_size, args.seed,
                progress=not args.quiet, total=len(worlds))
    return results, builds


def _tag(split: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in split)[-40:]


def closed_loop_mode(modes) -> str:
    return next((m for m in ("nr_cls", "r_cls", "ols") if m in modes))


def write_plots(results, split: str, modes, out: Path) -> dict:
    """Tail-risk and ECDF plots per mode, and the score by scenario type, of one split."""
    plot_files, tag, cl_mode = {}, _tag(split), closed_loop_mode(modes)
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
    return plot_files


_score_details = jax.jit(closed_loop.score_details, static_argnames=("reactive", "cfg"))


def write_gifs(args, planner, results, build, split: str, modes, sim_cfg, out: Path) -> dict:
    """The worst and the best scenario of `planner` on one split, closed loop."""
    plot_files, cl_mode = {}, closed_loop_mode(modes)
    (out / "gifs").mkdir(exist_ok=True)
    r0 = results[planner.name][split]
    sc = [r[cl_mode]["score"] for r in r0["per_scenario"]]
    for label, idx in (("worst", min(range(len(sc)), key=sc.__getitem__)),
                       ("best", max(range(len(sc)), key=sc.__getitem__))):
        w = r0["worlds"][idx]
        log = runner.simulate_one(planner, w, cl_mode, sim_cfg, build, batch_size=args.batch_size, seed=args.seed)
        details = jax.device_get(_score_details(w, log, reactive=cl_mode == "r_cls"))  # events + running sub-scores
        f = out / "gifs" / f"{_tag(split)}_{cl_mode}_{label}.gif"
        plots.animate(w, log, f, every=args.gif_every, title=f"{planner.name} {label} {r0['per_scenario'][idx]['id']} "
                                                             f"({sc[idx]:.2f})", details=details)
        plot_files[f"{label} scenario ({planner.name}, {split}, {cl_mode})"] = str(f.relative_to(out))
    return plot_files


def write_tail_risk(args) -> int:
    """--tail-risk FILE: the per-step plan tail risk of one planner on one split (tail_series)."""
    planners = load_planners(args)
    split_names = args.split or ["test-hard"]
    if len(planners) != 1 or len(split_names) != 1:
        raise SystemExit("eval.py: --tail-risk takes one planner (one --ckpt or one --planner) and one --split")
    planner = planners[0]
    config = eval_config(args, planners)
    worlds = [jax.tree_util.tree_map(np.asarray, w) for w in splits.iter_split(
        split_names[0], config, args.nuplan_root, args.max_scenarios, args.per_type)]
    if not worlds:
        raise SystemExit(f"eval.py: split {split_names[0]!r} has no scenarios")
    own = getattr(planner, "config", None)
    build = rollout.default_build_fn((own if own is not None else config).features)
    s = tail_series.series(planner, worlds, sim_config(args, config), build, args.batch_size)
    tail_series.write(args.tail_risk, worlds, s)
    print(f"wrote {args.tail_risk}: {len(worlds)} scenarios x {s['var'].shape[1]} steps")
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    xla_setup.configure()  # before the first computation: XLA reads its flags once
    if args.tail_risk is not None:  # one batched rollout: no virtual CPU devices
        compile_cache.enable(not args.no_compile_cache)
        return write_tail_risk(args)
    try:
        xla_setup.set_cpu_devices(xla_setup.cpu_devices_for(args.batch_size, args.cpu_devices))
    except ValueError as e:
        raise SystemExit(f"eval.py: {e}") from None
    compile_cache.enable(not args.no_compile_cache)
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    bad = [m for m in modes if m not in runner.MODES]
    if bad:
        raise SystemExit(f"eval.py: unknown mode(s) {bad}; expected a subset of {list(runner.MODES)}")
    planners = load_planners(args)
    config = eval_config(args, planners)
    per_type = args.per_type
    split_names = args.split or ["test-random"]
    if not args.split and per_type is None:
        per_type = 4
    sim_cfg = sim_config(args, config)
    out = Path(args.out)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    results, builds = simulate_all(args, planners, config, split_names, modes, sim_cfg, per_type)
    elapsed = time.time() - t_start
    plot_files = {}
    for split in split_names:
        plot_files.update(write_plots(results, split, modes, out))
        if not args.no_gif:
            p0 = planners[0]
            plot_files.update(write_gifs(args, p0, results, builds[p0.name], split, modes, sim_cfg, out))
    extra = {"args": vars(args), "modes": list(modes), "elapsed_s": elapsed, "num_steps": sim_cfg.num_steps}
    report.write_metrics_json(results, out / "metrics.json", extra, seed=args.seed)
    report.write_clearance(results, out / "clearance.npz")
    steps_from = "--num-steps" if args.num_steps is not None else "the config's sim.num_steps"
    header = (f"Planners: {', '.join(results)}. Splits: {', '.join(split_names)}. Modes: {', '.join(modes)}. "
              f"{sim_cfg.num_steps} steps at 10 Hz ({steps_from}). Simulation + scoring took {elapsed:.1f} s.")
    report.write_report(results, out / "report.md", header, plot_files, seed=args.seed)
    if not args.quiet:
        print(report.table1(results))
        print(f"wrote {out / 'metrics.json'} and {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Per-step tail risk of the executed plans (the paper's fig. 3-4) on every scenario of a split:
`python experiments/tail_risk_eval.py --ckpt RUN_DIR --out FILE.npz [--split test-hard]`.

Each scenario is simulated closed loop with reactive (IDM) agents, as R-CLS scores it; at every
step the executed plan's frame risks over its horizon, against what the agents then did, give a
VaR and a CVaR (care_jax.metrics.tail_risk.plan_risk). The yardstick is the same for every
planner: the paper's point-form risk at care_jax.risk.RiskConfig's defaults (alpha 0.9), not the
planner's own training risk settings.

Writes FILE.npz: ids [N] (scenario ids), types [N], var / cvar [N, S] float32, valid [N, S] bool.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from care_jax import compile_cache, datatypes, xla_setup  # noqa: E402
from care_jax.config_util import load_config  # noqa: E402
from care_jax.evaluation import splits  # noqa: E402
from care_jax.metrics.tail_risk import tail_risk_report  # noqa: E402
from care_jax.sim import rollout  # noqa: E402
from care_jax.sim.planners import LearnedPlanner, make_planner  # noqa: E402


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", help="run directory or checkpoint")
    ap.add_argument("--planner", help="a reference planner instead of --ckpt (log_replay, rule_based, ...)")
    ap.add_argument("--config", help="config of the split and the simulation (default: the checkpoint's)")
    ap.add_argument("--split", default="test-hard")
    ap.add_argument("--per-type", type=int, default=None)
    ap.add_argument("--max-scenarios", type=int, default=None)
    ap.add_argument("--num-steps", type=int, default=None, help="simulation steps (default: the config's)")
    ap.add_argument("--batch-size", type=int, default=14)
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args(argv)
    if (args.ckpt is None) == (args.planner is None):
        ap.error("give exactly one of --ckpt and --planner")
    return args


def series(planner, worlds: list, sim_cfg: rollout.SimConfig, build, batch_size: int) -> dict:
    """{"var", "cvar": [N, S] float32, "valid": [N, S] bool} of the plans' tail risk, R-CLS rollouts."""
    cfg = dataclasses.replace(sim_cfg, reactive=True, open_loop=False)
    roll = rollout.make_rollout(planner, cfg, build)
    report = jax.jit(jax.vmap(tail_risk_report))
    out = {"var": [], "cvar": [], "valid": []}
    key = jax.random.PRNGKey(0)
    for i in range(0, len(worlds), batch_size):
        batch = worlds[i:i + batch_size]
        padded = batch + [batch[-1]] * (batch_size - len(batch))
        key, sub = jax.random.split(key)
        log = roll(datatypes.stack_worlds(padded), jax.random.split(sub, batch_size), planner.params)
        rep = jax.device_get(report(log))
        for k in out:
            out[k].append(np.asarray(rep[f"plan_{k}"])[:len(batch)])
    return {"var": np.concatenate(out["var"]).astype(np.float32), "cvar": np.concatenate(out["cvar"]).astype(np.float32),
            "valid": np.concatenate(out["valid"]).astype(bool)}


def main(argv=None) -> int:
    args = parse_args(argv)
    xla_setup.configure()
    compile_cache.enable(True)
    if args.ckpt:
        planner = LearnedPlanner.from_checkpoint(Path(args.ckpt), name=Path(args.ckpt).name)
        config = load_config(args.config) if args.config else planner.config
    else:
        planner = make_planner(args.planner)
        config = load_config(args.config) if args.config else None
    sim_cfg = rollout.SimConfig.from_config(config.get("sim") if config is not None else None)
    if args.num_steps is not None:
        sim_cfg = dataclasses.replace(sim_cfg, num_steps=args.num_steps)
    worlds = [jax.tree_util.tree_map(np.asarray, w)
              for w in splits.iter_split(args.split, config, None, args.max_scenarios, args.per_type)]
    feats = getattr(planner, "config", None)
    build = rollout.default_build_fn(feats.features if feats is not None else (config.features if config else None))
    s = series(planner, worlds, sim_cfg, build, args.batch_size)
    ids = np.array([datatypes.decode_id(w.scenario_id) for w in worlds])
    types = np.array([datatypes.SCENARIO_TYPES[int(w.scenario_type)] for w in worlds])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, ids=ids, types=types, **s)
    tmp.replace(args.out)
    print(f"wrote {args.out}: {len(worlds)} scenarios x {s['var'].shape[1]} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Checkpoints (orbax CheckpointManager; atomic: orbax writes into a temporary folder and renames
it when complete) and `load_planner` for evaluation.

Run directory layout:
    <workdir>/config.json            the resolved config (written once, checked on resume)
    <workdir>/checkpoints/<step>/    periodic, keep the last `train.keep`
    <workdir>/best/<step>/           best on validation (one kept)
    <workdir>/metrics.jsonl, tb/     logs
Each checkpoint holds two items: `state` (the whole TrainState as a state dict) and `meta`
(JSON: step, batch-source state, validation metric).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import flax
import jax
import ml_collections
import orbax.checkpoint as ocp

CONFIG_FILE = "config.json"
PERIODIC = "checkpoints"
BEST = "best"


def manager(directory: Path, keep: int) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(directory).absolute(), options=opts)


def save(mgr: ocp.CheckpointManager, step: int, state, meta: dict) -> None:
    """Save (blocking) unless this step is already saved."""
    if int(step) in mgr.all_steps():
        return
    sd = flax.serialization.to_state_dict(jax.device_get(state))
    mgr.save(int(step), args=ocp.args.Composite(state=ocp.args.StandardSave(sd), meta=ocp.args.JsonSave(meta)),
             force=True)
    mgr.wait_until_finished()


def restore(mgr: ocp.CheckpointManager, target_state, step: int | None = None):
    """-> (state, meta) from `step` (default latest), shaped like `target_state`."""
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {mgr.directory}")
    target = flax.serialization.to_state_dict(jax.device_get(target_state))
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
    return flax.serialization.from_state_dict(target_state, out["state"]), dict(out["meta"])


def config_to_json(config: ml_collections.ConfigDict) -> str:
    return json.dumps(json.loads(config.to_json_best_effort()), sort_keys=True, indent=1)


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k, "<missing>"), b.get(k, "<missing>"), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: saved {a!r} vs now {b!r}"]


def write_or_check_config(workdir: Path, config: ml_collections.ConfigDict) -> None:
    """Write the resolved config, or refuse a workdir that holds a different one."""
    path = Path(workdir) / CONFIG_FILE
    text = config_to_json(config)
    if path.exists():
        saved = json.loads(path.read_text())
        diffs = _diff(saved, json.loads(text))
        if diffs:
            raise ValueError(
                f"workdir {workdir} holds a run with a different config ({len(diffs)} field(s) differ: "
                + "; ".join(diffs[:8]) + "). Use another --workdir, or the same config to resume.")
        return
    Path(workdir).mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def read_config(run_dir: Path) -> ml_collections.ConfigDict:
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: not a care_jax run directory")
    d = json.loads(path.read_text())
    return ml_collections.ConfigDict(_lists_to_tuples(d))


def _lists_to_tuples(d):
    if isinstance(d, dict):
        return {k: _lists_to_tuples(v) for k, v in d.items()}
    if isinstance(d, list):
        return tuple(d)
    return d


def resolve_checkpoint(path: str | Path) -> tuple[Path, Path, int]:
    """A run directory (-> best, else latest periodic checkpoint) or one checkpoint directory
    (<run>/{checkpoints,best}/<step>) -> (run_dir, manager_dir, step)."""
    p = Path(path).absolute()
    if (p / CONFIG_FILE).exists():
        for sub in (BEST, PERIODIC):
            d = p / sub
            if d.is_dir():
                steps = sorted(int(x.name) for x in d.iterdir() if x.name.isdigit())
                if steps:
                    return p, d, steps[-1]
        raise FileNotFoundError(f"run directory {p} holds no checkpoint (looked in {BEST}/ and {PERIODIC}/)")
    if p.name.isdigit() and (p.parent.parent / CONFIG_FILE).exists():
        return p.parent.parent, p.parent, int(p.name)
    raise FileNotFoundError(f"{p} is neither a run directory (with {CONFIG_FILE}) nor a checkpoint directory <run>/checkpoints/<step>")


def load_planner(path: str | Path):
    """-> (config, model, params) from a run directory (best, else latest checkpoint) or a checkpoint
    directory. Use as `model.apply({'params': params}, inputs, train=False)`."""
    from care_jax.model import build_model

    run_dir, mdir, step = resolve_checkpoint(path)
    config = read_config(run_dir)
    mgr = ocp.CheckpointManager(mdir, options=ocp.CheckpointManagerOptions(read_only=True))
    out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    params = jax.tree.map(jax.numpy.asarray, out["state"]["params"])
    return config, build_model(config, map_groups=1), params

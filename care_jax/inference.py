"""Reading a trained run for inference: the run-directory layout, its config and its parameters.

    config, model, params = load_planner("runs/care")   # best, else the latest checkpoint
    out = model.apply({"params": params}, inputs, train=False)

Run directory layout (written by care_jax.training):
    <workdir>/config.json            the resolved config (written once, checked on resume)
    <workdir>/checkpoints/<step>/    periodic, keep the last `train.keep`
    <workdir>/best/<step>/           best on validation (one kept)
    <workdir>/metrics.jsonl, tb/     logs
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import ml_collections
import orbax.checkpoint as ocp

from care_jax.model import build_model

CONFIG_FILE = "config.json"
COMMIT_FILE = "_CHECKPOINT_METADATA"  # orbax writes it last, before the atomic rename
PERIODIC = "checkpoints"
BEST = "best"
STATE_ITEM = "state"  # the TrainState item of a checkpoint (beside `meta`)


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


def complete_step_dirs(folder: str | Path) -> dict[int, Path]:
    """{step: directory} of the checkpoints in `folder` (a run's checkpoints/ or best/) that orbax
    finished writing (they hold COMMIT_FILE); a half-written or half-copied one is not among them."""
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    return {int(d.name): d for d in folder.iterdir() if d.name.isdigit() and (d / COMMIT_FILE).is_file()}


def latest_complete_step(folder: str | Path) -> int:
    """The highest step of `complete_step_dirs(folder)`, -1 where there is none."""
    return max(complete_step_dirs(folder), default=-1)


def resolve_checkpoint(path: str | Path) -> tuple[Path, Path, int]:
    """A run directory (-> best, else latest periodic checkpoint) or one checkpoint directory
    (<run>/{checkpoints,best}/<step>) -> (run_dir, manager_dir, step)."""
    p = Path(path).absolute()
    if (p / CONFIG_FILE).exists():
        for sub in (BEST, PERIODIC):
            step = latest_complete_step(p / sub)
            if step >= 0:
                return p, p / sub, step
        raise FileNotFoundError(f"run directory {p} holds no checkpoint (looked in {BEST}/ and {PERIODIC}/)")
    if p.name.isdigit() and (p.parent.parent / CONFIG_FILE).exists():
        return p.parent.parent, p.parent, int(p.name)
    raise FileNotFoundError(
        f"{p} is neither a run directory (with {CONFIG_FILE}) nor a checkpoint directory <run>/checkpoints/<step>"
    )


def load_planner(path: str | Path):
    """-> (config, model, params) from a run directory (best, else latest checkpoint) or a checkpoint
    directory; params are the EMA ones when the run kept them. Use as
    `model.apply({'params': params}, inputs, train=False)`."""
    config, state = load_train_state(path)
    params = jax.tree.map(jax.numpy.asarray, planner_params(state))
    return config, build_model(config, map_groups=1), params


def load_train_state(path: str | Path) -> tuple:
    """-> (config, state) of the checkpoint load_planner reads: the whole restored TrainState as a
    dict (params, ema_params, alm_lambda, ...), for runs that continue from it."""
    run_dir, mdir, step = resolve_checkpoint(path)
    config = read_config(run_dir)
    # The `state` item read directly: a read-only CheckpointManager would log three warnings on
    # every call (read_only=True -> save_interval_steps=0, create=False; "directory is read only").
    with ocp.StandardCheckpointer() as checkpointer:
        state = checkpointer.restore(mdir / str(step) / STATE_ITEM)
    return config, state


def planner_params(state: dict):
    """The parameters a run ships from a restored TrainState dict: the moving average when the run
    kept one (train.ema_decay > 0), else the raw parameters."""
    ema = state.get("ema_params")
    return ema if ema else state["params"]

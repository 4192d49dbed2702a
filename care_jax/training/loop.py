"""The train step (one pure jitted function, data-parallel with jax.sharding) and the loop
(checkpoints, resume, SIGTERM, logging).

    state, metrics = train_step(state, batch)     # jitted, batch sharded along 'data'
    train_and_evaluate(config, workdir)           # the whole run
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from care_jax.model import build_model
from care_jax.training import alm as alm_lib
from care_jax.training import checkpoint as ckpt
from care_jax.training.losses import compute_loss, risk_config
from care_jax.training.state import TrainState, create_train_state, make_optimizer, total_steps

log = logging.getLogger("care_jax.train")


# ----------------------------------------------------------------------------------------------
# Devices
# ----------------------------------------------------------------------------------------------


def maybe_initialize_distributed() -> None:
    """jax.distributed.initialize() when a multi-process launch is detected (JAX_COORDINATOR_ADDRESS,
    or SLURM / Open MPI with more than one task)."""
    env = os.environ
    multi = ("JAX_COORDINATOR_ADDRESS" in env or int(env.get("SLURM_NTASKS", "1")) > 1
             or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1)
    if multi and not jax.distributed.is_initialized():
        jax.distributed.initialize()


def make_mesh(devices=None) -> Mesh:
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs, ("data",))


def shard_batch(batch, mesh: Mesh):
    """Host-local NumPy batch -> global jax.Array sharded along 'data' (works multi-host)."""
    sh = NamedSharding(mesh, P("data"))
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sh, np.asarray(x)), batch)


# ----------------------------------------------------------------------------------------------
# Augmentation import point
# ----------------------------------------------------------------------------------------------


def augment_fn(config) -> Callable | None:
    """Per-sample state perturbation `care_jax.data.augment.perturb(inputs, key, cfg)` when
    config.train.augment; None when off. If it cannot be imported, training goes on without it and
    says so (warning + `augment_unavailable` in the run log)."""
    if not config.train.augment:
        return None
    try:
        from care_jax.data.augment import perturb
    except ImportError as e:  # the data side may not be merged yet
        log.warning("train.augment is on but care_jax.data.augment.perturb is not importable (%s): "
                    "training WITHOUT state perturbation", e)
        return None
    return lambda inputs, key: perturb(inputs, key, config)


# ----------------------------------------------------------------------------------------------
# Steps
# ----------------------------------------------------------------------------------------------


def make_train_step(model, tx, config, augment: Callable | None = None):
    """(state, batch) -> (state, metrics); pure. Non-finite loss or gradient: the update is not
    applied (params, opt_state, lambda kept; `skipped` += 1; metrics['finite'] = 0)."""
    loss_cfg = config.loss
    rcfg = risk_config(config.risk) if loss_cfg.risk else None

    def step(state: TrainState, batch, lr_fn):
        key = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step + state.skipped)
        k_aug, k_drop = jax.random.split(key)
        if augment is not None:
            bsz = jax.tree.leaves(batch)[0].shape[0]
            batch = jax.vmap(augment)(batch, jax.random.split(k_aug, bsz))

        def loss_fn(params):
            out = model.apply({"params": params}, batch, train=True, rngs={"dropout": k_drop})
            total, metrics = compute_loss(out, batch, loss_cfg, rcfg, state.alm_lambda)
            metrics["map_overflow"] = out.map_overflow.astype(jnp.float32)
            return total, metrics

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        gnorm = optax.global_norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        lam = alm_lib.update_multiplier(state.alm_lambda, metrics["alm_g"], loss_cfg.alm_rho) if loss_cfg.alm else state.alm_lambda
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)  # noqa: E731
        new = state.replace(
            step=state.step + finite.astype(jnp.int32),
            params=keep(params, state.params), opt_state=keep(opt_state, state.opt_state),
            alm_lambda=keep(lam, state.alm_lambda), skipped=state.skipped + (~finite).astype(jnp.int32),
        )
        metrics.update(grad_norm=gnorm, finite=finite.astype(jnp.float32), lr=lr_fn(state.step),
                       alm_lambda=state.alm_lambda)
        return new, metrics

    return step


def make_eval_step(model, config):
    loss_cfg = config.loss
    rcfg = risk_config(config.risk) if loss_cfg.risk else None

    def step(state: TrainState, batch):
        out = model.apply({"params": state.params}, batch, train=False)
        _, metrics = compute_loss(out, batch, loss_cfg, rcfg, state.alm_lambda)
        return metrics

    return step


class Trainer:
    """Model, optimiser and the two jitted steps on one mesh (params replicated, batch on 'data')."""

    def __init__(self, config, num_train: int, example_batch, mesh: Mesh | None = None, augment="auto"):
        self.config = config
        self.mesh = mesh or make_mesh()
        groups = self.mesh.size if config.model.map_capacity > 0 else 1
        self.model = build_model(config, map_groups=groups)
        self.num_train = num_train
        init_model = build_model(config, map_groups=1)
        small = jax.tree.map(lambda x: np.asarray(x)[:1], example_batch)
        # jit: one compile is much cheaper than hundreds of eager per-op compiles
        params = jax.jit(lambda k: init_model.init({"params": k}, small, train=False))(
            jax.random.key(config.seed))["params"]
        self.tx, self.lr_fn = make_optimizer(config.train, num_train, params)
        self.repl = NamedSharding(self.mesh, P())
        self.data_sh = NamedSharding(self.mesh, P("data"))
        self._init_params = jax.device_get(params)
        aug = augment_fn(config) if augment == "auto" else augment
        self.augment_available = aug is not None
        raw = make_train_step(self.model, self.tx, config, aug)
        self.train_step = jax.jit(lambda s, b: raw(s, b, self.lr_fn), in_shardings=(self.repl, self.data_sh),
                                  out_shardings=(self.repl, self.repl), donate_argnums=0)
        self.eval_step = jax.jit(make_eval_step(self.model, config), in_shardings=(self.repl, self.data_sh),
                                 out_shardings=self.repl)

    def initial_state(self) -> TrainState:
        """A fresh step-0 state (new buffers: the train step donates its input state)."""
        params = jax.tree.map(np.array, self._init_params)
        return jax.device_put(create_train_state(params, self.tx, self.config.seed + 1), self.repl)

    def put(self, batch):
        return shard_batch(batch, self.mesh)

    def evaluate(self, state, batches: Iterable) -> dict:
        acc, n = {}, 0
        for b in batches:
            m = self.eval_step(state, self.put(b))
            for k, v in m.items():
                acc[k] = acc.get(k, 0.0) + v
            n += 1
        return {k: float(v) / max(n, 1) for k, v in jax.device_get(acc).items()}


# ----------------------------------------------------------------------------------------------
# Data sources (import point for care_jax.data)
# ----------------------------------------------------------------------------------------------


def data_sources(config):
    """-> (train_source, val_batches_factory, num_train).

    THE import point for care_jax.data: config.data.source = synthetic | nuplan | scenarionet
    builds (once, cached) the dataset with care_jax.data.default_dataset(config) and batches it
    with care_jax.data.loader.Loader; "random" uses RandomBatchSource (tests / benchmarks only).
    """
    bs = config.train.batch_size // jax.process_count()
    if config.data.source == "random":
        from care_jax.training.batches import RandomBatchSource

        n_val = config.train.eval_batches or 4
        train = RandomBatchSource(config.features, bs, seed=config.data.shuffle_seed)

        def val():
            src = RandomBatchSource(config.features, bs, seed=10_000 + config.data.shuffle_seed)
            return [next(src) for _ in range(n_val)]

        return train, val, config.data.num_train or 100_000 * config.train.batch_size
    try:
        from care_jax import data as data_lib
        from care_jax.data.loader import Loader

        path = data_lib.default_dataset(config)
    except (ImportError, AttributeError) as e:
        raise RuntimeError(
            f"config.data.source={config.data.source!r} needs care_jax.data.default_dataset and "
            f"care_jax.data.loader, which are not importable here ({e}). Pass --config.data.source=random "
            "to train on random test batches instead.") from e
    workers = int(config.data.get("loader_workers", 2))
    train = Loader(path, "train", batch_size=bs, seed=config.data.shuffle_seed, shuffle=True, workers=workers,
                   as_inputs=True)
    n_val = config.train.eval_batches

    def val():
        it = Loader(path, "val", batch_size=bs, shuffle=False, num_epochs=1, workers=0 if n_val else workers,
                    as_inputs=True)
        out = []
        for b in it:
            out.append(b)
            if n_val and len(out) >= n_val:
                break
        if hasattr(it, "close"):
            it.close()
        return out

    return train, val, train.num_samples // jax.process_count() * jax.process_count()


# ----------------------------------------------------------------------------------------------
# Logging
# ----------------------------------------------------------------------------------------------


class Logger:
    def __init__(self, workdir: Path, enabled: bool = True):
        self.enabled = enabled
        self.tb = None
        if enabled:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(workdir / "tb"))
            self.jsonl = open(workdir / "metrics.jsonl", "a")

    def write(self, step: int, split: str, metrics: dict) -> None:
        if not self.enabled:
            return
        for k, v in metrics.items():
            self.tb.add_scalar(f"{split}/{k}", float(v), step)
        self.jsonl.write(json.dumps({"step": int(step), "split": split, **{k: float(v) for k, v in metrics.items()}}) + "\n")
        self.jsonl.flush()

    def close(self):
        if self.enabled:
            self.tb.close()
            self.jsonl.close()


# ----------------------------------------------------------------------------------------------
# Loop
# ----------------------------------------------------------------------------------------------


class _Preempt:
    def __init__(self):
        self.flag = False

    def __call__(self, signum, frame):
        self.flag = True


def train_and_evaluate(config, workdir: str | Path, train_source=None, val_batches: Callable | None = None,
                       num_train: int | None = None, resume: bool = True, mesh: Mesh | None = None,
                       progress: bool = True, on_step: Callable | None = None, trainer: "Trainer | None" = None) -> dict:
    """Train `config` in `workdir`; resume automatically from its latest checkpoint.

    Returns a summary dict: status ('done' | 'preempted'), step, final/best validation metrics.
    """
    from care_jax.training.config_check import check_config

    check_config(config)
    workdir = Path(workdir)
    main = jax.process_index() == 0
    ckpt.write_or_check_config(workdir, config) if main else None
    if train_source is None:
        train_source, val_batches, num_train = data_sources(config)
    src_state0 = train_source.get_state()
    first = next(train_source)  # for shapes only; replayed below unless resuming
    trainer = trainer or Trainer(config, num_train, first, mesh=mesh)
    tc = config.train
    n_steps = total_steps(tc, num_train)
    spe = max(1, num_train // tc.batch_size)
    eval_every = tc.eval_every or spe
    ckpt_every = tc.ckpt_every or eval_every
    periodic = ckpt.manager(workdir / ckpt.PERIODIC, tc.keep)
    best_mgr = ckpt.manager(workdir / ckpt.BEST, 1)
    state = trainer.initial_state()
    best_val = float("inf")
    if resume and ckpt.latest_complete_step(periodic) is not None:
        state, meta = ckpt.restore(periodic, state, ckpt.latest_complete_step(periodic))
        state = jax.device_put(state, trainer.repl)
        train_source.set_state(meta["source"])
        best_val = meta.get("best_val", best_val)
        log.info("resumed from %s at step %d", periodic.directory, int(state.step))
    else:
        train_source.set_state(src_state0)
    logger = Logger(workdir, enabled=main)
    if not trainer.augment_available and tc.augment:
        logger.write(int(state.step), "info", {"augment_unavailable": 1.0})

    def meta(extra=None):
        return {"step": int(state.step), "source": train_source.get_state(), "best_val": best_val, **(extra or {})}

    preempt = _Preempt()
    old_handler = signal.signal(signal.SIGTERM, preempt) if _in_main_thread() else None
    step = int(state.step)
    bar = None
    if progress and main:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, initial=step, dynamic_ncols=True, desc=config.variant)
    acc, acc_n, t0, status, last_val = {}, 0, time.perf_counter(), "done", {}
    if step == 0 and val_batches is not None and tc.get("eval_at_start", True):
        logger.write(0, "val", trainer.evaluate(state, val_batches()))  # the untrained baseline
    try:
        while step < n_steps:
            batch = next(train_source)
            state, m = trainer.train_step(state, trainer.put(batch))
            for k, v in m.items():
                acc[k] = acc.get(k, 0.0) + v
            acc_n += 1
            new_step = int(state.step)
            if new_step == step:  # non-finite step, not applied
                msg = f"non-finite loss or gradient at step {step} (skipped; {int(state.skipped)} so far)"
                log.warning(msg)
                logger.write(step, "warn", {"nonfinite": 1.0})
                if tc.nonfinite == "stop":
                    ckpt.save(periodic, step, state, meta())
                    raise FloatingPointError(msg + "; stopping (train.nonfinite='stop')")
                continue
            step = new_step
            if bar is not None:
                bar.update(1)
            if step % tc.log_every == 0 or step == n_steps:
                avg = {k: float(v) / acc_n for k, v in jax.device_get(acc).items()}
                dt = time.perf_counter() - t0
                avg["samples_per_s"] = acc_n * tc.batch_size / max(dt, 1e-9)
                logger.write(step, "train", avg)
                if avg.get("map_overflow", 0) > 0:
                    log.warning("map compaction dropped %.1f valid polylines per step: raise model.map_capacity",
                                avg["map_overflow"])
                if bar is not None:
                    bar.set_postfix(loss=f"{avg['loss']:.3f}", sps=f"{avg['samples_per_s']:.1f}",
                                    lam=f"{avg['alm_lambda']:.3f}")
                acc, acc_n, t0 = {}, 0, time.perf_counter()
            is_eval = val_batches is not None and (step % eval_every == 0 or step == n_steps)
            if is_eval:
                last_val = trainer.evaluate(state, val_batches())
                logger.write(step, "val", last_val)
                v = last_val[tc.get("best_metric", "task")]
                if v < best_val:
                    best_val = v
                    ckpt.save(best_mgr, step, state, meta({"val": last_val}))
            if step % ckpt_every == 0 or step == n_steps:
                ckpt.save(periodic, step, state, meta())
            if on_step is not None:
                on_step(step, state)
            if preempt.flag:
                ckpt.save(periodic, step, state, meta())
                status = "preempted"
                log.warning("SIGTERM: saved a checkpoint at step %d and stopped", step)
                break
    finally:
        if bar is not None:
            bar.close()
        logger.close()
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
        if hasattr(train_source, "close"):
            train_source.close()
    return {"status": status, "step": step, "val": last_val, "best_val": best_val, "state": state,
            "trainer": trainer}


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()

"""Closed-loop training through the differentiable simulator (docs/closed_loop_training.md).

From a batch of synthetic Worlds at logged start times t0, the planner is rolled out for H steps
with the simulator's own pieces (care_jax.sim: `features.build` on the simulated world at every
re-plan, the model's highest-logit mode, `plan_to_world`, `lqr_track`, `bicycle_step`; agents
replayed from the log) inside one `lax.scan` whose body is rematerialised (`jax.checkpoint`), and
the loss (ClosedLoopConfig) is taken on what the ego did:

    loss, metrics = closed_loop_loss(model, params, batch, config, alm_lambda, step, key)
    out = train(config, workdir)     # the training mode (closed_loop.enabled), resumable

With replan_every = 1 the rollout is the simulator's (care_jax.sim.rollout, non-reactive): the
ego states are the same numbers (tests/test_closed_loop_training.py checks it).
"""

from __future__ import annotations

import logging
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from care_jax import datatypes, geometry, inference
from care_jax import risk as risk_lib
from care_jax.data import features
from care_jax.data.augment import recenter
from care_jax.data.synthetic import generate
from care_jax.metrics import geom
from care_jax.model.planner import best_plan
from care_jax.sim.controller import lqr_track, plan_to_world
from care_jax.sim.dynamics import EgoState, bicycle_step, ego_state_from_world
from care_jax.sim.rollout import SimConfig
from care_jax.training.closed_loop_config import GRAD_MODES, ClosedLoopConfig
from care_jax.training.config import TrainConfig
from care_jax.training.loop import Trainer, apply_update, augment_fn, train_and_evaluate
from care_jax.training.losses import LossConfig, compute_loss, risk_config, smooth_l1

__all__ = ["GRAD_MODES", "ClosedLoopConfig", "ClosedLoopBatch", "Rollout", "rollout", "closed_loop_loss",
           "drivable_excess", "outside_distance", "path_losses", "WorldBatchSource", "ClosedLoopTrainer",
           "make_closed_loop_step", "enabled", "train"]

log = logging.getLogger("care_jax.train")
_BIG = 1e6  # m: stands for "no edge" in minima (finite, so no inf * 0 in a gradient)


@struct.dataclass
class ClosedLoopBatch:
    worlds: datatypes.World  # [B] scenes
    t0: jax.Array  # [B] int32 world index of the logged start state


@struct.dataclass
class Rollout:
    """The simulated ego after each step: index k is world time t0 + 1 + k (k < horizon)."""

    xy: jax.Array  # [B, H, 2] rear axle, world frame
    yaw: jax.Array  # [B, H]
    step_loss: jax.Array  # [] mean of plan_fn's per-re-plan loss (the visited open-loop loss)


def enabled(config) -> bool:
    """True when a config asks for closed-loop training (its closed_loop.enabled)."""
    return "closed_loop" in config and bool(config.closed_loop.enabled)


# ----------------------------------------------------------------------------------------------
# The rollout
# ----------------------------------------------------------------------------------------------


def _write_ego(ego: datatypes.EgoTrack, t, s: EgoState) -> datatypes.EgoTrack:
    """The state s into one (unbatched) ego track at index t, as the simulator writes it."""
    def put(x, v):
        v = jnp.asarray(v, x.dtype)[None]
        start = (jnp.asarray(t, jnp.int32),) + (jnp.zeros((), jnp.int32),) * (x.ndim - 1)
        return jax.lax.dynamic_update_slice(x, v, start)

    return ego.replace(xy=put(ego.xy, s.xy), yaw=put(ego.yaw, s.yaw), vel=put(ego.vel, s.vel),
                       accel=put(ego.accel, s.accel), steer=put(ego.steer, s.steer), valid=put(ego.valid, True))


def rollout(plan_fn: Callable, worlds: datatypes.World, t0: jax.Array, cfg: ClosedLoopConfig,
            feature_cfg: Any = None, sim_cfg: SimConfig = SimConfig()) -> Rollout:
    """Roll `plan_fn(inputs [B]) -> (plan [B, F, 3] ego frame, loss [])` out for cfg.horizon steps
    from the logged states at t0 [B] of worlds [B] (agents from the log).

    Every re-plan builds the inputs from the simulated world (the ego's own states written in),
    plans, and tracks the held plan for cfg.replan_every steps (LQR + kinematic bicycle); the
    tracker's reference at tracking step j is the plan from its pose at j on. cfg.grad_mode
    "stop_state" stops the state's gradient at every re-plan. Memory: with cfg.remat each re-plan
    body keeps only its carry (the state and the ego track) for the backward pass."""
    fcfg = features.feature_config(feature_cfg)
    k, n_plans = cfg.replan_every, cfg.horizon // cfg.replan_every
    worlds = jax.tree.map(jnp.asarray, worlds)
    t0 = jnp.asarray(t0, jnp.int32)
    wheel_base = worlds.ego.wheel_base
    build = jax.vmap(lambda w, t: features.build(w, t, fcfg, with_targets=True))
    track = jax.vmap(lambda s, ref, wb: lqr_track(s, ref, wb, sim_cfg.tracker))
    step = jax.vmap(lambda s, a, r, wb: bicycle_step(s, a, r, wb, sim_cfg.bicycle))

    def plan_body(carry, p):
        ego_arr, state = carry
        if cfg.grad_mode == "stop_state":
            state = jax.lax.stop_gradient(state)
        t = t0 + p * k
        # The features are built in a frame whose pose carries no gradient, and the pose's gradient
        # enters through a rigid re-centring by the (zero-valued) offset of the state from it:
        # the same numbers, but features.build's polyline lengths (norms of zero-length padded
        # segments, whose gradient is NaN) stay off the gradient path. The features read the ego
        # at t only (its history is not an input), so one write per re-plan.
        sg = jax.lax.stop_gradient
        framed = state.replace(x=sg(state.x), y=sg(state.y), yaw=sg(state.yaw))
        ego_arr = jax.vmap(_write_ego)(ego_arr, t, framed)
        inputs = build(worlds.replace(ego=ego_arr), t)
        if cfg.grad_mode == "bptt":
            offset = jnp.stack([*jnp.moveaxis(jax.vmap(geometry.to_local)(state.xy, framed.xy, framed.yaw), -1, 0),
                                state.yaw - framed.yaw], -1)  # [B, 3], all zeros
            inputs = jax.vmap(recenter)(inputs, offset)
        plan, loss = plan_fn(inputs)
        ref = jax.vmap(plan_to_world)(plan.astype(jnp.float32), state)  # [B, F+1, 3]
        n_ref = ref.shape[1] - (k - 1)

        def tracking(s, j):
            r = jax.lax.dynamic_slice_in_dim(ref, j, n_ref, axis=1)
            acc, rate = track(s, r, wheel_base)
            s = step(s, acc, rate, wheel_base)
            return s, (s.xy, s.yaw)

        state, (xy, yaw) = jax.lax.scan(tracking, state, jnp.arange(k))
        return (ego_arr, state), (xy, yaw, jnp.asarray(loss, jnp.float32))

    body = jax.checkpoint(plan_body) if cfg.remat else plan_body
    state0 = jax.vmap(ego_state_from_world)(worlds, t0)
    _, (xy, yaw, losses) = jax.lax.scan(body, (worlds.ego, state0), jnp.arange(n_plans))
    B = t0.shape[0]
    xy = jnp.moveaxis(xy.reshape(n_plans * k, B, 2), 1, 0)  # [n_plans, k, B, 2] -> [B, H, 2]
    yaw = jnp.moveaxis(yaw.reshape(n_plans * k, B), 1, 0)
    return Rollout(xy=xy, yaw=yaw, step_loss=jnp.mean(losses))


# ----------------------------------------------------------------------------------------------
# Loss terms on an executed path
# ----------------------------------------------------------------------------------------------


def _safe_norm(v: jax.Array) -> jax.Array:
    sq = jnp.sum(v * v, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _edge_distance(points: jax.Array, poly: jax.Array, pv: jax.Array) -> jax.Array:
    """Distance [P] from points [P, 2] to the boundary of one polygon [Q, 2] (valid vertices a
    prefix, closed last -> first); _BIG with < 2 valid vertices. Finite gradients everywhere."""
    q = poly.shape[0]
    n = jnp.sum(pv)
    nxt = jnp.arange(q) + 1
    nxt = jnp.where(nxt >= n, 0, nxt)
    a, b = poly, poly[nxt]
    ab = b - a
    ap = points[:, None, :] - a[None]
    den = jnp.sum(ab * ab, -1)
    tt = jnp.clip(jnp.sum(ap * ab[None], -1) / jnp.where(den > 0, den, 1.0), 0.0, 1.0)
    d = _safe_norm(ap - tt[..., None] * ab[None])
    d = jnp.where(pv[None], d, _BIG)
    return jnp.where(n >= 2, jnp.min(d, -1), _BIG)


def outside_distance(world: datatypes.World, points: jax.Array) -> jax.Array:
    """Distance [...] of points [..., 2] (world frame) outside the drivable area of one world (the
    union of the lane polygons and the drivable polygons): 0 inside it, else the distance to the
    nearest polygon. Continuous, with a gradient of norm 1 outside; 0 where the world has no polygon."""
    flat = points.reshape(-1, 2)
    lane_poly, lane_pv = geom.lane_polygons(world.lanes)
    dr = world.drivable
    dr_pv = dr.point_valid & dr.valid[:, None]
    inside, d, any_poly = False, _BIG, False
    for polys, pvs in ((lane_poly, lane_pv), (dr.polygon.astype(lane_poly.dtype), dr_pv)):
        inside = inside | jnp.any(geom.in_polygons(jax.lax.stop_gradient(flat), polys, pvs), -1)
        d = jnp.minimum(d, jnp.min(jax.vmap(lambda q, m: _edge_distance(flat, q, m))(polys, pvs), 0))
        any_poly = any_poly | jnp.any(jnp.sum(pvs, -1) >= 3)
    out = jnp.where(inside | ~any_poly, 0.0, d)
    return out.reshape(points.shape[:-1])


def drivable_excess(world: datatypes.World, xy: jax.Array, yaw: jax.Array, delta: float) -> jax.Array:
    """Huber(delta) of each ego box corner's distance outside the drivable area, averaged over the
    4 corners: rear-axle poses xy [T, 2], yaw [T] -> [T] (0 while the box is inside)."""
    e = world.ego
    corners = geometry.box_corners(geometry.box_center(xy, yaw, e.rear_to_center), yaw, e.length, e.width)
    d = outside_distance(world, corners)  # [T, 4]
    pen = jnp.where(d < delta, 0.5 * d * d / delta, d - 0.5 * delta)
    return jnp.mean(pen, -1)


def _take_time(x: jax.Array, ts: jax.Array, axis: int) -> jax.Array:
    return jnp.take(x, jnp.clip(ts, 0, x.shape[axis] - 1), axis=axis)


def path_losses(worlds: datatypes.World, t0: jax.Array, xy: jax.Array, yaw: jax.Array, cfg: ClosedLoopConfig,
                rcfg: risk_lib.RiskConfig) -> dict:
    """The executed-path terms of a batch: imitation (smooth-L1 of xy and yaw against the log at the
    same times), tail risk against the logged agents, drivable excess; all masked to the steps the
    log has (ego valid, index < num_valid_steps). xy [B, H, 2], yaw [B, H] at t0 + 1 + k."""
    H = xy.shape[1]

    def one(w, t, p, h):
        ts = t + 1 + jnp.arange(H)
        valid = _take_time(w.ego.valid, ts, 0) & (ts < w.num_valid_steps) & (ts < w.ego.valid.shape[0])
        log_xy, log_yaw = _take_time(w.ego.xy, ts, 0), _take_time(w.ego.yaw, ts, 0)
        a = w.agents
        obs_valid = _take_time(a.valid, ts, 1) & valid[None]
        obs_xy, obs_yaw = _take_time(a.xy, ts, 1), _take_time(a.yaw, ts, 1)
        obs_len = jnp.max(jnp.where(obs_valid, _take_time(a.length, ts, 1), 0.0), -1)
        obs_wid = jnp.max(jnp.where(obs_valid, _take_time(a.width, ts, 1), 0.0), -1)
        return valid, log_xy, log_yaw, obs_xy, obs_yaw, obs_valid, obs_len, obs_wid, drivable_excess(
            w, p, h, cfg.drivable_delta)

    valid, log_xy, log_yaw, obs_xy, obs_yaw, obs_valid, obs_len, obs_wid, dr = jax.vmap(one)(worlds, t0, xy, yaw)
    m = valid[..., None]
    imitation = smooth_l1(xy, log_xy, m) + cfg.yaw_weight * smooth_l1(
        geometry.wrap_angle(yaw - log_yaw), jnp.zeros_like(yaw), valid)
    boxes = {} if rcfg.geometry == "point" else dict(
        ego_yaw=yaw[:, None], ego_length=worlds.ego.length, ego_width=worlds.ego.width,
        ego_offset=worlds.ego.rear_to_center, obs_yaw=obs_yaw, obs_length=obs_len, obs_width=obs_wid)
    r = risk_lib.tail_risk(xy[:, None], obs_xy, obs_valid, rcfg, frame_valid=valid, **boxes)[:, 0]
    w = valid.astype(jnp.float32)
    drivable = jnp.sum(dr * w) / jnp.maximum(jnp.sum(w), 1.0)
    drift = jnp.sum(_safe_norm(xy - log_xy) * w, -1) / jnp.maximum(jnp.sum(w, -1), 1.0)
    return dict(imitation=imitation, risk=jnp.mean(r), drivable=drivable, drift=jnp.mean(drift),
                offroad=jnp.mean(jnp.any((dr > 0) & valid, -1).astype(jnp.float32)))


# ----------------------------------------------------------------------------------------------
# The loss
# ----------------------------------------------------------------------------------------------


def logged_inputs(batch: ClosedLoopBatch, feature_cfg: Any) -> datatypes.ModelInputs:
    """The open-loop training samples of a batch: the logged scenes at t0 (batched ModelInputs)."""
    fcfg = features.feature_config(feature_cfg)
    return jax.vmap(lambda w, t: features.build(w, t, fcfg, with_targets=True))(batch.worlds, batch.t0)


def closed_loop_loss(model, params, batch: ClosedLoopBatch, config, alm_lambda=0.0, step=None,
                     key: jax.Array | None = None, augment: Callable | None = None):
    """(total, metrics) of one batch (ClosedLoopConfig in the module docstring). The rollout runs
    the model as the simulator does (train=False, highest-logit mode); the open-loop term on the
    logged start states trains as open-loop training does (dropout, `augment`, compute_loss)."""
    cfg = ClosedLoopConfig.from_config(config.closed_loop)
    loss_cfg = LossConfig.from_config(config.loss)
    rcfg_ol = risk_config(config.risk) if loss_cfg.risk else None
    rcfg = risk_config(config.risk)
    sim_cfg = SimConfig.from_config(config.get("sim"))
    sg = jax.lax.stop_gradient

    def plan_fn(inputs):
        out = model.apply({"params": params}, inputs, train=False)
        if cfg.visited_weight > 0:
            # the visited state is data: its targets (the log seen from it) carry no gradient
            tgt = inputs.replace(ego_future=sg(inputs.ego_future), agent_future=sg(inputs.agent_future))
            loss = compute_loss(out, tgt, loss_cfg, rcfg_ol, alm_lambda, step)[0]
        else:
            loss = jnp.zeros((), jnp.float32)
        return best_plan(out), loss

    ro = rollout(plan_fn, batch.worlds, batch.t0, cfg, config.features, sim_cfg)
    terms = path_losses(batch.worlds, batch.t0, ro.xy, ro.yaw, cfg, rcfg)
    total = (cfg.imitation_weight * terms["imitation"] + cfg.risk_weight * terms["risk"]
             + cfg.drivable_weight * terms["drivable"] + cfg.visited_weight * ro.step_loss)
    metrics = {f"cl_{k}": v for k, v in terms.items()}
    metrics["cl_visited"] = ro.step_loss
    if cfg.open_loop_weight > 0:
        inputs = logged_inputs(batch, config.features)
        key = jax.random.key(0) if key is None else key
        k_aug, k_drop = jax.random.split(key)
        if augment is not None:
            inputs = jax.vmap(augment)(inputs, jax.random.split(k_aug, batch.t0.shape[0]))
        out = model.apply({"params": params}, inputs, train=True, rngs={"dropout": k_drop})
        ol, ol_metrics = compute_loss(out, inputs, loss_cfg, rcfg_ol, alm_lambda, step)
        total = total + cfg.open_loop_weight * ol
        metrics.update({f"ol_{k}": v for k, v in ol_metrics.items()})
        metrics["alm_g"] = ol_metrics["alm_g"]
    metrics["loss"] = total
    return total, metrics


def make_closed_loop_step(model, tx, config, augment: Callable | None = None):
    """(state, batch, lr_fn) -> (state, metrics), the closed-loop counterpart of
    care_jax.training.loop.make_train_step: the same skip of non-finite updates, ALM multiplier
    (from the open-loop term) and EMA."""
    loss_cfg = LossConfig.from_config(config.loss)
    cfg = ClosedLoopConfig.from_config(config.closed_loop)
    ema_decay = float(TrainConfig.from_config(config.train).ema_decay)
    alm_on = loss_cfg.alm and cfg.open_loop_weight > 0

    def step(state, batch: ClosedLoopBatch, lr_fn):
        key = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step + state.skipped)
        (loss, metrics), grads = jax.value_and_grad(
            lambda p: closed_loop_loss(model, p, batch, config, state.alm_lambda, state.step, key, augment),
            has_aux=True)(state.params)
        rho = loss_cfg.alm_rho if alm_on else None
        new, gnorm, finite = apply_update(state, tx, loss, grads, metrics.get("alm_g"), rho, ema_decay)
        metrics.pop("alm_g", None)
        metrics.update(grad_norm=gnorm, finite=finite.astype(jnp.float32), lr=lr_fn(state.step),
                       alm_lambda=state.alm_lambda)
        return new, metrics

    return step


# ----------------------------------------------------------------------------------------------
# Data: synthetic scenes at logged start times
# ----------------------------------------------------------------------------------------------


class WorldBatchSource:
    """Batches of synthetic training scenes (seeds [first_seed, first_seed + num_scenes), all below
    TRAIN_SEED_LIMIT) at a logged start time drawn uniformly from those whose horizon the log
    covers. Batch i depends only on (data.shuffle_seed, i); the state is {'index': i}.

    Iterating generates the next `prefetch` batches on a reader thread (scene generation is NumPy
    on the host) while the train step runs; the batches are the same numbers either way, since
    batch i is a function of i."""

    def __init__(self, config, batch_size: int | None = None, first_seed: int | None = None,
                 num_scenes: int | None = None, seed: int | None = None, prefetch: int = 2):
        self.config = config
        cfg = ClosedLoopConfig.from_config(config.closed_loop)
        self.horizon = cfg.horizon
        self.batch_size = int(batch_size or config.train.batch_size)
        self.first_seed = cfg.first_seed if first_seed is None else first_seed
        self.num_scenes = cfg.num_scenes if num_scenes is None else num_scenes
        self.seed = int(config.data.shuffle_seed) if seed is None else seed
        self.now = datatypes.WorldSizes.from_config(config.world).now
        self.index = 0
        self.prefetch = max(int(prefetch), 0)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="cl-batches") if self.prefetch else None
        self._ahead: dict[int, Future] = {}  # batch index -> its generation on the reader thread

    def scene(self, seed: int, u: float):
        """(world, t0): the scene of `seed` at the start time at fraction u of the admissible range."""
        w = generate(int(seed), self.config)
        last = int(w.num_valid_steps) - 1 - self.horizon  # t0 + horizon must be a logged step
        if last < self.now:
            raise ValueError(f"synthetic scene {seed}: {int(w.num_valid_steps)} logged steps cannot hold a "
                             f"{self.horizon}-step horizon after index {self.now}")
        return w, min(self.now + int(u * (last - self.now + 1)), last)

    def batch(self, index: int) -> ClosedLoopBatch:
        rng = np.random.default_rng([self.seed, index])
        seeds = self.first_seed + rng.integers(0, self.num_scenes, self.batch_size)
        us = rng.random(self.batch_size)
        pairs = [self.scene(s, u) for s, u in zip(seeds, us)]
        return ClosedLoopBatch(worlds=datatypes.stack_worlds([w for w, _ in pairs]),
                               t0=np.asarray([t for _, t in pairs], np.int32))

    def __iter__(self):
        return self

    def __next__(self) -> ClosedLoopBatch:
        i = self.index
        fut = self._ahead.pop(i, None)
        b = fut.result() if fut is not None else self.batch(i)
        self.index += 1
        if self._pool is not None:
            for j in range(i + 1, i + 1 + self.prefetch):
                if j not in self._ahead:
                    self._ahead[j] = self._pool.submit(self.batch, j)
        return b

    def get_state(self) -> dict:
        return {"index": int(self.index)}

    def set_state(self, state: dict) -> None:
        self._drop_ahead()
        self.index = int(state["index"])

    def _drop_ahead(self) -> None:
        for fut in self._ahead.values():
            fut.cancel()
        self._ahead.clear()

    def close(self) -> None:
        """Stop the reader thread (train_and_evaluate calls this when the run ends)."""
        self._drop_ahead()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


# ----------------------------------------------------------------------------------------------
# The training mode
# ----------------------------------------------------------------------------------------------


def _check_same_tree(got, want, where: str) -> None:
    g = {jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_flatten_with_path(got)[0]}
    w = {jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_flatten_with_path(want)[0]}
    if g != w:
        diff = [f"{k}: {g.get(k, '<missing>')} vs {w.get(k, '<missing>')}" for k in sorted(set(g) | set(w))
                if g.get(k) != w.get(k)]
        raise ValueError(f"closed_loop.init_from={where}: its parameters do not fit this config's model "
                         f"({len(diff)} differ, e.g. {'; '.join(diff[:3])}); give the config it was trained with")


class ClosedLoopTrainer(Trainer):
    """Trainer whose train step is the closed-loop one (batches: ClosedLoopBatch); evaluation is the
    open-loop eval step on logged samples. From closed_loop.init_from, when given, come the
    parameters (the EMA ones when that run kept them) and, with closed_loop.init_alm_lambda, the ALM
    multiplier: the trained model sits on its attention constraint under that multiplier, and a
    multiplier reset to 0 releases the constraint. The optimiser starts fresh."""

    _init_alm_lambda = 0.0  # the multiplier initial_state starts from

    def __init__(self, config, num_train: int, example_batch: ClosedLoopBatch, mesh=None):
        one = jax.tree.map(lambda x: np.asarray(x)[:1], example_batch)
        example = jax.device_get(jax.jit(lambda b: logged_inputs(b, config.features))(one))
        super().__init__(config, num_train, example, mesh=mesh, augment=None)
        cfg = ClosedLoopConfig.from_config(config.closed_loop)
        if cfg.init_from:
            path = Path(cfg.init_from)
            if not path.exists():
                raise FileNotFoundError(f"closed_loop.init_from={cfg.init_from!r} does not exist "
                                        f"(working directory {Path.cwd()})")
            _, state = inference.load_train_state(path)
            params = jax.device_get(inference.planner_params(state))
            _check_same_tree(params, self._init_params, cfg.init_from)
            self._init_params = params
            if cfg.init_alm_lambda:
                self._init_alm_lambda = float(np.asarray(state.get("alm_lambda", 0.0)))
        raw = make_closed_loop_step(self.model, self.tx, config, augment_fn(config))
        self.train_step = jax.jit(lambda s, b: raw(s, b, self.lr_fn), in_shardings=(self.repl, self.data_sh),
                                  out_shardings=(self.repl, self.repl), donate_argnums=0)

    def initial_state(self):
        state = super().initial_state()
        lam = jax.device_put(jnp.asarray(self._init_alm_lambda, jnp.float32), self.repl)
        return state.replace(alm_lambda=lam)


def validation_batches(config) -> Callable:
    """-> a function returning the validation batches (logged ModelInputs of the val scenes, made
    once): train.eval_batches batches (4 when 0) of the closed_loop.val_scenes seeds after the
    training ones, each at a fixed start time."""
    cfg = ClosedLoopConfig.from_config(config.closed_loop)
    bs = int(config.train.batch_size)
    n = min(int(config.train.eval_batches) or 4, max(cfg.val_scenes // bs, 1))
    cache: list = []

    def val():
        if not cache and cfg.val_scenes > 0:
            src = WorldBatchSource(config, bs, first_seed=cfg.first_seed + cfg.num_scenes,
                                   num_scenes=cfg.val_scenes, seed=10_000 + int(config.data.shuffle_seed))
            build = jax.jit(lambda b: logged_inputs(b, config.features))
            cache.extend(jax.device_get(build(src.batch(i))) for i in range(n))
        return list(cache)

    return val


def train(config, workdir: str | Path, resume: bool = True, mesh=None, progress: bool = True,
          on_step: Callable | None = None, trainer: ClosedLoopTrainer | None = None) -> dict:
    """Closed-loop training in `workdir` (the loop of care_jax.training.loop: checkpoints, exact
    resume, SIGTERM, logs), with WorldBatchSource batches and a ClosedLoopTrainer (`trainer`: one
    built for this config, reused across runs to compile once)."""
    if not enabled(config):
        raise ValueError("closed-loop training needs closed_loop.enabled = True")
    cfg = ClosedLoopConfig.from_config(config.closed_loop)
    source = WorldBatchSource(config)
    trainer = trainer or ClosedLoopTrainer(config, cfg.num_scenes, source.batch(0), mesh=mesh)
    val = validation_batches(config) if cfg.val_scenes > 0 else None
    return train_and_evaluate(config, workdir, train_source=source, val_batches=val, num_train=cfg.num_scenes,
                              resume=resume, mesh=mesh, progress=progress, on_step=on_step, trainer=trainer)

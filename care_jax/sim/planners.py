"""Planners for the closed-loop simulator.

A planner is an object with
  * `params`: a pytree passed to the jitted rollout as an argument (None for rule-based planners),
  * `prepare(world) -> aux`: per-scenario precomputation, run once inside the jitted rollout,
  * `plan(params, inputs, world, aux, t, key) -> [F, 3]`: (x, y, yaw) at +0.1 .. +F*0.1 s in the ego
    frame of `inputs` (unbatched ModelInputs from the feature builder at world index t).
Everything runs inside `lax.scan` / `vmap`, so plans must be pure jnp with static shapes.

Planners here: `LogReplayPlanner` (the expert: the log future from inputs.ego_future),
`ConstantVelocityPlanner`, `RuleBasedPlanner` (a simplified PDM-Closed-style IDM planner on the
route centreline, see its docstring) and `LearnedPlanner` (a PlanTF/CARE checkpoint); registered
in `PLANNERS` with `PDMClosedPlanner` (care_jax.sim.pdm_closed). The `Planner` base class lives in
care_jax.sim.base, the route / IDM parts the two rule-based planners share in care_jax.sim.route.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from care_jax import datatypes, geometry, inference
from care_jax import risk as risk_lib
from care_jax.model.planner import best_plan
from care_jax.sim import agents
from care_jax.sim.base import DT, Planner
from care_jax.sim.pdm_closed import PDMClosedPlanner
from care_jax.sim.route import (  # noqa: F401  re-exported: the rule-based planner's parts
    PathFrame,
    PathObstacles,
    RouteAux,
    drivable_contains,
    lead_gap,
    path_frame,
    path_obstacles,
    proposals,
    route_centerline,
)


def _extrapolate(xy, yaw, valid, v0):
    """Fill invalid trailing points of a plan [F, 2]/[F] at constant velocity from the last valid."""
    F = xy.shape[0]
    k = jnp.arange(F)
    n_valid = jnp.sum(valid)
    last = jnp.maximum(n_valid - 1, 0)
    p_last = jnp.where(n_valid > 0, xy[last], jnp.zeros(2))
    p_prev = jnp.where(n_valid > 1, xy[jnp.maximum(last - 1, 0)], jnp.zeros(2))
    y_last = jnp.where(n_valid > 0, yaw[last], 0.0)
    vel = jnp.where(n_valid > 0, (p_last - p_prev) / DT, jnp.stack([v0, 0.0]))
    steps = (k - jnp.where(n_valid > 0, last, -1)).astype(jnp.float32)[:, None]
    fill = p_last + steps * DT * vel
    ok = valid & (k < n_valid)
    return jnp.where(ok[:, None], xy, fill), jnp.where(ok, yaw, y_last)


class LogReplayPlanner(Planner):
    """The expert: the logged future of the ego in the current (simulated) ego frame. Where the
    log ends the plan continues at the last logged velocity. As nuPlan's log-future planner, the
    trajectory starts at the LOGGED current pose, so the tracker corrects the lateral drift."""

    name = "log_replay"

    def start_pose(self, inputs, world, t):
        e = world.ego
        xy = geometry.to_local(e.xy[t], inputs.origin, inputs.angle)
        return jnp.concatenate([xy, geometry.wrap_angle(e.yaw[t] - inputs.angle)[None]]).astype(jnp.float32)

    def plan(self, params, inputs, world, aux, t, key):
        f = inputs.ego_future
        yaw = jnp.arctan2(f[:, 3], f[:, 2])
        xy, yaw = _extrapolate(f[:, :2], yaw, inputs.ego_future_valid, inputs.ego_state[3])
        return jnp.concatenate([xy, yaw[:, None]], -1)


class ConstantVelocityPlanner(Planner):
    """Straight ahead at the current speed."""

    name = "constant_velocity"

    def plan(self, params, inputs, world, aux, t, key):
        tt = DT * jnp.arange(1, self.future_steps + 1, dtype=jnp.float32)
        v = jnp.maximum(inputs.ego_state[3], 0.0)
        return jnp.stack([v * tt, jnp.zeros_like(tt), jnp.zeros_like(tt)], -1)


SELECTIONS = ("logit", "risk", "consensus", "mean")


class LearnedPlanner(Planner):
    """A trained planner: `model.apply({'params': params}, inputs[None], train=False)`, then the mode
    to execute:
      * select="logit" (default, PlanTF and the paper): the highest-probability mode;
      * select="risk": the risk-aware score of training (eq. 13-15) used at inference,
        argmin_k -log p_k + lambda_cvar r_k, with r_k the tail risk of mode k against the model's
        own agent predictions (`risk_cfg`, by default the checkpoint's risk section);
      * select="consensus": the minimum-Bayes-risk mode under the score head's own distribution,
        argmin_k sum_j p_j ADE(mode k, mode j), the mode with the least expected displacement from
        the future the model believes in (robust to a score head near chance);
      * select="mean": the probability-weighted mean of the modes (positions, and the heading of
        the mean (cos, sin)), not one of the modes."""

    def __init__(self, model, params, name: str = "learned", select: str = "logit", risk_cfg=None):
        if select not in SELECTIONS:
            raise ValueError(f"select must be one of {SELECTIONS}, got {select!r}")
        self.model = model
        self.params = params
        self.name = name
        self.select = select
        if select == "risk":
            risk_cfg = risk_lib.RiskConfig.from_config(risk_cfg) if risk_cfg is not None else risk_lib.RiskConfig()
        self.risk_cfg = risk_cfg if select == "risk" else None

    @classmethod
    def from_checkpoint(cls, path, name: str | None = None, select: str = "logit"):
        config, model, params = inference.load_planner(path)
        obj = cls(model, params, name or str(path), select=select,
                  risk_cfg=config.get("risk") if select == "risk" else None)
        obj.config = config
        return obj

    # The weights are an argument of the jitted rollout, not part of the program: two checkpoints of
    # the same architecture (e.g. seeds of one variant) share one compiled rollout.
    def _key(self):
        return (type(self), self.model, self.select, self.risk_cfg)

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, LearnedPlanner) and self._key() == other._key()

    def plan(self, params, inputs, world, aux, t, key):
        batched = jax.tree_util.tree_map(lambda x: x[None], inputs)
        out = self.model.apply({"params": params}, batched, train=False)
        if self.select == "logit":
            return best_plan(out)[0]
        if self.select == "consensus":
            return consensus_plan(out)[0]
        if self.select == "mean":
            return mean_plan(out)[0]
        return risk_aware_plan(out, batched, self.risk_cfg)[0]


def consensus_mode(traj_xy: jax.Array, logits: jax.Array) -> jax.Array:
    """[B] argmin_k sum_j p_j ADE(k, j) of modes traj_xy [B, M, F, 2] with probabilities softmax(logits)."""
    d = jnp.linalg.norm(traj_xy[:, :, None] - traj_xy[:, None, :], axis=-1).mean(-1)  # [B, M, M]
    expected = jnp.einsum("bkj,bj->bk", d, jax.nn.softmax(logits, axis=-1))
    return jnp.argmin(expected, axis=-1)


def mode_plan(out, k: jax.Array) -> jax.Array:
    """[B, F, 3] plan of mode k [B] (best_plan with the choice made elsewhere)."""
    return best_plan(out.replace(logits=jax.nn.one_hot(k, out.logits.shape[-1])))


def consensus_plan(out) -> jax.Array:
    """[B, F, 3] plan of the consensus mode (LearnedPlanner, select="consensus")."""
    return mode_plan(out, consensus_mode(out.trajectory[..., :2], out.logits))


def mean_plan(out) -> jax.Array:
    """[B, F, 3] probability-weighted mean of the modes (LearnedPlanner, select="mean")."""
    p = jax.nn.softmax(out.logits, axis=-1)
    m = jnp.einsum("bm,bmfc->bfc", p, out.trajectory)
    return jnp.concatenate([m[..., :2], jnp.arctan2(m[..., 3], m[..., 2])[..., None]], axis=-1)


def risk_aware_plan(out, inputs: datatypes.ModelInputs, risk_cfg) -> jax.Array:
    """[B, F, 3] plan of the mode argmin_k -log p_k + lambda_cvar r_k (eq. 13-15), r_k = tail risk
    of mode k against the predicted agents (as in training, care_jax.training.losses)."""
    r = risk_lib.plan_tail_risk(out.trajectory, out.agent_pred, inputs, risk_cfg)
    return mode_plan(out, risk_lib.risk_aware_mode(out.logits, r, risk_cfg.lambda_cvar))


# ----------------------------------------------------------------------------------------------
# Rule-based planner (PDM-Closed style, simplified; `pdm_closed` is the full one)
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RuleBasedConfig:
    speed_fractions: tuple = (0.2, 0.4, 0.6, 0.8, 1.0)
    lateral_offsets: tuple = (0.0, 1.0, -1.0)
    fallback_speed: float = 15.0
    min_gap: float = 1.0
    headway: float = 1.5
    accel_max: float = 1.5
    decel_max: float = 3.0
    exponent: float = 10.0
    proposal_steps: int = 40  # scored horizon (4 s)
    score_every: int = 4  # score collisions every k steps
    centerline_points: int = 120
    brake_decel: float = 3.0

    @property
    def idm(self) -> agents.IDMConfig:
        """The proposals' IDM parameters (PDM's, not the reactive agents' defaults)."""
        return agents.IDMConfig(min_gap=self.min_gap, headway=self.headway, accel_max=self.accel_max,
                                decel_max=self.decel_max, exponent=self.exponent, dt=DT)


def score_proposals(cfg: RuleBasedConfig, pts, head, prog, path: PathFrame, obs: PathObstacles,
                    inputs: datatypes.ModelInputs, world: datatypes.World, aux: RouteAux, ego_len, ego_wid, r2c):
    """(score [P], ok [P]): no collision with the constant-velocity agents every `score_every` steps
    x drivable at the middle and end of the horizon x progress relative to the best safe proposal."""
    ks = jnp.arange(cfg.score_every - 1, cfg.proposal_steps, cfg.score_every)  # 0.4 s .. 4 s
    e_c = geometry.box_center(pts[:, ks], head[:, ks], r2c)  # [P, K, 2]
    tk = (ks + 1) * DT
    f_xy = obs.xy[None] + tk[:, None, None] * obs.vel[None]  # [K, N, 2]
    hit = geometry.box_overlap(e_c[:, :, None], head[:, ks][:, :, None], ego_len, ego_wid,
                               f_xy[None], obs.yaw, obs.shape[:, 1], obs.shape[:, 0])  # [P, K, N]
    collide = jnp.any(hit & obs.ok[None, None], axis=(1, 2))
    kd = jnp.array([cfg.proposal_steps // 2 - 1, cfg.proposal_steps - 1])
    corners = geometry.box_corners(geometry.box_center(pts[:, kd], head[:, kd], r2c), head[:, kd], ego_len,
                                   ego_wid)  # [P, 2, 4, 2]
    corners_w = geometry.to_world(corners, inputs.origin, inputs.angle)
    inside = drivable_contains(world, corners_w)
    drivable = jnp.all(inside, axis=(1, 2)) | ~aux.ok
    progress = prog[:, cfg.proposal_steps - 1] - path.s_ego
    ok = ~collide & drivable
    best_prog = jnp.max(jnp.where(ok, progress, 0.0))
    ep = jnp.where(best_prog > 0.1, progress / jnp.maximum(best_prog, 0.1), 1.0)
    return jnp.where(ok, ep, 0.0), ok


def brake_plan(cfg: RuleBasedConfig, path: PathFrame, F: int) -> jax.Array:
    """The fallback [F, 3]: brake to a stop at `brake_decel` along the centreline."""
    tt = DT * jnp.arange(1, F + 1)
    v0 = path.v0
    stop_t = v0 / cfg.brake_decel
    d = jnp.where(tt < stop_t, v0 * tt - 0.5 * cfg.brake_decel * tt ** 2, 0.5 * v0 * stop_t)
    bp, bh = geometry.interpolate_polyline(path.center, path.valid, path.s_ego + d)
    return jnp.concatenate([bp, bh[:, None]], -1)


class RuleBasedPlanner(Planner):
    """PDM-Closed-style planner (Dauner et al., "Parting with Misconceptions about Learning-based
    Vehicle Motion Planning", 2023), simplified:

    * path: the route centreline (concatenated route lanes), shifted by 0 / +-1 m;
    * 15 proposals = 3 paths x IDM at 5 fractions of the current lane's speed limit (PDM's IDM:
      s0 1 m, T 1.5 s, a 1.5, b 3, exponent 10; `care_jax.sim.agents.idm_accel`); leads = agents
      forecast at constant velocity (in the path's Frenet frame) whose box reaches into the ego's
      corridor, and the start of any red-light route lane;
    * scoring over 4 s: no collision (ego box vs constant-velocity agent boxes, every 0.4 s) x
      drivable (box corners inside some lane or drivable polygon at 2 s and 4 s) x progress
      relative to the best proposal; ties go to the first (centreline, slowest);
    * if every proposal collides: brake to a stop at `brake_decel` along the centreline.
    The ego box is the inputs' (width, length), its centre `world.ego.rear_to_center` ahead of the
    rear axle. Not modelled: LQR-simulation of the proposals (scored on the IDM poses directly),
    TTC and comfort terms, PDM's route correction (the route comes from the world).
    """

    name = "rule_based"

    def __init__(self, cfg: RuleBasedConfig = RuleBasedConfig()):
        self.cfg = cfg

    def prepare(self, world):
        return route_centerline(world, self.cfg.centerline_points)

    def plan(self, params, inputs, world, aux: RouteAux, t, key):
        c, F = self.cfg, self.future_steps
        ego_len, ego_wid = inputs.ego_shape[1], inputs.ego_shape[0]
        r2c = world.ego.rear_to_center
        path = path_frame(inputs, aux, c.speed_fractions, c.fallback_speed)
        obs = path_obstacles(inputs, world, aux, path, t)
        pts, head, prog = proposals(c.idm, c.lateral_offsets, path, obs, ego_len, ego_wid, r2c, F)
        score, ok = score_proposals(c, pts, head, prog, path, obs, inputs, world, aux, ego_len, ego_wid, r2c)
        b = jnp.argmax(score)
        plan = jnp.concatenate([pts[b], head[b][:, None]], -1)
        return jnp.where(jnp.any(ok), plan, brake_plan(c, path, F))


PLANNERS = {
    "log_replay": LogReplayPlanner,
    "constant_velocity": ConstantVelocityPlanner,
    "rule_based": RuleBasedPlanner,
    "pdm_closed": PDMClosedPlanner,
}


def make_planner(name: str) -> Planner:
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; expected one of {sorted(PLANNERS)}")
    return PLANNERS[name]()

"""Planners for the closed-loop simulator.

A planner is an object with
  * `params`: a pytree passed to the jitted rollout as an argument (None for rule-based planners),
  * `prepare(world) -> aux`: per-scenario precomputation, run once inside the jitted rollout,
  * `plan(params, inputs, world, aux, t, key) -> [F, 3]`: (x, y, yaw) at +0.1 .. +F*0.1 s in the ego
    frame of `inputs` (unbatched ModelInputs from the feature builder at world index t).
Everything runs inside `lax.scan` / `vmap`, so plans must be pure jnp with static shapes.

Planners here: `LogReplayPlanner` (the expert: the log future from inputs.ego_future),
`ConstantVelocityPlanner`, `RuleBasedPlanner` (a PDM-Closed-style IDM planner on the route
centreline, see its docstring) and `LearnedPlanner` (a PlanTF/CARE checkpoint).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from care_jax import datatypes, geometry, inference
from care_jax import risk as risk_lib
from care_jax.model.planner import best_plan
from care_jax.sim import agents

DT = 0.1


class Planner:
    name: str = "planner"
    params: Any = None
    future_steps: int = 80

    def prepare(self, world: datatypes.World):
        return ()

    def plan(self, params, inputs: datatypes.ModelInputs, world: datatypes.World, aux, t, key) -> jax.Array:
        raise NotImplementedError

    def start_pose(self, inputs: datatypes.ModelInputs, world: datatypes.World, t) -> jax.Array:
        """The trajectory's pose at the current time (ego frame) given to the tracker: the
        current pose itself (zeros) for every planner but log replay."""
        return jnp.zeros((3,), jnp.float32)

    # Planners are static arguments of jitted functions: hash by identity.
    def __hash__(self):
        return id(self)

    def __eq__(self, other):
        return self is other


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


SELECTIONS = ("logit", "risk")


class LearnedPlanner(Planner):
    """A trained planner: `model.apply({'params': params}, inputs[None], train=False)`, then the mode
    to execute:
      * select="logit" (default, PlanTF and the paper): the highest-probability mode;
      * select="risk": the risk-aware score of training (eq. 13-15) used at inference,
        argmin_k -log p_k + lambda_cvar r_k, with r_k the tail risk of mode k against the model's
        own agent predictions (`risk_cfg`, by default the checkpoint's risk section)."""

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
        return risk_aware_plan(out, batched, self.risk_cfg)[0]


def risk_aware_plan(out, inputs: datatypes.ModelInputs, risk_cfg) -> jax.Array:
    """[B, F, 3] plan of the mode argmin_k -log p_k + lambda_cvar r_k (eq. 13-15), r_k = tail risk
    of mode k against the predicted agents (as in training, care_jax.training.losses)."""
    r = risk_lib.plan_tail_risk(out.trajectory, out.agent_pred, inputs, risk_cfg)
    k = risk_lib.risk_aware_mode(out.logits, r, risk_cfg.lambda_cvar)
    return best_plan(out.replace(logits=jax.nn.one_hot(k, out.logits.shape[-1])))


# ----------------------------------------------------------------------------------------------
# Rule-based planner (PDM-Closed style)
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


@struct.dataclass
class RouteAux:
    center: jax.Array  # [C, 2] route centreline, world frame
    limit: jax.Array  # [C] speed limit near each point (0 where unknown)
    lane_start_s: jax.Array  # [R] arc length where each route lane starts
    route_lanes: jax.Array  # [R]
    route_valid: jax.Array  # [R]
    ok: jax.Array  # [] a route centreline exists


def route_centerline(world: datatypes.World, num_points: int = 120):
    """Concatenated centrelines of the route lanes, resampled to num_points; per-point speed limit;
    arc length of each route lane's start."""
    ln, rt = world.lanes, world.route
    lanes = jnp.clip(rt.lanes, 0, None)
    pts = ln.centerline[lanes]  # [R, P, 2]
    pv = ln.point_valid[lanes] & rt.valid[:, None]
    R, P = pv.shape
    flat, fv = pts.reshape(R * P, 2), pv.reshape(R * P)
    order = jnp.argsort(~fv, stable=True)  # valid points first, in route order
    flat, fv = flat[order], fv[order]
    lane_of = (jnp.arange(R * P) // P)[order]
    cum = geometry.polyline_lengths(flat, fv)
    center, ok = geometry.resample_polyline(flat, fv, num_points)
    # per resampled point: the speed limit of the lane it came from
    total = jnp.max(jnp.where(fv, cum, 0.0))
    s_res = jnp.linspace(0.0, 1.0, num_points) * total
    cum_m = jnp.where(fv, cum, total + 1.0 + jnp.arange(R * P))
    idx = jnp.clip(jnp.searchsorted(cum_m, s_res, side="right") - 1, 0, R * P - 1)
    lane_idx = lanes[lane_of[idx]]
    limit = jnp.where(ln.has_speed_limit[lane_idx], ln.speed_limit[lane_idx], 0.0)
    first = jnp.argmax((lane_of[:, None] == jnp.arange(R)[None]) & fv[:, None], axis=0)  # [R]
    lane_start_s = cum[first]
    return RouteAux(center=center, limit=limit, lane_start_s=lane_start_s, route_lanes=rt.lanes,
                    route_valid=rt.valid, ok=ok & jnp.any(rt.valid))


@struct.dataclass
class PathFrame:
    """The route centreline in the ego frame of the current inputs, and the ego on it."""

    center: jax.Array  # [C, 2] (a straight line ahead where the world has no route)
    valid: jax.Array  # [C] all True
    s_ego: jax.Array  # [] arc length of the ego's projection
    v0: jax.Array  # [] current speed (>= 0)
    targets: jax.Array  # [V] IDM target speeds: fractions of the current lane's speed limit


@struct.dataclass
class PathObstacles:
    """Agents at "now" in the path's Frenet frame (forecast at constant velocity) and red lights."""

    xy: jax.Array  # [N, 2] ego frame
    vel: jax.Array  # [N, 2]
    yaw: jax.Array  # [N]
    shape: jax.Array  # [N, 2] (width, length)
    ok: jax.Array  # [N]
    s: jax.Array  # [N] arc length
    lat: jax.Array  # [N] lateral offset
    vs: jax.Array  # [N] speed along the path
    vl: jax.Array  # [N] speed across the path
    along: jax.Array  # [N] half extent along the path
    across: jax.Array  # [N] half extent across the path
    red: jax.Array  # [R] route lane has a red light now
    red_s: jax.Array  # [R] arc length of that lane's start (inf where not red)


def path_frame(cfg: RuleBasedConfig, inputs: datatypes.ModelInputs, aux: RouteAux) -> PathFrame:
    """The route centreline in the current ego frame, the ego's progress on it and the IDM targets."""
    C = aux.center.shape[0]
    cvalid = jnp.ones((C,), bool)
    center = geometry.to_local(aux.center, inputs.origin, inputs.angle)
    straight = jnp.stack([jnp.linspace(-10.0, 200.0, C), jnp.zeros(C)], -1)
    center = jnp.where(aux.ok, center, straight)
    cum = geometry.polyline_lengths(center, cvalid)
    _, s_ego, _, _ = geometry.project_to_polyline(jnp.zeros(2), center, cvalid)
    i_ego = jnp.clip(jnp.searchsorted(cum, s_ego), 0, C - 1)
    limit = jnp.where(aux.ok & (aux.limit[i_ego] > 0), aux.limit[i_ego], cfg.fallback_speed)
    targets = limit * jnp.asarray(cfg.speed_fractions, jnp.float32)
    return PathFrame(center=center, valid=cvalid, s_ego=s_ego, v0=jnp.maximum(inputs.ego_state[3], 0.0),
                     targets=targets)


def path_obstacles(inputs: datatypes.ModelInputs, world: datatypes.World, aux: RouteAux, path: PathFrame,
                   t) -> PathObstacles:
    """The agents of the inputs at "now" projected onto the path, and the route's red lights at t."""
    a_xy = inputs.agent_xy[:, -1]
    a_vel = inputs.agent_vel[:, -1]
    a_yaw = inputs.agent_yaw[:, -1]
    a_shape = inputs.agent_shape[:, -1]
    _, a_s, a_head, a_lat = jax.vmap(lambda p: geometry.project_to_polyline(p, path.center, path.valid))(a_xy)
    tang = jnp.stack([jnp.cos(a_head), jnp.sin(a_head)], -1)
    norm = jnp.stack([-jnp.sin(a_head), jnp.cos(a_head)], -1)
    rel = a_yaw - a_head
    along = 0.5 * a_shape[:, 1] * jnp.abs(jnp.cos(rel)) + 0.5 * a_shape[:, 0] * jnp.abs(jnp.sin(rel))
    across = 0.5 * a_shape[:, 1] * jnp.abs(jnp.sin(rel)) + 0.5 * a_shape[:, 0] * jnp.abs(jnp.cos(rel))
    # red lights on the route: a standing obstacle at the start of the lane
    tl = world.lanes.tl_state[jnp.clip(aux.route_lanes, 0, None), t]
    red = aux.route_valid & (tl == datatypes.TL_RED) & aux.ok
    red_s = jnp.where(red, aux.lane_start_s, jnp.inf)  # arc lengths are frame-independent
    return PathObstacles(xy=a_xy, vel=a_vel, yaw=a_yaw, shape=a_shape, ok=inputs.agent_valid[:, -1], s=a_s,
                         lat=a_lat, vs=jnp.sum(a_vel * tang, -1), vl=jnp.sum(a_vel * norm, -1), along=along,
                         across=across, red=red, red_s=red_s)


def lead_gap(obs: PathObstacles, s, k, off, ego_len, ego_wid, r2c):
    """(gap, lead speed) [V] for an ego rear axle at progress s [V] on the path offset `off`, k
    steps ahead: the nearest agent whose forecast box reaches into the ego's corridor ahead, or a
    red-light lane start (gap 1e4 and speed 0 where none)."""
    tk = k * DT
    sj = obs.s + obs.vs * tk
    lj = obs.lat + obs.vl * tk
    front = s + r2c + 0.5 * ego_len
    on = (obs.ok & (jnp.abs(lj - off) < 0.5 * ego_wid + obs.across))[None] & (sj[None] > (s + r2c)[:, None])
    gap_a = jnp.where(on, sj[None] - obs.along[None] - front[:, None], jnp.inf)  # [V, N]
    gap_r = jnp.where(obs.red[None] & (obs.red_s[None] > front[:, None] - 0.5), obs.red_s[None] - front[:, None],
                      jnp.inf)
    gaps = jnp.concatenate([gap_a, gap_r], 1)
    vls = jnp.concatenate([jnp.broadcast_to(obs.vs, gap_a.shape), jnp.zeros(gap_r.shape)], 1)
    j = jnp.argmin(gaps, 1)
    g = jnp.take_along_axis(gaps, j[:, None], 1)[:, 0]
    vl = jnp.take_along_axis(vls, j[:, None], 1)[:, 0]
    return jnp.where(jnp.isfinite(g), g, 1e4), jnp.where(jnp.isfinite(g), vl, 0.0)


def proposals(cfg: RuleBasedConfig, path: PathFrame, obs: PathObstacles, ego_len, ego_wid, r2c, F: int):
    """The O x V proposals: IDM along each lateral offset of the path at each target speed.
    Returns (rear-axle points [O*V, F, 2], headings [O*V, F], progress [O*V, F])."""
    idm = cfg.idm

    def idm_path(off):
        def step(carry, k):
            s, v = carry
            gap, vl = lead_gap(obs, s, k, off, ego_len, ego_wid, r2c)
            acc = agents.idm_accel(v, path.targets, gap, vl, idm)
            s_new = s + v * DT
            v_new = jnp.maximum(v + acc * DT, 0.0)
            return (s_new, v_new), s_new

        V = path.targets.shape[0]
        _, s_traj = jax.lax.scan(step, (jnp.full((V,), path.s_ego), jnp.full((V,), path.v0)), jnp.arange(F))
        return s_traj.T  # [V, F]

    offsets = jnp.asarray(cfg.lateral_offsets, jnp.float32)  # [O]
    s_all = jax.vmap(idm_path)(offsets)  # [O, V, F]
    pts, head = geometry.interpolate_polyline(path.center, path.valid, s_all)  # [O, V, F, 2], [O, V, F]
    nrm = jnp.stack([-jnp.sin(head), jnp.cos(head)], -1)
    pts = pts + offsets[:, None, None, None] * nrm
    O, V = offsets.shape[0], path.targets.shape[0]
    return pts.reshape(O * V, F, 2), head.reshape(O * V, F), s_all.reshape(O * V, F)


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
        path = path_frame(c, inputs, aux)
        obs = path_obstacles(inputs, world, aux, path, t)
        pts, head, prog = proposals(c, path, obs, ego_len, ego_wid, r2c, F)
        score, ok = score_proposals(c, pts, head, prog, path, obs, inputs, world, aux, ego_len, ego_wid, r2c)
        b = jnp.argmax(score)
        plan = jnp.concatenate([pts[b], head[b][:, None]], -1)
        return jnp.where(jnp.any(ok), plan, brake_plan(c, path, F))


def drivable_contains(world: datatypes.World, points: jax.Array) -> jax.Array:
    """points [..., 2] (world frame) inside some lane polygon or drivable polygon -> [...] bool."""
    ln = world.lanes
    poly = jnp.concatenate([ln.left, ln.right[:, ::-1]], 1)  # [L, 2P, 2]
    pv = jnp.concatenate([ln.point_valid, ln.point_valid[:, ::-1]], 1) & ln.valid[:, None]
    # make valid vertices a prefix (the right boundary is reversed)
    order = jnp.argsort(~pv, axis=1, stable=True)
    poly = jnp.take_along_axis(poly, order[..., None], 1)
    pv = jnp.take_along_axis(pv, order, 1)
    flat = points.reshape(-1, 2)
    in_lane = jax.vmap(lambda q, m: geometry.point_in_polygon(flat, q, m))(poly, pv)  # [L, M]
    dr = world.drivable
    in_dr = jax.vmap(lambda q, m: geometry.point_in_polygon(flat, q, m))(dr.polygon, dr.point_valid & dr.valid[:, None])
    inside = jnp.any(in_lane & ln.valid[:, None], 0) | jnp.any(in_dr & dr.valid[:, None], 0)
    return inside.reshape(points.shape[:-1])


PLANNERS = {
    "log_replay": LogReplayPlanner,
    "constant_velocity": ConstantVelocityPlanner,
    "rule_based": RuleBasedPlanner,
}


def make_planner(name: str) -> Planner:
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; expected one of {sorted(PLANNERS)}")
    return PLANNERS[name]()

"""Other road users in the closed-loop simulation.

* Non-reactive (NR-CLS): every track is replayed from the log (`log_replay`).
* Reactive (R-CLS), after nuPlan's `IDMAgents` (research/nuplan.md §4.3): the VEHICLES present at the
  simulation start are driven by the Intelligent Driver Model along their own logged path;
  pedestrians, static objects and (by default) bicycles are replayed open-loop; vehicles that
  appear later in the log never appear (as in nuPlan).

IDM (nuPlan's parameters): target speed = speed limit of the lane nearest the agent's start
(10 m/s where unknown), s0 = 1 m, T = 1.5 s, a = 1 m/s^2, b = 2 m/s^2, delta = 4:

    s*    = s0 + v T + v (v - v_lead) / (2 sqrt(a b))
    s     = max(gap, s0)
    dv/dt = clip(a [1 - (v/v0)^delta - (s*/s)^2], -b, a);  progress += v dt; v = max(v + dv/dt dt, 0)

Lead search: the agent's path ahead (`lookahead` metres, sampled at `lookahead_points` points) is
tested against every other agent's current box AND the ego box: an object is on the path when
its centre projects ahead of the agent and its box reaches within half the agent's width of the
path; the gap is the distance along the path between the facing box edges, the lead speed its
velocity along the path. With no lead, the end of the path acts as a standing obstacle once it is
within the lookahead (nuPlan: gap = remaining path - length/2, v_lead = 0; its paths are long lane
routes, ours are logs, hence the lookahead limit). The path is the logged centre track from the start
onward, extended along the final heading by `extension_s` seconds of the final logged speed (so a
moving car does not brake for the end of its log, and a parked car stays parked). Agents farther
than `radius` from the ego centre are removed for the rest of the rollout, as in nuPlan.

Difference from nuPlan: nuPlan snaps agents to a lane-graph route (so parked cars may start to
drive); we follow the logged path, so agents keep their logged lateral behaviour (lane changes,
turns) and only their speed profile reacts.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from care_jax import geometry as G
from care_jax import world as W


@dataclasses.dataclass(frozen=True)
class IDMConfig:
    target_velocity: float = 10.0  # m/s, where the lane has no speed limit
    min_gap: float = 1.0  # s0, m
    headway: float = 1.5  # T, s
    accel_max: float = 1.0  # a, m/s^2
    decel_max: float = 2.0  # b, m/s^2
    exponent: float = 4.0  # delta
    radius: float = 100.0  # m, agents farther from the ego centre are removed
    lookahead: float = 60.0  # m of path searched for a lead
    lookahead_points: int = 16
    extension_s: float = 10.0  # path extension beyond the log, in seconds of the final speed
    lane_snap_distance: float = 5.0  # m, lane used for the speed limit must be this close
    replay_bicycles: bool = True  # nuPlan drops bicycles in R-CLS; we replay them by default
    dt: float = 0.1


@struct.dataclass
class AgentPaths:
    xy: jax.Array  # [A, P, 2] logged centres from the start on, forward-filled, + extension point
    yaw: jax.Array  # [A, P] unwrapped logged headings
    cum: jax.Array  # [A, P] cumulative arc length
    target_speed: jax.Array  # [A]
    length: jax.Array  # [A] box size at the start
    width: jax.Array  # [A]
    controlled: jax.Array  # [A] bool: IDM agent (vehicle valid at the start)


@struct.dataclass
class IDMState:
    s: jax.Array  # [A] progress along the path, m
    v: jax.Array  # [A] speed, m/s
    alive: jax.Array  # [A] bool


@struct.dataclass
class AgentFrame:
    """Agents at one step (the format written into the simulated world and the SimLog)."""

    xy: jax.Array  # [A, 2]
    yaw: jax.Array  # [A]
    vel: jax.Array  # [A, 2]
    valid: jax.Array  # [A]


def log_replay(world: W.World, t) -> AgentFrame:
    a = world.agents
    valid = a.valid[:, t] & (t < world.num_valid_steps)
    return AgentFrame(xy=a.xy[:, t], yaw=a.yaw[:, t], vel=a.vel[:, t], valid=valid)


def idm_accel(v, v0, gap, v_lead, cfg: IDMConfig = IDMConfig()):
    """IDM acceleration (clipped to [-decel_max, accel_max])."""
    s_star = cfg.min_gap + v * cfg.headway + v * (v - v_lead) / (2.0 * jnp.sqrt(cfg.accel_max * cfg.decel_max))
    s = jnp.maximum(gap, cfg.min_gap)
    v0 = jnp.maximum(v0, 1e-3)
    acc = cfg.accel_max * (1.0 - (jnp.maximum(v, 0.0) / v0) ** cfg.exponent - (s_star / s) ** 2)
    return jnp.clip(acc, -cfg.decel_max, cfg.accel_max)


def _forward_fill(x, valid):
    """Forward-fill along axis 0 of x [P, ...] where valid [P] (first entry assumed valid)."""
    idx = jnp.where(valid, jnp.arange(valid.shape[0]), 0)
    idx = jax.lax.cummax(idx, axis=0)
    return x[idx]


def _lane_speed_limit(world: W.World, xy, cfg: IDMConfig):
    """Speed limit of the lane nearest to xy (cfg.target_velocity if none / unknown)."""
    ln = world.lanes
    d = jnp.linalg.norm(ln.centerline - xy, axis=-1)  # [L, P]
    d = jnp.where(ln.point_valid & ln.valid[:, None], d, jnp.inf).min(-1)
    i = jnp.argmin(d)
    ok = (d[i] < cfg.lane_snap_distance) & ln.has_speed_limit[i] & (ln.speed_limit[i] > 0)
    return jnp.where(ok, ln.speed_limit[i], cfg.target_velocity)


def idm_init(world: W.World, t0: int, cfg: IDMConfig = IDMConfig()):
    """Paths and initial IDM state of the vehicles present at world index t0 (static int)."""
    a = world.agents
    T = a.xy.shape[1]
    steps = jnp.arange(t0, T)
    valid = a.valid[:, t0:] & (steps < world.num_valid_steps)[None]  # [A, P-1]
    xy = jax.vmap(_forward_fill)(a.xy[:, t0:], valid)
    yaw = jax.vmap(_forward_fill)(a.yaw[:, t0:], valid)
    vel = jax.vmap(_forward_fill)(a.vel[:, t0:], valid)
    yaw = jnp.unwrap(yaw, axis=1)
    ext = cfg.extension_s * jnp.linalg.norm(vel[:, -1], axis=-1)
    last = xy[:, -1] + ext[:, None] * jnp.stack([jnp.cos(yaw[:, -1]), jnp.sin(yaw[:, -1])], -1)
    xy = jnp.concatenate([xy, last[:, None]], 1)
    yaw = jnp.concatenate([yaw, yaw[:, -1:]], 1)
    cum = G.polyline_lengths(xy, jnp.ones(xy.shape[:2], bool))
    controlled = (a.type == W.VEHICLE) & a.valid[:, t0]
    target = jax.vmap(lambda p: _lane_speed_limit(world, p, cfg))(a.xy[:, t0])
    paths = AgentPaths(xy=xy, yaw=yaw, cum=cum, target_speed=target, length=a.length[:, t0], width=a.width[:, t0],
                       controlled=controlled)
    state = IDMState(s=jnp.zeros(a.type.shape, jnp.float32), v=jnp.linalg.norm(a.vel[:, t0], axis=-1), alive=controlled)
    return paths, state


def _interp(cum, values, s):
    """Linear interpolation of values [P, ...] at arc length s [...] along cum [P]."""
    P = cum.shape[0]
    idx = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, P - 2)
    c0, c1 = cum[idx], cum[idx + 1]
    w = jnp.clip((s - c0) / jnp.maximum(c1 - c0, 1e-6), 0.0, 1.0)
    w = w.reshape(w.shape + (1,) * (values.ndim - 1))
    return values[idx] * (1.0 - w) + values[idx + 1] * w


def idm_pose(paths: AgentPaths, state: IDMState):
    """Centre [A, 2], heading [A] and world velocity [A, 2] of the IDM agents."""
    xy = jax.vmap(_interp)(paths.cum, paths.xy, state.s)
    yaw = jax.vmap(_interp)(paths.cum, paths.yaw, state.s)
    vel = state.v[:, None] * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)
    return xy, G.wrap_angle(yaw), vel


def agent_sizes(world: W.World, paths: AgentPaths, t):
    """Box (length, width) [A] at step t: the start size for IDM agents, the logged one otherwise."""
    a = world.agents
    return (jnp.where(paths.controlled, paths.length, a.length[:, t]),
            jnp.where(paths.controlled, paths.width, a.width[:, t]))


def reactive_frame(world: W.World, paths: AgentPaths, state: IDMState, t, cfg: IDMConfig = IDMConfig()) -> AgentFrame:
    """IDM vehicles where controlled, open-loop replay for the other (non-vehicle) types."""
    log = log_replay(world, t)
    xy, yaw, vel = idm_pose(paths, state)
    ctrl = paths.controlled
    open_loop = world.agents.type != W.VEHICLE
    if not cfg.replay_bicycles:
        open_loop = open_loop & (world.agents.type != W.BICYCLE)
    valid = jnp.where(ctrl, state.alive & (t < world.num_valid_steps), open_loop & log.valid)
    c2 = ctrl[:, None]
    return AgentFrame(xy=jnp.where(c2, xy, log.xy), yaw=jnp.where(ctrl, yaw, log.yaw), vel=jnp.where(c2, vel, log.vel),
                      valid=valid)


def _extent(length, width, rel_yaw):
    """Half extents of a box along (cos rel, sin rel) direction and its normal."""
    c, s = jnp.abs(jnp.cos(rel_yaw)), jnp.abs(jnp.sin(rel_yaw))
    along = 0.5 * length * c + 0.5 * width * s
    normal = 0.5 * length * s + 0.5 * width * c
    return along, normal


def find_leads(paths: AgentPaths, state: IDMState, frame: AgentFrame, agent_len, agent_wid,
               ego_center, ego_yaw, ego_vel, ego_length, ego_width, cfg: IDMConfig = IDMConfig()):
    """Gap [A] and lead speed [A] for every agent along its path (no lead: end of path, speed 0)."""
    K = cfg.lookahead_points
    ds = jnp.linspace(0.0, cfg.lookahead, K)
    total = paths.cum[:, -1]
    s_look = jnp.minimum(state.s[:, None] + ds[None], total[:, None])  # [A, K]
    look = jax.vmap(_interp)(paths.cum, paths.xy, s_look)  # [A, K, 2]
    # the objects: every agent (current frame) and the ego
    o_xy = jnp.concatenate([frame.xy, ego_center[None]], 0)  # [A+1, 2]
    o_yaw = jnp.concatenate([frame.yaw, ego_yaw[None]], 0)
    o_vel = jnp.concatenate([frame.vel, ego_vel[None]], 0)
    o_len = jnp.concatenate([agent_len, ego_length[None]], 0)
    o_wid = jnp.concatenate([agent_wid, ego_width[None]], 0)
    A = frame.xy.shape[0]
    o_ok = jnp.concatenate([frame.valid, jnp.ones((1,), bool)], 0)
    not_self = jnp.arange(A)[:, None] != jnp.arange(A + 1)[None, :]
    look_ok = jnp.ones((K,), bool)

    def per_agent(poly):
        return jax.vmap(lambda p: G.project_to_polyline(p, poly, look_ok))(o_xy)

    dist, s_proj, heading, lateral = jax.vmap(per_agent)(look)  # [A, A+1]
    along, normal = _extent(o_len[None], o_wid[None], o_yaw[None] - heading)
    on_path = (jnp.abs(lateral) <= 0.5 * paths.width[:, None] + normal) & (s_proj > 1e-3)
    on_path = on_path & o_ok[None] & not_self & (s_proj < cfg.lookahead - 1e-3)
    gap = s_proj - 0.5 * paths.length[:, None] - along
    gap = jnp.where(on_path, gap, jnp.inf)
    j = jnp.argmin(gap, axis=1)
    lead_gap = jnp.take_along_axis(gap, j[:, None], 1)[:, 0]
    h = jnp.take_along_axis(heading, j[:, None], 1)[:, 0]
    lead_v = jnp.sum(o_vel[j] * jnp.stack([jnp.cos(h), jnp.sin(h)], -1), -1)
    has = jnp.isfinite(lead_gap)
    remaining = total - state.s
    end_gap = jnp.where(remaining < cfg.lookahead, remaining - 0.5 * paths.length, 1e6)
    return jnp.where(has, lead_gap, end_gap), jnp.where(has, lead_v, 0.0)


def idm_step(paths: AgentPaths, state: IDMState, frame: AgentFrame, agent_len, agent_wid, ego_center, ego_yaw,
             ego_vel, ego_length, ego_width, cfg: IDMConfig = IDMConfig()) -> IDMState:
    """Advance the IDM agents by one step given the current frame (all agents, with their box sizes
    agent_len/agent_wid [A]) and the ego box (centre, heading, velocity, length, width)."""
    gap, v_lead = find_leads(paths, state, frame, agent_len, agent_wid, ego_center, ego_yaw, ego_vel,
                             ego_length, ego_width, cfg)
    acc = idm_accel(state.v, paths.target_speed, gap, v_lead, cfg)
    s = jnp.minimum(state.s + cfg.dt * state.v, paths.cum[:, -1])
    v = jnp.maximum(state.v + cfg.dt * acc, 0.0)
    far = jnp.linalg.norm(frame.xy - ego_center, axis=-1) > cfg.radius
    alive = state.alive & ~far
    return IDMState(s=s, v=v, alive=alive)

"""nuPlan's two-stage controller, first stage: the LQR trajectory tracker.

Given the ego state and a planned trajectory (poses every dt, starting at the planning time), it
returns (acceleration, steering-rate) commands for the kinematic bicycle (care_jax.sim.dynamics).
Follows nuplan-devkit's `LQRTracker` (nuplan/planning/simulation/controller/tracker/lqr.py):

* reference profiles: velocity/acceleration from a regularised least-squares fit to the pose
  displacements (jerk penalty), curvature/curvature-rate from a second fit to the heading
  displacements (curvature-rate penalty, tiny initial-curvature penalty);
* longitudinal: one-step LQR on v with A = 1, B = horizon*dt towards the reference velocity at
  +horizon*dt;
* lateral: one-step LQR on [lateral error, heading error, steering angle] through the 10-step
  linear time-varying model e' = v psi_e, psi_e' = v (delta/L - kappa), delta' = u;
* stopping: when both the reference and the current speed are <= stopping_velocity,
  a = -k (v - v_ref) and zero steering rate.

Difference from nuPlan, on purpose: the least-squares fits use the first `fit_steps` poses of the
plan (default 20 = 2 s) instead of all 80, so each fit is a 20x20 solve instead of an 80x80
pseudo-inverse. The tracker only reads the profiles over the first horizon (1 s) and the jerk
penalty is tiny, so the result is nearly identical (tests/test_controller.py measures it).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from care_jax import geometry
from care_jax.sim.dynamics import EgoState


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    dt: float = 0.1
    tracking_horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_proportional_gain: float = 0.5
    stopping_velocity: float = 0.2
    fit_steps: int = 20  # poses used by the least-squares fits (nuPlan: the whole plan)


def _lower_mask(n: int) -> jax.Array:
    """[n, n-1] with entry (i, j) = 1 where j < i."""
    i = jnp.arange(n)[:, None]
    j = jnp.arange(n - 1)[None, :]
    return (j < i).astype(jnp.float32)


def fit_velocity_profile(poses: jax.Array, dt: float, jerk_penalty: float):
    """poses [N+1, 3] (x, y, yaw) every dt -> (velocity [N], acceleration [N-1]).

    Unknowns x = [v0, a0 .. a_{N-2}]; displacement i = dt * v_i * (cos yaw_i, sin yaw_i) with
    v_i = v0 + dt * sum_{j<i} a_j; penalty jerk_penalty * sum (a_{j+1} - a_j)^2."""
    disp = jnp.diff(poses[:, :2], axis=0)  # [N, 2]
    n = disp.shape[0]
    heading = poses[:-1, 2]
    dirs = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)  # [N, 2]
    coef = jnp.concatenate([jnp.full((n, 1), dt), dt * dt * _lower_mask(n)], 1)  # [N, N]
    A = (dirs[:, :, None] * coef[:, None, :]).reshape(2 * n, n)
    y = disp.reshape(2 * n)
    d = jnp.eye(n - 1, k=1)[:-1] - jnp.eye(n - 1)[:-1]  # [N-2, N-1] first differences
    R = jnp.concatenate([jnp.zeros((n - 2, 1)), d], 1)
    x = jnp.linalg.solve(A.T @ A + jerk_penalty * R.T @ R, A.T @ y)
    accel = x[1:]
    vel = jnp.concatenate([x[:1], x[0] + dt * jnp.cumsum(accel)])
    return vel, accel


def fit_curvature_profile(poses: jax.Array, velocity: jax.Array, dt: float, rate_penalty: float,
                          initial_penalty: float):
    """Heading displacements = dt * v_i * kappa_i with kappa_i = k0 + dt * sum_{j<i} kdot_j.
    Returns (curvature [N], curvature rate [N-1])."""
    dpsi = geometry.wrap_angle(jnp.diff(poses[:, 2]))
    n = dpsi.shape[0]
    coef = jnp.concatenate([jnp.full((n, 1), dt), dt * dt * _lower_mask(n)], 1)
    A = velocity[:, None] * coef
    Q = jnp.diag(jnp.concatenate([jnp.array([initial_penalty]), jnp.full((n - 1,), rate_penalty)]))
    x = jnp.linalg.solve(A.T @ A + Q, A.T @ dpsi)
    rate = x[1:]
    curv = jnp.concatenate([x[:1], x[0] + dt * jnp.cumsum(rate)])
    return curv, rate


def lqr_track(state: EgoState, ref_poses: jax.Array, wheel_base: jax.Array,
              cfg: TrackerConfig = TrackerConfig()):
    """Commands (accel, steering rate) to follow `ref_poses` [K+1, 3] (world frame, rear axle,
    every cfg.dt, index 0 at the current time)."""
    n_fit = min(cfg.fit_steps, ref_poses.shape[0] - 1)
    if n_fit < cfg.tracking_horizon + 1:
        raise ValueError(f"lqr_track: need at least {cfg.tracking_horizon + 2} poses to fit, got {ref_poses.shape[0]}")
    poses = ref_poses[: n_fit + 1]
    vel_prof, _ = fit_velocity_profile(poses, cfg.dt, cfg.jerk_penalty)
    curv_prof, _ = fit_curvature_profile(poses, vel_prof, cfg.dt, cfg.curvature_rate_penalty,
                                         cfg.initial_curvature_penalty)
    h = cfg.tracking_horizon
    v_ref = vel_prof[h]
    kappa = curv_prof[:h]

    # initial error state in the frame of the reference pose at the current time
    ref0 = ref_poses[0]
    ex, ey = state.x - ref0[0], state.y - ref0[1]
    lat_err = -ex * jnp.sin(ref0[2]) + ey * jnp.cos(ref0[2])
    head_err = geometry.wrap_angle(state.yaw - ref0[2])
    x0 = jnp.stack([lat_err, head_err, state.steer])
    v0 = state.v

    # longitudinal one-step LQR: A = 1, B = h*dt
    B_lon = h * cfg.dt
    accel = -(B_lon * cfg.q_longitudinal * (v0 - v_ref)) / (B_lon * cfg.q_longitudinal * B_lon + cfg.r_longitudinal)

    # lateral: compose the LTV model over the horizon with the velocity implied by `accel`
    vels = v0 + cfg.dt * accel * jnp.arange(h, dtype=jnp.float32)

    def compose(carry, vk):
        A, B, g = carry
        v, k = vk
        Ak = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], jnp.float32)
        Ak = Ak.at[0, 1].set(v * cfg.dt).at[1, 2].set(v * cfg.dt / wheel_base)
        Bk = jnp.array([0.0, 0.0, cfg.dt], jnp.float32)
        gk = jnp.stack([0.0 * v, -v * k * cfg.dt, 0.0 * v])
        return (Ak @ A, Ak @ B + Bk, Ak @ g + gk), None

    (A, B, g), _ = jax.lax.scan(compose, (jnp.eye(3, dtype=jnp.float32), jnp.zeros(3), jnp.zeros(3)), (vels, kappa))
    err = A @ x0 + g
    err = err.at[1].set(geometry.wrap_angle(err[1])).at[2].set(geometry.wrap_angle(err[2]))
    Q = jnp.asarray(cfg.q_lateral, jnp.float32)
    steer_rate = -(jnp.sum(B * Q * err)) / (jnp.sum(B * Q * B) + cfg.r_lateral)

    stop = (v_ref <= cfg.stopping_velocity) & (v0 <= cfg.stopping_velocity)
    accel = jnp.where(stop, -cfg.stopping_proportional_gain * (v0 - v_ref), accel)
    steer_rate = jnp.where(stop, 0.0, steer_rate)
    return accel, steer_rate


def plan_to_world(plan: jax.Array, state: EgoState, start: jax.Array | None = None) -> jax.Array:
    """Ego-frame plan [F, 3] (of the frame at `state`) -> world poses [F+1, 3] with the pose at the
    current time prepended: `start` [3] (ego frame) if given, else the current pose itself (as
    nuPlan planners output the current state first; nuPlan's log-future planner starts from the
    LOGGED current state instead, which gives the tracker its lateral-error feedback)."""
    if start is None:
        start = jnp.zeros((3,), plan.dtype)
    full = jnp.concatenate([start[None], plan], 0)
    xy = geometry.to_world(full[:, :2], jnp.stack([state.x, state.y]), state.yaw)
    yaw = geometry.wrap_angle(full[:, 2] + state.yaw)
    return jnp.concatenate([xy, yaw[:, None]], 1)

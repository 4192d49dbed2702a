"""Tail-risk diagnostics of a closed-loop rollout (paper fig. 3-4), computed with care_jax.risk.

For every simulation step k (SimLog index) two per-frame clearance-risk sequences are built and
reduced with the risk module's empirical VaR (alpha-quantile, linear interpolation), mean excess
(eq. 11) and CVaR = VaR + mean excess (eq. 12):

* PLAN: the plan chosen at step k (log.plans[k], ego frame of step k) is mapped to the world frame
  with the executed ego pose of step k; its point at +j * 0.1 s (j = 1..F) is compared with the
  agents' ACTUAL positions at SimLog index k + j (log.agent_xy / agent_valid, i.e. what the rollout
  simulated, log replay or IDM). Frames with k + j beyond the rollout (or log.valid False) are
  dropped from the quantile; the step counts if at least `min_frames` frames remain.
* EXECUTED: the executed ego positions at SimLog indices k + 1 ... k + W (a sliding W = 80 step,
  8 s window) against the agents at the same indices; by default only full windows count.

Per frame t: clr_i(t) = |p_ego(t) - p_i(t)| - (r_ego + r_obs) (eq. 6-7); soft-min over the valid
agents with beta_clr (eq. 8, +inf with none); z_t = softplus(margin_clr - clr_t) (eq. 9, 0 at
+inf). The ego point is the rear axle by default (as in training, care_jax.risk), or the box centre.

`ecdf(values, valid)` gives the empirical CDF over the valid steps for the ECDF panels.
Everything is jit/vmap-able; per-step outputs are [S] with a validity mask beside them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from care_jax import geometry
from care_jax import risk as risk_lib
def _z(ego_xy, obs_xy, obs_valid, cfg: risk_lib.RiskConfig):
    clr = risk_lib.pairwise_clearance(ego_xy, obs_xy, cfg.r_ego + cfg.r_obs)
    return risk_lib.frame_risk(risk_lib.soft_min_clearance(clr, obs_valid, cfg.beta_clr), cfg.margin_clr)


def _reduce(z, ok, cfg):
    var = risk_lib.value_at_risk(z, cfg.alpha, ok)
    me = risk_lib.mean_excess(z, cfg.alpha, ok)
    return var, me, var + me


def _point(xy, yaw, rear_to_center, ego_point):
    if ego_point == "rear":
        return xy
    if ego_point == "center":
        return xy + rear_to_center * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)
    raise ValueError(f"ego_point must be 'rear' or 'center', got {ego_point!r}")


def plan_risk(log, cfg: risk_lib.RiskConfig = risk_lib.RiskConfig(), rear_to_center=1.461, ego_point: str = "rear",
              min_frames: int = 1) -> dict[str, jax.Array]:
    """VaR / mean excess / CVaR of each step's chosen plan against the agents' actual futures.

    Returns var, mean_excess, cvar, max_risk [S] and valid [S] bool, n_frames [S]."""
    log = jax.tree_util.tree_map(jnp.asarray, log)
    S, F = log.plans.shape[-3], log.plans.shape[-2]
    j = jnp.arange(1, F + 1)

    def one(k):
        plan = log.plans[k]
        xy = geometry.to_world(plan[:, :2], log.ego_xy[k], log.ego_yaw[k])
        p = _point(xy, plan[:, 2] + log.ego_yaw[k], rear_to_center, ego_point)
        idx = k + j
        idx_c = jnp.clip(idx, 0, S - 1)
        ok = (idx < S) & log.valid[idx_c] & log.valid[k]
        obs = log.agent_xy[:, idx_c]
        obs_ok = log.agent_valid[:, idx_c] & ok[None]
        z = _z(p, obs, obs_ok, cfg)
        var, me, cv = _reduce(z, ok, cfg)
        n = jnp.sum(ok)
        return var, me, cv, jnp.max(jnp.where(ok, z, 0.0)), n

    var, me, cv, mx, n = jax.vmap(one)(jnp.arange(S))
    valid = n >= min_frames
    z0 = lambda x: jnp.where(valid, x, 0.0)  # noqa: E731
    return dict(var=z0(var), mean_excess=z0(me), cvar=z0(cv), max_risk=z0(mx), valid=valid, n_frames=n)


def executed_risk(log, cfg: risk_lib.RiskConfig = risk_lib.RiskConfig(), rear_to_center=1.461, ego_point: str = "rear",
                  window: int = 80, min_frames: int | None = None) -> dict[str, jax.Array]:
    """VaR / mean excess / CVaR of the executed ego over the sliding window k+1 ... k+window.
    min_frames defaults to `window` (full windows only)."""
    log = jax.tree_util.tree_map(jnp.asarray, log)
    S = log.ego_xy.shape[-2]
    min_frames = window if min_frames is None else min_frames
    j = jnp.arange(1, window + 1)
    p_all = _point(log.ego_xy, log.ego_yaw, rear_to_center, ego_point)

    def one(k):
        idx = k + j
        idx_c = jnp.clip(idx, 0, S - 1)
        ok = (idx < S) & log.valid[idx_c] & log.valid[k]
        z = _z(p_all[idx_c], log.agent_xy[:, idx_c], log.agent_valid[:, idx_c] & ok[None], cfg)
        var, me, cv = _reduce(z, ok, cfg)
        return var, me, cv, jnp.max(jnp.where(ok, z, 0.0)), jnp.sum(ok)

    var, me, cv, mx, n = jax.vmap(one)(jnp.arange(S))
    valid = n >= min_frames
    z0 = lambda x: jnp.where(valid, x, 0.0)  # noqa: E731
    return dict(var=z0(var), mean_excess=z0(me), cvar=z0(cv), max_risk=z0(mx), valid=valid, n_frames=n)


def ecdf(values: jax.Array, valid: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Empirical CDF of the valid entries of values [N].

    Returns (sorted_values [N], cumulative_prob [N]): the valid values ascending with probability
    (rank + 1) / n_valid, then the padding, which repeats the largest valid value with probability 1
    (so a step plot of the whole arrays is the ECDF). With no valid entry: zeros and zeros."""
    values = jnp.asarray(values, jnp.float32)
    valid = jnp.ones(values.shape, bool) if valid is None else jnp.asarray(valid, bool)
    n = jnp.sum(valid)
    srt = jnp.sort(jnp.where(valid, values, jnp.inf))
    rank = jnp.arange(values.shape[-1])
    is_val = rank < n
    top = srt[jnp.clip(n - 1, 0, values.shape[-1] - 1)]
    sorted_values = jnp.where(is_val, srt, jnp.where(n > 0, top, 0.0))
    prob = jnp.where(is_val, (rank + 1) / jnp.maximum(n, 1), jnp.where(n > 0, 1.0, 0.0)).astype(jnp.float32)
    return sorted_values, prob


def tail_risk_report(log, cfg: risk_lib.RiskConfig = risk_lib.RiskConfig(), rear_to_center=1.461, ego_point: str = "rear"):
    """Both series, their ECDFs (of CVaR) and per-scenario scalars (means / maxima over valid
    steps, for tables). Keys: plan_* and exec_* series [S]; plan_cvar_ecdf, exec_cvar_ecdf
    (value, prob) pairs; plan_cvar_mean, plan_cvar_max, plan_var_mean, exec_* alike."""
    out = {}
    for name, d in (("plan", plan_risk(log, cfg, rear_to_center, ego_point)),
                    ("exec", executed_risk(log, cfg, rear_to_center, ego_point))):
        for k, v in d.items():
            out[f"{name}_{k}"] = v
        nv = jnp.maximum(jnp.sum(d["valid"]), 1)
        for k in ("var", "cvar", "mean_excess"):
            out[f"{name}_{k}_mean"] = jnp.sum(jnp.where(d["valid"], d[k], 0.0)) / nv
            out[f"{name}_{k}_max"] = jnp.max(jnp.where(d["valid"], d[k], 0.0))
        out[f"{name}_cvar_ecdf"] = ecdf(d["cvar"], d["valid"])
    return out

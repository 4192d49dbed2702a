"""CARE Planner losses: task loss (eq. 2), risk-aware mode choice (eq. 13-15), soft-target KL
(eq. 16-17), ALM penalty (eq. 3-4) and the total (eq. 18).

Mode choice m*:
  * risk off (Base, PlanTF, CAR): PlanTF's winner-takes-all, argmin_k sum_t ||xy_k(t) - xy(t)||
    over valid expert steps.
  * risk on (Base+Risk, CARE): tail risk r_k of every mode against the PREDICTED agent
    trajectories (agent present centre + agent_pred; obstacle valid = agent slot present), then
      mode_score = "nll": m* = argmin_k -log p_k + lambda_cvar r_k  (the paper's eq. 13-15). The
                   imitation part does not look at the expert: the label is the model's own most
                   likely mode unless its risk is higher, so training keeps pushing one mode to
                   the expert (a self-reinforcing, near uni-modal regime).
      mode_score = "l2":  m* = argmin_k sum_t ||xy_k - xy|| + lambda_cvar r_k  (WTA kept; note the
                   summed L2 is in metres x steps, so lambda_cvar must be large for r to matter).
Risk values, the chosen mode and the soft target carry no gradient.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from care_jax import risk as risk_lib
from care_jax.config_util import FieldChecks, dataclass_from, is_number
from care_jax.datatypes import ModelInputs
from care_jax.training import alm as alm_lib

MODE_SCORES = ("nll", "l2")


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """The loss terms and their weights (config section `loss`; eq. 18). The defaults are CARE's."""

    risk: bool = True  # risk-aware mode choice + soft-target KL (Base+Risk, CARE)
    mode_score: str = "nll"  # risk-aware imitation score: nll (paper eq. 13) | l2 (PlanTF summed L2)
    lambda_kl: float = 0.5  # weight of KL(q || p), eq. 18
    reg_weight: float = 1.0
    cls_weight: float = 1.0
    agent_weight: float = 1.0
    alm: bool = True  # MDCA attention constraint (CAR, CARE)
    alm_margin: float = 0.12  # m of g = mean |a - 1/C| - m (eq. 3)
    alm_rho: float = 3.0  # penalty weight rho (eq. 4)

    def __post_init__(self):
        checks = FieldChecks("loss", self)
        checks.need(self.mode_score in MODE_SCORES, "mode_score", f"one of {MODE_SCORES}")
        checks.need(is_number(self.lambda_kl) and self.lambda_kl >= 0, "lambda_kl", ">= 0")
        checks.need(is_number(self.alm_rho) and self.alm_rho >= 0, "alm_rho", ">= 0")
        for name in ("reg_weight", "cls_weight", "agent_weight", "alm_margin"):
            checks.need(is_number(getattr(self, name)), name, "a finite number")
        checks.done()

    @classmethod
    def from_config(cls, cfg: Any = None) -> "LossConfig":
        return dataclass_from(cls, cfg)


def smooth_l1(pred: jax.Array, target: jax.Array, mask: jax.Array, delta: float = 1.0) -> jax.Array:
    """Mean Huber (smooth-L1, PyTorch beta = delta) over elements where `mask` (broadcast) is True."""
    diff = jnp.abs(pred - target)
    el = jnp.where(diff < delta, 0.5 * diff * diff / delta, diff - 0.5 * delta)
    m = jnp.broadcast_to(mask, el.shape).astype(el.dtype)
    return jnp.sum(el * m) / jnp.maximum(jnp.sum(m), 1.0)


def summed_l2(traj_xy: jax.Array, target_xy: jax.Array, valid: jax.Array) -> jax.Array:
    """[B, M, T, 2], [B, T, 2], [B, T] -> [B, M] summed L2 over valid steps."""
    dist = jnp.linalg.norm(traj_xy - target_xy[:, None], axis=-1)
    return jnp.sum(dist * valid[:, None].astype(dist.dtype), axis=-1)


def risk_config(cfg: Any):
    """care_jax.risk.RiskConfig from a ConfigDict / dict (a RiskConfig passes through)."""
    return risk_lib.RiskConfig.from_config(cfg)


def compute_loss(output, inputs: ModelInputs, loss_cfg: Any, risk_cfg: Any = None,
                 alm_lambda: jax.Array | float = 0.0):
    """Total loss (eq. 18) and a dict of scalar metrics (every term, g, entropy, mean tail risk)."""
    traj, logits = output.trajectory, output.logits
    target, tvalid = inputs.ego_future, inputs.ego_future_valid
    b, m = logits.shape
    sg = jax.lax.stop_gradient
    l2 = summed_l2(sg(traj[..., :2]), target[..., :2], tvalid)
    metrics = {}
    if loss_cfg.risk:
        rcfg = risk_config(risk_cfg)
        obs_xy, obs_valid = risk_lib.obstacles_from_prediction(inputs, sg(output.agent_pred))
        r = sg(risk_lib.tail_risk(sg(traj[..., :2]), obs_xy, obs_valid, rcfg))
        if loss_cfg.mode_score == "nll":
            best = risk_lib.risk_aware_mode(sg(logits), r, rcfg.lambda_cvar)
        elif loss_cfg.mode_score == "l2":
            best = jnp.argmin(l2 + rcfg.lambda_cvar * r, axis=-1)
        else:
            raise ValueError(f"loss.mode_score must be one of {MODE_SCORES}, got {loss_cfg.mode_score!r}")
        q = sg(risk_lib.risk_soft_target(sg(logits), r, rcfg.lambda_cvar, rcfg.norm_clip))
        kl = risk_lib.kl_soft_target(logits, q)
        metrics["tail_risk"] = jnp.mean(r)
        metrics["tail_risk_chosen"] = jnp.mean(jnp.take_along_axis(r, best[:, None], axis=1))
        metrics["kl"] = kl
    else:
        best = jnp.argmin(l2, axis=-1)
        kl = jnp.zeros(())
    best = sg(best).astype(jnp.int32)
    chosen = jnp.take_along_axis(traj, best[:, None, None, None], axis=1)[:, 0]
    reg = smooth_l1(chosen, target, tvalid[..., None])
    logp = jax.nn.log_softmax(logits, axis=-1)
    cls = -jnp.mean(jnp.take_along_axis(logp, best[:, None], axis=1))
    a_valid = inputs.agent_future_valid & inputs.agent_valid[:, :, -1:]
    agent = smooth_l1(output.agent_pred, inputs.agent_future, a_valid[..., None])
    task = loss_cfg.reg_weight * reg + loss_cfg.cls_weight * cls + loss_cfg.agent_weight * agent
    total = task + (loss_cfg.lambda_kl * kl if loss_cfg.risk else 0.0)
    attn = output.ego_attention
    g = alm_lib.constraint(attn, loss_cfg.alm_margin)
    if loss_cfg.alm:
        pen = alm_lib.penalty(g, jnp.asarray(alm_lambda, jnp.float32), loss_cfg.alm_rho)
        total = total + pen
        metrics["alm_penalty"] = pen
    metrics.update(
        loss=total, task=task, reg=reg, cls=cls, agent=agent, alm_g=g,
        attn_entropy=alm_lib.attention_entropy(attn),
        min_ade=jnp.mean(jnp.min(l2, axis=-1) / jnp.maximum(jnp.sum(tvalid, -1), 1)),
        mode_best=jnp.mean((jnp.argmax(logits, -1) == best).astype(jnp.float32)),
    )
    return total, metrics

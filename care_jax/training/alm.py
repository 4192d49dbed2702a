"""Augmented-Lagrangian constraint on the ego-state attention (paper eq. 3-5, CAR Planner).

    g(theta) = mean_{n, i} |a_i^(n) - 1/C| - m            (<= 0 wanted; m = 0.12 for C = 6)
    L_alm    = lambda [g]+ + rho/2 [g]+^2                 (rho = 3)
    lambda  <- lambda + rho [g]+    after every optimizer step, lambda_0 = 0 (so lambda >= 0)

The multiplier lives in the TrainState (checkpointed, logged); it is a constant inside the
gradient (the penalty's gradient is (lambda + rho [g]+) dg/dtheta).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def constraint(attention: jax.Array, margin: float, kept: jax.Array | None = None) -> jax.Array:
    """attention [B, C] (rows in the simplex) -> g [] = mean |a - 1/C| - margin (eq. 3).

    kept [B, C] bool (loss.alm_tokens = "kept"): each row is measured only over the k tokens state
    dropout kept, against their uniform 1/k, and averaged over them; the masked tokens (attention
    0) are left out, so the `dropout_floor` is gone. With every token kept it is eq. 3."""
    if kept is None:
        return jnp.mean(jnp.abs(attention - 1.0 / attention.shape[-1])) - margin
    k = jnp.maximum(jnp.sum(kept, axis=-1, keepdims=True), 1).astype(attention.dtype)
    dev = jnp.sum(jnp.where(kept, jnp.abs(attention - 1.0 / k), 0.0), axis=-1) / k[..., 0]
    return jnp.mean(dev) - margin


def dropout_floor(num_tokens: int, num_maskable: int, p: float) -> float:
    """The lowest expected g + m that any attention can reach when state dropout masks each of
    `num_maskable` of the `num_tokens` tokens with probability p (model.mdca_state_dropout). With k
    tokens masked, the C - k kept ones sum to 1 > (C - k) / C, so sum_i |a_i - 1/C| >= 2k / C (equal
    when every kept a_i >= 1/C, e.g. uniform over the kept tokens); the mean over C tokens is
    2k / C^2 and E[k] = num_maskable p. At C = 6, 3 maskable, p = 0.75 it is 0.125, above the
    margin 0.12: the constraint cannot be met in training, so lambda grows at every step
    (unless g is measured over the kept tokens only: loss.alm_tokens = "kept")."""
    return 2.0 * num_maskable * p / num_tokens ** 2


def penalty(g: jax.Array, lam: jax.Array, rho: float) -> jax.Array:
    gp = jnp.maximum(g, 0.0)
    return jax.lax.stop_gradient(lam) * gp + 0.5 * rho * gp * gp


def update_multiplier(lam: jax.Array, g: jax.Array, rho: float) -> jax.Array:
    return lam + rho * jnp.maximum(jax.lax.stop_gradient(g), 0.0)


def attention_entropy(attention: jax.Array) -> jax.Array:
    """Mean entropy (nats) of the attention rows; log(C) = uniform."""
    return jnp.mean(-jnp.sum(attention * jnp.log(jnp.clip(attention, 1e-12)), axis=-1))

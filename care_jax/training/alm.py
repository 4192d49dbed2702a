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


def constraint(attention: jax.Array, margin: float) -> jax.Array:
    """attention [B, C] (rows in the simplex) -> g [] = mean |a - 1/C| - margin."""
    c = attention.shape[-1]
    return jnp.mean(jnp.abs(attention - 1.0 / c)) - margin


def penalty(g: jax.Array, lam: jax.Array, rho: float) -> jax.Array:
    gp = jnp.maximum(g, 0.0)
    return jax.lax.stop_gradient(lam) * gp + 0.5 * rho * gp * gp


def update_multiplier(lam: jax.Array, g: jax.Array, rho: float) -> jax.Array:
    return lam + rho * jnp.maximum(jax.lax.stop_gradient(g), 0.0)


def attention_entropy(attention: jax.Array) -> jax.Array:
    """Mean entropy (nats) of the attention rows; log(C) = uniform."""
    return jnp.mean(-jnp.sum(attention * jnp.log(jnp.clip(attention, 1e-12)), axis=-1))

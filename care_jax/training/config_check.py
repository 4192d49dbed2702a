"""Config validation before any work starts (nothing compiled, nothing written).

    check_config(config)   # raises ConfigError naming the field, its value and what is expected
"""

from __future__ import annotations

import math
from typing import Any


class ConfigError(ValueError):
    """A config field holds an impossible value."""


def _num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_config(config: Any) -> None:
    """Check the fields whose bad values would otherwise fail late (inside jit, in the optimiser or
    mid-run) or silently (a negative learning rate trains backwards)."""
    errors: list[str] = []

    def need(ok: bool, field: str, expected: str) -> None:
        if not ok:
            value = config
            for part in field.split("."):
                value = value[part]
            errors.append(f"{field}={value!r}: expected {expected}")

    t, m, f = config.train, config.model, config.features
    need(_num(t.lr) and t.lr > 0, "train.lr", "a finite number > 0")
    need(_num(t.min_lr) and 0 <= t.min_lr <= (t.lr if _num(t.lr) else math.inf), "train.min_lr", "0 <= min_lr <= train.lr")
    need(_num(t.weight_decay) and t.weight_decay >= 0, "train.weight_decay", ">= 0")
    need(_num(t.b1) and 0 <= t.b1 < 1, "train.b1", "in [0, 1)")
    need(_num(t.b2) and 0 <= t.b2 < 1, "train.b2", "in [0, 1)")
    need(_num(t.grad_clip) and t.grad_clip >= 0, "train.grad_clip", ">= 0 (0 = off)")
    need(t.batch_size >= 1, "train.batch_size", ">= 1")
    need(t.num_steps >= 0, "train.num_steps", ">= 0 (0 = use train.epochs)")
    need(t.num_steps > 0 or t.epochs >= 1, "train.epochs", ">= 1 when train.num_steps = 0")
    need(t.warmup_steps >= 0 and t.warmup_epochs >= 0, "train.warmup_steps", "warmup_steps and warmup_epochs >= 0")
    need(t.schedule in ("cosine", "constant"), "train.schedule", "'cosine' or 'constant'")
    need(t.nonfinite in ("skip", "stop"), "train.nonfinite", "'skip' or 'stop'")
    need(t.log_every >= 1, "train.log_every", ">= 1")
    need(t.eval_every >= 0, "train.eval_every", ">= 0 (0 = once per epoch)")
    need(t.ckpt_every >= 0, "train.ckpt_every", ">= 0 (0 = at every evaluation)")
    need(t.keep >= 1, "train.keep", ">= 1")
    need(t.eval_batches >= 0, "train.eval_batches", ">= 0 (0 = the whole split)")
    need(m.dim >= 1, "model.dim", ">= 1")
    need(m.num_modes >= 1, "model.num_modes", ">= 1 (the decoder predicts num_modes trajectories)")
    need(m.num_heads >= 1 and m.dim % m.num_heads == 0, "model.num_heads", f"a divisor of model.dim={m.dim}")
    need(m.ego_heads >= 1 and m.dim % m.ego_heads == 0, "model.ego_heads", f"a divisor of model.dim={m.dim}")
    need(m.encoder_depth >= 0, "model.encoder_depth", ">= 0")
    need(_num(m.drop_path) and 0 <= m.drop_path < 1, "model.drop_path", "in [0, 1)")
    need(_num(m.state_dropout) and 0 <= m.state_dropout <= 1, "model.state_dropout", "in [0, 1]")
    need(len(m.nat_depths) == len(m.nat_heads) == len(m.nat_kernels), "model.nat_depths",
         "as many entries as model.nat_heads and model.nat_kernels")
    need(m.map_capacity >= 0, "model.map_capacity", ">= 0 (0 = off)")
    from care_jax.model.planner import EGO_ENCODERS

    need(m.ego_encoder in EGO_ENCODERS, "model.ego_encoder", f"one of {EGO_ENCODERS}")
    for name in ("num_agents", "history_steps", "future_steps", "max_polylines", "polyline_points"):
        need(f[name] >= 1, f"features.{name}", ">= 1")
    from care_jax.data.build import SOURCES  # registered World sources (synthetic, nuplan, scenarionet, ...)

    sources = ("random", *sorted(SOURCES))
    need(config.data.source in sources, "data.source", f"one of {sources}")
    need(_num(config.loss.lambda_kl) and config.loss.lambda_kl >= 0, "loss.lambda_kl", ">= 0")
    need(_num(config.loss.alm_rho) and config.loss.alm_rho >= 0, "loss.alm_rho", ">= 0")
    if config.loss.risk:
        from care_jax.training.losses import risk_config

        try:
            risk_config(config.risk)  # RiskConfig checks its own ranges (alpha in (0, 1), ...)
        except (ValueError, TypeError) as e:
            errors.append(f"risk: {e}")
    if errors:
        raise ConfigError(f"invalid config ({len(errors)} problem(s)): " + "; ".join(errors))

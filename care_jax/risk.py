"""CVaR risk module of CARE Planner (paper eq. 6-17) as pure JAX functions.

Per-sample functions (`pairwise_clearance` ... `cvar`) are composed and vmapped over modes and
batch by `frame_risk_sequences` / `tail_risk`. Everything is jit-able, float32-safe and has finite
gradients everywhere, including masked obstacles and frames with no valid obstacle (the
"double where" trick keeps NaNs out of unselected branches).

Shapes: B batch, M modes, N obstacles, T frames (time steps of the horizon).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from care_jax import datatypes


@dataclasses.dataclass(frozen=True)
class RiskConfig:
    """Hyperparameters of the risk module. The paper gives symbols only; our defaults and why:

    r_ego = 1.5 m, r_obs = 1.0 m: the clearance is measured between points (the ego's planned
      rear-axle position and the obstacle's predicted centre), so R_eff = 2.5 m stands for the two
      footprints: about a car's half-width plus a margin for the ego, a little less for a typical
      obstacle (pedestrians are smaller, cars larger; one radius must serve all).
    beta_clr = 5 1/m: the log-sum-exp soft-min undershoots the true minimum by at most
      log(N)/beta (0.69 m for N = 32 obstacles) and by ~0 when one obstacle dominates.
    margin_clr = 1.0 m: the risk softplus(m - clr) is ~0 beyond a couple of metres of clearance
      and grows linearly once the footprints are closer than 1 m.
    alpha = 0.9: over an 80-step (8 s) horizon the tail is the worst 8 frames (0.8 s), the length
      of a short near-miss.
    lambda_cvar = 1.0: one unit of tail risk weighs like one nat of mode likelihood.
    norm_clip = 3.0: the per-batch z-scored risk is clipped to +-3 standard deviations.
    """

    r_ego: float = 1.5
    r_obs: float = 1.0
    beta_clr: float = 5.0
    margin_clr: float = 1.0
    alpha: float = 0.9
    lambda_cvar: float = 1.0
    norm_clip: float = 3.0

    def __post_init__(self):
        # Unflattening as a pytree may fill the fields with tracers or placeholders: check only numbers.
        if not all(isinstance(getattr(self, f.name), (int, float)) for f in dataclasses.fields(self)):
            return
        for name in ("r_ego", "r_obs"):
            if getattr(self, name) < 0:
                raise ValueError(f"RiskConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.beta_clr > 0:
            raise ValueError(f"RiskConfig.beta_clr must be > 0, got {self.beta_clr}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"RiskConfig.alpha must lie in (0, 1), got {self.alpha}")
        if self.lambda_cvar < 0:
            raise ValueError(f"RiskConfig.lambda_cvar must be >= 0, got {self.lambda_cvar}")
        if not self.norm_clip > 0:
            raise ValueError(f"RiskConfig.norm_clip must be > 0, got {self.norm_clip}")

    @property
    def r_eff(self) -> float:
        """Eq. 6."""
        return self.r_ego + self.r_obs

    @classmethod
    def from_config(cls, cfg) -> "RiskConfig":
        from care_jax.config_util import dataclass_from

        return dataclass_from(cls, cfg, convert=float)


# A pytree too (all fields are leaves), so a config can be passed traced as well as static.
jax.tree_util.register_dataclass(
    RiskConfig, data_fields=[f.name for f in dataclasses.fields(RiskConfig)], meta_fields=[]
)

_BIG = 1e30  # finite stand-in for +inf inside sorts (keeps gradients finite)


def _safe_norm(v: jax.Array) -> jax.Array:
    """Euclidean norm over the last axis with a finite gradient at 0."""
    sq = jnp.sum(v * v, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def pairwise_clearance(ego_xy: jax.Array, obs_xy: jax.Array, r_eff) -> jax.Array:
    """Eq. 6-7: distance between the ego [T, 2] and each obstacle [N, T, 2] minus R_eff -> [N, T]."""
    return _safe_norm(ego_xy[None, :, :] - obs_xy) - r_eff


def soft_min_clearance(clearance: jax.Array, valid: jax.Array, beta) -> jax.Array:
    """Eq. 8: -1/beta log sum_i exp(-beta clr_i) over the VALID obstacles, per frame.

    clearance, valid: [N, T] -> [T]; +inf at frames with no valid obstacle. The result is
    <= the true minimum and approaches it as beta grows.
    """
    valid = valid.astype(bool)
    any_valid = jnp.any(valid, axis=0)
    logits = jnp.where(valid, -beta * clearance, -jnp.inf)
    # frames without a valid obstacle: evaluate on zeros so nothing non-finite reaches the gradient
    logits = jnp.where(any_valid[None, :], logits, 0.0)
    lse = jax.nn.logsumexp(logits, axis=0)
    return jnp.where(any_valid, -lse / beta, jnp.inf)


def frame_risk(soft_clearance: jax.Array, margin) -> jax.Array:
    """Eq. 9: softplus(m - clr) >= 0 per frame; exactly 0 where the clearance is +inf."""
    finite = jnp.isfinite(soft_clearance)
    safe = jnp.where(finite, soft_clearance, 0.0)
    return jnp.where(finite, jax.nn.softplus(margin - safe), 0.0)


def _valid_mask(z: jax.Array, valid) -> jax.Array:
    return jnp.ones(z.shape, bool) if valid is None else jnp.asarray(valid, bool)


def value_at_risk(z: jax.Array, alpha, valid=None) -> jax.Array:
    """Empirical alpha-quantile of z [T] over the valid frames, linear interpolation between order
    statistics (NumPy's default `method="linear"`). 0 when no frame is valid."""
    valid = _valid_mask(z, valid)
    n = jnp.sum(valid)
    srt = jnp.sort(jnp.where(valid, z, _BIG))  # valid values first, in order
    h = alpha * jnp.maximum(n - 1, 0).astype(z.dtype)
    lo = jnp.floor(h).astype(jnp.int32)
    hi = jnp.minimum(lo + 1, jnp.maximum(n - 1, 0))
    frac = h - lo.astype(z.dtype)
    v_lo = srt[lo]
    v_hi = srt[hi]
    q = v_lo + frac * (v_hi - v_lo)
    return jnp.where(n > 0, q, 0.0)


def mean_excess(z: jax.Array, alpha, valid=None) -> jax.Array:
    """Eq. 11: sum over valid frames of max(z - q_alpha, 0) / ((1 - alpha) T_valid); 0 if none."""
    valid = _valid_mask(z, valid)
    n = jnp.sum(valid).astype(z.dtype)
    q = value_at_risk(z, alpha, valid)
    excess = jnp.where(valid, jnp.maximum(z - q, 0.0), 0.0)
    return jnp.sum(excess) / ((1.0 - alpha) * jnp.maximum(n, 1.0))


def cvar(z: jax.Array, alpha, valid=None) -> jax.Array:
    """Eq. 12: VaR + mean excess."""
    return value_at_risk(z, alpha, valid) + mean_excess(z, alpha, valid)


def _mode_frame_risk(ego_xy, obs_xy, obs_valid, cfg: RiskConfig):
    clr = pairwise_clearance(ego_xy, obs_xy, cfg.r_ego + cfg.r_obs)
    return frame_risk(soft_min_clearance(clr, obs_valid, cfg.beta_clr), cfg.margin_clr)


def frame_risk_sequences(ego_modes: jax.Array, obs_xy: jax.Array, obs_valid: jax.Array, cfg: RiskConfig) -> jax.Array:
    """Per-frame risk z_t^(k) for every mode of every sample: [B,M,T,2], [B,N,T,2], [B,N,T] -> [B,M,T].

    Only [B, M, N, T] distances are ever materialised (one per ego point and obstacle)."""
    per_mode = jax.vmap(_mode_frame_risk, in_axes=(0, None, None, None))  # over modes
    per_batch = jax.vmap(per_mode, in_axes=(0, 0, 0, None))  # over samples
    return per_batch(ego_modes, obs_xy, obs_valid, cfg)


def tail_risk(ego_modes: jax.Array, obs_xy: jax.Array, obs_valid: jax.Array, cfg: RiskConfig,
              frame_valid: jax.Array | None = None) -> jax.Array:
    """r_k (eq. 11) for every mode of every sample -> [B, M].

    frame_valid [B, T] (optional) restricts the quantile and mean excess to valid frames."""
    z = frame_risk_sequences(ego_modes, obs_xy, obs_valid, cfg)
    if frame_valid is None:
        frame_valid = jnp.ones(z.shape[::2], bool)  # [B, T]
    per_mode = jax.vmap(mean_excess, in_axes=(0, None, None))
    return jax.vmap(per_mode, in_axes=(0, None, 0))(z, cfg.alpha, frame_valid)


def risk_aware_mode(logits: jax.Array, tail_risk: jax.Array, lambda_cvar) -> jax.Array:
    """Eq. 13-15: argmin_k(-log softmax(logits)_k + lambda r_k), ties to the lowest index -> [B] int32."""
    score = -jax.nn.log_softmax(logits, axis=-1) + lambda_cvar * tail_risk
    return jnp.argmin(score, axis=-1).astype(jnp.int32)


def normalize_risk(tail_risk: jax.Array, clip, valid: jax.Array | None = None) -> jax.Array:
    """Z-score over all (valid) B*M entries (population std + 1e-6), clipped to [-clip, clip].

    All-equal input gives exactly zeros; invalid entries (valid [B] or [B, M]) are 0."""
    r = tail_risk
    mask = jnp.ones(r.shape, bool) if valid is None else jnp.broadcast_to(
        valid if valid.ndim == r.ndim else valid[:, None], r.shape)
    n = jnp.maximum(jnp.sum(mask), 1)
    mean = jnp.sum(jnp.where(mask, r, 0.0)) / n
    centered = jnp.where(mask, r - mean, 0.0)
    std = jnp.sqrt(jnp.sum(centered**2) / n)
    all_equal = jnp.max(jnp.where(mask, r, -_BIG)) == jnp.min(jnp.where(mask, r, _BIG))
    out = jnp.clip(centered / (std + 1e-6), -clip, clip)
    return jnp.where(all_equal | ~mask, 0.0, out)


def risk_soft_target(logits: jax.Array, tail_risk: jax.Array, lambda_cvar, clip) -> jax.Array:
    """Eq. 16: q_k proportional to p_k exp(-lambda r~_k), with r~ = normalize_risk; rows sum to 1."""
    r_tilde = normalize_risk(tail_risk, clip)
    return jax.nn.softmax(jax.nn.log_softmax(logits, axis=-1) - lambda_cvar * r_tilde, axis=-1)


def kl_soft_target(logits: jax.Array, target: jax.Array) -> jax.Array:
    """Eq. 17: KL(q || p) with p = softmax(logits), averaged over the batch. The target q gets no
    gradient; 0 * log 0 = 0."""
    q = jax.lax.stop_gradient(target)
    log_p = jax.nn.log_softmax(logits, axis=-1)
    pos = q > 0
    log_q = jnp.log(jnp.where(pos, q, 1.0))
    kl = jnp.sum(jnp.where(pos, q * (log_q - log_p), 0.0), axis=-1)
    return jnp.mean(kl)


def risk_profile(z: jax.Array, alpha, valid=None) -> dict[str, jax.Array]:
    """VaR, mean excess and CVaR of one risk sequence z [T] (for analysis and plots)."""
    return {
        "var": value_at_risk(z, alpha, valid),
        "mean_excess": mean_excess(z, alpha, valid),
        "cvar": cvar(z, alpha, valid),
    }


def obstacles_from_prediction(inputs: datatypes.ModelInputs, agent_pred: jax.Array):
    """Predicted agent positions (absolute, ego frame) [B, N, T, 2] and validity [B, N, T]."""
    present = inputs.agent_xy[:, :, -1]
    obs_xy = present[:, :, None, :] + agent_pred
    valid = inputs.agent_valid[:, :, -1]
    return obs_xy, jnp.broadcast_to(valid[:, :, None], obs_xy.shape[:-1])

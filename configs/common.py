"""Shared configuration for every variant. Each section mirrors a library dataclass:

  world     -> care_jax.world.WorldSizes        (padding sizes of a World)
  features  -> care_jax.world.FeatureConfig     (sizes of the model inputs)
  risk      -> care_jax.risk.RiskConfig         (CVaR risk module)
  model     -> care_jax.model (planner sizes, ego encoder)
  loss      -> care_jax.training.losses         (mode choice, KL weight, ALM)
  train     -> care_jax.training.loop           (optimizer, schedule, steps, checkpoints)
  data      -> care_jax.data (dataset source, size, cache)
  sim       -> care_jax.sim (closed-loop rollout)

Variants (configs/base.py, ...) call `get_config()` here and change what differs.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.variant = "care"
    c.seed = 0

    c.world = ml_collections.ConfigDict(dict(
        num_steps=171, history_steps=21, max_agents=64, max_lanes=96, lane_points=33, max_successors=4,
        max_crosswalks=8, crosswalk_points=8, max_drivable=32, drivable_points=64, max_route=32,
    ))
    c.features = ml_collections.ConfigDict(dict(
        num_agents=32, history_steps=21, future_steps=80, max_polylines=150, polyline_points=21,
        map_radius=100.0, dt=0.1,
    ))
    # Defaults and reasons are documented on care_jax.risk.RiskConfig.
    c.risk = ml_collections.ConfigDict(dict(
        r_ego=1.5, r_obs=1.0, beta_clr=4.0, margin_clr=1.0, alpha=0.9, lambda_cvar=1.0, norm_clip=3.0,
    ))
    return c

"""The model-input format (`ModelInputs`, built by care_jax.data.features) and its static sizes
(`FeatureConfig`)."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
from flax import struct

from care_jax.config_util import FieldChecks, dataclass_from


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Static sizes of the model inputs (`ModelInputs`). Comes from `config.features`."""

    num_agents: int = 32  # N nearest agents
    history_steps: int = 21  # H: 2 s + now
    future_steps: int = 80  # F: 8 s
    max_polylines: int = 150  # M
    polyline_points: int = 21  # resampled points per polyline (K = 20 segments)
    map_radius: float = 100.0  # m, square half-width around the ego, as PlanTF
    dt: float = 0.1  # s

    def __post_init__(self):
        checks = FieldChecks("features", self)
        for name in ("num_agents", "history_steps", "future_steps", "max_polylines", "polyline_points"):
            checks.need(getattr(self, name) >= 1, name, ">= 1")
        checks.need(self.map_radius > 0, "map_radius", "> 0")
        checks.need(self.dt > 0, "dt", "> 0")
        checks.done()

    @classmethod
    def from_config(cls, cfg: Any) -> "FeatureConfig":
        return dataclass_from(cls, cfg)





@struct.dataclass
class ModelInputs:
    """PlanTF-style model inputs for ONE sample in the ego frame (rear axle at the origin, heading
    along +x). Batched inputs add a leading [B] axis to every field.

    N = features.num_agents (32), H = features.history_steps (21), F = features.future_steps (80),
    M = features.max_polylines, K = features.polyline_points - 1 (20 segments of 21 points).
    """

    # ego state: (x, y, yaw, v, a, steer); x = y = yaw = 0 unless perturbed by augmentation
    ego_state: jax.Array  # [6] float32: m, m, rad, m/s, m/s^2, rad
    ego_shape: jax.Array  # [2] float32: (width, length), m
    # agents: the N nearest (to the ego box centre) present at "now", nearest first
    agent_xy: jax.Array  # [N, H, 2] float32, box centre, m
    agent_yaw: jax.Array  # [N, H] float32, rad
    agent_vel: jax.Array  # [N, H, 2] float32, m/s
    agent_shape: jax.Array  # [N, H, 2] float32, (width, length), m
    agent_valid: jax.Array  # [N, H] bool
    agent_type: jax.Array  # [N] int32, AGENT_TYPES index
    agent_hist: jax.Array  # [N, H-1, 9] float32 PlanTF channels: dpos(2), dvel(2), cos/sin dyaw(2),
    #                        shape (width, length)(2), pair validity(1); zero where invalid
    # map polylines within the radius (lane centrelines, connectors, crosswalks)
    map_points: jax.Array  # [M, K, 2] float32, segment start points, m
    map_vectors: jax.Array  # [M, K, 2] float32, segment vectors, m
    map_point_valid: jax.Array  # [M, K] bool
    map_pose: jax.Array  # [M, 3] float32, (x, y, heading) of the middle centreline point
    map_type: jax.Array  # [M] int32: 0 lane, 1 lane connector, 2 crosswalk
    map_on_route: jax.Array  # [M] bool
    map_tl: jax.Array  # [M] int32, TL_STATES index
    map_speed_limit: jax.Array  # [M] float32, m/s (0 if unknown)
    map_has_speed_limit: jax.Array  # [M] bool
    map_valid: jax.Array  # [M] bool
    # targets (zeros with valid False where the world has no future, e.g. inside the simulator)
    ego_future: jax.Array  # [F, 4] float32: (x, y, cos yaw, sin yaw) relative to the ego pose
    ego_future_valid: jax.Array  # [F] bool
    agent_future: jax.Array  # [N, F, 2] float32: future centre minus the agent's own present centre
    agent_future_valid: jax.Array  # [N, F] bool
    # frame: world pose of the ego-frame origin, to map outputs back
    origin: jax.Array  # [2] float32, m
    angle: jax.Array  # [] float32, rad

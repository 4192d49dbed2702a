"""What a closed-loop rollout records: the contract between care_jax.sim and care_jax.metrics.

S = number of simulated steps + 1: index 0 is the simulation start (world index
`WorldSizes.now`, i.e. 20), index k is world index now + k. Shapes below are for one scenario;
batched rollouts add a leading [B] axis.
"""

from __future__ import annotations

import jax
from flax import struct


@struct.dataclass
class SimLog:
    # ego, as executed (rear axle, world frame)
    ego_xy: jax.Array  # [S, 2] float32, m
    ego_yaw: jax.Array  # [S] float32, rad
    ego_vel: jax.Array  # [S, 2] float32, world-frame velocity, m/s
    ego_speed: jax.Array  # [S] float32, signed longitudinal speed, m/s
    ego_accel: jax.Array  # [S] float32, longitudinal acceleration, m/s^2
    ego_steer: jax.Array  # [S] float32, steering angle, rad
    ego_yaw_rate: jax.Array  # [S] float32, rad/s
    # other agents, as simulated (log replay or IDM); same agent slots as World.agents
    agent_xy: jax.Array  # [A, S, 2] float32, box centre, m
    agent_yaw: jax.Array  # [A, S] float32, rad
    agent_vel: jax.Array  # [A, S, 2] float32, m/s
    agent_valid: jax.Array  # [A, S] bool
    agent_length: jax.Array  # [A, S] float32, box as simulated (IDM agents keep their start size past their log)
    agent_width: jax.Array  # [A, S] float32
    # steps that exist in the world (False past World.num_valid_steps)
    valid: jax.Array  # [S] bool
    # the plan chosen at each step, ego frame of that step: (x, y, yaw) at +0.1 ... +8 s
    plans: jax.Array  # [S, F, 3] float32

"""What a planner model returns (`PlannerOutput`): the contract between care_jax.model, the loss
and the simulator's learned planner."""

from __future__ import annotations

import jax
from flax import struct


@struct.dataclass
class PlannerOutput:
    trajectory: jax.Array  # [B, M, F, 4] (x, y, cos, sin), ego frame
    logits: jax.Array  # [B, M]
    agent_pred: jax.Array  # [B, N, F, 2] relative to each agent's present centre, ego frame
    ego_attention: jax.Array  # [B, 6] (zeros for the MLP ego encoder)
    map_overflow: jax.Array = None  # [] int32: valid polylines dropped by map compaction (0 = none)
    ego_tokens_kept: jax.Array = None  # [B, 6] bool: ego tokens state dropout left visible (None = all)

"""The PlanTF-style planner model (Flax):

  planner   PlanTF (the model), build_model (from config.model), best_plan (the executed mode)
  encoders  agent-history, map-polyline and ego-state encoders (MLP, SDE, MDCA)
  layers    attention, neighbourhood attention, MLP and drop-path building blocks

The model returns a `datatypes.PlannerOutput`.
"""

from care_jax.datatypes import PlannerOutput
from care_jax.model.planner import EGO_ENCODERS, PlanTF, best_plan, build_model

__all__ = ["EGO_ENCODERS", "PlannerOutput", "PlanTF", "best_plan", "build_model"]

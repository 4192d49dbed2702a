"""The PlanTF-style planner: encoders (agent history, map polylines, ego MLP/SDE/MDCA) and heads."""

from care_jax.model.planner import EGO_ENCODERS, PlanTF, best_plan, build_model

__all__ = ["EGO_ENCODERS", "PlannerOutput", "PlanTF", "best_plan", "build_model"]

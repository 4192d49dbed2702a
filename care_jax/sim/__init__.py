"""Closed-loop simulator: kinematic bicycle + LQR tracker for the ego, log-replay or IDM agents,
one `lax.scan` per rollout, vmapped over scenarios; records a `SimLog`."""

from care_jax.datatypes import SimLog
from care_jax.sim.dynamics import BicycleParams, EgoState, bicycle_step, ego_state_from_world
from care_jax.sim.controller import TrackerConfig, lqr_track, plan_to_world
from care_jax.sim.agents import IDMConfig, idm_accel, idm_init, idm_step, log_replay
from care_jax.sim.planners import (
    ConstantVelocityPlanner, LearnedPlanner, LogReplayPlanner, Planner, RuleBasedPlanner, make_planner,
)
from care_jax.sim.rollout import SimConfig, make_rollout, rollout_scenario, simulate

__all__ = [
    "SimLog", "BicycleParams", "EgoState", "bicycle_step", "ego_state_from_world", "TrackerConfig", "lqr_track",
    "plan_to_world", "IDMConfig", "idm_accel", "idm_init", "idm_step", "log_replay", "Planner", "LogReplayPlanner",
    "ConstantVelocityPlanner", "RuleBasedPlanner", "LearnedPlanner", "make_planner", "SimConfig", "make_rollout",
    "rollout_scenario", "simulate",
]

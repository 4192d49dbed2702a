"""nuPlan log databases and city maps -> World, without the devkit (docs/nuplan.md).

  db        the SQLite log tables (ego poses, boxes, traffic lights, scenario tags)
  city_map  the GeoPackage city maps (lanes, connectors, roadblocks, drivable layers) and routes
  logs      scenario windows (the devkit's filters) -> World; splits; dataset conversion
"""

from care_jax.data.nuplan.db import NuPlanError
from care_jax.data.nuplan.logs import (
    CHALLENGE_TYPES, SPLITS, Candidate, NuPlanLog, ScenarioFilter, ScenarioRecord, apply_filters, build_world,
    candidates, convert_log, iter_records, load_worlds, plan_logs, read_log, read_token_list, scenarios,
    select_scenarios, split_scenarios,
)

__all__ = [
    "CHALLENGE_TYPES", "SPLITS", "Candidate", "NuPlanError", "NuPlanLog", "ScenarioFilter", "ScenarioRecord",
    "apply_filters", "build_world", "candidates", "convert_log", "iter_records", "load_worlds", "plan_logs",
    "read_log", "read_token_list", "scenarios", "select_scenarios", "split_scenarios",
]

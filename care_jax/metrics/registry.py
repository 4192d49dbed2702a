"""The one list of nuPlan closed-loop sub-metrics: name (the per-scenario key), how it enters the
score (multiplier or weighted term, with its weight), the title used in tables, and the function
that computes it (care_jax.metrics.submetrics). Order matters: a function may read the results
of the entries before it (TTC reads the collisions, making progress the progress ratio).

    score = prod(multipliers) * sum_w(weight * value) / sum_w(weight)

Everything that lists sub-metrics (closed_loop.score_details, the report's Table 2,
experiments/make_results.py) reads this module.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from care_jax.metrics import submetrics

MULTIPLIER, WEIGHTED_TERM = "multiplier", "weighted"


@dataclasses.dataclass(frozen=True)
class SubMetric:
    name: str  # per-scenario key, e.g. "ttc_within_bound"
    title: str  # table column title
    group: str  # MULTIPLIER or WEIGHTED_TERM
    weight: float  # weight in the weighted average (0 for multipliers)
    fn: Callable  # fn(scene, done, cfg) -> submetrics.MetricResult
    nuplan_name: str  # the devkit's metric name


CLS_SUBMETRICS = (
    SubMetric("no_at_fault_collisions", "Collisions", MULTIPLIER, 0.0, submetrics.at_fault_collisions,
              "no_ego_at_fault_collisions"),
    SubMetric("drivable_area_compliance", "Drivable", MULTIPLIER, 0.0, submetrics.drivable_area,
              "drivable_area_compliance"),
    SubMetric("driving_direction_compliance", "Direction", MULTIPLIER, 0.0, submetrics.driving_direction,
              "driving_direction_compliance"),
    SubMetric("progress", "Progress", WEIGHTED_TERM, 5.0, submetrics.expert_route_progress,
              "ego_progress_along_expert_route"),
    SubMetric("making_progress", "Making progress", MULTIPLIER, 0.0, submetrics.making_progress,
              "ego_is_making_progress"),
    SubMetric("ttc_within_bound", "TTC", WEIGHTED_TERM, 5.0, submetrics.time_to_collision,
              "time_to_collision_within_bound"),
    SubMetric("speed_limit_compliance", "Speed", WEIGHTED_TERM, 4.0, submetrics.speed_limit,
              "speed_limit_compliance"),
    SubMetric("comfortable", "Comfort", WEIGHTED_TERM, 2.0, submetrics.comfort, "ego_is_comfortable"),
)
BY_NAME = {m.name: m for m in CLS_SUBMETRICS}
MULTIPLIERS = tuple(m.name for m in CLS_SUBMETRICS if m.group == MULTIPLIER)
WEIGHTED = tuple(m.name for m in CLS_SUBMETRICS if m.group == WEIGHTED_TERM)
# the paper's Table 2 columns, in its order: (title, per-scenario key)
TABLE2 = tuple((BY_NAME[k].title, k) for k in ("no_at_fault_collisions", "ttc_within_bound",
                                                 "drivable_area_compliance", "comfortable", "progress",
                                                 "speed_limit_compliance"))
# per-scenario keys that are scores in [0, 1] (tables show them x100); everything else is raw
SCORE_KEYS = frozenset(("score", "multiplier", "weighted_average") + MULTIPLIERS + WEIGHTED)


def _check():
    for m in CLS_SUBMETRICS:
        if m.group not in (MULTIPLIER, WEIGHTED_TERM) or (m.weight > 0) != (m.group == WEIGHTED_TERM):
            raise ValueError(f"registry: {m.name} has group {m.group!r} and weight {m.weight}")


_check()

"""nuPlan-style metrics: open-loop score (OLS), closed-loop score (CLS, NR and R), tail-risk
diagnostics (VaR / CVaR of the clearance risk, ECDF) and split aggregation. See docs/metrics.md.

Submodules: `open_loop`, `closed_loop`, `tail_risk`, `aggregate` (call `aggregate.aggregate`)."""

from care_jax.metrics import aggregate, closed_loop, open_loop, tail_risk
from care_jax.metrics.aggregate import TABLE2_COLUMNS, table2_row
from care_jax.metrics.closed_loop import CLSConfig, score_details, score_scenario
from care_jax.metrics.open_loop import OLSConfig, horizon_points, ols, ols_from_plans, ols_masked, ols_rear_axle
from care_jax.metrics.tail_risk import ecdf, executed_risk, plan_risk, tail_risk_report

__all__ = [
    "CLSConfig", "OLSConfig", "TABLE2_COLUMNS", "aggregate", "closed_loop", "ecdf", "executed_risk",
    "horizon_points", "ols", "ols_from_plans", "ols_masked", "ols_rear_axle", "open_loop", "plan_risk",
    "score_details", "score_scenario", "table2_row", "tail_risk", "tail_risk_report",
]

"""What eval.py runs, one concern per module, imported by name
(`from care_jax.evaluation import runner`); this package re-exports nothing:

    splits       which scenarios a split name means (built-in, fresh synthetic, ScenarioNet, nuPlan)
    runner       simulate planners on a split and score every scenario (OLS, NR-CLS, R-CLS)
    report       metrics.json, clearance.npz and report.md (the paper's Table 1 and 2 layouts)
    plots        tail-risk curves, ECDF, per-type scores, GIFs
    tail_series  the per-step VaR / CVaR of the executed plans (`eval.py --tail-risk`)
    diagnose     where a learned planner fails in closed loop: first failure, executed vs best mode,
                 open- vs closed-loop drift, speed against the log (`python -m experiments.diagnose`)
"""

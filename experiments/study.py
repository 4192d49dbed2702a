"""What the reproduction study runs: the training runs, the evaluations and where they are written.

Shared by experiments/run_study.py (runs it) and experiments/make_results.py (reads it), so the
two can never disagree on a run name or an override.

Every run trains one paper variant with the `study` preset of care_jax/presets.py (the reduced
budget: see `apply_study` there and RESULTS.md) and then scores its best checkpoint with eval.py
on the same splits. Seeds change the parameter initialisation, dropout and the data order; the
dataset is shared by every run.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RUNS_DIR = ROOT / "experiments" / "runs"  # checkpoints and eval outputs (not committed)
RESULTS_DIR = ROOT / "experiments" / "results"  # summary.json + figures (committed)

VARIANTS = ("base", "base_risk", "plantf", "car", "care")
VARIANT_TITLES = {"base": "Base", "base_risk": "Base+Risk", "plantf": "PlanTF (SDE)", "car": "CAR",
                  "care": "CARE"}
SEEDS = (0, 1, 2)

# Evaluation: the first PER_TYPE scenarios of each of the 14 types of the built-in splits, and every
# real ScenarioNet scene of ../shared/data (skipped where the folder is absent).
PER_TYPE = 5
SYNTHETIC_SPLITS = ("test-random", "test-hard")
REAL_SPLITS = ("womd_scenarionet", "nuscenes_scenarionet")
EVAL_BATCH = 14  # 70 scenarios per synthetic split = 5 full batches
REFERENCE_PLANNERS = ("log_replay", "rule_based", "constant_velocity")


@dataclasses.dataclass(frozen=True)
class Run:
    name: str
    variant: str
    seed: int
    overrides: tuple = ()  # ("risk.lambda_cvar=0.25", ...): train.py --config.<key>=<value>
    group: str = "main"  # main | ablation
    what: str = ""  # one line for the tables

    @property
    def workdir(self) -> Path:
        return RUNS_DIR / self.name


@dataclasses.dataclass(frozen=True)
class Eval:
    name: str  # output folder under RUNS_DIR/eval and key in summary.json
    run: str | None  # training run whose best checkpoint is scored; None = reference planners
    select: str = "logit"  # logit | risk (the mode the checkpoint executes, eval.py --select)
    what: str = ""
    modes: tuple = ("ols", "nr_cls", "r_cls")
    real: bool = True  # also the real ScenarioNet scenes

    @property
    def out(self) -> Path:
        return RUNS_DIR / "eval" / self.name


def main_runs() -> list[Run]:
    # Seed-major order: if the study is stopped early, every variant has the same number of seeds.
    return [Run(f"{v}-s{s}", v, s, what=VARIANT_TITLES[v]) for s in SEEDS for v in VARIANTS]


def ablation_runs() -> list[Run]:
    """One seed each, against care-s0 (same seed). Two points per sweep (the default and one other
    value): what the 2-core session budget allowed; add values here and re-run to extend."""
    a = [
        ("care-lcvar4", ("risk.lambda_cvar=4.0",), "CARE, lambda_cvar 4 (default 1)"),
        ("care-alpha0.5", ("risk.alpha=0.5",), "CARE, alpha 0.5 (default 0.9)"),
        ("care-l2", ("loss.mode_score=l2",), "CARE, l2 imitation score (default nll)"),
        ("care-m0", ("loss.alm_margin=0.0",), "CARE, ALM margin m = 0 (default 0.12)"),
        ("care-noalm", ("loss.alm=False",), "CARE without the ALM constraint (MDCA kept)"),
    ]
    return [Run(f"{n}-s0", "care", 0, o, "ablation", w) for n, o, w in a]


def all_runs() -> list[Run]:
    return main_runs() + ablation_runs()


def evals() -> list[Eval]:
    """Every evaluation, in the order run_study schedules them after their training run."""
    # Ablations and risk-at-inference runs are scored closed loop only (and ablations on the
    # synthetic splits only), to fit the session budget.
    cl = ("nr_cls", "r_cls")
    out = [Eval(r.name, r.name, what=r.what) if r.group == "main" else
           Eval(r.name, r.name, what=r.what, modes=cl, real=False) for r in all_runs()]
    # Risk at inference time: the executed mode picked by the risk-aware score of training.
    out += [Eval(f"{v}-s{s}-risksel", f"{v}-s{s}", "risk", f"{VARIANT_TITLES[v]}, risk-aware mode at inference",
                 modes=cl) for s in SEEDS for v in ("care", "car")]
    out.append(Eval("reference", None, what="reference planners"))
    return out


def shared_data_root() -> Path | None:
    """The real-data folder: $CARE_JAX_SHARED_DATA, else ../shared/data beside the repository."""
    import os

    env = os.environ.get("CARE_JAX_SHARED_DATA")
    for cand in ([Path(env)] if env else []) + [ROOT.parent / "shared" / "data", Path("/work/shared/data")]:
        if cand.is_dir():
            return cand
    return None


def run_by_name(name: str) -> Run:
    for r in all_runs():
        if r.name == name:
            return r
    raise KeyError(f"no study run named {name!r}; known: {[r.name for r in all_runs()]}")

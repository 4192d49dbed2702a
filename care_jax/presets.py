"""The default config, the five paper variants and their presets, and the one validation of a config.

Each config section is built from the library dataclass that reads it, so a default lives in one
place only:

  world     -> care_jax.datatypes.WorldSizes           (padding sizes of a World)
  features  -> care_jax.datatypes.FeatureConfig        (sizes of the model inputs)
  risk      -> care_jax.risk.RiskConfig                (CVaR risk module)
  model     -> care_jax.model.ModelConfig              (planner sizes, ego encoder)
  loss      -> care_jax.training.losses.LossConfig     (mode choice, KL weight, ALM)
  train     -> care_jax.training.config.TrainConfig    (optimiser, schedule, steps, checkpoints)
  data      -> care_jax.data.build.DataConfig          (dataset source, size, build, cache, loader)
  augment   -> care_jax.data.augment.AugmentConfig     (state perturbation, PlanTF's values)
  synthetic -> care_jax.data.synthetic.SyntheticConfig (synthetic world generator)
  sim       -> care_jax.sim.rollout.SimConfig          (closed-loop rollout: num_steps; the tracker,
                                                         bicycle and IDM keep their dataclass defaults)
  closed_loop -> care_jax.training.closed_loop_config.ClosedLoopConfig (closed-loop fine-tuning)

    config = get_config("car:smoke")        # = variant_config("car", "smoke")
    check_config(config)                    # ConfigError naming every bad field

`configs/<variant>.py` in the repository call `variant_config`; a preset name (`care:smoke`) given
to `--config` is read by `get_config` here (care_jax.config_util.load_config).
"""

from __future__ import annotations

from typing import Any

import ml_collections

from care_jax import datatypes
from care_jax.config_util import ConfigError, section
from care_jax.data.augment import AugmentConfig
from care_jax.data.build import DataConfig
from care_jax.data.synthetic import SyntheticConfig
from care_jax.model.config import ModelConfig
from care_jax.risk import RiskConfig
from care_jax.sim.rollout import SimConfig
from care_jax.training.closed_loop_config import ClosedLoopConfig
from care_jax.training.config import TrainConfig
from care_jax.training.losses import LossConfig

SECTIONS = {
    "world": datatypes.WorldSizes, "features": datatypes.FeatureConfig, "risk": RiskConfig, "model": ModelConfig,
    "loss": LossConfig, "train": TrainConfig, "data": DataConfig, "augment": AugmentConfig,
    "synthetic": SyntheticConfig, "sim": SimConfig, "closed_loop": ClosedLoopConfig,
}
SIM_FIELDS = ("num_steps",)  # the sim fields a config sets (reactive / open_loop are chosen per evaluation mode)

VARIANTS = {
    # variant: (ego encoder, risk module, ALM constraint)
    "base": ("mlp", False, False),
    "base_risk": ("mlp", True, False),
    "plantf": ("sde", False, False),
    "car": ("mdca", False, True),
    "care": ("mdca", True, True),
}
PRESETS = ("", "paper", "smoke", "study", "cpu", "closed_loop")
# What a variant without a preset name trains (`python train.py --config configs/care.py`, `care-train
# --config care`): the CPU recipe that is shown to drive (checkpoints/care, issue 13). "paper" gives
# the paper's sizes (default_config), which has not been trained to the end here.
DEFAULT_PRESET = "cpu"


def default_config() -> ml_collections.ConfigDict:
    """Every section at its dataclass defaults (variant care, paper sizes)."""
    c = ml_collections.ConfigDict()
    c.variant = "care"
    c.seed = 0
    for name, cls in SECTIONS.items():
        c[name] = section(cls, SIM_FIELDS if cls is SimConfig else None)
    return c


def get_config(spec: str | None = None) -> ml_collections.ConfigDict:
    """The default config (None), or the preset named `variant[:preset]`, e.g. 'car:smoke'."""
    if not spec:
        return default_config()
    variant, _, preset = spec.partition(":")
    return variant_config(variant, preset)


def variant_config(variant: str, arg: str | None = None) -> ml_collections.ConfigDict:
    """The config of one paper variant; `arg` = None/'' (DEFAULT_PRESET: the CPU recipe, `cpu`),
    'paper' (the paper's sizes, every section at its dataclass defaults), 'smoke' (tiny, a few
    minutes on 2 CPU cores), 'study' (the reduced budget of experiments/) or 'cpu' (the default)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {sorted(VARIANTS)}")
    c = default_config()
    c.variant = variant
    c.model.ego_encoder, c.loss.risk, c.loss.alm = VARIANTS[variant]
    if arg in (None, ""):
        arg = DEFAULT_PRESET
    if arg == "paper":
        return c
    if arg == "smoke":
        return apply_smoke(c)
    if arg == "study":
        return apply_study(c)
    if arg == "cpu":
        return apply_cpu(c)
    if arg == "closed_loop":
        return apply_closed_loop(apply_cpu(c))
    raise ValueError(f"unknown config preset {arg!r} for {variant}; expected one of {PRESETS}")


def apply_smoke(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Small model, small inputs, few steps: a whole run (dataset build included) that learns in
    a few minutes on 2 CPU cores (BENCHMARKS.md, start-up) and leaves a checkpoint eval can score."""
    c.features.num_agents = 8
    c.features.max_polylines = 48
    c.model.dim = 32
    c.model.encoder_depth = 2
    c.model.num_heads = 4
    c.model.ego_heads = 4
    c.model.nat_depths = (1, 1, 1)
    c.model.nat_heads = (1, 2, 4)
    c.model.drop_path = 0.1
    c.train.batch_size = 16
    c.train.num_steps = 400
    c.train.warmup_steps = 20
    c.train.log_every = 20
    c.train.eval_every = 100
    c.train.eval_batches = 4
    c.data.num_scenes = 160
    return c


def apply_study(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The reduced budget of the reproduction study (experiments/run_study.py, RESULTS.md): a
    quarter-width, 3-layer PlanTF (dim 32) trained for 800 steps of 32 samples on a 1,200-scene
    synthetic set, sized so that one run takes about 5 minutes on one CPU core and 22 runs plus
    their evaluation fit a 2-core machine in about 1.5 hours.
    Every variant and seed shares this dataset (the data section does not depend on the seed)."""
    c = apply_smoke(c)
    c.features.num_agents = 16
    c.features.max_polylines = 64
    c.model.encoder_depth = 3
    c.model.num_heads = 4
    c.train.batch_size = 32
    c.train.num_steps = 800
    c.train.warmup_steps = 50
    c.train.log_every = 50
    c.train.eval_every = 400
    c.train.eval_batches = 8
    c.data.num_scenes = 1200
    c.data.loader_workers = 1
    return c


def apply_cpu(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The default recipe (configs/care.py; the shipped checkpoints were trained by it with best/
    by the validation loss): the study's 3-layer model at width 32, 12,000 steps of 32 samples
    over 8,000 synthetic scenes with a training frame every 1 s from t = 2 s to 16 s (the late ones
    with a partly valid future, masked), the body-circle risk geometry, and PlanTF's state dropout
    on MDCA's v / a / steer tokens (not in the paper: without it the planner keeps its current
    speed, docs/training.md). It is the scaling curve's point w32-s12000 with `--set
    model.mdca_state_dropout=0.75`, and its best/ chosen by the closed-loop validation score
    (tests/test_scaling.py checks the two configs are equal up to the selection fields)."""
    c = apply_study(c)  # width 32, warm-up 50 and log every 50 come from there
    c.model.mdca_state_dropout = 0.75
    c.train.num_steps = 12000
    # best/ = the highest closed-loop validation score (val:10, 140 scenes of a seed range of their
    # own) among 12 evaluations: the driving of neighbouring checkpoints swings by 10-20 points,
    # and the validation loss does not track it (docs/training.md, "Model selection")
    c.train.eval_every = 1000
    c.train.cl_val_per_type = 10
    c.train.best_metric = "cl_score"
    c.data.num_scenes = 8000
    c.data.frames_per_scene = 0
    c.data.min_future_steps = 10
    c.risk.geometry = "circles"
    return c


def apply_closed_loop(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Closed-loop fine-tuning (care_jax.training.closed_loop, docs/closed_loop_training.md) of the
    CPU recipe's model: starts from checkpoints/care (care variant; others name their own
    checkpoint with --config.closed_loop.init_from), 8 scenes a step, a short budget. The horizon,
    the weights and the learning rate are those of the fine-tuning run that scored best on the
    closed-loop validation split: with the open-loop term at full weight and 3 s horizons the
    validation score fell below the starting checkpoint's (docs/closed_loop_training.md)."""
    c.closed_loop.enabled = True
    if c.variant == "care":
        c.closed_loop.init_from = "checkpoints/care"
    c.closed_loop.horizon = 50
    c.closed_loop.open_loop_weight = 0.2
    c.closed_loop.drivable_weight = 5.0
    c.train.batch_size = 8
    c.train.num_steps = 600
    c.train.lr = 5e-5
    c.train.min_lr = 1e-7
    c.train.warmup_steps = 20
    c.train.log_every = 10
    c.train.eval_every = 200
    c.train.eval_batches = 4
    return c


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------


def check_config(config: Any) -> None:
    """Build every section's dataclass (each checks its own fields in __post_init__) before any
    work starts; raises one ConfigError naming every bad field, its value and what is expected."""
    errors: list[str] = []
    for name, cls in SECTIONS.items():
        try:
            cls.from_config(config[name])
        except ConfigError as e:  # the message names the fields already
            errors.append(str(e))
        except (KeyError, TypeError, ValueError) as e:  # a missing section, a wrong type, RiskConfig's checks
            errors.append(f"{name}: {e}")
    if errors:
        raise ConfigError(f"invalid config ({len(errors)} problem(s)): " + "; ".join(errors))

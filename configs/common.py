"""Shared configuration for every variant. Each section mirrors a library dataclass:

  world     -> care_jax.datatypes.WorldSizes        (padding sizes of a World)
  features  -> care_jax.datatypes.FeatureConfig     (sizes of the model inputs)
  risk      -> care_jax.risk.RiskConfig         (CVaR risk module)
  model     -> care_jax.model (planner sizes, ego encoder)
  loss      -> care_jax.training.losses         (mode choice, KL weight, ALM)
  train     -> care_jax.training.loop           (optimizer, schedule, steps, checkpoints)
  data      -> care_jax.data (dataset source, size, cache)
  sim       -> care_jax.sim (closed-loop rollout)

Variants (configs/base.py, ...) call `get_config()` here and change what differs.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.variant = "care"
    c.seed = 0

    c.world = ml_collections.ConfigDict(dict(
        num_steps=171, history_steps=21, max_agents=64, max_lanes=96, lane_points=33, max_successors=4,
        max_crosswalks=8, crosswalk_points=8, max_drivable=32, drivable_points=64, max_route=32,
    ))
    c.features = ml_collections.ConfigDict(dict(
        num_agents=32, history_steps=21, future_steps=80, max_polylines=150, polyline_points=21,
        map_radius=100.0, dt=0.1,
    ))
    # Defaults and reasons are documented on care_jax.risk.RiskConfig.
    c.risk = ml_collections.ConfigDict(dict(
        r_ego=1.5, r_obs=1.0, beta_clr=5.0, margin_clr=1.0, alpha=0.9, lambda_cvar=1.0, norm_clip=3.0,
    ))
    # Planner (care_jax.model.build_model). PlanTF's released sizes.
    c.model = ml_collections.ConfigDict(dict(
        dim=128, encoder_depth=4, num_heads=8, mlp_ratio=4.0, drop_path=0.2, num_modes=6,
        ego_encoder="mdca",  # mlp (Base, Base+Risk) | sde (PlanTF) | mdca (CAR, CARE)
        ego_heads=4, state_dropout=0.75,  # SDE only: p of masking each of v, a, steer in training
        nat_depths=(2, 2, 2), nat_heads=(2, 4, 8), nat_kernels=(3, 3, 5), nat_mlp_ratio=3.0,
        # Map compaction: encode only valid polylines, gathered into a static buffer of
        # map_capacity polylines per sample (averaged over a group of samples). 0 = off.
        map_capacity=0, map_groups=1,
        fpn_tail_only=True,  # agent FPN computed only where the output needs it (exact; False = full)
    ))
    # Loss (care_jax.training.losses / alm).
    c.loss = ml_collections.ConfigDict(dict(
        risk=True,  # risk-aware mode choice + soft-target KL (Base+Risk, CARE)
        mode_score="nll",  # risk-aware imitation score: nll (paper eq. 13) | l2 (PlanTF summed L2)
        lambda_kl=0.5,  # weight of KL(q || p), eq. 18
        reg_weight=1.0, cls_weight=1.0, agent_weight=1.0,
        alm=True,  # MDCA attention constraint (CAR, CARE)
        alm_margin=0.12, alm_rho=3.0,
    ))
    # Optimiser and loop (care_jax.training).
    c.train = ml_collections.ConfigDict(dict(
        batch_size=32, epochs=20, num_steps=0,  # num_steps > 0 overrides epochs
        lr=1e-3, min_lr=1e-6, weight_decay=1e-4, b1=0.9, b2=0.999,
        schedule="cosine",  # cosine (warm-up + cosine) | constant
        warmup_epochs=3, warmup_steps=0,  # warmup_steps > 0 overrides warmup_epochs
        lr_per_epoch=False,  # PlanTF steps its schedule once per epoch
        grad_clip=5.0,  # global-norm clip; 0 = off
        augment=True,  # state perturbation (care_jax.data.augment.perturb), training only
        nonfinite="skip",  # skip | stop: what to do on a non-finite loss or gradient
        log_every=50, eval_every=0,  # eval_every 0 = once per epoch
        ckpt_every=0, keep=3,  # ckpt_every 0 = at every eval
        eval_batches=0,  # 0 = the whole validation split
        eval_at_start=True,  # log val/* at step 0 (the untrained baseline)
        best_metric="task",  # validation metric for best/ (task: comparable across lambda values)
    ))
    # Data (care_jax.data: build.default_dataset reads this section; the loader batches it).
    c.data = ml_collections.ConfigDict(dict(
        # synthetic | nuplan | scenarionet (a World source, built and cached by
        # care_jax.data.default_dataset) | random (random test batches: no learning signal
        # beyond a toy ego future; tests and benchmarks only, never a silent fallback)
        source="synthetic",
        num_scenes=2000, stride=10, frames_per_scene=4, val_fraction=0.05, test_fraction=0.05,
        split_seed=0, seed=0, tasks_per_job=32, workers=1, cache_dir="~/.cache/care_jax/datasets",
        loader_workers=2, shuffle_seed=0,
        num_train=0,  # random source only: nominal epoch size in samples (0 = 100k batches)
    ))
    # State perturbation (care_jax.data.augment.AugmentConfig; PlanTF's training values).
    c.augment = ml_collections.ConfigDict(dict(
        prob=0.5, low=(-1.0, -0.75, -0.35, -1.0, -0.5, -0.2), high=(1.0, 0.75, 0.35, 1.0, 0.5, 0.2),
        rear_to_center=1.461, num_check_agents=10,
    ))
    # Synthetic world generator (care_jax.data.synthetic.SyntheticConfig).
    c.synthetic = ml_collections.ConfigDict(dict(
        traffic_gap=22.0, p_risk=0.6, p_bicycle=0.35, max_attempts=6, random_transform=True,
    ))
    # Closed-loop simulation (care_jax.sim.rollout.SimConfig; tracker/bicycle/idm keep their defaults).
    c.sim = ml_collections.ConfigDict(dict(num_steps=150))
    return c


VARIANTS = {
    # variant: (ego encoder, risk module, ALM constraint)
    "base": ("mlp", False, False),
    "base_risk": ("mlp", True, False),
    "plantf": ("sde", False, False),
    "car": ("mdca", False, True),
    "care": ("mdca", True, True),
}


def variant_config(variant: str, arg: str | None = None) -> ml_collections.ConfigDict:
    """The config of one paper variant; `arg` = None/'' (full run), 'smoke' (tiny, < 3 min on 2 CPU
    cores) or 'study' (the reduced budget of experiments/, a few minutes on one CPU core)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {sorted(VARIANTS)}")
    c = get_config()
    c.variant = variant
    enc, risk, alm = VARIANTS[variant]
    c.model.ego_encoder = enc
    c.loss.risk = risk
    c.loss.alm = alm
    if arg in (None, ""):
        return c
    if arg == "smoke":
        return apply_smoke(c)
    if arg == "study":
        return apply_study(c)
    raise ValueError(f"unknown config preset {arg!r} for {variant}; expected '', 'smoke' or 'study'")


def apply_smoke(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Small model, small inputs, few steps: a whole run (dataset build included) that learns in
    well under 3 minutes on 2 CPU cores and leaves a checkpoint eval can score."""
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

"""The car variant (care_jax.presets.VARIANTS): `--config configs/car.py` (the default preset,
`cpu`: the CPU recipe of checkpoints/care, width 32, 12,000 steps; about 1 h on one CPU core plus the
dataset build), `configs/car.py:paper` (the paper's sizes: d 128, 4 layers, 20 epochs),
`configs/car.py:smoke` (a tiny run, a few minutes on 2 CPU cores; BENCHMARKS.md, start-up) or
`configs/car.py:study` (the study's reduced budget). Outside the repository the preset name
`car[:preset]` does the same."""

from care_jax.presets import variant_config


def get_config(arg=None):
    return variant_config("car", arg)

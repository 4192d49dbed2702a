"""The care variant (care_jax.presets.VARIANTS): `--config configs/care.py` (the default preset,
`cpu`: the CPU recipe of checkpoints/care, width 32, 12,000 steps; about 1 h on one CPU core plus the
dataset build), `configs/care.py:paper` (the paper's sizes: d 128, 4 layers, 20 epochs),
`configs/care.py:smoke` (a tiny run, a few minutes on 2 CPU cores; BENCHMARKS.md, start-up) or
`configs/care.py:study` (the study's reduced budget). Outside the repository the preset name
`care[:preset]` does the same."""

from care_jax.presets import variant_config


def get_config(arg=None):
    return variant_config("care", arg)

"""The care variant (care_jax.presets.VARIANTS): `--config configs/care.py` (paper sizes),
`configs/care.py:smoke` (a tiny run, a few minutes on 2 CPU cores; BENCHMARKS.md, start-up), `configs/care.py:study` (the study's
reduced budget) or `configs/care.py:cpu` (the recipe of checkpoints/care, ~31 min on one CPU core). Outside the repository the preset name `care[:smoke]` does the same."""

from care_jax.presets import variant_config


def get_config(arg=None):
    return variant_config("care", arg)

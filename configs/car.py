"""The car variant (care_jax.presets.VARIANTS): `--config configs/car.py` (paper sizes),
`configs/car.py:smoke` (a tiny run, a few minutes on 2 CPU cores; BENCHMARKS.md, start-up) or `configs/car.py:study` (the study's
reduced budget). Outside the repository the preset name `car[:smoke]` does the same."""

from care_jax.presets import variant_config


def get_config(arg=None):
    return variant_config("car", arg)

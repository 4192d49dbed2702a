"""The plantf variant (care_jax.presets.VARIANTS): `--config configs/plantf.py` (paper sizes),
`configs/plantf.py:smoke` (a tiny run, a few minutes on 2 CPU cores; BENCHMARKS.md, start-up) or `configs/plantf.py:study` (the study's
reduced budget). Outside the repository the preset name `plantf[:smoke]` does the same."""

from care_jax.presets import variant_config


def get_config(arg=None):
    return variant_config("plantf", arg)

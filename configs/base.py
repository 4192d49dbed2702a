"""The base variant (care_jax.presets.VARIANTS): `--config configs/base.py` (paper sizes),
`configs/base.py:smoke` (a tiny run, a few minutes on 2 CPU cores; BENCHMARKS.md, start-up) or `configs/base.py:study` (the study's
reduced budget). Outside the repository the preset name `base[:smoke]` does the same."""

from care_jax.presets import variant_config


def get_config(arg=None):
    return variant_config("base", arg)

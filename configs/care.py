"""The care variant (care_jax.presets.VARIANTS): `--config configs/care.py` (paper sizes),
`configs/care.py:smoke` (a tiny run, < 3 min on 2 CPU cores) or `configs/care.py:study` (the study's
reduced budget). Outside the repository the preset name `care[:smoke]` does the same."""

from care_jax.presets import variant_config


def get_config(arg=None):
    return variant_config("care", arg)

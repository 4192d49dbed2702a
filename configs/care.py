"""care variant (see configs/common.py VARIANTS). Presets: `--config configs/care.py` (paper
sizes) or `--config configs/care.py:smoke` (tiny run, < 3 min on 2 CPU cores)."""

from configs.common import variant_config


def get_config(arg=None):
    return variant_config("care", arg)

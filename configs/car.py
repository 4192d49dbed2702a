"""car variant (see configs/common.py VARIANTS). Presets: `--config configs/car.py` (paper
sizes) or `--config configs/car.py:smoke` (tiny run, < 3 min on 2 CPU cores)."""

from configs.common import variant_config


def get_config(arg=None):
    return variant_config("car", arg)

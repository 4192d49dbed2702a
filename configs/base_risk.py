"""base_risk variant (see configs/common.py VARIANTS). Presets: `--config configs/base_risk.py` (paper
sizes) or `--config configs/base_risk.py:smoke` (tiny run, < 3 min on 2 CPU cores)."""

from configs.common import variant_config


def get_config(arg=None):
    return variant_config("base_risk", arg)

"""The shared configuration now lives in the library (care_jax/presets.py: each section is built from
the dataclass that reads it); these names stay importable for scripts written against this file."""

from care_jax.presets import VARIANTS, apply_smoke, apply_study, get_config, variant_config

__all__ = ["VARIANTS", "apply_smoke", "apply_study", "get_config", "variant_config"]

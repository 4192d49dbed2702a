"""Data: sources -> World (synthetic, nuplan, scenarionet), World@t -> ModelInputs (features),
augmentation, dataset build (build, dataset, parallel) and the batch loader (loader).

Submodules are imported lazily so that `import care_jax.data` stays cheap.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "default_dataset": ("care_jax.data.build", "default_dataset"),
    "build_dataset": ("care_jax.data.build", "build_dataset"),
    "register_source": ("care_jax.data.build", "register_source"),
    "Loader": ("care_jax.data.loader", "Loader"),
    "DatasetError": ("care_jax.data.dataset", "DatasetError"),
    "build_features": ("care_jax.data.features", "build"),
    "perturb": ("care_jax.data.augment", "perturb"),
}


def __getattr__(name):
    if name in _LAZY:
        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'care_jax.data' has no attribute {name!r}")

"""Data: sources -> World, World@t -> ModelInputs, and the dataset pipeline.

Sources (each yields `datatypes.World`s):
  synthetic/   the scenario generator (road map, scenarios, simulation, checks; `generate()`)
  nuplan/      nuPlan log databases + GeoPackage city maps, without the devkit
  scenarionet  ScenarioNet pickles (Waymo, nuScenes)
Features:
  features     World at time t -> ModelInputs (the one builder of training and simulation)
  augment      state perturbation of ModelInputs (training)
Pipeline:
  build        sources -> dataset (registry of sources, `build_dataset`, `default_dataset`)
  dataset      the on-disk format (shards, manifest, atomic writes)
  parallel     local process pool for build tasks; ray_backend the optional Ray one
  loader       batches of ModelInputs from a built dataset
"""

from care_jax.data.augment import perturb
from care_jax.data.build import build_dataset, default_dataset, register_source
from care_jax.data.dataset import DatasetError
from care_jax.data.features import build as build_features
from care_jax.data.loader import Loader

__all__ = ["DatasetError", "Loader", "build_dataset", "build_features", "default_dataset", "perturb",
           "register_source"]

"""Tiny configs and batches shared by the model/training tests (keep compile times small)."""

from pathlib import Path

import numpy as np

from care_jax.datatypes import FeatureConfig
from care_jax.presets import variant_config
from care_jax.training.batches import random_inputs


def tiny_config(variant="care"):
    c = variant_config(variant, "paper")
    c.features.num_agents = 4
    c.features.max_polylines = 6
    c.features.future_steps = 16
    c.model.dim = 16
    c.model.encoder_depth = 1
    c.model.num_heads = 2
    c.model.ego_heads = 2
    c.model.num_modes = 3
    c.model.nat_depths = (1, 1, 1)
    c.model.nat_heads = (1, 1, 2)
    c.train.batch_size = 4
    c.train.num_steps = 6
    c.train.warmup_steps = 2
    c.train.log_every = 2
    c.train.eval_every = 3
    c.train.eval_batches = 1
    c.train.augment = False
    c.data.source = "random"
    c.data.num_train = 64
    return c


def tiny_batch(config, batch=None, seed=0, **kw):
    fc = FeatureConfig.from_config(config.features)
    return random_inputs(np.random.default_rng(seed), fc, batch or config.train.batch_size, **kw)


import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def fast_compile():
    """XLA with most optimisations off: same numerics class, several times faster to compile."""
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


def report_table1(path) -> dict:
    """{planner: {column: cell}} of Table 1 of an eval.py report.md."""
    section = Path(path).read_text().split("## Table 1", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("|")]
    head = [c.strip() for c in rows[0].strip("|").split("|")]
    out = {}
    for row in rows[2:]:
        cells = [c.strip() for c in row.strip("|").split("|")]
        out[cells[0]] = dict(zip(head[1:], cells[1:]))
    return out

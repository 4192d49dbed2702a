"""features.build (jit + vmap) vs the loop-based NumPy reference of tests/test_features.py.

    PYTHONPATH=$PWD python bench/features_bench.py [--batch 32] [--repeats 5] [--ref-samples 8]

Default WorldSizes / FeatureConfig (64 agents, 96 lanes, 32 agent slots, 150 polylines). Both
sides run in this process on the same randomised worlds; prints samples/s and the ratio.
"""

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_features import random_world, reference  # noqa: E402

from care_jax import datatypes  # noqa: E402
from care_jax.data import features as features_lib  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--ref-samples", type=int, default=8)
    a = p.parse_args()
    sizes, cfg = datatypes.WorldSizes(), datatypes.FeatureConfig()
    worlds = [random_world(s, sizes) for s in range(a.batch)]
    ts = np.full((a.batch,), sizes.now, np.int32)
    stacked = datatypes.to_jax(datatypes.stack_worlds(worlds))
    fn = jax.jit(jax.vmap(lambda w, t: features_lib.build(w, t, cfg)))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(stacked, jnp.asarray(ts)))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(a.repeats):
        jax.block_until_ready(fn(stacked, jnp.asarray(ts)))
    jax_rate = a.batch * a.repeats / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for w in worlds[: a.ref_samples]:
        reference(w, sizes.now, cfg)
    ref_rate = a.ref_samples / (time.perf_counter() - t0)
    print(f"device={jax.devices()[0].platform} batch={a.batch} compile={compile_s:.1f}s")
    print(f"features.build jit+vmap : {jax_rate:9.1f} samples/s")
    print(f"NumPy loop reference    : {ref_rate:9.1f} samples/s")
    print(f"ratio jax / numpy       : {jax_rate / ref_rate:9.1f}x")


if __name__ == "__main__":
    main()

"""Loader throughput at batch 32 on a dataset of default-sized samples.

    PYTHONPATH=$PWD python bench/loader_bench.py [--scenes 48] [--batches 40] [--workers 0 2]

Builds (once, in --dir) a dataset from hand-made worlds with the default WorldSizes /
FeatureConfig (the same sample sizes as the real datasets), then times full epochs of
Loader(batch_size=32) for each worker count and compares with the training step's rough rate
(10-30 samples/s for the PlanTF-size model on this CPU): the loader must be >= 3x faster.
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from care_jax import testing
from care_jax import datatypes
from care_jax.data import build
from care_jax.data import loader as loader_lib
TRAIN_RATE = 30.0  # samples/s, upper end of the training-step estimate


def _tasks(args, cfg):
    return list(range(int(args["num"])))


def _load(seed, args, cfg):
    rng = np.random.default_rng(seed)
    agents = tuple(testing.AgentSpec(float(rng.uniform(-60, 60)), float(rng.uniform(-8, 8)), float(rng.uniform(-5, 10)))
                   for _ in range(40))
    yield testing.straight_road(datatypes.WorldSizes(), num_lanes=4, agents=agents, scenario_id=f"bench-{seed}")


build.register_source("bench_stub", _tasks, _load)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--scenes", type=int, default=48)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--dir", default=None)
    a = p.parse_args()
    root = Path(a.dir or tempfile.mkdtemp(prefix="loader_bench_"))
    t0 = time.perf_counter()
    out = build.build_dataset("bench_stub", root / "ds", None, build.BuildOptions(stride=10, frames_per_scene=0,
                          val_fraction=0.0, test_fraction=0.0, tasks_per_job=8), {"num": a.scenes}, progress=False)
    build_s = time.perf_counter() - t0
    size_mb = sum(f.stat().st_size for f in (out / "train").glob("*.npz")) / 1e6
    print(f"dataset: {out} ({size_mb:.1f} MB on disk, built in {build_s:.1f}s)")
    for w in a.workers:
        ld = loader_lib.Loader(out, "train", batch_size=32, workers=w, process_index=0, process_count=1,
                       num_epochs=a.epochs, shards_per_group=2)
        first = time.perf_counter()
        it = iter(ld)
        next(it)  # worker start-up and the first group are not steady state
        t0 = time.perf_counter()
        n = sum(1 for _ in it)
        dt = time.perf_counter() - t0
        ld.close()
        rate = n * 32 / dt
        print(f"workers={w}: {rate:8.1f} samples/s over {n} batches (first batch {t0 - first:.2f}s); "
              f"{rate / TRAIN_RATE:.1f}x the ~{TRAIN_RATE:.0f} samples/s training step")


if __name__ == "__main__":
    main()

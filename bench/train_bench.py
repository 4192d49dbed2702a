"""Training-step benchmark at the paper's sizes, every number measured side by side in one run.

    PYTHONPATH=$PWD python bench/train_bench.py                     # all variants (~15 min on 2 cores)
    PYTHONPATH=$PWD python bench/train_bench.py --variants base,care --steps 3

Per variant: train-step samples/s (batch 32; 33 agent tokens x 21 steps all valid; 150 polylines
of 20 points, 130 valid), XLA cost-analysis FLOPs per step, achieved FLOP/s as a fraction of a
2048^2 f32 matmul's FLOP/s measured in the same run, memory (XLA memory analysis), compile time.
Also: map compaction on/off, risk+ALM overhead on the Base model, a per-module forward profile,
inference throughput. The PlanTF PyTorch peer (8.0 samples/s at ~52% of a 68 GFLOP/s ceiling,
143 GFLOP/step) is compared through the ceiling ratio: peer-equivalent samples/s =
ours x 68 / our_ceiling.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from care_jax.model import build_model  # noqa: E402
from care_jax.model.encoders import AgentHistoryEncoder, MapEncoder  # noqa: E402
from care_jax.training.batches import random_inputs  # noqa: E402
from care_jax.training.loop import Trainer, make_mesh  # noqa: E402
from care_jax.datatypes import FeatureConfig  # noqa: E402
from configs.common import variant_config  # noqa: E402

PEER_SPS, PEER_CEIL, PEER_FRAC, PEER_GFLOP = 8.0, 68.0, 0.52, 143.0


def timeit(fn, reps):
    fn()  # warm
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), min(ts)


def matmul_ceiling(reps=5):
    a = jnp.ones((2048, 2048), jnp.float32)
    f = jax.jit(lambda x, y: x @ y)
    med, best = timeit(lambda: f(a, a).block_until_ready(), reps)
    return 2 * 2048**3 / best / 1e9, 2 * 2048**3 / med / 1e9


def batch_for(c, seed=0, valid=130):
    fc = FeatureConfig.from_config(c.features)
    return random_inputs(np.random.default_rng(seed), fc, c.train.batch_size, agent_frac=1.0,
                         map_valid_count=valid, full_points=True)


def bench_train(c, batch, steps):
    t = time.perf_counter()
    tr = Trainer(c, 100_000, batch, mesh=make_mesh(jax.devices()[:1]), augment=None)
    s = tr.initial_state()
    b = tr.put(batch)
    comp = tr.train_step.lower(s, b).compile()
    compile_s = time.perf_counter() - t
    cost = comp.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", 0.0))
    mem = comp.memory_analysis()
    mem_mb = None
    if mem is not None:
        mem_mb = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes) / 2**20
    holder = {"s": s}

    def one():
        holder["s"], m = tr.train_step(holder["s"], b)
        jax.block_until_ready(m["loss"])

    med, best = timeit(one, steps)
    return dict(compile_s=compile_s, gflop=flops / 1e9, mem_mb=mem_mb, step_s=med, step_best_s=best,
                sps=c.train.batch_size / med, gflops=flops / 1e9 / med), tr, holder["s"]


def module_profile(c, batch, params, reps):
    """Forward time of the agent encoder, the map encoder (dense, and compacted) and the whole model."""
    m = c.model
    x = jax.tree.map(jnp.asarray, batch)
    out = {}
    for fpn in ("full", "tail"):
        ag = AgentHistoryEncoder(m.dim, tuple(m.nat_depths), tuple(m.nat_heads), tuple(m.nat_kernels), m.nat_mlp_ratio,
                                 m.drop_path, fpn == "tail")
        fa = jax.jit(lambda p, h, ag=ag: ag.apply({"params": p}, h, False))
        out[f"agent_encoder(fpn={fpn})"] = timeit(lambda: fa(params["agent_encoder"], x.agent_hist).block_until_ready(), reps)[0]
    for cap in (0, 136):
        me = MapEncoder(m.dim, cap, 1)
        fm = jax.jit(lambda p, i: me.apply({"params": p}, i)[0])
        out[f"map_encoder(cap={cap})"] = timeit(lambda: fm(params["map_encoder"], x).block_until_ready(), reps)[0]
    model = build_model(c, map_groups=1)
    ff = jax.jit(lambda p, i: model.apply({"params": p}, i, train=False).trajectory)
    out["full_forward"] = timeit(lambda: ff(params, x).block_until_ready(), reps)[0]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--variants", default="base,base_risk,plantf,car,care")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--out", default="bench/results/train_bench.jsonl")
    ap.add_argument("--cases", default="", help="override: name:map_capacity:fpn(tail|full),... e.g. base:0:full,base:136:tail")
    ap.add_argument("--no-profile", action="store_true")
    args = ap.parse_args()
    rows = []
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    outf = open(args.out, "w")

    def emit(row):
        rows.append(row)
        print(json.dumps(row), flush=True)
        outf.write(json.dumps(row) + "\n")
        outf.flush()

    ceil_best, ceil_med = matmul_ceiling()
    emit({"what": "matmul_2048_f32", "gflops_best": ceil_best, "gflops_median": ceil_med, "devices": str(jax.devices())})
    cases = [(v, 0, "tail") for v in args.variants.split(",")]
    cases += [("base", 136, "tail"), ("care", 136, "tail")]  # map compaction: 136/sample buffer (130 valid)
    cases += [("base+risk+alm", 0, "tail")]  # the Base model with the risk module and ALM switched on
    if args.cases:
        cases = [(a, int(b), f) for a, b, f in (x.split(":") for x in args.cases.split(","))]
    base_tr = None
    for name, cap, fpn in cases:
        v = "base" if name == "base+risk+alm" else name
        c = variant_config(v)
        c.train.batch_size = args.batch
        c.train.augment = False
        c.model.map_capacity = cap
        c.model.fpn_tail_only = fpn == "tail"
        if name == "base+risk+alm":
            c.loss.risk, c.loss.alm = True, True
        batch = batch_for(c)
        r, tr, s = bench_train(c, batch, args.steps)
        r.update(what="train_step", variant=name, map_capacity=cap, fpn=fpn, batch=args.batch,
                 frac_of_ceiling=r["gflops"] / ceil_best,
                 peer_equiv_sps=r["sps"] * PEER_CEIL / ceil_best)
        r["ratio_vs_peer"] = r["peer_equiv_sps"] / PEER_SPS
        emit(r)
        if name == "base" and base_tr is None:
            base_tr = (c, batch, s)
        ceil_best2, _ = matmul_ceiling(3)  # re-measure: the machine is shared
        emit({"what": "matmul_2048_f32_recheck", "gflops_best": ceil_best2})
    if base_tr is not None and not args.no_profile:
        c, batch, s = base_tr
        prof = module_profile(c, batch, jax.device_get(s.params), max(args.steps, 3))
        emit({"what": "forward_profile_base", **prof})
        model = build_model(c, map_groups=1)
        f = jax.jit(lambda p, i: model.apply({"params": p}, i, train=False).trajectory)
        x = jax.tree.map(jnp.asarray, batch)
        p = jax.device_get(s.params)
        t32 = timeit(lambda: f(p, x).block_until_ready(), 3)[0]
        x1 = jax.tree.map(lambda a: a[:1], x)
        t1 = timeit(lambda: f(p, x1).block_until_ready(), 5)[0]
        emit({"what": "inference_base", "batch32_sps": args.batch / t32, "batch1_latency_ms": 1000 * t1,
              "batch1_sps": 1 / t1})
    outf.close()


if __name__ == "__main__":
    main()

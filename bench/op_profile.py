"""Per-HLO-op profile of the compiled train step: one traced call, events summed per op (over
XLA's threads), grouped by kind and by model module (from the ops' op_name metadata).

    PYTHONPATH=$PWD python bench/op_profile.py --case care:136:tail --top 30

Uses `--xla_cpu_enable_xprof_traceme=true` and JAX's ProfileData reader; numbers are seconds of
op time summed over threads (the step's wall time is printed too).
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from care_jax import xla_setup  # noqa: E402

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()
xla_setup.configure()  # CARE_JAX_XLA_SETUP=0 profiles XLA's defaults

import jax  # noqa: E402
from jax._src.profiler import ProfileData  # noqa: E402

from bench.train_bench import bench_batch, case_config  # noqa: E402
from care_jax.training.loop import Trainer, make_mesh  # noqa: E402


def op_times(compiled, state, batch) -> tuple[dict, float]:
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        t = time.perf_counter()
        state, m = compiled(state, batch)
        jax.block_until_ready(m)
        wall = time.perf_counter() - t
        jax.profiler.stop_trace()
        data = ProfileData.from_file(glob.glob(d + "/**/*.xplane.pb", recursive=True)[0])
        agg = collections.defaultdict(float)
        for plane in data.planes:
            for line in plane.lines:
                if "Eigen" not in line.name and "PjRt" not in line.name:
                    continue
                for ev in line.events:
                    if not ev.name.startswith("ThunkExecutor"):
                        agg[ev.name] += ev.duration_ns / 1e9
    return agg, wall


def module_of(op_name: str) -> str:
    on = re.sub(r"jit\([^)]*\)/", "", op_name)
    side = "bwd" if "transpose(" in on else "fwd"
    names = [p for p in on.split("/") if p and not p.startswith(("jvp", "transpose", "jit(", "vmap", "pjit"))]
    return f"{side} {'/'.join(names[:2]) or '(no metadata)'}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="care:136:tail")
    ap.add_argument("--top", type=int, default=30)
    args = ap.parse_args()
    name, cap, fpn = args.case.split(":")
    c = case_config(name, int(cap), fpn, 32)
    bn = bench_batch(c)
    tr = Trainer(c, 100_000, bn, mesh=make_mesh(jax.devices()[:1]), augment=None)
    state, batch = tr.initial_state(), tr.put(bn)
    compiled = tr.train_step.lower(state, batch).compile()
    hlo = compiled.as_text()
    state, m = compiled(state, batch)
    jax.block_until_ready(m)
    agg, wall = op_times(compiled, state, batch)
    meta = {}
    for mt in re.finditer(r"^\s+%([\w.\-]+) = [^\n]*?op_name=\"([^\"]*)\"", hlo, re.M):
        meta.setdefault(mt.group(1), mt.group(2))
    print(f"step wall {wall:.2f} s, op time summed over threads {sum(agg.values()):.2f} s")
    for title, key in (("kind", lambda k: re.sub(r"\.\d+$", "", k)), ("module", lambda k: module_of(meta.get(k, "")))):
        groups = collections.defaultdict(float)
        for k, v in agg.items():
            groups[key(k)] += v
        print(f"\nby {title}:")
        for g, v in sorted(groups.items(), key=lambda kv: -kv[1])[: args.top]:
            print(f"  {v:7.3f} s  {g}")
    print("\ntop ops:")
    for k, v in sorted(agg.items(), key=lambda kv: -kv[1])[: args.top]:
        print(f"  {v:7.3f} s  {k:32s} {meta.get(k, '')[:110]}")


if __name__ == "__main__":
    main()

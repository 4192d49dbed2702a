"""XLA options that make the planner's train step faster on CPU (measured in
bench/results/model.md; BENCHMARKS.md).

    from care_jax import xla_setup
    xla_setup.configure()          # first thing in an entry point, before any JAX computation

XLA reads XLA_FLAGS once, when the first computation starts the backend, so a later call has
no effect (it says so). The options only touch the CPU backend; GPU/TPU runs ignore them.
Set CARE_JAX_XLA_SETUP=0 to leave XLA_FLAGS alone (e.g. to measure XLA's defaults).
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger("care_jax.xla_setup")

# Keep reductions out of XLA CPU's YNNPACK fusions: a YNN reduce over the major axis of a
# [channels, 10^5 points] activation (layer-norm statistics, bias gradients, max over points) runs
# several times slower than XLA's own loop; the map encoder's forward + backward is ~2x faster
# without them, and the whole train step ~1.8x (bench/results/model.md).
CPU_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=-reduce",)


def configure(flags: tuple[str, ...] = CPU_FLAGS) -> str:
    """Append `flags` (those not already given) to XLA_FLAGS; returns the resulting XLA_FLAGS."""
    if os.environ.get("CARE_JAX_XLA_SETUP", "1") == "0":
        return os.environ.get("XLA_FLAGS", "")
    current = os.environ.get("XLA_FLAGS", "")
    names = {f.split("=")[0] for f in current.split()}
    extra = [f for f in flags if f.split("=")[0] not in names]
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([current] + extra).strip()
        log.debug("XLA_FLAGS=%s", os.environ["XLA_FLAGS"])
    return os.environ.get("XLA_FLAGS", "")


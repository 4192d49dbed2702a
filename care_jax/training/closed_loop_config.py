"""The closed-loop fine-tuning settings (config section `closed_loop`): the one place their defaults
live. Kept apart from care_jax.training.closed_loop so that care_jax.presets can build the section
without importing the training loop (which imports presets)."""

from __future__ import annotations

import dataclasses
from typing import Any

from care_jax.config_util import FieldChecks, dataclass_from, is_number
from care_jax.data.synthetic.seeds import TRAIN_SEED_LIMIT

GRAD_MODES = ("bptt", "stop_state")


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig:
    """Closed-loop training through the simulator (docs/closed_loop_training.md).

    The planner is rolled out for `horizon` steps of 0.1 s from a logged state (re-planning every
    `replan_every` steps; 1 = every step, as the simulator does), logged agents, and trained on

        imitation_weight * (smooth-L1 of the simulated ego xy vs the log + yaw_weight * of the yaw)
      + risk_weight      * CARE tail risk of the executed ego path vs the logged agents (risk section)
      + drivable_weight  * mean Huber(delta = drivable_delta) of the ego box corners' distance
                           outside the drivable area (0 inside)
      + visited_weight   * the open-loop loss at every visited state (targets: the log seen from
                           the visited ego frame)
      + open_loop_weight * the open-loop loss on the logged state at the start.

    grad_mode "bptt": gradients through the dynamics over the horizon (truncated BPTT); "stop_state":
    the state's gradient is stopped at every re-plan (on-policy states as data; the executed terms
    then only see the plan through the tracking steps of one re-plan interval)."""

    enabled: bool = False  # train closed loop (care_jax.training.closed_loop.train) instead of open loop
    init_from: str = ""  # run or checkpoint directory whose parameters start the run ("" = random init)
    # also take init_from's ALM multiplier (False: start it at 0, which releases the attention
    # constraint the model was trained under)
    init_alm_lambda: bool = True
    grad_mode: str = "bptt"  # bptt | stop_state
    horizon: int = 30  # simulated steps of 0.1 s per sample
    replan_every: int = 1  # steps between re-plans (the plan in between is tracked as held)
    remat: bool = True  # jax.checkpoint on each re-plan's body: memory ~ one body, not `horizon` of them
    imitation_weight: float = 1.0
    yaw_weight: float = 1.0  # rad of yaw error against m of position error
    risk_weight: float = 1.0
    drivable_weight: float = 1.0
    drivable_delta: float = 0.5  # m: quadratic below, linear above (a bounded gradient far out)
    visited_weight: float = 0.0
    open_loop_weight: float = 1.0
    first_seed: int = 0  # training scenes: synthetic seeds [first_seed, first_seed + num_scenes)
    num_scenes: int = 8000
    val_scenes: int = 64  # validation (open-loop metrics): the seeds right after the training ones

    def __post_init__(self):
        checks = FieldChecks("closed_loop", self)
        need = checks.need
        need(self.grad_mode in GRAD_MODES, "grad_mode", f"one of {GRAD_MODES}")
        need(isinstance(self.horizon, int) and self.horizon >= 1, "horizon", "an integer >= 1")
        need(isinstance(self.replan_every, int) and 1 <= self.replan_every <= 40, "replan_every",
             "an integer in [1, 40]")
        need(isinstance(self.horizon, int) and isinstance(self.replan_every, int) and self.replan_every >= 1
             and self.horizon % self.replan_every == 0, "horizon", "a multiple of closed_loop.replan_every")
        for name in ("imitation_weight", "yaw_weight", "risk_weight", "drivable_weight", "visited_weight",
                     "open_loop_weight"):
            need(is_number(getattr(self, name)) and getattr(self, name) >= 0, name, "a finite number >= 0")
        need(is_number(self.drivable_delta) and self.drivable_delta > 0, "drivable_delta", "> 0 (m)")
        need(isinstance(self.init_from, str), "init_from", "a path string ('' = random init)")
        need(isinstance(self.init_alm_lambda, bool), "init_alm_lambda", "True or False")
        for name in ("first_seed", "num_scenes", "val_scenes"):
            need(isinstance(getattr(self, name), int) and getattr(self, name) >= 0, name, "an integer >= 0")
        need(self.num_scenes >= 1, "num_scenes", ">= 1")
        ok_ints = all(isinstance(getattr(self, n), int) for n in ("first_seed", "num_scenes", "val_scenes"))
        need(ok_ints and self.first_seed + self.num_scenes + self.val_scenes <= TRAIN_SEED_LIMIT, "num_scenes",
             f"first_seed + num_scenes + val_scenes <= TRAIN_SEED_LIMIT={TRAIN_SEED_LIMIT} (training seeds only)")
        checks.done()

    @classmethod
    def from_config(cls, cfg: Any = None) -> "ClosedLoopConfig":
        return dataclass_from(cls, cfg)

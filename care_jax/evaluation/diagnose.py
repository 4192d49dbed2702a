"""Where and why a learned planner fails in closed loop: one checkpoint, one split.

    python -m experiments.diagnose runs/care --split test-random --per-type 4 --out diag_out
    python -m care_jax.evaluation.diagnose ...     # the same command

Writes `diagnose.md`, `diagnose.json` and three figures into --out:
  (a) first_failure.png: the world time at which the ego first leaves the drivable area or has an
      at-fault collision in the free closed loop (NR-CLS, or R-CLS with --reactive), one histogram
      over scenarios, with the end of today's training frames marked (--train-end-s, 9 s);
  (b) mode_choice.png: at every 1 s query of the open-loop rollout (the ego on the log, so the
      inputs are the log's own frames), the executed mode (highest probability) against the best
      mode (smallest ADE to the log future over its valid steps): how often they differ, and the
      ADE of each;
  (c) open_vs_closed.png: the same scenes with the ego re-anchored to the log at every step
      (SimConfig(open_loop=True)) against the free closed loop: the open-loop plan's displacement
      from the log h seconds ahead (plain prediction error) beside the closed-loop ego's distance
      from the log h seconds after the start (prediction error + compounding), and the share of
      1 s queries whose plan leaves the drivable area within 3 s, in each loop.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from care_jax import datatypes, geometry  # noqa: E402
from care_jax.data import features  # noqa: E402
from care_jax.evaluation import runner, splits  # noqa: E402
from care_jax.metrics import closed_loop  # noqa: E402
from care_jax.sim import planners, rollout  # noqa: E402

DT = 0.1
QUERY_EVERY = 10  # steps between the 1 s queries of (b) and (c)
OFFROAD_HORIZON = 30  # plan steps (3 s) checked against the drivable area in (c)
HORIZONS_S = (1, 2, 3, 4, 5, 6, 7, 8)
SPEED_WINDOW_S = 6.0  # (d) the mean speed excess over the log is taken over the first 6 s
STOPPED, MOVING = 0.5, 2.0  # m/s: (d) "stuck" = the ego ends below STOPPED while the log ends above MOVING


# ---------------------------------------------------------------------------------------------
# the one adapter onto the closed-loop metric's per-step series
# ---------------------------------------------------------------------------------------------


def failure_series(world: datatypes.World, log: datatypes.SimLog, reactive: bool) -> dict:
    """Per-step failure flags of one scenario, {'off_road': [S] bool, 'at_fault': [S] bool}.
    The only place that reads the metric's per-step outputs (today the `*_steps` keys of
    care_jax.metrics.closed_loop.score_details); switch it here when they move to the registry."""
    d = closed_loop.score_details(world, log, reactive)
    return {"off_road": d["drivable_far_steps"].astype(bool), "at_fault": d["at_fault_collision_steps"].astype(bool)}


def first_true(flags: np.ndarray) -> np.ndarray:
    """[B, S] bool -> [B] index of the first True step, -1 where none."""
    any_ = flags.any(-1)
    return np.where(any_, np.argmax(flags, -1), -1)


# ---------------------------------------------------------------------------------------------
# per-batch quantities (jitted, vmapped over scenarios)
# ---------------------------------------------------------------------------------------------


def drift(world, log) -> jax.Array:
    """[S] distance (m) of the executed ego (rear axle) from the logged ego at the same time."""
    now = datatypes.world_sizes(world).now
    S = log.ego_xy.shape[0]
    return jnp.linalg.norm(log.ego_xy - world.ego.xy[now:now + S], axis=-1)


def plan_offroad(world, log, steps: jax.Array) -> jax.Array:
    """[Q] whether the plan made at each query step leaves the drivable area within OFFROAD_HORIZON
    (its rear-axle poses, in the world frame of the pose the plan was made from)."""
    plans = log.plans[steps][:, :OFFROAD_HORIZON, :2]  # [Q, H, 2]
    pts = jax.vmap(geometry.to_world)(plans, log.ego_xy[steps], log.ego_yaw[steps])
    return ~jnp.all(planners.drivable_contains(world, pts), -1)


def plan_error(world, log, steps: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Open loop: [Q, 8] distance of the plan at +1..+8 s from the log, and its validity (the log
    future exists)."""
    plans, expert = runner.ols_inputs(world, log, steps)
    now = datatypes.world_sizes(world).now
    t_future = now + steps[:, None] + QUERY_EVERY * jnp.arange(1, 9)[None]
    ok = (t_future < world.num_valid_steps) & log.valid[steps][:, None]
    return jnp.linalg.norm(plans[..., :2] - expert[..., :2], axis=-1), ok


def nearest_agent(log) -> jax.Array:
    """[S, 2] the nearest valid agent's box centre in the ego frame (rear axle, x forward) at every
    step; +inf where no agent is valid. At an at-fault collision it is (almost always) the agent hit."""
    rel = jax.vmap(geometry.to_local, in_axes=(1, 0, 0), out_axes=1)(log.agent_xy, log.ego_xy, log.ego_yaw)  # [A, S, 2]
    d = jnp.where(log.agent_valid, jnp.linalg.norm(rel, axis=-1), jnp.inf)  # [A, S]
    j = jnp.argmin(d, 0)
    pick = jnp.take_along_axis(rel, j[None, :, None], 0)[0]
    return jnp.where(jnp.isfinite(jnp.min(d, 0))[:, None], pick, jnp.inf)


def loop_quantities(world, closed, opened, steps) -> dict:
    """(c) of one scenario: closed-loop drift, plan off-road flags in both loops, open-loop plan error;
    (d) the closed-loop ego speed beside the log's, and the nearest agent in the ego frame."""
    err, ok = plan_error(world, opened, steps)
    now = datatypes.world_sizes(world).now
    S = closed.ego_xy.shape[0]
    return dict(drift=drift(world, closed), cl_offroad=plan_offroad(world, closed, steps),
                ol_offroad=plan_offroad(world, opened, steps), ol_error=err, ol_error_ok=ok, valid=closed.valid,
                ego_speed=closed.ego_speed, log_speed=jnp.linalg.norm(world.ego.vel[now:now + S], axis=-1),
                log_valid=world.ego.valid[now:now + S], nearest=nearest_agent(closed))


def mode_stats(out, inputs) -> dict:
    """Executed (highest logit) vs best (smallest ADE to the log future) mode of each sample."""
    d = jnp.linalg.norm(out.trajectory[..., :2] - inputs.ego_future[:, None, :, :2], axis=-1)  # [B, M, F]
    v = inputs.ego_future_valid[:, None, :].astype(jnp.float32)
    ade = jnp.sum(d * v, -1) / jnp.maximum(jnp.sum(v, -1), 1.0)  # [B, M]
    ex, best = jnp.argmax(out.logits, -1), jnp.argmin(ade, -1)
    pick = lambda k: jnp.take_along_axis(ade, k[:, None], 1)[:, 0]  # noqa: E731
    prob = jax.nn.softmax(out.logits, -1)
    return {
        "executed": ex,
        "best": best,
        "ade_executed": pick(ex),
        "ade_best": pick(best),
        "p_executed": jnp.take_along_axis(prob, ex[:, None], 1)[:, 0],
        "valid": jnp.any(inputs.ego_future_valid, -1),
    }


# ---------------------------------------------------------------------------------------------
# running it
# ---------------------------------------------------------------------------------------------


def batches(worlds: list, size: int):
    for i in range(0, len(worlds), size):
        chunk = worlds[i:i + size]
        yield len(chunk), datatypes.stack_worlds(chunk + [chunk[-1]] * (size - len(chunk)))


def diagnose_batch(planner, stacked, n: int, sim_cfg: rollout.SimConfig, build_fn, reactive: bool, seed: int) -> dict:
    """Every per-scenario quantity of one batch (numpy, first n rows)."""
    B = jax.tree_util.tree_leaves(stacked)[0].shape[0]
    keys = jax.random.split(jax.random.PRNGKey(seed), B)
    closed_cfg = dataclasses.replace(sim_cfg, reactive=reactive, open_loop=False)
    open_cfg = dataclasses.replace(sim_cfg, reactive=False, open_loop=True)
    cl = rollout.make_rollout(planner, closed_cfg, build_fn)(stacked, keys, planner.params)
    ol = rollout.make_rollout(planner, open_cfg, build_fn)(stacked, keys, planner.params)
    steps = jnp.arange(0, sim_cfg.num_steps + 1, QUERY_EVERY)
    series = jax.jit(jax.vmap(lambda w, lg: failure_series(w, lg, reactive)))(stacked, cl)
    per = jax.jit(jax.vmap(lambda w, c, o: loop_quantities(w, c, o, steps)))(stacked, cl, ol)
    out = {k: np.asarray(v)[:n] for k, v in {**series, **per}.items()}
    out.update(query_modes(planner, stacked, steps, n))
    return out


def query_modes(planner, stacked, steps, n: int) -> dict:
    """(b) at the open-loop queries: the inputs of the log's own frames, as the OLS rollout sees them."""
    now = datatypes.world_sizes(jax.tree_util.tree_map(lambda x: x[0], stacked)).now
    build = features.make_builder(planner.config.features, with_targets=True, batched=True)
    apply = jax.jit(lambda p, x: mode_stats(planner.model.apply({"params": p}, x, train=False), x))
    B = jax.tree_util.tree_leaves(stacked)[0].shape[0]
    rows = [apply(planner.params, build(stacked, jnp.full((B,), now + int(s), jnp.int32))) for s in np.asarray(steps)]
    return {f"mode_{k}": np.stack([np.asarray(r[k])[:n] for r in rows], 1) for k in rows[0]}  # [n, Q]


def run(ckpt: str, split: str, per_type: int | None, max_scenarios: int | None, batch_size: int,
        num_steps: int | None, reactive: bool, seed: int = 0) -> dict:
    planner = planners.LearnedPlanner.from_checkpoint(Path(ckpt), name=Path(ckpt).name)
    config = planner.config
    sim_cfg = rollout.SimConfig.from_config(config.get("sim") if config.get("sim") else None)
    if num_steps is not None:
        sim_cfg = dataclasses.replace(sim_cfg, num_steps=num_steps)
    build_fn = rollout.default_build_fn(config.features)
    worlds = [
        jax.tree_util.tree_map(np.asarray, w) for w in splits.iter_split(split, config, None, max_scenarios, per_type)
    ]
    if not worlds:
        raise SystemExit(f"diagnose: split {split!r} has no scenarios")
    parts = [diagnose_batch(planner, st, n, sim_cfg, build_fn, reactive, seed + i)
             for i, (n, st) in enumerate(batches(worlds, batch_size))]
    res = {k: np.concatenate([p[k] for p in parts], 0) for k in parts[0]}
    res["type"] = np.array([datatypes.SCENARIO_TYPES[int(w.scenario_type)] for w in worlds])
    res["id"] = np.array([datatypes.decode_id(w.scenario_id) for w in worlds])
    res["now"] = datatypes.world_sizes(worlds[0]).now
    return res


# ---------------------------------------------------------------------------------------------
# summary, figures, page
# ---------------------------------------------------------------------------------------------


def _mean(x, mask=None) -> float | None:
    x = np.asarray(x, np.float64)
    if mask is not None:
        x = x[np.asarray(mask, bool)]
    return float(x.mean()) if x.size else None


def first_failure_summary(res: dict, train_end_s: float) -> dict:
    """(a) per scenario: the world time of the first failure and whether the drivable area or a
    collision came first (a tie counts as drivable)."""
    now = int(res["now"])
    off, hit = first_true(res["off_road"]), first_true(res["at_fault"])
    fail = first_true(res["off_road"] | res["at_fault"])
    failed = fail >= 0
    t_fail = np.where(failed, (now + fail) * DT, np.nan)
    cause = np.where(~failed, "none", np.where((off >= 0) & ((hit < 0) | (off <= hit)), "drivable", "collision"))
    return {"failed": _mean(failed), "after_train_end": _mean(t_fail[failed] > train_end_s) if failed.any() else None,
            "median_s": float(np.nanmedian(t_fail)) if failed.any() else None,
            "cause_drivable": _mean(cause == "drivable"), "cause_collision": _mean(cause == "collision"),
            "offroad_at_all": _mean(off >= 0),
            "by_type": {t: _mean(failed[res["type"] == t]) for t in sorted(set(res["type"]))},
            "times_s": [None if np.isnan(t) else float(t) for t in t_fail], "cause": cause.tolist()}


def mode_choice_summary(res: dict, query_time_s: np.ndarray, train_end_s: float) -> dict:
    """(b) over the valid open-loop queries, and split at the end of the training frames."""
    mv = res["mode_valid"].astype(bool)
    late = np.broadcast_to(query_time_s[None] > train_end_s, mv.shape)
    differ = res["mode_executed"] != res["mode_best"]
    ade = res["mode_ade_executed"]
    return {"queries": int(mv.sum()), "differ": _mean(differ, mv), "ade_executed": _mean(ade, mv),
            "ade_best": _mean(res["mode_ade_best"], mv), "p_executed": _mean(res["mode_p_executed"], mv),
            "differ_before_train_end": _mean(differ, mv & ~late), "differ_after_train_end": _mean(differ, mv & late),
            "ade_executed_after_train_end": _mean(ade, mv & late)}


def open_closed_summary(res: dict, steps: np.ndarray, num_steps: int) -> dict:
    """(c) the open-loop plan error h s ahead (all queries; the first query) against the closed-loop
    drift h s after the start, and the off-road plan shares of both loops."""
    h_idx = np.array(HORIZONS_S) * QUERY_EVERY
    S = res["valid"].shape[1]
    cl_ok = res["valid"][:, np.minimum(h_idx, S - 1)] & (h_idx <= num_steps)[None]
    err, ok = res["ol_error"], res["ol_error_ok"]
    qv = res["valid"][:, steps]
    return {"horizons_s": list(HORIZONS_S),
            "open_loop_plan_error_m": [_mean(err[..., i], ok[..., i]) for i in range(len(HORIZONS_S))],
            "open_loop_plan_error_start_m": [_mean(err[:, 0, i], ok[:, 0, i]) for i in range(len(HORIZONS_S))],
            "closed_loop_drift_m": [_mean(res["drift"][:, min(h, S - 1)], cl_ok[:, i]) for i, h in enumerate(h_idx)],
            "plan_offroad_open": _mean(res["ol_offroad"], qv), "plan_offroad_closed": _mean(res["cl_offroad"], qv)}


def speed_summary(res: dict) -> dict:
    """(d) the ego's speed against the log's: at the first at-fault collision (and where the nearest
    agent sits then: in front, beside or behind the ego), over the first SPEED_WINDOW_S seconds, and
    scenarios that end stopped while the log drives on."""
    hit = first_true(res["at_fault"])
    rows = np.flatnonzero(hit >= 0)
    ego, log_v = res["ego_speed"], res["log_speed"]
    dv_hit = ego[rows, hit[rows]] - log_v[rows, hit[rows]]
    x, y = res["nearest"][rows, hit[rows], 0], res["nearest"][rows, hit[rows], 1]
    where = np.where(np.abs(y) < np.abs(x), np.where(x > 0, "front", "rear"), "side")
    w = min(int(SPEED_WINDOW_S / DT) + 1, ego.shape[1])
    ok = res["valid"][:, :w] & res["log_valid"][:, :w]
    excess = [_mean(ego[i, :w] - log_v[i, :w], ok[i]) for i in range(len(ego))]
    last = np.array([np.flatnonzero(v)[-1] if v.any() else 0 for v in res["valid"] & res["log_valid"]])
    idx = np.arange(len(ego))
    stuck = (ego[idx, last] < STOPPED) & (log_v[idx, last] > MOVING)
    return {
        "collisions": int(len(rows)),
        "dv_at_collision_median": float(np.median(dv_hit)) if len(rows) else None,
        "faster_at_collision": _mean(dv_hit > 1.0) if len(rows) else None,
        "collision_front": _mean(where == "front") if len(rows) else None,
        "collision_side": _mean(where == "side") if len(rows) else None,
        "collision_rear": _mean(where == "rear") if len(rows) else None,
        "speed_excess_mean": _mean([e for e in excess if e is not None])
        if any(e is not None for e in excess)
        else None,
        "stuck": _mean(stuck),
        "stuck_by_type": {t: _mean(stuck[res["type"] == t]) for t in sorted(set(res["type"]))},
    }


def summarize(res: dict, train_end_s: float, num_steps: int) -> dict:
    now = int(res["now"])
    steps = np.arange(0, num_steps + 1, QUERY_EVERY)
    return {"num_scenarios": len(res["id"]), "train_end_s": train_end_s, "now_s": now * DT,
            "first_failure": first_failure_summary(res, train_end_s),
            "mode_choice": mode_choice_summary(res, (now + steps) * DT, train_end_s),
            "open_vs_closed": open_closed_summary(res, steps, num_steps), "speed": speed_summary(res)}


def figures(res: dict, summ: dict, out: Path) -> dict:
    files = {}
    ff = summ["first_failure"]
    t = np.array([np.nan if x is None else x for x in ff["times_s"]], float)
    cause = np.array(ff["cause"])
    fig, ax = plt.subplots(figsize=(7, 3.8))
    bins = np.arange(summ["now_s"], summ["now_s"] + res["valid"].shape[1] * DT + 0.5, 0.5)
    ax.hist(
        [t[cause == "drivable"], t[cause == "collision"]],
        bins=bins,
        stacked=True,
        label=["left drivable area", "at-fault collision"],
    )
    ax.axvline(summ["train_end_s"], color="k", ls="--", label=f"last training frame (t = {summ['train_end_s']:g} s)")
    ax.set_xlabel("world time of the first failure (s)")
    ax.set_ylabel("scenarios")
    ax.set_title(f"first failure: {100 * ff['failed']:.0f}% of {summ['num_scenarios']} scenarios fail")
    ax.legend(fontsize=8)
    files["first_failure"] = _save(fig, out / "first_failure.png")

    mv = res["mode_valid"].astype(bool)
    fig, ax = plt.subplots(figsize=(6, 3.8))
    hi = float(np.nanpercentile(res["mode_ade_executed"][mv], 98)) if mv.any() else 1.0
    bins = np.linspace(0, max(hi, 1e-3), 30)
    ax.hist([res["mode_ade_executed"][mv], res["mode_ade_best"][mv]], bins=bins, label=["executed mode", "best mode"])
    ax.set_xlabel("ADE to the log future (m)")
    ax.set_ylabel("1 s queries")
    ax.set_title(f"executed != best at {100 * (summ['mode_choice']['differ'] or 0):.0f}% of queries")
    ax.legend(fontsize=8)
    files["mode_choice"] = _save(fig, out / "mode_choice.png")

    oc = summ["open_vs_closed"]
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for key, label in (("open_loop_plan_error_m", "open loop: plan vs log, h s ahead (all queries)"),
                       ("open_loop_plan_error_start_m", "open loop: the first plan, h s ahead"),
                       ("closed_loop_drift_m", "closed loop: ego vs log, h s after the start")):
        ax.plot(oc["horizons_s"], [np.nan if v is None else v for v in oc[key]], marker="o", label=label)
    ax.set_xlabel("h (s)")
    ax.set_ylabel("distance (m)")
    ax.legend(fontsize=8)
    files["open_vs_closed"] = _save(fig, out / "open_vs_closed.png")
    return files


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path.name


def _f(x, scale=1.0, nd=1) -> str:
    return "-" if x is None else f"{scale * x:.{nd}f}"


def page(summ: dict, files: dict, header: str) -> str:
    ff, mc, oc = summ["first_failure"], summ["mode_choice"], summ["open_vs_closed"]
    lines = [
        "# Closed-loop failure diagnosis",
        "",
        header,
        "",
        "## (a) When the ego first fails",
        "",
        f"{_f(ff['failed'], 100, 0)}% of {summ['num_scenarios']} scenarios leave the drivable area or have an at-fault "
        f"collision (first: drivable {_f(ff['cause_drivable'], 100, 0)}%, "
        f"collision {_f(ff['cause_collision'], 100, 0)}% "
        f"of all scenarios); median first-failure time {_f(ff['median_s'])} s; "
        f"{_f(ff['after_train_end'], 100, 0)}% of the failures come after t = {summ['train_end_s']:g} s.",
        "",
        f"![first failure]({files['first_failure']})",
        "",
        "| Scenario type | failed (%) |",
        "|---|---|",
    ]
    lines += [f"| {t} | {_f(v, 100, 0)} |" for t, v in ff["by_type"].items()]
    lines += [
        "",
        "## (b) Executed mode against the best mode (open-loop queries, every 1 s)",
        "",
        "| queries | executed != best | ADE executed (m) | ADE best (m) | p(executed) | differ before / after "
        f"{summ['train_end_s']:g} s |",
        "|---|---|---|---|---|---|",
        f"| {mc['queries']} | {_f(mc['differ'], 100, 0)}% | {_f(mc['ade_executed'], 1, 2)} | "
        f"{_f(mc['ade_best'], 1, 2)} | {_f(mc['p_executed'], 1, 2)} | "
        f"{_f(mc['differ_before_train_end'], 100, 0)}% / {_f(mc['differ_after_train_end'], 100, 0)}% |",
        "",
        f"![mode choice]({files['mode_choice']})",
        "",
        "## (c) Open loop (ego re-anchored to the log every step) against the free closed loop",
        "",
        "| h (s) | " + " | ".join(str(h) for h in oc["horizons_s"]) + " |",
        "|---|" + "---|" * len(oc["horizons_s"]),
    ]
    for key, title in (("open_loop_plan_error_m", "open-loop plan error, all queries (m)"),
                       ("open_loop_plan_error_start_m", "open-loop plan error, first query (m)"),
                       ("closed_loop_drift_m", "closed-loop drift from the log (m)")):
        lines.append(f"| {title} | " + " | ".join(_f(v, 1, 2) for v in oc[key]) + " |")
    lines += [
        "",
        f"Plans (rear axle, first {OFFROAD_HORIZON * DT:g} s) leaving the drivable area: "
        f"{_f(oc['plan_offroad_open'], 100, 0)}% of the open-loop queries, {_f(oc['plan_offroad_closed'], 100, 0)}% "
        "of the closed-loop ones; scenarios whose closed-loop ego leaves it at some step: "
        f"{_f(ff['offroad_at_all'], 100, 0)}%. "
        "Off-road plans from the log's own state are plain prediction error; off-road only in closed loop "
        "points at compounding error (states the training data never showed).",
        "",
        f"![open vs closed]({files['open_vs_closed']})",
        "",
    ]
    sp = summ["speed"]
    lines += ["## (d) Speed against the log", "",
              f"At the first at-fault collision ({sp['collisions']} scenarios) the ego is a median "
              f"{_f(sp['dv_at_collision_median'])} m/s faster than the log at that time, faster by more than 1 m/s in "
              f"{_f(sp['faster_at_collision'], 100, 0)}% of them; the nearest agent then sits in front in "
              f"{_f(sp['collision_front'], 100, 0)}%, beside in {_f(sp['collision_side'], 100, 0)}% and behind in "
              f"{_f(sp['collision_rear'], 100, 0)}%. Over the first {SPEED_WINDOW_S:g} s the ego drives "
              f"{_f(sp['speed_excess_mean'], 1, 2)} m/s faster than the log on average. "
              f"{_f(sp['stuck'], 100, 0)}% of the scenarios end with the ego stopped (< {STOPPED:g} m/s) while the log "
              f"drives on (> {MOVING:g} m/s).", ""]
    return "\n".join(lines)


def main(argv=None, command: str = "python -m care_jax.evaluation.diagnose") -> int:
    """The command line; `command` is how the page's header names it."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ckpt", help="run directory (best, else latest checkpoint) or checkpoint directory")
    ap.add_argument("--split", default="test-random")
    ap.add_argument("--per-type", type=int, default=4)
    ap.add_argument("--max-scenarios", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=14)
    ap.add_argument(
        "--num-steps", type=int, default=None, help="simulation steps (default: the run config's sim.num_steps)"
    )
    ap.add_argument("--reactive", action="store_true", help="closed loop with IDM agents (R-CLS) instead of log replay")
    ap.add_argument("--train-end-s", type=float, default=9.0, help="world time of the last training frame (marked)")
    ap.add_argument("--out", type=Path, default=Path("diagnose_out"))
    args = ap.parse_args(argv)
    res = run(args.ckpt, args.split, args.per_type, args.max_scenarios, args.batch_size, args.num_steps, args.reactive)
    num_steps = res["valid"].shape[1] - 1
    summ = summarize(res, args.train_end_s, num_steps)
    args.out.mkdir(parents=True, exist_ok=True)
    files = figures(res, summ, args.out)
    header = (f"`{command} {args.ckpt} --split {args.split} --per-type {args.per_type}"
              f"{' --reactive' if args.reactive else ''}`: {'R' if args.reactive else 'NR'}-CLS closed loop, "
              f"{num_steps} steps, {summ['num_scenarios']} scenarios.")
    (args.out / "diagnose.md").write_text(page(summ, files, header))
    (args.out / "diagnose.json").write_text(json.dumps(summ, indent=1))
    print(f"diagnose: wrote {args.out / 'diagnose.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""care_jax/evaluation/diagnose.py (`python -m experiments.diagnose`): its per-scenario quantities
against NumPy / hand-made cases, the summary and page on fabricated results, and (slow) the whole
command on a tiny trained checkpoint."""

import json
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from care_jax import datatypes, testing
from care_jax.evaluation import diagnose
from care_jax.sim.expert_log import log_from_world

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]


def test_first_true():
    flags = np.array([[0, 0, 1, 1], [0, 0, 0, 0], [1, 0, 0, 0]], bool)
    assert diagnose.first_true(flags).tolist() == [2, -1, 0]


def test_mode_stats_matches_numpy():
    rng = np.random.default_rng(0)
    B, M, F = 3, 4, 10
    traj = rng.normal(size=(B, M, F, 4)).astype(np.float32)
    logits = rng.normal(size=(B, M)).astype(np.float32)
    fut = rng.normal(size=(B, F, 4)).astype(np.float32)
    valid = rng.uniform(size=(B, F)) > 0.3
    valid[2] = False  # no future at all
    out = datatypes.PlannerOutput(trajectory=jnp.asarray(traj), logits=jnp.asarray(logits),
                                  agent_pred=jnp.zeros((B, 1, F, 2)), ego_attention=jnp.zeros((B, 6)))
    got = diagnose.mode_stats(
        out, types.SimpleNamespace(ego_future=jnp.asarray(fut), ego_future_valid=jnp.asarray(valid))
    )
    d = np.linalg.norm(traj[..., :2] - fut[:, None, :, :2], axis=-1)
    ade = (d * valid[:, None]).sum(-1) / np.maximum(valid.sum(-1), 1)[:, None]
    ex, best = logits.argmax(-1), ade.argmin(-1)
    np.testing.assert_array_equal(got["executed"], ex)
    np.testing.assert_array_equal(got["best"][:2], best[:2])
    np.testing.assert_allclose(got["ade_executed"][:2], ade[np.arange(2), ex[:2]], rtol=1e-5)
    np.testing.assert_allclose(got["ade_best"][:2], ade[:2].min(-1), rtol=1e-5)
    p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    np.testing.assert_allclose(got["p_executed"], p[np.arange(B), ex], rtol=1e-5)
    assert got["valid"].tolist() == [True, True, False]


def test_loop_quantities_on_a_straight_road():
    """The log-replay log: no drift, plans equal the log future (error 0), on the road; the same
    plans moved 20 m to the side: error 20 m, off the road; the ego moved by (3, 4): drift 5 m."""
    world = testing.straight_road()
    log = log_from_world(world, num_steps=91)
    steps = jnp.arange(0, 91, diagnose.QUERY_EVERY)
    q = jax.jit(lambda w, c, o: diagnose.loop_quantities(w, c, o, steps))
    res = q(world, log, log)
    np.testing.assert_allclose(np.asarray(res["ego_speed"]), np.asarray(res["log_speed"]), atol=1e-3)  # log replay
    ok = np.asarray(res["ol_error_ok"])
    assert ok[0].all() and np.asarray(res["valid"]).all()
    np.testing.assert_allclose(np.asarray(res["drift"]), 0.0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(res["ol_error"])[ok], 0.0, atol=1e-3)
    assert not np.asarray(res["ol_offroad"]).any() and not np.asarray(res["cl_offroad"]).any()

    side = log.replace(plans=log.plans + jnp.array([0.0, 20.0, 0.0]))
    moved = log.replace(ego_xy=log.ego_xy + jnp.array([3.0, 4.0]))
    res = q(world, moved, side)
    np.testing.assert_allclose(np.asarray(res["ol_error"])[ok], 20.0, atol=1e-3)
    assert np.asarray(res["ol_offroad"]).all()
    np.testing.assert_allclose(np.asarray(res["drift"]), 5.0, atol=1e-4)


def _fake_results(num_steps=90):
    n, S = 4, num_steps + 1
    Q = num_steps // diagnose.QUERY_EVERY + 1
    off, hit = np.zeros((n, S), bool), np.zeros((n, S), bool)
    off[0, 5:] = True  # world time (20 + 5) / 10 = 2.5 s, off road
    hit[1, 80] = True  # 10 s, collision
    off[2, 30:], hit[2, 30] = True, True  # 5 s, both at once: counted as drivable
    ex = np.zeros((n, Q), int)
    best = np.zeros((n, Q), int)
    best[:, -2:] = 1  # the last two queries (t = 10, 11 s) pick another mode
    ego_speed, log_speed = np.full((n, S), 10.0), np.full((n, S), 8.0)  # 2 m/s too fast everywhere ...
    ego_speed[3] = 0.0  # ... but scenario d, which never moves while its log does
    nearest = np.tile(np.array([6.0, 0.5]), (n, S, 1))  # an agent 6 m ahead
    nearest[1, 80] = (1.0, -3.0)  # beside the ego at scenario b's collision
    return {
        "off_road": off,
        "at_fault": hit,
        "now": 20,
        "id": np.array(list("abcd")),
        "ego_speed": ego_speed,
        "log_speed": log_speed,
        "log_valid": np.ones((n, S), bool),
        "nearest": nearest,
        "type": np.array(["x", "x", "y", "y"]),
        "valid": np.ones((n, S), bool),
        "drift": np.tile(np.arange(S, dtype=float) * 0.1, (n, 1)),
        "ol_error": np.ones((n, Q, 8)),
        "ol_error_ok": np.ones((n, Q, 8), bool),
        "ol_offroad": np.zeros((n, Q), bool),
        "cl_offroad": np.eye(n, Q, dtype=bool),
        "mode_executed": ex,
        "mode_best": best,
        "mode_ade_executed": np.full((n, Q), 2.0),
        "mode_ade_best": np.full((n, Q), 1.0),
        "mode_p_executed": np.full((n, Q), 0.5),
        "mode_valid": np.ones((n, Q), bool),
    }


def test_summary_figures_and_page(tmp_path):
    res = _fake_results()
    s = diagnose.summarize(res, train_end_s=9.0, num_steps=90)
    ff = s["first_failure"]
    assert ff["failed"] == 0.75 and ff["cause_drivable"] == 0.5 and ff["cause_collision"] == 0.25
    assert ff["times_s"] == [2.5, 10.0, 5.0, None] and ff["after_train_end"] == pytest.approx(1 / 3)
    assert ff["by_type"] == {"x": 1.0, "y": 0.5} and ff["offroad_at_all"] == 0.5
    mc = s["mode_choice"]
    assert mc["queries"] == 40 and mc["differ"] == pytest.approx(0.2)
    assert mc["differ_before_train_end"] == 0.0 and mc["differ_after_train_end"] == 1.0  # queries at 10 and 11 s
    oc = s["open_vs_closed"]
    assert oc["closed_loop_drift_m"] == pytest.approx([1.0 * h for h in diagnose.HORIZONS_S])
    assert oc["open_loop_plan_error_m"] == [1.0] * 8 and oc["plan_offroad_closed"] == pytest.approx(4 / 40)
    sp = s["speed"]  # collisions in b (step 80) and c (step 30); d stuck
    assert sp["collisions"] == 2 and sp["dv_at_collision_median"] == 2.0 and sp["faster_at_collision"] == 1.0
    assert sp["collision_front"] == 0.5 and sp["collision_side"] == 0.5 and sp["collision_rear"] == 0.0
    assert sp["speed_excess_mean"] == pytest.approx((2 + 2 + 2 - 8) / 4) and sp["stuck"] == 0.25
    assert sp["stuck_by_type"] == {"x": 0.0, "y": 0.5}
    files = diagnose.figures(res, s, tmp_path)
    assert all((tmp_path / f).stat().st_size > 5_000 for f in files.values())
    text = diagnose.page(s, files, "header")
    assert "75% of 4 scenarios" in text and "| 40 | 20% | 2.00 | 1.00 | 0.50 | 0% / 100% |" in text
    assert "| closed-loop drift from the log (m) | 1.00 | 2.00 |" in text
    assert "median 2.0 m/s faster" in text and "25% of the scenarios end with the ego stopped" in text


@pytest.mark.slow
def test_diagnose_command_on_a_tiny_checkpoint(tmp_path):
    """Trains 2 steps of a width-16 smoke model (a 40-scene dataset, cached), then diagnoses it."""
    run = tmp_path / "run"
    train = [sys.executable, "train.py", "--config=configs/care.py:smoke", f"--workdir={run}", "--noprogress",
             "--config.model.dim=16", "--config.train.num_steps=2", "--config.train.batch_size=4",
             "--config.train.warmup_steps=1", "--config.train.eval_every=1", "--config.train.eval_batches=1",
             "--config.data.num_scenes=40", "--config.data.frames_per_scene=0"]
    subprocess.run(train, cwd=REPO, check=True, capture_output=True)
    out = tmp_path / "diag"
    assert diagnose.main([str(run), "--per-type", "1", "--max-scenarios", "2", "--batch-size", "2",
                          "--num-steps", "90", "--out", str(out)]) == 0
    s = json.loads((out / "diagnose.json").read_text())
    assert s["num_scenarios"] == 2 and s["mode_choice"]["queries"] == 20
    text = (out / "diagnose.md").read_text()
    assert "## (a)" in text and "## (b)" in text and "## (c)" in text
    assert all((out / f).exists() for f in ("first_failure.png", "mode_choice.png", "open_vs_closed.png"))


def test_nearest_agent_in_the_ego_frame():
    """One agent 5 m ahead of the ego along its heading, one 20 m behind: (5, 0) at every step; none valid: inf."""
    log = log_from_world(testing.straight_road(), num_steps=20)
    yaw = np.asarray(log.ego_yaw)
    ahead = np.asarray(log.ego_xy) + 5.0 * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    behind = np.asarray(log.ego_xy) - 20.0 * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    xy = np.zeros(np.asarray(log.agent_xy).shape, np.float32)
    xy[0], xy[1] = ahead, behind
    valid = np.zeros(np.asarray(log.agent_valid).shape, bool)
    valid[:2] = True
    near = np.asarray(diagnose.nearest_agent(log.replace(agent_xy=jnp.asarray(xy), agent_valid=jnp.asarray(valid))))
    np.testing.assert_allclose(near, np.tile([5.0, 0.0], (near.shape[0], 1)), atol=1e-3)
    none = np.asarray(diagnose.nearest_agent(log.replace(agent_valid=jnp.zeros_like(log.agent_valid))))
    assert np.isinf(none).all()

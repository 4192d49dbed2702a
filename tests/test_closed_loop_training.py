"""Closed-loop training (care_jax.training.closed_loop): the rollout is the simulator's, its
gradient with respect to the plan matches finite differences, the drivable term against a NumPy
reference, remat changes nothing, both gradient modes give finite updates, exact resume."""

import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import fast_compile, tiny_config  # noqa: F401

from care_jax import datatypes, presets, testing
from care_jax.config_util import ConfigError
from care_jax.data.synthetic import generate
from care_jax.risk import RiskConfig
from care_jax.sim.planners import ConstantVelocityPlanner
from care_jax.sim.rollout import SimConfig, rollout_scenario
from care_jax.training import checkpoint as ckpt
from care_jax.training import closed_loop as cl

SMALL = datatypes.WorldSizes(num_steps=60, max_agents=4, max_lanes=4, max_crosswalks=2, max_drivable=2,
                             drivable_points=8, max_route=4)
FC = datatypes.FeatureConfig(num_agents=4, max_polylines=4, future_steps=30)


def _cv_plan(inputs, eps=0.0):
    """Constant velocity along x, plus eps * t^2 sideways (a plan the test can perturb)."""
    tt = 0.1 * jnp.arange(1, FC.future_steps + 1, dtype=jnp.float32)
    v = jnp.maximum(inputs.ego_state[:, 3], 0.0)[:, None]
    y = eps * tt[None] ** 2 * jnp.ones_like(v)
    return jnp.stack([v * tt[None], y, jnp.arctan(2 * eps * tt[None] / jnp.maximum(v, 0.1))], -1)


def _scene():
    # the ego starts 0.5 m left of the lane centre: its left corners are 0.1 m from the road's edge
    w = testing.straight_road(SMALL, num_lanes=1, ego_speed=6.0, ego_y=0.5,
                              agents=(testing.AgentSpec(x=14.0, y=2.6, vx=5.5),))
    return datatypes.stack_worlds([w]), np.asarray([SMALL.now], np.int32)


def test_rollout_equals_the_simulator_when_replanning_every_step():
    w = generate(7)
    H = 6
    sim = rollout_scenario(jax.tree.map(jnp.asarray, w), ConstantVelocityPlanner(), None, jax.random.key(0),
                           SimConfig(num_steps=H))
    cfg = cl.ClosedLoopConfig(horizon=H)
    worlds, t0 = datatypes.stack_worlds([w]), np.asarray([datatypes.world_sizes(w).now], np.int32)
    plan80 = lambda inp: (jnp.stack([jnp.maximum(inp.ego_state[:, 3:4], 0) * 0.1 * jnp.arange(1, 81),  # noqa: E731
                                     jnp.zeros((1, 80)), jnp.zeros((1, 80))], -1), 0.0)
    ro = jax.jit(lambda ws, t: cl.rollout(plan80, ws, t, cfg))(worlds, t0)
    np.testing.assert_allclose(np.asarray(ro.xy[0]), np.asarray(sim.ego_xy[1:H + 1]), atol=1e-4)
    np.testing.assert_allclose(np.asarray(ro.yaw[0]), np.asarray(sim.ego_yaw[1:H + 1]), atol=1e-5)


def _path_loss(eps, mode="bptt", replan=1, remat=True):
    worlds, t0 = _scene()
    cfg = cl.ClosedLoopConfig(horizon=10, replan_every=replan, grad_mode=mode, remat=remat, drivable_delta=0.3)
    rcfg = RiskConfig(geometry="circles")
    ro = cl.rollout(lambda inp: (_cv_plan(inp, eps), 0.0), worlds, t0, cfg, FC)
    t = cl.path_losses(jax.tree.map(jnp.asarray, worlds), jnp.asarray(t0), ro.xy, ro.yaw, cfg, rcfg)
    return t["imitation"] + t["risk"] + t["drivable"], t


def test_rollout_gradient_wrt_the_plan_matches_central_differences():
    f = jax.jit(lambda e: _path_loss(e)[0])
    eps, h = 1.2, 1e-2
    terms = jax.jit(lambda e: _path_loss(e)[1])(eps)
    assert float(terms["drivable"]) > 0 and float(terms["risk"]) > 0 and float(terms["imitation"]) > 0
    g = float(jax.jit(jax.grad(lambda e: _path_loss(e)[0]))(eps))
    fd = (float(f(eps + h)) - float(f(eps - h))) / (2 * h)
    assert abs(g) > 1e-2
    np.testing.assert_allclose(g, fd, rtol=3e-2)
    # with replanning every 2 steps the held plan is tracked between re-plans
    f2 = jax.jit(lambda e: _path_loss(e, replan=2)[0])
    g2 = float(jax.jit(jax.grad(lambda e: _path_loss(e, replan=2)[0]))(eps))
    np.testing.assert_allclose(g2, (float(f2(eps + h)) - float(f2(eps - h))) / (2 * h), rtol=3e-2)


def test_stop_state_cuts_the_gradient_at_every_replan():
    # re-planning every step, the next pose depends on the current state only (the command reaches
    # the pose one step later), so with the state stopped the path terms see no plan gradient
    g = float(jax.jit(jax.grad(lambda e: _path_loss(e, mode="stop_state")[0]))(1.2))
    assert g == 0.0
    g2 = float(jax.jit(jax.grad(lambda e: _path_loss(e, mode="stop_state", replan=5)[0]))(1.2))
    assert np.isfinite(g2) and g2 != 0.0


def test_remat_changes_neither_value_nor_gradient():
    vg = lambda r: jax.jit(jax.value_and_grad(lambda e: _path_loss(e, remat=r)[0]))(1.2)  # noqa: E731
    (v1, g1), (v0, g0) = vg(True), vg(False)
    np.testing.assert_allclose(float(v1), float(v0), rtol=1e-6)
    np.testing.assert_allclose(float(g1), float(g0), rtol=1e-5)


# ------------------------------------------------------------------------------------------------
# the drivable term against a NumPy reference written from the rules
# ------------------------------------------------------------------------------------------------


def _np_polygons(world):
    polys = []
    ln = world.lanes
    for i in np.flatnonzero(ln.valid):
        pv = ln.point_valid[i]
        if pv.sum() >= 2:
            polys.append(np.concatenate([ln.left[i][pv], ln.right[i][pv][::-1]]).astype(np.float64))
    dr = world.drivable
    for i in np.flatnonzero(dr.valid):
        pv = dr.point_valid[i]
        if pv.sum() >= 3:
            polys.append(dr.polygon[i][pv].astype(np.float64))
    return polys


def _np_inside(p, poly):
    hit = False
    for a, b in zip(poly, np.roll(poly, -1, 0)):
        if (a[1] > p[1]) != (b[1] > p[1]) and p[0] < a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1]):
            hit = not hit
    return hit


def _np_seg_dist(p, poly):
    best = np.inf
    for a, b in zip(poly, np.roll(poly, -1, 0)):
        ab = b - a
        t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-300), 0, 1)
        best = min(best, np.linalg.norm(p - a - t * ab))
    return best


def _np_outside(world, pts):
    polys = _np_polygons(world)
    out = []
    for p in pts:
        p = p.astype(np.float64)
        out.append(0.0 if any(_np_inside(p, q) for q in polys) else min(_np_seg_dist(p, q) for q in polys))
    return np.asarray(out)


def test_drivable_distance_is_zero_inside_and_grows_outside():
    w = testing.straight_road(SMALL, num_lanes=2)  # drivable: -50 <= x <= 350, -1.75 <= y <= 5.25
    pts = np.array([[0, 0], [10, 5.0], [0, -2.75], [0, 7.25], [-60, 0], [-53, 9.25], [100, -1.76]], np.float32)
    d = np.asarray(jax.jit(cl.outside_distance)(jax.tree.map(jnp.asarray, w), jnp.asarray(pts)))
    np.testing.assert_allclose(d, [0, 0, 1.0, 2.0, 10.0, 5.0, 0.01], atol=1e-4)
    np.testing.assert_allclose(d, _np_outside(w, pts), atol=1e-4)
    # outside, the distance's gradient is a unit vector pointing away; inside it is 0
    g = np.asarray(jax.jit(jax.grad(lambda p: cl.outside_distance(jax.tree.map(jnp.asarray, w), p).sum()))(
        jnp.asarray(pts)))
    np.testing.assert_allclose(np.linalg.norm(g, axis=-1), [0, 0, 1, 1, 1, 1, 1], atol=1e-4)
    np.testing.assert_allclose(g[2], [0, -1], atol=1e-5)


def test_drivable_distance_matches_numpy_on_a_synthetic_map():
    w = generate(3)  # an intersection: lanes, connectors and drivable polygons
    rng = np.random.default_rng(0)
    centre = w.ego.xy[datatypes.world_sizes(w).now]
    pts = (centre + rng.uniform(-40, 40, (60, 2))).astype(np.float32)
    d = np.asarray(jax.jit(cl.outside_distance)(jax.tree.map(jnp.asarray, w), jnp.asarray(pts)))
    ref = _np_outside(w, pts)
    assert (ref == 0).any() and (ref > 0.5).any()
    np.testing.assert_allclose(d, ref, atol=2e-3)


def test_drivable_excess_is_huber_of_the_corner_distances():
    w = jax.tree.map(jnp.asarray, testing.straight_road(SMALL, num_lanes=1))
    ys = jnp.asarray([0.0, 0.8, 1.6, 3.0])  # box half width 1.15: the left corners leave y = 1.75 from 0.6 on
    pen = np.asarray(cl.drivable_excess(w, jnp.stack([jnp.full(4, 10.0), ys], -1), jnp.zeros(4), 0.5))
    half = datatypes.PACIFICA_WIDTH / 2
    corner_y = np.asarray(ys)[:, None] + np.array([half, half, -half, -half])
    out = np.maximum(np.abs(corner_y) - 1.75, 0)
    hub = np.where(out < 0.5, 0.5 * out ** 2 / 0.5, out - 0.25)
    assert (hub[0] == 0).all() and (hub[-1] > 0).all()
    np.testing.assert_allclose(pen, hub.mean(-1), atol=1e-4)


# ------------------------------------------------------------------------------------------------
# the training mode
# ------------------------------------------------------------------------------------------------


def _cl_config(mode="bptt"):
    c = tiny_config("care")
    c.closed_loop.enabled = True
    c.closed_loop.horizon = 4
    c.closed_loop.grad_mode = mode
    c.closed_loop.visited_weight = 0.5
    c.closed_loop.num_scenes = 6
    c.closed_loop.val_scenes = 2
    c.train.batch_size = 2
    c.train.num_steps = 4
    c.train.log_every = 2
    c.train.eval_every = 2
    c.risk.geometry = "circles"
    return c


def test_config_section_validates_its_fields():
    with pytest.raises(ConfigError) as e:
        cl.ClosedLoopConfig(grad_mode="reinforce", horizon=10, replan_every=3, risk_weight=-1.0, num_scenes=10 ** 7,
                            init_alm_lambda="yes")
    for part in ("closed_loop.grad_mode='reinforce'", "closed_loop.horizon=10: expected a multiple",
                 "closed_loop.risk_weight=-1.0", "TRAIN_SEED_LIMIT", "closed_loop.init_alm_lambda='yes'"):
        assert part in str(e.value), part
    c = presets.variant_config("care", "closed_loop")
    assert c.closed_loop.enabled and c.closed_loop.init_from == "checkpoints/care"
    c.closed_loop.horizon = 0
    with pytest.raises(ConfigError, match="closed_loop.horizon=0"):
        presets.check_config(c)


@pytest.fixture(scope="module")
def trainers(fast_compile):  # noqa: F811
    out = {}
    for mode in cl.GRAD_MODES:
        c = _cl_config(mode)
        src = cl.WorldBatchSource(c)
        out[mode] = (c, cl.ClosedLoopTrainer(c, c.closed_loop.num_scenes, src.batch(0)), src)
    return out


@pytest.mark.slow  # each mode compiles a whole train step (minutes on the shared 2-core machine)
@pytest.mark.parametrize("mode", cl.GRAD_MODES)
def test_both_gradient_modes_take_finite_steps(trainers, mode):
    _, tr, src = trainers[mode]
    state = tr.initial_state()
    p0 = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state.params))]
    for i in range(2):
        state, m = tr.train_step(state, tr.put(src.batch(i)))
        m = jax.device_get(m)
        assert m["finite"] == 1.0 and np.isfinite(m["loss"]) and m["grad_norm"] > 0, m
        for k in ("cl_imitation", "cl_risk", "cl_drivable", "cl_visited", "ol_loss", "cl_drift"):
            assert np.isfinite(m[k]), k
    assert int(state.step) == 2
    p1 = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state.params))]
    assert any(not np.array_equal(a, b) for a, b in zip(p0, p1))


def test_batches_are_training_seeds_at_covered_start_times():
    c = _cl_config()
    src = cl.WorldBatchSource(c)
    b = src.batch(3)
    assert b.t0.shape == (2,) and (b.t0 >= 20).all()
    assert (b.t0 + c.closed_loop.horizon <= b.worlds.num_valid_steps - 1).all()
    again = cl.WorldBatchSource(c).batch(3)
    np.testing.assert_array_equal(b.t0, again.t0)
    np.testing.assert_array_equal(b.worlds.ego.xy, again.worlds.ego.xy)


def test_prefetched_batches_are_the_batches_of_their_index():
    c = _cl_config()
    plain, ahead = cl.WorldBatchSource(c, prefetch=0), cl.WorldBatchSource(c, prefetch=2)
    try:
        got = [next(ahead) for _ in range(3)]
        ahead.set_state({"index": 1})  # a resume that goes back: the batches made ahead are dropped
        got.append(next(ahead))
        assert ahead.get_state() == {"index": 2}
        for b, i in zip(got, (0, 1, 2, 1)):
            want = plain.batch(i)
            np.testing.assert_array_equal(b.t0, want.t0)
            np.testing.assert_array_equal(b.worlds.ego.xy, want.worlds.ego.xy)
    finally:
        ahead.close()
    assert ahead._pool is None and not ahead._ahead


@pytest.mark.slow
def test_a_preempted_run_resumes_exactly(trainers, tmp_path):
    c, tr, _ = trainers["bptt"]
    run = lambda wd, **kw: cl.train(c, wd, progress=False, trainer=tr, **kw)  # noqa: E731
    a = run(tmp_path / "a")
    assert a["status"] == "done" and a["step"] == 4

    def preempt(step, state):
        if step == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    b1 = run(tmp_path / "b", on_step=preempt)
    assert b1["status"] == "preempted" and b1["step"] == 2
    assert ckpt.manager(tmp_path / "b" / ckpt.PERIODIC, 3).latest_step() == 2
    b2 = run(tmp_path / "b")
    assert b2["status"] == "done" and b2["step"] == 4
    for x, y in zip(jax.tree.leaves(jax.device_get(a["state"])), jax.tree.leaves(jax.device_get(b2["state"]))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert tr.train_step._cache_size() == 1


@pytest.mark.slow
def test_training_starts_from_init_from(trainers, tmp_path):
    c, tr, src = trainers["stop_state"]
    a = cl.train(c, tmp_path / "a", progress=False, trainer=tr)
    c2 = _cl_config("stop_state")
    c2.closed_loop.init_from = str(tmp_path / "a" / ckpt.PERIODIC / "4")  # the last step (best/ may be older)
    tr2 = cl.ClosedLoopTrainer(c2, 6, src.batch(0))
    s = tr2.initial_state()
    for x, y in zip(jax.tree.leaves(jax.device_get(s.params)), jax.tree.leaves(jax.device_get(a["state"].params))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert int(s.step) == 0
    # the ALM multiplier comes along (a fresh state would start it at 0 and release the constraint):
    # the tiny run never violates the constraint, so a checkpoint with a multiplier is written here
    mgr = ckpt.manager(tmp_path / "a" / ckpt.PERIODIC, 3)
    ckpt.save(mgr, 5, a["state"].replace(alm_lambda=jnp.asarray(3.5, jnp.float32)), {"step": 5})
    c2.closed_loop.init_from = str(tmp_path / "a" / ckpt.PERIODIC / "5")
    assert float(cl.ClosedLoopTrainer(c2, 6, src.batch(0)).initial_state().alm_lambda) == 3.5
    c2.closed_loop.init_alm_lambda = False
    assert float(cl.ClosedLoopTrainer(c2, 6, src.batch(0)).initial_state().alm_lambda) == 0.0
    c2.closed_loop.init_from = str(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="init_from"):
        cl.ClosedLoopTrainer(c2, 6, src.batch(0))

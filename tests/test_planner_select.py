"""LearnedPlanner: risk-aware mode choice at inference, compile sharing, clearance export."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from care_jax import risk as risk_lib
from care_jax.datatypes import FeatureConfig, ModelInputs, PlannerOutput
from care_jax.evaluation import report
from care_jax.presets import variant_config
from care_jax.sim import planners
from care_jax.sim.rollout import default_build_fn


def _inputs(n_agents=2, T=10):
    """Only the fields the risk choice reads: agents' present positions and validity."""
    xy = np.zeros((1, n_agents, 3, 2), np.float32)
    xy[0, 0, -1] = (10.0, 0.0)  # agent 0 stands 10 m ahead on the ego's path
    xy[0, 1, -1] = (-30.0, 30.0)
    valid = np.zeros((1, n_agents, 3), bool)
    valid[0, 0] = True  # agent 1 is padding
    return ModelInputs(*([None] * len(dataclasses.fields(ModelInputs)))).replace(
        agent_xy=jnp.asarray(xy), agent_valid=jnp.asarray(valid))


def _output(T=10):
    t = np.linspace(1.0, 20.0, T, dtype=np.float32)
    straight = np.stack([t, 0 * t, np.ones_like(t), 0 * t], -1)  # drives through the agent
    swerve = np.stack([t, 6.0 * np.ones_like(t), np.ones_like(t), 0 * t], -1)  # 6 m to the left
    traj = np.stack([straight, swerve])[None]  # [1, 2, T, 4]
    return PlannerOutput(trajectory=jnp.asarray(traj), logits=jnp.asarray([[2.0, 0.0]], jnp.float32),
                         agent_pred=jnp.zeros((1, 2, T, 2), jnp.float32), ego_attention=jnp.zeros((1, 6)))


def test_risk_aware_plan_trades_probability_for_risk_like_numpy():
    out, inp = _output(), _inputs()
    logp = np.asarray(jax.nn.log_softmax(out.logits))[0]
    obs = np.asarray(inp.agent_xy[0, :, -1])[:, None] + np.zeros((1, 10, 1))
    r = np.asarray(risk_lib.tail_risk(out.trajectory[..., :2], jnp.asarray(obs[None], jnp.float32),
                               jnp.asarray(np.broadcast_to(np.asarray(inp.agent_valid[0, :, -1:]), (2, 10))[None]),
                               risk_lib.RiskConfig()))[0]
    assert r[0] > 0.5 and r[1] < 0.05  # through the agent vs 6 m beside it
    for lam, want in ((0.0, 0), (1.0, int(np.argmin(-logp + r))), (10.0, 1)):
        plan = np.asarray(
            planners.risk_aware_plan(out, inp, dataclasses.replace(risk_lib.RiskConfig(), lambda_cvar=lam))
        )[0]
        np.testing.assert_allclose(plan[:, 1], np.asarray(out.trajectory)[0, want, :, 1])
        assert np.allclose(plan[:, 2], 0.0)  # yaw from (cos, sin) = (1, 0)


def _three_modes():
    """Modes at lateral offsets 0, 1 and 10 m; the score head prefers the outlier."""
    t = np.linspace(1.0, 20.0, 10, dtype=np.float32)
    modes = [np.stack([t, y * np.ones_like(t), np.ones_like(t), 0 * t], -1) for y in (0.0, 1.0, 10.0)]
    traj = np.stack(modes)[None]
    return PlannerOutput(trajectory=jnp.asarray(traj), logits=jnp.asarray([[0.0, 0.2, 0.5]], jnp.float32),
                         agent_pred=jnp.zeros((1, 2, 10, 2), jnp.float32), ego_attention=jnp.zeros((1, 6)))


def test_consensus_plan_is_the_minimum_bayes_risk_mode_like_numpy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        xy = rng.normal(size=(3, 6, 8, 2)).astype(np.float32) * 5
        logits = rng.normal(size=(3, 6)).astype(np.float32)
        p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
        want = [int(np.argmin([sum(p[b, j] * np.linalg.norm(xy[b, k] - xy[b, j], axis=-1).mean() for j in range(6))
                               for k in range(6)])) for b in range(3)]
        got = np.asarray(planners.consensus_mode(jnp.asarray(xy), jnp.asarray(logits)))
        np.testing.assert_array_equal(got, want)
    out = _three_modes()
    # the top mode (10 m) is the outlier: the consensus picks the y = 1 mode (p = 0.26, 0.32, 0.42:
    # expected displacement 4.0 m for y = 1, 4.5 m for y = 0, 5.5 m for y = 10)
    plan = np.asarray(planners.consensus_plan(out))[0]
    np.testing.assert_allclose(plan[:, 1], 1.0)
    assert np.asarray(planners.best_plan(out))[0, 0, 1] == 10.0


def test_mean_plan_is_the_probability_weighted_mean_like_numpy():
    out = _three_modes()
    p = np.asarray(jax.nn.softmax(out.logits))[0]
    plan = np.asarray(planners.mean_plan(out))[0]
    np.testing.assert_allclose(plan[:, 1], p @ np.array([0.0, 1.0, 10.0]), rtol=1e-6)
    np.testing.assert_allclose(plan[:, 0], np.asarray(out.trajectory)[0, 0, :, 0], rtol=1e-6)
    np.testing.assert_allclose(plan[:, 2], 0.0, atol=1e-7)
    # headings: the mean of (cos, sin) of 0 and pi/2 with equal weights points at pi/4
    traj = np.zeros((1, 2, 3, 4), np.float32)
    traj[0, 0, :, 2], traj[0, 1, :, 3] = 1.0, 1.0
    two = PlannerOutput(trajectory=jnp.asarray(traj), logits=jnp.zeros((1, 2)), agent_pred=None, ego_attention=None)
    np.testing.assert_allclose(np.asarray(planners.mean_plan(two))[0, :, 2], np.pi / 4, rtol=1e-6)


def test_learned_planners_share_a_compiled_rollout_per_architecture():
    class M:  # a stand-in module: only equality and hashing matter here
        def __init__(self, dim):
            self.dim = dim

        def __eq__(self, o):
            return isinstance(o, M) and o.dim == self.dim

        def __hash__(self):
            return hash(self.dim)

    a, b = planners.LearnedPlanner(M(32), {"w": 1}, "a"), planners.LearnedPlanner(M(32), {"w": 2}, "b")
    assert a == b and hash(a) == hash(b)  # seeds of one variant: one program
    assert a != planners.LearnedPlanner(M(64), {"w": 1})
    assert a != planners.LearnedPlanner(M(32), {"w": 1}, select="risk")
    assert a != planners.LearnedPlanner(M(32), {"w": 1}, select="consensus")
    with pytest.raises(ValueError, match="select"):
        planners.LearnedPlanner(M(32), {}, select="best")


def test_feature_build_fns_are_equal_by_config_value():
    c1, c2 = variant_config("care", "smoke"), variant_config("car", "smoke")
    f1, f2 = default_build_fn(c1.features), default_build_fn(c2.features)
    assert f1 == f2 and hash(f1) == hash(f2)
    c2.features.num_agents = 9
    assert default_build_fn(c2.features) != f1
    assert default_build_fn(FeatureConfig()) == default_build_fn(FeatureConfig())
    assert default_build_fn() == default_build_fn(None)


def test_write_clearance_round_trip(tmp_path):
    clr = np.arange(6, dtype=np.float32).reshape(2, 3)
    res = {"p": {"test-hard": {"per_scenario": [{"id": "a"}, {"id": "b"}], "clearance": {"r_cls": clr}}}}
    report.write_clearance(res, tmp_path / "c.npz")
    z = np.load(tmp_path / "c.npz")
    assert list(z["p|test-hard|ids"]) == ["a", "b"]
    np.testing.assert_array_equal(z["p|test-hard|r_cls"], clr)
    assert not list(tmp_path.glob("*.tmp*"))

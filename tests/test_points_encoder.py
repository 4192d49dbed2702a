"""The channel-first PointsEncoder (and DenseCF) against a plain channels-last reference of the
same equations: identical parameters at init, forward equal to float32 rounding, same gradients."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from care_jax.model.encoders import PointsEncoder
from care_jax.model.layers import Dense, DenseCF


class ReferencePointsEncoder(nn.Module):
    """The channels-last formulation (the implementation before the channel-first rewrite)."""

    dim: int = 128

    @nn.compact
    def __call__(self, feats, point_valid):
        m = point_valid[..., None]
        d = self.dim
        h = Dense(d, name="fc1")(feats)
        h = nn.relu(nn.LayerNorm(name="norm1")(h))
        h = Dense(2 * d, name="fc2")(h)
        h = jnp.where(m, h, 0.0)
        g = jnp.max(h, axis=-2)
        h = Dense(2 * d, name="fc3_point")(h) + Dense(2 * d, use_bias=False, name="fc3_global")(g)[..., None, :]
        h = nn.relu(nn.LayerNorm(name="norm2")(h))
        h = Dense(self.dim, name="fc4")(h)
        h = jnp.where(m, h, 0.0)
        return jnp.max(h, axis=-2)


def _inputs(lead=(3, 5), k=7, c=6, seed=0):
    rng = np.random.default_rng(seed)
    feats = jnp.asarray(rng.normal(size=lead + (k, c)), jnp.float32)
    valid = rng.random(lead + (k,)) < 0.7
    valid[..., 0] = True
    valid.reshape(-1, k)[0] = False  # one polyline with no valid point
    return feats, jnp.asarray(valid)


def test_dense_cf_equals_dense():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(4, 9, 5)), jnp.float32)
    ref, new = Dense(6, name="fc"), DenseCF(6, name="fc")
    p_ref = ref.init(jax.random.key(3), x)
    p_new = new.init(jax.random.key(3), jnp.moveaxis(x, -1, 0))
    jax.tree.map(np.testing.assert_array_equal, p_ref, p_new)
    y_ref = ref.apply(p_ref, x)
    y_new = jnp.moveaxis(new.apply(p_ref, jnp.moveaxis(x, -1, 0)), 0, -1)
    np.testing.assert_allclose(y_new, y_ref, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("lead", [(3, 5), (11,)])
def test_points_encoder_matches_channels_last_reference(lead):
    feats, valid = _inputs(lead)
    ref, new = ReferencePointsEncoder(16), PointsEncoder(16)
    p_ref = jax.jit(ref.init)(jax.random.key(1), feats, valid)
    p_new = jax.jit(new.init)(jax.random.key(1), feats, valid)
    jax.tree.map(np.testing.assert_array_equal, p_ref, p_new)  # same names, shapes, init values
    # non-trivial norm parameters, so a wrong normalisation axis cannot pass
    p = jax.tree.map(lambda a: a + 0.1 * jnp.asarray(np.random.default_rng(2).normal(size=a.shape), a.dtype), p_ref)
    y_ref = jax.jit(ref.apply)(p, feats, valid)
    y_new = jax.jit(new.apply)(p, feats, valid)
    assert y_new.shape == lead + (16,)
    np.testing.assert_allclose(y_new, y_ref, rtol=1e-5, atol=1e-5)
    ct = jnp.asarray(np.random.default_rng(3).normal(size=y_ref.shape), jnp.float32)
    g_ref = jax.jit(jax.grad(lambda p: jnp.sum(ref.apply(p, feats, valid) * ct)))(p)
    g_new = jax.jit(jax.grad(lambda p: jnp.sum(new.apply(p, feats, valid) * ct)))(p)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5), g_new, g_ref)

"""The optimizer's global norm and clip (care_jax/training/state.py): the same numbers and state as
optax's, computed over one concatenated vector so that XLA emits no per-leaf reductions."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from care_jax.training.state import clip_by_global_norm, global_norm


def _tree(rng, shapes, scale=1.0):
    return {f"p{i}": {"kernel": jnp.asarray(rng.normal(size=s) * scale, jnp.float32)} for i, s in enumerate(shapes)}


shapes_st = st.lists(st.lists(st.integers(1, 7), min_size=0, max_size=3).map(tuple), min_size=1, max_size=8)


@settings(max_examples=30, deadline=None)
@given(shapes=shapes_st, seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1e-3, 1.0, 50.0]))
def test_global_norm_matches_optax_and_numpy(shapes, seed, scale):
    t = _tree(np.random.default_rng(seed), shapes, scale)
    want = np.sqrt(sum(np.sum(np.asarray(x, np.float64) ** 2) for x in jax.tree.leaves(t)))
    np.testing.assert_allclose(float(global_norm(t)), want, rtol=1e-5)
    np.testing.assert_allclose(float(global_norm(t)), float(optax.global_norm(t)), rtol=1e-5)


@pytest.mark.parametrize("scale", [1e-3, 10.0])  # below and above the clip
def test_clip_matches_optax_and_keeps_its_state(scale):
    t = _tree(np.random.default_rng(0), [(3, 4), (5,), (), (2, 2, 2)], scale)
    mine, theirs = clip_by_global_norm(1.0), optax.clip_by_global_norm(1.0)
    assert jax.tree.structure(mine.init(t)) == jax.tree.structure(theirs.init(t))
    a, _ = mine.update(t, mine.init(t))
    b, _ = theirs.update(t, theirs.init(t))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-9)
    if scale > 1:
        np.testing.assert_allclose(float(global_norm(a)), 1.0, rtol=1e-5)


def test_norm_of_many_leaves_compiles_to_a_few_kernels():
    """The reason for the rewrite: optax's per-leaf sum of squares is ~3 kernels per leaf on XLA
    CPU (multiply, reduce-window, reduce); over one vector it is a handful in all."""
    t = _tree(np.random.default_rng(1), [(64, 33)] * 40)
    count = lambda f: len(re.findall(r"\bfusion\(", jax.jit(f).lower(t).compile().as_text()))  # noqa: E731
    mine, theirs = count(global_norm), count(optax.global_norm)
    assert mine <= 6 < 40 <= theirs, (mine, theirs)


def test_non_finite_gradients_give_a_non_finite_norm():
    t = _tree(np.random.default_rng(2), [(3,), (2, 2)])
    t["p1"]["kernel"] = t["p1"]["kernel"].at[0, 0].set(jnp.nan)
    assert not np.isfinite(float(global_norm(t)))
    assert float(global_norm({})) == 0.0

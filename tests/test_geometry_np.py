"""care_jax.np_geometry (the converters' NumPy geometry) against plain references written from the
definitions, and against the jnp versions in care_jax.geometry."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from care_jax import geometry, np_geometry


def reference_resample(points, num):
    """Arc-length resampling by walking the segments (no interp), from the definition."""
    pts = np.asarray(points, np.float64)
    seg = [math.hypot(*(pts[i + 1] - pts[i])) for i in range(len(pts) - 1)]
    total = sum(seg)
    out = []
    for k in range(num):
        target = total * k / (num - 1) if num > 1 else 0.0
        i, acc = 0, 0.0
        while i < len(seg) - 1 and (acc + seg[i] < target or seg[i] == 0.0):
            acc += seg[i]
            i += 1
        w = 0.0 if seg[i] == 0.0 else min(max((target - acc) / seg[i], 0.0), 1.0)
        out.append(pts[i] * (1 - w) + pts[i + 1] * w)
    return np.array(out)


polylines = hnp.arrays(np.float64, st.tuples(st.integers(2, 12), st.just(2)),
                       elements=st.floats(-100.0, 100.0, allow_nan=False, allow_infinity=False))


@settings(max_examples=200, deadline=None)
@given(pts=polylines, num=st.integers(2, 40))
def test_resample_matches_the_segment_walk(pts, num):
    if np_geometry.arc_length(pts)[-1] == 0.0:
        np.testing.assert_array_equal(np_geometry.resample(pts, num), np.repeat(pts[:1], num, 0))
        return
    out = np_geometry.resample(pts, num)
    assert out.shape == (num, 2) and out.dtype == np.float64
    np.testing.assert_allclose(out, reference_resample(pts, num), atol=1e-7)
    np.testing.assert_allclose(out[0], pts[0], atol=1e-9)
    np.testing.assert_allclose(out[-1], pts[-1], atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(pts=polylines, spacing=st.floats(0.1, 50.0))
def test_resample_spacing_keeps_ends_and_spacing(pts, spacing):
    length = np_geometry.arc_length(pts)[-1]
    out = np_geometry.resample_spacing(pts, spacing)
    n = max(2, math.ceil(length / spacing) + 1)
    assert out.shape == (n, 2)
    if length > 1e-6:
        np.testing.assert_allclose(out, np_geometry.resample(pts, n), rtol=0, atol=0)
        # equal arc-length steps of at most `spacing` along the original polyline
        assert length / (n - 1) <= spacing + 1e-9


def test_resample_degenerate_inputs():
    np.testing.assert_array_equal(np_geometry.resample(np.array([[1.0, 2.0]]), 3), [[1.0, 2.0]] * 3)
    np.testing.assert_array_equal(np_geometry.resample(np.array([[1.0, 2.0], [1.0, 2.0]]), 3), [[1.0, 2.0]] * 3)
    np.testing.assert_allclose(np_geometry.resample(np.array([[0.0, 0.0], [4.0, 0.0]]), 5)[:, 0], [0, 1, 2, 3, 4])


@settings(max_examples=200, deadline=None)
@given(a=st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_matches_atan2_and_jnp(a):
    w = np_geometry.wrap_angle(a)
    assert -math.pi <= w < math.pi
    ref = math.atan2(math.sin(a), math.cos(a))
    assert abs((w - ref + math.pi) % (2 * math.pi) - math.pi) < 1e-9  # equal up to the pi / -pi seam
    assert abs(float(geometry.wrap_angle(np.float32(a))) - np.float32(w)) < 1e-3 or abs(abs(w) - math.pi) < 1e-3


def test_box_center_numpy_equals_jnp_and_rotation():
    rng = np.random.default_rng(0)
    xy, yaw = rng.normal(size=(7, 2)) * 50, rng.uniform(-4, 4, 7)
    c = np_geometry.box_center(xy, yaw, 1.461)
    ref = np.array([p + np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]]) @ [1.461, 0.0]
                    for p, h in zip(xy, yaw)])
    np.testing.assert_allclose(c, ref, atol=1e-12)
    np.testing.assert_allclose(np.asarray(geometry.box_center(xy.astype(np.float32), yaw.astype(np.float32), 1.461)),
                               c, atol=1e-4)


def test_yaw_rate_and_steer_of_a_circle():
    # a kinematic bicycle on a circle of radius R at speed v: yaw rate v / R, steer atan(L / R)
    v, R, L, dt = 8.0, 25.0, 3.089, 0.1
    t = np.arange(50) * dt
    yaw = np_geometry.wrap_angle(v / R * t + 3.0)  # crosses the +-pi seam
    rate = np_geometry.yaw_rate(yaw, dt)
    np.testing.assert_allclose(rate, v / R, atol=1e-9)
    np.testing.assert_allclose(np_geometry.steer_angle(rate, np.full(50, v), L), math.atan(L / R), atol=1e-9)
    np.testing.assert_allclose(np_geometry.steer_angle(rate, np.full(50, -v), L), math.atan(L / R), atol=1e-9)
    assert np_geometry.yaw_rate(np.array([1.0]), dt).tolist() == [0.0]


@pytest.mark.parametrize("speed, expected", [(0.0, 0.0), (0.2, 0.0), (-0.19, 0.0), (0.25, math.atan(0.5 * 3.0 / 0.25))])
def test_steer_is_zero_below_the_speed_threshold(speed, expected):
    assert np_geometry.steer_angle(np.array([0.5]), np.array([speed]), 3.0)[0] == pytest.approx(expected)

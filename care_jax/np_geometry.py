"""NumPy (float64) geometry for the data converters: polyline resampling, angle wrapping, the
rear-axle-to-box-centre conversion and the bicycle steering angle derived from the heading.

Code that runs inside jit (features, simulator, metrics) uses the jnp versions in
care_jax.geometry; these are for the offline conversion of logs and maps into a World.
"""

from __future__ import annotations

import math

import numpy as np

STEER_MIN_SPEED = 0.2  # m/s: below it the steering angle is set to 0 (PlanTF)
STEER_LIMIT = 2.0 * np.pi / 3.0  # rad: PlanTF's clip (arctan already stays inside +-pi/2)


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length [n] along a polyline [n, 2] (0 at the first point)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(points: np.ndarray, num: int) -> np.ndarray:
    """Resample a polyline [n, 2] to `num` points equally spaced in arc length (float64).

    A single point, or a polyline of zero length, gives its first point repeated."""
    pts = np.asarray(points, np.float64)
    if len(pts) == 1:
        return np.repeat(pts, num, 0)
    s = arc_length(pts)
    if s[-1] <= 0:
        return np.repeat(pts[:1], num, 0)
    t = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], -1)


def num_points_for_spacing(length: float, spacing: float) -> int:
    """Points needed to sample a polyline of `length` at most `spacing` apart (at least 2)."""
    return max(2, int(math.ceil(length / spacing)) + 1)


def resample_spacing(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline [n, 2] to equally spaced points at most `spacing` apart, both ends kept."""
    pts = np.asarray(points, np.float64)
    return resample(pts, num_points_for_spacing(arc_length(pts)[-1], spacing))


def box_center(xy, yaw, rear_to_center):
    """Box centres [..., 2] of vehicles whose reference point (rear axle) is at xy [..., 2] with
    heading yaw [...]: `rear_to_center` metres ahead along the heading."""
    return xy + rear_to_center * np.stack([np.cos(yaw), np.sin(yaw)], -1)


def yaw_rate(yaw: np.ndarray, dt: float) -> np.ndarray:
    """Yaw rate [T] (rad/s) of a heading sequence [T] sampled every dt s (central differences of the
    unwrapped heading, one-sided at the ends; 0 for a single sample)."""
    yaw = np.asarray(yaw, np.float64)
    if len(yaw) < 2:
        return np.zeros(len(yaw))
    return np.gradient(np.unwrap(yaw), dt)


def steer_angle(rate: np.ndarray, speed: np.ndarray, wheel_base: float) -> np.ndarray:
    """Front-wheel steering angle of a kinematic bicycle from its yaw rate and speed, as PlanTF
    derives the ego's: atan(yaw_rate * wheel_base / |v|), 0 where |v| <= 0.2 m/s, clipped to
    +-2 pi / 3."""
    v = np.abs(speed)
    steer = np.where(v > STEER_MIN_SPEED, np.arctan(rate * wheel_base / np.maximum(v, STEER_MIN_SPEED)), 0.0)
    return np.clip(steer, -STEER_LIMIT, STEER_LIMIT)

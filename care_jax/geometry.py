"""Geometry primitives shared by the feature builder, the simulator and the metrics.

All functions are pure jnp, float32, jit- and vmap-able, and operate on the trailing axes so that
any leading batch axes broadcast. Angles are radians, counter-clockwise from +x.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap to [-pi, pi)."""
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def rotation(yaw: jax.Array) -> jax.Array:
    """[..., 2, 2] rotation matrices R(yaw) mapping a local vector to the world frame."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def rotate(xy: jax.Array, yaw: jax.Array) -> jax.Array:
    """Rotate vectors [..., 2] by yaw (broadcast over leading axes)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x, y = xy[..., 0], xy[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y], -1)


def to_local(xy: jax.Array, origin: jax.Array, yaw: jax.Array) -> jax.Array:
    """World points [..., 2] -> frame at `origin` [2] with heading `yaw` []."""
    return rotate(xy - origin, -yaw)


def to_world(xy: jax.Array, origin: jax.Array, yaw: jax.Array) -> jax.Array:
    """Inverse of `to_local`."""
    return rotate(xy, yaw) + origin


def box_center(xy: jax.Array, yaw: jax.Array, rear_to_center) -> jax.Array:
    """Box centres [..., 2] of vehicles whose reference point (rear axle) is at xy [..., 2] with
    heading yaw [...]: `rear_to_center` metres ahead along the heading."""
    return xy + rear_to_center * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)


def box_corners(center: jax.Array, yaw: jax.Array, length: jax.Array, width: jax.Array) -> jax.Array:
    """Corners [..., 4, 2] of oriented boxes, counter-clockwise from front-left."""
    center, yaw, length, width = (jnp.asarray(x, jnp.float32) for x in (center, yaw, length, width))
    hl, hw = length / 2.0, width / 2.0
    local = jnp.stack(
        [jnp.stack([hl, hw], -1), jnp.stack([-hl, hw], -1), jnp.stack([-hl, -hw], -1), jnp.stack([hl, -hw], -1)],
        -2,
    )  # [..., 4, 2]
    return rotate(local, yaw[..., None]) + center[..., None, :]


def _project(corners: jax.Array, axis: jax.Array):
    p = jnp.sum(corners * axis[..., None, :], -1)
    return p.min(-1), p.max(-1)


def box_overlap(c1, yaw1, l1, w1, c2, yaw2, l2, w2) -> jax.Array:
    """Separating-axis test for two oriented boxes. Every argument broadcasts against the others
    (centres [..., 2], the rest [...]). True where they intersect (touching counts)."""
    scalars = [jnp.asarray(x, jnp.float32) for x in (yaw1, l1, w1, yaw2, l2, w2)]
    c1, c2 = jnp.asarray(c1, jnp.float32), jnp.asarray(c2, jnp.float32)
    shape = jnp.broadcast_shapes(*(x.shape for x in scalars), c1.shape[:-1], c2.shape[:-1])
    yaw1, l1, w1, yaw2, l2, w2 = (jnp.broadcast_to(x, shape) for x in scalars)
    c1, c2 = jnp.broadcast_to(c1, shape + (2,)), jnp.broadcast_to(c2, shape + (2,))
    k1 = box_corners(c1, yaw1, l1, w1)
    k2 = box_corners(c2, yaw2, l2, w2)
    k1, k2 = jnp.broadcast_arrays(k1, k2)
    axes = jnp.stack(
        [jnp.stack([jnp.cos(yaw1), jnp.sin(yaw1)], -1), jnp.stack([-jnp.sin(yaw1), jnp.cos(yaw1)], -1),
         jnp.stack([jnp.cos(yaw2), jnp.sin(yaw2)], -1), jnp.stack([-jnp.sin(yaw2), jnp.cos(yaw2)], -1)],
        -2,
    )  # [..., 4, 2]
    axes = jnp.broadcast_to(axes, k1.shape[:-2] + (4, 2))
    separated = jnp.zeros(k1.shape[:-2], bool)
    for i in range(4):
        a = axes[..., i, :]
        lo1, hi1 = _project(k1, a)
        lo2, hi2 = _project(k2, a)
        separated = separated | (hi1 < lo2) | (hi2 < lo1)
    return ~separated


def point_in_polygon(points: jax.Array, polygon: jax.Array, valid: jax.Array) -> jax.Array:
    """Even-odd ray casting. points [..., 2]; polygon [Q, 2] with mask [Q] (valid vertices must
    be a prefix; the polygon closes from the last valid vertex to the first). Returns [...] bool."""
    q = polygon.shape[0]
    nxt_idx = jnp.arange(q) + 1
    n_valid = jnp.sum(valid)
    nxt_idx = jnp.where((nxt_idx >= n_valid) | ~valid[jnp.clip(nxt_idx, 0, q - 1)], 0, nxt_idx)
    a = polygon  # [Q, 2]
    b = polygon[nxt_idx]
    px = points[..., None, 0]
    py = points[..., None, 1]
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    straddle = (ay > py) != (by > py)
    denom = jnp.where(by - ay == 0, 1e-12, by - ay)
    x_cross = ax + (py - ay) * (bx - ax) / denom
    hit = straddle & (px < x_cross) & valid
    return (jnp.sum(hit, -1) % 2) == 1


def polyline_lengths(points: jax.Array, valid: jax.Array) -> jax.Array:
    """Cumulative arc length [..., P] along a masked polyline (valid points a prefix)."""
    seg = jnp.linalg.norm(jnp.diff(points, axis=-2), axis=-1)
    seg = jnp.where(valid[..., 1:] & valid[..., :-1], seg, 0.0)
    return jnp.concatenate([jnp.zeros_like(seg[..., :1]), jnp.cumsum(seg, -1)], -1)


def resample_polyline(points: jax.Array, valid: jax.Array, num: int) -> tuple[jax.Array, jax.Array]:
    """Resample a masked polyline [P, 2] to `num` points equally spaced in arc length.

    Returns (points [num, 2], ok []) where ok is False when the polyline has fewer than 2 valid
    points (the output is then the first point repeated, or zeros)."""
    s = polyline_lengths(points, valid)
    total = jnp.max(jnp.where(valid, s, 0.0))
    n_valid = jnp.sum(valid)
    target = jnp.linspace(0.0, 1.0, num) * total
    # only valid points take part: push invalid ones past the end so searchsorted ignores them
    s_masked = jnp.where(valid, s, total + 1.0 + jnp.arange(s.shape[0], dtype=s.dtype))
    idx = jnp.clip(jnp.searchsorted(s_masked, target, side="right") - 1, 0, jnp.maximum(n_valid - 2, 0))
    s0, s1 = s_masked[idx], s_masked[idx + 1]
    w = jnp.clip((target - s0) / jnp.maximum(s1 - s0, 1e-9), 0.0, 1.0)
    out = points[idx] * (1.0 - w[:, None]) + points[idx + 1] * w[:, None]
    ok = (n_valid >= 2) & (total > 1e-6)
    out = jnp.where(ok, out, jnp.broadcast_to(points[0], out.shape))
    return out, ok


def polyline_headings(points: jax.Array) -> jax.Array:
    """Heading of each point [..., P] from the forward difference (last point repeats)."""
    d = jnp.diff(points, axis=-2)
    d = jnp.concatenate([d, d[..., -1:, :]], -2)
    return jnp.arctan2(d[..., 1], d[..., 0])


def project_to_polyline(point: jax.Array, points: jax.Array, valid: jax.Array):
    """Nearest point on a masked polyline [P, 2] to `point` [2].

    Returns (distance [], arc length s at the projection [], segment heading [], lateral offset []
    (positive to the left of the driving direction))."""
    a, b = points[:-1], points[1:]
    seg_ok = valid[:-1] & valid[1:]
    ab = b - a
    ab2 = jnp.maximum(jnp.sum(ab * ab, -1), 1e-12)
    t = jnp.clip(jnp.sum((point - a) * ab, -1) / ab2, 0.0, 1.0)
    proj = a + t[:, None] * ab
    d = jnp.linalg.norm(point - proj, axis=-1)
    d = jnp.where(seg_ok, d, jnp.inf)
    i = jnp.argmin(d)
    s_cum = polyline_lengths(points, valid)
    seg_len = jnp.sqrt(ab2)
    s = s_cum[i] + t[i] * seg_len[i]
    heading = jnp.arctan2(ab[i, 1], ab[i, 0])
    cross = ab[i, 0] * (point[1] - a[i, 1]) - ab[i, 1] * (point[0] - a[i, 0])
    lateral = jnp.sign(cross) * d[i]
    return d[i], s, heading, lateral


def interpolate_polyline(points: jax.Array, valid: jax.Array, s: jax.Array):
    """Point [.., 2] and heading at arc length s along a masked polyline [P, 2] (clamped to its
    ends; s may have any shape)."""
    cum = polyline_lengths(points, valid)
    n_valid = jnp.maximum(jnp.sum(valid), 2)
    total = cum[n_valid - 1]
    s = jnp.clip(s, 0.0, total)
    cum_masked = jnp.where(valid, cum, total + 1.0 + jnp.arange(cum.shape[0], dtype=cum.dtype))
    idx = jnp.clip(jnp.searchsorted(cum_masked, s, side="right") - 1, 0, n_valid - 2)
    s0, s1 = cum_masked[idx], cum_masked[idx + 1]
    w = jnp.clip((s - s0) / jnp.maximum(s1 - s0, 1e-9), 0.0, 1.0)
    p0, p1 = points[idx], points[idx + 1]
    xy = p0 * (1.0 - w[..., None]) + p1 * w[..., None]
    d = p1 - p0
    return xy, jnp.arctan2(d[..., 1], d[..., 0])

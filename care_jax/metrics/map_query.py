"""Where the ego box is on the map, per step: which lanes and drivable polygons hold its corners,
centre and rear axle, how far each corner is from the drivable area, and which lanes run along
the ego heading (jnp, static shapes).

Only the polygons nearest to the ego box are tested, so the cost does not grow with the map:
polygons are ranked per step by the distance between their bounding box and the ego box's, the
`cfg.map_lanes` nearest lanes and `cfg.map_drivable` nearest drivable polygons are tested for
containment, and the `cfg.map_distance_lanes` nearest lanes (with the drivable ones) for the
corner distance. Both are exact under a certificate that is computed alongside:
  * containment: a polygon whose bounding box misses the ego box's holds no ego point, so the
    result is exact while no more polygons than were tested touch the ego box;
  * distance: an untested polygon is at least its bounding-box distance away, so the minimum over
    the tested ones is exact while it does not exceed the next untested polygon's box distance.
Steps where a certificate fails for a decision that matters (a corner outside the drivable area
with an untested polygon possibly within `dac_max_violation`, or more touching polygons than
tested) are flagged in `overflow` (reported as `num_map_overflow`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from care_jax import geometry
from care_jax.metrics import geom


def closed_edges(poly, pv):
    """Edge start / end points [K, Q, 2] of masked polygons (valid vertices a prefix), the
    closing edge last -> first included; edge validity = vertex validity."""
    q = poly.shape[1]
    n = jnp.sum(pv, -1, keepdims=True)
    nxt = jnp.arange(q)[None] + 1
    nxt = jnp.where(nxt >= n, 0, nxt)
    return poly, jnp.take_along_axis(poly, nxt[..., None], axis=1)


def box_distance(lo, hi, box_lo, box_hi):
    """Distance between axis-aligned boxes [K, 2] (lo / hi corners) and [S, 2] -> [S, K]."""
    gap = jnp.maximum(0.0, jnp.maximum(lo[None] - box_hi[:, None], box_lo[:, None] - hi[None]))
    return jnp.sqrt(gap[..., 0] * gap[..., 0] + gap[..., 1] * gap[..., 1])


def rank_polygons(poly, pv, box_lo, box_hi, k):
    """Indices [S, k] of the k polygons whose bounding boxes are nearest to each step's ego box, and
    the sorted box distances [S, min(k + 1, K)] (the last one: the nearest untested polygon)."""
    big = 1e9
    lo = jnp.min(jnp.where(pv[..., None], poly, big), 1)
    hi = jnp.max(jnp.where(pv[..., None], poly, -big), 1)
    d = jnp.where(jnp.sum(pv, -1)[None] >= 2, box_distance(lo, hi, box_lo, box_hi), jnp.inf)
    neg, idx = jax.lax.top_k(-d, min(k + 1, d.shape[-1]))
    return idx[:, :k], -neg


def contains(pts, a, b, valid, n_valid):
    """Even-odd test of points [P, 2] in polygons given by edges a, b [K, Q, 2] -> [P, K] bool
    (same arithmetic as geometry.point_in_polygon; < 3 vertices contain nothing)."""
    px, py = pts[:, None, None, 0], pts[:, None, None, 1]
    ax, ay, bx, by = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
    straddle = (ay > py) != (by > py)
    denom = jnp.where(by - ay == 0, 1e-12, by - ay)
    x_cross = ax + (py - ay) * (bx - ax) / denom
    hit = straddle & (px < x_cross) & valid
    return ((jnp.sum(hit, -1) % 2) == 1) & (n_valid >= 3)


def edge_distance(pts, a, b, valid, n_valid):
    """Distance from points [P, 2] to the boundaries of polygons (edges a, b [K, Q, 2]) -> [P, K]
    (+inf with < 2 vertices; geom.boundary_distance's formula). x and y are kept apart, as a
    reduction over a minor axis of 2 is slow on CPU, and the root is taken after the minimum."""
    px, py = pts[:, None, None, 0], pts[:, None, None, 1]
    ax, ay = a[..., 0], a[..., 1]
    abx, aby = b[..., 0] - ax, b[..., 1] - ay
    apx, apy = px - ax, py - ay  # [P, K, Q]
    t = jnp.clip((apx * abx + apy * aby) / jnp.maximum(abx * abx + aby * aby, 1e-12), 0.0, 1.0)
    dx, dy = apx - t * abx, apy - t * aby
    d2 = jnp.min(jnp.where(valid, dx * dx + dy * dy, jnp.inf), -1)
    return jnp.where(n_valid >= 2, jnp.sqrt(d2), jnp.inf)


def _scatter(x, idx, n):
    """x [S, P, k] bool of the selected polygons idx [S, k] -> [S, P, n] over all polygons."""
    onehot = (idx[..., None] == jnp.arange(n)).astype(jnp.float32)  # [S, k, n]
    return jnp.einsum("spk,skn->spn", x.astype(jnp.float32), onehot) > 0


def _lane_heading_at(point, cl, cv, seg_heading):
    """Heading of the nearest valid segment of each centreline cl [K, P, 2] to point [2] (first
    minimum, as geometry.project_to_polyline; x and y apart) -> [K]."""
    ax, ay = cl[:, :-1, 0], cl[:, :-1, 1]
    abx, aby = cl[:, 1:, 0] - ax, cl[:, 1:, 1] - ay
    t = jnp.clip(((point[0] - ax) * abx + (point[1] - ay) * aby) / jnp.maximum(abx * abx + aby * aby, 1e-12), 0.0, 1.0)
    dx, dy = point[0] - (ax + t * abx), point[1] - (ay + t * aby)
    d = jnp.where(cv[:, :-1] & cv[:, 1:], jnp.sqrt(dx * dx + dy * dy), jnp.inf)  # root first: ties as there
    i = jnp.argmin(d, -1)
    return jnp.take_along_axis(seg_heading, i[:, None], 1)[:, 0]


def map_queries(world, corners, center, rear, yaw, cfg):
    """-> (in_lane [S, 6, L] for the 4 corners, centre, rear axle; corner_in_drivable [S, 4, D];
    corner_area_distance [S, 4]; centre lane aligned with the ego heading [S, L]; overflow [S])."""
    lanes = world.lanes
    lpoly, lpv = geom.lane_polygons(lanes)
    dpoly, dpv = world.drivable.polygon, world.drivable.point_valid & world.drivable.valid[:, None]
    L, D = lpoly.shape[0], dpoly.shape[0]
    kl, kd, kdist = min(cfg.map_lanes, L), min(cfg.map_drivable, D), min(cfg.map_distance_lanes, cfg.map_lanes, L)
    la, lb = closed_edges(lpoly, lpv)
    ln = jnp.sum(lpv, -1)
    seg = lanes.centerline[:, 1:] - lanes.centerline[:, :-1]
    seg_heading = jnp.arctan2(seg[..., 1], seg[..., 0])  # [L, P-1]
    box_lo, box_hi = jnp.min(corners, 1), jnp.max(corners, 1)  # [S, 2]; the centre and rear axle are inside
    l_idx, l_d = rank_polygons(lpoly, lpv, box_lo, box_hi, kl)
    if D:
        da, db = closed_edges(dpoly, dpv)
        dn = jnp.sum(dpv, -1)
        d_idx, d_d = rank_polygons(dpoly, dpv, box_lo, box_hi, kd)
    else:
        d_idx = jnp.zeros((corners.shape[0], 0), jnp.int32)
    pts = jnp.concatenate([corners, center[:, None], rear[:, None]], 1)  # [S, 6, 2]

    def one(xs):  # one step: its 6 points, ego yaw and selected polygons
        p, psi, li, di = xs
        in_l = contains(p, la[li], lb[li], lpv[li], ln[li])  # [6, kl]
        lj = li[:kdist]
        dist = jnp.min(edge_distance(p[:4], la[lj], lb[lj], lpv[lj], ln[lj]), -1)
        if D:
            in_d = contains(p[:4], da[di], db[di], dpv[di], dn[di])  # [4, kd]
            dist = jnp.minimum(dist, jnp.min(edge_distance(p[:4], da[di], db[di], dpv[di], dn[di]), -1))
        else:
            in_d = jnp.zeros((4, 0), bool)
        heading = _lane_heading_at(p[4], lanes.centerline[li], lanes.point_valid[li], seg_heading[li])
        aligned = jnp.abs(geometry.wrap_angle(heading - psi)) < 0.5 * jnp.pi  # [kl]
        return in_l, in_d, dist, aligned

    # chunked over steps to bound the memory of the [points, polygons, vertices] tests
    in_l, in_d, dist, aligned = jax.lax.map(one, (pts, yaw, l_idx, d_idx), batch_size=cfg.map_chunk)
    # certificates (see the module docstring)
    outside = ~jnp.any(in_l[:, :4], -1) & ~jnp.any(in_d, -1)  # [S, 4]
    thr = cfg.dac_max_violation
    next_lane = l_d[:, kdist] if L > kdist else jnp.full(dist.shape[:1], jnp.inf)
    unsure = (dist > next_lane[:, None]) & (next_lane[:, None] < thr)
    overflow = (l_d[:, kl] <= 0.0) if L > kl else jnp.zeros(dist.shape[:1], bool)
    if D:
        next_drv = d_d[:, kd] if D > kd else jnp.full(dist.shape[:1], jnp.inf)
        unsure = unsure | ((dist > next_drv[:, None]) & (next_drv[:, None] < thr))
        overflow = overflow | ((d_d[:, kd] <= 0.0) if D > kd else False)
    overflow = overflow | jnp.any(outside & unsure, -1)
    in_d = _scatter(in_d, d_idx, D) if D else jnp.zeros((pts.shape[0], 4, 0), bool)
    return _scatter(in_l, l_idx, L), in_d, dist, _scatter(aligned[:, None], l_idx, L)[:, 0], overflow

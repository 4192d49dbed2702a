"""Lane polygons from a ScenarioNet map: how far each lane reaches sideways (NumPy, host side).

ScenarioNet maps have no drivable-area polygon for Waymo, and lanes without a width in
intersections; the road edges and painted lines say where the road ends. The rule, per resampled
centreline point and side, casts a ray along the normal up to `max_reach` metres and finds the
nearest hit (beyond `min_hit`) of
  * a road edge (ROAD_EDGE_*, and nuScenes' `boundary_*` drivable-area rings): e,
  * a painted line (ROAD_LINE_*, UNKNOWN_LINE): l,
  * another (non-bike) lane's centreline running along this one (within 30 deg, either way): c.
The half width on that side is then
  * c < e (a lane lies beyond, before the road ends): l if the line is before that lane, else c / 2;
  * otherwise (the outermost lane on this side): e, so shoulders, parking and bike lanes up to the
    curb are drivable, as in nuPlan's drivable area (road segments span curb to curb);
  * nothing within reach: `open_half` (intersections, car parks: paved, no edge near);
never less than the lane's own width where the map gives one (boundary references, lane polygon;
else MIN_HALF), never
beyond the road edge, and on the inside of a bend never beyond 0.9 x the bend radius (so the
polygon does not fold over itself). A point beyond a road edge is therefore never inside a lane.
"""

from __future__ import annotations

import numpy as np

MAX_REACH = 6.0  # m, lateral search distance
MIN_HIT = 0.5  # m, hits nearer the centreline are noise (lines drawn on the centreline, merges)
DEFAULT_HALF_WIDTH = 1.75  # m, a lane's own half width where the map gives none
MIN_HALF = 1.0  # m, floor of the half width where the map gives the lane no width of its own
OPEN_HALF = 3.0  # m, half width where nothing is found within MAX_REACH
PARALLEL_DEG = 30.0  # a lane centreline hit counts as a neighbour lane within this angle
BEND_FRACTION = 0.9  # inner half width <= this x the local bend radius

EDGE_PREFIX = "ROAD_EDGE_"
LINE_TYPES_PREFIX = ("ROAD_LINE_", "UNKNOWN_LINE")


def xy_array(a) -> np.ndarray:
    """Planar points [N, 2] (float64) of a geometry given as a list / array [N, >=2]; [0, 2] if empty."""
    arr = np.asarray(a, np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0:
        return np.zeros((0, 2))
    return arr[:, :2]


def is_drivable_ring(key: str, feat: dict) -> bool:
    """nuScenes' drivable-area rings: `boundary_<i>` features (typed as a solid white line)."""
    return str(key).startswith("boundary_") and "polyline" in feat


def map_edges_and_lines(feats: dict, origin: np.ndarray):
    """Road edges and painted lines as origin-relative polylines -> (edges, lines), lists of [K, 2]."""
    edges, lines = [], []
    for key, f in feats.items():
        typ = str(f.get("type", ""))
        if "polyline" not in f:
            continue
        pts = xy_array(f["polyline"])
        if len(pts) < 2:
            continue
        pts = pts - origin
        if typ.startswith(EDGE_PREFIX) or is_drivable_ring(key, f):
            edges.append(pts)
        elif typ.startswith(LINE_TYPES_PREFIX):
            lines.append(pts)
    return edges, lines


def segments(polylines) -> tuple[np.ndarray, np.ndarray]:
    """Start / end points [M, 2] of every segment of a list of polylines."""
    a = [p[:-1] for p in polylines if len(p) >= 2]
    b = [p[1:] for p in polylines if len(p) >= 2]
    if not a:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(a), np.concatenate(b)


def _near(a, b, lo, hi):
    """Mask of segments whose bounding boxes meet the box [lo, hi]."""
    return (np.maximum(a, b) >= lo).all(-1) & (np.minimum(a, b) <= hi).all(-1)


def ray_hits(origins, dirs, a, b, reach=MAX_REACH, min_hit=MIN_HIT, admissible=None):
    """Distance along rays (origins, unit dirs [N, 2]) to the nearest crossing of segments a -> b
    [M, 2] within [min_hit, reach] -> (dist [N], +inf for none; index [N] of the segment, -1).
    `admissible(idx)`, given the indices of the candidate segments, returns which [N, len(idx)]
    may be hit."""
    n = len(origins)
    if n == 0 or len(a) == 0:
        return np.full(n, np.inf), np.full(n, -1)
    keep = _near(a, b, origins.min(0) - reach, origins.max(0) + reach)
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return np.full(n, np.inf), np.full(n, -1)
    a, b = a[idx], b[idx]
    e = b - a  # [M, 2]
    w = a[None] - origins[:, None]  # [N, M, 2]
    den = dirs[:, None, 0] * e[None, :, 1] - dirs[:, None, 1] * e[None, :, 0]  # cross(d, e)
    ok = np.abs(den) > 1e-9
    den = np.where(ok, den, 1.0)
    t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den  # along the ray
    u = (w[..., 0] * dirs[:, None, 1] - w[..., 1] * dirs[:, None, 0]) / den  # along the segment
    hit = ok & (u >= 0.0) & (u <= 1.0) & (t >= min_hit) & (t <= reach)
    if admissible is not None:
        hit &= admissible(idx)
    t = np.where(hit, t, np.inf)
    j = np.argmin(t, 1)
    dist = t[np.arange(n), j]
    return dist, np.where(np.isfinite(dist), idx[j], -1)


def normals(pts: np.ndarray) -> np.ndarray:
    """Unit left normals [N, 2] of a polyline [N, 2] (central differences, one-sided at the ends)."""
    d = np.gradient(pts, axis=0) if len(pts) > 2 else np.repeat(pts[1:2] - pts[:1], len(pts), 0)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return np.stack([-d[:, 1], d[:, 0]], -1)


def bend_limit(pts: np.ndarray, sign: float) -> np.ndarray:
    """Largest half width [N] on side `sign` (+1 left, -1 right) before the offset curve of the
    polyline folds: BEND_FRACTION x the bend radius on the inner side, +inf elsewhere."""
    n = len(pts)
    if n < 3:
        return np.full(n, np.inf)
    d = np.diff(pts, axis=0)
    head = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    seg = np.linalg.norm(d, axis=1)
    turn = np.diff(head)  # at the interior points, + = turning left
    ds = np.maximum(0.5 * (seg[1:] + seg[:-1]), 1e-6)
    curv = np.concatenate([[turn[0] / ds[0]], turn / ds, [turn[-1] / ds[-1]]])
    inner = sign * curv > 1e-6
    return np.where(inner, BEND_FRACTION / np.maximum(np.abs(curv), 1e-9), np.inf)


class LaneContext:
    """The map geometry the half-width rule reads: edge and line segments, and the centreline
    segments of every lane (with their directions and owners) for the neighbour test."""

    def __init__(self, edges, lines, centrelines: dict):
        self.edge_a, self.edge_b = segments(edges)
        self.line_a, self.line_b = segments(lines)
        keys = [k for k, p in centrelines.items() if len(p) >= 2]
        self.lane_a, self.lane_b = segments([centrelines[k] for k in keys])
        self.lane_owner = np.concatenate([np.full(len(centrelines[k]) - 1, i) for i, k in enumerate(keys)]) \
            if keys else np.zeros(0, int)
        self.key_index = {k: i for i, k in enumerate(keys)}
        d = self.lane_b - self.lane_a
        self.lane_dir = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)

    def neighbour_distance(self, pts, dirs, tangent, own_key):
        """Distance along each ray to the nearest other lane centreline running along this lane."""
        n = len(pts)
        if len(self.lane_a) == 0:
            return np.full(n, np.inf)
        own = self.key_index.get(own_key, -1)
        min_cos = np.cos(np.deg2rad(PARALLEL_DEG))

        def admissible(idx):  # other lanes' segments within PARALLEL_DEG of the lane, either way
            cos = np.abs(tangent @ self.lane_dir[idx].T)  # [N, M]
            return (cos >= min_cos) & (self.lane_owner[idx] != own)[None]

        return ray_hits(pts, dirs, self.lane_a, self.lane_b, admissible=admissible)[0]


def side_half_width(ctx: LaneContext, pts, tangent, sign: float, key: str, base: np.ndarray) -> np.ndarray:
    """Half width [N] on one side (+1 left, -1 right) of centreline points pts [N, 2] by the module
    rule; `base` [N] is the lane's own half width (the floor)."""
    dirs = sign * np.stack([-tangent[:, 1], tangent[:, 0]], -1)
    e = ray_hits(pts, dirs, ctx.edge_a, ctx.edge_b)[0]
    line = ray_hits(pts, dirs, ctx.line_a, ctx.line_b)[0]
    c = ctx.neighbour_distance(pts, dirs, tangent, key)
    beyond_lane = c < e
    w = np.where(beyond_lane, np.where(line < c, line, 0.5 * c), e)
    nothing = ~np.isfinite(e) & ~np.isfinite(line) & ~np.isfinite(c)
    w = np.where(nothing, OPEN_HALF, w)
    w = np.where(np.isfinite(w), w, np.where(np.isfinite(line), line, OPEN_HALF))
    w = np.maximum(w, base)
    w = np.minimum(w, np.minimum(e, bend_limit(pts, sign)))
    return np.minimum(w, MAX_REACH)


def lane_boundaries(ctx: LaneContext, pts, key: str, base_left, base_right):
    """Left and right boundary points [N, 2] of a lane with centreline pts [N, 2]; base_* [N] are
    the lane's own half widths."""
    nrm = normals(pts)
    tangent = np.stack([nrm[:, 1], -nrm[:, 0]], -1)
    wl = side_half_width(ctx, pts, tangent, 1.0, key, base_left)
    wr = side_half_width(ctx, pts, tangent, -1.0, key, base_right)
    return pts + wl[:, None] * nrm, pts - wr[:, None] * nrm


# ---- a lane's own width: boundary references (WOMD), lane polygon (nuScenes), else the default

def nearest_on_polyline(p: np.ndarray, line: np.ndarray):
    """Nearest points [N, 2] on polyline line [K, 2] to points p [N, 2]."""
    if len(line) == 1:
        return np.broadcast_to(line[0], p.shape).copy()
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("nkd,kd->nk", p[:, None] - a[None], ab) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    proj = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(p[:, None] - proj, axis=-1)
    return proj[np.arange(len(p)), d.argmin(1)]


def reference_boundary(refs, sign, pts, src_index, lines, half):
    """Boundary points [N, 2] (sign +1 left, -1 right) for resampled centreline pts, and which [N]
    come from the map: a referenced road line / edge (src_index = nearest source-polyline index
    per point; references index the source polyline), else the half width `half` (None: unknown,
    DEFAULT_HALF_WIDTH used)."""
    known = np.full(len(pts), half is not None)
    out = pts + sign * (DEFAULT_HALF_WIDTH if half is None else half) * normals(pts)
    for ref in refs or []:
        try:
            a, b = int(ref["lane_start_index"]), int(ref["lane_end_index"])
            line = lines[str(ref["boundary_feature_id"])]["polyline"]
        except (KeyError, ValueError, TypeError):
            continue
        if len(line) == 0:
            continue
        m = (src_index >= a) & (src_index <= b)
        if not m.any():
            continue
        near = nearest_on_polyline(pts[m], line)
        d = np.linalg.norm(near - pts[m], axis=1)
        good = (d > 0.3) & (d < 4.0)
        idx = np.flatnonzero(m)[good]
        out[idx] = near[good]
        known[idx] = True
    return out, known


def polygon_half_width(pts: np.ndarray, polygon) -> float | None:
    """Median distance from the centreline to the lane polygon's ring; None if implausible."""
    ring = np.asarray(polygon, np.float64)
    if len(ring) < 3:
        return None
    closed = np.concatenate([ring, ring[:1]])
    d = np.linalg.norm(nearest_on_polyline(pts, closed) - pts, axis=1)
    h = float(np.median(d))
    return h if 0.5 < h < 4.0 else None


def road_lines(feats, origin):
    """Road lines / edges as origin-relative 2-D polylines (the targets of boundary references)."""
    return {k: {"polyline": xy_array(f["polyline"]) - origin} for k, f in feats.items()
            if "polyline" in f and not str(f.get("type", "")).startswith("LANE_")}

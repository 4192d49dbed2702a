"""Cropping a nuPlan city map (care_jax.data.nuplan.graph.NuPlanMap) into a World: the lanes and
connectors near the ego path (resampled centre lines and boundaries, successors, speed limits), the
route's lanes, and the crosswalk and drivable polygons near the path."""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString

from care_jax import datatypes, np_geometry
from care_jax.data.nuplan.gpkg import DRIVABLE_LAYERS
from care_jax.data.nuplan.graph import NuPlanMap


def polygon_points(poly, num: int) -> np.ndarray:
    """Exterior ring of a polygon as at most `num` points (simplified, then resampled if needed)."""
    ring = np.asarray(poly.exterior.coords, np.float64)[:-1, :2]
    tol = 0.05
    while len(ring) > num and tol < 50:
        simp = poly.simplify(tol, preserve_topology=False)
        if simp.is_empty or simp.geom_type != "Polygon":
            break
        ring = np.asarray(simp.exterior.coords, np.float64)[:-1, :2]
        tol *= 2
    if len(ring) > num:
        closed = np.concatenate([ring, ring[:1]])
        ring = np_geometry.resample(closed, num + 1)[:-1]
    return ring


def _polygons(geom):
    if geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [geom]
    if hasattr(geom, "geoms"):
        return [g for sub in geom.geoms for g in _polygons(sub)]
    return []


def crop_lanes(m: NuPlanMap, path_xy: np.ndarray, radius: float, max_lanes: int) -> np.ndarray:
    """Indices of lane objects within `radius` of the ego path, nearest first, at most max_lanes."""
    if m.num_objects == 0 or len(path_xy) == 0:
        return np.zeros((0,), np.int64)
    path = LineString(path_xy) if len(path_xy) >= 2 else shapely.Point(path_xy[0])
    idx = m.tree.query(path, predicate="dwithin", distance=radius)
    if len(idx) == 0:
        return np.zeros((0,), np.int64)
    d = shapely.distance(m.tree.geometries.take(idx), path)
    order = np.lexsort((idx, d))  # distance, then index (deterministic)
    return np.asarray(idx)[order][:max_lanes]


def fill_map(world: datatypes.World, m: NuPlanMap, path_xy: np.ndarray, origin: np.ndarray, route_roadblocks,
             sizes: datatypes.WorldSizes, radius: float = 100.0) -> tuple[datatypes.World, dict]:
    """Write the cropped lanes, crosswalks, drivable polygons and the route into a NumPy world.

    Coordinates are written relative to `origin` (float64 map CRS metres); `route_roadblocks` is the
    (already corrected, if wanted) list of roadblock ids. Returns the world and {lane object index ->
    world lane index}.
    """
    L, P = sizes.max_lanes, sizes.lane_points
    keep = crop_lanes(m, path_xy, radius, L)
    ln = world.lanes
    world_index = {}
    for j, k in enumerate(keep):
        world_index[int(k)] = j
        c, lft, rgt = m.resampled(int(k), P)
        ln.centerline[j] = c - origin
        ln.left[j] = lft - origin
        ln.right[j] = rgt - origin
        ln.point_valid[j] = True
        ln.valid[j] = True
        ln.lane_type[j] = m.obj_type[k]
        sp = m.obj_speed[k]
        ln.has_speed_limit[j] = bool(np.isfinite(sp) and sp > 0)
        ln.speed_limit[j] = sp if ln.has_speed_limit[j] else 0.0
        ln.lane_id[j] = m.obj_id[k]
    for k, j in world_index.items():
        succ = [world_index[s] for s in m.obj_successors[k] if s in world_index][: sizes.max_successors]
        ln.successors[j, : len(succ)] = succ

    route = [str(r) for r in route_roadblocks]
    rank: dict = {}
    for i, r in enumerate(route):
        if r.lstrip("-").isdigit():
            rank.setdefault(int(r), i)
    on = [(rank[int(m.obj_roadblock[k])], int(m.obj_lane_index[k]), j) for k, j in world_index.items()
          if int(m.obj_roadblock[k]) in rank]
    for _, _, j in on:
        ln.on_route[j] = True
    r = world.route
    for i, (_, _, j) in enumerate(sorted(on)[: sizes.max_route]):
        r.lanes[i] = j
        r.valid[i] = True

    # crosswalks and drivable polygons near the path
    if len(path_xy):
        box = shapely.box(*(path_xy.min(0) - radius), *(path_xy.max(0) + radius))
        path = LineString(path_xy) if len(path_xy) >= 2 else shapely.Point(path_xy[0])
        _fill_polygons(world.crosswalks, [m.layers["crosswalks"]], box, path, origin,
                       sizes.max_crosswalks, sizes.crosswalk_points)
        _fill_polygons(world.drivable, [m.layers[n] for n in DRIVABLE_LAYERS], box, path, origin,
                       sizes.max_drivable, sizes.drivable_points)
    return world, world_index


def _fill_polygons(target, layers, box, path, origin, max_n, num_pts):
    cands = []
    for layer in layers:
        if not len(layer):
            continue
        geoms = layer.geometry
        hit = shapely.intersects(geoms, box)
        for g in geoms[hit]:
            for poly in _polygons(shapely.intersection(g, box)):
                if poly.area > 1e-3:
                    cands.append((float(poly.distance(path)), len(cands), poly))
    cands.sort(key=lambda c: (c[0], c[1]))
    for i, (_, _, poly) in enumerate(cands[:max_n]):
        pts = polygon_points(poly, num_pts)
        target.polygon[i, : len(pts)] = pts - origin
        target.point_valid[i, : len(pts)] = True
        target.valid[i] = True

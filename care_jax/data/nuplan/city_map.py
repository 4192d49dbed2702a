"""nuPlan city maps (GeoPackage `map.gpkg`) read without GDAL: sqlite3 + shapely WKB.

A GeoPackage is a SQLite file. Every vector layer is a table whose geometry column (named in
`gpkg_geometry_columns`) holds "GeoPackage binary" blobs: the magic `GP`, a version byte, a flags byte
(bit 0 byte order, bits 1-3 the envelope kind: 0 none, 1 -> 32 bytes, 2 or 3 -> 48, 4 -> 64), an int32
srs_id, the envelope, then standard WKB. We strip the header and decode the WKB with shapely.

CRS: the layer's srs_id is looked up in `gpkg_spatial_ref_sys`; the map's `meta` table names the
projected system (`projectedCoordSystem`, e.g. `epsg:32617`) that the devkit reprojects every layer
to and in which the log's ego poses live. Geographic layers (EPSG:4326, lon/lat) are projected to that
UTM zone with the Krüger series below (sub-millimetre inside a zone); layers already in the projected
system are used as they are; anything else is an error. `check_log_crs` compares the map's system and
extent with a log's ego poses (`ego_pose.epsg` and positions).

Lane graph (devkit direction): lane.successors = connectors with `exit_lane_fid == lane`;
connector.successors = `[entry_lane_fid]`. Baselines run in the direction of travel.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
import sqlite3
import struct
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from care_jax import datatypes
from care_jax.data.nuplan.db import NuPlanError, check_schema, connect

# Layer -> the columns the reader needs (geometry column comes from gpkg_geometry_columns).
MAP_LAYERS: dict[str, tuple[str, ...]] = {
    "lanes_polygons": ("fid", "lane_fid", "lane_group_fid", "lane_index", "speed_limit_mps",
                       "left_boundary_fid", "right_boundary_fid"),
    "lane_connectors": ("fid", "exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps"),
    "gen_lane_connectors_scaled_width_polygons": ("fid", "lane_connector_fid", "left_boundary_fid",
                                                  "right_boundary_fid"),
    "baseline_paths": ("fid", "lane_fid", "lane_connector_fid"),
    "boundaries": ("fid", "boundary_type_fid"),
    "lane_groups_polygons": ("fid",),
    "lane_group_connectors": ("fid", "from_lane_group_fid", "to_lane_group_fid"),
    "intersections": ("fid", "intersection_type_fid"),
    "stop_polygons": ("fid", "stop_polygon_type_fid"),
    "crosswalks": ("fid",),
    "carpark_areas": ("fid",),
    "generic_drivable_areas": ("fid",),
    "road_segments": ("fid",),
}
DRIVABLE_LAYERS = ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas")
GPKG_TABLES = {
    "gpkg_contents": ("table_name", "data_type", "srs_id"),
    "gpkg_geometry_columns": ("table_name", "column_name", "geometry_type_name", "srs_id"),
    "gpkg_spatial_ref_sys": ("srs_id", "organization", "organization_coordsys_id", "definition"),
    "meta": ("key", "value"),
}
_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}

# ----------------------------------------------------------------------------------------------
# UTM (transverse Mercator, WGS84) via the Krüger n-series to 6th order (Karney 2011).
# ----------------------------------------------------------------------------------------------
_A, _F = 6378137.0, 1.0 / 298.257223563
_N = _F / (2 - _F)
_E = math.sqrt(_F * (2 - _F))
_K0, _E0 = 0.9996, 500000.0
_AA = _A / (1 + _N) * (1 + _N**2 / 4 + _N**4 / 64 + _N**6 / 256)
_n = _N
_ALPHA = (
    _n / 2 - 2 * _n**2 / 3 + 5 * _n**3 / 16 + 41 * _n**4 / 180 - 127 * _n**5 / 288 + 7891 * _n**6 / 37800,
    13 * _n**2 / 48 - 3 * _n**3 / 5 + 557 * _n**4 / 1440 + 281 * _n**5 / 630 - 1983433 * _n**6 / 1935360,
    61 * _n**3 / 240 - 103 * _n**4 / 140 + 15061 * _n**5 / 26880 + 167603 * _n**6 / 181440,
    49561 * _n**4 / 161280 - 179 * _n**5 / 168 + 6601661 * _n**6 / 7257600,
    34729 * _n**5 / 80640 - 3418889 * _n**6 / 1995840,
    212378941 * _n**6 / 319334400,
)
_BETA = (
    _n / 2 - 2 * _n**2 / 3 + 37 * _n**3 / 96 - _n**4 / 360 - 81 * _n**5 / 512 + 96199 * _n**6 / 604800,
    _n**2 / 48 + _n**3 / 15 - 437 * _n**4 / 1440 + 46 * _n**5 / 105 - 1118711 * _n**6 / 3870720,
    17 * _n**3 / 480 - 37 * _n**4 / 840 - 209 * _n**5 / 4480 + 5569 * _n**6 / 90720,
    4397 * _n**4 / 161280 - 11 * _n**5 / 504 - 830251 * _n**6 / 7257600,
    4583 * _n**5 / 161280 - 108847 * _n**6 / 3991680,
    20648693 * _n**6 / 638668800,
)


def utm_zone_of_epsg(epsg: int) -> tuple[int, bool]:
    """EPSG 326ZZ (north) / 327ZZ (south) -> (zone, north)."""
    if 32601 <= epsg <= 32660:
        return epsg - 32600, True
    if 32701 <= epsg <= 32760:
        return epsg - 32700, False
    raise ValueError(f"EPSG:{epsg} is not a WGS84 UTM zone (expected 32601-32660 or 32701-32760)")


def lonlat_to_utm(lon, lat, epsg: int):
    """Project WGS84 lon/lat (degrees) to UTM easting/northing (m) of the zone EPSG:epsg."""
    zone, north = utm_zone_of_epsg(epsg)
    lam = np.radians(np.asarray(lon, np.float64) - (zone * 6 - 183))
    phi = np.radians(np.asarray(lat, np.float64))
    s = np.sin(phi)
    t = np.sinh(np.arctanh(s) - _E * np.arctanh(_E * s))
    xi_p = np.arctan2(t, np.cos(lam))
    eta_p = np.arctanh(np.sin(lam) / np.sqrt(1 + t * t))
    xi, eta = xi_p.copy(), eta_p.copy()
    for j, a in enumerate(_ALPHA, start=1):
        xi = xi + a * np.sin(2 * j * xi_p) * np.cosh(2 * j * eta_p)
        eta = eta + a * np.cos(2 * j * xi_p) * np.sinh(2 * j * eta_p)
    return _E0 + _K0 * _AA * eta, (0.0 if north else 1e7) + _K0 * _AA * xi


def utm_to_lonlat(east, north_m, epsg: int):
    """Inverse of lonlat_to_utm."""
    zone, north = utm_zone_of_epsg(epsg)
    xi = (np.asarray(north_m, np.float64) - (0.0 if north else 1e7)) / (_K0 * _AA)
    eta = (np.asarray(east, np.float64) - _E0) / (_K0 * _AA)
    xi_p, eta_p = xi.copy(), eta.copy()
    for j, b in enumerate(_BETA, start=1):
        xi_p = xi_p - b * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
        eta_p = eta_p - b * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
    tau_p = np.sin(xi_p) / np.sqrt(np.sinh(eta_p) ** 2 + np.cos(xi_p) ** 2)
    lam = np.arctan2(np.sinh(eta_p), np.cos(xi_p))
    psi = np.arcsinh(tau_p)  # isometric latitude of the sphere = conformal; iterate for the ellipsoid
    phi = np.arctan(tau_p)
    for _ in range(15):
        es = _E * np.sin(phi)
        phi = 2 * np.arctan(np.exp(psi) * ((1 + es) / (1 - es)) ** (_E / 2)) - np.pi / 2
    return np.degrees(lam) + (zone * 6 - 183), np.degrees(phi)


def parse_epsg(text: str) -> int | None:
    m = re.fullmatch(r"\s*epsg\s*:\s*(\d+)\s*", str(text), re.IGNORECASE)
    if m:
        return int(m.group(1))
    m = re.search(r"\+proj=utm\b.*?\+zone=(\d+)", str(text))
    if m:
        return (32700 if "+south" in str(text) else 32600) + int(m.group(1))
    return None


# ----------------------------------------------------------------------------------------------
# GeoPackage binary geometry
# ----------------------------------------------------------------------------------------------


def strip_gpkg_header(blob: bytes) -> bytes:
    """GeoPackage binary -> WKB; raises ValueError on a malformed header."""
    b = bytes(blob)
    if len(b) < 8 or b[:2] != b"GP":
        raise ValueError("missing the 'GP' magic of a GeoPackage geometry")
    flags = b[3]
    env = (flags >> 1) & 0x07
    if env not in _ENVELOPE_BYTES:
        raise ValueError(f"invalid envelope indicator {env}")
    start = 8 + _ENVELOPE_BYTES[env]
    if len(b) <= start:
        raise ValueError("geometry blob ends inside its header")
    return b[start:]


def gpkg_header(srs_id: int, geom=None) -> bytes:
    """A GeoPackage binary header (version 0, little endian, with an xy envelope when geom given)."""
    if geom is None or geom.is_empty:
        return b"GP" + bytes([0, 0b00000001]) + struct.pack("<i", srs_id)
    minx, miny, maxx, maxy = geom.bounds
    return b"GP" + bytes([0, 0b00000011]) + struct.pack("<i", srs_id) + struct.pack("<4d", minx, maxx, miny, maxy)


def to_gpkg_blob(geom, srs_id: int) -> bytes:
    return gpkg_header(srs_id, geom) + shapely.to_wkb(geom, byte_order=1)


# ----------------------------------------------------------------------------------------------
# The map
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class MapLayer:
    fields: dict  # column -> np.ndarray (object/float) of length n
    geometry: np.ndarray  # [n] shapely geometries (projected CRS metres)

    def __len__(self) -> int:
        return len(self.geometry)

    def col(self, name):
        return self.fields[name]


@dataclasses.dataclass
class NuPlanMap:
    path: str
    epsg: int  # projected CRS of the geometries (the meta table's projectedCoordSystem)
    stored_srs: str  # what the file stores, e.g. "EPSG:4326"
    layers: dict  # name -> MapLayer
    # lane graph over lanes + connectors ("lane objects"), index k:
    obj_id: np.ndarray  # int64 [K] fid (lanes: lane fid, connectors: connector fid)
    obj_type: np.ndarray  # int32 [K] LANE / LANE_CONNECTOR
    obj_roadblock: np.ndarray  # int64 [K] lane_group_fid / lane_group_connector_fid (-1 unknown)
    obj_lane_index: np.ndarray  # int64 [K] lane_index (connectors: 0)
    obj_speed: np.ndarray  # float64 [K] NaN = none
    obj_center: list  # [K] (n, 2) float64 arrays, direction of travel
    obj_left: list  # [K] (n, 2)
    obj_right: list  # [K] (n, 2)
    obj_successors: list  # [K] list of object indices
    obj_predecessors: list
    tree: shapely.STRtree  # over the centre lines
    extent: tuple  # (minx, miny, maxx, maxy) of the lane objects
    # roadblock graph: nodes ("rb", lane_group fid) / ("rbc", lane_group_connector fid)
    rb_nodes: list = dataclasses.field(default_factory=list)
    rb_polygon: dict = dataclasses.field(default_factory=dict)  # node -> shapely polygon
    rb_out: dict = dataclasses.field(default_factory=dict)  # node -> [node]
    rb_in: dict = dataclasses.field(default_factory=dict)
    rb_lanes: dict = dataclasses.field(default_factory=dict)  # node -> [lane object index]
    rb_tree: object = None  # STRtree over rb_polygon, in rb_nodes order

    def index_of(self, fid: int, obj_type: int) -> int | None:
        return self._lookup.get((int(obj_type), int(fid)))

    def __post_init__(self):
        self._lookup = {(int(t), int(i)): k for k, (t, i) in enumerate(zip(self.obj_type, self.obj_id))}
        self._resampled: dict = {}

    def resampled(self, k: int, num: int):
        """(centre, left, right) of lane object k resampled to `num` points (cached)."""
        key = (k, num)
        if key not in self._resampled:
            self._resampled[key] = (resample(self.obj_center[k], num), resample(self.obj_left[k], num),
                                    resample(self.obj_right[k], num))
        return self._resampled[key]

    @property
    def num_objects(self) -> int:
        return len(self.obj_id)


def _int_or(v, default=-1):
    try:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return default
        return int(v)
    except (TypeError, ValueError):
        return default


def _float_or_nan(v):
    try:
        return float("nan") if v is None else float(v)
    except (TypeError, ValueError):
        return float("nan")


def _read_layer(con, path, name, geom_col, cols, transform):
    try:
        rows = con.execute(f'SELECT {", ".join(chr(34) + c + chr(34) for c in cols)}, "{geom_col}" FROM "{name}"').fetchall()
    except sqlite3.Error as e:
        raise NuPlanError(f"{path}: malformed map layer {name!r} ({e})") from None
    wkbs = []
    for r in rows:
        g = r[-1]
        if g is None:
            raise NuPlanError(f"{path}: layer {name!r} has a feature with no geometry (fid {r[0]})")
        try:
            wkbs.append(strip_gpkg_header(g))
        except ValueError as e:
            raise NuPlanError(f"{path}: layer {name!r} feature fid {r[0]}: bad GeoPackage geometry ({e})") from None
    try:
        geoms = shapely.from_wkb(np.array(wkbs, dtype=object)) if wkbs else np.zeros((0,), object)
    except Exception as e:  # shapely.errors.GEOSException / ShapelyError
        raise NuPlanError(f"{path}: layer {name!r}: undecodable WKB geometry ({e})") from None
    if transform is not None and len(geoms):
        geoms = shapely.transform(geoms, transform)
    fields = {c: np.array([r[i] for r in rows], dtype=object) for i, c in enumerate(cols)}
    return MapLayer(fields=fields, geometry=np.asarray(geoms, dtype=object))


def _oriented(line: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Reverse a boundary polyline if it runs against the centre line."""
    if len(line) < 2 or len(center) < 2:
        return line
    d_same = np.linalg.norm(line[0] - center[0]) + np.linalg.norm(line[-1] - center[-1])
    d_flip = np.linalg.norm(line[-1] - center[0]) + np.linalg.norm(line[0] - center[-1])
    return line[::-1] if d_flip < d_same else line


def _offset(center: np.ndarray, dist: float) -> np.ndarray:
    d = np.gradient(center, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], -1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    return center + dist * n


def load_map(path: str | os.PathLike) -> NuPlanMap:
    """Read a nuPlan map.gpkg (cached per path and modification time)."""
    p = Path(path)
    if not p.exists():
        raise NuPlanError(f"{p}: nuPlan map GeoPackage not found (expected <map_root>/<location>/<version>/map.gpkg)")
    st = p.stat()
    return _load_map_cached(str(p.resolve()), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4)
def _load_map_cached(path: str, _mtime: int, _size: int) -> NuPlanMap:
    try:
        return _load_map(path)
    except NuPlanError:
        raise
    except (TypeError, ValueError, KeyError, IndexError, OverflowError, struct.error) as e:
        raise NuPlanError(f"{path}: unexpected content in the map GeoPackage ({type(e).__name__}: {e})") from None


def _load_map(path: str) -> NuPlanMap:
    con = connect(path, "nuPlan map GeoPackage")
    try:
        required = dict(GPKG_TABLES)
        required.update(MAP_LAYERS)
        check_schema(con, path, required, "nuPlan map GeoPackage")
        try:
            meta = dict(con.execute("SELECT key, value FROM meta").fetchall())
            geom_cols = {r[0]: (r[1], r[2]) for r in con.execute(
                "SELECT table_name, column_name, srs_id FROM gpkg_geometry_columns")}
            srs = {r[0]: (r[1], r[2], r[3]) for r in con.execute(
                "SELECT srs_id, organization, organization_coordsys_id, definition FROM gpkg_spatial_ref_sys")}
        except sqlite3.Error as e:
            raise NuPlanError(f"{path}: malformed GeoPackage metadata tables ({e})") from None
        if "projectedCoordSystem" not in meta:
            raise NuPlanError(f"{path}: the 'meta' table has no 'projectedCoordSystem' row (expected e.g. 'epsg:32617')")
        epsg = parse_epsg(meta["projectedCoordSystem"])
        if epsg is None:
            raise NuPlanError(f"{path}: cannot read the projected CRS {meta['projectedCoordSystem']!r} "
                              "(expected 'epsg:326ZZ' / 'epsg:327ZZ', a WGS84 UTM zone)")
        try:
            utm_zone_of_epsg(epsg)
        except ValueError as e:
            raise NuPlanError(f"{path}: {e}") from None

        layers, stored = {}, set()
        for name, cols in MAP_LAYERS.items():
            if name not in geom_cols:
                raise NuPlanError(f"{path}: layer {name!r} is not registered in gpkg_geometry_columns")
            gcol, srs_id = geom_cols[name]
            if srs_id not in srs:
                raise NuPlanError(f"{path}: layer {name!r} uses srs_id {srs_id}, which is not in gpkg_spatial_ref_sys")
            org, code, _definition = srs[srs_id]
            org = str(org or "").upper()
            if org == "EPSG" and int(code) == 4326:
                transform = lambda xy: np.stack(lonlat_to_utm(xy[:, 0], xy[:, 1], epsg), -1)  # noqa: E731
                stored.add("EPSG:4326")
            elif org == "EPSG" and int(code) == epsg:
                transform = None
                stored.add(f"EPSG:{epsg}")
            else:
                raise NuPlanError(f"{path}: layer {name!r} is stored in {org}:{code}; expected EPSG:4326 (lon/lat) "
                                  f"or the map's projected system EPSG:{epsg}")
            layers[name] = _read_layer(con, path, name, gcol, cols, transform)
    finally:
        con.close()
    return _build_graph(path, epsg, "+".join(sorted(stored)), layers)


def _coords(geom) -> np.ndarray:
    if geom is None or geom.is_empty:
        return np.zeros((0, 2))
    if geom.geom_type == "MultiLineString":
        geom = shapely.line_merge(geom)
        if geom.geom_type == "MultiLineString":
            geom = max(geom.geoms, key=lambda g: g.length)
    if geom.geom_type != "LineString":
        raise ValueError(f"expected a LineString, found {geom.geom_type}")
    return np.asarray(geom.coords, np.float64)[:, :2]


def _build_graph(path, epsg, stored, layers) -> NuPlanMap:
    lanes, conns = layers["lanes_polygons"], layers["lane_connectors"]
    base, bnd = layers["baseline_paths"], layers["boundaries"]
    cpoly = layers["gen_lane_connectors_scaled_width_polygons"]
    bnd_of = {_int_or(f): g for f, g in zip(bnd.col("fid"), bnd.geometry)}
    base_lane, base_conn = {}, {}
    for lf, cf, g in zip(base.col("lane_fid"), base.col("lane_connector_fid"), base.geometry):
        if _int_or(lf) >= 0:
            base_lane[_int_or(lf)] = g
        elif _int_or(cf) >= 0:
            base_conn[_int_or(cf)] = g
    cpoly_of = {_int_or(c): (_int_or(lb), _int_or(rb)) for c, lb, rb in zip(
        cpoly.col("lane_connector_fid"), cpoly.col("left_boundary_fid"), cpoly.col("right_boundary_fid"))}

    ids, types, rb, lidx, speed, center, left, right = [], [], [], [], [], [], [], []

    def boundary(fid, c, side, what):
        g = bnd_of.get(fid)
        if g is None:
            # nuPlan maps name both boundaries of every lane; a connector without its polygon row
            # falls back to the centre line offset by half the devkit's nominal 3.5 m lane width.
            return _offset(c, 1.75 if side == "left" else -1.75)
        try:
            return _oriented(_coords(g), c)
        except ValueError as e:
            raise NuPlanError(f"{path}: boundary {fid} of {what}: {e}") from None

    for i in range(len(lanes)):
        fid = _int_or(lanes.col("lane_fid")[i], _int_or(lanes.col("fid")[i]))
        g = base_lane.get(fid)
        if g is None:
            raise NuPlanError(f"{path}: lane {fid} has no baseline_paths row (expected one with lane_fid = {fid})")
        try:
            c = _coords(g)
        except ValueError as e:
            raise NuPlanError(f"{path}: baseline of lane {fid}: {e}") from None
        ids.append(fid); types.append(datatypes.LANE); rb.append(_int_or(lanes.col("lane_group_fid")[i]))
        lidx.append(_int_or(lanes.col("lane_index")[i], 0)); speed.append(_float_or_nan(lanes.col("speed_limit_mps")[i]))
        center.append(c)
        left.append(boundary(_int_or(lanes.col("left_boundary_fid")[i]), c, "left", f"lane {fid}"))
        right.append(boundary(_int_or(lanes.col("right_boundary_fid")[i]), c, "right", f"lane {fid}"))
    for i in range(len(conns)):
        fid = _int_or(conns.col("fid")[i])
        g = base_conn.get(fid)
        if g is None:
            raise NuPlanError(f"{path}: lane connector {fid} has no baseline_paths row (lane_connector_fid = {fid})")
        try:
            c = _coords(g)
        except ValueError as e:
            raise NuPlanError(f"{path}: baseline of lane connector {fid}: {e}") from None
        lb, rbf = cpoly_of.get(fid, (-1, -1))
        ids.append(fid); types.append(datatypes.LANE_CONNECTOR); rb.append(_int_or(conns.col("lane_group_connector_fid")[i]))
        lidx.append(0); speed.append(_float_or_nan(conns.col("speed_limit_mps")[i]))
        center.append(c)
        left.append(boundary(lb, c, "left", f"lane connector {fid}"))
        right.append(boundary(rbf, c, "right", f"lane connector {fid}"))

    K = len(ids)
    lookup = {(t, i): k for k, (t, i) in enumerate(zip(types, ids))}
    succ, pred = [[] for _ in range(K)], [[] for _ in range(K)]
    for i in range(len(conns)):
        k = lookup[(datatypes.LANE_CONNECTOR, _int_or(conns.col("fid")[i]))]
        exit_lane = lookup.get((datatypes.LANE, _int_or(conns.col("exit_lane_fid")[i])))
        entry_lane = lookup.get((datatypes.LANE, _int_or(conns.col("entry_lane_fid")[i])))
        if exit_lane is not None:  # exit lane -> connector
            succ[exit_lane].append(k)
            pred[k].append(exit_lane)
        if entry_lane is not None:  # connector -> entry lane
            succ[k].append(entry_lane)
            pred[entry_lane].append(k)
    lines = np.array([LineString(c) if len(c) >= 2 else shapely.Point(c[0]) for c in center], dtype=object)
    if K:
        allc = np.concatenate(center)
        extent = (*allc.min(0), *allc.max(0))
    else:
        extent = (0.0, 0.0, 0.0, 0.0)
    # roadblock graph (devkit: roadblock.outgoing = connectors with from_lane_group_fid == it;
    # connector.outgoing = [to_lane_group_fid]; incoming the other way round)
    groups, gconns = layers["lane_groups_polygons"], layers["lane_group_connectors"]
    rb_polygon = {("rb", _int_or(f)): g for f, g in zip(groups.col("fid"), groups.geometry)}
    rb_polygon.update({("rbc", _int_or(f)): g for f, g in zip(gconns.col("fid"), gconns.geometry)})
    rb_out = {n: [] for n in rb_polygon}
    rb_in = {n: [] for n in rb_polygon}
    for f, a, b in zip(gconns.col("fid"), gconns.col("from_lane_group_fid"), gconns.col("to_lane_group_fid")):
        c, ra, rb_ = ("rbc", _int_or(f)), ("rb", _int_or(a)), ("rb", _int_or(b))
        if ra in rb_polygon:
            rb_out[ra].append(c); rb_in[c].append(ra)
        if rb_ in rb_polygon:
            rb_out[c].append(rb_); rb_in[rb_].append(c)
    rb_lanes = {n: [] for n in rb_polygon}
    for k, (ty, r) in enumerate(zip(types, rb)):
        node = ("rb" if ty == datatypes.LANE else "rbc", int(r))
        if node in rb_lanes:
            rb_lanes[node].append(k)
    rb_nodes = list(rb_polygon)
    return NuPlanMap(
        rb_nodes=rb_nodes, rb_polygon=rb_polygon, rb_out=rb_out, rb_in=rb_in, rb_lanes=rb_lanes,
        rb_tree=shapely.STRtree(np.array([rb_polygon[n] for n in rb_nodes], dtype=object)) if rb_nodes else None,
        path=path, epsg=epsg, stored_srs=stored, layers=layers,
        obj_id=np.array(ids, np.int64), obj_type=np.array(types, np.int32), obj_roadblock=np.array(rb, np.int64),
        obj_lane_index=np.array(lidx, np.int64), obj_speed=np.array(speed, np.float64),
        obj_center=center, obj_left=left, obj_right=right, obj_successors=succ, obj_predecessors=pred,
        tree=shapely.STRtree(lines), extent=tuple(float(v) for v in extent),
    )


def find_map(map_root: str | os.PathLike, location: str) -> Path:
    """<map_root>/<location>/<version>/map.gpkg, the version taken from nuplan-maps-v*.json if present.

    `map_root` may also be a .gpkg file itself.
    """
    root = Path(map_root)
    if root.suffix == ".gpkg":
        if not root.is_file():
            raise NuPlanError(f"{root}: nuPlan map GeoPackage not found")
        return root
    if not root.is_dir():
        raise NuPlanError(f"{root}: nuPlan map root not found (expected a folder with <location>/<version>/map.gpkg)")
    for js in sorted(root.glob("nuplan-maps-v*.json")):
        try:
            version = json.loads(js.read_text())[location]["version"]
        except (KeyError, TypeError, ValueError):
            continue
        cand = root / location / str(version) / "map.gpkg"
        if not cand.is_file():
            raise NuPlanError(f"{cand}: nuPlan map GeoPackage not found ({js.name} names version {version} for {location})")
        return cand
    cands = sorted((root / location).glob("*/map.gpkg"))
    if len(cands) != 1:
        raise NuPlanError(
            f"{root / location}: expected exactly one <version>/map.gpkg for map {location!r}, found {len(cands)}"
        )
    return cands[0]


def check_log_crs(m: NuPlanMap, ego_xy: np.ndarray, ego_epsg: np.ndarray, log_path: str, margin: float = 500.0) -> None:
    """The log's ego poses must be in the map's projected CRS and inside its extent (+ margin)."""
    codes = sorted({int(e) for e in np.asarray(ego_epsg).tolist() if int(e) >= 0})
    if codes and codes != [m.epsg]:
        raise NuPlanError(f"{log_path}: ego_pose.epsg is {codes}, but map {m.path} is in EPSG:{m.epsg}")
    if m.num_objects == 0:
        return
    minx, miny, maxx, maxy = m.extent
    x, y = ego_xy[:, 0], ego_xy[:, 1]
    outside = (x < minx - margin) | (x > maxx + margin) | (y < miny - margin) | (y > maxy + margin)
    if np.any(outside):
        i = int(np.argmax(outside))
        raise NuPlanError(
            f"{log_path}: ego pose ({x[i]:.1f}, {y[i]:.1f}) lies outside map {m.path} "
            f"(extent x {minx:.0f}..{maxx:.0f}, y {miny:.0f}..{maxy:.0f} in EPSG:{m.epsg}); wrong map or CRS?"
        )


# ----------------------------------------------------------------------------------------------
# Route correction (PlanTF / PDM `route_roadblock_correction`, re-implemented on our graph)
# ----------------------------------------------------------------------------------------------


def _resolve_node(m: NuPlanMap, rid: str):
    """A route id names a roadblock if one has that fid, else a roadblock connector (devkit order)."""
    try:
        i = int(rid)
    except ValueError:
        return None
    for node in (("rb", i), ("rbc", i)):
        if node in m.rb_polygon:
            return node
    return None


def _path_heading(c: np.ndarray) -> np.ndarray:
    d = np.diff(c, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]]) if len(h) else np.zeros(len(c))


def _start_candidates(m: NuPlanMap, route_nodes: set, xy: np.ndarray, yaw: float,
                      heading_thresh: float = np.pi / 4, dist_thresh: float = 3.0):
    """(best start node, all candidate nodes), as PlanTF's get_current_roadblock_candidates."""
    pt = shapely.Point(float(xy[0]), float(xy[1]))
    geoms = m.rb_tree.geometries
    idx = m.rb_tree.query(shapely.box(xy[0] - 1.0, xy[1] - 1.0, xy[0] + 1.0, xy[1] + 1.0), predicate="intersects")
    cands = [m.rb_nodes[i] for i in sorted(idx)]
    if not cands:  # the nearest roadblock and the nearest roadblock connector
        for kind in ("rb", "rbc"):
            ks = [i for i, n in enumerate(m.rb_nodes) if n[0] == kind]
            if ks:
                cands.append(m.rb_nodes[min(ks, key=lambda i: (geoms[i].distance(pt), i))])
    on, on_d, off, off_d, all_d = [], [], [], [], []
    for node in cands:
        best = np.inf
        for k in m.rb_lanes.get(node, []):
            c = m.obj_center[k]
            d = np.linalg.norm(c - xy[None], axis=1)
            j = int(np.argmin(d))
            herr = abs((_path_heading(c)[j] - yaw + np.pi) % (2 * np.pi) - np.pi)
            best = min(best, d[j])
            if herr < heading_thresh and d[j] < dist_thresh:
                (on if node in route_nodes else off).append(node)
                (on_d if node in route_nodes else off_d).append(d[j])
        all_d.append(best)
    if on:
        return on[int(np.argmin(on_d))], on
    if off:
        return off[int(np.argmin(off_d))], off
    if cands:
        return cands[int(np.argmin(all_d))], cands
    return None, []


def _bfs(m: NuPlanMap, start, targets, max_depth: int, forward: bool):
    """Shortest path start -> any target within max_depth nodes (start = depth 1), in driving order."""
    targets = set(targets)
    edges = m.rb_out if forward else m.rb_in
    parent = {start: None}
    frontier, depth = [start], 1
    while frontier and depth <= max_depth:
        for node in frontier:
            if node in targets:
                path = [node]
                while parent[path[-1]] is not None:
                    path.append(parent[path[-1]])
                return path[::-1] if forward else path
        nxt = []
        for node in frontier:
            for n in edges.get(node, []):
                if n not in parent:
                    parent[n] = node
                    nxt.append(n)
        frontier, depth = nxt, depth + 1
    return None


def correct_route(m: NuPlanMap, route_ids, xy: np.ndarray, yaw: float, depth_backward: int = 15,
                  depth_forward: int = 30) -> list[str]:
    """PlanTF's route_roadblock_correction: splice in a path from the ego's roadblock when it starts
    off-route, link consecutive route blocks that are not connected, cut the route at a loop."""
    route = [n for n in (_resolve_node(m, r) for r in route_ids) if n is not None]
    if not route or m.rb_tree is None:
        return [str(r) for r in route_ids]
    start, cands = _start_candidates(m, set(route), np.asarray(xy, np.float64), float(yaw))
    if start is not None and start not in route:
        path = _bfs(m, route[0], cands, depth_backward, forward=False)
        if path is not None:
            route = path[:-1] + route
        else:
            path = _bfs(m, start, route[:3], depth_forward, forward=True)
            if path is not None:
                end = route.index(path[-1])
                route = path + route[end + 1:]
    fixed = [route[0]]
    for a, b in zip(route[:-1], route[1:]):
        if a not in m.rb_in.get(b, []):
            path = _bfs(m, a, [b], depth_forward, forward=True)
            if path is not None and len(path) >= 3:
                fixed.extend(path[1:-1])
        fixed.append(b)
    route = fixed
    seen = []
    for i, node in enumerate(route):  # loops only happen at intersections: roadblock connectors
        if node[0] != "rbc":
            continue
        poly = m.rb_polygon[node]
        if any(poly.intersection(p).area > 1.0 for p in seen):
            route = route[:i]
            break
        seen.append(poly)
    return [str(n[1]) for n in route]


# ----------------------------------------------------------------------------------------------
# Cropping the map into a World
# ----------------------------------------------------------------------------------------------


def resample(points: np.ndarray, num: int) -> np.ndarray:
    """Resample a polyline to `num` points equally spaced in arc length (float64)."""
    pts = np.asarray(points, np.float64)
    if len(pts) == 1:
        return np.repeat(pts, num, 0)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(pts[:1], num, 0)
    t = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], -1)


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
        ring = resample(closed, num + 1)[:-1]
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

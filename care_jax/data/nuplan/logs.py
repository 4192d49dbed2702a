"""nuPlan logs (+ maps) -> World, without the devkit.

Public names
------------
  scenarios(db_path, map_root=None, sizes=None, **filters)  -> iterator of World (one per window)
  iter_records(...)                                          -> iterator of ScenarioRecord (world + info)
  read_log(db_path, rate_hz=10)                              -> NuPlanLog (whole log, ego + boxes)
  split_scenarios(split_name, nuplan_root, cfg=None)         -> iterator of World of val14 / test14-*
  convert_log(db_path, map_root, out_dir, cfg=None)          -> summary dict (a dataset build task)
  plan_logs(db_paths, filter)                                -> [(db_path, per-log filter)] for global filters
  load_worlds(npz_path)                                      -> (stacked World, list of info dicts)
  ScenarioFilter, candidates, apply_filters, select_scenarios, read_token_list, NuPlanError

Scenario windows (as the devkit builds them)
-------------------------------------------
Candidates are lidar_pc rows ("tokens"). A tagged row gives a scenario of its tag type (several tags:
the lexicographic MAX among the allowed types, as the devkit's SQL); with no type filter every row
of a valid scene is a candidate and untagged rows are of type "unknown". Valid scenes are those
with two scenes before and after in name order (`row_num >= 3 AND row_num < count - 1`).
Filters, in the devkit's order: `num_scenarios_per_type` (equisampling: every len//n-th, truncated
to n; deterministic, `shuffle: false`), `limit_total_scenarios` (int = count, float = fraction;
'unknown' scenarios are removed first), then `timestamp_threshold_s` (per type, in time order, a
scenario is dropped if it starts within the threshold of the last kept one). Like the devkit's
scenario list, the result is sorted by token.
`remove_invalid_goals` drops candidates whose scene has no goal ego pose.

The window of a scenario token at time t starts at t - 3 s and lasts 15 s: the lidar_pc rows with
timestamps in [t - 3 s, t + 12 s] (both inclusive), every 2nd row (20 Hz -> 10 Hz); usually 151
iterations. Goal and route come from the TOKEN's scene.

World time layout
-----------------
World index `sizes.history_steps - 1` (20) is iteration 0 of the window (t - 3 s). Indices 0..19 are
the 2 s of history before it (rows r0 - 40, r0 - 38, ..., r0 - 2, as the devkit's past sampling),
index 20 + k is iteration k. With the default 171 steps the World holds history + iterations
0..150. Steps with no log data (before the log starts, after the window ends) are invalid;
`num_valid_steps` = 20 + number of window iterations (capped at num_steps).

Frames: world coordinates are the map CRS (UTM metres) MINUS a per-scenario origin (the ego rear
axle at index 20, rounded to 1 m) so that float32 keeps centimetre precision; the origin is in
`ScenarioRecord.info["origin"]`. Headings are unchanged (UTM grid). Ego = rear axle (nuPlan's
ego_pose), ego velocity rotated to the world frame, accel = acceleration_x, steer = 0 (the devkit
builds logged states with zero steering). Agents = box centres; static objects have zero
velocity. Track ids are the index of the track token in the log's sorted track list (stable across
windows of one log; `info["track_tokens"]` maps them back).

Agents kept (max_agents): tracks present at index 20 first, nearest to the ego there first; then
the others by their closest approach to the ego. Lanes kept (max_lanes): lanes and connectors whose
centre line is within `map_radius` (100 m) of the ego path (valid steps), nearest first.
With a map, the scene's route roadblocks are repaired as PlanTF does (nuplan_map.correct_route;
`route_correction=False` keeps them raw) and lanes of route roadblocks are on_route.
Without a map (map_root None) lanes/crosswalks/drivable/route lanes are empty (valid False), but
ego, agents and the goal are filled.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import jax
import numpy as np

from care_jax import datatypes
from care_jax.config_util import dataclass_from
from care_jax.data.nuplan import city_map
from care_jax.data.nuplan.db import LogTables, NuPlanError, read_tables

__all__ = [
    "NuPlanError", "ScenarioFilter", "ScenarioRecord", "NuPlanLog", "scenarios", "iter_records", "read_log",
    "split_scenarios", "convert_log", "plan_logs", "load_worlds", "select_scenarios", "candidates", "SPLITS",
]

ROW_INTERVAL_US = 50_000  # 20 Hz lidar_pc rows
SUBSAMPLE = 2  # -> 10 Hz
WINDOW_OFFSET_US = -3_000_000  # window starts 3 s before the tagged token
WINDOW_DURATION_US = 15_000_000

CHALLENGE_TYPES = datatypes.SCENARIO_TYPES[:-1]  # the 14 nuPlan challenge types
SPLIT_DIR = Path(__file__).with_name("splits")


@dataclasses.dataclass(frozen=True)
class ScenarioFilter:
    """The devkit's ScenarioFilter fields that matter here (None = filter off), plus `all_scenes`."""

    scenario_types: tuple | None = None
    scenario_tokens: tuple | None = None
    log_names: tuple | None = None
    map_names: tuple | None = None
    num_scenarios_per_type: int | None = None
    limit_total_scenarios: int | float | None = None
    timestamp_threshold_s: float | None = None
    remove_invalid_goals: bool = False
    all_scenes: bool = False  # ours: True keeps the first/last 2 scenes (the devkit drops them)
    shuffle: bool = False  # only False (deterministic equisampling) is supported

    def __post_init__(self):
        if self.shuffle:
            raise ValueError("ScenarioFilter.shuffle=True (random sampling) is not supported; use equisampling")
        for name in ("scenario_types", "scenario_tokens", "log_names", "map_names"):
            v = getattr(self, name)
            if isinstance(v, str):
                object.__setattr__(self, name, (v,))
            elif v is not None:
                object.__setattr__(self, name, tuple(v))
        if self.num_scenarios_per_type is not None and self.num_scenarios_per_type < 1:
            raise ValueError(f"num_scenarios_per_type must be >= 1, got {self.num_scenarios_per_type}")

    @classmethod
    def from_config(cls, cfg: Any) -> "ScenarioFilter":
        return dataclass_from(cls, cfg)


@dataclasses.dataclass(frozen=True)
class Candidate:
    db_index: int  # position of the log in the list given to select_scenarios
    row: int  # lidar_pc row of the scenario token
    token: str
    timestamp: int
    scenario_type: str


@dataclasses.dataclass
class ScenarioRecord:
    world: datatypes.World
    info: dict


# ----------------------------------------------------------------------------------------------
# Candidates and filters
# ----------------------------------------------------------------------------------------------


def valid_scene_mask(t: LogTables) -> np.ndarray:
    """[S] bool: scenes with at least two scenes before and after (in name order), as the devkit."""
    S = len(t.scene_name)
    rank = np.arange(1, S + 1)
    return (rank >= 3) & (rank < S - 1)


def candidates(t: LogTables, f: ScenarioFilter, db_index: int = 0) -> list[Candidate]:
    """The devkit's get_scenarios_from_db rows for one log, in timestamp order."""
    if f.log_names is not None and t.log_name not in f.log_names:
        return []
    if f.map_names is not None and t.map_name not in f.map_names:
        return []
    ok_scene = np.ones(len(t.scene_name), bool) if f.all_scenes else valid_scene_mask(t)
    if f.remove_invalid_goals:
        ok_scene &= np.all(np.isfinite(t.scene_goal), axis=1)
    row_ok = (t.scene >= 0) & ok_scene[np.maximum(t.scene, 0)] if len(ok_scene) else np.zeros(t.num_rows, bool)
    if f.scenario_tokens is not None:
        allowed = set(f.scenario_tokens)
        row_ok &= np.array([tok in allowed for tok in t.token])
    types = set(f.scenario_types) if f.scenario_types is not None else None
    best: dict[int, str] = {}
    for r, ty in zip(t.tag_row.tolist(), t.tag_type):
        if types is not None and ty not in types:
            continue
        if ty > best.get(r, ""):
            best[r] = ty
    if types is None:
        rows = np.flatnonzero(row_ok)
        return [Candidate(db_index, int(r), t.token[r], int(t.timestamp[r]), best.get(int(r), "unknown")) for r in rows]
    rows = sorted(r for r in best if row_ok[r])
    return [Candidate(db_index, r, t.token[r], int(t.timestamp[r]), best[r]) for r in rows]


def _equisample(lst: list, n: int) -> list:
    step = max(len(lst) // n, 1)
    return lst[::step][:n]


def _limit_total(by_type: dict, limit) -> dict:
    """The devkit's limit_total_scenarios with shuffle off: drop 'unknown' scenarios first (by
    equisampling), then equisample the token-sorted list of the rest."""
    total = sum(len(v) for v in by_type.values())
    if isinstance(limit, bool) or not isinstance(limit, (int, float)):
        raise ValueError(f"limit_total_scenarios must be an int or a float, got {limit!r}")
    if isinstance(limit, int):
        if limit <= 0:
            raise ValueError(f"limit_total_scenarios must be > 0, got {limit}")
        required = limit
        if required >= total:
            return by_type
    else:
        if not 0.0 < limit < 1.0:
            raise ValueError(f"limit_total_scenarios as a fraction must be in (0, 1), got {limit}")
        required = int(np.ceil(limit * total))
    if total == 0 or required == 0:
        return {}
    if "unknown" in by_type:
        n_unknown = len(by_type["unknown"])
        if total - required < n_unknown:
            out = dict(by_type)
            out["unknown"] = _equisample(by_type["unknown"], n_unknown - (total - required))
            return out
        by_type = {k: v for k, v in by_type.items() if k != "unknown"}
    lst = _equisample(sorted((c for v in by_type.values() for c in v), key=lambda c: c.token), required)
    out: dict = {}
    for c in lst:
        out.setdefault(c.scenario_type, []).append(c)
    return out


def apply_filters(cands: list[Candidate], f: ScenarioFilter) -> list[Candidate]:
    """The devkit's filters in its order: per-type equisampling cap, total limit, per-type timestamp
    threshold. The result is sorted by token, as the devkit's scenario list."""
    by_type: dict[str, list[Candidate]] = {}
    for c in cands:
        by_type.setdefault(c.scenario_type, []).append(c)
    if f.num_scenarios_per_type is not None:
        by_type = {ty: _equisample(lst, f.num_scenarios_per_type) for ty, lst in by_type.items()}
    if f.limit_total_scenarios is not None:
        by_type = _limit_total(by_type, f.limit_total_scenarios)
    out = []
    for ty, lst in by_type.items():
        if f.timestamp_threshold_s is not None and lst:
            lst = sorted(lst, key=lambda c: c.timestamp)
            kept, next_t = [], lst[0].timestamp * 1e-6
            for c in lst:
                if c.timestamp * 1e-6 >= next_t:
                    kept.append(c)
                    next_t = c.timestamp * 1e-6 + f.timestamp_threshold_s
            lst = kept
        out.extend(lst)
    return sorted(out, key=lambda c: (c.token, c.db_index))


def select_scenarios(tables: list[LogTables], f: ScenarioFilter) -> list[Candidate]:
    """Candidates of several logs with the filters applied over all of them (as the devkit)."""
    cands = [c for i, t in enumerate(tables) for c in candidates(t, f, i)]
    return apply_filters(cands, f)


def window_rows(t: LogTables, anchor_ts: int, sizes: datatypes.WorldSizes) -> tuple[np.ndarray, int]:
    """[T] lidar_pc row per World step (-1 = no data) and the number of window iterations."""
    start = anchor_ts + WINDOW_OFFSET_US
    end = start + WINDOW_DURATION_US
    r0 = int(np.searchsorted(t.timestamp, start, side="left"))
    r_end = int(np.searchsorted(t.timestamp, end, side="right")) - 1
    n_iter = max(0, (r_end - r0) // SUBSAMPLE + 1) if r_end >= r0 else 0
    H = sizes.now
    k = np.arange(sizes.num_steps) - H
    rows = r0 + SUBSAMPLE * k
    ok = (rows >= 0) & (rows < t.num_rows) & (k < n_iter)
    return np.where(ok, rows, -1), n_iter


# ----------------------------------------------------------------------------------------------
# World building
# ----------------------------------------------------------------------------------------------


def _scenario_type_code(name: str) -> int:
    return datatypes.SCENARIO_TYPES.index(name) if name in datatypes.SCENARIO_TYPES else datatypes.SCENARIO_UNKNOWN


def build_world(t: LogTables, cand: Candidate, sizes: datatypes.WorldSizes, nmap: city_map.NuPlanMap | None = None,
                map_radius: float = 100.0, route_correction: bool = True) -> ScenarioRecord:
    rows, n_iter = window_rows(t, cand.timestamp, sizes)
    T, H = sizes.num_steps, sizes.now
    valid = rows >= 0
    if not valid[H]:
        raise NuPlanError(f"{t.path}: scenario {cand.token}: the window start has no lidar_pc row")
    w = datatypes.empty_world(sizes)
    rr = np.where(valid, rows, 0)
    origin = np.round(t.ego_xy[rows[H]])
    e = w.ego
    e.xy[:] = np.where(valid[:, None], t.ego_xy[rr] - origin, 0.0)
    e.yaw[:] = np.where(valid, t.ego_yaw[rr], 0.0)
    e.vel[:] = np.where(valid[:, None], t.ego_vel[rr], 0.0)
    e.accel[:] = np.where(valid, t.ego_accel[rr], 0.0)
    e.valid[:] = valid

    # agents: boxes on the window's rows
    step_of_row = np.full(t.num_rows, -1, np.int64)
    step_of_row[rows[valid]] = np.flatnonzero(valid)
    sel = step_of_row[t.box_row] >= 0 if len(t.box_row) else np.zeros((0,), bool)
    b_step = step_of_row[t.box_row[sel]]
    b_track = t.box_track[sel]
    tracks = np.unique(b_track)
    A = sizes.max_agents
    chosen = np.zeros((0,), np.int64)
    if len(tracks):
        bxy = t.box_xy[sel]
        dist = np.linalg.norm(bxy - t.ego_xy[rows[b_step]], axis=1)
        at_now = np.zeros(len(tracks), bool)
        d_now = np.full(len(tracks), np.inf)
        d_min = np.full(len(tracks), np.inf)
        ti = np.searchsorted(tracks, b_track)
        np.minimum.at(d_min, ti, dist)
        now = b_step == H
        at_now[ti[now]] = True
        d_now[ti[now]] = dist[now]
        order = np.lexsort((tracks, d_min, d_now, ~at_now))
        chosen = tracks[order[:A]]
        slot = {int(tr): i for i, tr in enumerate(chosen)}
        a = w.agents
        for i, tr in enumerate(chosen):
            a.track_id[i] = tr
            a.type[i] = t.track_type[tr]
        keep = np.isin(b_track, chosen)
        s_idx = np.array([slot[int(x)] for x in b_track[keep]], np.int64)
        st = b_step[keep]
        src = np.flatnonzero(sel)[keep]
        a.xy[s_idx, st] = t.box_xy[src] - origin
        a.yaw[s_idx, st] = t.box_yaw[src]
        a.vel[s_idx, st] = t.box_vel[src]
        a.length[s_idx, st] = t.box_length[src]
        a.width[s_idx, st] = t.box_width[src]
        a.valid[s_idx, st] = True

    # goal (the token's scene)
    scene = int(t.scene[cand.row])
    goal = t.scene_goal[scene] if scene >= 0 else np.full(3, np.nan)
    has_goal = bool(np.all(np.isfinite(goal)))
    route_rb = t.scene_roadblocks[scene] if scene >= 0 else []
    w = w.replace(route=w.route.replace(
        goal=(np.array([goal[0] - origin[0], goal[1] - origin[1], goal[2]], np.float32) if has_goal
              else np.zeros(3, np.float32)),
        has_goal=np.bool_(has_goal)))

    lane_index = {}
    route_used = list(route_rb)
    if nmap is not None:
        if route_correction and route_rb:
            route_used = city_map.correct_route(nmap, route_rb, t.ego_xy[rows[H]], t.ego_yaw[rows[H]])
        w, obj_index = city_map.fill_map(w, nmap, t.ego_xy[rows[valid]], origin, route_used, sizes, radius=map_radius)
        lane_index = {(int(nmap.obj_type[k]), int(nmap.obj_id[k])): j for k, j in obj_index.items()}
        # traffic lights: status rows name lane connectors
        if len(t.tl_row):
            tl_sel = step_of_row[t.tl_row] >= 0
            for r, cid, status in zip(t.tl_row[tl_sel], t.tl_connector[tl_sel], t.tl_status[tl_sel]):
                j = lane_index.get((datatypes.LANE_CONNECTOR, int(cid)))
                if j is not None:
                    w.lanes.tl_state[j, step_of_row[r]] = status

    name = f"{t.log_name[-(datatypes.ID_BYTES - 17):]}/{cand.token}"  # the token always fits in ID_BYTES
    w = w.replace(
        scenario_id=datatypes.encode_id(name),
        scenario_type=np.int32(_scenario_type_code(cand.scenario_type)),
        source=np.int32(datatypes.SOURCES.index("nuplan")),
        num_valid_steps=np.int32(min(T, H + n_iter)),
    )
    try:
        datatypes.validate_world(w, sizes, name)  # shapes, dtypes, finiteness
    except datatypes.InvalidWorldError as e:  # e.g. an inf / overflowing REAL in ego_pose: name the database
        raise NuPlanError(f"{t.path}: {e}") from e
    info = {
        "log_name": t.log_name, "token": cand.token, "scenario_type": cand.scenario_type,
        "timestamp_us": cand.timestamp, "origin": origin.tolist(), "map_name": t.map_name,
        "num_iterations": n_iter, "row_timestamps_us": np.where(valid, t.timestamp[rr], -1),
        "track_tokens": [t.track_token[int(i)] for i in chosen], "route_roadblock_ids": list(route_rb),
        "route_used": route_used,
        "has_map": nmap is not None,
    }
    return ScenarioRecord(world=w, info=info)


# ----------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------


def _filter_of(filters: dict | ScenarioFilter | None) -> ScenarioFilter:
    if isinstance(filters, ScenarioFilter):
        return filters
    return ScenarioFilter(**(filters or {}))


def _open_map(t: LogTables, map_root) -> city_map.NuPlanMap | None:
    if map_root is None:
        return None
    nmap = city_map.load_map(city_map.find_map(map_root, t.map_name))
    city_map.check_log_crs(nmap, t.ego_xy, t.ego_epsg, t.path)
    return nmap


def iter_records(db_path, map_root=None, sizes: datatypes.WorldSizes | Any = None, map_radius: float = 100.0,
                 filter: ScenarioFilter | None = None, route_correction: bool = True,
                 **filters) -> Iterator[ScenarioRecord]:
    """ScenarioRecords (World + info) of one log; filters are ScenarioFilter fields.

    route_correction: repair the scene's roadblock list from the ego's start (PlanTF's
    route_roadblock_correction) before marking on-route lanes; needs a map.
    """
    sizes = datatypes.WorldSizes.from_config(sizes)
    f = filter if filter is not None else _filter_of(filters)
    t = read_tables(db_path)
    nmap = _open_map(t, map_root)
    for c in apply_filters(candidates(t, f), f):
        yield build_world(t, c, sizes, nmap, map_radius, route_correction)


def scenarios(db_path, map_root=None, sizes: datatypes.WorldSizes | Any = None, map_radius: float = 100.0,
              route_correction: bool = True, **filters) -> Iterator[datatypes.World]:
    """One World per scenario window of the log `db_path` (see the module docstring)."""
    for rec in iter_records(db_path, map_root, sizes, map_radius, route_correction=route_correction, **filters):
        yield rec.world


@dataclasses.dataclass
class NuPlanLog:
    """A whole log at `rate_hz` (ego dense, boxes as a sparse table)."""

    log_name: str
    map_name: str
    timestamp_us: np.ndarray  # [N] int64
    tokens: list  # [N]
    ego_xy: np.ndarray  # [N, 2] float64 map CRS (rear axle)
    ego_yaw: np.ndarray  # [N]
    ego_vel: np.ndarray  # [N, 2] world frame
    ego_accel: np.ndarray  # [N]
    box_step: np.ndarray  # [B] index into the N steps
    box_track: np.ndarray  # [B] track index
    box_xy: np.ndarray  # [B, 2]
    box_yaw: np.ndarray
    box_vel: np.ndarray  # [B, 2]
    box_length: np.ndarray
    box_width: np.ndarray
    track_tokens: list  # [M]
    track_type: np.ndarray  # [M] AGENT_TYPES
    tags: list  # (step, type) for tags on the kept rows
    scene_names: list

    def dense_agents(self):
        """(xy [M, N, 2], yaw [M, N], valid [M, N]) — memory M*N, for short logs."""
        M, N = len(self.track_tokens), len(self.timestamp_us)
        xy = np.zeros((M, N, 2)); yaw = np.zeros((M, N)); valid = np.zeros((M, N), bool)
        xy[self.box_track, self.box_step] = self.box_xy
        yaw[self.box_track, self.box_step] = self.box_yaw
        valid[self.box_track, self.box_step] = True
        return xy, yaw, valid


def read_log(db_path, rate_hz: int = 10) -> NuPlanLog:
    """The whole log: every 20/rate_hz-th lidar_pc row from the first (10 Hz: rows 0, 2, 4, ...)."""
    if rate_hz not in (20, 10, 5, 4, 2, 1):
        raise ValueError(f"rate_hz must divide 20 Hz, got {rate_hz}")
    t = read_tables(db_path)
    step = 20 // rate_hz
    rows = np.arange(0, t.num_rows, step)
    step_of_row = np.full(t.num_rows, -1, np.int64)
    step_of_row[rows] = np.arange(len(rows))
    keep = step_of_row[t.box_row] >= 0
    return NuPlanLog(
        log_name=t.log_name, map_name=t.map_name, timestamp_us=t.timestamp[rows], tokens=[t.token[r] for r in rows],
        ego_xy=t.ego_xy[rows], ego_yaw=t.ego_yaw[rows], ego_vel=t.ego_vel[rows], ego_accel=t.ego_accel[rows],
        box_step=step_of_row[t.box_row[keep]], box_track=t.box_track[keep], box_xy=t.box_xy[keep],
        box_yaw=t.box_yaw[keep], box_vel=t.box_vel[keep], box_length=t.box_length[keep],
        box_width=t.box_width[keep], track_tokens=list(t.track_token), track_type=t.track_type,
        tags=[(int(step_of_row[r]), ty) for r, ty in zip(t.tag_row.tolist(), t.tag_type) if step_of_row[r] >= 0],
        scene_names=list(t.scene_name),
    )


# ----------------------------------------------------------------------------------------------
# Splits
# ----------------------------------------------------------------------------------------------


def read_token_list(name: str) -> tuple[str, ...]:
    path = SPLIT_DIR / f"{name}.txt"
    toks = [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    return tuple(toks)


def _split_filter(name: str) -> tuple[ScenarioFilter, tuple[str, ...]]:
    """(filter, data sub-folders searched under nuplan-v1.1/splits) of a named split."""
    if name == "val14":
        return ScenarioFilter(scenario_types=CHALLENGE_TYPES, scenario_tokens=read_token_list("val14"),
                              num_scenarios_per_type=100, timestamp_threshold_s=15, remove_invalid_goals=True), \
            ("val", "trainval")
    if name == "test14-hard":
        return ScenarioFilter(scenario_types=CHALLENGE_TYPES, scenario_tokens=read_token_list("test14-hard"),
                              timestamp_threshold_s=15, remove_invalid_goals=True), ("test",)
    if name == "test14-random":
        return ScenarioFilter(scenario_types=CHALLENGE_TYPES, num_scenarios_per_type=20, timestamp_threshold_s=15,
                              remove_invalid_goals=True), ("test",)
    raise ValueError(f"unknown nuPlan split {name!r}; expected one of {sorted(SPLITS)}")


SPLITS = ("val14", "test14-hard", "test14-random")


def _split_dbs(nuplan_root: Path, folders) -> tuple[list[Path], Path]:
    """Log files of the split folders (devkit layout: <root>/nuplan-v1.1/splits/<folder>/*.db)."""
    bases = [nuplan_root / "nuplan-v1.1" / "splits", nuplan_root / "nuplan-v1.1", nuplan_root / "splits"]
    for base in bases:
        for folder in folders:
            d = base / folder
            dbs = sorted(d.glob("*.db"))
            if dbs:
                return dbs, d
    tried = [str(b / f) for b in bases for f in folders]
    raise NuPlanError(f"{nuplan_root}: no .db logs for this split; looked in {tried}")


def _maps_root(nuplan_root: Path) -> Path | None:
    env = os.environ.get("NUPLAN_MAPS_ROOT")
    for cand in ([Path(env)] if env else []) + [nuplan_root / "maps"]:
        if cand.is_dir():
            return cand
    return None


def split_scenarios(split_name: str, nuplan_root, cfg: Any = None) -> Iterator[datatypes.World]:
    """Worlds of a named split from a nuPlan installation laid out as the devkit documents.

    `nuplan_root` holds `nuplan-v1.1/splits/{trainval,val,test}/*.db` and `maps/` (or
    $NUPLAN_MAPS_ROOT). val14 and test14-hard use the shipped token lists (care_jax/data/splits/);
    test14-random is the PlanTF definition: the 14 types, 20 per type by equisampling over the test
    logs, 15 s timestamp threshold, invalid goals removed. `cfg` may give `world` (WorldSizes fields),
    `map_radius` and `maps_root`; a split needs maps.
    """
    cfg = dict(cfg.to_dict() if hasattr(cfg, "to_dict") else (cfg or {}))
    sizes = datatypes.WorldSizes.from_config(cfg.get("world"))
    f, folders = _split_filter(split_name)
    root = Path(nuplan_root)
    maps = cfg.get("maps_root") or _maps_root(root)
    if maps is None:
        raise NuPlanError(f"{root}: nuPlan maps not found (expected {root / 'maps'} or $NUPLAN_MAPS_ROOT)")
    dbs, _ = _split_dbs(root, folders)
    if f.scenario_tokens is not None:  # cheap pre-scan: only logs holding one of the tokens
        dbs = [p for p in dbs if _has_any_token(p, f.scenario_tokens)]
        if not dbs:
            raise NuPlanError(f"{root}: none of the {len(f.scenario_tokens)} {split_name} tokens found in the "
                              f"logs of {', '.join(folders)}")
    light = [read_tables(p, light=True) for p in dbs]  # selection needs no boxes
    chosen = select_scenarios(light, f)
    del light
    for i in sorted({c.db_index for c in chosen}):
        t = read_tables(dbs[i])
        nmap = _open_map(t, maps)
        for c in (c for c in chosen if c.db_index == i):
            yield build_world(t, c, sizes, nmap, cfg.get("map_radius", 100.0), cfg.get("route_correction", True)).world


def _has_any_token(path, tokens) -> bool:
    from care_jax.data.nuplan.db import _query, check_schema, connect

    con = connect(path)
    try:
        check_schema(con, path, {"lidar_pc": ("token",)})
        blobs = [bytes.fromhex(t) for t in tokens]
        for i in range(0, len(blobs), 900):
            chunk = blobs[i:i + 900]
            hit = _query(con, path, f"SELECT 1 FROM lidar_pc WHERE token IN ({','.join('?' * len(chunk))}) LIMIT 1", chunk)
            if hit:
                return True
        return False
    finally:
        con.close()


# ----------------------------------------------------------------------------------------------
# Dataset build task
# ----------------------------------------------------------------------------------------------


def load_worlds(path) -> tuple[datatypes.World, list[dict]]:
    """Read a convert_log output back: (stacked World [n, ...], per-scenario info dicts)."""
    import json

    with np.load(path, allow_pickle=False) as z:
        infos = json.loads(bytes(z["__info__"]).decode())
        ref = datatypes.empty_world(datatypes.WorldSizes(**infos["sizes"]))
        paths = jax.tree_util.tree_flatten_with_path(ref)
        leaves = [z[jax.tree_util.keystr(p)] for p, _ in paths[0]]
    return jax.tree_util.tree_unflatten(paths[1], leaves), infos["scenarios"]


def convert_log(db_path, map_root, out_dir, cfg: Any = None) -> dict:
    """Convert one log to `<out_dir>/<log_name>.npz` (stacked worlds + info), atomically.

    cfg (mapping / ConfigDict, all optional): `world` (WorldSizes fields), `filter` (ScenarioFilter
    fields, applied to this log alone; see plan_logs for filters over many logs), `map_radius`,
    `route_correction` (default True),
    `compress` (np.savez_compressed; default False). Nothing is written when the log has no
    scenario or when anything fails (the file appears complete or not at all). Returns a summary:
    log, path, num_scenarios, num_frames (valid World steps), seconds, has_map.
    """
    import json

    t0 = time.perf_counter()
    cfg = dict(cfg.to_dict() if hasattr(cfg, "to_dict") else (cfg or {}))
    sizes = datatypes.WorldSizes.from_config(cfg.get("world"))
    f = ScenarioFilter.from_config(cfg.get("filter"))
    t = read_tables(db_path)
    nmap = _open_map(t, map_root)
    chosen = apply_filters(candidates(t, f), f)
    ref_paths, treedef = jax.tree_util.tree_flatten_with_path(datatypes.empty_world(sizes))
    keys = [jax.tree_util.keystr(p) for p, _ in ref_paths]
    arrays = {k: np.zeros((len(chosen),) + np.shape(v), np.asarray(v).dtype) for k, (_, v) in zip(keys, ref_paths)}
    infos, frames = [], 0
    for i, c in enumerate(chosen):
        rec = build_world(t, c, sizes, nmap, cfg.get("map_radius", 100.0), cfg.get("route_correction", True))
        for k, leaf in zip(keys, jax.tree_util.tree_leaves(rec.world)):
            arrays[k][i] = leaf
        frames += int(np.sum(rec.world.ego.valid))
        infos.append({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in rec.info.items()})
    out_dir = Path(out_dir)
    log_name = Path(db_path).stem
    out = out_dir / f"{log_name}.npz"
    if chosen:
        out_dir.mkdir(parents=True, exist_ok=True)
        arrays["__info__"] = np.frombuffer(
            json.dumps({"sizes": dataclasses.asdict(sizes), "scenarios": infos}).encode(), np.uint8)
        fd, tmp = tempfile.mkstemp(prefix=f".{log_name}.", suffix=".npz.tmp", dir=out_dir)
        try:
            with os.fdopen(fd, "wb") as fh:
                (np.savez_compressed if cfg.get("compress") else np.savez)(fh, **arrays)
            os.replace(tmp, out)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
    return {
        "log": log_name, "path": str(out) if chosen else None, "num_scenarios": len(chosen), "num_frames": frames,
        "seconds": time.perf_counter() - t0, "has_map": nmap is not None,
    }


def plan_logs(db_paths, filter: ScenarioFilter | dict | None = None) -> list[tuple[str, dict]]:
    """Apply a filter over many logs at once (per-type caps, total limit and thresholds are global in
    the devkit) and return one (db_path, per-log filter dict) per log with scenarios; the per-log
    filter names the chosen tokens, so `convert_log(path, map_root, out, {"filter": f, ...})` on
    each (e.g. as parallel build tasks) converts exactly the globally selected scenarios."""
    f = _filter_of(filter)
    paths = [str(p) for p in db_paths]
    chosen = select_scenarios([read_tables(p, light=True) for p in paths], f)
    out = []
    for i, p in enumerate(paths):
        toks = sorted(c.token for c in chosen if c.db_index == i)
        if toks:
            per_log = dataclasses.replace(f, scenario_tokens=tuple(toks), num_scenarios_per_type=None,
                                          limit_total_scenarios=None, timestamp_threshold_s=None)
            out.append((p, {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(per_log).items()}))
    return out

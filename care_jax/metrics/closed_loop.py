"""nuPlan closed-loop score (NR-CLS / R-CLS) of one simulated scenario, in jnp.

    score = NAFC * DAC * DDC * MP * (5 EP + 5 TTC + 4 SLC + 2 C) / 16

`score_scenario(world, log)` is jit- and vmap-able (static shapes, masks); see docs/metrics.md for
each sub-metric, the nuPlan rule it follows and where it approximates the devkit (lane bookkeeping
is a per-step containment test with a sticky current lane instead of nuPlan's `get_route`, and the
progress baseline is the expert trajectory itself instead of nuPlan's roadblock chain).

Conventions: SimLog step k is world index cfg.now + k. Ego boxes and projections use the box
CENTRE (rear axle + rear_to_center along the heading); ahead/behind tests use the rear axle;
"speed" is the rear-axle speed magnitude, as in the devkit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from care_jax import geometry
from care_jax import datatypes
from care_jax.metrics import geom
from care_jax.metrics.savgol import savgol

# collision types (nuPlan CollisionType order); 0 = no collision
NO_COLLISION, STOPPED_EGO, STOPPED_TRACK, ACTIVE_REAR, ACTIVE_FRONT, ACTIVE_LATERAL = range(6)
COLLISION_TYPES = ("none", "stopped_ego", "stopped_track", "active_rear", "active_front", "active_lateral")
# collision groups
GROUP_VRU, GROUP_VEHICLE, GROUP_OBJECT = range(3)

MULTIPLIERS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance", "making_progress")
WEIGHTED = ("progress", "ttc_within_bound", "speed_limit_compliance", "comfortable")


@dataclasses.dataclass(frozen=True)
class CLSConfig:
    now: int = 20  # world index of SimLog step 0
    dt: float = 0.1
    # collisions
    stopped_speed: float = 0.05  # m/s, ego / track "stopped" in the collision typing
    ahead_deg: float = 30.0
    behind_deg: float = 150.0
    max_at_fault: tuple[int, int, int] = (0, 0, 1)  # VRU, vehicle, object thresholds
    drop_bicycles_when_reactive: bool = True  # nuPlan's R-CLS simulates no bicycles
    # drivable area
    dac_max_violation: float = 0.3  # m
    # driving direction
    ddc_compliance: float = 2.0  # m
    ddc_violation: float = 6.0  # m
    ddc_window_steps: int = 10  # n = int(1 s / dt): the sum runs over indices i-n ... i
    # progress
    progress_threshold: float = 2.0  # m
    min_progress_ratio: float = 0.2
    route_extension: float = 100.0  # m, the expert path is extended this far at both ends
    # TTC
    ttc_step: float = 0.1
    ttc_horizon: float = 3.0
    ttc_least: float = 0.95
    ttc_stopped_speed: float = 0.005
    # speed limit
    max_overspeed: float = 2.23  # m/s
    # comfort (strict bounds)
    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_jerk: float = 8.37
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_rate: float = 0.95
    max_abs_yaw_accel: float = 1.93
    physical_lateral_accel: bool = False  # False: nuPlan's simulated lateral accel (= 0); True: v * yaw rate
    # weights
    w_progress: float = 5.0
    w_ttc: float = 5.0
    w_speed: float = 4.0
    w_comfort: float = 2.0
    # memory: steps per chunk of the map containment / distance queries (lax.map batch_size)
    map_chunk: int = 16


def _prefix_len(valid):
    return jnp.sum(jnp.cumprod(valid.astype(jnp.int32)))


# ----------------------------------------------------------------------------------------------
# lane bookkeeping
# ----------------------------------------------------------------------------------------------


def _current_lane(center_in_lane, aligned, adj, lane_type, step_valid):
    """Sticky lane of the ego centre per step, among the lanes containing it, by priority:
    aligned with the ego heading (|lane direction - yaw| < 90 deg at the projection) first, then
    the previous step's lane, then its successors, then LANE over connector, then the lowest
    index; -1 when on no lane. Without the alignment term this is nuPlan's order (stay, outgoing
    edges, lane, connectors); alignment only breaks ties between overlapping lanes (maps whose
    lanes overlap in intersections), so a wrong-way ego alone in a lane is still in it.
    center_in_lane, aligned [S, L] -> [S] int32."""
    L = center_in_lane.shape[-1]
    ar = jnp.arange(L)

    def step(prev, xs):
        inside, al, ok = xs
        prev_c = jnp.clip(prev, 0, L - 1)
        is_prev = (ar == prev) & (prev >= 0)
        is_succ = adj[prev_c] & (prev >= 0)
        prio = 8.0 * al + 4.0 * is_prev + 2.0 * is_succ + 1.0 * (lane_type == datatypes.LANE)
        prio = jnp.where(inside, prio, -1.0)
        cur = jnp.where(jnp.any(inside) & ok, jnp.argmax(prio), -1).astype(jnp.int32)
        return cur, cur

    _, lanes = jax.lax.scan(step, jnp.int32(-1), (center_in_lane, aligned, step_valid))
    return lanes


def _common_or_connected(corner_in_lane, adj):
    """corner_in_lane [S, 4, L] (FL, RL, RR, FR) -> [S] bool: the 4 corners share a lane, or the
    rear corners are in the same / successive lanes and each front corner is in the diagonally
    opposite rear corner's lane or one of its successors. False if any corner is off-lane."""
    M = corner_in_lane
    adj_f = adj.astype(jnp.float32)

    def ext(x):  # lanes in x or their successors
        return x | ((x.astype(jnp.float32) @ adj_f) > 0)

    fl, rl, rr, fr = M[:, 0], M[:, 1], M[:, 2], M[:, 3]
    all_on = jnp.all(jnp.any(M, -1), -1)
    common = jnp.any(jnp.all(M, 1), -1)
    rear_ok = jnp.any(rl & ext(rr), -1) | jnp.any(rr & ext(rl), -1)
    front_ok = jnp.any(fl & ext(rr), -1) & jnp.any(fr & ext(rl), -1)
    return all_on & (common | (rear_ok & front_ok))


# ----------------------------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------------------------


def score_details(world: datatypes.World, log, reactive: bool = False, cfg: CLSConfig | None = None) -> dict[str, jax.Array]:
    """Every sub-metric of one scenario plus per-step series (keys ending in `_steps`, [S] or [A])."""
    cfg = cfg or CLSConfig()
    world = jax.tree_util.tree_map(jnp.asarray, world)
    log = jax.tree_util.tree_map(jnp.asarray, log)
    S = log.valid.shape[-1]
    T = world.ego.xy.shape[-2]
    A = world.agents.xy.shape[-3]
    Ln = world.lanes.centerline.shape[-3]
    t_idx = jnp.clip(cfg.now + jnp.arange(S), 0, T - 1)
    in_world = (cfg.now + jnp.arange(S)) < jnp.minimum(T, world.num_valid_steps)
    step_valid = log.valid & in_world
    n_steps = _prefix_len(step_valid)
    f32 = jnp.float32

    # ---- ego
    yaw = log.ego_yaw
    rear = log.ego_xy
    heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)
    center = rear + world.ego.rear_to_center * heading
    e_len, e_wid = world.ego.length, world.ego.width
    speed = jnp.linalg.norm(log.ego_vel, axis=-1)
    corners = geometry.box_corners(center, yaw, e_len, e_wid)  # [S, 4, 2] FL, RL, RR, FR

    # ---- agents (SimLog slots = world slots)
    a_xy, a_yaw = log.agent_xy, log.agent_yaw
    a_len = world.agents.length[:, t_idx]
    a_wid = world.agents.width[:, t_idx]
    a_type = world.agents.type
    a_speed = jnp.where(a_type[:, None] == datatypes.STATIC, 0.0, jnp.linalg.norm(log.agent_vel, axis=-1))
    # R-CLS: nuPlan simulates no bicycles (`reactive` may be a Python or a traced bool)
    drop_bikes = jnp.asarray(reactive, bool) & cfg.drop_bicycles_when_reactive
    keep_type = ~(drop_bikes & (a_type == datatypes.BICYCLE))
    a_valid = log.agent_valid & step_valid[None] & keep_type[:, None]

    # ---- map
    lanes = world.lanes
    lpoly, lpv = geom.lane_polygons(lanes)
    adj = geom.successor_matrix(lanes.successors, Ln) & lanes.valid[:, None] & lanes.valid[None, :]
    dpoly, dpv = world.drivable.polygon, world.drivable.point_valid & world.drivable.valid[:, None]

    def map_queries(xs):  # pts [6, 2] = 4 corners, centre, rear axle of one step; ego yaw []
        pts, psi = xs
        in_l = geom.in_polygons(pts, lpoly, lpv)  # [6, L]
        in_d = geom.in_polygons(pts[:4], dpoly, dpv)  # [4, D]
        d_l = jnp.min(geom.boundary_distance(pts[:4], lpoly, lpv), -1)
        d_d = jnp.min(geom.boundary_distance(pts[:4], dpoly, dpv), -1) if dpoly.shape[0] else jnp.full_like(d_l, jnp.inf)
        lane_dir = jax.vmap(lambda c, v: geometry.project_to_polyline(pts[4], c, v)[2])(lanes.centerline, lanes.point_valid)
        aligned = jnp.abs(geometry.wrap_angle(lane_dir - psi)) < 0.5 * jnp.pi  # [L]
        return in_l, in_d, jnp.minimum(d_l, d_d), aligned

    # chunked over steps to bound the memory of the [points, polygons, vertices] tests
    pts = jnp.concatenate([corners, center[:, None], rear[:, None]], 1)  # [S, 6, 2]
    in_l, corner_in_drv, d_area, center_aligned = jax.lax.map(map_queries, (pts, yaw), batch_size=cfg.map_chunk)
    corner_in_lane, center_in_lane, rear_in_lane = in_l[:, :4], in_l[:, 4], in_l[:, 5]  # [S,4,L], [S,L], [S,L]
    in_common = _common_or_connected(corner_in_lane, adj)
    in_intersection = jnp.any(rear_in_lane & (lanes.lane_type == datatypes.LANE_CONNECTOR), -1)  # connector ~ intersection
    cur_lane = _current_lane(center_in_lane, center_aligned, adj, lanes.lane_type, step_valid)

    # ---- collisions
    overlap = geometry.box_overlap(center[None], yaw[None], e_len, e_wid, a_xy, a_yaw, a_len, a_wid) & a_valid  # [A, S]
    hits_so_far = jnp.cumsum(overlap.astype(jnp.int32), -1)
    first_contact = overlap & (hits_so_far == 1)
    collided = hits_so_far >= 1  # this or an earlier step
    has_hit = jnp.any(overlap, -1)  # [A]
    k = jnp.argmax(overlap, -1)  # first-contact step
    ego_stopped = speed[k] <= cfg.stopped_speed
    track_stopped = (a_type == datatypes.STATIC) | (a_speed[jnp.arange(A), k] <= cfg.stopped_speed)
    a_ctr = a_xy[jnp.arange(A), k]
    behind_hit = geom.bearing(rear[k], yaw[k], a_ctr) > jnp.deg2rad(cfg.behind_deg)
    front_hit = geom.segment_intersects_box(
        corners[k, 0], corners[k, 3], a_ctr, a_yaw[jnp.arange(A), k], a_len[jnp.arange(A), k], a_wid[jnp.arange(A), k]
    )
    ctype = jnp.select(
        [~has_hit, ego_stopped, track_stopped, behind_hit, front_hit],
        [NO_COLLISION, STOPPED_EGO, STOPPED_TRACK, ACTIVE_REAR, ACTIVE_FRONT], ACTIVE_LATERAL,
    ).astype(jnp.int32)
    at_fault = (ctype == STOPPED_TRACK) | (ctype == ACTIVE_FRONT) | ((ctype == ACTIVE_LATERAL) & ~in_common[k])
    group = jnp.select([(a_type == datatypes.PEDESTRIAN) | (a_type == datatypes.BICYCLE), a_type == datatypes.VEHICLE], [GROUP_VRU, GROUP_VEHICLE], GROUP_OBJECT)
    n_group = jnp.stack([jnp.sum(at_fault & (group == g)) for g in range(3)]).astype(f32)
    thr = jnp.asarray(cfg.max_at_fault, f32)
    nafc = jnp.where(jnp.any(at_fault), jnp.prod(jnp.maximum(0.0, 1.0 - n_group / (thr + 1.0))), 1.0)
    at_fault_step = jnp.any(first_contact & at_fault[:, None], 0)  # [S]

    # ---- TTC
    ang = geom.bearing(rear[None], yaw[None], a_xy)  # [A, S]
    ahead = ang < jnp.deg2rad(cfg.ahead_deg)
    not_behind = ang <= jnp.deg2rad(cfg.behind_deg)
    widen = (~in_common | in_intersection)[None]
    tracks = a_valid & ~collided & (ahead | (widen & not_behind))
    n_t = int(round(cfg.ttc_horizon / cfg.ttc_step))
    times = (jnp.arange(1, n_t) * cfg.ttc_step).astype(f32)  # 0.1 ... 2.9
    e_c = center[:, None] + (speed[:, None, None] * times[None, :, None]) * heading[:, None]  # [S, K, 2]
    a_head = jnp.stack([jnp.cos(a_yaw), jnp.sin(a_yaw)], -1)
    a_c = a_xy[:, :, None] + (a_speed[..., None, None] * times[None, None, :, None]) * a_head[:, :, None]  # [A, S, K, 2]

    def hits_at(xs):  # one projection time: ego [S, 2], agents [A, S, 2] -> [S] any relevant hit
        ec, ac = xs
        return jnp.any(geometry.box_overlap(ec[None], yaw[None], e_len, e_wid, ac, a_yaw, a_len, a_wid) & tracks, 0)

    any_t = jax.lax.map(hits_at, (jnp.moveaxis(e_c, 1, 0), jnp.moveaxis(a_c, 2, 0))).T  # [S, K]
    ttc_proj = jnp.where(jnp.any(any_t, -1), times[jnp.argmax(any_t, -1)], jnp.inf)
    no_track = ~jnp.any(tracks, 0)
    ttc = jnp.where(at_fault_step, 0.0, jnp.where(no_track | (speed <= cfg.ttc_stopped_speed), jnp.inf, ttc_proj))
    ttc = jnp.where(step_valid, ttc, jnp.inf)
    ttc_ok = jnp.all(ttc > cfg.ttc_least).astype(f32)
    min_ttc = jnp.minimum(jnp.min(ttc), cfg.ttc_horizon)  # >= ttc_horizon: nothing within the horizon

    # ---- drivable area
    out_corner = ~jnp.any(corner_in_lane, -1) & ~jnp.any(corner_in_drv, -1) & step_valid[:, None]  # [S, 4]
    # d_area: distance from a corner to the drivable area (the union), meaningful for outside corners
    violation = jnp.where(out_corner, d_area, 0.0)
    violation = jnp.where(jnp.isfinite(violation), violation, 1e6)
    far = out_corner & (d_area >= cfg.dac_max_violation)
    dac = (~jnp.any(far)).astype(f32)

    # ---- driving direction
    lane_c = jnp.clip(cur_lane, 0, Ln - 1)
    s_on = jax.vmap(lambda p, l: geometry.project_to_polyline(p, lanes.centerline[l], lanes.point_valid[l])[1])(center, lane_c)
    same = (cur_lane >= 0) & (cur_lane == jnp.roll(cur_lane, 1)) & (jnp.arange(S) > 0) & step_valid
    delta = jnp.where(same, s_on - jnp.roll(s_on, 1), 0.0)
    c = jnp.cumsum(delta)
    n = cfg.ddc_window_steps
    c_shift = jnp.concatenate([jnp.zeros((n + 1,), f32), c[: S - n - 1]]) if S > n + 1 else jnp.zeros_like(c)
    wsum = jnp.where(step_valid, c - c_shift, 0.0)
    back = -jnp.minimum(jnp.min(wsum), 0.0)
    ddc = jnp.where(back < cfg.ddc_compliance, 1.0, jnp.where(back < cfg.ddc_violation, 0.5, 0.0)).astype(f32)

    # ---- progress along the expert route (logged ego centre from world index now)
    ex_ok = world.ego.valid[t_idx] & in_world
    n_ex = jnp.maximum(_prefix_len(ex_ok), 1)
    last_ex = jnp.clip(n_ex - 1, 0, S - 1)
    ex_rear = world.ego.xy[t_idx]
    ex_yaw = world.ego.yaw[t_idx]
    ex_c = ex_rear + world.ego.rear_to_center * jnp.stack([jnp.cos(ex_yaw), jnp.sin(ex_yaw)], -1)
    ex_c = jnp.where((jnp.arange(S) < n_ex)[:, None], ex_c, ex_c[last_ex])
    d0 = jnp.stack([jnp.cos(ex_yaw[0]), jnp.sin(ex_yaw[0])])
    d1 = jnp.stack([jnp.cos(ex_yaw[last_ex]), jnp.sin(ex_yaw[last_ex])])
    path = jnp.concatenate([(ex_c[0] - cfg.route_extension * d0)[None], ex_c, (ex_c[last_ex] + cfg.route_extension * d1)[None]])
    pv = jnp.ones((S + 2,), bool)
    s_of = jax.vmap(lambda p: geometry.project_to_polyline(p, path, pv)[1])
    s_ego = s_of(center)
    last_ego = jnp.clip(n_steps - 1, 0, S - 1)
    ego_progress = s_ego[last_ego] - s_ego[0]
    s_ex = s_of(ex_c[jnp.stack([0, last_ex])])
    expert_progress = s_ex[1] - s_ex[0]
    thr_p = cfg.progress_threshold
    ratio = jnp.where(
        ego_progress < -thr_p, 0.0,
        jnp.minimum(1.0, jnp.maximum(ego_progress, thr_p) / jnp.maximum(expert_progress, thr_p)),
    ).astype(f32)
    mp = (ratio >= cfg.min_progress_ratio).astype(f32)

    # ---- speed limit
    is_conn = lanes.lane_type[lane_c] == datatypes.LANE_CONNECTOR
    neigh = adj[lane_c] | adj[:, lane_c].T  # [S, L] outgoing + incoming lanes of the current lane
    lim_ok = lanes.has_speed_limit & (lanes.speed_limit > 0)
    conn_lim = jnp.max(jnp.where(neigh, lanes.speed_limit[None], -jnp.inf), -1)
    conn_ok = jnp.any(neigh, -1) & jnp.all(~neigh | lim_ok[None], -1)
    limit = jnp.where(is_conn, conn_lim, lanes.speed_limit[lane_c])
    limit_ok = jnp.where(is_conn, conn_ok, lim_ok[lane_c]) & (cur_lane >= 0) & step_valid
    over = jnp.where(limit_ok, jnp.maximum(0.0, speed - jnp.where(limit_ok, limit, 0.0)), 0.0)
    span = jnp.maximum((n_steps - 1).astype(f32) * cfg.dt, cfg.dt)
    slc = jnp.where(jnp.any(over > 0), jnp.maximum(0.0, 1.0 - jnp.sum(over) * cfg.dt / (cfg.max_overspeed * span)), 1.0)

    # ---- comfort
    d_rc = world.ego.rear_to_center
    w_rate = log.ego_yaw_rate
    w_acc = jnp.concatenate([jnp.zeros((1,), f32), jnp.diff(w_rate) / cfg.dt])
    lon = log.ego_accel + d_rc * (w_rate**2 + w_acc)
    lat = log.ego_speed * w_rate if cfg.physical_lateral_accel else jnp.zeros_like(lon)
    sg = lambda x, w, p, dv=0: savgol(jnp.where(step_valid, x, 0.0), n_steps, w, p, dv, cfg.dt)  # noqa: E731
    lon_s, lat_s = sg(lon, 8, 2), sg(lat, 8, 2)
    mag_s = sg(jnp.abs(log.ego_accel), 8, 2)
    jerk = sg(mag_s, 15, 2, 1)
    lon_jerk = sg(lon_s, 15, 2, 1)
    psi = jnp.unwrap(jnp.where(step_valid, yaw, yaw[last_ego]))
    yaw_rate = sg(psi, 5, 2, 1)
    yaw_acc = sg(psi, 5, 3, 2)
    mx = lambda x: jnp.max(jnp.where(step_valid, x, -jnp.inf))  # noqa: E731
    mn = lambda x: jnp.min(jnp.where(step_valid, x, jnp.inf))  # noqa: E731
    c_vals = dict(
        max_lon_accel=mx(lon_s), min_lon_accel=mn(lon_s), max_abs_lat_accel=mx(jnp.abs(lat_s)),
        max_abs_jerk=mx(jnp.abs(jerk)), max_abs_lon_jerk=mx(jnp.abs(lon_jerk)),
        max_abs_yaw_rate=mx(jnp.abs(yaw_rate)), max_abs_yaw_accel=mx(jnp.abs(yaw_acc)),
    )
    comfort_checks = jnp.stack([
        (c_vals["min_lon_accel"] > cfg.min_lon_accel) & (c_vals["max_lon_accel"] < cfg.max_lon_accel),
        c_vals["max_abs_lat_accel"] < cfg.max_abs_lat_accel,
        c_vals["max_abs_jerk"] < cfg.max_abs_jerk,
        c_vals["max_abs_lon_jerk"] < cfg.max_abs_lon_jerk,
        c_vals["max_abs_yaw_rate"] < cfg.max_abs_yaw_rate,
        c_vals["max_abs_yaw_accel"] < cfg.max_abs_yaw_accel,
    ])
    comfortable = jnp.all(comfort_checks).astype(f32)

    # ---- score
    wsum_w = cfg.w_progress + cfg.w_ttc + cfg.w_speed + cfg.w_comfort
    weighted = (cfg.w_progress * ratio + cfg.w_ttc * ttc_ok + cfg.w_speed * slc + cfg.w_comfort * comfortable) / wsum_w
    mult = nafc * dac * ddc * mp
    out = dict(
        score=(mult * weighted).astype(f32),
        no_at_fault_collisions=nafc.astype(f32), drivable_area_compliance=dac,
        driving_direction_compliance=ddc, making_progress=mp,
        progress=ratio, ttc_within_bound=ttc_ok, speed_limit_compliance=slc.astype(f32), comfortable=comfortable,
        multiplier=mult.astype(f32), weighted_average=weighted.astype(f32),
        # raw quantities
        num_collisions=jnp.sum(has_hit).astype(f32), num_at_fault=jnp.sum(at_fault).astype(f32),
        num_at_fault_vru=n_group[0], num_at_fault_vehicle=n_group[1], num_at_fault_object=n_group[2],
        min_ttc=min_ttc.astype(f32), ego_progress=ego_progress.astype(f32), expert_progress=expert_progress.astype(f32),
        max_drivable_violation=jnp.max(jnp.where(out_corner, violation, 0.0)).astype(f32),
        max_backward_progress=back.astype(f32), overspeed_integral=(jnp.sum(over) * cfg.dt).astype(f32),
        num_steps=n_steps.astype(f32),
        **{k: jnp.where(jnp.isfinite(v), v, 0.0).astype(f32) for k, v in c_vals.items()},
        # per-step / per-agent series
        ttc_steps=jnp.where(jnp.isfinite(ttc), ttc, cfg.ttc_horizon).astype(f32),
        at_fault_collision_steps=at_fault_step, in_common_lane_steps=in_common, current_lane_steps=cur_lane,
        drivable_far_steps=jnp.any(far, -1), speed_limit_steps=jnp.where(limit_ok, limit, 0.0).astype(f32),
        direction_window_steps=wsum.astype(f32),
        collision_type_agents=ctype, collision_step_agents=jnp.where(has_hit, k, -1).astype(jnp.int32),
        at_fault_agents=at_fault,
    )
    return out


def score_scenario(world: datatypes.World, log, reactive: bool = False, cfg: CLSConfig | None = None) -> dict[str, jax.Array]:
    """nuPlan CLS of one scenario: `score`, the multipliers, the weighted metrics and raw scalars
    (all 0-d float32). jit/vmap-able; `reactive` may be a Python bool or a traced bool."""
    d = score_details(world, log, reactive, cfg)
    return {k: v for k, v in d.items() if not (k.endswith("_steps") or k.endswith("_agents"))}

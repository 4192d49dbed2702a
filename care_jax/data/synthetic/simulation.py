"""Joint simulation of the expert ego, vehicles and pedestrians for the synthetic generator.

Every vehicle (index 0 is the ego) follows a fixed path (a lane sequence resampled every DS_PATH
metres) with an optional lateral offset d(t) used for lane changes and bay pull-outs. Its speed
comes from IDM with the constant-acceleration heuristic (the "ACC" model of Kesting et al.),
taking the minimum over every obstacle it must respect:

  * vehicles occupying a lane of its path (or of the neighbour lane it is changing into),
  * conflict zones with other vehicles' lane connectors (crossing / merging / diverging), resolved
    by "committed first, then right of way" with gap acceptance, so nobody deadlocks,
  * red and (stoppable) yellow lights at the connector stop line,
  * walking pedestrians whose crossing will overlap its path,
  * scripted stop events (a lead braking hard, a car stopping to pick someone up).

Pedestrians walk straight lines; they start when a trigger allows it (polite: nobody has to brake
hard; step-out: timed so the ego must brake firmly but can stop) and pause at a lane edge while a
vehicle that cannot stop is in the way. Everything is vectorised over agents with NumPy; only the
time loop is Python.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from care_jax.data.synthetic.road_map import RoadMap

DT = 0.1
DS_PATH = 0.5
CONFLICT_DIST = 2.9  # centreline distance below which two connectors form a conflict zone


@dataclasses.dataclass
class VehicleSpec:
    lanes: list  # path lane ids in driving order
    s: float  # initial path coordinate of the reference point (ego: rear axle; agents: centre)
    v: float
    length: float = 4.7
    width: float = 1.9
    v_des: float = 12.0  # desired speed (capped by lane limits and curvature)
    headway: float = 1.5
    gap0: float = 2.5  # standstill gap
    a_max: float = 1.5
    b_comf: float = 2.0
    alat: float = 2.2  # lateral acceleration used for curve speeds
    b_max: float = 6.0  # hardest braking allowed
    moving: bool = True
    agent_type: int = 0
    lat0: float = 0.0  # initial lateral offset (left positive)
    lc_to: float | None = None  # target lateral offset of a lane change / pull-out
    lc_slot: int = 0  # lane slot (relative to the base lane) being entered
    lc_tmin: float = 0.0
    lc_dur: float = 5.0
    lc_rear_gap: float = 8.0  # min gap to the vehicle behind in the target slot
    lc_rear_time: float = 1.0  # + this many seconds of the rear vehicle's speed
    lc_front_gap: float = 8.0
    lc_need_ego_behind: bool = False  # cut-in: only when the ego is right behind in the target lane
    stop_t: float | None = None  # scripted stop event start time, s
    stop_b: float = 3.0  # its deceleration
    stop_hold: float = 3.0  # standing time before driving on
    c_off: float = 0.0  # centre minus reference point along the path (ego: rear_to_center)


@dataclasses.dataclass
class PedSpec:
    a: tuple  # line start (x, y)
    b: tuple  # line end
    q: float = 0.0  # initial position along the line, m
    speed: float = 1.3
    mode: str = "walk"  # walk (always), polite, stepout (times itself against the ego), stand
    tmin: float = 0.0
    length: float = 0.6
    width: float = 0.6


@dataclasses.dataclass
class SimResult:
    xy: np.ndarray  # [N, T, 2] reference point (ego rear axle, agents centre)
    yaw: np.ndarray  # [N, T]
    speed: np.ndarray  # [N, T] path speed
    accel: np.ndarray  # [N, T]
    valid: np.ndarray  # [N, T]
    slot: np.ndarray  # [N, T] lane slot of the centre relative to the base lane
    base_lane: np.ndarray  # [N, T] base lane id at the centre
    ref_lane: np.ndarray  # [N, T] base lane id at the reference point (ego: rear axle)
    ped_xy: np.ndarray  # [P, T, 2]
    ped_yaw: np.ndarray  # [P, T]
    ped_valid: np.ndarray  # [P, T]
    lc_started: np.ndarray | None = None  # [N] bool: the planned lane change / pull-out happened
    ped_started: np.ndarray | None = None  # [P] bool: the pedestrian walked at some point
    event_started: np.ndarray | None = None  # [N] bool: the scripted stop event began


# ---------------------------------------------------------------------------------------------
# Paths
# ---------------------------------------------------------------------------------------------


def build_paths(m: RoadMap, specs: list, extra: float = 80.0):
    """Resample each vehicle's lane sequence every DS_PATH metres (extended straight by `extra`)."""
    n = len(specs)
    raw = []
    for sp in specs:
        pts, lane_of, u_of, starts = [], [], [], []
        acc = 0.0
        for k, lid in enumerate(sp.lanes):
            ln = m.lanes[lid]
            p = ln.pts if k == 0 else ln.pts[1:]
            c = ln.cum if k == 0 else ln.cum[1:]
            starts.append(acc)
            pts.append(p)
            lane_of.append(np.full(len(p), lid))
            u_of.append(c)
            acc += ln.length
        pts = np.concatenate(pts)
        raw.append((pts, np.concatenate(lane_of), np.concatenate(u_of), np.array(starts), acc))
    m_max = max(int(math.ceil((r[4] + extra) / DS_PATH)) + 2 for r in raw)
    xy = np.zeros((n, m_max, 2))
    lane = np.full((n, m_max), -1, np.int64)
    uu = np.zeros((n, m_max))
    length = np.zeros(n)
    starts = []
    for i, (pts, lane_of, u_of, st, total) in enumerate(raw):
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        s = np.arange(m_max) * DS_PATH
        inside = s <= cum[-1]
        xy[i, :, 0] = np.interp(s, cum, pts[:, 0])
        xy[i, :, 1] = np.interp(s, cum, pts[:, 1])
        d = pts[-1] - pts[-2]
        d = d / max(np.linalg.norm(d), 1e-9)
        xy[i, ~inside] = pts[-1] + (s[~inside] - cum[-1])[:, None] * d
        k = np.clip(np.searchsorted(st, s, side="right") - 1, 0, len(st) - 1)
        lane[i] = np.where(inside, np.asarray(specs[i].lanes)[k], -1)
        uu[i] = s - st[k]
        length[i] = cum[-1]
        starts.append(st)
    dxy = np.gradient(xy, axis=1)
    hd = np.unwrap(np.arctan2(dxy[..., 1], dxy[..., 0]), axis=1)
    kappa = np.gradient(hd, axis=1) / DS_PATH
    # light smoothing of the curvature (path samples come from 1 m polylines)
    ker = np.ones(5) / 5
    kappa = np.stack([np.convolve(np.pad(k_, 2, mode="edge"), ker, "valid") for k_ in kappa])
    return dict(xy=xy, hd=hd, kappa=kappa, lane=lane, u=uu, length=length, starts=starts)


def speed_profile(paths, specs, m: RoadMap, b_plan: float = 1.0) -> np.ndarray:
    """Max speed [N, M] from lane limits, desired speed, curvature (lateral accel and yaw rate
    limits) with a braking look-ahead of b_plan m/s^2."""
    lane = paths["lane"]
    lim = np.array([ln.speed_limit for ln in m.lanes] + [1e3])
    vlim = lim[lane]  # lane -1 (past the end) -> last entry
    v_des = np.array([sp.v_des for sp in specs])[:, None]
    alat = np.array([sp.alat for sp in specs])[:, None]
    k = np.abs(paths["kappa"]) + 1e-6
    vc = np.minimum.reduce([vlim, np.broadcast_to(v_des, vlim.shape), np.sqrt(alat / k), 0.75 / k])
    s = np.arange(vc.shape[1]) * DS_PATH
    # v(s)^2 <= min_{s' >= s} vc(s')^2 + 2 b (s' - s)
    q = vc ** 2 + 2 * b_plan * s
    qmin = np.minimum.accumulate(q[:, ::-1], axis=1)[:, ::-1]
    return np.sqrt(np.maximum(qmin - 2 * b_plan * s, 0.0))


def path_lookup(paths, s: np.ndarray, key: str):
    """Linear interpolation of a per-sample path quantity at coordinates s [N] or [N, T]."""
    arr = paths[key]
    mm = arr.shape[1]
    x = np.minimum(np.maximum(s / DS_PATH, 0.0), mm - 1.001)
    i0 = np.floor(x).astype(np.int64)
    f = x - i0
    rows = np.arange(arr.shape[0]).reshape((-1,) + (1,) * (s.ndim - 1))
    a0, a1 = arr[rows, i0], arr[rows, i0 + 1]
    if arr.ndim == 3:
        f = f[..., None]
    return a0 * (1 - f) + a1 * f


# ---------------------------------------------------------------------------------------------
# Interaction tables
# ---------------------------------------------------------------------------------------------


def lane_frames(m: RoadMap, paths, specs):
    """posA/scaleA/sideA [N, L]: where lane l sits in vehicle i's path coordinates, for the
    path's own lanes (side 0) and their left (+1) / right (-1) neighbours."""
    n, nl = len(specs), len(m.lanes)
    pos = np.full((n, nl + 1), np.nan)  # last column: "no lane" (-1)
    scale = np.ones((n, nl + 1))
    side = np.full((n, nl + 1), 9, np.int64)
    for i, sp in enumerate(specs):
        for lid, st in zip(sp.lanes, paths["starts"][i]):
            pos[i, lid], side[i, lid] = st, 0
        for lid, st in zip(sp.lanes, paths["starts"][i]):
            ln = m.lanes[lid]
            for nb, sd in ((ln.left, 1), (ln.right, -1)):
                if nb >= 0 and side[i, nb] == 9:
                    pos[i, nb], side[i, nb] = st, sd
                    scale[i, nb] = ln.length / max(m.lanes[nb].length, 1e-6)
    return pos, scale, side


def connector_conflicts(m: RoadMap):
    """Conflict zones between lane connectors: dict (a, b) -> (sa_in, sa_out, sb_in, sb_out,
    aligned, diverge)."""
    conns = [i for i, ln in enumerate(m.lanes) if ln.connector]
    out = {}
    rank = {"S": 0, "R": 1, "L": 2}
    for x, a in enumerate(conns):
        la = m.lanes[a]
        for b in conns[x + 1:]:
            lb = m.lanes[b]
            lo = np.maximum(la.pts.min(0), lb.pts.min(0)) - CONFLICT_DIST
            hi = np.minimum(la.pts.max(0), lb.pts.max(0)) + CONFLICT_DIST
            if np.any(lo > hi):
                continue
            d = np.linalg.norm(la.pts[:, None] - lb.pts[None], axis=-1)
            close = d < CONFLICT_DIST
            if not close.any():
                continue
            ia = np.nonzero(close.any(1))[0]
            ib = np.nonzero(close.any(0))[0]
            p, q = np.unravel_index(np.argmin(d), d.shape)
            ha = np.arctan2(*np.diff(la.pts[max(p - 1, 0):p + 2], axis=0).mean(0)[::-1])
            hb = np.arctan2(*np.diff(lb.pts[max(q - 1, 0):q + 2], axis=0).mean(0)[::-1])
            aligned = abs((ha - hb + np.pi) % (2 * np.pi) - np.pi) < math.radians(35)
            diverge = np.linalg.norm(la.pts[0] - lb.pts[0]) < 0.5
            a_first = (rank[la.turn], a) < (rank[lb.turn], b)  # right of way: S > R > L, then index
            out[(a, b)] = (la.cum[ia[0]], la.cum[ia[-1]], lb.cum[ib[0]], lb.cum[ib[-1]], aligned, diverge, a_first)
    return out


def zone_entries(m: RoadMap, specs, pos, conflicts):
    """Per ordered vehicle pair (i, j) whose paths cross a conflict zone: arrays of zone limits in
    each one's path coordinates, whether j has right of way, aligned and diverge flags."""
    rows = []
    conn_of = [[l for l in sp.lanes if m.lanes[l].connector] for sp in specs]
    for i in range(len(specs)):
        for j in range(len(specs)):
            if i == j:
                continue
            for a in conn_of[i]:
                for b in conn_of[j]:
                    if a == b:
                        continue
                    key, flip = ((a, b), False) if (a, b) in conflicts else ((b, a), True)
                    if key not in conflicts:
                        continue
                    c = conflicts[key]
                    sa = (c[2], c[3]) if flip else (c[0], c[1])
                    sb = (c[0], c[1]) if flip else (c[2], c[3])
                    i_first = c[6] != flip
                    rows.append((i, j, pos[i, a] + sa[0], pos[i, a] + sa[1], pos[j, b] + sb[0], pos[j, b] + sb[1],
                                 not i_first, c[4], c[5]))
    if not rows:
        return None
    r = list(zip(*rows))
    return dict(i=np.array(r[0]), j=np.array(r[1]), si0=np.array(r[2]), si1=np.array(r[3]), sj0=np.array(r[4]),
                sj1=np.array(r[5]), prio=np.array(r[6], bool), aligned=np.array(r[7], bool), diverge=np.array(r[8], bool))


def ped_entries(m: RoadMap, specs, pos, peds):
    """Per (vehicle, pedestrian) crossing: the vehicle-path range [s0, s1] where the walking line
    is within reach and the pedestrian range [q0, q1] that lies inside the lane corridor."""
    rows = []
    for p, pd in enumerate(peds):
        if pd.mode == "stand":
            continue
        a, b = np.asarray(pd.a, float), np.asarray(pd.b, float)
        ln_len = np.linalg.norm(b - a)
        qs = np.linspace(0, ln_len, max(2, int(ln_len / 0.25)))
        line = a + qs[:, None] * (b - a) / max(ln_len, 1e-9)
        lo, hi = np.minimum(a, b) - 4, np.maximum(a, b) + 4
        lane_hits = {}
        for lid, lane in enumerate(m.lanes):
            if np.any(lane.pts.max(0) < lo) or np.any(lane.pts.min(0) > hi):
                continue
            d = np.linalg.norm(lane.pts[:, None] - line[None], axis=-1)  # [n_lane, n_line]
            near_lane = d.min(1) < 2.0  # vehicle centre positions where a ped on the line is close
            in_corr = d.min(0) < lane.width / 2 + 0.7  # ped positions inside the lane corridor
            if near_lane.any() and in_corr.any():
                il, iq = np.nonzero(near_lane)[0], np.nonzero(in_corr)[0]
                lane_hits[lid] = (lane.cum[il[0]], lane.cum[il[-1]], qs[iq[0]], qs[iq[-1]])
        for i, sp in enumerate(specs):
            for lid in sp.lanes:
                if lid in lane_hits:
                    h = lane_hits[lid]
                    rows.append((i, p, pos[i, lid] + h[0], pos[i, lid] + h[1], h[2], h[3]))
    if not rows:
        return None
    r = list(zip(*rows))
    return dict(i=np.array(r[0]), p=np.array(r[1]), s0=np.array(r[2]), s1=np.array(r[3]),
                q0=np.array(r[4]), q1=np.array(r[5]))


# ---------------------------------------------------------------------------------------------
# Longitudinal law
# ---------------------------------------------------------------------------------------------


def acc_accel(v, v0, gap, vl, al, a, b, s0, hw):
    """IDM + constant-acceleration heuristic (Treiber & Kesting's ACC model), c = 0.99."""
    v0 = np.maximum(v0, 0.3)
    gap = np.maximum(gap, 0.05)
    s_star = s0 + np.maximum(0.0, v * hw + v * (v - vl) / (2 * np.sqrt(a * b)))
    a_idm = a * (1 - (v / v0) ** 4 - (s_star / gap) ** 2)
    ale = np.minimum(al, a)
    denom = vl * vl - 2 * gap * ale
    ok = (vl * (v - vl) <= -2 * gap * ale) & (denom > 1e-6)
    a_cah = np.where(ok, v * v * ale / np.where(ok, denom, 1.0), ale - np.maximum(v - vl, 0.0) ** 2 / (2 * gap))
    blend = 0.01 * a_idm + 0.99 * (a_cah + b * np.tanh((a_idm - a_cah) / b))
    return np.where(a_idm >= a_cah, a_idm, blend)


def smooth5(x):
    """Quintic smoothstep on [0, 1] and its derivative."""
    x = np.clip(x, 0, 1)
    return x ** 3 * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2


def clear_time(dist, v, a=1.2):
    dist = np.maximum(dist, 0.0)
    return (-v + np.sqrt(v * v + 2 * a * dist)) / a


# ---------------------------------------------------------------------------------------------
# The simulation
# ---------------------------------------------------------------------------------------------


def simulate(m: RoadMap, specs: list, peds: list, tl: np.ndarray | None, num_steps: int, ego_params: dict,
             debug: list | None = None) -> SimResult:
    n, T = len(specs), num_steps
    paths = build_paths(m, specs)
    vprof = speed_profile(paths, specs, m)
    paths["vprof"] = vprof
    pos, scale, side = lane_frames(m, paths, specs)
    conflicts = connector_conflicts(m) if any(ln.connector for ln in m.lanes) else {}
    zones = zone_entries(m, specs, pos, conflicts)
    pedz = ped_entries(m, specs, pos, peds) if peds else None

    f = lambda name: np.array([getattr(sp, name) for sp in specs], float)  # noqa: E731
    L, W, c_off = f("length"), f("width"), f("c_off")
    a_max, b_comf, s0g, hw, b_max = f("a_max"), f("b_comf"), f("gap0"), f("headway"), f("b_max")
    moving = np.array([sp.moving for sp in specs])
    lane_w = np.array([ln.width for ln in m.lanes] + [3.5])
    lane_left = np.array([ln.left for ln in m.lanes] + [-1])
    lane_right = np.array([ln.right for ln in m.lanes] + [-1])
    lane_len = np.array([ln.length for ln in m.lanes] + [1.0])
    nl = len(m.lanes)
    # stop lines: first signalised connector of each path
    line_s = np.full(n, np.inf)
    line_g = np.zeros(n, np.int64)
    if tl is not None:
        for i, sp in enumerate(specs):
            for lid in sp.lanes:
                if m.lanes[lid].tl_group >= 0:
                    line_s[i], line_g[i] = pos[i, lid], m.lanes[lid].tl_group
                    break
    has_line = np.isfinite(line_s)
    # lane changes
    has_lc = np.array([sp.lc_to is not None for sp in specs])
    lc_to = np.array([sp.lc_to if sp.lc_to is not None else sp.lat0 for sp in specs], float)
    lat0 = f("lat0")
    lc_slot = np.array([sp.lc_slot for sp in specs])
    lc_tmin, lc_dur = f("lc_tmin"), f("lc_dur")
    lc_rear, lc_rear_t, lc_front = f("lc_rear_gap"), f("lc_rear_time"), f("lc_front_gap")
    lc_ego = np.array([sp.lc_need_ego_behind for sp in specs])
    lc_state = np.zeros(n, np.int64)  # 0 pending, 1 active, 2 done
    lc_t0 = np.zeros(n)
    # stop events
    stop_t = np.array([sp.stop_t if sp.stop_t is not None else np.inf for sp in specs])
    stop_b, stop_hold = f("stop_b"), f("stop_hold")
    ev_point = np.full(n, np.inf)
    ev_still = np.zeros(n)
    ev_done = np.zeros(n, bool)
    # pedestrians
    P = len(peds)
    pa = np.array([pd.a for pd in peds], float).reshape(P, 2)
    pb = np.array([pd.b for pd in peds], float).reshape(P, 2)
    plen = np.linalg.norm(pb - pa, axis=1) if P else np.zeros(0)
    pq = np.array([pd.q for pd in peds], float)
    pv = np.array([pd.speed for pd in peds], float)
    pmode = np.array([pd.mode for pd in peds])
    ptmin = np.array([pd.tmin for pd in peds], float)
    pstate = (pmode == "walk").astype(np.int64)  # 0 waiting, 1 walking

    s = f("s").copy()
    v = f("v").copy()
    a_prev = np.zeros(n)
    d = lat0.copy()
    dd = np.zeros(n)
    S_h, V_h, A_h, D_h, DD_h = (np.zeros((n, T)) for _ in range(5))
    PQ_h = np.zeros((P, T))
    rows = np.arange(n)
    eye = np.eye(n, dtype=bool)
    m_last = paths["lane"].shape[1] - 1
    # pairs (i, j) where a lane j can occupy (its path lanes and their neighbours) is in i's frame
    occ_mask = np.zeros((n, nl), bool)
    for j, sp in enumerate(specs):
        for lid in sp.lanes:
            occ_mask[j, lid] = True
            if has_lc[j] or lat0[j] != 0:
                for nb in (m.lanes[lid].left, m.lanes[lid].right):
                    if nb >= 0:
                        occ_mask[j, nb] = True
    frame_mask = np.isfinite(pos[:, :nl])
    possible = (frame_mask.astype(np.float32) @ occ_mask.T.astype(np.float32)) > 0
    np.fill_diagonal(possible, False)
    pi, pj = np.nonzero(possible)
    c_vprof = np.where(np.arange(n) == 0, 0.0, c_off)  # ego: profile at the rear axle
    lc_any = bool(has_lc.any() or np.any(lat0 != 0))
    zeros_i = np.zeros(n, np.int64)
    minus_ones = np.full(n, -1, np.int64)
    row_base = np.arange(n) * paths["lane"].shape[1]  # flat indexing is cheaper than [rows, idx]
    vprof_flat, lane_flat, u_flat = vprof.ravel(), paths["lane"].ravel(), paths["u"].ravel()
    has_events = bool(np.isfinite(stop_t).any())
    first_event = float(stop_t.min()) if has_events else np.inf
    no_events = np.zeros(n, bool)
    ego_jerk_up, ego_jerk_dn = ego_params.get("jerk_up", 2.0), ego_params.get("jerk_dn", 4.0)

    for t in range(T):
        time = t * DT
        S_h[:, t], V_h[:, t], A_h[:, t], D_h[:, t], DD_h[:, t] = s, v, a_prev, d, dd
        if P:
            PQ_h[:, t] = pq
        sc = s + c_off
        front, rear = sc + L / 2, sc - L / 2
        alive = sc < paths["length"] + 5.0
        # --- occupancy: up to two lane slots per vehicle
        idx = np.minimum(np.maximum((sc * (1.0 / DS_PATH) + 0.5).astype(np.int64), 0), m_last)
        base = lane_flat.take(idx + row_base)
        ub = u_flat.take(idx + row_base)
        wb = lane_w[base]
        if lc_any:
            k_lo = np.minimum(np.maximum(np.rint((d - W / 2 - 0.3) / wb), -1), 1).astype(np.int64)
            k_hi = np.minimum(np.maximum(np.rint((d + W / 2 + 0.3) / wb), -1), 1).astype(np.int64)
        else:
            k_lo = k_hi = zeros_i

        def slot_lane(k):
            ln = np.where(k == 0, base, np.where(k > 0, lane_left[base], lane_right[base]))
            ln = np.where(alive & (base >= 0), ln, -1)
            return ln, ub * lane_len[ln] / lane_len[base]

        if lc_any:
            l1, u1 = slot_lane(k_lo)
            l2, u2 = slot_lane(k_hi)
            l2 = np.where(k_hi == k_lo, -1, l2)
        else:  # nobody leaves its lane: one slot each
            l1, u1 = np.where(alive, base, -1), ub
            l2, u2 = minus_ones, ub
        occ_l = np.stack([l1, l2], 1)  # [N, 2]
        occ_u = np.stack([u1, u2], 1)
        # --- positions of the occupied lanes of j in the path frame of i, for the pairs that can
        # ever share a lane (precomputed): [Np, 2]
        cols = np.where(occ_l >= 0, occ_l, nl)
        cp = cols[pj]
        sj = pos[pi[:, None], cp] + occ_u[pj] * scale[pi[:, None], cp]
        sd = side[pi[:, None], cp]
        rel = sj - sc[pi][:, None]
        vis = ((sd == k_lo[pi][:, None]) | (sd == k_hi[pi][:, None])) & (rel > 0)
        xq = np.minimum(np.maximum(s * (1.0 / DS_PATH), 0.0), m_last - 0.001)
        iq = xq.astype(np.int64)
        fq = xq - iq
        iq += row_base
        v0 = vprof_flat.take(iq) * (1 - fq) + vprof_flat.take(iq + 1) * fq
        # candidate obstacles (vehicle index, bumper gap, lead speed, lead accel); the free road
        # is a lead at 10 km; one ACC evaluation over all of them at the end of the step
        c_i, c_g, c_v, c_a = [rows], [np.full(n, 1e4)], [v], [np.zeros(n)]
        if vis.any():
            pk, _ = np.nonzero(vis)
            ii, jj = pi[pk], pj[pk]
            c_i.append(ii), c_g.append(rel[vis] - (L[ii] + L[jj]) / 2), c_v.append(v[jj]), c_a.append(a_prev[jj])
        stop_gap = np.full(n, np.inf)
        held = np.zeros(n, bool)  # waiting at a red light: not about to enter any zone
        # --- traffic lights
        if tl is not None and has_line.any():
            state = tl[line_g, min(t, tl.shape[1] - 1)]
            dist = line_s - 0.3 - front
            b_y = np.where(rows == 0, 2.5, 3.0)
            stop_l = has_line & (state != 0) & (dist > -0.2) & (
                (dist >= v ** 2 / (2 * b_y)) | ((state == 2) & (dist >= v ** 2 / (2 * b_max))))
            held = stop_l  # will stop at its line: not about to enter a zone
            stop_gap = np.where(stop_l, np.minimum(stop_gap, np.maximum(dist, 0.0)), stop_gap)
        # --- conflict zones
        if zones is not None:
            zi, zj = zones["i"], zones["j"]
            b_claim = np.where(zones["prio"], 3.5, 2.0)  # the yielding side claims later
            dist_i = zones["si0"] - 0.5 - front[zi]
            dist_j = zones["sj0"] - 0.5 - front[zj]
            com_i = (dist_i < 0) | (dist_i < v[zi] ** 2 / (2 * b_claim))
            com_j = (dist_j < 0) | (dist_j < v[zj] ** 2 / (2 * np.where(zones["prio"], 2.0, 3.5)))
            j_out = rear[zj] > zones["sj1"] + 0.5
            i_out = rear[zi] > zones["si1"] + 0.5
            j_right = (com_j & ~com_i) | (~com_i & ~com_j & zones["prio"])
            # j is not arriving if it waits at a red light or is braking to a stop before the zone
            aj = a_prev[zj]
            j_stops = (aj < -0.5) & (v[zj] ** 2 / (2 * np.maximum(-aj, 0.5)) < dist_j - 1.0)
            t_arr = np.where(held[zj] | j_stops, np.inf, np.maximum(zones["sj0"] - front[zj], 0.0) / np.maximum(v[zj], 0.3))
            near = dist_i < v[zi] ** 2 / (2 * 1.5) + 15.0  # decide only when within reach
            t_clr = clear_time(zones["si1"] + L[zi] / 2 - sc[zi], v[zi]) + np.where(zi == 0, 2.0, 1.2)
            blocked = near & j_right & ~j_out & ~i_out & (t_arr < t_clr) & ~zones["diverge"] & alive[zj] & alive[zi]
            if blocked.any():
                np.minimum.at(stop_gap, zi[blocked], np.maximum(dist_i[blocked], 0.0))
            # inside an aligned (merge / diverge) zone the vehicle ahead is a lead
            j_in = (front[zj] > zones["sj0"]) & ~j_out
            rel_z = zones["si0"] + (sc[zj] - zones["sj0"]) - sc[zi]
            lead_z = zones["aligned"] & j_in & (rel_z > 0) & ~i_out & alive[zj]
            if lead_z.any():
                ii, jj = zi[lead_z], zj[lead_z]
                c_i.append(ii), c_g.append(rel_z[lead_z] - (L[ii] + L[jj]) / 2), c_v.append(v[jj]), c_a.append(a_prev[jj])
        # --- pedestrians
        ped_pause = np.zeros(P, bool)
        if pedz is not None:
            ei, ep = pedz["i"], pedz["p"]
            dist_e = pedz["s0"] - 1.0 - front[ei]
            v_e = v[ei]
            walking = pstate[ep] == 1
            p_out = pq[ep] > pedz["q1"] + 0.3
            veh_out = rear[ei] > pedz["s1"] + 0.3
            t_ped = np.maximum(pedz["q0"] - pq[ep], 0.0) / np.maximum(pv[ep], 0.1)
            t_clr = clear_time(pedz["s1"] + L[ei] / 2 - sc[ei], v_e) + 1.5
            can_stop = (dist_e > 0) & (dist_e >= v_e ** 2 / (2 * np.where(ei == 0, 4.0, 5.0)))
            blk = walking & ~p_out & ~veh_out & (t_ped < t_clr) & can_stop & alive[ei]
            if blk.any():
                np.minimum.at(stop_gap, ei[blk], dist_e[blk])
            # pedestrians wait at the kerb of a lane while a vehicle cannot stop for them
            near_edge = (pedz["q0"] - pq[ep] > -0.2) & (pedz["q0"] - pq[ep] < 1.2)
            veh_in = (front[ei] > pedz["s0"] - 0.5) & ~veh_out
            committed = veh_in | (~can_stop & (dist_e > -2.0) & (dist_e < v_e * 4.0 + 2.0) & (v_e > 0.3))
            np.logical_or.at(ped_pause, ep, near_edge & (committed & alive[ei]))
            # triggers for waiting pedestrians
            waiting = (pstate == 0) & (pmode != "stand") & (time >= ptmin)
            if waiting.any():
                unsafe = np.zeros(P, bool)
                in_strip = (front[ei] > pedz["s0"] - 1.0) & ~veh_out
                need = np.where(dist_e > 0.5, v_e ** 2 / (2 * np.maximum(dist_e, 0.5)), 99.0)
                polite_bad = in_strip | ((~veh_out) & (dist_e > -1.0) & (need > 1.5) & (v_e > 0.2))
                np.logical_or.at(unsafe, ep, polite_bad & alive[ei])
                go = waiting & ~unsafe & (pmode == "polite")
                # step-out: ego must brake firmly (about 2-3.3 m/s^2) but can stop
                hard_bad = in_strip | ((~veh_out) & (dist_e > -1.0) & (need > np.where(ei == 0, 3.3, 4.0)) & (v_e > 0.2))
                unsafe2 = np.zeros(P, bool)
                np.logical_or.at(unsafe2, ep, hard_bad & alive[ei])
                ego_rows = ei == 0
                ego_close = np.zeros(P, bool)
                np.logical_or.at(ego_close, ep[ego_rows], (need[ego_rows] > 1.8) & (dist_e[ego_rows] > 0) & (v_e[ego_rows] > 1.0))
                go |= waiting & (pmode == "stepout") & ~unsafe2 & ego_close
                pstate = np.where(go, 1, pstate)
        # --- scripted stop events
        active_ev = no_events
        if has_events and time >= first_event:
            start_ev = (time >= stop_t) & ~np.isfinite(ev_point) & ~ev_done
            ev_point = np.where(start_ev, front + v ** 2 / (2 * stop_b) + 0.3, ev_point)
            active_ev = np.isfinite(ev_point)
            stop_gap = np.where(active_ev, np.minimum(stop_gap, np.maximum(ev_point - front, 0.0)), stop_gap)
            ev_still = np.where(active_ev & (v < 0.05), ev_still + DT, ev_still)
            finish = active_ev & (ev_still >= stop_hold)
            ev_done |= finish
            ev_point = np.where(finish, np.inf, ev_point)
        # stationary obstacles (stop lines, pedestrians, events): stop about 0.5 m before
        has_stop = np.isfinite(stop_gap)
        if has_stop.any():
            c_i.append(rows[has_stop]), c_g.append(stop_gap[has_stop] + s0g[has_stop] - 0.5)
            c_v.append(np.zeros(int(has_stop.sum()))), c_a.append(np.zeros(int(has_stop.sum())))
        ci = np.concatenate(c_i)
        acc = acc_accel(v[ci], v0[ci], np.concatenate(c_g), np.concatenate(c_v), np.concatenate(c_a),
                        a_max[ci], b_comf[ci], s0g[ci], hw[ci])
        a_cmd = np.full(n, np.inf)
        np.minimum.at(a_cmd, ci, acc)
        if active_ev.any():  # a scripted stop may be harder than comfort: follow the kinematic need
            ev_gap = np.maximum(ev_point - front, 0.0)
            kin = -v ** 2 / (2 * np.maximum(ev_gap - 0.3, 0.3))
            a_cmd = np.where(active_ev & (stop_gap == ev_gap), np.minimum(a_cmd, kin), a_cmd)
        if debug is not None:
            q = ego_params.get("debug_index", 0)
            debug.append(dict(t=t, a_cmd=a_cmd[q], stop_gap=stop_gap[q], v=v[q],
                              zone_block=None if zones is None else [(int(zj[b]), float(dist_i[b])) for b in np.nonzero(blocked & (zi == q))[0]]))
        # --- lane-change triggers (gap acceptance in the target slot)
        pend = has_lc & (lc_state == 0) & (time >= lc_tmin)
        if pend.any():
            cols2 = cols  # reuse the occupancy of everybody
            for i in np.nonzero(pend)[0]:
                tgt = (side[i, cols2] == lc_slot[i]) & ~eye[i][:, None] & (occ_l >= 0)
                r = pos[i, cols2] + occ_u * scale[i, cols2] - sc[i]
                r = np.where(tgt, r, np.nan)
                ahead = r > 0
                fg = np.where(ahead, r - (L[i] + L[:, None]) / 2, np.inf)
                rg = np.where(~ahead & tgt, -r - (L[i] + L[:, None]) / 2, np.inf)
                rv = np.broadcast_to(v[:, None], rg.shape)
                need_r = lc_rear[i] + lc_rear_t[i] * np.maximum(rv - v[i], 0.0) + 0.3 * rv
                rear_ok = np.all((rg >= need_r) | ~np.isfinite(rg))
                front_ok = np.all(fg >= lc_front[i])
                ok = rear_ok & front_ok
                if lc_ego[i]:
                    ego_g = rg[0]
                    ok &= np.any(np.isfinite(ego_g)) and np.nanmin(ego_g) < lc_rear[i] + 2.2 * v[0] + 6.0
                if ok:
                    lc_state[i], lc_t0[i] = 1, time
        act = lc_state == 1
        if act.any():
            x, dx = smooth5((time + DT - lc_t0) / lc_dur)
            d_new = lat0 + (lc_to - lat0) * x
            dd = np.where(act, (lc_to - lat0) * dx / lc_dur, 0.0)
            d = np.where(act, d_new, d)
            lc_state = np.where(act & (x >= 1.0), 2, lc_state)
        # --- integrate
        a_cmd = np.where(moving, a_cmd, 0.0)
        a_cmd = np.minimum(np.maximum(a_cmd, -b_max), 2.5)
        if moving[0]:
            dn = ego_jerk_dn if a_cmd[0] > -2.0 else 15.0
            a_cmd[0] = min(max(a_cmd[0], a_prev[0] - dn * DT), a_prev[0] + ego_jerk_up * DT)
            a_cmd[0] = max(a_cmd[0], -3.8)  # savgol-smoothed log stays inside -4.05
        v_new = v + a_cmd * DT
        stopping = v_new < 0
        a_cmd = np.where(stopping, -v / DT, a_cmd)
        v_new = np.maximum(v_new, 0.0)
        s = s + v * DT + 0.5 * a_cmd * DT * DT
        v = v_new
        a_prev = a_cmd
        if P:
            step = np.where((pstate == 1) & ~ped_pause, pv * DT, 0.0)
            pq = np.minimum(pq + step, plen + 3.0)
    res = _trajectories(paths, S_h, V_h, A_h, D_h, DD_h, c_off, L, lane_w, pa, pb, plen, PQ_h, peds)
    res.lc_started = has_lc & (lc_state > 0)
    res.ped_started = pstate > 0
    res.event_started = np.isfinite(stop_t) & (stop_t <= (T - 1) * DT)
    return res


def _trajectories(paths, S_h, V_h, A_h, D_h, DD_h, c_off, L, lane_w, pa, pb, plen, PQ_h, peds) -> SimResult:
    xy = path_lookup(paths, S_h, "xy")
    hd = path_lookup(paths, S_h, "hd")
    kap = path_lookup(paths, S_h, "kappa")
    nrm = np.stack([-np.sin(hd), np.cos(hd)], -1)
    xy = xy + D_h[..., None] * nrm
    yaw = hd + np.arctan2(DD_h, np.maximum(V_h * (1 - kap * D_h), 0.5))
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    sc = S_h + c_off[:, None]
    valid = sc < paths["length"][:, None] + 5.0
    rows = np.arange(S_h.shape[0])[:, None]
    idx = np.clip(np.rint(sc / DS_PATH).astype(np.int64), 0, paths["lane"].shape[1] - 1)
    base = paths["lane"][rows, idx]
    wb = lane_w[base]
    slot = np.rint(D_h / wb).astype(np.int64)
    P = len(peds)
    if P:
        dirs = (pb - pa) / np.maximum(plen, 1e-9)[:, None]
        ped_xy = pa[:, None] + PQ_h[..., None] * dirs[:, None]
        ped_yaw = np.broadcast_to(np.arctan2(dirs[:, 1], dirs[:, 0])[:, None], PQ_h.shape).copy()
        ped_valid = np.ones(PQ_h.shape, bool)
    else:
        ped_xy, ped_yaw, ped_valid = np.zeros((0, S_h.shape[1], 2)), np.zeros((0, S_h.shape[1])), np.zeros((0, S_h.shape[1]), bool)
    idx_r = np.clip(np.rint(S_h / DS_PATH).astype(np.int64), 0, paths["lane"].shape[1] - 1)
    ref_lane = paths["lane"][rows, idx_r]
    return SimResult(xy=xy, yaw=yaw, speed=V_h, accel=A_h, valid=valid, slot=slot, base_lane=base, ref_lane=ref_lane,
                     ped_xy=ped_xy, ped_yaw=ped_yaw, ped_valid=ped_valid)

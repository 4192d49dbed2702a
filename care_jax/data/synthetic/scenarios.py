"""Scenario recipes: for each of the 14 nuPlan types, a map, the expert ego, traffic and events.

`make_scene(rng, scenario_type, opts)` returns a `Scene` (map, vehicle specs with the ego first,
pedestrians, static objects, light schedule). Each recipe draws its own human-like variation
(ego headway, comfort, desired speed, lateral-acceleration taste) and risky moments (hard-braking
leads, cut-ins, pedestrians stepping out, turns across oncoming traffic) with probabilities
from `opts` so that they are frequent in the data.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from care_jax import datatypes
from care_jax.data.synthetic import road_map
from care_jax.data.synthetic.simulation import PedSpec, VehicleSpec


@dataclasses.dataclass
class Scene:
    map: road_map.RoadMap
    vehicles: list  # VehicleSpec, ego first
    peds: list  # PedSpec
    statics: list  # (x, y, yaw, length, width)
    tl: np.ndarray | None  # [G, T] light states
    ego_params: dict


# ---------------------------------------------------------------------------------------------
# sampling helpers
# ---------------------------------------------------------------------------------------------


def car_dims(rng):
    kind = rng.random()
    if kind < 0.6:
        return rng.uniform(4.2, 4.9), rng.uniform(1.75, 1.95)
    if kind < 0.9:
        return rng.uniform(4.8, 5.3), rng.uniform(1.9, 2.1)
    return rng.uniform(5.5, 7.0), rng.uniform(2.0, 2.3)  # vans


def truck_dims(rng):
    return rng.uniform(9.0, 16.0), rng.uniform(2.4, 2.6)


def ego_spec(rng, lanes, s, v, limit, **kw):
    hi = kw.pop("v_factor", (0.86, 0.98))
    base = dict(
        lanes=lanes, s=s, v=v, length=datatypes.PACIFICA_LENGTH, width=datatypes.PACIFICA_WIDTH, v_des=limit * rng.uniform(*hi),
        headway=rng.uniform(1.3, 1.9), gap0=rng.uniform(2.5, 3.5), a_max=rng.uniform(1.0, 1.6),
        b_comf=rng.uniform(1.6, 2.4), alat=rng.uniform(1.8, 2.6), b_max=4.0, c_off=datatypes.PACIFICA_REAR_TO_CENTER,
    )
    base.update(kw)
    return VehicleSpec(**base)


def agent_spec(rng, lanes, s, v, limit, dims=None, **kw):
    length, width = dims if dims is not None else car_dims(rng)
    base = dict(
        lanes=lanes, s=s, v=v, length=length, width=width, v_des=limit * rng.uniform(0.75, 1.05),
        headway=rng.uniform(1.0, 1.8), gap0=rng.uniform(2.0, 3.0), a_max=rng.uniform(1.0, 2.0),
        b_comf=rng.uniform(1.5, 2.5), alat=rng.uniform(1.8, 3.0), b_max=6.0,
    )
    base.update(kw)
    return VehicleSpec(**base)


def chain_len(m, lanes):
    return sum(m.lanes[l].length for l in lanes)


def extend_route(m, rng, lanes, min_len, turn_pref=None):
    """Follow successors from the last lane until the path is at least min_len long."""
    lanes = list(lanes)
    total = chain_len(m, lanes)
    while total < min_len:
        succ = m.lanes[lanes[-1]].succ
        if not succ:
            break
        nxt = succ[int(rng.integers(len(succ)))]
        if turn_pref is not None:
            pick = [x for x in succ if m.lanes[x].turn == turn_pref]
            nxt = pick[0] if pick else nxt
        lanes.append(nxt)
        total += m.lanes[nxt].length
    return lanes


def fill_stream(rng, m, lanes, s_lo, s_hi, limit, density, taken, speed=None, **kw):
    """Agents along one lane chain between path coordinates [s_lo, s_hi] (box centres), with
    gaps drawn from `density` (mean extra gap, m). `taken` lists (s, half-length) already used on
    this chain (e.g. the ego) so nobody overlaps at t = 0."""
    out = []
    s = s_hi - rng.uniform(0, density)
    while s > s_lo:
        dims = truck_dims(rng) if rng.random() < 0.06 else car_dims(rng)
        v = speed if speed is not None else limit * rng.uniform(0.6, 0.95)
        ok = all(abs(s - ts) > dims[0] / 2 + th + 2.5 + 0.8 * v for ts, th in taken)
        if ok:
            out.append(agent_spec(rng, lanes, s, v, limit, dims, **kw))
            taken.append((s, dims[0] / 2))
        s -= dims[0] + 2.5 + 1.2 * v + rng.exponential(density)
    return out


def consistent_speeds(specs):
    """Cap each vehicle's initial speed so it can keep its gap to the vehicle ahead on the same
    chain (same first lane, sorted by s)."""
    by_lane = {}
    for sp in specs:
        by_lane.setdefault(sp.lanes[0], []).append(sp)
    for group in by_lane.values():
        group.sort(key=lambda x: -(x.s + x.c_off))
        for ahead, sp in zip(group[:-1], group[1:]):
            gap = (ahead.s + ahead.c_off - ahead.length / 2) - (sp.s + sp.c_off + sp.length / 2)
            cap = max(0.0, (gap - sp.gap0) / max(sp.headway, 0.5)) + ahead.v
            sp.v = min(sp.v, cap, max(0.0, math.sqrt(max(2 * 2.5 * (gap - 1.0), 0.0)) + ahead.v))


# ---------------------------------------------------------------------------------------------
# intersection scenes
# ---------------------------------------------------------------------------------------------


def intersection_scene(rng, T, opts, turn: str, mode: str, stype: str) -> Scene:
    """mode: start_red (ego waits at the line, then green), approach (rolling up on green),
    stop_lead (light turns red, ego stops behind a lead), queue (stationary in a long red)."""
    n_arms = 4 if rng.random() < 0.7 else 3
    n_in = int(rng.choice([1, 2, 2, 3])) if n_arms == 4 else int(rng.choice([1, 2]))
    n_out = max(1, n_in - int(rng.random() < 0.2))
    width = rng.uniform(3.3, 3.8)
    limit = rng.uniform(11.0, 15.5)
    arm_len = 130.0 if n_in < 3 else 110.0
    arms = list(range(4)) if n_arms == 4 else [0, 1, 2]
    target = {"S": 2, "L": 3, "R": 1}[turn]
    cands = [a for a in arms if (a + target) % 4 in arms]
    ego_arm = int(rng.choice(cands))
    # the exit arm is long enough for 15 s at the speed limit
    m = road_map.build_intersection(rng, n_arms, n_in, n_out, width, arm_len, limit, long_arm=(ego_arm + target) % 4,
                              long_len=max(arm_len, 15.0 * limit + 40.0))
    k = 0 if turn == "L" else (n_in - 1 if turn == "R" else int(rng.integers(min(n_in, n_out))))
    in_chain = m.info["arm_ids"][ego_arm]["bwd"][k]
    conn = [c for c in m.lanes[in_chain[-1]].succ if m.lanes[c].turn == turn][0]
    ego_lanes = extend_route(m, rng, in_chain + [conn], 1e9)
    line = chain_len(m, in_chain)
    g_ego = ego_arm % 2
    ego_kw = {}
    if stype == "low_magnitude_speed":
        ego_kw["v_factor"] = (0.3, 0.4)
    # light schedule and ego start
    if mode == "start_red":
        t_sw = rng.uniform(2.5, 6.0)
        tl = road_map.traffic_light_schedule(rng, T, 0.1, g_ego, t_sw)
        queue_pos = 0 if rng.random() < 0.6 else 1
        ego_front = line - rng.uniform(1.0, 2.5) - queue_pos * rng.uniform(7.0, 9.0)
        ego_v = 0.0
    elif mode == "queue":
        t_sw = rng.uniform(9.0, 14.0)
        tl = road_map.traffic_light_schedule(rng, T, 0.1, g_ego, t_sw)
        queue_pos = int(rng.integers(1, 4))
        ego_front = line - 1.5 - queue_pos * rng.uniform(7.0, 8.5)
        ego_v = 0.0
    elif mode == "stop_lead":
        t_y = rng.uniform(1.0, 3.5)
        g = rng.uniform(10, 16)
        tl = road_map.traffic_light_schedule(rng, T, 0.1, g_ego, t_y - g, green=(g, g))
        queue_pos = 0
        ego_v = limit * rng.uniform(0.5, 0.7)
        ego_front = line - rng.uniform(45, 65)
    else:  # approach on green
        t_sw = -rng.uniform(0.0, 3.0)
        tl = road_map.traffic_light_schedule(rng, T, 0.1, g_ego, t_sw, green=(14.0, 18.0))
        queue_pos = 0
        ego_v = limit * rng.uniform(0.3, 0.6)
        ego_front = line - rng.uniform(25, 45)
    queue = []  # (centre s, dims) of vehicles waiting ahead of the ego at the line
    if queue_pos > 0:
        s_q = line - rng.uniform(1.0, 2.0)
        for _ in range(queue_pos):
            dims = car_dims(rng)
            queue.append((s_q - dims[0] / 2, dims))
            s_q -= dims[0] + rng.uniform(2.0, 3.0)
        if mode != "stop_lead":
            ego_front = s_q + 2.5 - rng.uniform(0.0, 0.5)
        else:
            ego_front = min(ego_front, s_q - 10.0)
    ego_s = ego_front - datatypes.PACIFICA_LENGTH / 2 - datatypes.PACIFICA_REAR_TO_CENTER
    ego = ego_spec(rng, ego_lanes, ego_s, ego_v, limit, **ego_kw)
    vehicles = [ego]
    dens = opts.traffic_gap * (0.6 if stype == "near_multiple_vehicles" else 1.0)

    def incoming(a, kk, red_at0, queue_first=None):
        chain = m.info["arm_ids"][a]["bwd"][kk]
        ln_line = chain_len(m, chain)
        taken = []
        if a == ego_arm and kk == k:
            taken.append((ego_front - datatypes.PACIFICA_LENGTH / 2, datatypes.PACIFICA_LENGTH / 2))
        specs = []
        if queue_first:  # vehicles waiting ahead of the ego at the line
            for s_c, dims in queue:
                specs.append(agent_spec(rng, None, s_c, 0.0, limit, dims))
                taken.append((s_c, dims[0] / 2))
        specs += fill_stream(rng, m, None, 5.0, ln_line - 3.0, limit, dens, taken)
        for sp in specs:
            pref = None if rng.random() < 0.5 else "S"
            sp.lanes = extend_route(m, rng, chain, ln_line + 250, pref)
            dist = ln_line - (sp.s + sp.length / 2)
            if red_at0:
                sp.v = min(sp.v, math.sqrt(max(2 * 2.0 * (dist - 3.0), 0.0)))
        return specs

    for a in arms:
        red0 = tl[a % 2, 0] != 0
        for kk in range(n_in):
            q = None
            if a == ego_arm and kk == k and queue_pos > 0:
                q = queue_pos
            vehicles += incoming(a, kk, red0, q)
        for kk in range(n_out):  # traffic leaving the junction
            chain = m.info["arm_ids"][a]["fwd"][kk]
            taken = []
            out = fill_stream(rng, m, chain, 10.0, chain_len(m, chain) - 20.0, limit, dens * 1.5, taken)
            for sp in out:
                sp.lanes = list(chain)
            vehicles += out
    if mode == "stop_lead":  # make sure there is a lead just ahead of the ego
        lane_specs = [sp for sp in vehicles[1:] if sp.lanes[:len(in_chain)] == in_chain and sp.s > ego_front]
        if not lane_specs:
            dims = car_dims(rng)
            s_l = ego_front + rng.uniform(15, 25) + dims[0] / 2
            lead = agent_spec(rng, extend_route(m, rng, in_chain, line + 250), s_l, ego_v, limit, dims)
            vehicles.append(lead)
    if turn == "L" and rng.random() < opts.p_risk:  # oncoming platoon to turn across
        opp = (ego_arm + 2) % 4
        if opp in arms:
            chain = m.info["arm_ids"][opp]["bwd"][0]
            ln_line = chain_len(m, chain)
            existing = [sp for sp in vehicles[1:] if sp.lanes[0] == chain[0]]
            if not existing:
                for j in range(int(rng.integers(1, 4))):
                    dims = car_dims(rng)
                    s_o = ln_line - rng.uniform(30, 50) - j * rng.uniform(12, 20)
                    sp = agent_spec(rng, extend_route(m, rng, chain, ln_line + 250, "S"), s_o, limit * 0.8, limit, dims)
                    sp.v = min(sp.v, math.sqrt(max(2 * 2.0 * (ln_line - s_o - 5), 0.0))) if tl[opp % 2, 0] else sp.v
                    vehicles.append(sp)
    consistent_speeds(vehicles)
    peds = intersection_peds(rng, m, opts, stype, ego_arm, turn)
    statics = intersection_statics(rng, m)
    return Scene(m, vehicles, peds, statics, tl, {})


def crosswalk_line(m, arm, rng, side_sign=None):
    r0, r1 = m.info["r_cw"]
    a = m.info["angles"][arm]
    u = np.array([math.cos(a), math.sin(a)])
    n = np.array([-u[1], u[0]])
    w = m.info["width"]
    lo, hi = -(m.info["n_out"] * w + 2.5), m.info["n_in"] * w + 2.5
    r = rng.uniform(r0 + 0.8, r1 - 0.8)
    p_lo, p_hi = r * u + lo * n, r * u + hi * n
    flip = rng.random() < 0.5 if side_sign is None else side_sign < 0
    return (tuple(p_hi), tuple(p_lo)) if flip else (tuple(p_lo), tuple(p_hi))


def intersection_peds(rng, m, opts, stype, ego_arm, turn):
    peds = []
    arms = m.info["arms"]
    exit_arm = (ego_arm + {"S": 2, "L": 3, "R": 1}[turn]) % 4
    n_cross = int(rng.integers(0, 4))
    for _ in range(n_cross):
        a, b = crosswalk_line(m, int(rng.choice(arms)), rng)
        peds.append(PedSpec(a, b, speed=rng.uniform(1.0, 1.6), mode="polite", tmin=rng.uniform(0, 10)))
    if stype in ("waiting_for_pedestrian_to_cross", "starting_right_turn") or rng.random() < opts.p_risk * 0.5:
        for _ in range(int(rng.integers(1, 4))):
            a, b = crosswalk_line(m, exit_arm, rng)
            mode = "walk" if rng.random() < 0.5 else "polite"
            length = np.linalg.norm(np.subtract(b, a))
            q = rng.uniform(0.0, 0.45 * length) if mode == "walk" else 0.0
            peds.append(PedSpec(a, b, q=q, speed=rng.uniform(0.9, 1.5), mode=mode, tmin=rng.uniform(0, 4)))
    # sidewalk walkers
    for _ in range(int(rng.integers(0, 4))):
        arm = int(rng.choice(arms))
        ang = m.info["angles"][arm]
        u = np.array([math.cos(ang), math.sin(ang)])
        n = np.array([-u[1], u[0]])
        left_side = rng.random() < 0.5  # sidewalk beside the incoming or the outgoing lanes
        off = m.info["n_in"] * m.info["width"] + 2.5 if left_side else -(m.info["n_out"] * m.info["width"] + 2.5)
        r0 = m.info["r_stop"] + rng.uniform(5, 60)
        p0, p1 = r0 * u + off * n, (r0 + 40) * u + off * n
        if rng.random() < 0.5:
            p0, p1 = p1, p0
        peds.append(PedSpec(tuple(p0), tuple(p1), speed=rng.uniform(0.8, 1.6), mode="walk"))
    return peds


def intersection_statics(rng, m):
    out = []
    for _ in range(int(rng.integers(0, 4))):
        arm = int(rng.choice(m.info["arms"]))
        ang = m.info["angles"][arm]
        u = np.array([math.cos(ang), math.sin(ang)])
        n = np.array([-u[1], u[0]])
        off = -(m.info["n_out"] * m.info["width"] + rng.uniform(1.5, 3.0))
        p = (m.info["r_stop"] + rng.uniform(10, 80)) * u + off * n
        if rng.random() < 0.5:  # parked car at the kerb
            out.append((p[0], p[1], ang, rng.uniform(4.3, 5.0), rng.uniform(1.8, 2.0), datatypes.VEHICLE))
        else:  # cone / barrier
            out.append((p[0], p[1], rng.uniform(-np.pi, np.pi), rng.uniform(0.4, 1.5), rng.uniform(0.4, 0.6), datatypes.STATIC))
    return out


# ---------------------------------------------------------------------------------------------
# road scenes
# ---------------------------------------------------------------------------------------------


def road_scene(rng, T, opts, stype: str) -> Scene:
    high = stype == "high_magnitude_speed"
    low = stype == "low_magnitude_speed"
    limit = rng.uniform(20.0, 25.0) if high else (rng.uniform(8.0, 11.0) if low else rng.uniform(11.0, 16.5))
    if stype == "high_lateral_acceleration":
        limit = rng.uniform(13.0, 17.0)
    n_fwd = int(rng.choice([1, 2, 2, 3])) if stype not in ("changing_lane", "near_multiple_vehicles") else int(rng.choice([2, 3]))
    n_bwd = max(1, n_fwd - int(rng.random() < 0.3))
    width = rng.uniform(3.3, 3.8)
    curve = "sharp" if stype == "high_lateral_acceleration" else ("straight" if rng.random() < 0.4 else "gentle")
    length = 640.0 if high else 480.0
    ego_start = rng.uniform(30.0, 60.0)
    ego_v = limit * rng.uniform(0.5, 0.9)
    ego_kw = {}
    if high:
        ego_v, ego_kw["v_factor"] = limit * rng.uniform(0.85, 0.97), (0.95, 0.995)
    if low:
        ego_v = rng.uniform(0.5, 3.0)
        ego_kw["v_factor"] = (0.25, 0.4)
    if stype == "high_lateral_acceleration":
        ego_kw["alat"] = rng.uniform(3.0, 3.8)
        ego_kw["v_factor"] = (0.95, 0.995)
    cross_at = bay = None
    if stype == "waiting_for_pedestrian_to_cross":
        cross_at = ego_start + rng.uniform(40, 70)
    if stype == "traversing_pickup_dropoff":
        b0 = ego_start + rng.uniform(30, 60)
        bay = (b0, b0 + rng.uniform(50, 80))
    m = road_map.build_road(rng, length, curve, n_fwd, n_bwd, width, limit, crosswalk_at=cross_at, bay=bay)
    ids = m.info["ids"]
    k = int(rng.integers(n_fwd))
    if stype == "traversing_pickup_dropoff":
        k = n_fwd - 1
    ego_lanes = ids["fwd"][k]
    vehicles = []
    lc_to = None
    if stype == "changing_lane":
        side = 1 if k > 0 and (k == n_fwd - 1 or rng.random() < 0.5) else -1
        lc_to = side * width
        ego_kw.update(lc_to=lc_to, lc_slot=side, lc_tmin=rng.uniform(2.2, 5.0), lc_dur=rng.uniform(4.0, 6.0),
                      lc_rear_gap=rng.uniform(7.0, 10.0), lc_front_gap=rng.uniform(8.0, 12.0), lc_rear_time=1.5)
    ego = ego_spec(rng, ego_lanes, ego_start, ego_v, limit, **ego_kw)
    vehicles.append(ego)
    ego_c = ego_start + datatypes.PACIFICA_REAR_TO_CENTER
    dens = opts.traffic_gap * (0.45 if stype == "near_multiple_vehicles" else 1.0)
    total = chain_len(m, ego_lanes)
    slow = stype in ("near_multiple_vehicles", "stationary_in_traffic")
    # the lead of the ego
    lead = None
    want_lead = stype in ("following_lane_with_lead", "behind_long_vehicle", "stopping_with_lead",
                          "stationary_in_traffic", "low_magnitude_speed") or rng.random() < 0.5
    if stype == "changing_lane":
        want_lead = rng.random() < 0.7
    taken_ego = [(ego_c, datatypes.PACIFICA_LENGTH / 2)]
    if want_lead:
        dims = truck_dims(rng) if stype == "behind_long_vehicle" else car_dims(rng)
        if stype == "stationary_in_traffic":
            gap, lv = rng.uniform(2.5, 5.0), 0.0
            ego.v = 0.0
        elif low:
            gap, lv = rng.uniform(4.0, 10.0), rng.uniform(0.5, 3.0)
        else:
            lv = ego_v * rng.uniform(0.8, 1.1)
            gap = ego.gap0 + ego.headway * ego_v * rng.uniform(0.9, 2.0) + rng.uniform(0, 10)
        s_l = ego_c + datatypes.PACIFICA_LENGTH / 2 + gap + dims[0] / 2
        lead = agent_spec(rng, ego_lanes, s_l, lv, limit, dims)
        lead.v_des = max(2.0, min(lead.v_des, ego.v_des * rng.uniform(0.6, 0.95)))
        if low:
            lead.v_des = rng.uniform(1.5, 4.0)
        fast = stype in ("high_magnitude_speed", "high_lateral_acceleration")
        if fast:  # keep the ego near its desired speed: a lead that is about as fast
            lead.v_des = min(limit * 1.02, ego.v_des * rng.uniform(0.92, 1.02))
        if stype == "stopping_with_lead":
            lead.stop_t, lead.stop_b, lead.stop_hold = rng.uniform(2.5, 6.0), rng.uniform(1.5, 3.5), 60.0
        elif stype == "stationary_in_traffic":
            lead.stop_t, lead.stop_b, lead.stop_hold = 0.0, 3.0, rng.uniform(5.0, 12.0)
        elif not fast and rng.random() < opts.p_risk:  # lead braking hard
            lead.stop_t, lead.stop_b, lead.stop_hold = rng.uniform(2.5, 9.0), rng.uniform(3.0, 4.5), rng.uniform(0.5, 4.0)
        vehicles.append(lead)
        taken_ego.append((s_l, dims[0] / 2))
        if stype == "stationary_in_traffic":  # a jam ahead of the lead
            s_q = s_l - dims[0] / 2
            for _ in range(int(rng.integers(2, 6))):
                d2 = car_dims(rng)
                s_q += rng.uniform(7.0, 9.0) + d2[0] / 2
                q = agent_spec(rng, ego_lanes, s_q, 0.0, limit, d2)
                q.stop_t, q.stop_b, q.stop_hold = 0.0, 3.0, lead.stop_hold - rng.uniform(0.5, 2.0)
                vehicles.append(q)
                taken_ego.append((s_q, d2[0] / 2))
                s_q += d2[0] / 2
    # traffic on every lane
    for direction in ("fwd", "bwd"):
        for kk, chain in enumerate(ids[direction]):
            taken = list(taken_ego) if (direction == "fwd" and kk == k) else []
            sp_v = rng.uniform(2.0, 6.0) if slow else (rng.uniform(0.5, 3.0) if low else None)
            # only where traffic can meet the ego within the scenario (keeps the simulation small)
            reach_f = max(150.0, ego.v_des * 17.0 + 60.0)
            reach_b = max(150.0, (ego.v_des + limit) * 15.0)
            if direction == "fwd":
                lo, hi = max(5.0, ego_c - 90.0), min(total - 30.0, ego_c + reach_f)
            else:
                lo, hi = max(5.0, total - ego_c - reach_b), min(total - 30.0, total - ego_c + 60.0)
            if direction == "fwd" and kk == k:
                lo = (lead.s + 40.0) if lead is not None else ego_c + 40.0
            out = fill_stream(rng, m, chain, lo, hi, limit, dens * (1.0 if direction == "fwd" else 1.3), taken, speed=sp_v)
            if direction == "fwd" and kk == k and not want_lead:
                out = [o for o in out if o.s > ego_c + 60.0]
            if direction == "fwd" and kk == k:  # followers behind the ego
                out += fill_stream(rng, m, chain, max(5.0, ego_c - 90.0), ego_c - 12.0, limit, dens, taken, speed=sp_v)
            if low or slow:
                for o in out:
                    o.v_des = min(o.v_des, rng.uniform(2.0, 7.0))
            vehicles += out
    if stype == "changing_lane":  # leave a gap in the target lane around the ego
        tchain = ids["fwd"][k - 1 if lc_to > 0 else k + 1]
        half = rng.uniform(25.0, 40.0)
        vehicles = [sp for sp in vehicles if sp.lanes[0] != tchain[0] or abs(sp.s - ego_c) > half]
    # cyclists riding near the right edge of the outer lanes (cars queue behind them)
    if stype not in ("high_magnitude_speed", "high_lateral_acceleration") and rng.random() < opts.p_bicycle:
        for direction, kk in (("fwd", n_fwd - 1), ("bwd", n_bwd - 1)):
            if rng.random() < 0.5:
                continue
            chain = ids[direction][kk]
            occupied = [sp.s for sp in vehicles if sp.lanes[0] == chain[0]]
            for _ in range(8):
                s_b = rng.uniform(max(5.0, ego_c - 60.0) if direction == "fwd" else 5.0, total - 60.0)
                if direction == "fwd" and kk == k and s_b < ego_c + 20.0:
                    continue  # never right in front of / under the ego
                if all(abs(s_b - o) > 15.0 for o in occupied):
                    bike = agent_spec(rng, chain, s_b, rng.uniform(3.0, 5.5), limit, (rng.uniform(1.6, 1.9), rng.uniform(0.6, 0.8)),
                                      agent_type=datatypes.BICYCLE, lat0=-(width / 2 - 0.7))
                    bike.v_des = rng.uniform(4.0, 6.5)
                    vehicles.append(bike)
                    break
    # a cut-in from the neighbour lane just ahead of the ego
    if n_fwd >= 2 and rng.random() < (0.9 if stype in ("near_multiple_vehicles",) else opts.p_risk):
        nb = k - 1 if k > 0 else k + 1
        if stype == "changing_lane" and lc_to is not None:  # the cutter comes from the other side
            nb = k + 1 if lc_to > 0 else k - 1
        side = 1 if nb < k else -1  # slot seen from the cutter: moving toward the ego lane
        chain = ids["fwd"][nb] if 0 <= nb < n_fwd else None
        dims = car_dims(rng)
        s_c = ego_c + rng.uniform(0.0, 12.0)
        clash = chain is None or [sp for sp in vehicles[1:] if sp.lanes[0] == chain[0] and abs(sp.s - s_c) < dims[0] / 2 + sp.length / 2 + 6]
        if not clash:
            cut = agent_spec(rng, chain, s_c, max(ego.v, 1.0) * rng.uniform(0.95, 1.15), limit, dims)
            cut.v_des = min(limit * 1.05, max(ego.v_des, 2.0) * rng.uniform(0.95, 1.1))  # stays near the ego
            cut.lc_to, cut.lc_slot = -side * width, -side
            cut.lc_tmin, cut.lc_dur = rng.uniform(0.5, 6.0), rng.uniform(2.5, 4.0)
            cut.lc_rear_gap, cut.lc_rear_time, cut.lc_front_gap = rng.uniform(3.0, 6.0), 0.5, 5.0
            cut.lc_need_ego_behind = True
            vehicles.append(cut)
    consistent_speeds(vehicles)
    peds, statics = road_peds_statics(rng, m, opts, stype, ego_c, k, vehicles)
    return Scene(m, vehicles, peds, statics, None, {})


def road_peds_statics(rng, m, opts, stype, ego_c, k, vehicles):
    ref, nrm, w = m.info["ref"], m.info["nrm"], m.info["width"]
    n_fwd, n_bwd = m.info["n_fwd"], m.info["n_bwd"]
    right_edge, left_edge = -n_fwd * w, n_bwd * w
    peds, statics = [], []

    def at(sig, off):
        i = int(np.clip(sig / road_map.DS, 0, len(ref) - 1))
        return ref[i] + off * nrm[i]

    # crosswalk users
    if "crosswalk_idx" in m.info:
        ci = m.info["crosswalk_idx"] * road_map.DS
        for j in range(int(rng.integers(1, 5))):
            mode = ["walk", "polite", "stepout"][int(rng.integers(3))] if j else "walk"
            a, b = at(ci + rng.uniform(-1, 1), right_edge - 2.5), at(ci + rng.uniform(-1, 1), left_edge + 2.5)
            if rng.random() < 0.5:
                a, b = b, a
            q = rng.uniform(0, 6.0) if mode == "walk" else 0.0
            peds.append(PedSpec(tuple(a), tuple(b), q=q, speed=rng.uniform(0.9, 1.5), mode=mode, tmin=rng.uniform(0, 3)))
    # a pedestrian stepping out mid-block in front of the ego
    if rng.random() < opts.p_risk * (1.5 if stype == "traversing_pickup_dropoff" else 0.5):
        sig = ego_c + rng.uniform(50, 110)
        a, b = at(sig, right_edge - 1.5), at(sig + rng.uniform(-2, 2), left_edge + 2.0)
        peds.append(PedSpec(tuple(a), tuple(b), speed=rng.uniform(1.2, 1.9), mode="stepout", tmin=rng.uniform(1.0, 4.0)))
    # pickup bay: stopped cars and people around them
    if "bay" in m.info:
        b0, b1 = m.info["bay"]
        sig = b0 * road_map.DS + 10.0
        while sig < b1 * road_map.DS - 10.0:
            dims = car_dims(rng)
            if rng.random() < 0.7:
                p = at(sig, right_edge - 1.6)
                p2 = at(sig + 1.0, right_edge - 1.6)
                yaw = math.atan2(p2[1] - p[1], p2[0] - p[0])
                statics.append((p[0], p[1], yaw, dims[0], dims[1], datatypes.VEHICLE))
                if rng.random() < 0.4:
                    pa = at(sig + dims[0] / 2 + 0.8, right_edge - 4.5)
                    pb = at(sig + dims[0] / 2 + 0.8, right_edge - 2.9)
                    peds.append(PedSpec(tuple(pa), tuple(pb), speed=rng.uniform(0.5, 1.0), mode="walk"))
            sig += dims[0] + rng.uniform(2.0, 8.0)
        # a car pulling out of the bay ahead of the ego
        if rng.random() < 0.7:
            chain = m.info["ids"]["fwd"][n_fwd - 1]
            dims = car_dims(rng)
            s_p = b1 * road_map.DS - 6.0
            limit = m.lanes[chain[0]].speed_limit
            pull = agent_spec(rng, chain, s_p, 0.0, limit, dims, lat0=-(w / 2 + 1.6), lc_to=0.0, lc_slot=0)
            pull.lc_tmin, pull.lc_dur = rng.uniform(0.5, 6.0), rng.uniform(3.0, 4.5)
            pull.lc_rear_gap, pull.lc_rear_time, pull.lc_front_gap = rng.uniform(6.0, 12.0), 1.0, 8.0
            clear = all(abs(sp.s - s_p) > 12 or sp.lanes[0] != chain[0] for sp in vehicles[1:])
            if clear:
                statics_here = [s for s in statics if np.linalg.norm(np.subtract(s[:2], at(s_p, right_edge - 1.6))) < 8]
                for s in statics_here:
                    statics.remove(s)
                vehicles.append(pull)
    # sidewalk walkers and kerb-side objects
    for _ in range(int(rng.integers(0, 5))):
        sig = ego_c + rng.uniform(-30, 150)
        off = (right_edge - rng.uniform(2.5, 4.0)) if rng.random() < 0.5 else (left_edge + rng.uniform(2.5, 4.0))
        a, b = at(sig, off), at(sig + 30, off)
        if rng.random() < 0.5:
            a, b = b, a
        peds.append(PedSpec(tuple(a), tuple(b), speed=rng.uniform(0.8, 1.6), mode="walk"))
    for _ in range(int(rng.integers(0, 4))):
        sig = ego_c + rng.uniform(-20, 200)
        off = right_edge - rng.uniform(1.5, 3.5) if "bay" not in m.info else left_edge + rng.uniform(1.5, 3.5)
        p = at(sig, off)
        if rng.random() < 0.5:
            p2 = at(sig + 1, off)
            yaw = math.atan2(p2[1] - p[1], p2[0] - p[0])
            statics.append((p[0], p[1], yaw, rng.uniform(4.3, 5.0), rng.uniform(1.8, 2.0), datatypes.VEHICLE))
        else:
            statics.append((p[0], p[1], rng.uniform(-np.pi, np.pi), rng.uniform(0.4, 1.2), rng.uniform(0.4, 0.6), datatypes.STATIC))
    return peds, statics


# ---------------------------------------------------------------------------------------------
# dispatch
# ---------------------------------------------------------------------------------------------


def make_scene(rng, scenario_type: str, T: int, opts) -> Scene:
    st = scenario_type
    if st == "starting_left_turn":
        return intersection_scene(rng, T, opts, "L", "start_red" if rng.random() < 0.6 else "approach", st)
    if st == "starting_right_turn":
        return intersection_scene(rng, T, opts, "R", "start_red" if rng.random() < 0.6 else "approach", st)
    if st == "starting_straight_traffic_light_intersection_traversal":
        return intersection_scene(rng, T, opts, "S", "start_red" if rng.random() < 0.5 else "approach", st)
    if st == "stopping_with_lead" and rng.random() < 0.5:
        return intersection_scene(rng, T, opts, str(rng.choice(["S", "L", "R"])), "stop_lead", st)
    if st == "stationary_in_traffic" and rng.random() < 0.5:
        return intersection_scene(rng, T, opts, str(rng.choice(["S", "S", "L", "R"])), "queue", st)
    if st == "waiting_for_pedestrian_to_cross" and rng.random() < 0.4:
        return intersection_scene(rng, T, opts, str(rng.choice(["R", "S"])), "approach", st)
    if st == "near_multiple_vehicles" and rng.random() < 0.3:
        return intersection_scene(rng, T, opts, str(rng.choice(["S", "L", "R"])), "start_red", st)
    return road_scene(rng, T, opts, st)

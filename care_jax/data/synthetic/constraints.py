"""The obstacles of the synthetic simulation, one function per kind (care_jax.data.synthetic.simulation
calls them in this order every step):

  occupancy -> vehicle_leads -> traffic_light_stops -> conflict_zone_constraints ->
  pedestrian_stops -> scripted_stops -> acc_command -> lane_change_triggers

Each reads the simulation `c` (constants and state, built by simulation.setup) and the step `k`
(this step's kinematics: centre path coordinate, bumpers, occupied lanes) and adds what its
obstacle asks for to the step: candidate leads (vehicle index, bumper gap, lead speed, lead accel)
in k.c_i, k.c_g, k.c_v, k.c_a, and stopping distances in k.stop_gap. One ACC evaluation over all
candidates gives the command. Everything is vectorised over agents with NumPy.
"""

from __future__ import annotations

import numpy as np

from care_jax.data.synthetic.paths import DS_PATH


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


def occupancy(c, k):
    """Up to two lane slots per vehicle (its base lane and, while offset, the neighbour it overlaps)."""
    s, d, W = c.s, c.d, c.W
    idx = np.minimum(np.maximum((k.sc * (1.0 / DS_PATH) + 0.5).astype(np.int64), 0), c.m_last)
    base = c.lane_flat.take(idx + c.row_base)
    ub = c.u_flat.take(idx + c.row_base)
    wb = c.lane_w[base]
    if c.lc_any:
        k_lo = np.minimum(np.maximum(np.rint((d - W / 2 - 0.3) / wb), -1), 1).astype(np.int64)
        k_hi = np.minimum(np.maximum(np.rint((d + W / 2 + 0.3) / wb), -1), 1).astype(np.int64)
    else:
        k_lo = k_hi = c.zeros_i

    def slot_lane(slot):
        ln = np.where(slot == 0, base, np.where(slot > 0, c.lane_left[base], c.lane_right[base]))
        ln = np.where(k.alive & (base >= 0), ln, -1)
        return ln, ub * c.lane_len[ln] / c.lane_len[base]

    if c.lc_any:
        l1, u1 = slot_lane(k_lo)
        l2, u2 = slot_lane(k_hi)
        l2 = np.where(k_hi == k_lo, -1, l2)
    else:  # nobody leaves its lane: one slot each
        l1, u1 = np.where(k.alive, base, -1), ub
        l2, u2 = c.minus_ones, ub
    k.occ_l = np.stack([l1, l2], 1)  # [N, 2]
    k.occ_u = np.stack([u1, u2], 1)
    k.cols = np.where(k.occ_l >= 0, k.occ_l, c.nl)
    k.k_lo, k.k_hi = k_lo, k_hi
    xq = np.minimum(np.maximum(s * (1.0 / DS_PATH), 0.0), c.m_last - 0.001)
    iq = xq.astype(np.int64)
    fq = xq - iq
    iq += c.row_base
    k.v0 = c.vprof_flat.take(iq) * (1 - fq) + c.vprof_flat.take(iq + 1) * fq


def vehicle_leads(c, k):
    """Vehicles on a lane slot of i's path ahead of it (pairs that can ever share a lane, precomputed)."""
    pi, pj = c.pi, c.pj
    cp = k.cols[pj]
    sj = c.pos[pi[:, None], cp] + k.occ_u[pj] * c.scale[pi[:, None], cp]
    sd = c.side[pi[:, None], cp]
    rel = sj - k.sc[pi][:, None]
    vis = ((sd == k.k_lo[pi][:, None]) | (sd == k.k_hi[pi][:, None])) & (rel > 0)
    if vis.any():
        pk, _ = np.nonzero(vis)
        ii, jj = pi[pk], pj[pk]
        k.add_lead(ii, rel[vis] - (c.L[ii] + c.L[jj]) / 2, c.v[jj], c.a_prev[jj])


def traffic_light_stops(c, k, t):
    """Red and stoppable yellow lights at the first signalised stop line of each path."""
    if c.tl is None or not c.has_line.any():
        return
    v, rows = c.v, c.rows
    state = c.tl[c.line_g, min(t, c.tl.shape[1] - 1)]
    dist = c.line_s - 0.3 - k.front
    b_y = np.where(rows == 0, 2.5, 3.0)
    stop_l = c.has_line & (state != 0) & (dist > -0.2) & (
        (dist >= v ** 2 / (2 * b_y)) | ((state == 2) & (dist >= v ** 2 / (2 * c.b_max))))
    k.held = stop_l  # will stop at its line: not about to enter a zone
    k.stop_gap = np.where(stop_l, np.minimum(k.stop_gap, np.maximum(dist, 0.0)), k.stop_gap)


def conflict_zone_constraints(c, k):
    """Crossing / merging connectors: committed first, then right of way, with gap acceptance; inside
    an aligned (merge / diverge) zone the vehicle ahead is a lead."""
    zones = c.zones
    if zones is None:
        return
    v, a_prev, L, front, rear, sc, alive = c.v, c.a_prev, c.L, k.front, k.rear, k.sc, k.alive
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
    t_arr = np.where(k.held[zj] | j_stops, np.inf, np.maximum(zones["sj0"] - front[zj], 0.0) / np.maximum(v[zj], 0.3))
    near = dist_i < v[zi] ** 2 / (2 * 1.5) + 15.0  # decide only when within reach
    t_clr = clear_time(zones["si1"] + L[zi] / 2 - sc[zi], v[zi]) + np.where(zi == 0, 2.0, 1.2)
    blocked = near & j_right & ~j_out & ~i_out & (t_arr < t_clr) & ~zones["diverge"] & alive[zj] & alive[zi]
    if blocked.any():
        np.minimum.at(k.stop_gap, zi[blocked], np.maximum(dist_i[blocked], 0.0))
    k.zone_blocked, k.zone_dist = blocked, dist_i
    j_in = (front[zj] > zones["sj0"]) & ~j_out
    rel_z = zones["si0"] + (sc[zj] - zones["sj0"]) - sc[zi]
    lead_z = zones["aligned"] & j_in & (rel_z > 0) & ~i_out & alive[zj]
    if lead_z.any():
        ii, jj = zi[lead_z], zj[lead_z]
        k.add_lead(ii, rel_z[lead_z] - (L[ii] + L[jj]) / 2, v[jj], a_prev[jj])


def pedestrian_stops(c, k, time):
    """Walking pedestrians whose crossing will overlap a path; pedestrians wait at the kerb while a
    vehicle cannot stop for them, and waiting ones start when their trigger allows. Returns the
    pedestrians paused this step [P] and updates c.pstate."""
    ped_pause = np.zeros(c.P, bool)
    pedz = c.pedz
    if pedz is None:
        return ped_pause
    v, L, front, rear, sc, alive = c.v, c.L, k.front, k.rear, k.sc, k.alive
    pq, pv, pstate, pmode = c.pq, c.pv, c.pstate, c.pmode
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
        np.minimum.at(k.stop_gap, ei[blk], dist_e[blk])
    near_edge = (pedz["q0"] - pq[ep] > -0.2) & (pedz["q0"] - pq[ep] < 1.2)
    veh_in = (front[ei] > pedz["s0"] - 0.5) & ~veh_out
    committed = veh_in | (~can_stop & (dist_e > -2.0) & (dist_e < v_e * 4.0 + 2.0) & (v_e > 0.3))
    np.logical_or.at(ped_pause, ep, near_edge & (committed & alive[ei]))
    waiting = (pstate == 0) & (pmode != "stand") & (time >= c.ptmin)
    if waiting.any():
        c.pstate = np.where(_ped_triggers(c, k, waiting, ei, ep, dist_e, v_e, veh_out), 1, pstate)
    return ped_pause


def _ped_triggers(c, k, waiting, ei, ep, dist_e, v_e, veh_out):
    """Waiting pedestrians that start now: polite ones when nobody has to brake hard, step-out ones
    timed so the ego must brake firmly (about 2-3.3 m/s^2) but can stop."""
    pedz, P, alive, pmode = c.pedz, c.P, k.alive, c.pmode
    unsafe = np.zeros(P, bool)
    in_strip = (k.front[ei] > pedz["s0"] - 1.0) & ~veh_out
    need = np.where(dist_e > 0.5, v_e ** 2 / (2 * np.maximum(dist_e, 0.5)), 99.0)
    polite_bad = in_strip | ((~veh_out) & (dist_e > -1.0) & (need > 1.5) & (v_e > 0.2))
    np.logical_or.at(unsafe, ep, polite_bad & alive[ei])
    go = waiting & ~unsafe & (pmode == "polite")
    hard_bad = in_strip | ((~veh_out) & (dist_e > -1.0) & (need > np.where(ei == 0, 3.3, 4.0)) & (v_e > 0.2))
    unsafe2 = np.zeros(P, bool)
    np.logical_or.at(unsafe2, ep, hard_bad & alive[ei])
    ego_rows = ei == 0
    ego_close = np.zeros(P, bool)
    np.logical_or.at(ego_close, ep[ego_rows], (need[ego_rows] > 1.8) & (dist_e[ego_rows] > 0) & (v_e[ego_rows] > 1.0))
    go |= waiting & (pmode == "stepout") & ~unsafe2 & ego_close
    return go


def scripted_stops(c, k, time):
    """Scripted stop events (a lead braking hard, a car stopping to pick someone up): a stop point
    fixed when the event starts, held for stop_hold seconds of standing. Returns the active events [N]."""
    if not c.has_events or time < c.first_event:
        return c.no_events
    v, front = c.v, k.front
    start_ev = (time >= c.stop_t) & ~np.isfinite(c.ev_point) & ~c.ev_done
    c.ev_point = np.where(start_ev, front + v ** 2 / (2 * c.stop_b) + 0.3, c.ev_point)
    active_ev = np.isfinite(c.ev_point)
    k.stop_gap = np.where(active_ev, np.minimum(k.stop_gap, np.maximum(c.ev_point - front, 0.0)), k.stop_gap)
    c.ev_still = np.where(active_ev & (v < 0.05), c.ev_still + c.dt, c.ev_still)
    finish = active_ev & (c.ev_still >= c.stop_hold)
    c.ev_done |= finish
    c.ev_point = np.where(finish, np.inf, c.ev_point)
    k.ev_point = c.ev_point  # a finished event no longer pulls (its point is +inf)
    return active_ev


def acc_command(c, k, active_ev):
    """One ACC evaluation over every candidate (the free road is a lead at 10 km; stationary
    obstacles stop the vehicle about 0.5 m before them); the minimum per vehicle."""
    has_stop = np.isfinite(k.stop_gap)
    if has_stop.any():
        n_stop = int(has_stop.sum())
        k.add_lead(c.rows[has_stop], k.stop_gap[has_stop] + c.s0g[has_stop] - 0.5, np.zeros(n_stop), np.zeros(n_stop))
    ci = np.concatenate(k.c_i)
    acc = acc_accel(c.v[ci], k.v0[ci], np.concatenate(k.c_g), np.concatenate(k.c_v), np.concatenate(k.c_a),
                    c.a_max[ci], c.b_comf[ci], c.s0g[ci], c.hw[ci])
    a_cmd = np.full(c.n, np.inf)
    np.minimum.at(a_cmd, ci, acc)
    if active_ev.any():  # a scripted stop may be harder than comfort: follow the kinematic need
        ev_gap = np.maximum(k.ev_point - k.front, 0.0)
        kin = -c.v ** 2 / (2 * np.maximum(ev_gap - 0.3, 0.3))
        a_cmd = np.where(active_ev & (k.stop_gap == ev_gap), np.minimum(a_cmd, kin), a_cmd)
    return a_cmd


def lane_change_triggers(c, k, time):
    """Start pending lane changes / pull-outs when the gaps in the target slot allow (gap acceptance)."""
    pend = c.has_lc & (c.lc_state == 0) & (time >= c.lc_tmin)
    if not pend.any():
        return
    L, v, cols, occ_l, occ_u = c.L, c.v, k.cols, k.occ_l, k.occ_u
    for i in np.nonzero(pend)[0]:
        tgt = (c.side[i, cols] == c.lc_slot[i]) & ~c.eye[i][:, None] & (occ_l >= 0)
        r = c.pos[i, cols] + occ_u * c.scale[i, cols] - k.sc[i]
        r = np.where(tgt, r, np.nan)
        ahead = r > 0
        fg = np.where(ahead, r - (L[i] + L[:, None]) / 2, np.inf)
        rg = np.where(~ahead & tgt, -r - (L[i] + L[:, None]) / 2, np.inf)
        rv = np.broadcast_to(v[:, None], rg.shape)
        need_r = c.lc_rear[i] + c.lc_rear_t[i] * np.maximum(rv - v[i], 0.0) + 0.3 * rv
        rear_ok = np.all((rg >= need_r) | ~np.isfinite(rg))
        front_ok = np.all(fg >= c.lc_front[i])
        ok = rear_ok & front_ok
        if c.lc_ego[i]:
            ego_g = rg[0]
            ok &= np.any(np.isfinite(ego_g)) and np.nanmin(ego_g) < c.lc_rear[i] + 2.2 * v[0] + 6.0
        if ok:
            c.lc_state[i], c.lc_t0[i] = 1, time

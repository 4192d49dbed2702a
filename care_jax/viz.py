"""Bird's-eye rendering of a World (matplotlib, Agg backend; no global state).

    render_world(world, "scene.png")                 # the world at its "now" step
    draw_world(ax, world, t=40, sim_log=log)         # onto your own axis, with a rollout

Draws drivable polygons, lanes (filled corridor, boundaries and centre line; connectors coloured
by their traffic light at time t), crosswalks, agents as oriented boxes coloured by type, the
logged ego box and path, and, when a SimLog is given, the simulated ego path / box and the
simulated agent boxes at step t. Works on NumPy or jnp worlds (unbatched).
"""

from __future__ import annotations

import numpy as np

from care_jax import datatypes

AGENT_COLORS = {datatypes.VEHICLE: "#1f77b4", datatypes.PEDESTRIAN: "#d62728", datatypes.BICYCLE: "#2ca02c", datatypes.STATIC: "#7f7f7f"}
TL_COLORS = {datatypes.TL_GREEN: "#2ca02c", datatypes.TL_YELLOW: "#ffbf00", datatypes.TL_RED: "#d62728"}


def _box(xy, yaw, length, width):
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return local @ np.array([[c, s], [-s, c]]) + xy


def _heading_tick(xy, yaw, length):
    return np.array([xy, xy + 0.5 * length * np.array([np.cos(yaw), np.sin(yaw)])])


def draw_world(ax, world, t=None, sim_log=None, highlight_ego=True, radius=None):
    """Draw `world` at step t (default: the world's "now", history_steps - 1) onto `ax`.

    radius: if given, the view is the square of that half-width around the ego centre at t.
    sim_log: a care_jax.datatypes.SimLog; its index is t - now (clamped to the log length).
    Returns ax.
    """
    from matplotlib.patches import Polygon

    wd = _np(world)
    T = wd.ego.xy.shape[0]
    now = 20 if T > 20 else 0
    t = now if t is None else int(np.clip(t, 0, T - 1))
    lanes, cw, dv = wd.lanes, wd.crosswalks, wd.drivable

    for k in np.nonzero(dv.valid)[0]:
        poly = dv.polygon[k][dv.point_valid[k]]
        ax.add_patch(Polygon(poly, closed=True, fc="#e6e6e6", ec="none", zorder=0))
    for k in np.nonzero(lanes.valid)[0]:
        pv = lanes.point_valid[k]
        left, right = lanes.left[k][pv], lanes.right[k][pv]
        ax.add_patch(Polygon(np.concatenate([left, right[::-1]]), closed=True, fc="#e6e6e6", ec="none", zorder=0))
    for k in np.nonzero(lanes.valid)[0]:
        pv = lanes.point_valid[k]
        conn = lanes.lane_type[k] == datatypes.LANE_CONNECTOR
        if not conn:
            for side in (lanes.left[k][pv], lanes.right[k][pv]):
                ax.plot(side[:, 0], side[:, 1], color="#9a9a9a", lw=0.6, zorder=1)
        c = lanes.centerline[k][pv]
        tl = int(lanes.tl_state[k, t])
        color = TL_COLORS.get(tl, "#b0b0b0" if conn else "#c8c8c8")
        lw = 1.2 if tl in TL_COLORS else 0.6
        style = "-" if not conn else "--"
        if lanes.on_route[k]:
            ax.plot(c[:, 0], c[:, 1], color="#9ecae1", lw=3.0, alpha=0.6, zorder=1)
        ax.plot(c[:, 0], c[:, 1], style, color=color, lw=lw, zorder=2)
    for k in np.nonzero(cw.valid)[0]:
        poly = cw.polygon[k][cw.point_valid[k]]
        ax.add_patch(Polygon(poly, closed=True, fc="none", ec="#555555", hatch="////", lw=0.6, zorder=2))

    ag = wd.agents
    for i in np.nonzero(ag.valid[:, t])[0]:
        color = AGENT_COLORS.get(int(ag.type[i]), "#7f7f7f")
        xy, yaw, ln, wd_ = ag.xy[i, t], ag.yaw[i, t], ag.length[i, t], ag.width[i, t]
        ax.add_patch(Polygon(_box(xy, yaw, ln, wd_), closed=True, fc=color, ec="k", lw=0.4, alpha=0.75, zorder=4))
        tick = _heading_tick(xy, yaw, ln)
        ax.plot(tick[:, 0], tick[:, 1], color="k", lw=0.4, zorder=5)

    e = wd.ego
    ev = e.valid
    ax.plot(e.xy[ev, 0], e.xy[ev, 1], color="#ff7f0e", lw=1.2, zorder=3, label="ego log")
    if bool(ev[t]):
        ctr = e.xy[t] + float(e.rear_to_center) * np.array([np.cos(e.yaw[t]), np.sin(e.yaw[t])])
        ax.add_patch(Polygon(_box(ctr, e.yaw[t], float(e.length), float(e.width)), closed=True,
                             fc="#ff7f0e" if highlight_ego else "#1f77b4", ec="k", lw=0.8, alpha=0.9, zorder=6))
    if bool(wd.route.has_goal):
        g = wd.route.goal
        ax.plot([g[0]], [g[1]], marker="*", color="#ff7f0e", ms=9, zorder=6)

    if sim_log is not None:
        sl = _np(sim_log)
        k = int(np.clip(t - now, 0, sl.ego_xy.shape[0] - 1))
        sv = np.asarray(sl.valid, bool)
        ax.plot(sl.ego_xy[sv, 0], sl.ego_xy[sv, 1], color="#9467bd", lw=1.2, zorder=3, label="ego sim")
        ctr = sl.ego_xy[k] + float(e.rear_to_center) * np.array([np.cos(sl.ego_yaw[k]), np.sin(sl.ego_yaw[k])])
        ax.add_patch(Polygon(_box(ctr, sl.ego_yaw[k], float(e.length), float(e.width)), closed=True,
                             fc="#9467bd", ec="k", lw=0.8, alpha=0.8, zorder=7))
        for i in np.nonzero(np.asarray(sl.agent_valid)[:, k])[0]:
            ln = ag.length[i, min(t, T - 1)] or ag.length[i].max()
            wd_ = ag.width[i, min(t, T - 1)] or ag.width[i].max()
            ax.add_patch(Polygon(_box(sl.agent_xy[i, k], sl.agent_yaw[i, k], ln, wd_), closed=True, fc="none",
                                 ec="#9467bd", lw=0.8, zorder=7))

    ax.set_aspect("equal")
    if radius is not None and bool(ev[t]):
        cx, cy = e.xy[t]
        ax.set_xlim(cx - radius, cx + radius)
        ax.set_ylim(cy - radius, cy + radius)
    else:
        ax.autoscale_view()
    return ax


def render_world(world, path, t=None, sim_log=None, title=None, radius=80.0, size=8.0, dpi=110):
    """Write a PNG of the world at step t to `path` and return the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size, size), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    draw_world(ax, world, t=t, sim_log=sim_log, radius=radius)
    wd = _np(world)
    if title is None:
        title = f"{datatypes.decode_id(wd.scenario_id)}  {datatypes.SCENARIO_TYPES[int(wd.scenario_type)]}"
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(str(path))
    return path


def _np(tree):
    import jax

    return jax.tree_util.tree_map(np.asarray, tree)

"""Tests of care_jax.viz (bird's-eye PNG rendering)."""

from __future__ import annotations

import numpy as np
from PIL import Image

from care_jax import testing
from care_jax import viz
from care_jax import datatypes
from care_jax.data import synthetic
from care_jax.datatypes import SimLog


def _pixels(path):
    im = np.asarray(Image.open(path).convert("RGB"), np.int32)
    return im


def test_render_world_writes_a_nonblank_png(tmp_path):
    w = synthetic.generate(0)
    out = viz.render_world(w, tmp_path / "scene.png")
    assert out == tmp_path / "scene.png" and out.stat().st_size > 5_000
    im = _pixels(out)
    assert im.shape[0] > 300 and im.shape[1] > 300
    assert (im != 255).any(-1).mean() > 0.05  # a real drawing, not an empty canvas
    orange = (im[..., 0] > 220) & (im[..., 1] > 100) & (im[..., 1] < 160) & (im[..., 2] < 60)
    assert orange.sum() > 20  # the ego box / path is drawn


def test_render_differs_between_times_and_handles_sim_log(tmp_path):
    w = testing.straight_road(agents=(testing.AgentSpec(x=20.0, y=3.5, vx=8.0),))
    a = viz.render_world(w, tmp_path / "a.png", t=20, radius=40)
    b = viz.render_world(w, tmp_path / "b.png", t=120, radius=40)
    assert not np.array_equal(_pixels(a), _pixels(b))
    S_ = 151
    A = w.agents.xy.shape[0]
    log = SimLog(
        ego_xy=np.asarray(w.ego.xy[20:]) + np.array([0.0, 1.0]), ego_yaw=np.asarray(w.ego.yaw[20:]),
        ego_vel=np.asarray(w.ego.vel[20:]), ego_speed=np.full(S_, 5.0, np.float32), ego_accel=np.zeros(S_, np.float32),
        ego_steer=np.zeros(S_, np.float32), ego_yaw_rate=np.zeros(S_, np.float32),
        agent_xy=np.asarray(w.agents.xy[:, 20:]), agent_yaw=np.asarray(w.agents.yaw[:, 20:]),
        agent_vel=np.asarray(w.agents.vel[:, 20:]), agent_valid=np.asarray(w.agents.valid[:, 20:]),
        valid=np.ones(S_, bool), plans=np.zeros((S_, 80, 3), np.float32),
    )
    assert A > 0
    c = viz.render_world(w, tmp_path / "c.png", t=60, sim_log=log, radius=40)
    im = _pixels(c)
    purple = (abs(im[..., 0] - 148) < 30) & (abs(im[..., 1] - 103) < 30) & (abs(im[..., 2] - 189) < 30)
    assert purple.sum() > 20  # the simulated ego is drawn


def test_draw_world_on_a_given_axis_and_every_type(tmp_path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(3, 3))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    w = synthetic.generate(3)
    assert viz.draw_world(ax, w, t=datatypes.WorldSizes().now, radius=50) is ax
    assert len(ax.patches) > 10  # lanes, crosswalks, boxes
    x0, x1 = ax.get_xlim()
    assert abs((x1 - x0) - 100) < 1e-6

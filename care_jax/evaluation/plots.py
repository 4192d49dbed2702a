"""Plots for the evaluation report: per-step VaR/CVaR of the risk (-clearance) and the ECDF of the
scenario scores (the paper's fig. 3-4), scores by scenario type, and bird's-eye GIFs."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from care_jax import geometry  # noqa: E402
from care_jax.evaluation.runner import tail_risk_curves  # noqa: E402


def plot_tail_risk(clear_by_planner: dict, path, alpha: float = 0.9, title: str = ""):
    """clear_by_planner: {name: [N, S] clearance}. Plots VaR and CVaR of -clearance per step."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for name, c in clear_by_planner.items():
        cur = tail_risk_curves(c, alpha)
        t = 0.1 * np.arange(len(cur["var"]))
        axes[0].plot(t, cur["var"], label=name)
        axes[1].plot(t, cur["cvar"], label=name)
    for ax, lab in zip(axes, (f"VaR$_{{{alpha}}}$", f"CVaR$_{{{alpha}}}$")):
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"{lab} of risk = -clearance (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_ecdf(scores_by_planner: dict, path, title: str = ""):
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name, s in scores_by_planner.items():
        s = np.sort(np.asarray(s, np.float64))
        ax.step(s, np.arange(1, len(s) + 1) / len(s), where="post", label=name)
    ax.set_xlabel("scenario score")
    ax.set_ylabel("ECDF")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_by_type(per_type_by_planner: dict, path, mode: str, title: str = ""):
    """per_type_by_planner: {name: {type: {mode: {"score": ...}}}}."""
    types = sorted({t for v in per_type_by_planner.values() for t in v})
    fig, ax = plt.subplots(figsize=(10, 4))
    w = 0.8 / max(len(per_type_by_planner), 1)
    for i, (name, pt) in enumerate(per_type_by_planner.items()):
        vals = [pt.get(t, {}).get(mode, {}).get("score", np.nan) for t in types]
        ax.bar(np.arange(len(types)) + i * w, vals, w, label=name)
    ax.set_xticks(np.arange(len(types)) + 0.4 - w / 2)
    ax.set_xticklabels(types, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel(f"{mode} score")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _draw(ax, world, log, k, radius=45.0):
    """Minimal bird's-eye frame (lanes, agents, ego, plan) when care_jax.viz is not available."""
    ln = world.lanes
    for i in np.nonzero(np.asarray(ln.valid))[0]:
        m = np.asarray(ln.point_valid[i])
        for arr, style in ((ln.left, "-"), (ln.right, "-"), (ln.centerline, ":")):
            p = np.asarray(arr[i])[m]
            ax.plot(p[:, 0], p[:, 1], style, color="0.6", lw=0.6)
    now = 20
    for a in np.nonzero(np.asarray(log.agent_valid[:, k]))[0]:
        c = np.asarray(geometry.box_corners(log.agent_xy[a, k], log.agent_yaw[a, k], world.agents.length[a, now],
                                     world.agents.width[a, now]))
        ax.fill(c[:, 0], c[:, 1], color="tab:blue", alpha=0.6)
    e = world.ego
    yaw = float(log.ego_yaw[k])
    ctr = np.asarray(log.ego_xy[k]) + float(e.rear_to_center) * np.array([np.cos(yaw), np.sin(yaw)])
    c = np.asarray(geometry.box_corners(ctr, yaw, e.length, e.width))
    ax.fill(c[:, 0], c[:, 1], color="tab:red", alpha=0.8)
    lx = np.asarray(e.xy)[now:now + log.ego_xy.shape[0]]
    ax.plot(lx[:, 0], lx[:, 1], "--", color="k", lw=0.6)
    plan = np.asarray(geometry.to_world(log.plans[k, :, :2], log.ego_xy[k], log.ego_yaw[k]))
    ax.plot(plan[:, 0], plan[:, 1], color="tab:green", lw=1.0)
    ax.set_xlim(ctr[0] - radius, ctr[0] + radius)
    ax.set_ylim(ctr[1] - radius, ctr[1] + radius)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def animate(world, log, path, every: int = 3, title: str = "", size: float = 4.0):
    """Bird's-eye GIF of a rollout (Pillow), one frame every `every` steps."""
    from PIL import Image

    try:
        from care_jax.viz import draw_world
    except ImportError:
        draw_world = None
    frames = []
    S = log.ego_xy.shape[0]
    for k in range(0, S, every):
        fig, ax = plt.subplots(figsize=(size, size))
        if draw_world is not None:
            draw_world(ax, world, t=20 + k, sim_log=log)
        else:
            _draw(ax, world, log, k)
        ax.set_title(f"{title} t={0.1 * k:.1f}s", fontsize=8)
        fig.tight_layout()
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        frames.append(Image.fromarray(img))
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=100 * every, loop=0)
    return Path(path)

"""Plots for the evaluation report: per-step VaR/CVaR of the risk (-clearance) and the ECDF of the
scenario scores (the paper's fig. 3-4), scores by scenario type, and bird's-eye GIFs that follow
the ego (care_jax.viz.render_frame)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from care_jax import viz  # noqa: E402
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


def animate(world, log, path, every: int = 3, title: str = "", details: dict | None = None, window: float = 70.0,
            px: int = viz.FRAME_PX):
    """Bird's-eye GIF of a rollout (Pillow), one frame every `every` steps (and the first at-fault
    collision / drivable-area violation step), following the ego in a `window` m square.

    details: the scenario's score details (care_jax.metrics.closed_loop.score_details, NumPy),
    whose per-step series mark the events and give the running sub-scores in the title."""
    from PIL import Image

    events = viz.events_from_details(details)
    S = np.asarray(log.ego_xy).shape[0]
    steps = sorted(set(range(0, S, every)) | {s for s in (events["collision_step"], events["drivable_step"]) if s >= 0})
    frames = [Image.fromarray(viz.render_frame(world, log, k, events, title, window, px)) for k in steps]
    durations = [100 * (b - a) for a, b in zip(steps, steps[1:] + [steps[-1] + every])]
    frames = [f.quantize(colors=128, method=Image.Quantize.MEDIANCUT) for f in frames]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=durations, loop=0, optimize=True)
    return Path(path)

"""Pictures of the world: one episode's trajectories, and metric summaries side by side (PNG).

matplotlib with the Agg backend, so it draws on machines without a display."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: CI and training machines have no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from sim.contract import AIRSPACE_X, AIRSPACE_Y, COLLISION_RADIUS, GOAL_RADIUS  # noqa: E402
from sim.recorder import EpisodeTrajectory  # noqa: E402


def closest_pair(record: EpisodeTrajectory) -> tuple[tuple[np.ndarray, np.ndarray], float, int] | None:
    """((position a, position b), distance, step) of the closest two active vehicles at any step
    end of the episode, or None with fewer than two vehicles."""
    both = np.concatenate([record.leader[1:, None, :2], record.followers[1:, :, :2]], axis=1)
    alive = np.concatenate([[True], np.asarray(record.follower_mask, bool)])
    i, j = np.triu_indices(both.shape[1], k=1)
    keep = alive[i] & alive[j]
    if not keep.any() or both.shape[0] == 0:
        return None
    i, j = i[keep], j[keep]
    d = np.hypot(both[:, i, 0] - both[:, j, 0], both[:, i, 1] - both[:, j, 1])
    t, k = np.unravel_index(int(np.argmin(d)), d.shape)
    return (both[t, i[k]], both[t, j[k]]), float(d[t, k]), int(t) + 1


def plot_episode(record: EpisodeTrajectory, path: str | Path, title: str | None = None) -> Path:
    """Draw the airspace, obstacles (collision radius, tracks), goal radius and vehicle tracks."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8.4, 7.2), dpi=110)
    ax.add_patch(Rectangle((0, 0), AIRSPACE_X, AIRSPACE_Y, fill=False, lw=1.5, ec="black", label="airspace"))
    ax.add_patch(Circle(tuple(record.goal), GOAL_RADIUS, color="tab:green", alpha=0.25, label=f"goal ({GOAL_RADIUS:.0f} m)"))
    ax.plot(*record.goal, marker="*", color="tab:green", ms=14, ls="none")

    for k in map(int, record.obstacle_mask.nonzero()[0]):
        track = record.obstacles[:, k]
        ax.plot(track[:, 0], track[:, 1], color="tab:red", lw=1, ls=":")
        ax.add_patch(Circle(tuple(track[-1]), COLLISION_RADIUS, color="tab:red", alpha=0.35,
                            label=f"obstacle ({COLLISION_RADIUS:.0f} m)" if k == 0 else None))

    lead = record.leader
    ax.plot(lead[:, 0], lead[:, 1], color="tab:blue", lw=2.2, label="leader")
    ax.plot(*lead[0, :2], marker="o", color="tab:blue", ms=6)
    colors = plt.cm.viridis_r([0.15 + 0.7 * j / max(len(record.follower_mask) - 1, 1) for j in range(len(record.follower_mask))])
    for j in map(int, record.follower_mask.nonzero()[0]):
        f = record.followers[:, j]
        ax.plot(f[:, 0], f[:, 1], color=colors[j], lw=1.2, alpha=0.9, label=f"follower {j}")
        ax.plot(*f[0, :2], marker="o", color=colors[j], ms=4)

    closest = closest_pair(record)
    if closest is not None:
        (a, b), d, t = closest
        ax.plot([a[0], b[0]], [a[1], b[1]], color="black", lw=1.5)
        ax.add_patch(Circle(tuple((a + b) / 2), max(d / 2, 10.0), fill=False, ec="black", lw=1.4, ls="--",
                            label=f"closest approach {d:.1f} m (step {t})"))

    ax.set_xlim(-20, AIRSPACE_X + 20)
    ax.set_ylim(-20, AIRSPACE_Y + 20)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.grid(alpha=0.3)
    ax.set_title(title or f"{record.world or 'episode'}: {record.outcome_name} after {record.steps} steps (seed {record.seed})")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.85)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_metrics(summaries: dict[str, dict[str, Any]], path: str | Path, title: str = "") -> Path:
    """Bar chart of SR, FKR and SMT per named summary (sim.metrics.summarize) with 95% CI bars."""
    if not summaries:
        raise ValueError("plot_metrics needs at least one summary")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(summaries)
    fig, axes = plt.subplots(1, 3, figsize=(4 + 1.2 * len(names) * 3, 4), dpi=110)
    for ax, key, label in zip(axes, ("sr", "fkr", "smt"), ("success rate", "formation keeping rate", "SMT (steps)")):
        vals = [summaries[n][key] for n in names]
        # a percentile bootstrap interval need not contain the point estimate: clamp at zero
        lo = [max(v - summaries[n][f"{key}_ci"][0], 0.0) for n, v in zip(names, vals)]
        hi = [max(summaries[n][f"{key}_ci"][1] - v, 0.0) for n, v in zip(names, vals)]
        ax.bar(names, vals, yerr=[lo, hi], capsize=5, color="tab:blue", alpha=0.8)
        ax.set_title(label)
        if key != "smt":
            ax.set_ylim(0, 1.05)
        ax.tick_params(axis="x", rotation=30)
        ax.grid(axis="y", alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path

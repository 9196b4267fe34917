"""The comparison's figures (PNG, matplotlib Agg): SR / SMT / FKR bars per world and method with
95% intervals, AC-MASAC's and A-MASAC's training reward with their seed spread, and one world5
episode flown by every method (the same episode: evaluation slot 0)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from policies.compare import CLASSIC_SEED, training_returns  # noqa: E402
from policies.methods import LABELS  # noqa: E402
from sim.contract import AIRSPACE_X, AIRSPACE_Y, COLLISION_RADIUS, GOAL_RADIUS  # noqa: E402


def _interval(doc: dict, m: str, w: str, key: str) -> tuple[float, float, str]:
    """(low, high, kind): the t interval across seeds with two or more, else the single run's per-episode 95% CI."""
    a = doc["aggregate"][m][w][key]
    if a["ci95"] is not None:
        return a["ci95"][0], a["ci95"][1], "seeds"
    only = next(iter(doc["results"][m][w].values()))
    ci = only.get(f"{key}_ci") or [a["mean"], a["mean"]]
    return ci[0], ci[1], "episodes"


def plot_metrics_bars(doc: dict, path: str | Path) -> Path:
    """Three panels (SR, SMT, FKR): per world a group of bars, one per method, mean across seeds with its 95% interval."""
    path = Path(path)
    methods, worlds = list(doc["aggregate"]), doc["settings"]["worlds"]
    fig, axes = plt.subplots(3, 1, figsize=(max(8.0, 1.6 * len(worlds) * max(len(methods), 3) / 3), 10), dpi=110, sharex=True)
    width = 0.8 / max(len(methods), 1)
    colors = plt.cm.tab10(np.arange(len(methods)) % 10)
    x = np.arange(len(worlds))
    for ax, (key, label) in zip(axes, (("sr", "success rate"), ("smt", "SMT = SR x mean length (steps)"), ("fkr", "FKR"))):
        for i, m in enumerate(methods):
            means = np.array([doc["aggregate"][m][w][key]["mean"] for w in worlds])
            iv = [_interval(doc, m, w, key) for w in worlds]
            lo = np.maximum(means - np.array([v[0] for v in iv]), 0.0)
            hi = np.maximum(np.array([v[1] for v in iv]) - means, 0.0)
            n = doc["aggregate"][m][worlds[0]][key]["n"]
            tag = f"{n} seeds" if iv[0][2] == "seeds" else ("per-episode CI" if CLASSIC_SEED in doc["results"][m][worlds[0]] else
                                                             "1 seed, per-episode CI")
            ax.bar(x + (i - (len(methods) - 1) / 2) * width, means, width * 0.95, yerr=[lo, hi], capsize=3, color=colors[i],
                   label=f"{LABELS[m]} ({tag})")
        ax.set_ylabel(label)
        if key != "smt":
            ax.set_ylim(0, 1.05)
        ax.grid(axis="y", alpha=0.3)
    # above the panels, not inside one: inside, it covered the first world's bars
    axes[0].legend(fontsize=7, ncol=min(len(methods), 4), loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    axes[-1].set_xticks(x, worlds)
    st = doc["settings"]
    return _save(fig, path, f"{st['episodes']} episodes per world, evaluation seed {st['eval_seed']}: mean across training "
                 "seeds, 95% t interval across seeds (one seed or a classic controller: the per-episode 95% CI)")


def _smoothed(x: np.ndarray, y: np.ndarray, grid: np.ndarray, window: int) -> np.ndarray:
    c = np.cumsum(np.insert(y, 0, 0.0))
    lo = np.maximum(np.arange(len(y)) + 1 - window, 0)
    avg = (c[1:] - c[lo]) / (np.arange(len(y)) + 1 - lo)  # trailing mean
    return np.interp(grid, x, avg)


def plot_training_rewards(doc: dict, path: str | Path, window: int = 50, methods: tuple[str, ...] = ("acmasac", "amasac")) -> Path | None:
    """Team return per training episode against environment transitions ({window}-episode trailing mean), the mean
    across seeds as a line and the seeds' min-max as a band; None when neither method has runs."""
    runs = {m: [r for r in doc["runs"].get(m, {}).values() if r.get("folder")] for m in methods}
    if not any(runs.values()):
        return None
    path = Path(path)
    fig, ax = plt.subplots(figsize=(9, 5), dpi=110)
    for m, color in zip(methods, ("tab:blue", "tab:orange")):
        curves = [training_returns(r["folder"]) for r in runs[m]]
        curves = [c for c in curves if len(c["return"]) > 1]
        if not curves:
            ax.plot([], [], color=color, label=f"{LABELS[m]}: no run with two or more training episodes")
            continue
        end = min(c["transitions"][-1] for c in curves)
        grid = np.linspace(min(c["transitions"][0] for c in curves), end, 300)
        ys = np.stack([_smoothed(c["transitions"], c["return"], grid, window) for c in curves])
        ax.plot(grid, ys.mean(0), color=color, lw=1.8, label=f"{LABELS[m]} (mean of {len(curves)} seeds)" if len(curves) > 1
                else f"{LABELS[m]} (1 seed)")
        if len(curves) > 1:
            ax.fill_between(grid, ys.min(0), ys.max(0), color=color, alpha=0.2, label=f"{LABELS[m]} seed min-max")
        first = curves[0]
        for k in np.flatnonzero(np.diff(first["stage"]) != 0):
            ax.axvline(first["transitions"][k + 1], color=color, lw=0.6, ls=":")
    ax.set_xlabel("environment transitions (the budget's axis; dotted: stage changes of the first AC-MASAC seed)")
    ax.set_ylabel(f"team return per training episode ({window}-episode trailing mean)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Training reward: AC-MASAC (curriculum) against A-MASAC (world5 only)")
    return _save(fig, path)


def _draw_episode(ax, tr, title: str) -> None:
    ax.add_patch(Rectangle((0, 0), AIRSPACE_X, AIRSPACE_Y, fill=False, lw=1.0, ec="black"))
    ax.add_patch(Circle(tuple(tr.goal), GOAL_RADIUS, color="tab:green", alpha=0.25))
    for k in map(int, tr.obstacle_mask.nonzero()[0]):
        ax.plot(tr.obstacles[:, k, 0], tr.obstacles[:, k, 1], color="tab:red", lw=0.8, ls=":")
        ax.add_patch(Circle(tuple(tr.obstacles[-1, k]), COLLISION_RADIUS, color="tab:red", alpha=0.35))
    for j in map(int, tr.follower_mask.nonzero()[0]):
        ax.plot(tr.followers[:, j, 0], tr.followers[:, j, 1], lw=0.8, alpha=0.8, color=plt.cm.viridis(0.2 + 0.15 * j))
    ax.plot(tr.leader[:, 0], tr.leader[:, 1], color="tab:blue", lw=2.0)
    ax.plot(*tr.leader[0, :2], "o", color="tab:blue", ms=4)
    ax.set_xlim(-10, AIRSPACE_X + 10)
    ax.set_ylim(-10, AIRSPACE_Y + 10)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)


def plot_world5_trajectories(doc: dict, found: dict[str, dict[str, Any]], seed: int, path: str | Path) -> Path:
    """One panel per method: world5, evaluation slot 0 of `seed` (the same episode for all), flown by the method's first seed."""
    from policies.evaluate import evaluate, load_policy

    path = Path(path)
    methods = list(found)
    cols = min(len(methods), 4)
    rows = int(np.ceil(len(methods) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.8 * rows), dpi=110, squeeze=False)
    for ax in axes.ravel()[len(methods):]:
        ax.axis("off")
    for ax, m in zip(axes.ravel(), methods):
        s, record = next(iter(found[m].items()))
        _, trajs = evaluate(load_policy(record["policy"]), "world5", 1, seed, progress=False, record_slots=1)
        tr = trajs[0]
        who = LABELS[m] + ("" if s == CLASSIC_SEED else f" (seed {s})")
        _draw_episode(ax, tr, f"{who}: {tr.outcome_name}, {tr.steps} steps")
    return _save(fig, path, f"world5, evaluation seed {seed}, episode 0 (seed {trajs[0].seed}): leader blue, followers "
                 "green, obstacles red (collision radius, track dotted), goal green")


def _save(fig, path: Path, title: str | None = None) -> Path:
    """Title (small, above every panel), lay out, write and close a figure; returns its path."""
    if title is not None:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path

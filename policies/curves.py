"""Training curves from a run folder's episodes.csv: return, success and formation keeping per
episode (moving averages), with the curriculum's stage changes marked. PNG for people, and the
same series as JSON."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np


def _moving(x: np.ndarray, w: int) -> np.ndarray:
    if len(x) == 0:
        return x
    c = np.cumsum(np.insert(x.astype(np.float64), 0, 0.0))
    out = np.empty(len(x))
    for i in range(len(x)):  # trailing window, shorter at the start
        lo = max(0, i + 1 - w)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def load_episodes(run: Path) -> dict[str, np.ndarray]:
    with open(run / "episodes.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{run / 'episodes.csv'} has no episodes yet")
    cols = {k: np.array([float(r[k]) for r in rows]) for k in ("episode", "stage", "updates", "success", "fkr", "return", "length", "wall_s")}
    return cols


def plot_training_curve(run: str | Path, path: str | Path | None = None, window: int = 50, mark_episode: int | None = None) -> Path:
    """Plot RUN/episodes.csv; `mark_episode` draws where the shipped checkpoint was taken."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run)
    ep = load_episodes(run)
    path = Path(path) if path else run / "training_curve.png"
    x = ep["episode"]
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), dpi=110, sharex=True)
    series = (("return", "episode return (raw, team)"), ("success", f"success rate ({window}-episode mean)"),
              ("fkr", f"FKR ({window}-episode mean)"))
    for ax, (key, label) in zip(axes, series):
        if key == "return":
            ax.plot(x, ep[key], lw=0.3, alpha=0.4, color="tab:blue")
        ax.plot(x, _moving(ep[key], window), lw=1.5, color="tab:blue")
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
        for change in np.flatnonzero(np.diff(ep["stage"]) != 0):
            ax.axvline(x[change + 1], color="tab:red", lw=0.8, ls="--")
    if mark_episode is not None:
        for ax in axes:
            ax.axvline(mark_episode, color="tab:green", lw=1.5)
        axes[1].text(mark_episode, 1.0, " shipped checkpoint", fontsize=7, va="top", color="tab:green")
    for change in np.flatnonzero(np.diff(ep["stage"]) != 0):
        axes[0].text(x[change + 1], axes[0].get_ylim()[1], f" stage {int(ep['stage'][change + 1])}", fontsize=7, va="top", color="tab:red")
    axes[1].set_ylim(-0.05, 1.05)
    axes[2].set_ylim(-0.05, 1.05)
    axes[-1].set_xlabel(f"training episode (updates at end: {int(ep['updates'][-1])}, wall {ep['wall_s'][-1] / 60:.0f} min)")
    fig.suptitle(f"AC-MASAC training: {run.name}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    summary = {"episodes": int(x[-1]), "updates": int(ep["updates"][-1]), "wall_minutes": float(ep["wall_s"][-1] / 60),
               "stage_changes_at_episode": [int(x[c + 1]) for c in np.flatnonzero(np.diff(ep["stage"]) != 0)],
               "final_window_sr": float(ep["success"][-window:].mean()), "final_window_fkr": float(ep["fkr"][-window:].mean())}
    path.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-train-curve", description=__doc__)
    ap.add_argument("run", help="a swarm-train run folder")
    ap.add_argument("--out", help="PNG path (default RUN/training_curve.png)")
    ap.add_argument("--window", type=int, default=50)
    ap.add_argument("--mark-episode", type=int, help="draw a line where the shipped checkpoint was taken")
    args = ap.parse_args(argv)
    print(plot_training_curve(args.run, args.out, args.window, args.mark_episode))
    return 0


if __name__ == "__main__":
    sys.exit(main())

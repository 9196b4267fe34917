"""Training curves from a run folder's episodes.csv: return, success and formation keeping per
episode (moving averages), with the curriculum's stage changes marked; where the log has them, the
episodes flown without the training shield apart and every episode's closest approach of two
vehicles. PNG for people, and the summary as JSON."""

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
    keys = ("episode", "stage", "updates", "success", "fkr", "return", "length", "wall_s")
    cols = {k: np.array([float(r[k]) for r in rows]) for k in keys}
    # added later (policies.train.EPISODE_FIELDS): NaN where a row has none (an older run's rows)
    for k in ("shielded", "min_separation"):
        cols[k] = np.array([float(r[k]) if r.get(k) not in (None, "") else np.nan for r in rows])
    return cols


def _moving_where(x: np.ndarray, keep: np.ndarray, w: int) -> np.ndarray:
    """The trailing mean of x over the last w episodes that `keep` selects, at every episode (NaN before the first)."""
    out = np.full(len(x), np.nan)
    picked = np.flatnonzero(keep)
    if len(picked):
        means = _moving(x[picked], w)
        at = np.searchsorted(picked, np.arange(len(x)), side="right") - 1  # the latest kept episode so far
        out[at >= 0] = means[at[at >= 0]]
    return out


def plot_training_curve(run: str | Path, path: str | Path | None = None, window: int = 50, mark_episode: int | None = None) -> Path:
    """Plot RUN/episodes.csv; `mark_episode` draws where the shipped checkpoint was taken."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run)
    ep = load_episodes(run)
    path = Path(path) if path else run / "training_curve.png"
    x = ep["episode"]
    has_sep = bool(np.isfinite(ep["min_separation"]).any())
    # episodes flown without the training shield inside a run that shields some (a "fading" stage): drawn apart
    alone = ep["shielded"] == 0
    split = bool(alone.any() and (ep["shielded"] == 1).any())
    fig, axes = plt.subplots(4 if has_sep else 3, 1, figsize=(9, 10 if has_sep else 8), dpi=110, sharex=True)
    series = (("return", "episode return (raw, team)"), ("success", f"success rate ({window}-episode mean)"),
              ("fkr", f"FKR ({window}-episode mean)"))
    for ax, (key, label) in zip(axes, series):
        if key == "return":
            ax.plot(x, ep[key], lw=0.3, alpha=0.4, color="tab:blue")
        ax.plot(x, _moving(ep[key], window), lw=1.5, color="tab:blue", label="all episodes")
        if split and key != "return":
            ax.plot(x, _moving_where(ep[key], alone, window), lw=1.2, color="tab:orange",
                    label=f"without the training shield (last {window} of them)")
            ax.legend(fontsize=7, loc="lower right")
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    if has_sep:
        ax = axes[3]
        shielded = ep["shielded"] == 1
        ax.scatter(x[shielded], ep["min_separation"][shielded], s=2, color="tab:gray", label="shielded")
        ax.scatter(x[~shielded], ep["min_separation"][~shielded], s=2, color="tab:orange", label="without the shield")
        from sim.worlds import WorldConfig
        from swarm_bridge.safety import SafetyParams

        d_safe, r_col = SafetyParams().d_safe, WorldConfig().vehicle_collision_radius
        ax.axhline(d_safe, color="tab:green", lw=0.8, ls="--")
        ax.axhline(r_col, color="tab:red", lw=0.8, ls=":")
        ax.set_ylim(0.0, 40.0)  # where the radii are; a pair farther apart than that is no concern
        ax.set_ylabel(f"closest approach of two vehicles, m\n(green: the {d_safe:g} m filter, red: {r_col:g} m collision)",
                      fontsize=8)
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    for ax in axes:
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
    if split:
        last = np.flatnonzero(alone)[-window:]
        summary["final_window_unshielded"] = {"episodes": int(len(last)), "sr": float(ep["success"][last].mean()),
                                              "fkr": float(ep["fkr"][last].mean())}
    path.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    return path


SNAPSHOT_SCORES = "snapshot_scores.jsonl"  # written by scripts/watch_snapshots.py into the run folder


def load_snapshot_scores(run: Path) -> list[dict]:
    """RUN/snapshot_scores.jsonl (scripts/watch_snapshots.py), sorted by update count."""
    path = Path(run) / SNAPSHOT_SCORES
    if not path.exists():
        raise ValueError(f"{path} does not exist: score the run's snapshots with scripts/watch_snapshots.py first")
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return sorted(rows, key=lambda r: r["updates"])


def plot_snapshot_scores(runs: list[str | Path], path: str | Path, mark: tuple[str, int] | None = None) -> Path:
    """Validation SR and FKR of each run's policy snapshots against gradient updates, one line per
    run; `mark` = (run, updates) circles the snapshot that ships."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 6), dpi=110, sharex=True)
    meta = None
    for run in runs:
        rows = load_snapshot_scores(Path(run))
        meta = meta or rows[0]
        u = [r["updates"] for r in rows]
        for ax, key in zip(axes, ("sr", "fkr")):
            ax.plot(u, [r[key] for r in rows], marker="o", ms=3, lw=1, label=Path(run).name)
            if mark and Path(mark[0]).name == Path(run).name:
                hit = [r for r in rows if r["updates"] == mark[1]]
                if hit:
                    ax.plot([mark[1]], [hit[0][key]], "o", ms=11, mfc="none", mec="tab:green", mew=2)
    for ax, key, bar in zip(axes, ("SR", "FKR"), (0.9, 0.8)):
        ax.axhline(bar, color="tab:red", lw=0.8, ls="--")
        ax.set_ylabel(f"validation {key}")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("gradient updates")
    fig.suptitle(f"policy snapshots on {meta['world']}, validation seed {meta['seed']}, {meta['episodes']} episodes each "
                 "(green circle: shipped)", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-train-curve", description=__doc__)
    ap.add_argument("run", help="a swarm-train run folder")
    ap.add_argument("--out", help="PNG path (default RUN/training_curve.png)")
    ap.add_argument("--window", type=int, default=50)
    ap.add_argument("--mark-episode", type=int, help="draw a line where the shipped checkpoint was taken")
    ap.add_argument("--snapshots", nargs="*", metavar="RUN", help="instead: plot these runs' snapshot_scores.jsonl into --out")
    ap.add_argument("--mark-snapshot", nargs=2, metavar=("RUN", "UPDATES"), help="with --snapshots: circle the shipped snapshot")
    args = ap.parse_args(argv)
    if args.snapshots is not None:
        mark = (args.mark_snapshot[0], int(args.mark_snapshot[1])) if args.mark_snapshot else None
        print(plot_snapshot_scores([args.run] + args.snapshots, args.out or Path(args.run) / "snapshot_scores.png", mark))
        return 0
    print(plot_training_curve(args.run, args.out, args.window, args.mark_episode))
    return 0


if __name__ == "__main__":
    sys.exit(main())

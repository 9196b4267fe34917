"""Score a training run's policy snapshots on validation seeds while it trains.

    .venv/bin/python scripts/watch_snapshots.py RUN_DIR [RUN_DIR ...] [--world world5] [--episodes 40]
                                                [--seed 1] [--every 300] [--once]

Each pass scores the newest not-yet-scored snapshot (snaps/policy_u*.pt) of every run, so the
watcher costs a bounded share of a core however often the trainer writes snapshots; older ones it
skipped can be scored afterwards with scripts/select_checkpoint.py. One JSON line per score goes to
RUN_DIR/snapshot_scores.jsonl and to stdout. Validation seed 1 is not the seed reports use (0)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from policies.curves import SNAPSHOT_SCORES, load_snapshot_scores
from policies.selection import score_snapshot


def scored(run: Path) -> set[str]:
    return {r["snapshot"] for r in load_snapshot_scores(run)} if (run / SNAPSHOT_SCORES).exists() else set()


def score_newest(run: Path, world: str, episodes: int, seed: int) -> dict | None:
    done = scored(run)
    fresh = [p for p in sorted((run / "snaps").glob("policy_u*.pt")) if p.name not in done]
    if not fresh:
        return None
    snap = fresh[-1]
    row = score_snapshot(snap, world, episodes, seed)
    with open(run / SNAPSHOT_SCORES, "a") as fh:
        fh.write(json.dumps(row) + "\n")
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--world", default="world5")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--every", type=float, default=300.0, help="seconds between passes")
    ap.add_argument("--once", action="store_true", help="one pass, then exit")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)  # it shares the machine with the trainers it watches
    while True:
        for run in args.runs:
            row = score_newest(run, args.world, args.episodes, args.seed)
            if row:
                print(json.dumps({"run": str(run)} | row), flush=True)
        if args.once:
            return 0
        time.sleep(args.every)


if __name__ == "__main__":
    sys.exit(main())

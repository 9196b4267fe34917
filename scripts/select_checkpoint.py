"""Pick the checkpoint to ship by validation: score candidates on validation seeds (not the test
seeds swarm-eval reports with) and rank them by SR + FKR on the validation worlds.

    .venv/bin/python scripts/select_checkpoint.py RUN_DIR [--worlds world5 world3] [--episodes 40] [--seed 1]

Candidates: every stageN.pt, snaps/*.pt and checkpoint.pt of the run. Prints a table and, last, a JSON line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from policies.evaluate import evaluate, load_policy


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--worlds", nargs="+", default=["world5", "world3"])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1, help="validation seed (the shipped reports use seed 0)")
    ap.add_argument("--candidates", nargs="+", help="checkpoint files (default: the run's stage*.pt, snaps/*.pt, checkpoint.pt)")
    args = ap.parse_args(argv)
    run = Path(args.run)
    cands = [Path(c) for c in args.candidates] if args.candidates else \
        sorted(run.glob("stage*.pt")) + sorted((run / "snaps").glob("*.pt")) + [run / "checkpoint.pt"]
    rows = []
    for c in cands:
        pol = load_policy(c)
        scores = {w: evaluate(pol, w, args.episodes, args.seed, progress=False, record_slots=0)[0] for w in args.worlds}
        score = sum(s["sr"] + s["fkr"] for s in scores.values()) / len(scores)
        row = {"checkpoint": str(c), "score": round(score, 4)} | {f"{w}_sr": s["sr"] for w, s in scores.items()} | \
              {f"{w}_fkr": round(s["fkr"], 3) for w, s in scores.items()}
        rows.append(row)
        print(json.dumps(row), flush=True)
    best = max(rows, key=lambda r: r["score"])
    print(json.dumps({"best": best, "candidates": rows, "validation_seed": args.seed, "episodes": args.episodes}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

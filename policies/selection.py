"""In-run checkpoint selection on validation seeds: the part of `swarm-train` that picks the policy a run produces.

With `run.select_every_updates` = N > 0, every N gradient updates of the last curriculum stage the trainer writes a
policy snapshot, scores it deterministically on `run.select_episodes` episodes of the last stage's world with the
validation seed `run.select_seed` (evaluation seeds are derived from it apart from every training seed, and the
reports use seed 0, never this one), the separation filter off, and keeps the best so far as RUN/best.pt. Best means
the highest SR + FKR, ties broken by the larger median per-episode minimum separation, then by the earlier
snapshot. Every score is one JSON line in RUN/snapshot_scores.jsonl (the format scripts/watch_snapshots.py writes,
so policies.curves plots it); RUN/selection.json names the pick and how it was chosen.

Scoring points are counted in updates, not wall-clock seconds, so a seed gives the same candidates however fast the
machine is and however the run is split by --resume; scoring leaves every random state of the training as it was."""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from policies.curves import SNAPSHOT_SCORES

BEST = "best.pt"
SELECTION = "selection.json"


@dataclass
class SelectionState:
    """What a resume needs: where the next scoring point is and what the best so far scored."""

    next_at: int = 0  # update count of the next scoring point (0: the first point of the last stage is not set yet)
    best_key: tuple[float, float, int] | None = None  # (sr + fkr, median min separation, -updates)
    best_name: str | None = None

    def to_dict(self) -> dict:
        return {"next_at": self.next_at, "best_key": list(self.best_key) if self.best_key else None,
                "best_name": self.best_name}

    @staticmethod
    def from_dict(d: dict | None) -> "SelectionState":
        if not d:
            return SelectionState()
        key = d.get("best_key")
        return SelectionState(int(d.get("next_at", 0)), tuple(key) if key else None, d.get("best_name"))


def score_key(row: dict) -> tuple[float, float, int]:
    """The ranking of one scored snapshot: SR + FKR, then median minimum separation, then the earlier one."""
    return (round(row["sr"] + row["fkr"], 6), float(row["min_sep_median"]), -int(row["updates"]))


def score_snapshot(snapshot: Path, world: str, episodes: int, seed: int) -> dict:
    """One deterministic validation score of a policy snapshot, with every global random state restored after."""
    from policies.evaluate import evaluate, load_policy

    np_state = np.random.get_state()
    with torch.random.fork_rng():
        summary, _ = evaluate(load_policy(snapshot), world, episodes, seed, progress=False, record_slots=0)
    np.random.set_state(np_state)
    return {"snapshot": snapshot.name, "updates": int(snapshot.stem.split("_u")[1]), "world": world, "seed": seed,
            "episodes": episodes, "sr": summary["sr"], "fkr": round(summary["fkr"], 4),
            "causes": summary["collisions_by_cause"],
            "min_sep_median": round(summary["min_separation"]["median"], 2), "time": time.strftime("%H:%M:%S")}


def record(out: Path, state: SelectionState, row: dict, snapshot: Path) -> bool:
    """Append `row` to the run's scores; when it beats the best so far, copy its snapshot to best.pt (atomically)
    and rewrite selection.json. Returns whether it became the best."""
    with open(out / SNAPSHOT_SCORES, "a") as fh:
        fh.write(json.dumps(row) + "\n")
    key = score_key(row)
    if state.best_key is not None and key <= state.best_key:
        return False
    tmp = out / (BEST + ".tmp")
    shutil.copyfile(snapshot, tmp)
    tmp.replace(out / BEST)
    state.best_key, state.best_name = key, snapshot.name
    (out / SELECTION).write_text(json.dumps({
        "best": snapshot.name, "updates": row["updates"], "sr": row["sr"], "fkr": row["fkr"],
        "min_sep_median": row["min_sep_median"], "world": row["world"], "seed": row["seed"],
        "episodes": row["episodes"], "safety": "off",
        "rule": "highest SR + FKR on validation seeds, then larger median minimum separation, then earlier"}, indent=2))
    return True

"""The emulator's ground-truth log (JSON lines: a header, then one record per episode step) read while it grows,
and turned into the arrays sim.metrics.score_trajectory and sim.plotting take.

Row 0 is the step-0 record (the state when the episode clock started, the emulator's counterpart of the simulator's
spawn) and row t the state after step t, which is the layout score_trajectory expects."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.events import OUTCOME_NAMES, RUNNING
from sim.metrics import EpisodeRecord, score_trajectory
from sim.worlds import WorldConfig, build_world

if TYPE_CHECKING:
    from sim.recorder import EpisodeTrajectory


@dataclass
class TruthLog:
    """Incremental reader of one emulator truth log."""

    path: Path
    header: dict[str, Any] | None = None
    steps: list[dict[str, Any]] = field(default_factory=list)
    malformed: int = 0
    _offset: int = 0
    _partial: str = ""

    def poll(self) -> int:
        """Read what was appended since the last call; returns the number of new step records."""
        try:
            with open(self.path, encoding="utf-8") as f:
                f.seek(self._offset)
                chunk = f.read()
                self._offset = f.tell()
        except FileNotFoundError:
            return 0
        text = self._partial + chunk
        lines = text.split("\n")
        self._partial = lines.pop()  # an unfinished last line waits for its end
        new = 0
        for line in lines:
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                self.malformed += 1
                continue
            if rec.get("type") == "header":
                self.header = rec
            elif rec.get("type") == "step":
                self.steps.append(rec)
                new += 1
        return new

    @property
    def outcome(self) -> int:
        return int(self.steps[-1]["outcome"]) if self.steps else RUNNING

    @property
    def finished(self) -> bool:
        return self.outcome != RUNNING

    def arrays(self) -> dict[str, np.ndarray]:
        """leader (T+1, 4), followers (T+1, F, 4), obstacles (T+1, O, 2), goal (2,), as score_trajectory takes them."""
        steps = self.steps
        if not steps:
            raise ValueError(f"{self.path}: no step records (did the episode start?)")
        if len(steps) == 1:  # ended on its first evaluation: score it as one step that changed nothing
            steps = steps * 2
        veh = np.array([[[v["x"], v["y"], v["v"], v["psi"]] for v in s["vehicles"]] for s in steps], dtype=np.float64)
        n_obs = len(steps[0]["obstacles"])
        obstacles = np.array([s["obstacles"] for s in steps], dtype=np.float64).reshape(len(steps), n_obs, 2)
        return {"leader": veh[:, 0], "followers": veh[:, 1:], "follower_mask": np.ones(veh.shape[1] - 1, bool),
                "goal": np.asarray(steps[0]["goal"], dtype=np.float64), "obstacles": obstacles}

    def world(self) -> WorldConfig | None:
        """The world the emulator flew, from the header's `world_config`; None without one (an older log)."""
        doc = (self.header or {}).get("world_config")
        return build_world(doc, source=f"{self.path} (header)") if isinstance(doc, dict) else None

    def score(self, seed: int = -1, world: WorldConfig | None = None) -> EpisodeRecord:
        """The episode's record, scored exactly as the simulator accounts for it (sim.metrics.score_trajectory)
        under the world it flew in: `world`, else the header's, else the default world."""
        world = world if world is not None else self.world()
        a = self.arrays()
        outcome = OUTCOME_NAMES[self.outcome] if self.finished else None  # None: derive (TRUNCATED if still running)
        return score_trajectory(a["leader"], a["followers"], a["follower_mask"], a["goal"], a["obstacles"],
                                outcome=outcome, seed=seed, world=world)

    def trajectory(self, record: EpisodeRecord, world: str) -> EpisodeTrajectory:
        """An EpisodeTrajectory for sim.plotting.plot_episode."""
        from sim.recorder import EpisodeTrajectory  # sim.recorder pulls in the env; only needed for pictures

        a = self.arrays()
        return EpisodeTrajectory(leader=a["leader"], followers=a["followers"], follower_mask=a["follower_mask"],
                                 goal=a["goal"], obstacles=a["obstacles"],
                                 obstacle_mask=np.ones(a["obstacles"].shape[1], bool), outcome=record.outcome,
                                 seed=record.seed, world=world)

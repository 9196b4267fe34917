"""Recording the ground truth of chosen slots of a BatchedSwarmEnv, one trajectory per episode.

The recorder only reads the env (ground_truth() and the step's info); it works with auto-reset
too, because the env hands over a finished episode's last state in info["final_state"]."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from sim.env import BatchedSwarmEnv, StepResult
from sim.events import OUTCOME_NAMES, RUNNING
from sim.metrics import EpisodeRecord, score_trajectory
from sim.worlds import WorldConfig


@dataclass
class EpisodeTrajectory:
    """Ground truth of one episode: row 0 is the spawn, row t the state after step t."""

    leader: np.ndarray  # (T + 1, 4) x, y, v, psi
    followers: np.ndarray  # (T + 1, F, 4), padded to the world's max
    follower_mask: np.ndarray  # (F,) bool
    goal: np.ndarray  # (2,)
    obstacles: np.ndarray  # (T + 1, O, 2) centres
    obstacle_mask: np.ndarray  # (O,) bool
    outcome: int = RUNNING  # code of sim.events.OUTCOME_NAMES; RUNNING while unfinished
    seed: int = -1  # episode seed
    slot: int = -1
    world: str = ""
    world_config: WorldConfig | None = None  # the scoring options; None: the default world's
    episode_stats: dict[str, float] = field(default_factory=dict)  # the env's own info["episode"] entry

    @property
    def steps(self) -> int:
        return self.leader.shape[0] - 1

    @property
    def outcome_name(self) -> str:
        return OUTCOME_NAMES[self.outcome]

    def score(self) -> EpisodeRecord:
        """This episode's metrics, computed from the trajectory (sim.metrics.score_trajectory)."""
        rec = score_trajectory(self.leader, self.followers, self.follower_mask, self.goal, self.obstacles,
                               outcome=self.outcome if self.outcome != RUNNING else None,
                               obstacle_mask=self.obstacle_mask, seed=self.seed, world=self.world_config)
        return EpisodeRecord(**(rec.__dict__ | {"slot": self.slot}))

    def to_json(self, path: str | Path) -> None:
        """Write the trajectory as JSON (lists of floats; active vehicles and obstacles only)."""
        fm, om = self.follower_mask, self.obstacle_mask
        doc = {"world": self.world, "seed": self.seed, "slot": self.slot, "outcome": self.outcome_name,
               "steps": self.steps, "goal": self.goal.tolist(), "leader": self.leader.tolist(),
               "followers": self.followers[:, fm].tolist(), "obstacles": self.obstacles[:, om].tolist(),
               "episode_stats": self.episode_stats}
        Path(path).write_text(json.dumps(doc))


class TrajectoryRecorder:
    """Records every episode of the chosen slots: call `begin()` after `env.reset()` and
    `record(result)` after every `env.step()`. Finished episodes land in `episodes`."""

    def __init__(self, env: BatchedSwarmEnv, slots: Iterable[int] = (0,), max_episodes: int | None = None) -> None:
        self.env = env
        self.slots = [int(s) for s in slots]
        bad = [s for s in self.slots if not 0 <= s < env.num_envs]
        if bad:
            raise ValueError(f"slots {bad} out of range for an env of {env.num_envs} slots")
        self.max_episodes = max_episodes
        self.episodes: list[EpisodeTrajectory] = []
        self._open: dict[int, dict[str, Any]] = {}

    @property
    def full(self) -> bool:
        return self.max_episodes is not None and len(self.episodes) >= self.max_episodes

    def begin(self) -> None:
        """Open a trajectory for each slot at its current (freshly reset) state."""
        gt = self.env.ground_truth()
        for s in self.slots:
            self._open_slot(s, gt)

    def record(self, result: StepResult) -> list[EpisodeTrajectory]:
        """Append the post-step state of each slot; close the episodes that ended. Returns those."""
        info = result.info
        done = info["done"]
        final = info.get("final_state")  # present when the env auto-reset some slots
        gt = self.env.ground_truth()
        closed = []
        for s in self.slots:
            if s not in self._open:
                continue  # a finished episode of an env without auto-reset, or recorder full
            src = final if (final is not None and done[s]) else gt
            tr = self._open[s]
            tr["leader"].append(src["leader"][s].copy())
            tr["followers"].append(src["followers"][s].copy())
            tr["obstacles"].append(src["obstacles"][s].copy())
            if done[s]:
                stats = {k: np.asarray(v)[s].item() for k, v in info["episode"].items()} if "episode" in info else {}
                closed.append(self._close(s, int(info["outcome"][s]), stats))
                if self.env.autoreset and not self.full:
                    self._open_slot(s, gt)
        return closed

    # -- internals --------------------------------------------------------------------------
    def _open_slot(self, s: int, gt: dict[str, np.ndarray]) -> None:
        self._open[s] = {"leader": [gt["leader"][s].copy()], "followers": [gt["followers"][s].copy()],
                         "obstacles": [gt["obstacles"][s].copy()], "goal": gt["goal"][s].copy(),
                         "follower_mask": gt["follower_mask"][s].copy(), "obstacle_mask": gt["obstacle_mask"][s].copy(),
                         "seed": int(self.env.episode_seed[s])}

    def _close(self, s: int, outcome: int, stats: dict[str, float]) -> EpisodeTrajectory:
        tr = self._open.pop(s)
        ep = EpisodeTrajectory(
            leader=np.stack(tr["leader"]), followers=np.stack(tr["followers"]), follower_mask=tr["follower_mask"],
            goal=tr["goal"], obstacles=np.stack(tr["obstacles"]), obstacle_mask=tr["obstacle_mask"],
            outcome=outcome, seed=tr["seed"], slot=s, world=self.env.world.name, world_config=self.env.world, episode_stats=stats)
        if not self.full:
            self.episodes.append(ep)
        return ep

"""Per-episode scoring, in one place: a step's events and rewards under a world, and the running totals
of an episode (returns, formation steps, closest approach, path length) that become its metrics.

Every scorer of an episode uses this module and nothing else: `BatchedSwarmEnv.step` (E episodes at
once), `sim.metrics.score_trajectory` (a logged trajectory folded step by step, so the recorder and the
SITL truth log score exactly as training accounts), and the emulator's episode clock. Each takes the
whole world config, so a scoring option of the world (the leader's speed-match reward, the vehicle
collision and separation radii) cannot be dropped by one of them. The totals add one step at a time in
step order; that order is what makes a trajectory scored afterwards equal the env's totals to the bit."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.events import StepEvents, step_events
from sim.rewards import follower_reward, leader_reward
from sim.worlds import WorldConfig


@dataclass(frozen=True)
class StepScore:
    """What one step contributes: its events and both rewards (arrays lead with the batch shape)."""

    events: StepEvents
    reward_leader: np.ndarray  # (...,)
    reward_followers: np.ndarray  # (..., F), 0 where masked


def score_step(world: WorldConfig, leader: np.ndarray, followers: np.ndarray, follower_mask: np.ndarray, goal: np.ndarray,
               obstacles: np.ndarray, obstacle_mask: np.ndarray, prev_leader: np.ndarray | None = None,
               prev_followers: np.ndarray | None = None, d_obs: np.ndarray | None = None) -> StepScore:
    """Events (sim.events.step_events) and rewards (sim.rewards) of the state after a step, under `world`.

    Shapes as step_events takes them; `prev_*` are the states before the step, `d_obs` each vehicle's
    nearest-obstacle distance when the caller has it already."""
    ev = step_events(leader, followers, follower_mask, goal, obstacles, obstacle_mask, d_obs,
                     prev_leader=prev_leader, prev_followers=prev_followers,
                     vehicle_collision_radius=world.vehicle_collision_radius, separation_radius=world.separation_radius)
    return StepScore(ev, leader_reward(leader, followers, follower_mask, ev, world.leader_speed_match),
                     follower_reward(leader, followers, follower_mask, ev))


class EpisodeTotals:
    """Running totals of E episodes (one slot each), padded to F followers.

    The arrays (`state_dict`) are what an env checkpoint stores; their names and shapes are part of
    the checkpoint format (a resumed run reloads them), so they must not change."""

    KEYS = ("return_leader", "return_followers", "formation_steps", "follower_formation_steps", "min_separation", "path_length")

    def __init__(self, num_envs: int, max_followers: int) -> None:
        E, F = int(num_envs), int(max_followers)
        self.arrays: dict[str, np.ndarray] = {
            "return_leader": np.zeros(E), "return_followers": np.zeros((E, F)), "formation_steps": np.zeros(E),
            "follower_formation_steps": np.zeros((E, F)), "min_separation": np.full(E, np.inf), "path_length": np.zeros(E)}

    def restart(self, idx: np.ndarray | slice) -> None:
        """Zero the totals of the slots `idx` (their episodes start)."""
        for k, v in self.arrays.items():
            v[idx] = np.inf if k == "min_separation" else 0.0

    def add(self, score: StepScore, follower_mask: np.ndarray, prev_leader: np.ndarray, leader: np.ndarray) -> np.ndarray:
        """Add one step of every slot: `score` of the state after it, the leader's state (E, 4) before and
        after it. Returns whether all followers of each slot were in formation (E,)."""
        a, ev = self.arrays, score.events
        a["path_length"] += np.hypot(leader[:, 0] - prev_leader[:, 0], leader[:, 1] - prev_leader[:, 1])
        a["return_leader"] += score.reward_leader
        a["return_followers"] += score.reward_followers
        all_in = ev.in_formation.all(axis=-1)
        a["formation_steps"] += all_in
        a["follower_formation_steps"] += ev.in_formation & follower_mask
        a["min_separation"] = np.minimum(a["min_separation"], ev.min_pair_distance)
        return all_in

    def summary(self, length: np.ndarray, follower_mask: np.ndarray) -> dict[str, np.ndarray]:
        """The metrics of every slot's episode so far, after `length` (E,) steps (float arrays, copies):
        returns (the followers' the mean over active followers, and the total), FKR (all followers in
        formation) and FKR per follower, closest approach, leader path length."""
        a = self.arrays
        n_f = np.maximum(np.asarray(follower_mask).sum(-1), 1)
        return {"return_leader": a["return_leader"].copy(), "return_followers": a["return_followers"].sum(-1) / n_f,
                "return_total": a["return_leader"] + a["return_followers"].sum(-1),
                "fkr": a["formation_steps"] / length,
                "fkr_per_follower": (a["follower_formation_steps"].sum(-1) / n_f) / length,
                "min_separation": a["min_separation"].copy(), "path_length": a["path_length"].copy()}

    def state_dict(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self.arrays.items()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        missing = sorted(set(self.KEYS) - set(state))
        if missing:
            raise ValueError(f"episode totals lack {missing}")
        for k in self.KEYS:
            if np.shape(state[k]) != self.arrays[k].shape:
                raise ValueError(f"episode totals '{k}' have shape {np.shape(state[k])}, expected {self.arrays[k].shape}")
        self.arrays = {k: np.array(state[k], dtype=np.float64) for k in self.KEYS}


def fold_trajectory(world: WorldConfig, leader: np.ndarray, followers: np.ndarray, follower_mask: np.ndarray, goal: np.ndarray,
                    obstacles: np.ndarray, obstacle_mask: np.ndarray) -> tuple[StepScore, dict[str, float]]:
    """Score a whole trajectory: rows 0..T of leader (T + 1, 4), followers (T + 1, F, 4), goal (T + 1, 2) and
    obstacles (T + 1, O, 2), row 0 the spawn. The events and rewards of the T post-step rows are computed in
    one batch, then added to one slot's totals step by step, as the env adds them. Returns the per-step
    scores (leading axis T) and the summary as floats."""
    T = leader.shape[0] - 1
    fm = np.asarray(follower_mask, dtype=bool)
    fm_t = np.broadcast_to(fm, (T, fm.size))
    om_t = np.broadcast_to(np.asarray(obstacle_mask, dtype=bool), (T, obstacles.shape[1]))
    s = score_step(world, leader[1:], followers[1:], fm_t, goal[1:], obstacles[1:], om_t,
                   prev_leader=leader[:-1], prev_followers=followers[:-1])
    totals = EpisodeTotals(1, fm.size)
    for t in range(T):
        row = StepScore(_row(s.events, t), s.reward_leader[t:t + 1], s.reward_followers[t:t + 1])
        totals.add(row, fm[None], leader[t:t + 1], leader[t + 1:t + 2])
    summary = totals.summary(np.array([float(T)]), fm[None])
    return s, {k: float(v[0]) for k, v in summary.items()}


def _row(ev: StepEvents, t: int) -> StepEvents:
    """Step t of events evaluated over a time axis, as a batch of one."""
    return StepEvents(**{k: np.asarray(getattr(ev, k))[t:t + 1] for k in ev.__dataclass_fields__})

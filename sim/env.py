"""The batched AC-MASAC environment: E independent episodes stepped together in numpy.

No Python loop over vehicles or episodes in `step`; follower and obstacle counts are padded to
the world's maxima with masks; every episode draws its spawn and noise from its own seed, so a
batch is exactly E single episodes side by side. Finished episodes auto-reset (same-step: the
returned observation is the new episode's first, the last one is in `info["final_obs_*"]`).
Resets are prepared ahead: each slot's next episode (spawn and first observation) is drawn in one
batched call for many slots, which is what keeps small-E throughput up; results are unchanged."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sim import rng
from sim.contract import (
    FOLLOWER, LEADER, follower_observation, leader_observation, nearest_obstacle_distance, obstacle_geometry, scale_action,
    sensor_reading, step_dynamics,
)
from sim.events import TRUNCATED
from sim.scenario import Scenario, move_obstacles, spawn
from sim.scoring import EpisodeTotals, score_step
from sim.worlds import WorldConfig, load_world

_NOISE_STREAM = 7  # rng stream id of observation noise (spawns use others, see sim.scenario)


@dataclass
class StepResult:
    """What `BatchedSwarmEnv.step` returns; arrays lead with E."""

    obs_leader: np.ndarray  # (E, D)
    obs_followers: np.ndarray  # (E, F, D), zeros where masked
    follower_mask: np.ndarray  # (E, F) bool
    reward_leader: np.ndarray  # (E,)
    reward_followers: np.ndarray  # (E, F)
    terminated: np.ndarray  # (E,) bool
    truncated: np.ndarray  # (E,) bool
    info: dict[str, Any]


class BatchedSwarmEnv:
    """E episodes of one world. Actions are normalised, shape (E, 1 + F, 2), slot 0 the leader."""

    def __init__(self, world: str | WorldConfig = "world5", num_envs: int = 1, autoreset: bool = True, **overrides: Any) -> None:
        self.world = load_world(world, **overrides)
        self.num_envs = int(num_envs)
        self.autoreset = autoreset
        self.max_followers = self.world.max_followers
        self.obs_dim = self.world.obs_dim
        self.roles = np.array([LEADER] + [FOLLOWER] * self.max_followers)
        E, F, O = self.num_envs, self.max_followers, self.world.max_obstacles
        self.leader = np.zeros((E, 4))
        self.followers = np.zeros((E, F, 4))
        self.follower_mask = np.zeros((E, F), bool)
        self.goal = np.zeros((E, 2))
        self.obstacles = np.zeros((E, O, 2))
        self.obstacle_vel = np.zeros((E, O, 2))
        self.obstacle_mask = np.zeros((E, O), bool)
        self.t = np.zeros(E, np.int64)
        self.slot_seed = np.zeros(E, np.uint64)
        self.episode_index = np.zeros(E, np.uint64)
        self.episode_seed = np.zeros(E, np.uint64)
        self.totals = EpisodeTotals(E, F)  # the running totals of every slot's episode (sim.scoring)
        # Each slot's next episode, drawn ahead (see _start); valid where _next_ok.
        # Masks change only when episodes start; cache what the step would otherwise rebuild.
        self._all_followers = self._all_obstacles = False
        self._next_ok = np.zeros(E, bool)
        self._next_index = np.zeros(E, np.uint64)
        self._next: dict[str, np.ndarray] = {}
        self._first_obs_leader = np.zeros((E, self.obs_dim))
        self._first_obs_followers = np.zeros((E, F, self.obs_dim))

    # -- episodes ---------------------------------------------------------------------------
    def reset(self, seed: int | None = None, seeds: np.ndarray | None = None,
              episode_index: int | np.ndarray = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start every slot anew. `seeds` gives each slot its seed; an int `seed` derives them.

        `episode_index` (default 0) starts each slot at that episode of its seed: episode k is
        the one the slot's k-th auto-reset would start. Returns (obs_leader, obs_followers, follower_mask)."""
        if seeds is None:
            base = np.random.SeedSequence().entropy % (1 << 63) if seed is None else seed
            seeds = rng.derive_seed(np.uint64(base), np.arange(self.num_envs, dtype=np.uint64))
        seeds = np.asarray(seeds, dtype=np.uint64).reshape(-1)
        if seeds.shape != (self.num_envs,):
            raise ValueError(f"seeds must have shape ({self.num_envs},), got {seeds.shape}")
        self.slot_seed = seeds.copy()
        self.episode_index = np.zeros(self.num_envs, np.uint64) + np.asarray(episode_index, dtype=np.uint64)
        self._next_ok[:] = False
        self._start(np.ones(self.num_envs, bool), prepare_next=False)
        return self._observe()

    _EPISODE_KEYS = ("leader", "followers", "follower_mask", "goal", "obstacles", "obstacle_vel", "obstacle_mask", "episode_seed")

    def _draw(self, slots: np.ndarray, episode_index: np.ndarray) -> dict[str, np.ndarray]:
        """Spawn, episode seed and first observation of the given (slot, episode index) pairs."""
        seeds = rng.derive_seed(self.slot_seed[slots], episode_index)
        sc = spawn(self.world, seeds)
        ep = {k: getattr(sc, k) for k in Scenario.__dataclass_fields__} | {"episode_seed": seeds}
        ep["first_obs_leader"], ep["first_obs_followers"], _ = self._observe_arrays(
            ep["leader"], ep["followers"], ep["follower_mask"], ep["goal"], ep["obstacles"], ep["obstacle_mask"],
            seeds, np.zeros(len(seeds), np.int64))
        return ep

    def _start(self, which: np.ndarray, prepare_next: bool = True) -> None:
        """(Re)spawn the selected slots with the seed of their current episode index.

        A spawn call costs far more in fixed numpy overhead than per episode, and under auto-reset
        a few slots finish on most steps. So a slot whose next episode was drawn ahead takes it,
        and when some finishing slot has none ready, one call draws its episode together with the
        next episode of every slot that lacks one. Episodes are pure functions of (slot seed,
        episode index), so drawing early changes nothing."""
        idx = np.flatnonzero(which)
        if idx.size == 0:
            return
        ready = self._next_ok[idx] & (self._next_index[idx] == self.episode_index[idx])
        take, late = idx[ready], idx[~ready]
        self._next_ok[take] = False
        if take.size:
            self._install(take, {k: v[take] for k, v in self._next.items()})
        if late.size:
            ahead = np.flatnonzero(~self._next_ok) if prepare_next else np.zeros(0, np.int64)
            slots = np.concatenate([late, ahead])
            index = np.concatenate([self.episode_index[late], self.episode_index[ahead] + np.uint64(1)])
            ep = self._draw(slots, index)
            self._install(late, {k: v[:late.size] for k, v in ep.items()})
            if ahead.size:
                if not self._next:
                    self._next = {k: np.zeros((self.num_envs,) + v.shape[1:], v.dtype) for k, v in ep.items()}
                for k, v in ep.items():
                    self._next[k][ahead] = v[late.size:]
                self._next_ok[ahead] = True
                self._next_index[ahead] = index[late.size:]
        self.t[idx] = 0
        self.totals.restart(idx)

    def _install(self, idx: np.ndarray, ep: dict[str, np.ndarray]) -> None:
        """Make the drawn episodes `ep` the current ones of slots idx."""
        self.leader[idx], self.followers[idx], self.follower_mask[idx] = ep["leader"], ep["followers"], ep["follower_mask"]
        self.goal[idx], self.obstacles[idx] = ep["goal"], ep["obstacles"]
        self.obstacle_vel[idx], self.obstacle_mask[idx] = ep["obstacle_vel"], ep["obstacle_mask"]
        self.episode_seed[idx] = ep["episode_seed"]
        self._first_obs_leader[idx] = ep["first_obs_leader"]
        self._first_obs_followers[idx] = ep["first_obs_followers"]
        self._all_followers = bool(self.follower_mask.all())
        self._all_obstacles = bool(self.obstacle_mask.all())

    # -- observations -----------------------------------------------------------------------
    def _geometry(self, idx: np.ndarray | slice = slice(None)) -> tuple[np.ndarray, np.ndarray | float]:
        """True (distance, bearing) of every vehicle's nearest obstacle, (n, 1 + F) each."""
        mask = self.obstacle_mask if isinstance(idx, slice) and idx == slice(None) else self.obstacle_mask[idx]
        return self._geometry_arrays(self.leader[idx], self.followers[idx], self.obstacles[idx], mask)

    def _geometry_arrays(self, leader, followers, obstacles, obstacle_mask) -> tuple[np.ndarray, np.ndarray | float]:
        both = np.concatenate([leader[:, None], followers], axis=1)
        if self._all_obstacles and obstacle_mask is self.obstacle_mask:
            obstacle_mask = None  # every obstacle active: masking would change nothing
        mask = None if obstacle_mask is None else obstacle_mask[:, None]
        if self.world.observation_profile == "extended":
            return obstacle_geometry(both, obstacles[:, None], mask)
        # the paper profile never reads the bearing: skip the argmin and gathers (same distances)
        return nearest_obstacle_distance(both[..., :2], obstacles[:, None], mask), 0.0

    def _observe(self, geometry: tuple[np.ndarray, np.ndarray] | None = None, idx: np.ndarray | slice = slice(None)):
        """(z_L, z_F, follower_mask) of the selected slots, from their true state plus noise."""
        return self._observe_arrays(self.leader[idx], self.followers[idx], self.follower_mask[idx], self.goal[idx],
                                    self.obstacles[idx], self.obstacle_mask[idx], self.episode_seed[idx], self.t[idx], geometry)

    def _observe_arrays(self, lead, followers, fm, goal, obstacles, obstacle_mask, episode_seed, t, geometry=None,
                        noisy: bool = True):
        dist, bearing = self._geometry_arrays(lead, followers, obstacles, obstacle_mask) if geometry is None else geometry
        rng_all, brg_all = sensor_reading(dist, bearing)
        F, D = self.max_followers, self.obs_dim
        prof = self.world.observation_profile
        noise = None
        if noisy and self.world.noise_std > 0:
            counter = t.astype(np.uint64) * np.uint64(16) + np.uint64(_NOISE_STREAM)
            noise = rng.normal(episode_seed, counter, (1 + F) * D).reshape(-1, 1 + F, D) * self.world.noise_std
        brg_l, brg_f = (brg_all[:, 0], brg_all[:, 1:]) if np.ndim(brg_all) else (brg_all, brg_all)
        z_l = leader_observation(lead, goal, rng_all[:, 0], brg_l, prof, None if noise is None else noise[:, 0])
        z_f = follower_observation(followers, lead[:, None], rng_all[:, 1:], brg_f, prof,
                                   None if noise is None else noise[:, 1:])
        z_f *= fm[..., None]
        return z_l, z_f, fm.copy()

    # -- stepping ---------------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> StepResult:
        actions = np.asarray(actions, dtype=np.float64)
        E, F = self.num_envs, self.max_followers
        if actions.shape != (E, 1 + F, 2):
            raise ValueError(f"actions must have shape ({E}, {1 + F}, 2) (leader first, padded followers), got {actions.shape}")
        if not np.isfinite(actions).all():
            raise ValueError("actions contain NaN or inf")
        both = np.concatenate([self.leader[:, None], self.followers], axis=1)
        new = step_dynamics(both, scale_action(actions, self.roles), self.roles)
        if not self._all_followers:
            new[:, 1:] = np.where(self.follower_mask[..., None], new[:, 1:], self.followers)  # padding never moves
        self.leader, self.followers = new[:, 0], new[:, 1:]
        self.obstacles, self.obstacle_vel = move_obstacles(self.world, self.obstacles, self.obstacle_vel)
        self.t += 1

        geometry = self._geometry()
        score = score_step(self.world, self.leader, self.followers, self.follower_mask, self.goal, self.obstacles,
                           self.obstacle_mask, prev_leader=both[:, 0], prev_followers=both[:, 1:], d_obs=geometry[0])
        ev, r_l, r_f = score.events, score.reward_leader, score.reward_followers
        terminated = ev.terminated
        truncated = (self.t >= self.world.episode_steps) & ~terminated
        outcome = np.where(truncated, TRUNCATED, ev.outcome)
        all_in = self.totals.add(score, self.follower_mask, both[:, 0], self.leader)

        final_l, final_f, _ = self._observe(geometry)
        done = terminated | truncated
        info: dict[str, Any] = {
            "final_obs_leader": final_l, "final_obs_followers": final_f, "done": done, "outcome": outcome,
            "in_formation": all_in, "d_goal": ev.d_goal, "episode_seed": self.episode_seed.copy(),
            "min_pair_distance": ev.min_pair_distance,  # this step's closest approach of any two vehicles (inf: no pair)
        }
        if done.any():
            length = self.t.astype(np.float64)
            info["episode"] = {
                "done": done, "outcome": outcome.copy(), "length": length.copy(), "success": outcome == 1,
                **self.totals.summary(length, self.follower_mask), "seed": self.episode_seed.copy(),
            }
        z_l, z_f, fm = final_l, final_f, self.follower_mask.copy()
        if self.autoreset and done.any():
            # the reset below overwrites the finished episodes' last state: keep it for recorders
            info["final_state"] = {"leader": self.leader.copy(), "followers": self.followers.copy(),
                                   "obstacles": self.obstacles.copy(), "t": self.t.copy()}
            self.episode_index[done] += np.uint64(1)
            self._start(done)
            idx = np.flatnonzero(done)
            z_l, z_f, fm = z_l.copy(), z_f.copy(), self.follower_mask.copy()
            z_l[idx], z_f[idx] = self._first_obs_leader[idx], self._first_obs_followers[idx]
        return StepResult(z_l, z_f, fm, r_l, r_f, terminated, truncated, info)

    # -- ground truth -----------------------------------------------------------------------
    def true_observation(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(z_L, z_F, follower_mask) of every slot as the vehicles would read them without noise: what a
        privileged teacher labels from (policies.distill). Draws nothing, so the episodes are unchanged."""
        return self._observe_arrays(self.leader, self.followers, self.follower_mask, self.goal, self.obstacles,
                                    self.obstacle_mask, self.episode_seed, self.t, noisy=False)

    def ground_truth(self) -> dict[str, np.ndarray]:
        """Noise-free state of every slot (copies)."""
        return {"leader": self.leader.copy(), "followers": self.followers.copy(), "follower_mask": self.follower_mask.copy(),
                "goal": self.goal.copy(), "obstacles": self.obstacles.copy(), "obstacle_mask": self.obstacle_mask.copy(),
                "t": self.t.copy()}

    # -- persistence (training resumes mid-episode exactly) -------------------------------------
    _STATE_KEYS = ("leader", "followers", "follower_mask", "goal", "obstacles", "obstacle_vel", "obstacle_mask",
                   "t", "slot_seed", "episode_index", "episode_seed")

    def state_dict(self) -> dict[str, Any]:
        """Every array that defines where the batch stands, copied."""
        # "_acc": the episode totals' arrays under the key checkpoints have always used
        return {k: getattr(self, k).copy() for k in self._STATE_KEYS} | {"_acc": self.totals.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for k in self._STATE_KEYS:
            if state[k].shape != getattr(self, k).shape:
                raise ValueError(f"env state '{k}' has shape {state[k].shape}, expected {getattr(self, k).shape}")
            setattr(self, k, state[k].copy())
        self.totals.load_state_dict(state["_acc"])
        # derived caches: recomputed, and episodes drawn ahead are dropped (they are redrawn
        # identically from (slot seed, episode index) when needed)
        self._all_followers = bool(self.follower_mask.all())
        self._all_obstacles = bool(self.obstacle_mask.all())
        self._next_ok[:] = False

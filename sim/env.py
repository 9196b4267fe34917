"""The batched AC-MASAC environment: E independent episodes stepped together in numpy.

No Python loop over vehicles or episodes in `step`; follower and obstacle counts are padded to
the world's maxima with masks; every episode draws its spawn and noise from its own seed, so a
batch is exactly E single episodes side by side. Finished episodes auto-reset (same-step: the
returned observation is the new episode's first, the last one is in `info["final_obs_*"]`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sim import rng
from sim.contract import FOLLOWER, LEADER, follower_observation, leader_observation, obstacle_geometry, scale_action, sensor_reading, step_dynamics
from sim.events import RUNNING, TRUNCATED, step_events
from sim.rewards import follower_reward, leader_reward
from sim.scenario import move_obstacles, spawn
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
        self._acc: dict[str, np.ndarray] = {}
        self._pairs = np.triu_indices(1 + F, k=1)  # vehicle pairs for the minimum separation
        self._vehicle_mask = np.ones((E, 1 + F), bool)

    # -- episodes ---------------------------------------------------------------------------
    def reset(self, seed: int | None = None, seeds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start every slot anew. `seeds` gives each slot its seed; an int `seed` derives them.

        Returns (obs_leader, obs_followers, follower_mask)."""
        if seeds is None:
            base = np.random.SeedSequence().entropy % (1 << 63) if seed is None else seed
            seeds = rng.derive_seed(np.uint64(base), np.arange(self.num_envs, dtype=np.uint64))
        seeds = np.asarray(seeds, dtype=np.uint64).reshape(-1)
        if seeds.shape != (self.num_envs,):
            raise ValueError(f"seeds must have shape ({self.num_envs},), got {seeds.shape}")
        self.slot_seed = seeds.copy()
        self.episode_index = np.zeros(self.num_envs, np.uint64)
        self._start(np.ones(self.num_envs, bool))
        return self._observe()

    def _start(self, which: np.ndarray) -> None:
        """(Re)spawn the selected slots with the seed of their current episode index."""
        idx = np.flatnonzero(which)
        if idx.size == 0:
            return
        self.episode_seed[idx] = rng.derive_seed(self.slot_seed[idx], self.episode_index[idx])
        sc = spawn(self.world, self.episode_seed[idx])
        self.leader[idx], self.followers[idx], self.follower_mask[idx] = sc.leader, sc.followers, sc.follower_mask
        self.goal[idx], self.obstacles[idx] = sc.goal, sc.obstacles
        self.obstacle_vel[idx], self.obstacle_mask[idx] = sc.obstacle_vel, sc.obstacle_mask
        self.t[idx] = 0
        self._vehicle_mask[idx, 1:] = sc.follower_mask
        E, F = self.num_envs, self.max_followers
        if not self._acc:
            self._acc = {"return_leader": np.zeros(E), "return_followers": np.zeros((E, F)),
                         "formation_steps": np.zeros(E), "follower_formation_steps": np.zeros((E, F)),
                         "min_separation": np.full(E, np.inf), "path_length": np.zeros(E)}
        for k, v in self._acc.items():
            v[idx] = np.inf if k == "min_separation" else 0.0

    # -- observations -----------------------------------------------------------------------
    def _geometry(self, idx: np.ndarray | slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """True (distance, bearing) of every vehicle's nearest obstacle, (n, 1 + F) each."""
        both = np.concatenate([self.leader[idx, None], self.followers[idx]], axis=1)
        return obstacle_geometry(both, self.obstacles[idx, None], self.obstacle_mask[idx, None])

    def _observe(self, geometry: tuple[np.ndarray, np.ndarray] | None = None, idx: np.ndarray | slice = slice(None)):
        """(z_L, z_F, follower_mask) of the selected slots, from their true state plus noise."""
        dist, bearing = self._geometry(idx) if geometry is None else geometry
        rng_all, brg_all = sensor_reading(dist, bearing)
        F, D = self.max_followers, self.obs_dim
        prof = self.world.observation_profile
        noise = None
        if self.world.noise_std > 0:
            t = self.t[idx].astype(np.uint64)
            noise = rng.normal(self.episode_seed[idx], t * np.uint64(16) + np.uint64(_NOISE_STREAM), (1 + F) * D)
            noise = noise.reshape(-1, 1 + F, D) * self.world.noise_std
        lead = self.leader[idx]
        z_l = leader_observation(lead, self.goal[idx], rng_all[:, 0], brg_all[:, 0], prof, None if noise is None else noise[:, 0])
        z_f = follower_observation(self.followers[idx], lead[:, None], rng_all[:, 1:], brg_all[:, 1:], prof,
                                   None if noise is None else noise[:, 1:])
        fm = self.follower_mask[idx]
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
        new[:, 1:] = np.where(self.follower_mask[..., None], new[:, 1:], self.followers)  # padding never moves
        self._acc["path_length"] += np.hypot(new[:, 0, 0] - both[:, 0, 0], new[:, 0, 1] - both[:, 0, 1])
        self.leader, self.followers = new[:, 0], new[:, 1:]
        self.obstacles, self.obstacle_vel = move_obstacles(self.world, self.obstacles, self.obstacle_vel)
        self.t += 1

        geometry = self._geometry()
        ev = step_events(self.leader, self.followers, self.follower_mask, self.goal, self.obstacles, self.obstacle_mask, geometry[0])
        r_l = leader_reward(self.leader, self.followers, self.follower_mask, ev)
        r_f = follower_reward(self.leader, self.followers, self.follower_mask, ev)
        terminated = ev.terminated
        truncated = (self.t >= self.world.episode_steps) & ~terminated
        outcome = np.where(truncated, TRUNCATED, ev.outcome)

        acc = self._acc
        acc["return_leader"] += r_l
        acc["return_followers"] += r_f
        all_in = ev.in_formation.all(axis=-1)
        acc["formation_steps"] += all_in
        acc["follower_formation_steps"] += ev.in_formation & self.follower_mask
        i, j = self._pairs
        d = np.hypot(new[:, i, 0] - new[:, j, 0], new[:, i, 1] - new[:, j, 1])
        pair_ok = self._vehicle_mask[:, i] & self._vehicle_mask[:, j]
        acc["min_separation"] = np.minimum(acc["min_separation"], np.where(pair_ok, d, np.inf).min(axis=1))

        final_l, final_f, _ = self._observe(geometry)
        done = terminated | truncated
        n_f = np.maximum(self.follower_mask.sum(-1), 1)
        info: dict[str, Any] = {
            "final_obs_leader": final_l, "final_obs_followers": final_f, "done": done, "outcome": outcome,
            "in_formation": all_in, "d_goal": ev.d_goal, "episode_seed": self.episode_seed.copy(),
        }
        if done.any():
            length = self.t.astype(np.float64)
            info["episode"] = {
                "done": done, "outcome": outcome.copy(), "length": length.copy(), "success": outcome == 1,
                "return_leader": acc["return_leader"].copy(),
                "return_followers": acc["return_followers"].sum(-1) / n_f,
                "return_total": acc["return_leader"] + acc["return_followers"].sum(-1),
                "fkr": acc["formation_steps"] / length,
                "fkr_per_follower": (acc["follower_formation_steps"].sum(-1) / n_f) / length,
                "min_separation": acc["min_separation"].copy(), "path_length": acc["path_length"].copy(),
                "seed": self.episode_seed.copy(),
            }
        z_l, z_f, fm = final_l, final_f, self.follower_mask.copy()
        if self.autoreset and done.any():
            self.episode_index[done] += np.uint64(1)
            self._start(done)
            idx = np.flatnonzero(done)
            z_l, z_f, fm = z_l.copy(), z_f.copy(), self.follower_mask.copy()
            z_l[idx], z_f[idx], _ = self._observe(idx=idx)
        return StepResult(z_l, z_f, fm, r_l, r_f, terminated, truncated, info)

    # -- ground truth -----------------------------------------------------------------------
    def ground_truth(self) -> dict[str, np.ndarray]:
        """Noise-free state of every slot (copies)."""
        return {"leader": self.leader.copy(), "followers": self.followers.copy(), "follower_mask": self.follower_mask.copy(),
                "goal": self.goal.copy(), "obstacles": self.obstacles.copy(), "obstacle_mask": self.obstacle_mask.copy(),
                "t": self.t.copy()}

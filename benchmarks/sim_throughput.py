"""Throughput of the batched simulator (env-steps/s) against the same step as a per-vehicle Python loop.

Usage: python benchmarks/sim_throughput.py [--world world5] [--envs 1 64 256 1024 4096] [--seconds 2]
Prints one line per measurement; the last line is one JSON object with `steps_per_s` (E -> env-steps/s),
`loop_steps_per_s` and `ratio_vs_loop_at_256` (wall clock) against the step as a per-episode,
per-vehicle loop over the shared contract and scoring functions, and the same per CPU-second of this
process (`cpu_steps_per_s`, ...), which other jobs on shared cores disturb less. Random actions,
auto-reset on. Before timing, the loop version is checked against the batched env on the same states
(noise off), so the two are the same step: dynamics, obstacle motion, events, rewards and observations.
(No scalar copy of the rewards lives here: the loop calls sim.scoring, the env's own scorer.)"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable from a checkout without install

from sim import rng  # noqa: E402
from sim.contract import (  # noqa: E402
    FOLLOWER, LEADER, follower_observation, leader_observation, proximity_reading, scale_action, step_dynamics,
)
from sim.env import BatchedSwarmEnv  # noqa: E402
from sim.events import RUNNING  # noqa: E402
from sim.scenario import move_obstacles, spawn  # noqa: E402
from sim.scoring import score_step  # noqa: E402


class SharedFunctionLoopEnv:
    """The batched env's step as a plain loop that calls the world contract's own functions one
    episode and one vehicle at a time: the step as it reads before vectorising (no second copy of
    the physics). Noise and auto-reset as in the batched env, drawn per episode."""

    def __init__(self, world: str, num_envs: int, seed: int = 0, **overrides) -> None:
        self.env = BatchedSwarmEnv(world, num_envs, autoreset=False, **overrides)  # only for spawns and noise streams
        self.env.reset(seed=seed)
        self.w = self.env.world
        self.E, self.F = num_envs, self.env.max_followers

    def step(self, actions: np.ndarray) -> tuple[list, list, list, list]:
        """One step of every episode; returns each episode's (z_L, z_F per active follower, R_L, R_F)."""
        env, w = self.env, self.w
        out_zl, out_zf, out_rl, out_rf = [], [], [], []
        for e in range(self.E):
            prev_lead, prev_fols = env.leader[e].copy(), env.followers[e].copy()
            lead = step_dynamics(env.leader[e], scale_action(actions[e, 0], LEADER), LEADER)
            fols = env.followers[e].copy()
            for j in range(self.F):
                if env.follower_mask[e, j]:
                    fols[j] = step_dynamics(env.followers[e, j], scale_action(actions[e, 1 + j], FOLLOWER), FOLLOWER)
            env.leader[e], env.followers[e] = lead, fols
            env.obstacles[e], env.obstacle_vel[e] = move_obstacles(w, env.obstacles[e], env.obstacle_vel[e])
            score = score_step(w, lead, fols, env.follower_mask[e], env.goal[e], env.obstacles[e], env.obstacle_mask[e],
                               prev_leader=prev_lead, prev_followers=prev_fols)
            env.t[e] += 1
            noise = rng.normal(env.episode_seed[e:e + 1], np.uint64(env.t[e]) * np.uint64(16) + np.uint64(7), (1 + self.F) * env.obs_dim)
            noise = noise.reshape(1 + self.F, env.obs_dim) * w.noise_std
            r, b = proximity_reading(lead, env.obstacles[e], env.obstacle_mask[e])
            out_zl.append(leader_observation(lead, env.goal[e], r, b, w.observation_profile, noise[0]))
            zf = []
            for j in range(self.F):
                if env.follower_mask[e, j]:
                    r, b = proximity_reading(fols[j], env.obstacles[e], env.obstacle_mask[e])
                    zf.append(follower_observation(fols[j], lead, r, b, w.observation_profile, noise[1 + j]))
            out_zf.append(zf)
            out_rl.append(float(score.reward_leader))
            out_rf.append(score.reward_followers)
            if score.events.outcome != RUNNING or env.t[e] >= w.episode_steps:
                sc = spawn(w, env.episode_seed[e:e + 1] + np.uint64(1))
                env.leader[e], env.followers[e], env.goal[e] = sc.leader[0], sc.followers[0], sc.goal[0]
                env.obstacles[e], env.obstacle_vel[e], env.t[e] = sc.obstacles[0], sc.obstacle_vel[0], 0
        return out_zl, out_zf, out_rl, out_rf


def check_loop_matches_batched(world: str, steps: int = 40, E: int = 8) -> None:
    """The loop version must compute the batched env's step: same rewards and noise-free observations."""
    env = BatchedSwarmEnv(world, E, autoreset=False, noise_std=0.0)
    env.reset(seed=123)
    loop = SharedFunctionLoopEnv(world, E, noise_std=0.0)
    for k in ("leader", "followers", "follower_mask", "goal", "obstacles", "obstacle_vel", "obstacle_mask", "t", "episode_seed"):
        setattr(loop.env, k, getattr(env, k).copy())
    rng = np.random.default_rng(0)
    alive = np.ones(E, bool)
    for _ in range(steps):
        a = rng.uniform(-1.2, 1.2, (E, 1 + env.max_followers, 2))
        res = env.step(a)
        zl, zf, rl, rf = loop.step(a)
        for e in np.flatnonzero(alive):
            fm = env.follower_mask[e]
            assert math.isclose(rl[e], res.reward_leader[e], rel_tol=1e-9, abs_tol=1e-9), (e, rl[e], res.reward_leader[e])
            assert np.allclose(rf[e], res.reward_followers[e], rtol=1e-9, atol=1e-9)
            if not (res.terminated[e] or res.truncated[e]):
                assert np.allclose(zl[e], res.obs_leader[e], atol=1e-9)
                assert np.allclose(np.reshape(zf[e], (-1, env.obs_dim)), res.obs_followers[e, fm], atol=1e-9)
        alive &= ~(res.terminated | res.truncated)
        if not alive.any():
            break


def _rate(step, E: int, seconds: float, windows: int = 3) -> tuple[float, float]:
    """Best (wall-clock, CPU-time) env-steps/s over a few windows. The CPU-time rate counts only
    this process's time, so it stays comparable when other jobs share the cores."""
    best_wall = best_cpu = 0.0
    for _ in range(windows):
        n, t0, c0 = 0, time.perf_counter(), time.process_time()
        while time.perf_counter() - t0 < seconds / windows:
            step(n)
            n += 1
        best_wall = max(best_wall, n * E / (time.perf_counter() - t0))
        best_cpu = max(best_cpu, n * E / max(time.process_time() - c0, 1e-9))
    return best_wall, best_cpu


def time_batched(world: str, E: int, seconds: float) -> tuple[float, float]:
    env = BatchedSwarmEnv(world, E)
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (64, E, 1 + env.max_followers, 2))
    for k in range(20):  # warm-up: first auto-resets, caches
        env.step(acts[k % 64])
    return _rate(lambda n: env.step(acts[n % 64]), E, seconds)


def time_shared_loop(world: str, E: int, seconds: float) -> tuple[float, float]:
    env = SharedFunctionLoopEnv(world, E)
    acts = np.random.default_rng(0).uniform(-1, 1, (16, E, 1 + env.F, 2))
    env.step(acts[0])
    return _rate(lambda n: env.step(acts[n % 16]), E, seconds, windows=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="world5")
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 64, 256, 1024, 4096])
    ap.add_argument("--seconds", type=float, default=2.0, help="timing window per measurement")
    args = ap.parse_args(argv)

    check_loop_matches_batched(args.world)
    print(f"loop version checked against the batched env on {args.world}: same rewards and observations")
    rates, cpu = {}, {}
    for E in args.envs:
        rates[E], cpu[E] = time_batched(args.world, E, args.seconds)
        print(f"batched  E={E:5d}: {rates[E]:12,.0f} env-steps/s  ({cpu[E]:12,.0f} per CPU-second)")
    loop, loop_cpu = time_shared_loop(args.world, 256, args.seconds)
    print(f"loop     E=  256: {loop:12,.0f} env-steps/s  ({loop_cpu:12,.0f} per CPU-second)  "
          "[per-episode, per-vehicle calls of the shared contract and scoring functions]")
    if 256 not in rates:
        rates[256], cpu[256] = time_batched(args.world, 256, args.seconds)
    result = {"world": args.world, "steps_per_s": {str(E): round(r) for E, r in rates.items()},
              "loop_steps_per_s": round(loop), "ratio_vs_loop_at_256": round(rates[256] / loop, 2),
              "cpu_steps_per_s": {str(E): round(r) for E, r in cpu.items()}, "loop_cpu_steps_per_s": round(loop_cpu),
              "cpu_ratio_vs_loop_at_256": round(cpu[256] / loop_cpu, 2)}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

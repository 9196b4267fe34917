"""Where the emulated swarm starts: the world's spawn for a seed, stretched to any vehicle count.

Vehicle 0 is the leader; followers come from the same spawn(world, [seed]) the simulator uses, so both start
an episode of a seed in the same place."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.contract import FOLLOWER, LEADER
from sim.scenario import spawn
from sim.worlds import MAX_FOLLOWERS, WorldConfig, load_world

MAX_WORLD_FOLLOWERS = MAX_FOLLOWERS


@dataclass
class SwarmSpawn:
    """Initial conditions of the emulated swarm."""

    world: WorldConfig  # the world actually spawned (followers set to the vehicle count)
    states: np.ndarray  # (N, 4) x, y, v, psi as spawned (v is the simulator's initial speed)
    roles: np.ndarray  # (N,) LEADER then FOLLOWER
    goal: np.ndarray  # (2,)
    obstacles: np.ndarray  # (Omax, 2)
    obstacle_vel: np.ndarray  # (Omax, 2)
    obstacle_mask: np.ndarray  # (Omax,) bool


def swarm_spawn(world: str | Path | WorldConfig, vehicles: int, seed: int) -> SwarmSpawn:
    """Spawn `vehicles` vehicles (1 leader + vehicles-1 followers) of `world` from `seed`.

    The world's follower count is set to vehicles - 1 (so obstacle placement keeps clear of every vehicle);
    beyond the world format's limit of 64 followers, the extra followers are the followers of further seeds'
    spawns (seed + 1, seed + 2, ...), which is good enough for scale tests."""
    if vehicles < 1:
        raise ValueError(f"vehicles must be >= 1, got {vehicles}")
    base = load_world(world)
    wanted = vehicles - 1
    n_cfg = min(max(wanted, 1), MAX_WORLD_FOLLOWERS)
    cfg = base if n_cfg == base.followers else base.replace(followers=n_cfg, max_followers=max(n_cfg, base.max_followers))
    sc = spawn(cfg, np.array([seed], dtype=np.uint64))
    followers = [sc.followers[0, :n_cfg]]
    extra_seed = seed + 1
    while sum(len(f) for f in followers) < wanted:
        more = spawn(cfg, np.array([extra_seed], dtype=np.uint64))
        followers.append(more.followers[0, :n_cfg])
        extra_seed += 1
    fol = np.concatenate(followers, axis=0)[:wanted]
    states = np.concatenate([sc.leader[0:1], fol.reshape(-1, 4)], axis=0)
    roles = np.array([LEADER] + [FOLLOWER] * wanted, dtype=np.int64)
    return SwarmSpawn(cfg, states, roles, sc.goal[0].copy(), sc.obstacles[0].copy(), sc.obstacle_vel[0].copy(),
                      sc.obstacle_mask[0].copy())

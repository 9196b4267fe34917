"""Episode scenarios: spawning leader, followers, goal and obstacles, and moving the obstacles.

Vectorised over a batch of episodes, each keyed by its own seed through sim.rng, so the emulator
and the simulator spawn the very same world from the same seed."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import rng
from sim.contract import AIRSPACE_X, AIRSPACE_Y, DT
from sim.events import closest_approach
from sim.worlds import WorldConfig

_CANDIDATES = 16  # rejection-sampling candidates per placed object; all 16 missing is < 1e-8 likely, then the first is clipped
# Stream ids keep each kind of draw independent of the others.
_S_LEADER, _S_GOAL, _S_FOLLOWER, _S_OBSTACLE = 1, 2, 3, 4


@dataclass
class Scenario:
    """Initial conditions of K episodes (arrays lead with K)."""

    leader: np.ndarray  # (K, 4) x, y, v, psi
    followers: np.ndarray  # (K, Fmax, 4)
    follower_mask: np.ndarray  # (K, Fmax) bool, first `followers` slots active
    goal: np.ndarray  # (K, 2)
    obstacles: np.ndarray  # (K, Omax, 2) centres
    obstacle_vel: np.ndarray  # (K, Omax, 2)
    obstacle_mask: np.ndarray  # (K, Omax) bool

    def take(self, i: int) -> "Scenario":
        """Episode i alone, as a batch of one."""
        return Scenario(**{k: v[i:i + 1] for k, v in self.__dict__.items()})


def _lerp(u: np.ndarray, r: tuple[float, float]) -> np.ndarray:
    return r[0] + u * (r[1] - r[0])


def _first_valid(valid: np.ndarray) -> np.ndarray:
    """Index of the first True candidate per row (0 when none; callers clip that fallback)."""
    return np.argmax(valid, axis=-1)


def _course_clear(cx: np.ndarray, cy: np.ndarray, speed: np.ndarray, heading: np.ndarray, placed: np.ndarray,
                  horizon_s: float, distance: float) -> np.ndarray:
    """(K, C) candidates at (cx, cy) flying `heading` (K, C) at `speed` (K,): True where, every vehicle flying straight,
    none comes within `distance` of any of `placed` (K, P, 4: x, y, v, psi) in the next `horizon_s` seconds."""
    start = np.stack([cx, cy], axis=-1)[:, :, None]  # (K, C, 1, 2)
    run = speed[:, None] * horizon_s
    end = start + np.stack([run * np.cos(heading), run * np.sin(heading)], axis=-1)[:, :, None]
    p_start = placed[:, None, :, :2]  # (K, 1, P, 2)
    p_run = placed[..., 2] * horizon_s
    p_end = p_start + np.stack([p_run * np.cos(placed[..., 3]), p_run * np.sin(placed[..., 3])], axis=-1)[:, None]
    return (closest_approach(start, end, p_start, p_end) >= distance).all(axis=-1)


def spawn(world: WorldConfig, seeds: np.ndarray) -> Scenario:
    """Draw K initial scenarios, one per seed (docs/world.md, Spawns)."""
    seeds = np.atleast_1d(np.asarray(seeds, dtype=np.uint64))
    K, F, O = len(seeds), world.max_followers, world.max_obstacles
    rows = np.arange(K)

    u = rng.uniform(seeds, _S_LEADER, 4)
    leader = np.stack([_lerp(u[:, 0], world.leader_spawn_x), _lerp(u[:, 1], world.leader_spawn_y),
                       _lerp(u[:, 2], world.leader_speed), _lerp(u[:, 3], (-np.pi, np.pi))], axis=-1)
    u = rng.uniform(seeds, _S_GOAL, 2)
    goal = np.stack([_lerp(u[:, 0], world.goal_x), _lerp(u[:, 1], world.goal_y)], axis=-1)

    followers = np.zeros((K, F, 4))
    margin = world.follower_edge_clearance
    for j in range(F):  # sequential: each follower keeps its distance from those placed before
        u = rng.uniform(seeds, _S_FOLLOWER * 1000 + j, 3 * _CANDIDATES + 2).reshape(K, -1)
        cu = u[:, :3 * _CANDIDATES].reshape(K, _CANDIDATES, 3)
        if world.follower_spawn == "near":
            r1, r2 = world.follower_ring
            r = np.sqrt(cu[..., 0] * (r2 ** 2 - r1 ** 2) + r1 ** 2)  # uniform over the annulus area
            a = cu[..., 1] * 2 * np.pi
            cx = leader[:, None, 0] + r * np.cos(a)
            cy = leader[:, None, 1] + r * np.sin(a)
        else:
            cx = _lerp(cu[..., 0], world.follower_far_x)
            cy = _lerp(cu[..., 1], world.follower_far_y)
        valid = (cx >= margin) & (cx <= AIRSPACE_X - margin) & (cy >= margin) & (cy <= AIRSPACE_Y - margin)
        if j > 0:
            d = np.hypot(cx[:, :, None] - followers[:, None, :j, 0], cy[:, :, None] - followers[:, None, :j, 1])
            valid &= (d >= world.follower_separation).all(axis=-1)
        speed = _lerp(u[:, -2], world.follower_speed)
        if world.follower_spawn_clear_s > 0:  # a heading per candidate (the candidate's third draw), kept only on a clear course
            heading = _lerp(cu[..., 2], (-np.pi, np.pi))
            placed = np.concatenate([leader[:, None], followers[:, :j]], axis=1)
            valid &= _course_clear(cx, cy, speed, heading, placed, world.follower_spawn_clear_s, world.follower_separation)
        k = _first_valid(valid)
        followers[:, j, 0] = np.clip(cx[rows, k], margin, AIRSPACE_X - margin)
        followers[:, j, 1] = np.clip(cy[rows, k], margin, AIRSPACE_Y - margin)
        followers[:, j, 2] = speed
        followers[:, j, 3] = heading[rows, k] if world.follower_spawn_clear_s > 0 else _lerp(u[:, -1], (-np.pi, np.pi))
    follower_mask = np.broadcast_to(np.arange(F) < world.followers, (K, F)).copy()

    obstacles = np.zeros((K, O, 2))
    obstacle_vel = np.zeros((K, O, 2))
    active_vehicles = np.concatenate([leader[:, None, :2], followers[:, :, :2]], axis=1)
    vehicle_ok = np.concatenate([np.ones((K, 1), bool), follower_mask], axis=1)
    for j in range(O):
        u = rng.uniform(seeds, _S_OBSTACLE * 1000 + j, 2 * _CANDIDATES + 2).reshape(K, -1)
        cu = u[:, :2 * _CANDIDATES].reshape(K, _CANDIDATES, 2)
        cx = _lerp(cu[..., 0], world.obstacle_region_x)
        cy = _lerp(cu[..., 1], world.obstacle_region_y)
        valid = np.hypot(cx - goal[:, None, 0], cy - goal[:, None, 1]) >= world.obstacle_goal_clearance
        dv = np.hypot(cx[:, :, None] - active_vehicles[:, None, :, 0], cy[:, :, None] - active_vehicles[:, None, :, 1])
        valid &= ((dv >= world.obstacle_vehicle_clearance) | ~vehicle_ok[:, None, :]).all(axis=-1)
        k = _first_valid(valid)
        obstacles[:, j] = np.stack([cx[rows, k], cy[rows, k]], axis=-1)
        if world.obstacle_motion == "dynamic":
            speed = _lerp(u[:, -2], world.obstacle_speed)
            heading = _lerp(u[:, -1], (-np.pi, np.pi))
            obstacle_vel[:, j] = np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=-1)
    obstacle_mask = np.broadcast_to(np.arange(O) < world.obstacles, (K, O)).copy()
    obstacle_vel *= obstacle_mask[..., None]
    return Scenario(leader, followers, follower_mask, goal, obstacles, obstacle_vel, obstacle_mask)


def move_obstacles(world: WorldConfig, pos: np.ndarray, vel: np.ndarray, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """Advance obstacle centres one step at constant velocity, reflecting off the region edges.

    pos, vel (..., O, 2); returns new (pos, vel). Static obstacles have zero velocity."""
    lo = np.array([world.obstacle_region_x[0], world.obstacle_region_y[0]])
    hi = np.array([world.obstacle_region_x[1], world.obstacle_region_y[1]])
    new = pos + vel * dt
    below, above = new < lo, new > hi
    new = np.where(below, 2 * lo - new, np.where(above, 2 * hi - new, new))
    vel = np.where(below | above, -vel, vel)
    return new, vel

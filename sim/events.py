"""What happened on a step: distances, success, collisions, vehicle separation and geofence breaches.

The simulator's rewards and terminations, the emulator's collision reports and the SITL
scorer all read these same definitions.

Vehicle-to-vehicle separation (a decision beyond the AC-MASAC paper, whose world never checks it; docs/world.md): every
pair of active vehicles is checked at its closest approach *during* the step, along both
vehicles' straight segments from the previous to the new position, because at 30 m/s a vehicle
moves 3 m per step and two end points can straddle a near miss. A pair closer than the world's
`vehicle_collision_radius` is a `vehicle_collision`; pairs closer than `separation_radius` at the
end of the step feed the crowding shaping term of sim.rewards. Both radii 0 turn both off."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from sim.contract import (
    AIRSPACE_X, AIRSPACE_Y, COLLISION_RADIUS, FORMATION_RADIUS, GOAL_RADIUS, min_last_axis, nearest_obstacle_distance,
)

# Episode outcome codes, shared by env infos, emulator logs and metrics.
# Codes are stable across versions (logs store them): a new outcome is appended, never inserted.
RUNNING, SUCCESS, LEADER_COLLISION, FOLLOWER_COLLISION, LEADER_GEOFENCE, FOLLOWER_GEOFENCE, TRUNCATED, VEHICLE_COLLISION = range(8)
OUTCOME_NAMES = ("running", "success", "leader_collision", "follower_collision", "leader_geofence", "follower_geofence",
                 "truncated", "vehicle_collision")


@functools.lru_cache(maxsize=64)
def vehicle_pairs(n_vehicles: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index arrays (i, j), i < j, of every pair among n vehicles (slot 0 the leader), and the
    (P, n) incidence matrix that spreads a per-pair term onto both vehicles of each pair."""
    i, j = np.triu_indices(n_vehicles, k=1)
    inc = np.zeros((i.size, n_vehicles))
    inc[np.arange(i.size), i] = 1.0
    inc[np.arange(i.size), j] = 1.0
    for a in (i, j, inc):
        a.setflags(write=False)
    return i, j, inc


def closest_approach(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Smallest distance between two points moving in straight lines p0 -> p1 and q0 -> q1 over the
    same interval (positions (..., 2)). The relative position r(s) = r0 + s (r1 - r0), s in [0, 1],
    is closest at s* = clip(-r0.dr / |dr|^2, 0, 1)."""
    r0x, r0y = p0[..., 0] - q0[..., 0], p0[..., 1] - q0[..., 1]
    drx, dry = (p1[..., 0] - q1[..., 0]) - r0x, (p1[..., 1] - q1[..., 1]) - r0y
    dd = drx * drx + dry * dry
    s = np.where(dd > 0, -(r0x * drx + r0y * dry) / np.where(dd > 0, dd, 1.0), 0.0)
    s = np.minimum(np.maximum(s, 0.0), 1.0)
    return np.hypot(r0x + s * drx, r0y + s * dry)


@dataclass
class StepEvents:
    """Per-episode geometry and events after a step (arrays lead with the batch shape)."""

    d_goal: np.ndarray  # (...,) leader to goal
    d_obs_leader: np.ndarray  # (...,) leader to nearest obstacle centre (inf when none)
    d_obs_followers: np.ndarray  # (..., F)
    d_leader: np.ndarray  # (..., F) follower to leader
    leader_collision: np.ndarray  # (...,) bool
    follower_collision: np.ndarray  # (..., F) bool, masked
    leader_out: np.ndarray  # (...,) bool, outside the airspace
    follower_out: np.ndarray  # (..., F) bool, masked
    reached: np.ndarray  # (...,) bool, leader within the goal radius
    in_formation: np.ndarray  # (..., F) bool, masked followers count as in formation
    vehicle_collision: np.ndarray  # (..., 1 + F) bool, the vehicle was in a pair closer than the collision radius
    crowding: np.ndarray  # (..., 1 + F) sum over the vehicle's pairs of max(0, 1 - d / separation_radius)
    min_pair_distance: np.ndarray  # (...,) closest approach of any active pair during the step (inf: no pair)
    outcome: np.ndarray  # (...,) int: the OUTCOME code this step ends the episode with, RUNNING if none

    @property
    def terminated(self) -> np.ndarray:
        return self.outcome != RUNNING


def outside_airspace(pos: np.ndarray) -> np.ndarray:
    """True where a position (..., 2) lies outside [0, AIRSPACE_X] x [0, AIRSPACE_Y]."""
    return (pos[..., 0] < 0) | (pos[..., 0] > AIRSPACE_X) | (pos[..., 1] < 0) | (pos[..., 1] > AIRSPACE_Y)


def step_events(
    leader: np.ndarray,
    followers: np.ndarray,
    follower_mask: np.ndarray,
    goal: np.ndarray,
    obstacles: np.ndarray,
    obstacle_mask: np.ndarray,
    d_obs: np.ndarray | None = None,
    prev_leader: np.ndarray | None = None,
    prev_followers: np.ndarray | None = None,
    vehicle_collision_radius: float = 0.0,
    separation_radius: float = 0.0,
) -> StepEvents:
    """Evaluate a state: leader (..., 4), followers (..., F, 4), goal (..., 2), obstacles (..., O, 2).

    A collision or breach outranks reaching the goal on the same step (success needs no collision);
    among failures the leader's are reported first, then a vehicle collision, then the followers'.
    `d_obs` (..., 1 + F), each vehicle's distance to its nearest obstacle centre, may be passed when
    the caller has it already. `prev_leader` / `prev_followers` are the states before the step; the
    vehicle pairs are checked along the segments between them and the new states (without them,
    at the new positions only)."""
    fm = np.asarray(follower_mask, dtype=bool)
    d_goal = np.hypot(leader[..., 0] - goal[..., 0], leader[..., 1] - goal[..., 1])
    if d_obs is None:
        d_obs_l = nearest_obstacle_distance(leader[..., :2], obstacles, obstacle_mask)
        d_obs_f = nearest_obstacle_distance(followers[..., :2], obstacles[..., None, :, :], np.asarray(obstacle_mask)[..., None, :])
    else:
        d_obs_l, d_obs_f = d_obs[..., 0], d_obs[..., 1:]
    d_lead = np.hypot(followers[..., 0] - leader[..., None, 0], followers[..., 1] - leader[..., None, 1])
    l_col = d_obs_l < COLLISION_RADIUS
    f_col = (d_obs_f < COLLISION_RADIUS) & fm
    l_out = outside_airspace(leader[..., :2])
    f_out = outside_airspace(followers[..., :2]) & fm
    reached = d_goal < GOAL_RADIUS
    outcome = np.full(d_goal.shape, RUNNING, dtype=np.int64)
    outcome = np.where(reached, SUCCESS, outcome)
    outcome = np.where(f_out.any(-1), FOLLOWER_GEOFENCE, outcome)
    outcome = np.where(f_col.any(-1), FOLLOWER_COLLISION, outcome)
    v_col, crowding, d_min = _separation(leader, followers, fm, prev_leader, prev_followers,
                                         vehicle_collision_radius, separation_radius)
    outcome = np.where(v_col.any(-1), VEHICLE_COLLISION, outcome)
    outcome = np.where(l_out, LEADER_GEOFENCE, outcome)
    outcome = np.where(l_col, LEADER_COLLISION, outcome)
    in_form = (d_lead < FORMATION_RADIUS) | ~fm
    return StepEvents(d_goal, d_obs_l, d_obs_f, d_lead, l_col, f_col, l_out, f_out, reached, in_form,
                      v_col, crowding, d_min, outcome)


def closest_pair(leader: np.ndarray, followers: np.ndarray, fm: np.ndarray) -> np.ndarray:
    """(...,) the smallest horizontal distance between two live vehicles now (inf: fewer than two)."""
    return _separation(leader, followers, fm, None, None, 0.0, 0.0)[2]


def _separation(leader, followers, fm, prev_leader, prev_followers, collision_radius: float, separation_radius: float):
    """Per-vehicle collision flags and crowding, and the step's smallest pair distance."""
    both = np.concatenate([leader[..., None, :2], followers[..., :2]], axis=-2)
    n = both.shape[-2]
    alive = np.concatenate([np.ones(fm.shape[:-1] + (1,), bool), np.broadcast_to(fm, both.shape[:-2] + fm.shape[-1:])], axis=-1)
    i, j, inc = vehicle_pairs(n)
    ok = alive[..., i] & alive[..., j]
    d_end = np.hypot(both[..., i, 0] - both[..., j, 0], both[..., i, 1] - both[..., j, 1])
    if prev_leader is not None and prev_followers is not None:
        prev = np.concatenate([np.asarray(prev_leader)[..., None, :2], np.asarray(prev_followers)[..., :2]], axis=-2)
        prev = np.broadcast_to(prev, both.shape)
        d_step = closest_approach(prev[..., i, :], both[..., i, :], prev[..., j, :], both[..., j, :])
    else:
        d_step = d_end
    d_step = np.where(ok, d_step, np.inf)
    d_min = min_last_axis(d_step) if i.size else np.full(both.shape[:-2], np.inf)
    if collision_radius > 0:
        v_col = ((d_step < collision_radius).astype(np.float64) @ inc) > 0
    else:
        v_col = np.zeros(both.shape[:-1], bool)
    if separation_radius > 0:
        excess = np.where(ok, np.maximum(0.0, 1.0 - d_end / separation_radius), 0.0)
        crowding = excess @ inc
    else:
        crowding = np.zeros(both.shape[:-1])
    return v_col, crowding, d_min

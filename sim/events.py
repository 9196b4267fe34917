"""What happened on a step: distances, success, collisions and geofence breaches (SPEC.md).

The simulator's rewards and terminations, the emulator's collision reports and the SITL
scorer all read these same definitions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.contract import AIRSPACE_X, AIRSPACE_Y, COLLISION_RADIUS, FORMATION_RADIUS, GOAL_RADIUS, nearest_obstacle_distance

# Episode outcome codes, shared by env infos, emulator logs and metrics.
RUNNING, SUCCESS, LEADER_COLLISION, FOLLOWER_COLLISION, LEADER_GEOFENCE, FOLLOWER_GEOFENCE, TRUNCATED = range(7)
OUTCOME_NAMES = ("running", "success", "leader_collision", "follower_collision", "leader_geofence", "follower_geofence", "truncated")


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
) -> StepEvents:
    """Evaluate a state: leader (..., 4), followers (..., F, 4), goal (..., 2), obstacles (..., O, 2).

    A collision or breach outranks reaching the goal on the same step (success needs no collision);
    among failures the leader's are reported first. `d_obs` (..., 1 + F), each vehicle's distance
    to its nearest obstacle centre, may be passed when the caller has it already."""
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
    outcome = np.where(l_out, LEADER_GEOFENCE, outcome)
    outcome = np.where(l_col, LEADER_COLLISION, outcome)
    in_form = (d_lead < FORMATION_RADIUS) | ~fm
    return StepEvents(d_goal, d_obs_l, d_obs_f, d_lead, l_col, f_col, l_out, f_out, reached, in_form, outcome)

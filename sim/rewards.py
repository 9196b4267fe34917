"""Per-step rewards of the Leader and the Followers: the AC-MASAC paper's eqs. 2-8, plus the separation terms
(docs/world.md, Rewards).

Raw values: a learner that wants them scaled does it itself and records the scale."""

from __future__ import annotations

import numpy as np

from sim.contract import (
    AIRSPACE_X, AIRSPACE_Y, BOUNDARY_MARGIN, COLLISION_RADIUS, FORMATION_CLOSE_RADIUS, FORMATION_RADIUS,
    GOAL_RADIUS, OBSTACLE_WARN_RADIUS, SPEED_MATCH_TOL,
)
from sim.events import StepEvents

GOAL_REWARD = 1000.0
GOAL_DISTANCE_COEF = -0.001
COLLISION_PENALTY = -500.0  # r_o inside the collision radius; also a breach or a follower's collision (decision)
OBSTACLE_NEAR_PENALTY = -2.0
BOUNDARY_PENALTY = -1.0
FORMATION_SPREAD_COEF = -0.001
LEADER_SPEED_MATCH = 1.0
FOLLOWER_CLOSE = 100.0
FOLLOWER_NEAR = 10.0
FOLLOWER_DISTANCE_COEF = -0.01
FOLLOWER_SPEED_MATCH = 100.0
# (decision, beyond the paper) crowding: each vehicle pays, per step and per teammate closer than
# the world's separation_radius R, coef * (1 - d / R). Linear, so the push starts at R and is
# already a fifth of its full size at 0.8 R (a quadratic barely acts before the vehicles are
# close). The follower's full-contact cost equals its +100 formation band: one teammate in contact
# costs the band, two cost the speed-match bonus as well (in the band at matched speed a follower
# earns +200 a step, so one close teammate still leaves it +100: the term shapes where it sits, the
# -500 and the episode's end forbid contact); the leader's equals its obstacle-warning penalty of 2, scaled up to 5
# because its reward scale keeps small terms small. A vehicle collision costs -500 like an
# obstacle collision, to every vehicle involved. R is 20 m: at 10 m the learned formation held its
# closest pair at 7-8 m and collided by drift (docs/safety.md, section 1).
FOLLOWER_SEPARATION_COEF = -100.0
LEADER_SEPARATION_COEF = -5.0


def leader_reward(leader: np.ndarray, followers: np.ndarray, follower_mask: np.ndarray, ev: StepEvents,
                  speed_match: str = "sum") -> np.ndarray:
    """R_L = r_g + r_o + r_e + r_f1 + r_s1, plus the breach penalty when the leader left the airspace.

    `speed_match`: r_s1 summed over the followers (the paper) or their "mean" (a world option)."""
    fm = np.asarray(follower_mask, dtype=bool)
    r_g = np.where(ev.d_goal < GOAL_RADIUS, GOAL_REWARD, GOAL_DISTANCE_COEF * ev.d_goal)
    r_o = np.where(ev.d_obs_leader < COLLISION_RADIUS, COLLISION_PENALTY,
                   np.where(ev.d_obs_leader <= OBSTACLE_WARN_RADIUS, OBSTACLE_NEAR_PENALTY, 0.0))
    x, y = leader[..., 0], leader[..., 1]
    d_b = np.minimum(np.minimum(x, AIRSPACE_X - x), np.minimum(y, AIRSPACE_Y - y))
    r_e = np.where(d_b < BOUNDARY_MARGIN, BOUNDARY_PENALTY, 0.0)
    max_d = np.max(np.where(fm, ev.d_leader, 0.0), axis=-1, initial=0.0)  # initial: a leader flying alone
    r_f1 = np.where(max_d > FORMATION_RADIUS, FORMATION_SPREAD_COEF * max_d, 0.0)
    matched = (np.abs(leader[..., None, 2] - followers[..., 2]) < SPEED_MATCH_TOL) & fm
    r_s1 = LEADER_SPEED_MATCH * matched.sum(axis=-1)
    if speed_match == "mean":
        r_s1 = r_s1 / np.maximum(fm.sum(axis=-1), 1)
    r_breach = np.where(ev.leader_out | ev.vehicle_collision[..., 0], COLLISION_PENALTY, 0.0)
    r_sep = LEADER_SEPARATION_COEF * ev.crowding[..., 0]
    return r_g + r_o + r_e + r_f1 + r_s1 + r_breach + r_sep


def follower_reward(leader: np.ndarray, followers: np.ndarray, follower_mask: np.ndarray, ev: StepEvents) -> np.ndarray:
    """R_Fj = r_f2 + r_s2, plus -500 on the step follower j collides (with an obstacle or a vehicle)
    or leaves the airspace, plus its crowding term; 0 when masked."""
    fm = np.asarray(follower_mask, dtype=bool)
    d = ev.d_leader
    r_f2 = np.where((d > 0) & (d < FORMATION_CLOSE_RADIUS), FOLLOWER_CLOSE,
                    np.where((d >= FORMATION_CLOSE_RADIUS) & (d < FORMATION_RADIUS), FOLLOWER_NEAR, FOLLOWER_DISTANCE_COEF * d))
    matched = np.abs(leader[..., None, 2] - followers[..., 2]) < SPEED_MATCH_TOL
    r_s2 = np.where((d < FORMATION_RADIUS) & matched, FOLLOWER_SPEED_MATCH, 0.0)
    r_fail = np.where(ev.follower_collision | ev.follower_out | ev.vehicle_collision[..., 1:], COLLISION_PENALTY, 0.0)
    r_sep = FOLLOWER_SEPARATION_COEF * ev.crowding[..., 1:]
    return np.where(fm, r_f2 + r_s2 + r_fail + r_sep, 0.0)

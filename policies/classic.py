"""The classic baselines as evaluator policies: `rrtstar` (RRT* + pure pursuit) and `apf`
(artificial potential fields). No learning; docs/methods.md gives every constant and its reason.

They answer what swarm-eval asks of any policy (`profile`, `leader_action`, `follower_action`,
`act_batch`, physical [u, omega] within each role's limits), and take one more call,
`bind(env)`, made by policies.evaluate.evaluate before the first step: the world's obstacles
(true centres) are the planners' map, the complete global knowledge the paper gives RRT*. Every
vehicle state they use comes from the same noisy observations the learned policies get: a
vehicle's own [x, y, v, psi], the goal in the leader's observation, the leader's position and
speed in a follower's, the leader's heading from the leader's own broadcast (the follower's own
heading when the leader is not heard), teammates from the views the evaluator passes (so packet
loss applies to them as to learned policies).

Formation: the slots are fixed points in the leader's heading frame (FORMATION_SLOTS, all within
40 m of the leader, at least 18 m apart). At the start of each episode the followers are given the
slots that minimise the total distance from where they spawned (every permutation up to 6
followers), so they do not cross each other's way to get there.

- rrtstar: the leader plans to the goal with RRT* (policies.rrtstar) around the obstacles
  inflated by the collision radius plus a margin, replans whenever an obstacle has moved onto its
  remaining path (or its plan fell short of the goal), and tracks the path with pure pursuit at
  its top speed. Each follower pure-pursues a point ahead of its slot, with its speed set to the
  leader's plus a correction for the along-track gap. Nothing else: no obstacle or teammate
  avoidance for the followers, as in the paper's baseline.
- apf: every vehicle follows a velocity field, the negative gradient of a potential: attraction
  to the goal (leader) or to its slot moving with the leader (followers), repulsion from
  obstacles (with a tangential part that steers round them rather than into a local minimum),
  from the airspace edge and from teammates closer than a few metres.

Both turn a desired heading into a turn rate and a desired speed into an acceleration clipped to
the role's limits (sim.contract)."""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING
from dataclasses import dataclass, field

import numpy as np

from policies import rrtstar
from sim.contract import (
    AIRSPACE_X, AIRSPACE_Y, COLLISION_RADIUS, FOLLOWER_LIMITS, GOAL_RADIUS, LEADER_LIMITS, RoleLimits, wrap_angle,
)
from sim.policy_runtime import teammate_views

if TYPE_CHECKING:
    from sim.env import BatchedSwarmEnv

# (along the leader's heading, to its left) in metres, for follower slots 0..4; beyond, a column behind.
FORMATION_SLOTS = np.array([[-15.0, 15.0], [-15.0, -15.0], [-30.0, 25.0], [-30.0, -25.0], [-40.0, 0.0]])


def formation_slots(n: int) -> np.ndarray:
    """(n, 2) slot offsets in the leader's frame."""
    extra = [[-40.0 - 10.0 * (k + 1), 0.0] for k in range(max(n - len(FORMATION_SLOTS), 0))]
    return np.concatenate([FORMATION_SLOTS, np.array(extra).reshape(-1, 2)])[:n]


def assign_slots(leader: np.ndarray, followers: np.ndarray, follower_mask: np.ndarray) -> np.ndarray:
    """(E, 4), (E, F, 4), (E, F) true states at an episode's start -> (E, F) slot index of each follower
    slot: the assignment of the active followers to the first n slots with the least total distance."""
    E, F = follower_mask.shape
    out = np.tile(np.arange(F), (E, 1))
    slots = formation_slots(F)
    for n in np.unique(follower_mask.sum(1)):
        if n < 2 or n > 6:
            continue
        rows = np.flatnonzero(follower_mask.sum(1) == n)
        c, s = np.cos(leader[rows, 3]), np.sin(leader[rows, 3])
        sx = leader[rows, None, 0] + c[:, None] * slots[None, :n, 0] - s[:, None] * slots[None, :n, 1]  # (R, n)
        sy = leader[rows, None, 1] + s[:, None] * slots[None, :n, 0] + c[:, None] * slots[None, :n, 1]
        active = np.argsort(~follower_mask[rows], axis=1, kind="stable")[:, :n]  # the active followers' indices
        fx = np.take_along_axis(followers[rows, :, 0], active, 1)
        fy = np.take_along_axis(followers[rows, :, 1], active, 1)
        dist = np.hypot(fx[:, :, None] - sx[:, None], fy[:, :, None] - sy[:, None])  # (R, follower, slot)
        perms = np.array(list(itertools.permutations(range(n))))  # (P, n): follower k -> slot perms[p, k]
        cost = dist[:, np.arange(n)[None, :], perms].sum(-1)  # (R, P)
        best = perms[np.argmin(cost, axis=1)]
        out[rows] = _put(out[rows], active, best)
    return out


def _put(table: np.ndarray, idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    table = table.copy()
    np.put_along_axis(table, idx, values, 1)
    return table


def turn_rate_towards(psi: np.ndarray, psi_des: np.ndarray, lim: RoleLimits, gain: float = 2.0) -> np.ndarray:
    """omega = gain * heading error, clipped to the role's turn-rate bound."""
    return np.clip(gain * wrap_angle(psi_des - psi), -lim.omega_max, lim.omega_max)


def pure_pursuit_rate(x: np.ndarray, y: np.ndarray, psi: np.ndarray, v: np.ndarray, tx: np.ndarray, ty: np.ndarray,
                      lim: RoleLimits) -> np.ndarray:
    """Pure pursuit: the arc through the target point, omega = 2 v sin(alpha) / L, clipped; a
    target behind the vehicle (|alpha| > 90 degrees) gets the full turn towards it."""
    alpha = wrap_angle(np.arctan2(ty - y, tx - x) - psi)
    dist = np.maximum(np.hypot(tx - x, ty - y), 1.0)
    omega = np.where(np.abs(alpha) > np.pi / 2, np.sign(alpha) * lim.omega_max, 2.0 * v * np.sin(alpha) / dist)
    return np.clip(omega, -lim.omega_max, lim.omega_max)


def acceleration_towards(v: np.ndarray, v_des: np.ndarray, lim: RoleLimits, tau: float = 0.5) -> np.ndarray:
    """u = (v_des - v) / tau with v_des inside the speed range, clipped to the role's bound."""
    return np.clip((np.clip(v_des, lim.v_min, lim.v_max) - v) / tau, -lim.u_max, lim.u_max)


def slot_points(z_self: np.ndarray, z_leader: np.ndarray, leader_valid: np.ndarray,
                slots: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each follower's slot in the world, from its own view: (sx, sy, leader heading, leader speed)."""
    lx, ly, lv = z_self[:, 4], z_self[:, 5], z_self[:, 6]
    lpsi = np.where(leader_valid, z_leader[:, 3], z_self[:, 3])
    c, s = np.cos(lpsi), np.sin(lpsi)
    return lx + c * slots[:, 0] - s * slots[:, 1], ly + s * slots[:, 0] + c * slots[:, 1], lpsi, lv


class ClassicPolicy:
    """Shared plumbing: the bound world, per-row episode lookup, the batched call."""

    profile = "extended"  # the observation layout the evaluator builds (the shipped policy's); x, y, v, psi, goal and leader lead both
    name = ""

    def __init__(self) -> None:
        self.env = None

    def bind(self, env: BatchedSwarmEnv) -> None:
        """Attach the world about to be flown (its obstacles are the map), forget any earlier episode and
        give the followers their slots (call it right after the reset)."""
        self.env = env
        self.slot_of = assign_slots(env.leader, env.followers, env.follower_mask)  # (E, F): follower -> slot
        self._reset()

    def _reset(self) -> None:
        pass

    def _rows(self, n: int) -> np.ndarray:
        if self.env is None:
            raise RuntimeError(f"the {self.name} controller reads the world's obstacles: call bind(env) first "
                               "(policies.evaluate.evaluate does)")
        if n != self.env.num_envs:
            raise ValueError(f"{self.name}: a batch of {n} rows, the bound world has {self.env.num_envs} episodes")
        return np.arange(n)

    def _identify(self, z_self: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Which follower slot each row is (nearest true follower to its own observed position)."""
        d = np.hypot(self.env.followers[rows, :, 0] - z_self[:, None, 0], self.env.followers[rows, :, 1] - z_self[:, None, 1])
        return np.argmin(np.where(self.env.follower_mask[rows], d, np.inf), axis=1)

    # -- the evaluator's calls -----------------------------------------------------------------
    def leader_action(self, z_leader: np.ndarray, z_followers: np.ndarray, follower_mask: np.ndarray) -> np.ndarray:
        """(E, D), (E, F, D), (E, F) -> (E, 2) physical [u, omega]; row e is episode e of the bound world."""
        zl = np.asarray(z_leader, np.float64)
        return self._leader(zl, np.asarray(z_followers, np.float64), np.asarray(follower_mask, bool), self._rows(len(zl)))

    def follower_action(self, z_self: np.ndarray, z_leader: np.ndarray, z_others: np.ndarray, others_mask: np.ndarray,
                        leader_valid: np.ndarray) -> np.ndarray:
        """(E, D), (E, D), (E, M, D), (E, M), (E,) -> (E, 2): one follower per episode, found by its position."""
        zs = np.asarray(z_self, np.float64)
        rows = self._rows(len(zs))
        return self._followers(zs, np.asarray(z_leader, np.float64), np.asarray(z_others, np.float64),
                               np.asarray(others_mask, bool), np.asarray(leader_valid, bool), rows, self._identify(zs, rows))

    def act_batch(self, z_leader: np.ndarray, z_followers: np.ndarray, follower_mask: np.ndarray,
                  leader_view_mask: np.ndarray | None = None, follower_view_mask: np.ndarray | None = None,
                  follower_leader_valid: np.ndarray | None = None) -> np.ndarray:
        """Physical actions (E, 1 + F, 2) of every vehicle of the bound world's E episodes (views as OnnxSwarmPolicy.act_batch)."""
        zl = np.asarray(z_leader, np.float64)
        zf = np.asarray(z_followers, np.float64)
        fm = np.asarray(follower_mask, bool)
        E, F, _ = zf.shape
        rows = self._rows(E)
        out = np.zeros((E, 1 + F, 2))
        out[:, 0] = self._leader(zl, zf, fm if leader_view_mask is None else fm & leader_view_mask, rows)
        e_idx, i_idx = np.nonzero(fm)
        if e_idx.size == 0:
            return out
        z_others, others_mask, lv = teammate_views(zf, fm, follower_view_mask, follower_leader_valid)
        out[e_idx, 1 + i_idx] = self._followers(zf[e_idx, i_idx], zl[e_idx], z_others[e_idx, i_idx], others_mask[e_idx, i_idx],
                                                lv[e_idx, i_idx], e_idx, i_idx)
        return out

    def _obstacles(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.env.obstacles[rows], self.env.obstacle_mask[rows]

    def _leader(self, zl, zf, fm, rows) -> np.ndarray:
        raise NotImplementedError

    def _followers(self, zs, zl, zo, om, lv, rows, slot) -> np.ndarray:
        raise NotImplementedError


# ---------------------------------------------------------------------------------------------
# RRT* + pure pursuit
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RRTStarPursuitParams:
    margin: float = 35.0  # m added to the collision radius: the formation's half-width (25 m) plus 10 m
    replan_margin: float = 25.0  # m: an obstacle within collision radius + this of the remaining path triggers a replan
    retry_steps: int = 10  # a plan that fell short of the goal is retried after this many steps
    edge_margin: float = 45.0  # m: samples stay this far inside the airspace (the formation trails 40 m)
    lookahead: float = 30.0  # m along the path: the leader's pure-pursuit target
    leader_speed: float = LEADER_LIMITS.v_max  # m/s
    slot_lead_time: float = 1.0  # s: a follower pursues its slot point advanced along the leader's heading
    gap_gain: float = 0.5  # 1/s: follower speed = leader speed + gain * along-track gap to the slot
    planner: rrtstar.RRTStarParams = field(default_factory=rrtstar.RRTStarParams)


def _lookahead(path: np.ndarray, p: np.ndarray, seg: int, dist: float) -> tuple[np.ndarray, int]:
    """The point `dist` metres along `path` past the projection of p (searched from segment `seg`
    on, a few segments ahead), and the segment of that projection."""
    a, b = path[:-1], path[1:]
    idx = np.arange(seg, min(seg + 4, len(a)))
    d = b[idx] - a[idx]
    s = np.clip(((p - a[idx]) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-9), 0.0, 1.0)
    proj = a[idx] + s[:, None] * d
    k = int(np.argmin(np.hypot(*(proj - p).T)))
    seg, cur, left = int(idx[k]), proj[k], dist
    while True:
        rest = float(np.hypot(*(b[seg] - cur)))
        if left <= rest or seg == len(a) - 1:
            return (cur + (b[seg] - cur) * min(left / max(rest, 1e-9), 1.0)), int(idx[k])
        left -= rest
        seg += 1
        cur = a[seg]


class RRTStarPursuit(ClassicPolicy):
    """`rrtstar`: RRT* for the leader, pure pursuit for everyone."""

    name = "rrtstar"

    def __init__(self, params: RRTStarPursuitParams = RRTStarPursuitParams()) -> None:
        super().__init__()
        self.p = params
        self.plans = 0  # plans made since bind (for reports)

    def _reset(self) -> None:
        E = self.env.num_envs
        self.paths: list[np.ndarray | None] = [None] * E
        self.reached = np.zeros(E, bool)
        self.seg = np.zeros(E, np.int64)
        self.retry_at = np.zeros(E, np.int64)
        self.count = np.zeros(E, np.int64)
        self.plans = 0

    def _radii(self, base: float, p: np.ndarray, goal: np.ndarray, centres: np.ndarray) -> np.ndarray:
        """Inflated radii, shrunk where the vehicle or the goal is already inside one (so a plan can leave it)."""
        r = np.full(len(centres), base)
        for q in (p, goal):
            r = np.minimum(r, np.maximum(np.hypot(*(centres - q).T) - 2.0, 0.0))
        return r

    def _plan(self, e: int, p: np.ndarray, goal: np.ndarray, centres: np.ndarray) -> None:
        rng = np.random.default_rng([int(self.env.episode_seed[e]), int(self.count[e])])
        m = self.p.edge_margin
        path, reached = rrtstar.plan(p, goal, centres, self._radii(COLLISION_RADIUS + self.p.margin, p, goal, centres),
                                     (m, AIRSPACE_X - m, m, AIRSPACE_Y - m), rng, self.p.planner)
        if len(path) < 2:
            path = np.stack([p, goal])
        self.paths[e], self.reached[e], self.seg[e] = path, reached, 0
        self.count[e] += 1
        self.plans += 1
        self.retry_at[e] = self.env.t[e] + (0 if reached else self.p.retry_steps)

    def _leader(self, zl, zf, fm, rows) -> np.ndarray:
        x, y, v, psi = zl[:, 0], zl[:, 1], zl[:, 2], zl[:, 3]
        centres_all, mask_all = self._obstacles(rows)
        tx, ty = zl[:, 4].copy(), zl[:, 5].copy()
        for k, e in enumerate(rows):
            p, goal = np.array([x[k], y[k]]), zl[k, 4:6]
            centres = centres_all[k][mask_all[k]]
            if np.hypot(*(p - goal)) < GOAL_RADIUS or (len(centres) and np.hypot(*(centres - p).T).min() < COLLISION_RADIUS):
                continue  # arrived, or crashed: the episode is over, fly at the goal
            path = self.paths[e]
            if path is None:
                self._plan(e, p, goal, centres)
            elif self.env.t[e] >= self.retry_at[e]:
                rest = np.vstack([p, path[self.seg[e] + 1:]])
                if not self.reached[e] or not rrtstar.path_clear(
                        rest, centres, self._radii(COLLISION_RADIUS + self.p.replan_margin, p, goal, centres)):
                    self._plan(e, p, goal, centres)
            target, self.seg[e] = _lookahead(self.paths[e], p, int(self.seg[e]), self.p.lookahead)
            tx[k], ty[k] = target
        lim = LEADER_LIMITS
        return np.stack([acceleration_towards(v, np.full_like(v, self.p.leader_speed), lim),
                         pure_pursuit_rate(x, y, psi, v, tx, ty, lim)], axis=-1)

    def _followers(self, zs, zl, zo, om, lv, rows, slot) -> np.ndarray:
        lim = FOLLOWER_LIMITS
        slots = formation_slots(self.env.max_followers)[self.slot_of[rows, slot]]
        sx, sy, lpsi, lvel = slot_points(zs, zl, lv, slots)
        x, y, v, psi = zs[:, 0], zs[:, 1], zs[:, 2], zs[:, 3]
        c, s = np.cos(lpsi), np.sin(lpsi)
        lead = lvel * self.p.slot_lead_time
        gap = (sx - x) * c + (sy - y) * s  # how far the slot is ahead of the follower, along the leader's heading
        return np.stack([acceleration_towards(v, lvel + self.p.gap_gain * gap, lim),
                         pure_pursuit_rate(x, y, psi, v, sx + c * lead, sy + s * lead, lim)], axis=-1)


# ---------------------------------------------------------------------------------------------
# Artificial potential fields
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class APFParams:
    leader_speed: float = LEADER_LIMITS.v_max  # m/s, the attraction's magnitude for the leader
    slot_gain: float = 0.5  # 1/s: follower field = leader velocity + gain * (slot - position) ...
    slot_pull_max: float = 15.0  # ... with the slot term capped at this many m/s
    obstacle_influence: float = 40.0  # m of clearance (distance to the collision disc) where obstacles start to push
    obstacle_push: float = 40.0  # m/s of push at 10 m clearance (the field grows as 1/rho^2 below it)
    tangential: float = 1.0  # the tangential part's size relative to the radial push
    edge_influence: float = 50.0  # m from the airspace edge
    edge_push: float = 15.0  # m/s at 15 m from the edge
    teammate_influence: float = 25.0  # m between vehicle centres
    teammate_push: float = 30.0  # m/s at 5 m


def _push(rho: np.ndarray, influence: float, push: float, ref: float) -> np.ndarray:
    """Magnitude of a repulsive field ~ (1/rho - 1/rho0) / rho^2, scaled to `push` at rho = ref, zero beyond rho0."""
    rho = np.maximum(rho, 0.5)
    shape = lambda r: (1.0 / r - 1.0 / influence) / (r * r)  # noqa: E731
    return np.where(rho < influence, push * shape(rho) / shape(ref), 0.0)


class PotentialField(ClassicPolicy):
    """`apf`: the negative gradient of attraction + repulsion potentials as each vehicle's desired velocity."""

    name = "apf"

    def __init__(self, params: APFParams = APFParams()) -> None:
        super().__init__()
        self.p = params

    def _repulsion(self, x, y, towards, centres, mask, mates, mates_mask) -> tuple[np.ndarray, np.ndarray]:
        """Sum of obstacle (radial + tangential), edge and teammate pushes at (x, y), in m/s.

        towards (B, 2): the attraction's direction, which picks the side the tangential part turns to."""
        p = self.p
        dx, dy = x[:, None] - centres[..., 0], y[:, None] - centres[..., 1]
        d = np.maximum(np.hypot(dx, dy), 1e-6)
        mag = np.where(mask, _push(d - COLLISION_RADIUS, p.obstacle_influence, p.obstacle_push, 10.0), 0.0)
        ux, uy = dx / d, dy / d
        side = np.sign(-uy * towards[:, None, 0] + ux * towards[:, None, 1])  # CCW tangent (-uy, ux) towards the goal side
        side = np.where(side == 0, 1.0, side)
        fx = (mag * (ux - p.tangential * side * uy)).sum(-1)
        fy = (mag * (uy + p.tangential * side * ux)).sum(-1)
        for dist, ex, ey in ((x, 1.0, 0.0), (AIRSPACE_X - x, -1.0, 0.0), (y, 0.0, 1.0), (AIRSPACE_Y - y, 0.0, -1.0)):
            m = _push(dist, p.edge_influence, p.edge_push, 15.0)
            fx, fy = fx + m * ex, fy + m * ey
        if mates.shape[1]:
            mx, my = x[:, None] - mates[..., 0], y[:, None] - mates[..., 1]
            md = np.maximum(np.hypot(mx, my), 1e-6)
            mm = np.where(mates_mask, _push(md, p.teammate_influence, p.teammate_push, 5.0), 0.0)
            fx, fy = fx + (mm * mx / md).sum(-1), fy + (mm * my / md).sum(-1)
        return fx, fy

    def _steer(self, x, y, v, psi, vx, vy, lim: RoleLimits) -> np.ndarray:
        return np.stack([acceleration_towards(v, np.hypot(vx, vy), lim), turn_rate_towards(psi, np.arctan2(vy, vx), lim)], axis=-1)

    def _leader(self, zl, zf, fm, rows) -> np.ndarray:
        x, y, v, psi = zl[:, 0], zl[:, 1], zl[:, 2], zl[:, 3]
        gx, gy = zl[:, 4] - x, zl[:, 5] - y
        gd = np.maximum(np.hypot(gx, gy), 1e-6)
        towards = np.stack([gx / gd, gy / gd], axis=-1)
        centres, mask = self._obstacles(rows)
        rx, ry = self._repulsion(x, y, towards, centres, mask, zf[..., :2], fm)
        return self._steer(x, y, v, psi, self.p.leader_speed * towards[:, 0] + rx, self.p.leader_speed * towards[:, 1] + ry,
                           LEADER_LIMITS)

    def _followers(self, zs, zl, zo, om, lv, rows, slot) -> np.ndarray:
        slots = formation_slots(self.env.max_followers)[self.slot_of[rows, slot]]
        sx, sy, lpsi, lvel = slot_points(zs, zl, lv, slots)
        x, y, v, psi = zs[:, 0], zs[:, 1], zs[:, 2], zs[:, 3]
        ex, ey = sx - x, sy - y
        pull = np.hypot(ex, ey) * self.p.slot_gain
        scale = np.minimum(1.0, self.p.slot_pull_max / np.maximum(pull, 1e-6)) * self.p.slot_gain
        ax, ay = lvel * np.cos(lpsi) + scale * ex, lvel * np.sin(lpsi) + scale * ey
        an = np.maximum(np.hypot(ax, ay), 1e-6)
        centres, mask = self._obstacles(rows)
        mates = np.concatenate([zs[:, None, 4:6], zo[..., :2]], axis=1)  # the leader (from the follower's own view) and the teammates heard
        mates_mask = np.concatenate([np.ones((len(zs), 1), bool), om], axis=1)
        rx, ry = self._repulsion(x, y, np.stack([ax / an, ay / an], axis=-1), centres, mask, mates, mates_mask)
        return self._steer(x, y, v, psi, ax + rx, ay + ry, FOLLOWER_LIMITS)


CLASSIC_POLICIES = {"rrtstar": RRTStarPursuit, "apf": PotentialField}


def classic_policy(name: str) -> ClassicPolicy:
    """A fresh controller by method name ('rrtstar' or 'apf')."""
    if name not in CLASSIC_POLICIES:
        raise ValueError(f"unknown classic controller {name!r}: expected one of {list(CLASSIC_POLICIES)}")
    return CLASSIC_POLICIES[name]()

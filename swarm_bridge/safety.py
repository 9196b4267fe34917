"""The runtime separation filter: the smallest change to a vehicle's [u, omega] that keeps it clear of
its teammates and of the obstacle it senses. numpy only; batched, so the simulator's evaluation runs
for every vehicle of every episode the same code one onboard agent runs for itself.

Method: a control-barrier-function QP in the two action variables, with the collision-cone barrier
for acceleration-controlled unicycles of Tayal, Singh, Kolathaya and Bhatnagar ("Control Barrier
Functions in Dynamic UAVs for Kinematic Obstacle Avoidance: A Collision Cone Approach", ACC 2024) and
the reciprocal split of each pair's condition between its two vehicles of Wang, Ames and Egerstedt
("Safety Barrier Certificates for Collisions-Free Multirobot Systems", IEEE T-RO 2017).

For a neighbour at relative position p and relative velocity q (its minus ours) and a keep-out radius
r, the barrier is h = p.q + |q| sqrt(|p|^2 - r^2): h >= 0 exactly when q points outside the cone of
directions that would bring the two within r. Our acceleration a = u e + v omega n (e the heading, n
its left normal) enters dh/dt linearly, so dh/dt >= -gamma h is a half-plane in (u, omega). Inside
the radius the cone is undefined and the barrier becomes h = p.q (stop closing in). Only neighbours
that could reach the radius within `horizon_s` constrain us, so far-off traffic never bends the path.

Sharing a pair's load: a teammate runs this filter too, so we ask of ourselves only `share` (half) of
the pair's condition and leave the rest to it; the two then swerve apart instead of both dodging the
same way. A follower takes the whole of its condition against the leader (which still takes its
half): the leader is slower to turn and is the mission, so a dodge is not left to it. A teammate
not heard for `trust_age_s` may have lost its link or its filter, and an obstacle does not cooperate:
their conditions are ours in full.

The QP minimises the change in normalised action, |(du / u_max, domega / omega_max)|^2, subject to the
half-planes and to what the airframe can do this step: |u| <= u_max, |omega| <= omega_max, and the
speed floor and ceiling (at the floor braking is not available: these vehicles cannot stop). A 2-D
QP has its optimum at the unconstrained point, on one constraint line or at the crossing of two, so
it is solved exactly by checking those candidates, batched. With no neighbour in reach, or when the
policy's action already meets every half-plane, the action is returned bit-equal.

What it guarantees, and where it cannot: in continuous time, with every vehicle filtering and every QP
feasible, h >= 0 holds once it holds, so no pair closes to within r. It cannot when the QP is
infeasible: two vehicles already inside each other's turning circle on a collision course (at 30 m/s
a follower turns on a 28.6 m radius, at the 10 m/s floor on 9.5 m), more neighbours closing in than
the turn rate can dodge at once, or a neighbour that does not filter and steers at us. Then the filter
flies the action that violates the half-planes least (the largest worst-case slack) and reports
`feasible = False`; there is no guarantee. The 10 Hz hold and a teammate's sample age are covered by
widening r (a fixed buffer, one step of relative motion, and the worst drift of an unseen unicycle
over the sample's age), not by proof."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.config_schema import ConfigError, Number, Spec, check_table, read_toml
from sim.contract import (
    COLLISION_RADIUS, DT, FOLLOWER, FOLLOWER_LIMITS, LEADER, LEADER_LIMITS, SENSOR_RANGE, limit_arrays, scale_action,
    unscale_action,
)

if TYPE_CHECKING:
    from sim.env import BatchedSwarmEnv

_TOL = 1e-9
# An unseen teammate may do anything its role allows; we do not know its role, so take the widest.
_WORST_U = max(LEADER_LIMITS.u_max, FOLLOWER_LIMITS.u_max)
_WORST_OMEGA = max(LEADER_LIMITS.omega_max, FOLLOWER_LIMITS.omega_max)


@dataclass(frozen=True)
class SafetyParams:
    """Filter settings ([safety] in the agent TOML; `swarm-eval / swarm-sitl --safety on` use these)."""

    d_safe: float = 5.0  # m, horizontal distance kept from every teammate
    margin: float = 5.0  # m, kept beyond the obstacle collision radius
    obstacle_radius: float = COLLISION_RADIUS  # m, what counts as hitting an obstacle (the world's rule)
    gamma: float = 2.0  # 1/s, how fast a barrier may fall towards 0 (larger: later, harder swerves)
    # s, only neighbours that could reach the keep-out radius this soon constrain. 1.5 s rather than 4 s: at 4 s a
    # follower moving up to its slot 24 m behind the leader may close at only (d - 7 m) / 4 s, and one at the edge
    # of an obstacle's cone is carried round it the long way, so a formation that keeps its distance lost a fifth
    # of its FKR to the filter (docs/safety.md, section 3); the adversarial cases hold at 1.5 s
    horizon_s: float = 1.5
    max_age_s: float = 2.0  # s, older teammate samples are forgotten
    share: float = 0.5  # our part of a teammate pair's condition (the teammate takes the rest)
    trust_age_s: float = 0.3  # s, a teammate heard less recently may have lost its filter: we take it all
    buffer: float = 1.0  # m, added to every keep-out radius: a pair riding the boundary dips by up to this between ticks
    right_of_way_deg: float = 0.0  # deg, each teammate is seen this much further to our left, so both dodge right (0: off)

    def validate(self, where: str = "safety settings") -> None:
        """Raise ConfigError (a ValueError) naming the first setting out of SAFETY_SCHEMA's range."""
        for key, spec in SAFETY_SCHEMA.items():
            spec.check(getattr(self, key), where, f"safety.{key}")


# The filter's settings: bounds declared once (sim.config_schema), for the agent's [safety] table and SafetyParams.
SAFETY_SCHEMA: dict[str, Spec] = {
    "d_safe": Number(0.5, 100.0, unit="m"), "margin": Number(0.0, 100.0, unit="m"),
    "obstacle_radius": Number(0.0, 500.0, unit="m"), "gamma": Number(0.01, 100.0, unit="1/s"),
    "horizon_s": Number(0.1, 60.0, unit="s"), "max_age_s": Number(0.0, 60.0, unit="s"), "share": Number(0.05, 1.0),
    "trust_age_s": Number(0.0, 60.0, unit="s"), "buffer": Number(0.0, 20.0, unit="m"),
    "right_of_way_deg": Number(0.0, 45.0, unit="deg"),
}


def load_safety_config(path: str | Path) -> SafetyParams:
    """The filter settings of a TOML file's [safety] table (the agent config's, `enabled` aside: whoever reads this
    file turns the filter on or off itself), validated; what swarm-eval and swarm-sitl --safety-config take, so the
    simulator and every agent of a SITL run fly the same filter."""
    p = Path(path)
    doc = read_toml(p)
    if not isinstance(doc.get("safety"), dict):
        raise ConfigError(f"{p}: needs a [safety] table")
    if "enabled" in doc["safety"]:
        raise ConfigError(f"{p}: key 'safety.enabled' has no effect here: --safety on|off turns the filter on or off")
    return SafetyParams(**check_table(SAFETY_SCHEMA, doc["safety"], str(p), prefix="safety."))


def add_filter_flags(parser: Any, default: str, where: str) -> None:
    """--safety on|off and --safety-config TOML, the same two flags on swarm-eval and swarm-sitl, so the simulator and
    a SITL run fly the same filter from the same file."""
    parser.add_argument("--safety", choices=("on", "off"), default=default,
                        help=f"the separation filter on {where} (default {default})")
    parser.add_argument("--safety-config", metavar="TOML",
                        help="with --safety on: the filter settings of this file's [safety] table (an agent config), "
                             "else the defaults")


def filter_from_flags(args: Any) -> SafetyParams | None:
    """The filter a command flies from its --safety / --safety-config flags (add_filter_flags): None when off, the
    file's settings or the defaults when on. A --safety-config with the filter off is refused (ConfigError)."""
    if args.safety != "on":
        if args.safety_config is not None:
            raise ConfigError("--safety-config has no effect without --safety on")
        return None
    return load_safety_config(args.safety_config) if args.safety_config else SafetyParams()


def safety_toml(params: SafetyParams) -> str:
    """An agent config (empty [agent], full [safety]) that gives an agent these filter settings (swarm-agent --config)."""
    return "[agent]\n\n[safety]\n" + "".join(f"{k} = {float(getattr(params, k))!r}\n" for k in SAFETY_SCHEMA)


@dataclass
class FilterResult:
    """Filtered actions and what the filter did, per vehicle (arrays lead with the batch shape)."""

    action: np.ndarray  # (..., 2) physical [u, omega]; bit-equal to the input where nothing intervened
    intervened: np.ndarray  # (...,) bool, the action was changed
    feasible: np.ndarray  # (...,) bool, every constraint could be met
    neighbours: np.ndarray  # (...,) int, how many neighbours constrained the vehicle


def _pair(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(..., 2) from two same-shape arrays: np.stack's result at a fraction of its overhead on the tiny arrays of
    one vehicle's tick."""
    x, y = np.asarray(x), np.asarray(y)
    out = np.empty(np.broadcast_shapes(x.shape, y.shape) + (2,), dtype=np.result_type(x, y))
    out[..., 0] = x
    out[..., 1] = y
    return out


@functools.lru_cache(maxsize=64)
def _pairs_of(rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) of `rows` constraint lines, built once per size (np.triu_indices is slow to build)."""
    i, j = np.triu_indices(rows, k=1)
    i.flags.writeable = j.flags.writeable = False
    return i, j


_BOX_A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # u >= lo, -u >= -hi, omega >= -1, -omega >= -1
_BOX_A.flags.writeable = False


def velocity(state: np.ndarray) -> np.ndarray:
    """World-frame velocity (..., 2) of states [x, y, v, psi]."""
    return _pair(state[..., 2] * np.cos(state[..., 3]), state[..., 2] * np.sin(state[..., 3]))


@dataclass(frozen=True)
class _Reach:
    """Where each neighbour is relative to us and whether it can reach its keep-out radius within the horizon:
    pr / q (N, K, 2) relative position and velocity, dist / speed / r (N, K), active (N, K)."""

    pr: np.ndarray
    q: np.ndarray
    dist: np.ndarray
    speed: np.ndarray
    r: np.ndarray
    active: np.ndarray


def _reach(own: np.ndarray, other_pos: np.ndarray, other_vel: np.ndarray, radius: np.ndarray, valid: np.ndarray,
           p: SafetyParams, bias_rad: float = 0.0) -> _Reach:
    """own (N, 4), other_pos / other_vel (N, K, 2), radius / valid (N, K). Computed before any barrier so that a
    vehicle with nobody in reach (the common case) skips the rest of the filter."""
    pr = other_pos - own[:, None, :2]  # (N, K, 2) neighbour relative to us
    if bias_rad:  # the right-of-way rule: the neighbour seen rotated to our left, so the cheaper dodge is to the right
        c_, s_ = np.cos(bias_rad), np.sin(bias_rad)
        pr = _pair(c_ * pr[..., 0] - s_ * pr[..., 1], s_ * pr[..., 0] + c_ * pr[..., 1])
    q = other_vel - velocity(own)[:, None]
    dist = np.hypot(pr[..., 0], pr[..., 1])
    speed = np.hypot(q[..., 0], q[..., 1])
    r = radius + p.buffer + speed * DT  # plus one step of relative motion: the 10 Hz hold
    closing = np.maximum(0.0, -(pr * q).sum(-1) / np.maximum(dist, _TOL))
    active = valid & (dist < r + closing * p.horizon_s + 1.0)
    return _Reach(pr, q, dist, speed, r, active)


def _barrier_rows(own: np.ndarray, g: _Reach, share: np.ndarray, p: SafetyParams):
    """Half-planes a . (u, omega) >= b, one per neighbour of `g` (see _reach), share (N, K) our part of each pair's
    condition. Returns a (N, K, 2), b (N, K), active (N, K); inactive rows read 0 >= -1."""
    psi, v = own[:, None, 3], own[:, None, 2]
    cos, sin = np.cos(psi), np.sin(psi)
    e = _pair(cos, sin)  # (N, 1, 2)
    n = _pair(-sin, cos)
    pr, q, dist, speed, r, active = g.pr, g.q, g.dist, g.speed, g.r, g.active
    outside = dist > r + _TOL
    root = np.sqrt(np.maximum(dist * dist - r * r, 0.0))
    unit_q = q / np.maximum(speed, _TOL)[..., None]
    h = (pr * q).sum(-1) + np.where(outside, speed * root, 0.0)  # cone outside, p.q inside
    dh_dp = q + np.where(outside, speed / np.maximum(root, _TOL), 0.0)[..., None] * pr
    dh_dq = pr + np.where(outside, root, 0.0)[..., None] * unit_q
    c = (dh_dp * q).sum(-1) + p.gamma * h  # dh/dt with nobody accelerating, plus gamma h
    # our acceleration enters dh/dt as -dh_dq . (u e + v omega n)
    a = _pair(-(dh_dq * e).sum(-1), -v * (dh_dq * n).sum(-1))
    b = -share * c
    return np.where(active[..., None], a, 0.0), np.where(active, b, -1.0), active


def _solve_qp(x0: np.ndarray, a: np.ndarray, b: np.ndarray, n_box: int):
    """min |x - x0|^2 s.t. a . x >= b, batched: x0 (N, 2), a (N, C, 2), b (N, C); the last n_box
    rows are the airframe's box, never given up. Returns (x, feasible)."""
    N, C, _ = a.shape
    norm = np.hypot(a[..., 0], a[..., 1])
    live = norm > _TOL
    an = np.where(live[..., None], a / np.maximum(norm, _TOL)[..., None], 0.0)
    bn = np.where(live, b / np.maximum(norm, _TOL), np.minimum(b, 0.0))  # a dead row 0 >= b holds iff b <= 0
    # candidates: x0, its projection onto each line, the crossing of each pair of lines
    slack0 = (an * x0[:, None]).sum(-1) - bn
    proj = np.where(live[..., None], x0[:, None] - np.minimum(slack0, 0.0)[..., None] * an, x0[:, None])
    i, j = _pairs_of(C)
    a1, a2, b1, b2 = an[:, i], an[:, j], bn[:, i], bn[:, j]
    det = a1[..., 0] * a2[..., 1] - a1[..., 1] * a2[..., 0]
    ok = np.abs(det) > 1e-9
    sd = np.where(ok, det, 1.0)
    cross = _pair((b1 * a2[..., 1] - b2 * a1[..., 1]) / sd, (a1[..., 0] * b2 - a2[..., 0] * b1) / sd)
    cross = np.where(ok[..., None], cross, x0[:, None])
    cand = np.concatenate([x0[:, None], proj, cross], axis=1)  # (N, 1 + C + P, 2)
    slack = np.einsum("nkd,ncd->nkc", cand, an) - bn[:, None]  # (N, candidates, C)
    meets = (slack >= -1e-7).all(-1)
    cost = ((cand - x0[:, None]) ** 2).sum(-1)
    x = cand[np.arange(N), np.argmin(np.where(meets, cost, np.inf), axis=1)]
    feasible = meets.any(axis=1)
    if not feasible.all():
        # nothing meets every barrier: inside the box, the candidate whose worst barrier slack is largest
        in_box = (slack[..., C - n_box:] >= -1e-7).all(-1)
        soft = slack[..., :C - n_box]
        score = np.where(in_box, soft.min(-1) - 1e-6 * cost, -np.inf)
        x = np.where(feasible[:, None], x, cand[np.arange(N), np.argmax(score, axis=1)])
    return x, feasible


def filter_actions(own: np.ndarray, action: np.ndarray, roles: np.ndarray,
                   mates: np.ndarray, mate_age_s: np.ndarray, mate_valid: np.ndarray,
                   obstacles: np.ndarray, obstacle_valid: np.ndarray, params: SafetyParams | None = None,
                   mate_roles: np.ndarray | None = None) -> FilterResult:
    """Filter N vehicles' physical actions [u, omega] (N, 2).

    own (N, 4) [x, y, v, psi] of each vehicle; roles (N,) LEADER / FOLLOWER (their limits);
    mates (N, K, 4) the teammates each hears, mate_age_s (N, K) how old each sample is (vehicle
    time), mate_valid (N, K), mate_roles (N, K) (None: all followers); obstacles (N, M, 2)
    centres each senses, obstacle_valid (N, M)."""
    p = params or SafetyParams()
    own = np.asarray(own, dtype=np.float64).reshape(-1, 4)
    N = own.shape[0]
    action = np.asarray(action, dtype=np.float64).reshape(N, 2)
    roles = np.broadcast_to(np.asarray(roles), (N,))
    mates = np.asarray(mates, dtype=np.float64).reshape(N, -1, 4)
    age = np.clip(np.asarray(mate_age_s, dtype=np.float64).reshape(N, -1), 0.0, None)
    m_ok = np.asarray(mate_valid, dtype=bool).reshape(N, -1) & (age <= p.max_age_s)
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(N, -1, 2)
    o_ok = np.asarray(obstacle_valid, dtype=bool).reshape(N, -1)

    # teammates extrapolated over their sample's age, r widened by the worst drift of a unicycle
    # unseen that long: 0.5 (u_max + v omega_max) age^2
    m_vel = velocity(mates)
    m_pos = mates[..., :2] + m_vel * age[..., None]
    drift = 0.5 * (_WORST_U + mates[..., 2] * _WORST_OMEGA) * age * age
    reach = [_reach(own, m_pos, m_vel, p.d_safe + drift, m_ok, p, np.radians(p.right_of_way_deg))]
    if obstacles.shape[1]:
        reach.append(_reach(own, obstacles, np.zeros_like(obstacles), np.full(o_ok.shape, p.obstacle_radius + p.margin),
                            o_ok, p))
    if not any(g.active.any() for g in reach):  # nobody in reach: the action flies bit-equal
        return FilterResult(action.copy(), np.zeros(N, bool), np.ones(N, bool), np.zeros(N, np.int64))
    v_min, v_max, u_max, om_max = limit_arrays(roles)
    share = np.where(age <= p.trust_age_s, p.share, 1.0)
    if mate_roles is not None:
        follower_vs_leader = (roles == FOLLOWER)[:, None] & (np.asarray(mate_roles).reshape(N, -1) == LEADER)
        share = np.where(follower_vs_leader, 1.0, share)
    rows = [_barrier_rows(own, reach[0], share, p)]
    if len(reach) > 1:
        rows.append(_barrier_rows(own, reach[1], np.ones(o_ok.shape), p))
    a = np.concatenate([r[0] for r in rows], axis=1)
    b = np.concatenate([r[1] for r in rows], axis=1)
    n_active = np.concatenate([r[2] for r in rows], axis=1).sum(-1)

    # in normalised action x = (u / u_max, omega / omega_max)
    a = a * _pair(u_max, om_max)[:, None]
    x0 = np.clip(_pair(action[:, 0] / u_max, action[:, 1] / om_max), -1.0, 1.0)
    # what the airframe can do this step: the speed floor and ceiling bound u too
    u_lo = np.maximum(-1.0, (v_min - own[:, 2]) / (DT * u_max))
    u_hi = np.minimum(1.0, (v_max - own[:, 2]) / (DT * u_max))
    u_lo = np.minimum(u_lo, u_hi)
    box_a = np.broadcast_to(_BOX_A, (N, 4, 2))
    box_b = np.stack([u_lo, -u_hi, np.full(N, -1.0), np.full(N, -1.0)], axis=-1)
    # a u past the floor or ceiling is flown as the floor or ceiling: test the action as flown
    x_flown = _pair(np.clip(x0[:, 0], u_lo, u_hi), x0[:, 1])

    out = action.copy()
    intervened = np.zeros(N, bool)
    feasible = np.ones(N, bool)
    idx = np.flatnonzero(n_active > 0)
    if idx.size:
        meets = ((a[idx] * x_flown[idx, None]).sum(-1) >= b[idx] - 1e-9).all(-1)
        idx = idx[~meets]  # the policy's own action keeps every barrier: it flies, bit-equal
    if idx.size:
        x, ok = _solve_qp(x_flown[idx], np.concatenate([a[idx], box_a[idx]], axis=1),
                          np.concatenate([b[idx], box_b[idx]], axis=1), 4)
        out[idx, 0] = x[:, 0] * u_max[idx]
        out[idx, 1] = x[:, 1] * om_max[idx]
        intervened[idx] = True
        feasible[idx] = ok
    return FilterResult(out, intervened, feasible, n_active)


@functools.lru_cache(maxsize=16)
def _teammates_index(vehicles: int) -> np.ndarray:
    """(V, V - 1): row i lists every vehicle but i (built once per swarm size; filter_swarm runs every step)."""
    idx = np.array([[j for j in range(vehicles) if j != i] for i in range(vehicles)], dtype=np.int64)
    idx = idx.reshape(vehicles, vehicles - 1)
    idx.flags.writeable = False  # shared between calls
    return idx


def filter_swarm(leader: np.ndarray, followers: np.ndarray, follower_mask: np.ndarray, actions: np.ndarray,
                 obstacles: np.ndarray, obstacle_mask: np.ndarray, params: SafetyParams | None = None) -> FilterResult:
    """Every vehicle of E episodes filters its own action, as each agent does onboard: leader (E, 4),
    followers (E, F, 4), follower_mask (E, F), physical actions (E, 1 + F, 2) (slot 0 the leader),
    obstacles (E, O, 2), obstacle_mask (E, O). Each hears every active teammate at age 0 and
    senses its nearest obstacle within SENSOR_RANGE (what OBSTACLE_DISTANCE gives the agent).
    Returns a FilterResult shaped (E, 1 + F, ...); padded followers keep their action."""
    E, F = followers.shape[:2]
    V = 1 + F
    both = np.concatenate([leader[:, None], followers], axis=1)  # (E, V, 4)
    alive = np.concatenate([np.ones((E, 1), bool), np.asarray(follower_mask, bool)], axis=1)
    others = _teammates_index(V)
    mates = both[:, others]  # (E, V, V - 1, 4)
    mate_ok = alive[:, others] & alive[:, :, None]
    obstacles = np.asarray(obstacles, dtype=np.float64)
    d = np.hypot(obstacles[:, None, :, 0] - both[..., None, 0], obstacles[:, None, :, 1] - both[..., None, 1])
    d = np.where(np.asarray(obstacle_mask, bool)[:, None], d, np.inf)  # (E, V, O)
    if d.shape[-1]:
        k = np.argmin(d, axis=-1)
        nearest = np.take_along_axis(np.broadcast_to(obstacles[:, None], (E, V) + obstacles.shape[1:]), k[..., None, None], axis=2)
        seen = np.take_along_axis(d, k[..., None], axis=-1)[..., 0] < SENSOR_RANGE
    else:
        nearest, seen = np.zeros((E, V, 1, 2)), np.zeros((E, V), bool)
    roles = np.broadcast_to(np.array([LEADER] + [FOLLOWER] * F), (E, V))
    actions = np.asarray(actions, dtype=np.float64)
    res = filter_actions(both.reshape(E * V, 4), actions.reshape(E * V, 2), roles.reshape(-1),
                         mates.reshape(E * V, V - 1, 4), np.zeros((E * V, V - 1)), mate_ok.reshape(E * V, V - 1),
                         nearest.reshape(E * V, 1, 2), (seen & alive).reshape(E * V, 1), params,
                         mate_roles=roles[:, others].reshape(E * V, V - 1))
    keep = alive.reshape(-1)
    action = np.where(keep[:, None], res.action, actions.reshape(E * V, 2))
    return FilterResult(action.reshape(E, V, 2), (res.intervened & keep).reshape(E, V), (res.feasible | ~keep).reshape(E, V),
                        np.where(keep, res.neighbours, 0).reshape(E, V))


def filter_world(world: BatchedSwarmEnv, actions: np.ndarray, params: SafetyParams | None = None) -> FilterResult:
    """`filter_swarm` on the state of a batched world (sim.env.BatchedSwarmEnv, or anything with its `leader`,
    `followers`, `follower_mask`, `obstacles` and `obstacle_mask`): physical actions (E, 1 + F, 2) in."""
    return filter_swarm(world.leader, world.followers, world.follower_mask, actions, world.obstacles,
                        world.obstacle_mask, params)


def filter_world_normalised(world: BatchedSwarmEnv, actions: np.ndarray, params: SafetyParams | None = None) -> np.ndarray:
    """The normalised [-1, 1] actions (E, 1 + F, 2) a policy gives, after every vehicle's filter, normalised again
    and in the input's dtype: what a batched world steps when its vehicles fly the filter (training, demos)."""
    flown = filter_world(world, scale_action(actions, world.roles), params).action
    return unscale_action(flown, world.roles).astype(np.asarray(actions).dtype)


@dataclass
class InterventionStats:
    """Running counts of one filter's work: ticks, interventions, infeasible ticks, and the sum and the largest of
    the changes it made, per action component ([du, domega], physical units)."""

    ticks: int = 0
    interventions: int = 0
    infeasible: int = 0
    change_sum: np.ndarray = field(default_factory=lambda: np.zeros(2))
    change_max: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def add(self, before: np.ndarray, result: FilterResult, counted: np.ndarray | None = None) -> None:
        """Count one tick of `result` (any batch shape); `counted` (same shape, bool) limits it to live vehicles."""
        hit = result.intervened.reshape(-1)
        live = np.ones(hit.shape, bool) if counted is None else np.asarray(counted, bool).reshape(-1)
        self.ticks += int(live.sum())
        hit = hit & live
        if hit.any():
            d = np.abs(result.action.reshape(-1, 2)[hit] - np.asarray(before, dtype=np.float64).reshape(-1, 2)[hit])
            self.interventions += int(hit.sum())
            self.change_sum += d.sum(axis=0)
            self.change_max = np.maximum(self.change_max, d.max(axis=0))
        self.infeasible += int((~result.feasible.reshape(-1) & live).sum())

    def summary(self) -> dict[str, float | int]:
        mean = self.change_sum / max(self.interventions, 1)
        return {"ticks": self.ticks, "interventions": self.interventions,
                "intervention_rate": self.interventions / self.ticks if self.ticks else 0.0,
                "infeasible": self.infeasible, "mean_du": float(mean[0]), "mean_domega": float(mean[1]),
                "max_du": float(self.change_max[0]), "max_domega": float(self.change_max[1])}

"""The separation filter against adversarial "policies" flown in the world's own kinematics: head-on
pairs, five followers sent to one point, followers sent straight at the leader, a teammate whose
samples go stale mid-approach, an obstacle dead ahead; and bit-equal actions when nobody is in reach."""

from pathlib import Path

import numpy as np
import pytest

from sim.contract import (
    FOLLOWER, FOLLOWER_LIMITS, LEADER, LEADER_LIMITS, scale_action, step_dynamics, unscale_action, wrap_angle,
)
from sim.env import BatchedSwarmEnv
from sim.events import closest_approach
from swarm_bridge.safety import InterventionStats, SafetyParams, filter_actions, filter_swarm

ROOT = Path(__file__).resolve().parents[1]

D_SAFE = SafetyParams().d_safe
CORNERS = [[465.0, 201.0], [465.0, 399.0], [234.0, 399.0]]  # obstacles parked in the region's corners


def scene(world, vehicles):
    """One episode of `world`, no noise, static obstacles in the corners, vehicle collisions not
    ending it (so the closest approach over the whole flight is measured), vehicles placed."""
    env = BatchedSwarmEnv(world, 1, autoreset=False, noise_std=0.0, obstacle_motion="static",
                          vehicle_collision_radius=0.0, separation_radius=0.0)
    env.reset(seed=0)
    env.obstacles[0] = np.array(CORNERS)[:env.obstacles.shape[1]]
    env.leader[0] = vehicles[0]
    env.follower_mask[0] = False
    for k, v in enumerate(vehicles[1:]):
        env.followers[0, k] = v
        env.follower_mask[0, k] = True
    return env


def fly(env, policy, steps, safety=True):
    """Fly `policy(env) -> physical actions (1, 1 + F, 2)` through the filter; returns
    (closest approach of any pair over the flight, intervention stats)."""
    stats = InterventionStats()
    for _ in range(steps):
        act = policy(env)
        if safety:
            res = filter_swarm(env.leader, env.followers, env.follower_mask, act, env.obstacles, env.obstacle_mask)
            stats.add(act, res, np.concatenate([[[True]], env.follower_mask], axis=1))
            act = res.action
        r = env.step(unscale_action(act, env.roles))
        if r.info["done"][0]:
            break
    return float(env.totals.arrays["min_separation"][0]), stats


def pursue(state, target, lim):
    """Full acceleration, turning as hard as allowed towards `target`: a policy that wants a collision."""
    err = wrap_angle(np.arctan2(target[1] - state[1], target[0] - state[0]) - state[3])
    return [lim.u_max, float(np.clip(3.0 * err, -lim.omega_max, lim.omega_max))]


def actions(env, rows):
    out = np.zeros((1, 1 + env.max_followers, 2))
    out[0, :len(rows)] = rows
    return out


@pytest.mark.parametrize("start", [
    [[300.0, 300.0, 15.0, 0.0], [420.0, 300.0, 25.0, np.pi]],  # 120 m apart, closing at 40 m/s
    [[300.0, 300.0, 20.0, 0.0], [330.0, 302.0, 30.0, np.pi]],  # 30 m apart, closing at 50 m/s
])
def test_head_on_pair_keeps_d_safe(start):
    straight = lambda e: actions(e, [[0.0, 0.0], [0.0, 0.0]])  # noqa: E731
    unfiltered, _ = fly(scene("world1", start), straight, 120, safety=False)
    assert unfiltered < 3.0  # the scenario is a collision without the filter
    sep, stats = fly(scene("world1", start), straight, 120)
    assert sep >= D_SAFE and stats.interventions > 0


def test_five_followers_sent_to_one_point_keep_d_safe():
    point = np.array([300.0, 300.0])
    ang = np.linspace(0.0, 2 * np.pi, 6)[:5]
    start = [[150.0, 150.0, 12.0, 0.5]] + [[300 + 80 * np.cos(a), 300 + 80 * np.sin(a), 20.0, a + np.pi] for a in ang]
    policy = lambda e: actions(e, [[0.0, 0.0]] + [pursue(e.followers[0, k], point, FOLLOWER_LIMITS) for k in range(5)])  # noqa: E731
    unfiltered, _ = fly(scene("world5", start), policy, 300, safety=False)
    assert unfiltered < 1.0
    sep, stats = fly(scene("world5", start), policy, 300)
    assert sep >= D_SAFE
    assert stats.summary()["intervention_rate"] > 0.05  # it had to work for it


def test_followers_sent_straight_at_the_leader_keep_d_safe():
    start = [[200.0, 300.0, 12.0, 0.0], [100.0, 250.0, 25.0, 0.3], [350.0, 350.0, 20.0, np.pi]]
    policy = lambda e: actions(e, [[0.0, 0.0]] + [pursue(e.followers[0, k], e.leader[0, :2], FOLLOWER_LIMITS) for k in range(2)])  # noqa: E731
    unfiltered, _ = fly(scene("world2", start), policy, 300, safety=False)
    assert unfiltered < 1.0
    sep, _ = fly(scene("world2", start), policy, 300)
    assert sep >= D_SAFE


def test_a_teammate_whose_samples_go_stale_mid_approach_is_still_avoided():
    """B crosses A's path on a collision course (both would reach (360, 300) after 4 s) and stops
    being heard 80 m out; A, filtering on B's last sample (older every tick), must still keep
    d_safe. B does not filter at all: A takes the whole pair."""
    a = np.array([300.0, 300.0, 15.0, 0.0])
    b = np.array([360.0, 380.0, 20.0, -np.pi / 2])
    last_b, heard_at = b.copy(), 0
    closest = np.inf
    roles_a = np.array([LEADER])
    for t in range(150):
        if np.hypot(*(b[:2] - a[:2])) > 80.0:
            last_b, heard_at = b.copy(), t
        age = (t - heard_at) * 0.1
        res = filter_actions(a[None], np.zeros((1, 2)), roles_a, last_b[None, None], np.array([[age]]), np.ones((1, 1), bool),
                             np.zeros((1, 0, 2)), np.zeros((1, 0), bool))
        a_new = step_dynamics(a, res.action[0], LEADER)
        b_new = step_dynamics(b, np.zeros(2), FOLLOWER)
        closest = min(closest, float(closest_approach(a[:2], a_new[:2], b[:2], b_new[:2])))
        a, b = a_new, b_new
    assert heard_at < 149  # B did go silent during the approach
    assert closest >= D_SAFE


def test_obstacle_dead_ahead_is_avoided_with_its_margin():
    env = scene("world2", [[233.0, 300.0, 20.0, 0.0], [100.0, 100.0, 10.0, 0.0]])
    env.obstacles[0, 0] = [350.0, 300.0]  # on the leader's line
    assert env.obstacle_mask[0, 0]
    p = SafetyParams()
    closest = np.inf
    for _ in range(100):
        act = actions(env, [[0.0, 0.0], [0.0, 0.0]])
        act = filter_swarm(env.leader, env.followers, env.follower_mask, act, env.obstacles, env.obstacle_mask).action
        env.step(unscale_action(act, env.roles))
        closest = min(closest, float(np.hypot(*(env.leader[0, :2] - env.obstacles[0, 0]))))
    assert closest >= p.obstacle_radius  # no collision; the margin is what it aims for
    assert closest >= p.obstacle_radius + 0.5 * p.margin


@pytest.mark.parametrize("offset", [2.0, 0.0, -2.0])
def test_right_of_way_turns_both_vehicles_of_a_head_on_pair_right(offset):
    """right_of_way_deg > 0: whichever side the teammate is offset to, both vehicles of a head-on pair
    dodge to their own right (omega < 0), as the rule of the air has it; without it the side follows
    the offset (both left when the teammate is a little to our right), and the pair still keeps d_safe."""
    a, b = np.array([300.0, 300.0, 25.0, 0.0]), np.array([330.0, 300.0 + offset, 25.0, np.pi])

    def dodge(params):
        def one(own, mate):
            return filter_actions(own[None], np.zeros((1, 2)), np.array([FOLLOWER]), mate[None, None], np.zeros((1, 1)),
                                  np.ones((1, 1), bool), np.zeros((1, 0, 2)), np.zeros((1, 0), bool), params).action[0, 1]
        return one(a, b), one(b, a)

    assert all(w < 0 for w in dodge(SafetyParams(right_of_way_deg=5.0)))
    if offset < 0:
        assert all(w > 0 for w in dodge(SafetyParams()))
    straight = lambda e: actions(e, [[0.0, 0.0], [0.0, 0.0]])  # noqa: E731
    env = scene("world1", [a.copy(), b.copy()])
    closest = np.inf
    for _ in range(80):
        act = straight(env)
        res = filter_swarm(env.leader, env.followers, env.follower_mask, act, env.obstacles, env.obstacle_mask,
                           SafetyParams(right_of_way_deg=5.0))
        prev = env.leader[0, :2].copy(), env.followers[0, 0, :2].copy()
        env.step(unscale_action(res.action, env.roles))
        closest = min(closest, float(closest_approach(prev[0], env.leader[0, :2], prev[1], env.followers[0, 0, :2])))
    assert closest >= D_SAFE


def test_actions_are_bit_equal_when_nobody_is_in_reach():
    rng = np.random.default_rng(0)
    E, F = 64, 5
    leader = np.column_stack([rng.uniform(0, 700, E), rng.uniform(0, 600, E), rng.uniform(10, 20, E), rng.uniform(-3, 3, E)])
    # followers 300+ m from the leader and from each other: nothing can come within reach in 4 s
    followers = np.zeros((E, F, 4))
    followers[..., 0] = leader[:, None, 0] + 400.0 * np.arange(1, F + 1)
    followers[..., 1] = leader[:, None, 1] + 300.0
    followers[..., 2], followers[..., 3] = 15.0, rng.uniform(-3, 3, (E, F))
    act = scale_action(rng.uniform(-1, 1, (E, 1 + F, 2)), np.array([LEADER] + [FOLLOWER] * F))
    res = filter_swarm(leader, followers, np.ones((E, F), bool), act, np.zeros((E, 0, 2)), np.zeros((E, 0), bool))
    assert not res.intervened.any() and np.array_equal(res.action, act)
    assert res.action.tobytes() == act.tobytes()


def test_a_safe_action_inside_reach_is_left_bit_equal():
    """A teammate 5.5 m to our left on a parallel course is in reach; turning right, away from it, is safe."""
    own = np.array([[300.0, 300.0, 15.0, 0.0]])
    mate = np.array([[[300.0, 305.5, 15.0, 0.0]]])  # 5.5 m to our left, same velocity
    act = np.array([[0.7, -0.1]])
    res = filter_actions(own, act, np.array([LEADER]), mate, np.zeros((1, 1)), np.ones((1, 1), bool),
                         np.zeros((1, 0, 2)), np.zeros((1, 0), bool))
    assert res.neighbours[0] == 1 and not res.intervened[0] and res.action.tobytes() == act.tobytes()


def test_filtered_actions_stay_within_the_airframe_limits():
    rng = np.random.default_rng(1)
    N = 200
    own = np.column_stack([np.full(N, 300.0), np.full(N, 300.0), rng.uniform(10, 30, N), rng.uniform(-3, 3, N)])
    mates = own[:, None].copy()
    mates[:, 0, :2] += rng.uniform(-15, 15, (N, 2))
    mates[:, 0, 3] = rng.uniform(-3, 3, N)
    act = scale_action(rng.uniform(-1, 1, (N, 2)), FOLLOWER)
    res = filter_actions(own, act, np.full(N, FOLLOWER), mates, np.zeros((N, 1)), np.ones((N, 1), bool),
                         np.zeros((N, 0, 2)), np.zeros((N, 0), bool))
    assert res.intervened.any()
    assert (np.abs(res.action[:, 0]) <= FOLLOWER_LIMITS.u_max + 1e-9).all()
    assert (np.abs(res.action[:, 1]) <= FOLLOWER_LIMITS.omega_max + 1e-9).all()
    assert np.isfinite(res.action).all()


def test_settings_are_validated():
    with pytest.raises(ValueError, match="safety.d_safe"):
        SafetyParams(d_safe=-1.0).validate()
    with pytest.raises(ValueError, match="safety.share"):
        SafetyParams(share=0.0).validate()
    SafetyParams().validate()
    assert LEADER_LIMITS.v_min == 10.0  # the floor the docstring's turning radii are computed at


def test_an_agent_config_with_filter_settings_out_of_range_is_refused():
    """The filter's ranges are checked for an AgentConfig built in code too (SAFETY_SCHEMA), not only for a file."""
    from sim.config_schema import ConfigError
    from swarm_bridge.agent import AgentConfig

    cfg = AgentConfig(uav_id=1, role="leader", connect="udpout:127.0.0.1:9", policy="p", safety=SafetyParams(share=0.0))
    with pytest.raises(ConfigError, match=r"key 'safety.share': expected a number in \[0.05, 1.0\], got 0.0"):
        cfg.validate()


def test_swarm_eval_lists_every_breach_of_d_safe_and_says_which_the_spawn_caused():
    """With the filter on, the evaluation names each episode whose closest approach fell below d_safe: the closest
    distance, its step, the closest pair at the spawn and whether the filter was infeasible on the first tick. Here
    followers spawn on a thin ring with no spacing rule and no course check, so some start inside d_safe or on a
    collision course closer than their turning circles allow. The list agrees with the episodes' own minimum separations."""
    from policies.evaluate import evaluate, load_policy

    summary, _ = evaluate(load_policy(str(ROOT / "policies" / "pretrained" / "acmasac")), "world5", 12, seed=0,
                          progress=False, safety=SafetyParams(),
                          overrides={"follower_separation": 0.0, "follower_ring": (30.0, 32.0),
                                     "follower_spawn_clear_s": 0.0})
    f, sep = summary["safety"], summary["min_separation"]
    breaches = f["breaches"]
    assert len(breaches) == sep["below_5m"] > 0  # d_safe is 5 m: the same episodes the separation summary counts
    assert min(b["closest_m"] for b in breaches) == pytest.approx(sep["min"], abs=1e-3)
    assert all(b["closest_m"] < 5.0 and 0 <= b["step"] < 800 and b["spawn_closest_m"] >= b["closest_m"] - 1e-3
               for b in breaches)
    from_spawn = [b for b in breaches if b["spawn_closest_m"] < 5.0 or b["filter_infeasible_at_first_tick"]]
    assert f["breaches_from_spawn"] == len(from_spawn) > 0
    assert any(b["filter_infeasible_at_first_tick"] and b["spawn_closest_m"] >= 5.0 for b in breaches)  # a course, not a spot
    plain, _ = evaluate(load_policy(str(ROOT / "policies" / "pretrained" / "acmasac")), "world5", 2, seed=0, progress=False)
    assert plain["safety"] is None

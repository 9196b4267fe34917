"""The batched environment: determinism, batch = E single episodes, terminations, obstacle motion."""

import math

import numpy as np
import pytest

from sim.env import BatchedSwarmEnv
from sim.events import (
    FOLLOWER_COLLISION, FOLLOWER_GEOFENCE, LEADER_COLLISION, LEADER_GEOFENCE, RUNNING, SUCCESS, TRUNCATED,
)
from sim.rewards import FOLLOWER_SEPARATION_COEF
from sim.scenario import move_obstacles, spawn
from sim.worlds import load_world


def random_actions(seed, steps, E, F):
    return np.random.default_rng(seed).uniform(-1, 1, (steps, E, 1 + F, 2))


def rollout(env, actions):
    out = []
    for a in actions:
        r = env.step(a)
        out.append((r.obs_leader.copy(), r.obs_followers.copy(), r.reward_leader.copy(), r.reward_followers.copy(),
                    r.terminated.copy(), r.truncated.copy(), r.info["outcome"].copy()))
    return out


def test_same_seed_same_episode_and_different_seed_differs():
    acts = random_actions(0, 200, 4, 5)
    a, b, c = (BatchedSwarmEnv("world5", 4) for _ in range(3))
    oa, ob, oc = a.reset(seed=11), b.reset(seed=11), c.reset(seed=12)
    assert all(np.array_equal(x, y) for x, y in zip(oa, ob))
    assert not np.array_equal(oa[0], oc[0])
    ra, rb = rollout(a, acts), rollout(b, acts)
    for sa, sb in zip(ra, rb):
        assert all(np.array_equal(x, y) for x, y in zip(sa, sb))


@pytest.mark.parametrize("world, overrides", [("world5", {}), ("world3", {"max_followers": 5, "observation_profile": "extended"})])
def test_batched_step_equals_single_episode_steps(world, overrides):
    E, steps = 6, 300
    batch = BatchedSwarmEnv(world, E, **overrides)
    seeds = np.arange(100, 100 + E, dtype=np.uint64) * np.uint64(7919)
    batch.reset(seeds=seeds)
    singles = [BatchedSwarmEnv(world, 1, **overrides) for _ in range(E)]
    for e, env in enumerate(singles):
        env.reset(seeds=seeds[e:e + 1])
    acts = random_actions(1, steps, E, batch.max_followers)
    finished = 0
    for a in acts:
        rb = batch.step(a)
        for e, env in enumerate(singles):
            rs = env.step(a[e:e + 1])
            assert np.array_equal(rb.obs_leader[e], rs.obs_leader[0])
            assert np.array_equal(rb.obs_followers[e], rs.obs_followers[0])
            assert np.array_equal(rb.reward_leader[e], rs.reward_leader[0])
            assert np.array_equal(rb.reward_followers[e], rs.reward_followers[0])
            assert rb.terminated[e] == rs.terminated[0] and rb.truncated[e] == rs.truncated[0]
            assert rb.info["outcome"][e] == rs.info["outcome"][0]
        finished += int(rb.info["done"].sum())
    assert finished >= E  # random flight ends episodes: the comparison crossed auto-resets


def test_reset_episode_index_starts_the_episode_an_auto_reset_would():
    env = BatchedSwarmEnv("world5", 1)
    env.reset(seed=5)
    acts = random_actions(2, 400, 1, 5)
    for a in acts:
        r = env.step(a)
        if r.info["done"][0]:
            break
    assert r.info["done"][0], "random actions should end an episode within 400 steps"
    other = BatchedSwarmEnv("world5", 1)
    z = other.reset(seed=5, episode_index=1)
    assert np.array_equal(z[0][0], r.obs_leader[0]) and np.array_equal(z[1][0], r.obs_followers[0])


def test_auto_reset_returns_new_first_observation_and_keeps_the_last():
    env = BatchedSwarmEnv("world5", 3, autoreset=True)
    env.reset(seed=2)
    for a in random_actions(3, 400, 3, 5):
        r = env.step(a)
        if r.info["done"].any():
            break
    done = np.flatnonzero(r.info["done"])
    assert done.size
    i = done[0]
    assert env.t[i] == 0  # the slot restarted
    assert not np.array_equal(r.obs_leader[i], r.info["final_obs_leader"][i])
    assert r.info["episode"]["length"][i] >= 1 and r.info["episode"]["done"][i]
    fs = r.info["final_state"]
    assert not np.array_equal(fs["leader"][i], env.leader[i])


def _scripted_env(world="world2", **overrides):
    """A world2 env without noise and with static obstacles, whose state a test then places."""
    env = BatchedSwarmEnv(world, 1, autoreset=False, noise_std=0.0, obstacle_motion="static", **overrides)
    env.reset(seed=0)
    env.leader[0] = [350.0, 300.0, 10.0, 0.0]
    env.followers[0, 0] = [340.0, 300.0, 10.0, 0.0]
    env.followers[0, 1] = [340.0, 290.0, 10.0, 0.0]
    env.goal[0] = [600.0, 500.0]
    env.obstacles[0, 0] = [460.0, 210.0]  # inside the obstacle region (outside, motion would reflect it in)
    return env


def _crowding(env):
    """A follower's crowding term for one teammate at distance d under the env's world (sim.rewards)."""
    R = env.world.separation_radius
    return lambda d: FOLLOWER_SEPARATION_COEF * max(0.0, 1.0 - d / R)


def _step_still(env, n=1):
    return [env.step(np.zeros((1, 1 + env.max_followers, 2))) for _ in range(n)][-1]


def test_nothing_happens_in_open_air():
    r = _step_still(_scripted_env())
    assert r.info["outcome"][0] == RUNNING and not r.terminated[0] and not r.truncated[0]


def test_success_when_leader_reaches_goal():
    env = _scripted_env()
    env.goal[0] = [351.0 + 39.5, 300.0]  # after one step (1 m east) the leader is 39.5 m away
    r = _step_still(env)
    assert r.info["outcome"][0] == SUCCESS and r.terminated[0] and r.info["episode"]["success"][0]
    assert r.reward_leader[0] > 900


def test_leader_collision_outranks_success():
    env = _scripted_env()
    env.goal[0] = [371.0, 300.0]
    env.obstacles[0, 0] = [351.0, 319.5]  # 19.5 m from the leader after the step
    r = _step_still(env)
    assert r.info["outcome"][0] == LEADER_COLLISION and r.terminated[0]
    assert not r.info["episode"]["success"][0]


def test_follower_collision_penalises_that_follower():
    env = _scripted_env()
    env.obstacles[0, 0] = [341.0, 270.5]  # 19.5 m south of follower 1 after the step, 30+ m from the others
    r = _step_still(env)
    assert r.info["outcome"][0] == FOLLOWER_COLLISION and r.terminated[0]
    # follower 1 is still 14 m from the leader at its speed: +100 +100, then the -500 penalty; both followers also pay
    # the crowding term (follower 0 is 10 m from the leader and from follower 1, follower 1 14.1 m from the leader)
    crowd = _crowding(env)
    assert r.reward_followers[0, 1] == pytest.approx(100 + 100 - 500 + crowd(math.hypot(10, 10)) + crowd(10))
    assert r.reward_followers[0, 0] == pytest.approx(200 + 2 * crowd(10))


def test_leader_geofence_is_a_failure():
    env = _scripted_env()
    env.leader[0] = [0.5, 300.0, 10.0, math.pi]  # one step west leaves the airspace
    env.followers[0, 0] = [20.0, 300.0, 10.0, 0.0]
    env.followers[0, 1] = [20.0, 320.0, 10.0, 0.0]
    r = _step_still(env)
    assert r.info["outcome"][0] == LEADER_GEOFENCE and r.terminated[0]
    # r_g + r_e (-1) + r_s1 (two matched followers, +2) + the -500 breach
    assert r.reward_leader[0] == pytest.approx(-0.001 * math.hypot(600.5, 200.0) - 1 + 2 - 500)


def test_follower_geofence_is_a_failure_and_penalises_that_follower():
    env = _scripted_env()
    env.leader[0] = [350.0, 580.0, 10.0, 0.0]
    env.followers[0, 0] = [340.0, 580.0, 10.0, 0.0]
    env.followers[0, 1] = [340.0, 599.5, 10.0, math.pi / 2]  # leaves northward
    r = _step_still(env)
    assert r.info["outcome"][0] == FOLLOWER_GEOFENCE and r.terminated[0]
    # follower 1 ends 23 m from the leader and 20.5 m from follower 0, outside the crowding radius; follower 0 is 10 m
    # from the leader
    assert r.reward_followers[0, 1] == pytest.approx(100 + 100 - 500)
    assert r.reward_followers[0, 0] == pytest.approx(200 + _crowding(env)(10))


def test_truncation_at_step_limit_is_not_termination():
    env = _scripted_env(episode_steps=5)
    for k in range(5):
        r = _step_still(env)
    assert r.truncated[0] and not r.terminated[0] and r.info["outcome"][0] == TRUNCATED
    assert r.info["episode"]["length"][0] == 5


def test_padding_followers_never_move_and_get_nothing():
    env = BatchedSwarmEnv("world2", 4, autoreset=False, max_followers=5)
    z_l, z_f, fm = env.reset(seed=9)
    assert fm.sum(-1).tolist() == [2, 2, 2, 2]
    pad_before, active_before = env.followers[:, 2:].copy(), env.followers[:, :2].copy()
    for a in random_actions(4, 30, 4, 5):
        r = env.step(a)
        assert np.all(r.obs_followers[:, 2:] == 0) and np.all(r.reward_followers[:, 2:] == 0)
    assert np.array_equal(env.followers[:, 2:], pad_before)
    assert not np.isclose(env.followers[:, :2, :2], active_before[..., :2]).any()  # the active ones flew


def test_obstacles_stay_in_their_region_and_reflect():
    w = load_world("world5", obstacle_speed=[40.0, 60.0])  # fast, so they hit every edge often
    sc = spawn(w, np.arange(64, dtype=np.uint64))
    pos, vel = sc.obstacles, sc.obstacle_vel
    lo = np.array([w.obstacle_region_x[0], w.obstacle_region_y[0]])
    hi = np.array([w.obstacle_region_x[1], w.obstacle_region_y[1]])
    flips = 0
    for _ in range(2000):
        new, new_vel = move_obstacles(w, pos, vel)
        flips += int((np.sign(new_vel) != np.sign(vel)).sum())
        pos, vel = new, new_vel
        assert np.all(pos >= lo) and np.all(pos <= hi)
        assert np.allclose(np.hypot(vel[..., 0], vel[..., 1]), np.hypot(sc.obstacle_vel[..., 0], sc.obstacle_vel[..., 1]))
    assert flips > 1000
    # one hand-computed reflection: 465.9 + 3 * 0.1 = 466.2 reflects to 465.8, velocity flips
    p, v = move_obstacles(w, np.array([[465.9, 300.0]]), np.array([[3.0, 0.0]]))
    assert p[0] == pytest.approx([465.8, 300.0]) and v[0].tolist() == [-3.0, 0.0]


def test_static_obstacles_do_not_move():
    env = BatchedSwarmEnv("world5", 2, obstacle_motion="static")
    env.reset(seed=1)
    start = env.obstacles.copy()
    env.step(np.zeros((2, 6, 2)))
    assert np.array_equal(env.obstacles, start)


def test_spawn_respects_spec_regions():
    w = load_world("world5")
    sc = spawn(w, np.arange(500, dtype=np.uint64))
    x, y = sc.leader[:, 0], sc.leader[:, 1]
    assert np.all((x >= 70) & (x <= 233) & (y >= 75) & (y <= 201))
    d = np.hypot(sc.followers[..., 0] - x[:, None], sc.followers[..., 1] - y[:, None])
    assert np.mean((d >= 30 - 1e-9) & (d <= 100 + 1e-9)) > 0.999  # rejection sampling may clip a rare one
    assert np.all(np.hypot(sc.obstacles[..., 0] - sc.goal[:, None, 0], sc.obstacles[..., 1] - sc.goal[:, None, 1]) >= 60)
    assert np.all((sc.followers[..., 2] >= 10) & (sc.followers[..., 2] <= 30))


def test_bad_actions_are_refused():
    env = BatchedSwarmEnv("world5", 2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 6, 2\)"):
        env.step(np.zeros((2, 5, 2)))
    a = np.zeros((2, 6, 2))
    a[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(a)

"""Vehicle-to-vehicle separation in the world: closest approach along the step, the collision
outcome and its penalties, the crowding term, the metrics, and the paper's world with both radii 0."""

import re

import numpy as np
import pytest

from sim.env import BatchedSwarmEnv
from sim.events import OUTCOME_NAMES, RUNNING, VEHICLE_COLLISION, closest_approach, step_events
from sim.metrics import EpisodeCollector, score_trajectory
from sim.rewards import FOLLOWER_SEPARATION_COEF, LEADER_SEPARATION_COEF, follower_reward, leader_reward
from sim.worlds import ConfigError, load_world


def _env(**overrides):
    """world2 (two followers), no noise, static obstacles far away; a test then places the vehicles."""
    env = BatchedSwarmEnv("world2", 1, autoreset=False, noise_std=0.0, obstacle_motion="static", **overrides)
    env.reset(seed=0)
    env.leader[0] = [350.0, 300.0, 10.0, 0.0]
    env.followers[0, 0] = [320.0, 300.0, 10.0, 0.0]
    env.followers[0, 1] = [320.0, 270.0, 10.0, 0.0]
    env.goal[0] = [600.0, 500.0]
    env.obstacles[0, 0] = [460.0, 210.0]
    return env


def _still(env):
    return env.step(np.zeros((1, 1 + env.max_followers, 2)))


def test_closest_approach_sees_a_crossing_that_the_end_points_miss():
    # head-on at 30 m/s each: 3 m apart before, 3 m apart (the other way round) after, 0 in between
    p0, p1 = np.array([0.0, 0.0]), np.array([3.0, 0.0])
    q0, q1 = np.array([3.0, 0.0]), np.array([0.0, 0.0])
    assert closest_approach(p0, p1, q0, q1) == pytest.approx(0.0)
    assert closest_approach(p0, p0, q0, q0) == pytest.approx(3.0)  # nobody moves
    # parallel, same velocity: constant distance
    assert closest_approach(p0, p1, p0 + [0, 4], p1 + [0, 4]) == pytest.approx(4.0)


def test_vehicle_collision_mid_step_ends_the_episode_and_penalises_both():
    env = _env()
    # follower 0 flies east at 30 m/s at the leader flying west at 10 m/s, 4 m apart: they meet mid-step
    env.leader[0] = [350.0, 300.0, 10.0, np.pi]
    env.followers[0, 0] = [346.0, 300.0, 30.0, 0.0]
    r = _still(env)
    assert r.info["outcome"][0] == VEHICLE_COLLISION and r.terminated[0]
    assert OUTCOME_NAMES[VEHICLE_COLLISION] == "vehicle_collision"
    assert r.reward_leader[0] < -400 and r.reward_followers[0, 0] < -400
    assert r.reward_followers[0, 1] > 0  # follower 1, 30 m away, is not involved
    assert r.info["episode"]["min_separation"][0] < 1.0


def test_pass_through_with_both_end_points_outside_the_radius_is_a_collision():
    # leader west-bound, follower east-bound, 20 m/s each: 4 m apart before, 4 m apart (swapped)
    # after, 0 m at mid-step. An end-point check would see 4 m twice and call it safe.
    lead_prev, lead_new = np.array([[350.0, 300.0, 20.0, np.pi]]), np.array([[348.0, 300.0, 20.0, np.pi]])
    fol_prev, fol_new = np.array([[[346.0, 300.0, 20.0, 0.0]]]), np.array([[[352.0, 300.0, 20.0, 0.0]]])
    args = (lead_new, fol_new, np.ones((1, 1), bool), np.array([[600.0, 500.0]]), np.zeros((1, 0, 2)), np.zeros((1, 0), bool))
    ev = step_events(*args, prev_leader=lead_prev, prev_followers=fol_prev, vehicle_collision_radius=3.0)
    assert ev.outcome[0] == VEHICLE_COLLISION and ev.min_pair_distance[0] == pytest.approx(0.0)
    assert ev.vehicle_collision[0].tolist() == [True, True]
    ends_only = step_events(*args, vehicle_collision_radius=3.0)
    assert ends_only.outcome[0] == RUNNING and ends_only.min_pair_distance[0] == pytest.approx(4.0)


def test_crowding_term_is_linear_inside_the_separation_radius_for_both_roles():
    env = _env()
    env.followers[0, 0] = [345.0, 300.0, 10.0, 0.0]  # 5 m behind the leader after a still step (both move 1 m)
    r = _still(env)
    assert r.info["outcome"][0] == RUNNING
    base = _env(separation_radius=0.0)
    base.followers[0, 0] = [345.0, 300.0, 10.0, 0.0]
    r0 = _still(base)
    # 5 m of the 20 m radius: (1 - 5/20) = 0.75 of the coefficient, to the leader and to follower 0 only
    # (follower 1 is 42 m from the leader and 39 m from follower 0, outside the radius)
    assert env.world.separation_radius == 20.0
    assert r.reward_leader[0] - r0.reward_leader[0] == pytest.approx(0.75 * LEADER_SEPARATION_COEF)
    assert r.reward_followers[0, 0] - r0.reward_followers[0, 0] == pytest.approx(0.75 * FOLLOWER_SEPARATION_COEF)
    assert r.reward_followers[0, 1] == pytest.approx(r0.reward_followers[0, 1])


def test_masked_followers_never_collide():
    env = _env()
    env.follower_mask[0, 1] = False
    env.followers[0, 1] = env.leader[0]  # a padded slot on top of the leader
    r = _still(env)
    assert r.info["outcome"][0] == RUNNING


def test_radii_zero_is_the_papers_world():
    """With both radii 0 the env's rewards and outcomes are the paper's terms alone, even with
    vehicles on top of each other, and the separation metric is still measured."""
    env = _env(vehicle_collision_radius=0.0, separation_radius=0.0)
    env.followers[0, 0] = env.leader[0]  # stacked
    r = _still(env)
    assert r.info["outcome"][0] == RUNNING
    ev = step_events(env.leader, env.followers, env.follower_mask, env.goal, env.obstacles, env.obstacle_mask)
    assert r.reward_leader[0] == leader_reward(env.leader, env.followers, env.follower_mask, ev, env.world.leader_speed_match)[0]
    assert np.array_equal(r.reward_followers, follower_reward(env.leader, env.followers, env.follower_mask, ev))
    assert not ev.vehicle_collision.any() and not ev.crowding.any()
    # a random batch: the paper-world env never ends an episode for a vehicle collision
    env = BatchedSwarmEnv("world5", 16, vehicle_collision_radius=0.0, separation_radius=0.0)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(300):
        seen |= set(env.step(rng.uniform(-1, 1, (16, 6, 2))).info["outcome"].tolist())
    assert VEHICLE_COLLISION not in seen


def test_the_paper_world_overrides_undo_every_safe_world_key():
    """--paper-world (PAPER_WORLD_OVERRIDES) turns off each safe-world key the defaults turn on, and only those: the
    result spawns exactly as a world with the spawn's course check off."""
    from sim.scenario import spawn
    from sim.worlds import PAPER_WORLD_OVERRIDES

    safe = load_world("world5", follower_spawn_clear_s=2.0)
    paper = safe.replace(**PAPER_WORLD_OVERRIDES)
    assert all(getattr(safe, k) > 0 and getattr(paper, k) == 0 for k in PAPER_WORLD_OVERRIDES)
    changed = {k for k, v in safe.to_dict().items() if paper.to_dict()[k] != v}
    assert changed == set(PAPER_WORLD_OVERRIDES)
    seeds = np.arange(64, dtype=np.uint64)
    a, b = spawn(paper, seeds), spawn(load_world("world5", follower_spawn_clear_s=0.0), seeds)
    assert np.array_equal(a.followers, b.followers) and not np.array_equal(a.followers, spawn(safe, seeds).followers)


def test_default_worlds_are_the_safe_world():
    for name in ("world1", "world2", "world3", "world4", "world5", "world5_meanmatch"):
        w = load_world(name)
        assert (w.vehicle_collision_radius, w.separation_radius, w.follower_spawn_clear_s) == (3.0, 20.0, 2.0), name


@pytest.mark.parametrize("key, value, expected", [
    ("vehicle_collision_radius", -1.0, "a number in [0.0, 100.0]"),
    ("separation_radius", "ten", "a number"),
    ("separation_radius", 2.0, "0 or at least vehicle_collision_radius"),
])
def test_separation_keys_are_validated(key, value, expected):
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_world("world5", **{key: value})


def test_metrics_count_vehicle_collisions_and_report_separation_quantiles():
    env = BatchedSwarmEnv("world5", 32)
    env.reset(seed=1)
    col = EpisodeCollector(target=32, first_per_slot=True)
    rng = np.random.default_rng(2)
    while not col.full:
        col.add(env.step(rng.uniform(-1, 1, (32, 6, 2))).info)
    s = col.summary()
    assert "vehicle_collision" in s["collisions_by_cause"]
    sep = s["min_separation"]
    assert sep["min"] <= sep["p5"] <= sep["median"] and sep["min"] <= sep["mean"]


def test_trajectory_scorer_applies_the_worlds_rule():
    """score_trajectory with the world it flew in finds the same collision the env found."""
    T = 2
    leader = np.array([[350.0, 300.0, 20.0, np.pi]] * (T + 1))
    leader[1:, 0] = [348.0, 346.0]
    followers = np.array([[[330.0, 300.0, 20.0, 0.0]]] * (T + 1))
    followers[1:, 0, 0] = [340.0, 350.0]  # 18 m -> 8 m -> crosses the leader in the second step
    obstacles = np.zeros((T + 1, 0, 2))
    rec = score_trajectory(leader, followers, [True], [600.0, 500.0], obstacles, world=load_world("world1"))
    assert rec.outcome == VEHICLE_COLLISION and rec.min_separation == pytest.approx(0.0)
    paper = score_trajectory(leader, followers, [True], [600.0, 500.0], obstacles,
                             world=load_world("world1", vehicle_collision_radius=0.0, separation_radius=0.0))
    assert paper.outcome != VEHICLE_COLLISION

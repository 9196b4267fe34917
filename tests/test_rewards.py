"""Every branch of every reward term of docs/world.md, at and around its threshold.

A base scene where every term but the one under test has a known value: leader mid-airspace at
15 m/s, one follower 10 m behind at the same speed, goal 200 m east, no obstacle."""

import numpy as np
import pytest

from sim.events import step_events
from sim.rewards import follower_reward, leader_reward

L0 = (350.0, 300.0)
EPS = 1e-6


def scene(leader=None, followers=None, mask=None, goal=None, obstacles=None, speed_match="sum"):
    lead = np.array(leader if leader is not None else [L0[0], L0[1], 15.0, 0.0])
    fol = np.array(followers if followers is not None else [[L0[0] - 10.0, L0[1], 15.0, 0.0]])
    fm = np.array(mask if mask is not None else [True] * len(fol))
    g = np.array(goal if goal is not None else [L0[0] + 200.0, L0[1]])
    obs = np.array(obstacles if obstacles is not None else np.zeros((0, 2))).reshape(-1, 2)
    ev = step_events(lead, fol, fm, g, obs, np.ones(len(obs), bool))
    return leader_reward(lead, fol, fm, ev, speed_match), follower_reward(lead, fol, fm, ev)


# base: r_g = -0.2, r_o = r_e = r_f1 = 0, r_s1 = +1; follower r_f2 = +100, r_s2 = +100
BASE_L, BASE_F = -0.2 + 1.0, 200.0


def test_base_scene():
    r_l, r_f = scene()
    assert r_l == pytest.approx(BASE_L) and r_f[0] == pytest.approx(BASE_F)


@pytest.mark.parametrize("d, r_g", [(39.0, 1000.0), (40.0 - EPS, 1000.0), (40.0, -0.04), (40.0 + EPS, -0.001 * (40 + EPS)), (300.0, -0.3)])
def test_goal_term(d, r_g):
    r_l, _ = scene(goal=[L0[0] + d, L0[1]])
    assert r_l == pytest.approx(BASE_L + 0.2 + r_g)


@pytest.mark.parametrize("d, r_o", [(10.0, -500.0), (20.0 - EPS, -500.0), (20.0, -2.0), (30.0, -2.0), (40.0, -2.0),
                                    (40.0 + EPS, 0.0), (80.0, 0.0)])
def test_obstacle_term(d, r_o):
    # obstacle north of the leader so the follower (10 m west) stays farther from it than the leader
    r_l, _ = scene(obstacles=[[L0[0], L0[1] + d]])
    assert r_l == pytest.approx(BASE_L + r_o)


@pytest.mark.parametrize("x, y, r_e", [
    (50.0 - EPS, 300.0, -1.0), (50.0, 300.0, 0.0), (650.0 + EPS, 300.0, -1.0), (650.0, 300.0, 0.0),
    (350.0, 50.0 - EPS, -1.0), (350.0, 50.0, 0.0), (350.0, 550.0 + EPS, -1.0), (350.0, 550.0, 0.0),
])
def test_boundary_term(x, y, r_e):
    lead = [x, y, 15.0, 0.0]
    fol = [[x - 1.0, y, 15.0, 0.0]]
    goal = [x, y + 200.0] if y < 300 else [x, y - 200.0]
    r_l, _ = scene(leader=lead, followers=fol, goal=goal)
    assert r_l == pytest.approx(-0.2 + 1.0 + r_e)


@pytest.mark.parametrize("d, r_f1", [(50.0, 0.0), (50.0 + EPS, -0.001 * (50 + EPS)), (120.0, -0.12)])
def test_formation_spread_term_uses_farthest_active_follower(d, r_f1):
    fol = [[L0[0] - 10.0, L0[1], 15.0, 0.0], [L0[0] - d, L0[1], 15.0, 0.0], [L0[0] - 400.0, L0[1], 15.0, 0.0]]
    r_l, _ = scene(followers=fol, mask=[True, True, False])  # the masked one, 400 m away, does not count
    assert r_l == pytest.approx(-0.2 + r_f1 + 2.0)


@pytest.mark.parametrize("dv, matched", [(0.0, 1), (1.0 - EPS, 1), (-(1.0 - EPS), 1), (1.0, 0), (-1.0, 0), (3.0, 0)])
def test_speed_match_terms(dv, matched):
    fol = [[L0[0] - 10.0, L0[1], 15.0 + dv, 0.0], [L0[0] - 20.0, L0[1], 15.0 + dv, 0.0], [L0[0] - 5.0, L0[1], 15.0, 0.0]]
    r_l, r_f = scene(followers=fol, mask=[True, True, False])
    assert r_l == pytest.approx(-0.2 + 2 * matched)  # r_s1 counts active followers only
    assert r_f[0] == pytest.approx(100.0 + 100.0 * matched)
    assert r_f[2] == 0.0  # masked follower gets nothing


@pytest.mark.parametrize("d, r_f2, r_s2", [
    (0.0, 0.0, 100.0),  # 0 < d fails: -0.01 * 0; still "within 50 m and matched"
    (EPS, 100.0, 100.0), (40.0 - EPS, 100.0, 100.0), (40.0, 10.0, 100.0), (50.0 - EPS, 10.0, 100.0),
    (50.0, -0.5, 0.0), (50.0 + EPS, -0.01 * (50 + EPS), 0.0), (200.0, -2.0, 0.0),
])
def test_follower_formation_terms(d, r_f2, r_s2):
    _, r_f = scene(followers=[[L0[0] - d, L0[1], 15.0, 0.0]])
    assert r_f[0] == pytest.approx(r_f2 + r_s2)


def test_leader_breach_penalty():
    # the leader outside the airspace: r_e (-1, d_b < 50) plus the -500 breach, nothing else changes
    r_l, r_f = scene(leader=[-1.0, 300.0, 15.0, 0.0], followers=[[-11.0, 300.0, 15.0, 0.0]], goal=[199.0, 300.0])
    assert r_l == pytest.approx(-0.2 - 1.0 + 1.0 - 500.0)
    assert r_f[0] == pytest.approx(BASE_F - 500.0)  # the follower is outside too


def test_follower_collision_and_breach_penalties_go_to_that_follower_only():
    fol = [[L0[0] - 10.0, L0[1], 15.0, 0.0], [L0[0], L0[1] - 35.0, 15.0, 0.0], [L0[0], L0[1] - 35.0, 15.0, 0.0]]
    # obstacle 20 - EPS below follower 1 (and 15 m from the leader: -500 for the leader's r_o too)
    r_l, r_f = scene(followers=fol, mask=[True, True, False], obstacles=[[L0[0], L0[1] - 35.0 - (20.0 - EPS)]])
    assert r_f[0] == pytest.approx(BASE_F)
    assert r_f[1] == pytest.approx(100.0 + 100.0 - 500.0)
    assert r_f[2] == 0.0  # masked: no penalty even though it sits on the same spot
    fol_out = [[L0[0] - 10.0, L0[1], 15.0, 0.0], [5.0, 610.0, 15.0, 0.0]]
    _, r_f = scene(followers=fol_out)
    assert r_f[0] == pytest.approx(BASE_F)
    d = np.hypot(L0[0] - 5.0, L0[1] - 610.0)
    assert r_f[1] == pytest.approx(-0.01 * d - 500.0)


def test_leader_speed_match_mean_option_averages_over_active_followers():
    """world option leader_speed_match = "mean": r_s1 = matched / active followers (the paper sums)."""
    fol = [[L0[0] - 10.0, L0[1] + dy, v, 0.0] for dy, v in ((0.0, 15.0), (15.0, 15.5), (-15.0, 18.0), (30.0, 15.0))]
    fm = [True, True, True, False]  # 2 of the 3 active ones matched; the masked one never counts
    r_sum, _ = scene(followers=fol, mask=fm)
    r_mean, _ = scene(followers=fol, mask=fm, speed_match="mean")
    assert r_sum - r_mean == pytest.approx(2.0 - 2.0 / 3.0)
    assert scene(speed_match="mean")[0] == pytest.approx(BASE_L)  # one follower: same


def test_env_and_score_trajectory_apply_the_world_option():
    from sim.env import BatchedSwarmEnv

    rewards = {}
    for world in ("world5", "world5_meanmatch"):
        env = BatchedSwarmEnv(world, 8)
        env.reset(seed=3)
        rewards[world] = env.step(np.zeros((8, 6, 2))).reward_leader
    diff = rewards["world5"] - rewards["world5_meanmatch"]
    assert np.all(diff >= -1e-9) and np.any(diff > 0.5)  # same spawns; only r_s1 differs, sum >= mean

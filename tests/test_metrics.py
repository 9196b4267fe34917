"""Metrics: intervals, the summary, the collector, and scoring a trajectory exactly as the env does."""

import math

import numpy as np
import pytest

from sim.env import BatchedSwarmEnv
from sim.events import FOLLOWER_GEOFENCE, LEADER_COLLISION, OUTCOME_NAMES, SUCCESS, TRUNCATED
from sim.metrics import (
    EpisodeCollector, EpisodeRecord, bootstrap_interval, score_trajectory, summarize, wilson_interval,
)
from sim.recorder import TrajectoryRecorder


def test_wilson_interval_known_values():
    # reference values of the Wilson score interval at z = 1.96
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.72247, 1.0), abs=1e-4)
    assert wilson_interval(45, 100) == pytest.approx((0.35620, 0.54749), abs=1e-4)
    with pytest.raises(ValueError, match="at least one trial"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match=r"successes must lie in \[0, n=3\]"):
        wilson_interval(4, 3)


def test_bootstrap_is_seeded_and_brackets_the_mean():
    v = np.random.default_rng(0).normal(5.0, 1.0, 200)
    a, b = bootstrap_interval(v, seed=3), bootstrap_interval(v, seed=3)
    assert a == b
    lo, hi = a
    assert lo < v.mean() < hi
    # a 95% interval of the mean of 200 N(., 1) draws is about +-1.96 / sqrt(200)
    assert hi - lo == pytest.approx(2 * 1.96 / math.sqrt(200), rel=0.2)
    assert bootstrap_interval(v, seed=4) != a
    with pytest.raises(ValueError, match="empty"):
        bootstrap_interval(np.array([]))


def _rec(outcome, length, fkr=0.5, sep=12.0):
    return EpisodeRecord(outcome=outcome, length=length, fkr=fkr, fkr_per_follower=fkr + 0.1, min_separation=sep, path_length=2.0 * length)


def test_summary_values_on_hand_made_records():
    recs = [_rec(SUCCESS, 300, 0.9), _rec(SUCCESS, 500, 0.7), _rec(LEADER_COLLISION, 100, 0.2, sep=3.0), _rec(TRUNCATED, 1000, 0.4)]
    s = summarize(recs)
    assert s["episodes"] == 4
    assert s["sr"] == 0.5 and s["sr_ci"] == pytest.approx(list(wilson_interval(2, 4)))
    assert s["fkr"] == pytest.approx(0.55) and s["fkr_per_follower"] == pytest.approx(0.65)
    assert s["smt"] == pytest.approx(0.5 * (300 + 500 + 100 + 1000) / 4)  # SR x mean length over all episodes
    assert s["mean_success_length"] == pytest.approx(400.0)
    assert s["collisions_by_cause"] == {"success": 2, "leader_collision": 1, "follower_collision": 0,
                                        "leader_geofence": 0, "follower_geofence": 0, "truncated": 1,
                                        "vehicle_collision": 0}
    assert s["min_separation"] == {"mean": pytest.approx(9.75), "median": 12.0, "p5": pytest.approx(4.35), "min": 3.0,
                                   "below_5m": 1}
    assert s["path_length"]["mean"] == pytest.approx(950.0)
    for key in ("fkr", "fkr_per_follower", "smt", "mean_success_length"):
        lo, hi = s[f"{key}_ci"]
        assert lo <= s[key] <= hi
    assert summarize(recs) == s  # deterministic
    none = summarize([_rec(LEADER_COLLISION, 50)])
    assert none["sr"] == 0 and none["mean_success_length"] is None and none["smt"] == 0
    with pytest.raises(ValueError, match="zero episodes"):
        summarize([])


def test_collector_takes_done_entries_until_target():
    env = BatchedSwarmEnv("world5", 16)
    env.reset(seed=0)
    col, first = EpisodeCollector(target=20), EpisodeCollector(first_per_slot=True)
    rng = np.random.default_rng(0)
    seen = 0
    while not col.full:
        r = env.step(rng.uniform(-1, 1, (16, 6, 2)))
        if "episode" in r.info:
            seen += int(r.info["episode"]["done"].sum())
        col.add(r.info)
        first.add(r.info)
    assert len(col.records) == 20 and seen >= 20
    assert len({rec.slot for rec in first.records}) == len(first.records) <= 16
    assert all(rec.outcome != 0 for rec in col.records)
    assert col.summary()["episodes"] == 20
    with pytest.raises(ValueError, match="positive number"):
        EpisodeCollector(target=0)


@pytest.mark.parametrize("world, overrides", [("world5", {}), ("world2", {"max_followers": 5}), ("world1", {"episode_steps": 60})])
def test_score_trajectory_equals_the_envs_own_episode_stats(world, overrides):
    env = BatchedSwarmEnv(world, 6, **overrides)
    env.reset(seed=7)
    rec = TrajectoryRecorder(env, slots=range(6))
    rec.begin()
    rng = np.random.default_rng(1)
    for _ in range(250):
        rec.record(env.step(rng.uniform(-1, 1, (6, 1 + env.max_followers, 2))))
    assert len(rec.episodes) >= 6
    for ep in rec.episodes:
        scored, stats = ep.score(), ep.episode_stats
        for key in ("outcome", "length", "fkr", "fkr_per_follower", "min_separation", "path_length",
                    "return_leader", "return_followers", "seed"):
            assert getattr(scored, key) == stats[key], key  # exact, not approximate
        assert scored.slot == ep.slot
        # with the outcome left out, the last state's events give the same one
        derived = score_trajectory(ep.leader, ep.followers, ep.follower_mask, ep.goal, ep.obstacles, obstacle_mask=ep.obstacle_mask)
        assert derived.outcome == stats["outcome"]


def test_score_trajectory_hand_made_and_errors():
    T = 3
    leader = np.array([[100.0 + 10 * t, 100.0, 10.0, 0.0] for t in range(T + 1)])
    followers = np.stack([leader + [-30.0, 0, 0, 0], leader + [0.0, -60.0, 0, 0]], axis=1)
    obstacles = np.full((T + 1, 1, 2), 400.0)
    rec = score_trajectory(leader, followers, [True, True], [600.0, 500.0], obstacles)
    assert rec.outcome == TRUNCATED and rec.length == 3
    assert rec.fkr == 0.0  # follower 1 is 60 m away at every step
    assert rec.fkr_per_follower == pytest.approx(0.5)
    assert rec.path_length == pytest.approx(30.0)
    assert rec.min_separation == pytest.approx(30.0)
    rec = score_trajectory(leader, followers, [True, False], [600.0, 500.0], obstacles, outcome="follower_geofence")
    assert rec.outcome == FOLLOWER_GEOFENCE and rec.fkr == 1.0 and rec.fkr_per_follower == 1.0
    with pytest.raises(ValueError, match="unknown outcome 'crash'"):
        score_trajectory(leader, followers, [True, True], [600.0, 500.0], obstacles, outcome="crash")
    with pytest.raises(ValueError, match=r"followers must be \(T \+ 1 = 4, F, 4\)"):
        score_trajectory(leader, followers[:2], [True, True], [600.0, 500.0], obstacles)
    with pytest.raises(ValueError, match=r"follower_mask must be \(F = 2,\)"):
        score_trajectory(leader, followers, [True], [600.0, 500.0], obstacles)


def test_outcome_names_are_what_summaries_count():
    assert OUTCOME_NAMES[SUCCESS] == "success"
    assert set(summarize([_rec(SUCCESS, 10)])["collisions_by_cause"]) == set(OUTCOME_NAMES) - {"running"}

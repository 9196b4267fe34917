"""One per-episode scorer (sim.scoring): the env's running totals, sim.metrics.score_trajectory, the recorder,
the emulator's episode clock and the SITL truth log give the same numbers, to the bit, under the world flown."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.emulator.episode import Episode, VehicleTruth
from sim.env import BatchedSwarmEnv
from sim.metrics import EpisodeRecord, score_trajectory
from sim.recorder import TrajectoryRecorder
from sim.scoring import EpisodeTotals
from sim.worlds import load_world
from swarm_bridge.sitl.truthlog import TruthLog

RECORD_FIELDS = [f.name for f in dataclasses.fields(EpisodeRecord) if f.name != "slot"]


def _episodes(world: str, slots: int = 4, steps: int = 300):
    env = BatchedSwarmEnv(world, slots)
    env.reset(seed=11)
    rec = TrajectoryRecorder(env, slots=range(slots))
    rec.begin()
    rng = np.random.default_rng(3)
    for _ in range(steps):
        rec.record(env.step(rng.uniform(-1, 1, (slots, 1 + env.max_followers, 2))))
    assert len(rec.episodes) >= slots
    return env, rec.episodes


@pytest.mark.parametrize("world", ["world5_meanmatch", "world4_meanmatch", "world5", "world1"])
def test_one_trajectory_scored_both_ways_agrees_in_every_field(world):
    env, episodes = _episodes(world)
    for ep in episodes:
        both = score_trajectory(ep.leader, ep.followers, ep.follower_mask, ep.goal, ep.obstacles,
                                outcome=ep.outcome, obstacle_mask=ep.obstacle_mask, seed=ep.seed, world=env.world)
        for key in RECORD_FIELDS:  # every field of the record, exactly
            assert getattr(both, key) == ep.episode_stats[key], (world, key)
        assert ep.score() == dataclasses.replace(both, slot=ep.slot)


def test_the_speed_match_option_reaches_the_trajectory_scorer():
    """world5_meanmatch averages the leader's speed-match reward: scored as the default world (which sums it),
    the leader's return differs, so a scorer that dropped the option would be caught above."""
    env, episodes = _episodes("world5_meanmatch", slots=2, steps=300)
    ep = episodes[0]
    summed = score_trajectory(ep.leader, ep.followers, ep.follower_mask, ep.goal, ep.obstacles, outcome=ep.outcome,
                              obstacle_mask=ep.obstacle_mask, world=load_world("world5"))
    assert summed.return_leader != ep.episode_stats["return_leader"]
    assert summed.return_followers == ep.episode_stats["return_followers"]  # the option is the leader's alone


def test_the_emulators_episode_and_its_truth_log_score_as_the_env(tmp_path):
    """An env episode replayed through the emulator's episode clock: the score it adds up while flying, and
    the truth log's score afterwards (world read from the log's header), equal the env's own totals."""
    env, episodes = _episodes("world5_meanmatch", slots=3, steps=300)
    world = env.world
    for n, ep in enumerate(episodes[:3]):
        log = tmp_path / f"truth{n}.jsonl"
        clock = Episode(world=world, goal=ep.goal, obstacles=ep.obstacles[0].copy(), obstacle_vel=np.zeros_like(ep.obstacles[0]),
                        obstacle_mask=ep.obstacle_mask, episode_steps=world.episode_steps, log_path=log)
        clock.open_log({"world": world.name, "world_config": world.to_dict()})
        clock.advance(0.0, 0.0, all_flying=True)
        states = np.concatenate([ep.leader[:, None], ep.followers], axis=1)  # (T + 1, 1 + F, 4)
        record = None
        for t in range(ep.steps + 1):
            clock.obstacles = ep.obstacles[t].copy()  # the env moved them; replay its positions
            truths = [VehicleTruth(i + 1, "leader" if i == 0 else "follower", *map(float, s), 20.0, "OFFBOARD")
                      for i, s in enumerate(states[t])]
            record, _ = clock.evaluate(0.1 * t, states[t], truths)
        clock.close()
        assert clock.finished and clock.outcome == ep.outcome
        flown = record["score"]
        for key in ("return_leader", "return_followers", "fkr", "fkr_per_follower", "min_separation", "path_length"):
            assert flown[key] == ep.episode_stats[key], key
        truth = TruthLog(log)
        truth.poll()
        assert truth.world() == world
        logged = truth.score(seed=ep.seed)  # no world passed: the header's
        for key in RECORD_FIELDS:
            assert getattr(logged, key) == ep.episode_stats[key], key


def test_totals_refuse_a_checkpoint_of_another_shape():
    totals = EpisodeTotals(2, 3)
    state = totals.state_dict()
    state["return_followers"] = np.zeros((2, 4))
    with pytest.raises(ValueError, match="'return_followers' have shape"):
        totals.load_state_dict(state)
    del state["path_length"]
    with pytest.raises(ValueError, match="lack \\['path_length'\\]"):
        totals.load_state_dict(state)

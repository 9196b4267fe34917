"""The formation teacher (policies.teacher) and its DAgger student (policies.distill): what they must do to be
worth copying and to be copied."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from policies.distill import Dataset, Distiller, DistillSettings, imitation_loss
from policies.evaluate import TorchSwarmPolicy, evaluate
from policies.teacher import FormationTeacher
from policies.train import apply_overrides
from policies.train_config import load_train_config
from sim.contract import FOLLOWER_LIMITS, LEADER_LIMITS, obs_dim

D = obs_dim("extended")


def _z_follower(x, y, v, psi, leader):
    return [x, y, v, psi, leader[0], leader[1], leader[2], 100.0, 0.0]  # nothing sensed


def test_teacher_flies_the_safe_world_and_keeps_its_distance():
    summary, _ = evaluate(FormationTeacher(), "world5", 30, 1, progress=False)
    assert summary["sr"] >= 0.85, summary["collisions_by_cause"]
    assert summary["fkr"] >= 0.75
    assert summary["collisions_by_cause"]["vehicle_collision"] <= 1
    assert summary["min_separation"]["median"] >= 8.0


def test_teacher_actions_stay_within_each_roles_limits():
    env_summary, _ = evaluate(FormationTeacher(), "world3", 4, 2, progress=False)  # runs without error
    rng = np.random.default_rng(0)
    zl = np.column_stack([rng.uniform(0, 700, 64), rng.uniform(0, 600, 64), rng.uniform(10, 20, 64), rng.uniform(-3, 3, 64),
                          rng.uniform(0, 700, 64), rng.uniform(0, 600, 64), np.zeros(64), rng.uniform(20, 100, 64),
                          rng.uniform(-3, 3, 64)])
    zf = np.zeros((64, 5, D))
    zf[..., 0], zf[..., 1] = rng.uniform(0, 700, (64, 5)), rng.uniform(0, 600, (64, 5))
    zf[..., 2], zf[..., 3] = rng.uniform(10, 30, (64, 5)), rng.uniform(-3, 3, (64, 5))
    zf[..., 4:7] = zl[:, None, 0:3]
    zf[..., 7], zf[..., 8] = rng.uniform(20, 100, (64, 5)), rng.uniform(-3, 3, (64, 5))
    fm = rng.random((64, 5)) < 0.8
    a = FormationTeacher().act_batch(zl, zf, fm)
    assert np.all(np.abs(a[:, 0, 0]) <= LEADER_LIMITS.u_max) and np.all(np.abs(a[:, 0, 1]) <= LEADER_LIMITS.omega_max)
    assert np.all(np.abs(a[:, 1:, 0]) <= FOLLOWER_LIMITS.u_max) and np.all(np.abs(a[:, 1:, 1]) <= FOLLOWER_LIMITS.omega_max)
    assert np.all(a[:, 1:][~fm] == 0.0)  # padded followers get no action
    assert env_summary["episodes"] == 4


def test_a_follower_on_a_collision_course_turns_away_before_it_is_close():
    """Head-on at 30 m/s each, 50 m apart (under a second from contact): with the slot's pull off, the east-bound
    follower flies straight when alone and turns right, away from the west-bound one half a metre north of its
    line, when it is there; the distance push alone (the closest-approach push off) would not yet react."""
    from dataclasses import replace

    from policies.teacher import TeacherParams

    leader = [300.0, -400.0, 10.0, 0.0]  # far south, heading east like the follower
    zl = np.array([[*leader, 600.0, -400.0, 0.0, 100.0, 0.0]])
    zf = np.zeros((1, 5, D))
    zf[0, 0] = _z_follower(300.0, 100.0, 30.0, 0.0, leader)
    zf[0, 1] = _z_follower(350.0, 100.5, 30.0, math.pi, leader)
    both, alone = np.array([[True, True, False, False, False]]), np.array([[True, False, False, False, False]])
    no_pull = replace(TeacherParams(), position_gain=0.0)
    assert abs(FormationTeacher(no_pull).act_batch(zl, zf, alone)[0, 1, 1]) < 1e-9
    assert FormationTeacher(no_pull).act_batch(zl, zf, both)[0, 1, 1] < -0.3  # rad/s, to the right
    distance_only = replace(no_pull, cpa_speed=0.0)
    assert abs(FormationTeacher(distance_only).act_batch(zl, zf, both)[0, 1, 1]) < 1e-9


def _tiny_distiller(out: Path, rounds: int) -> Distiller:
    cfg = apply_overrides(load_train_config("configs/train/acmasac.toml"), ["run.seed=3", 'run.profile="extended"'])
    s = DistillSettings(worlds=("world2", "world5"), world_weights=(0.5, 0.5), num_envs=8, steps_per_round=20,
                        grad_steps_per_round=30, batch=64, rounds=rounds, teacher_mix_rounds=1, dataset_size=5000,
                        select_every=2, select_episodes=4)
    return Distiller(cfg, s, out)


def test_distillation_fits_the_teacher_checkpoints_and_resumes(tmp_path):
    d = _tiny_distiller(tmp_path, rounds=2)
    d.fly()
    before = float(imitation_loss(d.learner, *d.data.sample(np.random.default_rng(0), 256)).detach())
    for _ in range(4):
        d.fit()
    after = float(imitation_loss(d.learner, *d.data.sample(np.random.default_rng(0), 256)).detach())
    assert after < 0.7 * before  # it learns the teacher's actions

    d = _tiny_distiller(tmp_path / "run", rounds=2)
    d.run(max_minutes=10)
    assert d.round == 2 and (tmp_path / "run" / "checkpoint.pt").exists()
    snap = tmp_path / "run" / "snaps" / "policy_r0002.pt"
    summary, _ = evaluate(TorchSwarmPolicy(snap), "world5", 2, 1, progress=False)  # a swarm-eval-readable snapshot
    assert summary["episodes"] == 2
    from policies.export import export_policy
    folder = export_policy(snap, tmp_path / "exported")  # and exports as any swarm-train snapshot does
    import json
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["training"]["distill"]["rounds"] == 2  # the manifest says how the policy was taught
    sel = json.loads((tmp_path / "run" / "selection.json").read_text())
    assert sel["best"]["round"] == 2 and sel["validation"]["seed"] == 1

    from policies.checkpoint import load
    again = _tiny_distiller(tmp_path / "run", rounds=3)
    again.restore(load(tmp_path / "run" / "checkpoint.pt"))
    assert again.round == 2 and again.data.n == d.data.n
    for name, p in again.learner.follower.state_dict().items():
        assert np.array_equal(p.numpy(), d.learner.follower.state_dict()[name].numpy())
    again.run(max_minutes=10)
    assert again.round == 3


def test_dataset_ring_overwrites_the_oldest_states():
    ds = Dataset(5, 2, D)
    for k in range(7):
        ds.add(np.full((1, D), k), np.zeros((1, 2, D)), np.ones((1, 2), bool), np.zeros((1, 3, 2)))
    assert ds.n == 5 and sorted(ds.zl[:, 0].tolist()) == [2, 3, 4, 5, 6]


@pytest.mark.parametrize("bad", [{"world_weights": (1.0,)}])
def test_settings_with_one_weight_per_world_only(bad, tmp_path):
    from policies.distill import _settings
    import argparse
    with pytest.raises(ValueError, match="one world weight per world"):
        _settings(argparse.Namespace(rounds=None), {**DistillSettings().__dict__, **bad})


def test_true_observation_is_the_observation_without_its_noise_and_draws_nothing():
    from sim.env import BatchedSwarmEnv

    noisy = BatchedSwarmEnv("world5", 4, observation_profile="extended")
    quiet = BatchedSwarmEnv("world5", 4, observation_profile="extended", noise_std=0.0)
    zl, zf, _ = noisy.reset(seeds=np.arange(4))
    ql, qf, _ = quiet.reset(seeds=np.arange(4))
    tl, tf, tm = noisy.true_observation()
    assert np.allclose(tl, ql) and np.allclose(tf, qf)  # the noise-free world reads the same
    assert not np.allclose(tl, zl)  # and the noisy one differs from it by its noise only
    assert np.abs(tl - zl).max() < 1.0
    again = BatchedSwarmEnv("world5", 4, observation_profile="extended")
    again.reset(seeds=np.arange(4))
    act = np.zeros((4, 6, 2))
    a, b = noisy.step(act), again.step(act)  # calling it changed nothing of the episodes
    assert np.array_equal(a.obs_followers, b.obs_followers)


def test_settings_from_the_command_line_are_checked():
    import argparse

    from policies.distill import _settings
    from sim.config_schema import ConfigError

    s = _settings(argparse.Namespace(rounds=7, set=["labels=observed", "world_weights=0.5,0.5", "worlds=world4,world5"]), None)
    assert s.rounds == 7 and s.labels == "observed" and s.worlds == ("world4", "world5") and s.world_weights == (0.5, 0.5)
    with pytest.raises(ConfigError, match="KEY one of"):
        _settings(argparse.Namespace(rounds=None, set=["colour=red"]), None)
    with pytest.raises(ConfigError, match="labels must be"):
        _settings(argparse.Namespace(rounds=None, set=["labels=psychic"]), None)
    with pytest.raises(ConfigError, match="batch"):
        _settings(argparse.Namespace(rounds=None, set=["batch=many"]), None)

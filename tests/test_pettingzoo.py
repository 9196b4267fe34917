"""The PettingZoo face: PettingZoo's own API test, state() layout, determinism, per-agent dicts."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import sim
from sim.env import BatchedSwarmEnv
from sim.pettingzoo_env import SwarmParallelEnv


@pytest.mark.parametrize("world, overrides", [("world5", {}), ("world1", {"observation_profile": "extended"}),
                                              ("world3", {"obstacle_motion": "static"})])
def test_pettingzoo_parallel_api(world, overrides):
    parallel_api_test(sim.parallel_env(world, seed=0, **overrides), num_cycles=1000)


def test_agents_and_spaces():
    env = sim.parallel_env("world3", seed=0)
    assert env.possible_agents == ["leader", "follower_0", "follower_1", "follower_2"]
    obs, infos = env.reset()
    assert env.agents == env.possible_agents
    assert env.action_space("leader").shape == (2,) and np.all(env.action_space("follower_1").low == -1)
    assert all(env.observation_space(a).contains(obs[a]) for a in env.agents)
    assert env.state_space.shape == (4 + 4 * 3 + 2 + 2 * 2,)


def test_state_layout_is_the_noise_free_ground_truth():
    env = sim.parallel_env("world5", seed=4)
    env.reset()
    s = env.state()
    gt = env._env.ground_truth()
    assert s.shape == env.state_space.shape == (4 + 20 + 2 + 6,)
    assert np.array_equal(s[:4], gt["leader"][0])
    assert np.array_equal(s[4:24].reshape(5, 4), gt["followers"][0])
    assert np.array_equal(s[24:26], gt["goal"][0])
    assert np.array_equal(s[26:].reshape(3, 2), gt["obstacles"][0])
    obs, *_ = env.step({a: np.zeros(2) for a in env.agents})
    # observations are noisy, the state is not
    assert not np.array_equal(obs["leader"][:4], env.state()[:4])
    assert np.allclose(obs["leader"][:4], env.state()[:4], atol=1.0)


def test_without_noise_observations_equal_the_state():
    env = sim.parallel_env("world2", seed=1, noise_std=0.0)
    obs, _ = env.reset()
    s = env.state()
    assert np.array_equal(obs["leader"][:4], s[:4]) and np.array_equal(obs["leader"][4:6], s[12:14])
    assert np.array_equal(obs["follower_1"][:4], s[8:12]) and np.array_equal(obs["follower_1"][4:7], s[:3])


def _episode(env, seed, actions_seed=0, steps=150):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(actions_seed)
    trace = [env.state()]
    for _ in range(steps):
        if not env.agents:
            break
        obs, rew, term, trunc, info = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
        trace += [env.state(), np.array([rew[a] for a in sorted(rew)])]
    return trace


def test_reset_with_seed_is_deterministic():
    a, b = SwarmParallelEnv("world5"), SwarmParallelEnv("world5")
    ta, tb = _episode(a, 21), _episode(b, 21)
    assert len(ta) == len(tb) and all(np.array_equal(x, y) for x, y in zip(ta, tb))
    assert not np.array_equal(_episode(a, 22)[0], ta[0])
    # the same env object, reset again with the same seed, repeats itself
    assert all(np.array_equal(x, y) for x, y in zip(_episode(a, 21), ta))


def test_matches_the_batched_env_and_unseeded_resets_continue_the_seed():
    pz = SwarmParallelEnv("world4", seed=8)
    obs, _ = pz.reset(seed=8)
    batch = BatchedSwarmEnv("world4", 1)
    z_l, z_f, _ = batch.reset(seed=8)
    assert np.array_equal(obs["leader"], z_l[0]) and np.array_equal(obs["follower_3"], z_f[0, 3])
    # run the batched env to its first auto-reset; the PZ env's next unseeded reset is that episode
    rng = np.random.default_rng(0)
    for _ in range(1000):
        r = batch.step(rng.uniform(-1, 1, (1, 1 + batch.max_followers, 2)))
        if r.info["done"][0]:
            break
    obs, _ = pz.reset()
    assert np.array_equal(obs["leader"], r.obs_leader[0])


def test_per_agent_rewards_and_infos_and_end_of_episode():
    env = sim.parallel_env("world2", seed=3)
    env.reset()
    rng = np.random.default_rng(1)
    for _ in range(1000):
        obs, rew, term, trunc, infos = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
        assert set(rew) == set(term) == set(trunc) == set(infos) == {"leader", "follower_0", "follower_1"}
        assert all(isinstance(v, float) for v in rew.values())
        for a, info in infos.items():
            assert info["goal"].shape == (2,) and info["obstacles"].shape == (1, 2)
            assert info["role"] == ("leader" if a == "leader" else "follower")
        if any(term.values()) or any(trunc.values()):
            break
    assert env.agents == []
    assert infos["leader"]["outcome_name"] != "running"
    ep = infos["follower_0"]["episode"]
    assert ep["done"] and ep["length"] == infos["leader"]["t"] and ep["outcome"] == infos["leader"]["outcome"]
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step({})


def test_bad_actions_and_agents_are_refused():
    env = sim.parallel_env("world1", seed=0)
    env.reset()
    with pytest.raises(KeyError, match="follower_7"):
        env.step({"follower_7": np.zeros(2)})
    with pytest.raises(ValueError, match="2 components"):
        env.step({"leader": np.zeros(3)})
    with pytest.raises(ValueError, match="render_mode"):
        SwarmParallelEnv("world1", render_mode="human")

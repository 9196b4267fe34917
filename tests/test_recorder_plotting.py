"""Trajectory recording across auto-resets, the PNG plots and the swarm-sim-demo entry point."""

import json

import numpy as np

from policies.demo import main as demo_main
from policies.demo import scripted_actions
from sim.env import BatchedSwarmEnv
from sim.metrics import summarize
from sim.plotting import plot_episode, plot_metrics
from sim.recorder import TrajectoryRecorder

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_recorder_splits_episodes_at_auto_reset_and_keeps_the_last_state():
    env = BatchedSwarmEnv("world3", 4, autoreset=True)
    env.reset(seed=3)
    rec = TrajectoryRecorder(env, slots=[1, 3], max_episodes=5)
    rec.begin()
    first = env.ground_truth()
    rng = np.random.default_rng(2)
    last_final = None
    while not rec.full:
        r = env.step(rng.uniform(-1, 1, (4, 6, 2)))
        closed = rec.record(r)
        for ep in closed:
            last_final = (ep, r.info["final_state"])
    assert len(rec.episodes) == 5 and {e.slot for e in rec.episodes} <= {1, 3}
    for ep in rec.episodes:
        assert ep.leader.shape == (ep.steps + 1, 4) and ep.steps == ep.episode_stats["length"]
        assert ep.followers.shape == (ep.steps + 1, 5, 4) and ep.obstacles.shape[0] == ep.steps + 1
        assert ep.outcome_name != "running"
    ep0 = next(e for e in rec.episodes if e.slot == 1)
    assert np.array_equal(ep0.leader[0], first["leader"][1])  # starts at the spawn
    ep, final = last_final
    assert np.array_equal(ep.leader[-1], final["leader"][ep.slot])  # ends at the pre-reset state


def test_plots_are_pngs(tmp_path):
    env = BatchedSwarmEnv("world5", 1, autoreset=False)
    z_l, z_f, _ = env.reset(seed=0)
    rec = TrajectoryRecorder(env)
    rec.begin()
    while not rec.episodes:
        r = env.step(scripted_actions(z_l, z_f))
        rec.record(r)
        z_l, z_f = r.obs_leader, r.obs_followers
    p = plot_episode(rec.episodes[0], tmp_path / "ep.png")
    assert p.read_bytes()[:8] == PNG_MAGIC and p.stat().st_size > 20_000
    s = summarize([rec.episodes[0].score()])
    q = plot_metrics({"scripted": s, "again": s}, tmp_path / "m.png")
    assert q.read_bytes()[:8] == PNG_MAGIC


def test_demo_writes_png_and_summary(tmp_path):
    # seed 3: one the scripted controller brings home. It knows nothing of its teammates and, through the filter,
    # still ends some world5 episodes in a vehicle collision (seeds 0 and 1 today; docs/safety.md, section 3)
    assert demo_main(["--world", "world5", "--seed", "3", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "trajectory.png").read_bytes()[:8] == PNG_MAGIC
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["summary"]["episodes"] == 1
    ep = summary["episode"]
    traj = json.loads((tmp_path / "trajectory.json").read_text())
    assert traj["steps"] == ep["length"] and len(traj["leader"]) == ep["length"] + 1
    assert len(traj["followers"][0]) == 5 and len(traj["obstacles"][0]) == 3
    # ... and brings this one home with the formation mostly kept
    assert ep["outcome_name"] == "success" and ep["fkr"] > 0.5

"""`swarm-sim-demo`: one episode of a world flown by a hand-written scripted controller.

Writes the trajectory PNG, the trajectory JSON and the episode's metrics to --out. The controller
(pure numpy, observations only) is a smoke test of the world, not a baseline: the leader heads
for the goal, the followers chase the leader and match its speed. It knows nothing of its
teammates, so it flies through the onboard separation filter (swarm_bridge.safety) by default, as
an agent does (--safety off: without, and the followers collide with each other)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sim.contract import FOLLOWER_LIMITS, LEADER_LIMITS, wrap_angle
from sim.env import BatchedSwarmEnv
from sim.metrics import summarize
from sim.recorder import EpisodeTrajectory, TrajectoryRecorder
from swarm_bridge.safety import filter_world_normalised

LEADER_CRUISE = 14.0  # m/s, slow enough for followers (up to 30 m/s) to catch up
HEADING_GAIN = 2.0  # 1/s, turn rate per radian of heading error
SPEED_GAIN = 0.4  # 1/s, follower speed correction per metre of range beyond the standoff
STANDOFF = 25.0  # m, follower aims to sit this far from the leader (inside the 40 m band)


def scripted_actions(obs_leader: np.ndarray, obs_followers: np.ndarray) -> np.ndarray:
    """Normalised actions (E, 1 + F, 2) from z_L (E, D) and z_F (E, F, D), paper-profile fields."""
    x, y, v, psi, gx, gy = (obs_leader[:, k] for k in range(6))
    lead_turn = wrap_angle(np.arctan2(gy - y, gx - x) - psi)
    lead = np.stack([(LEADER_CRUISE - v) / (LEADER_LIMITS.u_max * 1.0),
                     HEADING_GAIN * lead_turn / LEADER_LIMITS.omega_max], axis=-1)

    fx, fy, fv, fpsi, lx, ly, lv = (obs_followers[..., k] for k in range(7))
    rng = np.hypot(lx - fx, ly - fy)
    f_turn = wrap_angle(np.arctan2(ly - fy, lx - fx) - fpsi)
    v_want = lv + SPEED_GAIN * (rng - STANDOFF)
    foll = np.stack([(v_want - fv) / FOLLOWER_LIMITS.u_max, HEADING_GAIN * f_turn / FOLLOWER_LIMITS.omega_max], axis=-1)
    return np.clip(np.concatenate([lead[:, None], foll], axis=1), -1.0, 1.0)


def run_episode(world: str = "world5", seed: int = 0, safety: bool = True, **overrides: Any) -> EpisodeTrajectory:
    """Fly one scripted episode (through the separation filter unless `safety` is False); returns its EpisodeTrajectory."""
    env = BatchedSwarmEnv(world, num_envs=1, autoreset=False, **overrides)
    z_l, z_f, _ = env.reset(seed=seed)
    rec = TrajectoryRecorder(env, slots=[0])
    rec.begin()
    while not rec.episodes:
        action = scripted_actions(z_l, z_f)
        if safety:
            action = filter_world_normalised(env, action)
        res = env.step(action)
        rec.record(res)
        z_l, z_f = res.obs_leader, res.obs_followers
    return rec.episodes[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-sim-demo", description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="world5", help="world name (configs/worlds) or a .toml path")
    ap.add_argument("--seed", type=int, default=0, help="episode seed")
    ap.add_argument("--out", type=Path, default=Path("runs/demo"), help="output directory")
    ap.add_argument("--static", action="store_true", help="static obstacles (default: the world's motion)")
    ap.add_argument("--safety", choices=("on", "off"), default="on", help="fly through the separation filter (default on)")
    args = ap.parse_args(argv)

    from sim.plotting import plot_episode  # matplotlib only when drawing

    overrides = {"obstacle_motion": "static"} if args.static else {}
    ep = run_episode(args.world, args.seed, safety=args.safety == "on", **overrides)
    args.out.mkdir(parents=True, exist_ok=True)
    png = plot_episode(ep, args.out / "trajectory.png",
                       title=f"{args.world} seed {args.seed}, scripted controller: {ep.outcome_name} after {ep.steps} steps")
    ep.to_json(args.out / "trajectory.json")
    record = ep.score()
    summary = {"world": args.world, "seed": args.seed, "controller": "scripted (policies.demo)", "safety": args.safety,
               "episode": record.to_dict(), "summary": summarize([record])}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"{args.world} seed {args.seed}: {ep.outcome_name} after {ep.steps} steps, FKR {record.fkr:.2f}; "
          f"wrote {png}, {args.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

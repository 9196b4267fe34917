"""A fingerprint of the simulator's behaviour, to show that a refactor changed nothing.

Usage: python benchmarks/env_fingerprint.py [--steps 400] [--envs 8] [--worlds world1 world5 ...] [--no-train]
       [--checkpoint runs/NAME/checkpoint.pt ...]
Prints one JSON object: per world, the SHA-256 of everything `BatchedSwarmEnv.step` returns over
`--steps` seeded random steps with auto-reset (observations, rewards, terminated / truncated, the
step info's arrays and every finished episode's summary), of the recorder's trajectory scores
(sim.metrics.score_trajectory on the recorded ground truth), and of the loaded world config; and
the SHA-256 of every training recipe under configs/train as loaded (TrainConfig.to_dict); with
--checkpoint, of a saved run's environment resumed from its checkpoint. Run it before and after a
change: equal digests mean bit-identical behaviour."""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable from a checkout without install

from sim.env import BatchedSwarmEnv  # noqa: E402
from sim.recorder import TrajectoryRecorder  # noqa: E402
from sim.worlds import CONFIG_DIR, load_world  # noqa: E402


def _feed(h: "hashlib._Hash", value: Any) -> None:
    """Hash arrays by dtype, shape and bytes; dicts in key order; scalars by repr."""
    if isinstance(value, dict):
        for k in sorted(value):
            h.update(k.encode())
            _feed(h, value[k])
    elif isinstance(value, np.ndarray):
        h.update(f"{value.dtype}{value.shape}".encode())
        h.update(np.ascontiguousarray(value).tobytes())
    else:
        h.update(repr(value).encode())


def world_fingerprint(world: str, steps: int, envs: int, seed: int = 20261215) -> dict[str, Any]:
    env = BatchedSwarmEnv(world, envs)
    rec = TrajectoryRecorder(env, slots=range(envs))
    h_step, h_ep = hashlib.sha256(), hashlib.sha256()
    _feed(h_step, dict(zip(("obs_leader", "obs_followers", "follower_mask"), env.reset(seed=seed))))
    rec.begin()
    actions = np.random.default_rng(seed)
    episodes = 0
    for _ in range(steps):
        r = env.step(actions.uniform(-1.1, 1.1, (envs, 1 + env.max_followers, 2)))
        rec.record(r)
        _feed(h_step, {"obs_leader": r.obs_leader, "obs_followers": r.obs_followers, "follower_mask": r.follower_mask,
                       "reward_leader": r.reward_leader, "reward_followers": r.reward_followers,
                       "terminated": r.terminated, "truncated": r.truncated,
                       "info": {k: v for k, v in r.info.items() if k not in ("episode", "final_state")}})
        if "episode" in r.info:
            episodes += int(r.info["episode"]["done"].sum())
            _feed(h_ep, r.info["episode"])
            _feed(h_step, r.info["final_state"])
    h_score = hashlib.sha256()
    for tr in rec.episodes:
        _feed(h_score, tr.score().to_dict())
    return {"steps": h_step.hexdigest(), "episodes": h_ep.hexdigest(), "episodes_finished": episodes,
            "recorder_scores": h_score.hexdigest(), "world_config": hashlib.sha256(
                json.dumps(load_world(world).to_dict(), sort_keys=True).encode()).hexdigest()}


def checkpoint_fingerprint(path: str, steps: int, seed: int = 20261215) -> dict[str, Any]:
    """Resume a saved run's environment (its checkpoint's env state, running episode totals included) in the
    world of its current stage, as swarm-train --resume does, and hash what `steps` seeded random steps return."""
    from policies.checkpoint import load  # torch: only when asked for

    state = load(path)
    cfg, cur = state["config"], state["curriculum"]
    world = cfg["curriculum"]["worlds"][cur["stage"] - 1]
    env = BatchedSwarmEnv(load_world(world, observation_profile=cfg["run"]["profile"]), cfg["run"]["num_envs"])
    env.load_state_dict(state["env"])
    h = hashlib.sha256()
    actions = np.random.default_rng(seed)
    episodes = 0
    for _ in range(steps):
        r = env.step(actions.uniform(-1.1, 1.1, (env.num_envs, 1 + env.max_followers, 2)))
        _feed(h, {"obs_leader": r.obs_leader, "obs_followers": r.obs_followers, "reward_leader": r.reward_leader,
                  "reward_followers": r.reward_followers, "terminated": r.terminated, "truncated": r.truncated,
                  "episode": r.info.get("episode", {})})
        episodes += int(r.info["episode"]["done"].sum()) if "episode" in r.info else 0
    return {"world": world, "stage": cur["stage"], "steps": h.hexdigest(), "episodes_finished": episodes}


def train_config_fingerprint() -> dict[str, str]:
    from policies.train_config import load_train_config  # torch: only when asked for

    out = {}
    for path in sorted((CONFIG_DIR / "train").glob("*.toml")):
        d = load_train_config(path).to_dict()
        d.pop("source")
        out[path.name] = hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", nargs="+", default=["world1", "world5", "world4_meanmatch", "world5_meanmatch"])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--no-train", action="store_true", help="skip the training recipes (no torch import)")
    ap.add_argument("--checkpoint", nargs="*", default=[], help="swarm-train checkpoints whose env to resume and hash")
    args = ap.parse_args(argv)
    result: dict[str, Any] = {w: world_fingerprint(w, args.steps, args.envs) for w in args.worlds}
    for ck in args.checkpoint:
        result[f"resumed {ck}"] = checkpoint_fingerprint(ck, args.steps)
    if not args.no_train:
        result["train_configs"] = train_config_fingerprint()
    print(json.dumps(result, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())

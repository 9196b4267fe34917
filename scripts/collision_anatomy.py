"""How a policy's vehicles come to collide: which pairs, when, at what speeds, and how close and how soon its formation flies.

    .venv/bin/python scripts/collision_anatomy.py POLICY [--world world5] [--episodes 40] [--seed 1] [--safety on|off]

POLICY is what swarm-eval loads (an exported folder, a swarm-train checkpoint or a policy snapshot). The episodes
are swarm-eval's (same seeds, deterministic actions, the same filter flags). Printed: the outcomes; of the episodes
that ended in a vehicle collision, how many involved the leader, the steps they ended at and the speeds of the two
vehicles of the colliding pair (the pair closest along the last step); and, at a few steps, the median over the
episodes still flying of their closest pair, which is where the formation settles, and the share of them with every
follower in formation; the step at which each episode first had every follower in formation (the gathering after the
spawn, which no policy can make shorter than the turn and the speed difference allow, and which FKR counts against
the policy) and the FKR the same episodes give. The last line is one JSON object with every figure. Use a validation
seed (1 or 2) when the answer steers a design or a training choice."""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable from a checkout without install

from policies.evaluate import SwarmPolicy, load_policy  # noqa: E402
from sim.config_schema import one_line  # noqa: E402
from sim.contract import unscale_action  # noqa: E402
from sim.env import BatchedSwarmEnv  # noqa: E402
from sim.events import OUTCOME_NAMES, VEHICLE_COLLISION, closest_approach, vehicle_pairs  # noqa: E402
from sim.seeds import eval_slot_seeds  # noqa: E402
from swarm_bridge.safety import SafetyParams, add_filter_flags, filter_from_flags, filter_world  # noqa: E402

PROBE_STEPS = (10, 30, 60, 100, 200, 300)


def _positions(env: BatchedSwarmEnv) -> np.ndarray:
    """(E, 1 + F, 4) every vehicle's state, slot 0 the leader."""
    return np.concatenate([env.leader[:, None], env.followers], axis=1)


def anatomy(policy: SwarmPolicy, world: str, episodes: int, seed: int, safety: SafetyParams | None = None) -> dict:
    """Fly the episodes and return the figures the module docstring lists."""
    env = BatchedSwarmEnv(world, episodes, autoreset=False, observation_profile=policy.profile)
    obs = env.reset(seeds=eval_slot_seeds(seed, episodes))
    i, j, _ = vehicle_pairs(1 + env.max_followers)
    alive = np.concatenate([np.ones((episodes, 1), bool), env.follower_mask], axis=1)
    pair_ok = alive[:, i] & alive[:, j]
    done = np.zeros(episodes, bool)
    closest_by_step: dict[int, list[float]] = {s: [] for s in PROBE_STEPS}
    formed_by_step: dict[int, float | None] = {s: None for s in PROBE_STEPS}
    fkr = np.zeros(episodes)  # the scorer's, read when each episode ends
    gathered_at = np.full(episodes, -1)
    outcomes: Counter = Counter()
    crashes = []
    for step in range(env.world.episode_steps):
        phys = policy.act_batch(*obs)
        if safety is not None:
            phys = filter_world(env, phys, safety).action
        before = _positions(env).copy()
        res = env.step(unscale_action(phys, env.roles))
        after = _positions(env)
        d = closest_approach(before[:, i, :2], after[:, i, :2], before[:, j, :2], after[:, j, :2])
        d = np.where(pair_ok, d, np.inf)
        formed = res.info["in_formation"] & ~done
        gathered_at[formed & (gathered_at < 0)] = step + 1
        if step + 1 in closest_by_step:
            closest_by_step[step + 1] = [float(x) for x in d.min(axis=1)[~done]]
            formed_by_step[step + 1] = round(float(formed[~done].mean()), 3) if (~done).any() else None
        finished = res.info["done"] & ~done
        for e in np.flatnonzero(finished):
            outcome = int(res.info["outcome"][e])
            fkr[e] = res.info["episode"]["fkr"][e]
            outcomes[OUTCOME_NAMES[outcome]] += 1
            if outcome == VEHICLE_COLLISION:
                p = int(np.argmin(d[e]))
                crashes.append({"episode": int(e), "step": step + 1, "pair": [int(i[p]), int(j[p])], "distance_m": round(float(d[e, p]), 2),
                                "speeds_mps": [round(float(after[e, i[p], 2]), 1), round(float(after[e, j[p], 2]), 1)]})
        done |= res.info["done"]
        obs = (res.obs_leader, res.obs_followers, res.follower_mask)
        if done.all():
            break
    median_closest = {str(s): (round(float(np.median(v)), 2) if v else None) for s, v in closest_by_step.items()}
    gathered = gathered_at[gathered_at > 0]
    return {"world": world, "episodes": episodes, "seed": seed, "safety": safety is not None,
            "outcomes": dict(outcomes), "vehicle_collisions": len(crashes),
            "with_leader": sum(c["pair"][0] == 0 for c in crashes),
            "between_followers": sum(c["pair"][0] != 0 for c in crashes),
            "collision_steps": sorted(c["step"] for c in crashes),
            "median_closest_pair_m_at_step": median_closest,
            "in_formation_share_at_step": {str(s): v for s, v in formed_by_step.items()},
            "gathered_episodes": int(gathered.size),
            "gathered_at_step_median": float(np.median(gathered)) if gathered.size else None,
            "fkr": round(float(fkr.mean()), 4), "collisions": crashes}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--world", default="world5")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    add_filter_flags(ap, "off", "every vehicle")
    args = ap.parse_args(argv)
    try:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
        policy = load_policy(args.policy)
        out = anatomy(policy, args.world, args.episodes, args.seed, filter_from_flags(args))
    except (OSError, ValueError) as exc:
        print(f"collision_anatomy: {one_line(exc)}", file=sys.stderr)
        return 2
    print(f"outcomes: {out['outcomes']}")
    print(f"vehicle collisions: {out['vehicle_collisions']} ({out['with_leader']} with the leader, "
          f"{out['between_followers']} between followers), at steps {out['collision_steps']}")
    for c in out["collisions"]:
        print(f"  episode {c['episode']}: step {c['step']}, vehicles {c['pair'][0]} and {c['pair'][1]} at {c['distance_m']} m, "
              f"{c['speeds_mps'][0]} and {c['speeds_mps'][1]} m/s")
    print("median closest pair of the episodes still flying, m: "
          + ", ".join(f"step {s}: {v}" for s, v in out["median_closest_pair_m_at_step"].items()))
    print("share of them with every follower in formation: "
          + ", ".join(f"step {s}: {v}" for s, v in out["in_formation_share_at_step"].items()))
    print(f"every follower in formation first at step {out['gathered_at_step_median']} (median of the "
          f"{out['gathered_episodes']} episodes that got there); FKR {out['fkr']}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

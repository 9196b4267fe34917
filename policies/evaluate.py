"""`swarm-eval`: score a policy on a world with the metrics of docs/world.md, through onnxruntime.

    swarm-eval --policy policies/pretrained/acmasac --world world5 --episodes 100 --seed 0 \
               --json out.json --plot out.png [--p-drop 0.2 --drop-mode mask|hold]

The policy is an exported folder (what flies is what is scored) or a swarm-train checkpoint.
Actions are deterministic; evaluation seeds come from their own base, apart from the training
seeds. Each of N env slots contributes exactly its first episode, so long episodes count as
much as short ones."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sim.seeds import EVAL_SEED_BASE, eval_slot_seeds
from sim.contract import unscale_action
from sim.env import BatchedSwarmEnv
from sim.events import closest_pair
from sim.metrics import EpisodeCollector
from sim.policy_runtime import OnnxSwarmPolicy
from sim.recorder import TrajectoryRecorder
from sim.config_schema import one_line, refuse
from sim.worlds import PAPER_WORLD_OVERRIDES
from swarm_bridge.safety import InterventionStats, SafetyParams, add_filter_flags, filter_from_flags, filter_world

eval_seeds = eval_slot_seeds


class SwarmPolicy(Protocol):
    """What the evaluator flies: OnnxSwarmPolicy, TorchSwarmPolicy and the classic controllers (which also have a
    `bind(env)`, called after the reset). `profile` names the observation layout to build for it."""

    profile: str

    def act_batch(self, z_leader: np.ndarray, z_followers: np.ndarray, follower_mask: np.ndarray,
                  leader_view_mask: np.ndarray | None = None, follower_view_mask: np.ndarray | None = None,
                  follower_leader_valid: np.ndarray | None = None) -> np.ndarray: ...

    def leader_action(self, z_leader: np.ndarray, z_followers: np.ndarray, follower_mask: np.ndarray) -> np.ndarray: ...

    def follower_action(self, z_self: np.ndarray, z_leader: np.ndarray, z_others: np.ndarray, others_mask: np.ndarray,
                        leader_valid: np.ndarray) -> np.ndarray: ...


class TorchSwarmPolicy:
    """A training checkpoint answering the same calls as OnnxSwarmPolicy (for comparisons).

    Every call runs on one thread, as the ONNX sessions do, and leaves the caller's thread count as it was: at
    these sizes a second thread gained nothing on an idle 2-core machine (40 world5 episodes: 10.8 and 13.4 s on
    two threads, 11.2 and 13.4 s on one) and cost six times over when the other core was busy (20 episodes: 79 s
    against 12.5 s). Without lost updates to model, all followers are computed in one batched pass of the
    actor (`FollowerActor.forward`, keys projected once per vehicle), which is the per-vehicle view of the
    exported graph computed together (tests/test_export.py) and 1.5 times faster."""

    def __init__(self, checkpoint: str | Path) -> None:
        import torch

        from policies.export import FollowerPolicyGraph, LeaderPolicyGraph, learner_from_checkpoint

        learner, _ = learner_from_checkpoint(checkpoint)
        self._torch = torch
        self.profile = learner.cfg.profile
        self._lead = LeaderPolicyGraph(learner.leader).eval()
        self._fol = FollowerPolicyGraph(learner.follower).eval()

    def act_batch(self, z_leader: np.ndarray, z_followers: np.ndarray, follower_mask: np.ndarray,
                  leader_view_mask: np.ndarray | None = None, follower_view_mask: np.ndarray | None = None,
                  follower_leader_valid: np.ndarray | None = None) -> np.ndarray:
        """OnnxSwarmPolicy.act_batch, on one thread; batched over the followers when every view is whole."""
        t = self._torch
        threads = t.get_num_threads()
        t.set_num_threads(1)
        try:
            views = (leader_view_mask, follower_view_mask, follower_leader_valid)
            if any(v is not None for v in views) or np.asarray(z_followers).shape[1] == 0:
                return OnnxSwarmPolicy.act_batch(self, z_leader, z_followers, follower_mask, *views)
            with t.no_grad():
                zl = t.as_tensor(np.asarray(z_leader), dtype=t.float32)
                zf = t.as_tensor(np.asarray(z_followers), dtype=t.float32)
                fm = t.as_tensor(np.asarray(follower_mask), dtype=t.bool)
                lead = self._lead(zl, zf, fm)
                mu, _ = self._fol.actor(zl, zf, fm)
                fol = t.tanh(mu) * self._fol.scale * fm.unsqueeze(-1)
                return t.cat([lead.unsqueeze(1), fol], dim=1).numpy()
        finally:
            t.set_num_threads(threads)

    def leader_action(self, zl: np.ndarray, zf: np.ndarray, fm: np.ndarray) -> np.ndarray:
        t = self._torch
        with t.no_grad():
            return self._lead(t.as_tensor(zl, dtype=t.float32), t.as_tensor(zf, dtype=t.float32), t.as_tensor(fm, dtype=t.bool)).numpy()

    def follower_action(self, zs: np.ndarray, zl: np.ndarray, zo: np.ndarray, om: np.ndarray, lv: np.ndarray) -> np.ndarray:
        t = self._torch
        with t.no_grad():
            return self._fol(*(t.as_tensor(x, dtype=t.float32) for x in (zs, zl, zo)), t.as_tensor(om, dtype=t.bool),
                             t.as_tensor(lv, dtype=t.bool)).numpy()


CLASSIC_NAMES = ("rrtstar", "apf")  # controllers, not files: policies.classic


def load_policy(path: str | Path) -> SwarmPolicy:
    """An exported folder, a swarm-train checkpoint, or a classic controller by name ('rrtstar', 'apf')."""
    if str(path) in CLASSIC_NAMES:
        from policies.classic import classic_policy

        return classic_policy(str(path))
    p = Path(path)
    return TorchSwarmPolicy(p) if p.is_file() else OnnxSwarmPolicy(p)


class PacketDropout:
    """Each agent misses each teammate's update with probability p per step (docs/world.md, Learner).

    mode "mask": a missed teammate is masked for that step; "hold": its last received value is used
    (masked until a first value arrives)."""

    def __init__(self, p: float, mode: str, num_envs: int, max_followers: int, seed: int) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"--p-drop must be in [0, 1], got {p}")
        if mode not in ("mask", "hold"):
            raise ValueError(f"--drop-mode must be 'mask' or 'hold', got {mode!r}")
        self.p, self.mode = p, mode
        self.rng = np.random.default_rng(seed)
        E, F = num_envs, max_followers
        self.heard = np.zeros((E, 1 + F, 1 + F), bool)  # receiver, sender: received at least once this episode
        self.last: np.ndarray | None = None  # (E, receiver, sender, D)

    def reset_slots(self, which: np.ndarray) -> None:
        self.heard[which] = False

    def act(self, policy: SwarmPolicy, zl: np.ndarray, zf: np.ndarray, fm: np.ndarray) -> np.ndarray:
        E, F, D = zf.shape
        if self.p == 0:
            return policy.act_batch(zl, zf, fm)
        got = self.rng.random((E, 1 + F, 1 + F)) >= self.p  # this step's deliveries
        if self.mode == "mask":
            return policy.act_batch(zl, zf, fm, leader_view_mask=got[:, 0, 1:], follower_view_mask=got[:, 1:, 1:],
                                    follower_leader_valid=got[:, 1:, 0])
        z_all = np.concatenate([zl[:, None], zf], axis=1)  # sender's own observation
        if self.last is None:
            self.last = np.zeros((E, 1 + F, 1 + F, D), np.float32)
        self.last = np.where(got[..., None], z_all[:, None], self.last)
        self.heard |= got
        out = np.zeros((E, 1 + F, 2), np.float32)
        view_l = self.last[:, 0, 1:]
        out[:, 0] = policy.leader_action(zl, view_l, fm & self.heard[:, 0, 1:])
        for i in np.flatnonzero(fm.any(axis=0)):  # per follower slot (<= max followers), batched over episodes
            others = [j for j in range(F) if j != i]
            zo = self.last[:, 1 + i, [1 + j for j in others]]
            om = fm[:, others] & self.heard[:, 1 + i, [1 + j for j in others]]
            act = policy.follower_action(zf[:, i], self.last[:, 1 + i, 0], zo, om, self.heard[:, 1 + i, 0])
            out[:, 1 + i] = np.where(fm[:, i, None], act, 0.0)
        return out


def evaluate(policy: SwarmPolicy, world: str, episodes: int, seed: int, p_drop: float = 0.0, drop_mode: str = "mask",
             record_slots: int = 2, overrides: dict | None = None, progress: bool = True,
             safety: SafetyParams | None = None) -> tuple[dict[str, Any], list]:
    """Run `episodes` episodes (one per slot) deterministically; returns (summary, trajectories).

    `safety` runs the onboard separation filter (swarm_bridge.safety) on every vehicle between the
    policy and the world, as each agent does in flight; the summary then carries `safety`, with `breaches`:
    every episode whose closest approach fell below d_safe, the step it happened, the closest pair at the spawn and
    whether the filter was already infeasible on the episode's first tick: with either, the spawn left it no way out."""
    env = BatchedSwarmEnv(world, episodes, autoreset=False, observation_profile=policy.profile, **(overrides or {}))
    roles = env.roles
    obs = env.reset(seeds=eval_seeds(seed, episodes))
    if hasattr(policy, "bind"):  # a classic controller: the world's obstacles are its map (policies.classic)
        policy.bind(env)
    collector = EpisodeCollector(target=episodes, first_per_slot=True)
    recorder = TrajectoryRecorder(env, slots=range(min(record_slots, episodes)))
    recorder.begin()
    dropper = PacketDropout(p_drop, drop_mode, episodes, env.max_followers, seed)
    stats = InterventionStats() if safety is not None else None
    closest, closest_step = np.full(episodes, np.inf), np.zeros(episodes, int)
    infeasible_at_start = np.zeros(episodes, bool)
    done = np.zeros(episodes, bool)
    t0 = last = time.monotonic()
    for step in range(env.world.episode_steps):
        phys = dropper.act(policy, *obs)
        if stats is not None:
            filtered = filter_world(env, phys, safety)
            live = np.concatenate([np.ones((episodes, 1), bool), env.follower_mask], axis=1) & ~done[:, None]
            stats.add(phys, filtered, live)
            if step == 0:
                infeasible_at_start = (~filtered.feasible & live).any(axis=1)
                spawn_closest = closest_pair(env.leader, env.followers, env.follower_mask)
            phys = filtered.action
        res = env.step(unscale_action(phys, roles))
        if stats is not None:
            d = np.where(done, np.inf, res.info["min_pair_distance"])
            closer = d < closest
            closest[closer], closest_step[closer] = d[closer], step
        recorder.record(res)
        if "episode" in res.info:
            ep = dict(res.info["episode"])
            ep["done"] = ep["done"] & ~done  # without auto-reset a finished slot keeps reporting
            collector.add(ep)
        done |= res.info["done"]
        obs = (res.obs_leader, res.obs_followers, res.follower_mask)
        now = time.monotonic()
        if progress and now - last > 5:
            rate = (step + 1) / (now - t0)
            print(f"[eval] {world}: step {step + 1}/{env.world.episode_steps}, {done.sum()}/{episodes} episodes done, "
                  f"{rate:.0f} steps/s, ETA {(env.world.episode_steps - step - 1) / rate:.0f} s", flush=True)
            last = now
        if done.all():
            break
    summary = collector.summary()
    filter_doc = None
    if stats is not None:
        breaches = [{"episode": int(e), "closest_m": round(float(closest[e]), 3), "step": int(closest_step[e]),
                     "spawn_closest_m": round(float(spawn_closest[e]), 3),
                     "filter_infeasible_at_first_tick": bool(infeasible_at_start[e])}
                    for e in np.flatnonzero(closest < safety.d_safe)]
        doomed = sum(b["filter_infeasible_at_first_tick"] or b["spawn_closest_m"] < safety.d_safe for b in breaches)
        filter_doc = stats.summary() | {"enabled": True, "params": asdict(safety), "breaches": breaches,
                                        "breaches_from_spawn": doomed}
    summary.update({"world": world, "seed": seed, "p_drop": p_drop, "drop_mode": drop_mode, "profile": policy.profile,
                    "eval_seed_base": EVAL_SEED_BASE, "safety": filter_doc})
    return summary, recorder.episodes


def format_table(rows: dict[str, dict[str, Any]]) -> str:
    def ci(s: dict[str, Any], k: str) -> str:
        v, c = s.get(k), s.get(k + "_ci")
        return "-" if v is None else (f"{v:.3f} [{c[0]:.3f}, {c[1]:.3f}]" if c else f"{v:.3f}")
    head = (f"{'world':<8} {'episodes':>8}  {'SR [95% CI]':<24} {'FKR [95% CI]':<24} {'SMT [95% CI]':<28} {'mean success len':>16}"
            f" {'min sep median':>14} {'vehicle coll.':>13}")
    lines = [head, "-" * len(head)]
    for name, s in rows.items():
        msl = s.get("mean_success_length")
        sep = (s.get("min_separation") or {}).get("median")
        vcol = s.get("collisions_by_cause", {}).get("vehicle_collision", 0)
        lines.append(f"{name:<8} {s['episodes']:>8}  {ci(s, 'sr'):<24} {ci(s, 'fkr'):<24} {ci(s, 'smt'):<28} "
                     f"{'-' if msl is None else f'{msl:.1f}':>16} {'-' if sep is None else f'{sep:.1f} m':>14} {vcol:>13}")
    return "\n".join(lines)


def _fail(message: str) -> int:
    return refuse("swarm-eval", message)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, help="exported policy folder (manifest.json), a swarm-train checkpoint, "
                    "or a classic controller: rrtstar, apf")
    ap.add_argument("--world", default="world5", help="a world name or TOML path; several comma-separated")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--p-drop", type=float, default=0.0, help="probability an agent misses a teammate's update per step")
    ap.add_argument("--drop-mode", default="mask", choices=("mask", "hold"))
    ap.add_argument("--json", help="write the summary (one world) or {world: summary} (several) here")
    ap.add_argument("--plot", help="trajectory PNG (one world: this path; several: suffixed per world)")
    ap.add_argument("--metrics-plot", help="bar chart PNG of SR/FKR/SMT with 95%% CIs (default: next to --plot)")
    ap.add_argument("--static-obstacles", action="store_true", help="override obstacle_motion = static")
    ap.add_argument("--paper-world", action="store_true",
                    help="the paper's world: vehicle_collision_radius = separation_radius = follower_spawn_clear_s = 0 "
                         "(docs/safety.md)")
    add_filter_flags(ap, "off", "every vehicle of every episode")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    if args.policy not in CLASSIC_NAMES and not Path(args.policy).exists():
        return _fail(f"--policy {args.policy}: no such file or folder")
    try:
        policy = load_policy(args.policy)
    except Exception as exc:  # a truncated ONNX graph, a corrupt checkpoint, a bad manifest: say which, in one line
        return _fail(f"cannot load policy {args.policy}: {one_line(exc)}")
    try:
        safety = filter_from_flags(args)
    except ValueError as exc:
        return _fail(one_line(exc))
    worlds = [w for w in args.world.split(",") if w]
    overrides = {"obstacle_motion": "static"} if args.static_obstacles else {}
    if args.paper_world:
        overrides |= PAPER_WORLD_OVERRIDES
    results: dict[str, dict[str, Any]] = {}
    trajectories: dict[str, list] = {}
    for w in worlds:
        try:
            summary, trajs = evaluate(policy, w, args.episodes, args.seed, args.p_drop, args.drop_mode,
                                      overrides=overrides, safety=safety)
        except ValueError as exc:  # an unknown world, a bad world file or option (ConfigError is a ValueError)
            return _fail(one_line(exc))
        summary["policy"] = str(args.policy)
        results[Path(w).stem] = summary
        trajectories[Path(w).stem] = trajs
    print(format_table(results))
    for name, r in results.items():
        if r.get("safety"):
            f = r["safety"]
            print(f"{name}: filter acted on {f['intervention_rate']:.0%} of vehicle ticks; closer than d_safe "
                  f"{f['params']['d_safe']:g} m in {len(f['breaches'])} of {r['episodes']} episodes, "
                  f"{f['breaches_from_spawn']} of them from the spawn (a pair spawned closer, or the filter infeasible "
                  "from the first tick)")
    if args.json:
        doc = results[next(iter(results))] if len(results) == 1 else results
        try:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(doc, indent=2))
        except OSError as exc:
            return _fail(f"--json {args.json}: {exc.strerror or exc}")
    if args.plot or args.metrics_plot:
        from sim.plotting import plot_episode, plot_metrics

        if args.plot:
            base = Path(args.plot)
            for name, trajs in trajectories.items():
                if trajs:
                    path = base if len(results) == 1 else base.with_name(f"{base.stem}_{name}{base.suffix}")
                    plot_episode(trajs[0], path, title=f"{name} seed {trajs[0].seed}: {trajs[0].outcome_name}")
        mp = Path(args.metrics_plot) if args.metrics_plot else (
            Path(args.plot).with_name(Path(args.plot).stem + "_metrics.png") if args.plot else None)
        if mp:
            plot_metrics(results, mp, title=f"{args.policy} (p_drop={args.p_drop})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

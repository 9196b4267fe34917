"""Sim-to-SITL fidelity: the same exported policy on the same episode seeds, in the batched simulator (swarm-eval's
evaluate) and through the full SITL loop (swarm-sitl: emulator + one agent process per vehicle + Zenoh), SR and FKR
per world and the gap in percentage points.

    .venv/bin/python benchmarks/sim_vs_sitl.py --policy policies/pretrained/acmasac --episodes 20 --speed 10 \
        [--worlds world1 world2 world3 world4 world5] [--seed 0] [--out runs/sim_vs_sitl] [--safety on|off]

Bar: |gap| <= 5 pp in SR and in FKR on world1..world5 with >= 20 episodes each. Also reported: how often the two
agree on an episode's outcome, and the SITL start speeds (swarm-sitl's default flying start puts every vehicle at its
spawn state, speed included, when the episode clock starts, as the simulator starts; `--start hover` would start
from take-off hover at the role's minimum speed). Last line: JSON."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from policies.evaluate import evaluate, load_policy  # torch-free for an exported folder; lives outside swarm_bridge
from sim.seeds import eval_episode_seeds
from swarm_bridge.safety import SafetyParams


def sim_side(policy_dir: str, world: str, episodes: int, seed: int, safety: bool) -> tuple[dict, list[str]]:
    summary, trajs = evaluate(load_policy(policy_dir), world, episodes, seed, progress=False, record_slots=episodes,
                              safety=SafetyParams() if safety else None)
    return summary, [t.outcome_name for t in trajs]


def _timing_word(timing: dict) -> str:
    """swarm-sitl's timing verdict in a few words: ok, behind its speed, or not measured."""
    if timing.get("episodes_behind"):
        return "SITL FELL BEHIND its speed"
    if timing.get("episodes_unmeasured") or not timing.get("episodes_measured"):
        return "SITL timing not measured"
    return "timing ok"


def sitl_side(policy_dir: str, world: str, episodes: int, seed: int, speed: float, out: Path, safety: bool) -> dict:
    cmd = [sys.executable, "-m", "swarm_bridge.sitl.launcher", "--world", world, "--policy", policy_dir, "--episodes",
           str(episodes), "--seed", str(seed), "--speed", str(speed), "--out", str(out), "--no-plots",
           "--safety", "on" if safety else "off"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode not in (0, 1):
        raise RuntimeError(f"swarm-sitl failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return json.loads((out / "summary.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default="policies/pretrained/acmasac")
    ap.add_argument("--worlds", nargs="+", default=[f"world{i}" for i in range(1, 6)])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/sim_vs_sitl")
    ap.add_argument("--safety", choices=("on", "off"), default="off",
                    help="the separation filter on both sides (swarm-eval --safety, swarm-sitl --safety)")
    a = ap.parse_args()
    safety = a.safety == "on"
    out = Path(a.out)
    per_world = {}
    t0 = time.monotonic()
    for w in a.worlds:
        sim, sim_outcomes = sim_side(a.policy, w, a.episodes, a.seed, safety)
        sitl = sitl_side(a.policy, w, a.episodes, a.seed, a.speed, out / w, safety)
        recs = {r["seed"]: r for r in sitl["records"] if r.get("error") is None}
        seeds = eval_episode_seeds(a.seed, a.episodes)
        agree = [sim_outcomes[k] == recs[s]["outcome_name"] for k, s in enumerate(seeds) if s in recs]
        starts = [v for r in recs.values() for v in r.get("start_speeds", [])]
        row = {"episodes": a.episodes, "sitl_episodes": sitl.get("episodes", 0), "sitl_errors": len(sitl.get("errors", [])),
               "sim_sr": sim["sr"], "sitl_sr": sitl.get("sr"), "sim_fkr": sim["fkr"], "sitl_fkr": sitl.get("fkr"),
               # rounded to 1e-9 pp: one episode of 20 is 5 pp, not 5.000000000000004 (0.75 - 0.8 in binary)
               "sr_gap_pp": round(100.0 * (sitl.get("sr", float("nan")) - sim["sr"]), 9),
               "fkr_gap_pp": round(100.0 * (sitl.get("fkr", float("nan")) - sim["fkr"]), 9),
               "outcome_agreement": float(np.mean(agree)) if agree else None,
               "sitl_start_speed_mean": float(np.mean(starts)) if starts else None,
               "sim_min_separation": sim["min_separation"], "sitl_min_separation": sitl.get("min_separation"),
               "sim_vehicle_collisions": sim["collisions_by_cause"]["vehicle_collision"],
               "sitl_vehicle_collisions": sitl.get("collisions_by_cause", {}).get("vehicle_collision"),
               "sim_intervention_rate": (sim.get("safety") or {}).get("intervention_rate"),
               "sitl_intervention_rate": (sitl.get("safety") or {}).get("intervention_rate"),
               # whether the machine kept up with --speed (swarm-sitl's timing): a starved SITL run measures the
               # machine, not the gap, and cannot pass
               "sitl_timing_ok": (sitl.get("timing") or {}).get("ok", False),
               "sitl_max_slip_share": (sitl.get("timing") or {}).get("max_slip_share")}
        per_world[w] = row
        print(f"{w}: SR sim {row['sim_sr']:.3f} sitl {row['sitl_sr']:.3f} gap {row['sr_gap_pp']:+.1f} pp | "
              f"FKR sim {row['sim_fkr']:.3f} sitl {row['sitl_fkr']:.3f} gap {row['fkr_gap_pp']:+.1f} pp | "
              f"same outcome {row['outcome_agreement']:.2f} | min sep sim {row['sim_min_separation']['min']:.1f} m "
              f"sitl {(row['sitl_min_separation'] or {}).get('min') or float('nan'):.1f} m | {row['sitl_errors']} SITL errors | "
              f"{_timing_word(sitl.get('timing') or {})} | "
              f"{time.monotonic() - t0:.0f} s elapsed", flush=True)
    doc = {"policy": a.policy, "episodes_per_world": a.episodes, "speed": a.speed, "seed": a.seed, "safety": a.safety,
           "max_sr_gap_pp": max(abs(r["sr_gap_pp"]) for r in per_world.values()),
           "max_fkr_gap_pp": max(abs(r["fkr_gap_pp"]) for r in per_world.values()),
           "bar_pp": 5.0, "worlds": per_world, "wall_s": round(time.monotonic() - t0, 1)}
    doc["sitl_timing_ok"] = all(r["sitl_timing_ok"] for r in per_world.values())
    doc["passes"] = (doc["max_sr_gap_pp"] <= 5.0 and doc["max_fkr_gap_pp"] <= 5.0 and a.episodes >= 20
                     and doc["sitl_timing_ok"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "sim_vs_sitl.json").write_text(json.dumps(doc, indent=2))
    print(json.dumps(doc))


if __name__ == "__main__":
    main()

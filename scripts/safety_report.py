"""Score a policy against the safe world's bars: world5 with the separation filter off and on (and, with
--paper-world, in the paper's world too), on unseen episodes, and say which bar holds.

    python scripts/safety_report.py POLICY [--episodes 100] [--seed 0] [--json OUT.json] [--paper-world]

POLICY is an exported folder, a swarm-train checkpoint or a policy snapshot (swarm-eval loads all three). The
bars (docs/safety.md): filter off, SR >= 0.9, FKR >= 0.8, a vehicle collision in at most 2 % of the episodes,
median per-episode minimum separation >= 8 m; filter on, no pair ever closer than 5 m, SR >= 0.9, FKR >= 0.8.
Selection on these numbers must use a validation seed (--seed 1 or 2), never the reported seed 0."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from policies.evaluate import evaluate, load_policy
from sim.worlds import PAPER_WORLD_OVERRIDES
from swarm_bridge.safety import SafetyParams

BAR_SR, BAR_FKR, BAR_VCOL_SHARE, BAR_MEDIAN_SEP = 0.9, 0.8, 0.02, 8.0


def bars(off: dict, on: dict) -> dict[str, bool]:
    """Each bar of the safe world, held or not, from the filter-off and filter-on summaries."""
    n = off["episodes"]
    return {
        "off_sr": off["sr"] >= BAR_SR,
        "off_fkr": off["fkr"] >= BAR_FKR,
        "off_vehicle_collisions": off["collisions_by_cause"]["vehicle_collision"] <= BAR_VCOL_SHARE * n,
        "off_median_separation": (off["min_separation"]["median"] or 0.0) >= BAR_MEDIAN_SEP,
        "on_min_separation": (on["min_separation"]["min"] or 0.0) >= SafetyParams().d_safe,
        "on_sr": on["sr"] >= BAR_SR,
        "on_fkr": on["fkr"] >= BAR_FKR,
    }


def row(name: str, s: dict) -> str:
    sep = s["min_separation"]
    acts = s["safety"]["intervention_rate"] if s.get("safety") else None
    return (f"{name:<16} SR {s['sr']:.2f} [{s['sr_ci'][0]:.2f}, {s['sr_ci'][1]:.2f}]  FKR {s['fkr']:.3f} "
            f"[{s['fkr_ci'][0]:.3f}, {s['fkr_ci'][1]:.3f}]  vehicle collisions {s['collisions_by_cause']['vehicle_collision']:3d}  "
            f"min sep median {sep['median']:.2f} m, min {sep['min']:.2f} m  success length {s['mean_success_length'] or 0:.0f}"
            + (f"  filter acts {acts:.0%}" if acts is not None else ""))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--world", default="world5")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="0: the reported seed; 1 and 2: validation seeds")
    ap.add_argument("--paper-world", action="store_true", help="also score it in the paper's world (filter off)")
    ap.add_argument("--json", type=Path, help="write {paper_world_filter_off?, safe_world_filter_off, safe_world_filter_on, bars}")
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error("--episodes must be >= 1")
    if not Path(a.policy).exists():
        print(f"safety_report: {a.policy}: no such file or folder", file=sys.stderr)
        return 2
    policy = load_policy(a.policy)
    runs = {"safe_world_filter_off": ({}, None), "safe_world_filter_on": ({}, SafetyParams())}
    if a.paper_world:
        runs = {"paper_world_filter_off": (dict(PAPER_WORLD_OVERRIDES), None)} | runs
    doc: dict = {}
    for name, (overrides, safety) in runs.items():
        t0 = time.monotonic()
        s, _ = evaluate(policy, a.world, a.episodes, a.seed, overrides=overrides, safety=safety, progress=False)
        s["policy"], s["wall_s"] = str(a.policy), round(time.monotonic() - t0, 1)
        doc[name] = s
        print(row(name, s), flush=True)
    doc["bars"] = bars(doc["safe_world_filter_off"], doc["safe_world_filter_on"])
    held = [k for k, v in doc["bars"].items() if v]
    print(f"bars held: {len(held)} of {len(doc['bars'])}: " + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in doc["bars"].items()))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(doc, indent=2))
    print(json.dumps({"policy": str(a.policy), "seed": a.seed, "episodes": a.episodes,
                      **{f"{k}_{m}": doc[k][m] for k in runs for m in ("sr", "fkr")}, "bars": doc["bars"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

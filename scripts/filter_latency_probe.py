"""How late a teammate's state may be before the separation filter stops keeping a pair apart.

    .venv/bin/python scripts/filter_latency_probe.py [--right-of-way-deg 0 5] [--delays 0 1 2 3 4 5 6]

Two followers, both filtering (swarm_bridge.safety.filter_actions) and both commanded straight on (u = omega = 0),
meet in the encounters below in the world's kinematics (sim.contract.step_dynamics). Each hears the other's state a
fixed number of 0.1 s ticks late, either believing it fresh ("untold", the age a receiver sees without a shared
clock when the latency is constant) or knowing its age ("told", what GPS-time stamps give, docs/bus.md). Printed:
the closest approach along the step segments (sim.events.closest_approach), per encounter and delay; the keep-out
radius is d_safe = 5 m. The last line is one JSON object with every figure."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable from a checkout without install

from sim.contract import FOLLOWER, step_dynamics  # noqa: E402
from sim.events import closest_approach  # noqa: E402
from swarm_bridge.safety import SafetyParams, filter_actions  # noqa: E402

# [x, y, v, psi] of the two vehicles at the start
ENCOUNTERS: dict[str, list[list[float]]] = {
    "head-on 25 m/s, 2 m offset": [[300, 300, 25, 0], [340, 302, 25, np.pi]],
    "head-on 30 m/s": [[300, 300, 30, 0], [380, 300, 30, np.pi]],
    "right angle 25 m/s": [[300, 300, 25, 0], [360, 360, 25, -np.pi / 2]],
    "right angle 30 m/s": [[300, 300, 30, 0], [370, 370, 30, -np.pi / 2]],
    "crossing 135 deg": [[300, 300, 25, 0], [380, 340, 25, -3 * np.pi / 4]],
    "converging 20 deg": [[300, 300, 25, np.radians(10)], [300, 340, 25, -np.radians(10)]],
}
STEPS = 200


def closest(params: SafetyParams, start: list[list[float]], delay_ticks: int, told: bool) -> float:
    """Closest approach (m) of the pair over STEPS ticks when each hears the other `delay_ticks` late."""
    a, b = np.array(start[0], float), np.array(start[1], float)
    history = [(a.copy(), b.copy())] * (delay_ticks + 1)
    age = np.full((1, 1), delay_ticks * 0.1 if told else 0.0)
    ok, none_xy, none_ok = np.ones((1, 1), bool), np.zeros((1, 0, 2)), np.zeros((1, 0), bool)
    best = np.inf
    for _ in range(STEPS):
        seen_a, seen_b = history[-1 - delay_ticks]
        act_a = filter_actions(a[None], np.zeros((1, 2)), np.array([FOLLOWER]), seen_b[None, None], age, ok, none_xy,
                               none_ok, params).action[0]
        act_b = filter_actions(b[None], np.zeros((1, 2)), np.array([FOLLOWER]), seen_a[None, None], age, ok, none_xy,
                               none_ok, params).action[0]
        a2, b2 = step_dynamics(a, act_a, FOLLOWER), step_dynamics(b, act_b, FOLLOWER)
        best = min(best, float(closest_approach(a[:2], a2[:2], b[:2], b2[:2])))
        a, b = a2, b2
        history.append((a.copy(), b.copy()))
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--right-of-way-deg", type=float, nargs="+", default=[0.0, 5.0])
    ap.add_argument("--delays", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5, 6], help="ticks of 0.1 s")
    args = ap.parse_args(argv)
    figures: dict[str, dict] = {}
    for deg in args.right_of_way_deg:
        params = SafetyParams(right_of_way_deg=deg)
        print(f"right_of_way_deg = {deg:g}: closest approach (m) at delays {[d / 10 for d in args.delays]} s")
        rows = {}
        for name, start in ENCOUNTERS.items():
            rows[name] = {kind: [round(closest(params, start, d, kind == "told"), 2) for d in args.delays]
                          for kind in ("untold", "told")}
            print(f"  {name:28s} untold {rows[name]['untold']}\n  {'':28s} told   {rows[name]['told']}")
        worst = {kind: min(min(r[kind]) for r in rows.values()) for kind in ("untold", "told")}
        print(f"  smallest: untold {worst['untold']:.2f} m, told {worst['told']:.2f} m")
        figures[f"{deg:g}"] = {"encounters": rows, "smallest_untold_m": worst["untold"], "smallest_told_m": worst["told"]}
    print(json.dumps({"delays_s": [d / 10 for d in args.delays], "d_safe_m": SafetyParams().d_safe,
                      "right_of_way_deg": figures}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

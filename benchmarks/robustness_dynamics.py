"""The shipped policy on dynamics it was not trained on: the same episodes in the batched simulator (the kinematics
it was trained on), through SITL on the unicycle airframe (the same kinematics over MAVLink: the baseline of this
run), and through SITL on the multirotor airframe with a velocity time constant of 0.3 s and 0.6 s, and with 3 m/s
of wind plus gusts; and the same multirotor conditions with the agents' lag-compensated setpoints (--tracking-tau, the
fix this benchmark measures). SR, FKR and the minimum vehicle separation per condition, as a table, a JSON and a PNG.

    .venv/bin/python benchmarks/robustness_dynamics.py --policy policies/pretrained/acmasac --world world5 \
        --episodes 20 --speed 5 [--seed 0] [--safety off|on] [--out runs/robustness_dynamics] [--conditions ...] \
        [--reuse]

Each SITL condition is one swarm-sitl run (emulator + one agent process per vehicle + Zenoh) over the episode seeds
swarm-eval flies for --seed, so every condition flies the very same spawns. The wind blows from 045 degrees (against
world5's south-west to north-east missions), steady 3 m/s plus gusts of 1.5 m/s standard deviation per axis with a
2 s correlation time, seeded per episode by the episode seed. --safety runs the agents' separation filter on both
sides (swarm-eval --safety, swarm-sitl --safety); off by default, so the figures are the policy's own. Writes
OUT/robustness_dynamics.json and .png; the last stdout line is the JSON object of the figures. --reuse takes a SITL
condition's OUT/CONDITION/summary.json from an earlier run instead of flying it again, when that run flew the same
policy folder, world, seed, safety setting and number of episodes (a long table can be completed over sessions)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from policies.evaluate import evaluate, load_policy  # torch-free for an exported folder
from swarm_bridge.safety import SafetyParams

WIND = ["--wind-speed", "3", "--wind-from", "45", "--wind-gust", "1.5"]
CONDITIONS: dict[str, tuple[str, list[str]]] = {  # name -> (description, swarm-sitl flags); "sim" is the simulator
    "sim": ("batched simulator (trained kinematics)", []),
    "sitl_unicycle": ("SITL, unicycle airframe (baseline)", ["--airframe", "unicycle"]),
    "mr_tau0.3": ("SITL, multirotor, tau 0.3 s", ["--airframe", "multirotor", "--velocity-tau", "0.3"]),
    "mr_tau0.6": ("SITL, multirotor, tau 0.6 s", ["--airframe", "multirotor", "--velocity-tau", "0.6"]),
    "mr_tau0.3_wind3": ("SITL, multirotor, tau 0.3 s, wind 3 m/s + gusts",
                        ["--airframe", "multirotor", "--velocity-tau", "0.3", *WIND]),
    # the fix: the agents' setpoints invert the velocity lag (swarm-sitl --tracking-tau, swarm_bridge.setpoints)
    "mr_tau0.3_comp": ("SITL, multirotor, tau 0.3 s, lag-compensated setpoints",
                       ["--airframe", "multirotor", "--velocity-tau", "0.3", "--tracking-tau", "0.3"]),
    "mr_tau0.6_comp": ("SITL, multirotor, tau 0.6 s, lag-compensated setpoints",
                       ["--airframe", "multirotor", "--velocity-tau", "0.6", "--tracking-tau", "0.6"]),
    "mr_tau0.3_wind3_comp": ("SITL, multirotor, tau 0.3 s, wind 3 m/s + gusts, lag-compensated setpoints",
                             ["--airframe", "multirotor", "--velocity-tau", "0.3", "--tracking-tau", "0.3", *WIND]),
}


def sim_condition(policy: str, world: str, episodes: int, seed: int, safety: bool) -> dict:
    t0 = time.monotonic()
    summary, _ = evaluate(load_policy(policy), world, episodes, seed, progress=False, record_slots=0,
                          safety=SafetyParams() if safety else None)
    summary["wall_s"] = round(time.monotonic() - t0, 1)
    return summary


def reusable(out: Path, policy: str, world: str, episodes: int, seed: int, safety: bool) -> dict | None:
    """An earlier run's summary of this condition, if it flew the same episodes of the same policy."""
    path = out / "summary.json"
    if not path.exists():
        return None
    s = json.loads(path.read_text())
    cfg = s.get("config", {})
    same = (Path(str(cfg.get("policy", s.get("policy", "")))).resolve() == Path(policy).resolve()
            and cfg.get("world", s.get("world")) == world and s.get("episodes") == episodes
            and cfg.get("seed", s.get("seed")) == seed and (s.get("safety") or {}).get("enabled") == safety)
    return s if same else None


def sitl_condition(policy: str, world: str, episodes: int, seed: int, speed: float, safety: bool, flags: list[str],
                   out: Path) -> dict:
    cmd = [sys.executable, "-m", "swarm_bridge.sitl.launcher", "--world", world, "--policy", policy, "--episodes",
           str(episodes), "--seed", str(seed), "--speed", str(speed), "--out", str(out), "--no-plots", "--quiet",
           "--safety", "on" if safety else "off", *flags]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode not in (0, 1):  # 1: some episode could not be flown (reported in the summary's errors)
        raise RuntimeError(f"swarm-sitl failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return json.loads((out / "summary.json").read_text())


def sitl_timing(s: dict) -> dict | None:
    """Whether a SITL condition flew on the flight stack's timing (swarm-sitl's own verdict, docs/emulator.md,
    "Keeping up"): the emulator kept its clock and the agents answered in time. None for the simulator."""
    t = s.get("timing")
    if t is None:
        return None
    return {"ok": bool(t.get("ok")), "episodes_behind": len(t.get("episodes_behind", [])),
            "episodes_agents_late": len(t.get("episodes_agents_late", [])),
            "episodes_unmeasured": len(t.get("episodes_unmeasured", [])),
            "max_setpoint_late_share": t.get("max_setpoint_late_share")}


def row(name: str, s: dict) -> dict:
    """The figures of one condition."""
    sep = s.get("min_separation") or {}
    episodes = s.get("episodes", 0)
    return {"condition": name, "description": CONDITIONS[name][0], "episodes": episodes,
            "errors": len(s.get("errors", [])), "sr": s.get("sr"), "sr_ci": s.get("sr_ci"), "fkr": s.get("fkr"),
            "fkr_ci": s.get("fkr_ci"), "min_separation_mean": sep.get("mean"), "min_separation_min": sep.get("min"),
            "outcomes": s.get("collisions_by_cause"), "wall_s": s.get("wall_s"), "timing": sitl_timing(s),
            "wall_s_per_episode": round(s["wall_s"] / max(episodes, 1), 1) if s.get("wall_s") is not None else None}


def paired_fkr(base: dict, comp: dict, rounds: int = 10000) -> dict | None:
    """The per-episode FKR gain of a compensated condition over its uncompensated twin on the same seeds: mean,
    a 95% bootstrap interval (resampling episodes, seeded) and how many episodes improved."""
    a = {r["seed"]: r["fkr"] for r in base.get("records", []) if r.get("fkr") is not None}
    b = {r["seed"]: r["fkr"] for r in comp.get("records", []) if r.get("fkr") is not None}
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    d = np.array([b[k] - a[k] for k in seeds])
    rng = np.random.default_rng(0)
    boot = d[rng.integers(0, len(d), (rounds, len(d)))].mean(axis=1)
    return {"episodes": len(d), "fkr_gain_mean": round(float(d.mean()), 4),
            "fkr_gain_ci": [round(float(x), 4) for x in np.percentile(boot, [2.5, 97.5])],
            "episodes_improved": int((d > 0).sum())}


def timing_note(t: dict | None) -> str:
    """What a condition's row must say when it did not fly on the flight stack's timing."""
    if t is None or t["ok"]:
        return ""
    return (f"; TIMING NOT KEPT (emulator behind in {t['episodes_behind']}, agents late in "
            f"{t['episodes_agents_late']}, unmeasured {t['episodes_unmeasured']} episodes)")


def fmt(x: float | None, spec: str) -> str:
    """A figure in `spec`'s format, or '-' where the run has none."""
    return "-" if x is None else format(x, spec)


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["condition"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for ax, key, label in ((axes[0], "sr", "success rate (95% CI)"), (axes[1], "fkr", "formation keeping rate (95% CI)")):
        vals = [r[key] if r[key] is not None else 0.0 for r in rows]
        lo = [max(v - (r[f"{key}_ci"] or [v, v])[0], 0.0) for v, r in zip(vals, rows)]  # a bootstrap interval
        hi = [max((r[f"{key}_ci"] or [v, v])[1] - v, 0.0) for v, r in zip(vals, rows)]  # may sit off the mean
        ax.bar(names, vals, yerr=[lo, hi], capsize=4, color=["#888"] + ["#4c72b0"] * (len(rows) - 1))
        ax.set_ylim(0, 1.05)
        ax.set_title(label)
    mean = [r["min_separation_mean"] or 0.0 for r in rows]
    worst = [r["min_separation_min"] or 0.0 for r in rows]
    x = range(len(rows))
    axes[2].bar([i - 0.2 for i in x], mean, 0.4, label="mean over episodes")
    axes[2].bar([i + 0.2 for i in x], worst, 0.4, label="worst episode")
    axes[2].set_xticks(list(x), names)
    axes[2].set_title("minimum vehicle separation (m)")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.tick_params(axis="x", rotation=30, labelsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default="policies/pretrained/acmasac")
    ap.add_argument("--world", default="world5")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--speed", type=float, default=5.0, help="emulated seconds per wall second in SITL")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/robustness_dynamics")
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    ap.add_argument("--safety", choices=("off", "on"), default="off", help="the separation filter on both sides")
    ap.add_argument("--reuse", action="store_true", help="take SITL conditions already flown into OUT (same policy, "
                                                          "world, seed, safety, episodes) instead of flying them again")
    a = ap.parse_args()
    safety = a.safety == "on"
    if a.episodes < 1:
        ap.error("--episodes must be >= 1")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    names = ["sim"] + [c for c in a.conditions if c != "sim"]  # the simulator is always the reference
    t0 = time.monotonic()
    rows = []
    summaries: dict[str, dict] = {}
    print(f"{'condition':<18} {'episodes':>8} {'SR':>6} {'FKR':>7} {'sep mean':>9} {'sep min':>8} {'s/episode':>10}  vs sim")
    for name in names:
        if name == "sim":
            s = sim_condition(a.policy, a.world, a.episodes, a.seed, safety)
        else:
            s = reusable(out / name, a.policy, a.world, a.episodes, a.seed, safety) if a.reuse else None
            if s is None:
                s = sitl_condition(a.policy, a.world, a.episodes, a.seed, a.speed, safety, CONDITIONS[name][1], out / name)
        summaries[name] = s
        r = row(name, s)
        ref = rows[0] if rows else r
        r["sr_vs_sim_pp"] = None if r["sr"] is None else round(100.0 * (r["sr"] - ref["sr"]), 1)
        r["fkr_vs_sim_pp"] = None if r["fkr"] is None else round(100.0 * (r["fkr"] - ref["fkr"]), 1)
        rows.append(r)
        print(f"{name:<18} {r['episodes']:>8} {fmt(r['sr'], '6.2f')} {fmt(r['fkr'], '7.3f')} "
              f"{fmt(r['min_separation_mean'], '9.1f')} {fmt(r['min_separation_min'], '8.1f')} "
              f"{fmt(r['wall_s_per_episode'], '10.1f')}  SR {fmt(r['sr_vs_sim_pp'], '+.1f')} pp, "
              f"FKR {fmt(r['fkr_vs_sim_pp'], '+.1f')} pp" + (f", {r['errors']} SITL errors" if r["errors"] else "")
              + timing_note(r["timing"]), flush=True)
    base = next((r for r in rows if r["condition"] == "sitl_unicycle"), None)
    for r in rows:  # against the SITL baseline of this run: what the dynamics cost, SITL's own gap aside
        r["sr_vs_sitl_unicycle_pp"] = (None if base is None or r["sr"] is None or base["sr"] is None
                                       else round(100.0 * (r["sr"] - base["sr"]), 1))
        r["fkr_vs_sitl_unicycle_pp"] = (None if base is None or r["fkr"] is None or base["fkr"] is None
                                        else round(100.0 * (r["fkr"] - base["fkr"]), 1))
    for r in rows:  # the fix against the same episodes without it
        base = r["condition"].removesuffix("_comp")
        if r["condition"].endswith("_comp") and base in summaries:
            r["paired_vs_uncompensated"] = paired_fkr(summaries[base], summaries[r["condition"]])
            p = r["paired_vs_uncompensated"]
            if p:
                print(f"{r['condition']}: FKR {p['fkr_gain_mean']:+.3f} per episode over {base} "
                      f"[{p['fkr_gain_ci'][0]:+.3f}, {p['fkr_gain_ci'][1]:+.3f}], better in {p['episodes_improved']} of "
                      f"{p['episodes']}")
    untimed = [r["condition"] for r in rows if r["timing"] is not None and not r["timing"]["ok"]]
    if untimed:  # the figures stay (they are what flew), flagged: they do not describe the flight stack's timing
        print(f"warning: {', '.join(untimed)} did not keep the flight stack's timing at --speed {a.speed:g}; rerun "
              "them at a lower --speed or on a quieter machine", file=sys.stderr, flush=True)
    doc = {"policy": a.policy, "world": a.world, "episodes_per_condition": a.episodes, "speed": a.speed, "seed": a.seed,
           "safety": a.safety, "timing_ok": not untimed,
           "wind": {"speed": 3.0, "from_deg": 45.0, "gust": 1.5, "gust_tau": 2.0},
           "conditions": {r["condition"]: r for r in rows}, "wall_s": round(time.monotonic() - t0, 1)}
    (out / "robustness_dynamics.json").write_text(json.dumps(doc, indent=2))
    plot(rows, out / "robustness_dynamics.png",
         f"{a.policy} on {a.world}: {a.episodes} episodes per condition (SITL at speed {a.speed:g}, safety {a.safety})")
    print(f"wrote {out / 'robustness_dynamics.json'} and {out / 'robustness_dynamics.png'}")
    print(json.dumps(doc))


if __name__ == "__main__":
    main()

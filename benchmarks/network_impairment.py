"""A swarm across hosts over lossy, delayed links: SITL (`swarm-sitl --hosts netns`) against the simulator's
`--p-drop`, world5, the shipped policy (docs/network.md).

    sudo .venv/bin/python benchmarks/network_impairment.py --policy policies/pretrained/acmasac --episodes 20 \
        [--losses 0 0.1 0.2 0.3 0.5] [--delays 0 50 200] [--speed 5] [--out runs/network_impairment] \
        [--json policies/pretrained/acmasac/network_impairment.json] [--png ...png] [--md ...md] [--fresh]

Per condition (loss, one-way delay on every inter-host link; `[net.link]` of the launcher's config), one
`swarm-sitl --hosts netns` run of N episodes: SR, FKR, minimum separation, and the agents' failsafes (followers that
held because their leader was lost, other holds, teammate-ticks masked as stale, follower ticks flown with the
leader masked), with the relay's datagram counts. Next to it, the simulator on the same episode seeds with the
separation filter on (as the agents fly): `--p-drop` at the link loss `p`, and at the end-to-end loss of a
vehicle-to-vehicle sample through the router, 1 - (1 - p)^2, each with `--drop-mode mask` (the teammate is masked
for that step) and `hold` (its last value is used, as the agents do within stale_s).

Resumable: the JSON is rewritten after every condition, and a condition already there with the same episode count,
seed and speed is not flown again (`--fresh` flies everything). Progress lines give the rate and the ETA. The
markdown table (`--md`, beside the JSON) is the one the README shows, rendered from the JSON by `markdown_table`
(`--render` writes it and the PNG from the JSON alone). The last line is one JSON object of the figures."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from policies.evaluate import evaluate, load_policy
from swarm_bridge.safety import SafetyParams

ROOT = Path(__file__).resolve().parent.parent
WORLD = "world5"
FULL_LOSSES = (0.0, 0.1, 0.2, 0.3, 0.5)
FULL_DELAYS = (0.0, 50.0, 200.0)


def sim_side(policy_dir: str, episodes: int, seed: int, p: float, mode: str) -> dict:
    s, _ = evaluate(load_policy(policy_dir), WORLD, episodes, seed, p, mode, progress=False, safety=SafetyParams())
    return {"p_drop": round(p, 4), "drop_mode": mode, "sr": s["sr"], "fkr": s["fkr"],
            "min_separation": (s.get("min_separation") or {}).get("min")}


def failsafes(records: list[dict]) -> dict:
    """What the agents' failsafes did, summed over the condition's episodes (from each agent's last status)."""
    out = {"leader_lost": 0, "other_holds": 0, "masked_teammate_ticks": 0, "masked_leader_ticks": 0, "policy_ticks": 0}
    for r in records:
        for st in (r.get("agent_states") or {}).values():
            reason = st.get("reason") or ""
            if st.get("state") == "holding" and reason.startswith("leader lost"):
                out["leader_lost"] += 1
            elif st.get("state") not in ("holding", "landing") or reason not in ("mission ended", ""):
                out["other_holds"] += 1
            m = st.get("masked") or {}
            out["masked_teammate_ticks"] += int(m.get("teammates", 0))
            out["masked_leader_ticks"] += int(m.get("leader", 0))
            out["policy_ticks"] += int(st.get("policy_ticks") or 0)
    return out


def sitl_condition(a: argparse.Namespace, loss: float, delay: float, out: Path, done_before: int, total: int, t0: float) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(f"[net]\nseed = {a.seed}\n[net.link]\nloss = {loss!r}\ndelay_ms = {delay!r}\n")
        cfg = f.name
    cmd = [sys.executable, "-m", "swarm_bridge.sitl.launcher", "--hosts", "netns", "--net-config", cfg, "--world", WORLD,
           "--policy", a.policy, "--episodes", str(a.episodes), "--seed", str(a.seed), "--speed", str(a.speed),
           "--out", str(out), "--no-plots", "--safety", "on"]
    tc = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    k = 0
    for line in proc.stdout:
        if " episode " in line and ("after" in line or "ERROR" in line) and line.startswith("[swarm-sitl]"):
            k += 1
            done = done_before + k
            rate = done / max(1e-9, time.monotonic() - t0) * 60.0
            eta = (total - done) / max(1e-9, rate)
            print(f"[{done}/{total}] loss {loss:.2f} delay {delay:g} ms: {line.split(': ', 1)[1].split(';')[0]} "
                  f"| {rate:.1f} episodes/min, ETA {eta:.0f} min", flush=True)
        elif "Error" in line or "error:" in line:
            print(line.rstrip(), flush=True)
    rc = proc.wait()
    Path(cfg).unlink(missing_ok=True)
    return read_condition(a, loss, delay, out, rc, time.monotonic() - tc)


def emulator_slips(out: Path) -> list[float]:
    """Per episode, the seconds the emulator fell behind its wall-clock schedule (its 'stopped' line): above 0 the
    machine did not give the flight stack the CPU it needed, and the episode measured the load, not the network."""
    slips = []
    for log in sorted(out.glob("episodes/*/emulator.log")):
        for line in log.read_text(errors="replace").splitlines():
            if '"event": "stopped"' in line:
                slips.append(float(json.loads(line).get("slipped_s", 0.0)))
    return slips


def read_condition(a: argparse.Namespace, loss: float, delay: float, out: Path, rc: int | None, wall_s: float | None) -> dict:
    """One condition's entry, from the summary.json its swarm-sitl run wrote."""
    doc = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    records = doc.get("records", [])
    slips = emulator_slips(out)
    outcomes: dict[str, int] = {}
    for r in records:
        name = r.get("outcome_name") or ("error" if r.get("error") else "unknown")
        outcomes[name] = outcomes.get(name, 0) + 1
    sep = [r["min_separation"] for r in records if isinstance(r.get("min_separation"), (int, float))]
    relay = {"seen": 0, "dropped": 0}
    for r in records:
        for key in relay:
            relay[key] += ((r.get("net") or {}).get("relay") or {}).get(key, 0)
    return {"loss": loss, "delay_ms": delay, "episodes": doc.get("episodes", 0), "sr": doc.get("sr"),
            "sr_ci": doc.get("sr_ci"), "fkr": doc.get("fkr"), "fkr_ci": doc.get("fkr_ci"),
            "min_separation": {"min": min(sep) if sep else None, "mean": float(np.mean(sep)) if sep else None},
            "failsafes": failsafes(records), "relay_datagrams": relay,
            "relay_drop_rate": relay["dropped"] / relay["seen"] if relay["seen"] else None,
            "outcomes": outcomes, "collisions_by_cause": doc.get("collisions_by_cause"),
            "cpu_starved_episodes": sum(x > 0.05 for x in slips),
            "emulator_slipped_s_max": max(slips, default=None),
            "errors": doc.get("errors", []), "exit_code": rc, "wall_s": None if wall_s is None else round(wall_s, 1),
            "seed": a.seed, "speed": a.speed, "out": str(out)}


TABLE_HEADER = ("| loss per link | one-way delay | SITL SR | SITL FKR | vehicle collisions | closest approach | "
                "followers held (leader lost) | teammate-ticks masked | CPU-starved episodes | sim SR at p, mask / hold | "
                "sim SR at 1-(1-p)^2, mask / hold |")


def markdown_table(doc: dict) -> str:
    """The conditions as the README shows them, one row per condition (delay, then loss, ascending).

    An episode that never started is counted beside the SR (which is over the episodes flown); teammate-ticks
    masked are the share of the follower ticks' teammate slots (5 per tick) masked as stale."""
    sim = {s["link_loss"]: s for s in doc.get("sim", [])}
    lines = [TABLE_HEADER, "|" + "---|" * TABLE_HEADER.count(" | ") + "---|"]

    def fmt(x: float | None, spec: str) -> str:
        return "n/a" if x is None else format(x, spec)

    for c in sorted(doc["conditions"], key=lambda c: (c["delay_ms"], c["loss"])):
        n, errors = c["episodes"], len(c.get("errors") or [])
        sr = fmt(c["sr"], ".2f") + (f" ({errors} never started)" if errors else "")
        collisions = (c.get("collisions_by_cause") or {}).get("vehicle_collision", 0)
        f = c["failsafes"]
        masked = f["masked_teammate_ticks"] / (f["policy_ticks"] * 5) if f["policy_ticks"] else None
        closest = c["min_separation"]["min"]  # None when no episode was flown
        s = sim.get(c["loss"])
        sim_p = f"{s['mask']['sr']:.2f} / {s['hold']['sr']:.2f}" if s else "n/a"
        sim_e2e = f"{s['e2e_mask']['sr']:.2f} / {s['e2e_hold']['sr']:.2f}" if s else "n/a"
        lines.append(f"| {c['loss'] * 100:.0f}% | {c['delay_ms']:.0f} ms | {sr} | {fmt(c['fkr'], '.3f')} | "
                     f"{collisions} / {n} | {'n/a' if closest is None else f'{closest:.1f} m'} | {f['leader_lost']} | "
                     f"{'n/a' if masked is None else f'{masked * 100:.1f}%'} | {c['cpu_starved_episodes']} / {n + errors} | "
                     f"{sim_p} | {sim_e2e} |")
    return "\n".join(lines) + "\n"


def plot(doc: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    conds = doc["conditions"]
    for key, ax in (("sr", axes[0]), ("fkr", axes[1])):
        for delay in sorted({c["delay_ms"] for c in conds}):
            pts = sorted((c["loss"] + 0.004 * delay / 50.0, c[key], *(c.get(f"{key}_ci") or (c[key], c[key])))
                         for c in conds if c["delay_ms"] == delay and c[key] is not None)
            if pts:  # SITL with its 95 % interval, nudged sideways per delay so the bars do not overlap
                x, y, lo, hi = (np.array(v) for v in zip(*pts))
                ax.errorbar(x, y, yerr=[y - lo, hi - y], fmt="o-", capsize=3, label=f"SITL across hosts, {delay:g} ms one way")
        for mode, style in (("mask", "s--"), ("hold", "^--")):
            for e2e in (False, True):
                pts = sorted((s["link_loss"], s[f"{'e2e_' if e2e else ''}{mode}"][key]) for s in doc["sim"])
                if pts:
                    ax.plot(*zip(*pts), style, alpha=0.6 if e2e else 0.9,
                            label=f"sim --p-drop {'1-(1-p)^2' if e2e else 'p'}, {mode}")
        ax.set_xlabel("loss on every inter-host link, p")
        ax.set_ylabel(key.upper())
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{doc['world']}, {doc['policy']}: SITL across network namespaces vs the simulator's packet dropout "
                 f"({doc['episodes']} episodes per condition)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def publish(doc: dict, md_path: Path, png_path: Path) -> None:
    """The README's table (written and printed) and the PNG, from the JSON document."""
    table = markdown_table(doc)
    md_path.write_text(table)
    try:
        plot(doc, png_path)
    except ImportError as exc:
        print(f"no PNG: {exc}", flush=True)
    print(table, end="", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="policies/pretrained/acmasac")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--losses", type=float, nargs="+", default=list(FULL_LOSSES))
    p.add_argument("--delays", type=float, nargs="+", default=list(FULL_DELAYS))
    p.add_argument("--speed", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/network_impairment")
    p.add_argument("--json", default=None, help="default: POLICY/network_impairment.json")
    p.add_argument("--png", default=None, help="default: POLICY/network_impairment.png")
    p.add_argument("--md", default=None, help="the README's table; default: POLICY/network_impairment.md")
    p.add_argument("--fresh", action="store_true", help="fly every condition again")
    p.add_argument("--redo", nargs="+", default=[], metavar="LOSS:DELAY",
                   help="fly these conditions again (e.g. 0.2:50), keeping the others")
    p.add_argument("--sim-only", action="store_true", help="only (re)compute the simulator's side and the PNG")
    p.add_argument("--reread", action="store_true",
                   help="rebuild the measured conditions' entries from their runs' summary.json under --out, fly nothing")
    p.add_argument("--render", action="store_true", help="only write the markdown table and the PNG from the JSON")
    a = p.parse_args(argv)
    jpath = Path(a.json or Path(a.policy) / "network_impairment.json")
    ppath = Path(a.png or Path(a.policy) / "network_impairment.png")
    mpath = Path(a.md or Path(a.policy) / "network_impairment.md")
    if a.render:
        if not jpath.exists():
            print(f"error: --render: {jpath} does not exist (fly the conditions first)", file=sys.stderr)
            return 2
        publish(json.loads(jpath.read_text()), mpath, ppath)
        return 0
    doc = json.loads(jpath.read_text()) if jpath.exists() and not a.fresh else {}
    doc.update({"world": WORLD, "policy": a.policy, "episodes": a.episodes, "seed": a.seed, "speed": a.speed,
                "topology": "one Zenoh router per swarm in its own namespace; agents and the ground station as "
                            "clients over one impaired UDP link each; a vehicle-to-vehicle sample crosses two links",
                "safety": "on"})
    conds: list[dict] = doc.get("conditions", [])
    if a.reread:
        for c in conds:
            c.update({k: v for k, v in read_condition(a, c["loss"], c["delay_ms"], Path(c["out"]), c.get("exit_code"),
                                                      c.get("wall_s")).items() if k not in ("seed", "speed")})

    def have(loss: float, delay: float) -> bool:
        # an episode that could not be flown (e.g. never started at 50 % loss) is a result too, kept in `errors`
        return any(c["loss"] == loss and c["delay_ms"] == delay and c.get("seed") == a.seed and c.get("speed") == a.speed
                   and c["episodes"] + len(c.get("errors") or []) == a.episodes and c.get("exit_code") in (0, 1)
                   for c in conds)

    # the unimpaired link and the headline condition (20 % loss, 50 ms) first, then the loss axis at 50 ms, then the rest
    grid = [(l_, d) for d in a.delays for l_ in a.losses]
    grid.sort(key=lambda c: (c != (0.0, 0.0), c != (0.2, 50.0), c[1] != 50.0, c[1], c[0]))
    redo = {(float(x.split(":")[0]), float(x.split(":")[1])) for x in a.redo}
    todo = [c for c in grid if not have(*c) or c in redo]
    print(f"{len(grid) - len(todo)} of {len(grid)} conditions already measured; "
          + ("the simulator's side only" if a.sim_only else f"flying {len(todo)} ({len(todo) * a.episodes} episodes)"),
          flush=True)
    if a.sim_only or a.reread:
        todo = []
    t0 = time.monotonic()
    for k, (loss, delay) in enumerate(todo):
        res = sitl_condition(a, loss, delay, Path(a.out) / f"loss{loss:g}_delay{delay:g}", k * a.episodes,
                             len(todo) * a.episodes, t0)
        conds = [c for c in conds if not (c["loss"] == loss and c["delay_ms"] == delay)] + [res]
        conds.sort(key=lambda c: (c["delay_ms"], c["loss"]))
        doc["conditions"] = conds
        jpath.write_text(json.dumps(doc, indent=2))
        print(f"loss {loss:.2f} delay {delay:g} ms: SR {res['sr']} FKR {res['fkr']} min sep "
              f"{res['min_separation']['min']} failsafes {res['failsafes']} relay drop rate {res['relay_drop_rate']}",
              flush=True)
    if not doc.get("sim") or a.fresh or a.sim_only:  # the simulator's side does not depend on the SITL one
        sim = []
        for loss in a.losses:
            e2e = 1 - (1 - loss) ** 2
            row = {"link_loss": loss, "e2e_loss": round(e2e, 4)}
            for mode in ("mask", "hold"):
                row[mode] = sim_side(a.policy, a.episodes, a.seed, loss, mode)
                row[f"e2e_{mode}"] = sim_side(a.policy, a.episodes, a.seed, e2e, mode)
            sim.append(row)
            print(f"sim p {loss:.2f}: mask SR {row['mask']['sr']:.2f}, hold SR {row['hold']['sr']:.2f}; "
                  f"p_e2e {e2e:.2f}: mask SR {row['e2e_mask']['sr']:.2f}, hold SR {row['e2e_hold']['sr']:.2f}",
                  flush=True)
        doc["sim"] = sim
    doc["conditions"] = conds
    full = [(l_, d) for d in FULL_DELAYS for l_ in FULL_LOSSES]  # the full grid (FULL_LOSSES x FULL_DELAYS), whatever this run flew
    doc["missing"] = [{"loss": l_, "delay_ms": d} for l_, d in full if not have(l_, d)]
    doc["complete"] = not doc["missing"]
    jpath.write_text(json.dumps(doc, indent=2))
    publish(doc, mpath, ppath)
    line = {"world": WORLD, "episodes": a.episodes, "complete": doc["complete"],
            "conditions": [{"loss": c["loss"], "delay_ms": c["delay_ms"], "sr": c["sr"], "fkr": c["fkr"]} for c in conds],
            "sim_mask_sr": {str(s["link_loss"]): s["mask"]["sr"] for s in doc["sim"]}}
    print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

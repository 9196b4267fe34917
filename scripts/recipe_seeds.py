"""How reproducible the shipped policy's recipe is: for each DAgger run (`python -m policies.distill --out RUN
--seed S`, from scratch), the snapshot its own in-run selection picked (selection.json `best`, validation seed 1)
scored on the unseen episodes (seed 0) against the safe world's bars, filter off and on, and the spread across
the runs.

    python scripts/recipe_seeds.py runs/recipe/s1 runs/recipe/s2 runs/recipe/s3 --out results/recipe

Writes OUT/recipe_seeds.json (per run: seed, commit, rounds, wall time, the selected round and its validation
score, the seed-0 summaries and the bars; across runs: mean, standard deviation and 95% t interval of SR and FKR,
and how many runs hold every filter-off bar) and OUT/recipe_seeds.md (the table the README shows). A run that has
not finished its rounds is refused by name; nothing here looks at seed 0 to choose."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from policies.compare import across_seeds
from policies.evaluate import evaluate, load_policy
from swarm_bridge.safety import SafetyParams

sys.path.insert(0, str(Path(__file__).resolve().parent))
from safety_report import bars  # noqa: E402  (the one definition of the safe world's bars)

OFF_BARS = ("off_sr", "off_fkr", "off_vehicle_collisions", "off_median_separation")
ON_BARS = ("on_min_separation", "on_sr", "on_fkr")


class RecipeError(ValueError):
    """A run folder that cannot be reported (one line, names the run)."""


def run_facts(run: Path) -> dict:
    """Seed, commit, settings, rounds and wall time of a finished DAgger run, and the snapshot its selection chose."""
    import torch

    sel_path, ck_path, cfg_path = run / "selection.json", run / "checkpoint.pt", run / "resumes.jsonl"
    for p in (sel_path, ck_path, cfg_path):
        if not p.exists():
            raise RecipeError(f"{run}: no {p.name} (not a policies.distill run, or not started)")
    first = json.loads(cfg_path.read_text().splitlines()[0])
    ck = torch.load(ck_path, map_location="cpu", weights_only=False)
    rounds, planned = int(ck["round"]), int(first["settings"]["rounds"])
    if rounds < planned:
        raise RecipeError(f"{run}: {rounds} of {planned} rounds done (finish it with --resume)")
    argv = first["argv"]
    seed = int(argv[argv.index("--seed") + 1]) if "--seed" in argv else 1
    best = json.loads(sel_path.read_text())["best"]
    snap = Path(best["snapshot"])
    if not snap.is_absolute() and not snap.exists():
        snap = run / "snaps" / snap.name
    return {"run": str(run), "seed": seed, "commit": first["commit"], "rounds": rounds,
            "wall_min": round(float(ck["wall_s"]) / 60.0, 1), "resumes": len(cfg_path.read_text().splitlines()) - 1,
            "selected": {k: best[k] for k in ("round", "sr", "fkr", "vehicle_collision", "median_min_separation")},
            "snapshot": str(snap)}


def spread(values: list[float]) -> dict:
    """Mean, standard deviation (ddof 1; None for one run) and 95% t interval of per-run figures."""
    s = across_seeds(values)
    return s | {"std": None} if s["n"] < 2 else s


def markdown(doc: dict) -> str:
    lines = ["| run | seed | wall (min) | selected round (val SR) | SR, filter off [95% CI] | FKR, filter off | vehicle collisions | "
             "median closest approach | SR / FKR, filter on | closest, filter on | filter-off bars | filter-on bars |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in doc["runs"]:
        off, on = r["filter_off"], r["filter_on"]
        held, held_on = sum(r["bars"][k] for k in OFF_BARS), sum(r["bars"][k] for k in ON_BARS)
        lines.append(f"| {Path(r['run']).name} | {r['seed']} | {r['wall_min']:.0f} | {r['selected']['round']} "
                     f"({r['selected']['sr']:.2f}) | {off['sr']:.2f} [{off['sr_ci'][0]:.2f}, {off['sr_ci'][1]:.2f}] | "
                     f"{off['fkr']:.3f} | {off['collisions_by_cause']['vehicle_collision']} | "
                     f"{off['min_separation']['median']:.1f} m | {on['sr']:.2f} / {on['fkr']:.3f} | "
                     f"{on['min_separation']['min']:.1f} m | {held} of {len(OFF_BARS)} | {held_on} of {len(ON_BARS)} |")
    a = doc["across_runs"]
    lines.append("")  # a table ends at a blank line
    for key, name in (("sr_off", "SR, filter off"), ("fkr_off", "FKR, filter off")):
        s = a[key]
        tail = f" ± {s['std']:.3f} (95% t interval [{s['ci95'][0]:.3f}, {s['ci95'][1]:.3f}])" if s["std"] is not None else ""
        lines.append(f"{name} across {s['n']} runs: {s['mean']:.3f}{tail}.")
    lines.append(f"Runs holding every filter-off bar (SR >= 0.9, FKR >= 0.8, <= 2 vehicle collisions, median "
                 f"closest approach >= 8 m): {a['runs_holding_off_bars']} of {len(doc['runs'])}; every filter-on bar (no pair under "
                 f"5 m, SR >= 0.9, FKR >= 0.8): {a['runs_holding_on_bars']} of {len(doc['runs'])}.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="the reported evaluation seed (never a validation seed)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    try:
        facts = [run_facts(r) for r in a.runs]
    except RecipeError as exc:
        print(f"recipe_seeds: {exc}", file=sys.stderr)
        return 2
    for f in facts:
        policy = load_policy(f["snapshot"])
        f["filter_off"], _ = evaluate(policy, "world5", a.episodes, a.seed, progress=False)
        f["filter_on"], _ = evaluate(policy, "world5", a.episodes, a.seed, safety=SafetyParams(), progress=False)
        f["bars"] = bars(f["filter_off"], f["filter_on"])
        print(f"{f['run']}: seed {f['seed']}, round {f['selected']['round']}: filter off SR {f['filter_off']['sr']:.2f} "
              f"FKR {f['filter_off']['fkr']:.3f}, filter on SR {f['filter_on']['sr']:.2f} FKR {f['filter_on']['fkr']:.3f}",
              flush=True)
    doc = {"evaluation": {"world": "world5", "episodes": a.episodes, "seed": a.seed}, "runs": facts,
           "across_runs": {"sr_off": spread([f["filter_off"]["sr"] for f in facts]),
                           "fkr_off": spread([f["filter_off"]["fkr"] for f in facts]),
                           "sr_on": spread([f["filter_on"]["sr"] for f in facts]),
                           "fkr_on": spread([f["filter_on"]["fkr"] for f in facts]),
                           "runs_holding_off_bars": sum(all(f["bars"][k] for k in OFF_BARS) for f in facts),
                           "runs_holding_on_bars": sum(all(f["bars"][k] for k in ON_BARS) for f in facts)}}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "recipe_seeds.json").write_text(json.dumps(doc, indent=2))
    (a.out / "recipe_seeds.md").write_text(markdown(doc))
    print(markdown(doc))
    print(json.dumps({"runs": len(facts), "runs_holding_off_bars": doc["across_runs"]["runs_holding_off_bars"],
                      "sr_off_mean": doc["across_runs"]["sr_off"]["mean"], "fkr_off_mean": doc["across_runs"]["fkr_off"]["mean"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

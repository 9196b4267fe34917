"""The method comparison: every trained method and seed, and the classic controllers, on the same
worlds and evaluation seeds; one JSON, the figures, a markdown table and the paper's claims.

    .venv/bin/python benchmarks/compare.py --methods acmasac,cmasac,amasac,masac,maddpg,rrtstar,apf \\
        --worlds world1,world2,world3,world4,world5 --episodes 100 --runs runs/compare --out results/compare

Layout it discovers (docs/methods.md): RUNS/<method>/seed<S>/ is the folder of
`swarm-train --config configs/train/<config>.toml --out RUNS/<method>/seed<S> --seed S`. Its policy
is RUNS/<method>/seed<S>/policy/ (a swarm-export folder: what flies) when present, else the run's
final checkpoint.pt (the same actors through torch). A sealed run (scripts/seal_run.sh) keeps only
policy/, exported from the final checkpoint, and episodes.csv; its budget and counters are read from
the manifest, so finished runs can be kept in the repository and a comparison gathered across
machines. There is no checkpoint selection: the final
policy of the budget is the method's. A run whose saved run.algorithm is not <method>, or that
has not reached its run.max_updates, is refused (--allow-incomplete scores it anyway, marked).
rrtstar and apf need no folder.

Writes into OUT: compare.json (per method, world and seed the swarm-eval summary; per method and
world mean, std and a 95% t interval across seeds; the runs' budgets; the claims), metrics.png
(SR, SMT, FKR bars), training_reward.png (AC-MASAC against A-MASAC), trajectories_world5.png,
compare.md (the tables and the claims paragraph) and evals/ (one JSON per evaluation, reused by a
rerun with the same settings)."""

from __future__ import annotations

import argparse
import csv
import functools
import hashlib
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from policies.methods import CLASSIC, METHODS
from sim.policy_manifest import sha256
from sim.seeds import EVAL_SEED_BASE

METRICS = ("sr", "smt", "fkr", "fkr_per_follower", "mean_length")
CLASSIC_SEED = "-"  # the seed key of a method without training seeds
# two-sided 95% Student t quantiles by degrees of freedom (1..30); beyond, the normal's
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t95(df: int) -> float:
    return _T95[df - 1] if 1 <= df <= len(_T95) else 1.960


# -- discovery ---------------------------------------------------------------------------------
def discover(runs: Path, method: str, allow_incomplete: bool = False) -> dict[str, dict[str, Any]]:
    """{seed: run record} of RUNS/<method>/seed*/; raises ValueError naming a run that does not qualify."""
    if method in CLASSIC:
        return {CLASSIC_SEED: {"policy": method, "kind": "classic"}}
    found: dict[str, dict[str, Any]] = {}
    for folder in sorted((runs / method).glob("seed*"), key=lambda p: (len(p.name), p.name)):
        if not folder.is_dir():
            continue
        seed = folder.name[len("seed"):]
        config, counters, stage = _run_facts(folder, seed)
        run_cfg = config.get("run", {})
        algorithm = run_cfg.get("algorithm", "acmasac")
        if algorithm != method:
            raise ValueError(f"{folder}: trained with run.algorithm = {algorithm!r}, not {method!r}")
        budget = int(run_cfg.get("max_updates", 0))
        complete = bool(budget) and counters.get("updates", 0) >= budget
        if not complete and not allow_incomplete:
            raise ValueError(f"{folder}: {counters.get('updates', 0)} of run.max_updates = {budget} updates: not finished "
                             "(resume it with swarm-train --resume, or pass --allow-incomplete)")
        policy_dir, ckpt = folder / "policy", folder / "checkpoint.pt"
        record = {"folder": str(folder), "kind": "onnx" if (policy_dir / "manifest.json").is_file() else "checkpoint",
                  "sealed": not ckpt.is_file(),
                  "algorithm": algorithm, "config": _config_name(config.get("source")), "run_seed": run_cfg.get("seed"),
                  "updates": counters.get("updates"), "transitions": counters.get("transitions"),
                  "episodes": counters.get("episodes"), "wall_minutes": round(counters.get("wall_s", 0.0) / 60, 1),
                  "max_updates": budget, "complete": complete, "stage": stage,
                  "curriculum_complete": bool(counters.get("curriculum_complete") or counters.get("finished"))}
        record["policy"] = str(policy_dir if record["kind"] == "onnx" else ckpt)
        found[seed] = record
    if not found:
        raise ValueError(f"{runs / method}: no seed*/ run folders (layout: {runs}/{method}/seed<S>/, see docs/methods.md)")
    return found


def _config_name(source: str | None) -> str | None:
    """The training config as the repository names it (configs/train/X.toml): a run records the absolute path it
    was started with, which is a path on the machine that trained it."""
    if source and "/configs/" in source:
        return "configs/" + source.rsplit("/configs/", 1)[1]
    return source


def _run_facts(folder: Path, seed: str) -> tuple[dict, dict, int | None]:
    """(saved config, counters, curriculum stage) of a run folder: from its final checkpoint.pt, or, for a sealed
    run (scripts/seal_run.sh: the exported policy/ and episodes.csv, what a repository can keep when the checkpoint
    and its replay cannot be), from the manifest that swarm-export wrote from that same checkpoint."""
    ckpt, manifest = folder / "checkpoint.pt", folder / "policy" / "manifest.json"
    if ckpt.is_file():
        from policies.checkpoint import load

        state = load(ckpt)
        return state.get("config", {}), state.get("counters", {}), state.get("curriculum", {}).get("stage")
    if manifest.is_file():
        training = json.loads(manifest.read_text()).get("training", {})
        if not str(training.get("checkpoint", "")).endswith("checkpoint.pt"):
            raise ValueError(f"{manifest}: exported from {training.get('checkpoint')!r}, not a run's final checkpoint.pt")
        history = training.get("curriculum", [])
        return training.get("config", {}), training.get("counters", {}), len(history) + 1 if history else 1
    raise ValueError(f"{folder}: no checkpoint.pt and no policy/manifest.json "
                     f"(train it with swarm-train --out {folder} --seed {seed}, or seal it with scripts/seal_run.sh)")


# -- evaluation --------------------------------------------------------------------------------
@functools.lru_cache(maxsize=256)
def _sha256_of(path: str, size: int, mtime_ns: int) -> str:
    return sha256(Path(path))  # size and mtime only key the memo


def _sha256(path: Path) -> str:
    """A file's sha256, computed once per (path, size, mtime): a 100 MB checkpoint is scored on five worlds."""
    st = path.stat()
    return _sha256_of(str(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=1)
def scorer_digest() -> str:
    """One digest of the code an evaluation's figures come from: the simulator package's modules (the world, its
    rules, the scorer, the ONNX runtime), the policies package (the evaluator, the classic controllers, the networks
    and learners a checkpoint is rebuilt and flown with; not the comparison's own modules, which only read the
    results), and the versions of numpy, onnxruntime and torch. A cached evaluation made by other code is not reused."""
    from importlib import metadata

    root = Path(__file__).resolve().parent.parent
    files = sorted((root / "sim").glob("*.py")) + sorted(f for f in (root / "policies").glob("*.py")
                                                          if not f.name.startswith("compare"))
    h = hashlib.sha256()
    for f in files:
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    for package in ("numpy", "onnxruntime", "torch"):
        try:
            h.update(f"{package}=={metadata.version(package)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{package} absent".encode())
    return h.hexdigest()


def _cache_key(record: dict, world: str, episodes: int, seed: int) -> dict:
    """What an evaluation's result depends on, by content rather than by file times, so that a cache committed
    beside the results (results/compare/table/evals) is reused on a fresh clone: the policy's bytes (every file of
    a sealed policy folder, or the checkpoint), the world file's, the scoring code's (scorer_digest), the episodes
    and the evaluation seed."""
    from sim.worlds import world_path

    p = Path(record["policy"])
    if p.is_dir():
        policy = hashlib.sha256("".join(f"{f.name}:{_sha256(f)};" for f in sorted(p.iterdir()) if f.is_file()).encode()).hexdigest()
    elif p.is_file():
        policy = _sha256(p)
    else:
        policy = record["policy"]  # a classic controller: its code is in the scorer digest
    return {"policy": policy, "world": world, "world_sha256": _sha256(world_path(world)), "scorer": scorer_digest(),
            "episodes": episodes, "eval_seed": seed}


def evaluate_all(methods: list[str], runs_found: dict[str, dict[str, dict]], worlds: list[str], episodes: int, seed: int,
                 out: Path) -> dict[str, dict[str, dict[str, dict]]]:
    """{method: {world: {seed: swarm-eval summary}}}, evaluations cached in OUT/evals/."""
    from policies.evaluate import evaluate, load_policy

    cache = out / "evals"
    cache.mkdir(parents=True, exist_ok=True)
    jobs = [(m, s, w) for m in methods for s in runs_found[m] for w in worlds]
    results: dict[str, dict[str, dict[str, dict]]] = {m: {w: {} for w in worlds} for m in methods}
    t0 = time.monotonic()
    done_time, policies = 0.0, {}
    for k, (m, s, w) in enumerate(jobs, 1):
        record = runs_found[m][s]
        path = cache / f"{m}_seed{s if s != CLASSIC_SEED else 'none'}_{Path(w).stem}.json"
        key = _cache_key(record, w, episodes, seed)
        cached = json.loads(path.read_text()) if path.is_file() else {}
        if cached.get("key") == key:
            results[m][w][s] = cached["summary"] | {"policy": record["policy"]}  # the same bytes, wherever they lie now
            continue
        start = time.monotonic()
        if (m, s) not in policies:
            policies = {(m, s): load_policy(record["policy"])}  # one loaded at a time
        summary, _ = evaluate(policies[(m, s)], w, episodes, seed, progress=False, record_slots=0)
        summary["policy"] = record["policy"]
        results[m][w][s] = summary
        path.write_text(json.dumps({"key": key, "summary": summary}, indent=2))
        done_time += time.monotonic() - start
        left = len(jobs) - k
        print(f"[compare] {k}/{len(jobs)} {m} seed {s} {w}: SR {summary['sr']:.2f} FKR {summary['fkr']:.2f} "
              f"SMT {summary['smt']:.0f} ({time.monotonic() - start:.1f} s; about {left * done_time / max(k, 1) / 60:.1f} min left, "
              f"{(time.monotonic() - t0) / 60:.1f} min so far)", flush=True)
    return results


def aggregate(results: dict[str, dict[str, dict[str, dict]]]) -> dict[str, dict[str, dict[str, dict]]]:
    """{method: {world: {metric: {mean, std, n, ci95}}}} across seeds (std with ddof 1; ci95 a t interval, None for n < 2)."""
    out: dict[str, dict[str, dict[str, dict]]] = {}
    for m, per_world in results.items():
        out[m] = {}
        for w, per_seed in per_world.items():
            out[m][w] = {}
            for key in METRICS:
                out[m][w][key] = across_seeds([s[key] for s in per_seed.values()])
    return out


def across_seeds(values: Sequence[float]) -> dict[str, Any]:
    """Mean, standard deviation (ddof 1; 0.0 for one value), n and the 95% t interval (None for n < 2) of per-seed
    figures."""
    v = np.asarray(values, dtype=np.float64)
    n = len(v)
    std = float(v.std(ddof=1)) if n > 1 else 0.0
    half = t95(n - 1) * std / math.sqrt(n) if n > 1 else None
    return {"mean": float(v.mean()), "std": std, "n": n,
            "ci95": None if half is None else [float(v.mean() - half), float(v.mean() + half)]}


# -- training curves ---------------------------------------------------------------------------
def training_returns(folder: str | Path) -> dict[str, np.ndarray]:
    """transitions, team return, stage and world of every training episode of a run folder."""
    with open(Path(folder) / "episodes.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {"transitions": np.array([float(r["transitions"]) for r in rows]), "return": np.array([float(r["return"]) for r in rows]),
            "stage": np.array([int(r["stage"]) for r in rows]), "world": np.array([r["world"] for r in rows])}


def final_training_reward(folder: str | Path, fraction: float = 0.1, minimum: int = 20) -> dict[str, Any]:
    """Mean team return over the last `fraction` of a run's training episodes (at least `minimum`), and the worlds they were on."""
    ep = training_returns(folder)
    n = len(ep["return"])
    if n == 0:
        return {"final_return": None, "episodes": 0, "worlds": []}
    k = min(n, max(minimum, int(round(fraction * n))))
    return {"final_return": float(ep["return"][-k:].mean()), "episodes": k, "worlds": sorted(set(ep["world"][-k:].tolist()))}


# -- the command -------------------------------------------------------------------------------
def _git_commit() -> str:
    from policies.train import git_commit

    return git_commit()


def run_compare(methods: list[str], worlds: list[str], episodes: int, runs: Path, out: Path, seed: int = 0,
                allow_incomplete: bool = False) -> dict[str, Any]:
    """Discover, evaluate, aggregate, judge and draw; returns the JSON document written to OUT/compare.json."""
    from policies.compare_claims import judge_claims, markdown_report
    from policies.compare_figures import plot_metrics_bars, plot_training_rewards, plot_world5_trajectories

    out.mkdir(parents=True, exist_ok=True)
    found = {m: discover(runs, m, allow_incomplete) for m in methods}
    for m, seeds in found.items():
        for s, r in seeds.items():
            if r["kind"] != "classic":
                r["training"] = final_training_reward(r["folder"])
    budgets = sorted({(r["max_updates"], r["transitions"]) for seeds in found.values() for r in seeds.values() if r["kind"] != "classic"})
    results = evaluate_all(methods, found, worlds, episodes, seed, out)
    agg = aggregate(results)
    doc: dict[str, Any] = {
        "settings": {"methods": methods, "worlds": worlds, "episodes": episodes, "eval_seed": seed, "eval_seed_base": EVAL_SEED_BASE,
                     "runs": str(runs), "commit": _git_commit(), "argv": sys.argv,
                     "policy_rule": "final checkpoint of each run (its exported policy/ folder when present); no selection"},
        "runs": found,
        "budgets": {"distinct_max_updates_and_transitions": [list(b) for b in budgets], "equal": len({b[0] for b in budgets}) <= 1},
        "results": results,
        "aggregate": agg,
    }
    doc["claims"] = judge_claims(doc)
    figures = {"metrics": str(plot_metrics_bars(doc, out / "metrics.png"))}
    curves = plot_training_rewards(doc, out / "training_reward.png")
    if curves:
        figures["training_reward"] = str(curves)
    traj = plot_world5_trajectories(doc, found, seed, out / "trajectories_world5.png")
    if traj:
        figures["trajectories_world5"] = str(traj)
    doc["figures"] = figures
    (out / "compare.json").write_text(json.dumps(doc, indent=2, default=str))
    (out / "compare.md").write_text(markdown_report(doc))
    return doc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-compare", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, from {', '.join(METHODS)}")
    ap.add_argument("--worlds", default="world1,world2,world3,world4,world5")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (swarm-eval --seed); training seeds are the run folders")
    ap.add_argument("--runs", default="runs/compare", help="folder holding <method>/seed<S>/ run folders")
    ap.add_argument("--out", required=True)
    ap.add_argument("--allow-incomplete", action="store_true", help="score runs that have not reached run.max_updates (marked)")
    args = ap.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        print(f"swarm-compare: --methods: unknown {bad}; expected some of {list(METHODS)}", file=sys.stderr)
        return 2
    if args.episodes < 1:
        print("swarm-compare: --episodes must be >= 1", file=sys.stderr)
        return 2
    worlds = [w for w in args.worlds.split(",") if w]
    try:
        doc = run_compare(methods, worlds, args.episodes, Path(args.runs), Path(args.out), args.seed, args.allow_incomplete)
    except ValueError as exc:  # a run that does not qualify, an unknown world: one line
        print(f"swarm-compare: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    print((Path(args.out) / "compare.md").read_text())
    print(f"swarm-compare: wrote {args.out}/compare.json, compare.md, " + ", ".join(Path(p).name for p in doc["figures"].values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

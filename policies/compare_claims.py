"""The AC-MASAC paper's four comparison claims judged on a comparison (policies.compare), and the
markdown report that states them with the tables.

How each claim is decided (docs/methods.md, How the claims are judged), always on the means across training seeds:
1. "AC-MASAC has the highest SR on every world": held when on every world its SR is >= every other
   method's (ties are named).
2. "FKR more than 15% above C-MASAC on average": the mean over worlds of FKR_AC / FKR_C - 1 > 0.15
   (the difference in points is reported too).
3. "final training reward about 82% above A-MASAC": the final reward of a run is its mean team
   return over the last 10% of its training episodes (at least 20); the excess is
   (R_AC - R_A) / R_A, held when it is at least half the claimed 82% (>= 41%); not judged when R_A
   is not positive. Comparable only when every run's final episodes were on one and the same world;
   otherwise the same excess is judged on a proxy, each final policy's mean team return on world5
   (else the comparison's last world; the same evaluation episodes for both), and the text says so.
4. "RRT* has the worst SMT and near-zero FKR": the paper counts a higher SMT as better (it reports
   AC-MASAC's "superior SR and SMT"; SMT = SR x mean episode length), so worst = the lowest SMT of
   all methods on every world; near-zero = FKR <= 0.05 averaged over the worlds. Held when both are.
A claim whose methods are missing from the comparison is not judged (held = None)."""

from __future__ import annotations

from typing import Any

import numpy as np

from policies.methods import LABELS

CLAIM_3_EXCESS = 0.82
CLAIM_3_HELD_AT = CLAIM_3_EXCESS / 2
CLAIM_2_EXCESS = 0.15
NEAR_ZERO_FKR = 0.05


def _mean(agg: dict, m: str, w: str, key: str) -> float:
    return agg[m][w][key]["mean"]


def _verdict(held: bool | None) -> str:
    return {True: "held", False: "not held", None: "not judged"}[held]


def _seeds(agg: dict, worlds: list[str], *methods: str) -> str:
    """How many training seeds a judgement rests on, e.g. "on 1 training seed of AC-MASAC and 3 of C-MASAC"."""
    counts = [(agg[m][worlds[0]]["sr"]["n"], LABELS[m]) for m in methods]
    (n0, first), rest = counts[0], counts[1:]
    return f"on {_n_seeds(n0, 'training seed')} of {first}" + "".join(f" and {n} of {label}" for n, label in rest)


def _claim_1(agg: dict, worlds: list[str]) -> dict[str, Any]:
    text = "AC-MASAC has the highest SR on every world"
    others = [m for m in agg if m != "acmasac"]
    if "acmasac" not in agg or not others:
        return {"id": 1, "claim": text, "held": None, "numbers": {}, "text": f"{text}: not judged (needs AC-MASAC and another method)."}
    per_world, held, parts = {}, True, []
    for w in worlds:
        ac = _mean(agg, "acmasac", w, "sr")
        best = max(others, key=lambda m: _mean(agg, m, w, "sr"))
        bv = _mean(agg, best, w, "sr")
        per_world[w] = {"acmasac": ac, "best_other": best, "best_other_sr": bv}
        held &= ac >= bv
        rel = "=" if np.isclose(ac, bv) else (">" if ac > bv else "<")
        parts.append(f"{w} {ac:.2f} {rel} {bv:.2f} ({LABELS[best]})")
    return {"id": 1, "claim": text, "held": bool(held), "numbers": per_world,
            "text": f"{text}: {_verdict(bool(held))} ({_seeds(agg, worlds, 'acmasac')}). SR of AC-MASAC against the best "
                    "other method: " + "; ".join(parts) + "."}


def _claim_2(agg: dict, worlds: list[str]) -> dict[str, Any]:
    text = "AC-MASAC's FKR is more than 15% above C-MASAC's on average over the worlds"
    if "acmasac" not in agg or "cmasac" not in agg:
        return {"id": 2, "claim": text, "held": None, "numbers": {}, "text": f"{text}: not judged (needs AC-MASAC and C-MASAC)."}
    rel, pts, per_world = [], [], {}
    for w in worlds:
        ac, c = _mean(agg, "acmasac", w, "fkr"), _mean(agg, "cmasac", w, "fkr")
        r = ac / c - 1.0 if c > 0 else (np.inf if ac > 0 else 0.0)
        rel.append(r)
        pts.append(ac - c)
        per_world[w] = {"acmasac": ac, "cmasac": c, "relative": r, "points": ac - c}
    mean_rel, mean_pts = float(np.mean(rel)), float(np.mean(pts))
    held = bool(mean_rel > CLAIM_2_EXCESS)
    return {"id": 2, "claim": text, "held": held, "numbers": {"per_world": per_world, "mean_relative": mean_rel, "mean_points": mean_pts},
            "text": f"{text}: {_verdict(held)} ({_seeds(agg, worlds, 'acmasac', 'cmasac')}). Mean over the worlds of "
                    f"FKR_AC / FKR_C - 1 = {mean_rel:+.1%} "
                    f"({mean_pts:+.3f} in FKR points); per world " +
                    "; ".join(f"{w} {d['acmasac']:.2f} vs {d['cmasac']:.2f}" for w, d in per_world.items()) + "."}


def _final_rewards(doc: dict, m: str) -> tuple[list[float], list[frozenset[str]]]:
    """Each run's final training reward and the worlds its final episodes were on."""
    vals, worlds = [], []
    for r in doc["runs"].get(m, {}).values():
        t = r.get("training") or {}
        if t.get("final_return") is not None:
            vals.append(t["final_return"])
            worlds.append(frozenset(t["worlds"]))
    return vals, worlds


def _worlds(runs: list[frozenset[str]]) -> set[str]:
    """Every world the given runs' final episodes were on."""
    return set().union(*runs)


def _one_world(*per_method: list[frozenset[str]]) -> str | None:
    """The world every run's final episodes were on, when that is one and the same world for all; else None."""
    every = set().union(*(_worlds(runs) for runs in per_method))
    return next(iter(every)) if len(every) == 1 else None


def _eval_team_returns(doc: dict, m: str, world: str) -> list[float]:
    """Each seed's mean team return per episode (return_total) of its final policy on `world`'s evaluation."""
    per_seed = doc.get("results", {}).get(m, {}).get(world, {})
    vals = [r.get("return_total", {}).get("mean") for r in per_seed.values()]
    return [float(v) for v in vals if v is not None and np.isfinite(v)]


def _excess(r_ac: float, r_a: float) -> float | None:
    """(R_AC - R_A) / R_A; None when R_A is not positive, where "X% above" has no meaning."""
    return (r_ac - r_a) / r_a if r_a > 0 else None


def _claim_3(doc: dict) -> dict[str, Any]:
    text = "AC-MASAC's final training reward is about 82% above A-MASAC's"
    ac, w_ac = _final_rewards(doc, "acmasac")
    a, w_a = _final_rewards(doc, "amasac")
    if not ac or not a:
        return {"id": 3, "claim": text, "held": None, "numbers": {}, "text": f"{text}: not judged (needs AC-MASAC and A-MASAC runs)."}
    r_ac, r_a = float(np.mean(ac)), float(np.mean(a))
    numbers = {"acmasac_final_return": r_ac, "amasac_final_return": r_a, "acmasac_per_seed": ac, "amasac_per_seed": a,
               "acmasac_worlds": sorted(_worlds(w_ac)), "amasac_worlds": sorted(_worlds(w_a))}
    same = _one_world(w_ac, w_a)
    if same is not None:
        numbers["basis"] = "training"
        return _excess_claim(text, numbers, (r_ac, len(ac)), (r_a, len(a)), "",
                             f"mean team return over the last 10% of training episodes on {same}")
    # The budget ended the curriculum's runs on other worlds than A-MASAC's (or a run's final episodes spanned a stage
    # change), so their training returns are of different tasks. A proxy on one task instead: each final policy's
    # mean team return on world5's evaluation episodes (the same episodes for both, deterministic actions, the
    # evaluated world's reward, not each training world's).
    worlds = doc["settings"]["worlds"]
    world = "world5" if "world5" in worlds else worlds[-1]
    e_ac, e_a = _eval_team_returns(doc, "acmasac", world), _eval_team_returns(doc, "amasac", world)
    differ = (f"the last training episodes were not all on one world (AC-MASAC {', '.join(sorted(_worlds(w_ac)))}; "
              f"A-MASAC {', '.join(sorted(_worlds(w_a)))})")
    if not e_ac or not e_a:
        return {"id": 3, "claim": text, "held": None, "numbers": numbers,
                "text": f"{text}: not judged: {differ}, and the evaluation has no team return on {world} for both."}
    m_ac, m_a = float(np.mean(e_ac)), float(np.mean(e_a))
    numbers.update(basis=f"evaluation on {world}", eval_world=world, acmasac_eval_return=m_ac, amasac_eval_return=m_a,
                   acmasac_eval_per_seed=e_ac, amasac_eval_per_seed=e_a)
    return _excess_claim(text, numbers, (m_ac, len(e_ac)), (m_a, len(e_a)), f", judged on a proxy ({differ})",
                         f"each final policy's mean team return per episode on {world}'s evaluation episodes "
                         "(deterministic actions, that world's reward)")


def _excess_claim(text: str, numbers: dict, ac: tuple[float, int], a: tuple[float, int], basis: str, measure: str) -> dict:
    """Claim 3's verdict on one measure of AC-MASAC (value, seeds) against A-MASAC's: held from half the claimed excess."""
    (r_ac, n_ac), (r_a, n_a) = ac, a
    excess = numbers["excess"] = _excess(r_ac, r_a)
    if excess is None:
        return {"id": 3, "claim": text, "held": None, "numbers": numbers,
                "text": f"{text}: not judged{basis}: A-MASAC's {measure} is {r_a:.0f}, not positive, so no excess over "
                        f"it is defined (AC-MASAC {r_ac:.0f})."}
    held = bool(excess >= CLAIM_3_HELD_AT)
    return {"id": 3, "claim": text, "held": held, "numbers": numbers,
            "text": f"{text}: {_verdict(held)}{basis}. {measure[0].upper()}{measure[1:]}: AC-MASAC {r_ac:.0f} "
                    f"({_n_seeds(n_ac)}), A-MASAC {r_a:.0f} ({_n_seeds(n_a)}): {excess:+.0%} (the paper claims +82%; "
                    "held at +41% or more, half of that)."}


def _n_seeds(n: int, noun: str = "seed") -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _claim_4(agg: dict, worlds: list[str]) -> dict[str, Any]:
    text = "RRT* has the worst SMT and a near-zero FKR"
    others = [m for m in agg if m != "rrtstar"]
    if "rrtstar" not in agg or not others:
        return {"id": 4, "claim": text, "held": None, "numbers": {}, "text": f"{text}: not judged (needs RRT* and another method)."}
    worst_everywhere, parts, per_world = True, [], {}
    for w in worlds:
        r = _mean(agg, "rrtstar", w, "smt")
        low = min(others, key=lambda m: _mean(agg, m, w, "smt"))
        lv = _mean(agg, low, w, "smt")
        worst_everywhere &= r <= lv
        per_world[w] = {"rrtstar_smt": r, "lowest_other": low, "lowest_other_smt": lv}
        parts.append(f"{w} {r:.0f} vs lowest other {lv:.0f} ({LABELS[low]})")
    fkr = float(np.mean([_mean(agg, "rrtstar", w, "fkr") for w in worlds]))
    held = bool(worst_everywhere and fkr <= NEAR_ZERO_FKR)
    return {"id": 4, "claim": text, "held": held,
            "numbers": {"per_world": per_world, "lowest_smt_on_every_world": bool(worst_everywhere), "mean_fkr": fkr},
            "text": f"{text}: {_verdict(held)}. Lowest SMT (the paper counts higher as better) on every world: "
                    f"{'yes' if worst_everywhere else 'no'} (" + "; ".join(parts) + f"); mean FKR over the worlds {fkr:.3f} "
                    f"({'<=' if fkr <= NEAR_ZERO_FKR else '>'} {NEAR_ZERO_FKR})."}


def judge_claims(doc: dict) -> list[dict[str, Any]]:
    """The four claims of the module docstring, each {id, claim, held, numbers, text}."""
    agg, worlds = doc["aggregate"], doc["settings"]["worlds"]
    return [_claim_1(agg, worlds), _claim_2(agg, worlds), _claim_3(doc), _claim_4(agg, worlds)]


def _cell(a: dict, digits: int) -> str:
    s = f"{a['mean']:.{digits}f}"
    return s + (f" ± {a['std']:.{digits}f}" if a["n"] > 1 else "")


def markdown_report(doc: dict) -> str:
    """Tables (SR, SMT, FKR: mean ± std across seeds per method and world), the runs' budgets and the claims paragraph."""
    agg, worlds, st = doc["aggregate"], doc["settings"]["worlds"], doc["settings"]
    lines = [f"# Method comparison: {st['episodes']} episodes per world, evaluation seed {st['eval_seed']}", "",
             "Mean ± standard deviation across training seeds (the classic controllers have none). "
             "Each run's final policy, no selection.", ""]
    for key, label, digits in (("sr", "SR", 2), ("smt", "SMT (steps)", 0), ("fkr", "FKR", 2)):
        lines += [f"**{label}**", "", "| method | seeds | " + " | ".join(worlds) + " |", "|---|---|" + "---|" * len(worlds)]
        for m, per_world in agg.items():
            n = per_world[worlds[0]][key]["n"] if doc["runs"][m].get("-") is None else 0
            lines.append(f"| {LABELS[m]} | {n or '-'} | " + " | ".join(_cell(per_world[w][key], digits) for w in worlds) + " |")
        lines.append("")
    lines += ["**Training budget per run**", "", "| method | seed | updates | max_updates | transitions | wall (min) | ended in stage |",
              "|---|---|---|---|---|---|---|"]
    for m, seeds in doc["runs"].items():
        for s, r in seeds.items():
            if r["kind"] != "classic":
                flag = "" if r["complete"] else " (incomplete)"
                lines.append(f"| {LABELS[m]} | {s} | {r['updates']}{flag} | {r['max_updates']} | {r['transitions']} | "
                             f"{r['wall_minutes']} | {r['stage']} |")
    if not doc["budgets"]["equal"]:
        lines += ["", f"Budgets differ between runs: {doc['budgets']['distinct_max_updates_and_transitions']}."]
    few = [f"{LABELS[m]} ({per_world[worlds[0]]['sr']['n']})" for m, per_world in agg.items()
           if doc["runs"][m].get("-") is None and per_world[worlds[0]]["sr"]["n"] < 3]
    if few:
        lines += ["", "Fewer than three training seeds so far: " + ", ".join(few) + ". With one seed a figure is one run's, "
                  "with no spread across seeds; a claim that rests on it can change as seeds are added."]
    lines += ["", "**The paper's claims**", "", " ".join(f"({c['id']}) {c['text']}" for c in doc["claims"]), ""]
    return "\n".join(lines)

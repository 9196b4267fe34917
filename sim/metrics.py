"""Episode metrics (docs/world.md, Metrics): per-episode records, scoring a trajectory, and summaries.

One definition serves the simulator (records from `info["episode"]`), the SITL launcher (records
scored from an emulator log with `score_trajectory`, which folds the log through the env's own
per-episode totals, sim.scoring) and evaluation reports (`summarize`, with 95% confidence intervals)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterable

import numpy as np

from sim.events import OUTCOME_NAMES, RUNNING, SUCCESS, TRUNCATED
from sim.scoring import fold_trajectory
from sim.worlds import WorldConfig

Z_95 = 1.959963984540054  # two-sided 95% normal quantile


@dataclass(frozen=True)
class EpisodeRecord:
    """What one finished episode contributes to the metrics."""

    outcome: int  # a code of sim.events.OUTCOME_NAMES
    length: int  # steps taken
    fkr: float  # fraction of steps with every follower within FORMATION_RADIUS of the leader
    fkr_per_follower: float  # fraction of follower-steps in formation
    min_separation: float  # m, smallest horizontal distance between any two vehicles during the episode (closest approach)
    path_length: float  # m, distance the leader flew
    return_leader: float = float("nan")
    return_followers: float = float("nan")  # mean over active followers
    return_total: float = float("nan")  # the leader's plus every follower's: what a training log's "return" is
    seed: int = -1  # episode seed, -1 when unknown
    slot: int = -1  # env slot it ran in, -1 when unknown

    @property
    def success(self) -> bool:
        return self.outcome == SUCCESS

    @property
    def outcome_name(self) -> str:
        return OUTCOME_NAMES[self.outcome]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"success": self.success, "outcome_name": self.outcome_name}


# ---------------------------------------------------------------------------------------------
# Records from the batched env, and from a ground-truth trajectory.
# ---------------------------------------------------------------------------------------------
def records_from_episode_info(episode: dict[str, np.ndarray]) -> list[EpisodeRecord]:
    """The records of the slots whose `done` is True in one `info["episode"]` dict."""
    done = np.asarray(episode["done"], dtype=bool)
    out = []
    for i in np.flatnonzero(done):
        out.append(EpisodeRecord(
            outcome=int(episode["outcome"][i]), length=int(episode["length"][i]), fkr=float(episode["fkr"][i]),
            fkr_per_follower=float(episode["fkr_per_follower"][i]), min_separation=float(episode["min_separation"][i]),
            path_length=float(episode["path_length"][i]), return_leader=float(episode["return_leader"][i]),
            return_followers=float(episode["return_followers"][i]), return_total=float(episode["return_total"][i]),
            seed=int(episode["seed"][i]), slot=int(i)))
    return out


class EpisodeCollector:
    """Accumulates EpisodeRecords from successive `BatchedSwarmEnv.step` infos until `target`.

    Under auto-reset, the first N episodes to finish are biased towards short ones (a slot with
    quick failures contributes several). For evaluation, run N slots with `first_per_slot=True`:
    each slot then contributes exactly its first episode, whatever its length."""

    def __init__(self, target: int | None = None, first_per_slot: bool = False) -> None:
        if target is not None and target < 1:
            raise ValueError(f"target must be a positive number of episodes or None, got {target}")
        self.target = target
        self.first_per_slot = first_per_slot
        self.records: list[EpisodeRecord] = []
        self._slots_seen: set[int] = set()

    @property
    def full(self) -> bool:
        return self.target is not None and len(self.records) >= self.target

    def add(self, info: dict[str, Any]) -> int:
        """Take a step's info (or its "episode" dict); returns how many records were added."""
        episode = info if "fkr" in info else info.get("episode")
        if episode is None:
            return 0
        added = 0
        for rec in records_from_episode_info(episode):
            if self.full:
                break
            if self.first_per_slot:
                if rec.slot in self._slots_seen:
                    continue
                self._slots_seen.add(rec.slot)
            self.records.append(rec)
            added += 1
        return added

    def summary(self, **kwargs: Any) -> dict[str, Any]:
        return summarize(self.records, **kwargs)


def score_trajectory(
    leader: np.ndarray,
    followers: np.ndarray,
    follower_mask: np.ndarray,
    goal: np.ndarray,
    obstacles: np.ndarray,
    outcome: int | str | None = None,
    obstacle_mask: np.ndarray | None = None,
    seed: int = -1,
    world: WorldConfig | None = None,
) -> EpisodeRecord:
    """Score one episode from its ground truth exactly as BatchedSwarmEnv accounts for it.

    leader (T + 1, 4) and followers (T + 1, F, 4) hold [x, y, v, psi] from the spawn (row 0)
    through the state after each of the T steps; obstacles (T + 1, O, 2) likewise; follower_mask
    (F,) and obstacle_mask (O,, default all) mark the active ones; goal (2,) or (T + 1, 2). FKR,
    separation and returns use the post-step rows 1..T, as the env does; path length sums the
    leader's displacement over every step. `outcome` (code or name) is what the log says; None
    derives it from the last state's events (RUNNING there means the log stopped: TRUNCATED).
    `world` supplies the scoring options (leader speed match, vehicle collision and separation
    radii); None means the default world's. Pass the world the episode flew in."""
    leader = np.asarray(leader, dtype=np.float64)
    followers = np.asarray(followers, dtype=np.float64)
    obstacles = np.asarray(obstacles, dtype=np.float64)
    fm = np.asarray(follower_mask, dtype=bool)
    T = leader.shape[0] - 1
    if leader.ndim != 2 or leader.shape[1] != 4 or T < 1:
        raise ValueError(f"leader must be (T + 1, 4) with T >= 1 steps, got shape {leader.shape}")
    if followers.ndim != 3 or followers.shape[0] != T + 1 or followers.shape[2] != 4:
        raise ValueError(f"followers must be (T + 1 = {T + 1}, F, 4), got shape {followers.shape}")
    if fm.shape != followers.shape[1:2]:
        raise ValueError(f"follower_mask must be (F = {followers.shape[1]},), got shape {fm.shape}")
    if obstacles.ndim != 3 or obstacles.shape[0] != T + 1 or obstacles.shape[2] != 2:
        raise ValueError(f"obstacles must be (T + 1 = {T + 1}, O, 2), got shape {obstacles.shape}")
    om = np.ones(obstacles.shape[1], bool) if obstacle_mask is None else np.asarray(obstacle_mask, dtype=bool)
    goal = np.broadcast_to(np.asarray(goal, dtype=np.float64), (T + 1, 2))

    s, totals = fold_trajectory(world if world is not None else WorldConfig(), leader, followers, fm, goal, obstacles, om)
    if outcome is None:
        outcome = int(s.events.outcome[-1])
        outcome = TRUNCATED if outcome == RUNNING else outcome
    elif isinstance(outcome, str):
        if outcome not in OUTCOME_NAMES:
            raise ValueError(f"unknown outcome {outcome!r}: expected one of {OUTCOME_NAMES}")
        outcome = OUTCOME_NAMES.index(outcome)
    return EpisodeRecord(
        outcome=int(outcome), length=T, fkr=totals["fkr"], fkr_per_follower=totals["fkr_per_follower"],
        min_separation=totals["min_separation"], path_length=totals["path_length"], return_leader=totals["return_leader"],
        return_followers=totals["return_followers"], return_total=totals["return_total"], seed=seed)


# ---------------------------------------------------------------------------------------------
# Confidence intervals and the summary over a set of episodes.
# ---------------------------------------------------------------------------------------------
def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default)."""
    if n <= 0:
        raise ValueError(f"Wilson interval needs at least one trial, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, n={n}], got {successes}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_interval(
    values: np.ndarray | Iterable[float] | tuple[np.ndarray, ...],
    statistic: Callable[..., np.ndarray] | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> tuple[float, float]:
    """Percentile bootstrap interval, deterministic for a seed.

    `values` is one array, or a tuple of equally long arrays resampled together (episodes are the
    unit). `statistic(*resampled)` maps arrays of shape (n_boot, n) to (n_boot,); default the mean."""
    arrays = tuple(np.asarray(v, dtype=np.float64) for v in (values if isinstance(values, tuple) else (values,)))
    n = arrays[0].shape[0]
    if n == 0:
        raise ValueError("bootstrap interval of an empty sample")
    if any(a.shape[0] != n for a in arrays):
        raise ValueError(f"resampled arrays must have equal length, got {[a.shape[0] for a in arrays]}")
    statistic = statistic or (lambda a: a.mean(axis=-1))
    idx = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
    stats = statistic(*(a[idx] for a in arrays))
    lo, hi = np.percentile(stats, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return float(lo), float(hi)


def summarize(records: Iterable[EpisodeRecord], n_boot: int = 2000, seed: int = 0) -> dict[str, Any]:
    """SR, FKR, SMT and the rest of docs/world.md, Metrics, over a set of episodes, with 95% CIs.

    SR uses the Wilson interval; the others a seeded percentile bootstrap over episodes. SMT is
    SR x mean episode length over all episodes (the AC-MASAC paper's definition), its interval from
    resampling episodes jointly. `mean_success_length` is None without a success."""
    recs = list(records)
    n = len(recs)
    if n == 0:
        raise ValueError("cannot summarise zero episodes")
    success = np.array([r.success for r in recs], dtype=np.float64)
    length = np.array([r.length for r in recs], dtype=np.float64)
    fkr = np.array([r.fkr for r in recs])
    fkr_pf = np.array([r.fkr_per_follower for r in recs])
    k = int(success.sum())
    boot = lambda v, **kw: list(bootstrap_interval(v, n_boot=n_boot, seed=seed, **kw))
    smt_stat = lambda s, L: s.mean(axis=-1) * L.mean(axis=-1)
    succ_len = length[success > 0]
    seps = np.array([r.min_separation for r in recs])
    counts = {name: 0 for name in OUTCOME_NAMES if name != "running"}
    for r in recs:
        counts[r.outcome_name] = counts.get(r.outcome_name, 0) + 1
    return {
        "episodes": n,
        "sr": k / n, "sr_ci": list(wilson_interval(k, n)),
        "fkr": float(fkr.mean()), "fkr_ci": boot(fkr),
        "fkr_per_follower": float(fkr_pf.mean()), "fkr_per_follower_ci": boot(fkr_pf),
        "smt": float(success.mean() * length.mean()), "smt_ci": boot((success, length), statistic=smt_stat),
        "mean_length": float(length.mean()),
        "mean_success_length": float(succ_len.mean()) if succ_len.size else None,
        "mean_success_length_ci": boot(succ_len) if succ_len.size else None,
        "collisions_by_cause": counts,
        "min_separation": separation_summary(seps),
        "path_length": {"mean": float(np.mean([r.path_length for r in recs]))},
        "return_leader": {"mean": _finite_mean([r.return_leader for r in recs])},
        "return_total": {"mean": _finite_mean([r.return_total for r in recs])},
    }


def separation_summary(per_episode_minima: Iterable[float]) -> dict[str, float | None]:
    """mean, median, p5 and min of per-episode minimum separations (m); None without a finite one."""
    v = np.asarray(list(per_episode_minima), dtype=np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"mean": None, "median": None, "p5": None, "min": None, "below_5m": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p5": float(np.percentile(v, 5)),
            "min": float(v.min()), "below_5m": int((v < 5.0).sum())}


def _finite_mean(values: list[float]) -> float | None:
    """Mean of the known (finite) values; None when none is known (records scored without returns)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None

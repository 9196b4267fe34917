"""Where episode seeds come from, so that the simulator evaluation and the SITL launcher fly the
very same episodes: slot seeds hash (EVAL_SEED_BASE + seed, slot); a slot's k-th episode has seed
derive_seed(slot seed, k). Training hashes (run seed, stage, slot): a different form."""

from __future__ import annotations

import numpy as np

from sim import rng

EVAL_SEED_BASE = 0x5EED_E7A1


def eval_slot_seeds(seed: int, n: int) -> np.ndarray:
    """Slot seeds of an evaluation of n episodes."""
    return rng.derive_seed(np.uint64(EVAL_SEED_BASE + seed), np.arange(n, dtype=np.uint64))


def episode_seed(slot_seed: np.ndarray | np.integer | int, index: int = 0) -> np.ndarray:
    """Seed of a slot's episode `index` (what BatchedSwarmEnv spawns it from)."""
    return rng.derive_seed(np.asarray(slot_seed, dtype=np.uint64), np.uint64(index))


def eval_episode_seeds(seed: int, n: int) -> list[int]:
    """The episode seeds `swarm-eval --seed seed --episodes n` flies, one per slot."""
    return [int(s) for s in episode_seed(eval_slot_seeds(seed, n), 0)]

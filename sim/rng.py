"""Counter-based random numbers: every draw is a pure function of (episode seed, counter, index).

A batch of episodes then draws exactly what each episode would draw alone, with no per-episode
Generator objects and no Python loop over episodes (SplitMix64 finaliser, vectorised in numpy)."""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_MASK53 = np.uint64((1 << 53) - 1)


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def hash_u64(*parts) -> np.ndarray:
    """Hash integer arrays (broadcast together) into well-mixed uint64 values."""
    with np.errstate(over="ignore"):
        h = np.uint64(0x243F6A8885A308D3)
        for p in parts:
            h = _mix(np.asarray(h, dtype=np.uint64) ^ (np.asarray(p).astype(np.uint64) * _GOLDEN + _GOLDEN))
    return np.asarray(h, dtype=np.uint64)


def uniform(seed, counter, n: int) -> np.ndarray:
    """U[0, 1) draws of shape seed.shape + (n,), keyed by (seed, counter, index)."""
    seed = np.asarray(seed, dtype=np.uint64)[..., None]
    counter = np.asarray(counter, dtype=np.uint64)[..., None]
    h = hash_u64(seed, counter, np.arange(n, dtype=np.uint64))
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def normal(seed, counter, n: int) -> np.ndarray:
    """Standard normal draws (Box-Muller) of shape seed.shape + (n,)."""
    m = (n + 1) // 2
    u = uniform(seed, counter, 2 * m)
    u1 = 1.0 - u[..., :m]  # (0, 1], keeps log finite
    r = np.sqrt(-2.0 * np.log(u1))
    t = 2.0 * np.pi * u[..., m:]
    return np.concatenate([r * np.cos(t), r * np.sin(t)], axis=-1)[..., :n]


def derive_seed(seed, *parts) -> np.ndarray:
    """A child seed (uint64) for a stream, e.g. (slot seed, episode index)."""
    return hash_u64(seed, *parts)

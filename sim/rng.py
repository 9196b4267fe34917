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


def _stream(seed, counter, n: int) -> np.ndarray:
    """n well-mixed uint64 words per (seed, counter): one key hash, then one mix per word."""
    key = hash_u64(np.asarray(seed, dtype=np.uint64), np.asarray(counter, dtype=np.uint64))[..., None]
    with np.errstate(over="ignore"):
        return _mix(key + np.arange(1, n + 1, dtype=np.uint64) * _GOLDEN)


def uniform(seed: np.ndarray | np.integer | int, counter: np.ndarray | int, n: int) -> np.ndarray:
    """U[0, 1) draws (53-bit) of shape seed.shape + (n,), keyed by (seed, counter, index)."""
    return (_stream(seed, counter, n) >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def normal(seed: np.ndarray | np.integer | int, counter: np.ndarray | int, n: int) -> np.ndarray:
    """Standard normal draws (Box-Muller on two 32-bit uniforms per word), shape seed.shape + (n,)."""
    m = (n + 1) // 2
    w = _stream(seed, counter, m)
    # float32 transcendentals are twice as fast and ample for sensor noise
    u1 = ((w >> np.uint64(40)).astype(np.float32) + np.float32(1.0)) * np.float32(1.0 / (1 << 24))  # (0, 1]
    u2 = (w & np.uint64(0xFFFFFF)).astype(np.float32) * np.float32(2.0 * np.pi / (1 << 24))
    r = np.sqrt(np.float32(-2.0) * np.log(u1))
    return np.concatenate([r * np.cos(u2), r * np.sin(u2)], axis=-1)[..., :n].astype(np.float64)


def derive_seed(seed: np.ndarray | np.integer | int, *parts: np.ndarray | np.integer | int) -> np.ndarray:
    """A child seed (uint64) for a stream, e.g. (slot seed, episode index)."""
    return hash_u64(seed, *parts)

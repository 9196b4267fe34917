"""The AC-MASAC world: contract, worlds, batched simulator, metrics and the MAVLink emulator.

numpy only; imports neither torch nor `policies` nor `swarm_bridge`."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sim.pettingzoo_env import SwarmParallelEnv


def parallel_env(world: str = "world5", seed: int | None = 0, **overrides: Any) -> SwarmParallelEnv:
    """PettingZoo ParallelEnv over one episode of a world (name or TOML path), keys overridable.

    See sim.pettingzoo_env.SwarmParallelEnv for the layout of `state()`."""
    from sim.pettingzoo_env import SwarmParallelEnv

    return SwarmParallelEnv(world=world, seed=seed, **overrides)

"""The onboard policy: the exported ONNX graphs behind one call per vehicle, with the inputs built from what this
vehicle knows (its own z, its teammates' freshest z from the bus) and checked against the world contract on load.

Observations are built with sim.contract's leader_observation / follower_observation: the very functions the
simulator trains and scores with (no noise on board)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.contract import FOLLOWER, LEADER, follower_observation, leader_observation, obs_dim
from sim.policy_manifest import ManifestError
from sim.policy_runtime import OnnxSwarmPolicy


def leader_z(state: np.ndarray, goal: tuple[float, float], obstacle_range: float, obstacle_bearing: float,
             profile: str) -> np.ndarray:
    """z_L of this vehicle from [x, y, v, psi], the mission goal and its proximity reading."""
    return leader_observation(state, np.asarray(goal, dtype=np.float64), obstacle_range, obstacle_bearing, profile)


def follower_z(state: np.ndarray, leader_state: np.ndarray, obstacle_range: float, obstacle_bearing: float,
               profile: str) -> np.ndarray:
    """z_F of this vehicle from its [x, y, v, psi], the leader's [x, y, v, psi] (its published z_L[0:4]) and its own
    proximity reading."""
    return follower_observation(state, leader_state, obstacle_range, obstacle_bearing, profile)


class OnboardPolicy:
    """One vehicle's view of an exported policy; preallocated input buffers keep a tick allocation-light."""

    def __init__(self, policy_dir: str | Path, role: int, swarm_size: int | None = None):
        self.runtime = OnnxSwarmPolicy(policy_dir)
        man = self.runtime.manifest
        self.profile = man.profile
        self.dim = obs_dim(self.profile)
        if man.obs_dim != self.dim:
            raise ManifestError(f"{man.root}: observation length {man.obs_dim} does not match the contract's "
                                f"{self.dim} for profile {self.profile!r}")
        self.max_followers = man.max_followers
        if swarm_size is not None and swarm_size - 1 > self.max_followers:
            raise ManifestError(f"{man.root}: the policy takes at most {self.max_followers} followers, "
                                f"the swarm has {swarm_size - 1}")
        if role not in (LEADER, FOLLOWER):
            raise ValueError(f"role must be LEADER or FOLLOWER, got {role!r}")
        self.role = role
        F, D = self.max_followers, self.dim
        self._keys = np.zeros((1, F if role == LEADER else max(F - 1, 1), D), np.float32)
        self._mask = np.zeros((1, self._keys.shape[1]), bool)
        self._z = np.zeros((1, D), np.float32)
        self._zl = np.zeros((1, D), np.float32)
        self._lv = np.zeros((1,), bool)

    def _fill_keys(self, keys: list[np.ndarray]) -> None:
        n = min(len(keys), self._keys.shape[1])  # more teammates than slots: the policy never saw that many
        self._keys.fill(0.0)  # masked slots hold zeros, as the simulator pads them
        self._mask.fill(False)
        for k in range(n):
            self._keys[0, k] = keys[k]
        self._mask[0, :n] = True

    def leader_action(self, z_leader: np.ndarray, z_followers: list[np.ndarray]) -> np.ndarray:
        """[u, omega] of the leader from its z_L and its fresh followers' z_F."""
        self._z[0] = z_leader
        self._fill_keys(z_followers)
        return self.runtime.leader_action(self._z, self._keys, self._mask)[0]

    def follower_action(self, z_self: np.ndarray, z_leader: np.ndarray | None, z_others: list[np.ndarray]) -> np.ndarray:
        """[u, omega] of a follower from its z_F, the leader's z_L (None: masked) and the other followers' z_F."""
        self._z[0] = z_self
        if z_leader is None:
            self._zl.fill(0.0)
            self._lv[0] = False
        else:
            self._zl[0] = z_leader
            self._lv[0] = True
        self._fill_keys(z_others if self.max_followers > 1 else [])
        return self.runtime.follower_action(self._z, self._zl, self._keys, self._mask, self._lv)[0]

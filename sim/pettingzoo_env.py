"""The PettingZoo face of the simulator: one episode of a world as a ParallelEnv.

It owns only the translation to PettingZoo's per-agent dicts and spaces; the physics, rewards and
terminations are those of sim.env.BatchedSwarmEnv (one slot, no auto-reset) and nothing else."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sim import rng
from sim.contract import AIRSPACE_X, AIRSPACE_Y, FOLLOWER, LEADER, SENSOR_RANGE, limits_for, obs_fields
from sim.env import BatchedSwarmEnv
from sim.events import OUTCOME_NAMES, RUNNING

LEADER_AGENT = "leader"

# Observation bounds: a vehicle is at most one step (3 m at 30 m/s) outside the airspace when the
# geofence ends the episode; the margin covers that plus 10 sigma of sensor noise.
_POSITION_MARGIN = 10.0


def follower_agent(j: int) -> str:
    """PettingZoo name of follower slot j."""
    return f"follower_{j}"


def _field_bounds(field: str) -> tuple[float, float]:
    """Physical range of one observation component (before noise)."""
    if field in ("x", "goal_x", "leader_x"):
        return 0.0, AIRSPACE_X
    if field in ("y", "goal_y", "leader_y"):
        return 0.0, AIRSPACE_Y
    if field in ("v", "leader_v"):
        return 0.0, max(limits_for(LEADER).v_max, limits_for(FOLLOWER).v_max)
    if field in ("psi", "obstacle_bearing"):
        return -np.pi, np.pi
    if field == "obstacle_flag":
        return 0.0, 1.0
    if field == "obstacle_range":
        return 0.0, SENSOR_RANGE
    raise KeyError(field)


class SwarmParallelEnv(ParallelEnv):
    """One episode of a world with agents "leader", "follower_0", ... (the world's active followers).

    Observations are the role observations z_L / z_F of sim.contract (raw SI units, with noise);
    actions are normalised [accel, turn rate] in [-1, 1]^2. Every agent receives its own reward;
    any termination (success, collision, geofence) or the step limit ends the episode for all.

    `state()` is the noise-free global state as one flat float64 array:
        [leader x, y, v, psi,
         follower_0 x, y, v, psi, ..., follower_{N-1} x, y, v, psi,   (active followers only)
         goal x, y,
         obstacle_0 x, y, ..., obstacle_{M-1} x, y]                    (active obstacles only)
    so its length is 4 + 4 N + 2 + 2 M for a world of N followers and M obstacles.

    Each agent's info carries the ground truth: "goal" (2,), "obstacles" (M, 2), "t", "outcome"
    (code of sim.events.OUTCOME_NAMES, "running" until the end), "outcome_name", and on the last
    step "episode" (the episode statistics of BatchedSwarmEnv as Python scalars).

    reset(seed=s) is deterministic and starts the same episode as BatchedSwarmEnv(num_envs=1)
    .reset(seed=s); a later reset() without a seed starts the next episode of that seed (the one an
    auto-reset would). Extra keyword arguments override world keys (see sim.worlds)."""

    metadata = {"render_modes": [], "name": "swarm_bridge_v0", "is_parallelizable": True}

    def __init__(self, world: str = "world5", seed: int | None = 0, render_mode: str | None = None, **overrides: Any) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported: expected None (use sim.plotting for pictures)")
        self.render_mode = render_mode
        self._env = BatchedSwarmEnv(world, num_envs=1, autoreset=False, **overrides)
        self.world = self._env.world
        self.num_followers = self.world.followers
        self.num_obstacles = self.world.obstacles
        self.possible_agents = [LEADER_AGENT] + [follower_agent(j) for j in range(self.num_followers)]
        self.agents: list[str] = []
        self._seed = np.random.SeedSequence().entropy % (1 << 63) if seed is None else int(seed)
        self._episode = -1  # index of the current episode of self._seed
        self._last_result = None

        profile = self.world.observation_profile
        noise_margin = 10.0 * self.world.noise_std
        self._observation_spaces = {}
        for agent in self.possible_agents:
            fields = obs_fields(LEADER if agent == LEADER_AGENT else FOLLOWER, profile)
            lo, hi = np.array([_field_bounds(f) for f in fields]).T
            pos = np.array([f.endswith(("x", "y")) for f in fields])
            lo = lo - noise_margin - np.where(pos, _POSITION_MARGIN, 0.0)
            hi = hi + noise_margin + np.where(pos, _POSITION_MARGIN, 0.0)
            flag = np.array([f == "obstacle_flag" for f in fields])  # the flag carries no noise
            lo, hi = np.where(flag, 0.0, lo), np.where(flag, 1.0, hi)
            self._observation_spaces[agent] = spaces.Box(lo, hi, dtype=np.float64)
        self._action_spaces = {a: spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32) for a in self.possible_agents}
        n = 4 + 4 * self.num_followers + 2 + 2 * self.num_obstacles
        lo = np.full(n, -np.inf)
        hi = np.full(n, np.inf)
        self.state_space = spaces.Box(lo, hi, dtype=np.float64)

    # -- spaces -----------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._action_spaces[agent]

    # -- episodes ---------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self._seed, self._episode = int(seed), 0
        else:
            self._episode += 1
        slot_seed = rng.derive_seed(np.uint64(self._seed), np.arange(1, dtype=np.uint64))
        z_l, z_f, _ = self._env.reset(seeds=slot_seed, episode_index=self._episode)
        self.agents = list(self.possible_agents)
        self._last_result = None
        obs = self._per_agent(z_l[0], z_f[0])
        return obs, self._infos(RUNNING, None)

    def step(
        self, actions: dict[str, np.ndarray]
    ) -> tuple[dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict]]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise KeyError(f"actions for agents not in the episode: {sorted(unknown)}; live agents are {self.agents}")
        a = np.zeros((1, 1 + self._env.max_followers, 2))
        for agent, act in actions.items():
            act = np.asarray(act, dtype=np.float64).reshape(-1)
            if act.shape != (2,):
                raise ValueError(f"action of {agent} must have 2 components [accel, turn rate] in [-1, 1], got shape {act.shape}")
            a[0, self._slot(agent)] = act
        res = self._env.step(a)
        self._last_result = res
        obs = self._per_agent(res.obs_leader[0], res.obs_followers[0])
        rewards = {LEADER_AGENT: float(res.reward_leader[0])}
        rewards |= {follower_agent(j): float(res.reward_followers[0, j]) for j in range(self.num_followers)}
        term, trunc = bool(res.terminated[0]), bool(res.truncated[0])
        terminations = dict.fromkeys(self.agents, term)
        truncations = dict.fromkeys(self.agents, trunc)
        infos = self._infos(int(res.info["outcome"][0]), res.info.get("episode"))
        if term or trunc:
            self.agents = []  # one vehicle's collision ends the episode for the whole swarm
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Noise-free global state, laid out as in the class docstring."""
        e = self._env
        parts = [e.leader[0], e.followers[0, :self.num_followers].reshape(-1), e.goal[0],
                 e.obstacles[0, :self.num_obstacles].reshape(-1)]
        return np.concatenate(parts).astype(np.float64)

    def render(self) -> None:
        return None

    def close(self) -> None:
        self.agents = []

    # -- helpers ----------------------------------------------------------------------------
    def _slot(self, agent: str) -> int:
        """Index of an agent in the batched env's action array (0 = leader)."""
        return 0 if agent == LEADER_AGENT else 1 + int(agent.rsplit("_", 1)[1])

    def _per_agent(self, z_l: np.ndarray, z_f: np.ndarray) -> dict[str, np.ndarray]:
        obs = {LEADER_AGENT: z_l.copy()}
        obs |= {follower_agent(j): z_f[j].copy() for j in range(self.num_followers)}
        return obs

    def _infos(self, outcome: int, episode: dict[str, np.ndarray] | None) -> dict[str, dict]:
        e = self._env
        common: dict[str, Any] = {
            "goal": e.goal[0].copy(), "obstacles": e.obstacles[0, :self.num_obstacles].copy(), "t": int(e.t[0]),
            "outcome": outcome, "outcome_name": OUTCOME_NAMES[outcome], "episode_seed": int(e.episode_seed[0]),
        }
        if episode is not None and bool(episode["done"][0]):
            common["episode"] = {k: v[0].item() for k, v in episode.items()}
        infos = {}
        for agent in self.possible_agents:
            slot = self._slot(agent)
            true_state = e.leader[0] if slot == 0 else e.followers[0, slot - 1]
            infos[agent] = dict(common, role="leader" if slot == 0 else "follower", true_state=true_state.copy())
        return infos

"""The curriculum manager: five stages, advanced on a sliding window of training episodes.

Advance when, over the last W episodes, SR >= theta_SR, the coefficient of variation of the
episode return <= theta_CV and FKR >= theta_FKR; a per-stage episode cap also advances
(docs/world.md, Learner)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass
class CurriculumConfig:
    """[curriculum]. The defaults are the recipe's (configs/train/acmasac.toml)."""

    worlds: tuple[str, ...] = ("world1", "world2", "world3", "world4", "world5")
    # per stage, the leader's speed-match reward r_s1 over the followers: "sum" (the paper) or "mean" replaces the
    # world's own leader_speed_match while training (a reward option, not a world); "world" keeps the world's. A
    # config that sets worlds but not this key gets "world" for every stage. (decision) stages 4 and 5 average it:
    # with the sum, every policy trained there flew off the map (docs/world.md, Rewards)
    leader_speed_match: tuple[str, ...] = ("sum", "sum", "sum", "mean", "mean")
    # per stage, the training shield (docs/safety.md, section 2): "off" (the world flies the policy's actions),
    # "flown" (every action, exploration included, flies through the onboard separation filter and the replay stores
    # it as flown: episodes are not cut short by collisions the filter would prevent, and the policy can come to
    # rely on it) or "proposed" (the world flies the filtered action, the replay stores the policy's own with the
    # flown outcome and a penalty for the filter's change: Alshiekh et al. 2018, "Safe reinforcement learning via
    # shielding", shield with punishment) or "fading" (each episode flies "flown" with a probability falling to 0
    # over run.shield_fade_episodes; the stage's criteria judge only the episodes flown without the shield). A
    # config that sets worlds but not this key gets "off" for every stage
    shield: tuple[str, ...] = ("off", "off", "off", "off", "off")
    window: int = 15
    sr_threshold: float = 0.9
    cv_threshold: float = 0.3
    fkr_threshold: float = 0.8
    max_episodes_per_stage: tuple[int, ...] = (1500, 800, 800, 800, 100000)
    rho_base: float = 0.8
    rho_decay: float = 0.1
    rho_min: float = 0.2


@dataclass
class CurriculumManager:
    """Tracks the stage and its window; `record` returns True when the stage should change."""

    cfg: CurriculumConfig
    stage: int = 1  # 1-based
    stage_episodes: int = 0
    history: list[dict] = field(default_factory=list)  # one entry per completed stage
    _window: deque = field(default_factory=deque)

    @property
    def world(self) -> str:
        return self.cfg.worlds[self.stage - 1]

    @property
    def speed_match(self) -> str | None:
        """The leader's speed-match reward of the current stage ("sum" or "mean"), None for the world's own."""
        v = self.cfg.leader_speed_match[self.stage - 1]
        return None if v == "world" else v

    @property
    def shield(self) -> str:
        """The current stage's training shield: "off", "flown", "proposed" or "fading"."""
        return self.cfg.shield[self.stage - 1]

    @property
    def final(self) -> bool:
        return self.stage == len(self.cfg.worlds)

    def window_stats(self) -> dict[str, float]:
        if not self._window:
            return {"sr": 0.0, "fkr": 0.0, "cv": float("inf"), "n": 0}
        w = np.array(self._window)
        ret = w[:, 2]
        mean = float(ret.mean())
        cv = float(ret.std() / abs(mean)) if mean != 0 else float("inf")
        return {"sr": float(w[:, 0].mean()), "fkr": float(w[:, 1].mean()), "cv": cv, "n": len(w)}

    def criteria_met(self) -> bool:
        s = self.window_stats()
        c = self.cfg
        return s["n"] >= c.window and s["sr"] >= c.sr_threshold and s["cv"] <= c.cv_threshold and s["fkr"] >= c.fkr_threshold

    def record(self, success: bool, fkr: float, episode_return: float, judged: bool = True) -> bool:
        """Add one finished training episode; True when this stage is done (criteria or cap). An episode that is not
        `judged` counts towards the stage's cap but stays out of the criteria's window: a "fading" stage judges the
        policy on the episodes it flew without the shield, since the shielded ones pass on the filter's merit."""
        if judged:
            self._window.append((float(success), float(fkr), float(episode_return)))
        while len(self._window) > self.cfg.window:
            self._window.popleft()
        self.stage_episodes += 1
        return self.criteria_met() or self.stage_episodes >= self.cfg.max_episodes_per_stage[self.stage - 1]

    def advance(self) -> bool:
        """Move to the next stage; False when already at the last one (training then ends)."""
        self.history.append({"stage": self.stage, "world": self.world, "episodes": self.stage_episodes,
                             "criteria_met": self.criteria_met(), **self.window_stats()})
        if self.final:
            return False
        self.stage += 1
        self.stage_episodes = 0
        self._window.clear()
        return True

    def state_dict(self) -> dict:
        return {"stage": self.stage, "stage_episodes": self.stage_episodes, "history": list(self.history), "window": list(self._window)}

    def load_state_dict(self, s: dict) -> None:
        self.stage, self.stage_episodes, self.history = s["stage"], s["stage_episodes"], list(s["history"])
        self._window = deque(tuple(x) for x in s["window"])

"""The episode clock: obstacle motion, step events every DT of emulated time, and the ground-truth log.

Nothing moves and no step counts until every vehicle flies offboard / guided on a live setpoint stream; the
first step whose outcome is not RUNNING (or the step limit, TRUNCATED) ends the episode."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, TextIO

import numpy as np

from sim.contract import DT
from sim.events import OUTCOME_NAMES, RUNNING, TRUNCATED
from sim.scenario import move_obstacles
from sim.scoring import EpisodeTotals, score_step
from sim.worlds import WorldConfig


@dataclass
class VehicleTruth:
    """What the log records of one vehicle at a step."""

    sysid: int
    role: str
    x: float
    y: float
    v: float
    psi: float
    alt: float
    mode: str


@dataclass
class Episode:
    """Obstacles, goal and the step counter of the one episode an emulator run flies."""

    world: WorldConfig
    goal: np.ndarray
    obstacles: np.ndarray  # (O, 2), moved in place once the episode runs
    obstacle_vel: np.ndarray
    obstacle_mask: np.ndarray
    episode_steps: int
    log_path: Path | None = None
    on_record: Callable[[dict[str, Any]], None] | None = None
    started: bool = False
    finished: bool = False
    start_time: float | None = None
    step: int = 0
    outcome: int = RUNNING
    records: list[dict[str, Any]] = field(default_factory=list)
    _log: TextIO | None = None
    _next_step_time: float = 0.0
    _prev_collided: np.ndarray | None = None
    _prev_out: np.ndarray | None = None
    _prev_states: np.ndarray | None = None  # vehicle states at the last evaluation: pairs are checked along the step
    _prev_vcol: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    totals: EpisodeTotals | None = None  # the episode's running totals (sim.scoring), from the first evaluation on
    scored_steps: int = 0  # steps added to `totals`: every evaluation after the first

    def open_log(self, header: dict[str, Any]) -> None:
        """Start the JSON-lines log with its header (goal, obstacles, spawn: what the launcher needs)."""
        self.header = {"type": "header", **header}
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.log_path, "w", encoding="utf-8")
            self._write(self.header)

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def _write(self, record: dict[str, Any]) -> None:
        if self._log is not None:
            self._log.write(json.dumps(record) + "\n")
            self._log.flush()

    def active_obstacles(self) -> np.ndarray:
        return self.obstacles[self.obstacle_mask]

    def advance(self, dt: float, emu_time: float, all_flying: bool) -> None:
        """Start the clock when every vehicle is flying setpoints; move obstacles while it runs."""
        if not self.started and all_flying:
            self.started, self.start_time = True, emu_time
            self._next_step_time = emu_time
        if self.started and not self.finished:
            self.obstacles, self.obstacle_vel = move_obstacles(self.world, self.obstacles, self.obstacle_vel, dt)

    def due(self, emu_time: float) -> bool:
        return self.started and not self.finished and emu_time >= self._next_step_time - 1e-9

    def evaluate(self, emu_time: float, states: np.ndarray,
                 truths: list[VehicleTruth]) -> tuple[dict[str, Any], list[tuple[int | None, str]]]:
        """Score the current state (events, rewards, totals), append the record, and return it with announcements:
        (vehicle index, text) for collision / geofence edges, (None, text) for the episode end (every vehicle)."""
        states = np.asarray(states, dtype=np.float64)
        prev = self._prev_states if self._prev_states is not None else states
        w = self.world
        n_f = len(states) - 1
        fm = np.ones((1, n_f), dtype=bool)
        # a batch of one episode, as the simulator scores it (sim.scoring): events, rewards, running totals
        score = score_step(w, states[None, 0], states[None, 1:], fm, self.goal[None], self.obstacles[None], self.obstacle_mask[None],
                           prev_leader=prev[None, 0], prev_followers=prev[None, 1:])
        if self.totals is None:
            self.totals = EpisodeTotals(1, n_f)
        elif self.step >= 1:  # step 0 is the start state (the simulator's spawn row): no step led to it
            self.totals.add(score, fm, prev[None, 0], states[None, 0])
            self.scored_steps += 1
        ev = _first(score.events)
        self._prev_states = states.copy()
        outcome = int(ev.outcome)
        if outcome == RUNNING and self.step >= self.episode_steps:
            outcome = TRUNCATED
        collided = np.concatenate([[bool(ev.leader_collision)], ev.follower_collision.astype(bool)])
        out = np.concatenate([[bool(ev.leader_out)], ev.follower_out.astype(bool)])
        texts = []
        prev_c = self._prev_collided if self._prev_collided is not None else np.zeros_like(collided)
        prev_o = self._prev_out if self._prev_out is not None else np.zeros_like(out)
        for i in np.flatnonzero(collided & ~prev_c):
            texts.append((int(i), f"COLLISION: vehicle {i + 1} hit an obstacle"))
        vcol = np.asarray(ev.vehicle_collision, dtype=bool)
        prev_v = self._prev_vcol if self._prev_vcol.shape == vcol.shape else np.zeros_like(vcol)
        for i in np.flatnonzero(vcol & ~prev_v):
            texts.append((int(i), f"COLLISION: vehicle {i + 1} came within {w.vehicle_collision_radius:g} m of another vehicle"))
        self._prev_vcol = vcol
        for i in np.flatnonzero(out & ~prev_o):
            texts.append((int(i), f"GEOFENCE: vehicle {i + 1} left the airspace"))
        self._prev_collided, self._prev_out = collided, out
        record = {
            "type": "step", "step": self.step, "t": round(emu_time, 6), "t_episode": round(emu_time - self.start_time, 6),
            "vehicles": [t.__dict__ for t in truths], "goal": self.goal.tolist(),
            "obstacles": self.active_obstacles().tolist(), "outcome": outcome, "outcome_name": OUTCOME_NAMES[outcome],
            "d_goal": float(ev.d_goal), "min_pair_distance": float(ev.min_pair_distance),
        }
        if outcome != RUNNING:
            record["score"] = self.score()
        self.records.append(record)
        self._write(record)
        if self.on_record is not None:
            self.on_record(record)
        if outcome != RUNNING:
            self.finished, self.outcome = True, outcome
            texts.append((None, f"EPISODE END: {OUTCOME_NAMES[outcome]} step {self.step}"))
        self.step += 1
        self._next_step_time += DT
        return record, texts

    def score(self) -> dict[str, float]:
        """The metrics of the steps evaluated so far (sim.scoring.EpisodeTotals.summary), as floats: what
        sim.metrics.score_trajectory finds in the truth log, computed while the episode flies."""
        if self.totals is None or self.scored_steps == 0:
            return {}
        fm = np.ones((1, self.totals.arrays["return_followers"].shape[1]), dtype=bool)
        return {k: float(v[0]) for k, v in self.totals.summary(np.array([float(self.scored_steps)]), fm).items()}


def _first(ev):
    """The only episode of a batch of one, as scalars and (F,) arrays."""
    return type(ev)(**{k: np.asarray(getattr(ev, k))[0] for k in ev.__dataclass_fields__})

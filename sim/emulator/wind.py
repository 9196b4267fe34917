"""Wind: a steady vector plus seeded gusts, sampled once per physics tick for every vehicle.

The steady part is given as ArduPilot SITL gives it (SIM_WIND_SPD, SIM_WIND_DIR: the compass direction the wind
blows FROM); the gusts are a first-order Gauss-Markov process per vehicle and horizontal axis (standard deviation
`gust`, correlation time `gust_tau`), stepped with its exact discretisation so the statistics do not depend on the
tick. A seed fixes the whole sequence: the same seed and tick give the same wind on every run and machine."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_WIND = 50.0  # m/s: beyond this it is a typo, not weather
MAX_GUST = 20.0


@dataclass(frozen=True)
class WindConfig:
    """Steady wind and gusts (world frame, m/s)."""

    speed: float = 0.0  # steady wind speed
    from_deg: float = 0.0  # compass direction it blows from (0 = from the north, 90 = from the east)
    gust: float = 0.0  # standard deviation of the gusts on each horizontal axis
    gust_tau: float = 2.0  # s, correlation time of the gusts
    seed: int = 0

    @property
    def enabled(self) -> bool:
        return self.speed > 0.0 or self.gust > 0.0

    def validate(self) -> None:
        if not (math.isfinite(self.speed) and 0.0 <= self.speed <= MAX_WIND):
            raise ValueError(f"wind speed must be in [0, {MAX_WIND:g}] m/s, got {self.speed}")
        if not (math.isfinite(self.from_deg) and 0.0 <= self.from_deg <= 360.0):
            raise ValueError(f"wind direction must be in [0, 360] degrees, got {self.from_deg}")
        if not (math.isfinite(self.gust) and 0.0 <= self.gust <= MAX_GUST):
            raise ValueError(f"gust standard deviation must be in [0, {MAX_GUST:g}] m/s, got {self.gust}")
        if not (math.isfinite(self.gust_tau) and 0.1 <= self.gust_tau <= 600.0):
            raise ValueError(f"gust correlation time must be in [0.1, 600] s, got {self.gust_tau}")
        if not 0 <= self.seed < 2**64:
            raise ValueError(f"wind seed must be in [0, 2^64), got {self.seed}")

    def steady(self) -> np.ndarray:
        """The steady wind as a world (east, north) vector: it blows towards from_deg + 180."""
        b = math.radians(self.from_deg)
        return np.array([-self.speed * math.sin(b), -self.speed * math.cos(b)])


class WindField:
    """The wind each of n vehicles feels, advanced one tick at a time."""

    def __init__(self, cfg: WindConfig, n: int):
        self.cfg = cfg
        self._steady = cfg.steady()
        # a stream of its own, keyed by the seed, so enabling wind never shifts any other random sequence
        self._rng = np.random.default_rng([cfg.seed, 0x57494E44])
        self.gusts = cfg.gust * self._rng.standard_normal((n, 2))  # start in the stationary distribution
        self.now = self._steady + self.gusts

    def step(self, dt: float) -> np.ndarray:
        """Advance the gusts by dt and return the wind (n, 2) world m/s for this tick."""
        if self.cfg.gust > 0.0:
            a = math.exp(-dt / self.cfg.gust_tau)
            self.gusts = a * self.gusts + self.cfg.gust * math.sqrt(1.0 - a * a) * self._rng.standard_normal(self.gusts.shape)
        self.now = self._steady + self.gusts
        return self.now

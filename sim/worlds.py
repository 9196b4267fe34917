"""World configurations: loading the TOML worlds under configs/worlds and validating every key.

A world is the curriculum stage it describes (followers, obstacles), its spawn regions, its
obstacle motion, its noise and its episode length. Errors name the file, the key and what was
expected, so a typo in a config never becomes a silent default."""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.contract import AIRSPACE_X, AIRSPACE_Y, PROFILES


def _config_dir() -> Path:
    """configs/ as installed (the package `swarm_configs`), or beside sim/ in a checkout run without installing."""
    try:
        return Path(str(importlib.resources.files("swarm_configs")))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[1] / "configs"


CONFIG_DIR = _config_dir()
WORLD_DIR = CONFIG_DIR / "worlds"


class ConfigError(ValueError):
    """A configuration file or override that does not validate; the message names where and why."""


Range = tuple[float, float]
MAX_FOLLOWERS = 64  # the largest follower count a world may declare


@dataclass(frozen=True)
class WorldConfig:
    """One world (docs/world.md). Defaults are the `paper` profile of world5."""

    name: str = "world5"
    followers: int = 5
    obstacles: int = 3
    max_followers: int = 5  # padding width of follower arrays (training pads to the curriculum max)
    max_obstacles: int = 3
    episode_steps: int = 1000
    noise_std: float = 0.1
    observation_profile: str = "paper"
    obstacle_motion: str = "dynamic"  # "dynamic" (constant velocity, reflected) or "static"
    obstacle_speed: Range = (0.0, 3.0)
    obstacle_region_x: Range = (233.0, 466.0)
    obstacle_region_y: Range = (200.0, 400.0)
    obstacle_goal_clearance: float = 60.0
    obstacle_vehicle_clearance: float = 40.0  # (decision) no spawn within 40 m of a vehicle
    leader_spawn_x: Range = (70.0, 233.0)
    leader_spawn_y: Range = (75.0, 201.0)
    leader_speed: Range = (10.0, 20.0)
    follower_spawn: str = "near"  # "near" (annulus around the leader) or "far" (appendix experiment)
    follower_ring: Range = (30.0, 100.0)
    follower_edge_clearance: float = 40.0
    follower_separation: float = 10.0
    follower_far_x: Range = (466.0, 630.0)
    follower_far_y: Range = (75.0, 201.0)
    follower_speed: Range = (10.0, 30.0)
    goal_x: Range = (466.0, 630.0)
    goal_y: Range = (400.0, 525.0)
    # (decision, beyond the paper) r_s1, the leader's speed-match reward: "sum" over followers (the
    # paper) or their "mean". The sum grows with the follower count until, at 4-5 followers, staying
    # alive and matched outweighs reaching the goal (docs/world.md, Rewards); the mean keeps it at 1.
    leader_speed_match: str = "sum"
    # (decision, beyond the paper) vehicle-to-vehicle separation, see sim.events: a pair closer than
    # vehicle_collision_radius at any moment of a step ends the episode (vehicle_collision); pairs
    # closer than separation_radius pay the crowding term of sim.rewards. 0 turns each off (the
    # paper's world).
    vehicle_collision_radius: float = 3.0
    separation_radius: float = 10.0
    source: str = field(default="<defaults>", compare=False)

    @property
    def obs_dim(self) -> int:
        from sim.contract import obs_dim

        return obs_dim(self.observation_profile)

    def replace(self, **overrides: Any) -> "WorldConfig":
        """A copy with some keys changed, validated like a file."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return build_world(data | overrides, source=f"{self.source} (overrides)", partial_keys=set(overrides))

    def to_dict(self) -> dict[str, Any]:
        return {f.name: (list(v) if isinstance(v, tuple) else v) for f in dataclasses.fields(self)
                if (v := getattr(self, f.name)) is not None and f.name != "source"}


_FIELDS = {f.name: f for f in dataclasses.fields(WorldConfig) if f.name != "source"}
_CHOICES = {"observation_profile": PROFILES, "obstacle_motion": ("dynamic", "static"), "follower_spawn": ("near", "far"),
            "leader_speed_match": ("sum", "mean")}
_INT_BOUNDS = {"followers": (1, MAX_FOLLOWERS), "obstacles": (0, 64), "max_followers": (1, 64), "max_obstacles": (0, 64),
               "episode_steps": (1, 1_000_000)}
_FLOAT_BOUNDS = {"noise_std": (0.0, 100.0), "obstacle_goal_clearance": (0.0, 1000.0), "obstacle_vehicle_clearance": (0.0, 1000.0),
                 "follower_edge_clearance": (0.0, 300.0), "follower_separation": (0.0, 100.0),
                 "vehicle_collision_radius": (0.0, 100.0), "separation_radius": (0.0, 200.0)}
_AREA = {"x": (0.0, AIRSPACE_X), "y": (0.0, AIRSPACE_Y)}


def _fail(source: str, key: str, expected: str, got: Any) -> ConfigError:
    return ConfigError(f"{source}: key '{key}': expected {expected}, got {got!r}")


def _check(source: str, key: str, value: Any) -> Any:
    kind = _FIELDS[key].type
    if key in _CHOICES:
        if value not in _CHOICES[key]:
            raise _fail(source, key, f"one of {list(_CHOICES[key])}", value)
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise _fail(source, key, "a string", value)
        return value
    if kind == "int":
        lo, hi = _INT_BOUNDS[key]
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise _fail(source, key, f"an integer in [{lo}, {hi}]", value)
        return value
    if kind == "float":
        lo, hi = _FLOAT_BOUNDS[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not lo <= value <= hi:
            raise _fail(source, key, f"a number in [{lo}, {hi}]", value)
        return float(value)
    # a [lo, hi] range
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
            or value[0] > value[1]):
        raise _fail(source, key, "a [low, high] pair of numbers with low <= high", value)
    lo, hi = float(value[0]), float(value[1])
    axis = key.rsplit("_", 1)[-1]
    if axis in _AREA and key not in ("follower_ring",):
        a_lo, a_hi = _AREA[axis]
        if lo < a_lo or hi > a_hi:
            raise _fail(source, key, f"a range inside the airspace {axis} in [{a_lo}, {a_hi}]", value)
    if key.endswith("_speed") and lo < 0:
        raise _fail(source, key, "non-negative speeds", value)
    return (lo, hi)


def build_world(data: dict[str, Any], source: str = "<dict>", partial_keys: set[str] | None = None) -> WorldConfig:
    """Validate a mapping of world keys into a WorldConfig; unknown keys are errors."""
    unknown = sorted(set(data) - set(_FIELDS) - {"source"})
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {unknown}; known keys are {sorted(_FIELDS)}")
    values = {k: _check(source, k, v) for k, v in data.items() if k != "source"}
    cfg = WorldConfig(**values, source=source)
    if cfg.followers > cfg.max_followers:
        raise _fail(source, "max_followers", f"at least followers = {cfg.followers}", cfg.max_followers)
    if cfg.separation_radius and cfg.separation_radius < cfg.vehicle_collision_radius:
        raise _fail(source, "separation_radius", f"0 or at least vehicle_collision_radius = {cfg.vehicle_collision_radius}",
                    cfg.separation_radius)
    if cfg.obstacles > cfg.max_obstacles:
        raise _fail(source, "max_obstacles", f"at least obstacles = {cfg.obstacles}", cfg.max_obstacles)
    return cfg


def world_path(world: str | Path) -> Path:
    """Resolve a world name (world1..world5 or any file stem under configs/worlds) or a TOML path."""
    p = Path(world)
    if p.suffix == ".toml":
        if not p.exists():
            raise ConfigError(f"{p}: world file not found")
        return p
    candidate = WORLD_DIR / f"{world}.toml"
    if not candidate.exists():
        names = sorted(q.stem for q in WORLD_DIR.glob("*.toml"))
        raise ConfigError(f"unknown world {str(world)!r}: expected one of {names} or a path to a .toml file")
    return candidate


def load_world(world: str | Path | WorldConfig = "world5", **overrides: Any) -> WorldConfig:
    """Load and validate a world by name or path; keyword overrides replace any key."""
    if isinstance(world, WorldConfig):
        return world.replace(**overrides) if overrides else world
    path = world_path(world)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    table = doc.get("world")
    if not isinstance(table, dict) or set(doc) - {"world"}:
        raise ConfigError(f"{path}: expected exactly one [world] table, found tables {sorted(doc)}")
    cfg = build_world(table, source=str(path))
    return cfg.replace(**overrides) if overrides else cfg

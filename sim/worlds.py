"""World configurations: loading the TOML worlds under configs/worlds and validating every key.

A world is the curriculum stage it describes (followers, obstacles), its spawn regions, its
obstacle motion, its noise and its episode length. Each key's bounds or choices are declared once
(WORLD_SCHEMA, checked by sim.config_schema); errors (sim.config_schema.ConfigError, re-exported
here) name the file, the key and what was expected, so a typo never becomes a silent default.
A world file states only what differs from WorldConfig's defaults (world5, docs/world.md)."""

from __future__ import annotations

import dataclasses
import importlib.resources
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.config_schema import Choice, ConfigError, Number, Spec, Span, Text, check_table, fail, read_toml
from sim.contract import AIRSPACE_X, AIRSPACE_Y, PROFILES


def _config_dir() -> Path:
    """configs/ as installed (the package `swarm_configs`), or beside sim/ in a checkout run without installing."""
    try:
        return Path(str(importlib.resources.files("swarm_configs")))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[1] / "configs"


CONFIG_DIR = _config_dir()
WORLD_DIR = CONFIG_DIR / "worlds"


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
    # (decision, beyond the paper) > 0: a follower is placed only on a course that keeps it follower_separation from
    # every vehicle placed before it (the leader included) for this many seconds, all flying straight at their spawn
    # velocities; its heading is then drawn per candidate. 0: headings drawn regardless of course (the paper's
    # spawn, which starts some pairs on collisions no filter can avoid, docs/safety.md)
    follower_spawn_clear_s: float = 2.0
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
    separation_radius: float = 20.0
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


# The keys that turn the safe world back into the paper's: no vehicle-to-vehicle collision, no crowding term, the
# paper's spawn headings. `swarm-eval --paper-world` and scripts/safety_report.py apply exactly these.
PAPER_WORLD_OVERRIDES: dict[str, float] = {"vehicle_collision_radius": 0.0, "separation_radius": 0.0,
                                           "follower_spawn_clear_s": 0.0}

_FIELDS = {f.name: f for f in dataclasses.fields(WorldConfig) if f.name != "source"}
_AIRSPACE = {"x": AIRSPACE_X, "y": AIRSPACE_Y}


def _span(key: str) -> Span:
    """A range key's bounds: positions inside the airspace along their axis, speeds non-negative."""
    axis = key.rsplit("_", 1)[-1]
    if axis in _AIRSPACE and key != "follower_ring":
        return Span(0.0, _AIRSPACE[axis], within=f"the airspace {axis} in [0.0, {_AIRSPACE[axis]}]")
    if key.endswith("_speed"):
        return Span(0.0, None, within="non-negative speeds")
    return Span()


# Every world key's bounds or choices, declared once (sim.config_schema); build_world checks each against it.
WORLD_SCHEMA: dict[str, Spec] = {
    "name": Text(),
    "followers": Number(1, MAX_FOLLOWERS, integer=True), "obstacles": Number(0, 64, integer=True),
    "max_followers": Number(1, MAX_FOLLOWERS, integer=True), "max_obstacles": Number(0, 64, integer=True),
    "episode_steps": Number(1, 1_000_000, integer=True),
    "noise_std": Number(0.0, 100.0), "obstacle_goal_clearance": Number(0.0, 1000.0),
    "obstacle_vehicle_clearance": Number(0.0, 1000.0), "follower_edge_clearance": Number(0.0, 300.0),
    "follower_separation": Number(0.0, 100.0), "vehicle_collision_radius": Number(0.0, 100.0),
    "follower_spawn_clear_s": Number(0.0, 60.0, unit="s"),
    "separation_radius": Number(0.0, 200.0),
    "observation_profile": Choice(PROFILES), "obstacle_motion": Choice(("dynamic", "static")),
    "follower_spawn": Choice(("near", "far")), "leader_speed_match": Choice(("sum", "mean")),
} | {k: _span(k) for k, f in _FIELDS.items() if f.type == "Range"}
assert set(WORLD_SCHEMA) == set(_FIELDS), sorted(set(WORLD_SCHEMA) ^ set(_FIELDS))  # a new field needs its spec


def build_world(data: dict[str, Any], source: str = "<dict>", partial_keys: set[str] | None = None) -> WorldConfig:
    """Validate a mapping of world keys into a WorldConfig; unknown keys are errors."""
    values = check_table(WORLD_SCHEMA, {k: v for k, v in data.items() if k != "source"}, source)
    cfg = WorldConfig(**values, source=source)
    if cfg.followers > cfg.max_followers:
        raise fail(source, "max_followers", f"at least followers = {cfg.followers}", cfg.max_followers)
    if cfg.separation_radius and cfg.separation_radius < cfg.vehicle_collision_radius:
        raise fail(source, "separation_radius", f"0 or at least vehicle_collision_radius = {cfg.vehicle_collision_radius}",
                    cfg.separation_radius)
    if cfg.obstacles > cfg.max_obstacles:
        raise fail(source, "max_obstacles", f"at least obstacles = {cfg.obstacles}", cfg.max_obstacles)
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
    doc = read_toml(path, "world file not found")
    table = doc.get("world")
    if not isinstance(table, dict) or set(doc) - {"world"}:
        raise ConfigError(f"{path}: expected exactly one [world] table, found tables {sorted(doc)}")
    cfg = build_world(table, source=str(path))
    return cfg.replace(**overrides) if overrides else cfg

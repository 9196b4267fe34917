"""Training configuration: the TOML under configs/train, validated key by key on load."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from policies.acmasac import SACConfig
from policies.curriculum import CurriculumConfig
from policies.methods import LEARNED, MLP_METHODS, SINGLE_WORLD, inert_keys_in
from policies.mlp_learners import MLPConfig
from sim.contract import PROFILES
from sim.worlds import ConfigError, world_path


@dataclass
class RunConfig:
    seed: int = 1
    profile: str = "extended"
    num_envs: int = 8
    updates_per_step: int = 1
    warmup_transitions: int = 4000
    max_minutes: float = 150.0
    max_updates: int = 0  # 0 = no cap (the smoke test uses a small cap)
    checkpoint_every_s: float = 300.0
    log_every_s: float = 30.0
    threads: int = 2
    replay_capacity: int = 50000
    algorithm: str = "acmasac"
    critic_warmup_updates: int = 1000  # after each stage change, critic-only updates before the actors learn again
    critic_transfer: str = "reinit"  # at a stage change: "reinit" the critics (the paper) or "keep" them (decision)
    snapshot_every_s: float = 0.0  # > 0: a policy-only snapshot (actors, temperatures) in snaps/ this often
    # when the last stage's criteria are met: "stop" the run there (the recipe) or "continue" training on the
    # last world until run.max_updates (a fixed budget, as the method comparison needs; docs/methods.md)
    after_curriculum: str = "stop"
    # (decision) true: every action, exploration included, flies through the onboard separation filter
    # (swarm_bridge.safety) before the world sees it, and the replay stores the action as flown ("shielded"
    # training: episodes are not cut short by collisions the filter would have prevented in flight)
    shield: bool = False


@dataclass
class TrainConfig:
    run: RunConfig = field(default_factory=RunConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    source: str = "<defaults>"
    mlp: MLPConfig = field(default_factory=MLPConfig)  # [mlp]: read by masac and maddpg only

    def to_dict(self) -> dict[str, Any]:
        out = {"run": dataclasses.asdict(self.run), "sac": dataclasses.asdict(self.sac),
               "curriculum": dataclasses.asdict(self.curriculum), "source": self.source}
        if self.run.algorithm in MLP_METHODS:
            out["mlp"] = dataclasses.asdict(self.mlp)
        return out


CRITIC_TRANSFERS = ("reinit", "keep")
AFTER_CURRICULUM = ("stop", "continue")
_POSITIVE = {"num_envs", "updates_per_step", "batch_size", "window", "threads", "replay_capacity"}
_UNIT = {"gamma", "tau", "sr_threshold", "fkr_threshold", "rho_base", "rho_decay", "rho_min", "exploration_noise"}
_NONNEGATIVE = {"bc_coef"}


def _coerce(source: str, table: str, key: str, default: Any, value: Any) -> Any:
    where = f"{source}: key '{table}.{key}'"
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int) or value < (1 if key in _POSITIVE else 0):
            raise ConfigError(f"{where}: expected an integer >= {1 if key in _POSITIVE else 0}, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        if key in _UNIT and not 0.0 <= value <= 1.0:
            raise ConfigError(f"{where}: expected a number in [0, 1], got {value!r}")
        if key in _NONNEGATIVE and value < 0:
            raise ConfigError(f"{where}: expected a number >= 0, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        if key == "profile" and value not in PROFILES:
            raise ConfigError(f"{where}: expected one of {list(PROFILES)}, got {value!r}")
        if key == "algorithm" and value not in LEARNED:
            raise ConfigError(f"{where}: expected one of {list(LEARNED)}, got {value!r}")
        if key == "after_curriculum" and value not in AFTER_CURRICULUM:
            raise ConfigError(f"{where}: expected one of {list(AFTER_CURRICULUM)}, got {value!r}")
        if key == "critic_transfer" and value not in CRITIC_TRANSFERS:
            raise ConfigError(f"{where}: expected one of {list(CRITIC_TRANSFERS)}, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or not value:
            raise ConfigError(f"{where}: expected a non-empty list, got {value!r}")
        kind = type(default[0])
        if not all(isinstance(v, kind) and not isinstance(v, bool) for v in value):
            raise ConfigError(f"{where}: expected a list of {kind.__name__}, got {value!r}")
        if key == "hidden" and not all(v >= 1 for v in value):
            raise ConfigError(f"{where}: expected widths >= 1, got {value!r}")
        if key == "worlds":
            for w in value:
                try:
                    world_path(w)
                except ConfigError as exc:  # its message names the world; add the file and the key
                    raise ConfigError(f"{where}: {exc}") from exc
        return tuple(value)
    raise ConfigError(f"{where}: unsupported value {value!r}")


def _section(source: str, table: str, cls, data: dict) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: [{table}] must be a table")
    defaults = cls()
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {unknown} in [{table}]; known keys are {sorted(names)}")
    return cls(**{k: _coerce(source, table, k, getattr(defaults, k), v) for k, v in data.items()})


def build_train_config(doc: dict, source: str = "<dict>") -> TrainConfig:
    unknown = sorted(set(doc) - {"run", "sac", "curriculum", "mlp"})
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {unknown}; expected [run], [sac], [curriculum], [mlp]")
    run = _section(source, "run", RunConfig, doc.get("run", {}))
    sac = _section(source, "sac", SACConfig, doc.get("sac", {}))
    cur = _section(source, "curriculum", CurriculumConfig, doc.get("curriculum", {}))
    mlp = _section(source, "mlp", MLPConfig, doc.get("mlp", {}))
    sac.profile = run.profile
    if len(cur.max_episodes_per_stage) != len(cur.worlds):
        raise ConfigError(f"{source}: key 'curriculum.max_episodes_per_stage': expected {len(cur.worlds)} entries "
                          f"(one per world), got {len(cur.max_episodes_per_stage)}")
    if run.algorithm in SINGLE_WORLD and len(cur.worlds) != 1:
        raise ConfigError(f"{source}: key 'curriculum.worlds': run.algorithm = {run.algorithm!r} trains on one world "
                          f"(no curriculum), got {list(cur.worlds)}")
    if run.after_curriculum == "continue" and run.max_updates == 0:
        raise ConfigError(f"{source}: key 'run.after_curriculum': \"continue\" trains to run.max_updates, which is 0 (no cap)")
    return TrainConfig(run, sac, cur, source, mlp)


def check_method_keys(algorithm: str, doc: dict, source: str) -> None:
    """Refuse keys written in `doc` ({table: {key: value}}: a file, or --set overrides) that `algorithm` does not read."""
    inert = inert_keys_in(algorithm, doc)
    if inert:
        raise ConfigError(f"{source}: key '{inert[0]}' has no effect with run.algorithm = {algorithm!r}; remove it"
                          + (f" (also {inert[1:]})" if len(inert) > 1 else ""))


def load_train_config(path: str | Path) -> TrainConfig:
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: training config not found")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    cfg = build_train_config(doc, str(path))
    check_method_keys(cfg.run.algorithm, doc, str(path))
    return cfg

"""Training configuration: the TOML under configs/train, validated key by key on load against TRAIN_SCHEMA
(sim.config_schema: one error type and message shape with the worlds, the agent and the emulator)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from policies.acmasac import SACConfig
from policies.curriculum import CurriculumConfig
from policies.methods import LEARNED, MLP_METHODS, SINGLE_WORLD, inert_keys_in
from policies.mlp_learners import MLPConfig
from sim.contract import PROFILES
from sim.config_schema import Choice, ConfigError, Flag, Items, Number, Spec, Text, read_toml
from sim.worlds import world_path


@dataclass
class RunConfig:
    """[run]. The defaults are the recipe's (configs/train/acmasac.toml), so a TOML states only what differs. A
    resumed run rebuilds its config from the full dict saved with it, so changing a default never changes one."""

    seed: int = 1
    profile: str = "extended"
    num_envs: int = 16  # parallel training episodes
    updates_per_step: int = 1  # gradient updates per vectorised step (num_envs transitions): UTD = 1/16
    warmup_transitions: int = 4000  # uniform random actions before the first update (stage 1 only)
    max_minutes: float = 105.0  # wall-clock budget; the run checkpoints and stops there (resume continues)
    max_updates: int = 0  # 0 = no cap (the smoke test uses a small cap)
    checkpoint_every_s: float = 300.0
    log_every_s: float = 30.0
    threads: int = 1
    replay_capacity: int = 50000  # per stage
    algorithm: str = "acmasac"
    # with critic_transfer = "reinit" only: critic-only updates after each stage change before the actors learn again
    critic_warmup_updates: int = 3000
    # at a stage change: "reinit" the critics (the paper) or "keep" them (decision: "reinit" collapsed every
    # transfer here)
    critic_transfer: str = "keep"
    # > 0: a policy-only snapshot (actors, temperatures) in snaps/ this often, scored on validation seeds by
    # scripts/watch_snapshots.py
    snapshot_every_s: float = 60.0
    # when the last stage's criteria are met: "stop" the run there (the recipe) or "continue" training on the
    # last world until run.max_updates (a fixed budget, as the method comparison needs; docs/methods.md)
    after_curriculum: str = "stop"
    # (decision) the per-stage shield schedule is curriculum.shield ("off", "flown", "proposed", "fading"); with a stage
    # shielded, the separation filter (swarm_bridge.safety) flies the actions with this d_safe (m). Above the onboard
    # filter's 5 m, a policy that learns to keep the training filter idle leaves the flight filter idle too
    shield_d_safe: float = 5.0
    # on a "proposed" stage: raw reward per step of penalty_coef x |proposed - flown| (Euclidean norm in
    # normalised [-1, 1] action units), per role; the follower's equals its crowding coefficient, so a full
    # correction (norm ~1) costs what hugging a teammate does, and the leader's likewise its crowding coefficient
    shield_penalty_leader: float = 5.0
    shield_penalty_follower: float = 100.0
    # on a "fading" stage: each environment's episode is flown through the filter (and stored as flown) with
    # probability 1 - k / shield_fade_episodes, k the stage's episodes finished when it starts, then never: the shield
    # is taken away gradually instead of at a stage change (docs/safety.md)
    shield_fade_episodes: int = 1000
    # > 0: in the last stage, every this many updates the policy is scored on validation seeds and the best kept as
    # RUN/best.pt (policies.selection: the checkpoint selection is part of the training command); 0: no selection
    select_every_updates: int = 0
    select_episodes: int = 40  # validation episodes per score, of the last stage's world, the filter off
    select_seed: int = 1  # the validation seed (the reports use 0)
    # (decision) false: the behaviour policy flies its mean action (no exploration noise), so that on a shielded stage
    # and sac.bc_coef the replayed actions are the policy's intent as the filter corrected it, not a noisy sample
    # (the mean of tanh-squashed noise is shrunk towards 0: cloning it makes a timid policy)
    explore: bool = True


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
SHIELDS = ("off", "flown", "proposed", "fading")
_COUNT, _SHARE = Number(1, None, integer=True), Number(0.0, 1.0)
# The bounds and choices of the training keys, declared once (sim.config_schema); a key not named here takes
# the plain spec of its default's type (a finite number, an integer >= 0, true / false, a string).
TRAIN_SCHEMA: dict[tuple[str, str], Spec] = {
    ("run", "num_envs"): _COUNT, ("run", "updates_per_step"): _COUNT, ("run", "threads"): _COUNT,
    ("run", "replay_capacity"): _COUNT, ("sac", "batch_size"): _COUNT, ("curriculum", "window"): _COUNT,
    ("run", "profile"): Choice(PROFILES), ("sac", "profile"): Choice(PROFILES), ("run", "algorithm"): Choice(LEARNED),
    ("run", "after_curriculum"): Choice(AFTER_CURRICULUM), ("run", "shield_d_safe"): Number(0.5, 100.0),
    ("run", "select_episodes"): _COUNT,
    ("run", "shield_penalty_leader"): Number(0.0, None), ("run", "shield_penalty_follower"): Number(0.0, None),
    ("run", "critic_transfer"): Choice(CRITIC_TRANSFERS), ("run", "shield_fade_episodes"): _COUNT,
    ("sac", "gamma"): _SHARE, ("sac", "tau"): _SHARE, ("curriculum", "sr_threshold"): _SHARE,
    ("curriculum", "fkr_threshold"): _SHARE, ("curriculum", "rho_base"): _SHARE, ("curriculum", "rho_decay"): _SHARE,
    ("curriculum", "rho_min"): _SHARE, ("mlp", "exploration_noise"): _SHARE, ("sac", "bc_coef"): Number(0.0, None),
    ("mlp", "hidden"): Items(_COUNT), ("curriculum", "max_episodes_per_stage"): Items(_COUNT),
    ("curriculum", "worlds"): Items(Text()),  # and each must name a world (world_path), checked below
    ("curriculum", "leader_speed_match"): Items(Choice(("sum", "mean", "world"))),
    ("curriculum", "shield"): Items(Choice(SHIELDS)),
}


def _spec(table: str, key: str, default: Any) -> Spec:
    if (table, key) in TRAIN_SCHEMA:
        return TRAIN_SCHEMA[(table, key)]
    if isinstance(default, bool):
        return Flag()
    if isinstance(default, int):
        return Number(0, None, integer=True)
    if isinstance(default, float):
        return Number()
    if isinstance(default, str):
        return Text()
    raise TypeError(f"training key {table}.{key}: no spec for a default of type {type(default).__name__}")


def _coerce(source: str, table: str, key: str, default: Any, value: Any) -> Any:
    value = _spec(table, key, default).check(value, source, f"{table}.{key}")
    if (table, key) == ("curriculum", "worlds"):
        for w in value:
            try:
                world_path(w)
            except ConfigError as exc:  # its message names the world; add the file and the key
                raise ConfigError(f"{source}: key '{table}.{key}': {exc}") from exc
    return value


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
    if "worlds" in doc.get("curriculum", {}) and "leader_speed_match" not in doc["curriculum"]:
        cur.leader_speed_match = ("world",) * len(cur.worlds)  # other worlds: each its own reward option
    if "worlds" in doc.get("curriculum", {}) and "shield" not in doc["curriculum"]:
        cur.shield = ("off",) * len(cur.worlds)
    mlp = _section(source, "mlp", MLPConfig, doc.get("mlp", {}))
    sac.profile = run.profile
    if len(cur.max_episodes_per_stage) != len(cur.worlds):
        raise ConfigError(f"{source}: key 'curriculum.max_episodes_per_stage': expected {len(cur.worlds)} entries "
                          f"(one per world), got {len(cur.max_episodes_per_stage)}")
    for key in ("leader_speed_match", "shield"):
        if len(getattr(cur, key)) != len(cur.worlds):
            raise ConfigError(f"{source}: key 'curriculum.{key}': expected {len(cur.worlds)} entries "
                              f"(one per world), got {len(getattr(cur, key))}")
    if run.algorithm in SINGLE_WORLD and len(cur.worlds) != 1:
        raise ConfigError(f"{source}: key 'curriculum.worlds': run.algorithm = {run.algorithm!r} trains on one world "
                          f"(no curriculum), got {list(cur.worlds)}")
    if run.after_curriculum == "continue" and run.max_updates == 0:
        raise ConfigError(f"{source}: key 'run.after_curriculum': \"continue\" trains to run.max_updates, which is 0 (no cap)")
    return TrainConfig(run, sac, cur, source, mlp)


def refuse_idle_keys(cfg: TrainConfig, written: dict, source: str) -> None:
    """Refuse settings written in `written` ({table: {key: value}}: a file, or --set overrides) that nothing reads
    in `cfg`: a shield setting no stage uses, selection settings with the selection off."""
    run_doc, shield = written.get("run", {}), cfg.curriculum.shield
    readers = {"shield_d_safe": ("flown", "proposed", "fading"), "shield_penalty_leader": ("proposed",),
               "shield_penalty_follower": ("proposed",), "shield_fade_episodes": ("fading",)}
    for key, modes in readers.items():
        if key in run_doc and not any(s in modes for s in shield):
            raise ConfigError(f"{source}: key 'run.{key}' has no effect: no stage of curriculum.shield is "
                              f"{' or '.join(repr(m) for m in modes)} (got {list(shield)})")
    if cfg.run.select_every_updates == 0:
        idle = sorted(k for k in ("select_episodes", "select_seed") if k in run_doc)
        if idle:
            raise ConfigError(f"{source}: key 'run.{idle[0]}' has no effect: run.select_every_updates is 0 (no selection)")


def check_method_keys(algorithm: str, doc: dict, source: str) -> None:
    """Refuse keys written in `doc` ({table: {key: value}}: a file, or --set overrides) that `algorithm` does not read."""
    inert = inert_keys_in(algorithm, doc)
    if inert:
        raise ConfigError(f"{source}: key '{inert[0]}' has no effect with run.algorithm = {algorithm!r}; remove it"
                          + (f" (also {inert[1:]})" if len(inert) > 1 else ""))


def load_train_config(path: str | Path) -> TrainConfig:
    path = Path(path)
    doc = read_toml(path, "training config not found")
    cfg = build_train_config(doc, str(path))
    check_method_keys(cfg.run.algorithm, doc, str(path))
    refuse_idle_keys(cfg, doc, str(path))
    return cfg

"""Agent settings from TOML (configs/swarm/*.toml, table [agent]) and their schema (AGENT_SCHEMA, in the project's
one config schema, sim.config_schema), validated on load with errors (ConfigError) that name the file, the key and
the allowed range; command-line flags override what a file sets, and AgentConfig.validate checks the result
against the same schema."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sim.config_schema import Choice, ConfigError, Flag, Number, Spec, Text, check_table, fail, read_toml
from swarm_bridge.safety import SAFETY_SCHEMA, SafetyParams
from swarm_bridge.setpoints import SETPOINT_KINDS

# Every agent setting a file ([agent]) or a flag may set: bounds and choices declared once (sim.config_schema).
# load_agent_config checks a file against it, AgentConfig.validate (check_agent) the settings however they came.
AGENT_SCHEMA: dict[str, Spec] = {
    "rate_hz": Number(1.0, 100.0, unit="Hz"),
    "stale_s": Number(0.01, 60.0, unit="s"),
    "leader_lost_s": Number(0.01, 60.0, unit="s"),
    "sensor_stale_s": Number(0.01, 60.0, unit="s"),
    "link_timeout_s": Number(0.1, 60.0, unit="s"),
    "prestream_s": Number(0.1, 10.0, unit="s"),
    "connect_timeout_s": Number(1.0, 600.0, unit="s"),
    "health_timeout_s": Number(1.0, 600.0, unit="s"),
    "takeoff_timeout_s": Number(1.0, 600.0, unit="s"),
    "altitude": Number(1.0, 500.0, unit="m"),
    "setpoint": Choice(SETPOINT_KINDS),
    "tracking_tau": Number(0.0, 5.0, unit="s"),
    "on_end": Choice(("hold", "land")),
    "swarm": Text(),
}
# what only the command line sets, checked with the rest by check_agent
_IDENTITY_SCHEMA: dict[str, Spec] = {"uav_id": Number(0, 65535, integer=True), "role": Choice(("leader", "follower"))}
_OPTIONAL = {"altitude"}  # None: the flight controller's default


def check_agent(cfg: Any, where: str = "agent config") -> None:
    """Validate an AgentConfig's settings against AGENT_SCHEMA; raises ConfigError naming the key and range."""
    for key, spec in (_IDENTITY_SCHEMA | AGENT_SCHEMA).items():
        value = getattr(cfg, key)
        if not (value is None and key in _OPTIONAL):
            spec.check(value, where, key)
    if cfg.leader_lost_s < cfg.stale_s:
        raise fail(where, "leader_lost_s", f"a number >= stale_s = {cfg.stale_s}", cfg.leader_lost_s)
    cfg.safety.validate(where)


def load_agent_config(path: str | Path) -> dict[str, Any]:
    """The [agent] table of a TOML file as AgentConfig keyword arguments, validated."""
    p = Path(path)
    doc = read_toml(p)
    unknown = sorted(set(doc) - {"agent", "safety"})
    if unknown:
        raise ConfigError(f"{p}: unknown table(s) {unknown}; known: ['agent', 'safety']")
    table = doc.get("agent")
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: needs an [agent] table")
    out = check_table(AGENT_SCHEMA, table, str(p), prefix="agent.")
    if out.get("leader_lost_s", 1.0) < out.get("stale_s", 0.5):
        raise fail(str(p), "agent.leader_lost_s", f"a number >= agent.stale_s = {out.get('stale_s', 0.5)}",
                   out.get("leader_lost_s", 1.0))
    if "safety" in doc:
        out.update(_safety_table(p, doc["safety"]))
    return out


def _safety_table(p: Path, table: Any) -> dict[str, Any]:
    """[safety]: `enabled` and the SafetyParams fields, validated; as AgentConfig keyword arguments."""
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: [safety] must be a table")
    values = check_table({"enabled": Flag()} | SAFETY_SCHEMA, table, str(p), prefix="safety.")
    enabled = values.pop("enabled", True)
    return {"safety_enabled": enabled, "safety": SafetyParams(**values)}

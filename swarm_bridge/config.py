"""Agent settings from TOML (configs/swarm/*.toml, table [agent]), validated on load with errors that name the file,
the key and the allowed range; command-line flags override what a file sets."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

from swarm_bridge.safety import SafetyParams

# key -> (type, low, high) for numbers, (str, allowed values) for strings
AGENT_KEYS: dict[str, tuple] = {
    "rate_hz": (float, 1.0, 100.0),
    "stale_s": (float, 0.01, 60.0),
    "leader_lost_s": (float, 0.01, 60.0),
    "sensor_stale_s": (float, 0.01, 60.0),
    "link_timeout_s": (float, 0.1, 60.0),
    "prestream_s": (float, 0.1, 10.0),
    "connect_timeout_s": (float, 1.0, 600.0),
    "health_timeout_s": (float, 1.0, 600.0),
    "takeoff_timeout_s": (float, 1.0, 600.0),
    "altitude": (float, 1.0, 500.0),
    "setpoint": (str, ("velocity", "acceleration")),
    "tracking_tau": (float, 0.0, 5.0),
    "on_end": (str, ("hold", "land")),
    "swarm": (str, None),
}


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the file and the key."""


def load_agent_config(path: str | Path) -> dict[str, Any]:
    """The [agent] table of a TOML file as AgentConfig keyword arguments, validated."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    unknown = sorted(set(doc) - {"agent", "safety"})
    if unknown:
        raise ConfigError(f"{p}: unknown table(s) {unknown}; known: ['agent', 'safety']")
    table = doc.get("agent")
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: needs an [agent] table")
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key not in AGENT_KEYS:
            raise ConfigError(f"{p}: [agent].{key} is not a known key; known: {sorted(AGENT_KEYS)}")
        spec = AGENT_KEYS[key]
        if spec[0] is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not spec[1] <= value <= spec[2]:
                raise ConfigError(f"{p}: [agent].{key} = {value!r} must be a number in [{spec[1]}, {spec[2]}]")
            out[key] = float(value)
        else:
            if not isinstance(value, str) or (spec[1] is not None and value not in spec[1]):
                allowed = "a string" if spec[1] is None else f"one of {list(spec[1])}"
                raise ConfigError(f"{p}: [agent].{key} = {value!r} must be {allowed}")
            out[key] = value
    if out.get("leader_lost_s", 1.0) < out.get("stale_s", 0.5):
        raise ConfigError(f"{p}: [agent].leader_lost_s must be >= [agent].stale_s")
    if "safety" in doc:
        out.update(_safety_table(p, doc["safety"]))
    return out


def _safety_table(p: Path, table: Any) -> dict[str, Any]:
    """[safety]: `enabled` and the SafetyParams fields, validated; as AgentConfig keyword arguments."""
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: [safety] must be a table")
    known = {f.name for f in dataclasses.fields(SafetyParams)}
    values: dict[str, float] = {}
    enabled = True
    for key, value in table.items():
        if key == "enabled":
            if not isinstance(value, bool):
                raise ConfigError(f"{p}: [safety].enabled = {value!r} must be true or false")
            enabled = value
        elif key in known:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{p}: [safety].{key} = {value!r} must be a number")
            values[key] = float(value)
        else:
            raise ConfigError(f"{p}: [safety].{key} is not a known key; known: {sorted(known | {'enabled'})}")
    params = SafetyParams(**values)
    try:
        params.validate()
    except ValueError as exc:
        raise ConfigError(f"{p}: {str(exc).replace('safety.', '[safety].', 1)}") from None
    return {"safety_enabled": enabled, "safety": params}

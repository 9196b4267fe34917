"""The one config schema (sim.config_schema): specs declare bounds and choices once, refusals have one shape,
and the command lines take their ranges from the same specs as the config classes."""

from __future__ import annotations

import argparse

import pytest

from sim.config_schema import EMULATOR_SCHEMA, Choice, ConfigError, Items, Number, Span, check_table, cli_type
from sim.emulator.cli import build_parser
from sim.emulator.emulator import EmulatorConfig


@pytest.mark.parametrize("spec, good, bad", [
    (Number(0.1, 100.0), [0.1, 5, 100.0], [0.09, 100.5, float("nan"), True, "5"]),
    (Number(1, None, integer=True), [1, 10**9], [0, 2.0, False]),
    (Choice(("sum", "mean")), ["sum"], ["median", 1]),
    (Span(0.0, 660.0), [[0.0, 660.0], (1, 2)], [[2.0, 1.0], [-1.0, 5.0], [1.0], "ab"]),
    (Items(Number(1, None, integer=True)), [[1, 2]], [[], [0], 3]),
])
def test_specs_accept_and_refuse(spec, good, bad):
    for v in good:
        spec.check(v, "f.toml", "k")
    for v in bad:
        with pytest.raises(ConfigError, match=r"^f\.toml: key 'k': expected .*, got "):
            spec.check(v, "f.toml", "k")


def test_check_table_names_unknown_keys_with_their_table():
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['agent.rat_hz'\]"):
        check_table({"rate_hz": Number(1.0, 100.0)}, {"rat_hz": 5}, "a.toml", prefix="agent.")
    assert check_table({"rate_hz": Number(1.0, 100.0)}, {"rate_hz": 5}, "a.toml") == {"rate_hz": 5.0}


def test_the_emulator_flag_and_config_share_one_range():
    spec = EMULATOR_SCHEMA["speed"]
    assert (spec.lo, spec.hi) == (0.1, 100.0)  # swarm-sitl's --speed range (swarm_bridge.sitl.launcher) is the same
    with pytest.raises(argparse.ArgumentTypeError, match=r"expected a number in \[0.1, 100.0\], got 500.0"):
        cli_type(spec)("500")
    assert build_parser().parse_args(["--speed", "100"]).speed == 100.0
    with pytest.raises(ConfigError, match=r"emulator: key 'speed': expected a number in \[0.1, 100.0\], got 0.05"):
        EmulatorConfig(speed=0.05).validate()
    with pytest.raises(ConfigError, match="key 'vehicles'"):
        EmulatorConfig(vehicles=0).validate()


def test_agent_settings_are_checked_against_the_agent_schema_however_they_came():
    from swarm_bridge.agent import AgentConfig
    from swarm_bridge.config import AGENT_SCHEMA, ConfigError as AgentError

    assert AgentError is ConfigError
    base = dict(uav_id=1, role="leader", connect="udpin:127.0.0.1:14540", policy="p")
    AgentConfig(**base).validate()
    for key, bad in (("rate_hz", 500.0), ("stale_s", 0.0), ("on_end", "crash"), ("role", "wingman"), ("uav_id", -1)):
        with pytest.raises(ConfigError, match=rf"agent config: key '{key}': expected "):
            AgentConfig(**(base | {key: bad})).validate()
    with pytest.raises(ConfigError, match="key 'leader_lost_s': expected a number >= stale_s = 2.0"):
        AgentConfig(**base, stale_s=2.0, leader_lost_s=1.0).validate()
    assert AGENT_SCHEMA["rate_hz"].describe() == "a number in [1.0, 100.0] Hz"

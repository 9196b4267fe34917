"""The separation filter inside real agents: against the real emulator over loopback UDP, with real
Zenoh sessions on 127.0.0.1 and the smoke policy through onnxruntime, every policy tick passes through
the filter and its counts reach the ground station in the status; --safety off takes it out."""

from __future__ import annotations

import pytest

from test_agent_flight import Swarm  # the flight harness: emulator thread, ground-station hub, in-process agents


@pytest.fixture
async def fly_swarm():
    made: list[Swarm] = []

    async def make(vehicles: int, **agent_kw) -> Swarm:
        s = Swarm(vehicles, **agent_kw)
        made.append(s)
        s.start()
        await s.fly(3.0)
        return s

    yield make
    for s in made:
        await s.close()


async def test_every_policy_tick_passes_the_filter_and_the_status_says_so(fly_swarm):
    s = await fly_swarm(3)
    for a in s.agents:
        st = a.status()["safety"]
        assert st["enabled"] is True
        # the filter counts the ticks it saw: every policy tick went through it (3 s at 10 Hz; >= 10 on a loaded machine)
        assert st["ticks"] >= 10 and abs(st["ticks"] - a.policy_ticks) <= 1, (st, a.policy_ticks)
        assert 0.0 <= st["intervention_rate"] <= 1.0
        heard = s.gs.status[a.cfg.uav_id]["safety"]
        assert heard["enabled"] is True and heard["ticks"] > 0  # carried on the bus to the ground station


async def test_safety_off_leaves_the_policy_action_alone(fly_swarm):
    s = await fly_swarm(2, safety_enabled=False)
    for a in s.agents:
        assert a.status()["safety"] == {"enabled": False}
        assert a.safety_stats.ticks == 0 and a.policy_ticks >= 10


def test_one_safety_config_reaches_swarm_eval_and_every_sitl_agent(tmp_path):
    """--safety-config FILE: swarm-eval flies the file's [safety] settings and records them; swarm-sitl writes them
    into the agent config every agent is started with, and swarm-agent reads that file into the filter it flies.
    Given without --safety on, or with an `enabled` key that --safety decides, it is refused in one line."""
    import json
    import subprocess
    import sys

    from swarm_bridge.cli import build_parser as agent_parser
    from swarm_bridge.cli import config_from_args
    from swarm_bridge.safety import SafetyParams, load_safety_config, safety_toml

    cfg = tmp_path / "filter.toml"
    cfg.write_text("[safety]\nd_safe = 6.5\nright_of_way_deg = 5.0\n")
    params = load_safety_config(cfg)
    assert (params.d_safe, params.right_of_way_deg, params.margin) == (6.5, 5.0, SafetyParams().margin)
    out = tmp_path / "eval.json"
    r = subprocess.run([sys.executable, "-m", "policies.evaluate", "--policy", "apf", "--world", "world1", "--episodes", "2",
                        "--safety", "on", "--safety-config", str(cfg), "--json", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["safety"]["params"]["right_of_way_deg"] == 5.0
    r = subprocess.run([sys.executable, "-m", "policies.evaluate", "--policy", "apf", "--world", "world1", "--episodes", "2",
                        "--safety-config", str(cfg)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--safety-config has no effect without --safety on" in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[safety]\nenabled = false\n")
    r = subprocess.run([sys.executable, "-m", "swarm_bridge.sitl.launcher", "--policy", "x", "--safety-config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "safety.enabled" in r.stderr and "Traceback" not in r.stderr
    # the file swarm-sitl hands every agent, read back by swarm-agent's own config path
    agent_file = tmp_path / "agent_safety.toml"
    agent_file.write_text(safety_toml(params))
    a = agent_parser().parse_args(["--id", "2", "--role", "follower", "--connect", "udpout:127.0.0.1:9", "--policy", "p",
                                   "--config", str(agent_file), "--safety", "on"])
    flown = config_from_args(a)
    assert flown.safety == params and flown.safety_enabled

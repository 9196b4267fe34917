"""swarm-agent / swarm-sitl start-up: clear errors for bad input, and the onboard package's import boundary
(never torch, never `policies`)."""

from __future__ import annotations

import subprocess
import sys

AGENT = [sys.executable, "-m", "swarm_bridge.cli"]


def test_swarm_bridge_imports_neither_torch_nor_policies():
    code = ("import sys, swarm_bridge.cli, swarm_bridge.launcher, swarm_bridge.agent, swarm_bridge.truthlog; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'policies')]; print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_agent_refuses_bad_inputs_clearly(tmp_path):
    base = ["--id", "1", "--role", "leader", "--connect", "udpout:127.0.0.1:9"]
    r = subprocess.run(AGENT + base + ["--policy", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no manifest" in r.stderr
    r = subprocess.run(AGENT + ["--id", "1", "--role", "leader", "--connect", "udp-ish:1", "--policy",
                                "tests/data/policy_smoke"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "connection URL" in r.stderr
    r = subprocess.run(AGENT + base + ["--policy", "tests/data/policy_smoke", "--swarm-size", "9"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "at most 5 followers" in r.stderr
    r = subprocess.run([sys.executable, "-m", "swarm_bridge.launcher", "--world", "nowhere", "--policy",
                        "tests/data/policy_smoke"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "nowhere" in r.stderr

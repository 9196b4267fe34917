"""swarm-agent / swarm-sitl start-up: clear errors for bad input (no key directory, a key directory that does not
fit, a bad Zenoh config), and the onboard package's import boundaries (never torch, never `policies`, never its
SITL harness `swarm_bridge.sitl`)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ONBOARD = sorted(p.stem for p in (Path(__file__).resolve().parents[1] / "swarm_bridge").glob("*.py") if p.stem != "__init__")
AGENT = [sys.executable, "-m", "swarm_bridge.cli"]


def test_swarm_bridge_imports_neither_torch_nor_policies():
    code = ("import sys, swarm_bridge.cli, swarm_bridge.sitl.launcher, swarm_bridge.agent, swarm_bridge.sitl.truthlog; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'policies')]; print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_what_flies_imports_nothing_of_the_sitl_harness():
    code = (f"import sys; [__import__('swarm_bridge.' + m) for m in {ONBOARD!r}]; "
            "bad = [m for m in sys.modules if m.startswith('swarm_bridge.sitl')]; print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "agent" in ONBOARD and "launcher" not in ONBOARD
    assert r.returncode == 0, r.stdout + r.stderr


def test_agent_refuses_bad_inputs_clearly(tmp_path):
    base = ["--id", "1", "--role", "leader", "--connect", "udpout:127.0.0.1:9", "--insecure-bus"]
    r = subprocess.run(AGENT + base + ["--policy", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no manifest" in r.stderr
    r = subprocess.run(AGENT + ["--id", "1", "--role", "leader", "--connect", "udp-ish:1", "--policy",
                                "tests/data/policy_smoke", "--insecure-bus"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "connection URL" in r.stderr
    r = subprocess.run(AGENT + base + ["--policy", "tests/data/policy_smoke", "--swarm-size", "9"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "at most 5 followers" in r.stderr
    r = subprocess.run(AGENT + base + ["--policy", "tests/data/policy_smoke", "--tracking-tau", "-0.2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "key 'tracking_tau': expected a number in [0.0, 5.0] s, got -0.2" in r.stderr
    r = subprocess.run([sys.executable, "-m", "swarm_bridge.sitl.launcher", "--world", "nowhere", "--policy",
                        "tests/data/policy_smoke"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "nowhere" in r.stderr


def test_agent_needs_a_key_directory_that_fits(tmp_path):
    base = ["--connect", "udpout:127.0.0.1:9", "--policy", "tests/data/policy_smoke"]
    r = subprocess.run(AGENT + ["--id", "1", "--role", "leader"] + base, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no --keys DIR" in r.stderr and "Traceback" not in r.stderr
    keys = tmp_path / "keys"
    r = subprocess.run([sys.executable, "-m", "swarm_bridge.keys", "--swarm", "alpha", "--vehicles", "3", "--out", str(keys)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    cases = [(["--id", "2", "--role", "leader"], "uav 2 is the follower in the roster of swarm 'alpha', not a leader"),
             (["--id", "7", "--role", "follower"], "id 7 is not in the roster"),
             (["--id", "1", "--role", "leader", "--swarm", "beta"], "the roster is for swarm 'alpha'")]
    for flags, message in cases:
        r = subprocess.run(AGENT + flags + base + ["--keys", str(keys)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, (flags, r.stderr)
    (keys / "uav3.key").write_text((keys / "uav2.key").read_text())  # someone else's key under uav 3's name
    r = subprocess.run(AGENT + ["--id", "3", "--role", "follower"] + base + ["--keys", str(keys)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "does not belong to id 3" in r.stderr, r.stderr
    bad = tmp_path / "zenoh.json5"
    bad.write_text("{ mode: 'peer', listen: { endpoints: [ 12 ] } ")
    r = subprocess.run(AGENT + ["--id", "1", "--role", "leader"] + base + ["--keys", str(keys), "--zenoh-config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "zenoh.json5" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr

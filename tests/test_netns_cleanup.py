"""`swarm-sitl --hosts netns` removes its namespaces, links and processes on every way out: Ctrl-C, SIGTERM, and a
launcher that is killed outright (its reaper cleans up); a bad --net-config stops it with one line before any
namespace exists; namespaces left by a launcher that is gone are swept."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import tomllib

import pytest
from netns_util import ROOT, descendants, needs_netns, running, sitl_cmd, truth_steps, wait_clean, wait_for

from swarm_bridge.sitl.netns import PREFIX, our_namespaces
from swarm_bridge.sitl.netsitl import NetConfig, NetConfigError


def _all_flying(out) -> bool:
    """Every agent heard the mission go active (so the bus carried it, and READY needed the leader heard)."""
    logs = list(out.glob("episodes/*/agent*.log"))
    return len(logs) == 3 and all("active, goal" in p.read_text(errors="replace") for p in logs)


# the second layout (a router on every host, agents as Zenoh peers) flies in the SIGTERM case
LAYOUTS = {"sigint": "", "sigterm": "[net]\nrouters = \"host\"\nagent_mode = \"peer\"\n", "crash": ""}


@needs_netns
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["sigint", "sigterm", "crash"])
def test_nothing_left_after_a_signal_mid_flight(tmp_path, sig):
    out = tmp_path / "run"
    layout = LAYOUTS[{signal.SIGINT: "sigint", signal.SIGTERM: "sigterm", signal.SIGKILL: "crash"}[sig]]
    with running(sitl_cmd(out, layout + "[net.link]\nloss = 0.1\ndelay_ms = 20.0\n", steps=3000)) as proc:
        topo = wait_for(lambda: (out / "netns.json").exists() and json.loads((out / "netns.json").read_text()),
                        60, "the topology", proc)
        wait_for(lambda: truth_steps(out) >= 5 and _all_flying(out), 120, "the flight", proc)
        seen = descendants(proc.pid)
        # reaper, router, relay, emulator, three agents (and with routers = "host" one router per host)
        assert len(seen) >= (10 if layout else 6), seen
        assert len([n for n in our_namespaces() if n.startswith(f"{PREFIX}{topo['run_id']}-")]) == 6
        proc.send_signal(sig)
        proc.wait(60)
    if sig != signal.SIGKILL:
        assert proc.returncode == 130, proc.stdout.read()[-2000:]
    left = wait_clean(int(topo["run_id"]), seen, timeout_s=30 if sig == signal.SIGKILL else 10)
    assert not any(left.values()), left


@pytest.mark.parametrize("toml, says", [
    ("[net.link]\nlosss = 0.1\n", "unknown key net.link.losss"),
    ("[net]\nrouters = \"mesh\"\n", "net.routers must be one of swarm, host, got 'mesh'"),
    ("[net.link]\ndelay_ms = 10.0\njitter_ms = 20.0\n", "jitter_ms (20) must not exceed delay_ms (10)"),
    ("[net.links.v2]\nloss_on = \"some\"\n", "loss_on must be 'best_effort' or 'all'"),
    ("[[net.fault]]\nkind = \"flood\"\nat_step = 10\n", "kind must be one of cut, router_restart, gs_down"),
    ("[[net.fault]]\nkind = \"cut\"\nat_step = 0\nhost = \"v2\"\n", "at_step must be an integer >= 1"),
], ids=["unknown-key", "routers", "jitter", "loss-on", "fault-kind", "fault-step"])
def test_a_bad_net_config_names_the_key(toml, says):
    with pytest.raises(NetConfigError, match=re.escape(says)):
        NetConfig.from_dict(tomllib.loads(toml), "n.toml")


@needs_netns
@pytest.mark.parametrize("toml, says", [
    ("[net.link]\nloss = 1.5\n", "loss must be a probability in [0, 1], got 1.5"),
    ("[[net.fault]]\nkind = \"cut\"\nhost = \"v9\"\nat_step = 10\n", "no such host 'v9'"),
], ids=["loss", "fault-host"])
def test_swarm_sitl_refuses_a_bad_net_config_in_one_line_before_any_namespace(tmp_path, toml, says):
    before = set(our_namespaces())
    r = subprocess.run(sitl_cmd(tmp_path / "run", toml, steps=10), capture_output=True, text=True, cwd=ROOT,
                       timeout=60)
    assert r.returncode == 2, r.stderr
    assert says in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert set(our_namespaces()) == before


def test_net_config_without_netns_hosts_is_refused(tmp_path):
    (tmp_path / "n.toml").write_text("[net.link]\nloss = 0.1\n")
    r = subprocess.run([sys.executable, "-m", "swarm_bridge.sitl.launcher", "--policy", "x", "--net-config",
                        str(tmp_path / "n.toml")], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "--net-config needs --hosts netns" in r.stderr, r.stderr


@needs_netns
def test_namespaces_of_a_launcher_that_is_gone_are_swept():
    dead = 4_000_000  # above the largest pid Linux hands out (pid_max <= 2**22): nobody runs as it
    name = f"{PREFIX}{dead}-v1"
    subprocess.run(["ip", "netns", "add", name], check=True)
    try:
        r = subprocess.run([sys.executable, "-m", "swarm_bridge.sitl.netns", "sweep"], capture_output=True, text=True,
                           cwd=ROOT, timeout=60)
        assert name in r.stdout.split()
        assert name not in our_namespaces()
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)

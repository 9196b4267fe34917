"""The bar of a swarm across hosts: a 3-vehicle mission flown by `swarm-sitl --hosts netns` across three vehicle
namespaces (and the ground station's), through the swarm's Zenoh router, with 10 % loss and 50 ms one-way delay on
every link; its traffic stays inside the namespaces while it flies, and nothing of it is left afterwards.

Real namespaces, veth links, Zenoh sessions (router + clients over UDP through the impairment relay), real UDP
MAVLink between each agent and its emulated flight controller."""

from __future__ import annotations

import json
import socket
import subprocess
from pathlib import Path

from netns_util import descendants, flew_the_mission, needs_netns, running, sitl_cmd, summary, truth_steps, wait_clean, wait_for

from swarm_bridge.sitl.netns import in_netns

NET = """
[net]
routers = "swarm"
agent_mode = "client"
[net.link]
loss = 0.1
delay_ms = 50.0
[net.links.gs]
rate_kbit = 4000.0   # the ground station's link also rate-limited (a tbf qdisc), with [net.link]'s loss and delay
"""
STEPS = 150


def _udp_inodes(netns: str | None) -> set[str]:
    """Socket inodes of the UDP sockets bound in a namespace (None: this test's own)."""
    cmd = ["cat", "/proc/net/udp"] if netns is None else ["ip", "netns", "exec", netns, "cat", "/proc/net/udp"]
    lines = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.splitlines()[1:]
    return {ln.split()[9] for ln in lines if ln.strip()}


def _socket_inodes(pid: int) -> set[str]:
    out = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = str(fd.readlink())
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(target[8:-1])
    return out


def _netns_inode(path: str) -> int:
    return Path(path).stat().st_ino


@needs_netns
def test_three_vehicles_across_namespaces_through_a_lossy_delayed_router(tmp_path):
    out = tmp_path / "run"
    seen: set[int] = set()
    # leader_lost_s 3 s of vehicle time (0.6 s of wall time at speed 5): the default 1 s is 0.2 s of wall time, which a
    # stall of this loaded machine reached once (a follower held, 'leader lost' at 1.08 s); the test is about the links
    with running(sitl_cmd(out, NET, STEPS, extra=("--leader-lost-s", "3.0"))) as proc:
        topo = wait_for(lambda: (out / "netns.json").exists() and json.loads((out / "netns.json").read_text()),
                        60, "the topology", proc)
        hosts = topo["hosts"]
        assert set(hosts) == {"gs", "v1", "v2", "v3"}
        wait_for(lambda: truth_steps(out) >= 20, 120, "the mission to fly", proc)
        kids = descendants(proc.pid)
        seen |= kids
        by_cmd = {pid: Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0") for pid in kids}
        agents = {int(c[c.index(b"--id") + 1]): pid for pid, c in by_cmd.items() if b"swarm_bridge.cli" in c}
        emulator = next(pid for pid, c in by_cmd.items() if b"swarm_bridge.sitl.netemu" in c)
        assert sorted(agents) == [1, 2, 3]

        # each agent runs in its own vehicle's namespace, none in the launcher's (this test's) namespace
        own = _netns_inode("/proc/self/ns/net")
        for sysid, pid in agents.items():
            ino = _netns_inode(f"/proc/{pid}/ns/net")
            assert ino == _netns_inode(f"/run/netns/{hosts[f'v{sysid}']['netns']}"), f"agent {sysid} elsewhere"
            assert ino != own

        # the emulator's flight-controller sockets: one in each vehicle's namespace, none in this one
        emu_socks = _socket_inodes(emulator)
        for v in ("v1", "v2", "v3"):
            assert emu_socks & _udp_inodes(hosts[v]["netns"]), f"no emulator socket in {v}"
        assert not emu_socks & _udp_inodes(None), "an emulator socket is bound in the launcher's namespace"

        # the rate limit is a tbf qdisc on both ends of the ground station's link, and only there
        for ns, dev in ((hosts["gs"]["netns"], "sb-up"), (topo["router_ns"], hosts["gs"]["router_if"])):
            qd = subprocess.run(["tc", "-n", ns, "qdisc", "show", "dev", dev], capture_output=True, text=True).stdout
            assert "tbf" in qd and "rate 4Mbit" in qd, qd
        qd = subprocess.run(["tc", "-n", hosts["v1"]["netns"], "qdisc", "show", "dev", "sb-up"],
                            capture_output=True, text=True).stdout
        assert "tbf" not in qd, qd

        # a host reaches the router's end of its own link and nothing else: no route to another host
        with in_netns(hosts["v1"]["netns"]):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.sendto(b"x", (hosts["v1"]["router_address"], 9))  # its own link: fine
                try:
                    s.sendto(b"x", (hosts["v2"]["address"], 9))
                    reached = True
                except OSError:  # ENETUNREACH
                    reached = False
        assert not reached, "v1 has a route to v2's host"

        text, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, text[-3000:]
    doc = summary(out)
    rec = doc["records"][0]
    assert doc["hosts"] == "netns" and not doc["errors"]
    assert rec["length"] == STEPS, rec.get("outcome")  # collisions are off in this world: it runs to its cap
    # every agent flew the policy through the mission and held when the ground station ended it
    for sysid in ("1", "2", "3"):
        st = rec["agent_states"][sysid]
        assert st["state"] == "holding" and st["reason"] == "mission ended", (sysid, st)
        assert flew_the_mission(st, STEPS), (sysid, st)
    # the links really lost about a tenth of the datagrams Zenoh's best-effort channel carried, on every link
    relay = doc["net"]["relay"]["links"]
    assert set(relay) == {"gs", "v1", "v2", "v3"}
    assert all(relay[h]["impairment"]["loss"] == 0.1 and relay[h]["impairment"]["delay_ms"] == 50.0 for h in relay)
    for name in ("v1", "v2", "v3"):
        both = [relay[name][d] for d in ("to_router", "to_host")]
        lossy = sum(d["seen"] - d["reliable"] for d in both)
        dropped = sum(d["dropped"] for d in both)
        assert lossy > 200, (name, both)
        assert 0.05 < dropped / lossy < 0.16, (name, dropped, lossy)
    # ... and the swarm noticed without failing over: teammates were heard (the followers kept their leader)
    assert all(rec["agent_states"][s]["leader_heard"] for s in ("2", "3"))
    left = wait_clean(int(topo["run_id"]), seen)
    assert not any(left.values()), left

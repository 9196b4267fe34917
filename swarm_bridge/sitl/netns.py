"""Network namespaces for `swarm-sitl --hosts netns`: one Linux network namespace per host, veth links, cleanup.

This module owns the *topology* of a swarm across hosts (docs/network.md):

- one namespace per vehicle host (`v<sysid>`: its emulated flight controller's UDP socket and its agent), one for the
  ground station (`gs`), one for the router (`r`: the swarm's Zenoh router and the impairment relay) and one for the
  world (`w`: the emulator's physics process, which has no network of its own);
- one veth pair per host, host end `sb-up` (10.77.K.2/24), router end `sb-<host>` (10.77.K.1/24), K = 0 for the
  ground station and the MAVLink system id for a vehicle. No namespace has a route to any other but through its own
  link, and none is joined to the launcher's namespace, so the swarm's traffic cannot leave these namespaces;
- putting the calling *thread* into a namespace (`in_netns`), so one process can own sockets in several of them
  (the emulator's per-vehicle sockets, the launcher's ground-station session);
- removal: `Topology.destroy()` on every exit path the launcher sees, a reaper process that outlives a killed
  launcher (`python -m swarm_bridge.sitl.netns reap`), and a sweep of namespaces left by launchers that are gone.

Names carry the launcher's pid (`swsitl<pid>-<host>`), so concurrent runs never collide and a sweep can tell a
live run's namespaces from a dead one's. Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) and iproute2's `ip`.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

PREFIX = "swsitl"  # every namespace this module makes starts with it: `ip netns list | grep swsitl` finds them all
CLONE_NEWNET = 0x40000000
NETNS_DIR = Path("/run/netns")
UPLINK = "sb-up"  # a host's end of its link
ROUTER_PORT = 7447  # the Zenoh router's UDP port in the router namespace (behind the relay)
_NAME = re.compile(rf"^{PREFIX}(\d+)-([a-z0-9]+)$")


class NetnsError(RuntimeError):
    """The namespaces could not be made or used; the message says which command failed and what it said."""


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL("libc.so.6", use_errno=True)


def setns_path(path: str | Path) -> None:
    """Move the calling thread into the network namespace at `path` (Python 3.11 has no os.setns)."""
    fd = os.open(str(path), os.O_RDONLY)
    try:
        if _libc().setns(fd, CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise NetnsError(f"setns({path}): {os.strerror(err)}")
    finally:
        os.close(fd)


@contextlib.contextmanager
def in_netns(name: str | None) -> Iterator[None]:
    """Run the block with the calling thread in namespace `name` (None: where it is), then go back.

    A socket keeps the namespace it was created in, so sockets made inside the block live there for good."""
    if name is None:
        yield
        return
    home = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        setns_path(NETNS_DIR / name)
        try:
            yield
        finally:
            if _libc().setns(home, CLONE_NEWNET) != 0:
                raise NetnsError(f"could not return from namespace {name}: {os.strerror(ctypes.get_errno())}")
    finally:
        os.close(home)


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run `ip ARGS`; a failure raises NetnsError with the command and ip's own message."""
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {r.stderr.strip() or f'exit {r.returncode}'}")
    return r


def tc(*args: str) -> None:
    r = subprocess.run(["tc", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise NetnsError(f"tc {' '.join(args)}: {r.stderr.strip() or f'exit {r.returncode}'}")


def check_can_run() -> None:
    """One line saying why namespaces cannot be made here, or nothing."""
    if sys.platform != "linux":
        raise NetnsError("--hosts netns needs Linux network namespaces")
    if os.geteuid() != 0:
        raise NetnsError("--hosts netns needs root (it creates network namespaces and veth links)")
    if shutil.which("ip") is None:
        raise NetnsError("--hosts netns needs iproute2's `ip` on PATH")


def our_namespaces() -> list[str]:
    """Every namespace this module made that still exists (any run)."""
    r = ip("netns", "list", check=False)
    names = [line.split()[0] for line in r.stdout.splitlines() if line.strip()]
    return [n for n in names if _NAME.match(n)]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_namespace(name: str) -> None:
    """Kill whatever still runs in namespace `name`, then delete it (its veth ends go with it)."""
    r = ip("netns", "pids", name, check=False)
    pids = [int(p) for p in r.stdout.split() if p.isdigit()]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        alive = [p for p in pids if _pid_alive(p)]
        for p in alive:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(p, sig)
        deadline = time.monotonic() + 2.0
        while alive and time.monotonic() < deadline:
            time.sleep(0.05)
            alive = [p for p in alive if _pid_alive(p)]
        if not alive:
            break
    ip("netns", "del", name, check=False)


def sweep_dead_runs() -> list[str]:
    """Remove the namespaces of launchers that no longer run (a reaper that was killed too); returns their names."""
    gone = []
    for n in our_namespaces():
        pid = int(_NAME.match(n).group(1))
        if not _pid_alive(pid):
            remove_namespace(n)
            gone.append(n)
    return gone


@dataclass
class Host:
    """One host of the swarm: its namespace, its link's two ends and addresses."""

    name: str  # "gs", "v3"
    index: int  # K of 10.77.K.0/24
    netns: str
    router_if: str  # the link's end in the router namespace

    @property
    def address(self) -> str:
        return f"10.77.{self.index}.2"

    @property
    def router_address(self) -> str:
        return f"10.77.{self.index}.1"


@dataclass
class Topology:
    """The namespaces and links of one run. `create()` builds them; `destroy()` removes every one of them."""

    run_id: int  # the launcher's pid
    vehicles: list[int]  # MAVLink system ids
    rate_kbit: dict[str, float] = field(default_factory=dict)  # host -> tbf rate on both ends of its link
    hosts: dict[str, Host] = field(default_factory=dict)
    created: list[str] = field(default_factory=list)

    def ns(self, host: str) -> str:
        return f"{PREFIX}{self.run_id}-{host}"

    @property
    def router_ns(self) -> str:
        return self.ns("r")

    @property
    def world_ns(self) -> str:
        return self.ns("w")

    def create(self) -> "Topology":
        for sysid in self.vehicles:
            if not 1 <= sysid <= 254:
                raise NetnsError(f"vehicle system id {sysid} does not fit the 10.77.K.0/24 plan (1..254)")
        try:
            for name in ("r", "w"):
                self._add_ns(self.ns(name))
            for name, k in [("gs", 0), *[(f"v{s}", s) for s in self.vehicles]]:
                h = Host(name, k, self.ns(name), f"sb-{name}")
                self._add_ns(h.netns)
                # both ends are created straight inside their namespaces: no name ever exists in the launcher's one
                ip("link", "add", UPLINK, "netns", h.netns, "type", "veth", "peer", "name", h.router_if,
                   "netns", self.router_ns)
                ip("-n", h.netns, "addr", "add", f"{h.address}/24", "dev", UPLINK)
                ip("-n", self.router_ns, "addr", "add", f"{h.router_address}/24", "dev", h.router_if)
                ip("-n", h.netns, "link", "set", UPLINK, "up")
                ip("-n", self.router_ns, "link", "set", h.router_if, "up")
                rate = self.rate_kbit.get(name)
                if rate:
                    for ns_, dev in ((h.netns, UPLINK), (self.router_ns, h.router_if)):
                        tc("-n", ns_, "qdisc", "add", "dev", dev, "root", "tbf", "rate", f"{rate:g}kbit",
                           "burst", "32kbit", "latency", "400ms")
                self.hosts[name] = h
        except BaseException:
            self.destroy()
            raise
        return self

    def _add_ns(self, name: str) -> None:
        ip("netns", "add", name)
        self.created.append(name)
        ip("-n", name, "link", "set", "lo", "up")  # the vehicle's MAVLink link and local routers use loopback

    def link(self, host: str, up: bool) -> None:
        """Take a host's link down (its cable cut, its radio out of range) or back up: its end in its namespace."""
        h = self.hosts[host]
        ip("-n", h.netns, "link", "set", UPLINK, "up" if up else "down")

    def exec_argv(self, host: str, argv: list[str]) -> list[str]:
        """argv run inside a host's namespace (`ip netns exec` execs, so the pid and PR_SET_PDEATHSIG stay)."""
        return ["ip", "netns", "exec", self.ns(host) if host in ("r", "w") else self.hosts[host].netns, *argv]

    def destroy(self) -> None:
        for name in reversed(self.created):
            remove_namespace(name)
        self.created.clear()

    def describe(self) -> dict:
        return {"router_ns": self.router_ns, "world_ns": self.world_ns,
                "hosts": {n: {"netns": h.netns, "address": h.address, "router_address": h.router_address,
                              "router_if": h.router_if} for n, h in self.hosts.items()}}


# ---- the reaper: removes a run's namespaces when its launcher dies without doing it ------------------------------
def start_reaper(run_id: int) -> subprocess.Popen:
    """A process that waits for the launcher (`run_id`) to die and then removes its namespaces and what runs in them.

    It is deliberately *not* tied to the launcher's life (no PR_SET_PDEATHSIG, its own session), so a SIGKILL of the
    launcher still leaves someone to clean up. The launcher holds the write end of a pipe; EOF means it is gone."""
    r, w = os.pipe()
    proc = subprocess.Popen([sys.executable, "-m", "swarm_bridge.sitl.netns", "reap", "--run-id", str(run_id),
                             "--fd", str(r)], pass_fds=(r,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    os.close(r)
    proc._sb_pipe = w  # type: ignore[attr-defined]  # kept open for the launcher's whole life
    return proc


def stop_reaper(proc: subprocess.Popen) -> None:
    """The launcher cleaned up itself: close the pipe, and the reaper finds nothing left and exits."""
    with contextlib.suppress(OSError):
        os.close(proc._sb_pipe)  # type: ignore[attr-defined]
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def _reap(run_id: int, fd: int) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C goes to the launcher; we outlive it
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    while True:
        try:
            if not os.read(fd, 1):
                break
        except InterruptedError:
            continue
        except OSError:
            break
    mine = [n for n in our_namespaces() if _NAME.match(n).group(1) == str(run_id)]
    # the host namespaces first: their agents and the emulator stop before the router goes
    for n in sorted(mine, key=lambda n: n.endswith("-r")):
        remove_namespace(n)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m swarm_bridge.sitl.netns", description="swarm-sitl's namespace helpers")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("reap", help="wait for a launcher to exit, then remove its namespaces")
    r.add_argument("--run-id", type=int, required=True)
    r.add_argument("--fd", type=int, required=True)
    sub.add_parser("list", help="print the namespaces of every run that still exist")
    sub.add_parser("sweep", help="remove the namespaces of runs whose launcher is gone")
    a = p.parse_args(argv)
    if a.cmd == "reap":
        return _reap(a.run_id, a.fd)
    if a.cmd == "list":
        print("\n".join(our_namespaces()))
        return 0
    print("\n".join(sweep_dead_runs()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

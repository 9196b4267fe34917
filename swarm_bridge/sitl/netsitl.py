"""`swarm-sitl --hosts netns`: the same episodes, with every vehicle and the ground station on a host of its own.

This module owns the launcher's side of a swarm across hosts (docs/network.md): the `--net-config` TOML
(`NetConfig`), the Zenoh layout (one router per swarm, or one per host as well; agents as clients or peers, explicit
endpoints, no scouting), the impairment relay's links, the scheduled failures (`[[net.fault]]`: a host's link cut,
the router killed and restarted, the ground station's host gone) and the supervision of the router. The topology
itself is `swarm_bridge.sitl.netns`, the relay `swarm_bridge.sitl.impair`, the emulator's per-host sockets
`swarm_bridge.sitl.netemu`; the episode loop is the unchanged `SitlRun`, through its hooks.

Where each process runs:

| process | namespace | talks over |
|---|---|---|
| emulator (the world's physics, the truth log) | `w` (no link) | one UDP socket in each vehicle namespace's loopback |
| agent K | `vK` | MAVLink on `vK`'s loopback; Zenoh over `vK`'s link |
| ground station (the launcher's own Zenoh session) | `gs` | Zenoh over `gs`'s link |
| Zenoh router, impairment relay | `r` | the relay on each link's router address, the router on `r`'s loopback |
| a host's own router (`routers = "host"`) | that host's | the host's agent on loopback, the swarm router over the link |
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sim.config_schema import ConfigError, read_toml
from swarm_bridge.sitl.ground_station import GroundStation
from swarm_bridge.sitl.impair import Impairment, ImpairmentError, LinkSpec
from swarm_bridge.sitl.launcher import PY, SitlOptions, SitlRun
from swarm_bridge.sitl.netns import (ROUTER_PORT, NetnsError, Topology, check_can_run, in_netns, start_reaper,
                                     stop_reaper, sweep_dead_runs)
from swarm_bridge.sitl.procs import Child, ChildGroup
from swarm_bridge.sitl.truthlog import TruthLog

FAULT_KINDS = ("cut", "router_restart", "gs_down")
LINK_KEYS = ("loss", "delay_ms", "jitter_ms", "reorder", "loss_on", "rate_kbit")
HOST_ROUTER = "tcp/127.0.0.1:7447"  # a host's own router, on that host's loopback (routers = "host")
# UDP has no connection to lose: a session whose peer vanished (a router killed, a link cut) ends only when its
# lease runs out. Zenoh's 10 s default would keep a swarm on a dead router for 10 s; 3 s, with keep-alives every
# 0.75 s, still rides out the longest burst of loss the relay makes at 50 % (docs/network.md)
LEASE_MS = 3000
RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


class NetConfigError(ConfigError):
    """A --net-config that cannot be used; one line naming the file, the key and what is wrong."""


@dataclass
class LinkConfig:
    impairment: Impairment = field(default_factory=Impairment)
    rate_kbit: float = 0.0  # 0: unlimited; else a tbf qdisc on both ends of the veth


@dataclass
class Fault:
    """One scheduled failure: from episode step `at_step` (vehicle time) for `for_s` wall seconds."""

    kind: str
    at_step: int
    for_s: float
    host: str | None = None  # the cut host ("v3"); the others name their own
    episode: int = 0


@dataclass
class NetConfig:
    routers: str = "swarm"  # "swarm": one Zenoh router in the router namespace; "host": one per host as well
    agent_mode: str = "client"  # the agents' (and the ground station's) Zenoh mode
    impair_from: str = "start"  # "start": impaired from the first datagram; "mission": clean until the mission starts
    seed: int = 0
    link: LinkConfig = field(default_factory=LinkConfig)
    links: dict[str, LinkConfig] = field(default_factory=dict)
    faults: list[Fault] = field(default_factory=list)

    def link_of(self, host: str) -> LinkConfig:
        return self.links.get(host, self.link)

    @staticmethod
    def load(path: Path) -> "NetConfig":
        try:
            doc = read_toml(path, "no such net config file")
        except ConfigError as exc:  # the one error type of a bad --net-config
            raise NetConfigError(str(exc)) from None
        return NetConfig.from_dict(doc, str(path))

    @staticmethod
    def from_dict(doc: dict, where: str = "net config") -> "NetConfig":
        def unknown(d: dict, known: tuple[str, ...], at: str) -> None:
            extra = sorted(set(d) - set(known))
            if extra:
                raise NetConfigError(f"{where}: unknown key {at}{extra[0]} (known: {', '.join(known)})")

        unknown(doc, ("net",), "")
        net = doc.get("net", {})
        unknown(net, ("routers", "agent_mode", "impair_from", "seed", "link", "links", "fault"), "net.")
        cfg = NetConfig(routers=net.get("routers", "swarm"), agent_mode=net.get("agent_mode", "client"),
                        impair_from=net.get("impair_from", "start"), seed=net.get("seed", 0))
        for key, allowed in (("routers", ("swarm", "host")), ("agent_mode", ("client", "peer")),
                             ("impair_from", ("start", "mission"))):
            if getattr(cfg, key) not in allowed:
                raise NetConfigError(f"{where}: net.{key} must be one of {', '.join(allowed)}, got {getattr(cfg, key)!r}")
        if not isinstance(cfg.seed, int) or isinstance(cfg.seed, bool):
            raise NetConfigError(f"{where}: net.seed must be an integer, got {cfg.seed!r}")

        def link(d: dict, at: str, base: LinkConfig) -> LinkConfig:
            if not isinstance(d, dict):
                raise NetConfigError(f"{where}: {at} must be a table")
            unknown(d, LINK_KEYS, at + ".")
            merged = {**asdict(base.impairment), "rate_kbit": base.rate_kbit, **d}
            try:
                imp = Impairment(**{k: merged[k] for k in ("loss", "delay_ms", "jitter_ms", "reorder", "loss_on")}).validate(
                    f"{where}: {at}")
            except ImpairmentError as exc:
                raise NetConfigError(str(exc)) from None
            rate = merged["rate_kbit"]
            if not (isinstance(rate, (int, float)) and math.isfinite(rate) and 0 <= rate <= 10_000_000):
                raise NetConfigError(f"{where}: {at}.rate_kbit must be in [0, 1e7] (0: unlimited), got {rate!r}")
            return LinkConfig(imp, float(rate))

        cfg.link = link(net.get("link", {}), "net.link", LinkConfig())
        for host, d in net.get("links", {}).items():
            cfg.links[host] = link(d, f"net.links.{host}", cfg.link)
        for k, d in enumerate(net.get("fault", [])):
            at = f"net.fault[{k}]"
            unknown(d, ("kind", "host", "at_step", "for_s", "episode"), at + ".")
            kind = d.get("kind")
            if kind not in FAULT_KINDS:
                raise NetConfigError(f"{where}: {at}.kind must be one of {', '.join(FAULT_KINDS)}, got {kind!r}")
            at_step, for_s, ep = d.get("at_step"), d.get("for_s", 5.0), d.get("episode", 0)
            if not isinstance(at_step, int) or at_step < 1:
                raise NetConfigError(f"{where}: {at}.at_step must be an integer >= 1 (episode steps), got {at_step!r}")
            if not (isinstance(for_s, (int, float)) and math.isfinite(for_s) and 0 <= for_s <= 600):
                raise NetConfigError(f"{where}: {at}.for_s must be in [0, 600] wall seconds, got {for_s!r}")
            if not isinstance(ep, int) or ep < 0:
                raise NetConfigError(f"{where}: {at}.episode must be an integer >= 0, got {ep!r}")
            host = d.get("host")
            if kind == "cut" and not isinstance(host, str):
                raise NetConfigError(f"{where}: {at}: a cut names its host (host = \"v2\")")
            if kind != "cut" and host is not None:
                raise NetConfigError(f"{where}: {at}: only a cut names a host")
            cfg.faults.append(Fault(kind, at_step, float(for_s), host, ep))
        return cfg

    def check_hosts(self, hosts: list[str], episodes: int) -> None:
        """Links and faults may only name hosts the world has, and faults only episodes that are flown."""
        for h in self.links:
            if h not in hosts:
                raise NetConfigError(f"net.links.{h}: no such host (this world's: {', '.join(hosts)})")
        for f in self.faults:
            if f.host is not None and f.host not in hosts:
                raise NetConfigError(f"net.fault {f.kind}: no such host {f.host!r} (this world's: {', '.join(hosts)})")
            if f.host == "gs":
                raise NetConfigError("net.fault cut: the ground station's host is cut with kind = \"gs_down\"")
            if f.episode >= episodes:
                raise NetConfigError(f"net.fault {f.kind}: episode {f.episode}, but only {episodes} are flown")

    def to_dict(self) -> dict:
        return {"routers": self.routers, "agent_mode": self.agent_mode, "impair_from": self.impair_from,
                "seed": self.seed, "link": {**asdict(self.link.impairment), "rate_kbit": self.link.rate_kbit},
                "links": {h: {**asdict(lc.impairment), "rate_kbit": lc.rate_kbit} for h, lc in self.links.items()},
                "faults": [asdict(f) for f in self.faults]}


def _wait_ready(child: Child, what: str, timeout_s: float = 60.0) -> dict:
    """The child's ready line (Child.wait_ready); NetnsError with its log when it does not come."""
    info = child.wait_ready(timeout_s)
    if info is None:
        raise NetnsError(f"{what} did not become ready: {child.log_tail()}")
    return info


class NetSitlRun(SitlRun):
    """SitlRun with every vehicle and the ground station in a network namespace of its own (see the module doc)."""

    def __init__(self, opts: SitlOptions):
        check_can_run()
        if opts.zenoh_config is not None:
            raise NetConfigError("--hosts netns makes its own Zenoh configs (client/peer, explicit endpoints); "
                                 "--zenoh-config (TLS) is not combined with it yet")
        self.net = NetConfig.load(opts.net_config) if opts.net_config is not None else NetConfig()
        super().__init__(opts)
        self.vehicle_ids = list(range(1, 2 + self.world.followers))  # the emulator's system ids: 1 leader, 2.. followers
        self.net.check_hosts(["gs", *[f"v{i}" for i in self.vehicle_ids]], opts.episodes)
        self.topo = Topology(os.getpid(), self.vehicle_ids,
                             rate_kbit={h: self.net.link_of(h).rate_kbit for h in
                                        ["gs", *[f"v{i}" for i in self.vehicle_ids]] if self.net.link_of(h).rate_kbit})
        self.infra = ChildGroup()  # router(s) and relay: they live for the whole run, not one episode
        self.router: Child | None = None
        self.relay: Child | None = None
        self.router_starts = 0
        self.router_down_until: float | None = None  # wall: a router_restart fault keeps it down until then
        self.fault_log: list[dict] = []
        self._active: list[dict] = []
        self._relay_totals: dict[str, int] = {"seen": 0, "dropped": 0}
        self._episode_net: dict[int, dict] = {}
        self._tmp: tempfile.TemporaryDirectory | None = None
        self.hub = "netns"

    # ---- the run ----------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        swept = sweep_dead_runs()
        if swept:
            self.say(f"removed {len(swept)} namespace(s) left by launchers that are gone: {', '.join(swept)}")
        reaper = start_reaper(os.getpid())
        self._tmp = tempfile.TemporaryDirectory(prefix="swarm-sitl-net-")
        try:
            try:
                self.topo.create()
                self._start_infra()
            except NetnsError as exc:
                print(f"swarm-sitl: {exc}", file=sys.stderr)
                raise SystemExit(2) from None
            self.say(f"hosts: {len(self.topo.hosts)} namespaces ({', '.join(h.netns for h in self.topo.hosts.values())})"
                     f", router {self.topo.router_ns}, routers per {self.net.routers}, agents as {self.net.agent_mode}s, "
                     f"link {asdict(self.net.link.impairment)}")
            (self.o.out).mkdir(parents=True, exist_ok=True)
            # atomically: whoever watches the run (the tests, a cleanup) reads the whole topology or none of it
            tmp = self.o.out / "netns.json.tmp"
            tmp.write_text(json.dumps(self._describe(), indent=2))
            tmp.replace(self.o.out / "netns.json")
            with in_netns(self.topo.hosts["gs"].netns):  # the ground station's Zenoh session opens on its host
                return super().run()
        finally:
            self.children.stop()
            self.infra.stop()
            self.topo.destroy()
            stop_reaper(reaper)
            self._tmp.cleanup()

    def _describe(self) -> dict:
        return {"run_id": self.topo.run_id, "launcher_pid": os.getpid(), **self.topo.describe(),
                "router_pid": self.router.pid if self.router else None,
                "relay_pid": self.relay.pid if self.relay else None, "config": self.net.to_dict()}

    def _path(self, name: str) -> Path:
        return Path(self._tmp.name) / name

    def _router_endpoint(self, host: str) -> str:
        """Where a host's Zenoh traffic leaves it: the relay on its link's router address."""
        return f"udp/{self.topo.hosts[host].router_address}:{ROUTER_PORT}"

    def _start_infra(self) -> None:
        log = self.o.out / "net"
        log.mkdir(parents=True, exist_ok=True)
        self._start_router()
        if self.net.routers == "host":
            for host in self.topo.hosts:
                c = self.infra.start(f"router-{host}", self.topo.exec_argv(
                    host, [PY, "-m", "swarm_bridge.sitl.router", "--listen", HOST_ROUTER, "--connect",
                           self._router_endpoint(host)]), log / f"router-{host}.log", stdout_pipe=True)
                _wait_ready(c, f"the Zenoh router of host {host}")
        specs = [LinkSpec(host, (h.router_address, ROUTER_PORT), ("127.0.0.1", ROUTER_PORT),
                          self.net.link_of(host).impairment, seed=self.net.seed * 1000 + h.index)
                 for host, h in self.topo.hosts.items()]
        self._path("links.json").write_text(json.dumps([s.to_json() for s in specs]))
        argv = [PY, "-m", "swarm_bridge.sitl.impair", "--spec", str(self._path("links.json")),
                "--time-scale", repr(1.0 / self.o.speed), "--stats", str(log / "relay_stats.json")]
        if self.net.impair_from == "mission":
            argv.append("--disabled")
        self.relay = self.infra.start("relay", self.topo.exec_argv("r", argv), log / "relay.log", stdout_pipe=True)
        _wait_ready(self.relay, "the impairment relay")
        for host in self.topo.hosts:
            self._path(f"{host}.json5").write_text(json.dumps(self._client_config(host)))

    def _start_router(self) -> None:
        self.router = self.infra.start("router", self.topo.exec_argv(
            "r", [PY, "-m", "swarm_bridge.sitl.router", "--listen", f"udp/127.0.0.1:{ROUTER_PORT}"]),
            self.o.out / "net" / f"router{self.router_starts}.log", stdout_pipe=True)
        self.router_starts += 1
        if self.router_starts == 1:
            _wait_ready(self.router, "the swarm's Zenoh router")

    def _client_config(self, host: str) -> dict:
        """The Zenoh config of one host's session (agent or ground station): explicit endpoint, no scouting."""
        endpoint = HOST_ROUTER if self.net.routers == "host" else self._router_endpoint(host)
        return {"mode": self.net.agent_mode,
                "connect": {"endpoints": [endpoint],
                            # wait for the router for ever, and come back to it after it restarts
                            "timeout_ms": -1, "exit_on_failure": False, "retry": RETRY},
                "listen": {"endpoints": []},  # a peer listens nowhere: its only way out is the router
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                "transport": {"link": {"tx": {"lease": LEASE_MS}}}}

    # ---- SitlRun's hooks --------------------------------------------------------------------------------------
    def _open_ground_station(self) -> GroundStation:
        return GroundStation("sitl", config_file=self._path("gs.json5"))

    def _emulator_argv(self, argv: list[str]) -> list[str]:
        assert argv[1:3] == ["-m", "sim.emulator.cli"]
        wrap = [PY, "-m", "swarm_bridge.sitl.netemu"]
        for i in self.vehicle_ids:
            wrap += ["--netns", f"{i}={self.topo.hosts[f'v{i}'].netns}"]
        return self.topo.exec_argv("w", [*wrap, "--", *argv[3:]])

    def _agent_bus_argv(self, v: dict) -> list[str]:
        return ["--zenoh-config", str(self._path(f"v{v['sysid']}.json5"))]

    def _agent_argv(self, v: dict, argv: list[str]) -> list[str]:
        return self.topo.exec_argv(f"v{v['sysid']}", argv)

    def _flight_event(self, event: str, index: int, truth: TruthLog) -> None:
        if event == "mission":
            self._episode_net[index] = {"relay_at_mission": self._relay_counts()}
            if self.net.impair_from == "mission":
                self.relay.proc.send_signal(signal.SIGUSR1)
            return
        now = time.monotonic()
        steps = len(truth.steps)
        if event == "step":
            for f in self.net.faults:
                if f.episode == index and steps >= f.at_step and not any(a["fault"] is f for a in self._active) \
                        and not any(d["fault_id"] == id(f) for d in self.fault_log):
                    self._begin(f, steps, now)
        for a in list(self._active):
            if event == "end" or now >= a["until"]:
                self._restore(a, steps, now)
        self._supervise_router(now)
        if event == "end":
            for rec in self.fault_log:
                if rec["episode"] == index:
                    rec["heard_after_restore"] = {str(i): (self.gs.status.get(i, {}).get("t_ms") or -1) >
                                                  rec["status_t_ms_at_restore"].get(str(i), -1)
                                                  for i in self.vehicle_ids}
            if self.net.impair_from == "mission":
                self.relay.proc.send_signal(signal.SIGUSR2)
            at = self._episode_net.setdefault(index, {}).pop("relay_at_mission", None)
            end = self._relay_counts()
            if at is not None:
                self._episode_net[index]["relay"] = {k: end[k] - at[k] for k in end}

    def _begin(self, f: Fault, steps: int, now: float) -> None:
        rec = {"fault_id": id(f), "kind": f.kind, "host": f.host, "episode": f.episode, "at_step": f.at_step,
               "began_step": steps, "for_s": f.for_s}
        if f.kind == "cut":
            self.topo.link(f.host, up=False)
        elif f.kind == "gs_down":
            self.topo.link("gs", up=False)
        else:  # the router process dies at once (SIGKILL: no goodbye to its clients) and stays down for for_s
            self.router.stop(signal.SIGKILL)
            self.router_down_until = now + f.for_s
        self.say(f"fault: {f.kind}{' ' + f.host if f.host else ''} at step {steps} for {f.for_s:g} s")
        self._active.append({"fault": f, "rec": rec, "until": now + f.for_s, "t0": now})

    def _restore(self, a: dict, steps: int, now: float) -> None:
        f, rec = a["fault"], a["rec"]
        if f.kind == "cut":
            self.topo.link(f.host, up=True)
        elif f.kind == "gs_down":
            self.topo.link("gs", up=True)
        else:
            self.router_down_until = None  # the supervisor starts it again below
        rec.update(restored_step=steps, down_wall_s=round(now - a["t0"], 2),
                   status_t_ms_at_restore={str(i): self.gs.status.get(i, {}).get("t_ms") or -1
                                           for i in self.vehicle_ids})
        self.say(f"fault: {f.kind} restored at step {steps}")
        self._active.remove(a)
        self.fault_log.append(rec)

    def _supervise_router(self, now: float) -> None:
        """A dead swarm router is started again (as systemd would), unless a fault keeps it down for now."""
        if self.router is not None and not self.router.alive() and self.router_down_until is None:
            self.say(f"the swarm's Zenoh router is down (exit {self.router.proc.returncode}); starting it again")
            if self.router in self.infra.children:
                self.infra.children.remove(self.router)
            self._start_router()

    def _relay_counts(self) -> dict[str, int]:
        try:
            doc = json.loads((self.o.out / "net" / "relay_stats.json").read_text())
        except (OSError, ValueError):
            return {"seen": 0, "dropped": 0, "reordered": 0}
        out = {"seen": 0, "dropped": 0, "reordered": 0}
        for link in doc["links"].values():
            for d in ("to_router", "to_host"):
                for k in out:
                    out[k] += link[d][k]
        return out

    def _episode_extra(self, index: int) -> dict[str, Any]:
        return {"net": {**self._episode_net.get(index, {}),
                        "faults": [{k: v for k, v in r.items() if k != "fault_id"} for r in self.fault_log
                                   if r["episode"] == index]}}

    def _summary_extra(self) -> dict[str, Any]:
        try:
            relay = json.loads((self.o.out / "net" / "relay_stats.json").read_text())
        except (OSError, ValueError):
            relay = None
        return {"hosts": "netns", "net": {**self._describe(), "router_starts": self.router_starts, "relay": relay}}

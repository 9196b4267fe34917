"""`swarm-agent`: one vehicle's onboard agent from the command line.

    swarm-agent --id 1 --role leader --connect udpin:0.0.0.0:14540 --policy policies/pretrained/acmasac \
                --keys keys/alpha --zenoh-listen tcp/127.0.0.1:7447 --zenoh-connect tcp/127.0.0.1:7448

Bus samples are signed with this vehicle's key from --keys (a swarm-keys directory) and teammates' are verified
against its roster; --insecure-bus flies without (tests and benchmarks of the unsigned path only).

Runs until SIGINT / SIGTERM (asking for hold first if it was flying), then exits 0; a start-up error exits 2 with a
message that says what is wrong."""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import signal
import sys

from sim.policy_manifest import ManifestError
from swarm_bridge.agent import Agent, AgentConfig
from swarm_bridge.bus import BusConfigError
from swarm_bridge.config import ConfigError, load_agent_config
from swarm_bridge.keys import KeyDirError, load_roster
from swarm_bridge.link import LinkError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-agent", description=__doc__.split("\n\n")[0])
    p.add_argument("--id", type=int, required=True, help="this vehicle's id on the bus")
    p.add_argument("--role", choices=("leader", "follower"), required=True)
    p.add_argument("--connect", required=True, help="MAVLink URL: udpin:0.0.0.0:14540, udpout:HOST:PORT, tcp:HOST:PORT, "
                                                    "serial:/dev/ttyUSB0:57600")
    p.add_argument("--policy", required=True, help="exported policy folder (manifest.json, leader.onnx, follower.onnx)")
    p.add_argument("--swarm", default=None, help="swarm name: the Zenoh key prefix swarm/<name>/ (default: the "
                                                  "roster's, or 'default' with --insecure-bus)")
    p.add_argument("--keys", default=None, metavar="DIR", help="swarm key directory (swarm-keys): roster.json and "
                                                              "this vehicle's uav<ID>.key")
    p.add_argument("--insecure-bus", action="store_true", help="no --keys: publish unsigned, accept unsigned (unsafe)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 config (TLS, mutual TLS, "
                                                                         "access control) instead of the built-in peers")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--zenoh-multicast", action="store_true", help="enable Zenoh multicast scouting (off by default)")
    p.add_argument("--config", help="TOML file with an [agent] table (configs/swarm/agent.toml); flags override it")
    p.add_argument("--rate-hz", type=float, default=None, help="control ticks per second of vehicle time (default 10)")
    p.add_argument("--setpoint", choices=("velocity", "acceleration"), default=None,
                   help="velocity + yaw rate (type_mask 1479, default) or acceleration + yaw rate (1087)")
    p.add_argument("--tracking-tau", type=float, default=None, metavar="S",
                   help="the vehicle's velocity-loop time constant, s, that velocity setpoints compensate (default 0: none)")
    p.add_argument("--altitude", type=float, default=None, help="takeoff altitude above home, m (default: the FC's)")
    p.add_argument("--on-end", choices=("hold", "land"), default=None, help="what to do when the mission ends")
    p.add_argument("--stale-s", type=float, default=None, help="mask a teammate older than this (vehicle time)")
    p.add_argument("--leader-lost-s", type=float, default=None, help="follower holds without its leader this long")
    p.add_argument("--link-timeout-s", type=float, default=None, help="flight controller silent this long (wall): link lost")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system id to fly (default: the first autopilot heard)")
    p.add_argument("--compid", type=int, default=1, help="MAVLink component id of the autopilot (default 1)")
    p.add_argument("--fc-address", default=None, metavar="HOST:PORT",
                   help="udpin: the flight controller's address; datagrams from any other are dropped "
                        "(default: the address of the first autopilot heartbeat)")
    p.add_argument("--swarm-size", type=int, default=None, help="vehicles in the swarm (checked against the policy)")
    p.add_argument("--signing-key", default=None, help="MAVLink 2 signing key file (32 bytes, 64 hex or a passphrase)")
    p.add_argument("--allow-unsigned", action="store_true", help="with --signing-key, accept unsigned frames")
    p.add_argument("--safety", choices=("on", "off"), default=None,
                   help="the separation filter between the policy and the setpoints (default: [safety].enabled, on)")
    p.add_argument("--stats-out", default=None, help="on exit, write control-loop timing (latency, tick intervals) as JSON")
    p.add_argument("--log-level", default="INFO")
    return p


def config_from_args(a: argparse.Namespace) -> AgentConfig:
    kw = load_agent_config(a.config) if a.config else {}
    swarm = a.swarm
    if a.keys and swarm is None and "swarm" not in kw:
        swarm = load_roster(a.keys).swarm
    flags = {"swarm": swarm, "rate_hz": a.rate_hz, "setpoint": a.setpoint, "tracking_tau": a.tracking_tau,
             "altitude": a.altitude, "on_end": a.on_end,
             "stale_s": a.stale_s, "leader_lost_s": a.leader_lost_s, "link_timeout_s": a.link_timeout_s}
    kw.update({k: v for k, v in flags.items() if v is not None})
    if a.safety is not None:
        kw["safety_enabled"] = a.safety == "on"
    return AgentConfig(uav_id=a.id, role=a.role, connect=a.connect, policy=a.policy, zenoh_listen=a.zenoh_listen,
                       zenoh_connect=a.zenoh_connect, zenoh_multicast=a.zenoh_multicast, target_system=a.sysid,
                       signing_key=a.signing_key, allow_unsigned=a.allow_unsigned, swarm_size=a.swarm_size,
                       keys=a.keys, zenoh_config=a.zenoh_config, target_component=a.compid, fc_address=a.fc_address,
                       **kw)


async def _serve(agent: Agent) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, agent.request_stop)
    await agent.run()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.allow_unsigned and not args.signing_key:
        print("swarm-agent: --allow-unsigned needs --signing-key", file=sys.stderr)
        return 2
    if not args.keys and not args.insecure_bus:
        print("swarm-agent: no --keys DIR: bus samples must be signed (make a key directory with swarm-keys), "
              "or pass --insecure-bus to fly without", file=sys.stderr)
        return 2
    if args.keys and args.insecure_bus:
        print("swarm-agent: --keys and --insecure-bus contradict each other", file=sys.stderr)
        return 2
    try:
        agent = Agent(config_from_args(args))
    except (ConfigError, ManifestError, LinkError, KeyDirError, BusConfigError, ValueError, OSError) as exc:
        print(f"swarm-agent: {exc}", file=sys.stderr)
        return 2
    # The loaded policy, keys and config live as long as the process: move them out of the collector's view, and
    # collect the young generation less often, so that a full collection does not land inside a control tick.
    gc.freeze()
    gc.set_threshold(20_000, 50, 1000)
    try:
        asyncio.run(_serve(agent))
    except BusConfigError as exc:  # a config file Zenoh refuses, a certificate that does not load
        print(f"swarm-agent: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # e.g. a Zenoh endpoint already taken
        print(f"swarm-agent: {exc}", file=sys.stderr)
        return 1
    if args.stats_out:
        write_stats(agent, args.stats_out)
    return 1 if any(to == "failed" for _, _, to, _ in agent.transitions) else 0


def write_stats(agent: Agent, path: str) -> None:
    """Raw timing samples of the control loop (seconds), for benchmarks/agent_loop.py."""
    import json

    with open(path, "w") as f:
        json.dump({"id": agent.cfg.uav_id, "rate_hz": agent.cfg.rate_hz, "latency_s": list(agent.latency_s),
                   "tick_wall_s": list(agent.tick_wall), "policy_ticks": agent.policy_ticks,
                   "transitions": agent.transitions}, f)


if __name__ == "__main__":
    sys.exit(main())

"""A Zenoh router in a Python process: `python -m swarm_bridge.sitl.router --listen udp/127.0.0.1:7447 [--connect EP]`.

zenohd is not part of the install; the eclipse-zenoh package opens a session in `router` mode, which routes
between every session connected to it exactly as zenohd does (docs/network.md). Multicast and gossip scouting
are off: a router only knows the endpoints it is told. It prints one JSON line `{"event": "ready", ...}` once
listening and runs until SIGTERM or SIGINT."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import zenoh


def router_config(listen: list[str], connect: list[str]) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("router"))
    cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    # a router that connects to another keeps retrying for ever: the other one may restart
    cfg.insert_json5("connect/timeout_ms", "-1")
    cfg.insert_json5("connect/exit_on_failure", "false")
    cfg.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 1000,
                                                  "period_increase_factor": 2}))
    cfg.insert_json5("transport/link/tx/lease", "3000")  # as the clients' (swarm_bridge.sitl.netsitl.LEASE_MS)
    return cfg


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m swarm_bridge.sitl.router", description=__doc__)
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    a = p.parse_args(argv)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    try:
        session = zenoh.open(router_config(a.listen, a.connect))
    except Exception as exc:  # an endpoint taken: one line, not a Rust trace
        print(f"router: Zenoh did not open: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    print(json.dumps({"event": "ready", "zid": str(session.zid()), "listen": a.listen, "connect": a.connect}),
          flush=True)
    while not done.wait(0.5):
        pass
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

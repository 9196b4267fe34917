"""Control-loop timing of the onboard agent: from the LOCAL_POSITION_NED that triggers a tick arriving to the
SET_POSITION_TARGET_LOCAL_NED leaving (observation, bus publish, ONNX inference, conversion, send), p50 / p99, and
the jitter of the tick period, for a 6-vehicle swarm at 10 Hz and 50 Hz of vehicle time.

    .venv/bin/python benchmarks/agent_loop.py [--vehicles 6] [--duration 15] [--rates 10 50]

Real processes: the emulator (speed 1, so vehicle time is wall time) and one swarm-agent per vehicle, Zenoh on
127.0.0.1. Latency is measured inside each agent from just before the read of the state message (so parsing is
included; the kernel's queueing before the loop wakes is not). Last line: JSON with p50_ms / p99_ms of the 10 Hz,
6-vehicle case, plus every case."""

from __future__ import annotations

import argparse
import json
import select
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from swarm_bridge.bus import GroundStation
from swarm_bridge.launcher import free_tcp_port
from swarm_bridge.payload import Mission
from swarm_bridge.procs import ChildGroup

POLICY = Path(__file__).resolve().parent.parent / "tests" / "data" / "policy_smoke"


def run_case(vehicles: int, rate_hz: float, duration_s: float, policy: str, workdir: Path) -> dict:
    kids = ChildGroup()
    hub = f"tcp/127.0.0.1:{free_tcp_port()}"
    gs = GroundStation(f"bench{int(rate_hz)}", listen=[hub])
    try:
        telemetry = max(rate_hz, 20.0)
        emu = kids.start("emulator", [sys.executable, "-m", "sim.emulator.cli", "--world", "world5", "--vehicles",
                                      str(vehicles), "--speed", "1", "--bind-base", "0", "--send-base", "-1",
                                      "--telemetry-hz", str(telemetry), "--altitude-base", "5", "--altitude-step", "1"],
                         workdir / f"emu{rate_hz:g}.log", stdout_pipe=True)
        select.select([emu.proc.stdout], [], [], 60)
        info = json.loads(emu.proc.stdout.readline())
        stats = []
        for v in info["vehicles"]:
            path = workdir / f"stats_{rate_hz:g}_{v['sysid']}.json"
            stats.append(path)
            kids.start(f"agent{v['sysid']}", [
                sys.executable, "-m", "swarm_bridge.cli", "--id", str(v["sysid"]), "--role", v["role"],
                "--connect", f"udpout:127.0.0.1:{v['bind_port']}", "--policy", policy, "--swarm", gs.swarm,
                "--zenoh-listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--zenoh-connect", hub,
                "--altitude", str(v["altitude"]), "--rate-hz", str(rate_hz), "--stats-out", str(path),
                "--leader-lost-s", "600", "--stale-s", "600"],  # benchmark the loop, not the failsafes
                workdir / f"agent_{rate_hz:g}_{v['sysid']}.log")
        ids = [v["sysid"] for v in info["vehicles"]]
        deadline = time.monotonic() + 120
        while not all(gs.status.get(i, {}).get("state") == "ready" for i in ids):
            if time.monotonic() > deadline:
                raise RuntimeError(f"agents not ready: {gs.status}")
            time.sleep(0.1)
        gs.publish(Mission(1, "active", tuple(info["goal"])))
        time.sleep(duration_s)
        gs.publish(Mission(2, "end", tuple(info["goal"])))
        time.sleep(0.5)
    finally:
        kids.stop()
        gs.close()
    lat, intervals = [], []
    for path in stats:
        d = json.loads(path.read_text())
        lat += d["latency_s"][5:]  # the first ticks pay for onnxruntime's warm-up
        t = np.asarray(d["tick_wall_s"][5:])
        intervals += list(np.diff(t))
    lat_ms, iv_ms = np.asarray(lat) * 1e3, np.asarray(intervals) * 1e3
    period = 1000.0 / rate_hz
    dev = np.abs(iv_ms - period)
    return {"vehicles": vehicles, "rate_hz": rate_hz, "samples": int(lat_ms.size),
            "p50_ms": float(np.percentile(lat_ms, 50)), "p99_ms": float(np.percentile(lat_ms, 99)),
            "max_ms": float(lat_ms.max()), "period_ms": period, "interval_mean_ms": float(iv_ms.mean()),
            "jitter_std_ms": float(iv_ms.std()), "jitter_p99_ms": float(np.percentile(dev, 99))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--duration", type=float, default=15.0, help="seconds of policy flight per case")
    ap.add_argument("--rates", type=float, nargs="+", default=[10.0, 50.0])
    ap.add_argument("--policy", default=str(POLICY))
    a = ap.parse_args()
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        for hz in a.rates:
            c = run_case(a.vehicles, hz, a.duration, a.policy, Path(tmp))
            cases.append(c)
            print(f"{a.vehicles} vehicles @ {hz:g} Hz: state->setpoint p50 {c['p50_ms']:.2f} ms, p99 {c['p99_ms']:.2f} ms, "
                  f"max {c['max_ms']:.2f} ms ({c['samples']} ticks); period {c['interval_mean_ms']:.2f} ms "
                  f"(target {c['period_ms']:.1f}), jitter std {c['jitter_std_ms']:.2f} ms, p99 |dev| "
                  f"{c['jitter_p99_ms']:.2f} ms", flush=True)
    import os
    load = os.getloadavg()
    print(f"machine load average (1, 5, 15 min): {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    head = next((c for c in cases if c["rate_hz"] == 10.0), cases[0])
    print(json.dumps({"p50_ms": round(head["p50_ms"], 3), "p99_ms": round(head["p99_ms"], 3),
                      "vehicles": head["vehicles"], "rate_hz": head["rate_hz"], "bar_p99_ms": 5.0,
                      "passes": head["p99_ms"] < 5.0, "load_avg_1min": round(load[0], 2),
                      "cpus": os.cpu_count(), "cases": cases}))


if __name__ == "__main__":
    main()

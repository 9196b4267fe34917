"""Control-loop timing of the onboard agent: from the LOCAL_POSITION_NED that triggers a tick arriving to the
SET_POSITION_TARGET_LOCAL_NED leaving (observation, bus publish, ONNX inference, conversion, send), p50 / p99, and
the jitter of the tick period, for a 6-vehicle swarm at 10 Hz and 50 Hz of vehicle time, with every bus sample
signed and verified (Ed25519, swarm_bridge.auth) as it flies; `--unsigned-baseline` adds the same 10 Hz case on an
unsigned bus for comparison. Also measured on their own: what signing one sample and verifying one sample cost.

    .venv/bin/python benchmarks/agent_loop.py [--vehicles 6] [--duration 15] [--rates 10 50] [--repeats 3]
        [--unsigned-baseline] [--policy DIR]

Real processes: the emulator (speed 1, so vehicle time is wall time) and one swarm-agent per vehicle, Zenoh on
127.0.0.1. Latency is measured inside each agent from just before the read of the state message (so parsing is
included; the kernel's queueing before the loop wakes is not). An agent signs its observation right after the
setpoint has left (off the state -> setpoint path) and verifies teammates' samples on Zenoh's threads, so signing
shows in these figures only as competition for the CPU. On a machine with fewer cores than processes the tail is
set by who else wakes at the same instant (every vehicle's state arrives in the same emulator step), so it varies
from run to run: `--repeats N` flies the signed 10 Hz case N times and reports each run's p99 and the p99 of all
their ticks pooled. Last line: JSON with p50_ms / p99_ms of the signed 10 Hz, 6-vehicle case (pooled over the
repeats), the signing and verification costs, plus every case."""

from __future__ import annotations

import argparse
import json
import select
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from swarm_bridge.auth import BusAuth
from swarm_bridge.bus import obs_key, status_key
from swarm_bridge.keys import GROUND_ID, make_key_dir
from swarm_bridge.payload import Mission, ObsSample, encode_obs, encode_status
from swarm_bridge.sitl.ground_station import GroundStation
from swarm_bridge.ports import free_tcp_port
from swarm_bridge.sitl.procs import ChildGroup

POLICY = Path(__file__).resolve().parent.parent / "policies" / "pretrained" / "acmasac"  # what the README flies


def signing_costs(samples: int = 5000) -> dict:
    """Microseconds to sign and to verify (signature, roster, role, counter: the whole receive check) one observation
    sample (53 bytes) and one status (about 700 bytes), p50 / p99."""
    with tempfile.TemporaryDirectory() as tmp:
        make_key_dir(tmp, "cost", 2)
        sender, receiver = BusAuth.from_key_dir(tmp, 1), BusAuth.from_key_dir(tmp, 2)
        verifier = receiver.verifier(lambda: 0.0)
        obs = encode_obs(ObsSample(1, 0, 1, 0, np.arange(9, dtype=np.float32)))
        status = encode_status({"id": 1, "role": "leader", "state": "flying", "reason": "", "bus": {"dropped": {}},
                                "link": {f"counter{i}": i for i in range(20)}, "x": 1.0, "y": 2.0, "pad": "x" * 300})
        out = {}
        for name, key, payload, kind in (("obs", obs_key("cost", 1), obs, "obs"),
                                         ("status", status_key("cost", 1), status, "status")):
            sign, verify = [], []
            for _ in range(samples):
                t0 = time.perf_counter()
                data = sender.signer.seal(key, payload)
                t1 = time.perf_counter()
                verifier.open(key, data, kind, 1)
                t2 = time.perf_counter()
                sign.append(t1 - t0)
                verify.append(t2 - t1)
            us = lambda xs, q: round(float(np.percentile(np.asarray(xs) * 1e6, q)), 1)  # noqa: E731
            out[name] = {"bytes": len(data), "sign_p50_us": us(sign, 50), "sign_p99_us": us(sign, 99),
                         "verify_p50_us": us(verify, 50), "verify_p99_us": us(verify, 99)}
        return out


def run_case(vehicles: int, rate_hz: float, duration_s: float, policy: str, workdir: Path, signed: bool = True) -> dict:
    kids = ChildGroup()
    hub = f"tcp/127.0.0.1:{free_tcp_port()}"
    swarm = f"bench{int(rate_hz)}{'s' if signed else 'u'}"
    keys = workdir / f"keys_{swarm}"
    if signed:
        make_key_dir(keys, swarm, vehicles)
    gs = GroundStation(swarm, listen=[hub], auth=BusAuth.from_key_dir(keys, GROUND_ID) if signed else None)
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
            path = workdir / f"stats_{swarm}_{v['sysid']}.json"
            stats.append(path)
            kids.start(f"agent{v['sysid']}", [
                sys.executable, "-m", "swarm_bridge.cli", "--id", str(v["sysid"]), "--role", v["role"],
                "--connect", f"udpout:127.0.0.1:{v['bind_port']}", "--policy", policy, "--swarm", gs.swarm,
                "--zenoh-listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--zenoh-connect", hub,
                "--altitude", str(v["altitude"]), "--rate-hz", str(rate_hz), "--stats-out", str(path),
                "--leader-lost-s", "60", "--stale-s", "60",  # benchmark the loop, not the failsafes (60 s: the bounds)
                *(["--keys", str(keys)] if signed else ["--insecure-bus"])],
                workdir / f"agent_{swarm}_{v['sysid']}.log")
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
    return {"_lat_ms": lat_ms, "vehicles": vehicles, "rate_hz": rate_hz, "signed": signed, "samples": int(lat_ms.size),
            "p50_ms": float(np.percentile(lat_ms, 50)), "p99_ms": float(np.percentile(lat_ms, 99)),
            "max_ms": float(lat_ms.max()), "period_ms": period, "interval_mean_ms": float(iv_ms.mean()),
            "jitter_std_ms": float(iv_ms.std()), "jitter_p99_ms": float(np.percentile(dev, 99))}


def cpu_times() -> list[int]:
    """The machine's CPU time by kind since boot (/proc/stat, first line: user nice system idle iowait irq softirq
    steal), in clock ticks."""
    with open("/proc/stat") as fh:
        return [int(x) for x in fh.readline().split()[1:9]]


def steal_share(before: list[int], after: list[int]) -> float:
    """The share of the machine's CPU time between two cpu_times() that the hypervisor gave to someone else: the
    tail of a co-hosted loop follows it (docs/safety.md, section 4)."""
    d = [b - a for a, b in zip(before, after)]
    return d[7] / sum(d) if sum(d) else 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--duration", type=float, default=15.0, help="seconds of policy flight per case")
    ap.add_argument("--rates", type=float, nargs="+", default=[10.0, 50.0])
    ap.add_argument("--policy", default=str(POLICY))
    ap.add_argument("--unsigned-baseline", action="store_true", help="also fly the 10 Hz case on an unsigned bus")
    ap.add_argument("--repeats", type=int, default=1, help="fly the signed 10 Hz case this many times (pooled p99)")
    a = ap.parse_args()
    costs = signing_costs()
    for name, c in costs.items():
        print(f"Ed25519 {name} sample ({c['bytes']} bytes signed): sign p50 {c['sign_p50_us']:.1f} us, p99 "
              f"{c['sign_p99_us']:.1f} us; verify (signature, roster, role, counter) p50 {c['verify_p50_us']:.1f} us, "
              f"p99 {c['verify_p99_us']:.1f} us", flush=True)
    cases = []
    if a.repeats < 1:
        ap.error(f"--repeats must be at least 1, got {a.repeats}")
    runs = [(hz, True) for hz in a.rates for _ in range(a.repeats if hz == 10.0 else 1)]
    runs += [(10.0, False)] if a.unsigned_baseline else []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (hz, signed) in enumerate(runs):
            work = Path(tmp) / f"case{i}"  # each case its own keys and logs
            work.mkdir()
            t0 = cpu_times()
            c = run_case(a.vehicles, hz, a.duration, a.policy, work, signed)
            c["steal_share"] = round(steal_share(t0, cpu_times()), 4)
            cases.append(c)
            print(f"{a.vehicles} vehicles @ {hz:g} Hz, {'signed' if signed else 'UNSIGNED'} bus: state->setpoint "
                  f"p50 {c['p50_ms']:.2f} ms, p99 {c['p99_ms']:.2f} ms, "
                  f"max {c['max_ms']:.2f} ms ({c['samples']} ticks); period {c['interval_mean_ms']:.2f} ms "
                  f"(target {c['period_ms']:.1f}), jitter std {c['jitter_std_ms']:.2f} ms, p99 |dev| "
                  f"{c['jitter_p99_ms']:.2f} ms; CPU stolen by the hypervisor {c['steal_share']:.1%}", flush=True)
    import os
    load = os.getloadavg()
    print(f"machine load average (1, 5, 15 min): {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    heads = [c for c in cases if c["rate_hz"] == 10.0 and c["signed"]] or cases[:1]
    pooled = np.concatenate([c["_lat_ms"] for c in heads])
    head = dict(heads[0], p50_ms=float(np.percentile(pooled, 50)), p99_ms=float(np.percentile(pooled, 99)))
    if len(heads) > 1:
        print(f"signed 10 Hz case, {len(heads)} runs pooled ({pooled.size} ticks): p50 {head['p50_ms']:.2f} ms, "
              f"p99 {head['p99_ms']:.2f} ms; per run p99 " + ", ".join(f"{c['p99_ms']:.2f}" for c in heads) + " ms")
    for c in cases:
        del c["_lat_ms"]
    print(json.dumps({"p50_ms": round(head["p50_ms"], 3), "p99_ms": round(head["p99_ms"], 3), "signed": head["signed"],
                      "signing_us": costs, "vehicles": head["vehicles"], "rate_hz": head["rate_hz"], "bar_p99_ms": 5.0,
                      "safety_filter": "on",  # every swarm-agent runs its separation filter by default ([safety] enabled)
                      "passes": head["p99_ms"] < 5.0, "load_avg_1min": round(load[0], 2),
                      "cpus": os.cpu_count(), "policy": a.policy, "repeats": len(heads),
                      "p99_ms_per_run": [round(c["p99_ms"], 3) for c in heads],
                      "steal_share_per_run": [c["steal_share"] for c in heads], "cases": cases}))


if __name__ == "__main__":
    main()

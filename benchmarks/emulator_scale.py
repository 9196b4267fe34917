"""How many vehicles the emulator serves in real time: 1 to 500 vehicles at speed 1 with 50 Hz telemetry.

    .venv/bin/python benchmarks/emulator_scale.py [--counts 1 10 50 100 200 500] [--seconds 10] [--baseline 200]

Each count runs `swarm-emulator` as its own process streaming to UDP sockets held here; the emulator's CPU comes
from /proc (user + system time of that process), the real-time factor from the emulated time_boot_ms carried by
its ATTITUDE messages against the wall clock, and the telemetry rate from the MAVLink frames that actually arrived,
per stream (ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT at 50 Hz; SYS_STATUS, GPS_RAW_INT,
EXTENDED_SYS_STATE, OBSTACLE_DISTANCE, HOME_POSITION, HEARTBEAT at their defaults). The baseline of the same run is
the per-vehicle telemetry path (`--telemetry-path per-vehicle`: pymavlink builds every message, as before the fleet
path) at --baseline vehicles. A stream is judged delivered (>= 97%) when every vehicle owes it at least 40 messages
in the window (GPS_RAW_INT and faster at 10 s; one message more or less at the window edges is then <= 2.5%); the
slower streams are reported only. How loaded the machine was comes from /proc/stat: the cores busy during each window,
less the emulator and this receiver. Bar: realtime factor >= 0.98 at 200 vehicles on <= 1 core with every stream
delivered (goal: the same at 500). The last stdout line is one JSON object:
{"vehicles": {"N": {"realtime_factor": ..., "cpu_cores": ..., ...}}, "baseline": {...}, "machine": {...}}."""

from __future__ import annotations

import argparse
import json
import os
import random
import selectors
import socket
import subprocess
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

TELEMETRY_HZ = 50.0
# messages per vehicle and second at the defaults, by message id: the 3 fast streams at TELEMETRY_HZ, SYS_STATUS 2,
# GPS_RAW_INT 5, EXTENDED_SYS_STATE 5, OBSTACLE_DISTANCE 10, HOME_POSITION 0.5, HEARTBEAT 1 (of wall time)
STREAM_HZ = {30: TELEMETRY_HZ, 32: TELEMETRY_HZ, 33: TELEMETRY_HZ, 1: 2.0, 24: 5.0, 245: 5.0, 330: 10.0, 242: 0.5, 0: 1.0}
STREAM_NAMES = {30: "ATTITUDE", 32: "LOCAL_POSITION_NED", 33: "GLOBAL_POSITION_INT", 1: "SYS_STATUS", 24: "GPS_RAW_INT",
                245: "EXTENDED_SYS_STATE", 330: "OBSTACLE_DISTANCE", 242: "HOME_POSITION", 0: "HEARTBEAT"}
EXPECTED_PER_VEHICLE = sum(STREAM_HZ.values())
# A stream is judged when each vehicle owes at least this many messages in the window: all vehicles' phases lie
# within one 50 Hz tick, so a slow stream's count moves by one message per vehicle at the window's edges
MIN_EXPECTED_PER_VEHICLE = 40
BAR_VEHICLES, BAR_CORES, BAR_RTF, BAR_DELIVERED = 200, 1.0, 0.98, 0.97
GOAL_VEHICLES = 500


def consecutive_ports(n: int) -> tuple[int, list[socket.socket]]:
    """n sockets on consecutive free loopback ports (the emulator sends to SEND_BASE + i)."""
    for _ in range(200):
        base = random.randrange(20000, 60000 - n)
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                s.setblocking(False)
            return base, socks
        except OSError:
            for s in socks:
                s.close()
    raise RuntimeError("no block of free ports")


def machine_busy_seconds() -> float:
    """CPU seconds all cores spent busy since boot (/proc/stat: everything but idle and iowait)."""
    with open("/proc/stat") as fh:
        v = [int(x) for x in fh.readline().split()[1:]]
    return (sum(v) - v[3] - v[4]) / os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def frames_in(data: bytes) -> list[tuple[int, int]]:
    """(offset, message id) of each MAVLink 2 frame in a datagram (the emulator packs several per datagram)."""
    out, i = [], 0
    while i + 12 <= len(data) and data[i] == 0xFD:
        out.append((i, data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)))
        i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
    return out


def boot_ms(data: bytes, parser: mavlink.MAVLink) -> int | None:
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:
        return None
    parser.buf, parser.buf_index = bytearray(), 0
    for m in msgs:
        if m.get_type() == "ATTITUDE":
            return int(m.time_boot_ms)
    return None


def measure(n: int, seconds: float, warmup: float, path: str = "fleet") -> dict:
    base, socks = consecutive_ports(n)
    cmd = [sys.executable, "-m", "sim.emulator.cli", "--world", "world5", "--vehicles", str(n), "--speed", "1",
           "--telemetry-hz", str(TELEMETRY_HZ), "--bind-base", "0", "--send-base", str(base), "--telemetry-path", path]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        json.loads(proc.stdout.readline())  # ready
        sel = selectors.DefaultSelector()
        for i, s in enumerate(socks):
            sel.register(s, selectors.EVENT_READ, i)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        counts = [0] * n
        per_stream: dict[int, int] = {}
        first = last = None  # (wall, emulated ms)
        t_start = time.monotonic()
        t_measure = t_start + warmup
        t_end = t_measure + seconds
        cpu0 = None
        while True:
            now = time.monotonic()
            if now >= t_end:
                break
            if cpu0 is None and now >= t_measure:
                cpu0, wall0 = cpu_seconds(proc.pid), now
                busy0, self0 = machine_busy_seconds(), time.process_time()
                load0 = os.getloadavg()[0]
                counts = [0] * n
                per_stream = {}
            for key, _ in sel.select(timeout=0.05):
                s, i = key.fileobj, key.data
                while True:
                    try:
                        data = s.recv(2048)
                    except BlockingIOError:
                        break
                    found = frames_in(data)
                    counts[i] += len(found)
                    if cpu0 is not None:
                        for _, mid in found:
                            per_stream[mid] = per_stream.get(mid, 0) + 1
                    attitude = [off for off, mid in found if mid == 30]
                    if i == 0 and cpu0 is not None and attitude:
                        ms = boot_ms(data[attitude[0]:], parser)
                        if ms is not None:
                            pair = (time.monotonic(), ms)
                            first = first or pair
                            last = pair
        cpu1, wall1 = cpu_seconds(proc.pid), time.monotonic()
        busy1, self1 = machine_busy_seconds(), time.process_time()
    finally:
        proc.terminate()
        proc.wait(10)
        for s in socks:
            s.close()
    wall = wall1 - wall0
    rtf = (last[1] - first[1]) / 1000.0 / (last[0] - first[0]) if first and last and last[0] > first[0] else 0.0
    per_vehicle = sum(counts) / n / wall
    streams = {STREAM_NAMES[mid]: round(per_stream.get(mid, 0) / (hz * n * wall), 3) for mid, hz in STREAM_HZ.items()}
    judged = [per_stream.get(mid, 0) / (hz * n * wall) for mid, hz in STREAM_HZ.items()
              if hz * wall >= MIN_EXPECTED_PER_VEHICLE]
    emulator_cores, receiver_cores = (cpu1 - cpu0) / wall, (self1 - self0) / wall
    busy = (busy1 - busy0) / wall
    return {"realtime_factor": round(rtf, 4), "cpu_cores": round(emulator_cores, 4),
            "telemetry_fraction": round(per_vehicle / EXPECTED_PER_VEHICLE, 4),
            "worst_stream_fraction": round(min(judged), 4) if judged else None, "streams": streams,
            "messages_per_s": round(sum(counts) / wall, 1), "telemetry_path": path,
            "machine": {"busy_cores": round(busy, 2), "receiver_cores": round(receiver_cores, 2),
                        "other_cores": round(busy - emulator_cores - receiver_cores, 2), "load_1min": round(load0, 2)}}


def passes(r: dict | None) -> bool:
    return bool(r) and r["realtime_factor"] >= BAR_RTF and r["cpu_cores"] <= BAR_CORES and \
        (r["worst_stream_fraction"] or 0.0) >= BAR_DELIVERED


def line(label: str, r: dict) -> str:
    m = r["machine"]
    return (f"{label:>12} {r['realtime_factor']:>9.3f} {r['cpu_cores']:>10.3f} {r['telemetry_fraction']:>10.3f} "
            f"{r['worst_stream_fraction'] if r['worst_stream_fraction'] is not None else float('nan'):>8.3f} "
            f"{r['messages_per_s']:>9.0f} {m['busy_cores']:>6.2f} {m['other_cores']:>7.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[1, 10, 50, 100, 200, 500])
    ap.add_argument("--seconds", type=float, default=10.0, help="measured window per count")
    ap.add_argument("--warmup", type=float, default=2.0)
    ap.add_argument("--baseline", type=int, default=BAR_VEHICLES, help="vehicles of the per-vehicle baseline (0: none)")
    args = ap.parse_args()
    results, baseline = {}, {}
    print(f"{os.cpu_count()} cores; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} at the start")
    print(f"{'vehicles':>12} {'realtime':>9} {'cpu cores':>10} {'telemetry':>10} {'worst':>8} {'msgs/s':>9} "
          f"{'busy':>6} {'others':>7}")
    for n in args.counts:
        r = measure(n, args.seconds, args.warmup)
        results[str(n)] = r
        print(line(str(n), r), flush=True)
    if args.baseline:
        r = measure(args.baseline, args.seconds, args.warmup, "per-vehicle")
        baseline[str(args.baseline)] = r
        print(line(f"{args.baseline} (base)", r), flush=True)
    print("columns: telemetry = frames that arrived / frames due; worst = the least delivered stream; busy = cores "
          "the machine had busy in the window; others = busy less the emulator and this receiver")
    for n, label in ((BAR_VEHICLES, "bar"), (GOAL_VEHICLES, "goal")):
        r = results.get(str(n))
        if r:
            print(f"{label}: {n} vehicles at {TELEMETRY_HZ:.0f} Hz in real time (rtf >= {BAR_RTF}) on <= {BAR_CORES:g} core, "
                  f"every stream >= {BAR_DELIVERED:.0%} delivered: {'PASS' if passes(r) else 'FAIL'} "
                  f"(rtf {r['realtime_factor']}, {r['cpu_cores']} cores, worst stream {r['worst_stream_fraction']})")
    for n, b in baseline.items():
        if n in results and results[n]["cpu_cores"] > 0:
            print(f"against the per-vehicle path at {n} vehicles: {b['cpu_cores'] / results[n]['cpu_cores']:.1f}x less "
                  f"CPU ({b['cpu_cores']} -> {results[n]['cpu_cores']} cores), rtf {b['realtime_factor']} -> "
                  f"{results[n]['realtime_factor']}")
    per = {n: r["cpu_cores"] / int(n) for n, r in results.items()}
    print("cpu per vehicle (cores): " + ", ".join(f"{n}: {c:.4f}" for n, c in per.items()))
    keep = ("realtime_factor", "cpu_cores", "telemetry_fraction", "worst_stream_fraction", "machine")
    print(json.dumps({"vehicles": {n: {k: r[k] for k in keep} for n, r in results.items()},
                      "baseline": {n: {k: r[k] for k in keep} for n, r in baseline.items()},
                      "streams": {n: r["streams"] for n, r in results.items()},
                      "bar": {"vehicles": BAR_VEHICLES, "passes": passes(results.get(str(BAR_VEHICLES)))},
                      "goal": {"vehicles": GOAL_VEHICLES, "passes": passes(results.get(str(GOAL_VEHICLES)))},
                      "machine": {"cores": os.cpu_count(), "load_average_end": [round(x, 2) for x in os.getloadavg()]}}))


if __name__ == "__main__":
    main()

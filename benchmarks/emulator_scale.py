"""How many vehicles the emulator serves in real time: 1, 10, 50 and 100 vehicles at speed 1 with 50 Hz telemetry.

Each count runs `swarm-emulator` as its own process streaming to UDP sockets held here; the emulator's CPU comes
from /proc (user + system time of that process), the real-time factor from the emulated time_boot_ms carried by
its ATTITUDE messages against the wall clock, and the telemetry rate from the MAVLink frames that actually arrived.
The last stdout line is one JSON object: {"vehicles": {"N": {"realtime_factor": ..., "cpu_cores": ...}}}."""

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
# streams per vehicle and second at the defaults: 3 fast ones at TELEMETRY_HZ, SYS_STATUS 2, GPS_RAW_INT 5,
# EXTENDED_SYS_STATE 5, OBSTACLE_DISTANCE 10, HOME_POSITION 0.5, HEARTBEAT 1
EXPECTED_PER_VEHICLE = 3 * TELEMETRY_HZ + 2 + 5 + 5 + 10 + 0.5 + 1
BAR_VEHICLES, BAR_CORES = 50, 1.0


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


def boot_ms(data: bytes, parser) -> int | None:
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:
        return None
    parser.buf, parser.buf_index = bytearray(), 0
    for m in msgs:
        if m.get_type() == "ATTITUDE":
            return int(m.time_boot_ms)
    return None


def measure(n: int, seconds: float, warmup: float) -> dict:
    base, socks = consecutive_ports(n)
    cmd = [sys.executable, "-m", "sim.emulator.cli", "--world", "world5", "--vehicles", str(n), "--speed", "1",
           "--telemetry-hz", str(TELEMETRY_HZ), "--bind-base", "0", "--send-base", str(base)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        json.loads(proc.stdout.readline())  # ready
        sel = selectors.DefaultSelector()
        for i, s in enumerate(socks):
            sel.register(s, selectors.EVENT_READ, i)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        counts = [0] * n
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
                counts = [0] * n
            for key, _ in sel.select(timeout=0.05):
                s, i = key.fileobj, key.data
                while True:
                    try:
                        data = s.recv(2048)
                    except BlockingIOError:
                        break
                    found = frames_in(data)
                    counts[i] += len(found)
                    attitude = [off for off, mid in found if mid == 30]
                    if i == 0 and cpu0 is not None and attitude:
                        ms = boot_ms(data[attitude[0]:], parser)
                        if ms is not None:
                            pair = (time.monotonic(), ms)
                            first = first or pair
                            last = pair
        cpu1, wall1 = cpu_seconds(proc.pid), time.monotonic()
    finally:
        proc.terminate()
        proc.wait(10)
        for s in socks:
            s.close()
    wall = wall1 - wall0
    rtf = (last[1] - first[1]) / 1000.0 / (last[0] - first[0]) if first and last and last[0] > first[0] else 0.0
    per_vehicle = sum(counts) / n / wall
    return {"realtime_factor": round(rtf, 4), "cpu_cores": round((cpu1 - cpu0) / wall, 4),
            "telemetry_fraction": round(per_vehicle / EXPECTED_PER_VEHICLE, 4),
            "messages_per_s": round(sum(counts) / wall, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[1, 10, 50, 100])
    ap.add_argument("--seconds", type=float, default=5.0, help="measured window per count")
    ap.add_argument("--warmup", type=float, default=1.5)
    args = ap.parse_args()
    results = {}
    print(f"{'vehicles':>8} {'realtime':>9} {'cpu cores':>10} {'telemetry':>10} {'msgs/s':>9}")
    for n in args.counts:
        r = measure(n, args.seconds, args.warmup)
        results[str(n)] = r
        print(f"{n:>8} {r['realtime_factor']:>9.3f} {r['cpu_cores']:>10.3f} {r['telemetry_fraction']:>10.3f} "
              f"{r['messages_per_s']:>9.0f}", flush=True)
    bar = results.get(str(BAR_VEHICLES))
    if bar:
        ok = bar["realtime_factor"] >= 0.99 and bar["cpu_cores"] <= BAR_CORES and bar["telemetry_fraction"] >= 0.97
        print(f"bar: {BAR_VEHICLES} vehicles at {TELEMETRY_HZ:.0f} Hz in real time on <= {BAR_CORES} core: "
              f"{'PASS' if ok else 'FAIL'} (rtf {bar['realtime_factor']}, {bar['cpu_cores']} cores)")
    per = {n: r["cpu_cores"] / int(n) for n, r in results.items()}
    print("cpu per vehicle (cores): " + ", ".join(f"{n}: {c:.4f}" for n, c in per.items()))
    print(json.dumps({"vehicles": {n: {"realtime_factor": r["realtime_factor"], "cpu_cores": r["cpu_cores"],
                                        "telemetry_fraction": r["telemetry_fraction"]} for n, r in results.items()}}))


if __name__ == "__main__":
    main()

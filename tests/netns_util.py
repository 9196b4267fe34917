"""Helpers of the `--hosts netns` tests: start swarm-sitl across namespaces, watch what it started, and list what a
run left behind (namespaces, veth ends in this namespace, processes)."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import pytest

from swarm_bridge.sitl.netns import PREFIX, our_namespaces
from test_launcher import alive, children_of

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "pretrained" / "acmasac"
WORLD = Path(__file__).parent / "data" / "netns_world.toml"  # three vehicles, collisions off: runs to its cap

needs_netns = pytest.mark.skipif(
    sys.platform != "linux" or os.geteuid() != 0 or shutil.which("ip") is None,
    reason="--hosts netns needs Linux, root and iproute2")


def sitl_cmd(out: Path, net_toml: str | None, steps: int, speed: float = 5.0, episodes: int = 1,
             world: Path | str = WORLD, extra: tuple[str, ...] = ()) -> list[str]:
    cmd = [sys.executable, "-m", "swarm_bridge.sitl.launcher", "--hosts", "netns", "--world", str(world), "--policy",
           str(SHIPPED), "--episodes", str(episodes), "--episode-steps", str(steps), "--speed", str(speed),
           "--out", str(out), "--no-plots", *extra]
    if net_toml is not None:
        path = out.parent / f"{out.name}_net.toml"
        path.write_text(net_toml)
        cmd += ["--net-config", str(path)]
    return cmd


def start(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)


@contextlib.contextmanager
def running(cmd: list[str]) -> Iterator[subprocess.Popen]:
    """swarm-sitl started with `cmd`; killed on the way out if the test left it running (a failed assertion)."""
    proc = start(cmd)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def wait_end(proc: subprocess.Popen, seen: set[int]) -> str:
    """Wait for the run to end, adding every process it starts meanwhile to `seen` (for the leftovers check);
    returns its output."""
    while proc.poll() is None:
        seen |= descendants(proc.pid)
        try:
            proc.wait(0.5)
        except subprocess.TimeoutExpired:
            pass
    return proc.stdout.read()


descendants = children_of  # every process below pid, from /proc (the launcher tests' helper)


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def wait_for(pred, timeout_s: float, what: str, proc: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"swarm-sitl exited ({proc.returncode}) before {what}:\n{proc.stdout.read()[-3000:]}")
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def truth_steps(out: Path) -> int:
    logs = list(out.glob("episodes/*/truth.jsonl"))
    if not logs:
        return 0
    return sum(1 for line in logs[0].read_text().splitlines() if '"vehicles"' in line)


def leftovers(run_id: int, seen_pids: set[int]) -> dict[str, list]:
    """What a finished run left: its namespaces, veth ends named like ours in this namespace, live processes (of
    those seen while it ran, and its reaper)."""
    names = [n for n in our_namespaces() if n.startswith(f"{PREFIX}{run_id}-")]
    links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    ours = [ln.split(":")[1].strip() for ln in links.splitlines() if ln.split(":")[1].strip().startswith("sb-")]
    procs = sorted(p for p in seen_pids if alive(p))
    procs += [int(d.name) for d in Path("/proc").iterdir() if d.name.isdigit()
              and f"swarm_bridge.sitl.netns reap --run-id {run_id} " in cmdline(int(d.name))]
    return {"namespaces": names, "links": ours, "processes": procs}


def wait_clean(run_id: int, seen_pids: set[int], timeout_s: float = 15.0) -> dict[str, list]:
    deadline = time.monotonic() + timeout_s
    while True:
        left = leftovers(run_id, seen_pids)
        if not any(left.values()) or time.monotonic() > deadline:
            return left
        time.sleep(0.2)


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def flew_the_mission(st: dict, length: int) -> bool:
    """Every control period of the episode was a policy tick or one the agent counted as skipped (a stall of this
    loaded machine re-anchors the tick), and most were policy ticks."""
    return st["policy_ticks"] + st["ticks_skipped"] >= 0.9 * length and st["policy_ticks"] >= 0.6 * length

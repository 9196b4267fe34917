"""swarm-sitl end to end at CI size (the README's main command): scores with swarm-eval's keys, draws the episode,
and leaves no child process and no port behind, on success and on Ctrl-C."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

POLICY = Path(__file__).parent / "data" / "policy_smoke"
SHIPPED = Path(__file__).resolve().parents[1] / "policies" / "pretrained" / "acmasac"  # what the README's main job flies
CMD = [sys.executable, "-m", "swarm_bridge.sitl.launcher", "--policy", str(POLICY), "--altitude-base", "5", "--altitude-step", "1"]
MAIN = [sys.executable, "-m", "swarm_bridge.sitl.launcher", "--policy", str(SHIPPED), "--world", "world5"]
EVAL_KEYS = {"sr", "sr_ci", "fkr", "fkr_ci", "fkr_per_follower", "smt", "mean_success_length", "episodes", "world"}


def children_of(pid: int) -> set[int]:
    """Every live descendant of pid (from /proc)."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
                parents[int(d.name)] = int(fields[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in parents.items() if p in frontier} - out
        out |= frontier
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def port_free(port: int, kind: int) -> bool:
    """Nobody holds the port. SO_REUSEADDR lets TCP bind over TIME_WAIT leftovers of closed connections (kernel
    bookkeeping, no process), while a live listener or bound socket still refuses the bind."""
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def test_main_command_scores_plots_and_leaves_nothing_behind(tmp_path):
    """The README's main job (shipped policy, world5, six agents), cut to one short episode."""
    out = tmp_path / "sitl"
    # speed 5: at 10, on a CI machine slower than usual, six agents answered late enough that the episode never started
    r = subprocess.run(MAIN + ["--episodes", "1", "--speed", "5", "--episode-steps", "60", "--out", str(out)],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"episode 1/1 seed \d+: \w+ after \d+ steps", r.stdout), r.stdout
    doc = json.loads((out / "summary.json").read_text())
    assert EVAL_KEYS <= set(doc) and doc["episodes"] == 1 and doc["world"] == "world5" and not doc["errors"]
    from sim.seeds import eval_episode_seeds
    rec = doc["records"][0]
    assert rec["seed"] == eval_episode_seeds(0, 1)[0]  # the episode swarm-eval --seed 0 flies first
    assert 1 <= rec["length"] <= 60 and rec["agents_held"], rec
    assert (out / "episodes" / f"000_seed{rec['seed']}" / "trajectory.png").stat().st_size > 10_000
    assert json.loads(r.stdout.strip().splitlines()[-1])["episodes"] == 1
    assert doc["bus"]["signed"] and doc["bus"]["transport"] == "tcp"  # signatures on by default, no --keys needed
    assert doc["bus"]["ground_station"]["dropped"] == {}, doc["bus"]  # every agent status verified
    assert doc["children"] and not any(alive(p) for p in doc["children"])
    for port in doc["ports"]["zenoh_tcp"]:
        assert port_free(port, socket.SOCK_STREAM), port
    for port in doc["ports"]["mavlink_udp"]:
        assert port_free(port, socket.SOCK_DGRAM), port
    assert doc["timing"]["episodes_measured"] == 1 and rec["timing"]["emulated_s"] > 6.0  # 60 steps and the take-off
    assert 0.0 <= rec["timing"]["setpoint_late_share"] <= 1.0  # the emulator aged the agents' setpoints


def fly_with_a_fault(tmp_path: Path, fault, steps: int) -> tuple[dict, str, str]:
    """One world1 episode at --speed 2; once both agents fly, fault(children) is called with the launcher's live
    children as {pid: cmdline}; returns the summary, stdout and stderr once the run has ended."""
    out = tmp_path / "sitl"
    p = subprocess.Popen(CMD + ["--world", "world1", "--episodes", "1", "--speed", "2", "--episode-steps", str(steps),
                                "--no-plots", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            logs = list(out.glob("episodes/000_*/agent*.log"))
            if len(logs) == 2 and all("-> flying" in f.read_text() for f in logs):
                break
            assert time.monotonic() < deadline, "swarm never flew"
            time.sleep(0.05)
        fault({k: Path(f"/proc/{k}/cmdline").read_bytes() for k in children_of(p.pid)})
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    return json.loads((out / "summary.json").read_text()), stdout, stderr


def test_a_run_the_machine_could_not_keep_up_with_is_flagged(tmp_path):
    """The emulator stopped for 1.5 s mid-flight (what a starved machine does to it): the run still scores, and says
    in its summary, its last line and on stderr that its timing was not the flight stack's."""
    def stall_the_emulator(children: dict[int, bytes]) -> None:
        emulator = next(k for k, cmd in children.items() if b"sim.emulator.cli" in cmd)
        os.kill(emulator, signal.SIGSTOP)
        time.sleep(1.5)
        os.kill(emulator, signal.SIGCONT)

    doc, stdout, stderr = fly_with_a_fault(tmp_path, stall_the_emulator, 120)
    t = doc["timing"]
    assert t["ok"] is False and t["episodes_behind"] == [0] and t["max_slip_share"] > 0.05, t
    assert t["episodes_measured"] == 1 and t["episodes_unmeasured"] == []
    assert doc["records"][0]["timing"]["slipped_s"] >= 1.0
    assert doc["episodes"] == 1  # scored all the same
    assert json.loads(stdout.strip().splitlines()[-1])["timing_ok"] is False
    assert "fell behind --speed 2 in 1 of 1 episode(s)" in stderr and "rerun with a lower --speed" in stderr


def test_agents_that_answer_late_are_flagged_though_the_emulator_kept_its_clock(tmp_path):
    """Every agent stopped for 0.2 s of every 0.5 s (a starved machine that still leaves the emulator its clock): the
    emulator counts the setpoints that answer old states, and the run says its timing was not the flight stack's."""
    def starve_the_agents(children: dict[int, bytes]) -> None:
        agents = [k for k, cmd in children.items() if b"swarm_bridge.cli" in cmd]
        assert len(agents) == 2, children
        for _ in range(8):
            for k in agents:
                os.kill(k, signal.SIGSTOP)
            time.sleep(0.2)
            for k in agents:
                os.kill(k, signal.SIGCONT)
            time.sleep(0.3)

    doc, stdout, stderr = fly_with_a_fault(tmp_path, starve_the_agents, 150)
    t = doc["timing"]
    # the emulator kept its clock: the agents' 1.6 s of stops were not booked as its slip (a bound rather than "none":
    # a stall of a slow machine during take-off may cost it a fraction of a second)
    assert doc["records"][0]["timing"]["slipped_s"] < 0.5, t
    assert t["ok"] is False and t["episodes_agents_late"] == [0] and t["max_setpoint_late_share"] > 0.05, t
    assert doc["records"][0]["timing"]["setpoint_age_p99_ms"] > 50.0
    assert json.loads(stdout.strip().splitlines()[-1])["timing_ok"] is False
    assert "the agents answered late in 1 of 1 episode(s)" in stderr and "rerun with a lower --speed" in stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_stops_every_child_and_frees_the_hub(tmp_path, sig):
    """Also: --safety-config reaches every agent, as the agent config it is started with."""
    out = tmp_path / "sitl"
    filt = tmp_path / "filter.toml"
    filt.write_text("[safety]\nright_of_way_deg = 5.0\n")
    p = subprocess.Popen(CMD + ["--world", "world2", "--episodes", "3", "--speed", "2", "--out", str(out),
                                "--safety-config", str(filt)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        hub_line = p.stdout.readline()
        hub = int(re.search(r"Zenoh hub tcp/127\.0\.0\.1:(\d+)", hub_line).group(1))
        deadline = time.monotonic() + 60
        kids: set[int] = set()
        while time.monotonic() < deadline:  # wait until the swarm is up: emulator + 3 agents, one of them flying
            kids = children_of(p.pid)
            logs = list(out.glob("episodes/000_*/agent*.log"))
            if len(kids) >= 4 and any("-> flying" in f.read_text() for f in logs):
                break
            time.sleep(0.2)
        else:
            pytest.fail(f"swarm never flew: {kids}")
        agents = [k for k in kids if b"swarm_bridge.cli" in Path(f"/proc/{k}/cmdline").read_bytes()]
        assert len(agents) == 3
        for k in agents:
            argv = Path(f"/proc/{k}/cmdline").read_bytes().split(b"\0")
            assert Path(argv[argv.index(b"--config") + 1].decode()).read_text().count("right_of_way_deg = 5.0") == 1
        p.send_signal(sig)
        assert p.wait(30) == 130
    finally:
        if p.poll() is None:
            p.kill()
    assert "every child stopped" in p.stderr.read()
    time.sleep(0.2)
    assert not [k for k in kids if alive(k)], "orphans left behind"
    assert port_free(hub, socket.SOCK_STREAM)

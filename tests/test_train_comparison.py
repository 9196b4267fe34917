"""scripts/train_comparison.py against real swarm-train runs (--smoke): each run is trained to its budget and
sealed once, a rerun does nothing twice, and a stop midway is resumed to the same budget."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.script_util import ROOT

SCRIPT = ROOT / "scripts" / "train_comparison.py"


def _queue(tmp_path: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(SCRIPT), "--methods", "maddpg", "--seeds", "1", "--lanes", "1",
                             "--runs", str(tmp_path / "runs"), "--sealed", str(tmp_path / "sealed"),
                             "--report-every", "1", *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _manifest_updates(sealed_run: Path) -> int:
    manifest = json.loads((sealed_run / "policy" / "manifest.json").read_text())
    return int(manifest["training"]["counters"]["updates"])


def test_a_run_is_trained_to_its_budget_sealed_once_and_not_trained_again(tmp_path):
    out, _ = _queue(tmp_path, "--smoke").communicate(timeout=240)
    sealed = tmp_path / "sealed" / "maddpg" / "seed1"
    assert "maddpg seed1: 40 updates, sealed into" in out, out
    assert _manifest_updates(sealed) == 40
    assert (sealed / "episodes.csv").exists() and (sealed / "config.json").exists()
    log = (tmp_path / "runs" / "maddpg" / "seed1.log").read_text()
    assert "budget reached" in log  # swarm-train's own output went to the run's log
    again = _queue(tmp_path, "--smoke")
    out2, _ = again.communicate(timeout=120)
    assert again.returncode == 0
    assert "1 of 1 runs sealed already; 0 to train" in out2 and "started" not in out2, out2


def test_a_stop_midway_checkpoints_and_the_same_command_resumes_to_the_budget(tmp_path):
    budget = "600"
    first = _queue(tmp_path, "--smoke", "--max-updates", budget, "--nice", "3")
    lines = []
    deadline = time.monotonic() + 180
    for line in first.stdout:  # wait until the run reports updates, then stop the queue as a session end would
        lines.append(line)
        if "maddpg seed1: " in line and "/600 updates" in line and not line.split(": ")[1].startswith("0/"):
            break
        assert time.monotonic() < deadline, "".join(lines)
    # While it runs: its pid file names it, the run is 3 steps nicer than the queue, and a second queue on the
    # same run folders is refused (it would train the same run twice at once).
    pid_file = tmp_path / "runs" / "queue.pid"
    assert pid_file.read_text().split() == [str(first.pid)]
    child = int(re.search(r"maddpg seed1: started \(pid (\d+), nice \+3\)", "".join(lines)).group(1))
    assert os.getpriority(os.PRIO_PROCESS, child) == os.getpriority(os.PRIO_PROCESS, first.pid) + 3
    environ = Path(f"/proc/{child}/environ").read_bytes().split(b"\0")
    assert b"OMP_NUM_THREADS=1" in environ and b"MKL_NUM_THREADS=1" in environ  # one thread unless --threads
    second_queue = subprocess.run([sys.executable, str(SCRIPT), "--methods", "maddpg", "--seeds", "1",
                                   "--runs", str(tmp_path / "runs"), "--smoke"], cwd=ROOT, capture_output=True, text=True)
    assert second_queue.returncode == 2, second_queue.stdout + second_queue.stderr
    assert f"a queue is already running on {tmp_path / 'runs'} (pid {first.pid}" in second_queue.stderr
    assert "Traceback" not in second_queue.stderr and "started" not in second_queue.stdout
    first.send_signal(signal.SIGTERM)
    rest, _ = first.communicate(timeout=120)
    assert first.returncode == 0, "".join(lines) + rest
    assert "stopped at about" in rest, rest
    assert not pid_file.exists()  # removed on the way out, so the next start is not refused
    run = tmp_path / "runs" / "maddpg" / "seed1"
    assert (run / "checkpoint.pt").exists() and not (tmp_path / "sealed" / "maddpg" / "seed1").exists()
    assert json.loads((run / "config.json").read_text())["run"]["threads"] == 1
    second = _queue(tmp_path, "--smoke", "--max-updates", budget, "--threads", "2")  # the rest on two threads
    out, _ = second.communicate(timeout=600)
    assert second.returncode == 0, out
    assert "1 to train (1 to resume)" in out and "maddpg seed1: resumed" in out and ", 2 threads)" in out, out
    assert _manifest_updates(tmp_path / "sealed" / "maddpg" / "seed1") == 600
    resumes = (run / "resumes.jsonl").read_text().splitlines()
    assert len(resumes) == 1 and 0 < json.loads(resumes[0])["updates"] < 600
    assert "run.threads=2" in json.loads(resumes[0])["set"]  # the run's own record says how it was resumed


def test_unknown_method_and_bad_seeds_are_one_line_errors(tmp_path):
    for args, expected in ((["--methods", "ppo"], "'ppo' is not a learned method"),
                           (["--seeds", "one"], "--seeds 'one': expected comma-separated integers"),
                           (["--nice", "20"], "--nice 20: expected 0 to 19"),
                           (["--threads", "0"], "--threads 0: expected 1 to"),
                           (["--threads", "4096"], "--threads 4096: expected 1 to")):
        res = subprocess.run([sys.executable, str(SCRIPT), *args, "--runs", str(tmp_path)], cwd=ROOT,
                             capture_output=True, text=True, env=dict(os.environ))
        assert res.returncode == 2 and expected in res.stderr and "Traceback" not in res.stderr, res.stderr

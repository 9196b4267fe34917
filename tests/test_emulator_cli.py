"""The swarm-emulator command line as a launcher runs it: a JSON ready banner on stdout, a truth-log header with
the goal, a clean exit 0 on SIGINT / SIGTERM with the ports released, and clear errors for bad arguments."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time

import pytest

CMD = [sys.executable, "-m", "sim.emulator.cli"]


def start(*args: str) -> tuple[subprocess.Popen, dict]:
    p = subprocess.Popen(CMD + list(args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert line, p.stderr.read()
    return p, json.loads(line)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ready_banner_truth_log_and_clean_shutdown(tmp_path, sig):
    log = tmp_path / "truth.jsonl"
    p, ready = start("--world", "world2", "--vehicles", "3", "--flavour", "ardupilot", "--speed", "5", "--seed", "7",
                     "--bind-base", "0", "--send-base", "-1", "--truth-log", str(log))
    try:
        assert ready["event"] == "ready" and ready["flavour"] == "ardupilot" and ready["seed"] == 7
        assert [v["sysid"] for v in ready["vehicles"]] == [1, 2, 3]
        assert [v["role"] for v in ready["vehicles"]] == ["leader", "follower", "follower"]
        assert len(ready["goal"]) == 2 and len(ready["obstacles"]) == 1
        header = json.loads(log.read_text().splitlines()[0])
        assert header["type"] == "header" and header["goal"] == ready["goal"]
        time.sleep(0.3)
    finally:
        p.send_signal(sig)
        rc = p.wait(10)
    assert rc == 0
    stopped = json.loads(p.stderr.read().strip().splitlines()[-1])
    assert stopped["event"] == "stopped" and stopped["emulated_s"] > 0
    for v in ready["vehicles"]:  # ports released
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", v["bind_port"]))


def test_bad_arguments_fail_clearly():
    r = subprocess.run(CMD + ["--world", "nowhere"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "unknown world 'nowhere'" in r.stderr
    r = subprocess.run(CMD + ["--allow-unsigned"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--signing-key" in r.stderr

"""The swarm-emulator command line as a launcher runs it: a JSON ready banner on stdout, a truth-log header with
the goal, a clean exit 0 on SIGINT / SIGTERM with the ports released and the run's counters in the exit summary,
every argument range-checked before the banner, and one-line errors (exit 2) for bad arguments and for every bad
file the command lines take (swarm-emulator's world, key and log; swarm-eval's policy; swarm-export's checkpoint)."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

CMD = [sys.executable, "-m", "sim.emulator.cli"]


def start(*args: str) -> tuple[subprocess.Popen, dict]:
    p = subprocess.Popen(CMD + list(args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert line, p.stderr.read()
    return p, json.loads(line)


def wait_for_the_clock(port: int, timeout_s: float = 30.0) -> None:
    """Say hello to a vehicle and wait until its telemetry shows the emulated clock running (time_boot_ms past 0): a
    fixed sleep after the banner would be a guess on a busy machine."""
    from test_emulator_pymavlink import Client

    c = Client(port)
    try:
        c.recv(("LOCAL_POSITION_NED",), timeout_s, cond=lambda m: m.time_boot_ms > 0)
    finally:
        c.close()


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
        wait_for_the_clock(ready["vehicles"][0]["bind_port"])  # so that the exit summary has emulated time to report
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


def one_line_refusal(r: subprocess.CompletedProcess, prog: str) -> str:
    """The exit status is 2, nothing reached stdout (no ready banner), and stderr is one line naming the program."""
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and r.stdout == "" and len(lines) == 1, (r.returncode, r.stdout, r.stderr)
    assert lines[0].startswith(f"{prog}:") and "Traceback" not in r.stderr
    return lines[0]


@pytest.mark.parametrize("args,says", [
    (["--home", "999", "999", "0"], "home latitude must be in (-90, 90)"),
    (["--home", "91", "200", "0"], "home latitude must be in (-90, 90)"),
    (["--home", "47", "200", "0"], "home longitude must be in [-180, 180]"),
    (["--home", "89.99", "8", "0"], "within 5 km of a pole"),
    (["--home", "47", "8", "nan"], "home must be finite"),
    (["--vehicles", "0"], "argument --vehicles: expected an integer in [1, 1000], got 0"),
    (["--speed", "0"], "argument --speed: expected a number in [0.1, 100.0], got 0.0"),
    (["--speed", "500"], "argument --speed: expected a number in [0.1, 100.0], got 500.0"),
    (["--tick-hz", "5000"], "argument --tick-hz: expected a number in [1.0, 2000.0] Hz, got 5000.0"),
    (["--telemetry-hz", "60"], "telemetry_hz must be in [0, tick_hz = 50]"),
    (["--rate", "ATTITUDE=-1"], "rate of ATTITUDE must be in [0, tick_hz = 50]"),
    (["--bind-base", "65533"], "bind_base 65533: ports 65533..65538"),
    (["--send-base", "70000"], "send_base 70000"),
    (["--gcs-port", "0"], "gcs_port 0"),
    (["--host", "999.1.1.1"], "host '999.1.1.1' is not an IPv4 address"),
    (["--altitude-base", "600"], "altitude_base must be in [1, 500] m"),
    (["--altitude-step", "600"], "altitude_step must be within +-499 m"),
    (["--episode-steps", "0"], "episode_steps must be in [1, 1000000]"),
    (["--seed", "-3"], "argument --seed: expected an integer in [0, 18446744073709551615], got -3"),
    (["--velocity-tau", "0"], "velocity time constant must be in [0.02, 5] s"),
    (["--tilt-max", "90"], "tilt limit must be in [5, 85] degrees"),
    (["--wind-speed", "80"], "wind speed must be in [0, 50] m/s"),
    (["--wind-from", "400"], "wind direction must be in [0, 360]"),
    (["--wind-gust", "-1"], "gust standard deviation must be in [0, 20]"),
    (["--vehicles", "many"], "argument --vehicles: expected an integer in [1, 1000], got 'many'"),
    (["--airframe", "blimp"], "argument --airframe: invalid choice"),
])
def test_every_argument_is_range_checked_before_the_ready_banner(args, says):
    r = subprocess.run(CMD + args, capture_output=True, text=True, timeout=60)
    assert says in one_line_refusal(r, "swarm-emulator")


def test_bad_files_are_refused_in_one_line(tmp_path):
    bad_world = tmp_path / "w.toml"
    bad_world.write_text("this is = not [valid toml\n")
    a_file = tmp_path / "plain"
    a_file.write_text("x")
    cases = [(["--world", str(bad_world)], str(bad_world)),
             (["--signing-key", str(tmp_path / "missing.key")], "No such file"),
             (["--signing-key", str(tmp_path / "key{sysid}"), "--vehicles", "2"], "key1"),
             (["--truth-log", str(a_file / "truth.jsonl"), "--bind-base", "0", "--send-base", "-1"], "truth log")]
    for args, says in cases:
        r = subprocess.run(CMD + args, capture_output=True, text=True, timeout=60)
        assert says in one_line_refusal(r, "swarm-emulator"), args


def test_exit_summary_carries_the_counters_of_the_run():
    import os
    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    p, ready = start("--vehicles", "1", "--speed", "5", "--bind-base", "0", "--send-base", "-1", "--telemetry-hz", "10")
    port = ready["vehicles"][0]["bind_port"]
    mav = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        for _ in range(5):
            gcs.sendto(mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav), ("127.0.0.1", port))
        gcs.sendto(b"\xfd\x09garbage", ("127.0.0.1", port))
        gcs.sendto(mav.command_long_encode(1, 1, 400, 0, float("nan"), 0, 0, 0, 0, 0, 0).pack(mav), ("127.0.0.1", port))
        # the arm command's answer: the emulator has read all 7 datagrams (a fixed sleep would be a guess on a busy
        # machine)
        gcs.settimeout(5.0)
        deadline, acked = time.monotonic() + 10.0, False
        while not acked:
            assert time.monotonic() < deadline, "no COMMAND_ACK for the arm command"
            data, _ = gcs.recvfrom(65535)
            acked = any(m.get_type() == "COMMAND_ACK" and m.command == 400 for m in mav.parse_buffer(data) or [])
    p.send_signal(signal.SIGINT)
    assert p.wait(10) == 0
    c = json.loads(p.stderr.read().strip().splitlines()[-1])["counters"]
    assert c["messages"] == 6 and c["malformed"] >= 1 and c["sent"] > 0 and c["datagrams"] == 7


def test_swarm_eval_and_swarm_export_refuse_bad_files_in_one_line(tmp_path):
    import hashlib
    import shutil

    smoke = Path(__file__).parent / "data" / "policy_smoke"
    eval_cmd = [sys.executable, "-m", "policies.evaluate", "--episodes", "1", "--policy"]
    export_cmd = [sys.executable, "-m", "policies.export", "--out", str(tmp_path / "out"), "--checkpoint"]
    truncated = tmp_path / "truncated"
    shutil.copytree(smoke, truncated)
    graph = truncated / "leader.onnx"
    graph.write_bytes(graph.read_bytes()[:200])
    r = subprocess.run(eval_cmd + [str(truncated)], capture_output=True, text=True, timeout=120)
    assert "does not match the manifest's sha256" in one_line_refusal(r, "swarm-eval")
    manifest = json.loads((truncated / "manifest.json").read_text())  # a manifest that vouches for the cut file
    manifest["files"]["leader"]["sha256"] = hashlib.sha256(graph.read_bytes()).hexdigest()
    (truncated / "manifest.json").write_text(json.dumps(manifest))
    r = subprocess.run(eval_cmd + [str(truncated)], capture_output=True, text=True, timeout=120)
    assert "cannot load policy" in one_line_refusal(r, "swarm-eval") and "leader.onnx" in r.stderr
    r = subprocess.run(eval_cmd + [str(tmp_path / "nowhere")], capture_output=True, text=True, timeout=120)
    assert "no such file or folder" in one_line_refusal(r, "swarm-eval")
    r = subprocess.run(export_cmd + [str(tmp_path / "missing.pt")], capture_output=True, text=True, timeout=120)
    assert "no such file" in one_line_refusal(r, "swarm-export")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"PK\x03\x04 not really a checkpoint")
    r = subprocess.run(export_cmd + [str(corrupt)], capture_output=True, text=True, timeout=120)
    assert "cannot read it" in one_line_refusal(r, "swarm-export")

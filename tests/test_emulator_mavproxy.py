"""MAVProxy 1.8.75 against the ArduPilot flavour over loopback UDP: connects without a human, falls back from
MAVLink FTP to the parameter protocol and fetches every parameter, and switches the copter to GUIDED."""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sim.emulator import Emulator

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


class MAVProxyProcess:
    """mavproxy.py in a subprocess; its output lines are collected by a reader thread."""

    def __init__(self, port: int, cwd: Path, extra: list[str], stdin: bool = False):
        self.lines: queue.Queue[str] = queue.Queue()
        self.log: list[str] = []
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen([sys.executable, str(MAVPROXY), f"--master=udpout:127.0.0.1:{port}", "--no-state",
                                   *extra], cwd=cwd, env=env, text=True, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.put(line.rstrip())

    def expect(self, text: str, timeout: float = 20.0) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            self.log.append(line)
            if text in line:
                return line
        raise AssertionError(f"MAVProxy never printed {text!r}; output:\n" + "\n".join(self.log))

    def send(self, command: str):
        self.p.stdin.write(command + "\n")
        self.p.stdin.flush()

    def close(self):
        self.p.terminate()
        try:
            self.p.wait(5)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait(5)


@pytest.fixture
def emulator():
    emu = Emulator(flavour="ardupilot", vehicles=1, bind_base=0, send_base=None, speed=1.0, telemetry_hz=10).start()
    yield emu
    emu.stop()


def test_mavproxy_non_interactive_connects_and_fetches_parameters(emulator, tmp_path):
    port = emulator.ready_info["vehicles"][0]["bind_port"]
    mp = MAVProxyProcess(port, tmp_path, ["--non-interactive", "--cmd", "set heartbeat 1"])
    try:
        mp.expect("online system 1")
        mp.expect("Mode STABILIZE")
        n = len(emulator.sessions[0].vehicle.params)
        mp.expect(f"Received {n} parameters", timeout=25.0)  # after MAVLink FTP was declined
    finally:
        mp.close()
    assert emulator.counters()["malformed"] == 0


def test_mavproxy_sets_guided_and_a_parameter(emulator, tmp_path):
    port = emulator.ready_info["vehicles"][0]["bind_port"]
    mp = MAVProxyProcess(port, tmp_path, [], stdin=True)  # commands come from this script, not a person
    try:
        mp.expect("online system 1")
        mp.send("mode GUIDED")
        mp.expect("GUIDED>")
        assert emulator.vehicle_state(0)["mode"] == "GUIDED"
        mp.expect("Received", timeout=25.0)
        mp.send("param set GUID_TIMEOUT 2.5")
        end = time.monotonic() + 15  # at once when idle; MAVProxy and the emulator may both be starved on a busy host
        while emulator.sessions[0].vehicle.params["GUID_TIMEOUT"] != pytest.approx(2.5):
            assert time.monotonic() < end, "PARAM_SET never arrived"
            time.sleep(0.05)
        # the PARAM_VALUE echo reaches MAVProxy's table a moment later (longer on a loaded machine):
        # ask again until it shows, within a bound
        end = time.monotonic() + 15
        while True:
            mp.send("param show GUID_TIMEOUT")
            try:
                mp.expect("GUID_TIMEOUT     2.5", timeout=1.0)
                break
            except AssertionError:
                if time.monotonic() > end:
                    raise
    finally:
        mp.close()


MISSION_FILE = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t47.397742\t8.545594\t488.0\t1
1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t20.0\t1
2\t0\t3\t16\t0\t0\t0\t0\t47.398742\t8.546594\t20.0\t1
3\t0\t3\t16\t0\t0\t0\t0\t47.399742\t8.545594\t25.0\t1
4\t0\t3\t20\t0\t0\t0\t0\t0\t0\t0\t1
"""
FENCE_FILE = """QGC WPL 110
0\t0\t0\t5001\t4\t0\t0\t0\t47.3970\t8.5440\t0\t1
1\t0\t0\t5001\t4\t0\t0\t0\t47.3990\t8.5440\t0\t1
2\t0\t0\t5001\t4\t0\t0\t0\t47.3990\t8.5480\t0\t1
3\t0\t0\t5001\t4\t0\t0\t0\t47.3970\t8.5480\t0\t1
"""


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavproxy_wp_load_and_fence_load_get_an_answer(flavour, tmp_path):
    """`wp load` and `fence load` upload over the mission protocol and end in MISSION_ACK ACCEPTED; `wp list` reads
    the mission back."""
    (tmp_path / "mission.txt").write_text(MISSION_FILE)
    (tmp_path / "fence.txt").write_text(FENCE_FILE)
    emu = Emulator(flavour=flavour, vehicles=1, bind_base=0, send_base=None, speed=1.0, telemetry_hz=10).start()
    mp = MAVProxyProcess(emu.ready_info["vehicles"][0]["bind_port"], tmp_path, [], stdin=True)
    try:
        mp.expect("online system 1")
        mp.send(f"wp load {tmp_path / 'mission.txt'}")
        mp.expect("Got MISSION_ACK: TYPE_MISSION: ACCEPTED")
        mp.send(f"fence load {tmp_path / 'fence.txt'}")
        mp.expect("Got MISSION_ACK: TYPE_FENCE: ACCEPTED")
        store = emu.sessions[0].missions
        assert [it.command for it in store.items[0]] == [16, 22, 16, 16, 20]
        assert [it.command for it in store.items[1]] == [5001] * 4 and store.items[1][2].x == 473990000
        mp.send("wp list")
        mp.expect("16 3 47.3997420000 8.5455940000 25.000000")  # the fourth item, back from the vehicle
    finally:
        mp.close()
        emu.stop()


def test_mavproxy_mode_command_on_px4_fails_inside_mavproxy_and_long_do_set_mode_works(tmp_path):
    """Why `mode OFFBOARD` cannot work against any PX4 (docs/emulator.md): MAVProxy 1.8.75 hands pymavlink's
    set_mode_px4 the (base_mode, main, sub) tuple from px4_map instead of the mode name, so the command dies inside
    MAVProxy ("required argument is not a float") and nothing is sent. MAV_CMD_DO_SET_MODE by hand is the way."""
    emu = Emulator(flavour="px4", vehicles=1, bind_base=0, send_base=None, speed=1.0, telemetry_hz=10).start()
    mp = MAVProxyProcess(emu.ready_info["vehicles"][0]["bind_port"], tmp_path, [], stdin=True)
    try:
        mp.expect("online system 1")
        mp.send("mode POSCTL")
        mp.expect("ERROR in command ['POSCTL']: required argument is not a float")
        assert emu.vehicle_state(0)["mode"] == "HOLD"
        mp.send("long DO_SET_MODE 1 3")  # base mode CUSTOM_MODE_ENABLED, PX4 main mode 3 = POSCTL
        mp.expect("Got COMMAND_ACK: DO_SET_MODE: ACCEPTED")
        mp.expect("POSCTL>")
        assert emu.vehicle_state(0)["mode"] == "POSCTL"
    finally:
        mp.close()
        emu.stop()

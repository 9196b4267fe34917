"""The unicycle airframe stays identical to the kinematics swarm-sitl has always flown (the sim-to-SITL fidelity
rests on it): a fixed script of real MAVLink frames, delivered over loopback UDP to the emulator's own sockets and
stepped tick by tick, must reproduce a trace recorded before the airframes existed. Two runs on one machine agree to
the last bit; against the stored trace, recorded on another CPU, to 1e-9 (numpy's vectorised sin, cos and hypot
differ in the last bit between CPUs with and without AVX-512, about 1e-14 here: a behaviour change moves the trace
by far more).

Regenerate (only when the unicycle's behaviour is meant to change): `python tests/test_emulator_unicycle_trace.py`."""

from __future__ import annotations

import math
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav2  # noqa: E402

from sim.emulator import Emulator  # noqa: E402
from sim.worlds import load_world  # noqa: E402

TRACE = Path(__file__).parent / "data" / "emulator_unicycle_trace.npz"
TICK = 1.0 / 50.0
VEL_YAWRATE, ACC_YAWRATE, VEL_TRACK = 1479, 1087, 3527
NAN = math.nan
UNICYCLE = {"airframe": "unicycle"}


class Script:
    """Sends frames from a GCS socket straight into each vehicle's link, and lets the emulator read them at once."""

    def __init__(self, emu: Emulator):
        self.emu = emu
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mav2.MAVLink(None, srcSystem=255, srcComponent=190)

    def send(self, i: int, msg) -> None:
        sess = self.emu.sessions[i]
        link = sess.links[0]
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", link.port))
        deadline = time.monotonic() + 2.0
        while True:  # loopback delivers before sendto returns; the loop is only a guard
            before = link.counters.datagrams
            self.emu._on_readable(sess, link)
            if link.counters.datagrams > before or time.monotonic() > deadline:
                break
        while self._drain():
            pass

    def _drain(self) -> bool:
        self.sock.setblocking(False)
        try:
            self.sock.recv(65535)
            return True
        except BlockingIOError:
            return False

    def command(self, i: int, cmd: int, *p: float) -> None:
        p = list(p) + [0.0] * (7 - len(p))
        self.send(i, self.mav.command_long_encode(i + 1, 1, cmd, 0, *p))

    def setpoint(self, i: int, mask: int, vn=0.0, ve=0.0, vz=0.0, an=0.0, ae=0.0, yaw=0.0, yaw_rate=0.0, frame=1):
        self.send(i, self.mav.set_position_target_local_ned_encode(0, i + 1, 1, frame, mask, 0, 0, 0, vn, ve, vz, an, ae,
                                                                   0, yaw, yaw_rate))

    def param(self, i: int, name: str, value: float) -> None:
        self.send(i, self.mav.param_set_encode(i + 1, 1, name.encode(), value, mav2.MAV_PARAM_TYPE_REAL32))

    def close(self) -> None:
        self.sock.close()


def _setpoint_for(k: int, i: int, step: int) -> dict:
    """A varied but fixed setpoint: vehicle i at control step `step` of segment k."""
    phase = 0.37 * i + 0.11 * step
    if k == 0:  # velocity + yaw rate with an altitude hold vz, as swarm-sitl's agents send
        return dict(mask=VEL_YAWRATE, vn=12.0 + 6.0 * math.sin(phase), ve=4.0 * math.cos(phase), vz=-0.3 * math.sin(phase),
                    yaw_rate=0.6 * math.sin(1.3 * phase))
    if k == 1:  # acceleration + yaw rate (swarm-sitl --setpoint acceleration)
        return dict(mask=ACC_YAWRATE, an=2.5 * math.cos(phase), ae=2.0 * math.sin(phase), yaw_rate=-0.4 * math.cos(phase))
    if k == 2:  # velocity, yaw following the vector, body frame
        return dict(mask=VEL_TRACK, vn=14.0, ve=3.0 * math.sin(phase), frame=8)
    return dict(mask=VEL_YAWRATE, vn=2.0, ve=1.0, yaw_rate=0.2)  # below the speed floor


def trace(flavour: str, start_at_spawn_state: bool) -> dict[str, np.ndarray]:
    """Fly the script and return the fleet state after every tick (and the episode's step records)."""
    # the trace was recorded with the spawn's course check off (it was off by default then): the same spawn
    world = load_world("world5", follower_spawn_clear_s=0.0)
    emu = Emulator(flavour=flavour, world=world, seed=3, bind_base=0, send_base=None, speed=1.0,
                   start_at_spawn_state=start_at_spawn_state, episode_steps=400, **UNICYCLE)
    emu.open()
    sc = Script(emu)
    states, alts, omegas = [], [], []

    def run(ticks: int) -> None:
        for _ in range(ticks):
            emu._physics(TICK, time.monotonic())
            states.append(emu.state.copy())
            omegas.append(emu.omega.copy())
            alts.append([s.vehicle.altitude for s in emu.sessions])

    try:
        for i in range(emu.n):
            sc.param(i, "COM_OF_LOSS_T" if flavour == "px4" else "GUID_TIMEOUT", 60.0)  # no wall-clock failsafe
            if flavour == "ardupilot":
                sc.command(i, 176, 1, 4)
            sc.command(i, 400, 1)
            sc.command(i, 22, *([NAN] * 7) if flavour == "px4" else (0, 0, 0, 0, 0, 0, 0))
        run(int(25.0 / TICK))  # the climb
        for i in range(emu.n):
            sc.setpoint(i, **_setpoint_for(0, i, 0))
            if flavour == "px4":
                sc.command(i, 176, 1, 6)
        for k in range(4):
            for step in range(40):
                for i in range(emu.n):
                    sc.setpoint(i, **_setpoint_for(k, i, step))
                run(5)
        for i in range(emu.n):  # hold: brake below the floor
            sc.command(i, 176, *((1, 4, 3) if flavour == "px4" else (1, 17)))
        run(250)
    finally:
        emu._close_links()
        sc.close()
    steps = np.array([[[v["x"], v["y"], v["v"], v["psi"], v["alt"]] for v in r["vehicles"]] for r in emu.truth_records])
    return {"state": np.array(states), "omega": np.array(omegas), "alt": np.array(alts), "steps": steps}


CASES = [("px4", True), ("px4", False), ("ardupilot", True)]


TRACE_ATOL = 1e-9  # the recorded trace, across CPUs (module docstring)


@pytest.mark.parametrize("flavour,spawn_start", CASES)
def test_unicycle_trace_matches_the_recorded_one(flavour, spawn_start):
    ref = np.load(TRACE)
    got = trace(flavour, spawn_start)
    key = f"{flavour}_{int(spawn_start)}"
    assert got["steps"].shape[0] > 100  # the episode ran: the trace covers what the step scoring sees
    for name, arr in got.items():
        assert arr.shape == ref[f"{key}_{name}"].shape, f"{key} {name}"
        np.testing.assert_allclose(arr, ref[f"{key}_{name}"], rtol=0, atol=TRACE_ATOL, err_msg=f"{key} {name}")
    again = trace(flavour, spawn_start)
    for name, arr in got.items():  # deterministic on one machine: to the last bit
        np.testing.assert_array_equal(arr, again[name], err_msg=f"{key} {name} (second run)")


if __name__ == "__main__":
    out = {}
    for flavour, spawn_start in CASES:
        for name, arr in trace(flavour, spawn_start).items():
            out[f"{flavour}_{int(spawn_start)}_{name}"] = arr
    np.savez_compressed(TRACE, **out)
    print(f"wrote {TRACE} ({TRACE.stat().st_size} bytes)", file=sys.stderr)

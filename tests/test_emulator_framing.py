"""The vectorised telemetry path (sim.emulator.fleet_telemetry + framing) sends exactly what pymavlink would: for
fleets in varied states (both flavours and airframes, wind, tilt, vehicles near obstacles, modes and arming mixed),
every fast-path frame is compared byte for byte with pymavlink's frame of the per-vehicle builder at the same
sequence number, and decoded by pymavlink; and the vectorised proximity sectors equal sim.contract's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.contract import obstacle_distance_sectors
from sim.emulator import Emulator
from sim.emulator.fleet_telemetry import FAST, obstacle_sectors
from sim.emulator.mavlink import mavlink
from sim.emulator.telemetry import BUILDERS, Geodetic


def scramble(emu: Emulator, rng: np.random.Generator) -> None:
    """Put the fleet in a varied state, as flight would."""
    n = emu.n
    obstacles = emu.episode.active_obstacles()
    emu.state[:, 0] = rng.uniform(-50, 750, n)
    emu.state[:, 1] = rng.uniform(-50, 650, n)
    near = obstacles[rng.integers(len(obstacles), size=n // 2)] + rng.normal(0, 30, (n // 2, 2))
    emu.state[: n // 2, 0:2] = near  # half of them with something in sensor range
    emu.state[:, 2] = rng.uniform(0, 30, n)
    emu.state[:, 3] = rng.uniform(-math.pi, math.pi, n)
    emu.state[0, 2] = 0.05  # below GPS_RAW_INT's course threshold
    emu.omega[:] = rng.uniform(-1, 1, n)
    modes = list(emu.flavour.modes)
    for k, s in enumerate(emu.sessions):
        v = s.vehicle
        v.armed = bool(k % 3)
        v.mode = modes[k % len(modes)]
        v.altitude = float(rng.uniform(0, 60)) if v.armed else 0.0
        v.climb_rate_now = float(rng.uniform(-2, 2))
    fleet = emu.fleet
    if fleet.kind == "multirotor":
        fleet.vel = rng.normal(0, 8, (n, 2))
        fleet.tilt = rng.uniform(-0.6, 0.6, (n, 2))
    elif fleet.wind is not None:
        fleet._carried = rng.random(n) < 0.5
        fleet.wind.step(0.02)


@pytest.mark.parametrize("kw", [
    dict(flavour="px4", airframe="unicycle"),
    dict(flavour="ardupilot", airframe="multirotor", wind_speed=4.0, wind_gust=1.0),
    dict(flavour="px4", airframe="unicycle", wind_speed=5.0, wind_from_deg=200.0),
    dict(flavour="px4", airframe="multirotor", home=Geodetic(-33.9, 179.999, 12.0)),  # across the antimeridian
])
def test_fast_frames_are_pymavlinks_frames(kw):
    emu = Emulator(world="world5", vehicles=40, bind_base=0, send_base=None, seed=5, **kw)
    rng = np.random.default_rng(1)
    for trial in range(3):
        scramble(emu, rng)
        emu.emu_time = 12.345 + 7.1 * trial
        boot_ms = int(round(emu.emu_time * 1000))
        kin = emu.fast.kinematics()
        idx = np.arange(emu.n)
        for name in FAST:
            packer = emu.fast.packers[name]
            seq = rng.integers(0, 256, emu.n).astype(np.uint8)
            fast = packer.frames(emu.fast.payload(name, idx, boot_ms, kin), seq, emu.fast.sysid, 1)
            for i, frame in enumerate(fast):
                mav = mavlink.MAVLink(None, srcSystem=i + 1, srcComponent=1)
                mav.seq = int(seq[i])
                slow = BUILDERS[name](mav, emu._snapshot(i)).pack(mav)
                assert frame == slow, (name, i, mav.decode(bytearray(frame)), mav.decode(bytearray(slow)))
                assert mav.decode(bytearray(frame)).get_type() == name


def test_vectorised_sectors_are_the_contracts():
    rng = np.random.default_rng(3)
    obstacles = rng.uniform(0, 300, (7, 2))
    states = np.column_stack([rng.uniform(0, 300, 200), rng.uniform(0, 300, 200), rng.uniform(0, 30, 200),
                              rng.uniform(-4, 4, 200)])
    got = obstacle_sectors(states, obstacles)
    want = np.array([obstacle_distance_sectors(s, obstacles) for s in states])
    np.testing.assert_array_equal(got, want)
    assert (got <= 10_000).any()  # something was in range
    np.testing.assert_array_equal(obstacle_sectors(states, np.zeros((0, 2))),
                                  np.array([obstacle_distance_sectors(s, np.zeros((0, 2))) for s in states]))

"""The multirotor airframe through a real pymavlink client over loopback UDP: zero velocity hovers, the velocity
follows its setpoint as a first-order lag of the configured time constant, tilt limits the acceleration, position
targets are flown to and held, RTL and LAND bring the vehicle home / down and disarm it, OFFBOARD entered during
TAKEOFF flies at once and stays, TAKEOFF is refused in the air, a setpoint below the ground is clamped and said so,
and the unicycle's clamped setpoint is announced once and counted."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"  # before pymavlink's first import: it picks the framing then (a later agent signs)
from pymavlink import mavutil  # noqa: E402
from test_emulator_pymavlink import (PX4_OFFBOARD, VEL_YAWRATE, Client, enter_setpoint_mode, port_of, sample,
                                     started_emulators, take_off)

from sim.contract import LEADER, limits_for
from sim.emulator.wind import WindConfig, WindField

POS_HOLD = 0b110111111000 | 1024 | 2048  # x, y, z only (yaw and yaw rate ignored)
POS_VEL = 0b110111000000  # x, y, z with vx, vy, vz as feed-forward
MR = {"airframe": "multirotor"}


@pytest.fixture
def make():
    yield from started_emulators()


def fly_until(c: Client, emu, cond, seconds: float, **sp) -> None:
    """Stream `sp` until cond() holds (or fail after `seconds` of wall time)."""
    assert c.stream_until(cond, seconds, **sp), emu.vehicle_state(0)


def heartbeat_while_streaming(c: Client, seconds: float = 10.0, **sp):
    """The vehicle's next HEARTBEAT, read while `sp` keeps streaming: heartbeats come about once a second of wall
    time, and with the stream stopped the offboard-loss failsafe (COM_OF_LOSS_T, 1 s of wall time) may switch the
    mode before the next one is sent."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        c.setpoint(**sp)
        hb = c.m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.05)
        if hb is not None and hb.get_srcComponent() == 1:
            return hb
    raise AssertionError(f"no HEARTBEAT within {seconds} s")


def wait_for(emu, cond, seconds: float, c: Client | None = None) -> None:
    end = time.monotonic() + seconds
    while not cond():
        assert time.monotonic() < end, emu.vehicle_state(0)
        if c is not None:
            c.drain()
        time.sleep(0.02)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_zero_velocity_hovers_where_the_unicycle_flies_at_its_floor(make, flavour):
    for airframe in ("multirotor", "unicycle"):
        emu = make(flavour=flavour, vehicles=1, airframe=airframe)
        c = Client(port_of(emu))
        alt = take_off(c, flavour, emu)
        enter_setpoint_mode(c, flavour, mask=VEL_YAWRATE, vn=10.0)
        c.stream(0.3, mask=VEL_YAWRATE, vn=10.0)
        c.stream(1.0, mask=VEL_YAWRATE)  # (0, 0, 0): 10 s emulated
        a = emu.vehicle_state(0)
        c.stream(0.2, mask=VEL_YAWRATE)
        b = emu.vehicle_state(0)
        if airframe == "multirotor":
            assert b["v"] < 0.05 and math.hypot(b["x"] - a["x"], b["y"] - a["y"]) < 0.2
            assert b["alt"] == pytest.approx(alt, abs=0.05) and b["armed"] and b["mode"] == a["mode"]
            assert emu.counters()["setpoints_clamped"] == 0
        else:  # the paper's kinematics: nothing flies below v_min, and the emulator says so
            assert b["v"] == pytest.approx(limits_for(LEADER).v_min)
            assert emu.counters()["setpoints_clamped"] > 10
            assert sum("flown at 10.0 (unicycle)" in t for t in c.texts) == 1, c.texts
        c.close()
        emu.stop()


def test_velocity_follows_a_first_order_lag_of_the_time_constant(make):
    tau = 0.6
    emu = make(flavour="px4", vehicles=1, velocity_tau=tau, telemetry_hz=50.0, **MR)
    c = Client(port_of(emu))
    take_off(c, "px4", emu)
    enter_setpoint_mode(c, "px4", mask=VEL_YAWRATE, vn=0.5)
    c.stream(0.5, mask=VEL_YAWRATE, vn=0.5)  # settled at 0.5 m/s
    for _ in range(3):
        c.setpoint(mask=VEL_YAWRATE, vn=2.0)  # a step small enough to stay below the tilt limit
    samples = []

    def spanned() -> bool:  # a sample once the step is under way, and one a time constant later (emulated time)
        under_way = [s[0] for s in samples if 2.0 - s[3] < 1.4]
        return bool(under_way) and samples[-1][0] >= under_way[0] + tau

    end = time.monotonic() + 30  # 0.1 s of wall time when idle; the deadline only bounds a failure (a busy host)
    while not spanned():
        assert time.monotonic() < end, samples[-3:]
        c.setpoint(mask=VEL_YAWRATE, vn=2.0)
        samples.append(sample(c))
    t = np.array([s[0] for s in samples])
    gap = 2.0 - np.array([s[3] for s in samples])
    k = np.flatnonzero(gap < 1.4)[0]  # a sample once the step is under way, and one a time constant later
    j = np.flatnonzero(t >= t[k] + tau)[0]
    assert gap[j] == pytest.approx(gap[k] * math.exp(-(t[j] - t[k]) / tau), abs=0.02)
    c.close()


def test_tilt_limits_the_acceleration_and_shows_in_the_attitude(make):
    emu = make(flavour="px4", vehicles=1, velocity_tau=0.3, tilt_max_deg=30.0, telemetry_hz=50.0, **MR)
    c = Client(port_of(emu))
    take_off(c, "px4", emu)
    enter_setpoint_mode(c, "px4", mask=VEL_YAWRATE, vn=0.0)
    st = emu.vehicle_state(0)
    forward_n, forward_e = math.sin(st["psi"]), math.cos(st["psi"])  # along the nose
    sp = dict(mask=VEL_YAWRATE, vn=20.0 * forward_n, ve=20.0 * forward_e)
    samples, pitches = [], []
    end = time.monotonic() + 10.0  # 0.3 s of wall time when idle: a bound of the loop, which ends at 15 m/s
    while time.monotonic() < end and (not samples or samples[-1][3] < 15.0):
        c.setpoint(**sp)
        m = c.recv(("LOCAL_POSITION_NED", "ATTITUDE"))
        if m.get_type() == "ATTITUDE":  # with the speed it was sent at (the latest position sample's)
            pitches.append((samples[-1][3] if samples else 0.0, m.pitch, m.roll))
        else:
            samples.append((m.time_boot_ms / 1000.0, 0.0, 0.0, math.hypot(m.vx, m.vy)))
    rates = [(b[3] - a[3]) / (b[0] - a[0]) for a, b in zip(samples, samples[1:])
             if b[0] > a[0] and 1.0 < a[3] and b[3] < 12.0]  # well inside the saturated part of the step
    limit = 9.80665 * math.tan(math.radians(30.0))
    assert len(rates) >= 3 and max(rates) == pytest.approx(limit, rel=0.02) and min(rates) > 0.9 * limit
    during = [(pitch, roll) for v, pitch, roll in pitches if 1.0 < v < 12.0]
    assert during and all(math.degrees(p) == pytest.approx(-30.0, abs=0.5) for p, _ in during)  # nose down at the limit
    assert all(abs(r) < 0.01 for _, r in during)
    c.close()


def test_a_position_target_is_flown_to_and_held(make):
    emu = make(flavour="px4", vehicles=1, **MR)
    c = Client(port_of(emu))
    take_off(c, "px4", emu)
    st = emu.vehicle_state(0)
    goal_n, goal_e, goal_alt = st["y"] + 40.0, st["x"] - 30.0, st["alt"] + 5.0  # LOCAL_NED: x north, y east
    c.m.mav.set_position_target_local_ned_send(0, 1, 1, 1, POS_HOLD, goal_n, goal_e, -goal_alt, 0, 0, 0, 0, 0, 0, 0, 0)
    c.drain()
    assert c.command(176, 1, 6) == 0
    end = time.monotonic() + 30  # only bounds a failure: the flight takes emulated time, which a busy host stretches
    while True:
        c.m.mav.set_position_target_local_ned_send(0, 1, 1, 1, POS_HOLD, goal_n, goal_e, -goal_alt, 0, 0, 0, 0, 0, 0, 0,
                                                   0)
        c.drain()
        s = emu.vehicle_state(0)
        if math.hypot(s["y"] - goal_n, s["x"] - goal_e) < 0.1 and abs(s["alt"] - goal_alt) < 0.05 and s["v"] < 0.05:
            break
        assert time.monotonic() < end, s
        time.sleep(0.05)
    assert s["mode"] == "OFFBOARD" and emu.counters()["rejected"] == 0
    c.close()


@pytest.mark.parametrize("airframe", ["multirotor", "unicycle"])
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_rtl_returns_home_lands_and_disarms(make, flavour, airframe):
    emu = make(flavour=flavour, vehicles=1, speed=25.0, airframe=airframe)
    c = Client(port_of(emu))
    # return at the current altitude, not the default 60 m / 15 m, to keep the test short
    name, value = ("RTL_RETURN_ALT", 0.0) if flavour == "px4" else ("RTL_ALT", 30.0)
    c.m.mav.param_set_send(1, 1, name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    c.recv(("PARAM_VALUE",), cond=lambda p: p.param_id == name)
    assert c.command(20) == mavutil.mavlink.MAV_RESULT_DENIED  # RTL on the ground: nowhere to return from
    take_off(c, flavour, emu)
    home = emu.sessions[0].vehicle.home
    enter_setpoint_mode(c, flavour, mask=VEL_YAWRATE, vn=12.0, ve=5.0)
    # at least 30 m out, in emulated time (a stall of a slow machine would leave a fixed wall window short of it)
    def away_m() -> float:
        s = emu.vehicle_state(0)
        return math.hypot(s["x"] - home[0], s["y"] - home[1])
    assert c.stream_until(lambda: away_m() > 30.0, 30.0, mask=VEL_YAWRATE, vn=12.0, ve=5.0), away_m()
    if flavour == "px4":
        assert c.command(20) == 0  # MAV_CMD_NAV_RETURN_TO_LAUNCH
    else:
        assert c.command(176, 1, 6) == 0  # DO_SET_MODE RTL, as MAVSDK's return_to_launch asks ArduCopter
    c.recv(("HEARTBEAT",), cond=lambda h: h.get_srcComponent() == 1 and h.custom_mode == (84148224 if flavour == "px4"
                                                                                        else 6))
    wait_for(emu, lambda: not emu.vehicle_state(0)["armed"], 20.0, c)
    c.idle_until(lambda: any("Landing detected" in t for t in c.texts), 10.0)  # the STATUSTEXT of the landing is on its way
    end = emu.vehicle_state(0)
    assert end["alt"] == 0.0 and math.hypot(end["x"] - home[0], end["y"] - home[1]) < 3.0
    hb = c.recv(("HEARTBEAT",), cond=lambda h: h.get_srcComponent() == 1 and not h.base_mode & 128)
    assert hb is not None
    c.recv(("EXTENDED_SYS_STATE",), cond=lambda m: m.landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND)
    assert any("home reached" in t for t in c.texts) and any("Landing detected" in t for t in c.texts)
    c.close()


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_land_descends_where_it_is_and_disarms(make, flavour):
    emu = make(flavour=flavour, vehicles=1, speed=25.0, **MR)
    c = Client(port_of(emu))
    take_off(c, flavour, emu)
    enter_setpoint_mode(c, flavour, mask=VEL_YAWRATE, vn=8.0)
    c.stream(0.2, mask=VEL_YAWRATE, vn=8.0)
    assert c.command(21, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    at = emu.vehicle_state(0)
    wait_for(emu, lambda: not emu.vehicle_state(0)["armed"], 20.0, c)
    c.idle_until(lambda: any("Landing detected" in t for t in c.texts), 10.0)  # the STATUSTEXT of the landing is on its way
    end = emu.vehicle_state(0)
    assert end["alt"] == 0.0 and end["mode"] == "LAND"
    # it brakes (8 m/s at the tilt or acceleration limit) and holds that point on the way down
    assert math.hypot(end["x"] - at["x"], end["y"] - at["y"]) < 15.0
    assert any("Landing detected" in t for t in c.texts)
    c.close()


def test_offboard_during_takeoff_flies_at_once_and_stays_offboard(make):
    emu = make(flavour="px4", vehicles=1, **MR)
    c = Client(port_of(emu))
    assert c.command(400, 1) == 0
    assert c.command(22, *([math.nan] * 7)) == 0
    # the stream PX4 needs before OFFBOARD (TAKEOFF ignores it) runs while the climb passes 2 m, so that OFFBOARD is
    # asked for the moment it does: the climb's last 18 m take only 0.7 s of wall time at speed 10, which a stall of
    # a busy host between "above 2 m" and the mode switch would otherwise eat
    fly_until(c, emu, lambda: emu.vehicle_state(0)["alt"] > 2.0, 30.0, mask=VEL_YAWRATE, vn=15.0)
    assert emu.vehicle_state(0)["mode"] == "TAKEOFF"
    assert c.command(176, 1, 6) == 0
    climb_alt = emu.vehicle_state(0)["alt"]
    assert climb_alt < 19.0  # still well below the 20 m takeoff altitude
    fly_until(c, emu, lambda: emu.vehicle_state(0)["v"] > 14.0, 30.0, mask=VEL_YAWRATE, vn=15.0)
    t_off = emu.emu_time
    # 15 s emulated (1.5 s of wall time when idle): longer than the rest of the climb would have taken
    assert c.stream_until(lambda: emu.emu_time >= t_off + 15.0, 30.0, mask=VEL_YAWRATE, vn=15.0)
    st = emu.vehicle_state(0)
    assert st["mode"] == "OFFBOARD" and st["v"] == pytest.approx(15.0, abs=0.05)
    assert st["alt"] == pytest.approx(climb_alt, abs=0.5)  # vz = 0: the altitude where OFFBOARD took over
    assert heartbeat_while_streaming(c, mask=VEL_YAWRATE, vn=15.0).custom_mode == PX4_OFFBOARD
    c.close()


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_takeoff_is_refused_in_the_air(make, flavour):
    emu = make(flavour=flavour, vehicles=1, **MR)
    c = Client(port_of(emu))
    alt = take_off(c, flavour, emu)
    refused = mavutil.mavlink.MAV_RESULT_DENIED if flavour == "px4" else mavutil.mavlink.MAV_RESULT_FAILED
    assert c.command(22, 0, 0, 0, 0, 0, 0, 80.0) == refused
    c.idle_until(lambda: any("Takeoff denied" in t for t in c.texts), 10.0)  # sent with the ACK, read a moment later
    c.idle(0.3)
    assert emu.vehicle_state(0)["alt"] == pytest.approx(alt) and any("Takeoff denied" in t for t in c.texts)
    c.close()


def test_a_setpoint_below_the_ground_is_clamped_to_it_and_said_so(make):
    emu = make(flavour="px4", vehicles=1, speed=20.0, **MR)
    c = Client(port_of(emu))
    take_off(c, "px4", emu)
    mask = 1 | 2 | 32 | 64 | 128 | 256 | 1024 | 2048  # vx, vy (0, 0) and z: 100 m below home

    def send():
        c.m.mav.set_position_target_local_ned_send(0, 1, 1, 1, mask, 0, 0, 100.0, 0, 0, 0, 0, 0, 0, 0, 0)
        c.drain()

    for _ in range(5):
        send()
    assert c.command(176, 1, 6) == 0
    end = time.monotonic() + 30  # only bounds a failure: the descent takes emulated time, which a busy host stretches
    while emu.vehicle_state(0)["alt"] > 0.0:
        assert time.monotonic() < end, emu.vehicle_state(0)
        send()
        time.sleep(0.05)
    for _ in range(10):
        send()
        time.sleep(0.02)
    st = emu.vehicle_state(0)
    assert st["alt"] == 0.0 and st["armed"]  # on the ground, not under it
    assert emu.counters()["setpoints_clamped"] >= 15
    assert sum("below ground" in t for t in c.texts) == 1, c.texts
    c.close()


def test_unicycle_reports_its_speed_range_as_parameters(make):
    emu = make(flavour="ardupilot", vehicles=2, airframe="unicycle")
    c = Client(port_of(emu, 1), sysid=2)
    got = {}
    for name in ("SIM_AIRFRAME", "SIM_V_MIN", "SIM_V_MAX"):
        c.m.mav.param_request_read_send(2, 1, name.encode(), -1)
        got[name] = c.recv(("PARAM_VALUE",), cond=lambda p, n=name: p.param_id == n).param_value
    lim = limits_for(1)  # vehicle 2 is a follower
    assert got == {"SIM_AIRFRAME": 0.0, "SIM_V_MIN": lim.v_min, "SIM_V_MAX": lim.v_max}
    c.close()


def test_wind_hold_is_rejected_by_the_multirotor_and_carries_the_unicycle(make):
    wind = dict(wind_speed=4.0, wind_from_deg=270.0)  # from the west: blows towards +x (east)
    emu = make(flavour="px4", vehicles=1, speed=20.0, **MR, **wind)
    c = Client(port_of(emu))
    take_off(c, "px4", emu)
    a = emu.vehicle_state(0)
    c.idle(1.5)  # 30 s emulated in HOLD: the velocity loop has learnt the wind
    b = emu.vehicle_state(0)
    assert math.hypot(b["x"] - a["x"], b["y"] - a["y"]) < 1.5 and b["v"] < 0.1
    c.close()
    emu.stop()
    emu = make(flavour="px4", vehicles=1, airframe="unicycle", **wind)
    c = Client(port_of(emu))
    take_off(c, "px4", emu)
    enter_setpoint_mode(c, "px4", mask=VEL_YAWRATE, vn=12.0)
    c.stream(0.2, mask=VEL_YAWRATE, vn=12.0)
    # at 12 m/s (0.07 s of wall time when idle: streamed on until then, a busy host stretches the emulated time)
    assert c.stream_until(lambda: abs(emu.vehicle_state(0)["v"] - 12.0) < 1e-3, 30.0, mask=VEL_YAWRATE, vn=12.0)
    lp = c.recv(("LOCAL_POSITION_NED",))
    st = emu.vehicle_state(0)
    # ground velocity = airspeed along the heading + the wind
    assert (lp.vy, lp.vx) == pytest.approx((12.0 * math.cos(st["psi"]) + 4.0, 12.0 * math.sin(st["psi"])), abs=0.05)
    c.close()


def test_gusts_are_seeded():
    cfg = WindConfig(speed=3.0, from_deg=45.0, gust=1.5, gust_tau=2.0, seed=7)
    a, b, other = WindField(cfg, 4), WindField(cfg, 4), WindField(WindConfig(3.0, 45.0, 1.5, 2.0, seed=8), 4)
    seq_a = np.array([a.step(0.02).copy() for _ in range(3000)])
    seq_b = np.array([b.step(0.02).copy() for _ in range(3000)])
    np.testing.assert_array_equal(seq_a, seq_b)
    assert not np.allclose(seq_a[-1], other.step(0.02))
    mean = seq_a.reshape(-1, 2).mean(axis=0)
    assert mean == pytest.approx(cfg.steady(), abs=0.6)  # 60 s of 2 s-correlated gusts around the steady wind
    assert 0.8 < seq_a[:, :, 0].std() < 2.2


def test_tracking_compensation_cancels_the_velocity_lag(make):
    """The agent's lag-compensated velocity setpoints (swarm_bridge.setpoints, tracking_tau) against the real
    multirotor: a closed loop at the agent's 10 Hz, reading LOCAL_POSITION_NED and sending what to_setpoint makes of
    a constant acceleration u = 2 m/s^2 along a fixed heading. Uncompensated, each tick asks for the measured speed
    plus u * DT and the lag delivers a fraction (1 - exp(-DT / tau)) of that, so the speed ramps several times slower
    than the unicycle's (measured: about 4 m/s behind after 1.5 s); compensated with the true tau, it keeps up."""
    from sim.contract import DT
    from swarm_bridge.setpoints import to_setpoint

    tau, u, psi = 0.6, 2.0, math.pi / 2  # world heading north: NED velocity (v, 0)
    errors = {}
    for comp in (0.0, tau):
        # speed 1: this thread closes the loop in wall time, and a stall of it on a busy host costs the compensated
        # loop in proportion to the speed (seen at speed 2: 0.26 m/s behind, against the bound of about 0.39)
        emu = make(flavour="px4", vehicles=1, velocity_tau=tau, telemetry_hz=50.0, speed=1.0, **MR)
        c = Client(port_of(emu))
        # a quick climb: at speed 1 the default 2.5 m/s to 20 m would take 8 s of wall time
        c.m.mav.param_set_send(1, 1, b"MPC_TKO_SPEED", 10.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        c.recv(("PARAM_VALUE",), cond=lambda p: p.param_id == "MPC_TKO_SPEED")
        take_off(c, "px4", emu)
        enter_setpoint_mode(c, "px4", mask=VEL_YAWRATE, vn=10.0)
        c.stream(3.0, mask=VEL_YAWRATE, vn=10.0)  # 3 s emulated: settled at 10 m/s
        lp = c.recv(("LOCAL_POSITION_NED",))
        t0 = t_next = lp.time_boot_ms / 1000.0
        v0 = math.hypot(lp.vx, lp.vy)
        gaps, done = [], False
        while not done:
            # every sample counts towards the gaps, but the loop acts on the newest only, as the agent does: a test
            # thread that fell behind the 50 Hz stream would otherwise steer by the past and measure itself
            queued = [c.recv(("LOCAL_POSITION_NED",))]
            while (m := c.m.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
                queued.append(m)
            for lp in queued:
                t = lp.time_boot_ms / 1000.0
                if t - t0 > 1.5:
                    gaps.append(v0 + u * (t - t0) - math.hypot(lp.vx, lp.vy))  # the unicycle's speed ramp minus the vehicle's
                done = done or t - t0 > 3.0
            v = math.hypot(lp.vx, lp.vy)
            if not done and t >= t_next:
                sp = to_setpoint("velocity", v, psi, u, 0.0, LEADER, 20.0, 20.0, tracking_tau=comp,
                                 velocity_ne=(lp.vx, lp.vy))
                c.setpoint(mask=VEL_YAWRATE, vn=sp.vn, ve=sp.ve)
                t_next += DT
        c.close()
        errors[comp] = float(np.mean(gaps))
    print("mean speed behind the ramp, m/s, by tracking_tau:", errors)
    assert errors[0.0] > 2.0 * u * tau, errors  # far behind: more than twice the open-loop lag u * tau
    assert abs(errors[tau]) < 0.1 * errors[0.0], errors

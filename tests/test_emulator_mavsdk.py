"""MAVSDK 4.1 (mavsdk.asyncio) flies the emulator over loopback UDP, both flavours: discovery, health and
armability, arm, takeoff, offboard body velocity + yaw speed with telemetry that follows the unicycle, and
offboard stop to hold."""

from __future__ import annotations

import asyncio
import math

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed, VelocityNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from sim.contract import LEADER, limits_for
from sim.emulator import Emulator
from swarm_bridge.ports import free_udp_port

SPEED = 5.0
FORWARD, YAW_SPEED_DEG = 12.0, 10.0  # m/s, deg/s (a right turn)


async def first(gen, cond=lambda x: True, timeout=10.0):
    async def scan():
        async for item in gen:
            if cond(item):
                return item
    try:
        return await asyncio.wait_for(scan(), timeout)
    finally:
        await gen.aclose()


async def wait_until(pred, timeout=10.0):
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not pred():
        assert loop.time() < end, "condition not met in time"
        await asyncio.sleep(0.05)


@pytest.mark.parametrize("flavour,url_kind", [("px4", "udpin"), ("ardupilot", "udpout")])
async def test_mavsdk_flies_offboard_body_velocity(flavour, url_kind):
    if url_kind == "udpin":  # the PX4 convention: the vehicle sends to the port the client listens on
        listen = free_udp_port()
        emu = Emulator(flavour=flavour, vehicles=2, bind_base=0, send_ports=[listen, None], speed=SPEED, telemetry_hz=20)
        url = f"udpin://127.0.0.1:{listen}"
    else:  # the client sends first; the emulator replies to whoever talks to its port
        emu = Emulator(flavour=flavour, vehicles=2, bind_base=0, send_base=None, speed=SPEED, telemetry_hz=20)
        url = None
    emu.start()
    try:
        url = url or f"udpout://127.0.0.1:{emu.ready_info['vehicles'][0]['bind_port']}"
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
            await mavsdk.add_any_connection(url)
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None and await system.get_system_id() == 1
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            health = await first(tel.subscribe_health(), lambda h: h.is_armable and h.is_home_position_ok)
            assert health.is_gyrometer_calibration_ok and health.is_global_position_ok and health.is_local_position_ok

            await act.arm()
            await first(tel.subscribe_armed(), lambda a: a)
            await act.takeoff()
            await first(tel.subscribe_in_air(), lambda a: a)
            await wait_until(lambda: emu.vehicle_state(0)["landed_state"] == 2 and emu.vehicle_state(0)["v"] == 0.0)
            rel_alt = (await tel.position()).relative_altitude_m
            assert rel_alt == pytest.approx(emu.vehicle_state(0)["alt"], abs=0.05) and rel_alt > 1.0

            await off.set_velocity_body(VelocityBodyYawspeed(FORWARD, 0.0, 0.0, YAW_SPEED_DEG))
            await off.start()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
            # telemetry moves as the unicycle does: speed as commanded (10 -> 12 m/s takes 2/3 s at the leader's
            # 3 m/s^2), velocity along the heading, heading turning at the commanded yaw speed (rates from the
            # emulated ATTITUDE timestamps)
            speed = lambda v: math.hypot(v.north_m_s, v.east_m_s)  # noqa: E731
            await first(tel.subscribe_velocity_ned(), lambda v: abs(speed(v) - FORWARD) < 0.05)
            # the velocity read between two attitudes (each subscription a new stream through mavsdk_server, which a
            # busy machine delays by emulated tenths of a second): its course lies between their headings
            a = await first(tel.subscribe_attitude_euler())
            vel = await first(tel.subscribe_velocity_ned())
            a_after = await first(tel.subscribe_attitude_euler())
            t_emu = emu.emu_time  # 1.5 s emulated more (0.3 s of wall time when idle, longer on a busy host)
            await wait_until(lambda: emu.emu_time >= t_emu + 1.5)
            b = await first(tel.subscribe_attitude_euler())
            assert speed(vel) == pytest.approx(FORWARD, abs=0.05)
            assert abs(vel.down_m_s) < 0.01
            course = math.degrees(math.atan2(vel.east_m_s, vel.north_m_s))
            turned = math.remainder(a_after.yaw_deg - a.yaw_deg, 360)  # a right turn: >= 0
            # (1 degree either side: 0.1 s of the turn, a stream period or two of emulated time)
            assert -1.0 <= math.remainder(course - a.yaw_deg, 360) <= turned + 1.0, (a.yaw_deg, course, a_after.yaw_deg)
            dt = (b.timestamp_us - a.timestamp_us) / 1e6
            assert dt > 0.5
            rate = math.remainder(b.yaw_deg - a.yaw_deg, 360) / dt
            assert rate == pytest.approx(YAW_SPEED_DEG, rel=0.02)
            assert emu.vehicle_state(0)["v"] == pytest.approx(FORWARD)
            assert emu.vehicle_state(0)["v"] <= limits_for(LEADER).v_max

            await off.stop()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            assert emu.vehicle_state(0)["mode"] == ("HOLD" if flavour == "px4" else "BRAKE")
            await wait_until(lambda: emu.vehicle_state(0)["v"] == 0.0, timeout=15.0)  # braked to a hover
            assert emu.vehicle_state(1)["armed"] is False  # the other vehicle was not touched
    finally:
        emu.stop()


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_mavsdk_multirotor_offboard_during_takeoff_hover_rtl_and_land(flavour):
    """A MAVSDK user's session on the multirotor airframe: offboard started while the takeoff still climbs flies
    the body velocity at once and stays OFFBOARD (no HOLD when the climb would have ended); a zero velocity hovers;
    return_to_launch brings it home, down and disarmed; after a second takeoff, land() lands and disarms it."""
    emu = Emulator(flavour=flavour, vehicles=1, bind_base=0, send_base=None, speed=SPEED, telemetry_hz=20,
                   airframe="multirotor")
    emu.start()
    try:
        url = f"udpout://127.0.0.1:{emu.ready_info['vehicles'][0]['bind_port']}"
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
            await mavsdk.add_any_connection(url)
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            await first(tel.subscribe_health(), lambda h: h.is_armable and h.is_home_position_ok)
            # return at the altitude it is at. MAVSDK 4.1 sets ArduPilot 4.7's RTL_ALT_M; the flavour is ArduCopter
            # 4.5, whose RTL_ALT (cm) a 4.5 user sets as a parameter
            if flavour == "px4":
                await act.set_return_to_launch_altitude(0.0)
            else:
                await ParamAsync(system).set_param_float("RTL_ALT", 30.0)
            home = emu.sessions[0].vehicle.home

            await act.arm()
            await act.takeoff()
            await wait_until(lambda: emu.vehicle_state(0)["alt"] > 1.0)
            assert emu.vehicle_state(0)["landed_state"] == 3  # still climbing
            await off.set_velocity_body(VelocityBodyYawspeed(FORWARD, 0.0, 0.0, 0.0))
            await off.start()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
            alt_then = emu.vehicle_state(0)["alt"]
            await wait_until(lambda: emu.vehicle_state(0)["v"] > FORWARD - 0.1, timeout=15.0)
            t_emu = emu.emu_time  # 10 s emulated (2 s of wall time when idle): the climb to 20 m would have ended long ago
            await wait_until(lambda: emu.emu_time >= t_emu + 10.0, timeout=30.0)
            st = emu.vehicle_state(0)
            assert st["mode"] == ("OFFBOARD" if flavour == "px4" else "GUIDED")
            assert st["v"] == pytest.approx(FORWARD, abs=0.05) and st["alt"] == pytest.approx(alt_then, abs=1.0)
            assert (await first(tel.subscribe_flight_mode())) == FlightMode.OFFBOARD

            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await wait_until(lambda: emu.vehicle_state(0)["v"] < 0.05, timeout=15.0)
            a = emu.vehicle_state(0)
            await asyncio.sleep(0.4)
            b = emu.vehicle_state(0)
            assert math.hypot(b["x"] - a["x"], b["y"] - a["y"]) < 0.1 and b["alt"] == pytest.approx(a["alt"], abs=0.05)

            await act.return_to_launch()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.RETURN_TO_LAUNCH)
            await first(tel.subscribe_armed(), lambda armed: not armed, timeout=30.0)
            st = emu.vehicle_state(0)
            assert st["alt"] == 0.0 and math.hypot(st["x"] - home[0], st["y"] - home[1]) < 3.0
            assert not (await first(tel.subscribe_in_air()))

            await act.arm()
            await act.takeoff()
            await first(tel.subscribe_in_air(), lambda a: a)
            await wait_until(lambda: emu.vehicle_state(0)["landed_state"] == 2 and emu.vehicle_state(0)["alt"] > 1.5)
            await act.land()
            await first(tel.subscribe_armed(), lambda armed: not armed, timeout=30.0)
            assert emu.vehicle_state(0)["alt"] == 0.0
    finally:
        emu.stop()

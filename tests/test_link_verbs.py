"""The link's flight-controller verbs (arm, takeoff, start_setpoints, hold, land) against the real emulator in both
flavours over loopback UDP: each is accepted and leaves the vehicle where the family's rules say (PX4: TAKEOFF mode
then HOLD, altitude as AMSL; ArduCopter: GUIDED, altitude above home), so the agent's state machine needs no
autopilot names, only the family's capability flags."""

from __future__ import annotations

import asyncio
import time

import pytest

from sim.emulator import Emulator
from swarm_bridge.link import MavLink
from swarm_bridge.mavlink_dialect import mavlink
from swarm_bridge.modes import ARDUPILOT, PX4

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED


async def until(cond, seconds: float) -> None:
    end = time.monotonic() + seconds
    while not cond():
        assert time.monotonic() < end, "timed out"
        await asyncio.sleep(0.02)


@pytest.mark.parametrize("flavour,family", [("px4", PX4), ("ardupilot", ARDUPILOT)])
def test_verbs_fly_a_vehicle_up_hold_and_land(flavour, family):
    emu = Emulator(vehicles=1, flavour=flavour, bind_base=0, send_base=None, speed=10.0, airframe="multirotor").start()
    port = emu.ready_info["vehicles"][0]["bind_port"]

    async def fly() -> None:
        link = MavLink(f"udpout:127.0.0.1:{port}")
        await link.open()
        try:
            await link.wait_heartbeat(10.0)
            st = link.state
            assert link.family is family
            await until(lambda: st.healthy and st.has_position and st.home_amsl is not None, 10.0)
            if family.takeoff_in_setpoint_mode:
                assert await link.start_setpoints() == ACCEPTED
            assert await link.arm() == ACCEPTED
            await until(lambda: st.armed, 5.0)
            assert await link.takeoff(12.0) == ACCEPTED
            await until(lambda: link.takeoff_done(12.0), 20.0)
            assert abs(st.altitude - 12.0) < 1.0, st.altitude
            assert st.mode == ("HOLD" if family is PX4 else "GUIDED")  # PX4 left TAKEOFF for HOLD at the altitude
            if family.stream_before_mode:  # PX4 takes OFFBOARD only onto a live setpoint stream
                from swarm_bridge.setpoints import to_setpoint
                for _ in range(20):
                    link.send_setpoint(to_setpoint("velocity", 0.0, 0.0, 0.0, 0.0, 0, st.altitude, 12.0))
                    await asyncio.sleep(0.02)
            assert await link.start_setpoints() == ACCEPTED
            await until(lambda: st.mode == family.setpoint_mode, 5.0)
            assert await link.hold() == ACCEPTED
            await until(lambda: st.mode == family.hold_mode, 5.0)
            assert await link.land() == ACCEPTED
            await until(lambda: not st.armed, 30.0)  # down and disarmed
            assert st.altitude < 0.5
        finally:
            link.close()

    try:
        asyncio.run(fly())
    finally:
        emu.stop()

"""COMMAND_LONG / COMMAND_INT and SET_MODE: what each command does to a vehicle and the MAV_RESULT it earns.

Every command gets a COMMAND_ACK (the caller sends it); commands not implemented here earn UNSUPPORTED."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol

from sim.emulator.mavlink import (RESULT_ACCEPTED, RESULT_DENIED, RESULT_UNSUPPORTED, mavlink)
from sim.emulator.telemetry import NAME_BY_ID, StreamSchedule
from sim.emulator.vehicle import FORCE_DISARM_MAGIC, Vehicle

if TYPE_CHECKING:
    from sim.emulator.transport import Link


class VehicleContext(Protocol):
    """What command handling needs from the emulator for one vehicle."""

    vehicle: Vehicle
    schedule: StreamSchedule
    emu_time: float
    now_wall: float

    def send_named(self, name: str, link: Link) -> None: ...


def _mode_result(ctx: VehicleContext, mode: str | None) -> int:
    if mode is None:
        return RESULT_UNSUPPORTED
    return ctx.vehicle.request_mode(mode, ctx.now_wall)


def _message_interval(ctx: VehicleContext, msg_id: float, interval_us: float) -> int:
    if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
        return RESULT_DENIED
    name = NAME_BY_ID.get(int(msg_id))
    if name is None or name in ("HEARTBEAT", "AUTOPILOT_VERSION"):
        return RESULT_UNSUPPORTED
    if interval_us == 0:
        ctx.schedule.reset_default(name, ctx.emu_time)
    elif interval_us < 0:
        ctx.schedule.set_rate(name, 0.0, ctx.emu_time)
    else:
        ctx.schedule.set_rate(name, min(1e6 / interval_us, 1000.0), ctx.emu_time)  # 1 kHz cap: no self-inflicted flood
    return RESULT_ACCEPTED


def _request_message(ctx: VehicleContext, link, msg_id: float) -> int:
    if not math.isfinite(msg_id):
        return RESULT_DENIED
    name = NAME_BY_ID.get(int(msg_id))
    if name is None:
        return RESULT_UNSUPPORTED
    ctx.send_named(name, link)
    return RESULT_ACCEPTED


def handle_command(ctx: VehicleContext, link: Link, command: int, p: list[float]) -> int:
    """Carry out one command (p = param1..param7) and return its MAV_RESULT."""
    veh = ctx.vehicle
    if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
        if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
            return RESULT_DENIED
        return veh.arm(p[0] == 1.0, force=math.isfinite(p[1]) and int(p[1]) == FORCE_DISARM_MAGIC)
    if command == mavlink.MAV_CMD_DO_SET_MODE:
        return _mode_result(ctx, veh.flavour.mode_from_do_set_mode(p[0], p[1], p[2]))
    if command == mavlink.MAV_CMD_NAV_TAKEOFF:
        return veh.takeoff(p[6])
    if command == mavlink.MAV_CMD_NAV_LAND:
        return veh.land()
    if command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        return veh.return_to_launch()
    if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
        return _message_interval(ctx, p[0], p[1])
    if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
        name = NAME_BY_ID.get(int(p[0])) if math.isfinite(p[0]) else None
        if name is None:
            return RESULT_UNSUPPORTED
        link.send(link.mav.message_interval_encode(int(p[0]), ctx.schedule.interval_us(name)))
        return RESULT_ACCEPTED
    if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
        return _request_message(ctx, link, p[0])
    if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        ctx.send_named("AUTOPILOT_VERSION", link)
        return RESULT_ACCEPTED
    if command == mavlink.MAV_CMD_GET_HOME_POSITION:
        ctx.send_named("HOME_POSITION", link)
        return RESULT_ACCEPTED
    return RESULT_UNSUPPORTED


def handle_set_mode(ctx: VehicleContext, msg: mavlink.MAVLink_set_mode_message) -> int:
    """The SET_MODE message (deprecated but still sent by MAVProxy and pymavlink's set_mode)."""
    if not int(msg.base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return RESULT_UNSUPPORTED
    return _mode_result(ctx, ctx.vehicle.flavour.mode_name(int(msg.custom_mode)))

"""SET_POSITION_TARGET_LOCAL_NED: validating a setpoint and turning it into the unicycle's [u, omega] each tick.

Frames and type masks are MAVLink's (a set bit ignores a field); the frame conversions and the velocity / yaw
tracking laws are sim.contract's, so the unicycle airframe flies exactly the simulator's kinematics. Horizontal
position targets are decoded too; only the multirotor airframe flies them (sim.emulator.airframes)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.contract import (
    body_to_ned,
    limits_for,
    ned_velocity_to_world,
    turn_rate_from_ned,
    velocity_setpoint_to_action,
    world_to_ned,
    yaw_setpoint_to_turn_rate,
)
from sim.emulator.mavlink import mavlink

# type_mask bits: a set bit means "ignore this field".
IGNORE_PX, IGNORE_PY, IGNORE_PZ = 1, 2, 4
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 8, 16, 32
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 64, 128, 256
FORCE_SET = 512
IGNORE_YAW, IGNORE_YAW_RATE = 1024, 2048

LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)

# Sanity bounds: anything beyond is hostile or broken input, never something to fly.
MAX_SPEED = 100.0  # m/s
MAX_ACCEL = 100.0  # m/s^2
MAX_YAW_RATE = 20.0  # rad/s
MAX_ABS_YAW = 4 * math.pi
MAX_Z = 10_000.0  # m
MAX_XY = 100_000.0  # m, a horizontal position target


class SetpointRejected(ValueError):
    """A setpoint that is dropped (and counted) instead of flown; the message says why."""


@dataclass
class Setpoint:
    """A decoded horizontal setpoint plus its vertical part, ready to be tracked."""

    kind: str  # "velocity", "acceleration" or "position" (a horizontal position target alone)
    speed: float = 0.0  # |v_sp| horizontal (velocity kind)
    direction: float = 0.0  # world heading of the velocity / acceleration vector
    accel: float = 0.0  # |a| horizontal (acceleration kind)
    yaw_mode: str = "track"  # "rate", "absolute" or "track" (steer toward the vector's direction)
    yaw_rate_ned: float = 0.0
    yaw_ned: float = 0.0
    u_hold: float = 0.0  # the acceleration chosen on arrival and held (velocity kind)
    altitude_target: float | None = None  # m up, from a z position setpoint
    climb_rate: float | None = None  # m/s up, from vz
    position: tuple[float, float] | None = None  # world (x, y) target, whenever x and y were given
    velocity_ff: tuple[float, float] | None = None  # world (vx, vy) feed-forward of a position target


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def decode_setpoint(msg: mavlink.MAVLink_set_position_target_local_ned_message, yaw_ned_now: float, altitude_now: float,
                    position_now: tuple[float, float] = (0.0, 0.0)) -> Setpoint:
    """Validate a SET_POSITION_TARGET_LOCAL_NED and express it in the world frame (body frames rotated by the
    current yaw; offset and body frames' positions relative to `position_now`, world x, y). Raises SetpointRejected
    for NaN/inf, out-of-range values, unknown frames or unsupported masks."""
    frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
    if frame not in LOCAL_FRAMES + BODY_FRAMES:
        raise SetpointRejected(f"frame {frame} not supported")
    use_vel = not mask & (IGNORE_VX | IGNORE_VY)
    use_acc = not mask & (IGNORE_AX | IGNORE_AY)
    use_pos = not mask & (IGNORE_PX | IGNORE_PY)
    if not use_vel and use_acc and mask & FORCE_SET:
        raise SetpointRejected("force setpoints are not supported")  # as ArduCopter
    if not (use_vel or use_acc or use_pos):
        raise SetpointRejected(f"type_mask {mask:#x}: needs a horizontal position, velocity or acceleration")
    if not (use_vel or use_acc):
        sp = Setpoint(kind="position")
        _decode_position(sp, msg, frame, yaw_ned_now, position_now)
        _decode_yaw(sp, msg, mask)
        _decode_vertical(sp, msg, mask, frame, altitude_now, use_vel=False)
        return sp
    sp_yaw_mode = "track"
    if not mask & IGNORE_YAW_RATE:
        sp_yaw_mode = "rate"
    elif not mask & IGNORE_YAW:
        sp_yaw_mode = "absolute"
    if use_vel:
        hx, hy, hmax = float(msg.vx), float(msg.vy), MAX_SPEED
    else:
        hx, hy, hmax = float(msg.afx), float(msg.afy), MAX_ACCEL
    if not _finite(hx, hy) or math.hypot(hx, hy) > hmax:
        raise SetpointRejected("horizontal vector not finite or out of range")
    yaw_rate, yaw = float(msg.yaw_rate), float(msg.yaw)
    if sp_yaw_mode == "rate" and not (_finite(yaw_rate) and abs(yaw_rate) <= MAX_YAW_RATE):
        raise SetpointRejected("yaw rate not finite or out of range")
    if sp_yaw_mode == "absolute" and not (_finite(yaw) and abs(yaw) <= MAX_ABS_YAW):
        raise SetpointRejected("yaw not finite or out of range")
    if frame in BODY_FRAMES:  # body forward/right -> north/east
        hx, hy = (float(v) for v in body_to_ned(hx, hy, yaw_ned_now))
    magnitude, direction = ned_velocity_to_world(hx, hy)
    sp = Setpoint(kind="velocity" if use_vel else "acceleration", direction=float(direction),
                  yaw_mode=sp_yaw_mode, yaw_rate_ned=yaw_rate if sp_yaw_mode == "rate" else 0.0,
                  yaw_ned=yaw if sp_yaw_mode == "absolute" else 0.0)
    if use_vel:
        sp.speed = float(magnitude)
    else:
        sp.accel = float(magnitude)
    _decode_vertical(sp, msg, mask, frame, altitude_now, use_vel)
    if use_pos:  # position and velocity together: the velocity is the position target's feed-forward
        _decode_position(sp, msg, frame, yaw_ned_now, position_now)
        if use_vel:
            sp.velocity_ff = (sp.speed * math.cos(sp.direction), sp.speed * math.sin(sp.direction))
    return sp


def _decode_vertical(sp: Setpoint, msg, mask: int, frame: int, altitude_now: float, use_vel: bool) -> None:
    if not mask & IGNORE_PZ:
        z = float(msg.z)
        if not (_finite(z) and abs(z) <= MAX_Z):
            raise SetpointRejected("z not finite or out of range")
        sp.altitude_target = -z if frame == mavlink.MAV_FRAME_LOCAL_NED else altitude_now - z
    elif use_vel and not mask & IGNORE_VZ:
        vz = float(msg.vz)
        if not (_finite(vz) and abs(vz) <= MAX_SPEED):
            raise SetpointRejected("vz not finite or out of range")
        sp.climb_rate = -vz


def _decode_yaw(sp: Setpoint, msg, mask: int) -> None:
    """Yaw of a position-only target: a rate, an absolute yaw, or (neither) hold the current heading."""
    if not mask & IGNORE_YAW_RATE:
        rate = float(msg.yaw_rate)
        if not (_finite(rate) and abs(rate) <= MAX_YAW_RATE):
            raise SetpointRejected("yaw rate not finite or out of range")
        sp.yaw_mode, sp.yaw_rate_ned = "rate", rate
    elif not mask & IGNORE_YAW:
        yaw = float(msg.yaw)
        if not (_finite(yaw) and abs(yaw) <= MAX_ABS_YAW):
            raise SetpointRejected("yaw not finite or out of range")
        sp.yaw_mode, sp.yaw_ned = "absolute", yaw
    else:
        sp.yaw_mode = "hold"


def _decode_position(sp: Setpoint, msg, frame: int, yaw_ned_now: float, position_now: tuple[float, float]) -> None:
    """World (x, y) of the target: LOCAL_NED is absolute; LOCAL_OFFSET_NED an offset in north / east; the body
    frames an offset forward / right of the vehicle."""
    px, py = float(msg.x), float(msg.y)
    if not (_finite(px, py) and abs(px) <= MAX_XY and abs(py) <= MAX_XY):
        raise SetpointRejected("position not finite or out of range")
    if frame == mavlink.MAV_FRAME_LOCAL_NED:
        sp.position = (py, px)  # north, east -> world x east, y north
        return
    if frame in BODY_FRAMES:
        px, py = (float(v) for v in body_to_ned(px, py, yaw_ned_now))
    sp.position = (position_now[0] + py, position_now[1] + px)


def on_arrival(sp: Setpoint, v: float, role: int) -> None:
    """Pick the acceleration a velocity setpoint holds until the next one (design: no overshoot)."""
    if sp.kind == "velocity":
        sp.u_hold, _ = velocity_setpoint_to_action(v, sp.speed, 0.0, role)


def setpoint_control(sp: Setpoint, v: float, psi: float, role: int, tick: float) -> tuple[float, float]:
    """Physical [u, omega] that tracks `sp` from speed v, heading psi over one physics tick."""
    lim = limits_for(role)
    if sp.kind == "velocity":
        u = sp.u_hold
        gap = sp.speed - v
        if u * gap <= 0.0:  # reached (or passed) the commanded speed: stop accelerating
            u = 0.0
        elif abs(u) * tick > abs(gap):  # the last tick lands exactly on the commanded speed
            u = gap / tick
    else:
        along = sp.accel * math.cos(sp.direction - psi)
        u = along
    if sp.yaw_mode == "rate":
        omega = float(np.clip(turn_rate_from_ned(sp.yaw_rate_ned), -lim.omega_max, lim.omega_max))
    elif sp.yaw_mode == "absolute":
        omega = yaw_setpoint_to_turn_rate(psi, sp.yaw_ned, role, dt=tick)
    elif sp.kind == "velocity":
        omega = yaw_setpoint_to_turn_rate(psi, float(world_to_ned(0.0, 0.0, sp.direction)[3]), role, dt=tick)
    else:  # acceleration only: the lateral component turns the unicycle (a_perp = v * omega)
        lateral = sp.accel * math.sin(sp.direction - psi)
        omega = float(np.clip(lateral / max(v, lim.v_min), -lim.omega_max, lim.omega_max))
    return float(u), float(omega)

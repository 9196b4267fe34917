"""The setpoint converter: a policy action [u m/s^2, omega rad/s] -> one SET_POSITION_TARGET_LOCAL_NED.

Velocity + yaw rate (type_mask 1479, frame LOCAL_NED) by default, acceleration + yaw rate (1087) on request, both
in docs/mavlink.md; the horizontal part is sim.contract's action_to_velocity_setpoint, so the emulator inverts exactly
what the simulator flies. Altitude is held per vehicle. A non-finite or out-of-range action is refused, not clipped:
it means the policy is broken, and the agent must hold instead of flying it.

Tracking compensation (decision, beyond the paper; docs/emulator.md): the policy was trained on vehicles that reach
every setpoint within one tick. A multirotor's velocity loop is closer to a first-order lag of time constant tau, so
its velocity trails the policy's intent and the formation with it. With `tracking_tau` > 0 the velocity setpoint
inverts that lag for one control period: from the measured velocity vector v0, the setpoint v_sp with which a
first-order loop lands exactly on the intended velocity v* after DT is v0 + (v* - v0) / (1 - exp(-DT / tau))
(deadbeat over one tick). What it cannot undo: the vehicle's acceleration and tilt limits, which clip large
corrections (a 30 m/s turn at the policy's full turn rate needs more lateral acceleration than a 35-degree tilt
gives), and a tau that is wrong for the vehicle (too large overshoots, too small under-compensates)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.contract import (DT, action_to_velocity_setpoint, limits_for, turn_rate_to_ned, world_velocity_to_ned)

FRAME_LOCAL_NED = 1
MASK_VELOCITY_YAW_RATE = 1479  # 0x05C7: vx vy vz + yaw rate
MASK_ACCEL_YAW_RATE = 1087  # 0x043F: ax ay az + yaw rate
SETPOINT_KINDS = ("velocity", "acceleration")
ACTION_TOLERANCE = 1e-3  # relative: float32 graphs land a hair outside tanh * limit
ALTITUDE_GAIN = 1.0  # 1/s: vz = -gain * altitude error, a gentle first-order hold
MAX_CLIMB_RATE = 1.0  # m/s the altitude hold may ask for


class ActionRefused(ValueError):
    """A policy output the agent will not fly; the message says why."""


@dataclass(frozen=True)
class Setpoint:
    """The fields of one SET_POSITION_TARGET_LOCAL_NED (NED, SI)."""

    type_mask: int
    vn: float = 0.0
    ve: float = 0.0
    vd: float = 0.0
    an: float = 0.0
    ae: float = 0.0
    ad: float = 0.0
    yaw_rate: float = 0.0
    frame: int = FRAME_LOCAL_NED


def check_action(u: float, omega: float, role: int) -> tuple[float, float]:
    """Return (u, omega) as floats if finite and within the role's limits, else raise ActionRefused."""
    u, omega = float(u), float(omega)
    if not (math.isfinite(u) and math.isfinite(omega)):
        raise ActionRefused(f"policy output not finite: u={u}, omega={omega}")
    lim = limits_for(role)
    if abs(u) > lim.u_max * (1 + ACTION_TOLERANCE) or abs(omega) > lim.omega_max * (1 + ACTION_TOLERANCE):
        raise ActionRefused(f"policy output out of range: u={u:.3f} (|u| <= {lim.u_max}), omega={omega:.3f} "
                            f"(|omega| <= {lim.omega_max:.3f})")
    return u, omega


def altitude_hold_vd(altitude: float, target: float) -> float:
    """NED down-velocity that brings `altitude` (m up) back to `target`."""
    climb = max(-MAX_CLIMB_RATE, min(MAX_CLIMB_RATE, ALTITUDE_GAIN * (target - altitude)))
    return -climb


def lag_compensated(target_ne: tuple[float, float], velocity_ne: tuple[float, float], tracking_tau: float,
                    v_max: float, dt: float = DT) -> tuple[float, float]:
    """The NED (north, east) velocity setpoint that brings a first-order velocity loop of time constant tracking_tau
    from velocity_ne to target_ne in one period dt, its length capped at v_max (the vehicle clips it there too)."""
    gain = 1.0 / -math.expm1(-dt / tracking_tau)  # 1 / (1 - exp(-dt / tau)), > 1
    vn = velocity_ne[0] + (target_ne[0] - velocity_ne[0]) * gain
    ve = velocity_ne[1] + (target_ne[1] - velocity_ne[1]) * gain
    speed = math.hypot(vn, ve)
    if speed > v_max:
        vn, ve = vn * v_max / speed, ve * v_max / speed
    return vn, ve


def velocity_yaw_rate(v: float, psi: float, u: float, omega: float, role: int, altitude: float, target_altitude: float,
                      dt: float = DT, tracking_tau: float = 0.0,
                      velocity_ne: tuple[float, float] | None = None) -> Setpoint:
    """Velocity + yaw rate: the speed reached after one step along the current heading, and the turn rate.

    With tracking_tau > 0 and the measured NED velocity, the setpoint is lag-compensated (module docstring)."""
    u, omega = check_action(u, omega, role)
    vn, ve, yaw_rate = action_to_velocity_setpoint(v, psi, u, omega, role, dt)
    if tracking_tau > 0 and velocity_ne is not None and all(math.isfinite(c) for c in velocity_ne):
        vn, ve = lag_compensated((vn, ve), velocity_ne, tracking_tau, limits_for(role).v_max, dt)
    return Setpoint(MASK_VELOCITY_YAW_RATE, vn=vn, ve=ve, vd=altitude_hold_vd(altitude, target_altitude), yaw_rate=yaw_rate)


def accel_yaw_rate(v: float, psi: float, u: float, omega: float, role: int, dt: float = DT) -> Setpoint:
    """Acceleration + yaw rate: u along the heading (trimmed so the speed stays in the role's range after one step)
    plus the centripetal v * omega across it, so a vehicle whose velocity follows its heading turns at omega."""
    u, omega = check_action(u, omega, role)
    lim = limits_for(role)
    u = min(max(u, (lim.v_min - v) / dt), (lim.v_max - v) / dt) if v >= lim.v_min else u
    u = max(-lim.u_max, min(lim.u_max, u))
    lateral = max(v, 0.0) * omega  # m/s^2 towards the left of the heading (CCW turn)
    an_u, ae_u = world_velocity_to_ned(u, psi)
    an_l, ae_l = world_velocity_to_ned(lateral, psi + math.pi / 2)
    return Setpoint(MASK_ACCEL_YAW_RATE, an=float(an_u + an_l), ae=float(ae_u + ae_l),
                    yaw_rate=float(turn_rate_to_ned(omega)))


def to_setpoint(kind: str, v: float, psi: float, u: float, omega: float, role: int, altitude: float,
                target_altitude: float, dt: float = DT, tracking_tau: float = 0.0,
                velocity_ne: tuple[float, float] | None = None) -> Setpoint:
    """The setpoint of `kind` ('velocity' or 'acceleration') for action [u, omega] at state (v, psi, altitude);
    tracking_tau and the measured NED velocity lag-compensate a velocity setpoint (module docstring)."""
    if kind == "velocity":
        return velocity_yaw_rate(v, psi, u, omega, role, altitude, target_altitude, dt, tracking_tau, velocity_ne)
    if kind == "acceleration":
        return accel_yaw_rate(v, psi, u, omega, role, dt)
    raise ValueError(f"unknown setpoint kind {kind!r}: expected one of {SETPOINT_KINDS}")

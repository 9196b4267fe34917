"""Airframes: how the fleet moves horizontally each physics tick, given what each vehicle's autopilot asks for.

Each vehicle's state machine (sim.emulator.vehicle) decides every tick *what* it wants horizontally, a Guidance:
stay on the ground, stop and hold, fly the client's setpoint, or fly to a point (RTL). The airframe decides *how*
the vehicle moves:

- `unicycle`: the paper's kinematics (sim.contract.step_dynamics, eq. 1), exactly as the simulator and the policy
  know them: speed along the heading within [v_min, v_max] while flying setpoints, at most u_max along and
  omega_max across. This is the airframe swarm-sitl flies by default, and it must stay identical to what it
  always was (tests/test_emulator_unicycle_trace.py: to 1e-9 across CPUs, bit for bit on one).
- `multirotor`: a multirotor under PX4 / ArduCopter position control. The velocity follows its setpoint as a
  first-order lag of time constant `velocity_tau` (the closed velocity loop: PX4's MPC_XY_VEL_P_ACC = 1.8 is about
  0.55 s), the commanded acceleration is limited by the tilt limit (g tan(tilt)) and, where the autopilot itself
  generates the setpoint (hold, RTL) or ArduCopter's position controller is in the loop, by the horizontal
  acceleration limit (MPC_ACC_HOR_MAX / WPNAV_ACCEL); zero velocity is a hover, position targets are flown with a
  proportional position loop (MPC_XY_P), yaw follows its own setpoint independently of the velocity.

Wind (sim.emulator.wind) moves both. The unicycle flying setpoints is a vehicle at airspeed v: the wind adds to its
ground velocity (its hover, take-off, landing and return are the emulator's stand-in autopilot, which holds its
ground track). The multirotor controls its ground velocity: the wind is a force, a_wind = wind_drag x wind (rotor drag,
linearised), which the velocity loop rejects after a lag: the autopilot's estimate of that disturbance follows it
with time constant `rejection_tau` (a disturbance observer standing for PX4's velocity integrator, MPC_XY_VEL_I_ACC;
with the default gains P / I = 1.8 / 0.4 s^-1 that is about 4.5 s), so steady wind costs a transient and gusts
push the vehicle off its track."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from sim.contract import (limits_for, step_dynamics, turn_rate_from_ned, wrap_angle, world_to_ned,
                          yaw_setpoint_to_turn_rate)
from sim.emulator.setpoints import Setpoint, setpoint_control
from sim.emulator.wind import WindConfig, WindField

if TYPE_CHECKING:
    from sim.emulator.vehicle import Vehicle

AIRFRAMES = ("unicycle", "multirotor")
G = 9.80665  # m/s^2
POSITION_GAIN = 0.95  # 1/s, PX4's MPC_XY_P: velocity setpoint per metre of position error
HOLD_LATCH_SPEED = 0.3  # m/s: a stopping multirotor latches its hold position below this speed
TRACK_MIN_SPEED = 0.5  # m/s: below this a velocity setpoint gives no direction to yaw towards
DEFAULT_TILT_DEG = {"px4": 45.0, "ardupilot": 30.0}  # MPC_TILTMAX_AIR, ANGLE_MAX (30.00 deg)

# Guidance kinds
GROUND, STOP, SETPOINT, GOTO = 0, 1, 2, 3


def default_tilt_deg(flavour: str) -> float:
    """The flavour's default tilt limit in degrees."""
    return DEFAULT_TILT_DEG[flavour]


@dataclass(frozen=True)
class AirframeConfig:
    """Which airframe flies, its dynamics, and the wind."""

    kind: str = "unicycle"
    velocity_tau: float = 0.5  # s, multirotor: first-order time constant of the velocity loop
    tilt_max_deg: float | None = None  # multirotor tilt limit; None: the flavour's default
    accel_max: float | None = None  # m/s^2, multirotor: cap on the commanded horizontal acceleration; None: tilt only
    wind_drag: float = 0.3  # 1/s, multirotor: horizontal acceleration per m/s of wind (rotor drag)
    rejection_tau: float = 4.0  # s, multirotor: how fast the velocity loop learns a steady disturbance
    wind: WindConfig = field(default_factory=WindConfig)

    def validate(self) -> None:
        if self.kind not in AIRFRAMES:
            raise ValueError(f"airframe must be one of {AIRFRAMES}, got {self.kind!r}")
        checks = [("velocity time constant", self.velocity_tau, 0.02, 5.0, "s"),
                  ("wind drag", self.wind_drag, 0.0, 5.0, "1/s"),
                  ("disturbance rejection time constant", self.rejection_tau, 0.1, 100.0, "s")]
        if self.tilt_max_deg is not None:
            checks.append(("tilt limit", self.tilt_max_deg, 5.0, 85.0, "degrees"))
        if self.accel_max is not None:
            checks.append(("acceleration limit", self.accel_max, 0.1, 50.0, "m/s^2"))
        for name, value, lo, hi, unit in checks:
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{name} must be in [{lo:g}, {hi:g}] {unit}, got {value}")
        self.wind.validate()


@dataclass
class Guidance:
    """What one vehicle's autopilot wants horizontally this tick."""

    kind: int
    setpoint: Setpoint | None = None  # SETPOINT: the client's setpoint
    target: tuple[float, float] | None = None  # GOTO: world (x, y)
    speed: float = 0.0  # GOTO: cruise speed, m/s


ON_GROUND = Guidance(GROUND)
STOP_AND_HOLD = Guidance(STOP)


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


# ---------------------------------------------------------------------------------------------------------------
class UnicycleFleet:
    """The paper's kinematics for the whole fleet (one vectorised step_dynamics per speed-floor group)."""

    kind = "unicycle"

    def __init__(self, roles: np.ndarray, wind: WindField | None):
        self.roles = roles
        self.n = len(roles)
        self.omega_max = np.array([limits_for(int(r)).omega_max for r in roles])
        self.u_max = [limits_for(int(r)).u_max for r in roles]
        self.wind = wind
        self.tilt = None  # the unicycle reports level flight
        self._carried = np.zeros(self.n, dtype=bool)  # flying setpoints this tick: the wind carries them

    def _control(self, i: int, g: Guidance, x: float, y: float, v: float, psi: float, dt: float):
        """(move, u, omega, enforce the speed floor) of vehicle i."""
        if g.kind == GROUND:
            return False, 0.0, 0.0, False
        if g.kind == SETPOINT:
            u, omega = setpoint_control(g.setpoint, v, psi, int(self.roles[i]), dt)
            return True, u, omega, True
        if g.kind == GOTO:
            return (True, *self._goto(i, g, x, y, v, psi, dt), False)
        return True, -self.u_max[i], 0.0, False  # stop: decelerate to a hover

    def _goto(self, i: int, g: Guidance, x: float, y: float, v: float, psi: float, dt: float) -> tuple[float, float]:
        """Steer at a point: turn towards it, at a speed it can still stop from (half the deceleration in hand)."""
        u_max, om_max = self.u_max[i], float(self.omega_max[i])
        dx, dy = g.target[0] - x, g.target[1] - y
        dist = math.hypot(dx, dy)
        err = float(wrap_angle(math.atan2(dy, dx) - psi)) if dist > 1e-9 else 0.0
        v_des = min(g.speed, math.sqrt(u_max * dist)) * max(math.cos(err), 0.0)
        return _clip((v_des - v) / dt, -u_max, u_max), _clip(err / dt, -om_max, om_max)

    def step(self, state: np.ndarray, guidance: list[Guidance], dt: float) -> tuple[np.ndarray, np.ndarray]:
        n = self.n
        ctrl = np.zeros((n, 2))
        move = np.zeros(n, dtype=bool)
        floor = np.zeros(n, dtype=bool)
        for i, g in enumerate(guidance):
            if g.kind == GROUND:
                continue
            move[i], ctrl[i, 0], ctrl[i, 1], floor[i] = self._control(i, g, float(state[i, 0]), float(state[i, 1]),
                                                                      float(state[i, 2]), float(state[i, 3]), dt)
        new = state.copy()
        flying = move & floor
        hovering = move & ~floor
        if flying.any():
            new[flying] = step_dynamics(state[flying], ctrl[flying], self.roles[flying], dt, True)
        if hovering.any():
            new[hovering] = step_dynamics(state[hovering], ctrl[hovering], self.roles[hovering], dt, False)
        new[~move, 2] = 0.0
        if self.wind is not None:  # flying setpoints at airspeed v: the wind carries the vehicle along
            w = self.wind.step(dt)
            new[flying, 0:2] += w[flying] * dt
        omega = np.where(move, np.clip(ctrl[:, 1], -self.omega_max, self.omega_max), 0.0)
        self._carried = flying
        return new, omega

    def reset_to(self, states: np.ndarray) -> None:
        """A flying start (nothing beyond the state array to reset)."""

    def velocities(self, state: np.ndarray) -> np.ndarray | None:
        """World ground velocities (n, 2) when some differ from v along psi (wind), else None."""
        if self.wind is None:
            return None
        v, psi = state[:, 2], state[:, 3]
        return np.stack([v * np.cos(psi), v * np.sin(psi)], axis=1) + np.where(self._carried[:, None], self.wind.now, 0.0)

    def velocity(self, i: int, state: np.ndarray) -> tuple[float, float] | None:
        """World ground velocity of vehicle i when it differs from v along psi (wind), else None."""
        if self.wind is None or not self._carried[i]:
            return None
        v, psi = float(state[i, 2]), float(state[i, 3])
        w = self.wind.now[i]
        return v * math.cos(psi) + float(w[0]), v * math.sin(psi) + float(w[1])


# ---------------------------------------------------------------------------------------------------------------
class MultirotorFleet:
    """First-order velocity tracking with acceleration and tilt limits, for the whole fleet."""

    kind = "multirotor"

    def __init__(self, roles: np.ndarray, cfg: AirframeConfig, wind: WindField | None, vehicles):
        self.roles = roles
        self.n = n = len(roles)
        self.cfg = cfg
        self.vehicles = vehicles  # the Vehicle objects, for their limits (parameters a client may set)
        self.limits = [limits_for(int(r)) for r in roles]
        self.wind = wind
        self.vel = np.zeros((n, 2))  # world ground velocity
        self.dhat = np.zeros((n, 2))  # the velocity loop's estimate of the wind's push
        self.tilt = np.zeros((n, 2))  # roll, pitch (rad) the commanded acceleration needs
        self.hold = np.zeros((n, 2))
        self.hold_set = np.zeros(n, dtype=bool)

    def _yaw_towards(self, i: int, psi: float, vx: float, vy: float, dt: float) -> float:
        if math.hypot(vx, vy) < TRACK_MIN_SPEED:
            return 0.0
        return yaw_setpoint_to_turn_rate(psi, float(world_to_ned(0.0, 0.0, math.atan2(vy, vx))[3]), int(self.roles[i]),
                                         dt=dt)

    def _setpoint(self, i: int, sp: Setpoint, x: float, y: float, psi: float, dt: float):
        """(velocity setpoint x, y, acceleration setpoint or None, omega) of a client's setpoint."""
        lim = self.limits[i]
        acc = None
        if sp.kind == "acceleration" and sp.position is None:
            vx = vy = 0.0
            acc = (sp.accel * math.cos(sp.direction), sp.accel * math.sin(sp.direction))
        elif sp.position is not None:  # position loop, the velocity (if any) as feed-forward
            fx, fy = sp.velocity_ff or (0.0, 0.0)
            vx, vy = POSITION_GAIN * (sp.position[0] - x) + fx, POSITION_GAIN * (sp.position[1] - y) + fy
        else:
            vx, vy = sp.speed * math.cos(sp.direction), sp.speed * math.sin(sp.direction)
        s = math.hypot(vx, vy)
        if s > lim.v_max:  # MPC_XY_VEL_MAX / WPNAV_SPEED (the emulator reports the clamp on arrival)
            vx, vy = vx * lim.v_max / s, vy * lim.v_max / s
        if sp.yaw_mode == "rate":
            omega = _clip(float(turn_rate_from_ned(sp.yaw_rate_ned)), -lim.omega_max, lim.omega_max)
        elif sp.yaw_mode == "absolute":
            omega = yaw_setpoint_to_turn_rate(psi, sp.yaw_ned, int(self.roles[i]), dt=dt)
        elif sp.yaw_mode == "hold":
            omega = 0.0
        else:  # track: face where the velocity setpoint points
            tx, ty = (vx, vy) if acc is None else acc
            omega = self._yaw_towards(i, psi, tx, ty, dt)
        return vx, vy, acc, omega

    def step(self, state: np.ndarray, guidance: list[Guidance], dt: float) -> tuple[np.ndarray, np.ndarray]:
        n = self.n
        move = np.zeros(n, dtype=bool)
        vsp = np.zeros((n, 2))
        asp = np.zeros((n, 2))
        acc_only = np.zeros(n, dtype=bool)
        alim = np.zeros(n)
        omega = np.zeros(n)
        hold_keep = np.zeros(n, dtype=bool)
        for i, g in enumerate(guidance):
            if g.kind == GROUND:
                continue
            veh = self.vehicles[i]
            x, y, psi = float(state[i, 0]), float(state[i, 1]), float(state[i, 3])
            move[i] = True
            tilt_acc = G * math.tan(math.radians(veh.tilt_limit_deg()))
            limit = tilt_acc if self.cfg.accel_max is None else min(tilt_acc, self.cfg.accel_max)
            if g.kind == SETPOINT:
                vx, vy, acc, om = self._setpoint(i, g.setpoint, x, y, psi, dt)
                if acc is not None:
                    acc_only[i] = True
                    asp[i] = acc
                if veh.setpoint_accel_limited:
                    limit = min(limit, veh.autopilot_accel())
            else:
                limit = min(limit, veh.autopilot_accel())
                if g.kind == STOP:
                    hold_keep[i] = True
                    if not self.hold_set[i] and math.hypot(*self.vel[i]) < HOLD_LATCH_SPEED:
                        self.hold[i] = (x, y)
                        self.hold_set[i] = True
                    if self.hold_set[i]:
                        vx, vy = POSITION_GAIN * (self.hold[i, 0] - x), POSITION_GAIN * (self.hold[i, 1] - y)
                    else:
                        vx = vy = 0.0
                    om = 0.0
                else:  # GOTO: the position loop, no faster than the speed it can still brake from (half the limit)
                    dx, dy = g.target[0] - x, g.target[1] - y
                    dist = math.hypot(dx, dy)
                    vx, vy = POSITION_GAIN * dx, POSITION_GAIN * dy
                    cap = min(g.speed, math.sqrt(limit * dist))
                    s = math.hypot(vx, vy)
                    if s > cap:
                        vx, vy = vx * cap / s, vy * cap / s
                    om = self._yaw_towards(i, psi, dx, dy, dt) if dist > 2.0 else 0.0
            vsp[i] = (vx, vy)
            alim[i] = limit
            omega[i] = om
        self.hold_set &= hold_keep  # leaving STOP forgets the hold point
        gain = (1.0 - math.exp(-dt / self.cfg.velocity_tau)) / dt  # exact first-order step, stable at any tick
        a_cmd = np.where(acc_only[:, None], asp, (vsp - self.vel) * gain) - self.dhat
        norm = np.hypot(a_cmd[:, 0], a_cmd[:, 1])
        scale = np.where(norm > alim, alim / np.maximum(norm, 1e-12), 1.0)
        a_cmd *= scale[:, None]
        push = np.zeros((n, 2))
        if self.wind is not None:
            push = self.cfg.wind_drag * self.wind.step(dt)
        vel_new = self.vel + (a_cmd + push) * dt
        speed = np.hypot(vel_new[:, 0], vel_new[:, 1])
        vmax = np.array([lim.v_max for lim in self.limits])
        over = speed > vmax  # an acceleration setpoint cannot run away past the speed ceiling
        if over.any():
            vel_new[over] *= (vmax[over] / speed[over])[:, None]
            speed[over] = vmax[over]
        vel_new[~move] = 0.0
        new = state.copy()
        new[:, 0:2] += np.where(move[:, None], 0.5 * (self.vel + vel_new) * dt, 0.0)
        new[:, 2] = np.where(move, speed, 0.0)
        omega = np.where(move, omega, 0.0)
        new[:, 3] = np.where(move, wrap_angle(state[:, 3] + omega * dt), state[:, 3])
        self.dhat = np.where(move[:, None], self.dhat + (push - self.dhat) * (1.0 - math.exp(-dt / self.cfg.rejection_tau)),
                             0.0)
        self.vel = vel_new
        # the attitude that produces the commanded acceleration: pitch forward (negative) to speed up, roll right
        c, s = np.cos(new[:, 3]), np.sin(new[:, 3])
        forward = a_cmd[:, 0] * c + a_cmd[:, 1] * s
        right = a_cmd[:, 0] * s - a_cmd[:, 1] * c
        self.tilt = np.where(move[:, None], np.stack([np.arctan2(right, G), -np.arctan2(forward, G)], axis=1), 0.0)
        return new, omega

    def reset_to(self, states: np.ndarray) -> None:
        """A flying start: velocity v along psi, no learnt disturbance, no hold point."""
        self.vel = np.stack([states[:, 2] * np.cos(states[:, 3]), states[:, 2] * np.sin(states[:, 3])], axis=1)
        self.dhat[:] = 0.0
        self.hold_set[:] = False

    def velocity(self, i: int, state: np.ndarray) -> tuple[float, float]:
        return float(self.vel[i, 0]), float(self.vel[i, 1])

    def velocities(self, state: np.ndarray) -> np.ndarray:
        return self.vel


def make_fleet(cfg: AirframeConfig, roles: np.ndarray, vehicles: Sequence[Vehicle]) -> UnicycleFleet | MultirotorFleet:
    """The fleet stepper of an airframe configuration."""
    wind = WindField(cfg.wind, len(roles)) if cfg.wind.enabled else None
    if cfg.kind == "unicycle":
        return UnicycleFleet(roles, wind)
    return MultirotorFleet(roles, cfg, wind, vehicles)

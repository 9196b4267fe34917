"""One emulated vehicle's autopilot state machine: arming, modes, takeoff / land, the setpoint stream and its
failsafe, and the vertical axis. Horizontal motion is the shared unicycle, stepped for the fleet by the emulator;
this module only decides each tick which [u, omega] (and which speed floor) that step uses."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sim.contract import limits_for
from sim.emulator.mavlink import (RESULT_ACCEPTED, RESULT_DENIED, RESULT_TEMPORARILY_REJECTED, mavlink)
from sim.emulator.modes import Behaviour, Flavour
from sim.emulator.params import ParamTable
from sim.emulator.setpoints import Setpoint, on_arrival, setpoint_control

AIRBORNE_ALTITUDE = 0.5  # m: above this the multirotor can fly horizontally
FORCE_DISARM_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM p2 that forces a disarm
MIN_TAKEOFF_ALT, MAX_TAKEOFF_ALT = 1.0, 500.0

SEV_INFO = mavlink.MAV_SEVERITY_INFO
SEV_WARNING = mavlink.MAV_SEVERITY_WARNING
SEV_CRITICAL = mavlink.MAV_SEVERITY_CRITICAL


@dataclass
class Control:
    """What the fleet step does to one vehicle this tick."""

    move: bool  # False: the vehicle is on the ground and does not move
    u: float = 0.0
    omega: float = 0.0
    enforce_min_speed: bool = False  # True only when flying a setpoint (the policy's unicycle)


@dataclass
class Vehicle:
    """Autopilot state of one vehicle (sysid = index + 1)."""

    index: int
    role: int
    flavour: Flavour
    params: ParamTable
    cruise_altitude: float
    home_altitude_amsl: float
    mode: str = ""
    armed: bool = False
    altitude: float = 0.0  # m above home
    altitude_target: float = 0.0
    climbing_to: float | None = None  # a takeoff in progress
    setpoint: Setpoint | None = None
    setpoint_wall: float = -math.inf  # monotonic time of the last valid setpoint
    stream_lost_reported: bool = False
    climb_rate_now: float = 0.0  # m/s up, for telemetry
    texts: list[tuple[int, str]] = field(default_factory=list)  # STATUSTEXT waiting to go out
    state_changed: bool = False  # heartbeat-visible change: send a heartbeat now

    def __post_init__(self) -> None:
        self.mode = self.mode or self.flavour.initial_mode
        self.limits = limits_for(self.role)

    @property
    def sysid(self) -> int:
        return self.index + 1

    @property
    def behaviour(self) -> Behaviour:
        return self.flavour.behaviours[self.mode]

    @property
    def airborne(self) -> bool:
        return self.altitude > AIRBORNE_ALTITUDE

    @property
    def landed_state(self) -> int:
        if self.climbing_to is not None:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.altitude <= 0.0:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.behaviour is Behaviour.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    @property
    def stream_timeout(self) -> float:
        """Seconds of wall time without a setpoint before the failsafe (COM_OF_LOSS_T / GUID_TIMEOUT)."""
        return float(self.params.get("COM_OF_LOSS_T") or self.params.get("GUID_TIMEOUT") or 1.0)

    def stream_live(self, now_wall: float) -> bool:
        return self.setpoint is not None and now_wall - self.setpoint_wall <= self.stream_timeout

    def flying_setpoints(self, now_wall: float) -> bool:
        """Under offboard / guided, airborne, with a live setpoint stream: what starts the episode clock."""
        return (self.behaviour is Behaviour.SETPOINT and self.airborne and self.climbing_to is None
                and self.stream_live(now_wall))

    def say(self, severity: int, text: str) -> None:
        self.texts.append((severity, text))

    def _set_mode(self, mode: str) -> None:
        if mode != self.mode:
            self.mode = mode
            self.state_changed = True

    # ---- commands (each returns a MAV_RESULT) ---------------------------------------------------------------
    def arm(self, arm: bool, force: bool = False) -> int:
        if arm:
            if not self.armed:
                if self.airborne:
                    return RESULT_DENIED
                self.armed, self.state_changed = True, True
                self.say(SEV_INFO, "Armed")
            return RESULT_ACCEPTED
        if self.armed:
            if self.airborne and not force:
                return RESULT_DENIED
            self.armed, self.state_changed = False, True
            self.altitude = self.altitude_target = 0.0  # a forced disarm in the air drops the vehicle
            self.climbing_to = None
            self.say(SEV_INFO, "Disarmed")
        return RESULT_ACCEPTED

    def request_mode(self, mode: str, now_wall: float) -> int:
        """Switch mode, with the flavour's entry rules."""
        behaviour = self.flavour.behaviours[mode]
        if behaviour is Behaviour.SETPOINT and self.flavour.setpoint_mode_needs_stream and not self.stream_live(now_wall):
            self.say(SEV_CRITICAL, "Switching to Offboard rejected: no setpoint stream")
            return RESULT_TEMPORARILY_REJECTED
        if behaviour is Behaviour.TAKEOFF:
            return self.takeoff(math.nan)
        self.climbing_to = None if behaviour is not Behaviour.SETPOINT else self.climbing_to
        if behaviour is Behaviour.SETPOINT:
            self.stream_lost_reported = False
            self.altitude_target = self.altitude
        if behaviour is Behaviour.HOLD:
            self.altitude_target = self.altitude
        self._set_mode(mode)
        return RESULT_ACCEPTED

    def _default_takeoff_altitude(self) -> float:
        if self.flavour.name == "px4":
            return float(self.params.get("MIS_TAKEOFF_ALT", self.cruise_altitude))
        cm = float(self.params.get("PILOT_TKOFF_ALT", 0.0) or 0.0)
        return cm / 100.0 if cm > 0 else self.cruise_altitude

    def takeoff(self, p7: float) -> int:
        """MAV_CMD_NAV_TAKEOFF: p7 is AMSL on PX4 and relative on ArduPilot; NaN/0 means the default altitude."""
        if not self.armed:
            return RESULT_DENIED
        if self.flavour.takeoff_mode is None and self.behaviour is not Behaviour.SETPOINT:
            return RESULT_DENIED  # ArduCopter takes off only in GUIDED
        target = self._default_takeoff_altitude()
        if math.isfinite(p7) and p7 > 0:
            rel = p7 - self.home_altitude_amsl if self.flavour.name == "px4" else p7
            if rel > 0:
                target = rel
        self.climbing_to = min(max(target, MIN_TAKEOFF_ALT), MAX_TAKEOFF_ALT)
        if self.flavour.takeoff_mode is not None:
            self._set_mode(self.flavour.takeoff_mode)
        self.state_changed = True
        self.say(SEV_INFO, f"Takeoff to {self.climbing_to:.1f} m")
        return RESULT_ACCEPTED

    def land(self) -> int:
        self.climbing_to = None
        self._set_mode(self.flavour.land_mode)
        return RESULT_ACCEPTED

    def receive_setpoint(self, sp: Setpoint, v: float, now_wall: float) -> None:
        on_arrival(sp, v, self.role)
        self.setpoint, self.setpoint_wall = sp, now_wall
        self.stream_lost_reported = False

    # ---- the tick -----------------------------------------------------------------------------------------
    def _climb_speed(self) -> float:
        return float(self.params.get("MPC_TKO_SPEED") or (self.params.get("WPNAV_SPEED_UP", 250.0) / 100.0))

    def _land_speed(self) -> float:
        return float(self.params.get("MPC_LAND_SPEED") or (self.params.get("LAND_SPEED", 150.0) / 100.0))

    def _vertical(self, target: float, rate: float | None, dt: float) -> None:
        up, down = self._climb_speed(), self._land_speed()
        if rate is not None:
            climb = min(max(rate, -down), up)
        else:
            climb = min(max((target - self.altitude) / dt, -down), up)
        self.altitude = max(0.0, self.altitude + climb * dt)
        self.climb_rate_now = climb if self.altitude > 0.0 else 0.0
        self.altitude_target = self.altitude if rate is not None else target

    def tick(self, v: float, psi: float, dt: float, now_wall: float) -> Control:
        """Advance modes and the vertical axis by dt, and return the horizontal control for the fleet step."""
        if not self.armed:
            self.climb_rate_now = 0.0
            return Control(move=False)
        behaviour = self.behaviour
        live = self.stream_live(now_wall)
        if behaviour is Behaviour.SETPOINT and self.setpoint is not None and not live and not self.stream_lost_reported:
            self.stream_lost_reported = True
            if self.flavour.stream_loss_switches_mode:
                self.say(SEV_CRITICAL, f"Failsafe: offboard setpoints lost, switching to {self.flavour.hold_mode}")
                self._set_mode(self.flavour.hold_mode)
                behaviour = self.behaviour
            else:
                self.say(SEV_WARNING, "GUIDED: setpoints timed out, braking")
            self.altitude_target = self.altitude
        if self.climbing_to is not None:
            self._vertical(self.climbing_to, None, dt)
            if self.altitude >= self.climbing_to - 1e-6:
                self.climbing_to = None
                self.state_changed = True
                if self.flavour.takeoff_mode is not None:
                    self._set_mode(self.flavour.hold_mode)
                self.altitude_target = self.altitude
        elif behaviour is Behaviour.LAND:
            self._vertical(0.0, -self._land_speed(), dt)
            if self.altitude <= 0.0:
                self.say(SEV_INFO, "Landing detected")
                self.arm(False)
        elif behaviour is Behaviour.SETPOINT and live and self.setpoint is not None:
            sp = self.setpoint
            if sp.altitude_target is not None:
                self._vertical(max(sp.altitude_target, 0.0), None, dt)
            elif sp.climb_rate is not None:
                self._vertical(0.0, sp.climb_rate, dt)
            else:
                self._vertical(self.altitude_target, None, dt)
            if self.airborne:
                u, omega = setpoint_control(sp, v, psi, self.role, dt)
                return Control(move=True, u=u, omega=omega, enforce_min_speed=True)
        elif self.altitude > 0.0:
            self._vertical(self.altitude_target, None, dt)
        if self.altitude <= 0.0:
            return Control(move=False)
        # hold / loiter / brake / climbing / landing: decelerate to a hover
        return Control(move=True, u=-self.limits.u_max, omega=0.0, enforce_min_speed=False)

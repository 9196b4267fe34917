"""One emulated vehicle's autopilot state machine: arming, modes, takeoff / land / return-to-launch, the setpoint
stream and its failsafe, and the vertical axis. Horizontal motion belongs to the airframe (sim.emulator.airframes),
stepped for the fleet by the emulator; this module only decides each tick what the vehicle wants horizontally (a
Guidance: stay on the ground, stop and hold, fly the client's setpoint, fly to a point)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sim.contract import limits_for
from sim.emulator.airframes import GOTO, ON_GROUND, SETPOINT, STOP_AND_HOLD, Guidance
from sim.emulator.mavlink import (RESULT_ACCEPTED, RESULT_DENIED, RESULT_FAILED, RESULT_TEMPORARILY_REJECTED, mavlink)
from sim.emulator.modes import Behaviour, Flavour
from sim.emulator.params import ParamTable
from sim.emulator.setpoints import Setpoint, on_arrival

AIRBORNE_ALTITUDE = 0.5  # m: above this the multirotor can fly horizontally
FORCE_DISARM_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM p2 that forces a disarm
MIN_TAKEOFF_ALT, MAX_TAKEOFF_ALT = 1.0, 500.0
MAX_MAV_SYSID = 254  # 255 is the ground station's by convention; 0 is broadcast
LANDING_HOLD_SPEED = 1.0  # m/s: a multirotor landing at home holds that point at this speed
ARRIVED_SPEED = 1.0  # m/s: RTL lands once home is within the acceptance radius and the vehicle this slow

SEV_INFO = mavlink.MAV_SEVERITY_INFO
SEV_WARNING = mavlink.MAV_SEVERITY_WARNING
SEV_CRITICAL = mavlink.MAV_SEVERITY_CRITICAL


@dataclass
class Vehicle:
    """Autopilot state of one vehicle (sysid = index + 1)."""

    index: int
    role: int
    flavour: Flavour
    params: ParamTable
    cruise_altitude: float
    home_altitude_amsl: float
    airframe: str = "unicycle"
    home: tuple[float, float] = (0.0, 0.0)  # world x, y RTL returns to (the spawn point, where it armed)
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
    rtl_phase: str = ""  # "climb", "return", "land"
    rtl_altitude: float = 0.0
    setpoints_clamped: int = 0  # setpoints flown other than they were asked (speed range, below the ground)
    clamp_reason: str | None = None  # the clamp last announced; a new kind of clamp is announced again
    unsupported_said: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        self.mode = self.mode or self.flavour.initial_mode
        self.limits = limits_for(self.role)

    @property
    def sysid(self) -> int:
        """The vehicle's identity (banner, truth log, key files): index + 1."""
        return self.index + 1

    @property
    def mav_sysid(self) -> int:
        """The system id on the wire. MAVLink has 254 of them: vehicle 255 is system 1 again (every vehicle has its
        own UDP port, so a client per vehicle never sees two with one id)."""
        return self.index % MAX_MAV_SYSID + 1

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
        if self.behaviour is Behaviour.LAND or (self.behaviour is Behaviour.RTL and self.rtl_phase == "land"):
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
            self.rtl_phase = ""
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
        if behaviour is Behaviour.RTL:
            return self._start_rtl(mode)
        if mode != self.mode:
            # any other mode ends a takeoff climb: OFFBOARD flies its setpoints from the moment it is entered (PX4
            # leaves TAKEOFF for it; nothing puts HOLD in its place when the climb would have ended)
            self.climbing_to = None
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
        """MAV_CMD_NAV_TAKEOFF: p7 is AMSL on PX4 and relative on ArduPilot; NaN/0 means the default altitude.
        Refused when disarmed or already off the ground (ArduCopter answers FAILED, PX4 DENIED)."""
        if not self.armed:
            return RESULT_DENIED
        if self.altitude > 0.0 or self.climbing_to is not None:
            self.say(SEV_WARNING, "Takeoff denied: already in the air")
            return RESULT_DENIED if self.flavour.name == "px4" else RESULT_FAILED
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
        if not self.armed:
            return RESULT_DENIED
        self.climbing_to = None
        self._set_mode(self.flavour.land_mode)
        return RESULT_ACCEPTED

    def _start_rtl(self, mode: str) -> int:
        """Return to launch: climb to the return altitude (or stay higher), fly home, land there, disarm."""
        if not self.armed or not self.airborne:
            self.say(SEV_WARNING, "RTL denied: not in the air")
            return RESULT_DENIED
        if self.mode == mode:
            return RESULT_ACCEPTED
        self.climbing_to = None
        self.rtl_phase = "climb"
        self.rtl_altitude = max(self.altitude, self._rtl_return_altitude())
        self.say(SEV_INFO, f"RTL: climbing to {self.rtl_altitude:.0f} m, then home")
        self._set_mode(mode)
        return RESULT_ACCEPTED

    def return_to_launch(self) -> int:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        return self.request_mode(self.flavour.rtl_mode, -math.inf)

    def receive_setpoint(self, sp: Setpoint, v: float, now_wall: float) -> None:
        on_arrival(sp, v, self.role)
        self.setpoint, self.setpoint_wall = sp, now_wall
        self.stream_lost_reported = False
        if self.climbing_to is not None and self.behaviour is Behaviour.SETPOINT:
            # ArduCopter's GUIDED takeoff gives way to the first velocity / position target (set_velaccel switches
            # the guided sub-mode); from here the setpoint's vertical part holds or moves the altitude
            self.climbing_to = None
            self.altitude_target = self.altitude
            self.state_changed = True

    def note_unsupported(self, what: str) -> None:
        """Say once per kind that a message is not emulated."""
        if what not in self.unsupported_said:
            self.unsupported_said.add(what)
            self.say(SEV_WARNING, what)

    def note_setpoint(self, clamp: str | None) -> None:
        """Record whether the latest setpoint was clamped; a new kind of clamp is announced once (STATUSTEXT)."""
        if clamp is None:
            self.clamp_reason = None
            return
        self.setpoints_clamped += 1
        if clamp != self.clamp_reason:
            self.clamp_reason = clamp
            self.say(SEV_WARNING, clamp)

    # ---- the flavour's limits (parameters a client may set) -------------------------------------------------
    def _param(self, px4: str, ardupilot: str, ardupilot_scale: float = 0.01) -> float:
        if self.flavour.name == "px4":
            return float(self.params[px4])
        return float(self.params[ardupilot]) * ardupilot_scale

    def tilt_limit_deg(self) -> float:
        return self._param("MPC_TILTMAX_AIR", "ANGLE_MAX")

    def autopilot_accel(self) -> float:
        """Horizontal acceleration limit of what the autopilot generates itself (hold, RTL)."""
        return self._param("MPC_ACC_HOR_MAX", "WPNAV_ACCEL")

    @property
    def setpoint_accel_limited(self) -> bool:
        """ArduCopter's guided velocity targets go through its position controller's acceleration limit; PX4's
        offboard velocity setpoints are limited only by tilt."""
        return self.flavour.name != "px4"

    def _setpoint_vertical_limits(self) -> tuple[float, float]:
        """(climb, descent) m/s a multirotor's setpoint may ask for."""
        return self._param("MPC_Z_VEL_MAX_UP", "WPNAV_SPEED_UP"), self._param("MPC_Z_VEL_MAX_DN", "WPNAV_SPEED_DN")

    def _rtl_return_altitude(self) -> float:
        return self._param("RTL_RETURN_ALT", "RTL_ALT")

    def _rtl_speed(self) -> float:
        if self.flavour.name == "px4":
            return float(self.params["MPC_XY_CRUISE"])
        cms = float(self.params["RTL_SPEED"])
        return (cms if cms > 0 else float(self.params["WPNAV_SPEED"])) / 100.0

    def _acceptance_radius(self) -> float:
        return self._param("NAV_ACC_RAD", "WPNAV_RADIUS")

    # ---- the tick -----------------------------------------------------------------------------------------
    def _climb_speed(self) -> float:
        return float(self.params.get("MPC_TKO_SPEED") or (self.params.get("WPNAV_SPEED_UP", 250.0) / 100.0))

    def _land_speed(self) -> float:
        return float(self.params.get("MPC_LAND_SPEED") or (self.params.get("LAND_SPEED", 150.0) / 100.0))

    def _vertical(self, target: float, rate: float | None, dt: float, limits: tuple[float, float] | None = None) -> None:
        up, down = limits or (self._climb_speed(), self._land_speed())
        if rate is not None:
            climb = min(max(rate, -down), up)
        else:
            climb = min(max((target - self.altitude) / dt, -down), up)
        self.altitude = max(0.0, self.altitude + climb * dt)
        self.climb_rate_now = climb if self.altitude > 0.0 else 0.0
        self.altitude_target = self.altitude if rate is not None else target

    def tick(self, x: float, y: float, v: float, psi: float, dt: float, now_wall: float) -> Guidance:
        """Advance modes and the vertical axis by dt, and return what the vehicle wants horizontally."""
        if not self.armed:
            self.climb_rate_now = 0.0
            return ON_GROUND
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
                if self.flavour.takeoff_mode is not None and self.mode == self.flavour.takeoff_mode:
                    self._set_mode(self.flavour.hold_mode)
                self.altitude_target = self.altitude
        elif behaviour is Behaviour.LAND:
            self._vertical(0.0, -self._land_speed(), dt)
            if self.altitude <= 0.0:
                self.say(SEV_INFO, "Landing detected")
                self.arm(False)
        elif behaviour is Behaviour.RTL:
            return self._rtl_tick(x, y, v, dt)
        elif behaviour is Behaviour.SETPOINT and live and self.setpoint is not None:
            sp = self.setpoint
            limits = self._setpoint_vertical_limits() if self.airframe == "multirotor" else None
            if sp.altitude_target is not None:
                self._vertical(max(sp.altitude_target, 0.0), None, dt, limits)
            elif sp.climb_rate is not None:
                self._vertical(0.0, sp.climb_rate, dt, limits)
            else:
                self._vertical(self.altitude_target, None, dt, limits)
            if self.airborne:
                return Guidance(SETPOINT, setpoint=sp)
        elif self.altitude > 0.0:
            self._vertical(self.altitude_target, None, dt)
        if self.altitude <= 0.0:
            return ON_GROUND
        # hold / loiter / brake / climbing / landing: stop and hover
        return STOP_AND_HOLD

    def _rtl_tick(self, x: float, y: float, v: float, dt: float) -> Guidance:
        climb_limits = (self._setpoint_vertical_limits()[0], self._land_speed())
        if self.rtl_phase == "climb":
            self._vertical(self.rtl_altitude, None, dt, climb_limits)
            if self.altitude >= self.rtl_altitude - 1e-6:
                self.rtl_phase = "return"
            return STOP_AND_HOLD
        if self.rtl_phase == "return":
            self._vertical(self.rtl_altitude, None, dt, climb_limits)
            if math.hypot(self.home[0] - x, self.home[1] - y) <= self._acceptance_radius() and v <= ARRIVED_SPEED:
                self.rtl_phase = "land"
                self.say(SEV_INFO, "RTL: home reached, landing")
            return Guidance(GOTO, target=self.home, speed=self._rtl_speed())
        self._vertical(0.0, -self._land_speed(), dt)
        if self.altitude <= 0.0:
            self.say(SEV_INFO, "Landing detected")
            self.arm(False)
            return ON_GROUND
        if self.airframe == "multirotor":  # descend on the home point, holding it against drift
            return Guidance(GOTO, target=self.home, speed=LANDING_HOLD_SPEED)
        return STOP_AND_HOLD

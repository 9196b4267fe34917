"""Flight-mode names of the two autopilot families the agent flies with, and the messages that request them.

Numbers as in docs/mavlink.md (PX4 custom_mode = (main << 16) | (sub << 24); ArduCopter's own numbering). Kept apart
from the emulator's table on purpose: the agent speaks to real flight controllers, and the tests check the two agree."""

from __future__ import annotations

from dataclasses import dataclass

from swarm_bridge.mavlink_dialect import mavlink


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


PX4_MODES = {"MANUAL": _px4(1), "ALTCTL": _px4(2), "POSCTL": _px4(3), "MISSION": _px4(4, 4), "HOLD": _px4(4, 3),
             "TAKEOFF": _px4(4, 2), "LAND": _px4(4, 6), "RTL": _px4(4, 5), "OFFBOARD": _px4(6)}
ARDUCOPTER_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9,
                    "POSHOLD": 16, "BRAKE": 17}


@dataclass(frozen=True)
class AutopilotFamily:
    """Which modes mean what on one autopilot family."""

    name: str
    modes: dict[str, int]
    setpoint_mode: str  # where SET_POSITION_TARGET_LOCAL_NED is flown
    hold_mode: str  # what "hold" means to a pilot of this family
    land_mode: str
    takeoff_in_setpoint_mode: bool  # ArduCopter takes off inside GUIDED; PX4 has its own TAKEOFF mode
    stream_before_mode: bool  # PX4 refuses OFFBOARD unless setpoints already stream
    # PX4 reads NAV_TAKEOFF's param7 as AMSL with NaN for "its default", ArduCopter as metres above home
    takeoff_altitude_amsl: bool = False
    # PX4 ends a takeoff by leaving its TAKEOFF mode (for HOLD); ArduCopter stays in GUIDED, so the altitude tells
    takeoff_ends_with_mode_change: bool = False
    # PX4's custom_mode packs main and sub mode into bytes 2 and 3 (DO_SET_MODE param2, param3); ArduPilot's is a number
    custom_mode_bytes: bool = False

    def mode_name(self, custom_mode: int) -> str:
        for name, value in self.modes.items():
            if value == custom_mode:
                return name
        return f"UNKNOWN({custom_mode})"

    def do_set_mode_params(self, mode: str) -> tuple[float, float, float]:
        """(param1, param2, param3) of MAV_CMD_DO_SET_MODE for `mode`."""
        try:
            custom = self.modes[mode]
        except KeyError:
            raise ValueError(f"{self.name} has no mode {mode!r}; known: {sorted(self.modes)}") from None
        if self.custom_mode_bytes:
            return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF)
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom), 0.0


PX4 = AutopilotFamily("px4", PX4_MODES, "OFFBOARD", "HOLD", "LAND", takeoff_in_setpoint_mode=False,
                      stream_before_mode=True, takeoff_altitude_amsl=True, takeoff_ends_with_mode_change=True,
                      custom_mode_bytes=True)
# BRAKE is what MAVSDK 4.1 sends for "hold" on ArduCopter (docs/mavlink.md): stop now, hold position.
ARDUPILOT = AutopilotFamily("ardupilot", ARDUCOPTER_MODES, "GUIDED", "BRAKE", "LAND", takeoff_in_setpoint_mode=True,
                            stream_before_mode=False)


def family_for(autopilot: int) -> AutopilotFamily:
    """The family of a HEARTBEAT.autopilot value (MAV_AUTOPILOT_PX4 or MAV_AUTOPILOT_ARDUPILOTMEGA)."""
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return PX4
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUPILOT
    raise ValueError(f"autopilot type {autopilot} is neither PX4 (12) nor ArduPilot (3): the agent cannot fly it")

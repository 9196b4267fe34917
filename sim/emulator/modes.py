"""Flight modes of the two flavours: custom_mode numbers, what each mode makes the vehicle do, heartbeat identity.

PX4 packs (main << 16) | (sub << 24) (px4_custom_mode.h); ArduCopter numbers its modes (mode.h)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from sim.emulator.mavlink import mavlink


class Behaviour(enum.Enum):
    """What the vehicle does in a mode; several autopilot modes share one behaviour."""

    HOLD = "hold"  # hover in place (brake to v = 0); on the ground: stay landed
    SETPOINT = "setpoint"  # follow the offboard / guided setpoint stream
    TAKEOFF = "takeoff"
    LAND = "land"
    RTL = "rtl"  # climb to the return altitude, fly home, land, disarm


@dataclass(frozen=True)
class Flavour:
    """One autopilot flavour: its heartbeat identity and its mode table."""

    name: str
    autopilot: int
    modes: dict[str, int]  # mode name -> custom_mode
    behaviours: dict[str, Behaviour]
    initial_mode: str
    setpoint_mode: str  # OFFBOARD (PX4) / GUIDED (ArduPilot)
    hold_mode: str  # where the stream-loss failsafe and the end of a takeoff go
    takeoff_mode: str | None  # PX4 has a TAKEOFF mode; ArduCopter climbs inside GUIDED
    land_mode: str
    rtl_mode: str
    # PX4 refuses OFFBOARD without a live stream; ArduCopter enters GUIDED freely and brakes when the stream stops.
    setpoint_mode_needs_stream: bool
    # On stream loss PX4 switches mode (COM_OF_LOSS_T); ArduCopter stays in GUIDED and brakes (GUID_TIMEOUT).
    stream_loss_switches_mode: bool

    def custom_mode(self, mode: str) -> int:
        return self.modes[mode]

    def mode_name(self, custom_mode: int) -> str | None:
        """Name of a custom_mode, or None when the flavour has no such mode."""
        for name, value in self.modes.items():
            if value == custom_mode:
                return name
        if self.name == "px4":  # PX4 ignores the sub mode of non-AUTO main modes
            main = (custom_mode >> 16) & 0xFF
            for name, value in self.modes.items():
                if (value >> 16) & 0xFF == main and main != PX4_MAIN_AUTO and (value >> 24) == 0:
                    return name
        return None

    def mode_from_do_set_mode(self, p1: float, p2: float, p3: float) -> str | None:
        """The mode a MAV_CMD_DO_SET_MODE asks for (p2 main / p3 sub on PX4, p2 custom mode on ArduPilot)."""
        if not all(math.isfinite(p) for p in (p1, p2)) or not (int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return None
        if not 0 <= p2 < 256:
            return None
        if self.name == "px4":
            sub = p3 if math.isfinite(p3) and 0 <= p3 < 256 else 0
            return self.mode_name((int(p2) << 16) | (int(sub) << 24))
        return self.mode_name(int(p2))


PX4_MAIN_AUTO = 4


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


PX4 = Flavour(
    name="px4",
    autopilot=mavlink.MAV_AUTOPILOT_PX4,
    modes={"POSCTL": _px4(3), "OFFBOARD": _px4(6), "HOLD": _px4(4, 3), "TAKEOFF": _px4(4, 2), "LAND": _px4(4, 6),
           "RTL": _px4(4, 5)},
    behaviours={"POSCTL": Behaviour.HOLD, "OFFBOARD": Behaviour.SETPOINT, "HOLD": Behaviour.HOLD,
                "TAKEOFF": Behaviour.TAKEOFF, "LAND": Behaviour.LAND, "RTL": Behaviour.RTL},
    initial_mode="HOLD",
    setpoint_mode="OFFBOARD",
    hold_mode="HOLD",
    takeoff_mode="TAKEOFF",
    land_mode="LAND",
    rtl_mode="RTL",
    setpoint_mode_needs_stream=True,
    stream_loss_switches_mode=True,
)

ARDUPILOT = Flavour(
    name="ardupilot",
    autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes={"STABILIZE": 0, "ALT_HOLD": 2, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "POSHOLD": 16, "BRAKE": 17},
    behaviours={"STABILIZE": Behaviour.HOLD, "ALT_HOLD": Behaviour.HOLD, "GUIDED": Behaviour.SETPOINT,
                "LOITER": Behaviour.HOLD, "RTL": Behaviour.RTL, "LAND": Behaviour.LAND, "POSHOLD": Behaviour.HOLD,
                "BRAKE": Behaviour.HOLD},
    initial_mode="STABILIZE",
    setpoint_mode="GUIDED",
    hold_mode="BRAKE",
    takeoff_mode=None,
    land_mode="LAND",
    rtl_mode="RTL",
    setpoint_mode_needs_stream=False,
    stream_loss_switches_mode=False,
)

FLAVOURS = {"px4": PX4, "ardupilot": ARDUPILOT}


def flavour(name: str) -> Flavour:
    """The flavour called `name` ('px4' or 'ardupilot')."""
    try:
        return FLAVOURS[name]
    except KeyError:
        raise ValueError(f"unknown flavour {name!r}: expected one of {sorted(FLAVOURS)}") from None

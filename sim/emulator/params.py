"""A small, real parameter set per flavour and its wire encoding (PX4 bytewise ints, ArduPilot C-cast).

Parameters that the emulator reads (stream-loss timeout, takeoff altitude, climb / land / return speeds, tilt
limit, return altitude) change its behaviour when set; the role limits are reported read-only because they belong
to sim.contract. The airframe and the wind are reported read-only as SIM_* parameters, the prefix ArduPilot's
SITL uses for what the simulator (not the autopilot) decides: SIM_AIRFRAME (0 unicycle, 1 multirotor), the
unicycle's speed floor and ceiling SIM_V_MIN / SIM_V_MAX, the multirotor's velocity time constant SIM_VEL_TAU, and
SIM_WIND_SPD / SIM_WIND_DIR / SIM_WIND_TURB / SIM_WIND_T / SIM_WIND_DRAG."""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass

from typing import TYPE_CHECKING

from sim.contract import RoleLimits
from sim.emulator.mavlink import mavlink

if TYPE_CHECKING:
    from sim.emulator.airframes import AirframeConfig

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32


@dataclass
class Param:
    name: str
    value: float
    type: int = REAL32
    writable: bool = True
    low: float = -math.inf
    high: float = math.inf


class ParamTable:
    """Ordered parameters of one vehicle, with the flavour's encoding of int32 values in a float field."""

    def __init__(self, params: list[Param], bytewise: bool):
        self._params = params
        self._index = {p.name: i for i, p in enumerate(params)}
        self.bytewise = bytewise

    def __len__(self) -> int:
        return len(self._params)

    def __getitem__(self, name: str) -> float:
        return self._params[self._index[name]].value

    def get(self, name: str, default: float | None = None) -> float | None:
        i = self._index.get(name)
        return default if i is None else self._params[i].value

    def lookup(self, name: str | None, index: int) -> tuple[int, Param] | None:
        """A parameter by name, or by index when index >= 0 (PARAM_REQUEST_READ semantics)."""
        if index >= 0:
            return (index, self._params[index]) if index < len(self._params) else None
        i = self._index.get(name or "")
        return None if i is None else (i, self._params[i])

    def encode(self, p: Param) -> float:
        if p.type == INT32 and self.bytewise:
            return struct.unpack("<f", struct.pack("<i", int(p.value)))[0]
        return float(p.value)

    def decode(self, p: Param, wire: float, wire_type: int) -> float | None:
        """The value a PARAM_SET carries, or None when it is not a valid number for this parameter."""
        if p.type == INT32 and self.bytewise and wire_type == INT32:
            value = float(struct.unpack("<i", struct.pack("<f", wire))[0])
        else:
            value = float(wire)
        if not math.isfinite(value):
            return None
        if p.type == INT32:
            value = float(round(value))
        return value

    def set(self, name: str, wire: float, wire_type: int) -> tuple[int, Param] | None:
        """Apply a PARAM_SET; returns the (index, param) to echo, or None for an unknown name. A read-only,
        invalid or out-of-range value leaves the parameter unchanged (the echo then shows the old value)."""
        found = self.lookup(name, -1)
        if found is None:
            return None
        _, p = found
        value = self.decode(p, wire, wire_type)
        if p.writable and value is not None and p.low <= value <= p.high:
            p.value = value
        return found

    def items(self) -> Iterator[tuple[int, Param]]:
        return enumerate(self._params)


def sim_params(airframe: "AirframeConfig", limits: RoleLimits) -> list[Param]:
    """The read-only SIM_* parameters: which airframe flies and what the wind does."""
    out = [Param("SIM_AIRFRAME", 0 if airframe.kind == "unicycle" else 1, INT32, writable=False)]
    if airframe.kind == "unicycle":
        out += [Param("SIM_V_MIN", limits.v_min, writable=False), Param("SIM_V_MAX", limits.v_max, writable=False)]
    else:
        out += [Param("SIM_VEL_TAU", airframe.velocity_tau, writable=False)]
    w = airframe.wind
    out += [Param("SIM_WIND_SPD", w.speed, writable=False), Param("SIM_WIND_DIR", w.from_deg, writable=False),
            Param("SIM_WIND_TURB", w.gust, writable=False), Param("SIM_WIND_T", w.gust_tau, writable=False),
            Param("SIM_WIND_DRAG", airframe.wind_drag, writable=False)]
    return out


def default_params(flavour: str, sysid: int, limits: RoleLimits, altitude: float,
                   airframe: "AirframeConfig | None" = None) -> ParamTable:
    """The parameter set of one vehicle: real names of the flavour, values from the world contract."""
    from sim.emulator.airframes import AirframeConfig, default_tilt_deg

    airframe = airframe or AirframeConfig()
    omega_deg = math.degrees(limits.omega_max)
    tilt = airframe.tilt_max_deg if airframe.tilt_max_deg is not None else default_tilt_deg(flavour)
    if flavour == "px4":
        return ParamTable([
            Param("MAV_SYS_ID", sysid, INT32, writable=False),
            Param("MAV_TYPE", mavlink.MAV_TYPE_QUADROTOR, INT32, writable=False),
            Param("COM_OF_LOSS_T", 1.0, low=0.1, high=60.0),
            Param("COM_RC_IN_MODE", 4, INT32, low=0, high=4),
            Param("MIS_TAKEOFF_ALT", altitude, low=1.0, high=500.0),
            Param("MPC_TKO_SPEED", 2.5, low=0.1, high=20.0),
            Param("MPC_LAND_SPEED", 1.5, low=0.1, high=20.0),
            Param("MPC_XY_VEL_MAX", limits.v_max, writable=False),
            Param("MPC_ACC_HOR_MAX", limits.u_max, writable=False),
            Param("MPC_YAWRAUTO_MAX", omega_deg, writable=False),
            Param("NAV_DLL_ACT", 0, INT32, low=0, high=6),
            Param("MPC_Z_VEL_MAX_UP", 3.0, low=0.5, high=8.0),
            Param("MPC_Z_VEL_MAX_DN", 1.5, low=0.5, high=4.0),
            Param("MPC_XY_CRUISE", 5.0, low=1.0, high=limits.v_max),
            Param("MPC_TILTMAX_AIR", tilt, low=5.0, high=85.0),  # the range --tilt-max takes
            Param("RTL_RETURN_ALT", 60.0, low=0.0, high=500.0),
            Param("NAV_ACC_RAD", 2.0, low=0.05, high=200.0),
        ] + sim_params(airframe, limits), bytewise=True)
    return ParamTable([
        Param("SYSID_THISMAV", sysid, INT32, writable=False),
        Param("FRAME_CLASS", 1, INT32, writable=False),
        Param("GUID_TIMEOUT", 3.0, low=0.1, high=60.0),
        Param("PILOT_TKOFF_ALT", altitude * 100.0, low=0.0, high=50000.0),  # cm
        Param("WPNAV_SPEED_UP", 250.0, low=10.0, high=2000.0),  # cm/s
        Param("LAND_SPEED", 150.0, low=10.0, high=2000.0),  # cm/s
        Param("WPNAV_SPEED", limits.v_max * 100.0, writable=False),
        Param("WPNAV_ACCEL", limits.u_max * 100.0, writable=False),
        Param("ATC_RATE_Y_MAX", omega_deg, writable=False),
        Param("ARMING_CHECK", 1, INT32, low=0, high=1 << 20),
        Param("FENCE_ENABLE", 0, INT32, low=0, high=1),
        Param("WPNAV_SPEED_DN", 150.0, low=10.0, high=500.0),  # cm/s
        Param("ANGLE_MAX", tilt * 100.0, low=500.0, high=8500.0),  # cdeg, the range --tilt-max takes
        Param("RTL_ALT", 1500.0, low=30.0, high=300000.0),  # cm
        Param("RTL_SPEED", 0.0, low=0.0, high=limits.v_max * 100.0),  # cm/s, 0: WPNAV_SPEED
        Param("WPNAV_RADIUS", 200.0, low=5.0, high=1000.0),  # cm
    ] + sim_params(airframe, limits), bytewise=False)

"""The vehicle as its flight controller reports it: MAVLink telemetry -> one state in the world frame.

LOCAL_POSITION_NED gives position and speed, ATTITUDE the heading, HEARTBEAT the armed state and mode (the only
place they come from), SYS_STATUS health, EXTENDED_SYS_STATE the landed state, OBSTACLE_DISTANCE / DISTANCE_SENSOR
the proximity reading. Frame conversions are sim.contract's."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.contract import (MAV_DISTANCE_NONE, OBSTACLE_SECTORS, SECTOR_WIDTH_DEG, SENSOR_RANGE, ned_to_world,
                          reading_from_sectors, wrap_angle)
from swarm_bridge.mavlink_dialect import mavlink
from swarm_bridge.modes import AutopilotFamily, family_for

# MAV_SYS_STATUS_PREARM_CHECK is is_armable (docs/mavlink.md); a position estimate needs the GPS too
ARMABLE_SENSORS = mavlink.MAV_SYS_STATUS_PREARM_CHECK | mavlink.MAV_SYS_STATUS_SENSOR_GPS


UTC_VALID_AFTER_US = 1_577_836_800_000_000  # 2020-01-01T00:00:00Z: an earlier UNIX time is an unset clock


@dataclass
class ProximityReading:
    """Nearest obstacle return: range m, bearing rad CCW from the heading, and when (vehicle ms)."""

    range_m: float = SENSOR_RANGE
    bearing: float = 0.0
    t_ms: float | None = None


@dataclass
class VehicleState:
    """Everything the agent knows about its own vehicle; updated in place as messages arrive."""

    sysid: int | None = None
    family: AutopilotFamily | None = None
    armed: bool = False
    custom_mode: int | None = None
    mode: str = ""
    heartbeats: int = 0
    sensors_present: int = 0
    sensors_health: int = 0
    landed_state: int = 0
    x: float = math.nan  # world, m east
    y: float = math.nan  # world, m north
    altitude: float = math.nan  # m above home (from -z of LOCAL_POSITION_NED)
    v: float = math.nan  # horizontal speed m/s
    velocity_ne: tuple[float, float] = (math.nan, math.nan)  # horizontal velocity m/s, NED north and east
    psi: float = math.nan  # heading rad, CCW from east
    t_ms: float | None = None  # time_boot_ms of the latest LOCAL_POSITION_NED: the vehicle clock
    utc_offset_ms: float | None = None  # UNIX time minus the vehicle clock, from SYSTEM_TIME once GPS time is set
    attitude_t_ms: float | None = None
    home_amsl: float | None = None  # m, from GLOBAL_POSITION_INT
    proximity: ProximityReading = field(default_factory=ProximityReading)
    texts: deque = field(default_factory=lambda: deque(maxlen=50))

    @property
    def has_position(self) -> bool:
        return self.t_ms is not None and self.attitude_t_ms is not None

    @property
    def healthy(self) -> bool:
        """Armable (PREARM_CHECK healthy) with a healthy GPS, as MAVSDK's is_armable / is_global_position_ok."""
        need = ARMABLE_SENSORS
        return (self.sensors_health & need) == need and (self.sensors_present & need) == need

    @property
    def airborne(self) -> bool:
        return self.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR

    def world_state(self) -> np.ndarray:
        """[x, y, v, psi] as the contract's observation functions take it."""
        return np.array([self.x, self.y, self.v, self.psi])

    def proximity_now(self, now_ms: float | None, stale_ms: float) -> tuple[float, float, bool]:
        """(range, bearing, fresh): a reading older than stale_ms reads as nothing in range."""
        p = self.proximity
        if p.t_ms is None or now_ms is None or now_ms - p.t_ms > stale_ms:
            return SENSOR_RANGE, 0.0, False
        return p.range_m, p.bearing, True

    # ---- updates (each returns nothing; the link calls the one matching the message type) ------------------------
    def on_heartbeat(self, m: Any) -> None:
        if self.family is None:
            self.family = family_for(m.autopilot)
        self.heartbeats += 1
        self.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.custom_mode = int(m.custom_mode)
        self.mode = self.family.mode_name(self.custom_mode)

    def on_sys_status(self, m: Any) -> None:
        self.sensors_present = int(m.onboard_control_sensors_present)
        self.sensors_health = int(m.onboard_control_sensors_health)

    def on_extended_sys_state(self, m: Any) -> None:
        self.landed_state = int(m.landed_state)

    def on_local_position(self, m: Any) -> None:
        x, y, _, alt = ned_to_world(m.x, m.y, m.z, 0.0)
        self.x, self.y, self.altitude = float(x), float(y), float(alt)
        self.v = math.hypot(m.vx, m.vy)
        self.velocity_ne = (float(m.vx), float(m.vy))
        self.t_ms = float(m.time_boot_ms)

    def on_attitude(self, m: Any) -> None:
        self.psi = float(wrap_angle(math.pi / 2 - m.yaw))
        self.attitude_t_ms = float(m.time_boot_ms)

    def utc_ms(self) -> float | None:
        """The vehicle clock now as UNIX time in ms (GPS time), or None before SYSTEM_TIME has given a valid one."""
        if self.t_ms is None or self.utc_offset_ms is None:
            return None
        return self.t_ms + self.utc_offset_ms

    def on_system_time(self, m: Any) -> None:
        """SYSTEM_TIME samples UNIX time and the boot clock at one instant; a UNIX time before 2020 is a clock that
        GPS has not set yet (PX4 sends 0, or its RTC's default, until it has a fix) and is not used."""
        if m.time_unix_usec >= UTC_VALID_AFTER_US:
            self.utc_offset_ms = m.time_unix_usec / 1000.0 - float(m.time_boot_ms)

    def on_global_position(self, m: Any) -> None:
        self.home_amsl = (m.alt - m.relative_alt) / 1000.0

    def on_obstacle_distance(self, m: Any) -> None:
        self.proximity = ProximityReading(*nearest_obstacle(m), t_ms=m.time_usec / 1000.0)

    def on_distance_sensor(self, m: Any) -> None:
        """A single-beam rangefinder pointing along a yaw rotation (MAV_SENSOR_ROTATION_NONE .. YAW_315)."""
        yaw_rotation = mavlink.MAV_SENSOR_ROTATION_NONE <= m.orientation <= mavlink.MAV_SENSOR_ROTATION_YAW_315
        if not yaw_rotation or m.current_distance >= MAV_DISTANCE_NONE:
            return
        rng = m.current_distance / 100.0
        t = m.time_boot_ms
        if not (m.min_distance <= m.current_distance <= m.max_distance) or rng >= SENSOR_RANGE:
            rng, bearing = SENSOR_RANGE, 0.0
        else:
            bearing = float(wrap_angle(-math.radians(45.0 * m.orientation)))  # rotations are clockwise
        p = self.proximity
        if p.t_ms is not None and t - p.t_ms < 50 and p.range_m < rng:
            return  # another sensor saw something nearer in the same instant
        self.proximity = ProximityReading(rng, bearing, float(t))


def nearest_obstacle(m: Any) -> tuple[float, float]:
    """(range m, bearing CCW) of the nearest valid return of an OBSTACLE_DISTANCE message.

    The layout the contract's reading_from_sectors expects (72 x 5 deg from straight ahead, body FRD) is read by it;
    any other increment or offset is read generically, so a real sensor's layout works too."""
    dists = list(m.distances)
    inc = float(m.increment_f) if getattr(m, "increment_f", 0.0) else float(m.increment)
    offset = float(getattr(m, "angle_offset", 0.0))
    if abs(inc - SECTOR_WIDTH_DEG) < 1e-6 and offset == 0.0 and len(dists) == OBSTACLE_SECTORS:
        return reading_from_sectors(dists)
    if inc <= 0:
        return SENSOR_RANGE, 0.0
    lo, hi = int(m.min_distance), int(m.max_distance)
    best, best_k = None, 0
    for k, d in enumerate(dists):
        if lo <= d <= hi and d != MAV_DISTANCE_NONE and (best is None or d < best):
            best, best_k = d, k
    if best is None or best / 100.0 >= SENSOR_RANGE:
        return SENSOR_RANGE, 0.0
    return best / 100.0, float(wrap_angle(-math.radians(offset + best_k * inc)))

"""Telemetry: building each streamed MAVLink message from a vehicle's state, and the per-vehicle stream schedule.

Positions go out in LOCAL_NED with its origin at the world origin (so ned_to_world recovers world x, y) and as
GLOBAL_POSITION_INT from a configurable geodetic home of that origin."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from sim.contract import (SECTOR_WIDTH_DEG, SENSOR_MAX_CM, SENSOR_MIN_CM, obstacle_distance_sectors,
                          turn_rate_to_ned, world_to_ned, world_velocity_to_ned)
from sim.emulator.mavlink import mavlink
from sim.emulator.vehicle import Vehicle

EARTH_RADIUS = 6_378_137.0  # m, WGS-84 equatorial radius; flat-earth is exact enough over 700 m
POLE_MARGIN_M = 5_000.0  # m: the airspace and whatever flies out of it stay this far from home
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_PROXIMITY
           | mavlink.MAV_SYS_STATUS_GEOFENCE  # present and healthy, so MAVProxy reports no breach
           | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY | mavlink.MAV_SYS_STATUS_PREARM_CHECK)

# Default rates in Hz of emulated time; HEARTBEAT is special (1 Hz of wall time, see Emulator).
FAST_STREAMS = ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")
DEFAULT_RATES = {"SYS_STATUS": 2.0, "GPS_RAW_INT": 5.0, "EXTENDED_SYS_STATE": 5.0, "OBSTACLE_DISTANCE": 10.0,
                 "HOME_POSITION": 0.5, "SYSTEM_TIME": 1.0}


@dataclass(frozen=True)
class Geodetic:
    """Geodetic position of the world origin (x = 0 east, y = 0 north, ground level)."""

    lat: float = 47.397742  # PX4 SITL's default home
    lon: float = 8.545594
    alt: float = 488.0  # m AMSL

    def validate(self) -> None:
        """Refuse what no GPS message can carry: latitude outside (-90, 90) (and near enough a pole that the flat-
        earth conversion of the airspace would cross it), longitude outside [-180, 180], absurd altitudes."""
        if not all(math.isfinite(v) for v in (self.lat, self.lon, self.alt)):
            raise ValueError(f"home must be finite, got {self.lat} {self.lon} {self.alt}")
        if not -90.0 < self.lat < 90.0:
            raise ValueError(f"home latitude must be in (-90, 90) degrees, got {self.lat:g}")
        if not -180.0 <= self.lon <= 180.0:
            raise ValueError(f"home longitude must be in [-180, 180] degrees, got {self.lon:g}")
        if not -1000.0 <= self.alt <= 10_000.0:
            raise ValueError(f"home altitude must be in [-1000, 10000] m AMSL, got {self.alt:g}")
        if abs(self.lat) + math.degrees(POLE_MARGIN_M / EARTH_RADIUS) >= 90.0:
            raise ValueError(f"home latitude {self.lat:g} is within {POLE_MARGIN_M / 1000:g} km of a pole: "
                             "the airspace's flat-earth conversion would cross it")

    def to_global(self, north: float, east: float) -> tuple[int, int]:
        """(lat, lon) in degE7 of a local NED point."""
        lat = self.lat + math.degrees(north / EARTH_RADIUS)
        lon = self.lon + math.degrees(east / (EARTH_RADIUS * math.cos(math.radians(self.lat))))
        if not -180.0 <= lon < 180.0:  # across the antimeridian
            lon = (lon + 180.0) % 360.0 - 180.0
        return int(round(lat * 1e7)), int(round(lon * 1e7))


@dataclass
class Snapshot:
    """Everything a message builder may read about one vehicle at one instant."""

    vehicle: Vehicle
    state: np.ndarray  # (4,) x, y, v, psi
    omega: float  # current turn rate, rad/s CCW
    spawn: np.ndarray  # (4,) where home is
    home: Geodetic
    boot_ms: int  # emulated milliseconds since start, so rates computed from it match the kinematics
    obstacles: np.ndarray  # (O, 2) active obstacle centres
    velocity: tuple[float, float] | None = None  # world ground velocity when it is not v along psi (multirotor, wind)
    tilt: tuple[float, float] = (0.0, 0.0)  # roll, pitch (rad)
    utc_epoch_us: int = 0  # UNIX time (us) of the emulated clock's zero: one GPS time shared by every vehicle


def _ned(s: Snapshot):
    x, y, v, psi = (float(a) for a in s.state)
    n, e, d, yaw = world_to_ned(x, y, psi, s.vehicle.altitude)
    if s.velocity is None:
        vn, ve = world_velocity_to_ned(v, psi)
    else:
        ve, vn = s.velocity  # world x east, y north
    return float(n), float(e), float(d), float(yaw), float(vn), float(ve), -s.vehicle.climb_rate_now


def heartbeat(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_heartbeat_message:
    veh = s.vehicle
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if veh.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    status = mavlink.MAV_STATE_ACTIVE if veh.armed else mavlink.MAV_STATE_STANDBY
    return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, veh.flavour.autopilot, base,
                                veh.flavour.custom_mode(veh.mode), status)


def sys_status(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_sys_status_message:
    return mav.sys_status_encode(SENSORS, SENSORS, SENSORS, 200, 16_200, 500, 100, 0, 0, 0, 0, 0, 0)


def attitude(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_attitude_message:
    _, _, _, yaw, _, _, _ = _ned(s)
    return mav.attitude_encode(s.boot_ms, s.tilt[0], s.tilt[1], yaw, 0.0, 0.0, float(turn_rate_to_ned(s.omega)))


def local_position_ned(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_local_position_ned_message:
    n, e, d, _, vn, ve, vd = _ned(s)
    return mav.local_position_ned_encode(s.boot_ms, n, e, d, vn, ve, vd)


def global_position_int(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_global_position_int_message:
    n, e, d, yaw, vn, ve, vd = _ned(s)
    lat, lon = s.home.to_global(n, e)
    hdg = int(round(math.degrees(yaw) * 100)) % 36000
    return mav.global_position_int_encode(s.boot_ms, lat, lon, int(round((s.home.alt - d) * 1000)), int(round(-d * 1000)),
                                          int(round(vn * 100)), int(round(ve * 100)), int(round(vd * 100)), hdg)


def gps_raw_int(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_gps_raw_int_message:
    n, e, d, yaw, vn, ve, _ = _ned(s)
    lat, lon = s.home.to_global(n, e)
    cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000 if math.hypot(vn, ve) > 0.1 else 65535
    return mav.gps_raw_int_encode(s.boot_ms * 1000, mavlink.GPS_FIX_TYPE_3D_FIX, lat, lon, int(round((s.home.alt - d) * 1000)),
                                  80, 120, int(round(math.hypot(vn, ve) * 100)), cog, 14)


def system_time(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_system_time_message:
    """SYSTEM_TIME: UNIX time as a GPS receiver sets it (the same for every vehicle) and this vehicle's boot clock,
    sampled at one instant, so a receiver can map the one onto the other (swarm_bridge: sample ages on the bus)."""
    return mav.system_time_encode(s.utc_epoch_us + s.boot_ms * 1000, s.boot_ms & 0xFFFFFFFF)


def extended_sys_state(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_extended_sys_state_message:
    return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, s.vehicle.landed_state)


def home_position(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_home_position_message:
    x, y, _, psi = (float(a) for a in s.spawn)
    n, e, _, _ = world_to_ned(x, y, psi, 0.0)
    lat, lon = s.home.to_global(float(n), float(e))
    return mav.home_position_encode(lat, lon, int(round(s.home.alt * 1000)), float(n), float(e), 0.0, [1.0, 0.0, 0.0, 0.0],
                                    0.0, 0.0, 0.0, s.boot_ms * 1000)


def obstacle_distance(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_obstacle_distance_message:
    sectors = obstacle_distance_sectors(s.state, s.obstacles)
    return mav.obstacle_distance_encode(s.boot_ms * 1000, mavlink.MAV_DISTANCE_SENSOR_LASER, sectors.tolist(),
                                        int(SECTOR_WIDTH_DEG), SENSOR_MIN_CM, SENSOR_MAX_CM, float(SECTOR_WIDTH_DEG),
                                        0.0, mavlink.MAV_FRAME_BODY_FRD)


def autopilot_version(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_autopilot_version_message:
    px4 = s.vehicle.flavour.name == "px4"
    caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if px4 else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST))
    version = (1 << 24) | (14 << 16) | (0 << 8) | 255 if px4 else (4 << 24) | (5 << 16) | (0 << 8) | 255
    vid = s.vehicle.sysid  # the identity, unique beyond 254 vehicles: the uid tells repeated system ids apart
    return mav.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5357_0000 + vid,
                                        [vid & 0xFF, vid >> 8] + [0] * 16)


BUILDERS: dict[str, Callable] = {
    "HEARTBEAT": heartbeat, "SYS_STATUS": sys_status, "ATTITUDE": attitude, "LOCAL_POSITION_NED": local_position_ned,
    "GLOBAL_POSITION_INT": global_position_int, "GPS_RAW_INT": gps_raw_int, "EXTENDED_SYS_STATE": extended_sys_state,
    "HOME_POSITION": home_position, "OBSTACLE_DISTANCE": obstacle_distance, "AUTOPILOT_VERSION": autopilot_version,
    "SYSTEM_TIME": system_time,
}
MESSAGE_ID = {mavlink.mavlink_map[i].msgname: i for i in mavlink.mavlink_map}
NAME_BY_ID = {MESSAGE_ID[name]: name for name in BUILDERS}  # the messages REQUEST_MESSAGE / intervals can name


STREAMS = [name for name in BUILDERS if name not in ("HEARTBEAT", "AUTOPILOT_VERSION")]  # what intervals can set


class FleetSchedule:
    """When each streamed message of every vehicle is next due, in emulated seconds: arrays (vehicle, stream), so
    one comparison per wake tells which of N vehicles owe which message. SET_MESSAGE_INTERVAL edits one row."""

    def __init__(self, n: int, rates: dict[str, float], phases: np.ndarray, start: float = 0.0):
        self.names = list(STREAMS)
        self.column = {name: k for k, name in enumerate(self.names)}
        self.default_rates = {name: float(rates.get(name, 0.0)) for name in self.names}
        self.period = np.full((n, len(self.names)), np.inf)
        self.next_due = np.full((n, len(self.names)), np.inf)
        for name, hz in self.default_rates.items():
            if hz > 0:
                k = self.column[name]
                self.period[:, k] = 1.0 / hz
                self.next_due[:, k] = start + phases

    def set_rate(self, i: int, name: str, hz: float, now: float) -> None:
        """hz <= 0 stops the stream of vehicle i."""
        k = self.column[name]
        if hz <= 0:
            self.period[i, k] = self.next_due[i, k] = np.inf
        else:
            self.period[i, k], self.next_due[i, k] = 1.0 / hz, now

    def due(self, now: float) -> np.ndarray:
        """(vehicle, stream) due at `now`, at most one each; a stream a period behind catches up on the next wakes, one
        further behind is re-anchored (a stalled loop never answers with a burst)."""
        d = now >= self.next_due - 1e-9  # the tolerance keeps float drift from pushing a send to the next tick
        if d.any():
            p = self.period
            t = self.next_due + p
            self.next_due = np.where(d, np.where(t > now - 2 * p, t, now + p), self.next_due)
        return d

    def row(self, i: int) -> "StreamSchedule":
        return StreamSchedule(self, i)


class StreamSchedule:
    """One vehicle's row of the fleet schedule, as the command handlers edit it."""

    def __init__(self, fleet: FleetSchedule, i: int):
        self.fleet, self.i = fleet, i

    def set_rate(self, name: str, hz: float, now: float) -> None:
        self.fleet.set_rate(self.i, name, hz, now)

    def reset_default(self, name: str, now: float) -> None:
        self.set_rate(name, self.fleet.default_rates.get(name, 0.0), now)

    def interval_us(self, name: str) -> int:
        p = self.fleet.period[self.i, self.fleet.column[name]] if name in self.fleet.column else np.inf
        return -1 if not np.isfinite(p) else int(round(p * 1e6))

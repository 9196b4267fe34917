"""The world contract: the one place that defines units, limits, dynamics, frames and observations.

The simulator, the MAVLink emulator and the onboard agent all import this module, so the three can
never disagree about the physics, the observation layout or the MAVLink frame conventions.
Everything is SI (metres, seconds, radians) and vectorised over any leading batch shape.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

# ---------------------------------------------------------------------------------------------
# Time, airspace and event radii (docs/world.md; shared by simulator, emulator and agent).
# ---------------------------------------------------------------------------------------------
DT: Final[float] = 0.1  # s, one control step
AIRSPACE_X: Final[float] = 700.0  # m, x in [0, AIRSPACE_X] (east)
AIRSPACE_Y: Final[float] = 600.0  # m, y in [0, AIRSPACE_Y] (north)
GOAL_RADIUS: Final[float] = 40.0  # m, leader within this of the goal = success
COLLISION_RADIUS: Final[float] = 20.0  # m, vehicle centre to obstacle centre below this = collision
OBSTACLE_WARN_RADIUS: Final[float] = 40.0  # m, r_o = -2 band and the leader's O_flag radius
BOUNDARY_MARGIN: Final[float] = 50.0  # m, r_e penalty band inside the airspace edge
FORMATION_RADIUS: Final[float] = 50.0  # m, follower within this of the leader = in formation
FORMATION_CLOSE_RADIUS: Final[float] = 40.0  # m, r_f2 = +100 band
SPEED_MATCH_TOL: Final[float] = 1.0  # m/s, |v_L - v_F| below this = speed matched
SENSOR_RANGE: Final[float] = 100.0  # m, proximity sensor range of the `extended` profile

LEADER: Final[int] = 0
FOLLOWER: Final[int] = 1


@dataclass(frozen=True)
class RoleLimits:
    """Kinematic envelope of one role: speed range, acceleration and turn-rate bounds."""

    v_min: float
    v_max: float
    u_max: float  # m/s^2, |u| <= u_max
    omega_max: float  # rad/s, |omega| <= omega_max


LEADER_LIMITS: Final = RoleLimits(v_min=10.0, v_max=20.0, u_max=3.0, omega_max=math.pi / 3)
FOLLOWER_LIMITS: Final = RoleLimits(v_min=10.0, v_max=30.0, u_max=6.0, omega_max=math.pi / 3)
ROLE_LIMITS: Final = {LEADER: LEADER_LIMITS, FOLLOWER: FOLLOWER_LIMITS}


def limits_for(role: int | str) -> RoleLimits:
    """Limits of a role given as LEADER/FOLLOWER or "leader"/"follower"."""
    if isinstance(role, str):
        role = {"leader": LEADER, "follower": FOLLOWER}.get(role, -1)
    if role not in ROLE_LIMITS:
        raise ValueError(f"unknown role {role!r}: expected 'leader' or 'follower'")
    return ROLE_LIMITS[role]


def limit_arrays(roles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-vehicle (v_min, v_max, u_max, omega_max) arrays for an integer role array."""
    table = role_table(roles)
    return table[..., 0], table[..., 1], table[..., 2], table[..., 3]


_LEADER_ROW = np.array([LEADER_LIMITS.v_min, LEADER_LIMITS.v_max, LEADER_LIMITS.u_max, LEADER_LIMITS.omega_max])
_FOLLOWER_ROW = np.array([FOLLOWER_LIMITS.v_min, FOLLOWER_LIMITS.v_max, FOLLOWER_LIMITS.u_max, FOLLOWER_LIMITS.omega_max])


def role_table(roles: np.ndarray) -> np.ndarray:
    """(*roles.shape, 4) rows [v_min, v_max, u_max, omega_max] per vehicle.

    Built at the roles' own shape (not the batch's) and left to broadcast, so the batched step pays
    for one tiny lookup instead of four batch-sized selects."""
    return np.where((np.asarray(roles) == LEADER)[..., None], _LEADER_ROW, _FOLLOWER_ROW)


# ---------------------------------------------------------------------------------------------
# Angles and dynamics (paper eq. 1).
# ---------------------------------------------------------------------------------------------
def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap to (-pi, pi]."""
    w = _wrap(np.asarray(a, dtype=np.float64))
    return float(w) if np.ndim(w) == 0 else w


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def scale_action(a: np.ndarray, roles: np.ndarray) -> np.ndarray:
    """Map normalised actions a in [-1, 1]^2 to physical [u m/s^2, omega rad/s] per role.

    a has shape (..., 2) and roles broadcasts against a[..., 0]."""
    a = np.asarray(a, dtype=np.float64)
    a = np.minimum(np.maximum(a, -1.0), 1.0)  # np.clip's semantics without its Python overhead
    return a * role_table(roles)[..., 2:4]


def unscale_action(phys: np.ndarray, roles: np.ndarray) -> np.ndarray:
    """Inverse of scale_action (physical [u, omega] to [-1, 1]^2), clipped to the role's limits."""
    phys = np.asarray(phys, dtype=np.float64)
    _, _, u_max, om_max = limit_arrays(np.broadcast_to(roles, phys.shape[:-1]))
    return np.clip(np.stack([phys[..., 0] / u_max, phys[..., 1] / om_max], axis=-1), -1.0, 1.0)


def step_dynamics(
    state: np.ndarray,
    control: np.ndarray,
    roles: np.ndarray,
    dt: float = DT,
    enforce_min_speed: bool = True,
) -> np.ndarray:
    """One explicit-Euler step of the unicycle model (paper eq. 1), vectorised.

    state (..., 4) = [x, y, v, psi]; control (..., 2) = physical [u, omega], clipped to the
    role's bounds. Position advances with the speed and heading of step t; then v is clipped to
    the role's speed range and psi wrapped to (-pi, pi]. `enforce_min_speed=False` lets a
    multirotor in hold brake below v_min (the emulator's hold/loiter); the policy never uses it.
    """
    state = np.asarray(state, dtype=np.float64)
    control = np.asarray(control, dtype=np.float64)
    table = role_table(roles)  # broadcasts against the batch; no batch-sized limit arrays
    u_max, om_max = table[..., 2], table[..., 3]
    u = np.minimum(np.maximum(control[..., 0], -u_max), u_max)
    om = np.minimum(np.maximum(control[..., 1], -om_max), om_max)
    x, y, v, psi = state[..., 0], state[..., 1], state[..., 2], state[..., 3]
    lo = table[..., 0] if enforce_min_speed else 0.0
    out = np.empty(np.broadcast_shapes(state.shape, control.shape[:-1] + (4,), table.shape[:-1] + (4,)))
    out[..., 0] = x + v * dt * np.cos(psi)
    out[..., 1] = y + v * dt * np.sin(psi)
    out[..., 2] = np.minimum(np.maximum(v + u * dt, lo), table[..., 1])
    out[..., 3] = _wrap(psi + om * dt)
    return out


# ---------------------------------------------------------------------------------------------
# Frames: world (x east, y north, psi CCW from east) <-> MAVLink LOCAL_NED (x north, y east, z down,
# yaw 0 = north, clockwise positive). docs/world.md, Units and frames.
# ---------------------------------------------------------------------------------------------
def world_to_ned(
    x: np.ndarray | float, y: np.ndarray | float, psi: np.ndarray | float, altitude: np.ndarray | float = 0.0
) -> tuple[np.ndarray | float, np.ndarray | float, np.ndarray | float, np.ndarray | float]:
    """World position, heading and altitude -> (north, east, down, yaw_ned)."""
    return y, x, -altitude, wrap_angle(np.pi / 2 - psi)


def ned_to_world(
    north: np.ndarray | float, east: np.ndarray | float, down: np.ndarray | float, yaw_ned: np.ndarray | float
) -> tuple[np.ndarray | float, np.ndarray | float, np.ndarray | float, np.ndarray | float]:
    """(north, east, down, yaw_ned) -> world (x, y, psi, altitude)."""
    return east, north, wrap_angle(np.pi / 2 - yaw_ned), -down


def world_velocity_to_ned(v: np.ndarray | float, psi: np.ndarray | float) -> tuple[np.ndarray | float, np.ndarray | float]:
    """Speed v along world heading psi -> (v_north, v_east)."""
    return v * np.sin(psi), v * np.cos(psi)


def ned_velocity_to_world(v_north: np.ndarray | float, v_east: np.ndarray | float) -> tuple[np.ndarray | float, np.ndarray | float]:
    """(v_north, v_east) -> (speed, world heading of the velocity vector)."""
    return np.hypot(v_north, v_east), np.arctan2(v_north, v_east)


def body_to_ned(
    forward: np.ndarray | float, right: np.ndarray | float, yaw_ned: np.ndarray | float
) -> tuple[np.ndarray | float, np.ndarray | float]:
    """A body-frame (FRD) horizontal vector -> (north, east) at NED yaw `yaw_ned`."""
    c, s = np.cos(yaw_ned), np.sin(yaw_ned)
    return forward * c - right * s, forward * s + right * c


def turn_rate_to_ned(omega: np.ndarray | float) -> np.ndarray | float:
    """World turn rate (CCW positive) -> NED yaw rate (clockwise positive)."""
    return -omega


def turn_rate_from_ned(yaw_rate_ned: np.ndarray | float) -> np.ndarray | float:
    """NED yaw rate (clockwise positive) -> world turn rate (CCW positive)."""
    return -yaw_rate_ned


# ---------------------------------------------------------------------------------------------
# Policy action <-> MAVLink setpoint. The agent turns [u, omega] into a setpoint; the emulator
# turns the setpoint back into [u, omega] and flies step_dynamics, so both directions live here.
# ---------------------------------------------------------------------------------------------
def action_to_velocity_setpoint(v: float, psi: float, u: float, omega: float, role: int, dt: float = DT) -> tuple[float, float, float]:
    """[u, omega] at state (v, psi) -> NED velocity + yaw-rate setpoint (vn, ve, yaw_rate_ned).

    The commanded velocity is the speed the vehicle reaches after one step, along the current
    heading; the turn is carried by the yaw rate, as eq. 1 advances position before heading."""
    lim = limits_for(role)
    v_cmd = float(np.clip(v + np.clip(u, -lim.u_max, lim.u_max) * dt, lim.v_min, lim.v_max))
    vn, ve = world_velocity_to_ned(v_cmd, psi)
    return float(vn), float(ve), float(turn_rate_to_ned(np.clip(omega, -lim.omega_max, lim.omega_max)))


def velocity_setpoint_to_action(v: float, v_sp_speed: float, yaw_rate_ned: float, role: int, dt: float = DT) -> tuple[float, float]:
    """Velocity + yaw-rate setpoint -> physical [u, omega] that tracks it within the role's limits."""
    lim = limits_for(role)
    u = float(np.clip((v_sp_speed - v) / dt, -lim.u_max, lim.u_max))
    om = float(np.clip(turn_rate_from_ned(yaw_rate_ned), -lim.omega_max, lim.omega_max))
    return u, om


def yaw_setpoint_to_turn_rate(psi: float, yaw_target_ned: float, role: int, dt: float = DT) -> float:
    """Absolute NED yaw target -> world turn rate that reaches it as fast as the role allows."""
    lim = limits_for(role)
    psi_target = wrap_angle(np.pi / 2 - yaw_target_ned)
    return float(np.clip(wrap_angle(psi_target - psi) / dt, -lim.omega_max, lim.omega_max))


# ---------------------------------------------------------------------------------------------
# Observations and the two observation profiles (docs/world.md, Observations).
# ---------------------------------------------------------------------------------------------
PROFILES: Final = ("paper", "extended")
LEADER_OBS_FIELDS: Final = ("x", "y", "v", "psi", "goal_x", "goal_y", "obstacle_flag")
FOLLOWER_OBS_FIELDS: Final = ("x", "y", "v", "psi", "leader_x", "leader_y", "leader_v")
EXTENDED_FIELDS: Final = ("obstacle_range", "obstacle_bearing")
OBS_UNITS: Final = {
    "x": "m", "y": "m", "v": "m/s", "psi": "rad", "goal_x": "m", "goal_y": "m", "obstacle_flag": "0/1",
    "leader_x": "m", "leader_y": "m", "leader_v": "m/s", "obstacle_range": "m", "obstacle_bearing": "rad",
}
FLAG_INDEX: Final = LEADER_OBS_FIELDS.index("obstacle_flag")


def check_profile(profile: str) -> str:
    if profile not in PROFILES:
        raise ValueError(f"unknown observation profile {profile!r}: expected one of {PROFILES}")
    return profile


def obs_fields(role: int, profile: str) -> tuple[str, ...]:
    """Names of the observation components of a role under a profile, in order."""
    base = LEADER_OBS_FIELDS if role == LEADER else FOLLOWER_OBS_FIELDS
    return base + (EXTENDED_FIELDS if check_profile(profile) == "extended" else ())


def obs_dim(profile: str) -> int:
    """Length of z_L and z_F (they are equal under both profiles)."""
    return 7 + (2 if check_profile(profile) == "extended" else 0)


def obstacle_geometry(
    state: np.ndarray, obstacles: np.ndarray, obstacle_mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the nearest obstacle centre and its bearing from the vehicle heading (CCW).

    state (..., 4) and obstacles (..., O, 2) broadcast over their leading dimensions (insert an
    axis for several vehicles: state (E, V, 4) with obstacles[:, None] (E, 1, O, 2)); mask (..., O).
    With no valid obstacle the distance is +inf and the bearing 0."""
    state = np.asarray(state, dtype=np.float64)
    obstacles = np.asarray(obstacles, dtype=np.float64)
    dx = obstacles[..., 0] - state[..., 0, None]
    dy = obstacles[..., 1] - state[..., 1, None]
    d = np.hypot(dx, dy)
    if obstacle_mask is not None:
        d = np.where(np.asarray(obstacle_mask, dtype=bool), d, np.inf)
    if d.shape[-1] == 0:
        shape = d.shape[:-1]
        return np.full(shape, np.inf), np.zeros(shape)
    idx = np.argmin(d, axis=-1)[..., None]
    dist = np.take_along_axis(d, idx, axis=-1)[..., 0]
    bx = np.take_along_axis(np.broadcast_to(dx, d.shape), idx, axis=-1)[..., 0]
    by = np.take_along_axis(np.broadcast_to(dy, d.shape), idx, axis=-1)[..., 0]
    bearing = np.where(np.isfinite(dist), wrap_angle(np.arctan2(by, bx) - state[..., 3]), 0.0)
    return dist, bearing


def nearest_obstacle_distance(pos: np.ndarray, obstacles: np.ndarray, obstacle_mask: np.ndarray | None = None) -> np.ndarray:
    """Distance from positions (..., 2) to the nearest obstacle centre (shapes as obstacle_geometry)."""
    pos = np.asarray(pos, dtype=np.float64)
    obstacles = np.asarray(obstacles, dtype=np.float64)
    d = np.hypot(obstacles[..., 0] - pos[..., 0, None], obstacles[..., 1] - pos[..., 1, None])
    if obstacle_mask is not None:
        d = np.where(np.asarray(obstacle_mask, dtype=bool), d, np.inf)
    return np.full(d.shape[:-1], np.inf) if d.shape[-1] == 0 else min_last_axis(d)


def min_last_axis(d: np.ndarray) -> np.ndarray:
    """d.min(axis=-1), computed column by column when the axis is short.

    numpy's reduction over a short trailing axis is several times slower than a few elementwise
    minimums (a handful of obstacles, vehicle pairs); the result is the same, min is exact."""
    n = d.shape[-1]
    if n == 0 or n > 16:
        return d.min(axis=-1)
    out = d[..., 0]
    for k in range(1, n):
        out = np.minimum(out, d[..., k])
    return out if n > 1 else out.copy()


def sensor_reading(dist: np.ndarray, bearing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the proximity sensor of range SENSOR_RANGE reports for a true (dist, bearing):
    nothing within range reads (SENSOR_RANGE, 0)."""
    seen = np.asarray(dist) < SENSOR_RANGE
    return np.where(seen, dist, SENSOR_RANGE), np.where(seen, bearing, 0.0)


def proximity_reading(
    state: np.ndarray, obstacles: np.ndarray, obstacle_mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The `extended` profile's proximity sensor: (range, bearing CCW from heading) of the
    nearest obstacle centre, (SENSOR_RANGE, 0) when none is in range. Shapes as obstacle_geometry."""
    return sensor_reading(*obstacle_geometry(state, obstacles, obstacle_mask))


def leader_observation(
    leader_state: np.ndarray,
    goal: np.ndarray,
    obstacle_range: np.ndarray,
    obstacle_bearing: np.ndarray,
    profile: str,
    noise: np.ndarray | None = None,
) -> np.ndarray:
    """z_L from the leader's state (..., 4), the goal (..., 2) and its nearest-obstacle reading.

    The flag is 1 when the nearest obstacle centre is within OBSTACLE_WARN_RADIUS and carries no
    noise; `noise` (..., obs_dim) is added to every other component."""
    s = np.asarray(leader_state, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    rng = np.asarray(obstacle_range, dtype=np.float64)
    extended = check_profile(profile) == "extended"
    brg = np.asarray(obstacle_bearing, dtype=np.float64) if extended else None
    shape = np.broadcast_shapes(s.shape[:-1], g.shape[:-1], rng.shape, *(() if brg is None else (brg.shape,)))
    # filled column by column: a batch-sized stack of broadcast parts costs several times more
    z = np.empty(shape + (obs_dim(profile),))
    z[..., 0:4] = s[..., 0:4]
    z[..., 4:6] = g[..., 0:2]
    z[..., FLAG_INDEX] = rng < OBSTACLE_WARN_RADIUS
    if extended:
        z[..., 7] = rng
        z[..., 8] = brg
    if noise is not None:
        noise = np.asarray(noise, dtype=np.float64)
        if noise.shape != z.shape:
            z = np.broadcast_to(z, np.broadcast_shapes(z.shape, noise.shape)).copy()
        z[..., :FLAG_INDEX] += noise[..., :FLAG_INDEX]  # the flag carries no noise
        z[..., FLAG_INDEX + 1:] += noise[..., FLAG_INDEX + 1:]
    return z


def follower_observation(
    follower_state: np.ndarray,
    leader_state: np.ndarray,
    obstacle_range: np.ndarray,
    obstacle_bearing: np.ndarray,
    profile: str,
    noise: np.ndarray | None = None,
) -> np.ndarray:
    """z_F from a follower's state (..., 4), the leader's true state (..., 4) broadcast against
    it, and the follower's own nearest-obstacle reading; `noise` is added to every component."""
    f = np.asarray(follower_state, dtype=np.float64)
    lead = np.asarray(leader_state, dtype=np.float64)
    extended = check_profile(profile) == "extended"
    shape = np.broadcast_shapes(f.shape[:-1], lead.shape[:-1])
    if extended:
        rng = np.asarray(obstacle_range, dtype=np.float64)
        brg = np.asarray(obstacle_bearing, dtype=np.float64)
        shape = np.broadcast_shapes(shape, rng.shape, brg.shape)
    z = np.empty(shape + (obs_dim(profile),))
    z[..., 0:4] = f[..., 0:4]
    z[..., 4:7] = lead[..., 0:3]
    if extended:
        z[..., 7] = rng
        z[..., 8] = brg
    return z if noise is None else z + noise


# ---------------------------------------------------------------------------------------------
# OBSTACLE_DISTANCE as a real proximity sensor fills it, and the reading the agent recovers.
# ---------------------------------------------------------------------------------------------
OBSTACLE_SECTORS: Final[int] = 72  # MAVLink OBSTACLE_DISTANCE holds 72 uint16 distances
SECTOR_WIDTH_DEG: Final[float] = 5.0
MAV_DISTANCE_NONE: Final[int] = 65535  # "unknown / no sensor" in a sector (MAVLink spec)
SENSOR_MIN_CM: Final[int] = 20
SENSOR_MAX_CM: Final[int] = int(SENSOR_RANGE * 100)


def obstacle_distance_sectors(state: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """72 sector distances (cm, uint16) for one vehicle, body frame (sector 0 straight ahead,
    clockwise, as MAV_FRAME_BODY_FRD with angle_offset 0). Sectors with nothing in range read
    SENSOR_MAX_CM + 1 ("no obstacle"), as ArduPilot and PX4 expect."""
    out = np.full(OBSTACLE_SECTORS, SENSOR_MAX_CM + 1, dtype=np.uint16)
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
    if obstacles.size == 0:
        return out
    rel = obstacles - np.asarray(state[:2], dtype=np.float64)
    dist = np.linalg.norm(rel, axis=-1)
    bearing_ccw = wrap_angle(np.arctan2(rel[:, 1], rel[:, 0]) - state[3])
    sector = np.mod(np.round(np.degrees(-bearing_ccw) / SECTOR_WIDTH_DEG).astype(int), OBSTACLE_SECTORS)
    cm = np.clip(np.round(dist * 100.0), SENSOR_MIN_CM, SENSOR_MAX_CM)
    for s, c, d in zip(sector, cm, dist):
        if d < SENSOR_RANGE:
            out[s] = min(int(out[s]), int(c))
    return out


def reading_from_sectors(distances_cm: np.ndarray | Sequence[int]) -> tuple[float, float]:
    """(range m, bearing rad CCW from heading) of the nearest return in an OBSTACLE_DISTANCE
    sector array; nothing in range gives (SENSOR_RANGE, 0)."""
    d = np.asarray(distances_cm, dtype=np.int64)
    valid = (d >= SENSOR_MIN_CM) & (d <= SENSOR_MAX_CM)
    if not valid.any():
        return SENSOR_RANGE, 0.0
    k = int(np.argmin(np.where(valid, d, np.iinfo(np.int64).max)))
    rng = d[k] / 100.0
    if rng >= SENSOR_RANGE:
        return SENSOR_RANGE, 0.0
    return float(rng), float(wrap_angle(-np.radians(k * SECTOR_WIDTH_DEG)))

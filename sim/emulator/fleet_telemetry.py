"""The streamed telemetry of the whole fleet in one pass per wake: field values as arrays over the vehicles that owe
a message, framed by sim.emulator.framing, queued on each vehicle's links with their own sequence numbers.

The values are those of the per-vehicle builders in sim.emulator.telemetry (the same formulas, vectorised); the
per-vehicle builders remain for requested messages, for the messages streamed rarely (HOME_POSITION) and for signed
links. tests/test_emulator_framing.py decodes both and compares them field by field."""

from __future__ import annotations

import math

import numpy as np

from sim.contract import (OBSTACLE_SECTORS, SECTOR_WIDTH_DEG, SENSOR_MAX_CM, SENSOR_MIN_CM, SENSOR_RANGE, wrap_angle,
                          world_to_ned)
from sim.emulator.framing import Packer
from sim.emulator.mavlink import AUTOPILOT_COMPONENT, mavlink
from sim.emulator.telemetry import EARTH_RADIUS, SENSORS

KINEMATIC = ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_RAW_INT")
FAST = ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_RAW_INT",
        "EXTENDED_SYS_STATE", "OBSTACLE_DISTANCE")


def obstacle_sectors(states: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """sim.contract.obstacle_distance_sectors for m vehicles at once: (m, 72) uint16 distances, cm."""
    m = len(states)
    out = np.full((m, OBSTACLE_SECTORS), SENSOR_MAX_CM + 1, dtype=np.uint16)
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
    if m == 0 or obstacles.size == 0:
        return out
    rel = obstacles[None, :, :] - states[:, None, :2]
    dist = np.linalg.norm(rel, axis=-1)
    bearing_ccw = wrap_angle(np.arctan2(rel[..., 1], rel[..., 0]) - states[:, 3:4])
    sector = np.mod(np.round(np.degrees(-bearing_ccw) / SECTOR_WIDTH_DEG).astype(int), OBSTACLE_SECTORS)
    cm = np.clip(np.round(dist * 100.0), SENSOR_MIN_CM, SENSOR_MAX_CM).astype(np.uint16)
    seen = dist < SENSOR_RANGE
    rows = np.broadcast_to(np.arange(m)[:, None], seen.shape)
    np.minimum.at(out, (rows[seen], sector[seen]), cm[seen])
    return out


class FleetTelemetry:
    """Builds and queues the fast-path streams of every vehicle of one emulator."""

    def __init__(self, emulator):
        self.emu = emulator
        self.packers = {name: Packer(name) for name in FAST}
        self.sysid = np.array([s.vehicle.mav_sysid for s in emulator.sessions])
        home = emulator.config.home
        self.home = home
        self._east_scale = EARTH_RADIUS * math.cos(math.radians(home.lat))  # as Geodetic.to_global
        flavour = emulator.flavour
        self.autopilot = flavour.autopilot
        self._custom = flavour.modes

    # ---- field values --------------------------------------------------------------------------------------
    def kinematics(self) -> dict[str, np.ndarray]:
        """NED position, yaw and velocity of every vehicle now (what ATTITUDE, LOCAL_POSITION_NED and the GPS
        messages carry), as the per-vehicle builders compute them."""
        emu = self.emu
        st = emu.state
        vehicles = [s.vehicle for s in emu.sessions]
        alt = np.array([v.altitude for v in vehicles])
        climb = np.array([v.climb_rate_now for v in vehicles])
        n, e, d, yaw = world_to_ned(st[:, 0], st[:, 1], st[:, 3], alt)
        vel = emu.fleet.velocities(st)
        if vel is None:  # v along psi, as world_velocity_to_ned
            vn, ve = st[:, 2] * np.sin(st[:, 3]), st[:, 2] * np.cos(st[:, 3])
        else:
            ve, vn = vel[:, 0], vel[:, 1]
        return {"n": n, "e": e, "d": d, "yaw": np.asarray(yaw), "vn": vn, "ve": ve, "vd": -climb}

    def _latlon(self, k: dict) -> tuple[np.ndarray, np.ndarray]:
        lat = self.home.lat + np.degrees(k["n"] / EARTH_RADIUS)
        lon = self.home.lon + np.degrees(k["e"] / self._east_scale)
        wrap = (lon < -180.0) | (lon >= 180.0)
        if wrap.any():
            lon = np.where(wrap, np.mod(lon + 180.0, 360.0) - 180.0, lon)
        return np.round(lat * 1e7).astype(np.int64), np.round(lon * 1e7).astype(np.int64)

    def payload(self, name: str, idx: np.ndarray, boot_ms: int, kin: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """The payload rows of message `name` for vehicles idx (`kin`: kinematics() of this instant, if at hand)."""
        emu = self.emu
        r = self.packers[name].rows(len(idx))
        if name == "HEARTBEAT":
            vehicles = [emu.sessions[i].vehicle for i in idx.tolist()]
            armed = np.array([v.armed for v in vehicles], dtype=bool)
            r["type"] = mavlink.MAV_TYPE_QUADROTOR
            r["autopilot"] = self.autopilot
            r["base_mode"] = np.where(armed, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                                      mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
            r["custom_mode"] = [self._custom[v.mode] for v in vehicles]
            r["system_status"] = np.where(armed, mavlink.MAV_STATE_ACTIVE, mavlink.MAV_STATE_STANDBY)
            r["mavlink_version"] = 3
        elif name == "SYS_STATUS":
            for f in ("onboard_control_sensors_present", "onboard_control_sensors_enabled", "onboard_control_sensors_health"):
                r[f] = SENSORS
            r["load"], r["voltage_battery"], r["current_battery"], r["battery_remaining"] = 200, 16_200, 500, 100
        elif name == "EXTENDED_SYS_STATE":
            r["vtol_state"] = mavlink.MAV_VTOL_STATE_UNDEFINED
            r["landed_state"] = [emu.sessions[i].vehicle.landed_state for i in idx.tolist()]
        elif name == "OBSTACLE_DISTANCE":
            r["time_usec"] = boot_ms * 1000
            r["distances"] = obstacle_sectors(emu.state[idx], emu.episode.active_obstacles())
            r["min_distance"], r["max_distance"] = SENSOR_MIN_CM, SENSOR_MAX_CM
            r["sensor_type"] = mavlink.MAV_DISTANCE_SENSOR_LASER
            r["increment"], r["increment_f"], r["angle_offset"] = int(SECTOR_WIDTH_DEG), float(SECTOR_WIDTH_DEG), 0.0
            r["frame"] = mavlink.MAV_FRAME_BODY_FRD
        else:
            kin = kin if kin is not None else self.kinematics()
            k = {key: v[idx] for key, v in kin.items()}
            if name == "ATTITUDE":
                r["time_boot_ms"] = boot_ms
                tilt = emu.fleet.tilt
                if tilt is not None:
                    r["roll"], r["pitch"] = tilt[idx, 0], tilt[idx, 1]
                r["yaw"] = k["yaw"]
                r["yawspeed"] = -emu.omega[idx]
            elif name == "LOCAL_POSITION_NED":
                r["time_boot_ms"] = boot_ms
                r["x"], r["y"], r["z"], r["vx"], r["vy"], r["vz"] = k["n"], k["e"], k["d"], k["vn"], k["ve"], k["vd"]
            elif name == "GLOBAL_POSITION_INT":
                r["time_boot_ms"] = boot_ms
                r["lat"], r["lon"] = self._latlon(k)
                r["alt"] = np.round((self.home.alt - k["d"]) * 1000)
                r["relative_alt"] = np.round(-k["d"] * 1000)
                r["vx"], r["vy"], r["vz"] = (np.round(k[c] * 100) for c in ("vn", "ve", "vd"))
                r["hdg"] = np.mod(np.round(np.degrees(k["yaw"]) * 100).astype(np.int64), 36000)
            elif name == "GPS_RAW_INT":
                r["time_usec"] = boot_ms * 1000
                r["fix_type"] = mavlink.GPS_FIX_TYPE_3D_FIX
                r["lat"], r["lon"] = self._latlon(k)
                r["alt"] = np.round((self.home.alt - k["d"]) * 1000)
                r["eph"], r["epv"], r["satellites_visible"] = 80, 120, 14
                speed = np.hypot(k["vn"], k["ve"])
                r["vel"] = np.round(speed * 100)
                cog = np.mod(np.round(np.degrees(np.arctan2(k["ve"], k["vn"])) * 100).astype(np.int64), 36000)
                r["cog"] = np.where(speed > 0.1, cog, 65535)
        return r

    # ---- frames onto links -----------------------------------------------------------------------------------
    def queue(self, streams: list[tuple[str, np.ndarray]], boot_ms: int) -> None:
        """Frame every (message, vehicles) pair and queue each vehicle's frames on its links, one block per link."""
        sessions = self.emu.sessions
        n = len(sessions)
        kin = self.kinematics() if any(name in KINEMATIC for name, _ in streams) else None
        slots = max(len(s.links) for s in sessions)
        for j in range(slots):
            have = np.array([i for i, s in enumerate(sessions) if len(s.links) > j], dtype=np.int64)
            links = [sessions[i].links[j] for i in have.tolist()]
            base = np.zeros(n, np.int64)
            base[have] = [lk.mav.seq for lk in links]
            count = np.zeros(n, np.int64)
            full, partial = [], []
            for name, idx in streams:
                if j > 0:
                    idx = idx[np.isin(idx, have)]
                if not len(idx):
                    continue
                rows = self.payload(name, idx, boot_ms, kin)
                seq = ((base[idx] + count[idx]) & 0xFF).astype(np.uint8)
                frames = self.packers[name].frames(rows, seq, self.sysid[idx], AUTOPILOT_COMPONENT)
                count[idx] += 1
                (full if len(idx) == len(have) else partial).append((idx, frames))
            if not (full or partial):
                continue
            # the streams every vehicle owes (the fast ones) are joined per vehicle at C speed; the staggered slow
            # ones are added to the vehicles that owe them
            blocks = list(map(b"".join, zip(*(f for _, f in full)))) if full else [b""] * len(have)
            if partial:
                pos = np.full(n, -1, np.int64)
                pos[have] = np.arange(len(have))
                for idx, frames in partial:
                    for p, f in zip(pos[idx].tolist(), frames):
                        blocks[p] += f
            counts = count[have].tolist()
            seqs = ((base[have] + count[have]) & 0xFF).tolist()
            for lk, block, k, sq in zip(links, blocks, counts, seqs):
                if k:
                    lk.write_block(block, k)
                    lk.mav.seq = sq

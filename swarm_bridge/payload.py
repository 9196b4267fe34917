"""What travels on the Zenoh bus: the versioned binary observation sample, and the JSON status and mission.

Observation sample (little-endian, 17-byte header then D float32):
    magic b"SB" | version u8 | role u8 (0 leader, 1 follower) | id u16 | flags u16 | seq u32 |
    t_ms u32 (sender's vehicle clock, time_boot_ms) | dim u8 | z float32[dim]
A reader refuses another version (ever-growing formats do not get silently misread) and anything malformed,
with a reason, so the bus can count the drop."""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MAGIC = b"SB"
VERSION = 1
HEADER = struct.Struct("<2sBBHHIIB")
MAX_DIM = 64

FLAG_POLICY = 1  # the sender's policy is flying its vehicle
FLAG_HOLDING = 2  # the sender holds (mission over, failsafe)
FLAG_SENSOR_STALE = 4  # no fresh proximity reading: obstacle components say "nothing in range"
FLAG_NO_MISSION = 8  # leader without a mission yet: goal components are zero
FLAG_UTC_CLOCK = 16  # t_ms is the sender's UNIX time in ms (GPS time, from SYSTEM_TIME) modulo 2^32, not its boot clock

MISSION_VERSION = 1
MISSION_STATES = ("pending", "active", "end")
STATUS_VERSION = 1


class PayloadError(ValueError):
    """A payload the bus drops; `reason` is the counter it is tallied under."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class ObsSample:
    """One teammate observation as published."""

    uav_id: int
    role: int
    seq: int
    t_ms: int
    z: np.ndarray  # float32 (dim,)
    flags: int = 0


def encode_obs(s: ObsSample) -> bytes:
    z = np.ascontiguousarray(s.z, dtype="<f4")
    if z.ndim != 1 or not 0 < z.size <= MAX_DIM:
        raise ValueError(f"observation must be 1-D with 1..{MAX_DIM} entries, got shape {z.shape}")
    return HEADER.pack(MAGIC, VERSION, s.role, s.uav_id, s.flags, s.seq & 0xFFFFFFFF, s.t_ms & 0xFFFFFFFF, z.size) + z.tobytes()


def decode_obs(data: bytes, expected_dim: int | None = None) -> ObsSample:
    """Parse one sample; raises PayloadError (reason: short, magic, version, length, role, dim, not_finite)."""
    if len(data) < HEADER.size:
        raise PayloadError("short", f"{len(data)} bytes, header needs {HEADER.size}")
    magic, version, role, uav_id, flags, seq, t_ms, dim = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PayloadError("magic", f"{magic!r} is not {MAGIC!r}")
    if version != VERSION:
        raise PayloadError("version", f"payload version {version}, this agent reads version {VERSION}")
    if len(data) != HEADER.size + 4 * dim:
        raise PayloadError("length", f"{len(data)} bytes for dim {dim}")
    if role not in (0, 1):
        raise PayloadError("role", f"role {role}")
    if expected_dim is not None and dim != expected_dim:
        raise PayloadError("dim", f"dim {dim}, the policy expects {expected_dim}")
    z = np.frombuffer(data, dtype="<f4", count=dim, offset=HEADER.size).astype(np.float32)
    if not np.isfinite(z).all():
        raise PayloadError("not_finite", "observation holds NaN or inf")
    return ObsSample(uav_id, role, seq, t_ms, z, flags)


@dataclass(frozen=True)
class Mission:
    """What the ground station tells the swarm: the goal, formation parameters, and whether to fly."""

    seq: int
    state: str  # pending | active | end
    goal: tuple[float, float]
    formation: dict[str, float] = field(default_factory=dict)


def encode_mission(m: Mission) -> bytes:
    return json.dumps({"v": MISSION_VERSION, "seq": m.seq, "state": m.state, "goal": list(m.goal),
                       "formation": m.formation}).encode()


def decode_mission(data: bytes) -> Mission:
    try:
        d = json.loads(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PayloadError("mission_json", str(exc)) from None
    if not isinstance(d, dict):
        raise PayloadError("mission_json", "not an object")
    if d.get("v") != MISSION_VERSION:
        raise PayloadError("version", f"mission version {d.get('v')!r}, this agent reads version {MISSION_VERSION}")
    state, goal, seq = d.get("state"), d.get("goal"), d.get("seq")
    if state not in MISSION_STATES:
        raise PayloadError("mission_field", f"state {state!r} not in {MISSION_STATES}")
    if not isinstance(seq, int) or isinstance(seq, bool):
        raise PayloadError("mission_field", f"seq {seq!r} is not an integer")
    if (not isinstance(goal, list) or len(goal) != 2 or not all(isinstance(g, (int, float)) and not isinstance(g, bool)
                                                               and math.isfinite(g) for g in goal)):
        raise PayloadError("mission_field", f"goal {goal!r} is not two finite numbers")
    formation = d.get("formation", {})
    if not isinstance(formation, dict):
        raise PayloadError("mission_field", "formation is not an object")
    return Mission(seq, state, (float(goal[0]), float(goal[1])), formation)


def encode_status(status: dict[str, Any]) -> bytes:
    return json.dumps({**status, "v": STATUS_VERSION}, separators=(",", ":")).encode()


def decode_status(data: bytes) -> dict[str, Any]:
    try:
        d = json.loads(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PayloadError("status_json", str(exc)) from None
    if not isinstance(d, dict) or d.get("v") != STATUS_VERSION:
        raise PayloadError("version", f"status version {d.get('v') if isinstance(d, dict) else None!r}")
    return d

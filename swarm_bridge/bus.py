"""The Zenoh bus of one agent: its own observation and status out, its teammates' freshest samples and the mission in.

Keys: swarm/<swarm>/uav/<id>/obs (binary, see payload), swarm/<swarm>/uav/<id>/status (JSON), swarm/<swarm>/mission
(JSON). Staleness is measured on the receiver's vehicle clock (time_boot_ms of its own flight controller) from the
sample's arrival: that clock runs at the emulator's speed factor, so bounds mean the same at --speed 1 and 10, and it
needs no clock shared between vehicles (each flight controller boots at its own time)."""

from __future__ import annotations

import json
import logging
import threading
from collections import Counter
from dataclasses import dataclass
from typing import Callable, Iterable

import zenoh

from swarm_bridge.payload import (Mission, ObsSample, PayloadError, decode_mission, decode_obs, decode_status,
                                  encode_mission, encode_obs, encode_status)

log = logging.getLogger("swarm_bridge.bus")
SEQ_RESTART_WINDOW = 1000  # a seq this far below the last one is a restarted sender, not a late duplicate


def zenoh_config(listen: Iterable[str] = (), connect: Iterable[str] = (), multicast: bool = False,
                 mode: str = "peer") -> zenoh.Config:
    """A Zenoh config with explicit endpoints; multicast scouting only when asked (tests and SITL stay on loopback)."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    return cfg


def obs_key(swarm: str, uav_id: int | str) -> str:
    return f"swarm/{swarm}/uav/{uav_id}/obs"


def status_key(swarm: str, uav_id: int | str) -> str:
    return f"swarm/{swarm}/uav/{uav_id}/status"


def mission_key(swarm: str) -> str:
    return f"swarm/{swarm}/mission"


def _uav_id_of(key: str) -> int | None:
    parts = key.split("/")
    try:
        return int(parts[3]) if len(parts) == 5 and parts[2] == "uav" else None
    except ValueError:
        return None


@dataclass
class Teammate:
    """The freshest sample heard from one teammate, and when (receiver's vehicle clock, ms)."""

    sample: ObsSample
    arrived_ms: float | None

    def age_ms(self, now_ms: float | None) -> float:
        if now_ms is None or self.arrived_ms is None:
            return float("inf")
        return max(0.0, now_ms - self.arrived_ms)


class Bus:
    """One agent's Zenoh session. Callbacks run on Zenoh's threads; they only decode and swap dict entries."""

    def __init__(self, swarm: str, uav_id: int, obs_dim: int, vehicle_clock: Callable[[], float | None],
                 listen: Iterable[str] = (), connect: Iterable[str] = (), multicast: bool = False,
                 on_mission: Callable[[Mission], None] | None = None):
        self.swarm, self.uav_id, self.obs_dim = swarm, uav_id, obs_dim
        self.vehicle_clock = vehicle_clock
        self.listen, self.connect, self.multicast = list(listen), list(connect), multicast
        self.on_mission = on_mission
        self.teammates: dict[int, Teammate] = {}
        self.mission: Mission | None = None
        self.dropped: Counter[str] = Counter()
        self.received = 0
        self._lock = threading.Lock()  # counters are bumped from several Zenoh threads
        self.session: zenoh.Session | None = None

    def open(self) -> "Bus":
        self.session = zenoh.open(zenoh_config(self.listen, self.connect, self.multicast))
        s = self.session
        self._pub_obs = s.declare_publisher(obs_key(self.swarm, self.uav_id))
        self._pub_status = s.declare_publisher(status_key(self.swarm, self.uav_id))
        self._subs = [s.declare_subscriber(obs_key(self.swarm, "*"), self._on_obs),
                      s.declare_subscriber(mission_key(self.swarm), self._on_mission)]
        return self

    def close(self) -> None:
        if self.session is not None:
            for sub in self._subs:
                sub.undeclare()
            self._pub_obs.undeclare()
            self._pub_status.undeclare()
            self.session.close()
            self.session = None

    # ---- out ---------------------------------------------------------------------------------------------------
    def publish_obs(self, sample: ObsSample) -> None:
        self._pub_obs.put(encode_obs(sample))

    def publish_status(self, status: dict) -> None:
        self._pub_status.put(encode_status(status))

    # ---- in ----------------------------------------------------------------------------------------------------
    def _drop(self, reason: str) -> None:
        with self._lock:
            self.dropped[reason] += 1

    def _on_obs(self, sample: zenoh.Sample) -> None:
        sender = _uav_id_of(str(sample.key_expr))
        if sender == self.uav_id:
            return
        try:
            if sender is None:
                raise PayloadError("key", f"unexpected key {sample.key_expr}")
            s = decode_obs(sample.payload.to_bytes(), self.obs_dim)
            if s.uav_id != sender:
                raise PayloadError("id_mismatch", f"payload id {s.uav_id} on the key of {sender}")
        except PayloadError as exc:
            self._drop(exc.reason)
            log.debug("dropped obs: %s", exc)
            return
        prev = self.teammates.get(sender)
        if prev is not None and prev.sample.seq - SEQ_RESTART_WINDOW < s.seq <= prev.sample.seq:
            self._drop("out_of_order")
            return
        self.teammates[sender] = Teammate(s, self.vehicle_clock())  # one reference swap: readers see old or new
        with self._lock:
            self.received += 1

    def _on_mission(self, sample: zenoh.Sample) -> None:
        try:
            m = decode_mission(sample.payload.to_bytes())
        except PayloadError as exc:
            self._drop(exc.reason)
            return
        if self.mission is not None and m.seq < self.mission.seq:
            self._drop("mission_old")
            return
        self.mission = m
        if self.on_mission is not None:
            self.on_mission(m)

    def fresh(self, now_ms: float | None, stale_ms: float, role: int | None = None) -> list[Teammate]:
        """Teammates heard within stale_ms (optionally of one role), in id order."""
        out = []
        for uid in sorted(self.teammates):
            tm = self.teammates[uid]
            if (role is None or tm.sample.role == role) and tm.age_ms(now_ms) <= stale_ms:
                out.append(tm)
        return out

    def counters(self) -> dict:
        with self._lock:
            return {"received": self.received, "dropped": dict(self.dropped)}


class GroundStation:
    """The launcher's (or a ground station's) side: publishes the mission, hears every agent's status.

    One session can serve successive swarms (`use_swarm`), so a launcher keeps its hub endpoint for a whole run."""

    def __init__(self, swarm: str, listen: Iterable[str] = (), connect: Iterable[str] = (), multicast: bool = False):
        self.session = zenoh.open(zenoh_config(listen, connect, multicast))
        self.status: dict[int, dict] = {}
        self.dropped: Counter[str] = Counter()
        self._pub = self._sub = None
        self.use_swarm(swarm)

    def use_swarm(self, swarm: str) -> None:
        """Talk to swarm `swarm` from now on (statuses heard so far are forgotten)."""
        if self._sub is not None:
            self._sub.undeclare()
            self._pub.undeclare()
        self.swarm = swarm
        self.status = {}
        self._pub = self.session.declare_publisher(mission_key(swarm))
        self._sub = self.session.declare_subscriber(status_key(swarm, "*"), self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        uid = _uav_id_of(str(sample.key_expr))
        try:
            d = decode_status(sample.payload.to_bytes())
        except PayloadError as exc:
            self.dropped[exc.reason] += 1
            return
        if uid is not None:
            self.status[uid] = d

    def publish(self, mission: Mission) -> None:
        self._pub.put(encode_mission(mission))

    def put_raw(self, key: str, data: bytes) -> None:
        """Publish arbitrary bytes (tests use it to inject malformed payloads)."""
        self.session.put(key, data)

    def close(self) -> None:
        if self.session is not None:
            self._sub.undeclare()
            self._pub.undeclare()
            self.session.close()
            self.session = None

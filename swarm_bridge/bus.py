"""The Zenoh bus of one agent: its own observation and status out, its teammates' freshest samples and the mission in.

Keys: swarm/<swarm>/uav/<id>/obs (binary, see payload), swarm/<swarm>/uav/<id>/status (JSON), swarm/<swarm>/mission
(JSON). With a key directory (swarm_bridge.auth) every sample is signed on the way out and verified on the way in:
sender, role, signature and counter; without one (insecure, tests of the payloads only) payloads travel bare.
Staleness is measured on the receiver's vehicle clock (time_boot_ms of its own flight controller) from the
sample's arrival, plus how much later than the quickest recent delivery from that sender it arrived
(swarm_bridge.transit): that clock runs at the emulator's speed, so bounds mean the same at --speed 1 and 10, and
it needs no clock shared between vehicles (each flight controller boots at its own time).

The Zenoh session comes from a JSON5 config file when one is given (endpoints, TLS / mutual TLS, access control:
see docs/security.md), else from the built-in peer setup; endpoints given as flags override the file's. A ground
station's side (mission out, statuses in) uses the same keys, session setup and drop counters."""

from __future__ import annotations

import json
import logging
import threading
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import zenoh

from sim.contract import LEADER
from swarm_bridge.auth import AuthError, BusAuth, Verifier
from swarm_bridge.payload import FLAG_UTC_CLOCK, Mission, ObsSample, PayloadError, decode_mission, decode_obs, encode_obs, encode_status
from swarm_bridge.transit import LatenessTracker, utc_transit_ms

log = logging.getLogger("swarm_bridge.bus")
SEQ_RESTART_WINDOW = 1000  # a seq this far below the last one is a restarted sender, not a late duplicate
ROLE_CODES = {"leader": 0, "follower": 1}


class BusConfigError(ValueError):
    """A Zenoh configuration that cannot be used; the message names the file and what Zenoh said."""


def zenoh_config(listen: Iterable[str] = (), connect: Iterable[str] = (), multicast: bool = False,
                 mode: str = "peer", config_file: str | Path | None = None) -> zenoh.Config:
    """A Zenoh config: `config_file` (JSON5) when given, else the built-in peer setup with multicast scouting off
    unless asked (tests and SITL stay on loopback). Endpoints given here override the file's."""
    listen, connect = list(listen), list(connect)
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise BusConfigError(f"{path}: no such Zenoh config file")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own error type with the parser's message
            raise BusConfigError(f"{path}: not a usable Zenoh config: {str(exc).splitlines()[0]}") from None
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(listen))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(connect))
        return cfg
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    return cfg


def open_session(cfg: zenoh.Config, what: str) -> zenoh.Session:
    try:
        return zenoh.open(cfg)
    except Exception as exc:  # an endpoint taken, a certificate that does not load: one line, not a Rust trace
        raise BusConfigError(f"{what}: Zenoh session did not open: {str(exc).splitlines()[0]}") from None


def obs_key(swarm: str, uav_id: int | str) -> str:
    return f"swarm/{swarm}/uav/{uav_id}/obs"


def status_key(swarm: str, uav_id: int | str) -> str:
    return f"swarm/{swarm}/uav/{uav_id}/status"


def mission_key(swarm: str) -> str:
    return f"swarm/{swarm}/mission"


def uav_id_of(key: str) -> int | None:
    """The vehicle id in a swarm/<swarm>/uav/<id>/... key; None for any other key."""
    parts = key.split("/")
    try:
        return int(parts[3]) if len(parts) == 5 and parts[2] == "uav" else None
    except ValueError:
        return None


@dataclass
class Teammate:
    """The freshest sample heard from one teammate, when (receiver's vehicle clock, ms), and how late it arrived
    beyond the quickest delivery from that teammate lately (swarm_bridge.transit): its age counts both."""

    sample: ObsSample
    arrived_ms: float | None
    late_ms: float = 0.0

    def age_ms(self, now_ms: float | None) -> float:
        if now_ms is None or self.arrived_ms is None:
            return float("inf")
        return max(0.0, now_ms - self.arrived_ms) + self.late_ms


class DropCounter:
    """Refused samples by reason, bumped from Zenoh's threads."""

    def __init__(self) -> None:
        self.dropped: Counter[str] = Counter()
        self.received = 0
        self._lock = threading.Lock()

    def drop(self, reason: str) -> None:
        with self._lock:
            self.dropped[reason] += 1

    def accept(self) -> None:
        with self._lock:
            self.received += 1

    def snapshot(self) -> dict:
        with self._lock:
            return {"received": self.received, "dropped": dict(self.dropped)}


class Bus:
    """One agent's Zenoh session. Callbacks run on Zenoh's threads; they only verify, decode and swap dict entries."""

    def __init__(self, swarm: str, uav_id: int, obs_dim: int, vehicle_clock: Callable[[], float | None],
                 listen: Iterable[str] = (), connect: Iterable[str] = (), multicast: bool = False,
                 on_mission: Callable[[Mission], None] | None = None, auth: BusAuth | None = None,
                 config_file: str | Path | None = None, utc_clock: Callable[[], float | None] | None = None):
        self.swarm, self.uav_id, self.obs_dim = swarm, uav_id, obs_dim
        self.vehicle_clock = vehicle_clock
        # the vehicle clock as UNIX (GPS) time in ms, None while unknown: with it, a sample stamped in UNIX time
        # (FLAG_UTC_CLOCK) gives its transit directly, constant latency included
        self.utc_clock = utc_clock or (lambda: None)
        self._lateness, self._lateness_lock = LatenessTracker(), threading.Lock()
        self.listen, self.connect, self.multicast = list(listen), list(connect), multicast
        self.config_file = config_file
        self.on_mission = on_mission
        self.auth = auth
        self.verifier: Verifier | None = auth.verifier(vehicle_clock) if auth is not None else None
        self.teammates: dict[int, Teammate] = {}
        self.mission: Mission | None = None
        self._counts = DropCounter()
        self.session: zenoh.Session | None = None
        self._obs_key = obs_key(swarm, uav_id)
        self._status_key = status_key(swarm, uav_id)

    @property
    def dropped(self) -> Counter[str]:
        return self._counts.dropped

    @property
    def received(self) -> int:
        return self._counts.received

    def open(self) -> "Bus":
        cfg = zenoh_config(self.listen, self.connect, self.multicast, config_file=self.config_file)
        self.session = open_session(cfg, f"uav {self.uav_id}")
        s = self.session
        # best effort: a stream where only the freshest sample counts; across hosts a lost one is not
        # waited for, and express sends each at once, so a lost datagram loses one sample (docs/network.md)
        self._pub_obs = s.declare_publisher(self._obs_key, reliability=zenoh.Reliability.BEST_EFFORT, express=True)
        self._pub_status = s.declare_publisher(self._status_key, reliability=zenoh.Reliability.BEST_EFFORT)
        # remote origin only: our own samples would cost a callback (and the GIL) each tick just to be dropped
        self._subs = [s.declare_subscriber(obs_key(self.swarm, "*"), self._on_obs, allowed_origin=zenoh.Locality.REMOTE),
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
    def _seal(self, key: str, data: bytes) -> bytes:
        return data if self.auth is None else self.auth.signer.seal(key, data)

    def publish_obs(self, sample: ObsSample) -> None:
        self._pub_obs.put(self._seal(self._obs_key, encode_obs(sample)))

    def publish_status(self, status: dict) -> None:
        self._pub_status.put(self._seal(self._status_key, encode_status(status)))

    # ---- in ----------------------------------------------------------------------------------------------------
    def _drop(self, reason: str) -> None:
        self._counts.drop(reason)

    def _on_obs(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        sender = uav_id_of(key)
        if sender == self.uav_id:
            return
        try:
            if sender is None:
                raise PayloadError("key", f"unexpected key {key}")
            data = sample.payload.to_bytes()
            member = None
            if self.verifier is not None:
                member, data = self.verifier.open(key, data, "obs", sender)
            s = decode_obs(bytes(data), self.obs_dim)
            if s.uav_id != sender:
                raise PayloadError("id_mismatch", f"payload id {s.uav_id} on the key of {sender}")
            if member is not None and s.role != ROLE_CODES[member.role]:
                # only the roster's leader may speak as the leader (and a leader may not pose as a follower)
                raise PayloadError("role", f"id {sender} is a {member.role} in the roster, its sample says role {s.role}")
        except (PayloadError, AuthError) as exc:
            self._drop(exc.reason)
            log.debug("dropped obs: %s", exc)
            return
        prev = self.teammates.get(sender)
        if self.verifier is None and prev is not None and prev.sample.seq - SEQ_RESTART_WINDOW < s.seq <= prev.sample.seq:
            self._drop("out_of_order")  # unsigned only: signed samples are ordered by their counter
            return
        arrived = self.vehicle_clock()
        utc_now = self.utc_clock() if s.flags & FLAG_UTC_CLOCK else None
        with self._lateness_lock:  # Zenoh may call back on several threads
            if utc_now is not None and arrived is not None:
                late = utc_transit_ms(utc_now, s.t_ms)  # both clocks GPS time: the whole transit, measured
                self._lateness.forget(sender)  # its boot-clock minima (if it had no GPS time before) no longer apply
            else:
                late = self._lateness.observe(sender, arrived, s.t_ms)
        self.teammates[sender] = Teammate(s, arrived, late)  # one reference swap: readers see old or new
        self._counts.accept()

    def _on_mission(self, sample: zenoh.Sample) -> None:
        try:
            data = sample.payload.to_bytes()
            if self.verifier is not None:
                _, data = self.verifier.open(str(sample.key_expr), data, "mission")
            m = decode_mission(bytes(data))
        except (PayloadError, AuthError) as exc:
            self._drop(exc.reason)
            return
        if self.verifier is None and self.mission is not None and m.seq < self.mission.seq:
            self._drop("mission_old")  # unsigned only: a signed mission is ordered by its counter
            return
        self.mission = m
        self._counts.accept()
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

    def leader_heard(self, now_ms: float | None, within_ms: float) -> bool:
        """A leader sample arrived within `within_ms` of vehicle time (with a roster: from the roster's leader)."""
        return bool(self.fresh(now_ms, within_ms, LEADER))

    def counters(self) -> dict:
        return self._counts.snapshot()


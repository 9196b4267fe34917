"""The ground station's side of the Zenoh bus: the mission out, every agent's status in.

`swarm-sitl` opens one (the launcher's hub session); tests and benchmarks fly agents against it too. The keys, the
session setup and the drop counters are the agents' own (swarm_bridge.bus); with a key directory (swarm_bridge.auth)
missions are signed with the ground station's key and statuses verified against the roster (docs/bus.md,
docs/security.md)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Iterable

import zenoh

from swarm_bridge.auth import AuthError, BusAuth, Verifier
from swarm_bridge.bus import DropCounter, mission_key, open_session, status_key, uav_id_of, zenoh_config
from swarm_bridge.payload import Mission, PayloadError, decode_status, encode_mission


class GroundStation:
    """The launcher's (or a ground station's) side: publishes the mission, hears every agent's status.

    One session can serve successive swarms (`use_swarm`), so a launcher keeps its hub endpoint for a whole run.
    With `auth` (the ground station's own key) missions are signed and statuses verified against the roster."""

    def __init__(self, swarm: str, listen: Iterable[str] = (), connect: Iterable[str] = (), multicast: bool = False,
                 auth: BusAuth | None = None, config_file: str | Path | None = None):
        self.session = open_session(zenoh_config(listen, connect, multicast, config_file=config_file), "ground station")
        self.status: dict[int, dict] = {}
        self._counts = DropCounter()
        self._pub = self._sub = None
        self.auth: BusAuth | None = None
        self.verifier: Verifier | None = None
        self.use_swarm(swarm, auth)

    @property
    def dropped(self) -> Counter[str]:
        return self._counts.dropped

    def use_swarm(self, swarm: str, auth: BusAuth | None = None) -> None:
        """Talk to swarm `swarm` from now on, with `auth` (None: keep the current one); statuses heard so far are
        forgotten."""
        if self._sub is not None:
            self._sub.undeclare()
            self._pub.undeclare()
        self.swarm = swarm
        self.status = {}
        if auth is not None or self.auth is None:
            self.auth = auth
        self.verifier = self.auth.verifier() if self.auth is not None else None
        self._pub = self.session.declare_publisher(mission_key(swarm))
        self._sub = self.session.declare_subscriber(status_key(swarm, "*"), self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        uid = uav_id_of(key)
        try:
            data = sample.payload.to_bytes()
            if self.verifier is not None:
                _, data = self.verifier.open(key, data, "status", uid)
            d = decode_status(bytes(data))
        except (PayloadError, AuthError) as exc:
            self._counts.drop(exc.reason)
            return
        if uid is not None:
            self.status[uid] = d
            self._counts.accept()

    def publish(self, mission: Mission) -> None:
        data = encode_mission(mission)
        if self.auth is not None:
            data = self.auth.signer.seal(mission_key(self.swarm), data)
        self._pub.put(data)

    def put_raw(self, key: str, data: bytes) -> None:
        """Publish arbitrary bytes (tests use it to inject malformed or forged payloads)."""
        self.session.put(key, data)

    def counters(self) -> dict:
        return self._counts.snapshot()

    def close(self) -> None:
        if self.session is not None:
            self._sub.undeclare()
            self._pub.undeclare()
            self.session.close()
            self.session = None

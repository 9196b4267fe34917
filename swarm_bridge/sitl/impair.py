"""The impairment relay: loss, delay, jitter and reordering on the UDP path Zenoh's inter-host links use.

This kernel has no `netem` queueing discipline, so the impairment is done in user space (docs/network.md). The relay
runs in the router namespace. For each inter-host link it listens on the router's address of that link (where the
host's Zenoh client connects, `udp/10.77.K.1:7447`) and forwards every datagram to the Zenoh router on the
namespace's loopback, and every reply back, each direction through the link's `Impairment`:

- **loss**: each *best-effort* datagram is dropped with probability `loss` (independent, Bernoulli; seeded per
  link). A Zenoh UDP datagram is one batch; its first byte says what it carries (`zenoh_class`). Batches of Zenoh's
  best-effort channel (the agents' observations and statuses) are lost; the handshake, keep-alives and the reliable
  channel (declarations, the mission) are delayed but never lost or reordered. Zenoh has no retransmission on UDP:
  losing one declaration loses a publisher for good (measured: with `loss_on = "all"` at 10 % a follower's status
  never reached the ground station), which a real deployment avoids with TCP/QUIC or an ARQ radio for that channel;
- **delay**: each datagram that survives is held `delay_ms` (one way), plus a uniform draw in +-`jitter_ms`
  (clipped at 0). Datagrams are released by their due time, not in arrival order, so jitter larger than the gap
  between two datagrams reorders them, as on a radio link that retransmits at the MAC layer;
- **reorder**: with probability `reorder` a best-effort datagram skips the delay and goes at once, overtaking the
  ones held (netem's `reorder` model; no effect without a delay). Reliable datagrams keep their order (a reliable
  Zenoh frame that arrives behind a later one is discarded as old).

Delays are in *vehicle* seconds: the relay divides them by the emulator's `--speed` (`time_scale`), so that 50 ms
means 50 ms of the clock the agents' staleness bounds count in. A Zenoh UDP datagram is one batch of Zenoh
messages (several samples, or a keep-alive), so one lost datagram can lose several samples at once.

What it does not model: bandwidth (a `tbf` qdisc on the veth does, `rate_kbit` in the config), burst (correlated)
loss, asymmetric links, duplication, corruption (a corrupted datagram fails Zenoh's or the signature's checks, the
same as a loss for our purposes), and the MAC-layer contention of many radios on one channel.

Control: SIGUSR1 switches the impairment on, SIGUSR2 off (pass-through); SIGTERM/SIGINT stop. `--stats FILE` gets
the per-link counters as JSON every second and at exit."""

from __future__ import annotations

import argparse
import heapq
import json
import math
import random
import select
import signal
import socket
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType

MAX_DATAGRAM = 65_535
# Zenoh 1.x transport messages (zenoh-protocol, transport/mod.rs): the id in the header's low 5 bits; a FRAME's
# header bit 5 (R) says the reliable channel
ZENOH_FRAME, ZENOH_FRAGMENT, ZENOH_RELIABLE = 0x05, 0x06, 0x20
MAX_CLIENTS = 16  # per link: a flood of spoofed sources cannot open unbounded upstream sockets
IDLE_S = 60.0  # an upstream socket with no traffic for this long is closed


class ImpairmentError(ValueError):
    """A link impairment that cannot be used; the message names the link and the field."""


@dataclass(frozen=True)
class Impairment:
    """What one link does to every datagram, each direction. Times in vehicle milliseconds."""

    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder: float = 0.0
    loss_on: str = "best_effort"  # or "all": every datagram, the handshake and the reliable channel too

    def validate(self, where: str) -> "Impairment":
        for name in ("loss", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ImpairmentError(f"{where}: {name} must be a probability in [0, 1], got {v!r}")
        for name in ("delay_ms", "jitter_ms"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 60_000.0):
                raise ImpairmentError(f"{where}: {name} must be in [0, 60000] ms, got {v!r}")
        if self.loss_on not in ("best_effort", "all"):
            raise ImpairmentError(f"{where}: loss_on must be 'best_effort' or 'all', got {self.loss_on!r}")
        if self.jitter_ms > self.delay_ms:
            raise ImpairmentError(f"{where}: jitter_ms ({self.jitter_ms:g}) must not exceed delay_ms ({self.delay_ms:g})")
        return self

    @property
    def clean(self) -> bool:
        return self.loss == 0 and self.delay_ms == 0 and self.reorder == 0


def zenoh_class(data: bytes) -> str:
    """'best_effort' for a Zenoh FRAME or FRAGMENT of the best-effort channel, else 'reliable' (handshake,
    keep-alive, close, and the reliable channel's frames)."""
    if not data:
        return "reliable"
    mid = data[0] & 0x1F
    if mid in (ZENOH_FRAME, ZENOH_FRAGMENT) and not data[0] & ZENOH_RELIABLE:
        return "best_effort"
    return "reliable"


@dataclass
class LinkSpec:
    """One relayed link: where the host connects, where the router listens, and the impairment between."""

    name: str
    listen: tuple[str, int]
    target: tuple[str, int]
    impairment: Impairment = field(default_factory=Impairment)
    seed: int = 0

    def to_json(self) -> dict:
        return {"name": self.name, "listen": list(self.listen), "target": list(self.target),
                "impairment": asdict(self.impairment), "seed": self.seed}

    @staticmethod
    def from_json(d: dict) -> "LinkSpec":
        return LinkSpec(d["name"], tuple(d["listen"]), tuple(d["target"]), Impairment(**d["impairment"]),
                        int(d.get("seed", 0)))


@dataclass
class Counters:
    """Per direction of a link: datagrams seen, dropped, sent, sent ahead of their delay (reordered)."""

    seen: int = 0
    dropped: int = 0
    sent: int = 0
    reordered: int = 0
    send_errors: int = 0
    reliable: int = 0  # datagrams of Zenoh's reliable class (never dropped under loss_on = "best_effort")


class _Link:
    def __init__(self, spec: LinkSpec):
        self.spec = spec
        self.rng = random.Random(spec.seed)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(spec.listen)
        self.sock.setblocking(False)
        self.up: dict[tuple[str, int], socket.socket] = {}  # client address -> its socket towards the router
        self.last: dict[tuple[str, int], float] = {}
        self.counters = {"to_router": Counters(), "to_host": Counters()}


class Relay:
    """Every link of one run in one select loop; `time_scale` turns vehicle milliseconds into wall seconds."""

    def __init__(self, specs: list[LinkSpec], time_scale: float = 1.0, enabled: bool = True):
        self.links = [_Link(s) for s in specs]
        self.time_scale = time_scale
        self.enabled = enabled
        self.queue: list[tuple[float, int, socket.socket, bytes, tuple[str, int] | None, Counters]] = []
        self._n = 0
        self._owner: dict[int, tuple[_Link, tuple[str, int]]] = {}  # upstream fd -> (link, client)
        self._last_reliable: dict[int, float] = {}  # per direction of a link: the last reliable datagram's due time
        self.running = True

    def _schedule(self, link: _Link, ctr: Counters, sock: socket.socket, data: bytes,
                  addr: tuple[str, int] | None) -> None:
        ctr.seen += 1
        imp = link.spec.impairment
        if not self.enabled or imp.clean:
            self._send(ctr, sock, data, addr)
            return
        rng = link.rng
        reliable = zenoh_class(data) == "reliable"
        ctr.reliable += reliable
        lossy = imp.loss_on == "all" or not reliable
        if imp.loss and rng.random() < imp.loss and lossy:
            ctr.dropped += 1
            return
        if imp.reorder and rng.random() < imp.reorder and not reliable:
            ctr.reordered += 1
            self._send(ctr, sock, data, addr)
            return
        d = imp.delay_ms + (rng.uniform(-imp.jitter_ms, imp.jitter_ms) if imp.jitter_ms else 0.0)
        due = time.monotonic() + max(0.0, d) / 1000.0 * self.time_scale
        if reliable:  # FIFO within the reliable class: never released before one that came earlier
            key = id(ctr)
            due = max(due, self._last_reliable.get(key, 0.0))
            self._last_reliable[key] = due
        self._n += 1
        heapq.heappush(self.queue, (due, self._n, sock, data, addr, ctr))

    @staticmethod
    def _send(ctr: Counters, sock: socket.socket, data: bytes, addr: tuple[str, int] | None) -> None:
        try:
            if addr is None:
                sock.send(data)
            else:
                sock.sendto(data, addr)
            ctr.sent += 1
        except OSError:  # the link is down, nobody listens: UDP drops, so do we
            ctr.send_errors += 1

    def _upstream(self, link: _Link, client: tuple[str, int]) -> socket.socket | None:
        s = link.up.get(client)
        if s is None:
            if len(link.up) >= MAX_CLIENTS:
                return None
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.connect(link.spec.target)
            s.setblocking(False)
            link.up[client] = s
            self._owner[s.fileno()] = (link, client)
        link.last[client] = time.monotonic()
        return s

    def _expire(self) -> None:
        now = time.monotonic()
        for link in self.links:
            for client, t in list(link.last.items()):
                if now - t > IDLE_S:
                    s = link.up.pop(client)
                    self._owner.pop(s.fileno(), None)
                    s.close()
                    del link.last[client]

    def stats(self) -> dict:
        return {"enabled": self.enabled, "time_scale": self.time_scale,
                "links": {lk.spec.name: {"impairment": asdict(lk.spec.impairment), "clients": len(lk.up),
                                         **{k: asdict(c) for k, c in lk.counters.items()}} for lk in self.links}}

    def serve(self, stats_path: Path | None = None) -> None:
        next_stats = 0.0
        next_expire = time.monotonic() + IDLE_S
        while self.running:
            now = time.monotonic()
            while self.queue and self.queue[0][0] <= now:
                _, _, sock, data, addr, ctr = heapq.heappop(self.queue)
                self._send(ctr, sock, data, addr)
            timeout = 0.2 if not self.queue else max(0.0, min(0.2, self.queue[0][0] - now))
            socks = [lk.sock for lk in self.links] + [s for lk in self.links for s in lk.up.values()]
            try:
                ready, _, _ = select.select(socks, [], [], timeout)
            except InterruptedError:
                continue
            for s in ready:
                owner = self._owner.get(s.fileno())
                for _ in range(64):
                    try:
                        data, addr = s.recvfrom(MAX_DATAGRAM)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:  # ICMP unreachable from a router that restarts: not data
                        continue
                    if owner is None:  # a host's datagram on its link's listening socket
                        link = next(lk for lk in self.links if lk.sock is s)
                        up = self._upstream(link, addr)
                        if up is not None:
                            self._schedule(link, link.counters["to_router"], up, data, None)
                    else:
                        link, client = owner
                        link.last[client] = time.monotonic()
                        self._schedule(link, link.counters["to_host"], link.sock, data, client)
            if stats_path is not None and now >= next_stats:
                _write_json(stats_path, self.stats())
                next_stats = now + 1.0
            if now >= next_expire:
                self._expire()
                next_expire = now + 5.0
        if stats_path is not None:
            _write_json(stats_path, self.stats())


def _write_json(path: Path, doc: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc))
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m swarm_bridge.sitl.impair", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--spec", required=True, help="JSON file: a list of links (LinkSpec.to_json)")
    p.add_argument("--time-scale", type=float, default=1.0, help="wall seconds per vehicle second (1 / --speed)")
    p.add_argument("--disabled", action="store_true", help="start as a pass-through (SIGUSR1 switches impairment on)")
    p.add_argument("--stats", default=None, help="write the counters here (JSON) every second and at exit")
    a = p.parse_args(argv)
    try:
        specs = [LinkSpec.from_json(d) for d in json.loads(Path(a.spec).read_text())]
        for s in specs:
            s.impairment.validate(f"link {s.name}")
        relay = Relay(specs, a.time_scale, enabled=not a.disabled)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"impair: {exc}", file=sys.stderr)
        return 2

    def stop(signum: int, frame: FrameType | None) -> None:
        relay.running = False

    def switch(signum: int, frame: FrameType | None) -> None:
        relay.enabled = signum == signal.SIGUSR1

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGUSR1, switch)
    signal.signal(signal.SIGUSR2, switch)
    print(json.dumps({"event": "ready", "links": [s.name for s in specs]}), flush=True)
    relay.serve(Path(a.stats) if a.stats else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())

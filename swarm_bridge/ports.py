"""Listening ports for processes started on one host (the SITL launcher's hub and agents, the tests' buses).

A port found by binding to port 0 and closing again comes from the kernel's ephemeral range, the same range the
kernel hands out as the source port of every outgoing connection. Between the pick and the child's own bind, one of
the many connections a swarm opens (six agents dialling the hub, the ground station, the next episode) can take it,
and the child then fails with "Address already in use". A port below that range is never given to an outgoing
connection, so it can only be lost to another listener. The bind test rules out one that holds it at the time of
the pick, and this process never hands out the same port twice (a launcher picks every agent's port before any of
them binds); the port is not held, so another process picking the same one at the same moment can still collide,
one chance in about 12 000 per pair here."""
from __future__ import annotations

import random
import socket
from pathlib import Path

EPHEMERAL_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
LOWEST_PORT = 20000  # below it live well-known and registered services (MAVLink 14550, Zenoh 7447, ...)
_rng = random.SystemRandom()
_handed_out: set[tuple[int, int]] = set()  # (port, kind) pairs this process gave out: never twice


def ephemeral_range() -> tuple[int, int]:
    """The kernel's (first, last) ephemeral port; Linux's default when the file cannot be read."""
    try:
        lo, hi = (int(x) for x in EPHEMERAL_RANGE_FILE.read_text().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def _bindable(host: str, port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1", kind: int = socket.SOCK_STREAM, tries: int = 64) -> int:
    """A port that no socket of `kind` holds on `host` now, chosen below the ephemeral range (see the module's
    docstring); from the ephemeral range only where the kernel leaves no room below it or every try was taken."""
    first = ephemeral_range()[0]
    if first - LOWEST_PORT >= 1000:
        for _ in range(tries):
            port = _rng.randrange(LOWEST_PORT, first)
            if (port, kind) not in _handed_out and _bindable(host, port, kind):
                _handed_out.add((port, kind))
                return port
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port to listen on (a Zenoh endpoint): free_port for SOCK_STREAM."""
    return free_port(host, socket.SOCK_STREAM)


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port to bind (a MAVLink endpoint): free_port for SOCK_DGRAM."""
    return free_port(host, socket.SOCK_DGRAM)

"""swarm_bridge.ports: listening ports picked where outgoing connections cannot take them, and never one a live
socket holds. Real sockets on loopback."""
from __future__ import annotations

import socket

from swarm_bridge import ports


def test_ports_come_from_below_the_ephemeral_range_and_are_bindable():
    first, _ = ports.ephemeral_range()
    room = first - ports.LOWEST_PORT >= 1000  # Linux's default range leaves 12 768 ports below it
    for kind, pick in ((socket.SOCK_STREAM, ports.free_tcp_port), (socket.SOCK_DGRAM, ports.free_udp_port)):
        picked = set()
        for _ in range(20):
            port = pick()
            assert (ports.LOWEST_PORT <= port < first) if room else port >= first
            assert port not in picked  # never handed out twice
            picked.add(port)
            with socket.socket(socket.AF_INET, kind) as s:
                s.bind(("127.0.0.1", port))  # raises if the pick were taken


def test_a_port_a_listener_holds_is_never_picked(monkeypatch):
    """With the range below the ephemeral ports narrowed to 1000 and half of it held by live listeners, 300 picks
    all land on free ports."""
    first = ports.LOWEST_PORT + 1000
    monkeypatch.setattr(ports, "ephemeral_range", lambda: (first, 60999))
    held = []
    try:
        for port in range(ports.LOWEST_PORT, first, 2):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                s.bind(("127.0.0.1", port))
                s.listen()
                held.append(s)
            except OSError:  # someone else's already
                s.close()
        taken = {s.getsockname()[1] for s in held}
        assert len(taken) > 400
        picks = [ports.free_tcp_port() for _ in range(300)]
        assert not taken & set(picks)
        assert all(ports.LOWEST_PORT <= p < first for p in picks)
    finally:
        for s in held:
            s.close()


def test_no_room_below_the_ephemeral_range_falls_back_to_the_kernels_pick(tmp_path, monkeypatch):
    f = tmp_path / "range"
    f.write_text("20500\t60999\n")  # leaves 500 ports below: too few to pick from
    monkeypatch.setattr(ports, "EPHEMERAL_RANGE_FILE", f)
    assert ports.ephemeral_range() == (20500, 60999)
    port = ports.free_tcp_port()
    assert not ports.LOWEST_PORT <= port < 20500  # not picked from the 500 ports below: the kernel's own pick
    monkeypatch.setattr(ports, "EPHEMERAL_RANGE_FILE", tmp_path / "missing")
    assert ports.ephemeral_range() == (32768, 60999)

"""The impairment relay on real UDP sockets: the loss rate it is set to on Zenoh's best-effort datagrams and none on
the reliable class, the one-way delay (scaled to vehicle time) and jitter, reordering of best-effort datagrams only,
both directions, and the SIGUSR1 / SIGUSR2 switch of the process the launcher runs."""

from __future__ import annotations

import json
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time

import pytest

from swarm_bridge.ports import free_udp_port
from swarm_bridge.sitl.impair import Impairment, ImpairmentError, LinkSpec, Relay, zenoh_class

BEST_EFFORT, RELIABLE = 0x05, 0x25  # a Zenoh FRAME header without / with its R flag


def _datagram(kind: int, n: int) -> bytes:
    return bytes([kind]) + n.to_bytes(4, "little") + time.monotonic_ns().to_bytes(8, "little")


class Receiver:
    """Reads a socket from a thread of its own as datagrams arrive: (kind, n, delay in s) of each."""

    def __init__(self, sock: socket.socket):
        self.sock, self.got, self.running = sock, [], True
        sock.settimeout(0.05)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while self.running:
            try:
                data = self.sock.recv(100)
            except (TimeoutError, OSError):
                continue
            sent = int.from_bytes(data[5:13], "little")
            self.got.append((data[0], int.from_bytes(data[1:5], "little"), (time.monotonic_ns() - sent) / 1e9))

    def until_quiet(self, quiet_s: float = 0.5) -> list[tuple[int, int, float]]:
        n = -1
        while n != len(self.got):
            n = len(self.got)
            time.sleep(quiet_s)
        self.running = False
        self.thread.join(2)
        return list(self.got)


@pytest.fixture
def relay_link():
    """A client socket -> relay -> a 'router' socket, with the relay serving in a thread."""
    made = []

    def make(imp: Impairment, time_scale: float = 1.0):
        router = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        router.bind(("127.0.0.1", 0))
        port = free_udp_port()
        relay = Relay([LinkSpec("v1", ("127.0.0.1", port), router.getsockname(), imp, seed=7)], time_scale)
        t = threading.Thread(target=relay.serve, daemon=True)
        t.start()
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.connect(("127.0.0.1", port))
        made.append((relay, t, router, client))
        return relay, router, client

    yield make
    for relay, t, router, client in made:
        relay.running = False
        t.join(2)
        router.close()
        client.close()


def test_loss_hits_the_best_effort_class_only_and_the_delay_is_in_vehicle_time(relay_link):
    relay, router, client = relay_link(Impairment(loss=0.3, delay_ms=100.0), time_scale=0.5)  # --speed 2
    rx = Receiver(router)
    for n in range(600):
        client.send(_datagram(BEST_EFFORT if n % 3 else RELIABLE, n))
        time.sleep(0.0005)
    got = rx.until_quiet()
    be = [g for g in got if g[0] == BEST_EFFORT]
    rel = [g for g in got if g[0] == RELIABLE]
    assert 0.62 < len(be) / 400 < 0.78, len(be)  # 30 % lost (binomial sd 2.3 %)
    assert [g[1] for g in rel] == list(range(0, 600, 3))  # every reliable one, in order
    delays = [g[2] for g in got]
    assert 0.048 < min(delays) and statistics.median(delays) < 0.1, (min(delays), statistics.median(delays))
    c = relay.stats()["links"]["v1"]["to_router"]
    assert c["seen"] == 600 and c["reliable"] == 200 and c["dropped"] == 400 - len(be)


def test_jitter_and_reorder_reorder_best_effort_datagrams_never_reliable_ones(relay_link):
    # a delay far above any scheduling hiccup, so that "went at once" (< 100 ms) and "waited" (>= 270 ms) cannot mix
    # on a loaded machine, where a thread may sleep tens of milliseconds late
    relay, router, client = relay_link(Impairment(delay_ms=300.0, jitter_ms=30.0, reorder=0.2))
    rx = Receiver(router)
    for n in range(400):
        client.send(_datagram(BEST_EFFORT if n % 2 else RELIABLE, n))
        time.sleep(0.001)
    got = rx.until_quiet()
    be = [g[1] for g in got if g[0] == BEST_EFFORT]
    rel = [g[1] for g in got if g[0] == RELIABLE]
    assert sorted(be) == list(range(1, 400, 2)) and be != sorted(be)  # all there, not in order
    assert rel == list(range(0, 400, 2))
    fast = [g for g in got if g[0] == BEST_EFFORT and g[2] < 0.1]
    assert 20 <= len(fast) <= 65, len(fast)  # about 20 % skipped the delay (reorder), the rest waited 270..330 ms
    assert all(g[2] >= 0.27 for g in got if g[0] == BEST_EFFORT and g[2] >= 0.1)
    assert relay.stats()["links"]["v1"]["to_router"]["reordered"] == len(fast)


def test_the_way_back_is_impaired_too(relay_link):
    relay, router, client = relay_link(Impairment(loss=0.5, delay_ms=20.0))
    client.send(bytes([RELIABLE]))  # the relay learns the client, the 'router' learns the relay's upstream socket
    _, upstream = router.recvfrom(100)
    rx = Receiver(client)
    for n in range(400):
        router.sendto(_datagram(BEST_EFFORT, n), upstream)
        time.sleep(0.0005)
    got = rx.until_quiet()
    assert 0.4 < len(got) / 400 < 0.6, len(got)
    assert min(g[2] for g in got) > 0.019
    assert relay.stats()["links"]["v1"]["to_host"]["dropped"] == 400 - len(got)


def test_the_relay_process_switches_on_and_off_by_signal(tmp_path):
    router = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    router.bind(("127.0.0.1", 0))
    port = free_udp_port()
    spec = tmp_path / "links.json"
    spec.write_text(json.dumps([LinkSpec("v1", ("127.0.0.1", port), router.getsockname(), Impairment(loss=1.0)).to_json()]))
    p = subprocess.Popen([sys.executable, "-m", "swarm_bridge.sitl.impair", "--spec", str(spec), "--disabled"],
                         stdout=subprocess.PIPE, text=True)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert json.loads(p.stdout.readline())["event"] == "ready"
        client.connect(("127.0.0.1", port))

        def burst() -> int:
            rx = Receiver(router)
            for n in range(50):
                client.send(_datagram(BEST_EFFORT, n))
            return len(rx.until_quiet(0.4))

        assert burst() == 50  # a pass-through until switched on (impair_from = "mission")
        p.send_signal(signal.SIGUSR1)
        time.sleep(0.2)
        assert burst() == 0  # loss 1.0
        p.send_signal(signal.SIGUSR2)
        time.sleep(0.2)
        assert burst() == 50
    finally:
        p.terminate()
        p.wait(10)
        client.close()
        router.close()


def test_zenoh_classes_and_bad_impairments():
    assert zenoh_class(bytes([0x05, 1])) == "best_effort" and zenoh_class(bytes([0x06])) == "best_effort"
    assert zenoh_class(bytes([0x25])) == "reliable" and zenoh_class(bytes([0x04])) == "reliable"  # keep-alive
    assert zenoh_class(bytes([0x01])) == "reliable"  # InitSyn: the handshake is never lost
    with pytest.raises(ImpairmentError, match="v2: loss must be a probability"):
        Impairment(loss=-0.1).validate("v2")
    with pytest.raises(ImpairmentError, match="delay_ms must be in"):
        Impairment(delay_ms=float("nan")).validate("v2")

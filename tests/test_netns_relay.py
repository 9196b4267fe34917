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

    def until_quiet(self, quiet_s: float = 0.5, at_least: int = 0) -> list[tuple[int, int, float]]:
        """What came until nothing more did for quiet_s, once at least `at_least` are in (within 30 s: a relay stalled
        on a busy host may pass them on later than quiet_s)."""
        return self.until(lambda got: len(got) >= at_least, quiet_s)

    def until(self, done, quiet_s: float = 0.0, timeout_s: float = 30.0) -> list[tuple[int, int, float]]:
        """What came until done(got) held (or timeout_s passed), and then until nothing more did for quiet_s."""
        deadline = time.monotonic() + timeout_s
        while not done(self.got) and time.monotonic() < deadline:
            time.sleep(0.01)
        n = -1
        while n != len(self.got):
            n = len(self.got)
            time.sleep(quiet_s)
        self.running = False
        self.thread.join(2)
        return list(self.got)


def counters(relay: Relay, direction: str = "to_router") -> dict:
    return relay.stats()["links"]["v1"][direction]


def pace(relay: Relay, n: int, direction: str = "to_router") -> None:
    """After every 50th datagram, until the relay has read them all (at once when idle, within 10 s): a relay thread
    starved on a busy host would otherwise let its socket's buffer overflow, and the kernel would drop datagrams the
    relay never saw."""
    if n % 50 == 49:
        deadline = time.monotonic() + 10.0
        while counters(relay, direction)["seen"] < n + 1 and time.monotonic() < deadline:
            time.sleep(0.002)


def all_delivered(relay: Relay, n: int, direction: str = "to_router"):
    """done() of Receiver.until: the relay has read all n datagrams, none is waiting in its queue, and every one it
    sent has arrived (counted as sent once the send returned: on loopback the datagram is in the receiver's buffer)."""
    def done(got) -> bool:
        c = counters(relay, direction)
        return c["seen"] == n and c["sent"] + c["dropped"] + c["send_errors"] == n and len(got) >= c["sent"]
    return done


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
    # 1 s of vehicle time at --speed 2: 0.5 s of wall time, where 1 s would be the delay taken as wall time; a busy
    # host delays datagrams beyond their due time by far less than the 0.25 s that tells the two apart
    relay, router, client = relay_link(Impairment(loss=0.3, delay_ms=1000.0), time_scale=0.5)
    rx = Receiver(router)
    for n in range(600):
        client.send(_datagram(BEST_EFFORT if n % 3 else RELIABLE, n))
        pace(relay, n)
        time.sleep(0.0005)
    got = rx.until(all_delivered(relay, 600))
    be = [g for g in got if g[0] == BEST_EFFORT]
    rel = [g for g in got if g[0] == RELIABLE]
    assert 0.62 < len(be) / 400 < 0.78, len(be)  # 30 % lost (binomial sd 2.3 %)
    assert [g[1] for g in rel] == list(range(0, 600, 3))  # every reliable one, in order
    delays = [g[2] for g in got]
    assert 0.498 < min(delays) and statistics.median(delays) < 0.75, (min(delays), statistics.median(delays))
    c = relay.stats()["links"]["v1"]["to_router"]
    assert c["seen"] == 600 and c["reliable"] == 200 and c["dropped"] == 400 - len(be)


def test_jitter_and_reorder_reorder_best_effort_datagrams_never_reliable_ones(relay_link):
    # a delay far above any scheduling hiccup, so that "went at once" (< 0.5 s) and "waited" (>= 0.97 s) cannot mix
    # on a loaded machine, where a thread may be stalled for a good part of a second
    relay, router, client = relay_link(Impairment(delay_ms=1000.0, jitter_ms=30.0, reorder=0.2))
    rx = Receiver(router)
    for n in range(400):
        client.send(_datagram(BEST_EFFORT if n % 2 else RELIABLE, n))
        pace(relay, n)
        time.sleep(0.001)
    got = rx.until(all_delivered(relay, 400))
    be = [g[1] for g in got if g[0] == BEST_EFFORT]
    rel = [g[1] for g in got if g[0] == RELIABLE]
    assert sorted(be) == list(range(1, 400, 2)) and be != sorted(be)  # all there, not in order
    assert rel == list(range(0, 400, 2))
    fast = [g for g in got if g[0] == BEST_EFFORT and g[2] < 0.5]
    assert 20 <= len(fast) <= 65, len(fast)  # about 20 % skipped the delay (reorder), the rest waited 970..1030 ms
    assert all(g[2] >= 0.97 for g in got if g[0] == BEST_EFFORT and g[2] >= 0.5)
    assert relay.stats()["links"]["v1"]["to_router"]["reordered"] == len(fast)


def test_the_way_back_is_impaired_too(relay_link):
    relay, router, client = relay_link(Impairment(loss=0.5, delay_ms=20.0))
    client.send(bytes([RELIABLE]))  # the relay learns the client, the 'router' learns the relay's upstream socket
    _, upstream = router.recvfrom(100)
    rx = Receiver(client)
    for n in range(400):
        router.sendto(_datagram(BEST_EFFORT, n), upstream)
        pace(relay, n, "to_host")
        time.sleep(0.0005)
    got = rx.until(all_delivered(relay, 400, "to_host"))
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

        def burst(expect: int) -> int:
            """How many of 50 came through: read until `expect` are in (a relay process stalled on a busy host may
            pass them on late), then until none more came for 0.4 s."""
            rx = Receiver(router)
            for n in range(50):
                client.send(_datagram(BEST_EFFORT, n))
            return len(rx.until_quiet(0.4, at_least=expect))

        assert burst(50) == 50  # a pass-through until switched on (impair_from = "mission")
        p.send_signal(signal.SIGUSR1)  # handled before the relay reads what is sent after it, however late it runs
        time.sleep(0.2)
        assert burst(0) == 0  # loss 1.0
        p.send_signal(signal.SIGUSR2)
        time.sleep(0.2)
        assert burst(50) == 50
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

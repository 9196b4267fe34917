"""The agent's MAVLink transports, pinned to one flight controller, and MAVLink 2 signing done safely.

UDP is handled here rather than by pymavlink's mavutil: its udpin server mode makes every sender a destination
(one datagram to the port and a stranger receives the vehicle's traffic, setpoints included). `PinnedUdp` sends to
exactly one address: the configured one (udpout:HOST:PORT, or udpin with a peer address), or the source of the first
valid autopilot HEARTBEAT (udpin without one; with signing configured, a frame that fails the signature check never
gets that far). Datagrams from any other address are dropped unparsed and counted, and nothing is ever sent to them.
TCP and serial links have one peer by construction and stay with mavutil.

Signing: pymavlink's own check records a stream's timestamp before it compares the signature, so a single forged
frame with a huge timestamp makes every genuine frame after it "old". `install_signing` replaces that check with one
that verifies first, and counts unsigned and badly signed frames apart."""

from __future__ import annotations

import hashlib
import socket
import types
from dataclasses import dataclass
from typing import Any, Callable

from swarm_bridge.mavlink_dialect import mavutil  # MAVLink 2 framing, set before pymavlink loads

mavlink = mavutil.mavlink
MAX_DATAGRAM = 65_535
MAX_READS_PER_WAKE = 512  # a flood cannot starve the loop
SIGNING_EPOCH = 1_420_070_400  # 2015-01-01 UTC, the MAVLink signing timestamp origin
FUTURE_TIMESTAMP_S = 60.0  # a signed frame further ahead of our clock than this is refused, not adopted
OLD_STREAM_S = 60.0  # a new stream may start at most this far behind our clock (pymavlink's rule)


@dataclass
class TransportCounters:
    datagrams: int = 0
    foreign_address: int = 0  # datagrams from an address other than the pinned flight controller's
    unsigned: int = 0  # refused: no signature while signing is required
    bad_signature: int = 0  # refused: wrong key, replayed or far-future timestamp
    malformed: int = 0  # bad CRC, truncated, unknown prefix
    send_errors: int = 0


def _signing_timestamp(now: float) -> int:
    return int((now - SIGNING_EPOCH) * 100_000)


def install_signing(mav: Any, key: bytes, allow_unsigned: bool, counters: TransportCounters, link_id: int = 0,
                    wall_clock: Callable[[], float] | None = None) -> None:
    """Sign what `mav` sends; accept only frames signed with `key` (and unsigned ones if `allow_unsigned`).
    A badly signed frame is refused whatever `allow_unsigned` says."""
    import time

    clock = wall_clock or time.time
    if len(key) != 32:
        raise ValueError("signing key must be 32 bytes")
    sg = mav.signing
    sg.secret_key, sg.link_id, sg.sign_outgoing = key, link_id, True
    sg.timestamp = _signing_timestamp(clock())
    unpack = mav.mav_sign_unpacker

    def check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        tlow, thigh = unpack.unpack(msgbuf[-12:-6])
        stamp = tlow + (thigh << 32)
        expected = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
        if expected != bytes(msgbuf[-6:]):
            counters.bad_signature += 1
            return False  # verified before any state changes: a forgery moves nothing
        now = _signing_timestamp(clock())
        stream = (msgbuf[-13], src_system, src_component)
        last = sg.stream_timestamps.get(stream)
        if (last is not None and stamp <= last) or (last is None and stamp < now - OLD_STREAM_S * 100_000) \
                or stamp > now + FUTURE_TIMESTAMP_S * 100_000:
            counters.bad_signature += 1
            return False
        sg.stream_timestamps[stream] = stamp
        sg.timestamp = max(sg.timestamp, stamp)
        return True

    def allow_unsigned_callback(m: Any, msg_id: int) -> bool:
        # pymavlink asks this for unsigned frames and again for frames whose check failed; only the former may pass
        if m.signing.badsig_count != seen_bad[0]:
            seen_bad[0] = m.signing.badsig_count
            return False
        if not allow_unsigned:
            counters.unsigned += 1
        return allow_unsigned

    seen_bad = [0]
    mav.check_signature = types.MethodType(check_signature, mav)
    sg.allow_unsigned_callback = allow_unsigned_callback


def refresh_signing_clock(mav: Any) -> None:
    """Keep the outgoing signing timestamp near wall time (pymavlink only advances it per frame)."""
    import time

    if mav.signing.secret_key is not None:
        mav.signing.timestamp = max(mav.signing.timestamp, _signing_timestamp(time.time()))


def resolve(host: str, port: int) -> tuple[str, int]:
    try:
        return socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][:2]
    except socket.gaierror as exc:
        raise OSError(f"cannot resolve {host!r}: {exc}") from None


class PinnedUdp:
    """One UDP socket talking to one flight controller. `mav` encodes (its writes go to the pinned peer only);
    `recv_msg()` returns the next decoded message or None, like a mavutil connection."""

    def __init__(self, mode: str, host: str, port: int, peer: tuple[str, int] | None, source_system: int,
                 source_component: int, accept_first: Callable[[object], bool]):
        """mode 'udpout': send to (host, port), bind an ephemeral port; 'udpin': bind (host, port) and talk to
        `peer`, or to the sender of the first message `accept_first` approves."""
        self.counters = TransportCounters()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            if mode == "udpout":
                self.sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
                peer = resolve(host, port)
            else:
                self.sock.bind((host, port))
                peer = resolve(*peer) if peer is not None else None
        except OSError:
            self.sock.close()
            raise
        self.peer: tuple[str, int] | None = peer
        self.pinned_by = "configured" if peer is not None else None
        self._accept_first = accept_first
        self.mav = mavlink.MAVLink(self, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        self._queue: list = []
        self.fd = self.sock.fileno()

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    # pymavlink's MAVLink calls write() with each encoded frame
    def write(self, buf: bytes) -> None:
        if self.peer is None:
            return  # nobody to talk to yet: never guess
        try:
            self.sock.sendto(buf, self.peer)
        except OSError:  # nobody listening, buffer full: UDP drops, so do we
            self.counters.send_errors += 1

    def setup_signing(self, key: bytes, allow_unsigned: bool) -> None:
        install_signing(self.mav, key, allow_unsigned, self.counters)

    def _parse(self, data: bytes) -> list:
        mav = self.mav
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # robust parsing should not raise; if it does, the datagram is garbage
            msgs = []
            self.counters.malformed += 1
        out = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if "signature" not in str(getattr(m, "reason", "")):
                    self.counters.malformed += 1
                continue
            out.append(m)
        # each datagram stands alone: a truncated one must not swallow the next
        mav.buf, mav.buf_index, mav.expected_length = bytearray(), 0, mavlink.HEADER_LEN_V1 + 2
        return out

    def recv_msg(self) -> Any | None:
        for _ in range(MAX_READS_PER_WAKE):
            if self._queue:
                break
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return None
            except OSError:  # ICMP port unreachable surfacing on Linux: not data
                continue
            self.counters.datagrams += 1
            addr = addr[:2]
            if self.peer is not None and addr != self.peer:
                self.counters.foreign_address += 1
                continue
            msgs = self._parse(data)
            if self.peer is None:
                pin = next((m for m in msgs if self._accept_first(m)), None)
                if pin is None:
                    self.counters.foreign_address += 1  # not (yet) our flight controller
                    continue
                self.peer, self.pinned_by = addr, "first heartbeat"
            self._queue.extend(msgs)
        return self._queue.pop(0) if self._queue else None

    def close(self) -> None:
        self.sock.close()

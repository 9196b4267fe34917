"""UDP links: one non-blocking socket per vehicle (and per optional GCS link), MAVLink framing, fan-out replies.

Each datagram is parsed on its own, so a truncated or hostile datagram can never swallow the next one; every
frame that fails to decode is dropped and counted."""

from __future__ import annotations

import socket
from collections import OrderedDict
from dataclasses import dataclass

from sim.emulator.mavlink import AUTOPILOT_COMPONENT, mavlink
from sim.emulator.signing import SigningPolicy, signing_timestamp

MAX_DATAGRAM = 65_535
MAX_PEERS = 8  # replies go to at most this many recent senders; a flood of spoofed sources cannot grow it
MAX_READS_PER_WAKE = 256
MAX_BATCH_BYTES = 1200  # one datagram stays under a typical path MTU


@dataclass
class LinkCounters:
    """What a link received, and what it dropped and why."""

    datagrams: int = 0
    messages: int = 0
    malformed: int = 0  # bad prefix, bad CRC, unknown id, truncated frame, bad incompat flags
    signature_rejected: int = 0  # unsigned (when not allowed) or badly signed
    wrong_target: int = 0
    rejected: int = 0  # decoded but refused: NaN / out-of-range values, unsupported setpoint masks
    sent: int = 0  # frames (several may share a datagram)
    send_errors: int = 0

    @property
    def dropped(self) -> int:
        return self.malformed + self.signature_rejected + self.wrong_target + self.rejected


class Link:
    """One UDP endpoint of one vehicle: bound to `bind`, sending to `target` (if any) and to whoever talks to it."""

    def __init__(self, sysid: int, host: str, bind_port: int, target: tuple[str, int] | None,
                 signing: SigningPolicy | None = None, name: str = "api"):
        self.sysid, self.name, self.target = sysid, name, target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self.sock.bind((host, bind_port))
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"cannot bind UDP {host}:{bind_port} for system {sysid}: {exc.strerror}") from None
        self.port = self.sock.getsockname()[1]
        self.peers: OrderedDict[tuple[str, int], None] = OrderedDict()
        self.counters = LinkCounters()
        self._pending: list[bytes] = []
        self._pending_len = 0
        self._pending_frames = 0
        self.mav = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=AUTOPILOT_COMPONENT)
        self.mav.robust_parsing = True
        self.signing = signing
        if signing is not None:
            signing.install(self.mav, self.counters)

    def fileno(self) -> int:
        return self.sock.fileno()

    # pymavlink calls write() from mav.send(): frames queue up and flush() sends them, several to a datagram as
    # PX4 does, which cuts the system calls (the dominant cost at 50 vehicles x 50 Hz) by about three
    def write(self, buf: bytes) -> None:
        if self._pending_len + len(buf) > MAX_BATCH_BYTES:
            self.flush()
        self._pending.append(buf)
        self._pending_len += len(buf)
        self._pending_frames += 1

    def write_block(self, data: bytes, frames: int) -> None:
        """Queue `frames` ready-made frames joined in `data` (the fleet telemetry's: always under a datagram)."""
        if self._pending_len + len(data) > MAX_BATCH_BYTES:
            self.flush()
        self._pending.append(data)
        self._pending_len += len(data)
        self._pending_frames += frames

    def flush(self) -> None:
        """Send the queued frames to the target and every known peer."""
        if not self._pending:
            return
        data = b"".join(self._pending) if len(self._pending) > 1 else self._pending[0]
        n = self._pending_frames
        self._pending.clear()
        self._pending_len = 0
        self._pending_frames = 0
        peers, target = self.peers, self.target
        dests = (target,) if not peers and target is not None else list(peers)
        if peers and target is not None and target not in peers:
            dests.append(target)
        for addr in dests:
            try:
                self.sock.sendto(data, addr)
                self.counters.sent += n
            except OSError:  # nobody listening, buffer full: UDP drops, so do we
                self.counters.send_errors += n

    def send(self, msg: mavlink.MAVLink_message) -> None:
        self.mav.send(msg)

    def refresh_signing_clock(self) -> None:
        """Keep the outgoing signing timestamp near wall time (pymavlink only advances it per frame)."""
        if self.signing is not None:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing_timestamp())

    def _remember(self, addr: tuple[str, int]) -> None:
        if addr in self.peers:
            self.peers.move_to_end(addr)
            return
        self.peers[addr] = None
        while len(self.peers) > MAX_PEERS:
            self.peers.popitem(last=False)

    def receive(self) -> list:
        """Drain the socket; returns the decoded messages, counting what was dropped."""
        out = []
        for _ in range(MAX_READS_PER_WAKE):
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable surfacing on Linux: not data, keep serving
                continue
            self.counters.datagrams += 1
            good = self._parse_datagram(data, out)
            if good:
                self._remember(addr)  # only senders of valid MAVLink become reply destinations
        return out

    def _parse_datagram(self, data: bytes, out: list) -> bool:
        mav = self.mav
        good = False
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # robust parsing should never raise; if it does, the datagram is garbage
            msgs = []
            self.counters.malformed += 1
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_bad_data):
                if "signature" in str(getattr(m, "reason", "")):
                    self.counters.signature_rejected += 1
                else:
                    self.counters.malformed += 1
                continue
            self.counters.messages += 1
            good = True
            out.append(m)
        if mav.buf_len() > 0:  # a frame cut short by the datagram's end
            self.counters.malformed += 1
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        return good

    def close(self) -> None:
        self.flush()
        self.sock.close()

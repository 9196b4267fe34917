"""MAVLink 2 frames for many vehicles at once: one message type, one numpy row of fields per vehicle.

pymavlink builds a frame in Python for every message; at 500 vehicles x 50 Hz x 3 fast streams that alone is more
than a core. Here the payloads of all vehicles due for one message type are filled as one numpy structured array
(the layout is pymavlink's own, read from the dialect), the headers as columns, and only the checksum (fastcrc, C)
and the slicing run per frame. Frames are byte-identical to pymavlink's for the same field values, sequence number
and ids, MAVLink 2 payload truncation included (tests/test_emulator_framing.py checks it). Unsigned frames only:
signed links keep pymavlink's packer."""

from __future__ import annotations

import re
import struct

import numpy as np

from sim.emulator.mavlink import mavlink

try:
    from fastcrc.crc16 import mcrf4xx  # what pymavlink itself uses when it is installed (a pymavlink dependency)
except ImportError:  # pragma: no cover - pymavlink's pure-Python CRC then
    def mcrf4xx(data: bytes | bytearray | memoryview, initial: int | None = None) -> int:
        crc = mavlink.x25crc()
        if initial is not None:
            crc.crc = initial
        crc.accumulate(bytes(data))
        return crc.crc

_CODES = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "Q": "<u8", "q": "<i8", "f": "<f4",
          "d": "<f8", "c": "S1", "s": "S1"}
HEADER_LEN = 10  # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, msgid (3)
MESSAGE_CLASS = {cls.msgname: cls for cls in mavlink.mavlink_map.values()}


def payload_dtype(cls) -> np.dtype:
    """The wire layout of a pymavlink message class as a packed little-endian numpy dtype."""
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, (bytes, bytearray)) else fmt
    parts = re.findall(r"(\d*)([a-zA-Z])", fmt.lstrip("<"))
    fields = []
    for name, (count, code) in zip(cls.ordered_fieldnames, parts):
        n = int(count) if count else 1
        if code == "s":  # char[n]: n single bytes
            fields.append((name, "S1", (n,)) if n > 1 else (name, "S1"))
        else:
            fields.append((name, _CODES[code], (n,)) if n > 1 else (name, _CODES[code]))
    dt = np.dtype(fields)
    if dt.itemsize != struct.calcsize(fmt):
        raise ValueError(f"{cls.msgname}: layout {fmt} is not {dt}")
    return dt


class Packer:
    """Frames of one message type."""

    def __init__(self, name: str):
        cls = MESSAGE_CLASS[name]
        self.name = name
        self.msgid = cls.id
        self.extra = bytes([cls.crc_extra])
        self.dtype = payload_dtype(cls)
        self.plen = self.dtype.itemsize

    def rows(self, m: int) -> np.ndarray:
        """m zeroed payload rows to fill."""
        return np.zeros(m, dtype=self.dtype)

    def frames(self, payload: np.ndarray, seq: np.ndarray, sysid: np.ndarray, compid: int) -> list[bytes]:
        """One frame per payload row (seq, sysid per row)."""
        m, plen = len(payload), self.plen
        if m == 0:
            return []
        raw = payload.view(np.uint8).reshape(m, plen)
        nz = raw != 0
        lens = plen - np.argmax(nz[:, ::-1], axis=1)  # MAVLink 2 drops trailing zero bytes (one byte at least)
        lens[~nz.any(axis=1)] = 1
        width = HEADER_LEN + plen + 2  # room for the checksum right after the (truncated) payload
        buf = np.zeros((m, width), np.uint8)
        buf[:, 0] = 0xFD
        buf[:, 1] = lens
        buf[:, 4] = seq
        buf[:, 5] = sysid
        buf[:, 6] = compid
        buf[:, 7], buf[:, 8], buf[:, 9] = self.msgid & 0xFF, (self.msgid >> 8) & 0xFF, self.msgid >> 16
        buf[:, HEADER_LEN:HEADER_LEN + plen] = raw
        rows = np.arange(m)
        ends = HEADER_LEN + lens  # where each frame's checksum goes
        buf[rows, ends] = self.extra[0]  # the checksum covers len..payload and then CRC_EXTRA: put it there
        view = memoryview(buf.tobytes())
        starts = (rows * width).tolist()
        crcs = np.array([mcrf4xx(view[o + 1:o + e + 1]) for o, e in zip(starts, ends.tolist())], dtype=np.uint16)
        buf[rows, ends] = crcs & 0xFF
        buf[rows, ends + 1] = crcs >> 8
        big = buf.tobytes()
        return [big[o:o + e + 2] for o, e in zip(starts, ends.tolist())]

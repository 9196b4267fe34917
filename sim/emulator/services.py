"""The small protocols beside commands: parameters, MAVLink FTP (declined), PING and TIMESYNC (missions: missions.py).

Each function answers one inbound message on the link it came from."""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from sim.emulator.params import Param, ParamTable

if TYPE_CHECKING:
    from sim.emulator.mavlink import mavlink
    from sim.emulator.transport import Link

FTP_NAK = 129
FTP_OPEN_FILE_RO = 4
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_ERR_FILE_NOT_FOUND = 10


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


def send_param(link: Link, table: ParamTable, index: int, param: Param) -> None:
    link.send(link.mav.param_value_encode(param.name.encode(), table.encode(param), param.type, len(table), index))


def param_request_list(link: Link, table: ParamTable) -> None:
    for i, p in table.items():
        send_param(link, table, i, p)


def param_request_read(link: Link, table: ParamTable, msg: mavlink.MAVLink_param_request_read_message) -> bool:
    found = table.lookup(_param_id(msg.param_id), int(msg.param_index))
    if found is None:
        return False
    send_param(link, table, *found)
    return True


def param_set(link: Link, table: ParamTable, msg: mavlink.MAVLink_param_set_message) -> bool:
    """Apply a PARAM_SET and echo the parameter (its unchanged value when the set was refused)."""
    value = float(msg.param_value)
    found = table.set(_param_id(msg.param_id), value, int(msg.param_type))
    if found is None:
        return False
    send_param(link, table, *found)
    return math.isfinite(value)


def ftp_decline(link: Link, msg: mavlink.MAVLink_file_transfer_protocol_message, src_system: int, src_component: int) -> None:
    """NAK every FTP request: MAVProxy and MAVSDK then fall back to the parameter protocol."""
    payload = bytes(msg.payload)
    if len(payload) < 12:
        return
    seq = payload[0] | (payload[1] << 8)
    session, opcode = payload[2], payload[3]
    if opcode in (FTP_NAK, 128):  # never answer an answer
        return
    error = FTP_ERR_FILE_NOT_FOUND if opcode == FTP_OPEN_FILE_RO else FTP_ERR_UNKNOWN_COMMAND
    reply = bytearray(251)
    nseq = (seq + 1) & 0xFFFF
    reply[0], reply[1], reply[2], reply[3] = nseq & 0xFF, nseq >> 8, session, FTP_NAK
    reply[4], reply[5] = 1, opcode  # size, req_opcode
    reply[12] = error
    link.send(link.mav.file_transfer_protocol_encode(0, src_system, src_component, list(reply)))


def ping(link: Link, msg: mavlink.MAVLink_ping_message, src_system: int, src_component: int) -> None:
    if int(msg.target_system) == 0:  # a request (a reply would name us)
        link.send(link.mav.ping_encode(int(msg.time_usec), int(msg.seq), src_system, src_component))


def timesync(link: Link, msg: mavlink.MAVLink_timesync_message) -> None:
    if int(msg.tc1) == 0:  # a request: answer with our clock in tc1 and their ts1 echoed
        link.send(link.mav.timesync_encode(time.monotonic_ns(), int(msg.ts1)))

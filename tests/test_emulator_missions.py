"""The mission protocol with pymavlink over loopback UDP: every transfer ends in an answer. Upload and download of
mission, fence and rally items round-trip; MISSION_COUNT 0 and MISSION_CLEAR_ALL clear; an unknown mission type,
a fence item that is not a fence command, too many items and an out-of-range request are refused with the
MISSION_ACK that says why; an upload whose GCS stops answering is re-requested, then cancelled with an ACK."""

from __future__ import annotations

import time

import pytest
from pymavlink import mavutil
from test_emulator_pymavlink import Client, port_of, started_emulators

M = mavutil.mavlink
GLOBAL_REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


@pytest.fixture
def make():
    yield from started_emulators()


def item(seq: int, command: int = M.MAV_CMD_NAV_WAYPOINT, mission_type: int = 0, lat: float = 47.3978,
         lon: float = 8.5456, alt: float = 20.0):
    return (1, 1, seq, GLOBAL_REL, command, 0, 1, 0.0, 0.0, 0.0, 0.0, int(lat * 1e7), int(lon * 1e7), alt, mission_type)


def ack_of(c: Client, mission_type: int, timeout: float = 10.0):  # answered at once; the bound is for a busy host
    return c.recv(("MISSION_ACK",), timeout, cond=lambda a: a.mission_type == mission_type)


def upload(c: Client, items: list[tuple], mission_type: int = 0) -> int:
    """Answer the vehicle's requests until it ACKs; returns the ACK's result."""
    c.m.mav.mission_count_send(1, 1, len(items), mission_type)
    while True:
        m = c.recv(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"),
                   cond=lambda x: getattr(x, "mission_type", 0) == mission_type)
        if m.get_type() == "MISSION_ACK":
            return m.type
        c.m.mav.mission_item_int_send(*items[m.seq])


def download(c: Client, mission_type: int = 0) -> list:
    c.m.mav.mission_request_list_send(1, 1, mission_type)
    n = c.recv(("MISSION_COUNT",), cond=lambda x: x.mission_type == mission_type).count
    got = []
    for seq in range(n):
        c.m.mav.mission_request_int_send(1, 1, seq, mission_type)
        got.append(c.recv(("MISSION_ITEM_INT",), cond=lambda x, s=seq: x.seq == s and x.mission_type == mission_type))
    c.m.mav.mission_ack_send(1, 1, M.MAV_MISSION_ACCEPTED, mission_type)
    return got


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_upload_download_clear_round_trip_for_every_type(make, flavour):
    emu = make(flavour=flavour, vehicles=1)
    c = Client(port_of(emu))
    mission = [item(0), item(1, M.MAV_CMD_NAV_TAKEOFF), item(2, lat=47.399, alt=30.0), item(3, M.MAV_CMD_NAV_LAND)]
    fence = [item(k, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 1, 47.397 + 0.002 * (k in (1, 2)),
                  8.544 + 0.004 * (k in (2, 3))) for k in range(4)]
    rally = [item(0, M.MAV_CMD_NAV_RALLY_POINT, 2)]
    for kind, items in ((0, mission), (1, fence), (2, rally)):
        assert upload(c, items, kind) == M.MAV_MISSION_ACCEPTED
    back = download(c, 0)
    assert [(m.command, m.x, m.y, m.z) for m in back] == [(it[4], it[11], it[12], it[13]) for it in mission]
    assert back[0].current == 1 and [m.current for m in back[1:]] == [0, 0, 0]
    assert len(download(c, 1)) == 4 and len(download(c, 2)) == 1
    # the deprecated float requests are answered in kind
    c.m.mav.mission_request_send(1, 1, 2, 0)
    legacy = c.recv(("MISSION_ITEM",), cond=lambda x: x.seq == 2)
    assert legacy.x == pytest.approx(47.399, abs=1e-5)  # float32 degrees: why MISSION_ITEM_INT exists
    assert legacy.z == pytest.approx(30.0)
    c.m.mav.mission_set_current_send(1, 1, 2)
    assert c.recv(("MISSION_CURRENT",)).seq == 2
    assert upload(c, [], 2) == M.MAV_MISSION_ACCEPTED and download(c, 2) == []  # COUNT 0 clears
    c.m.mav.mission_clear_all_send(1, 1, M.MAV_MISSION_TYPE_ALL)
    assert ack_of(c, M.MAV_MISSION_TYPE_ALL).type == M.MAV_MISSION_ACCEPTED
    assert download(c, 0) == [] and download(c, 1) == []
    c.close()


def test_refusals_are_answered_with_the_reason(make):
    emu = make(flavour="px4", vehicles=1)
    c = Client(port_of(emu))
    c.m.mav.mission_count_send(1, 1, 3, 7)  # no such mission type
    assert ack_of(c, 7).type == M.MAV_MISSION_UNSUPPORTED
    c.m.mav.mission_count_send(1, 1, 10_000, 0)
    assert ack_of(c, 0).type == M.MAV_MISSION_NO_SPACE
    assert upload(c, [item(0, M.MAV_CMD_NAV_WAYPOINT, 1)], 1) == M.MAV_MISSION_UNSUPPORTED  # a waypoint is no fence
    c.m.mav.mission_request_int_send(1, 1, 5, 0)  # nothing stored
    assert ack_of(c, 0).type == M.MAV_MISSION_INVALID_SEQUENCE
    c.m.mav.mission_item_int_send(*item(0))  # an item nobody asked for
    assert ack_of(c, 0).type == M.MAV_MISSION_DENIED
    guided = list(item(0))
    guided[5] = 2  # current = 2: ArduPilot's "fly here now", not emulated
    c.m.mav.mission_item_int_send(*guided)
    assert ack_of(c, 0).type == M.MAV_MISSION_UNSUPPORTED
    c.m.mav.mission_request_list_send(1, 1, 9)
    assert ack_of(c, 9).type == M.MAV_MISSION_UNSUPPORTED
    c.close()


def test_a_silent_uploader_is_asked_again_then_cancelled(make):
    emu = make(flavour="ardupilot", vehicles=1)
    c = Client(port_of(emu))
    t0 = time.monotonic()  # before the COUNT goes out: the emulator may read it before this thread runs on
    c.m.mav.mission_count_send(1, 1, 2, 0)
    first = c.recv(("MISSION_REQUEST_INT",))
    assert first.seq == 0
    again = c.recv(("MISSION_REQUEST_INT",))
    assert again.seq == 0 and time.monotonic() - t0 >= 0.4  # re-requested after REQUEST_RETRY_S of silence
    ack = ack_of(c, 0, timeout=10.0)
    assert ack.type == M.MAV_MISSION_OPERATION_CANCELLED and emu.sessions[0].missions.upload is None
    assert download(c, 0) == []  # nothing half-stored
    c.close()

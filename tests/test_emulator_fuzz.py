"""Hostile input: random datagrams, mutated and truncated frames, wrong targets and NaN-laden but well-formed
messages. The emulator drops and counts them, never moves a vehicle because of them, and keeps serving
correct telemetry."""

from __future__ import annotations

import math
import os
import random
import socket
import time

import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav2  # noqa: E402

from sim.contract import ned_to_world  # noqa: E402
from sim.emulator import Emulator  # noqa: E402


def frames(mav) -> list[bytes]:
    """Valid frames of the kinds a GCS sends, to mutate."""
    nan = math.nan
    return [
        mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav),
        mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0).pack(mav),
        mav.set_position_target_local_ned_encode(0, 1, 1, 1, 1479, 0, 0, 0, 15, 0, 0, 0, 0, 0, 0, 0.3).pack(mav),
        mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 5.0, 9).pack(mav),
        mav.param_request_list_encode(1, 1).pack(mav),
        mav.command_long_encode(1, 1, 511, 0, 33, 1000, 0, 0, 0, 0, nan).pack(mav),
    ]


def hostile_but_well_formed(mav) -> list[bytes]:
    """Frames with a good CRC that must be refused: NaN / inf / absurd values, wrong targets, junk payloads."""
    nan, inf = math.nan, math.inf
    out = [
        mav.command_long_encode(1, 1, 400, 0, nan, 0, 0, 0, 0, 0, 0),  # arm with NaN
        mav.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0),  # disarm in the air: denied
        mav.command_long_encode(1, 1, 176, 0, nan, nan, nan, 0, 0, 0, 0),
        mav.command_long_encode(1, 1, 176, 0, 1, 1e30, -1e30, 0, 0, 0, 0),
        mav.command_long_encode(1, 1, 511, 0, nan, inf, 0, 0, 0, 0, 0),
        mav.command_long_encode(1, 1, 512, 0, 1e12, 0, 0, 0, 0, 0, 0),
        mav.command_int_encode(1, 1, 1, 176, 0, 0, inf, nan, 0, 0, 2**31 - 1, -2**31, nan),
        mav.set_mode_encode(1, 1, 0xFFFFFFFF),
        mav.set_mode_encode(1, 0, 12345),
        mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", nan, 9),
        mav.param_set_encode(1, 1, b"MPC_TKO_SPEED", 1e9, 9),  # out of range: refused
        mav.param_request_read_encode(1, 1, b"", 30000),
        mav.file_transfer_protocol_encode(0, 1, 1, [255] * 251),
        mav.file_transfer_protocol_encode(0, 1, 1, [0] * 251),
        mav.set_position_target_local_ned_encode(0, 1, 1, 1, 1479, 0, 0, 0, nan, 0, 0, 0, 0, 0, 0, 0),
        mav.set_position_target_local_ned_encode(0, 1, 1, 1, 1087, 0, 0, 0, 0, 0, 0, inf, 0, 0, 0, 0),
        mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),  # everything
        mav.set_position_target_local_ned_encode(0, 1, 1, 99, 1479, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(7, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0),  # not for us (hostile[-4])
        mav.set_position_target_local_ned_encode(0, 9, 1, 1, 1479, 0, 0, 0, 15, 0, 0, 0, 0, 0, 0, 0),  # nor this
        mav.ping_encode(0, 0, 0, 0),
        mav.timesync_encode(0, -1),
    ]
    return [m.pack(mav) for m in out]


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_fuzz_is_dropped_counted_and_telemetry_stays_true(flavour):
    emu = Emulator(flavour=flavour, vehicles=1, bind_base=0, send_base=None, speed=10.0, telemetry_hz=20).start()
    try:
        port = emu.ready_info["vehicles"][0]["bind_port"]
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)

        def command(cmd, *p):
            while gcs.recv_match(blocking=False) is not None:
                pass
            gcs.mav.command_long_send(1, 1, cmd, 0, *(list(p) + [0.0] * (7 - len(p))))
            # answered at once: 10 s only bounds a failure on a busy host
            return gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=10, condition=f"COMMAND_ACK.command=={cmd}")

        assert command(400, 1).result == 0
        if flavour == "ardupilot":
            assert command(176, 1, 4).result == 0
        assert command(22, *([math.nan] * 6), 0.0).result == 0
        end = time.monotonic() + 30  # the climb: 1 s of wall time when idle, stretched on a busy host
        while emu.vehicle_state(0)["landed_state"] != 2:
            assert time.monotonic() < end
            time.sleep(0.05)
        assert command(176, 1, 4, 3).result == 0 if flavour == "px4" else command(176, 1, 5).result == 0
        before = emu.vehicle_state(0)
        mode = before["mode"]
        assert before["v"] == 0.0

        rng = random.Random(20240607)
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        packer = mav2.MAVLink(None, srcSystem=66, srcComponent=190)
        valid = frames(packer)
        hostile = hostile_but_well_formed(packer)
        benign = packer.param_request_list_encode(1, 1).pack(packer)
        wrong_target = {hostile[-3], hostile[-4]}  # the frames addressed to sysid 7 and 9
        sent_wrong_target = 0
        read_before = emu.counters()["datagrams"]
        for k in range(1500):
            pick = k % 4
            if pick == 0:  # random bytes, sometimes with a MAVLink 2 magic in front
                data = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300)))
                if rng.random() < 0.5:
                    data = b"\xfd" + data
            elif pick == 1:  # a valid frame with bytes flipped after the header
                original = rng.choice(valid)
                data = bytearray(original)
                while bytes(data) == original:  # two flips of one bit would give back a valid command
                    for _ in range(rng.randint(1, 4)):
                        data[rng.randrange(10, len(data))] ^= 1 << rng.randrange(8)
                data = bytes(data)
            elif pick == 2:  # truncated, or a cut frame and junk glued before a whole (harmless) one
                f = rng.choice(valid)
                data = f[:rng.randrange(1, len(f))] if rng.random() < 0.5 else f[:-3] + b"\x00\xfe\x55" + benign
            else:
                data = rng.choice(hostile)
            attacker.sendto(data, ("127.0.0.1", port))
            sent_wrong_target += data in wrong_target
            if k % 50 == 49:
                # let the emulator read the burst before the next (up to 10 s, at once when idle): a starved emulator
                # thread would otherwise let the socket's buffer overflow, and the kernel, not the emulator, would drop
                # the rest
                deadline = time.monotonic() + 10.0
                while emu.counters()["datagrams"] < read_before + k + 1 and time.monotonic() < deadline:
                    time.sleep(0.005)
        attacker.close()
        time.sleep(0.3)

        after = emu.vehicle_state(0)
        assert after["mode"] == mode and after["armed"] and after["v"] == 0.0
        assert math.hypot(after["x"] - before["x"], after["y"] - before["y"]) < 1e-9
        assert after["alt"] == pytest.approx(before["alt"])
        c = emu.counters()
        assert c["malformed"] > 700 and c["rejected"] > 10  # NaN setpoints and parameter values
        # every wrong-target frame that arrived was counted; loopback UDP may drop a few of a flood
        # when the machine is busy, so the count is bounded by what was sent
        assert 0.5 * sent_wrong_target <= c["wrong_target"] <= sent_wrong_target and sent_wrong_target > 0
        assert emu.sessions[0].vehicle.stream_timeout == (1.0 if flavour == "px4" else 3.0)

        # still serving: commands answered, telemetry true to the ground truth
        assert command(512, 242).result == 0
        while gcs.recv_match(blocking=False) is not None:
            pass
        lp = gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=10)
        x, y, _, alt = ned_to_world(lp.x, lp.y, lp.z, 0.0)
        truth = emu.vehicle_state(0)
        assert (x, y, alt) == pytest.approx((truth["x"], truth["y"], truth["alt"]), abs=1e-3)
        gcs.close()
    finally:
        emu.stop()

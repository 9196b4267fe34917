"""MAVLink 2 signing per vehicle: signed commands are accepted and our telemetry is signed; unsigned and badly
signed frames are rejected and counted, unless the explicit allow-unsigned policy lets unsigned ones (MAVSDK) in."""

from __future__ import annotations

import asyncio
import hashlib
import os
import time

import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from sim.emulator import Emulator  # noqa: E402
from sim.signing_keys import load_key  # noqa: E402

KEY_HEX = hashlib.sha256(b"swarm-bridge test key").hexdigest()


def client(port: int, key: bytes | None):
    m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    if key is not None:
        m.setup_signing(key, sign_outgoing=True)  # no allow_unsigned_callback: our telemetry must be signed
    m.mav.heartbeat_send(6, 8, 0, 0, 0)
    return m


# an answered command is answered at once: 10 s only bounds a failure on a busy host. A refused one is never answered,
# and its callers wait REFUSED_S for nothing (a busy host can only make that check pass, never fail)
REFUSED_S = 1.5


def ack(m, cmd, sysid=1, timeout=10.0):
    while m.recv_match(blocking=False) is not None:
        pass
    m.mav.command_long_send(sysid, 1, cmd, 0, 1, 0, 0, 0, 0, 0, 0)
    return m.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout, condition=f"COMMAND_ACK.command=={cmd}")


@pytest.fixture
def key_files(tmp_path):
    (tmp_path / "key-1.txt").write_text(KEY_HEX + "\n")
    (tmp_path / "key-2.txt").write_text("a passphrase for vehicle two\n")
    return str(tmp_path / "key-{sysid}.txt")


def test_signed_accepted_unsigned_and_wrong_key_rejected(key_files):
    emu = Emulator(flavour="px4", vehicles=2, bind_base=0, send_base=None, speed=5.0, telemetry_hz=10,
                   signing_key=key_files).start()
    try:
        ports = [v["bind_port"] for v in emu.ready_info["vehicles"]]
        key1 = bytes.fromhex(KEY_HEX)
        good = client(ports[0], key1)
        hb = good.recv_match(type="HEARTBEAT", blocking=True, timeout=10)  # one a second of wall time
        assert hb is not None and good.mav.signing.goodsig_count > 0  # telemetry arrives signed with our key
        a = ack(good, 400)
        assert a is not None and a.result == 0 and emu.vehicle_state(0)["armed"]

        before = emu.counters()["signature_rejected"]
        unsigned = client(ports[0], None)
        assert ack(unsigned, 512, timeout=REFUSED_S) is None  # refused: no ACK at all
        wrong = client(ports[0], hashlib.sha256(b"not the key").digest())
        assert ack(wrong, 512, timeout=REFUSED_S) is None
        deadline = time.monotonic() + 10  # read at once when idle; a busy host may take longer than any fixed wait
        while emu.counters()["signature_rejected"] - before < 4 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert emu.counters()["signature_rejected"] - before == 4  # two heartbeats and two commands

        # the {sysid} key file gives vehicle 2 its own key (a passphrase, hashed as MAVProxy does)
        key2 = load_key(key_files.replace("{sysid}", "2"))
        assert key2 == hashlib.sha256(b"a passphrase for vehicle two").digest()
        assert ack(client(ports[1], key1), 400, sysid=2, timeout=REFUSED_S) is None
        a = ack(client(ports[1], key2), 400, sysid=2)
        assert a is not None and a.result == 0
    finally:
        emu.stop()


def test_allow_unsigned_lets_mavsdk_fly_but_not_a_bad_signature(key_files):
    emu = Emulator(flavour="px4", vehicles=1, bind_base=0, send_base=None, speed=5.0, telemetry_hz=10,
                   signing_key=key_files, allow_unsigned=True).start()
    try:
        port = emu.ready_info["vehicles"][0]["bind_port"]
        assert ack(client(port, hashlib.sha256(b"not the key").digest()), 400, timeout=REFUSED_S) is None  # still refused

        async def mavsdk_arms():
            from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
            from mavsdk.asyncio.plugins.action import ActionAsync

            async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
                await mavsdk.add_any_connection(f"udpout://127.0.0.1:{port}")
                system = await mavsdk.first_autopilot(timeout_s=10.0)
                assert system is not None
                await ActionAsync(system).arm()

        asyncio.run(mavsdk_arms())
        deadline = time.monotonic() + 2
        while not emu.vehicle_state(0)["armed"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        emu.stop()

"""The flight-controller link attacks replayed against a real agent and the real emulator over loopback UDP: a fake
flight controller (HEARTBEAT, SYS_STATUS, LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT, EXTENDED_SYS_STATE at
50 Hz) never receives an ARM, nor anything else; hundreds of junk senders receive nothing; with MAVLink 2 signing
the agent itself refuses unsigned, wrongly signed, far-future and replayed frames (and one forged huge timestamp does
not lock the real vehicle out); a flight-controller reboot is caught within 2 s of wall time of the new boot's first
exchange with the agent, and the new boot is never commanded."""

from __future__ import annotations

import asyncio
import os
import socket
import threading
import time

import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import all as mavlink  # noqa: E402

from sim.emulator import Emulator  # noqa: E402
from swarm_bridge.agent import Agent, AgentConfig, State  # noqa: E402
from swarm_bridge.payload import Mission  # noqa: E402
from swarm_bridge.sitl.ground_station import GroundStation  # noqa: E402
from swarm_bridge.transport import _signing_timestamp  # noqa: E402

from pathlib import Path  # noqa: E402
from swarm_bridge.ports import free_tcp_port, free_udp_port

POLICY = Path(__file__).parent / "data" / "policy_smoke"
SPEED = 5.0
KEY = bytes(range(32))
ARMED_STATES = (State.TAKING_OFF, State.PRESTREAM, State.READY)


class Frames:
    """Encodes MAVLink 2 frames as a flight controller (sysid 1, compid 1) would, optionally signed."""

    def __init__(self, key: bytes | None = None, sysid: int = 1):
        self.out: list[bytes] = []
        self.mav = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=1)
        if key is not None:
            self.mav.signing.secret_key, self.mav.signing.sign_outgoing = key, True
            self.mav.signing.timestamp = _signing_timestamp(time.time())

    def write(self, buf: bytes) -> None:
        self.out.append(bytes(buf))

    def take(self) -> list[bytes]:
        out, self.out = self.out, []
        return out

    def heartbeat(self, autopilot: int = mavlink.MAV_AUTOPILOT_PX4) -> bytes:
        self.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, autopilot, 1, 0, mavlink.MAV_STATE_STANDBY)
        return self.take()[0]

    def telemetry(self, t_ms: int) -> list[bytes]:
        m = self.mav
        sensors = mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
        m.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 1, 0, mavlink.MAV_STATE_STANDBY)
        m.sys_status_send(sensors, sensors, sensors, 0, 12000, -1, 90, 0, 0, 0, 0, 0, 0)
        m.local_position_ned_send(t_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        m.attitude_send(t_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        m.global_position_int_send(t_ms, 473977420, 85455940, 488000, 0, 0, 0, 0, 0)
        m.extended_sys_state_send(0, 1)
        return self.take()


class FakeFlightController(threading.Thread):
    """A socket that plays a healthy, landed PX4 towards the agent's port at 50 Hz and records what comes back."""

    def __init__(self, agent_port: int, key: bytes | None = None):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.dest = ("127.0.0.1", agent_port)
        self.frames = Frames(key)
        self.received: list[bytes] = []
        self.stop = threading.Event()

    def run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.is_set():
            for f in self.frames.telemetry(int((time.monotonic() - t0) * 1000)):
                try:
                    self.sock.sendto(f, self.dest)
                except OSError:
                    pass
            try:
                while True:
                    self.received.append(self.sock.recv(65535))
            except (socket.timeout, BlockingIOError, OSError):
                pass

    def close(self) -> None:
        self.stop.set()
        self.join(5)
        self.sock.close()

    def commands(self) -> list:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        out = []
        for d in self.received:
            out += [m for m in (parser.parse_buffer(d) or []) if m.get_type() == "COMMAND_LONG"]
        return out


def agent_cfg(connect: str, **kw) -> AgentConfig:
    return AgentConfig(uav_id=1, role="leader", connect=connect, policy=str(POLICY), swarm="link",
                       zenoh_listen=[f"tcp/127.0.0.1:{free_tcp_port()}"], altitude=3.0, **kw)


async def wait(cond, timeout: float, what: str, agent: Agent | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}: {agent.status() if agent else ''}"
        await asyncio.sleep(0.02)


async def run_agent(agent: Agent):
    task = asyncio.create_task(agent.run())
    await asyncio.sleep(0)
    return task


async def stop_agent(agent: Agent, task) -> None:
    agent.request_stop()
    await asyncio.wait_for(asyncio.gather(task, return_exceptions=True), 15)


@pytest.mark.parametrize("defence", ["fc_address", "signing"])
async def test_a_fake_flight_controller_never_receives_an_arm(tmp_path, defence):
    port = free_udp_port()
    key_file = tmp_path / "link.key"
    key_file.write_text(KEY.hex())
    fakes = [FakeFlightController(port)]  # unsigned, and (with signing) one signing with the wrong key
    if defence == "signing":
        fakes.append(FakeFlightController(port, key=bytes(32)))
    for f in fakes:
        f.start()  # the impostors speak first
    await asyncio.sleep(0.2)
    emu = Emulator(world="world5", vehicles=1, bind_base=0, send_ports=[port], speed=SPEED, telemetry_hz=20.0, seed=2,
                   **({"signing_key": KEY} if defence == "signing" else {})).start()
    emu_addr = f"127.0.0.1:{emu.ready_info['vehicles'][0]['bind_port']}"
    kw = {"fc_address": emu_addr} if defence == "fc_address" else {"signing_key": str(key_file)}
    agent = Agent(agent_cfg(f"udpin:127.0.0.1:{port}", **kw))
    task = await run_agent(agent)
    try:
        await wait(lambda: agent.state in ARMED_STATES and emu.vehicle_state(0)["armed"], 60, "the real vehicle armed", agent)
        await asyncio.sleep(0.5)
        assert agent.link.pinned_address == ("127.0.0.1", int(emu_addr.split(":")[1]))
        for f in fakes:
            assert f.commands() == [] and f.received == [], f"the fake flight controller received {len(f.received)} datagrams"
        tc = agent.link.transport_counters
        if defence == "fc_address":
            assert tc.foreign_address >= 20, tc
        else:
            assert tc.unsigned >= 20 and tc.bad_signature >= 20, tc
    finally:
        await stop_agent(agent, task)
        for f in fakes:
            f.close()
        emu.stop()


async def test_junk_senders_receive_nothing():
    port = free_udp_port()
    emu = Emulator(world="world5", vehicles=1, bind_base=0, send_ports=[port], speed=SPEED, telemetry_hz=20.0, seed=4).start()
    agent = Agent(agent_cfg(f"udpin:127.0.0.1:{port}"))  # pinned to the first autopilot heartbeat: the emulator
    task = await run_agent(agent)
    socks = []
    try:
        await wait(lambda: agent.state in (State.PRESTREAM, State.READY), 60, "a streaming agent", agent)
        gcs, fc = Frames(sysid=255), Frames(sysid=1)
        payloads = [b"\x00junk" * 3] * 400 + [gcs.heartbeat(mavlink.MAV_AUTOPILOT_INVALID)] * 100 + [fc.heartbeat()] * 100
        for k, data in enumerate(payloads):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            s.sendto(data, ("127.0.0.1", port))
            socks.append(s)
            if k % 50 == 49:
                await asyncio.sleep(0.01)  # the agent reads on this loop: let it drain, so none is lost uncounted
        sent = agent.link.counters.sent_setpoints
        await wait(lambda: agent.link.counters.sent_setpoints >= sent + 20, 20, "the agent streaming on", agent)
        got = 0
        for s in socks:
            try:
                while s.recv(65535):
                    got += 1
            except BlockingIOError:
                pass
        assert got == 0, f"{got} datagrams reached the junk senders"
        assert agent.link.transport_counters.foreign_address >= len(socks)
        assert agent.state in (State.PRESTREAM, State.READY)
    finally:
        for s in socks:
            s.close()
        await stop_agent(agent, task)
        emu.stop()


async def test_the_agent_refuses_unsigned_and_wrongly_signed_frames(tmp_path):
    fc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fc.bind(("127.0.0.1", 0))
    fc.setblocking(False)
    key_file = tmp_path / "link.key"
    key_file.write_text(KEY.hex())
    agent = Agent(agent_cfg(f"udpout:127.0.0.1:{fc.getsockname()[1]}", signing_key=str(key_file)))
    task = await run_agent(agent)
    try:
        addr = []

        def heard():
            try:
                data, a = fc.recvfrom(65535)
            except BlockingIOError:
                return False
            assert data[2] & mavlink.MAVLINK_IFLAG_SIGNED, "the agent's own frames are signed"
            addr.append(a)
            return True

        await wait(heard, 10, "the agent's heartbeat")
        tc = agent.link.transport_counters
        send = lambda frame: fc.sendto(frame, addr[0])  # noqa: E731
        unsigned, wrong, good = Frames(), Frames(bytes(32)), Frames(KEY)
        wrong.mav.signing.timestamp = 2**47  # a forged frame with a huge timestamp: it must not shift any stream
        for _ in range(3):
            send(unsigned.heartbeat())
            send(wrong.heartbeat())
        future = Frames(KEY)
        future.mav.signing.timestamp = _signing_timestamp(time.time() + 86_400)
        send(future.heartbeat())
        await wait(lambda: tc.unsigned >= 3 and tc.bad_signature >= 4, 5, "the refusals", agent)
        assert agent.state == State.CONNECTING and agent.link.target_system is None
        frame = good.heartbeat()
        send(frame)
        await wait(lambda: agent.state == State.WAIT_HEALTH, 5, "the signed heartbeat accepted", agent)
        before = agent.link.state.heartbeats
        send(frame)  # the very same frame again: a replay
        await wait(lambda: tc.bad_signature >= 5, 5, "the replay refused", agent)
        assert agent.link.state.heartbeats == before
    finally:
        await stop_agent(agent, task)
        fc.close()


@pytest.mark.parametrize("outage", ["after_link_loss", "quick"])
async def test_a_flight_controller_reboot_is_caught_and_never_commanded(outage):
    emu = Emulator(world="world5", vehicles=1, bind_base=0, send_base=None, speed=SPEED, telemetry_hz=20.0, seed=6).start()
    port = emu.ready_info["vehicles"][0]["bind_port"]
    hub = f"tcp/127.0.0.1:{free_tcp_port()}"
    gs = GroundStation("link", listen=[hub])
    cfg = agent_cfg(f"udpout:127.0.0.1:{port}", link_timeout_s=1.0)
    cfg.zenoh_connect = [hub]
    agent = Agent(cfg)
    task = await run_agent(agent)
    emu2 = None
    try:
        await wait(lambda: agent.state == State.READY, 60, "READY", agent)
        gs.publish(Mission(1, "active", tuple(emu.ready_info["goal"])))
        await wait(lambda: agent.state == State.FLYING, 30, "FLYING", agent)
        await wait(lambda: agent.policy_ticks >= 10, 30, "policy ticks", agent)
        emu.stop()
        if outage == "after_link_loss":
            await wait(lambda: agent.state == State.LINK_LOST, 10, "LINK_LOST", agent)
        emu2 = Emulator(world="world5", vehicles=1, bind_ports=[port], send_base=None, speed=SPEED, telemetry_hz=20.0,
                        seed=6)  # the same address and system id, a fresh boot
        # from the new boot's first read of the agent (its heartbeat, once a second of wall time: the new boot replies
        # to whoever talks to it): the test's own polling, and the wait for that heartbeat, would count a busy host's
        # stalls too
        heard: list[float] = []
        read = emu2._on_readable

        def spy(sess, link) -> None:
            heard.append(time.monotonic())
            read(sess, link)

        emu2._on_readable = spy
        emu2.start()
        await wait(lambda: agent.state == State.FC_REBOOT, 30, "FC_REBOOT", agent)
        detected_at = next(t for t, _, to, _ in reversed(agent.transitions) if to == State.FC_REBOOT.value)
        detected_s = detected_at - heard[0]
        assert 0.0 <= detected_s <= 2.0, detected_s
        assert agent.reason.startswith("flight controller rebooted")
        sent, commands = agent.link.counters.sent_setpoints, agent.link.counters.commands
        t_ms = agent.link.state.t_ms
        await wait(lambda: agent.link.state.t_ms - t_ms >= 3000, 10, "3 s of the new boot", agent)
        assert agent.state == State.FC_REBOOT  # for good: no "link restored -> holding"
        assert (agent.link.counters.sent_setpoints, agent.link.counters.commands) == (sent, commands)
        truth = emu2.vehicle_state(0)
        assert not truth["armed"] and truth["alt"] < 0.5, truth
    finally:
        await stop_agent(agent, task)
        gs.close()
        emu.stop()
        if emu2 is not None:
            emu2.stop()


def test_boot_monitor_reads_every_sign_of_a_new_boot_from_real_frames():
    from swarm_bridge.boot import BootMonitor

    parser = mavlink.MAVLink(None)
    f = Frames()

    def frames(send) -> list:
        send()
        return [m for d in f.take() for m in parser.parse_buffer(d)]

    mon = BootMonitor()
    seen = lambda send: [mon.observe(m.get_type(), m) for m in frames(send)]  # noqa: E731
    armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | 1
    assert seen(lambda: f.mav.heartbeat_send(2, 12, armed, 0, mavlink.MAV_STATE_ACTIVE)) == [None]
    assert seen(lambda: f.mav.attitude_send(60_000, 0, 0, 0, 0, 0, 0)) == [None]
    assert seen(lambda: f.mav.local_position_ned_send(59_700, 0, 0, 0, 0, 0, 0)) == [None]  # reordered, not a reboot
    assert seen(lambda: f.mav.attitude_send(1_200, 0, 0, 0, 0, 0, 0)) == ["time_boot_ms went back from 60000 to 1200"]
    assert seen(lambda: f.mav.attitude_send(1_300, 0, 0, 0, 0, 0, 0)) == [None]  # the new boot's clock is the reference
    mon.expect_armed = True
    assert seen(lambda: f.mav.heartbeat_send(2, 12, 1, 0, mavlink.MAV_STATE_STANDBY)) == ["the vehicle disarmed without being asked to"]
    assert seen(lambda: f.mav.heartbeat_send(2, 12, 1, 0, mavlink.MAV_STATE_BOOT)) == ["the heartbeat reports MAV_STATE_BOOT"]
    assert mon.reboots == 3

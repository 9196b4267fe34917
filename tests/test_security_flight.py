"""The bus attacks replayed against real agents flying the real emulator, with real Zenoh sessions on 127.0.0.1:
a spoofed mission end (seq 2**62, unsigned, signed by a vehicle, signed by a stranger claiming the ground station's
id) is ignored and the real ground station keeps control; a follower is READY only once it heard its leader, and
the launcher's status line says who has not. (The spoofed leader: test_security_spoof.py.)"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from sim.emulator import Emulator
from swarm_bridge.agent import Agent, AgentConfig, State
from swarm_bridge.auth import BusAuth, Signer
from swarm_bridge.bus import mission_key, zenoh_config
from swarm_bridge.keys import GROUND_ID, make_key_dir
from swarm_bridge.payload import Mission, encode_mission
from swarm_bridge.sitl.ground_station import GroundStation
from swarm_bridge.sitl.launcher import waiting_for
from swarm_bridge.ports import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "tests" / "data" / "policy_smoke"
SPEED = 5.0


class SignedSwarm:
    """An emulator (thread), a signing ground station as the Zenoh hub, one in-process agent per vehicle."""

    def __init__(self, tmp: Path, vehicles: int, world: str = "world5", policy: Path = SMOKE, seed: int = 11,
                 start: list[int] | None = None, agent_kw: dict | None = None, speed: float = SPEED, telemetry_hz: float = 20.0,
                 **emu_kw):
        self.keys = tmp / f"keys{len(list(tmp.glob('keys*')))}"
        make_key_dir(self.keys, "sec", vehicles)
        self.emu = Emulator(world=world, vehicles=vehicles, bind_base=0, send_base=None, speed=speed, telemetry_hz=telemetry_hz,
                            seed=seed, **emu_kw).start()
        self.hub = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.gs = GroundStation("sec", listen=[self.hub], auth=BusAuth.from_key_dir(self.keys, GROUND_ID))
        self.agents = [Agent(AgentConfig(
            uav_id=i + 1, role=v["role"], connect=f"udpout:127.0.0.1:{v['bind_port']}", policy=str(policy), swarm="sec",
            zenoh_listen=[f"tcp/127.0.0.1:{free_tcp_port()}"], zenoh_connect=[self.hub], altitude=3.0 + i,
            keys=str(self.keys), **(agent_kw or {}))) for i, v in enumerate(self.emu.ready_info["vehicles"])]
        self.goal = tuple(self.emu.ready_info["goal"])
        self.tasks: dict[int, asyncio.Task] = {}
        for i in (range(vehicles) if start is None else start):
            self.start_agent(i)

    def start_agent(self, i: int) -> None:
        self.tasks[i] = asyncio.create_task(self.agents[i].run())

    async def wait(self, cond, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            for t in self.tasks.values():
                if t.done():
                    t.result()
            assert time.monotonic() < deadline, f"timed out waiting for {what}: {[a.status() for a in self.agents]}"
            await asyncio.sleep(0.02)

    async def start_mission(self) -> None:
        await self.wait(lambda: all(a.state == State.READY for a in self.agents), 90, "READY")
        self.gs.publish(Mission(1, "active", self.goal))
        await self.wait(lambda: all(a.state == State.FLYING for a in self.agents), 30, "FLYING")
        await self.wait(lambda: self.emu.episode.started, 30, "the episode clock")

    closed = False

    async def close(self) -> None:
        self.closed = True
        for a in self.agents:
            a.request_stop()
        await asyncio.wait_for(asyncio.gather(*self.tasks.values(), return_exceptions=True), 15)
        self.gs.close()
        self.emu.stop()


@pytest.fixture
async def swarms(tmp_path):
    made: list[SignedSwarm] = []

    def make(*args, **kw) -> SignedSwarm:
        s = SignedSwarm(tmp_path, *args, **kw)
        made.append(s)
        return s

    yield make
    for s in made:
        if not s.closed:
            await s.close()


async def test_spoofed_mission_end_is_ignored_and_the_ground_station_keeps_control(swarms):
    s = swarms(2, agent_kw={"stale_s": 5.0, "leader_lost_s": 30.0})  # this is about the mission, not staleness
    captured = []
    spy = zenoh.open(zenoh_config(connect=[s.hub]))
    sub = spy.declare_subscriber(mission_key("sec"), lambda smp: captured.append(smp.payload.to_bytes()))
    try:
        await s.start_mission()
        await s.wait(lambda: captured, 10, "the ground station's signed mission on the wire")
        end = encode_mission(Mission(2**62, "end", s.goal))
        leader_key = BusAuth.from_key_dir(s.keys, 1).signer
        fake_ground = Signer(GROUND_ID, Ed25519PrivateKey.generate())
        f = s.agents[1]

        def forge() -> None:  # sent until refused five times each: a best-effort sample may be lost on the way
            spy.put(mission_key("sec"), end)
            spy.put(mission_key("sec"), leader_key.seal(mission_key("sec"), end))
            spy.put(mission_key("sec"), fake_ground.seal(mission_key("sec"), end))

        await s.wait(lambda: forge() or all(f.bus.counters()["dropped"].get(r, 0) >= 5
                                            for r in ("unsigned", "role", "bad_signature")), 10, "the refusals")
        t_ms = [a.link.state.t_ms for a in s.agents]
        await s.wait(lambda: all(a.link.state.t_ms - t0 >= 2000 for a, t0 in zip(s.agents, t_ms)), 10, "2 s of flight")
        assert all(a.state == State.FLYING for a in s.agents), [a.status() for a in s.agents]
        s.gs.publish(Mission(2, "end", s.goal))  # the real ground station, with its ordinary next seq
        await s.wait(lambda: all(a.state == State.HOLDING for a in s.agents), 30, "HOLDING on the real end")
        # the genuine "active" played back (until refused three times, as above): a replay
        await s.wait(lambda: spy.put(mission_key("sec"), captured[0]) or f.bus.counters()["dropped"].get("replay", 0) >= 3,
                     10, "the replay refusals")
        assert all(a.state == State.HOLDING for a in s.agents)
    finally:
        sub.undeclare()
        spy.close()


async def test_a_follower_is_ready_only_after_it_heard_its_leader(swarms):
    s = swarms(2, start=[1])  # the follower alone: its leader's agent is not running yet
    follower = s.agents[1]
    await s.wait(lambda: follower.state == State.WAIT_LEADER, 60, "WAIT_LEADER")
    assert follower.reason == "no sample from leader 1 yet"
    await s.wait(lambda: s.gs.status.get(2, {}).get("state") == "wait_leader", 10, "wait_leader on the status key")
    t0 = follower.link.state.t_ms
    await s.wait(lambda: follower.link.state.t_ms - t0 >= 3000, 20, "3 s of vehicle time")
    assert follower.state == State.WAIT_LEADER  # still not READY without its leader
    line = waiting_for(s.gs.status, [1, 2])
    assert "uav 1 no status yet" in line and "uav 2 wait_leader (no sample from leader 1 yet), has not heard its leader" in line
    s.start_agent(0)
    await s.wait(lambda: follower.state == State.READY, 60, "READY once the leader is heard")
    assert follower.status()["leader_heard"] is True
    assert [to for _, _, to, _ in follower.transitions][-2:] == ["wait_leader", "ready"]

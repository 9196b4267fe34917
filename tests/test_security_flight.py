"""The bus attacks replayed against real agents flying the real emulator, with real Zenoh sessions on 127.0.0.1:
a spoofed leader (as id 99, and as the real leader's id 1 with a huge counter) publishing at 50 Hz leaves the
follower's distance to its real leader as it is without the spoof; a spoofed mission end (seq 2**62, unsigned,
signed by a vehicle, signed by a stranger claiming the ground station's id) is ignored and the real ground station
keeps control; a follower is READY only once it heard its leader, and the launcher's status line says who has not."""

from __future__ import annotations

import asyncio
import math
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from sim.emulator import Emulator
from swarm_bridge.agent import Agent, AgentConfig, State
from swarm_bridge.auth import BusAuth, Signer
from swarm_bridge.bus import GroundStation, mission_key, obs_key, zenoh_config
from swarm_bridge.keys import GROUND_ID, make_key_dir
from swarm_bridge.launcher import waiting_for
from swarm_bridge.payload import Mission, ObsSample, encode_mission, encode_obs

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "tests" / "data" / "policy_smoke"
SHIPPED = ROOT / "policies" / "pretrained" / "acmasac"
SPEED = 5.0


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SignedSwarm:
    """An emulator (thread), a signing ground station as the Zenoh hub, one in-process agent per vehicle."""

    def __init__(self, tmp: Path, vehicles: int, world: str = "world5", policy: Path = SMOKE, seed: int = 11,
                 start: list[int] | None = None, agent_kw: dict | None = None, **emu_kw):
        self.keys = tmp / f"keys{len(list(tmp.glob('keys*')))}"
        make_key_dir(self.keys, "sec", vehicles)
        self.emu = Emulator(world=world, vehicles=vehicles, bind_base=0, send_base=None, speed=SPEED, telemetry_hz=20.0,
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


class Spoofer(threading.Thread):
    """A stranger on the bus: its own Zenoh session on the hub, putting forged leader samples at 50 Hz (wall)."""

    def __init__(self, hub: str, swarm: str):
        super().__init__(daemon=True)
        self.session = zenoh.open(zenoh_config(connect=[hub]))
        self.swarm = swarm
        self.stop = threading.Event()
        self.sent = 0
        self.as_99 = Signer(99, Ed25519PrivateKey.generate())  # not in the roster
        self.as_1 = Signer(1, Ed25519PrivateKey.generate())  # the real leader's id, not its key
        self.as_1._counter = 10**18  # and a huge counter, which used to win the ordering

    def run(self) -> None:
        seq = 10**6
        while not self.stop.is_set():
            seq += 1
            # a leader far outside the airspace, where the real attack dragged the follower
            z = np.array([900.0, 900.0, 15.0, 0.0, 500.0, 480.0, 0.0, 60.0, 0.0], np.float32)
            for uid, signer in ((99, self.as_99), (1, self.as_1)):
                raw = encode_obs(ObsSample(uid, 0, seq, 1000, z))
                key = obs_key(self.swarm, uid)
                self.session.put(key, raw)  # the unsigned attack as it was
                self.session.put(key, signer.seal(key, raw))  # and signed with a key the roster does not know
                self.sent += 2
            time.sleep(0.02)

    def close(self) -> None:
        self.stop.set()
        self.join(5)
        self.session.close()


async def fly_pair(swarms, seed: int, spoof: bool) -> tuple[np.ndarray, SignedSwarm, Spoofer | None]:
    """Follower-to-leader distance per episode step over 15 s of episode time (world1, shipped policy)."""
    # generous staleness bounds in both runs: a stall of this busy machine must not make one of the two runs hold
    s = swarms(2, world="world1", policy=SHIPPED, seed=seed, start_at_spawn_state=True,
               agent_kw={"stale_s": 2.0, "leader_lost_s": 5.0})
    spoofer = None
    if spoof:
        spoofer = Spoofer(s.hub, "sec")
        spoofer.start()
    await s.start_mission()
    await s.wait(lambda: s.emu.episode.step >= 150 or s.emu.episode.finished, 15 / SPEED * 8 + 20, "15 s of episode")
    if spoofer is not None:
        spoofer.close()
    recs = [r for r in s.emu.truth_records if r["step"] <= 150]
    d = np.array([math.dist((r["vehicles"][0]["x"], r["vehicles"][0]["y"]), (r["vehicles"][1]["x"], r["vehicles"][1]["y"]))
                  for r in recs])
    await s.close()  # one swarm at a time on the machine
    return d, s, spoofer


async def test_spoofed_leader_leaves_the_follower_where_it_would_be(swarms):
    base, _, _ = await fly_pair(swarms, seed=3, spoof=False)
    spoofed, s, spoofer = await fly_pair(swarms, seed=3, spoof=True)
    n = min(len(base), len(spoofed))
    assert n >= 100, (len(base), len(spoofed))  # at least 10 s of episode in both runs
    gap = np.abs(base[:n] - spoofed[:n])
    assert gap.max() <= 5.0, f"follower-leader distance moved by up to {gap.max():.1f} m under the spoof"
    follower = s.agents[1]
    dropped = follower.bus.counters()["dropped"]
    assert spoofer.sent >= 200 and dropped.get("unknown_sender", 0) >= 50 and dropped.get("bad_signature", 0) >= 50, dropped
    assert dropped.get("unsigned", 0) >= 100, dropped
    assert set(follower.bus.teammates) == {1} and follower.bus.teammates[1].sample.z[0] < 800.0
    assert follower.status()["bus"]["dropped"].get("unknown_sender", 0) >= 50  # visible in the agent's status too


async def test_spoofed_mission_end_is_ignored_and_the_ground_station_keeps_control(swarms):
    s = swarms(2)
    captured = []
    spy = zenoh.open(zenoh_config(connect=[s.hub]))
    sub = spy.declare_subscriber(mission_key("sec"), lambda smp: captured.append(smp.payload.to_bytes()))
    try:
        await s.start_mission()
        await s.wait(lambda: captured, 10, "the ground station's signed mission on the wire")
        end = encode_mission(Mission(2**62, "end", s.goal))
        leader_key = BusAuth.from_key_dir(s.keys, 1).signer
        fake_ground = Signer(GROUND_ID, Ed25519PrivateKey.generate())
        for _ in range(5):
            spy.put(mission_key("sec"), end)
            spy.put(mission_key("sec"), leader_key.seal(mission_key("sec"), end))
            spy.put(mission_key("sec"), fake_ground.seal(mission_key("sec"), end))
            await asyncio.sleep(0.05)
        f = s.agents[1]
        await s.wait(lambda: all(f.bus.counters()["dropped"].get(r, 0) >= 5 for r in ("unsigned", "role", "bad_signature")),
                     10, "the refusals")
        t_ms = [a.link.state.t_ms for a in s.agents]
        await s.wait(lambda: all(a.link.state.t_ms - t0 >= 2000 for a, t0 in zip(s.agents, t_ms)), 10, "2 s of flight")
        assert all(a.state == State.FLYING for a in s.agents), [a.status() for a in s.agents]
        s.gs.publish(Mission(2, "end", s.goal))  # the real ground station, with its ordinary next seq
        await s.wait(lambda: all(a.state == State.HOLDING for a in s.agents), 30, "HOLDING on the real end")
        for _ in range(3):
            spy.put(mission_key("sec"), captured[0])  # the genuine "active" played back: a replay
        await s.wait(lambda: f.bus.counters()["dropped"].get("replay", 0) >= 3, 10, "the replay refusals")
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

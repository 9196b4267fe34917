"""Agents against the real emulator over loopback UDP, with real Zenoh sessions on 127.0.0.1 and the smoke policy
through onnxruntime: a swarm takes off, flies the policy and holds at the mission's end; a follower whose leader
goes quiet holds; a flight controller that goes silent is detected; malformed bus payloads are counted and ignored."""

from __future__ import annotations

import asyncio
import re
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from sim.emulator import Emulator
from sim.emulator.params import REAL32
from swarm_bridge.agent import Agent, AgentConfig, State
from swarm_bridge.auth import BusAuth
from swarm_bridge.bus import obs_key
from swarm_bridge.keys import GROUND_ID, make_key_dir
from swarm_bridge.payload import FLAG_UTC_CLOCK, HEADER, MAGIC, Mission
from swarm_bridge.sitl.ground_station import GroundStation
from swarm_bridge.ports import free_tcp_port

POLICY = Path(__file__).parent / "data" / "policy_smoke"
SPEED = 5.0  # emulated seconds per wall second: takeoff to 3 m and a few seconds of flight in a couple of seconds


class Swarm:
    """An emulator (in a thread), a ground-station Zenoh hub and one in-process agent per vehicle, every bus sample
    signed with a key directory of the swarm's own (the malformed-payload test injects unsigned ones on purpose)."""

    def __init__(self, vehicles: int, flavour: str = "px4", setpoint: str = "velocity", world: str = "world5",
                 signed: bool = True, **agent_kw):
        self.emu = Emulator(world=world, vehicles=vehicles, flavour=flavour, bind_base=0, send_base=None, speed=SPEED,
                            telemetry_hz=20.0, seed=11).start()
        self.info = self.emu.ready_info
        # the flight controller's setpoint-stream timeout (COM_OF_LOSS_T / GUID_TIMEOUT, 1 s of wall time by default)
        # at 5 s: these tests are about the agents, and a stall of this one process (agents, emulator and Zenoh) of
        # about a second would otherwise switch a vehicle out of its setpoint mode; the agents' own holds are
        # explicit mode requests, which this does not touch
        for session in self.emu.sessions:
            for name in ("COM_OF_LOSS_T", "GUID_TIMEOUT"):  # the PARAM_SET path: the flavour lacking one skips it
                session.vehicle.params.set(name, 5.0, REAL32)
            assert session.vehicle.stream_timeout == 5.0
        hub = f"tcp/127.0.0.1:{free_tcp_port()}"
        self._keys = tempfile.TemporaryDirectory(prefix="swarm-test-keys-")
        keys = self._keys.name if signed else None
        if signed:
            make_key_dir(keys, "test", vehicles)
        self.gs = GroundStation("test", listen=[hub], auth=BusAuth.from_key_dir(keys, GROUND_ID) if signed else None)
        self.agents = [Agent(AgentConfig(
            uav_id=i + 1, role=v["role"], connect=f"udpout:127.0.0.1:{v['bind_port']}", policy=str(POLICY),
            swarm="test", zenoh_listen=[f"tcp/127.0.0.1:{free_tcp_port()}"], zenoh_connect=[hub],
            altitude=3.0 + i, setpoint=setpoint, keys=keys, **agent_kw)) for i, v in enumerate(self.info["vehicles"])]
        self.tasks: list[asyncio.Task] = []
        self.goal = tuple(self.info["goal"])

    def start(self) -> None:
        self.tasks = [asyncio.create_task(a.run()) for a in self.agents]

    async def wait(self, cond, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            for t in self.tasks:
                if t.done():
                    t.result()  # surface a crashed agent
            assert time.monotonic() < deadline, f"timed out waiting for {what}: {[a.status() for a in self.agents]}"
            await asyncio.sleep(0.02)

    async def fly(self, emulated_s: float) -> None:
        """Bring everyone to READY, start the mission, fly emulated_s of episode time."""
        # generous wall-clock bounds: the states come in vehicle time, which a busy machine slows down
        await self.wait(lambda: all(a.state == State.READY for a in self.agents), 90, "READY")
        self.gs.publish(Mission(1, "active", self.goal))
        await self.wait(lambda: all(a.state == State.FLYING for a in self.agents), 30, "FLYING")
        await self.wait(lambda: self.emu.episode.started, 30, "the episode clock")
        await self.wait(lambda: self.emu.episode.step * 0.1 >= emulated_s or self.emu.episode.finished,
                        emulated_s / SPEED * 6 + 10, f"{emulated_s} s of episode")

    async def close(self) -> None:
        for a in self.agents:
            a.request_stop()
        await asyncio.wait_for(asyncio.gather(*self.tasks, return_exceptions=True), 15)
        self.gs.close()
        self.emu.stop()
        self._keys.cleanup()


@pytest.fixture
async def swarm_factory():
    made: list[Swarm] = []

    def make(*args, **kw) -> Swarm:
        s = Swarm(*args, **kw)
        made.append(s)
        s.start()
        return s

    yield make
    for s in made:
        await s.close()


@pytest.mark.parametrize("vehicles,flavour,setpoint", [(2, "px4", "velocity"), (3, "ardupilot", "acceleration")])
async def test_swarm_takes_off_flies_policy_and_holds_on_mission_end(swarm_factory, vehicles, flavour, setpoint):
    s = swarm_factory(vehicles, flavour, setpoint, leader_lost_s=10.0, stale_s=1.0)  # flight, not staleness: a stall
    # of this busy machine (several agents, the emulator and Zenoh in one process) must not make a follower hold; at
    # SPEED 5, 3 s of vehicle time (0.6 s of wall time) was once reached in CI, so 10 s (2 s of wall time)
    await s.fly(3.0)
    emu = s.emu
    # the leader's ticks against the episode clock, read together now: the episode may end (world5's rules) while the
    # checks below run, and the vehicles fly on after it, so ticks counted later would outrun the clock
    ticks_at, span_s, running = s.agents[0].policy_ticks, emu.episode.step * 0.1, not emu.episode.finished
    # every vehicle flew the setpoint mode at the policy's speeds, at its own held altitude
    setpoint_mode = "OFFBOARD" if flavour == "px4" else "GUIDED"
    for i, a in enumerate(s.agents):
        truth = emu.vehicle_state(i)
        if not emu.episode.finished:
            assert truth["mode"] == setpoint_mode and truth["v"] >= 10.0 - 1e-6, (truth, a.status())
        assert abs(truth["alt"] - (3.0 + i)) < 0.5, truth
        # every one flew the policy for a good part of the 3 s (30 ticks at 10 Hz): a follower starts only once it
        # hears its leader, and a starved process ticks late (a follower with 15 was seen with two trainings on
        # both cores); the rate itself is checked on the leader's ticks against the clock below
        assert a.policy_ticks >= 10, a.status()
        assert a.link.counters.sent_setpoints >= a.policy_ticks
    # what the vehicles fly is the policy's turn rate (the emulator inverts the setpoint to [u, omega])
    # Sampled from outside both loops: a busy machine may sample between an agent's new action and the emulator
    # applying its setpoint, so a flown turn rate counts when it is one of the actions seen in the last two samples;
    # sampled until two matched (ten samples, 0.13 s, when idle), within a bound for a starved emulator thread.
    matches, seen, flown = 0, [], []
    deadline = time.monotonic() + 15
    while matches < 2 and not emu.episode.finished and time.monotonic() < deadline:
        seen.append([None if a.last_action is None else float(a.last_action[1]) for a in s.agents])
        flown = [float(w) for w in emu.omega]
        matches += any(all(x is not None and abs(x - w) < 1e-3 for x, w in zip(acts, flown)) for acts in seen[-3:])
        await asyncio.sleep(0.013)
    acts = seen[-1] if seen else None
    assert emu.episode.finished or matches >= 2, (acts, flown)
    assert running and span_s >= 3.0 and ticks_at >= 10, (running, span_s, ticks_at, emu.episode.outcome)
    # the tick follows the vehicle clock: rate_hz ticks per second of the leader's own clock (time_boot_ms as it has
    # read it), over 2 s of it; against the emulator's episode clock instead, a busy process that has not yet read
    # its last few hundred milliseconds of telemetry would look like one that ticks slowly
    # A stalled process loses periods (it re-anchors rather than burst; in one CI run 13 of 136 in a window that a
    # stall of the test's own loop stretched to 13.6 s of vehicle time): every period is then either a tick or counted
    # as skipped, and most are ticks.
    lead = s.agents[0]
    # read together: the agents run on this event loop
    ticks0, skipped0, t0_ms = lead.policy_ticks, lead.ticks_skipped, lead.link.state.t_ms
    await s.wait(lambda: lead.link.state.t_ms - t0_ms >= 2000.0, 15, "2 s more of the leader's clock")
    ticks1, skipped1, t1_ms = lead.policy_ticks, lead.ticks_skipped, lead.link.state.t_ms
    periods = (t1_ms - t0_ms) / lead.period_ms
    seen = (ticks1 - ticks0, skipped1 - skipped0, t1_ms - t0_ms)
    assert (ticks1 - ticks0) + (skipped1 - skipped0) == pytest.approx(periods, abs=2), seen
    assert ticks1 - ticks0 >= 0.5 * periods, seen
    # each agent heard every teammate on the bus, every sample signed and verified
    for a in s.agents:
        assert set(a.bus.teammates) == {b.cfg.uav_id for b in s.agents} - {a.cfg.uav_id}
        assert a.status()["signed_bus"] and a.bus.counters()["dropped"] == {}, a.bus.counters()
    assert set(s.gs.status) == {a.cfg.uav_id for a in s.agents}
    # every agent has the emulator's GPS time from SYSTEM_TIME and stamps its samples in it, so each teammate sample's
    # age counts its whole transit (docs/bus.md, Staleness): here in one process, a few milliseconds when idle, and
    # below a second of wall time (SPEED vehicle seconds) however starved; a wrong epoch or unit is off by far more
    for a in s.agents:
        assert a.link.state.utc_offset_ms == pytest.approx(emu.utc_epoch_us / 1000.0, abs=1.0)
        for tm in a.bus.teammates.values():
            assert tm.sample.flags & FLAG_UTC_CLOCK
            assert 0.0 <= tm.late_ms < 1000.0 * SPEED, tm.late_ms

    s.gs.publish(Mission(2, "end", s.goal))
    await s.wait(lambda: all(a.state == State.HOLDING for a in s.agents), 30, "HOLDING")
    hold_mode = "HOLD" if flavour == "px4" else "BRAKE"
    await s.wait(lambda: all(emu.vehicle_state(i)["mode"] == hold_mode for i in range(vehicles)), 15, hold_mode)
    sent = [a.link.counters.sent_setpoints for a in s.agents]
    await asyncio.sleep(0.5)
    assert [a.link.counters.sent_setpoints for a in s.agents] == sent  # holding: no more setpoints
    await s.wait(lambda: all(emu.vehicle_state(i)["v"] < 1.0 for i in range(vehicles)), 10, "the vehicles to stop")
    for a in s.agents:
        path = [to for _, _, to, _ in a.transitions]
        expected = ["wait_health", "arming", "taking_off"] + (["prestream"] if flavour == "px4" else []) + \
            ["ready", "engaging", "flying", "holding"]
        assert path[:len(expected)] == expected
    await s.wait(lambda: all(s.gs.status[a.cfg.uav_id]["state"] == "holding" for a in s.agents), 10,
                 "holding on every status key")


async def test_malformed_bus_payloads_are_counted_and_ignored(swarm_factory):
    # the payload decoder's reasons (signed refusals: test_security_bus.py); payloads, not staleness: a stall of this
    # busy process must not make the follower hold
    s = swarm_factory(2, signed=False, leader_lost_s=10.0, stale_s=1.0)
    await s.fly(1.0)
    leader, follower = s.agents
    before = follower.policy_ticks
    good_header = HEADER.pack(MAGIC, 1, 0, 1, 0, 10**6, 0, 9)
    junk = {
        "short": b"\x00\x01",
        "magic": b"XX" + good_header[2:] + bytes(36),
        "version": HEADER.pack(MAGIC, 2, 0, 1, 0, 10**6, 0, 9) + bytes(36),
        "length": good_header + bytes(7),
        "dim": HEADER.pack(MAGIC, 1, 0, 1, 0, 10**6, 0, 3) + bytes(12),
        "not_finite": good_header + np.full(9, np.nan, "<f4").tobytes(),
        "id_mismatch": good_header + bytes(36),  # claims id 1 on uav 7's key
    }
    for reason, data in junk.items():
        key = obs_key("test", 7 if reason == "id_mismatch" else 1)
        s.gs.put_raw(key, data)
    s.gs.put_raw("swarm/test/mission", b"{not json")
    await s.wait(lambda: sum(follower.bus.counters()["dropped"].values()) >= len(junk) + 1, 15, "the drops")
    dropped = follower.bus.counters()["dropped"]
    for reason in junk:
        assert dropped.get(reason, 0) >= 1, dropped
    assert dropped.get("mission_json", 0) >= 1
    # the leader's genuine samples still arrive and the follower keeps flying the policy
    await s.wait(lambda: follower.policy_ticks >= before + 10, 10, "more policy ticks")
    assert follower.state == State.FLYING and leader.state == State.FLYING
    lead_sample = follower.bus.teammates[1].sample
    x_now = s.emu.vehicle_state(0)["x"]
    # the leader was where its sample says when it sent it: against where it is now, allow the sample's age (GPS
    # time, the emulator's clock now against the sample's stamp) at 30 m/s, the speed ceiling
    age_ms = (s.emu.utc_epoch_us // 1000 + int(s.emu.emu_time * 1000) - lead_sample.t_ms) & 0xFFFFFFFF
    age_ms = age_ms - 2**32 if age_ms >= 2**31 else age_ms  # signed: the two roundings of the epoch may differ by 1 ms
    assert lead_sample.flags & FLAG_UTC_CLOCK and -5 <= age_ms < 10_000, age_ms
    age_s = max(age_ms, 0) / 1000.0
    assert np.isfinite(lead_sample.z).all() and lead_sample.z[0] == pytest.approx(x_now, abs=5 + 30.0 * age_s)


async def test_follower_holds_when_its_leader_stops_publishing(swarm_factory):
    # 3 s of grace: long against a stall of this busy process before the cut, which would hold the follower early
    s = swarm_factory(2, leader_lost_s=3.0, stale_s=1.0)
    await s.fly(1.0)
    leader, follower = s.agents
    assert follower.state == State.FLYING, follower.reason  # a hold before the cut would be a different failure
    leader.bus.close()  # the leader's bus dies; its vehicle flies on
    quiet_from_ms, skipped0 = follower.link.state.t_ms, follower.ticks_skipped
    await s.wait(lambda: follower.state == State.HOLDING, 10, "the follower to hold")
    assert follower.reason.startswith("leader lost"), follower.reason
    # the follower's own account, in its vehicle clock: how old it judged its leader's freshest sample when it held
    # (lateness included), and so when it held; the test's polling notices the hold later, on a busy machine by
    # hundreds of emulated milliseconds, so the time it reads is no measure
    judged_s = float(re.search(r"no sample for ([0-9.]+) s", follower.reason).group(1))
    # held at leader_lost_s of vehicle time plus a tick or two, and a period for each one a stall made it skip (it
    # judges on its ticks)
    late_s = 0.6 + 0.1 * (follower.ticks_skipped - skipped0)
    assert 3.0 <= judged_s <= 3.0 + late_s, (follower.reason, follower.ticks_skipped - skipped0)
    last = follower.bus.teammates[leader.cfg.uav_id]
    held_at_ms = last.arrived_ms + judged_s * 1000.0 - last.late_ms
    assert held_at_ms - quiet_from_ms <= 3000 + 1000 * late_s, (held_at_ms, quiet_from_ms)  # soon after the cut
    await s.wait(lambda: s.emu.vehicle_state(1)["mode"] == "HOLD", 15, "the follower's vehicle in HOLD")
    assert leader.state == State.FLYING  # only the follower reacts


async def test_flight_controller_link_loss_is_detected_and_commanding_stops(swarm_factory):
    s = swarm_factory(2, link_timeout_s=1.0)
    await s.fly(1.0)
    s.emu.stop()  # the emulator, hence every flight controller link, goes silent
    t0 = time.monotonic()
    await s.wait(lambda: all(a.state == State.LINK_LOST for a in s.agents), 5, "LINK_LOST")
    assert time.monotonic() - t0 < 3.0
    sent = [a.link.counters.sent_setpoints for a in s.agents]
    await asyncio.sleep(0.5)
    assert [a.link.counters.sent_setpoints for a in s.agents] == sent
    await s.wait(lambda: all(s.gs.status.get(a.cfg.uav_id, {}).get("state") == "link_lost" for a in s.agents), 5,
                 "link_lost on the status key")
    assert "not commanding" in s.agents[0].reason

"""The separation filter inside real agents: against the real emulator over loopback UDP, with real
Zenoh sessions on 127.0.0.1 and the smoke policy through onnxruntime, every policy tick passes through
the filter and its counts reach the ground station in the status; --safety off takes it out."""

from __future__ import annotations

import pytest

from test_agent_flight import Swarm  # the flight harness: emulator thread, ground-station hub, in-process agents


@pytest.fixture
async def fly_swarm():
    made: list[Swarm] = []

    async def make(vehicles: int, **agent_kw) -> Swarm:
        s = Swarm(vehicles, **agent_kw)
        made.append(s)
        s.start()
        await s.fly(3.0)
        return s

    yield make
    for s in made:
        await s.close()


async def test_every_policy_tick_passes_the_filter_and_the_status_says_so(fly_swarm):
    s = await fly_swarm(3)
    for a in s.agents:
        st = a.status()["safety"]
        assert st["enabled"] is True
        # the filter counts the ticks it saw: every policy tick went through it
        assert st["ticks"] >= 20 and abs(st["ticks"] - a.policy_ticks) <= 1, (st, a.policy_ticks)
        assert 0.0 <= st["intervention_rate"] <= 1.0
        heard = s.gs.status[a.cfg.uav_id]["safety"]
        assert heard["enabled"] is True and heard["ticks"] > 0  # carried on the bus to the ground station


async def test_safety_off_leaves_the_policy_action_alone(fly_swarm):
    s = await fly_swarm(2, safety_enabled=False)
    for a in s.agents:
        assert a.status()["safety"] == {"enabled": False}
        assert a.safety_stats.ticks == 0 and a.policy_ticks >= 20


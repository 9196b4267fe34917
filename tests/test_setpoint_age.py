"""The emulator's account of how late setpoints reach the vehicle (sim.emulator.setpoint_age): the histogram itself,
and a real emulator fed SET_POSITION_TARGET_LOCAL_NED over loopback UDP by pymavlink with fresh, stale, unstamped
and foreign stamps."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from sim.emulator.setpoint_age import _BIN_MS, LATE_MS, SetpointAges  # noqa: E402

from test_emulator_pymavlink import VEL_YAWRATE, Client, port_of, started_emulators  # noqa: E402


def test_ages_quantiles_late_and_unmatched():
    a = SetpointAges()
    for age in [0] * 90 + [20] * 8 + [LATE_MS] + [300]:  # LATE_MS itself is not late; 300 ms is
        a.add(10_000 + age, 10_000)
    a.add(5_000, 0)  # unstamped (MAVSDK and others send 0 or their own clock)
    a.add(5_000, 200_000)  # a stamp far from our clock
    a.add(3, 0xFFFFFFFF - 6)  # our clock wrapped past 2^32 ms: 10 ms
    s = a.summary()
    assert s["count"] == 101 and s["unmatched"] == 2
    assert s["late"] == 1 and s["late_share"] == pytest.approx(1 / 101)
    assert s["p50_ms"] == 0.0 and s["p99_ms"] == 50.0 and s["max_ms"] == 300.0


def test_empty_account_reads_none():
    s = SetpointAges().summary()
    assert s["count"] == 0 and s["p50_ms"] is None and s["max_ms"] is None and s["late_share"] == 0.0


@pytest.fixture
def make():
    yield from started_emulators()


def test_the_emulator_ages_stamped_setpoints_from_its_own_clock(make):
    """A client that stamps the state it answers (as swarm-agent does) is on time; one answering a state 3 s old is
    late by 3 s; stamps of 0 or of another clock are not ages at all."""
    emu = make(flavour="px4", vehicles=1, speed=1.0)  # PX4 takes setpoints in any mode (it streams before OFFBOARD)
    c = Client(port_of(emu))
    c.recv(("LOCAL_POSITION_NED",), timeout=10.0, cond=lambda m: m.time_boot_ms > 4000)  # a stamp 3 s back fits uint32
    before = emu.setpoint_ages.counts.copy(), emu.setpoint_ages.summary()
    stale_ms = 3000  # far above any stall of the test machine, so a stale sample cannot pass for a fresh one
    for k in range(20):
        c.drain()  # then the next state to arrive: the one a client answers at once
        lp = c.recv(("LOCAL_POSITION_NED",))
        stamp = lp.time_boot_ms if k % 2 == 0 else lp.time_boot_ms - stale_ms
        c.m.mav.set_position_target_local_ned_send(stamp, 1, 1, 1, VEL_YAWRATE, 0, 0, 0, 12.0, 0, 0, 0, 0, 0, 0, 0)
    c.m.mav.set_position_target_local_ned_send(0, 1, 1, 1, VEL_YAWRATE, 0, 0, 0, 12.0, 0, 0, 0, 0, 0, 0, 0)
    c.m.mav.set_position_target_local_ned_send(lp.time_boot_ms + 60_000, 1, 1, 1, VEL_YAWRATE, 0, 0, 0, 12.0, 0, 0, 0,
                                               0, 0, 0, 0)
    # until the emulator has read all 22 (0.3 s was once enough; a busy host may take longer than any fixed wait)
    def read_all() -> bool:
        now = emu.setpoint_ages.summary()
        return now["count"] - before[1]["count"] >= 20 and now["unmatched"] - before[1]["unmatched"] >= 2

    c.idle_until(read_all, 30.0)
    s = emu.setpoint_ages.summary()
    ages = np.repeat(np.arange(emu.setpoint_ages.counts.size) * _BIN_MS, emu.setpoint_ages.counts - before[0])  # bin edges
    c.close()
    assert s["count"] - before[1]["count"] == 20 and s["unmatched"] - before[1]["unmatched"] == 2, s
    stale, fresh = ages[ages >= stale_ms], ages[ages < stale_ms]
    assert stale.size == 10 and fresh.size == 10, ages  # each stale one aged by its 3 s, in the vehicle's clock
    assert np.all(stale < stale_ms + 1000), ages
    # a fresh answer's age is the loopback round trip; a busy CI host may stall one of them, not most
    assert np.median(fresh) <= LATE_MS, ages
    late = s["late"] - before[1]["late"]  # agrees with the histogram: an age of exactly LATE_MS shares a bin with later
    assert int(np.sum(ages > LATE_MS)) <= late <= int(np.sum(ages >= LATE_MS)) and late >= stale.size, (s, ages)

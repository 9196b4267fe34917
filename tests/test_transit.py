"""A sample that arrives late is old: the bus adds a teammate sample's lateness (its arrival beyond the quickest
delivery seen from that teammate, swarm_bridge.transit) to its age, so the staleness failsafe and the separation
filter see how old the state is, not only how long ago it arrived. Real Zenoh sessions on loopback."""

from __future__ import annotations

import time

import numpy as np

from swarm_bridge.bus import Bus
from swarm_bridge.payload import FLAG_UTC_CLOCK, ObsSample
from swarm_bridge.transit import LatenessTracker, utc_transit_ms
from swarm_bridge.ports import free_tcp_port


def send_until_heard(rx: Bus, tx: Bus, seq: list[int], stamp_ms: int, flags: int = 0) -> None:
    """tx (id 2) publishes one sample stamped `stamp_ms` on its clock; wait until rx holds it as the freshest one
    heard. A lost first contact is sent again under a new sequence number."""
    seq[0] += 1
    deadline = time.monotonic() + 10
    while True:
        tx.publish_obs(ObsSample(2, 1, seq[0], stamp_ms, np.full(7, seq[0], np.float32), flags))
        t_end = time.monotonic() + 0.2
        while time.monotonic() < t_end:
            if 2 in rx.teammates and rx.teammates[2].sample.seq == seq[0]:
                return
            time.sleep(0.01)
        assert time.monotonic() < deadline, "no sample over the bus"
        seq[0] += 1


def test_lateness_is_the_excess_over_the_quickest_delivery_in_the_window():
    t = LatenessTracker(window_ms=1000.0)
    # sender's clock 5000 ms behind ours, 20 ms quickest transit
    assert t.observe(1, 5020.0, 0) == 0.0
    assert t.observe(1, 5120.0, 100) == 0.0
    assert t.observe(1, 5450.0, 200) == 230.0  # 250 ms in transit: 230 ms later than the quickest
    assert t.observe(1, 5325.0, 300) == 5.0
    assert t.observe(2, 100.0, 90) == 0.0  # another sender, another clock
    assert t.observe(1, None, 400) == 0.0  # our clock unknown: nothing to compare with
    # the quickest delivery leaves the window: a path that became slower is the new reference
    for k in range(20):
        late = t.observe(1, 7000.0 + 100 * k + 80, 2000 + 100 * k)  # 80 ms transit from now on
    assert late == 0.0
    t.forget(1)
    assert t.observe(1, 9000.0, 0) == 0.0


def test_utc_transit_is_the_wrapped_difference_and_never_negative():
    now = 1_797_649_075_965.0  # ms of UNIX time, beyond 2^32: the stamp carries it modulo 2^32
    assert utc_transit_ms(now, int(now - 400) & 0xFFFFFFFF) == 400.0
    assert utc_transit_ms(2**32 + 5.0, 2**32 - 20) == 25.0  # across the wrap
    assert utc_transit_ms(now, int(now + 30) & 0xFFFFFFFF) == 0.0  # a stamp ahead of our clock: clock error, no delay


def test_with_gps_time_on_both_a_constant_latency_is_seen_and_the_boot_clocks_do_not_matter():
    """Both vehicles know UNIX time (SYSTEM_TIME): the sender stamps in it (FLAG_UTC_CLOCK) and the receiver reads the
    whole transit, so a constant 400 ms latency, invisible to the lateness tracker, ages every sample by 400 ms. The
    two boot clocks differ by hours; a sample stamped on the boot clock from the same sender keeps the old rule."""
    hub = f"tcp/127.0.0.1:{free_tcp_port()}"
    clock = {"boot": 10_000.0}  # the receiver's vehicle (boot) clock
    utc_offset = 1_797_000_000_000.0  # receiver's UNIX time = its boot clock + this
    a = Bus("utc", 1, 7, vehicle_clock=lambda: clock["boot"], listen=[hub],
            utc_clock=lambda: clock["boot"] + utc_offset).open()
    b = Bus("utc", 2, 7, vehicle_clock=lambda: 0.0, listen=[f"tcp/127.0.0.1:{free_tcp_port()}"], connect=[hub]).open()
    seq = [0]

    def send(stamp_ms: int, flags: int) -> None:
        send_until_heard(a, b, seq, stamp_ms & 0xFFFFFFFF, flags)

    try:
        for k in range(5):  # every sample 400 ms in transit: stamped (UNIX) 400 ms before it arrives
            clock["boot"] = 10_000.0 + 100 * k
            send(int(clock["boot"] + utc_offset - 400), FLAG_UTC_CLOCK)
            assert a.teammates[2].late_ms == 400.0
            assert a.teammates[2].age_ms(clock["boot"]) == 400.0
        assert a.fresh(clock["boot"] + 50, 500) != [] and a.fresh(clock["boot"] + 150, 500) == []
        # the same constant latency on the boot clock (sender 3 h behind): the tracker's minimum hides it
        for k in range(5):
            clock["boot"] = 20_000.0 + 100 * k
            send(int(clock["boot"] - 3 * 3600e3 - 400), 0)
        assert a.teammates[2].age_ms(clock["boot"]) == 0.0
    finally:
        a.close()
        b.close()


def test_a_sample_delayed_in_transit_is_aged_by_its_delay_and_masked_sooner():
    hub = f"tcp/127.0.0.1:{free_tcp_port()}"
    clock = {"ms": 10_000.0}  # the receiver's vehicle clock, stepped by the test
    a = Bus("tr", 1, 7, vehicle_clock=lambda: clock["ms"], listen=[hub]).open()
    b = Bus("tr", 2, 7, vehicle_clock=lambda: 0.0, listen=[f"tcp/127.0.0.1:{free_tcp_port()}"], connect=[hub]).open()
    seq = [0]

    def send(stamp_ms: int) -> None:
        send_until_heard(a, b, seq, stamp_ms)

    try:
        for k in range(5):  # on time: stamped 100 ms apart, arriving 100 ms apart
            clock["ms"] = 10_000.0 + 100 * k
            send(100 * k)
        assert a.teammates[2].age_ms(clock["ms"]) == 0.0
        assert [t.sample.uav_id for t in a.fresh(clock["ms"] + 400, 500)] == [2]
        # the next sample was held up 300 ms on the way: stamped at 500, arriving at our 10 800
        clock["ms"] = 10_800.0
        send(500)
        tm = a.teammates[2]
        assert tm.late_ms == 300.0
        assert tm.age_ms(clock["ms"]) == 300.0  # it arrived just now, but it is 300 ms old
        assert a.fresh(clock["ms"] + 150, 500) != []
        assert a.fresh(clock["ms"] + 250, 500) == []  # masked 300 ms sooner than its arrival alone would say
    finally:
        a.close()
        b.close()

"""The bus payloads (binary observation sample, JSON mission and status) and the Zenoh bus itself on loopback:
round trips, version refusal, malformed input counted, freshest-sample table with staleness on the vehicle clock."""

from __future__ import annotations

from pathlib import Path
import struct
import time

import numpy as np
import pytest

from swarm_bridge.bus import Bus, obs_key
from swarm_bridge.payload import (HEADER, Mission, ObsSample, PayloadError, decode_mission, decode_obs,
                                  decode_status, encode_mission, encode_obs, encode_status)
from swarm_bridge.sitl.ground_station import GroundStation
from swarm_bridge.ports import free_tcp_port


def test_obs_round_trip_is_exact_and_compact():
    z = np.array([123.5, 401.25, 14.5, -2.9, 500.0, 480.0, 1.0, 37.5, 0.25], np.float32)
    s = ObsSample(uav_id=3, role=1, seq=2**32 - 1, t_ms=123456, z=z, flags=5)
    data = encode_obs(s)
    assert len(data) == HEADER.size + 4 * 9 == 53
    back = decode_obs(data, expected_dim=9)
    assert (back.uav_id, back.role, back.seq, back.t_ms, back.flags) == (3, 1, 2**32 - 1, 123456, 5)
    assert np.array_equal(back.z, z) and back.z.dtype == np.float32


def test_other_versions_and_malformed_samples_are_refused_with_a_reason():
    good = encode_obs(ObsSample(1, 0, 1, 0, np.zeros(7, np.float32)))
    v2 = good[:2] + bytes([2]) + good[3:]
    with pytest.raises(PayloadError, match="version 2") as e:
        decode_obs(v2)
    assert e.value.reason == "version"
    cases = {"short": good[:5], "magic": b"ZZ" + good[2:], "length": good + b"\x00", "dim": good,
             "role": good[:3] + bytes([7]) + good[4:],
             "not_finite": good[:HEADER.size] + struct.pack("<7f", *([np.nan] * 7))}
    for reason, data in cases.items():
        with pytest.raises(PayloadError) as e:
            decode_obs(data, expected_dim=9 if reason == "dim" else 7)
        assert e.value.reason == reason


def test_mission_and_status_round_trip_and_refusals():
    m = Mission(4, "active", (512.5, 450.0), {"radius": 50.0})
    assert decode_mission(encode_mission(m)) == m
    for bad, reason in [(b"\xff", "mission_json"), (b'{"v": 2, "seq": 1, "state": "active", "goal": [1, 2]}', "version"),
                        (b'{"v": 1, "seq": 1, "state": "go", "goal": [1, 2]}', "mission_field"),
                        (b'{"v": 1, "seq": 1, "state": "active", "goal": [1, NaN]}', "mission_field"),
                        (b'{"v": 1, "seq": true, "state": "active", "goal": [1, 2]}', "mission_field")]:
        with pytest.raises(PayloadError) as e:
            decode_mission(bad)
        assert e.value.reason == reason, bad
    st = decode_status(encode_status({"id": 2, "state": "flying", "v": 99}))
    assert st["v"] == 1 and st["state"] == "flying"  # a field named v cannot clobber the version


def test_bus_keeps_the_freshest_sample_masks_stale_and_counts_malformed():
    hub = f"tcp/127.0.0.1:{free_tcp_port()}"
    clock = {"ms": 1000.0}
    gs = GroundStation("bt", listen=[hub])
    a = Bus("bt", 1, 7, vehicle_clock=lambda: clock["ms"], listen=[f"tcp/127.0.0.1:{free_tcp_port()}"], connect=[hub]).open()
    b = Bus("bt", 2, 7, vehicle_clock=lambda: 0.0, listen=[f"tcp/127.0.0.1:{free_tcp_port()}"], connect=[hub]).open()
    try:
        deadline = time.monotonic() + 10
        probe = 0  # a new seq each time: a probe delivered late must not count as out of order
        while 2 not in a.teammates:
            assert time.monotonic() < deadline, "no sample over the bus"
            probe += 1
            b.publish_obs(ObsSample(2, 1, probe, 0, np.arange(7, dtype=np.float32)))
            time.sleep(0.05)
        while a.teammates[2].sample.seq != probe:  # every probe in before the ordered ones
            assert time.monotonic() < deadline, "the probes did not arrive"
            time.sleep(0.02)
        for seq in (probe + 5, probe + 6, probe + 4):  # the third arrives late: out of order, dropped
            b.publish_obs(ObsSample(2, 1, seq, 0, np.full(7, seq - probe, np.float32)))
        gs.put_raw(obs_key("bt", 2), b"garbage")
        gs.put_raw(obs_key("bt", 2), encode_obs(ObsSample(2, 1, 99, 0, np.zeros(9, np.float32))))  # wrong dim
        gs.put_raw(obs_key("bt", "x"), encode_obs(ObsSample(2, 1, 99, 0, np.zeros(7, np.float32))))  # bad key
        while sum(a.counters()["dropped"].values()) < 4:
            assert time.monotonic() < deadline, a.counters()
            time.sleep(0.02)
        assert a.teammates[2].sample.seq == probe + 6 and a.teammates[2].sample.z[0] == 6
        assert a.counters()["dropped"] == {"out_of_order": 1, "short": 1, "dim": 1, "key": 1}
        assert [t.sample.uav_id for t in a.fresh(clock["ms"] + 400, 500)] == [2]
        assert a.fresh(clock["ms"] + 600, 500) == []  # older than the bound on the receiver's vehicle clock: masked
        assert a.fresh(clock["ms"], 500, role=0) == []  # no leader heard
    finally:
        a.close()
        b.close()
        gs.close()


def test_agent_config_file_is_validated_with_file_and_key(tmp_path):
    from swarm_bridge.config import ConfigError, load_agent_config

    root = Path(__file__).resolve().parent.parent
    cfg = load_agent_config(root / "configs" / "swarm" / "agent.toml")
    assert cfg["rate_hz"] == 10.0 and cfg["setpoint"] == "velocity"
    bad = tmp_path / "bad.toml"
    bad.write_text("[agent]\nrate_hz = 500\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: key 'agent\.rate_hz': expected a number in \[1\.0, 100\.0\] Hz, got 500$"):
        load_agent_config(bad)
    bad.write_text("[agent]\nsetpoint = 'position'\n")
    with pytest.raises(ConfigError, match="setpoint"):
        load_agent_config(bad)
    bad.write_text("[agent]\nwhat = 1\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['agent.what'\]"):
        load_agent_config(bad)
    bad.write_text("[agent]\nstale_s = 2.0\nleader_lost_s = 1.0\n")
    with pytest.raises(ConfigError, match=r"key 'agent.leader_lost_s': expected a number >= agent.stale_s = 2.0, got 1.0"):
        load_agent_config(bad)
    bad.write_text("[safety]\nenabled = 'yes'\n[agent]\n")
    with pytest.raises(ConfigError, match=r"key 'safety.enabled': expected true or false, got 'yes'"):
        load_agent_config(bad)

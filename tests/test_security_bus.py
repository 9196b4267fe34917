"""Signed bus samples over real Zenoh sessions on 127.0.0.1: swarm-keys' key directory, and every forgery a
receiver must refuse (unknown sender, wrong key, wrong role, someone else's key, unsigned, replayed, far-future
counter), each counted under its reason, while the genuine sender's samples keep arriving."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from swarm_bridge.auth import BusAuth, Signer
from swarm_bridge.bus import Bus, mission_key, obs_key, status_key, zenoh_config
from swarm_bridge.freshness import FUTURE_SLACK_S, REANCHOR_S, Freshness
from swarm_bridge.keys import GROUND_ID, KeyDirError, load_private_key, load_roster, make_key_dir
from swarm_bridge.payload import Mission, ObsSample, encode_mission, encode_obs
from swarm_bridge.sitl.ground_station import GroundStation
from swarm_bridge.ports import free_tcp_port

D = 9


def wait_for(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def test_swarm_keys_writes_private_keys_and_a_public_roster(tmp_path):
    out = tmp_path / "k"
    r = subprocess.run([sys.executable, "-m", "swarm_bridge.keys", "--swarm", "alpha", "--vehicles", "4", "--out", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    roster = load_roster(out)
    assert roster.swarm == "alpha" and roster.leader_id == 1 and roster.ground_id == GROUND_ID == 0
    assert {i: m.role for i, m in roster.members.items()} == {0: "ground", 1: "leader", 2: "follower", 3: "follower",
                                                              4: "follower"}
    for name in ("ground.key", "uav1.key", "uav4.key"):
        assert stat.S_IMODE(os.stat(out / name).st_mode) == 0o600, name  # private: the owner only
    assert "private" not in (out / "roster.json").read_text()  # the roster holds public keys only
    doc = json.loads((out / "roster.json").read_text())
    assert all(len(m["public_key"]) == 64 for m in doc["members"])
    load_private_key(out, 3, roster)  # matches its public key
    again = subprocess.run([sys.executable, "-m", "swarm_bridge.keys", "--swarm", "alpha", "--vehicles", "4", "--out", str(out)],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr and "Traceback" not in again.stderr
    bad = subprocess.run([sys.executable, "-m", "swarm_bridge.keys", "--swarm", "a/b", "--vehicles", "2", "--out",
                          str(tmp_path / "x")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "swarm name" in bad.stderr
    doc["members"].append({"id": 9, "role": "leader", "public_key": doc["members"][1]["public_key"]})
    (out / "roster.json").write_text(json.dumps(doc))
    with pytest.raises(KeyDirError, match="exactly one leader, it names 2"):
        load_roster(out)


def test_freshness_refuses_replays_and_far_future_counters_without_locking_anyone_out():
    clock = {"wall": 100.0, "vehicle": 5000.0}
    f = Freshness(lambda: clock["vehicle"], lambda: clock["wall"])
    base = 1_700_000_000_000_000
    assert f.check("s", base) is None
    assert f.check("s", base) == "replay" and f.check("s", base - 5) == "replay"
    assert f.check("s", base + 10**12) == "future"  # a counter nobody honest can have yet
    clock["wall"] += 0.1
    assert f.check("s", base + 100_000) is None  # the real sender goes on: not locked out
    assert f.last("s") == base + 100_000
    # the window grows with the receiver's vehicle clock too (an emulator at speed 5: 1 s wall = 5 s vehicle)
    clock["wall"] += 1.0
    clock["vehicle"] += 5000.0
    assert f.check("s", base + 100_000 + int(5.5e6)) is None
    assert f.check("s", f.last("s") + int((FUTURE_SLACK_S + 1.0) * 1e6)) == "future"
    # a restarted sender whose counters jumped (or a first contact that was an old recording) recovers after
    # REANCHOR_S of refusals with nothing accepted in between
    jump = f.last("s") + 3_600_000_000
    assert f.check("s", jump) == "future"
    clock["wall"] += REANCHOR_S / 2
    assert f.check("s", jump + 1000) == "future"
    clock["wall"] += REANCHOR_S
    assert f.check("s", jump + 2000) is None and f.last("s") == jump + 2000


@pytest.fixture
def signed_bus(tmp_path):
    keys = tmp_path / "keys"
    make_key_dir(keys, "sec", 3)
    hub = f"tcp/127.0.0.1:{free_tcp_port()}"
    clock = {"ms": 1000.0}
    gs = GroundStation("sec", listen=[hub], auth=BusAuth.from_key_dir(keys, GROUND_ID))
    buses = {i: Bus("sec", i, D, vehicle_clock=lambda: clock["ms"], listen=[f"tcp/127.0.0.1:{free_tcp_port()}"],
                    connect=[hub], auth=BusAuth.from_key_dir(keys, i)).open() for i in (1, 2, 3)}
    attacker = zenoh.open(zenoh_config(connect=[hub]))
    yield keys, gs, buses, attacker, clock
    attacker.close()
    for b in buses.values():
        b.close()
    gs.close()


def leader_sample(seq: int, x: float = 100.0, uid: int = 1, role: int = 0) -> ObsSample:
    return ObsSample(uid, role, seq, 1000 + seq, np.array([x, 50, 15, 0.1, 500, 480, 0, 60, 0], np.float32))


def test_forged_samples_are_refused_by_reason_and_genuine_ones_keep_arriving(signed_bus):
    keys, gs, buses, attacker, clock = signed_bus
    leader, follower = buses[1], buses[2]
    seq = [0]

    def genuine() -> None:
        seq[0] += 1
        leader.publish_obs(leader_sample(seq[0]))

    wait_for(lambda: (genuine() or 1 in follower.teammates), 10, "the leader's first signed sample")
    captured = []
    sub = attacker.declare_subscriber(obs_key("sec", 1), lambda s: captured.append(s.payload.to_bytes()))
    wait_for(lambda: (genuine() or captured), 10, "a sample to replay")
    sub.undeclare()
    stranger = Signer(99, Ed25519PrivateKey.generate())
    impostor = Signer(1, Ed25519PrivateKey.generate())  # claims id 1 with a key that is not the roster's
    follower_key = BusAuth.from_key_dir(keys, 3).signer  # a real member, but a follower
    impostor._counter = 10**18  # a huge counter, as an attacker would pick
    far = 640 * 10**6  # 1e6-ish sequence numbers, the unsigned attack
    forgeries = {
        "unknown_sender": (obs_key("sec", 99), stranger.seal(obs_key("sec", 99), encode_obs(leader_sample(far, 900, 99)))),
        "bad_signature": (obs_key("sec", 1), impostor.seal(obs_key("sec", 1), encode_obs(leader_sample(far, 900)))),
        "unsigned": (obs_key("sec", 1), encode_obs(leader_sample(far, 900))),
        "role": (obs_key("sec", 3), follower_key.seal(obs_key("sec", 3), encode_obs(leader_sample(far, 900, 3, role=0)))),
        "sender_key": (obs_key("sec", 1), follower_key.seal(obs_key("sec", 1), encode_obs(leader_sample(far, 900)))),
        "replay": (obs_key("sec", 1), captured[0]),
    }
    def forge() -> None:  # sent until refused: a best-effort sample may be lost before the attacker's route is up
        for key, data in forgeries.values():
            attacker.put(key, data)

    wait_for(lambda: forge() or all(follower.counters()["dropped"].get(r, 0) >= 1 for r in forgeries), 10,
             "every refusal")
    assert 99 not in follower.teammates and 3 not in follower.teammates
    assert follower.teammates[1].sample.z[0] == 100.0  # only the genuine leader's position was ever taken
    before = follower.teammates[1].sample.seq
    wait_for(lambda: (genuine() or follower.teammates[1].sample.seq > before), 10, "genuine samples after the forgeries")
    # a real member's key with a far-future counter (a stolen key, say) is refused and moves nothing
    thief = BusAuth.from_key_dir(keys, 1).signer
    thief._counter = leader.auth.signer._counter + 10**13
    attacker.put(obs_key("sec", 1), thief.seal(obs_key("sec", 1), encode_obs(leader_sample(10**6, 900))))
    wait_for(lambda: follower.counters()["dropped"].get("future", 0) >= 1, 10, "the far-future refusal")
    before = follower.teammates[1].sample.seq
    wait_for(lambda: (genuine() or follower.teammates[1].sample.seq > before), 10, "the leader, not locked out")
    assert follower.teammates[1].sample.z[0] == 100.0


def test_only_the_ground_station_sets_the_mission_and_statuses_are_verified(signed_bus):
    keys, gs, buses, attacker, clock = signed_bus
    got: list[Mission] = []
    buses[2].on_mission = got.append
    wait_for(lambda: (gs.publish(Mission(1, "active", (500.0, 480.0))) or got), 10, "the signed mission")
    leader_key = BusAuth.from_key_dir(keys, 1).signer
    end = encode_mission(Mission(2**62, "end", (0.0, 0.0)))
    def forge() -> None:  # sent until refused: a best-effort sample may be lost before the attacker's route is up
        attacker.put(mission_key("sec"), end)  # unsigned
        attacker.put(mission_key("sec"), leader_key.seal(mission_key("sec"), end))  # a vehicle may not set the mission

    wait_for(lambda: forge() or (buses[2].counters()["dropped"].get("role", 0) >= 1
                                 and buses[2].counters()["dropped"].get("unsigned", 0) >= 1), 10, "the refusals")
    assert all(m.state == "active" for m in got)
    gs.publish(Mission(2, "end", (500.0, 480.0)))  # the real ground station keeps control (seq 2 < 2**62)
    wait_for(lambda: got[-1].state == "end", 10, "the real end")
    def statuses() -> None:  # sent until judged, as above
        buses[3].publish_status({"id": 3, "state": "ready"})
        attacker.put(status_key("sec", 2), encode_obs(leader_sample(1)))

    wait_for(lambda: statuses() or (3 in gs.status and gs.counters()["dropped"].get("unsigned", 0) >= 1), 10,
             "status verdicts")
    assert 2 not in gs.status and gs.status[3]["state"] == "ready"

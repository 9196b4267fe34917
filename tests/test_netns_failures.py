"""Failures across hosts, each scheduled by the launcher's `[[net.fault]]` in the middle of a 3-vehicle flight
across namespaces: a follower's host cut off (its link down), the swarm's Zenoh router killed and restarted, the
ground station's host gone for 5 s. Each asserts what the design says every agent ends in (docs/network.md,
Failures), that no process crashed, and that the swarm's bus came back: the ground station hears every agent after
the fault ended.

Real namespaces and links (`ip link set down`), a real router process killed with SIGKILL, real Zenoh clients that
reconnect on their own."""

from __future__ import annotations


from netns_util import flew_the_mission, needs_netns, running, sitl_cmd, summary, wait_clean, wait_end, wait_for

LINK = "[net.link]\nloss = 0.05\ndelay_ms = 20.0\n"


def fly(tmp_path, fault: str, steps: int, extra: tuple[str, ...] = ()) -> tuple[dict, dict]:
    """One episode with the fault; returns (the episode's record, the summary), after checking nothing is left."""
    out = tmp_path / "run"
    seen: set[int] = set()
    with running(sitl_cmd(out, LINK + fault, steps, extra=extra)) as proc:
        wait_for(lambda: (out / "netns.json").exists(), 60, "the topology", proc)
        text = wait_end(proc, seen)
    assert proc.returncode == 0, text[-3000:]
    doc = summary(out)
    assert not doc["errors"], doc["errors"]  # an agent or the emulator that died would be an episode error
    left = wait_clean(doc["net"]["run_id"], seen)
    assert not any(left.values()), left
    rec = doc["records"][0]
    # the flight went on through the fault, to its cap or to the leader's goal (collisions are off in this world)
    assert rec["length"] == steps or rec["success"], rec["outcome_name"]
    assert len(rec["net"]["faults"]) == 1, rec["net"]
    assert rec["net"]["faults"][0]["restored_step"] < rec["length"], rec["net"]  # over before the episode was
    return rec, doc


def state(rec: dict, sysid: int) -> tuple[str, str]:
    st = rec["agent_states"][str(sysid)]
    return st["state"], st["reason"] or ""


@needs_netns
def test_a_follower_host_cut_off_holds_itself_and_the_others_fly_on(tmp_path):
    # leader_lost_s 3 s of vehicle time, as in the ground-station test: the cut (3 s of wall time, 15 s of vehicle
    # time) still holds the follower it cuts off, and a stall of the loaded machine does not hold the other one
    rec, _ = fly(tmp_path, '[[net.fault]]\nkind = "cut"\nhost = "v3"\nat_step = 40\nfor_s = 3.0\n', steps=300,
                 extra=("--leader-lost-s", "3.0"))
    fault = rec["net"]["faults"][0]
    assert fault["began_step"] >= 40 and fault["restored_step"] > fault["began_step"] + 50, fault
    # the cut follower lost its leader (bus.md: older than leader_lost_s) and held; holding is final
    s, why = state(rec, 3)
    assert s == "holding" and why.startswith("leader lost"), (s, why)
    # the leader and the other follower masked it as stale and flew the whole mission
    for sysid in (1, 2):
        assert state(rec, sysid) == ("holding", "mission ended"), rec["agent_states"]
        assert flew_the_mission(rec["agent_states"][str(sysid)], rec["length"]), rec["agent_states"]
        assert rec["agent_states"][str(sysid)]["masked"]["teammates"] >= 50, rec["agent_states"]
    # it stopped flying the policy soon after the cut: leader_lost_s is 30 ticks (the cut begins when the launcher's
    # poll sees its step, so it is counted from there)
    assert rec["agent_states"]["3"]["policy_ticks"] < fault["began_step"] + 50, (fault, rec["agent_states"]["3"])
    # its link back, the ground station hears the cut host again (the agent did not crash meanwhile)
    assert fault["heard_after_restore"] == {"1": True, "2": True, "3": True}, fault


@needs_netns
def test_a_router_restart_holds_the_followers_and_the_leader_flies_on(tmp_path):
    rec, doc = fly(tmp_path, '[[net.fault]]\nkind = "router_restart"\nat_step = 40\nfor_s = 1.0\n', steps=450)
    assert doc["net"]["router_starts"] == 2
    fault = rec["net"]["faults"][0]
    # every follower lost its leader while no router carried the bus, and held
    for sysid in (2, 3):
        s, why = state(rec, sysid)
        assert s == "holding" and why.startswith("leader lost"), (sysid, s, why)
    # the leader needs no teammate to fly to the goal: it flew on and held when the mission ended, which it heard
    # through the new router
    assert state(rec, 1) == ("holding", "mission ended"), rec["agent_states"]
    assert flew_the_mission(rec["agent_states"]["1"], rec["length"]), rec["agent_states"]
    # every client session came back to the new router on its own
    assert fault["heard_after_restore"] == {"1": True, "2": True, "3": True}, fault


@needs_netns
def test_the_ground_station_gone_for_5_s_changes_nothing_in_the_air(tmp_path):
    # leader_lost_s 3 s of vehicle time (0.6 s of wall time at speed 5; the default 1 s is 0.2 s, which a stall of
    # this machine's ten processes on two cores has reached, and the test is not about stalls): a bus that ran
    # through the ground station's host would still lose the leader for the outage's 5 s and hold every follower
    rec, _ = fly(tmp_path, '[[net.fault]]\nkind = "gs_down"\nat_step = 40\nfor_s = 5.0\n', steps=420,
                 extra=("--leader-lost-s", "3.0"))
    fault = rec["net"]["faults"][0]
    assert fault["down_wall_s"] >= 5.0
    # the mission is state the agents keep: without the ground station every agent flew on, no failsafe fired
    for sysid in (1, 2, 3):
        assert state(rec, sysid) == ("holding", "mission ended"), rec["agent_states"]
        assert flew_the_mission(rec["agent_states"][str(sysid)], rec["length"]), rec["agent_states"]
    for sysid in (2, 3):
        # the vehicles kept hearing each other: the outage spanned 250 ticks (5 s of wall time at speed 5); a few
        # masked ticks are stalls of the loaded machine (stale_s is 0.5 s of vehicle time, 0.1 s of wall time)
        assert rec["agent_states"][str(sysid)]["masked"]["leader"] < 40
    # back on the air, the ground station heard every agent again, and its "end" reached them all
    assert fault["heard_after_restore"] == {"1": True, "2": True, "3": True}, fault

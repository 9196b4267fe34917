"""pymavlink against the emulator over loopback UDP: identity, modes, setpoints flown as the contract predicts,
the offboard / guided stream-loss failsafe, and the episode clock with its ground-truth log."""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from sim.contract import DT, LEADER, limits_for, ned_to_world, step_dynamics  # noqa: E402
from sim.emulator import Emulator  # noqa: E402
from sim.events import LEADER_COLLISION, TRUNCATED  # noqa: E402

SPEED = 10.0
TICK = 1.0 / 50.0
PX4_HOLD, PX4_OFFBOARD, PX4_TAKEOFF = 50593792, 393216, 33816576
AP_GUIDED, AP_BRAKE, AP_STABILIZE = 4, 17, 0
VEL_YAWRATE, ACC_YAWRATE, VEL_TRACK = 1479, 1087, 3527  # type masks (docs/mavlink.md); 3527: velocity, no yaw at all


class Client:
    """A pymavlink GCS talking udpout to one vehicle port (the emulator replies to the sender)."""

    def __init__(self, port: int, sysid: int = 1):
        self.sysid = sysid
        self.m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        self.texts: list[str] = []
        self.seen: set[str] = set()
        self.m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    # 10 s: what is awaited comes at once or within a heartbeat period (1 s of wall time) on an idle machine; the
    # deadline only bounds a failure, and a loaded CI host may stall the emulator thread or this one for seconds
    def recv(self, types, timeout=10.0, cond=lambda m: True):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.m.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            self.seen.add(msg.get_type())
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            if msg.get_type() in types and cond(msg):
                return msg
        raise AssertionError(f"no {types} within {timeout} s")

    def command(self, cmd: int, *params: float) -> int:
        self.drain()  # a backlog could overflow the socket buffer and drop the ACK
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        return self.recv(("COMMAND_ACK",), cond=lambda a: a.command == cmd).result

    def setpoint(self, mask: int, vn=0.0, ve=0.0, an=0.0, ae=0.0, yaw=0.0, yaw_rate=0.0, frame=1, vz=0.0):
        self.m.mav.set_position_target_local_ned_send(0, self.sysid, 1, frame, mask, 0, 0, 0, vn, ve, vz, an, ae, 0,
                                                      yaw, yaw_rate)

    def stream(self, seconds: float, **sp):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.setpoint(**sp)
            self.drain()
            time.sleep(0.05)

    def idle(self, seconds: float):
        """Wait without sending, reading all the while (a loopback socket buffer holds only ~260 datagrams)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.drain()
            time.sleep(0.02)

    def _until(self, cond, seconds: float, step) -> bool:
        end = time.monotonic() + seconds
        while not cond():
            if time.monotonic() >= end:
                return False
            step()
        return True

    def stream_until(self, cond, seconds: float, **sp) -> bool:
        """stream() until cond() holds (True) or `seconds` of wall time pass (False): for what takes emulated time while
        the setpoint stream stays alive."""
        return self._until(cond, seconds, lambda: self.stream(0.05, **sp))

    def said(self, cond, timeout: float = 10.0) -> str:
        """The first STATUSTEXT (read so far, or arriving within `timeout`) whose text satisfies cond: a text the vehicle
        sent while the test was draining the socket is in self.texts already."""
        for text in self.texts:
            if cond(text):
                return text
        return self.recv(("STATUSTEXT",), timeout, cond=lambda t: cond(t.text)).text

    def idle_until(self, cond, seconds: float) -> bool:
        """idle() until cond() holds (True) or `seconds` of wall time pass (False): for what takes emulated time, which
        a busy machine stretches (the emulator drops wall time it could not keep up with)."""
        return self._until(cond, seconds, lambda: self.idle(0.02))

    def drain(self):
        while (msg := self.m.recv_match(blocking=False)) is not None:
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)

    def close(self):
        self.m.close()


def started_emulators():
    """A factory of started emulators (loopback, ephemeral ports, replying to their senders), all stopped at the end;
    the `make` fixture of this and the other emulator test modules."""
    started = []

    def factory(**kw):
        kw = {"bind_base": 0, "send_base": None, "speed": SPEED, "telemetry_hz": 20.0} | kw
        emu = Emulator(**kw).start()
        started.append(emu)
        return emu

    try:
        yield factory
    finally:
        for emu in started:
            emu.stop()


@pytest.fixture
def make():
    yield from started_emulators()


def port_of(emu, i=0):
    return emu.ready_info["vehicles"][i]["bind_port"]


def take_off(c: Client, flavour: str, emu, i=0):
    assert c.command(400, 1) == 0
    if flavour == "ardupilot":
        assert c.command(176, 1, AP_GUIDED) == 0
        assert c.command(22, 0, 0, 0, 0, 0, 0, 0) == 0
    else:
        assert c.command(22, *([math.nan] * 7)) == 0
    # the climb to 20 m: 8 s emulated (0.8 s of wall time at speed 10), which a busy machine stretches (the emulator
    # slips); the deadline only bounds a failure
    deadline = time.monotonic() + 30
    while emu.vehicle_state(i)["landed_state"] != mavutil.mavlink.MAV_LANDED_STATE_IN_AIR:
        assert time.monotonic() < deadline, emu.vehicle_state(i)
        time.sleep(0.05)
    return emu.vehicle_state(i)["alt"]


def enter_setpoint_mode(c: Client, flavour: str, **sp):
    c.stream(0.2, **sp)
    assert c.command(176, 1, 6) == 0 if flavour == "px4" else c.command(176, 1, AP_GUIDED) == 0


def stream_until_episode_end(emu, clients, seconds: float = 30.0):
    """Keep every client's velocity setpoint stream alive until the episode ends (or time runs out: a bound of wall
    time far above the few emulated seconds of these episodes, which a busy machine stretches)."""
    end = time.monotonic() + seconds
    while not emu.episode.finished and time.monotonic() < end:
        for c in clients:
            c.setpoint(mask=VEL_TRACK, vn=0.0, ve=12.0)
            c.drain()
        time.sleep(0.05)


def sample(c: Client):
    """(t emulated s, x, y, v, psi) from one LOCAL_POSITION_NED (world frame through the contract)."""
    lp = c.recv(("LOCAL_POSITION_NED",))
    x, y, psi_vel, _ = ned_to_world(lp.x, lp.y, lp.z, 0.0)
    v = math.hypot(lp.vx, lp.vy)
    _, _, psi, _ = ned_to_world(0.0, 0.0, 0.0, math.atan2(lp.vy, lp.vx))  # heading = direction of the velocity
    return lp.time_boot_ms / 1000.0, x, y, v, psi


@pytest.mark.parametrize("flavour,autopilot,initial", [("px4", 12, PX4_HOLD), ("ardupilot", 3, AP_STABILIZE)])
def test_heartbeat_identity_per_vehicle(make, flavour, autopilot, initial):
    emu = make(flavour=flavour, vehicles=3)
    for i in range(3):
        c = Client(port_of(emu, i), sysid=i + 1)
        hb = c.recv(("HEARTBEAT",), cond=lambda m: m.get_srcComponent() == 1)
        assert (hb.get_srcSystem(), hb.autopilot, hb.type, hb.custom_mode) == (i + 1, autopilot, 2, initial)
        assert hb.base_mode & 1 and not hb.base_mode & 128
        c.close()


def test_px4_mode_mapping_set_mode_and_offboard_entry_rule(make):
    emu = make(flavour="px4", vehicles=1)
    c = Client(port_of(emu))
    take_off(c, "px4", emu)
    # the SET_MODE message and DO_SET_MODE both map PX4 main/sub modes
    c.m.mav.set_mode_send(1, 1, (3 << 16))  # POSCTL
    c.recv(("HEARTBEAT",), cond=lambda h: h.custom_mode == 196608)
    assert c.command(176, 1, 4, 3) == 0  # AUTO.LOITER = HOLD
    c.recv(("HEARTBEAT",), cond=lambda h: h.custom_mode == PX4_HOLD and h.base_mode & 128)
    # OFFBOARD is refused without a setpoint stream, accepted with one
    assert c.command(176, 1, 6) == mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    enter_setpoint_mode(c, "px4", mask=VEL_YAWRATE, vn=10.0)
    c.recv(("HEARTBEAT",), cond=lambda h: h.custom_mode == PX4_OFFBOARD)
    assert c.command(176, 1, 9) == mavutil.mavlink.MAV_RESULT_UNSUPPORTED  # no such main mode
    assert c.command(246, 1) == mavutil.mavlink.MAV_RESULT_UNSUPPORTED  # reboot is not implemented
    assert c.command(512, 148) == 0  # REQUEST_MESSAGE AUTOPILOT_VERSION (sent before its ACK)
    assert "AUTOPILOT_VERSION" in c.seen


def test_ardupilot_mode_mapping(make):
    emu = make(flavour="ardupilot", vehicles=1)
    c = Client(port_of(emu))
    assert c.command(400, 1) == 0
    for mode in (5, 17, 16, 2, 4):  # LOITER, BRAKE, POSHOLD, ALT_HOLD, GUIDED
        c.m.mav.set_mode_send(1, 1, mode)
        c.recv(("HEARTBEAT",), cond=lambda h: h.custom_mode == mode)
    assert c.command(176, 1, 3) == mavutil.mavlink.MAV_RESULT_UNSUPPORTED  # AUTO is not emulated
    assert emu.vehicle_state(0)["mode"] == "GUIDED"


def predict(state, seconds, control_fn, role=LEADER):
    s = np.array(state, dtype=float)
    for _ in range(int(round(seconds / TICK))):
        s = step_dynamics(s, np.array(control_fn(s)), role, TICK, True)
    return s


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_velocity_yaw_rate_setpoint_flies_the_contract(make, flavour):
    emu = make(flavour=flavour, vehicles=1)
    c = Client(port_of(emu))
    take_off(c, flavour, emu)
    yaw_rate = 0.3  # rad/s NED, a right turn: omega = -0.3
    enter_setpoint_mode(c, flavour, mask=VEL_YAWRATE, vn=15.0, yaw_rate=yaw_rate)
    # until the speed has settled at 15 (10 -> 15 m/s: 1.7 s emulated, 0.2 s of wall time unless the machine is busy)
    assert c.stream_until(lambda: abs(emu.vehicle_state(0)["v"] - 15.0) < 1e-3, 30.0, mask=VEL_YAWRATE, vn=15.0,
                          yaw_rate=yaw_rate), emu.vehicle_state(0)
    for _ in range(5):
        c.setpoint(mask=VEL_YAWRATE, vn=15.0, yaw_rate=yaw_rate)
    c.drain()
    a = sample(c)
    # 1 s emulated of the turn (0.1 s of wall time when idle), measured on the emulator's clock, not the test's
    assert c.stream_until(lambda: emu.emu_time >= a[0] + 1.0, 30.0, mask=VEL_YAWRATE, vn=15.0, yaw_rate=yaw_rate)
    b = sample(c)
    assert a[3] == pytest.approx(15.0, abs=0.01) and b[3] == pytest.approx(15.0, abs=0.01)
    pred = predict(a[1:], b[0] - a[0], lambda s: (0.0, -yaw_rate))
    assert b[0] - a[0] > 0.3
    assert math.hypot(pred[0] - b[1], pred[1] - b[2]) < 0.05
    assert math.remainder(pred[3] - b[4], 2 * math.pi) == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_acceleration_yaw_rate_setpoint_flies_the_contract(make, flavour):
    emu = make(flavour=flavour, vehicles=1)
    c = Client(port_of(emu))
    take_off(c, flavour, emu)
    st = emu.vehicle_state(0)
    north, east = math.sin(st["psi"]), math.cos(st["psi"])  # accelerate along the current heading...
    acc, yaw_rate = 2.0, -0.25  # ...while turning left: the projection on the heading shrinks as it turns
    sp = dict(mask=ACC_YAWRATE, an=acc * north, ae=acc * east, yaw_rate=yaw_rate)
    enter_setpoint_mode(c, flavour, **sp)
    c.drain()
    a = sample(c)
    # 1.5 s emulated of it (0.15 s of wall time when idle), measured on the emulator's clock, not the test's
    assert c.stream_until(lambda: emu.emu_time >= a[0] + 1.5, 30.0, **sp)
    b = sample(c)
    direction = math.atan2(north, east)
    pred = predict(a[1:], b[0] - a[0], lambda s: (acc * math.cos(direction - s[3]), -yaw_rate))
    assert b[3] > a[3] + 0.5  # it sped up
    assert b[3] == pytest.approx(pred[2], abs=0.02)
    assert math.hypot(pred[0] - b[1], pred[1] - b[2]) < 0.05


def test_px4_offboard_loss_fails_over_to_hold(make):
    emu = make(flavour="px4", vehicles=1)
    c = Client(port_of(emu))
    take_off(c, "px4", emu)
    enter_setpoint_mode(c, "px4", mask=VEL_YAWRATE, vn=12.0)
    # flying OFFBOARD on the live stream: streamed on until a physics tick has flown it (on a busy machine that may
    # take longer than any fixed wait)
    assert c.stream_until(lambda: emu.vehicle_state(0)["v"] >= limits_for(LEADER).v_min, 30.0, mask=VEL_YAWRATE,
                          vn=12.0), emu.vehicle_state(0)
    assert emu.vehicle_state(0)["mode"] == "OFFBOARD"
    # the failsafe's own account, tick by tick: how long the stream had been silent (its wall clock) and the mode
    # after the tick. The test's clock would also count its own stalls and the emulator's late wakes on a busy host.
    veh, ticks = emu.sessions[0].vehicle, []
    tick = veh.tick

    def spy(*args):
        guidance = tick(*args)
        ticks.append((args[-1] - veh.setpoint_wall, veh.mode))  # args[-1]: the tick's wall time
        return guidance

    veh.tick = spy
    c.setpoint(mask=VEL_YAWRATE, vn=12.0)
    t0 = time.monotonic()  # the last setpoint: COM_OF_LOSS_T = 1 s of wall time from here
    c.recv(("HEARTBEAT",), cond=lambda h: h.custom_mode == PX4_HOLD)
    assert time.monotonic() - t0 > 0.8  # not before the stream was lost
    seen = list(ticks)
    held = next(k for k, (_, mode) in enumerate(seen) if mode == "HOLD")
    # every tick while the stream was live flew OFFBOARD; the first to find it silent for more than
    # COM_OF_LOSS_T switched to HOLD
    assert all(silent <= veh.stream_timeout and mode == "OFFBOARD" for silent, mode in seen[:held]), seen
    assert seen[held][0] > veh.stream_timeout == 1.0, seen[held]
    assert any("Failsafe" in t for t in c.texts)
    assert c.idle_until(lambda: emu.vehicle_state(0)["v"] == 0.0, 30.0), emu.vehicle_state(0)  # braked to a hover
    assert emu.vehicle_state(0)["mode"] == "HOLD"


def test_ardupilot_guided_timeout_brakes_in_guided(make):
    emu = make(flavour="ardupilot", vehicles=1)
    c = Client(port_of(emu))
    c.m.mav.param_set_send(1, 1, b"GUID_TIMEOUT", 0.5, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    echo = c.recv(("PARAM_VALUE",), cond=lambda p: p.param_id == "GUID_TIMEOUT")
    assert echo.param_value == pytest.approx(0.5)
    take_off(c, "ardupilot", emu)
    c.stream(0.3, mask=VEL_YAWRATE, vn=12.0)
    # flown from the next tick on: streamed on until one shows it (a busy host may not have ticked in 0.3 s)
    assert c.stream_until(lambda: emu.vehicle_state(0)["v"] >= 10.0, 30.0, mask=VEL_YAWRATE, vn=12.0)
    assert c.idle_until(lambda: emu.vehicle_state(0)["v"] == 0.0, 30.0), emu.vehicle_state(0)  # braked...
    st = emu.vehicle_state(0)
    assert st["mode"] == "GUIDED"  # ...in GUIDED, as ArduPilot's guided timeout does
    assert any("timed out" in t for t in c.texts)


def test_nan_and_out_of_range_setpoints_never_move_the_vehicle(make):
    emu = make(flavour="px4", vehicles=1)
    c = Client(port_of(emu))
    take_off(c, "px4", emu)
    before = emu.counters()["rejected"]
    for bad in (dict(vn=math.nan), dict(vn=math.inf), dict(vn=1e6), dict(vn=5.0, yaw_rate=math.nan)):
        c.setpoint(mask=VEL_YAWRATE, **bad)
    c.setpoint(mask=VEL_YAWRATE, vn=5.0, frame=3)  # a global frame: not a local setpoint
    time.sleep(0.2)
    assert c.command(176, 1, 6) == mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # none of them counts as a stream
    assert emu.counters()["rejected"] - before == 5
    assert emu.vehicle_state(0)["v"] == 0.0 and emu.vehicle_state(0)["mode"] == "HOLD"


def test_episode_clock_waits_for_every_vehicle_then_truncates(make, tmp_path):
    log = tmp_path / "truth.jsonl"
    emu = make(flavour="px4", world="world2", vehicles=2, episode_steps=20, truth_log=log)
    obstacles0 = emu.ready_info["obstacles"]
    clients = [Client(port_of(emu, i), sysid=i + 1) for i in range(2)]
    for i, c in enumerate(clients):
        take_off(c, "px4", emu, i)
    enter_setpoint_mode(clients[0], "px4", mask=VEL_TRACK, vn=0.0, ve=12.0)
    clients[0].stream(0.3, mask=VEL_TRACK, vn=0.0, ve=12.0)
    assert not emu.episode.started and emu.episode.active_obstacles().tolist() == obstacles0  # one vehicle is not flying
    enter_setpoint_mode(clients[1], "px4", mask=VEL_TRACK, vn=0.0, ve=12.0)
    stream_until_episode_end(emu, clients)
    recs = emu.truth_records
    assert emu.episode.finished and recs[-1]["outcome"] == TRUNCATED and recs[-1]["step"] == 20
    assert [r["step"] for r in recs] == list(range(21))
    assert recs[-1]["t_episode"] == pytest.approx(20 * DT)
    assert recs[-1]["obstacles"] != obstacles0  # obstacles move once the clock runs (world2 is dynamic)
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert lines[0]["type"] == "header" and lines[0]["goal"] == emu.ready_info["goal"]
    assert lines[-1] == json.loads(json.dumps(recs[-1]))
    for c in clients:  # (read already if it came while the stream was drained)
        c.said(lambda text: text.startswith("EPISODE END: truncated"))


def test_leader_flown_into_an_obstacle_ends_the_episode(make):
    emu = make(flavour="px4", world="world5", vehicles=1, seed=3)
    emu.episode.obstacle_vel[:] = 0.0  # hold the obstacle still so the aim stays true
    c = Client(port_of(emu))
    take_off(c, "px4", emu)
    st = emu.vehicle_state(0)
    ox, oy = emu.ready_info["obstacles"][0]
    dx, dy = ox - st["x"], oy - st["y"]
    n = math.hypot(dx, dy)
    sp = dict(mask=VEL_TRACK, vn=20.0 * dy / n, ve=20.0 * dx / n)
    enter_setpoint_mode(c, "px4", **sp)
    c.stream_until(lambda: emu.episode.finished, 30.0, **sp)  # a few emulated seconds, which a busy host stretches
    assert emu.truth_records[-1]["outcome"] == LEADER_COLLISION
    c.said(lambda text: "leader_collision" in text)  # (read already if it came while the stream was drained)


def test_flying_start_puts_every_vehicle_at_its_spawn_state(make):
    """--start-at-spawn-state: the episode's step 0 is the world's spawn, speed included, as in the simulator."""
    emu = make(flavour="px4", world="world2", vehicles=2, episode_steps=5, start_at_spawn_state=True)
    spawn = [(v["x"], v["y"], v["spawn_speed"], v["psi"]) for v in emu.ready_info["vehicles"]]
    clients = [Client(port_of(emu, i), sysid=i + 1) for i in range(2)]
    for i, c in enumerate(clients):
        take_off(c, "px4", emu, i)
    for c in clients:
        enter_setpoint_mode(c, "px4", mask=VEL_TRACK, vn=0.0, ve=12.0)
    stream_until_episode_end(emu, clients)
    first = emu.truth_records[0]
    assert first["step"] == 0
    for rec, (x, y, v, psi) in zip(first["vehicles"], spawn):
        assert (rec["x"], rec["y"], rec["psi"]) == pytest.approx((x, y, psi), abs=1e-9)
        assert rec["v"] == pytest.approx(v, abs=1e-9) and v > 10.0 - 1e-9


def test_setpoints_that_are_not_emulated_are_counted_and_said_once(make):
    emu = make(flavour="px4", vehicles=1)
    c = Client(port_of(emu))
    before = emu.counters()["rejected"]
    for _ in range(3):
        c.m.mav.set_position_target_global_int_send(0, 1, 1, 6, 3576, 473977420, 85455940, 20.0, 0, 0, 0, 0, 0, 0, 0, 0)
    # until all three are read and the text is in (a busy host may take longer than any fixed wait), then a moment
    # more in which a second text would arrive
    c.idle_until(lambda: emu.counters()["rejected"] - before >= 3 and "SET_POSITION_TARGET_GLOBAL_INT is not emulated"
                 in c.texts, 30.0)
    c.idle(0.3)
    assert emu.counters()["rejected"] - before == 3
    assert sum(t == "SET_POSITION_TARGET_GLOBAL_INT is not emulated" for t in c.texts) == 1
    c.close()

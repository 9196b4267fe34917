"""The per-vehicle agent: the state machine a pilot would trust, composed of the link, the bus, the policy and the
setpoint converter. It owns when to command, what to command, and every failsafe.

    CONNECTING -> WAIT_HEALTH -> ARMING -> TAKING_OFF -> PRESTREAM (PX4: setpoints stream before OFFBOARD) -> READY
    -> (mission active) ENGAGING -> FLYING -> (mission end) HOLDING | LANDING
A follower passes WAIT_LEADER (still streaming on PX4) until it has heard its leader: READY means ready to fly.
Failsafes: a teammate older than stale_s is masked; a follower whose leader is older than leader_lost_s holds; a
non-finite or out-of-range policy output holds; a flight controller silent for link_timeout_s -> LINK_LOST (no more
commands; HOLDING if the same boot comes back); a flight controller that rebooted (swarm_bridge.boot: clock going
back, a boot heartbeat, a disarm nobody asked for) -> FC_REBOOT, for good: no command ever goes to the new boot,
and the agent no longer publishes an observation its teammates would fly by. Every transition is logged and
published on the status key.

The control tick follows the flight controller's clock: it runs on the LOCAL_POSITION_NED whose time_boot_ms reaches
the next multiple of 1/rate_hz, inside the socket's read callback (no queue, no await between the state arriving and
the setpoint leaving). An emulator running at --speed K therefore gets K x rate_hz setpoints per wall second, with
no knowledge of K here."""

from __future__ import annotations

import asyncio
import enum
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from sim.contract import DT, FOLLOWER, LEADER, SENSOR_RANGE
from swarm_bridge.auth import BusAuth
from swarm_bridge.bus import Bus
from swarm_bridge.config import check_agent
from swarm_bridge.link import LinkError, MavLink, SigningConfig
from swarm_bridge.mavlink_dialect import mavlink, result_name
from swarm_bridge.payload import (FLAG_HOLDING, FLAG_NO_MISSION, FLAG_POLICY, FLAG_SENSOR_STALE, FLAG_UTC_CLOCK, Mission,
                                  ObsSample)
from swarm_bridge.policy import OnboardPolicy, follower_z, leader_z
from swarm_bridge.safety import InterventionStats, SafetyParams, filter_actions
from swarm_bridge.setpoints import ActionRefused, to_setpoint

ROLE_NAMES = {"leader": LEADER, "follower": FOLLOWER}
STATUS_PERIOD_S = 0.1  # wall: periodic statuses at most 10 Hz, whatever the emulator's speed


class State(str, enum.Enum):
    CONNECTING = "connecting"
    WAIT_HEALTH = "wait_health"
    WAIT_LEADER = "wait_leader"
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    PRESTREAM = "prestream"
    READY = "ready"
    ENGAGING = "engaging"
    FLYING = "flying"
    HOLDING = "holding"
    LANDING = "landing"
    LINK_LOST = "link_lost"
    FC_REBOOT = "fc_reboot"
    FAILED = "failed"
    STOPPED = "stopped"


STREAMING_STATES = (State.PRESTREAM, State.WAIT_LEADER, State.READY, State.ENGAGING)  # PX4 wants setpoints before OFFBOARD


@dataclass
class AgentConfig:
    """One agent's settings; the swarm-agent flags and configs/swarm/*.toml map onto these."""

    uav_id: int
    role: str  # "leader" | "follower"
    connect: str  # MAVLink URL
    policy: str  # exported policy folder
    swarm: str = "default"
    zenoh_listen: list[str] = field(default_factory=list)
    zenoh_connect: list[str] = field(default_factory=list)
    zenoh_multicast: bool = False
    rate_hz: float = 1.0 / DT  # control ticks per second of vehicle time
    setpoint: str = "velocity"  # or "acceleration"
    tracking_tau: float = 0.0  # s: the vehicle's velocity-loop time constant the setpoints compensate; 0: none
    altitude: float | None = None  # m above home to take off to; None: the flight controller's default
    on_end: str = "hold"  # or "land"
    stale_s: float = 0.5  # vehicle time: a teammate older than this is masked
    leader_lost_s: float = 1.0  # vehicle time: a follower without its leader this long holds
    sensor_stale_s: float = 0.5  # vehicle time: an older proximity reading reads "nothing in range"
    link_timeout_s: float = 2.0  # wall time: the flight controller's clock stops with its link
    prestream_s: float = 1.0  # vehicle time of setpoints before OFFBOARD is requested (PX4)
    connect_timeout_s: float = 30.0
    health_timeout_s: float = 60.0
    takeoff_timeout_s: float = 120.0
    target_system: int | None = None  # None: the first autopilot heard
    target_component: int = 1
    fc_address: str | None = None  # HOST:PORT of the flight controller on a udpin link; None: the first heartbeat's
    signing_key: str | None = None
    allow_unsigned: bool = False
    swarm_size: int | None = None  # checked against the policy's max_followers when given
    safety_enabled: bool = True  # the separation filter between the policy and the setpoints ([safety] enabled)
    safety: SafetyParams = field(default_factory=SafetyParams)  # its settings ([safety] d_safe, margin, ...)
    keys: str | None = None  # swarm key directory (swarm-keys): signed bus; None: unsigned (insecure) bus
    zenoh_config: str | None = None  # Zenoh JSON5 config file instead of the built-in peer setup

    def validate(self) -> None:
        """Every setting against the agent schema (swarm_bridge.config.AGENT_SCHEMA): ConfigError names key and range."""
        check_agent(self)


class Agent:
    """One vehicle's agent. `await run()` until `request_stop()`."""

    def __init__(self, cfg: AgentConfig):
        cfg.validate()
        self.cfg = cfg
        self.role = ROLE_NAMES[cfg.role]
        self.log = logging.getLogger(f"swarm_bridge.agent.{cfg.uav_id}")
        self.policy = OnboardPolicy(cfg.policy, self.role, cfg.swarm_size)
        self.auth = self._bus_auth(cfg)
        signing = SigningConfig(cfg.signing_key, cfg.allow_unsigned) if cfg.signing_key else None
        self.link = MavLink(cfg.connect, target_system=cfg.target_system, signing=signing,
                            target_component=cfg.target_component, peer=cfg.fc_address)
        self.link.on_reboot = self._on_fc_reboot
        self.bus = Bus(cfg.swarm, cfg.uav_id, self.policy.dim, vehicle_clock=lambda: self.link.state.t_ms,
                       listen=cfg.zenoh_listen, connect=cfg.zenoh_connect, multicast=cfg.zenoh_multicast,
                       on_mission=self._on_mission_thread, auth=self.auth, config_file=cfg.zenoh_config,
                       utc_clock=self.link.state.utc_ms)
        self.leader_id = self.auth.roster.leader_id if self.auth is not None else None
        self.fc_reboot_reason: str | None = None
        self._status_sent = -math.inf
        self.state = State.CONNECTING
        self.reason = ""
        self.transitions: list[tuple[float, str, str, str]] = []  # (wall, from, to, reason)
        self.period_ms = 1000.0 / cfg.rate_hz
        self.stale_ms = cfg.stale_s * 1000.0
        self.leader_lost_ms = cfg.leader_lost_s * 1000.0
        self.sensor_stale_ms = cfg.sensor_stale_s * 1000.0
        self.seq = 0
        self.ticks = 0
        self.policy_ticks = 0
        self.ticks_skipped = 0  # control periods that passed without a tick: telemetry lost or read late (a stall)
        # the staleness failsafe's work, per policy tick: teammates masked (of the swarm size, or of those
        # ever heard), and ticks a follower flew with its leader masked (older than stale_s, within leader_lost_s)
        self.masked = {"teammates": 0, "leader": 0}
        self.safety_stats = InterventionStats()
        self.altitude_target = math.nan
        self.last_action: np.ndarray | None = None
        self.latency_s: deque[float] = deque(maxlen=200_000)  # LOCAL_POSITION_NED arrival -> setpoint sent
        self.tick_wall: deque[float] = deque(maxlen=200_000)  # perf_counter of each policy tick's state arrival
        self._next_tick_ms: float | None = None
        self._prestream_from_ms: float | None = None
        self._prestream_sent = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._mission_active: asyncio.Event | None = None
        self._mission_over: asyncio.Event | None = None
        self._stop: asyncio.Event | None = None
        self._sequence: asyncio.Task | None = None
        self._side_tasks: set[asyncio.Task] = set()

    @staticmethod
    def _bus_auth(cfg: AgentConfig) -> BusAuth | None:
        """This vehicle's key and the swarm's roster, checked against what the agent was told it is."""
        if cfg.keys is None:
            return None
        auth = BusAuth.from_key_dir(cfg.keys, cfg.uav_id)
        member = auth.roster.members[cfg.uav_id]
        if member.role != cfg.role:
            raise ValueError(f"{cfg.keys}: uav {cfg.uav_id} is the {member.role} in the roster of swarm "
                             f"{auth.roster.swarm!r}, not a {cfg.role}")
        if auth.roster.swarm != cfg.swarm:
            raise ValueError(f"{cfg.keys}: the roster is for swarm {auth.roster.swarm!r}, this agent flies in "
                             f"swarm {cfg.swarm!r}")
        return auth

    # ---- state machine --------------------------------------------------------------------------------------
    def _transition(self, new: State, reason: str = "") -> None:
        old = self.state
        if new == old and reason == self.reason:
            return
        self.state, self.reason = new, reason
        self.transitions.append((time.monotonic(), old.value, new.value, reason))
        self.log.info("uav %d %s: %s -> %s%s", self.cfg.uav_id, self.cfg.role, old.value, new.value,
                      f" ({reason})" if reason else "")
        self._publish_status()

    def status(self) -> dict:
        st = self.link.state
        return {"id": self.cfg.uav_id, "role": self.cfg.role, "state": self.state.value, "reason": self.reason,
                "mode": st.mode, "armed": st.armed, "t_ms": st.t_ms, "seq": self.seq,
                "x": _num(st.x), "y": _num(st.y), "speed": _num(st.v), "psi": _num(st.psi), "alt": _num(st.altitude),
                "setpoints": self.link.counters.sent_setpoints, "policy_ticks": self.policy_ticks,
                "ticks_skipped": self.ticks_skipped, "safety": self._safety_status(), "masked": dict(self.masked),
                "bus": self.bus.counters(), "link": self.link.counter_dict(), "signed_bus": self.auth is not None,
                "leader_heard": None if self.role == LEADER else self.bus.leader_heard(st.t_ms, self.leader_lost_ms)}

    def _safety_status(self) -> dict:
        if not self.cfg.safety_enabled:
            return {"enabled": False}
        s = self.safety_stats.summary()
        return {"enabled": True, "intervention_rate": round(s["intervention_rate"], 4), "ticks": s["ticks"],
                "interventions": s["interventions"],
                "infeasible": s["infeasible"], "max_du": round(s["max_du"], 3), "max_domega": round(s["max_domega"], 3)}

    def _publish_status(self, periodic: bool = False) -> None:
        """Publish the status now; a periodic one at most every STATUS_PERIOD_S of wall time (a transition always):
        each is signed here and verified by the ground station, and at --speed 10 a tick comes every 10 ms."""
        now = time.monotonic()
        if periodic and now - self._status_sent < STATUS_PERIOD_S:
            return
        self._status_sent = now
        if self.bus.session is not None:
            try:
                self.bus.publish_status(self.status())
            except Exception as exc:  # a closing Zenoh session must not take the control loop down
                self.log.warning("status not published: %s", exc)

    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._side_tasks.add(task)
        task.add_done_callback(self._side_tasks.discard)

    # ---- mission (Zenoh thread -> loop) ------------------------------------------------------------------------
    def _on_mission_thread(self, m: Mission) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._on_mission, m)

    def _on_mission(self, m: Mission) -> None:
        if m.state == "active" and not self._mission_active.is_set():
            self.log.info("uav %d: mission %d active, goal (%.1f, %.1f)", self.cfg.uav_id, m.seq, *m.goal)
            self._mission_active.set()
        elif m.state == "end" and not self._mission_over.is_set():
            self.log.info("uav %d: mission %d ended", self.cfg.uav_id, m.seq)
            self._mission_over.set()
            self._mission_active.set()  # a sequence still waiting to fly goes straight to the end

    # ---- run --------------------------------------------------------------------------------------------------
    async def run(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._mission_active, self._mission_over, self._stop = asyncio.Event(), asyncio.Event(), asyncio.Event()
        self.bus.open()
        self.link.on_local_position = self._on_local_position
        self.link.on_text = lambda sev, text: self.log.info("uav %d FC: %s", self.cfg.uav_id, text)
        try:
            await self.link.open()
            self._sequence = asyncio.create_task(self._fly_sequence())
            watchdog = asyncio.create_task(self._watchdog())
            await self._stop.wait()
            watchdog.cancel()
            if self._sequence is not None:
                self._sequence.cancel()
            if self.state in (State.FLYING, State.ENGAGING):  # leaving mid-flight: ask for hold, do not just go quiet
                try:
                    await asyncio.wait_for(self.link.set_mode(self.link.family.hold_mode, 0.3, 1), 1.0)
                except (LinkError, asyncio.TimeoutError):
                    pass
            for t in list(self._side_tasks):
                t.cancel()
        except LinkError as exc:
            self._transition(State.FAILED, str(exc))
        finally:
            self._transition(State.STOPPED, self.reason)
            self.link.close()
            self.bus.close()

    def request_stop(self) -> None:
        """Stop at the next opportunity (safe from signal handlers)."""
        if self._stop is not None:
            self._stop.set()

    async def _until(self, cond, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise LinkError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            await asyncio.sleep(0.02)

    async def _fly_sequence(self) -> None:
        try:
            await self._sequence_steps()
        except asyncio.CancelledError:
            raise
        except LinkError as exc:
            self._transition(State.FAILED, str(exc))
        except Exception as exc:  # a bug must still leave a clear status, not a silent task
            self.log.exception("sequence crashed")
            self._transition(State.FAILED, f"internal error: {exc!r}")

    async def _sequence_steps(self) -> None:
        cfg, link, st = self.cfg, self.link, self.link.state
        await link.wait_heartbeat(cfg.connect_timeout_s)
        fam = link.family
        self._transition(State.WAIT_HEALTH, f"{fam.name} system {link.target_system}")
        await self._until(lambda: st.healthy and st.has_position, cfg.health_timeout_s, "health and position")

        self._transition(State.ARMING)
        if fam.takeoff_in_setpoint_mode:  # ArduCopter: GUIDED first, then arm and take off inside it
            await self._require(link.start_setpoints(), f"mode {fam.setpoint_mode}")
        await self._require(link.arm(), "arm")
        await self._until(lambda: st.armed, 5.0, "the heartbeat to report armed")
        link.boot.expect_armed = True  # from here on, a disarm nobody asked for means a new boot

        self._transition(State.TAKING_OFF)
        await self._require(link.takeoff(cfg.altitude), "takeoff")
        await self._until(lambda: link.takeoff_done(cfg.altitude), cfg.takeoff_timeout_s, "the end of the takeoff")
        self.altitude_target = st.altitude
        self.log.info("uav %d: airborne at %.1f m", cfg.uav_id, st.altitude)

        if fam.stream_before_mode:
            self._prestream_from_ms, self._prestream_sent = st.t_ms, 0
            self._transition(State.PRESTREAM)
            await self._until(lambda: self._prestream_sent >= 3 and st.t_ms - self._prestream_from_ms
                              >= cfg.prestream_s * 1000.0, cfg.takeoff_timeout_s, "the setpoint stream")
        if self.role == FOLLOWER and not self.bus.leader_heard(st.t_ms, self.leader_lost_ms):
            # a follower that never heard its leader would hold the moment the mission starts
            who = f"leader {self.leader_id}" if self.leader_id is not None else "a leader"
            self._transition(State.WAIT_LEADER, f"no sample from {who} yet")
            while not self.bus.leader_heard(st.t_ms, self.leader_lost_ms):
                await asyncio.sleep(0.02)
        self._transition(State.READY)
        await self._mission_active.wait()
        if self._mission_over.is_set():
            await self._end("mission ended before it started")
            return
        self._transition(State.ENGAGING)
        if fam.stream_before_mode or st.mode != fam.setpoint_mode:
            await self._require(link.start_setpoints(), f"mode {fam.setpoint_mode}")
        if self.state != State.ENGAGING:  # a failsafe fired meanwhile
            return
        self._transition(State.FLYING)
        self._tick(time.perf_counter())  # act on the freshest state now rather than up to a period later
        await self._mission_over.wait()
        if self.state == State.FLYING:
            await self._end("mission ended")

    async def _require(self, coro, what: str) -> None:
        result = await coro
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise LinkError(f"{what} refused by the flight controller: {result_name(result)}")

    async def _end(self, reason: str) -> None:
        fam = self.link.family
        if self.cfg.on_end == "land":
            self.link.boot.expect_armed = False  # landing ends in a disarm
            self._transition(State.LANDING, reason)
            await self._require(self.link.land(), "land")
        else:
            self._transition(State.HOLDING, reason)
            await self._require(self.link.hold(), f"mode {fam.hold_mode}")

    def _failsafe(self, reason: str) -> None:
        """Hold now: no further policy setpoints from this tick on; the mode request follows asynchronously."""
        self._transition(State.HOLDING, reason)
        self._spawn(self._hold_request(reason))

    async def _hold_request(self, reason: str) -> None:
        try:
            await self._require(self.link.hold(), f"mode {self.link.family.hold_mode}")
        except LinkError as exc:
            self._transition(State.HOLDING, f"{reason}; hold request failed: {exc}")

    async def _watchdog(self) -> None:
        timeout = self.cfg.link_timeout_s
        while True:
            await asyncio.sleep(0.1)
            silent = self.link.silent_for()
            if self.state == State.LINK_LOST:
                if self.fc_reboot_reason is not None:
                    if silent < 0.5:
                        self._transition(State.FC_REBOOT, self.fc_reboot_reason)
                    else:
                        self._publish_status(periodic=True)
                elif silent < 0.5 and self._restored_boot_judged():
                    self._transition(State.HOLDING, "flight controller link restored")
                    self._spawn(self._hold_request("link restored"))
                else:
                    self._publish_status(periodic=True)  # no telemetry, no ticks: keep the ground informed from here
            elif math.isfinite(silent) and silent > timeout and self.state not in (State.STOPPED,):
                was = self.state.value
                if self._sequence is not None:
                    self._sequence.cancel()
                self._lost_evidence = (self.link.boot.heartbeats, self.link.boot.clock_messages)
                self._transition(State.LINK_LOST, f"no message from the flight controller for {silent:.1f} s "
                                                  f"(was {was}); not commanding")

    def _restored_boot_judged(self) -> bool:
        """A restored link is trusted only once a heartbeat and a clock message of it passed the reboot detector."""
        hb, clk = getattr(self, "_lost_evidence", (0, 0))
        return self.link.boot.heartbeats > hb and self.link.boot.clock_messages > clk

    # ---- flight controller reboot (called from the link's read path, before the new boot's state is used) -------
    def _on_fc_reboot(self, reason: str) -> None:
        text = f"flight controller rebooted: {reason}; not commanding the new boot"
        if self.state in (State.CONNECTING, State.WAIT_HEALTH):
            self.log.warning("uav %d: %s (before arming: nothing to undo)", self.cfg.uav_id, reason)
            return
        if self.state in (State.STOPPED, State.FAILED, State.FC_REBOOT) or self.fc_reboot_reason is not None:
            return
        self.fc_reboot_reason = text
        self.link.boot.expect_armed = False
        if self._sequence is not None:
            self._sequence.cancel()
        for t in list(self._side_tasks):  # a hold request on its way must not reach the new boot either
            t.cancel()
        self._transition(State.FC_REBOOT, text)

    # ---- the control tick --------------------------------------------------------------------------------------
    def _on_local_position(self, arrived: float) -> None:
        t = self.link.state.t_ms
        nxt = self._next_tick_ms
        if nxt is not None and t < nxt - 1.0:  # 1 ms: time_boot_ms is rounded
            return
        # keep the phase; after a gap (a lost message, a stalled loop) re-anchor instead of bursting, and count the
        # periods the gap swallowed, so that a starved agent says how many ticks it did not fly
        if nxt is None or t >= nxt + self.period_ms:
            if nxt is not None:
                self.ticks_skipped += int((t - nxt + 1.0) // self.period_ms)
            self._next_tick_ms = t + self.period_ms
        else:
            self._next_tick_ms = nxt + self.period_ms
        self._tick(arrived)

    def _leader_sample(self, now_ms):
        fresh = [tm for tm in self.bus.teammates.values() if tm.sample.role == LEADER]
        return min(fresh, key=lambda tm: tm.age_ms(now_ms)) if fresh else None

    def _tick(self, arrived: float) -> None:
        st = self.link.state
        if not st.has_position:
            return
        on_bus = self.bus.session is not None  # a dead bus masks us to our teammates; it does not stop this vehicle
        self.ticks += 1
        now = st.t_ms
        rng, brg, sensor_fresh = st.proximity_now(now, self.sensor_stale_ms)
        s4 = st.world_state()
        profile = self.policy.profile
        flags = 0 if sensor_fresh else FLAG_SENSOR_STALE
        leader = None
        if self.role == LEADER:
            mission = self.bus.mission
            if mission is None:
                flags |= FLAG_NO_MISSION
            z = leader_z(s4, mission.goal if mission else (0.0, 0.0), rng, brg, profile)
        else:
            leader = self._leader_sample(now)
            z = None if leader is None else follower_z(s4, leader.sample.z[0:4], rng, brg, profile)
        flying = self.state == State.FLYING
        flags |= FLAG_POLICY if flying else 0
        flags |= FLAG_HOLDING if self.state == State.HOLDING else 0
        self.seq += 1
        if flying:  # the setpoint goes out first; the bus traffic below is not on the state -> setpoint path
            self._act(z, leader, now, arrived)
        elif self.state in STREAMING_STATES and self.link.family.stream_before_mode:
            # PX4 only switches to OFFBOARD onto a live stream: "keep what you are doing" at the policy's min speed
            try:
                sp = to_setpoint(self.cfg.setpoint, 0.0 if not math.isfinite(st.v) else st.v, st.psi, 0.0, 0.0,
                                 self.role, st.altitude, self.altitude_target)
            except ActionRefused:
                return
            self.link.send_setpoint(sp)
            self._prestream_sent += 1
        if z is not None and on_bus and self.fc_reboot_reason is None:  # a new boot's position misleads teammates
            utc = st.utc_ms()  # with GPS time the stamp is UNIX time, so receivers read the whole transit
            stamp = int(now) if utc is None else int(utc) & 0xFFFFFFFF
            flags |= 0 if utc is None else FLAG_UTC_CLOCK
            self.bus.publish_obs(ObsSample(self.cfg.uav_id, self.role, self.seq, stamp, z.astype(np.float32), flags))
        self._publish_status(periodic=True)

    def _act(self, z, leader, now: float, arrived: float) -> None:
        st = self.link.state
        if self.role == LEADER:
            keys = [tm.sample.z for tm in self.bus.fresh(now, self.stale_ms, FOLLOWER)]
            self._count_masked(len(keys), 1)
            action = self.policy.leader_action(z, keys)
        else:
            age = math.inf if leader is None else leader.age_ms(now)
            if z is None or age > self.leader_lost_ms:
                self._failsafe(f"leader lost: no sample for {age / 1000.0:.2f} s of vehicle time")
                return
            z_leader = leader.sample.z if age <= self.stale_ms else None  # stale: masked, not trusted
            others = [tm.sample.z for tm in self.bus.fresh(now, self.stale_ms, FOLLOWER)]
            self.masked["leader"] += z_leader is None
            self._count_masked(len(others) + (z_leader is not None), 1)
            action = self.policy.follower_action(z, z_leader, others)
        if self.cfg.safety_enabled:
            action = self._separate(action, now)
        try:
            sp = to_setpoint(self.cfg.setpoint, st.v, st.psi, float(action[0]), float(action[1]), self.role,
                             st.altitude, self.altitude_target, tracking_tau=self.cfg.tracking_tau,
                             velocity_ne=st.velocity_ne)
        except ActionRefused as exc:
            self._failsafe(f"policy output refused: {exc}")
            return
        self.link.send_setpoint(sp)
        self.latency_s.append(time.perf_counter() - arrived)
        self.tick_wall.append(arrived)
        self.policy_ticks += 1
        self.last_action = action


    def _count_masked(self, fresh: int, own: int) -> None:
        """Add this tick's masked teammates: the others of the swarm (--swarm-size, else those ever heard) not fresh."""
        expected = (self.cfg.swarm_size - own) if self.cfg.swarm_size else len(self.bus.teammates)
        self.masked["teammates"] += max(0, expected - fresh)

    def _separate(self, action: np.ndarray, now: float) -> np.ndarray:
        """The separation filter (swarm_bridge.safety) on this vehicle's action: every teammate heard
        within safety.max_age_s at its sample's age, and the obstacle OBSTACLE_DISTANCE reports."""
        st = self.link.state
        own = st.world_state()
        heard = [tm for tm in self.bus.teammates.values() if tm.age_ms(now) <= self.cfg.safety.max_age_s * 1000.0]
        mates = np.array([tm.sample.z[0:4] for tm in heard], dtype=np.float64).reshape(1, -1, 4)
        ages = np.array([tm.age_ms(now) / 1000.0 for tm in heard]).reshape(1, -1)
        roles = np.array([tm.sample.role for tm in heard]).reshape(1, -1)
        rng, brg, fresh = st.proximity_now(now, self.sensor_stale_ms)
        seen = bool(fresh and math.isfinite(rng) and rng < SENSOR_RANGE)
        obstacle = np.array([[[own[0] + rng * math.cos(own[3] + brg), own[1] + rng * math.sin(own[3] + brg)]]]) if seen \
            else np.zeros((1, 0, 2))
        before = np.asarray(action, dtype=np.float64).reshape(1, 2)
        res = filter_actions(own[None], before, np.array([self.role]), mates, ages, np.ones(ages.shape, bool),
                             obstacle, np.ones((1, obstacle.shape[1]), bool), self.cfg.safety, mate_roles=roles)
        self.safety_stats.add(before, res)
        if res.intervened[0]:
            self.log.debug("uav %d safety: [u, omega] %.3f, %.3f -> %.3f, %.3f (%d neighbours%s)", self.cfg.uav_id,
                           before[0, 0], before[0, 1], res.action[0, 0], res.action[0, 1], int(res.neighbours[0]),
                           "" if res.feasible[0] else ", no safe action")
            return res.action[0]
        return action


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 3)

"""The emulator: N vehicles served by one asyncio loop, physics at a fixed tick of emulated time, real UDP links.

Owns time (emulated = speed x wall), the fleet's horizontal step (sim.emulator.airframes: the paper's unicycle or a
multirotor, vectorised), the dispatch of inbound MAVLink to the vehicle it names, telemetry streaming and the
episode clock."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from sim.config_schema import EMULATOR_SCHEMA
from sim.contract import LEADER, limits_for, world_to_ned
from sim.emulator.airframes import AirframeConfig, make_fleet
from sim.emulator.commands import handle_command, handle_set_mode
from sim.emulator.episode import Episode, VehicleTruth
from sim.emulator.mavlink import AUTOPILOT_COMPONENT, mavlink
from sim.emulator.modes import flavour as get_flavour
from sim.emulator.params import default_params
from sim.emulator.missions import MissionStore
from sim.emulator.services import ftp_decline, param_request_list, param_request_read, param_set, ping, timesync
from sim.emulator.setpoint_age import SetpointAges
from sim.emulator.setpoints import SetpointRejected, decode_setpoint
from sim.emulator.signing import SigningPolicy, key_for
from sim.emulator.spawning import swarm_spawn
from sim.emulator.fleet_telemetry import FAST, FleetTelemetry
from sim.emulator.telemetry import BUILDERS, DEFAULT_RATES, FAST_STREAMS, FleetSchedule, Geodetic, Snapshot, StreamSchedule
from sim.emulator.transport import Link, LinkCounters
from sim.emulator.vehicle import MAX_MAV_SYSID, MAX_TAKEOFF_ALT, MIN_TAKEOFF_ALT, Vehicle
from sim.emulator.wind import WindConfig
from sim.worlds import WorldConfig

MAX_CATCHUP_TICKS = 50  # physics ticks per wake; beyond that the emulator slips rather than stalls its links
SLIP_AFTER_S = 0.25  # wall seconds behind schedule before the clock is re-anchored (and the slip counted)
MAX_SLEEP_S = 0.05
HEARTBEAT_PERIOD_S = 1.0  # wall time: MAVSDK times a system out after 3 s of wall time without one
SIGNING_REFRESH_S = 1.0
CLAMP_TOLERANCE = 1e-3  # m/s, rad/s: a setpoint this close to a limit is on it (float32 on the wire)
MAX_EPISODE_STEPS = 1_000_000

# Messages that carry target_system / target_component; others are for everyone.
_TARGETED = {"COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
             "PARAM_SET", "REQUEST_DATA_STREAM", "MISSION_REQUEST_LIST", "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT",
             "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_ACK",
             "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET"}


@dataclass
class EmulatorConfig:
    """Everything that shapes an emulator run; the CLI flags map onto these one to one."""

    world: str | Path | WorldConfig = "world5"
    vehicles: int | None = None  # default: 1 leader + the world's followers
    flavour: str = "px4"
    speed: float = 1.0  # emulated seconds per wall second
    seed: int = 0
    host: str = "127.0.0.1"  # where the vehicle sockets bind
    bind_base: int = 14580  # vehicle i binds bind_base + i (0: an ephemeral port each)
    send_base: int | None = 14540  # vehicle i sends to send_base + i (None: only reply to senders)
    send_host: str = "127.0.0.1"
    bind_ports: list[int] | None = None  # explicit per-vehicle ports override the bases
    send_ports: list[int | None] | None = None
    gcs_port: int | None = None  # a second link per vehicle sending here (PX4 convention 14550)
    gcs_bind_base: int = 18570
    tick_hz: float = 50.0  # physics ticks per emulated second
    telemetry_hz: float = 50.0  # ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT per emulated second
    rates: dict[str, float] = field(default_factory=dict)  # per-message overrides, Hz of emulated time
    altitude_base: float = 20.0  # vehicle i cruises at altitude_base + altitude_step * i
    altitude_step: float = 2.0
    home: Geodetic = field(default_factory=Geodetic)
    truth_log: str | Path | None = None
    episode_steps: int | None = None  # default: the world's
    # A flying start: when the episode clock starts, every vehicle takes its spawn state (the few
    # decimetres it drifted during take-off undone, and the spawn speed instead of v_min), so the
    # episode begins exactly as the simulator's does. Off by default: a real vehicle starts from hover.
    start_at_spawn_state: bool = False
    signing_key: bytes | str | Path | None = None  # 32-byte key, or a key file ({sysid} for one per vehicle)
    allow_unsigned: bool = False
    # The airframe (sim.emulator.airframes). The API's default is the policy's unicycle, which every existing
    # caller flies; the swarm-emulator command line defaults to the multirotor its flavours announce.
    airframe: str = "unicycle"
    velocity_tau: float = 0.5  # s, multirotor velocity time constant
    tilt_max_deg: float | None = None  # multirotor tilt limit (None: the flavour's MPC_TILTMAX_AIR / ANGLE_MAX)
    accel_max: float | None = None  # m/s^2 cap on the multirotor's horizontal acceleration (None: tilt only)
    wind_speed: float = 0.0  # m/s steady wind
    wind_from_deg: float = 0.0  # compass direction it blows from
    wind_gust: float = 0.0  # m/s standard deviation of the gusts per axis
    wind_gust_tau: float = 2.0  # s correlation time of the gusts
    wind_seed: int | None = None  # None: the episode seed
    # "fleet": streamed telemetry framed for every vehicle in one vectorised pass (sim.emulator.fleet_telemetry);
    # "per-vehicle": pymavlink builds each message, as it must for signed links (and the scale benchmark's baseline)
    telemetry_path: str = "fleet"

    def airframe_config(self) -> AirframeConfig:
        wind = WindConfig(self.wind_speed, self.wind_from_deg, self.wind_gust, self.wind_gust_tau,
                          self.seed if self.wind_seed is None else self.wind_seed)
        return AirframeConfig(self.airframe, self.velocity_tau, self.tilt_max_deg, self.accel_max, wind=wind)

    def validate(self) -> None:
        """Range-check everything that does not depend on the world (validate_fleet does the rest)."""
        for key in ("speed", "tick_hz", "seed") + (("vehicles",) if self.vehicles is not None else ()):
            EMULATOR_SCHEMA[key].check(getattr(self, key), "emulator", key)  # the ranges swarm-sitl takes too
        if not (math.isfinite(self.telemetry_hz) and 0 <= self.telemetry_hz <= self.tick_hz):
            raise ValueError(f"telemetry_hz must be in [0, tick_hz = {self.tick_hz:g}] (one message per stream and "
                             f"tick at most), got {self.telemetry_hz}")
        for name, hz in self.rates.items():
            if not (math.isfinite(hz) and 0 <= hz <= self.tick_hz):
                raise ValueError(f"rate of {name} must be in [0, tick_hz = {self.tick_hz:g}] Hz, got {hz}")
        if self.flavour not in ("px4", "ardupilot"):
            raise ValueError(f"flavour must be 'px4' or 'ardupilot', got {self.flavour!r}")
        if self.telemetry_path not in ("fleet", "per-vehicle"):
            raise ValueError(f"telemetry_path must be 'fleet' or 'per-vehicle', got {self.telemetry_path!r}")
        if self.episode_steps is not None and not 1 <= self.episode_steps <= MAX_EPISODE_STEPS:
            raise ValueError(f"episode_steps must be in [1, {MAX_EPISODE_STEPS}], got {self.episode_steps}")
        for name in ("altitude_base", "altitude_step"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)}")
        for name in ("host", "send_host"):
            _check_host(name, getattr(self, name))
        self.home.validate()
        self.airframe_config().validate()

    def cruise_altitude(self, i: int) -> float:
        """Vehicle i's altitude: altitude_base + altitude_step * i, the ladder starting again from the base for the
        vehicles that would climb past MAX_TAKEOFF_ALT (or sink below MIN_TAKEOFF_ALT): 500 vehicles 2 m apart
        from 20 m fly 241 rungs, neighbours stay apart."""
        step = self.altitude_step
        if step == 0:
            return self.altitude_base
        room = (MAX_TAKEOFF_ALT - self.altitude_base) if step > 0 else (self.altitude_base - MIN_TAKEOFF_ALT)
        rungs = int(math.floor(room / abs(step) + 1e-9)) + 1
        return self.altitude_base + step * (i % rungs)

    def validate_fleet(self, n: int) -> None:
        """The checks that need the vehicle count: port blocks and the altitude ladder."""
        if not MIN_TAKEOFF_ALT <= self.altitude_base <= MAX_TAKEOFF_ALT:
            raise ValueError(f"altitude_base must be in [{MIN_TAKEOFF_ALT:g}, {MAX_TAKEOFF_ALT:g}] m, "
                             f"got {self.altitude_base:g}")
        if not abs(self.altitude_step) <= MAX_TAKEOFF_ALT - MIN_TAKEOFF_ALT:
            raise ValueError(f"altitude_step must be within +-{MAX_TAKEOFF_ALT - MIN_TAKEOFF_ALT:g} m, "
                             f"got {self.altitude_step:g}")
        _check_port_block("bind_base", self.bind_base, n, zero_ok=True)
        if self.send_base is not None:
            _check_port_block("send_base", self.send_base, n)
        if self.gcs_port is not None:
            _check_port_block("gcs_port", self.gcs_port, 1)
            _check_port_block("gcs_bind_base", self.gcs_bind_base, n, zero_ok=True)
        for name, ports in (("bind_ports", self.bind_ports), ("send_ports", self.send_ports)):
            if ports is None:
                continue
            if len(ports) != n:
                raise ValueError(f"{name} needs one port per vehicle ({n}), got {len(ports)}")
            for p in ports:
                if p is not None and not 0 <= p <= 65535:
                    raise ValueError(f"{name}: port {p} outside [0, 65535]")
        if self.signing_key is not None and not isinstance(self.signing_key, bytes):
            for sysid in range(1, n + 1):
                try:
                    key_for(self.signing_key, sysid)
                except OSError as exc:
                    raise ValueError(f"signing key {exc.filename}: {exc.strerror}") from None
                except UnicodeDecodeError:
                    raise ValueError(f"signing key {self.signing_key}: neither 32 raw bytes nor text") from None
        elif isinstance(self.signing_key, bytes) and len(self.signing_key) != 32:
            raise ValueError(f"signing key must be 32 bytes, got {len(self.signing_key)}")


def _check_port_block(name: str, base: int, n: int, zero_ok: bool = False) -> None:
    if zero_ok and base == 0:
        return
    if not 1 <= base <= 65536 - n:
        raise ValueError(f"{name} {base}: ports {base}..{base + n - 1} must lie in [1, 65535]")


def _check_host(name: str, host: str) -> None:
    import ipaddress
    if host == "localhost":
        return
    try:
        ok = ipaddress.ip_address(host).version == 4
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"{name} {host!r} is not an IPv4 address (the emulator speaks IPv4 UDP)")


def _add_counters(total: LinkCounters, more: LinkCounters) -> None:
    for f in dataclasses.fields(LinkCounters):
        setattr(total, f.name, getattr(total, f.name) + getattr(more, f.name))


class VehicleSession:
    """One vehicle with its links and stream schedule: the context command handling works in."""

    def __init__(self, emulator: "Emulator", vehicle: Vehicle, schedule: StreamSchedule):
        self.emulator, self.vehicle, self.schedule = emulator, vehicle, schedule
        self.links: list[Link] = []
        self.missions = MissionStore()

    @property
    def emu_time(self) -> float:
        return self.emulator.emu_time

    @property
    def now_wall(self) -> float:
        return time.monotonic()

    def snapshot(self) -> Snapshot:
        return self.emulator._snapshot(self.vehicle.index)

    def send_named(self, name: str, link: Link | None = None, snap: Snapshot | None = None) -> None:
        """Build message `name` now and send it on `link` (None: every link of the vehicle)."""
        snap = snap or self.snapshot()
        for lk in ([link] if link is not None else self.links):
            lk.send(BUILDERS[name](lk.mav, snap))

    def send_text(self, severity: int, text: str) -> None:
        for lk in self.links:
            lk.send(lk.mav.statustext_encode(severity, text[:50].encode()))

    def send_owed(self) -> None:
        """Queue what a state change owes: queued STATUSTEXT and an immediate heartbeat."""
        veh = self.vehicle
        while veh.texts:
            self.send_text(*veh.texts.pop(0))
        if veh.state_changed:
            veh.state_changed = False
            self.send_named("HEARTBEAT")


class Emulator:
    """N MAVLink vehicles over UDP. Use `await run()` inside a loop, or `start()` / `stop()` around a thread."""

    def __init__(self, config: EmulatorConfig | None = None, **overrides: Any):
        cfg = dataclasses.replace(config or EmulatorConfig(), **overrides)
        cfg.validate()
        self.config = cfg
        self.flavour = get_flavour(cfg.flavour)
        world_n = cfg.vehicles
        if world_n is None:
            from sim.worlds import load_world
            world_n = 1 + load_world(cfg.world).followers
        cfg.validate_fleet(world_n)
        self.spawn = swarm_spawn(cfg.world, world_n, cfg.seed)
        self.n = world_n
        self.roles = self.spawn.roles
        self.state = self.spawn.states.copy()
        self.state[:, 2] = 0.0  # landed: the spawn speed is the simulator's, a multirotor on the ground is at rest
        self.omega = np.zeros(self.n)
        self.airframe = cfg.airframe_config()
        self.tick = 1.0 / cfg.tick_hz
        self.emu_time = 0.0
        self.boot_wall = time.monotonic()
        # the GPS time of every vehicle: UNIX time at boot plus the emulated clock (so it runs at the emulator's speed)
        self.utc_epoch_us = int(time.time() * 1e6)
        self.slipped_s = 0.0
        self.setpoint_ages = SetpointAges()  # whether the agents answered in time (sim.emulator.setpoint_age)
        rates = dict(DEFAULT_RATES)
        rates.update({name: cfg.telemetry_hz for name in FAST_STREAMS})
        rates.update(cfg.rates)
        unknown = set(rates) - set(BUILDERS)
        if unknown:
            raise ValueError(f"unknown telemetry message(s) {sorted(unknown)}; known: {sorted(BUILDERS)}")
        self.sessions: list[VehicleSession] = []
        # stagger streams across vehicles so N vehicles do not all send in the same tick
        phases = np.arange(self.n) / max(self.n, 1) * (1.0 / max(cfg.telemetry_hz, 1.0))
        self.schedule = FleetSchedule(self.n, rates, phases)
        for i in range(self.n):
            role = int(self.roles[i])
            alt = cfg.cruise_altitude(i)
            veh = Vehicle(index=i, role=role, flavour=self.flavour,
                          params=default_params(cfg.flavour, i % MAX_MAV_SYSID + 1, limits_for(role), alt, self.airframe),
                          cruise_altitude=alt, home_altitude_amsl=cfg.home.alt, airframe=self.airframe.kind,
                          home=(float(self.spawn.states[i, 0]), float(self.spawn.states[i, 1])))
            self.sessions.append(VehicleSession(self, veh, self.schedule.row(i)))
        steps = cfg.episode_steps if cfg.episode_steps is not None else self.spawn.world.episode_steps
        self.episode = Episode(self.spawn.world, self.spawn.goal.copy(), self.spawn.obstacles.copy(),
                               self.spawn.obstacle_vel.copy(), self.spawn.obstacle_mask.copy(), int(steps),
                               Path(cfg.truth_log) if cfg.truth_log else None)
        self.fleet = make_fleet(self.airframe, self.roles, [s.vehicle for s in self.sessions])
        self.fast = FleetTelemetry(self) if cfg.signing_key is None and cfg.telemetry_path == "fleet" else None
        self.on_ready: Callable[[dict[str, Any]], None] | None = None
        self._closed_counters = LinkCounters()  # what links counted before they closed (the exit summary)
        self._links_open = False
        self._stopping = False
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._error: BaseException | None = None
        self.ready_info: dict[str, Any] = {}

    # ---- links -------------------------------------------------------------------------------------------
    def _signing_for(self, sysid: int, link_id: int) -> SigningPolicy | None:
        key = self.config.signing_key
        if key is None:
            return None
        raw = key if isinstance(key, bytes) else key_for(key, sysid)
        return SigningPolicy(raw, self.config.allow_unsigned, link_id)

    def open(self) -> None:
        """Bind every vehicle's sockets (raises OSError, with nothing left open, if a port is taken)."""
        if self._links_open:
            return
        cfg = self.config
        try:
            for i, sess in enumerate(self.sessions):
                sysid = sess.vehicle.mav_sysid
                bind = cfg.bind_ports[i] if cfg.bind_ports else (cfg.bind_base + i if cfg.bind_base else 0)
                if cfg.send_ports is not None:
                    send = cfg.send_ports[i]
                else:
                    send = cfg.send_base + i if cfg.send_base is not None else None
                target = (cfg.send_host, send) if send else None
                sess.links.append(Link(sysid, cfg.host, bind, target, self._signing_for(i + 1, 0), "api"))
                if cfg.gcs_port:
                    gbind = cfg.gcs_bind_base + i if cfg.gcs_bind_base else 0
                    sess.links.append(Link(sysid, cfg.host, gbind, (cfg.send_host, cfg.gcs_port),
                                           self._signing_for(i + 1, 1), "gcs"))
        except OSError:
            self._close_links()
            raise
        self._links_open = True
        self.ready_info = self._ready_banner()
        try:
            self.episode.open_log({k: v for k, v in self.ready_info.items() if k != "event"})
        except OSError as exc:
            self._close_links()
            raise ValueError(f"truth log {cfg.truth_log}: {exc.strerror or exc}") from None

    def _close_links(self) -> None:
        for sess in self.sessions:
            for lk in sess.links:
                lk.close()
                _add_counters(self._closed_counters, lk.counters)
            sess.links.clear()
        self._links_open = False

    def _ready_banner(self) -> dict[str, Any]:
        cfg = self.config
        vehicles = []
        for sess in self.sessions:
            veh, links = sess.vehicle, sess.links
            x, y, v0, psi = (float(a) for a in self.spawn.states[veh.index])
            vehicles.append({
                "sysid": veh.sysid, "role": "leader" if veh.role == LEADER else "follower",
                "bind_port": links[0].port, "send_port": links[0].target[1] if links[0].target else None,
                "gcs_bind_port": links[1].port if len(links) > 1 else None,
                "x": x, "y": y, "psi": psi, "spawn_speed": v0, "altitude": veh.cruise_altitude,
            })
        return {
            "event": "ready", "flavour": cfg.flavour, "world": self.spawn.world.name, "seed": cfg.seed,
            # the whole world, scoring options included: the truth log is scored under it (swarm_bridge.sitl.truthlog)
            "world_config": self.spawn.world.to_dict(),
            "speed": cfg.speed, "tick_hz": cfg.tick_hz, "telemetry_hz": cfg.telemetry_hz, "host": cfg.host,
            "gcs_port": cfg.gcs_port, "episode_steps": self.episode.episode_steps, "dt": 0.1,
            "home": dataclasses.asdict(cfg.home), "goal": self.spawn.goal.tolist(),
            "obstacles": self.episode.active_obstacles().tolist(),
            "obstacle_velocities": self.spawn.obstacle_vel[self.spawn.obstacle_mask].tolist(),
            "obstacle_motion": self.spawn.world.obstacle_motion, "signing": cfg.signing_key is not None,
            "truth_log": str(cfg.truth_log) if cfg.truth_log else None, "airframe": self.airframe_info(),
            "vehicles": vehicles,
        }

    def airframe_info(self) -> dict[str, Any]:
        a = self.airframe
        info: dict[str, Any] = {"kind": a.kind}
        if a.kind == "multirotor":
            info.update(velocity_tau=a.velocity_tau, tilt_max_deg=self.sessions[0].vehicle.tilt_limit_deg(),
                        accel_max=a.accel_max)
        if a.wind.enabled:
            info["wind"] = dataclasses.asdict(a.wind)
        return info

    # ---- state views ---------------------------------------------------------------------------------------
    def _snapshot(self, i: int) -> Snapshot:
        fleet = self.fleet
        tilt = (0.0, 0.0) if fleet.tilt is None else (float(fleet.tilt[i, 0]), float(fleet.tilt[i, 1]))
        return Snapshot(self.sessions[i].vehicle, self.state[i], float(self.omega[i]), self.spawn.states[i],
                        self.config.home, int(round(self.emu_time * 1000)),
                        self.episode.active_obstacles(), fleet.velocity(i, self.state), tilt, self.utc_epoch_us)

    def vehicle_state(self, i: int) -> dict[str, Any]:
        """Ground truth of vehicle i (index, sysid - 1): world x, y, v, psi, altitude, mode, armed."""
        veh = self.sessions[i].vehicle
        x, y, v, psi = (float(a) for a in self.state[i])
        return {"x": x, "y": y, "v": v, "psi": psi, "alt": veh.altitude, "mode": veh.mode, "armed": veh.armed,
                "landed_state": veh.landed_state}

    @property
    def truth_records(self) -> list[dict[str, Any]]:
        return self.episode.records

    def counters(self) -> dict[str, int]:
        """Totals over every link, open or already closed: received, dropped by cause, sent; and the setpoints the
        vehicles flew other than asked (clamped)."""
        total = dataclasses.replace(self._closed_counters)
        for sess in self.sessions:
            for lk in sess.links:
                _add_counters(total, lk.counters)
        out = dataclasses.asdict(total)
        out["dropped"] = total.dropped
        out["setpoints_clamped"] = sum(s.vehicle.setpoints_clamped for s in self.sessions)
        return out

    # ---- inbound -------------------------------------------------------------------------------------------
    def _on_readable(self, sess: VehicleSession, link: Link) -> None:
        for msg in link.receive():
            try:
                self._dispatch(sess, link, msg)
            except Exception:  # hostile values must never take the emulator down
                link.counters.rejected += 1
        sess.send_owed()
        for lk in sess.links:
            lk.flush()

    def _dispatch(self, sess: VehicleSession, link: Link, m) -> None:
        kind = m.get_type()
        veh = sess.vehicle
        src_sys, src_comp = m.get_srcSystem(), m.get_srcComponent()
        if kind == "HEARTBEAT":
            return
        if kind in _TARGETED:
            if m.target_system not in (0, veh.mav_sysid) or m.target_component not in (0, AUTOPILOT_COMPONENT):
                link.counters.wrong_target += 1
                return
        elif kind in ("SET_MODE", "FILE_TRANSFER_PROTOCOL") and m.target_system not in (0, veh.mav_sysid):
            link.counters.wrong_target += 1
            return
        if kind == "COMMAND_LONG":
            params = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
            self._ack(link, m.command, handle_command(sess, link, m.command, params), src_sys, src_comp)
        elif kind == "COMMAND_INT":
            params = [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
            self._ack(link, m.command, handle_command(sess, link, m.command, params), src_sys, src_comp)
        elif kind == "SET_MODE":
            self._ack(link, mavlink.MAV_CMD_DO_SET_MODE, handle_set_mode(sess, m), src_sys, src_comp)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(sess, link, m)
        elif kind in ("SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET"):
            link.counters.rejected += 1  # not emulated: counted, and said once, rather than ignored in silence
            veh.note_unsupported(f"{kind} is not emulated")
        elif kind == "PARAM_REQUEST_LIST":
            param_request_list(link, veh.params)
        elif kind == "PARAM_REQUEST_READ":
            param_request_read(link, veh.params, m)
        elif kind == "PARAM_SET":
            if not param_set(link, veh.params, m):
                link.counters.rejected += 1
        elif kind == "FILE_TRANSFER_PROTOCOL":
            ftp_decline(link, m, src_sys, src_comp)
        elif kind == "PING":
            ping(link, m, src_sys, src_comp)
        elif kind == "TIMESYNC":
            timesync(link, m)
        elif kind.startswith("MISSION_"):
            self._mission(sess, link, kind, m, (src_sys, src_comp))

    @staticmethod
    def _mission(sess: VehicleSession, link: Link, kind: str, m, partner: tuple[int, int]) -> None:
        store, now = sess.missions, time.monotonic()
        if kind == "MISSION_COUNT":
            store.on_count(link, m, partner, now)
        elif kind in ("MISSION_ITEM", "MISSION_ITEM_INT"):
            store.on_item(link, m, partner, now, kind == "MISSION_ITEM_INT")
        elif kind == "MISSION_REQUEST_LIST":
            store.on_request_list(link, m, partner)
        elif kind in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
            store.on_request(link, m, partner, kind == "MISSION_REQUEST_INT")
        elif kind == "MISSION_CLEAR_ALL":
            store.on_clear_all(link, m, partner)
        elif kind == "MISSION_SET_CURRENT":
            store.on_set_current(link, m, partner)
        # MISSION_ACK closes a download on the GCS side: nothing to answer

    @staticmethod
    def _ack(link: Link, command: int, result: int, src_sys: int, src_comp: int) -> None:
        link.send(link.mav.command_ack_encode(command, result, 0, 0, src_sys, src_comp))

    def _setpoint(self, sess: VehicleSession, link: Link, m) -> None:
        veh = sess.vehicle
        if not self.flavour.setpoint_mode_needs_stream and veh.mode != self.flavour.setpoint_mode:
            return  # ArduCopter ignores position targets outside GUIDED
        x, y, v, psi = self.state[veh.index]
        yaw_ned = float(world_to_ned(x, y, psi)[3])
        try:
            sp = decode_setpoint(m, yaw_ned, veh.altitude, (float(x), float(y)))
            if sp.kind == "position" and self.airframe.kind == "unicycle":
                raise SetpointRejected("the unicycle flies velocity or acceleration setpoints, not positions")
        except SetpointRejected:
            link.counters.rejected += 1
            return
        veh.note_setpoint(self._clamp(veh, sp))
        veh.receive_setpoint(sp, float(v), time.monotonic())
        self.setpoint_ages.add(int(round(self.emu_time * 1000)), int(m.time_boot_ms))

    def _clamp(self, veh: Vehicle, sp) -> str | None:
        """How the airframe will fly `sp` other than asked (None: as asked); clamps a target below the ground."""
        lim = veh.limits
        if sp.altitude_target is not None and sp.altitude_target < 0.0:
            sp.altitude_target = 0.0
            return "Setpoint below ground: clamped to the ground"
        if sp.kind == "velocity" and sp.position is None:
            floor = lim.v_min if self.airframe.kind == "unicycle" else 0.0
            if sp.speed < floor - CLAMP_TOLERANCE or sp.speed > lim.v_max + CLAMP_TOLERANCE:
                flown = min(max(sp.speed, floor), lim.v_max)
                return f"Setpoint {sp.speed:.1f} m/s flown at {flown:.1f} ({self.airframe.kind})"
        if sp.yaw_mode == "rate" and abs(sp.yaw_rate_ned) > lim.omega_max + CLAMP_TOLERANCE:
            return f"Yaw rate {math.degrees(abs(sp.yaw_rate_ned)):.0f} deg/s flown at {math.degrees(lim.omega_max):.0f}"
        return None

    # ---- time ----------------------------------------------------------------------------------------------
    def _physics(self, dt: float, now_wall: float) -> None:
        st = self.state
        guidance = [sess.vehicle.tick(x, y, v, psi, dt, now_wall) for sess, (x, y, v, psi) in zip(self.sessions, st.tolist())]
        self.state, self.omega = self.fleet.step(st, guidance, dt)
        self.emu_time += dt
        ep = self.episode
        if not ep.finished:
            all_flying = ep.started or all(s.vehicle.flying_setpoints(now_wall) for s in self.sessions)
            was_started = ep.started
            ep.advance(dt, self.emu_time, all_flying)
            if ep.started and not was_started and self.config.start_at_spawn_state:
                self.state = self.spawn.states.copy()
                self.fleet.reset_to(self.state)
            if ep.due(self.emu_time):
                truths = [VehicleTruth(s.vehicle.sysid, "leader" if s.vehicle.role == LEADER else "follower",
                                       *(float(a) for a in self.state[s.vehicle.index]), s.vehicle.altitude,
                                       s.vehicle.mode) for s in self.sessions]
                _, texts = ep.evaluate(self.emu_time, self.state, truths)
                for who, text in texts:
                    sev = mavlink.MAV_SEVERITY_NOTICE if who is None else mavlink.MAV_SEVERITY_CRITICAL
                    for s in (self.sessions if who is None else [self.sessions[who]]):
                        s.vehicle.say(sev, text)

    def _service(self, now_wall: float) -> None:
        beat = now_wall >= self._next_heartbeat
        if beat:  # streams go out at the physics tick they are due (run()); heartbeats at their wall-clock beat
            self._next_heartbeat = max(self._next_heartbeat + HEARTBEAT_PERIOD_S, now_wall - HEARTBEAT_PERIOD_S)
            self._send_streams(np.zeros((self.n, len(self.schedule.names)), dtype=bool), True)
        for sess in self.sessions:
            if beat:
                sess.vehicle.state_changed = False
            if sess.missions.upload is not None:
                sess.missions.service(now_wall)
            sess.send_owed()
            for lk in sess.links:
                lk.flush()
        if now_wall >= self._next_signing_refresh:
            self._next_signing_refresh = now_wall + SIGNING_REFRESH_S
            for sess in self.sessions:
                for lk in sess.links:
                    lk.refresh_signing_clock()

    def _send_streams(self, due: np.ndarray, beat: bool) -> None:
        """Queue the messages `due` (vehicle, stream) owes, and a HEARTBEAT of every vehicle on a beat."""
        names = self.schedule.names
        if self.fast is not None:  # the fleet's streams in one vectorised pass
            streams, rare = [], []
            for k in np.flatnonzero(due.any(axis=0)).tolist():
                (streams if names[k] in FAST else rare).append((names[k], np.flatnonzero(due[:, k])))
            if beat:
                streams.append(("HEARTBEAT", np.arange(self.n)))
            if streams:
                self.fast.queue(streams, int(round(self.emu_time * 1000)))
            for name, idx in rare:
                for i in idx.tolist():
                    self.sessions[i].send_named(name)
            return
        # signed links (or asked for): pymavlink frames (and signs) each message
        for i in np.flatnonzero(due.any(axis=1) | beat).tolist():
            sess = self.sessions[i]
            snap = sess.snapshot()
            for k in np.flatnonzero(due[i]).tolist():
                sess.send_named(names[k], None, snap)
            if beat:
                sess.send_named("HEARTBEAT", None, snap)

    async def run(self) -> None:
        """Serve until stop() (or request_stop()); sockets are closed on the way out."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self.open()
        for sess in self.sessions:
            for lk in sess.links:
                loop.add_reader(lk.fileno(), self._on_readable, sess, lk)
        speed, tick = self.config.speed, self.tick
        wall_anchor, emu_anchor = time.monotonic(), self.emu_time
        self._next_heartbeat = wall_anchor
        self._next_signing_refresh = wall_anchor
        self._ready.set()
        if self.on_ready is not None:
            self.on_ready(self.ready_info)
        try:
            while not self._stopping:
                now = time.monotonic()
                target = emu_anchor + (now - wall_anchor) * speed
                ticks = 0
                while self.emu_time + tick <= target + 1e-9 and ticks < MAX_CATCHUP_TICKS:
                    self._physics(tick, now)
                    ticks += 1
                    # the streams due at this tick, with this tick's state: a wake that came late (a busy machine)
                    # sends every message it owes, each as it would have been, in the datagram of this wake
                    self._send_streams(self.schedule.due(self.emu_time), False)
                if target - self.emu_time > SLIP_AFTER_S * speed:  # overloaded: drop time rather than burst
                    self.slipped_s += (target - self.emu_time) / speed
                    wall_anchor, emu_anchor = now, self.emu_time
                self._service(now)
                next_tick = wall_anchor + (self.emu_time + tick - emu_anchor) / speed
                await asyncio.sleep(min(max(next_tick - time.monotonic(), 0.0), MAX_SLEEP_S))
        finally:
            for sess in self.sessions:
                for lk in sess.links:
                    try:
                        loop.remove_reader(lk.fileno())
                    except (ValueError, OSError):
                        pass
            self._close_links()
            self.episode.close()

    def request_stop(self) -> None:
        """Ask run() to return at its next wake (safe from signal handlers and other threads)."""
        self._stopping = True

    # ---- thread helpers ------------------------------------------------------------------------------------
    def start(self, timeout: float = 10.0) -> "Emulator":
        """Run in a background thread; returns once the sockets are bound (raises what startup raised)."""
        def target() -> None:
            try:
                asyncio.run(self.run())
            except BaseException as exc:  # surfaced by start() / stop()
                self._error = exc
                self._ready.set()

        self._thread = threading.Thread(target=target, name="swarm-emulator", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            self.stop()
            raise TimeoutError("emulator did not become ready")
        if self._error is not None:
            raise self._error
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the background thread started by start() and release the ports."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> "Emulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

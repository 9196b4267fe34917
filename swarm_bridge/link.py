"""The MAVLink link to one flight controller: transport, heartbeat out, telemetry in, commands with ACK and retry.

URLs as users write them: udpin:0.0.0.0:14540, udpout:HOST:PORT, tcp:HOST:PORT, serial:/dev/ttyUSB0:57600, and
MAVSDK's udpin:// forms. The link is pinned to one flight controller: UDP goes through swarm_bridge.transport
(one peer address, never every past sender), and only the configured system/component (or that of the first
autopilot heartbeat) is listened to. Every message of that flight controller passes the reboot detector
(swarm_bridge.boot) before it updates the vehicle state. The socket's file descriptor is watched by the asyncio
loop (add_reader), so a read never blocks the control loop and a state message is handled the moment it arrives."""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass
from typing import Callable

from sim.signing_keys import load_key  # (one key-file format for the emulator and the agent)
from swarm_bridge.boot import BootMonitor
from swarm_bridge.mavlink_dialect import mavlink, mavutil
from swarm_bridge.modes import AutopilotFamily
from swarm_bridge.setpoints import Setpoint
from swarm_bridge.telemetry import VehicleState
from swarm_bridge.transport import PinnedUdp, TransportCounters, install_signing, refresh_signing_clock

AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
ONBOARD_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
HANDLERS = {"HEARTBEAT": "on_heartbeat", "SYS_STATUS": "on_sys_status", "EXTENDED_SYS_STATE": "on_extended_sys_state",
            "LOCAL_POSITION_NED": "on_local_position", "ATTITUDE": "on_attitude",
            "GLOBAL_POSITION_INT": "on_global_position", "OBSTACLE_DISTANCE": "on_obstacle_distance",
            "SYSTEM_TIME": "on_system_time",
            "DISTANCE_SENSOR": "on_distance_sensor"}
MAX_MESSAGES_PER_WAKE = 512  # a flood cannot starve the loop


class LinkError(RuntimeError):
    """The link cannot do what was asked (bad URL, no heartbeat, a command refused); the message says what."""


def parse_address(text: str, what: str = "address") -> tuple[str, int]:
    """HOST:PORT -> (host, port), or LinkError naming what is wrong."""
    host, _, port = text.strip().rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise LinkError(f"{what} {text!r}: expected HOST:PORT")
    return host, int(port)


def normalise_url(url: str) -> tuple[str, int | None]:
    """A user's connection URL -> (mavutil device string, baud or None)."""
    u = url.strip()
    for scheme in ("udpin", "udpout", "udp", "tcpin", "tcpout", "tcp", "serial"):
        if u.startswith(scheme + "://"):
            u = scheme + ":" + u[len(scheme) + 3:]
            break
    if u.startswith("tcpout:"):
        u = "tcp:" + u[len("tcpout:"):]
    if u.startswith("serial:"):
        dev, _, baud = u[len("serial:"):].rpartition(":")
        if not dev or not baud.isdigit():
            raise LinkError(f"serial URL {url!r}: expected serial:/dev/ttyUSB0:57600")
        return dev, int(baud)
    scheme, _, rest = u.partition(":")
    if scheme not in ("udpin", "udpout", "udp", "tcpin", "tcp") or rest.count(":") != 1:
        raise LinkError(f"connection URL {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                        "tcpin:HOST:PORT or serial:DEVICE:BAUD")
    host, _, port = rest.partition(":")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise LinkError(f"connection URL {url!r}: port {port!r} is not a port number")
    return u, None


@dataclass
class SigningConfig:
    """MAVLink 2 signing of the link: key file, and whether unsigned frames from the vehicle are accepted."""

    key_file: str
    allow_unsigned: bool = False


@dataclass
class LinkCounters:
    received: int = 0
    bad_data: int = 0  # undecodable frames, bad CRC or signature
    foreign: int = 0  # messages from other systems or components
    sent_setpoints: int = 0
    commands: int = 0
    command_retries: int = 0
    reboots: int = 0


class MavLink:
    """One vehicle's MAVLink connection, driven by the running asyncio loop."""

    def __init__(self, url: str, target_system: int | None = None, source_system: int = 245,
                 source_component: int = ONBOARD_COMPONENT, signing: SigningConfig | None = None,
                 heartbeat_period_s: float = 1.0, target_component: int = AUTOPILOT_COMPONENT,
                 peer: str | None = None):
        """`peer` (HOST:PORT) pins a udpin link to that flight controller address from the start."""
        self.url = url
        self.device, self.baud = normalise_url(url)
        self.peer = parse_address(peer, "flight controller address") if peer else None
        if self.peer is not None and not self.device.startswith(("udpin:", "udp:")):
            raise LinkError(f"a flight controller address only applies to udpin URLs, not {url!r}")
        self.target_system = target_system
        self.target_component = target_component
        self.source_system, self.source_component = source_system, source_component
        self.signing = signing
        self.heartbeat_period_s = heartbeat_period_s
        self.state = VehicleState()
        self.counters = LinkCounters()
        self.last_rx_wall = -math.inf  # monotonic time of the last message from the vehicle
        self.on_local_position: Callable[[float], None] | None = None  # called with the arrival perf_counter
        self.on_text: Callable[[int, str], None] | None = None
        self.on_reboot: Callable[[str], None] | None = None  # called from the read path, before the state updates
        self.boot = BootMonitor()
        self.transport_counters = TransportCounters()
        self._acks: dict[int, asyncio.Future] = {}
        self._heartbeat_seen: asyncio.Event | None = None
        self._conn = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._hb_task: asyncio.Task | None = None

    # ---- lifecycle --------------------------------------------------------------------------------------------
    async def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._heartbeat_seen = asyncio.Event()
        kw = {"baud": self.baud} if self.baud else {}
        scheme, _, rest = self.device.partition(":")
        try:
            if scheme in ("udpin", "udpout", "udp"):
                host, _, port = rest.rpartition(":")
                self._conn = PinnedUdp("udpout" if scheme == "udpout" else "udpin", host, int(port), self.peer,
                                       self.source_system, self.source_component, self._is_our_autopilot)
                self.transport_counters = self._conn.counters
            else:
                self._conn = mavutil.mavlink_connection(self.device, source_system=self.source_system,
                                                        source_component=self.source_component, autoreconnect=True,
                                                        **kw)
        except OSError as exc:
            raise LinkError(f"cannot open {self.url}: {exc}") from exc
        if self.signing is not None:
            try:
                key = load_key(self.signing.key_file)
            except (OSError, ValueError) as exc:
                self.close()
                raise LinkError(f"signing key {self.signing.key_file}: {exc}") from None
            install_signing(self._conn.mav, key, self.signing.allow_unsigned, self.transport_counters)
        fd = getattr(self._conn, "fd", None)
        if fd is None:
            raise LinkError(f"{self.url}: this transport has no file descriptor to watch")
        self._loop.add_reader(fd, self._on_readable)
        self._send_heartbeat()  # udpout peers learn our address from the first valid frame
        self._hb_task = asyncio.create_task(self._heartbeats())

    def close(self) -> None:
        if self._hb_task is not None:
            self._hb_task.cancel()
            self._hb_task = None
        if self._conn is not None:
            fd = getattr(self._conn, "fd", None)
            if self._loop is not None and fd is not None:
                try:
                    self._loop.remove_reader(fd)
                except (ValueError, OSError):
                    pass
            self._conn.close()
            self._conn = None
        for fut in self._acks.values():
            if not fut.done():
                fut.cancel()

    async def _heartbeats(self) -> None:
        while True:
            await asyncio.sleep(self.heartbeat_period_s)
            self._send_heartbeat()

    def _send_heartbeat(self) -> None:
        if self._conn is not None:
            refresh_signing_clock(self._conn.mav)
            self._conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                          mavlink.MAV_STATE_ACTIVE)

    # ---- inbound ----------------------------------------------------------------------------------------------
    def _on_readable(self) -> None:
        conn = self._conn
        for _ in range(MAX_MESSAGES_PER_WAKE):
            arrived = time.perf_counter()  # before the read: the latency budget includes parsing
            try:
                msg = conn.recv_msg()
            except OSError:
                break  # a TCP peer gone: autoreconnect retries on the next read
            if msg is None:
                break
            self._handle(msg, arrived)

    def _handle(self, msg, arrived: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counters.bad_data += 1
            return
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if self.target_system is None and self._is_our_autopilot(msg):
            self.target_system = src  # the first autopilot we hear is the one we fly
        if src != self.target_system or comp != self.target_component:
            self.counters.foreign += 1
            return
        self.counters.received += 1
        self.last_rx_wall = time.monotonic()
        reboot = self.boot.observe(kind, msg)
        if reboot is not None:
            self.counters.reboots += 1
            self.state.utc_offset_ms = None  # the boot clock restarted: the next SYSTEM_TIME maps it again
            if self.on_reboot is not None:
                self.on_reboot(reboot)
        handler = HANDLERS.get(kind)
        if handler is not None:
            try:
                getattr(self.state, handler)(msg)
            except ValueError as exc:  # e.g. an autopilot family the agent does not know
                raise LinkError(str(exc)) from exc
            if kind == "HEARTBEAT":
                self.state.sysid = src
                self._heartbeat_seen.set()
            elif kind == "LOCAL_POSITION_NED" and self.on_local_position is not None:
                self.on_local_position(arrived)
        elif kind == "COMMAND_ACK":
            fut = self._acks.get(msg.command)
            if fut is not None and not fut.done() and msg.result != mavlink.MAV_RESULT_IN_PROGRESS:
                fut.set_result(int(msg.result))
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
            self.state.texts.append((msg.severity, text))
            if self.on_text is not None:
                self.on_text(msg.severity, text)

    def _is_our_autopilot(self, msg) -> bool:
        """An autopilot HEARTBEAT of the configured system/component (any system when none is configured)."""
        return (msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == self.target_component
                and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
                and (self.target_system is None or msg.get_srcSystem() == self.target_system))

    @property
    def pinned_address(self) -> tuple[str, int] | None:
        """The flight controller's UDP address once pinned (None before, or on TCP / serial)."""
        return getattr(self._conn, "peer", None)

    def counter_dict(self) -> dict:
        from dataclasses import asdict

        return {**asdict(self.counters), **asdict(self.transport_counters)}

    async def wait_heartbeat(self, timeout_s: float) -> None:
        try:
            await asyncio.wait_for(self._heartbeat_seen.wait(), timeout_s)
        except asyncio.TimeoutError:
            raise LinkError(f"no autopilot heartbeat on {self.url} within {timeout_s:.0f} s") from None

    @property
    def family(self) -> AutopilotFamily:
        if self.state.family is None:
            raise LinkError("autopilot family unknown before the first heartbeat")
        return self.state.family

    # ---- outbound ---------------------------------------------------------------------------------------------
    async def command(self, command: int, *params: float, timeout_s: float = 1.0, retries: int = 3) -> int:
        """COMMAND_LONG with up to `retries` resends (confirmation counts up) until an ACK; returns the MAV_RESULT.
        TEMPORARILY_REJECTED is retried too. Raises LinkError when nothing answers."""
        if self.target_system is None or self._conn is None:
            raise LinkError("no vehicle to command yet")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        result = None
        for attempt in range(retries + 1):
            fut = self._loop.create_future()
            self._acks[command] = fut
            self.counters.commands += 1
            self.counters.command_retries += attempt > 0
            self._conn.mav.command_long_send(self.target_system, self.target_component, command, min(attempt, 255), *p)
            try:
                result = await asyncio.wait_for(fut, timeout_s)
            except asyncio.TimeoutError:
                continue
            finally:
                self._acks.pop(command, None)
            if result != mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
                return result
            await asyncio.sleep(timeout_s / 2)
        if result is None:
            raise LinkError(f"command {command} got no COMMAND_ACK after {retries + 1} tries")
        return result

    async def set_mode(self, mode: str, timeout_s: float = 1.0, retries: int = 3) -> int:
        """MAV_CMD_DO_SET_MODE for a mode name of the vehicle's family; returns the MAV_RESULT."""
        return await self.command(mavlink.MAV_CMD_DO_SET_MODE, *self.family.do_set_mode_params(mode),
                                  timeout_s=timeout_s, retries=retries)

    # ---- the flight controller's verbs, each in the family's dialect (modes.AutopilotFamily capability flags) ----
    async def arm(self) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM(1); the MAV_RESULT."""
        return await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    async def takeoff(self, altitude_m: float | None) -> int:
        """MAV_CMD_NAV_TAKEOFF to `altitude_m` above home (None: the flight controller's default); the MAV_RESULT.
        A family that reads param7 as AMSL (PX4) gets home + altitude, or NaN for its default."""
        st = self.state
        if self.family.takeoff_altitude_amsl:
            known = altitude_m is not None and st.home_amsl is not None
            return await self.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6),
                                      (st.home_amsl + altitude_m) if known else math.nan)
        return await self.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([0.0] * 6), altitude_m or 0.0)

    def takeoff_done(self, altitude_m: float | None) -> bool:
        """Airborne at the end of the takeoff: out of the TAKEOFF mode where the family ends it by a mode change,
        else at 95% of the requested altitude (or airborne at all with the default altitude)."""
        st = self.state
        if not st.airborne or not math.isfinite(st.altitude):
            return False
        if self.family.takeoff_ends_with_mode_change:
            return st.mode != "TAKEOFF"  # PX4 leaves TAKEOFF for HOLD at the takeoff altitude
        return altitude_m is None or st.altitude >= 0.95 * altitude_m

    async def start_setpoints(self) -> int:
        """The family's setpoint mode (OFFBOARD, GUIDED), where SET_POSITION_TARGET_LOCAL_NED is flown."""
        return await self.set_mode(self.family.setpoint_mode)

    async def hold(self) -> int:
        """The family's hold mode (HOLD, BRAKE): stop and keep the position."""
        return await self.set_mode(self.family.hold_mode)

    async def land(self) -> int:
        """MAV_CMD_NAV_LAND where the vehicle is (NaN: its current position and yaw)."""
        return await self.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

    def send_setpoint(self, sp: Setpoint) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED, now (non-blocking socket write)."""
        if self._conn is None or self.target_system is None:
            return
        t_ms = int(self.state.t_ms or 0) & 0xFFFFFFFF
        self._conn.mav.set_position_target_local_ned_send(
            t_ms, self.target_system, self.target_component, sp.frame, sp.type_mask, 0.0, 0.0, 0.0,
            sp.vn, sp.ve, sp.vd, sp.an, sp.ae, sp.ad, 0.0, sp.yaw_rate)
        self.counters.sent_setpoints += 1

    def silent_for(self) -> float:
        """Wall seconds since the vehicle was last heard."""
        return time.monotonic() - self.last_rx_wall

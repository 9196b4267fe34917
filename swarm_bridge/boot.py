"""Signs that the flight controller at the other end of the link is a new boot, not the one the agent armed.

A reboot (power cycle, watchdog reset, an emulator restarted on the same port) is a different vehicle state behind
the same address and system id: disarmed, on the ground, a fresh clock. Commanding it as if nothing happened would
fly a vehicle nobody prepared. Signs, from every message of the pinned flight controller:
  - time_boot_ms going backwards (ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, SYSTEM_TIME) by more than
    BACKSTEP_MS (a reordered datagram is not a reboot);
  - a HEARTBEAT reporting MAV_STATE_BOOT after the vehicle was up;
  - a disarm the agent did not ask for (it expects the vehicle armed from its arming on, until it commands a landing):
    this also catches a reboot whose new clock has already passed the old one (a long outage).
A clock that merely stalls (a starved emulator slips rather than stalls its links) is not a sign.
`observe` returns the reason of the first sign in a message, or None."""

from __future__ import annotations

from typing import Any

from swarm_bridge.mavlink_dialect import mavlink

BACKSTEP_MS = 500.0
TIME_FIELDS = {"ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "SYSTEM_TIME"}


class BootMonitor:
    """Per-link reboot detector. Set `expect_armed` while the vehicle must stay armed."""

    def __init__(self) -> None:
        self.expect_armed = False
        self.reboots = 0
        self.heartbeats = 0  # heartbeats and time-bearing messages seen: a restored link is judged only on both
        self.clock_messages = 0
        self._last_ms: float | None = None
        self._up = False

    def _reboot(self, reason: str) -> str:
        self.reboots += 1
        return reason

    def observe(self, kind: str, msg: Any) -> str | None:
        if kind == "HEARTBEAT":
            self.heartbeats += 1
            status = int(getattr(msg, "system_status", 0))
            if status == mavlink.MAV_STATE_BOOT and self._up:
                self._up = False
                return self._reboot("the heartbeat reports MAV_STATE_BOOT")
            if status != mavlink.MAV_STATE_BOOT:
                self._up = True
            if self.expect_armed and not int(msg.base_mode) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
                self.expect_armed = False
                return self._reboot("the vehicle disarmed without being asked to")
            return None
        if kind not in TIME_FIELDS:
            return None
        t = float(msg.time_boot_ms)
        self.clock_messages += 1
        last = self._last_ms
        self._last_ms = t if last is None else max(last, t)
        if last is None:
            return None
        if t < last - BACKSTEP_MS:
            self._last_ms = t
            return self._reboot(f"time_boot_ms went back from {last:.0f} to {t:.0f}")
        return None

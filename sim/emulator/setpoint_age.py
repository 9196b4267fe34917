"""How old each setpoint is when it reaches the vehicle: the emulator's account of whether the agents kept up.

The simulator applies the action chosen from the state of step k over the whole of step k. In SITL the setpoint
leaves the agent some wall time after the state did; until it arrives the vehicle flies the previous one. On a
machine that starves the agents (more processes than cores, a hypervisor taking its share) that wait grows to a
large part of a control period although the emulator itself keeps its clock, so the emulator's slip alone does
not say whether a SITL run flew the policy on the flight stack's timing.

swarm-agent stamps SET_POSITION_TARGET_LOCAL_NED.time_boot_ms with the time_boot_ms of the state it answers
(`swarm_bridge.link.MavLink.send_setpoint`); the age is the vehicle's clock on arrival minus that stamp, in
emulated milliseconds. Other clients (MAVSDK, MAVProxy) stamp their own clocks: a stamp outside 0..MAX_PLAUSIBLE_MS
of ours, or 0 (unstamped), is counted as unmatched, not as an age."""

from __future__ import annotations

import numpy as np

from sim.contract import DT

# (decision) a setpoint older than half a control period is late: the vehicle flew the previous action for more
# than half of the step the new one was chosen for
LATE_MS = 0.5 * DT * 1000.0
MAX_PLAUSIBLE_MS = 10_000
_BIN_MS = 5  # histogram resolution; the emulator's own tick (20 ms at 50 Hz) is coarser


class SetpointAges:
    """A histogram of setpoint ages in emulated ms, 5 ms bins up to MAX_PLAUSIBLE_MS."""

    def __init__(self) -> None:
        self.counts = np.zeros(MAX_PLAUSIBLE_MS // _BIN_MS + 1, dtype=np.int64)
        self.unmatched = 0
        self.late = 0

    def add(self, now_ms: int, stamp_ms: int) -> None:
        age = (int(now_ms) - int(stamp_ms)) & 0xFFFFFFFF  # both uint32 on the wire
        if stamp_ms == 0 or age > MAX_PLAUSIBLE_MS:  # unstamped, another client's clock, or a stamp from our future
            self.unmatched += 1
            return
        self.counts[age // _BIN_MS] += 1
        self.late += age > LATE_MS

    def _quantile(self, q: float) -> float | None:
        n = int(self.counts.sum())
        if n == 0:
            return None
        k = int(np.searchsorted(np.cumsum(self.counts), q * n, side="left"))
        return float(k * _BIN_MS)  # the bin's lower edge: ages are reported to 5 ms

    def summary(self) -> dict:
        """count, p50 / p99 / max (ms, to the 5 ms bin), late (older than LATE_MS) and its share, unmatched."""
        n = int(self.counts.sum())
        nz = np.flatnonzero(self.counts)
        return {"count": n, "p50_ms": self._quantile(0.5), "p99_ms": self._quantile(0.99),
                "max_ms": float(nz[-1] * _BIN_MS) if nz.size else None, "late_ms": LATE_MS, "late": self.late,
                "late_share": self.late / n if n else 0.0, "unmatched": self.unmatched}

"""How late a teammate's sample arrived, beyond the quickest delivery seen from that teammate lately.

The vehicles share no clock (each flight controller counts time_boot_ms from its own boot), so a receiver cannot
read a sample's one-way transit time from its stamp. What it can read is the difference between the sample's
arrival on its own clock and the sender's stamp: that is transit plus a clock offset that is the same for every
sample of the sender. The smallest difference seen over the last WINDOW_MS is the quickest delivery; a sample
whose difference exceeds it by L ms arrived L ms later than that one (a queue, a burst of retransmissions, a
congested link, a sender that stalled between reading its state and publishing it). The agent adds L to the
sample's age, so the staleness failsafe and the separation filter's uncertainty see how old the state really is.

What this cannot see: the quickest delivery's own transit (a constant base latency is invisible without a shared
clock; when both vehicles have GPS time, the sample is stamped in it instead and `utc_transit_ms` reads the whole
transit); and clock drift between two vehicles is absorbed only through the window (a few ppm: negligible). A
sender that restarts its clock (reboot) makes its samples look late until its old minimum leaves the window:
for up to WINDOW_MS it is masked, which is the safe side."""

from __future__ import annotations

from collections import deque

WRAP = 2**32  # the bus header's t_ms is a u32

WINDOW_MS = 5000.0  # receiver's vehicle time over which the quickest delivery is remembered


class LatenessTracker:
    """Per sender: the windowed minimum of (arrival - stamp), and each new sample's lateness against it.

    Not thread-safe on its own; the bus calls it from its (serialised) per-key callback."""

    def __init__(self, window_ms: float = WINDOW_MS) -> None:
        self.window_ms = window_ms
        # per sender, (arrival, offset) pairs with increasing offsets: the front is the window's minimum
        self._mins: dict[int, deque[tuple[float, float]]] = {}

    def observe(self, sender: int, arrived_ms: float | None, stamp_ms: int) -> float:
        """The sample's lateness in ms (>= 0) beyond the quickest delivery from `sender` within the window; 0 when
        the receiver's clock is unknown."""
        if arrived_ms is None:
            return 0.0
        offset = arrived_ms - float(stamp_ms)
        q = self._mins.setdefault(sender, deque())
        while q and q[0][0] < arrived_ms - self.window_ms:  # older than the window
            q.popleft()
        while q and q[-1][1] >= offset:  # never the minimum again while this sample is in the window
            q.pop()
        q.append((arrived_ms, offset))
        return offset - q[0][1]

    def forget(self, sender: int) -> None:
        self._mins.pop(sender, None)


def utc_transit_ms(receiver_utc_ms: float, stamp_utc_ms: int) -> float:
    """Transit time of a sample stamped with the sender's UNIX time in ms modulo 2^32 (FLAG_UTC_CLOCK), read on the
    receiver's UNIX time: the wrapped difference, >= 0 (a stamp ahead of the receiver's clock is clock error, and
    reads as no delay: the same as without a shared clock)."""
    d = (receiver_utc_ms - float(stamp_utc_ms)) % WRAP
    if d >= WRAP / 2:  # the stamp is ahead of us
        return 0.0
    return d

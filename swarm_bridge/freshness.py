"""Freshness of signed bus samples: per stream (sender, kind), a counter is accepted only if it is newer than the last
accepted one and not further ahead of it than the time since then allows.

Counters are the sender's microseconds (swarm_bridge.auth.Signer), so a counter may run ahead of the last accepted
one by the time that passed on the receiver since it was accepted, plus FUTURE_SLACK_S. That time is the larger of
the receiver's vehicle clock (time_boot_ms: it runs at the emulator's speed) and its wall clock, so the bound holds
at any --speed and needs no clock shared between vehicles.

    replay: counter <= last accepted (a recorded sample played again, or one overtaken)
    future: counter beyond the window (a counter nobody honest can have yet)

A far-future counter is refused without moving anything, so one forged (or stolen-key) huge counter cannot lock
the real sender out. The one way a stream's reference moves forward by more than the window is REANCHOR_S: a sender
whose signed samples have all been refused as "future" for that long, with nothing accepted meanwhile, is taken at
its newest counter. That is a restarted sender whose clock stepped, or a first contact that happened to be an old
recording: both recover within REANCHOR_S instead of never."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable, Hashable

FUTURE_SLACK_S = 1.0
RATE_TOLERANCE = 1.05  # the sender's clock may run a few percent faster than the receiver's
REANCHOR_S = 2.0


@dataclass
class _Stream:
    last: int
    wall: float
    vehicle: float | None
    future_since: tuple[float, float | None] | None = None
    future_max: int = 0


class Freshness:
    """The last accepted counter of every stream a receiver hears; thread-safe (Zenoh calls back on several threads)."""

    def __init__(self, vehicle_clock: Callable[[], float | None] = lambda: None,
                 wall_clock: Callable[[], float] = time.monotonic):
        self.vehicle_clock, self.wall_clock = vehicle_clock, wall_clock
        self._streams: dict[Hashable, _Stream] = {}
        self._lock = threading.Lock()

    def _elapsed_s(self, wall0: float, vehicle0: float | None, wall: float, vehicle: float | None) -> float:
        e = wall - wall0
        if vehicle is not None and vehicle0 is not None and vehicle >= vehicle0:
            e = max(e, (vehicle - vehicle0) / 1000.0)
        return max(0.0, e)

    def check(self, stream: Hashable, counter: int) -> str | None:
        """None when accepted (and remembered), else the refusal reason ("replay" or "future")."""
        wall, vehicle = self.wall_clock(), self.vehicle_clock()
        with self._lock:
            s = self._streams.get(stream)
            if s is None:  # first contact: nothing to compare with
                self._streams[stream] = _Stream(counter, wall, vehicle)
                return None
            if counter <= s.last:
                return "replay"
            window_us = (self._elapsed_s(s.wall, s.vehicle, wall, vehicle) * RATE_TOLERANCE + FUTURE_SLACK_S) * 1e6
            if counter - s.last <= window_us:
                self._streams[stream] = _Stream(counter, wall, vehicle)
                return None
            if s.future_since is None:
                s.future_since, s.future_max = (wall, vehicle), counter
                return "future"
            if counter > s.future_max and self._elapsed_s(*s.future_since, wall, vehicle) >= REANCHOR_S:
                self._streams[stream] = _Stream(counter, wall, vehicle)
                return None
            s.future_max = max(s.future_max, counter)
            return "future"

    def last(self, stream: Hashable) -> int | None:
        with self._lock:
            s = self._streams.get(stream)
            return None if s is None else s.last

"""Signed bus samples: every payload on swarm/<swarm>/... travels inside an envelope that names its sender, carries a
counter and an Ed25519 signature over the key expression and everything before the signature.

Envelope (little-endian, 13-byte header, then the payload, then 64 bytes of signature):
    magic b"SG" | version u8 | sender id u16 | counter u64 | payload | signature[64]

A receiver accepts a sample only when, in this order (cheap checks first, state changed last):
  1. it is an envelope of this version ("unsigned", "auth_version");
  2. the sender is in the roster ("unknown_sender"), the key belongs to it ("sender_key": a vehicle signs only its
     own swarm/<s>/uav/<id>/... keys) and its role may publish there ("role": only the ground station sets the
     mission; the payload's leader/follower role is checked by the bus against the roster too);
  3. the roster's public key for that id verifies the signature ("bad_signature");
  4. the counter is fresh (swarm_bridge.freshness: "replay", "future").
Failed samples are refused with the reason as AuthError.reason, which the bus counts."""

from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from swarm_bridge.freshness import Freshness
from swarm_bridge.keys import Member, Roster, load_private_key, load_roster

MAGIC = b"SG"
VERSION = 1
ENVELOPE = struct.Struct("<2sBHQ")
SIG_LEN = 64
KINDS = ("obs", "status", "mission")


class AuthError(ValueError):
    """A sample refused by authentication; `reason` is the counter it is tallied under."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def _to_sign(key_expr: str, body: bytes | memoryview) -> bytes:
    # the key expression is signed too: a sample cannot be moved to another key, swarm or kind
    return key_expr.encode() + b"\x00" + bytes(body)


class Signer:
    """Seals this member's samples. The counter starts at the wall clock in microseconds and only ever grows, so a
    restarted member's counters stay above its previous run's without anything stored."""

    def __init__(self, member_id: int, private_key: Ed25519PrivateKey):
        self.member_id = member_id
        self._key = private_key
        self._counter = 0
        self._lock = threading.Lock()  # the control loop and the watchdog publish from the same loop, tests from threads

    def next_counter(self) -> int:
        with self._lock:
            self._counter = max(self._counter + 1, time.time_ns() // 1000)
            return self._counter

    def seal(self, key_expr: str, payload: bytes) -> bytes:
        body = ENVELOPE.pack(MAGIC, VERSION, self.member_id, self.next_counter()) + payload
        return body + self._key.sign(_to_sign(key_expr, body))


class Verifier:
    """Checks samples against a roster; `clock` is the receiver's vehicle clock (ms, or None before it has one)."""

    def __init__(self, roster: Roster, clock: Callable[[], float | None] = lambda: None):
        self.roster = roster
        self.freshness = Freshness(clock)

    def open(self, key_expr: str, data: bytes, kind: str, key_id: int | None = None) -> tuple[Member, memoryview]:
        """(sender, payload) of a sample on `key_expr` of `kind` (obs | status | mission); `key_id` is the uav id the
        key names (obs, status). Raises AuthError."""
        if len(data) < ENVELOPE.size + SIG_LEN:
            raise AuthError("unsigned", f"{len(data)} bytes cannot hold an envelope and a signature")
        magic, version, sender, counter = ENVELOPE.unpack_from(data)
        if magic != MAGIC:
            raise AuthError("unsigned", "not a signed sample")
        if version != VERSION:
            raise AuthError("auth_version", f"envelope version {version}, this build reads {VERSION}")
        member = self.roster.members.get(sender)
        if member is None:
            raise AuthError("unknown_sender", f"id {sender} is not in the roster of swarm {self.roster.swarm!r}")
        if kind == "mission":
            if member.role != "ground":
                raise AuthError("role", f"id {sender} ({member.role}) may not set the mission")
        elif key_id != sender:
            raise AuthError("sender_key", f"id {sender} signed a sample on uav {key_id}'s key")
        elif member.role == "ground":
            raise AuthError("role", "the ground station publishes no vehicle samples")
        body = memoryview(data)[:-SIG_LEN]
        try:
            member.public_key.verify(bytes(data[-SIG_LEN:]), _to_sign(key_expr, body))
        except InvalidSignature:
            raise AuthError("bad_signature", f"signature of id {sender} does not verify") from None
        reason = self.freshness.check((sender, kind), counter)
        if reason is not None:
            raise AuthError(reason, f"counter {counter} of id {sender} on {kind}")
        return member, body[ENVELOPE.size:]


@dataclass
class BusAuth:
    """One member's signing key and the roster it verifies others against."""

    roster: Roster
    signer: Signer
    key_dir: Path

    @classmethod
    def from_key_dir(cls, key_dir: str | Path, member_id: int) -> "BusAuth":
        roster = load_roster(key_dir)
        return cls(roster, Signer(member_id, load_private_key(key_dir, member_id, roster)), Path(key_dir))

    def verifier(self, clock: Callable[[], float | None] = lambda: None) -> Verifier:
        return Verifier(self.roster, clock)

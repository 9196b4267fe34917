"""MAVLink 2 signing per vehicle: each vehicle's key file and the allow-unsigned policy (MAVSDK cannot sign, so it is
explicit). The key-file format itself is sim.signing_keys, shared with the onboard link.

A badly signed frame is always rejected; an unsigned one only when the policy does not allow it."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from sim.signing_keys import load_key

if TYPE_CHECKING:
    from sim.emulator.mavlink import mavlink
    from sim.emulator.transport import LinkCounters

SIGNING_EPOCH = 1_420_070_400  # 2015-01-01 UTC, the MAVLink signing timestamp origin


def signing_timestamp(now: float | None = None) -> int:
    """The MAVLink signing timestamp (10 us units since 2015-01-01) of a wall-clock time."""
    return int(((time.time() if now is None else now) - SIGNING_EPOCH) * 100_000)


def key_for(spec: str | Path, sysid: int) -> bytes:
    """The key of one vehicle: `spec` may contain {sysid} to give each vehicle its own file."""
    return load_key(str(spec).replace("{sysid}", str(sysid)))


@dataclass
class SigningPolicy:
    """Signing of one link: its key, and whether unsigned frames are let through."""

    key: bytes
    allow_unsigned: bool = False
    link_id: int = 0

    def install(self, mav: mavlink.MAVLink, counters: LinkCounters) -> None:
        """Sign everything `mav` sends and check what it receives; rejections are counted by the caller."""
        if len(self.key) != 32:
            raise ValueError("signing key must be 32 bytes")
        mav.signing.secret_key = self.key
        mav.signing.link_id = self.link_id
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp()
        seen_bad = [0]

        def allow(m: mavlink.MAVLink, msg_id: int) -> bool:
            # pymavlink asks this for unsigned frames and for frames whose signature failed; the latter show up as
            # a new badsig count, and are refused whatever the policy.
            if m.signing.badsig_count != seen_bad[0]:
                seen_bad[0] = m.signing.badsig_count
                return False
            return self.allow_unsigned

        mav.signing.allow_unsigned_callback = allow

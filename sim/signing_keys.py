"""The MAVLink 2 signing key-file format, the one both the emulator (sim.emulator.signing) and the onboard link
(swarm_bridge.link) read, so a key file made for one is the other's too (docs/mavlink.md).

A key file holds 32 raw bytes, or 64 hex digits, or else a passphrase whose SHA-256 is the key (as MAVProxy derives
it). It lives in `sim` because `sim` imports nothing of swarm_bridge, while swarm_bridge may import `sim`."""

from __future__ import annotations

import hashlib
from pathlib import Path


def load_key(path: str | Path) -> bytes:
    """A 32-byte secret key from a file: 32 raw bytes, 64 hex digits, or a passphrase (SHA-256 of it, as MAVProxy)."""
    data = Path(path).read_bytes()
    if len(data) == 32:
        return data
    text = data.decode("utf-8", errors="strict").strip()
    if not text:
        raise ValueError(f"{path}: empty signing key file")
    try:
        raw = bytes.fromhex(text)
        if len(raw) == 32:
            return raw
    except ValueError:
        pass
    return hashlib.sha256(text.encode()).digest()

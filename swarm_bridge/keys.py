"""A swarm's key directory: one Ed25519 key pair per member (every vehicle and the ground station) and the public
roster that says which id holds which role and which public key. `swarm-keys` writes one; the agent, the ground
station and swarm-sitl read it.

    swarm-keys --swarm alpha --vehicles 6 --out keys/alpha

Layout: DIR/roster.json (public: give it to every member) and DIR/uav<ID>.key, DIR/ground.key (private: each goes
to its own member only; written 0600). Vehicle ids are 1..N, id 1 is the leader, the ground station is id 0."""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

ROSTER_NAME = "roster.json"
ROSTER_FORMAT = "swarm-bridge-roster"
ROSTER_VERSION = 1
GROUND_ID = 0
ROLES = ("leader", "follower", "ground")
MAX_VEHICLES = 1000


class KeyDirError(ValueError):
    """A key directory or key file that cannot be used; the message names the file and what is wrong."""



@dataclass(frozen=True)
class Member:
    id: int
    role: str  # leader | follower | ground
    public_key: Ed25519PublicKey


@dataclass(frozen=True)
class Roster:
    """Who is in the swarm: id -> role and public key. There is exactly one leader and one ground station."""

    swarm: str
    members: dict[int, Member]

    @property
    def leader_id(self) -> int:
        return next(m.id for m in self.members.values() if m.role == "leader")

    @property
    def ground_id(self) -> int:
        return next(m.id for m in self.members.values() if m.role == "ground")

    def vehicle_ids(self) -> list[int]:
        return sorted(i for i, m in self.members.items() if m.role != "ground")


def key_file_name(member_id: int, role: str) -> str:
    return "ground.key" if role == "ground" else f"uav{member_id}.key"


def _raw_public(key: Ed25519PublicKey) -> bytes:
    from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

    return key.public_bytes(Encoding.Raw, PublicFormat.Raw)


def _raw_private(key: Ed25519PrivateKey) -> bytes:
    from cryptography.hazmat.primitives.serialization import Encoding, NoEncryption, PrivateFormat

    return key.private_bytes(Encoding.Raw, PrivateFormat.Raw, NoEncryption())


def make_key_dir(out: str | Path, swarm: str, vehicles: int, force: bool = False) -> Roster:
    """Create the key pairs and the roster of a swarm of `vehicles` (id 1 the leader) plus its ground station."""
    if not swarm or "/" in swarm or "*" in swarm or "$" in swarm:
        raise KeyDirError(f"swarm name {swarm!r} must be non-empty and hold no '/', '*' or '$' (it is a Zenoh key part)")
    if not 1 <= vehicles <= MAX_VEHICLES:
        raise KeyDirError(f"--vehicles must be in [1, {MAX_VEHICLES}], got {vehicles}")
    out = Path(out)
    if (out / ROSTER_NAME).exists() and not force:
        raise KeyDirError(f"{out / ROSTER_NAME} exists; refusing to overwrite a swarm's keys (use --force)")
    out.mkdir(parents=True, exist_ok=True)
    roles = {GROUND_ID: "ground", 1: "leader"} | {i: "follower" for i in range(2, vehicles + 1)}
    members, doc = {}, []
    for mid, role in roles.items():
        priv = Ed25519PrivateKey.generate()
        path = out / key_file_name(mid, role)
        # the private key is written readable by its owner only, from the first byte on
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(_raw_private(priv).hex() + "\n")
        os.chmod(path, 0o600)
        members[mid] = Member(mid, role, priv.public_key())
        doc.append({"id": mid, "role": role, "public_key": _raw_public(priv.public_key()).hex()})
    (out / ROSTER_NAME).write_text(json.dumps({"format": ROSTER_FORMAT, "version": ROSTER_VERSION, "swarm": swarm,
                                               "members": doc}, indent=2) + "\n")
    return Roster(swarm, members)


def load_roster(key_dir: str | Path) -> Roster:
    """Read and validate DIR/roster.json."""
    path = Path(key_dir) / ROSTER_NAME
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise KeyDirError(f"{path}: no roster (make a key directory with swarm-keys)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise KeyDirError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != ROSTER_FORMAT:
        raise KeyDirError(f"{path}: 'format' must be {ROSTER_FORMAT!r}")
    if doc.get("version") != ROSTER_VERSION:
        raise KeyDirError(f"{path}: roster version {doc.get('version')!r} is not supported (this build reads "
                          f"{ROSTER_VERSION})")
    swarm = doc.get("swarm")
    if not isinstance(swarm, str) or not swarm:
        raise KeyDirError(f"{path}: 'swarm' must be a non-empty string")
    entries = doc.get("members")
    if not isinstance(entries, list) or not entries:
        raise KeyDirError(f"{path}: 'members' must be a non-empty list")
    members: dict[int, Member] = {}
    for k, e in enumerate(entries):
        where = f"{path}: members[{k}]"
        if not isinstance(e, dict):
            raise KeyDirError(f"{where} is not an object")
        mid, role, pub = e.get("id"), e.get("role"), e.get("public_key")
        if not isinstance(mid, int) or isinstance(mid, bool) or not 0 <= mid <= 65535:
            raise KeyDirError(f"{where}: id {mid!r} must be an integer in [0, 65535]")
        if mid in members:
            raise KeyDirError(f"{where}: id {mid} appears twice")
        if role not in ROLES:
            raise KeyDirError(f"{where}: role {role!r} must be one of {list(ROLES)}")
        try:
            raw = bytes.fromhex(pub) if isinstance(pub, str) else b""
            key = Ed25519PublicKey.from_public_bytes(raw)
        except ValueError:
            raise KeyDirError(f"{where}: public_key must be 64 hex digits (a raw Ed25519 public key)") from None
        members[mid] = Member(mid, role, key)
    for role in ("leader", "ground"):
        n = sum(m.role == role for m in members.values())
        if n != 1:
            raise KeyDirError(f"{path}: the roster must name exactly one {role}, it names {n}")
    return Roster(swarm, members)


def load_private_key(key_dir: str | Path, member_id: int, roster: Roster) -> Ed25519PrivateKey:
    """This member's private key, checked against the roster's public key for its id."""
    member = roster.members.get(member_id)
    if member is None:
        raise KeyDirError(f"{Path(key_dir) / ROSTER_NAME}: id {member_id} is not in the roster of swarm "
                          f"{roster.swarm!r} (members: {sorted(roster.members)})")
    path = Path(key_dir) / key_file_name(member_id, member.role)
    try:
        text = path.read_text().strip()
    except FileNotFoundError:
        raise KeyDirError(f"{path}: no private key for id {member_id} in this key directory") from None
    except UnicodeDecodeError:
        raise KeyDirError(f"{path}: not a key file (64 hex digits expected)") from None
    try:
        priv = Ed25519PrivateKey.from_private_bytes(bytes.fromhex(text))
    except ValueError:
        raise KeyDirError(f"{path}: not a key file (64 hex digits expected)") from None
    probe = b"swarm-bridge key check"
    try:
        member.public_key.verify(priv.sign(probe), probe)
    except InvalidSignature:
        raise KeyDirError(f"{path}: this private key does not belong to id {member_id}'s public key in the roster") from None
    return priv


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="swarm-keys", description=__doc__.split("\n\n")[0])
    p.add_argument("--swarm", required=True, help="swarm name (the Zenoh key prefix swarm/<name>/)")
    p.add_argument("--vehicles", type=int, required=True, help="vehicles in the swarm: id 1 the leader, 2..N followers")
    p.add_argument("--out", required=True, help="key directory to create")
    p.add_argument("--force", action="store_true", help="replace the keys of an existing directory")
    a = p.parse_args(argv)
    try:
        roster = make_key_dir(a.out, a.swarm, a.vehicles, a.force)
    except (KeyDirError, OSError) as exc:
        print(f"swarm-keys: {exc}", file=sys.stderr)
        return 2
    print(f"swarm-keys: swarm {roster.swarm!r}: {a.out}/{ROSTER_NAME} (public, for every member), "
          f"ground.key and uav1.key..uav{a.vehicles}.key (private, one per member)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

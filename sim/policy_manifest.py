"""The exported policy's manifest: what the ONNX files expect and produce, checked on load.

Written by `swarm-export` next to leader.onnx and follower.onnx; read by the evaluator and the
onboard agent, which refuse a manifest they do not understand with a message that says why."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.contract import DT, FOLLOWER, LEADER, OBS_UNITS, PROFILES, limits_for, obs_fields

FORMAT = "swarm-bridge-policy"
VERSION = 1
MANIFEST_NAME = "manifest.json"
ACTION_FIELDS = ("accel", "turn_rate")
ACTION_UNITS = ("m/s^2", "rad/s")
LEADER_INPUTS = ("z_leader", "z_followers", "follower_mask")
FOLLOWER_INPUTS = ("z_self", "z_leader", "z_others", "others_mask", "leader_valid")


class ManifestError(ValueError):
    """A manifest that cannot be used: unknown version, mismatched layout, missing or altered file."""


def _limits(role: int) -> dict[str, float]:
    lim = limits_for(role)
    return {"v_min": lim.v_min, "v_max": lim.v_max, "u_max": lim.u_max, "omega_max": lim.omega_max}


def layout(profile: str) -> dict[str, Any]:
    """The observation and action layout of a profile, as the contract defines it."""
    lf, ff = obs_fields(LEADER, profile), obs_fields(FOLLOWER, profile)
    return {
        "profile": profile,
        "observation": {"leader": {"fields": list(lf), "units": [OBS_UNITS[f] for f in lf]},
                        "follower": {"fields": list(ff), "units": [OBS_UNITS[f] for f in ff]}},
        "action": {"fields": list(ACTION_FIELDS), "units": list(ACTION_UNITS),
                   "limits": {"leader": _limits(LEADER), "follower": _limits(FOLLOWER)}},
        "dt": DT,
    }


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def build_manifest(out_dir: Path, profile: str, max_followers: int, algorithm: str, training: dict, evaluation: dict | None) -> dict:
    """Manifest for the ONNX files already written in out_dir."""
    return {
        "format": FORMAT, "version": VERSION, "algorithm": algorithm, **layout(profile),
        "max_followers": max_followers,
        "files": {"leader": {"path": "leader.onnx", "sha256": sha256(out_dir / "leader.onnx"), "inputs": list(LEADER_INPUTS),
                             "output": "action"},
                  "follower": {"path": "follower.onnx", "sha256": sha256(out_dir / "follower.onnx"), "inputs": list(FOLLOWER_INPUTS),
                               "output": "action"}},
        "training": training, "evaluation": evaluation or {},
    }


@dataclass(frozen=True)
class PolicyManifest:
    """A validated manifest; paths resolved against its folder."""

    root: Path
    data: dict

    @property
    def profile(self) -> str:
        return self.data["profile"]

    @property
    def max_followers(self) -> int:
        return int(self.data["max_followers"])

    @property
    def obs_dim(self) -> int:
        return len(self.data["observation"]["leader"]["fields"])

    def file(self, role: str) -> Path:
        return self.root / self.data["files"][role]["path"]


def validate_manifest(data: Any, where: str, root: Path | None = None, check_files: bool = True) -> None:
    """Raise ManifestError naming what is wrong; `root` is where the ONNX files live."""
    if not isinstance(data, dict):
        raise ManifestError(f"{where}: expected a JSON object")
    if data.get("format") != FORMAT:
        raise ManifestError(f"{where}: 'format' is {data.get('format')!r}, expected {FORMAT!r}")
    if data.get("version") != VERSION:
        raise ManifestError(f"{where}: manifest version {data.get('version')!r} is not supported (this build reads version {VERSION}); "
                            "re-export the policy with this version of swarm-export")
    profile = data.get("profile")
    if profile not in PROFILES:
        raise ManifestError(f"{where}: unknown observation profile {profile!r}, expected one of {list(PROFILES)}")
    expected = layout(profile)
    for key in ("observation", "action", "dt"):
        if data.get(key) != expected[key]:
            raise ManifestError(f"{where}: '{key}' does not match this build's world contract for profile {profile!r}: "
                                f"manifest has {data.get(key)!r}, contract has {expected[key]!r}")
    mf = data.get("max_followers")
    if not isinstance(mf, int) or mf < 1:
        raise ManifestError(f"{where}: 'max_followers' must be a positive integer, got {mf!r}")
    files = data.get("files")
    if not isinstance(files, dict) or set(files) != {"leader", "follower"}:
        raise ManifestError(f"{where}: 'files' must name exactly 'leader' and 'follower'")
    for role, inputs in (("leader", LEADER_INPUTS), ("follower", FOLLOWER_INPUTS)):
        entry = files[role]
        if not isinstance(entry, dict) or entry.get("inputs") != list(inputs):
            got = entry.get("inputs") if isinstance(entry, dict) else entry
            raise ManifestError(f"{where}: files.{role}.inputs must be {list(inputs)}, got {got!r}")
        if check_files and root is not None:
            path = root / entry["path"]
            if not path.exists():
                raise ManifestError(f"{where}: files.{role}: {path} not found")
            if sha256(path) != entry.get("sha256"):
                raise ManifestError(f"{where}: files.{role}: {path} does not match the manifest's sha256 (altered or from another export)")


def load_manifest(policy_dir: str | Path) -> PolicyManifest:
    """Read and validate `policy_dir/manifest.json`."""
    root = Path(policy_dir)
    path = root / MANIFEST_NAME
    if not path.exists():
        raise ManifestError(f"{path}: no manifest (is {root} an exported policy folder? run swarm-export)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{path}: not valid JSON: {exc}") from exc
    validate_manifest(data, str(path), root)
    return PolicyManifest(root, data)

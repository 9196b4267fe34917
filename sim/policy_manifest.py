"""The exported policy's manifest: what the ONNX files expect and produce, checked on load.

Written by `swarm-export` next to leader.onnx and follower.onnx; read by the evaluator and the
onboard agent, which refuse a manifest they do not understand with a message that says why.

Tamper evidence (version 2): the manifest carries the SHA-256 of its own canonical JSON ('digest'; only
'parity_max_abs_error', a measurement swarm-export appends after the graphs are written, is left out), each graph's
SHA-256, and each graph carries the fields that shape what flies (profile, observation layout, limits, dt,
max_followers, its inputs) in its ONNX metadata under GRAPH_METADATA_KEY, written by build_manifest before the
graph is hashed. sim.policy_runtime compares those with the manifest and probes the graphs, so an edited manifest is
refused by name even when its digest was recomputed. The manifest's shape is sim/manifest.schema.json."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.contract import DT, FOLLOWER, LEADER, OBS_UNITS, PROFILES, limits_for, obs_fields
from sim.manifest_schema import SchemaError, validate as validate_schema

FORMAT = "swarm-bridge-policy"
VERSION = 2
MANIFEST_NAME = "manifest.json"
GRAPH_METADATA_KEY = "swarm_bridge_policy"
UNSEALED_KEYS = ("digest", "parity_max_abs_error")  # not covered by the digest (the digest itself; a measurement)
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


def canonical_json(data: Any) -> bytes:
    """The bytes the digest is taken over: sorted keys, no spaces, ASCII (str() for what JSON cannot hold, as
    swarm-export writes it)."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False,
                      default=str).encode()


def manifest_digest(data: dict) -> str:
    return hashlib.sha256(canonical_json({k: v for k, v in data.items() if k not in UNSEALED_KEYS})).hexdigest()


def seal(data: dict) -> dict:
    """`data` with its digest (re)computed; call after the last change to a sealed field."""
    data["digest"] = {"sha256": manifest_digest(data)}
    return data


def graph_metadata(data: dict, role: str) -> dict:
    """What a graph must say about itself: every manifest field that shapes what it flies."""
    return {"format": FORMAT, "role": role, "profile": data["profile"], "observation": data["observation"],
            "action": data["action"], "dt": data["dt"], "max_followers": data["max_followers"],
            "inputs": data["files"][role]["inputs"], "output": data["files"][role]["output"]}


def stamp_graph(path: Path, metadata: dict) -> None:
    """Write `metadata` into the ONNX file's metadata_props (the graph itself is untouched). Needs the onnx package
    (the [train] extra: only exporting writes graphs)."""
    import onnx

    model = onnx.load(str(path))
    keep = [p for p in model.metadata_props if p.key != GRAPH_METADATA_KEY]
    del model.metadata_props[:]
    model.metadata_props.extend(keep)
    entry = model.metadata_props.add()
    entry.key, entry.value = GRAPH_METADATA_KEY, json.dumps(metadata, sort_keys=True)
    onnx.save(model, str(path))


def build_manifest(out_dir: Path, profile: str, max_followers: int, algorithm: str, training: dict, evaluation: dict | None) -> dict:
    """Manifest for the ONNX files already written in out_dir; stamps each graph with its metadata first, then
    hashes the graphs and seals the manifest."""
    data = {
        "format": FORMAT, "version": VERSION, "algorithm": algorithm, **layout(profile),
        "max_followers": max_followers,
        "files": {"leader": {"path": "leader.onnx", "sha256": "", "inputs": list(LEADER_INPUTS), "output": "action"},
                  "follower": {"path": "follower.onnx", "sha256": "", "inputs": list(FOLLOWER_INPUTS), "output": "action"}},
        "training": training, "evaluation": evaluation or {},
    }
    for role in ("leader", "follower"):
        path = out_dir / data["files"][role]["path"]
        stamp_graph(path, graph_metadata(data, role))
        data["files"][role]["sha256"] = sha256(path)
    return seal(data)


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


def validate_manifest(data: Any, where: str, root: Path | None = None, check_files: bool = True,
                      check_digest: bool = True) -> None:
    """Raise ManifestError naming what is wrong; `root` is where the ONNX files live."""
    if not isinstance(data, dict):
        raise ManifestError(f"{where}: expected a JSON object")
    if data.get("format") != FORMAT:
        raise ManifestError(f"{where}: 'format' is {data.get('format')!r}, expected {FORMAT!r}")
    if data.get("version") != VERSION:
        raise ManifestError(f"{where}: manifest version {data.get('version')!r} is not supported (this build reads version {VERSION}); "
                            "re-export the policy with this version of swarm-export (or seal it: scripts/seal_policy.py)")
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
    try:
        validate_schema(data)
    except SchemaError as exc:
        raise ManifestError(f"{where}: {exc} (sim/manifest.schema.json)") from None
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
    if check_digest:
        check_manifest_digest(data, where)


def check_manifest_digest(data: dict, where: str) -> None:
    """Refuse a manifest whose content is not what its digest covers (edited after it was sealed)."""
    stated, actual = data["digest"]["sha256"], manifest_digest(data)
    if stated != actual:
        raise ManifestError(f"{where}: the manifest does not match its own digest (it was edited after export): "
                            f"digest says {stated[:12]}..., the content hashes to {actual[:12]}...")


def load_manifest(policy_dir: str | Path, check_digest: bool = True) -> PolicyManifest:
    """Read and validate `policy_dir/manifest.json` (sim.policy_runtime also checks it against the graphs)."""
    root = Path(policy_dir)
    path = root / MANIFEST_NAME
    if not path.exists():
        raise ManifestError(f"{path}: no manifest (is {root} an exported policy folder? run swarm-export)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{path}: not valid JSON: {exc}") from exc
    validate_manifest(data, str(path), root, check_digest=check_digest)
    return PolicyManifest(root, data)

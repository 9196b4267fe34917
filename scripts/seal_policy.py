#!/usr/bin/env python3
"""Seal an exported policy folder with this build's tamper evidence (manifest version 2), in place.

    .venv/bin/python scripts/seal_policy.py policies/pretrained/acmasac policies/pretrained/acmasac-paper \
        tests/data/policy_smoke

For each folder: the graphs must still match the sha256 their manifest records (a folder that was already altered
is refused, not blessed); each graph is stamped with the manifest fields that shape what it flies (ONNX metadata,
the computation untouched), the sha256s are recomputed, the manifest becomes version 2 with its own digest, and the
folder must then load through sim.policy_runtime and give the very same actions as before on probe inputs.
Running it again on a sealed folder changes nothing. Needs the onnx package (the [train] extra)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.policy_manifest import (MANIFEST_NAME, VERSION, ManifestError, graph_metadata, seal, sha256,  # noqa: E402
                                 stamp_graph)
from sim.policy_runtime import _session  # noqa: E402


def probe_actions(folder: Path, data: dict) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    d = len(data["observation"]["leader"]["fields"])
    f = data["max_followers"]
    zl = rng.standard_normal((16, d)).astype(np.float32) * 100
    zf = rng.standard_normal((16, f, d)).astype(np.float32) * 100
    fm = rng.random((16, f)) < 0.7
    lead = _session(folder / data["files"]["leader"]["path"]).run(None, {"z_leader": zl, "z_followers": zf, "follower_mask": fm})[0]
    m = max(f - 1, 1)
    fol = _session(folder / data["files"]["follower"]["path"]).run(None, {
        "z_self": zf[:, 0], "z_leader": zl, "z_others": zf[:, 1:1 + m] if f > 1 else zf[:, :1],
        "others_mask": fm[:, 1:1 + m] if f > 1 else np.zeros((16, 1), bool), "leader_valid": np.ones(16, bool)})[0]
    return {"leader": lead, "follower": fol}


def seal_folder(folder: Path) -> str:
    path = folder / MANIFEST_NAME
    data = json.loads(path.read_text())
    if data.get("version") not in (1, VERSION):
        raise ManifestError(f"{path}: version {data.get('version')!r}: only versions 1 and {VERSION} can be sealed")
    for role in ("leader", "follower"):
        graph = folder / data["files"][role]["path"]
        if sha256(graph) != data["files"][role]["sha256"]:
            raise ManifestError(f"{graph} does not match the sha256 in {path}: refusing to seal an altered folder")
    before = probe_actions(folder, data)
    data["version"] = VERSION
    for role in ("leader", "follower"):
        graph = folder / data["files"][role]["path"]
        stamp_graph(graph, graph_metadata(data, role))
        data["files"][role]["sha256"] = sha256(graph)
    old = path.read_text()
    path.write_text(json.dumps(seal(data), indent=2, default=str))
    from sim.policy_runtime import OnnxSwarmPolicy

    OnnxSwarmPolicy(folder)  # the folder as sealed must load, graph checks and digest included
    after = probe_actions(folder, data)
    for role in before:
        if not np.array_equal(before[role], after[role]):
            raise ManifestError(f"{folder}: {role}.onnx acts differently after sealing")
    return "unchanged" if old == path.read_text() else f"sealed (digest {data['digest']['sha256'][:12]}...)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", type=Path)
    a = ap.parse_args(argv)
    for folder in a.folders:
        try:
            print(f"{folder}: {seal_folder(folder)}")
        except (ManifestError, OSError, KeyError, json.JSONDecodeError) as exc:
            print(f"seal_policy: {folder}: {exc}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The policy folder is tamper-evident: the manifest schema's example loads; an edited manifest is refused by
swarm-agent, swarm-eval and swarm-sitl with a message naming what differs (max_followers against the graphs even
when the digest was recomputed; the digest for any other edit); scripts/seal_policy.py seals an old folder without
changing a single action, and refuses to bless one that was already altered."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest

from sim.manifest_schema import manifest_schema, validate
from sim.policy_manifest import GRAPH_METADATA_KEY, ManifestError, load_manifest, seal, sha256
from sim.policy_runtime import OnnxSwarmPolicy

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "tests" / "data" / "policy_smoke"


def copy_smoke(dst: Path) -> Path:
    shutil.copytree(SMOKE, dst)
    return dst


def edit(folder: Path, change, reseal: bool) -> None:
    doc = json.loads((folder / "manifest.json").read_text())
    change(doc)
    (folder / "manifest.json").write_text(json.dumps(seal(doc) if reseal else doc))


def test_the_schema_example_is_a_manifest_that_loads(tmp_path):
    example = manifest_schema()["examples"][0]
    validate(example)
    folder = tmp_path / "p"
    folder.mkdir()
    for name in ("leader.onnx", "follower.onnx"):
        shutil.copy(SMOKE / name, folder / name)
    doc = json.loads(json.dumps(example))
    for role in ("leader", "follower"):
        doc["files"][role]["sha256"] = sha256(folder / doc["files"][role]["path"])
    (folder / "manifest.json").write_text(json.dumps(seal(doc), indent=2))
    pol = OnnxSwarmPolicy(folder)
    assert pol.manifest.max_followers == example["max_followers"] and pol.profile == example["profile"]


@pytest.mark.parametrize("change, reseal, message", [
    (lambda m: m.update(max_followers=9), True, "max_followers: manifest says 9, the graph says 5"),
    (lambda m: m.update(max_followers=9), False, "max_followers: manifest says 9, the graph says 5"),
    (lambda m: m.update(max_followers=99), False, "max_followers: 99 is above the maximum 64"),
    (lambda m: m["evaluation"].update(world5={"sr": 1.0}), False, "does not match its own digest"),
    (lambda m: m.update(version=1), False, "seal it: scripts/seal_policy.py"),
    (lambda m: m.update(extra="x"), True, "extra: not a field of this manifest version"),
])
def test_an_edited_manifest_is_refused_naming_what_differs(tmp_path, change, reseal, message):
    folder = copy_smoke(tmp_path / "p")
    edit(folder, change, reseal)
    with pytest.raises(ManifestError, match=message.replace("(", r"\(").replace(")", r"\)")):
        OnnxSwarmPolicy(folder)


def test_a_graph_without_its_metadata_is_refused(tmp_path):
    folder = copy_smoke(tmp_path / "p")
    model = onnx.load(str(folder / "leader.onnx"))
    del model.metadata_props[:]
    onnx.save(model, str(folder / "leader.onnx"))
    edit(folder, lambda m: m["files"]["leader"].update(sha256=sha256(folder / "leader.onnx")), True)
    load_manifest(folder)  # the manifest alone is consistent with the altered file ...
    with pytest.raises(ManifestError, match=f"carries no {GRAPH_METADATA_KEY} metadata"):
        OnnxSwarmPolicy(folder)  # ... the graph is not what was exported


def test_swarm_agent_eval_and_sitl_refuse_a_tampered_folder(tmp_path):
    folder = copy_smoke(tmp_path / "p")
    edit(folder, lambda m: m.update(max_followers=9), True)  # an attacker's edit, digest recomputed to hide it
    expect = "max_followers: manifest says 9, the graph says 5"
    agent = subprocess.run([sys.executable, "-m", "swarm_bridge.cli", "--id", "1", "--role", "leader", "--connect",
                            "udpout:127.0.0.1:9", "--policy", str(folder), "--swarm-size", "9", "--insecure-bus"],
                           capture_output=True, text=True, timeout=60)
    assert agent.returncode == 2 and expect in agent.stderr and "Traceback" not in agent.stderr, agent.stderr
    sitl = subprocess.run([sys.executable, "-m", "swarm_bridge.sitl.launcher", "--world", "world5", "--policy", str(folder),
                           "--episodes", "1", "--out", str(tmp_path / "sitl")], capture_output=True, text=True, timeout=60)
    assert sitl.returncode == 2 and expect in sitl.stderr and "Traceback" not in sitl.stderr, sitl.stderr
    ev = subprocess.run([sys.executable, "-m", "policies.evaluate", "--policy", str(folder), "--world", "world5",
                         "--episodes", "1"], capture_output=True, text=True, timeout=120)
    assert ev.returncode != 0 and expect in ev.stderr, ev.stderr
    assert not (tmp_path / "sitl" / "summary.json").exists()


def test_seal_policy_seals_an_old_folder_with_the_same_actions_and_refuses_an_altered_one(tmp_path):
    folder = copy_smoke(tmp_path / "old")
    doc = json.loads((folder / "manifest.json").read_text())
    for role in ("leader", "follower"):  # back to what a version 1 export wrote
        model = onnx.load(str(folder / f"{role}.onnx"))
        del model.metadata_props[:]
        onnx.save(model, str(folder / f"{role}.onnx"))
        doc["files"][role]["sha256"] = sha256(folder / f"{role}.onnx")
    doc["version"] = 1
    del doc["digest"]
    (folder / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(ManifestError, match="version 1 is not supported"):
        OnnxSwarmPolicy(folder)
    rng = np.random.default_rng(0)
    zl, zf, fm = rng.normal(size=(8, 9)).astype(np.float32), rng.normal(size=(8, 5, 9)).astype(np.float32), rng.random((8, 5)) < 0.6
    import onnxruntime as ort
    before = ort.InferenceSession(str(folder / "leader.onnx")).run(None, {"z_leader": zl, "z_followers": zf, "follower_mask": fm})[0]
    altered = tmp_path / "altered"
    shutil.copytree(folder, altered)
    (altered / "manifest.json").write_text(json.dumps({**doc, "files": {**doc["files"], "leader": {
        **doc["files"]["leader"], "sha256": "0" * 64}}}))
    script = [sys.executable, str(ROOT / "scripts" / "seal_policy.py")]
    r = subprocess.run(script + [str(altered)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "refusing to seal an altered folder" in r.stderr, r.stderr
    r = subprocess.run(script + [str(folder)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "sealed" in r.stdout, r.stderr
    pol = OnnxSwarmPolicy(folder)
    assert pol.manifest.data["version"] == 2
    np.testing.assert_array_equal(pol.leader_action(zl, zf, fm), before)
    r = subprocess.run(script + [str(folder)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "unchanged" in r.stdout

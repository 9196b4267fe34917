"""swarm-export: ONNX parity with torch, the manifest and its validation, evaluation through onnxruntime."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from policies import train
from policies.evaluate import evaluate, load_policy, main as eval_main
from policies.export import ExportError, export_policy, learner_from_checkpoint, verify_parity
from sim.policy_manifest import ManifestError, load_manifest
from sim.policy_runtime import OnnxSwarmPolicy


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("run")
    assert train.main(["--smoke", "--out", str(out), "--max-updates", "8"]) == 0
    return out / "checkpoint.pt"


@pytest.fixture(scope="module")
def exported(checkpoint, tmp_path_factory):
    return export_policy(checkpoint, tmp_path_factory.mktemp("policy") / "p")


def test_export_writes_graphs_and_a_valid_manifest(exported):
    m = load_manifest(exported)
    assert (exported / "leader.onnx").stat().st_size > 0 and (exported / "follower.onnx").stat().st_size > 0
    assert m.data["version"] == 2 and m.max_followers == 5  # version 2: digest and stamped graphs
    assert m.data["parity_max_abs_error"]["leader"] <= 1e-4
    assert m.data["action"]["limits"]["leader"]["u_max"] == 3.0


def test_onnx_matches_torch_on_random_and_edge_inputs(checkpoint, exported):
    learner, _ = learner_from_checkpoint(checkpoint)
    worst = verify_parity(OnnxSwarmPolicy(exported), learner, 5, seed=123)
    assert worst["leader"] < 1e-4 and worst["follower"] < 1e-4


def test_parity_check_catches_a_different_network(checkpoint, exported):
    learner, _ = learner_from_checkpoint(checkpoint)
    with torch.no_grad():
        for p in learner.leader.head.parameters():
            p.add_(0.5)
    with pytest.raises(ExportError, match="leader.onnx disagrees"):
        verify_parity(OnnxSwarmPolicy(exported), learner, 5)


def test_all_masked_and_max_followers_are_finite(exported):
    pol = OnnxSwarmPolicy(exported)
    d = pol.obs_dim
    zl = np.full((3, d), 100.0, np.float32)
    zf = np.full((3, 5, d), 200.0, np.float32)
    a = pol.leader_action(zl, zf, np.zeros((3, 5), bool))
    b = pol.follower_action(zf[:, 0], zl, zf[:, 1:], np.zeros((3, 4), bool), np.zeros(3, bool))
    assert np.isfinite(a).all() and np.isfinite(b).all()
    assert (np.abs(a[:, 0]) <= 3.0 + 1e-6).all() and (np.abs(b[:, 0]) <= 6.0 + 1e-6).all()


def test_batched_actions_equal_per_vehicle_calls(exported):
    """act_batch (the evaluator) and the per-vehicle calls (the agent) give the same actions."""
    pol = OnnxSwarmPolicy(exported)
    rng = np.random.default_rng(0)
    d = pol.obs_dim
    zl = rng.uniform(0, 600, (4, d)).astype(np.float32)
    zf = rng.uniform(0, 600, (4, 5, d)).astype(np.float32)
    fm = rng.random((4, 5)) < 0.7
    out = pol.act_batch(zl, zf, fm)
    for e in range(4):
        for i in np.flatnonzero(fm[e]):
            others = [j for j in range(5) if j != i]
            one = pol.follower_action(zf[e:e + 1, i], zl[e:e + 1], zf[e:e + 1, others], fm[e:e + 1, others], np.ones(1, bool))
            np.testing.assert_allclose(out[e, 1 + i], one[0], atol=1e-5)
        assert not out[e, 1:][~fm[e]].any()


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(version=99), "version 99 is not supported"),
    (lambda m: m.update(profile="nope"), "unknown observation profile"),
    (lambda m: m["observation"]["leader"]["fields"].reverse(), "does not match this build's world contract"),
    (lambda m: m.update(dt=0.05), "'dt' does not match"),
    (lambda m: m["files"]["leader"].update(sha256="0" * 64), "does not match the manifest's sha256"),
])
def test_manifest_refusals_say_why(exported, tmp_path, edit, message):
    bad = tmp_path / "bad"
    shutil.copytree(exported, bad)
    doc = json.loads((bad / "manifest.json").read_text())
    edit(doc)
    (bad / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(ManifestError, match=message):
        load_manifest(bad)


def test_missing_manifest_is_a_clear_error(tmp_path):
    with pytest.raises(ManifestError, match="no manifest"):
        load_manifest(tmp_path)


def test_evaluation_runs_onnx_and_checkpoint_alike(checkpoint, exported, tmp_path):
    s_onnx, trajs = evaluate(load_policy(exported), "world2", 6, seed=3, progress=False)
    s_torch, _ = evaluate(load_policy(checkpoint), "world2", 6, seed=3, progress=False)
    for k in ("sr", "fkr", "smt", "episodes", "world"):
        assert k in s_onnx
    assert s_onnx["episodes"] == 6 and trajs
    assert abs(s_onnx["fkr"] - s_torch["fkr"]) < 0.05 and abs(s_onnx["mean_length"] - s_torch["mean_length"]) < 30
    out = tmp_path / "e.json"
    assert eval_main(["--policy", str(exported), "--world", "world1", "--episodes", "4", "--json", str(out),
                      "--plot", str(tmp_path / "t.png"), "--p-drop", "0.3", "--drop-mode", "hold"]) == 0
    doc = json.loads(out.read_text())
    for k in ("sr", "sr_ci", "fkr", "fkr_ci", "fkr_per_follower", "smt", "mean_success_length", "episodes", "world"):
        assert k in doc
    assert doc["p_drop"] == 0.3 and (tmp_path / "t.png").exists() and (tmp_path / "t_metrics.png").exists()


@pytest.mark.parametrize("world", ["world5", "world3"])  # world3: 3 of 5 follower slots valid, 2 masked
def test_a_checkpoint_flies_what_its_exported_graphs_fly_on_one_thread(checkpoint, exported, world):
    # load_policy of a checkpoint computes all followers in one batched pass of the actor; the exported graphs take
    # one vehicle's view at a time: the same actions, with and without lost teammate updates
    from sim.env import BatchedSwarmEnv
    from sim.seeds import eval_slot_seeds

    torch_policy, onnx_policy = load_policy(checkpoint), OnnxSwarmPolicy(exported)
    env = BatchedSwarmEnv(world, 16, autoreset=False, observation_profile=torch_policy.profile)
    zl, zf, fm = env.reset(seeds=eval_slot_seeds(1, 16))
    torch.set_num_threads(2)
    batched = torch_policy.act_batch(zl, zf, fm)
    assert torch.get_num_threads() == 2  # the caller's thread count is left as it was
    torch.set_num_threads(1)
    assert batched.shape == (16, 6, 2) and np.abs(batched).max() > 0
    np.testing.assert_allclose(batched, onnx_policy.act_batch(zl, zf, fm), atol=1e-4)
    assert not batched[:, 1:][~fm].any()  # masked follower slots get no action
    rng = np.random.default_rng(3)
    views = {"leader_view_mask": rng.random((16, 5)) < 0.7, "follower_view_mask": rng.random((16, 5, 5)) < 0.7,
             "follower_leader_valid": rng.random((16, 5)) < 0.7}
    np.testing.assert_allclose(torch_policy.act_batch(zl, zf, fm, **views), onnx_policy.act_batch(zl, zf, fm, **views), atol=1e-4)

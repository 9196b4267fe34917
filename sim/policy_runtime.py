"""Running an exported policy with onnxruntime: what flies is what is scored.

`OnnxSwarmPolicy` loads leader.onnx and follower.onnx after checking the manifest, and answers
the two questions a vehicle asks (my action as the leader, my action as follower j) as well as the
batched question the evaluator asks (every vehicle of E episodes at once).

Before it answers anything it checks the manifest against the graphs themselves (`check_graphs`): the metadata each
graph was stamped with at export (profile, observation layout, limits, dt, max_followers, inputs) must equal the
manifest's, the graphs' input names and observation widths must be the manifest's, and a fixed batch of probe
inputs (saturating ones included) must give finite actions within the manifest's limits. A refusal names the field,
the graph and both values. Only then is the manifest's own digest checked, so an edit is named when it touches
a field that shapes what flies, and caught by the digest when it touches anything else."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sim.policy_manifest import (GRAPH_METADATA_KEY, ManifestError, PolicyManifest, check_manifest_digest,
                                 graph_metadata, load_manifest)

PROBE_BATCH = 64
PROBE_SEED = 20240611
LIMIT_TOLERANCE = 1e-3  # relative: float32 graphs land a hair outside tanh * limit


def _session(path: Path):
    import onnxruntime as ort  # imported here so that `sim` stays importable without it

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1  # one vehicle, one core: latency over throughput
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


class OnnxSwarmPolicy:
    """The leader and follower graphs of one exported policy (raw SI in, physical [u, omega] out)."""

    def __init__(self, policy_dir: str | Path) -> None:
        self.manifest: PolicyManifest = load_manifest(policy_dir, check_digest=False)
        self.leader = _session(self.manifest.file("leader"))
        self.follower = _session(self.manifest.file("follower"))
        self.obs_dim = self.manifest.obs_dim
        self.profile = self.manifest.profile
        check_graphs(self)
        check_manifest_digest(self.manifest.data, str(self.manifest.root / "manifest.json"))

    def leader_action(self, z_leader: np.ndarray, z_followers: np.ndarray, follower_mask: np.ndarray) -> np.ndarray:
        """(B, D), (B, F, D), (B, F) -> (B, 2) physical [u, omega]."""
        feeds = {"z_leader": np.asarray(z_leader, np.float32), "z_followers": np.asarray(z_followers, np.float32),
                 "follower_mask": np.asarray(follower_mask, bool)}
        return self.leader.run(None, feeds)[0]

    def follower_action(self, z_self: np.ndarray, z_leader: np.ndarray, z_others: np.ndarray, others_mask: np.ndarray,
                        leader_valid: np.ndarray) -> np.ndarray:
        """(B, D), (B, D), (B, M, D), (B, M), (B,) -> (B, 2) physical [u, omega]."""
        feeds = {"z_self": np.asarray(z_self, np.float32), "z_leader": np.asarray(z_leader, np.float32),
                 "z_others": np.asarray(z_others, np.float32), "others_mask": np.asarray(others_mask, bool),
                 "leader_valid": np.asarray(leader_valid, bool)}
        return self.follower.run(None, feeds)[0]

    def act_batch(self, z_leader: np.ndarray, z_followers: np.ndarray, follower_mask: np.ndarray,
                  leader_view_mask: np.ndarray | None = None, follower_view_mask: np.ndarray | None = None,
                  follower_leader_valid: np.ndarray | None = None) -> np.ndarray:
        """Physical actions (E, 1 + F, 2) of every vehicle of E episodes.

        Optional views model lost teammate updates: leader_view_mask (E, F) is which followers the
        leader hears, follower_view_mask (E, F, F) which teammates follower i hears (diagonal
        ignored), follower_leader_valid (E, F) whether follower i hears the leader."""
        zl = np.asarray(z_leader, np.float32)
        zf = np.asarray(z_followers, np.float32)
        fm = np.asarray(follower_mask, bool)
        E, F, D = zf.shape
        lmask = fm if leader_view_mask is None else fm & leader_view_mask
        out = np.zeros((E, 1 + F, 2), np.float32)
        out[:, 0] = self.leader_action(zl, zf, lmask)
        if F == 0 or not fm.any():
            return out
        z_others, others_mask, lv = teammate_views(zf, fm, follower_view_mask, follower_leader_valid)
        rows = fm.reshape(-1)
        act = self.follower_action(zf.reshape(E * F, D)[rows], np.repeat(zl, F, axis=0)[rows],
                                   z_others.reshape(E * F, F - 1, D)[rows], others_mask.reshape(E * F, F - 1)[rows], lv.reshape(-1)[rows])
        flat = np.zeros((E * F, 2), np.float32)
        flat[rows] = act
        out[:, 1:] = flat.reshape(E, F, 2)
        return out


def teammate_views(zf: np.ndarray, fm: np.ndarray, follower_view_mask: np.ndarray | None = None,
                   follower_leader_valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What each follower of a batch sees of its team: for every follower slot i of zf (E, F, D) and mask fm (E, F),
    its teammates (every other follower slot, in slot order) as z_others (E, F, F - 1, D) and others_mask
    (E, F, F - 1), narrowed by follower_view_mask (E, F, F: whom follower i hears) when given, and whether it
    hears the leader (E, F; all True without follower_leader_valid). The one rule every swarm policy's
    act_batch uses (the ONNX runtime, the classic controllers)."""
    E, F = fm.shape
    others_idx = np.array([[j for j in range(F) if j != i] for i in range(F)], dtype=np.int64).reshape(F, F - 1)
    others_mask = fm[:, others_idx]
    if follower_view_mask is not None:
        others_mask = others_mask & np.take_along_axis(follower_view_mask, np.broadcast_to(others_idx, (E, F, F - 1)), axis=2)
    lv = np.ones((E, F), bool) if follower_leader_valid is None else np.asarray(follower_leader_valid, bool)
    return zf[:, others_idx], others_mask, lv


def _differences(stated: dict, stamped: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(stated) | set(stamped)):
        a, b = stated.get(key), stamped.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: manifest says {a!r}, the graph says {b!r}")
    return out


def check_graphs(policy: OnnxSwarmPolicy) -> None:
    """Raise ManifestError when the manifest says something the graphs contradict (see the module docstring)."""
    man = policy.manifest
    data = man.data
    for role, sess in (("leader", policy.leader), ("follower", policy.follower)):
        where = f"{man.root / 'manifest.json'} vs {man.file(role).name}"
        raw = sess.get_modelmeta().custom_metadata_map.get(GRAPH_METADATA_KEY)
        if raw is None:
            raise ManifestError(f"{where}: the graph carries no {GRAPH_METADATA_KEY} metadata (exported before "
                                "tamper evidence; seal the folder with scripts/seal_policy.py or re-export it)")
        try:
            stamped = json.loads(raw)
        except json.JSONDecodeError:
            raise ManifestError(f"{where}: the graph's {GRAPH_METADATA_KEY} metadata is not JSON") from None
        diffs = _differences(graph_metadata(data, role), stamped)
        if diffs:
            raise ManifestError(f"{where}: the manifest does not describe this graph: " + "; ".join(diffs))
        names = [i.name for i in sess.get_inputs()]
        if names != data["files"][role]["inputs"]:
            raise ManifestError(f"{where}: the graph's inputs are {names}, the manifest says {data['files'][role]['inputs']}")
        for i in sess.get_inputs():
            if i.name.startswith("z_") and i.shape[-1] != man.obs_dim:
                raise ManifestError(f"{where}: input {i.name} is {i.shape[-1]} wide, the manifest's observation has "
                                    f"{man.obs_dim} fields")
        outs = [o.name for o in sess.get_outputs()]
        if outs != [data["files"][role]["output"]]:
            raise ManifestError(f"{where}: the graph's outputs are {outs}, the manifest says {data['files'][role]['output']!r}")
    _probe_limits(policy)


def _probe_limits(policy: OnnxSwarmPolicy) -> None:
    """Every probe action finite and within the manifest's limits (the graphs scale tanh by the limits themselves)."""
    man = policy.manifest
    rng = np.random.default_rng(PROBE_SEED)
    B, D, F = PROBE_BATCH, man.obs_dim, man.max_followers
    scale = np.where(rng.random((B, 1)) < 0.25, 1e4, 1e3).astype(np.float32)  # a quarter saturate the features
    zl = (rng.standard_normal((B, D)) * scale).astype(np.float32)
    zf = (rng.standard_normal((B, F, D)) * scale[:, :, None]).astype(np.float32)
    fm = rng.random((B, F)) < 0.7
    others = max(F - 1, 1)
    lv = rng.random(B) < 0.8
    acts = {"leader": policy.leader_action(zl, zf, fm),
            "follower": policy.follower_action(zf[:, 0], zl, zf[:, 1:1 + others] if F > 1 else zf[:, :1], fm[:, 1:1 + others]
                                               if F > 1 else np.zeros((B, 1), bool), lv)}
    for role, act in acts.items():
        lim = man.data["action"]["limits"][role]
        bound = np.array([lim["u_max"], lim["omega_max"]]) * (1 + LIMIT_TOLERANCE)
        if not np.isfinite(act).all():
            raise ManifestError(f"{man.file(role)}: the graph gives non-finite actions on probe inputs")
        worst = np.abs(act).max(axis=0)
        if (worst > bound).any():
            raise ManifestError(f"{man.file(role)}: the graph's actions reach |u| {worst[0]:.3f}, |omega| {worst[1]:.3f}, "
                                f"beyond the manifest's limits u_max {lim['u_max']}, omega_max {lim['omega_max']}")

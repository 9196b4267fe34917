"""Running an exported policy with onnxruntime: what flies is what is scored.

`OnnxSwarmPolicy` loads leader.onnx and follower.onnx after checking the manifest, and answers
the two questions a vehicle asks (my action as the leader, my action as follower j) as well as the
batched question the evaluator asks (every vehicle of E episodes at once)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.policy_manifest import PolicyManifest, load_manifest


def _session(path: Path):
    import onnxruntime as ort  # imported here so that `sim` stays importable without it

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1  # one vehicle, one core: latency over throughput
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


class OnnxSwarmPolicy:
    """The leader and follower graphs of one exported policy (raw SI in, physical [u, omega] out)."""

    def __init__(self, policy_dir: str | Path) -> None:
        self.manifest: PolicyManifest = load_manifest(policy_dir)
        self.leader = _session(self.manifest.file("leader"))
        self.follower = _session(self.manifest.file("follower"))
        self.obs_dim = self.manifest.obs_dim
        self.profile = self.manifest.profile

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
        # follower i's teammates: every other follower slot, in slot order
        others_idx = np.array([[j for j in range(F) if j != i] for i in range(F)], dtype=np.int64).reshape(F, F - 1)
        z_others = zf[:, others_idx]  # (E, F, F-1, D)
        others_mask = fm[:, others_idx]
        if follower_view_mask is not None:
            others_mask = others_mask & np.take_along_axis(follower_view_mask, np.broadcast_to(others_idx, (E, F, F - 1)), axis=2)
        lv = np.ones((E, F), bool) if follower_leader_valid is None else follower_leader_valid
        rows = fm.reshape(-1)
        act = self.follower_action(zf.reshape(E * F, D)[rows], np.repeat(zl, F, axis=0)[rows],
                                   z_others.reshape(E * F, F - 1, D)[rows], others_mask.reshape(E * F, F - 1)[rows], lv.reshape(-1)[rows])
        flat = np.zeros((E * F, 2), np.float32)
        flat[rows] = act
        out[:, 1:] = flat.reshape(E, F, 2)
        return out

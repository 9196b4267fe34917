"""`swarm-export`: a training checkpoint -> leader.onnx, follower.onnx and a versioned manifest.

The graphs take raw SI observations and return physical [accel m/s^2, turn rate rad/s]: feature
normalisation and action scaling are inside them. Parity with torch is verified through
onnxruntime on random and edge-case inputs; a mismatch fails the export loudly.

    swarm-export --checkpoint runs/NAME/checkpoint.pt --out policies/pretrained/acmasac"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from policies.acmasac import ACMASAC
from policies.checkpoint import load
from policies.methods import learner_from_state
from sim.contract import AIRSPACE_X, AIRSPACE_Y, FOLLOWER_LIMITS, LEADER_LIMITS, SENSOR_RANGE, obs_dim
from sim.policy_manifest import FOLLOWER_INPUTS, LEADER_INPUTS, MANIFEST_NAME, build_manifest, load_manifest
from sim.policy_runtime import OnnxSwarmPolicy
from sim.config_schema import one_line, refuse

OPSET = 17
PARITY_ATOL = 1e-4


class ExportError(RuntimeError):
    """The exported graphs do not reproduce the torch policy."""


class LeaderPolicyGraph(nn.Module):
    """Deterministic leader action in physical units: tanh(mu) scaled by the leader's limits."""

    def __init__(self, actor: nn.Module) -> None:
        super().__init__()
        self.actor = actor
        self.register_buffer("scale", torch.tensor([LEADER_LIMITS.u_max, LEADER_LIMITS.omega_max]))

    def forward(self, z_leader: torch.Tensor, z_followers: torch.Tensor, follower_mask: torch.Tensor) -> torch.Tensor:
        mu, _ = self.actor(z_leader, z_followers, follower_mask)
        return torch.tanh(mu) * self.scale


class FollowerPolicyGraph(nn.Module):
    """Deterministic action of one follower from its own view, in physical units."""

    def __init__(self, actor: nn.Module) -> None:
        super().__init__()
        self.actor = actor
        self.register_buffer("scale", torch.tensor([FOLLOWER_LIMITS.u_max, FOLLOWER_LIMITS.omega_max]))

    def forward(self, z_self: torch.Tensor, z_leader: torch.Tensor, z_others: torch.Tensor, others_mask: torch.Tensor,
                leader_valid: torch.Tensor) -> torch.Tensor:
        mu, _ = self.actor.forward_single(z_self, z_leader, z_others, others_mask, leader_valid)
        return torch.tanh(mu) * self.scale


def learner_from_checkpoint(path: str | Path) -> tuple[ACMASAC, dict]:
    """The learner saved in a swarm-train checkpoint, in eval mode, and the checkpoint itself.

    The method (run.algorithm of the saved config) picks the networks (policies.methods); every
    learned method's actors answer the same calls, so the graphs below export all of them."""
    state = load(path)
    if "learner" not in state:
        raise ValueError(f"{path}: not a swarm-train checkpoint (no 'learner' entry)")
    return learner_from_state(state), state


def random_observations(rng: np.random.Generator, b: int, n: int, dim: int) -> np.ndarray:
    """Raw SI observations over the ranges a vehicle sees (positions, speeds, angles, sensor)."""
    z = np.empty((b, n, dim), np.float32)
    z[..., 0] = rng.uniform(0, AIRSPACE_X, (b, n))
    z[..., 1] = rng.uniform(0, AIRSPACE_Y, (b, n))
    z[..., 2] = rng.uniform(10, 30, (b, n))
    z[..., 3] = rng.uniform(-np.pi, np.pi, (b, n))
    z[..., 4] = rng.uniform(0, AIRSPACE_X, (b, n))
    z[..., 5] = rng.uniform(0, AIRSPACE_Y, (b, n))
    z[..., 6] = rng.uniform(0, 30, (b, n))
    if dim > 7:
        z[..., 7] = rng.uniform(0, SENSOR_RANGE, (b, n))
        z[..., 8] = rng.uniform(-np.pi, np.pi, (b, n))
    return z


def _export(module: nn.Module, args: tuple, names: tuple[str, ...], dynamic: dict, path: Path) -> None:
    torch.onnx.export(module, args, str(path), input_names=list(names), output_names=["action"], dynamic_axes=dynamic,
                      opset_version=OPSET, dynamo=False)


def verify_parity(policy: OnnxSwarmPolicy, learner: ACMASAC, max_followers: int, seed: int = 0) -> dict[str, float]:
    """Largest |onnx - torch| over random and edge-case inputs; raises ExportError beyond tolerance."""
    rng = np.random.default_rng(seed)
    d = policy.obs_dim
    lead_graph, fol_graph = LeaderPolicyGraph(learner.leader).eval(), FollowerPolicyGraph(learner.follower).eval()
    worst = {"leader": 0.0, "follower": 0.0}
    cases = []
    for b, f in ((1, 1), (7, 3), (32, max_followers), (5, max_followers)):
        zl = random_observations(rng, b, 1, d)[:, 0]
        zf = random_observations(rng, b, f, d)
        zl[:, 6] = rng.integers(0, 2, b)  # the obstacle flag is 0/1
        for kind in ("random", "all_masked", "all_valid"):
            fm = rng.random((b, f)) < 0.6 if kind == "random" else np.full((b, f), kind == "all_valid")
            lv = rng.random(b) < 0.7 if kind == "random" else np.full(b, kind == "all_valid")
            cases.append((zl, zf, fm, lv))
    with torch.no_grad():
        for zl, zf, fm, lv in cases:
            ref = lead_graph(torch.from_numpy(zl), torch.from_numpy(zf), torch.from_numpy(fm)).numpy()
            got = policy.leader_action(zl, zf, fm)
            worst["leader"] = max(worst["leader"], float(np.abs(ref - got).max()))
            m = zf.shape[1]
            zs = zf[:, 0]
            zo = zf[:, 1:] if m > 1 else np.zeros((len(zl), 1, d), np.float32)
            om = fm[:, 1:] if m > 1 else np.zeros((len(zl), 1), bool)
            ref = fol_graph(*(torch.from_numpy(x) for x in (zs, zl, zo, om, lv))).numpy()
            got = policy.follower_action(zs, zl, zo, om, lv)
            worst["follower"] = max(worst["follower"], float(np.abs(ref - got).max()))
            if not (np.isfinite(got).all()):
                raise ExportError("onnxruntime produced a non-finite action")
    for role, err in worst.items():
        if not err <= PARITY_ATOL:
            raise ExportError(f"{role}.onnx disagrees with torch by {err:.3g} (tolerance {PARITY_ATOL}); export refused")
    return worst


def export_policy(checkpoint: str | Path, out: str | Path, evaluation: dict | None = None) -> Path:
    """Write the two graphs and the manifest to `out` (atomically: all or nothing) and verify them."""
    learner, state = learner_from_checkpoint(checkpoint)
    cfg = state.get("config", {})
    max_followers = 5
    d = obs_dim(learner.cfg.profile)
    out = Path(out)
    tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=out.parent if out.parent.exists() else None))
    try:
        zl, zf = torch.zeros(2, d), torch.zeros(2, 3, d)
        fm, lv = torch.ones(2, 3, dtype=torch.bool), torch.ones(2, dtype=torch.bool)
        _export(LeaderPolicyGraph(learner.leader).eval(), (zl, zf, fm), LEADER_INPUTS,
                {"z_leader": {0: "batch"}, "z_followers": {0: "batch", 1: "followers"}, "follower_mask": {0: "batch", 1: "followers"},
                 "action": {0: "batch"}}, tmp / "leader.onnx")
        _export(FollowerPolicyGraph(learner.follower).eval(), (zl, zl, zf, fm, lv), FOLLOWER_INPUTS,
                {"z_self": {0: "batch"}, "z_leader": {0: "batch"}, "z_others": {0: "batch", 1: "others"},
                 "others_mask": {0: "batch", 1: "others"}, "leader_valid": {0: "batch"}, "action": {0: "batch"}}, tmp / "follower.onnx")
        training = {"checkpoint": str(checkpoint), "commit": state.get("commit", "unknown"), "config": cfg,
                    "counters": state.get("counters", {}), "curriculum": state.get("curriculum", {}).get("history", []),
                    "sac": learner.cfg.to_dict()}
        if "distill" in state:  # taught by policies.distill: say so, with its settings
            training["distill"] = state["distill"]
        manifest = build_manifest(tmp, learner.cfg.profile, max_followers, cfg.get("run", {}).get("algorithm", "acmasac"),
                                  training, evaluation)
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2, default=str))
        worst = verify_parity(OnnxSwarmPolicy(tmp), learner, max_followers)
        manifest["parity_max_abs_error"] = worst
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2, default=str))
        out.mkdir(parents=True, exist_ok=True)
        for name in ("leader.onnx", "follower.onnx", MANIFEST_NAME):
            shutil.move(str(tmp / name), str(out / name))
        load_manifest(out)  # the folder as shipped must validate
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _fail(message: str) -> int:
    return refuse("swarm-export", message)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--evaluation", help="a swarm-eval JSON to record in the manifest")
    args = ap.parse_args(argv)
    if not Path(args.checkpoint).is_file():
        return _fail(f"--checkpoint {args.checkpoint}: no such file")
    try:
        state = load(args.checkpoint)  # read once up front so a corrupt file is named as such, not a traceback
    except Exception as exc:  # torch.load: UnpicklingError, EOFError, RuntimeError for a truncated zip, ...
        return _fail(f"--checkpoint {args.checkpoint}: cannot read it ({one_line(exc)})")
    if not isinstance(state, dict) or "learner" not in state:
        return _fail(f"--checkpoint {args.checkpoint}: not a swarm-train checkpoint (no 'learner' entry)")
    del state
    evaluation = None
    if args.evaluation:
        try:
            evaluation = json.loads(Path(args.evaluation).read_text())
        except (OSError, ValueError) as exc:
            return _fail(f"--evaluation {args.evaluation}: {one_line(exc)}")
    try:
        out = export_policy(args.checkpoint, args.out, evaluation)
    except ExportError as exc:
        print(f"swarm-export: {exc}", file=sys.stderr)
        return 1
    m = json.loads((out / MANIFEST_NAME).read_text())
    print(f"swarm-export: wrote {out}/leader.onnx, follower.onnx, {MANIFEST_NAME} (profile {m['profile']}, "
          f"parity max |err| leader {m['parity_max_abs_error']['leader']:.2e}, follower {m['parity_max_abs_error']['follower']:.2e})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Start a training run from an exported policy's actors: fine-tune a shipped policy in another world.

    .venv/bin/python scripts/warm_start.py --policy policies/pretrained/acmasac \
        --config configs/train/acmasac_finetune.toml --out runs/NAME
    .venv/bin/swarm-train --out runs/NAME --resume

The ONNX graphs hold the actors' weights (named initialisers, and the anonymous MatMul operands torch's
exporter writes transposed); they are read back into a fresh learner in the order the exporter wrote
them, every pair-geometry projection (`rel`, which graphs exported before it existed lack) starts at zero,
and the result is checked against the graphs themselves on random observations before anything is
written. The critics start fresh: the checkpoint freezes the actors for run.critic_warmup_updates so
the critics learn the new world's values first. The checkpoint is then resumed by swarm-train."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from policies.train import Trainer
from policies.train_config import load_train_config
from sim.contract import obs_dim
from sim.policy_runtime import OnnxSwarmPolicy

# anonymous MatMul operands, in the order the exporter wrote them: (parameter, transposed)
ANONYMOUS = {
    "leader": ["attn_free:enc_follower.0.weight", "attn_free:enc_follower.2.weight", "attn.kv.weight", "attn.q.weight",
               "attn.o.weight"],
    "follower": ["dup:enc_other.0.weight", "dup:enc_other.2.weight", "attn.kv.weight", "attn.q.weight", "attn.o.weight"],
}


def load_actor(module: torch.nn.Module, graph: Path, role: str) -> None:
    """Copy the weights of an exported actor graph into `module` (a LeaderActor or FollowerActor)."""
    model = onnx.load(str(graph))
    params = dict(module.named_parameters())
    inits = {i.name: numpy_helper.to_array(i).copy() for i in model.graph.initializer}
    loaded = set()
    with torch.no_grad():
        for name, value in inits.items():
            if name.startswith("actor.") and name[len("actor."):] in params:
                params[name[len("actor."):]].copy_(torch.as_tensor(value))
                loaded.add(name[len("actor."):])
        anon = [v for n, v in inits.items() if n.startswith("onnx::MatMul")]
        if len(anon) != len(ANONYMOUS[role]):
            raise SystemExit(f"{graph}: {len(anon)} anonymous MatMul weights, expected {len(ANONYMOUS[role])}")
        for value, target in zip(anon, ANONYMOUS[role]):
            kind, _, pname = target.rpartition(":")
            w = torch.as_tensor(value).T
            if kind == "dup":  # a second copy of a named weight: it must be the same
                if not torch.allclose(params[pname], w):
                    raise SystemExit(f"{graph}: the copy of {pname} differs from the named weight")
                continue
            if params[pname].shape != w.shape:
                raise SystemExit(f"{graph}: {pname} has shape {tuple(params[pname].shape)}, the graph {tuple(w.shape)}")
            params[pname].copy_(w)
            loaded.add(pname)
        for pname, p in params.items():
            if ".rel." in pname:
                p.zero_()
                loaded.add(pname)
    missing = sorted(set(params) - loaded)
    if missing:
        raise SystemExit(f"{graph}: no weights for {missing}")


def check_against_graphs(learner: torch.nn.Module, policy_dir: Path, profile: str, samples: int = 64) -> float:
    """Largest |torch - onnx| action difference on random plausible observations."""
    from policies.export import FollowerPolicyGraph, LeaderPolicyGraph

    onnx_policy = OnnxSwarmPolicy(policy_dir)
    rng = np.random.default_rng(0)
    F, D = 5, obs_dim(profile)

    def z(*shape):
        out = np.zeros(shape + (D,), np.float32)
        out[..., 0], out[..., 1] = rng.uniform(100, 600, shape), rng.uniform(100, 500, shape)
        out[..., 2], out[..., 3] = rng.uniform(10, 25, shape), rng.uniform(-3, 3, shape)
        out[..., 4], out[..., 5] = rng.uniform(100, 600, shape), rng.uniform(100, 500, shape)
        out[..., 6:] = rng.uniform(0, 30, shape + (D - 6,))
        return out

    zl, zf = z(samples), z(samples, F)
    fm = rng.random((samples, F)) < 0.8
    lead, fol = LeaderPolicyGraph(learner.leader).eval(), FollowerPolicyGraph(learner.follower).eval()
    with torch.no_grad():
        a_t = lead(torch.as_tensor(zl), torch.as_tensor(zf), torch.as_tensor(fm)).numpy()
        others = zf[:, 1:]
        f_t = fol(torch.as_tensor(zf[:, 0]), torch.as_tensor(zl), torch.as_tensor(others), torch.as_tensor(fm[:, 1:]),
                  torch.ones(samples, dtype=torch.bool)).numpy()
    a_o = onnx_policy.leader_action(zl, zf, fm)
    f_o = onnx_policy.follower_action(zf[:, 0], zl, others, fm[:, 1:], np.ones(samples, bool))
    return float(max(np.abs(a_t - a_o).max(), np.abs(f_t - f_o).max()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True, help="exported policy folder whose actors start the run")
    ap.add_argument("--config", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    out = Path(a.out)
    if (out / "checkpoint.pt").exists():
        print(f"warm_start: {out} already holds a checkpoint; resume it with swarm-train --resume", file=sys.stderr)
        return 2
    cfg = load_train_config(a.config)
    trainer = Trainer(cfg, out)
    policy_dir = Path(a.policy)
    load_actor(trainer.learner.leader, policy_dir / "leader.onnx", "leader")
    load_actor(trainer.learner.follower, policy_dir / "follower.onnx", "follower")
    diff = check_against_graphs(trainer.learner, policy_dir, cfg.run.profile)
    if diff > 1e-4:
        print(f"warm_start: the loaded actors differ from {policy_dir}'s graphs by {diff:.2e}", file=sys.stderr)
        return 2
    trainer.actor_frozen_until = cfg.run.critic_warmup_updates
    trainer.save()
    (out / "command.txt").write_text(f"scripts/warm_start.py --policy {a.policy} --config {a.config} --out {a.out}\n"
                                     f"swarm-train --out {a.out} --resume\n")
    print(f"warm_start: {out}/checkpoint.pt from {policy_dir} (actors match the graphs to {diff:.1e}); "
          f"critic-only for {cfg.run.critic_warmup_updates} updates; now: swarm-train --out {out} --resume")
    return 0


if __name__ == "__main__":
    sys.exit(main())

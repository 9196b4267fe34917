"""Learner throughput: AC-MASAC gradient updates per second against two eager versions of the same update.

Usage: python benchmarks/learner_throughput.py [--seconds 40] [--rounds 8] [--threads 1] [--batch 256] [--precisions auto]

Paper-sized networks (encoders in -> 256 -> ReLU -> 128, E = 128, 4 heads, dropout 0.1, heads
128 -> ReLU -> out, twin Q), paper observation profile (obs dim 7), batch 256, 5 followers, batches
drawn from a StageReplay filled with random but plausible transitions. Every variant runs on the
same number of torch threads (default 1). Variants:

- ours fp32 and ours bf16: `policies.acmasac.ACMASAC.update` (its fused passes, policies/fused.py); bf16
  only on CPUs with bf16 matrix units (AMX-BF16 or AVX512-BF16; elsewhere PyTorch emulates it, an order
  of magnitude slower), unless --precisions says otherwise;
- ours at stage 1 (1 follower, the faster of the two precisions);
- lean baseline (`LeanEagerSAC`, the reference the learner-speed bar is measured against): the same update, pair geometry
  included, written plainly and without waste: eager fp32, nn.Linear layers, each twin its own
  module, keys and values projected once per entity plus each pair's geometry, every follower at
  once, no critic weight gradients in the actor step, one critic call per actor loss and twin;
- plain baseline (`PlainEagerSAC`, the older row): nn.MultiheadAttention per branch, two critic
  modules called one after the other, Python loops over followers, critic weight gradients
  computed (and thrown away) in the actor step, batches padded to the global maximum follower
  count, separate critic calls per actor loss; it has no pair-geometry term.

Before timing, the lean baseline and ours run one update from the same weights on the same batch
with the same noise (dropout off) and must agree on every loss and every parameter's gradient: in
float64 (the algebra) and float32, to 1e-6 and 1e-4 (max-abs relative, per tensor). Ours in bf16 runs
the same code rounded, and is held to what rounding costs the lean update itself: on each of three batches,
every loss and gradient tensor (each twin's apart) within 2x the error of lean run in bf16, plus 0.01, both
against lean in fp32 (`check_bf16_rounding`); if it fails, bf16 is not timed. The lean update in bf16 is timed
too, as context (what precision gives, apart from the implementation). The
plain baseline is loaded with our weights and checked to compute the same actions and Q values
(eval mode, pair geometry off). The variants are timed in interleaved rounds, the order rotated,
so that a change of background load hits all of them alike; rates are given per wall-clock second
and per CPU second of the benchmark's thread. The last line printed is one JSON object."""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable from a checkout without install

from policies.acmasac import ACMASAC, SACConfig  # noqa: E402
from policies.features import (  # noqa: E402
    RELATIVE_DIM, follower_feature_dim, follower_features, leader_feature_dim, leader_features, relative_features,
)
from policies.networks import squashed_sample  # noqa: E402
from policies.replay import StageReplay  # noqa: E402

PROFILE, OBS_DIM, MAX_F, EMBED, HEADS, DROPOUT = "paper", 7, 5, 128, 4, 0.1
# ours in bf16: every loss and gradient tensor within BF16_FACTOR x the error bf16 gives the lean update, + BF16_FLOOR
# (relative, norms; check_bf16_rounding). Set before the first measurement with it, not fitted to one.
BF16_FACTOR, BF16_FLOOR = 2.0, 0.01
BF16_CHECK_BATCHES = 3  # the bf16 check must hold on each of this many batches


# ---------------------------------------------------------------------------------------------
# The plain eager baseline
# ---------------------------------------------------------------------------------------------
def mlp(n_in: int, n_hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, n_hidden), nn.ReLU(), nn.Linear(n_hidden, n_out))


class PlainLeaderActor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.enc_leader = mlp(leader_feature_dim(PROFILE), 256, EMBED)
        self.enc_follower = mlp(follower_feature_dim(PROFILE), 256, EMBED)
        self.attn = nn.MultiheadAttention(EMBED, HEADS, dropout=DROPOUT, batch_first=True)
        self.head = mlp(EMBED, 128, 4)

    def forward(self, zl: Tensor, zf: Tensor, fm: Tensor) -> tuple[Tensor, Tensor]:
        e_l = self.enc_leader(leader_features(zl)).unsqueeze(1)
        e_f = self.enc_follower(follower_features(zf))
        keys = torch.cat([e_l, e_f], dim=1)
        pad = ~torch.cat([torch.ones_like(fm[:, :1]), fm], dim=1)
        ctx, _ = self.attn(e_l, keys, keys, key_padding_mask=pad, need_weights=False)
        out = self.head((e_l + ctx)[:, 0])
        return out[:, :2], out[:, 2:].clamp(-20, 2)


class PlainFollowerActor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.enc_self = mlp(follower_feature_dim(PROFILE), 256, EMBED)
        self.enc_leader = mlp(leader_feature_dim(PROFILE), 256, EMBED)
        self.enc_other = mlp(follower_feature_dim(PROFILE), 256, EMBED)
        self.attn = nn.MultiheadAttention(EMBED, HEADS, dropout=DROPOUT, batch_first=True)
        self.head = mlp(EMBED, 128, 4)

    def forward(self, zl: Tensor, zf: Tensor, fm: Tensor) -> tuple[Tensor, Tensor]:
        mus, log_stds = [], []
        e_lead = self.enc_leader(leader_features(zl)).unsqueeze(1)
        keys = torch.cat([e_lead, self.enc_other(follower_features(zf))], dim=1)
        for i in range(zf.shape[1]):  # one follower at a time
            q = self.enc_self(follower_features(zf[:, i])).unsqueeze(1)
            ok = torch.cat([torch.ones_like(fm[:, :1]), fm], dim=1).clone()
            ok[:, 1 + i] = True  # its own token is always a valid key
            ctx, _ = self.attn(q, keys, keys, key_padding_mask=~ok, need_weights=False)
            out = self.head((q + ctx)[:, 0])
            mus.append(out[:, :2])
            log_stds.append(out[:, 2:].clamp(-20, 2))
        return torch.stack(mus, 1), torch.stack(log_stds, 1)


class PlainCritic(nn.Module):
    """One Q network (the twins are two of these)."""

    def __init__(self) -> None:
        super().__init__()
        self.enc_leader = mlp(leader_feature_dim(PROFILE) + 2, 256, EMBED)
        self.enc_follower = mlp(follower_feature_dim(PROFILE) + 2, 256, EMBED)
        self.attn_leader = nn.MultiheadAttention(EMBED, HEADS, dropout=DROPOUT, batch_first=True)
        self.attn_follower = nn.MultiheadAttention(EMBED, HEADS, dropout=DROPOUT, batch_first=True)
        self.head_leader = mlp(EMBED + 2, 128, 1)
        self.head_follower = mlp(EMBED + 2, 128, 1)

    def forward(self, zl: Tensor, zf: Tensor, fm: Tensor, al: Tensor, af: Tensor) -> tuple[Tensor, Tensor]:
        e_l = self.enc_leader(torch.cat([leader_features(zl), al], -1)).unsqueeze(1)
        e_f = self.enc_follower(torch.cat([follower_features(zf), af], -1))
        ents = torch.cat([e_l, e_f], dim=1)
        ok = torch.cat([torch.ones_like(fm[:, :1]), fm], dim=1)
        ctx, _ = self.attn_leader(e_l, ents, ents, key_padding_mask=~ok, need_weights=False)
        q_l = self.head_leader(torch.cat([(e_l + ctx)[:, 0], al], -1))[:, 0]
        q_f = []
        for j in range(zf.shape[1]):
            q = e_f[:, j:j + 1]
            ok_j = ok.clone()
            ok_j[:, 1 + j] = True
            ctx, _ = self.attn_follower(q, ents, ents, key_padding_mask=~ok_j, need_weights=False)
            q_f.append(self.head_follower(torch.cat([(q + ctx)[:, 0], af[:, j]], -1))[:, 0])
        return q_l, torch.stack(q_f, 1)


class PlainEagerSAC:
    """The same SAC update as ACMASAC.update, written plainly."""

    def __init__(self, cfg: SACConfig) -> None:
        self.cfg = cfg
        self.leader, self.follower = PlainLeaderActor(), PlainFollowerActor()
        self.q1, self.q2 = PlainCritic(), PlainCritic()
        self.t1, self.t2 = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = torch.full((2,), math.log(cfg.init_alpha), requires_grad=True)
        self.actor_params = list(self.leader.parameters()) + list(self.follower.parameters())
        self.critic_params = list(self.q1.parameters()) + list(self.q2.parameters())
        self.opt_actor = torch.optim.Adam(self.actor_params, lr=cfg.lr_actor)
        self.opt_critic = torch.optim.Adam(self.critic_params, lr=cfg.lr_critic)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=cfg.lr_alpha)

    def update(self, b: dict[str, Tensor]) -> dict[str, float]:
        c = self.cfg
        fm = b["fm"]
        fmf = fm.float()
        n_valid = fmf.sum().clamp(min=1.0)
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            a_l2, lp_l2 = squashed_sample(*self.leader(b["nzl"], b["nzf"], b["nfm"]))
            a_f2, lp_f2 = squashed_sample(*self.follower(b["nzl"], b["nzf"], b["nfm"]))
            a_f2 = a_f2 * b["nfm"].unsqueeze(-1)
            t1_l, t1_f = self.t1(b["nzl"], b["nzf"], b["nfm"], a_l2, a_f2)
            t2_l, t2_f = self.t2(b["nzl"], b["nzf"], b["nfm"], a_l2, a_f2)
            not_done = 1.0 - b["term"]
            y_l = b["rl"] * c.reward_scale_leader + c.gamma * not_done * (torch.min(t1_l, t2_l) - alpha[0] * lp_l2)
            y_f = b["rf"] * c.reward_scale_follower + c.gamma * not_done.unsqueeze(-1) * (torch.min(t1_f, t2_f) - alpha[1] * lp_f2)
        q1_l, q1_f = self.q1(b["zl"], b["zf"], fm, b["al"], b["af"])
        q2_l, q2_f = self.q2(b["zl"], b["zf"], fm, b["al"], b["af"])
        loss_q_l = ((q1_l - y_l) ** 2).mean() + ((q2_l - y_l) ** 2).mean()
        loss_q_f = ((((q1_f - y_f) ** 2) * fmf).sum() + (((q2_f - y_f) ** 2) * fmf).sum()) / n_valid
        self.opt_critic.zero_grad()
        (loss_q_l + loss_q_f).backward()
        nn.utils.clip_grad_norm_(self.critic_params, c.grad_clip)
        self.opt_critic.step()

        a_l, lp_l = squashed_sample(*self.leader(b["zl"], b["zf"], fm))
        a_f, lp_f = squashed_sample(*self.follower(b["zl"], b["zf"], fm))
        a_f = a_f * fm.unsqueeze(-1)
        ql1, _ = self.q1(b["zl"], b["zf"], fm, a_l, b["af"])  # leader's loss: new leader action, replayed followers
        ql2, _ = self.q2(b["zl"], b["zf"], fm, a_l, b["af"])
        _, qf1 = self.q1(b["zl"], b["zf"], fm, b["al"], a_f)  # followers' loss: replayed leader, new followers
        _, qf2 = self.q2(b["zl"], b["zf"], fm, b["al"], a_f)
        loss_pi_l = (alpha[0] * lp_l - torch.min(ql1, ql2)).mean()
        loss_pi_f = ((alpha[1] * lp_f - torch.min(qf1, qf2)) * fmf).sum() / n_valid
        self.opt_actor.zero_grad()
        (loss_pi_l + loss_pi_f).backward()  # also fills the critics' grads; the critic step zeroes them
        nn.utils.clip_grad_norm_(self.actor_params, c.grad_clip)
        self.opt_actor.step()

        ent_l = (lp_l.detach() + c.target_entropy).mean()
        ent_f = ((lp_f.detach() + c.target_entropy) * fmf).sum() / n_valid
        loss_alpha = -(self.log_alpha[0] * ent_l + self.log_alpha[1] * ent_f)
        self.opt_alpha.zero_grad()
        loss_alpha.backward()
        self.opt_alpha.step()

        with torch.no_grad():
            for net, tgt in ((self.q1, self.t1), (self.q2, self.t2)):
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.mul_(1 - c.tau).add_(c.tau * p)
        return {"loss_q_leader": loss_q_l.item(), "loss_pi_leader": loss_pi_l.item()}

    # -- loading our weights, for the equivalence check --------------------------------------
    def load_from(self, ours: ACMASAC) -> None:
        with torch.no_grad():
            for mine, theirs in ((self.leader, ours.leader), (self.follower, ours.follower)):
                for name in ("enc_leader", "enc_follower", "enc_self", "enc_other", "head"):
                    if hasattr(mine, name):
                        getattr(mine, name).load_state_dict(getattr(theirs, name).state_dict())
                _mha_from(mine.attn, theirs.attn.q.weight, theirs.attn.q.bias, theirs.attn.kv.weight, theirs.attn.kv.bias,
                          theirs.attn.o.weight, theirs.attn.o.bias)
            for t, q in enumerate((self.q1, self.q2)):
                cr = ours.critic
                for name in ("enc_leader", "enc_follower", "head_leader", "head_follower"):
                    seq = getattr(q, name)
                    for lin, twin in zip((seq[0], seq[2]), getattr(cr, name).layers):
                        lin.weight.copy_(twin.weight[t].T)
                        lin.bias.copy_(twin.bias[t, 0])
                for name in ("attn_leader", "attn_follower"):
                    a = getattr(cr, name)
                    _mha_from(getattr(q, name), a.q.weight[t].T, a.q.bias[t, 0], a.kv.weight[t].T, a.kv.bias[t, 0],
                              a.o.weight[t].T, a.o.bias[t, 0])
            self.t1.load_state_dict(self.q1.state_dict())
            self.t2.load_state_dict(self.q2.state_dict())


def _mha_from(mha: nn.MultiheadAttention, wq, bq, wkv, bkv, wo, bo) -> None:
    mha.in_proj_weight.copy_(torch.cat([wq, wkv], 0))  # MHA packs [q; k; v]; ours packs q and [k; v]
    mha.in_proj_bias.copy_(torch.cat([bq, bkv], 0))
    mha.out_proj.weight.copy_(wo)
    mha.out_proj.bias.copy_(bo)


def check_same_computation(ours: ACMASAC, plain: PlainEagerSAC, b: dict) -> float:
    """Largest difference between the two implementations' eval-mode outputs on one batch.

    The plain baseline has no pair-geometry term (the `rel` projections that add each pair's
    relative position to its key and value), so those are zeroed in ours for the comparison and
    restored afterwards; everything else must agree."""
    rel = {n: p.detach().clone() for n, p in ours.named_parameters() if ".rel." in n}
    with torch.no_grad():
        for n, p in ours.named_parameters():
            if n in rel:
                p.zero_()
    try:
        return _max_difference(ours, plain, b)
    finally:
        with torch.no_grad():
            for n, p in ours.named_parameters():
                if n in rel:
                    p.copy_(rel[n])


def _max_difference(ours: ACMASAC, plain: PlainEagerSAC, b: dict) -> float:
    plain.load_from(ours)
    mods = [ours, plain.leader, plain.follower, plain.q1, plain.q2]
    for m in mods:
        m.eval()
    with torch.no_grad():
        pairs = [(ours.leader(b["zl"], b["zf"], b["fm"]), plain.leader(b["zl"], b["zf"], b["fm"])),
                 (ours.follower(b["zl"], b["zf"], b["fm"]), plain.follower(b["zl"], b["zf"], b["fm"]))]
        q_l, q_f = ours.critic(b["zl"], b["zf"], b["fm"], b["al"], b["af"])
        for t, q in enumerate((plain.q1, plain.q2)):
            pl, pf = q(b["zl"], b["zf"], b["fm"], b["al"], b["af"])
            pairs.append(((q_l[t], q_f[t] * b["fm"]), (pl, pf * b["fm"])))
    for m in mods:
        m.train()
    return max(float((x - y).abs().max()) for a, p in pairs for x, y in zip(a, p))


# ---------------------------------------------------------------------------------------------
# The lean eager baseline
# ---------------------------------------------------------------------------------------------
# The same update as ACMASAC.update, pair geometry included, written the way a competent engineer
# would write it without optimisation tricks: eager fp32, nn.Linear layers, each twin its own
# module, keys and values projected once per entity (plus each pair's geometry), every follower at
# once (no Python loops), the critic frozen in the actor step (no critic weight gradients), one
# critic call per actor loss and per twin, computing only the branch that loss reads. Default
# optimiser settings, a plain loop for the target update.
class LeanAttention(nn.Module):
    """Multi-head attention whose keys and values are the entity's projection plus its pair's geometry."""

    def __init__(self) -> None:
        super().__init__()
        self.q = nn.Linear(EMBED, EMBED)
        self.kv = nn.Linear(EMBED, 2 * EMBED)
        self.rel = nn.Linear(RELATIVE_DIM, 2 * EMBED)
        self.o = nn.Linear(EMBED, EMBED)

    def forward(self, query: Tensor, ents: Tensor, valid: Tensor, rel: Tensor) -> Tensor:
        """query (B, Nq, E), ents (B, Nk, E), valid (B, Nq, Nk) bool, rel (B, Nq, Nk, R) -> (B, Nq, E)."""
        b, nq, nk = rel.shape[:3]
        d = EMBED // HEADS
        k, v = (self.kv(ents).unsqueeze(1) + self.rel(rel)).chunk(2, dim=-1)  # (B, Nq, Nk, E) each
        q = self.q(query).view(b, nq, HEADS, d)
        scores = torch.einsum("bqhd,bqkhd->bhqk", q, k.reshape(b, nq, nk, HEADS, d)) / math.sqrt(d)
        w = torch.softmax(scores.masked_fill(~valid.unsqueeze(1), -1e9), dim=-1)
        w = nn.functional.dropout(w, DROPOUT, self.training)
        ctx = torch.einsum("bhqk,bqkhd->bqhd", w, v.reshape(b, nq, nk, HEADS, d)).reshape(b, nq, EMBED)
        return query + self.o(ctx)


def _self_token(n_f: int) -> torch.Tensor:
    """(F, 1 + F): follower i's own entity (column 1 + i) is always a valid key."""
    return torch.cat([torch.zeros(n_f, 1, dtype=torch.bool), torch.eye(n_f, dtype=torch.bool)], dim=1)


class LeanLeaderActor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.enc_leader = mlp(leader_feature_dim(PROFILE), 256, EMBED)
        self.enc_follower = mlp(follower_feature_dim(PROFILE), 256, EMBED)
        self.attn = LeanAttention()
        self.head = mlp(EMBED, 128, 4)

    def forward(self, zl: Tensor, zf: Tensor, fm: Tensor) -> tuple[Tensor, Tensor]:
        e_l = self.enc_leader(leader_features(zl)).unsqueeze(1)
        ents = torch.cat([e_l, self.enc_follower(follower_features(zf))], dim=1)
        valid = torch.cat([torch.ones_like(fm[:, :1]), fm], dim=1).unsqueeze(1)
        rel = relative_features(zl.unsqueeze(1), torch.cat([zl.unsqueeze(1), zf], dim=1))
        out = self.head(self.attn(e_l, ents, valid, rel)[:, 0])
        return out[:, :2], out[:, 2:].clamp(-20, 2)


class LeanFollowerActor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.enc_self = mlp(follower_feature_dim(PROFILE), 256, EMBED)
        self.enc_leader = mlp(leader_feature_dim(PROFILE), 256, EMBED)
        self.enc_other = mlp(follower_feature_dim(PROFILE), 256, EMBED)
        self.attn = LeanAttention()
        self.head = mlp(EMBED, 128, 4)

    def forward(self, zl: Tensor, zf: Tensor, fm: Tensor) -> tuple[Tensor, Tensor]:
        f = follower_features(zf)
        ents = torch.cat([self.enc_leader(leader_features(zl)).unsqueeze(1), self.enc_other(f)], dim=1)
        valid = torch.cat([torch.ones_like(fm[:, :1]), fm], dim=1).unsqueeze(1) | _self_token(zf.shape[1])
        rel = relative_features(zf, torch.cat([zl.unsqueeze(1), zf], dim=1))
        out = self.head(self.attn(self.enc_self(f), ents, valid, rel))
        return out[..., :2], out[..., 2:].clamp(-20, 2)


def q_head(head: nn.Sequential, x: Tensor) -> Tensor:
    """A Q head (Linear, ReLU, Linear to 1); under bf16 autocast its output layer runs in float32, as ours does
    (TwinMLP's fp32_output: TD targets need more than bf16's 8 significant bits)."""
    h = head[1](head[0](x))
    if torch.is_autocast_enabled("cpu"):
        with torch.autocast("cpu", enabled=False):
            return head[2](h.float())
    return head[2](h)


class LeanQ(nn.Module):
    """One Q network: Q_L from the leader branch, every Q_Fj from the follower branch."""

    def __init__(self) -> None:
        super().__init__()
        self.enc_leader = mlp(leader_feature_dim(PROFILE) + 2, 256, EMBED)
        self.enc_follower = mlp(follower_feature_dim(PROFILE) + 2, 256, EMBED)
        self.attn_leader = LeanAttention()
        self.attn_follower = LeanAttention()
        self.head_leader = mlp(EMBED + 2, 128, 1)
        self.head_follower = mlp(EMBED + 2, 128, 1)

    def _embed(self, zl, zf, al, af):
        e_l = self.enc_leader(torch.cat([leader_features(zl), al], -1)).unsqueeze(1)
        return e_l, torch.cat([e_l, self.enc_follower(torch.cat([follower_features(zf), af], -1))], dim=1)

    def q_leader(self, zl: Tensor, zf: Tensor, fm: Tensor, al: Tensor, af: Tensor) -> Tensor:
        e_l, ents = self._embed(zl, zf, al, af)
        valid = torch.cat([torch.ones_like(fm[:, :1]), fm], dim=1).unsqueeze(1)
        rel = relative_features(zl.unsqueeze(1), torch.cat([zl.unsqueeze(1), zf], dim=1))
        return q_head(self.head_leader, torch.cat([self.attn_leader(e_l, ents, valid, rel)[:, 0], al], -1))[:, 0]

    def q_follower(self, zl: Tensor, zf: Tensor, fm: Tensor, al: Tensor, af: Tensor) -> Tensor:
        _, ents = self._embed(zl, zf, al, af)
        valid = torch.cat([torch.ones_like(fm[:, :1]), fm], dim=1).unsqueeze(1) | _self_token(zf.shape[1])
        rel = relative_features(zf, torch.cat([zl.unsqueeze(1), zf], dim=1))
        return q_head(self.head_follower, torch.cat([self.attn_follower(ents[:, 1:], ents, valid, rel), af], -1))[..., 0]

    def forward(self, zl: Tensor, zf: Tensor, fm: Tensor, al: Tensor, af: Tensor) -> tuple[Tensor, Tensor]:
        """Both branches on one embedding: Q_L (B,), Q_F (B, F)."""
        e_l, ents = self._embed(zl, zf, al, af)
        ok = torch.cat([torch.ones_like(fm[:, :1]), fm], dim=1).unsqueeze(1)
        everyone = torch.cat([zl.unsqueeze(1), zf], dim=1)
        ctx_l = self.attn_leader(e_l, ents, ok, relative_features(zl.unsqueeze(1), everyone))[:, 0]
        ctx_f = self.attn_follower(ents[:, 1:], ents, ok | _self_token(zf.shape[1]), relative_features(zf, everyone))
        return (q_head(self.head_leader, torch.cat([ctx_l, al], -1))[:, 0],
                q_head(self.head_follower, torch.cat([ctx_f, af], -1))[..., 0])


class LeanEagerSAC:
    """ACMASAC.update (bc_coef 0), plainly and without waste; see the comment above LeanAttention."""

    def __init__(self, cfg: SACConfig) -> None:
        self.cfg = cfg
        self.leader, self.follower = LeanLeaderActor(), LeanFollowerActor()
        self.q1, self.q2 = LeanQ(), LeanQ()
        self.t1, self.t2 = copy.deepcopy(self.q1).requires_grad_(False), copy.deepcopy(self.q2).requires_grad_(False)
        self.log_alpha = torch.full((2,), math.log(cfg.init_alpha), requires_grad=True)
        self.make_optimizers()

    def make_optimizers(self) -> None:
        c = self.cfg
        self.actor_params = list(self.leader.parameters()) + list(self.follower.parameters())
        self.critic_params = list(self.q1.parameters()) + list(self.q2.parameters())
        self.opt_actor = torch.optim.Adam(self.actor_params, lr=c.lr_actor)
        self.opt_critic = torch.optim.Adam(self.critic_params, lr=c.lr_critic)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=c.lr_alpha)

    def modules(self) -> list[nn.Module]:
        return [self.leader, self.follower, self.q1, self.q2, self.t1, self.t2]

    def update(self, b: dict[str, Tensor]) -> dict[str, float]:
        """One update; with cfg.bf16 the forward passes run under bf16 autocast (the Q outputs, the losses and the
        optimiser steps in float32), as ours does: the reference for what bf16 rounding costs."""
        c = self.cfg
        fm, fmf = b["fm"], b["fm"].float()
        n_valid = fmf.sum().clamp(min=1.0)
        alpha = self.log_alpha.detach().exp()

        def amp():
            return torch.autocast("cpu", dtype=torch.bfloat16, enabled=c.bf16)

        with torch.no_grad():
            with amp():
                a_l2, lp_l2 = squashed_sample(*self.leader(b["nzl"], b["nzf"], b["nfm"]))
                a_f2, lp_f2 = squashed_sample(*self.follower(b["nzl"], b["nzf"], b["nfm"]))
                a_f2 = a_f2 * b["nfm"].unsqueeze(-1)
                t1_l, t1_f = self.t1(b["nzl"], b["nzf"], b["nfm"], a_l2, a_f2)
                t2_l, t2_f = self.t2(b["nzl"], b["nzf"], b["nfm"], a_l2, a_f2)
            lp_l2, lp_f2 = lp_l2.float(), lp_f2.float()
            not_done = 1.0 - b["term"]
            y_l = b["rl"] * c.reward_scale_leader + c.gamma * not_done * (torch.min(t1_l, t2_l) - alpha[0] * lp_l2)
            y_f = b["rf"] * c.reward_scale_follower + c.gamma * not_done.unsqueeze(-1) * (torch.min(t1_f, t2_f) - alpha[1] * lp_f2)
        with amp():
            q1_l, q1_f = self.q1(b["zl"], b["zf"], fm, b["al"], b["af"])
            q2_l, q2_f = self.q2(b["zl"], b["zf"], fm, b["al"], b["af"])
        loss_q_l = ((q1_l - y_l) ** 2).mean() + ((q2_l - y_l) ** 2).mean()
        loss_q_f = ((((q1_f - y_f) ** 2) * fmf).sum() + (((q2_f - y_f) ** 2) * fmf).sum()) / n_valid
        self.opt_critic.zero_grad()
        (loss_q_l + loss_q_f).backward()
        nn.utils.clip_grad_norm_(self.critic_params, c.grad_clip)
        self.opt_critic.step()

        for p in self.critic_params:
            p.requires_grad_(False)
        with amp():
            a_l, lp_l = squashed_sample(*self.leader(b["zl"], b["zf"], fm))
            a_f, lp_f = squashed_sample(*self.follower(b["zl"], b["zf"], fm))
            a_f = a_f * fm.unsqueeze(-1)
            q_l = torch.min(self.q1.q_leader(b["zl"], b["zf"], fm, a_l, b["af"]), self.q2.q_leader(b["zl"], b["zf"], fm, a_l, b["af"]))
            q_f = torch.min(self.q1.q_follower(b["zl"], b["zf"], fm, b["al"], a_f), self.q2.q_follower(b["zl"], b["zf"], fm, b["al"], a_f))
        lp_l, lp_f = lp_l.float(), lp_f.float()
        for p in self.critic_params:
            p.requires_grad_(True)
        loss_pi_l = (alpha[0] * lp_l - q_l).mean()
        loss_pi_f = ((alpha[1] * lp_f - q_f) * fmf).sum() / n_valid
        self.opt_actor.zero_grad()
        (loss_pi_l + loss_pi_f).backward()
        nn.utils.clip_grad_norm_(self.actor_params, c.grad_clip)
        self.opt_actor.step()

        ent_l = (lp_l.detach() + c.target_entropy).mean()
        ent_f = ((lp_f.detach() + c.target_entropy) * fmf).sum() / n_valid
        loss_alpha = -(self.log_alpha[0] * ent_l + self.log_alpha[1] * ent_f)
        self.opt_alpha.zero_grad()
        loss_alpha.backward()
        self.opt_alpha.step()

        with torch.no_grad():
            for net, tgt in ((self.q1, self.t1), (self.q2, self.t2)):
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.lerp_(p, c.tau)
        return {"loss_q_leader": loss_q_l.item(), "loss_q_follower": loss_q_f.item(), "loss_pi_leader": loss_pi_l.item(),
                "loss_pi_follower": loss_pi_f.item()}

    # -- our weights, for the equivalence check ------------------------------------------------
    def load_from(self, ours: ACMASAC) -> None:
        """Every tensor of ours, in this implementation's layout (twin t of each TwinLinear -> q1 / q2)."""
        with torch.no_grad():
            self.leader.load_state_dict(ours.leader.state_dict())
            self.follower.load_state_dict(ours.follower.state_dict())
            for mine, theirs in ((self.q1, ours.critic), (self.q2, ours.critic), (self.t1, ours.critic_target),
                                 (self.t2, ours.critic_target)):
                t = 0 if mine in (self.q1, self.t1) else 1
                for (name, p), src in zip(self._named(mine), self._twin_params(theirs)):
                    p.copy_(src[t].T if p.dim() == 2 else src[t, 0])
            self.log_alpha.copy_(ours.log_alpha.detach())

    @staticmethod
    def _named(q: LeanQ):
        """LeanQ's parameters in the order _twin_params gives ours."""
        out = []
        for name in ("enc_leader", "enc_follower", "head_leader", "head_follower"):
            seq = getattr(q, name)
            for lin in (seq[0], seq[2]):
                out += [(f"{name}.w", lin.weight), (f"{name}.b", lin.bias)]
        for name in ("attn_leader", "attn_follower"):
            a = getattr(q, name)
            for lin in (a.q, a.kv, a.rel, a.o):
                out += [(f"{name}.w", lin.weight), (f"{name}.b", lin.bias)]
        return out

    @staticmethod
    def _twin_params(critic) -> list[Tensor]:
        out = []
        for name in ("enc_leader", "enc_follower", "head_leader", "head_follower"):
            for layer in getattr(critic, name).layers:
                out += [layer.weight, layer.bias]
        for name in ("attn_leader", "attn_follower"):
            a = getattr(critic, name)
            for layer in (a.q, a.kv, a.rel, a.o):
                out += [layer.weight, layer.bias]
        return out

    def grads_in_our_layout(self) -> dict[str, Tensor]:
        """The gradients the last update left, named as ours names its parameters."""
        out = {f"leader.{n}": p.grad for n, p in self.leader.named_parameters()}
        out.update({f"follower.{n}": p.grad for n, p in self.follower.named_parameters()})
        return out


def _one_update(ours: ACMASAC, b: dict, dtype: torch.dtype, seed: int, lean: bool,
                bf16: bool | None = None) -> tuple[dict[str, float], dict[str, Tensor]]:
    """One update from ours' weights, with fresh optimisers, on batch b with the noise of `seed` (dropout off): by
    ours (a copy, in `dtype`) or by a LeanEagerSAC holding the same weights. `bf16` sets bf16 autocast (default:
    ours as configured, lean off). Returns the losses and every gradient it left, named as ours names its
    parameters (a critic tensor per twin, `name[t]`)."""
    ours = copy.deepcopy(ours).to(dtype)
    if bf16 is None:
        bf16 = ours.cfg.bf16 and not lean
    ours.cfg = SACConfig(**{**ours.cfg.to_dict(), "bf16": bf16})
    ours._make_optimizers()
    b = {k: v.to(dtype) if v.is_floating_point() else v for k, v in b.items()}
    if lean:
        model = LeanEagerSAC(ours.cfg)
        for m in model.modules():
            m.to(dtype)
            m.eval()
        model.log_alpha = model.log_alpha.detach().to(dtype).requires_grad_()
        model.load_from(ours)
        model.make_optimizers()
    else:
        model = ours
        ours.eval()
    torch.manual_seed(seed)
    losses = model.update(b)
    if lean:
        grads = dict(model.grads_in_our_layout())
        order = {id(q): n for n, q in ours.critic.named_parameters()}
        assert len(order) == len(model._twin_params(ours.critic)), "LeanEagerSAC does not map every critic tensor"
        for t, q in enumerate((model.q1, model.q2)):
            for (_, p), src in zip(model._named(q), model._twin_params(ours.critic)):
                grads[f"critic.{order[id(src)]}[{t}]"] = p.grad.T if p.dim() == 2 else p.grad
        grads["log_alpha"] = model.log_alpha.grad
    else:
        grads = {}
        for n, q in ours.named_parameters():
            if q.grad is None or n.startswith("critic_target."):
                continue
            if n.startswith("critic."):
                for t in range(2):
                    grads[f"{n}[{t}]"] = q.grad[t, 0] if n.endswith(".bias") else q.grad[t]  # TwinLinear: (2, 1, out)
            else:
                grads[n] = q.grad
    return {k: losses[k] for k in ("loss_q_leader", "loss_q_follower", "loss_pi_leader", "loss_pi_follower")}, grads


def check_lean_equivalence(ours: ACMASAC, b: dict, dtype: torch.dtype = torch.float32, seed: int = 0) -> dict[str, float]:
    """One update of ours and of a LeanEagerSAC holding the same weights, both with fresh optimisers,
    on the same batch with the same noise (dropout off, the Gaussian draws made in the same order
    from the same seed): the largest relative difference (max |ours - lean| / max |lean|, per tensor)
    of every loss and of every parameter's gradient (critic step, actor step, temperature).

    dtype float64 runs both in double precision, so what is left is the algebra (ours reassociates
    sums; rounding is then ~1e-12); float32 is what the lean baseline runs (ours as configured, bf16
    or not). `ours` is not changed (a copy is updated)."""
    l_ours, g_ours = _one_update(ours, b, dtype, seed, lean=False)
    l_lean, g_lean = _one_update(ours, b, dtype, seed, lean=True)
    assert g_ours.keys() == g_lean.keys(), sorted(set(g_ours) ^ set(g_lean))

    def rel(x: Tensor, y: Tensor) -> float:
        return float((x.double() - y.double()).abs().max() / y.double().abs().max().clamp(min=1e-30))

    out = {k: abs(l_ours[k] - l_lean[k]) / max(abs(l_lean[k]), 1e-30) for k in l_lean}
    out["grad_actors"] = max(rel(g_ours[n], g) for n, g in g_lean.items() if n.startswith(("leader.", "follower.")))
    out["grad_critics"] = max(rel(g_ours[n], g) for n, g in g_lean.items() if n.startswith("critic."))
    out["grad_log_alpha"] = rel(g_ours["log_alpha"], g_lean["log_alpha"])
    return out


def _norm_error(x, ref) -> float:
    """|x - ref| / |ref| in norms (scalars or tensors), in double precision."""
    x, ref = torch.as_tensor(x).double(), torch.as_tensor(ref).double()
    return float((x - ref).norm() / ref.norm().clamp(min=1e-30))


def bf16_scores(reference: tuple[dict, dict], lean16: tuple[dict, dict], ours16: tuple[dict, dict]) -> dict[str, float]:
    """Per loss and gradient tensor: ours' bf16 error against the fp32 reference over the error a plain bf16
    implementation of the same update makes, err(ours16) / (BF16_FACTOR * err(lean16) + BF16_FLOOR), with
    err = _norm_error. Each argument is (losses, gradients) as _one_update returns them."""
    out = {}
    for part in (0, 1):
        ref, lb, ob = reference[part], lean16[part], ours16[part]
        assert ref.keys() == lb.keys() == ob.keys(), sorted(set(ref) ^ set(ob))
        for n, r in ref.items():
            out[n] = _norm_error(ob[n], r) / (BF16_FACTOR * _norm_error(lb[n], r) + BF16_FLOOR)
    return out


def check_bf16_rounding(ours: ACMASAC, batches: list[dict], seed: int = 0) -> dict[str, float | str]:
    """Ours in bf16 against the lean update in fp32, measured by what bf16 costs the lean update itself: on each
    batch, one update each, same weights and noise (dropout off), of lean in fp32 (the reference), lean in bf16
    (its forward passes under autocast, the Q outputs in fp32, as ours) and ours in bf16. Every loss and gradient
    tensor of ours must be within BF16_FACTOR times lean-bf16's error plus BF16_FLOOR on every batch
    (bf16_scores <= 1): ours may round differently, not worse. The fp32 checks (check_lean_equivalence) establish
    that ours computes lean's update; this one, that bf16 adds no more to it than to a plain implementation."""
    worst = {"worst_score": -1.0}
    past_half = 0
    for k, b in enumerate(batches):
        runs = [_one_update(ours, b, torch.float32, seed, lean=lean, bf16=bf16)
                for lean, bf16 in ((True, False), (True, True), (False, True))]
        scores = bf16_scores(*runs)
        past_half = max(past_half, sum(v > 0.5 for v in scores.values()))
        name = max(scores, key=scores.get)
        if scores[name] > worst["worst_score"]:
            ref, lean16, ours16 = ({**r[0], **r[1]}[name] for r in runs)
            worst = {"worst_score": scores[name], "worst": name, "worst_batch": k,
                     "worst_error_ours": _norm_error(ours16, ref), "worst_error_lean_bf16": _norm_error(lean16, ref)}
    return {**worst, "past_half_most": past_half, "checked": len(scores), "batches": len(batches)}


# ---------------------------------------------------------------------------------------------
# Data and timing
# ---------------------------------------------------------------------------------------------
def filled_replay(n: int, seed: int = 0) -> StageReplay:
    """Random but plausible transitions in every stage's sub-buffer: positions in the airspace,
    speeds and headings in range, goals and leaders nearby, masks mostly valid, actions in (-1, 1)."""
    rng = np.random.default_rng(seed)
    rep = StageReplay(5, n, MAX_F, OBS_DIM)

    def obs(shape):
        z = np.empty(shape + (OBS_DIM,), np.float32)
        z[..., 0], z[..., 1] = rng.uniform(0, 1000, shape), rng.uniform(0, 1000, shape)
        z[..., 2], z[..., 3] = rng.uniform(10, 30, shape), rng.uniform(-np.pi, np.pi, shape)
        z[..., 4], z[..., 5] = z[..., 0] + rng.normal(0, 200, shape), z[..., 1] + rng.normal(0, 200, shape)
        z[..., 6] = rng.uniform(10, 30, shape)
        return z

    for stage in range(1, 6):
        fm = np.zeros((n, MAX_F), bool)
        fm[:, :stage] = rng.random((n, stage)) < 0.95
        rep.add(stage, {"zl": obs((n,)), "zf": obs((n, MAX_F)) * fm[..., None], "fm": fm, "al": rng.uniform(-1, 1, (n, 2)),
                        "af": rng.uniform(-1, 1, (n, MAX_F, 2)) * fm[..., None], "rl": rng.normal(0, 10, n),
                        "rf": rng.normal(0, 5, (n, MAX_F)) * fm, "nzl": obs((n,)), "nzf": obs((n, MAX_F)) * fm[..., None],
                        "nfm": fm, "term": (rng.random(n) < 0.02).astype(np.float32)})
    return rep


class Variant:
    """One implementation's update, timed in wall-clock and in this thread's CPU time."""

    def __init__(self, name: str, update, sample) -> None:
        self.name, self.update, self.sample = name, update, sample
        self.n, self.t, self.cpu = 0, 0.0, 0.0
        self.rounds: list[tuple[int, float, float]] = []  # (updates, wall s, cpu s) per round

    def step(self) -> None:
        """One update (its batch sampled, as in training), added to the current round."""
        t0, c0 = time.perf_counter(), time.thread_time()
        self.update(self.sample())
        wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
        self.n, self.t, self.cpu = self.n + 1, self.t + wall, self.cpu + cpu
        n, w, c = self.rounds[-1]
        self.rounds[-1] = (n + 1, w + wall, c + cpu)

    def run_for(self, seconds: float) -> None:
        self.rounds.append((0, 0.0, 0.0))
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            self.step()

    @property
    def rate(self) -> float:
        return self.n / self.t if self.t else float("nan")

    @property
    def cpu_rate(self) -> float:
        return self.n / self.cpu if self.cpu else float("nan")

    def round_rate(self, r: int) -> float:
        n, wall, _ = self.rounds[r]
        return n / wall




def _equivalence(ours_by_precision: dict[str, ACMASAC], plain: PlainEagerSAC, b: dict, bf16_batches: list[dict]) -> dict:
    """The checks run before timing; refuses (returns None) when a baseline does not compute what ours does.

    fp32 and float64 are held to the algebra (every loss and gradient tensor within 1e-4 and 1e-6 of lean's,
    max-abs relative): that is the check that ours computes lean's update. bf16 runs the same code under autocast,
    so its check is that rounding costs ours no more than it costs lean (check_bf16_rounding); the max-abs figures
    against lean fp32 are printed beside it. A bf16 that fails is not timed (`bf16_refused`), fp32 still is."""
    out = {"plain_eval_outputs_max_abs_diff": check_same_computation(ours_by_precision["fp32"], plain, b)}
    tolerances = {"float64": 1e-6, "float32": 1e-4}
    for label, dtype in (("float64", torch.float64), ("float32", torch.float32)):
        diffs = check_lean_equivalence(ours_by_precision["fp32"], b, dtype)
        worst = max(diffs.values())
        print(f"lean baseline vs ours ({label}): one update, same weights, batch and noise, dropout off: "
              + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items()) + f" (largest relative difference; tolerance {tolerances[label]:g})")
        out[f"lean_max_rel_diff_{label}"] = worst
        if not worst <= tolerances[label]:
            print(f"the lean baseline does not compute what ours ({label}) does; refusing to compare", file=sys.stderr)
            return None
    if "bf16" in ours_by_precision:
        diffs = check_lean_equivalence(ours_by_precision["bf16"], b, torch.float32)
        rounding = check_bf16_rounding(ours_by_precision["bf16"], bf16_batches)
        out["lean_max_rel_diff_bf16"] = max(diffs.values())
        out["bf16_rounding"] = rounding
        out["bf16_refused"] = not rounding["worst_score"] <= 1.0
        print("ours (bf16) vs lean (fp32): " + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items())
              + f" (max-abs relative); against what bf16 costs lean: worst {rounding['worst']}, ours off by "
              f"{rounding['worst_error_ours']:.3f} where lean in bf16 is off by {rounding['worst_error_lean_bf16']:.3f}, "
              f"score {rounding['worst_score']:.2f} (tolerance 1: ours' error <= {BF16_FACTOR:g} x lean-bf16's + "
              f"{BF16_FLOOR:g}; batch {rounding['worst_batch'] + 1} of {rounding['batches']}); at most "
              f"{rounding['past_half_most']} of {rounding['checked']} losses and tensors score over 0.5 on a batch")
        if out["bf16_refused"]:
            print("ours (bf16) rounds the update worse than bf16 rounds the lean one; bf16 is not timed", file=sys.stderr)
    print(f"plain baseline vs ours, eval-mode outputs (actions' mu/log_std, Q_L, Q_F; pair geometry off): max |diff| = "
          f"{out['plain_eval_outputs_max_abs_diff']:.1e}")
    if out["plain_eval_outputs_max_abs_diff"] > 1e-4:
        print("the plain baseline does not compute what ours does; refusing to compare", file=sys.stderr)
        return None
    return out


def bf16_units() -> str | None:
    """The CPU's bf16 matrix units as /proc/cpuinfo names them (AMX-BF16, AVX512-BF16), or None without them.

    Without them PyTorch emulates bf16 matmuls (measured on an AVX2-only AMD EPYC: 0.26 updates/s against
    fp32's 3.4; its rounding then failed the earlier, max-abs bf16 check), so the bf16 variant is only timed
    where the units exist (--precisions both forces it)."""
    try:
        flags = next((ln.split(":", 1)[1].split() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                      if ln.startswith("flags")), [])
    except OSError:
        return None
    found = [f for f in ("amx_bf16", "avx512_bf16") if f in flags]
    return ", ".join(found) or None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=40.0,
                    help="timed seconds per variant on average (the variants take turns, one update each)")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1, help="torch threads for every variant (default 1: the bar's figure)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--precisions", choices=("auto", "fp32", "both"), default="auto",
                    help="which of ours to time: auto (bf16 too where the CPU has bf16 units), fp32, or both")
    args = ap.parse_args(argv)
    units = bf16_units()
    with_bf16 = args.precisions == "both" or (args.precisions == "auto" and units is not None)
    print(f"CPU bf16 units: {units or 'none'}; ours timed in " + ("bf16 and fp32" if with_bf16 else "fp32 only"))
    cores = os.cpu_count() or 1
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rep = filled_replay(4096)
    gen = torch.Generator().manual_seed(1)
    base_cfg = SACConfig(profile=PROFILE, batch_size=args.batch)

    ours32 = ACMASAC(base_cfg)
    ours16 = ACMASAC(SACConfig(**{**base_cfg.to_dict(), "bf16": True}))
    ours16.load_state_dict(ours32.state_dict())
    lean, plain = LeanEagerSAC(base_cfg), PlainEagerSAC(base_cfg)
    # stage 5 batches (5 followers); the plain baseline pads to the global maximum, which at stage 5 is the same 5
    s5 = lambda: rep.sample(5, args.batch, 5, generator=gen)  # noqa: E731
    s1 = lambda: rep.sample(1, args.batch, 1, generator=gen)  # noqa: E731

    checks = _equivalence({"fp32": ours32, **({"bf16": ours16} if with_bf16 else {})}, plain, s5(),
                          [s5() for _ in range(BF16_CHECK_BATCHES)] if with_bf16 else [])
    if checks is None:
        return 1
    with_bf16 = with_bf16 and not checks.get("bf16_refused", False)

    ours32_v = Variant("ours fp32", ours32.update, s5)
    ours16_v = Variant("ours bf16", ours16.update, s5) if with_bf16 else None
    lean_v = Variant("lean eager fp32 (baseline)", lean.update, s5)
    plain_v = Variant("plain eager fp32 (old baseline)", plain.update, s5)
    # Context, not the bar: the lean update in bf16 too, so that what precision gives and what the implementation
    # gives can be told apart
    lean16_v = Variant("lean eager bf16 (context)", LeanEagerSAC(ours16.cfg).update, s5) if with_bf16 else None
    variants = [v for v in (ours16_v, ours32_v, lean_v, plain_v, lean16_v) if v is not None]
    for v in variants:  # warm-up: allocator, oneDNN primitive caches, Adam state creation
        for _ in range(3):
            v.update(v.sample())
    for r in range(args.rounds):
        # Interleaved one update at a time (the order rotated each round), so that load from other jobs, which
        # comes in bursts of seconds on a shared machine, hits every variant alike.
        for v in variants:
            v.rounds.append((0, 0.0, 0.0))
        order = variants[r % len(variants):] + variants[:r % len(variants)]
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < args.seconds * len(variants) / args.rounds:
            for v in order:
                v.step()
        rates = [v.round_rate(r) for v in variants]
        best = max(v.round_rate(r) for v in (ours16_v, ours32_v) if v is not None)
        print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{v.name} {x:.2f}/s" for v, x in zip(variants, rates))
              + f"; ours / lean {best / lean_v.round_rate(r):.2f}x, ours / plain {best / plain_v.round_rate(r):.2f}x", flush=True)
    bf16_faster = ours16_v is not None and ours16_v.rate >= ours32_v.rate
    best = ours16_v if bf16_faster else ours32_v
    one = Variant("ours stage 1 (1 follower, " + ("bf16" if bf16_faster else "fp32") + ")",
                  ACMASAC(SACConfig(**{**base_cfg.to_dict(), "bf16": bf16_faster})).update, s1)
    for _ in range(3):
        one.update(one.sample())
    one.run_for(max(args.seconds / 4, 5.0))

    per_round = lambda a, b: [round(a.round_rate(r) / b.round_rate(r), 2) for r in range(args.rounds)]  # noqa: E731
    ratio_lean, ratio_plain = best.rate / lean_v.rate, best.rate / plain_v.rate
    print()
    print(f"{'variant':<40} {'updates':>8} {'wall s':>8} {'updates/s':>10} {'per CPU s':>10}")
    for v in variants + [one]:
        print(f"{v.name:<40} {v.n:>8d} {v.t:>8.1f} {v.rate:>10.2f} {v.cpu_rate:>10.2f}")
    print(f"\nbatch {args.batch}, 5 followers, paper profile (obs dim {OBS_DIM}), torch threads {args.threads} for every variant, "
          f"torch {torch.__version__}; ours best = {best.name}")
    print(f"ratio vs lean eager = {ratio_lean:.2f}x (median of rounds {np.median(per_round(best, lean_v)):.2f}x; "
          f"per CPU second {best.cpu_rate / lean_v.cpu_rate:.2f}x); ratio vs plain eager = {ratio_plain:.2f}x")
    print(f"the plain baseline pads every batch to the global maximum of {MAX_F} followers, so at stage 1 it runs at its "
          f"5-follower rate: ours at stage 1 is {one.rate / plain_v.rate:.1f}x it")
    load = os.getloadavg()[0]
    note = (f"absolute rates depend on the machine and its load (1-min load average {load:.1f} on {cores} cores at the end "
            "of this run); the ratios, measured in interleaved rounds of the same run, are the comparable figures")
    print("note: " + note)
    print(json.dumps({"updates_per_s": round(best.rate, 3), "updates_per_s_variant": "bf16" if bf16_faster else "fp32",
                      "lean_baseline_updates_per_s": round(lean_v.rate, 3), "ratio_vs_lean": round(ratio_lean, 3),
                      "ratio_vs_lean_per_round": per_round(best, lean_v),
                      "ratio_vs_lean_median_round": round(float(np.median(per_round(best, lean_v))), 3),
                      "ratio_vs_lean_cpu_time": round(best.cpu_rate / lean_v.cpu_rate, 3),
                      "baseline_updates_per_s": round(plain_v.rate, 3), "ratio": round(ratio_plain, 3),
                      "ratio_per_round": per_round(best, plain_v),
                      "updates_per_s_fp32": round(ours32_v.rate, 3), "updates_per_s_bf16": round(ours16_v.rate, 3) if ours16_v else None,
                      "lean_bf16_updates_per_s": round(lean16_v.rate, 3) if lean16_v else None,
                      "ratio_bf16_vs_lean_bf16": round(ours16_v.rate / lean16_v.rate, 3) if lean16_v else None,
                      "cpu_bf16_units": units,
                      "updates_per_cpu_s": {v.name: round(v.cpu_rate, 3) for v in variants},
                      "updates_per_s_1_follower": round(one.rate, 3),
                      "ratio_1_follower_vs_padded_baseline": round(one.rate / plain_v.rate, 3),
                      "batch": args.batch, "followers": 5, "profile": PROFILE, "threads": args.threads,
                      "seconds_per_variant": args.seconds, "rounds": args.rounds, "load_average_1min": round(load, 2),
                      "equivalence": checks, "note": note}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The training-time forward passes of the AC-MASAC networks, fused: what ACMASAC.update runs.

Owns the update's arithmetic for the actors and the twin critic. It computes what the modules'
own `forward` computes (policies.networks, which stays the reference: acting, forward_single and
the ONNX export run it), from the modules' own parameters, read at every call (no copies, no new
parameters, so state_dict keys, checkpoints and warm starts are untouched), with less work:

- Pair geometry is factorised out of the keys and values. The reference adds each pair's
  projected geometry g_ij = W r_ij + b to entity j's key and value, so it materialises a key and
  a value per (query, key) pair, (..., Nq, Nk, E) each. Here the score is q_i.k_j + (W_h^T q_i).r_ij
  per head and the context sum_j w_ij v_j + W_h (sum_j w_ij r_ij), with r_ij extended by a 1 for
  the bias: per pair, 8 numbers per head instead of 2E. Same sums, reassociated.
- Inputs are prepared once per batch (`Scene`): the normalised features, the geometry of every
  pair (one call for the leader's row and the followers' rows) and the validity masks, which are
  the same for both actors and both critic branches.
- Encoders that read the same input are one batched matmul per layer: the leader actor's and
  the follower actor's leader encoders; the leader actor's follower encoder and the follower
  actor's self and teammate encoders.
- The critic's target, online and policy passes encode each (observation, action) set once;
  in the actor step the replayed actions' embeddings are made without autograd (nothing flows
  back to them).

Masked keys get MASK_FILL added to their scores instead of written over them: either way their
weight is exactly 0 (the query's own token is always valid, so a row's maximum is finite).
Dropout masks are drawn on another layout than the reference's, so with dropout on the two draw
different (equally distributed) masks; with dropout off (eval mode) they agree to float rounding,
which tests/test_learner.py checks against the modules and benchmarks/learner_throughput.py
checks against a plain implementation of the whole update."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from policies.features import follower_features, leader_features, relative_features
from policies.networks import DROPOUT, HEADS, LOG_STD_MAX, LOG_STD_MIN, MASK_FILL, AttentionBlock, TwinAttention, TwinLinear
from policies.pooling import MeanPoolBlock, TwinMeanPool


@dataclass
class Scene:
    """One batch's network inputs that do not depend on any weight (computed without autograd).

    fl (B, Dl) and ff (B, F, Df): the normalised features; rel (B, 1 + F, 1 + F, R + 1): the
    geometry of every (query, key) pair, row 0 the leader's, rows 1.. the followers', with a
    trailing 1 (the geometry projection's bias); bias (B, 1 + F, 1 + F): 0 for a valid key, MASK_FILL
    for a masked one; weight (B, 1 + F, 1 + F): the mean-pooling weights (valid / count)."""

    fl: torch.Tensor
    ff: torch.Tensor
    rel: torch.Tensor
    bias: torch.Tensor
    weight: torch.Tensor

    @staticmethod
    def pair(z_leader: torch.Tensor, z_followers: torch.Tensor, follower_mask: torch.Tensor, next_leader: torch.Tensor,
             next_followers: torch.Tensor, next_mask: torch.Tensor) -> tuple["Scene", "Scene"]:
        """The Scenes of a batch and of its next states, prepared in one pass."""
        both = Scene.of(torch.cat([z_leader, next_leader]), torch.cat([z_followers, next_followers]),
                        torch.cat([follower_mask, next_mask]))
        b = z_leader.shape[0]
        fields = ("fl", "ff", "rel", "bias", "weight")
        return (Scene(*(getattr(both, f)[:b] for f in fields)), Scene(*(getattr(both, f)[b:] for f in fields)))

    @staticmethod
    @torch.no_grad()
    def of(z_leader: torch.Tensor, z_followers: torch.Tensor, follower_mask: torch.Tensor) -> "Scene":
        b, n_f = follower_mask.shape
        everyone = torch.cat([z_leader.unsqueeze(1), z_followers], dim=1)
        rel = relative_features(everyone, everyone)
        rel = torch.cat([rel, rel.new_ones(*rel.shape[:-1], 1)], dim=-1)
        ent_ok = torch.cat([torch.ones_like(follower_mask[:, :1]), follower_mask], dim=1)  # (B, 1 + F)
        own = torch.eye(n_f + 1, dtype=torch.bool, device=ent_ok.device)
        own[0, 0] = False  # the leader's own token is ent_ok[:, 0], valid anyway; followers' are forced valid
        valid = ent_ok.unsqueeze(1) | own  # row 0: the leader's query (actor and critic), rows 1..: the followers'
        bias = torch.zeros(valid.shape, dtype=rel.dtype).masked_fill_(~valid, MASK_FILL)
        w = valid.to(rel.dtype)
        return Scene(leader_features(z_leader), follower_features(z_followers), rel, bias, w / w.sum(-1, keepdim=True).clamp(min=1.0))


# ---------------------------------------------------------------------------------------------
# Layers with a leading member axis M: the twins of the critic (M = 2) or stacked encoders
# ---------------------------------------------------------------------------------------------
def _members(layer: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """A layer's weight as (M, in, out) and bias as (M, 1, out): views of its parameters."""
    if isinstance(layer, TwinLinear):
        return layer.weight, layer.bias
    return layer.weight.t().unsqueeze(0), layer.bias.view(1, 1, -1)


def _linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(M, ..., in) with (M, in, out), (M, 1, out) -> (M, ..., out)."""
    m, *lead, n_in = x.shape
    return torch.baddbmm(b, x.reshape(m, -1, n_in), w).view(m, *lead, w.shape[-1])


def stacked_encoders(encoders: list[nn.Sequential], x: torch.Tensor) -> torch.Tensor:
    """Several `networks.encoder` MLPs (Linear, ReLU, Linear) on the same input (N, in) -> (M, N, out), one
    batched matmul per layer."""
    w1 = torch.stack([e[0].weight.t() for e in encoders])
    b1 = torch.stack([e[0].bias for e in encoders]).unsqueeze(1)
    w2 = torch.stack([e[2].weight.t() for e in encoders])
    b2 = torch.stack([e[2].bias for e in encoders]).unsqueeze(1)
    h = torch.baddbmm(b1, x.expand(len(encoders), *x.shape), w1).relu_()  # in place: baddbmm's backward keeps no output
    return torch.baddbmm(b2, h, w2)


def _per_head(w_geo: torch.Tensor, heads: int) -> torch.Tensor:
    """Geometry weights (M, R + 1, E) -> block diagonal (M, E, heads * (R + 1)): entry [h d + c, h (R + 1) + r]
    is w_geo[r, h d + c], so q @ it gives each head's query mapped into geometry space."""
    m, r1, e = w_geo.shape
    d = e // heads
    eye = torch.eye(heads, dtype=w_geo.dtype, device=w_geo.device)
    return (w_geo.transpose(1, 2).reshape(m, heads, d, 1, r1) * eye.view(1, heads, 1, heads, 1)).reshape(m, e, heads * r1)


def _dropout(w: torch.Tensor) -> torch.Tensor:
    """nn.functional.dropout(w, DROPOUT) with the mask drawn from uniforms (the same distribution; on this
    CPU half the time of the Bernoulli draws dropout makes). The scale is applied as a Python float, as
    dropout applies it, so bf16 weights are rounded once, as there."""
    keep = torch.rand(w.shape, dtype=torch.float32, device=w.device) >= DROPOUT
    return w * keep * (1.0 / (1.0 - DROPOUT))


# ---------------------------------------------------------------------------------------------
# Mixing blocks
# ---------------------------------------------------------------------------------------------
def attention(block: nn.Module, query: torch.Tensor, ents: torch.Tensor, rel: torch.Tensor, bias: torch.Tensor,
              training: bool) -> torch.Tensor:
    """AttentionBlock / TwinAttention, factorised: query (M, B, Nq, E), ents (M, B, Nk, E), rel (B, Nq, Nk, R + 1),
    bias (B, Nq, Nk) -> (M, B, Nq, E).

    Layouts are chosen for PyTorch's CPU kernels at these sizes: the 1/sqrt(d) scale is folded into the
    query weights, the per-head products are batched matmuls over (member, batch, head), the geometry
    products batched over (batch, query) with every member and head in one matrix, and the softmax runs
    with the key axis outermost (over a last dimension of 6 it is about 20 times slower)."""
    m, b, nq, e = query.shape
    nk, r1, h = ents.shape[2], rel.shape[-1], HEADS
    d = e // h
    scale = 1.0 / math.sqrt(d)
    wq, bq = _members(block.q)
    wkv, bkv = _members(block.kv)
    wr, br = _members(block.rel)
    wo, bo = _members(block.o)
    q = _linear(query, wq * scale, bq * scale)  # scaled queries (M, B, Nq, E)
    wk, bk, wv, bv = wkv[..., :e], bkv[..., :e], wkv[..., e:], bkv[..., e:]
    geo = _per_head(torch.cat([wr, br], dim=1), 2 * h)  # keys' and values' heads: (M, 2E, 2H (R + 1)), block diagonal
    geo_k, geo_v = geo[:, :e, :h * r1], geo[:, e:, h * r1:]  # (M, E, H (R + 1)) each
    q_geo = torch.bmm(q.view(m, b * nq, e), geo_k).view(m, b, nq, h, r1)
    rel_bq = rel.reshape(b * nq, nk, r1).to(q_geo.dtype)
    q_geo = q_geo.permute(1, 2, 0, 3, 4).reshape(b * nq, m * h, r1)
    s_g = torch.baddbmm(bias.reshape(b * nq, 1, nk).to(q_geo.dtype), q_geo, rel_bq.transpose(1, 2))
    s_g = s_g.view(b, nq, m, h, nk).permute(2, 0, 3, 1, 4).reshape(m * b * h, nq, nk)  # (M B H, Nq, Nk)
    if nq == 1:
        # One query (the leader's): the query moves into entity space (q_h^T W_k,h, per head) instead of every
        # entity into key space, and the weights average the entities before W_v: two small matmuls per
        # side in place of the key and value projections of all 1 + F entities.
        # Per head, batched over (member, head): q_h (B, d) @ W_k,h^T (d, E). (A block-diagonal (E, H E) matrix
        # would do it in one matmul, at H times the multiply-adds, three quarters of them by zero.)
        q_heads = q.view(m, b, h, d).transpose(1, 2)  # (M, H, B, d)
        q_bias = (q.view(m, b, h, d) * bk.view(m, 1, h, d)).sum(-1).view(m * b * h, 1, 1)  # q_h . b_k,h
        ents_mb = ents.reshape(m * b, nk, e)
        q_ent = torch.matmul(q_heads, wk.transpose(1, 2).reshape(m, h, d, e)).transpose(1, 2).reshape(m * b, h, e)
        s_k = torch.baddbmm(s_g.view(m * b, h, nk) + q_bias.view(m * b, h, 1), q_ent, ents_mb.transpose(1, 2))
    else:
        k, v = _linear(ents, wkv, bkv).view(m, b, nk, 2, e).unbind(3)  # (M, B, Nk, E) each
        qh = q.view(m, b, nq, h, d).transpose(2, 3).reshape(m * b * h, nq, d)
        kh = k.view(m, b, nk, h, d).permute(0, 1, 3, 4, 2).reshape(m * b * h, d, nk)
        s_k = torch.baddbmm(s_g, qh, kh)  # every score term, (M B H, Nq, Nk)
    scores = s_k.view(m, b, h, nq, nk).permute(4, 0, 1, 2, 3).contiguous()  # (Nk, M, B, H, Nq)
    w = torch.softmax(scores, dim=0)
    if training and DROPOUT > 0:
        w = _dropout(w)
    if nq == 1:
        w_mb = w.permute(1, 2, 3, 4, 0).reshape(m * b, h, nk)
        ent_mean = torch.bmm(w_mb, ents_mb).view(m, b, h, e).transpose(1, 2)  # each head's weighted entities (M, H, B, E)
        ctx = torch.matmul(ent_mean, wv.reshape(m, e, h, d).transpose(1, 2)).transpose(1, 2).reshape(m, b, e)  # per head, W_v,h
        ctx = ctx + (w_mb.sum(-1).view(m, b, h, 1) * bv.view(m, 1, h, d)).view(m, b, e)
    else:
        ctx = torch.matmul(w.permute(1, 2, 3, 4, 0), v.view(m, b, nk, h, d).transpose(2, 3))  # (M, B, H, Nq, d)
        ctx = ctx.transpose(2, 3).reshape(m, b * nq, e)
    r_bar = torch.bmm(w.permute(2, 4, 1, 3, 0).reshape(b * nq, m * h, nk), rel_bq)  # each head's weighted geometry
    r_bar = r_bar.view(b, nq, m, h * r1).permute(2, 0, 1, 3).reshape(m, b * nq, h * r1)
    ctx = torch.baddbmm(ctx, r_bar, geo_v.transpose(1, 2))
    return query + _linear(ctx, wo, bo).view(m, b, nq, e)


def mean_pool(block: nn.Module, query: torch.Tensor, ents: torch.Tensor, rel: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """MeanPoolBlock / TwinMeanPool, factorised the same way: weight (B, Nq, Nk) the pooling weights."""
    m, b, nq, e = query.shape
    wv, bv = _members(block.v)
    wr, br = _members(block.rel)
    wo, bo = _members(block.o)
    v = _linear(ents, wv, bv)  # (M, B, Nk, E)
    ctx = torch.matmul(weight.unsqueeze(0), v)  # (M, B, Nq, E)
    r_bar = torch.matmul(weight.unsqueeze(-2), rel).squeeze(-2)  # (B, Nq, R + 1)
    ctx = ctx + _linear(r_bar.expand(m, *r_bar.shape), torch.cat([wr, br], dim=1), torch.zeros_like(bo))
    return query + _linear(ctx, wo, bo)


def mix(block: nn.Module, query: torch.Tensor, ents: torch.Tensor, sc: Scene, rows: slice, training: bool) -> torch.Tensor:
    """One mixing block for the queries of Scene rows `rows`: query (M, B, Nq, E), ents (M, B, 1 + F, E)."""
    rel = sc.rel[:, rows]
    if isinstance(block, (AttentionBlock, TwinAttention)):
        return attention(block, query, ents, rel, sc.bias[:, rows], training)
    if isinstance(block, (MeanPoolBlock, TwinMeanPool)):
        return mean_pool(block, query, ents, rel, sc.weight[:, rows])
    raise TypeError(f"no fused form of {type(block).__name__}; add one to policies/fused.py")


# ---------------------------------------------------------------------------------------------
# The networks
# ---------------------------------------------------------------------------------------------
def _split(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return out[..., :2], out[..., 2:].clamp(LOG_STD_MIN, LOG_STD_MAX)


def actors(leader: nn.Module, follower: nn.Module,
           sc: Scene) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """LeaderActor and FollowerActor on one Scene (every follower, leader valid): ((mu, log_std) (B, 2),
    (mu, log_std) (B, F, 2)), as `leader(zl, zf, fm)` and `follower(zl, zf, fm)` give them."""
    b, n_f, d_f = sc.ff.shape
    e_lead = stacked_encoders([leader.enc_leader, follower.enc_leader], sc.fl)  # (2, B, E)
    e_fol = stacked_encoders([leader.enc_follower, follower.enc_self, follower.enc_other], sc.ff.reshape(b * n_f, d_f))
    e_fol = e_fol.view(3, b, n_f, -1)
    ents_l = torch.cat([e_lead[0].unsqueeze(1), e_fol[0]], dim=1).unsqueeze(0)  # leader actor: itself, followers
    ents_f = torch.cat([e_lead[1].unsqueeze(1), e_fol[2]], dim=1).unsqueeze(0)  # follower actor: leader, followers
    ctx_l = mix(leader.attn, e_lead[0].view(1, b, 1, -1), ents_l, sc, slice(0, 1), leader.attn.training)[0, :, 0]
    ctx_f = mix(follower.attn, e_fol[1].unsqueeze(0), ents_f, sc, slice(1, None), follower.attn.training)[0]
    return _split(leader.head(ctx_l)), _split(follower.head(ctx_f))


def _embed(critic: nn.Module, sc: Scene, a_leader: torch.Tensor, a_followers: torch.Tensor):
    b, n_f = a_followers.shape[:2]
    e_l = critic.enc_leader(torch.cat([sc.fl, a_leader], -1).expand(2, b, -1))  # (2, B, E)
    e_f = critic.enc_follower(torch.cat([sc.ff, a_followers], -1).expand(2, b, n_f, -1))  # (2, B, F, E)
    return e_l, e_f


def _branches(critic, sc: Scene, e_l_query, e_f_keys, e_l_key, e_f_query, a_leader, a_followers):
    """As TwinCritic._branches: the leader branch's query over [itself, e_f_keys], the follower branch's
    queries over [e_l_key, themselves]; heads see each query's own action."""
    b, n_f = a_followers.shape[:2]
    training = critic.training
    ents_l = torch.cat([e_l_query.unsqueeze(2), e_f_keys], dim=2)
    ctx_l = mix(critic.attn_leader, e_l_query.unsqueeze(2), ents_l, sc, slice(0, 1), training)[:, :, 0]
    same_set = e_l_key is e_l_query and e_f_query is e_f_keys  # critic_values: both branches see one entity set
    ents_f = ents_l if same_set else torch.cat([e_l_key.unsqueeze(2), e_f_query], dim=2)
    ctx_f = mix(critic.attn_follower, e_f_query, ents_f, sc, slice(1, None), training)
    q_l = critic.head_leader(torch.cat([ctx_l, a_leader.expand(2, b, 2)], -1))[..., 0]
    q_f = critic.head_follower(torch.cat([ctx_f, a_followers.expand(2, b, n_f, 2)], -1))[..., 0]
    return q_l, q_f


def critic_values(critic: nn.Module, sc: Scene, a_leader: torch.Tensor, a_followers: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """TwinCritic.forward on a Scene: Q_L (2, B), Q_F (2, B, F)."""
    e_l, e_f = _embed(critic, sc, a_leader, a_followers)
    return _branches(critic, sc, e_l, e_f, e_l, e_f, a_leader, a_followers)


def policy_values(critic: nn.Module, sc: Scene, a_leader_new: torch.Tensor, a_followers_new: torch.Tensor, a_leader_old: torch.Tensor,
                  a_followers_old: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """TwinCritic.policy_values on a Scene. The replayed actions' embeddings need no autograd: the
    critic is frozen in the actor step and the replayed actions are data."""
    e_l_new, e_f_new = _embed(critic, sc, a_leader_new, a_followers_new)
    with torch.no_grad():
        e_l_old, e_f_old = _embed(critic, sc, a_leader_old, a_followers_old)
    return _branches(critic, sc, e_l_new, e_f_old, e_l_old, e_f_new, a_leader_new, a_followers_new)

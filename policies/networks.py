"""AC-MASAC networks: role-aware attention actors and the structured attention twin critic.

Leader actor: selective cross-entity attention, query from the leader, keys/values from the
followers (plus a self token). Follower actor: one network shared by all followers, global
context attention over the leader and the other followers (plus self). Critic: two independent Q
networks evaluated as one batched computation (weights stacked on a leading axis of 2), each with
a leader branch and a follower branch over (observation, action) pairs. Keys and values are
projected once per entity; every query keeps at least its own token valid, so an all-masked
teammate set still gives finite outputs. Sizes follow the AC-MASAC paper's appendix table (docs/world.md, Learner).

Beyond the paper: every attention block also sees the pairwise geometry of each (query, key) pair
(policies.features.relative_features), projected linearly and added to that key and value. A
vehicle can only keep its distance from a teammate whose offset it can read."""

from __future__ import annotations

import math

import torch
from torch import nn

from policies.features import (
    RELATIVE_DIM, follower_feature_dim, follower_features, leader_feature_dim, leader_features, relative_features,
)

EMBED = 128
HIDDEN = 256
HEADS = 4
DROPOUT = 0.1
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
MASK_FILL = -1e9  # finite, so a fully masked row (never produced here) could not turn into NaN


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, valid: torch.Tensor, heads: int, dropout: float,
           training: bool) -> torch.Tensor:
    """Multi-head scaled dot-product attention with a key padding mask shared by all heads.

    q (..., Nq, E), k and v (..., Nk, E) or, keys differing per query, (..., Nq, Nk, E);
    valid (..., Nq, Nk) bool -> (..., Nq, E)."""
    if k.dim() == q.dim() + 1:
        return _attend_per_query(q, k, v, valid, heads, dropout, training)
    *lead, nq, e = q.shape
    nk = k.shape[-2]
    d = e // heads
    qh = q.reshape(*lead, nq, heads, d).transpose(-2, -3)  # (..., H, Nq, d)
    kh = k.reshape(*lead, nk, heads, d).transpose(-2, -3)
    vh = v.reshape(*lead, nk, heads, d).transpose(-2, -3)
    scores = qh @ kh.transpose(-1, -2) / math.sqrt(d)  # (..., H, Nq, Nk)
    scores = scores.masked_fill(~valid.unsqueeze(-3), MASK_FILL)
    w = torch.softmax(scores, dim=-1)
    if training and dropout > 0:
        w = nn.functional.dropout(w, dropout, training=True)
    out = w @ vh  # (..., H, Nq, d)
    return out.transpose(-2, -3).reshape(*lead, nq, e)


def _attend_per_query(q, k, v, valid, heads: int, dropout: float, training: bool) -> torch.Tensor:
    """`attend` when every query has its own keys and values (..., Nq, Nk, E): elementwise
    products and sums (the sets are a handful of entities, and it exports to ONNX plainly)."""
    *lead, nq, nk, e = k.shape
    d = e // heads
    qh = q.reshape(*lead, nq, 1, heads, d)
    kh = k.reshape(*lead, nq, nk, heads, d)
    vh = v.reshape(*lead, nq, nk, heads, d)
    scores = (qh * kh).sum(-1) / math.sqrt(d)  # (..., Nq, Nk, H)
    scores = scores.masked_fill(~valid.unsqueeze(-1), MASK_FILL)
    w = torch.softmax(scores, dim=-2)
    if training and dropout > 0:
        w = nn.functional.dropout(w, dropout, training=True)
    out = (w.unsqueeze(-1) * vh).sum(-3)  # (..., Nq, H, d)
    return out.reshape(*lead, nq, e)


def encoder(n_in: int) -> nn.Sequential:
    """Input -> Linear(256) -> ReLU -> Linear(128), the paper's entity encoder."""
    return nn.Sequential(nn.Linear(n_in, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, EMBED))


class AttentionBlock(nn.Module):
    """Query/key/value/output projections plus the attention itself, with a residual to the query."""

    def __init__(self) -> None:
        super().__init__()
        self.q = nn.Linear(EMBED, EMBED)
        self.kv = nn.Linear(EMBED, 2 * EMBED)  # keys and values in one matmul, once per entity
        self.rel = nn.Linear(RELATIVE_DIM, 2 * EMBED)  # pair geometry -> key and value offsets
        self.o = nn.Linear(EMBED, EMBED)

    def forward(self, query: torch.Tensor, entities: torch.Tensor, valid: torch.Tensor, rel: torch.Tensor) -> torch.Tensor:
        """query (..., Nq, E), entities (..., Nk, E), valid (..., Nq, Nk), rel (..., Nq, Nk, RELATIVE_DIM)."""
        kv = self.kv(entities).unsqueeze(-3) + self.rel(rel)  # (..., Nq, Nk, 2E)
        k, v = kv.chunk(2, dim=-1)
        ctx = attend(self.q(query), k, v, valid, HEADS, DROPOUT, self.training)
        return query + self.o(ctx)


def gaussian_head() -> nn.Sequential:
    """Context -> Linear(128) -> ReLU -> (mu, log sigma) for a 2-D action."""
    return nn.Sequential(nn.Linear(EMBED, 128), nn.ReLU(), nn.Linear(128, 4))


def _split(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mu, log_std = out[..., :2], out[..., 2:]
    return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


class LeaderActor(nn.Module):
    """pi_L(z_L, {z_Fj}) with selective cross-entity attention over the followers.

    `block` makes the mixing block (default AttentionBlock; C-MASAC passes policies.pooling.MeanPoolBlock)."""

    def __init__(self, profile: str, block: type[nn.Module] = AttentionBlock) -> None:
        super().__init__()
        self.enc_leader = encoder(leader_feature_dim(profile))  # phi_e^L
        self.enc_follower = encoder(follower_feature_dim(profile))  # phi_e^F
        self.attn = block()
        self.head = gaussian_head()

    def forward(self, z_leader: torch.Tensor, z_followers: torch.Tensor, follower_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z_leader (B, D), z_followers (B, F, D), follower_mask (B, F) bool -> (mu, log_std) (B, 2)."""
        e_l = self.enc_leader(leader_features(z_leader))
        e_f = self.enc_follower(follower_features(z_followers))
        entities = torch.cat([e_l.unsqueeze(1), e_f], dim=1)  # self token first
        valid = torch.cat([torch.ones_like(follower_mask[:, :1]), follower_mask], dim=1).unsqueeze(1)
        rel = relative_features(z_leader.unsqueeze(1), torch.cat([z_leader.unsqueeze(1), z_followers], dim=1))
        ctx = self.attn(e_l.unsqueeze(1), entities, valid, rel)[:, 0]
        return _split(self.head(ctx))


class FollowerActor(nn.Module):
    """pi_F(z_Fi, z_L, {z_Fj}_{j != i}), shared by every follower: global context attention."""

    def __init__(self, profile: str, block: type[nn.Module] = AttentionBlock) -> None:
        super().__init__()
        self.enc_self = encoder(follower_feature_dim(profile))
        self.enc_leader = encoder(leader_feature_dim(profile))
        self.enc_other = encoder(follower_feature_dim(profile))
        self.attn = block()
        self.head = gaussian_head()

    def forward(self, z_leader: torch.Tensor, z_followers: torch.Tensor, follower_mask: torch.Tensor,
                leader_valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """All followers at once: (B, D), (B, F, D), (B, F) -> (mu, log_std) (B, F, 2).

        Each follower's keys are the leader and every valid follower, itself included (its self
        token), so it always has one valid key even when the leader and all teammates are masked."""
        f = follower_features(z_followers)
        e_self = self.enc_self(f)
        e_lead = self.enc_leader(leader_features(z_leader))
        e_other = self.enc_other(f)
        entities = torch.cat([e_lead.unsqueeze(1), e_other], dim=1)  # (B, 1 + F, E)
        n_f = z_followers.shape[1]
        lead_ok = torch.ones_like(follower_mask[:, :1]) if leader_valid is None else leader_valid.reshape(-1, 1).bool()
        key_ok = torch.cat([lead_ok, follower_mask], dim=1).unsqueeze(1).expand(-1, n_f, -1)
        self_token = torch.cat([torch.zeros(n_f, 1, dtype=torch.bool, device=f.device),
                                torch.eye(n_f, dtype=torch.bool, device=f.device)], dim=1)
        valid = key_ok | self_token
        rel = relative_features(z_followers, torch.cat([z_leader.unsqueeze(1), z_followers], dim=1))
        ctx = self.attn(e_self, entities, valid, rel)
        return _split(self.head(ctx))

    def forward_single(self, z_self: torch.Tensor, z_leader: torch.Tensor, z_others: torch.Tensor, others_mask: torch.Tensor,
                       leader_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One follower's view, as a vehicle has it: (B, D), (B, D), (B, M, D), (B, M), (B,) -> (B, 2) each.

        Its keys are the leader, itself and its M teammates: the same set `forward` gives follower
        i, so the two agree (attention does not depend on key order)."""
        f_self = follower_features(z_self)
        e_self = self.enc_self(f_self)
        e_lead = self.enc_leader(leader_features(z_leader))
        e_me = self.enc_other(f_self)
        e_oth = self.enc_other(follower_features(z_others))
        entities = torch.cat([e_lead.unsqueeze(1), e_me.unsqueeze(1), e_oth], dim=1)
        valid = torch.cat([leader_valid.reshape(-1, 1).bool(), torch.ones_like(leader_valid.reshape(-1, 1)).bool(),
                           others_mask.bool()], dim=1).unsqueeze(1)
        rel = relative_features(z_self.unsqueeze(1), torch.cat([z_leader.unsqueeze(1), z_self.unsqueeze(1), z_others], dim=1))
        ctx = self.attn(e_self.unsqueeze(1), entities, valid, rel)[:, 0]
        return _split(self.head(ctx))


def squashed_sample(mu: torch.Tensor, log_std: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """tanh-squashed Gaussian: action in (-1, 1) and its log-probability (summed over the 2 dims)."""
    if deterministic:
        return torch.tanh(mu), torch.zeros(mu.shape[:-1], device=mu.device)
    std = log_std.exp()
    pre = mu + std * torch.randn_like(mu)
    logp = (-0.5 * ((pre - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    logp = logp - (2 * (math.log(2.0) - pre - nn.functional.softplus(-2 * pre))).sum(-1)  # tanh correction
    return torch.tanh(pre), logp


# ---------------------------------------------------------------------------------------------
# The twin critic: every layer carries both Q networks' weights on a leading axis of 2.
# ---------------------------------------------------------------------------------------------
class TwinLinear(nn.Module):
    """Two independent Linear layers applied as one batched matmul: (2, N, in) -> (2, N, out).

    `fp32=True` keeps the layer in float32 under bf16 autocast (the Q outputs: TD targets need
    more than bf16's 8 mantissa bits)."""

    def __init__(self, n_in: int, n_out: int, fp32: bool = False) -> None:
        super().__init__()
        self.fp32 = fp32
        bound = 1.0 / math.sqrt(n_in)  # nn.Linear's default initialisation, per twin
        self.weight = nn.Parameter(torch.empty(2, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(2, 1, n_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        if self.fp32 and torch.is_autocast_enabled("cpu"):
            with torch.autocast("cpu", enabled=False):
                y = self._affine(x.float().reshape(2, -1, shape[-1]))
        else:
            y = self._affine(x.reshape(2, -1, shape[-1]))
        return y.reshape(*shape[:-1], self.weight.shape[-1])

    def _affine(self, x: torch.Tensor) -> torch.Tensor:
        if self.weight.shape[-1] == 1:
            # One output (the Q values): multiply and sum, forward and backward about 2.5x faster on this CPU than
            # the batched matrix-vector product, which runs at 1 to 2 GFLOP/s. (Under bf16 autocast without fp32=True
            # the product would promote to float32, where baddbmm gives bf16: more precise, not less.)
            return (x * self.weight.transpose(1, 2)).sum(-1, keepdim=True) + self.bias
        return torch.baddbmm(self.bias, x, self.weight)


class TwinMLP(nn.Module):
    def __init__(self, sizes: list[int], fp32_output: bool = False) -> None:
        super().__init__()
        n = len(sizes) - 1
        self.layers = nn.ModuleList(TwinLinear(a, b, fp32=fp32_output and i == n - 1)
                                    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x


class TwinAttention(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.q = TwinLinear(EMBED, EMBED)
        self.kv = TwinLinear(EMBED, 2 * EMBED)
        self.rel = TwinLinear(RELATIVE_DIM, 2 * EMBED)
        self.o = TwinLinear(EMBED, EMBED)

    def forward(self, query: torch.Tensor, entities: torch.Tensor, valid: torch.Tensor, rel: torch.Tensor) -> torch.Tensor:
        """As AttentionBlock, both twins at once: query (2, ..., Nq, E), entities (2, ..., Nk, E),
        valid (2, ..., Nq, Nk), rel (..., Nq, Nk, RELATIVE_DIM) shared by the twins."""
        kv = self.kv(entities).unsqueeze(-3) + self.rel(rel.expand(2, *rel.shape))
        k, v = kv.chunk(2, dim=-1)
        ctx = attend(self.q(query), k, v, valid, HEADS, DROPOUT, self.training)
        return query + self.o(ctx)


class TwinCritic(nn.Module):
    """Structured attention twin critic: Q_L and every Q_Fj from all (z, a) pairs, both twins at once.

    `block` makes the two mixing blocks (default TwinAttention; C-MASAC passes policies.pooling.TwinMeanPool)."""

    def __init__(self, profile: str, block: type[nn.Module] = TwinAttention) -> None:
        super().__init__()
        self.enc_leader = TwinMLP([leader_feature_dim(profile) + 2, HIDDEN, EMBED])
        self.enc_follower = TwinMLP([follower_feature_dim(profile) + 2, HIDDEN, EMBED])
        self.attn_leader = block()  # leader branch: query leader, keys followers (+ self)
        self.attn_follower = block()  # follower branch: query follower j, keys leader + followers
        self.head_leader = TwinMLP([EMBED + 2, 128, 1], fp32_output=True)
        self.head_follower = TwinMLP([EMBED + 2, 128, 1], fp32_output=True)

    def _encode(self, fl, ff, a_leader, a_followers):
        b, n_f = ff.shape[:2]
        e_l = self.enc_leader(torch.cat([fl, a_leader], -1).expand(2, b, -1))  # (2, B, E)
        e_f = self.enc_follower(torch.cat([ff, a_followers], -1).expand(2, b, n_f, -1))  # (2, B, F, E)
        return e_l, e_f

    @staticmethod
    def _geometry(z_leader, z_followers):
        """Pair geometry of the leader branch (B, 1, 1 + F, R) and the follower branch (B, F, 1 + F, R)."""
        everyone = torch.cat([z_leader.unsqueeze(1), z_followers], dim=1)
        return relative_features(z_leader.unsqueeze(1), everyone), relative_features(z_followers, everyone)

    def _branches(self, e_l_query, e_f_keys, e_l_key, e_f_query, follower_mask, a_leader, a_followers, rel):
        """Leader branch: query e_l_query over [itself, e_f_keys]. Follower branch: queries
        e_f_query over [e_l_key, e_f_query]. Heads see each query's own action."""
        rel_l, rel_f = rel
        b, n_f = follower_mask.shape
        ent_ok = torch.cat([torch.ones_like(follower_mask[:, :1]), follower_mask], dim=1)  # (B, 1 + F)
        ents_l = torch.cat([e_l_query.unsqueeze(2), e_f_keys], dim=2)
        ctx_l = self.attn_leader(e_l_query.unsqueeze(2), ents_l, ent_ok.unsqueeze(1).expand(2, b, 1, n_f + 1), rel_l)[:, :, 0]
        self_token = torch.cat([torch.zeros(n_f, 1, dtype=torch.bool, device=ent_ok.device),
                                torch.eye(n_f, dtype=torch.bool, device=ent_ok.device)], dim=1)
        valid_f = (ent_ok.unsqueeze(1) | self_token).expand(2, b, n_f, n_f + 1)
        ents_f = torch.cat([e_l_key.unsqueeze(2), e_f_query], dim=2)
        ctx_f = self.attn_follower(e_f_query, ents_f, valid_f, rel_f)
        q_l = self.head_leader(torch.cat([ctx_l, a_leader.expand(2, b, 2)], -1))[..., 0]
        q_f = self.head_follower(torch.cat([ctx_f, a_followers.expand(2, b, n_f, 2)], -1))[..., 0]
        return q_l, q_f

    def forward(self, z_leader: torch.Tensor, z_followers: torch.Tensor, follower_mask: torch.Tensor, a_leader: torch.Tensor,
                a_followers: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, D), (B, F, D), (B, F) bool, (B, 2), (B, F, 2) -> Q_L (2, B), Q_F (2, B, F)."""
        e_l, e_f = self._encode(leader_features(z_leader), follower_features(z_followers), a_leader, a_followers)
        return self._branches(e_l, e_f, e_l, e_f, follower_mask, a_leader, a_followers, self._geometry(z_leader, z_followers))

    def policy_values(self, z_leader: torch.Tensor, z_followers: torch.Tensor, follower_mask: torch.Tensor,
                      a_leader_new: torch.Tensor, a_followers_new: torch.Tensor, a_leader_old: torch.Tensor,
                      a_followers_old: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What each role's actor maximises, in one pass: Q_L(s, a_L new, a_F replayed) and
        Q_F(s, a_L replayed, a_F new). Equal to two forward calls, with the shared work done once."""
        fl, ff = leader_features(z_leader), follower_features(z_followers)
        e_l_new, e_f_new = self._encode(fl, ff, a_leader_new, a_followers_new)
        e_l_old, e_f_old = self._encode(fl, ff, a_leader_old, a_followers_old)
        return self._branches(e_l_new, e_f_old, e_l_old, e_f_new, follower_mask, a_leader_new, a_followers_new,
                              self._geometry(z_leader, z_followers))

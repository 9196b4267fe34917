"""C-MASAC's mixing blocks: masked mean pooling in place of every attention block (docs/methods.md).

Each block takes exactly what policies.networks.AttentionBlock / TwinAttention take (a query, the
entity embeddings, the validity mask of every (query, entity) pair and the pair geometry) and
returns the query plus a projected context, so the actors and the critic around them are the
same modules with the same encoders, heads and pairwise geometry. The one difference is the
weighting: the context is the plain mean of the valid entities' values, not a learned softmax
over query-key scores. There is no query or key projection, and no dropout (there are no
attention weights to drop)."""

from __future__ import annotations

import torch
from torch import nn

from policies.features import RELATIVE_DIM
from policies.networks import EMBED, TwinLinear


def masked_mean(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """values (..., Nq, Nk, E), valid (..., Nq, Nk) bool -> (..., Nq, E): mean over the valid keys.

    A row without a valid key (never produced by the networks: every query keeps its own token)
    gives zeros rather than NaN."""
    w = valid.to(values.dtype).unsqueeze(-1)
    return (values * w).sum(-2) / w.sum(-2).clamp(min=1.0)


class MeanPoolBlock(nn.Module):
    """Value and pair-geometry projections, masked mean over the entities, output projection, residual."""

    def __init__(self) -> None:
        super().__init__()
        self.v = nn.Linear(EMBED, EMBED)
        self.rel = nn.Linear(RELATIVE_DIM, EMBED)  # pair geometry -> value offset, as in AttentionBlock
        self.o = nn.Linear(EMBED, EMBED)

    def forward(self, query: torch.Tensor, entities: torch.Tensor, valid: torch.Tensor, rel: torch.Tensor) -> torch.Tensor:
        """query (..., Nq, E), entities (..., Nk, E), valid (..., Nq, Nk), rel (..., Nq, Nk, RELATIVE_DIM)."""
        v = self.v(entities).unsqueeze(-3) + self.rel(rel)  # (..., Nq, Nk, E)
        return query + self.o(masked_mean(v, valid))


class TwinMeanPool(nn.Module):
    """MeanPoolBlock for both critic twins at once (weights stacked on a leading axis of 2)."""

    def __init__(self) -> None:
        super().__init__()
        self.v = TwinLinear(EMBED, EMBED)
        self.rel = TwinLinear(RELATIVE_DIM, EMBED)
        self.o = TwinLinear(EMBED, EMBED)

    def forward(self, query: torch.Tensor, entities: torch.Tensor, valid: torch.Tensor, rel: torch.Tensor) -> torch.Tensor:
        """query (2, ..., Nq, E), entities (2, ..., Nk, E), valid (2, ..., Nq, Nk), rel (..., Nq, Nk, R) shared by the twins."""
        v = self.v(entities).unsqueeze(-3) + self.rel(rel.expand(2, *rel.shape))
        return query + self.o(masked_mean(v, valid))

"""Stage-proportional replay: one preallocated sub-buffer per curriculum stage.

Transitions are stored padded to the maximum follower count with masks. A batch at stage k
draws rho_old(k) = max(base - decay (k - 1), min) of its samples from the union of the earlier
stages' buffers and the rest from stage k's own (docs/world.md, Learner)."""

from __future__ import annotations

import numpy as np
import torch

FIELDS = ("zl", "zf", "fm", "al", "af", "rl", "rf", "nzl", "nzf", "nfm", "term")


def rho_old(stage: int, base: float = 0.8, decay: float = 0.1, minimum: float = 0.2) -> float:
    """Fraction of a batch drawn from earlier stages at 1-based `stage` (0 at stage 1)."""
    return 0.0 if stage <= 1 else max(base - decay * (stage - 1), minimum)


class SubBuffer:
    """A ring buffer of fixed capacity holding one stage's transitions as torch tensors."""

    def __init__(self, capacity: int, max_followers: int, obs_dim: int) -> None:
        c, f, d = capacity, max_followers, obs_dim
        self.capacity, self.size, self.pos = c, 0, 0
        self.data = {
            "zl": torch.zeros(c, d), "zf": torch.zeros(c, f, d), "fm": torch.zeros(c, f, dtype=torch.bool),
            "al": torch.zeros(c, 2), "af": torch.zeros(c, f, 2), "rl": torch.zeros(c), "rf": torch.zeros(c, f),
            "nzl": torch.zeros(c, d), "nzf": torch.zeros(c, f, d), "nfm": torch.zeros(c, f, dtype=torch.bool),
            "term": torch.zeros(c),
        }

    def add(self, batch: dict[str, np.ndarray]) -> None:
        n = len(batch["rl"])
        idx = (self.pos + np.arange(n)) % self.capacity
        t_idx = torch.from_numpy(idx)
        for k in FIELDS:
            self.data[k][t_idx] = torch.as_tensor(batch[k], dtype=self.data[k].dtype)
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def state_dict(self) -> dict:
        return {"size": self.size, "pos": self.pos, "data": {k: v[: self.size].clone() for k, v in self.data.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.size, self.pos = state["size"], state["pos"]
        for k, v in state["data"].items():
            self.data[k][: self.size] = v


class StageReplay:
    """The collection of per-stage sub-buffers and the stage-proportional sampler."""

    def __init__(self, stages: int, capacity: int, max_followers: int, obs_dim: int,
                 rho_base: float = 0.8, rho_decay: float = 0.1, rho_min: float = 0.2) -> None:
        self.buffers = [SubBuffer(capacity, max_followers, obs_dim) for _ in range(stages)]
        self.rho = (rho_base, rho_decay, rho_min)

    def add(self, stage: int, batch: dict[str, np.ndarray]) -> None:
        self.buffers[stage - 1].add(batch)

    def split(self, stage: int, batch_size: int) -> tuple[int, int]:
        """(from earlier stages, from this stage) counts of a batch at `stage`."""
        old_sizes = [b.size for b in self.buffers[: stage - 1]]
        n_old = int(round(rho_old(stage, *self.rho) * batch_size)) if sum(old_sizes) > 0 else 0
        return n_old, batch_size - n_old

    def sample(self, stage: int, batch_size: int, n_followers: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """A batch padded to `n_followers` (the current stage's count), with a `source_stage` field."""
        n_old, n_new = self.split(stage, batch_size)
        parts: list[tuple[int, torch.Tensor]] = []
        cur = self.buffers[stage - 1]
        if cur.size == 0:
            raise ValueError(f"stage {stage} buffer is empty")
        parts.append((stage - 1, torch.randint(cur.size, (n_new,), generator=generator)))
        if n_old:
            sizes = torch.tensor([b.size for b in self.buffers[: stage - 1]])
            flat = torch.randint(int(sizes.sum()), (n_old,), generator=generator)
            bounds = torch.cumsum(sizes, 0)
            which = torch.searchsorted(bounds, flat, right=True)
            starts = bounds - sizes
            for s in range(stage - 1):
                sel = which == s
                if sel.any():
                    parts.append((s, flat[sel] - starts[s]))
        out = {}
        for k in FIELDS:
            tensors = [self.buffers[s].data[k][i] for s, i in parts]
            t = torch.cat(tensors) if len(tensors) > 1 else tensors[0]
            if k in ("zf", "fm", "af", "rf", "nzf", "nfm"):
                t = t[:, :n_followers]
            out[k] = t
        out["source_stage"] = torch.cat([torch.full((len(i),), s + 1) for s, i in parts])
        return out

    def state_dict(self) -> dict:
        return {"buffers": [b.state_dict() for b in self.buffers], "rho": self.rho}

    def load_state_dict(self, state: dict) -> None:
        for b, s in zip(self.buffers, state["buffers"]):
            b.load_state_dict(s)

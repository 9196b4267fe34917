"""The MLP baselines: MASAC (stochastic actors, twin critics, learned temperatures) and MADDPG
(deterministic actors with Gaussian exploration noise, one critic per role, target actors and
critics). docs/methods.md gives the sizes and where they come from.

Both read the same observations as AC-MASAC through the same in-graph normalisation
(policies.features), and answer the calls the trainer and the exporter make of a learner
(`act`, `update`, `full_state`, `policy_state`, `leader`, `follower`), so swarm-train, swarm-eval
and swarm-export take them unchanged.

- Actors: one MLP per role on that role's own observation only (the leader's z_L, each
  follower's z_F, one network shared by the followers). The teammate inputs of the actor
  interface are accepted and not read.
- Critics: centralised MLPs on the joint observation and action, padded to the world's maximum
  follower count with the padding zeroed and the mask appended; a leader network gives Q_L and a
  follower network gives Q_Fj for every follower slot j. MASAC stacks two independent such
  critics (twins); MADDPG has one."""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from policies.acmasac import UPDATE_METRICS, SACConfig, temperature_step
from policies.features import follower_feature_dim, follower_features, leader_feature_dim, leader_features
from policies.networks import LOG_STD_MAX, LOG_STD_MIN, squashed_sample


@dataclass
class MLPConfig:
    """The [mlp] table of a training config (masac and maddpg only)."""

    hidden: tuple[int, ...] = (256, 256)  # hidden widths of every actor and critic MLP
    exploration_noise: float = 0.1  # maddpg only: std of the Gaussian added to the normalised action while collecting

    def to_dict(self) -> dict:
        return asdict(self)


def _keep_inputs(*tensors: torch.Tensor) -> torch.Tensor:
    """A zero that depends on every tensor (sums of empty slices), added to an output while an
    ONNX export traces it: the exporter drops inputs a graph never reads, and the policy folder's
    graphs must keep the interface's inputs. Exactly 0, whatever the inputs hold."""
    z = torch.zeros(())
    for t in tensors:
        z = z + t.reshape(t.shape[0], -1)[:, :0].float().sum()
    return z


class StackedLinear(nn.Module):
    """n independent Linear layers applied as one batched matmul: (n, N, in) -> (n, N, out)."""

    def __init__(self, n: int, n_in: int, n_out: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(n, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, n_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class StackedMLP(nn.Module):
    """n independent MLPs with ReLU hidden layers, evaluated together: (N, in) -> (n, N, out)."""

    def __init__(self, n: int, sizes: list[int]) -> None:
        super().__init__()
        self.n = n
        self.layers = nn.ModuleList(StackedLinear(n, a, b) for a, b in zip(sizes[:-1], sizes[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.unsqueeze(0).expand(self.n, *x.shape)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _head(out: torch.Tensor, deterministic: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(mu, log_std) of a stochastic head (4 outputs); (pre-tanh action, zeros) of a deterministic one (2)."""
    if deterministic:
        return out, torch.zeros_like(out)
    return out[..., :2], out[..., 2:].clamp(LOG_STD_MIN, LOG_STD_MAX)


class MLPLeaderActor(nn.Module):
    """pi_L(z_L): an MLP on the leader's own observation. Same call signature as the attention actor."""

    def __init__(self, profile: str, hidden: tuple[int, ...], deterministic: bool = False) -> None:
        super().__init__()
        self.deterministic = deterministic
        self.net = mlp([leader_feature_dim(profile), *hidden, 2 if deterministic else 4])

    def forward(self, z_leader: torch.Tensor, z_followers: torch.Tensor, follower_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, D), (B, F, D) unread, (B, F) unread -> (mu, log_std) (B, 2) or, deterministic, (pre-tanh action, 0)."""
        out = self.net(leader_features(z_leader))
        if torch.onnx.is_in_onnx_export():
            out = out + _keep_inputs(z_followers, follower_mask)
        return _head(out, self.deterministic)


class MLPFollowerActor(nn.Module):
    """pi_F(z_Fi): one MLP shared by the followers, on each follower's own observation."""

    def __init__(self, profile: str, hidden: tuple[int, ...], deterministic: bool = False) -> None:
        super().__init__()
        self.deterministic = deterministic
        self.net = mlp([follower_feature_dim(profile), *hidden, 2 if deterministic else 4])

    def forward(self, z_leader: torch.Tensor, z_followers: torch.Tensor, follower_mask: torch.Tensor,
                leader_valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """All followers at once: (B, D) unread, (B, F, D), (B, F) unread -> (B, F, 2) each."""
        return _head(self.net(follower_features(z_followers)), self.deterministic)

    def forward_single(self, z_self: torch.Tensor, z_leader: torch.Tensor, z_others: torch.Tensor, others_mask: torch.Tensor,
                       leader_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One follower's view, as a vehicle has it: only z_self is read -> (B, 2) each."""
        out = self.net(follower_features(z_self))
        if torch.onnx.is_in_onnx_export():
            out = out + _keep_inputs(z_leader, z_others, others_mask, leader_valid)
        return _head(out, self.deterministic)


class JointCritic(nn.Module):
    """n independent centralised critics (n = 2: twins) on the padded joint observation and action.

    A leader network maps the joint input to Q_L, a follower network to one Q_Fj per follower slot."""

    def __init__(self, profile: str, max_followers: int, hidden: tuple[int, ...], n: int) -> None:
        super().__init__()
        self.max_followers = max_followers
        d_in = leader_feature_dim(profile) + max_followers * (follower_feature_dim(profile) + 1 + 2) + 2
        self.leader_net = StackedMLP(n, [d_in, *hidden, 1])
        self.follower_net = StackedMLP(n, [d_in, *hidden, max_followers])

    def joint(self, z_leader: torch.Tensor, z_followers: torch.Tensor, follower_mask: torch.Tensor, a_leader: torch.Tensor,
              a_followers: torch.Tensor) -> torch.Tensor:
        """(B, D), (B, F, D), (B, F) bool, (B, 2), (B, F, 2) -> (B, d_in), padded to max_followers, padding zero."""
        b, f = follower_mask.shape
        m = follower_mask.to(z_leader.dtype)
        ff = follower_features(z_followers) * m.unsqueeze(-1)
        af = a_followers * m.unsqueeze(-1)
        pad = self.max_followers - f
        if pad:
            ff = nn.functional.pad(ff, (0, 0, 0, pad))
            af = nn.functional.pad(af, (0, 0, 0, pad))
            m = nn.functional.pad(m, (0, pad))
        return torch.cat([leader_features(z_leader), ff.reshape(b, -1), m, a_leader, af.reshape(b, -1)], dim=-1)

    def q_leader(self, x: torch.Tensor) -> torch.Tensor:
        """(B, d_in) -> (n, B)."""
        return self.leader_net(x)[..., 0]

    def q_followers(self, x: torch.Tensor, n_followers: int) -> torch.Tensor:
        """(B, d_in) -> (n, B, n_followers)."""
        return self.follower_net(x)[..., :n_followers]


class _MLPLearner(nn.Module):
    """What MASAC and MADDPG share: acting, the masked critic loss, target updates, persistence."""

    algorithm = ""
    deterministic_actors = False
    n_critics = 2

    def __init__(self, cfg: SACConfig, mlp_cfg: MLPConfig, max_followers: int) -> None:
        super().__init__()
        self.cfg, self.mlp_cfg, self.max_followers = cfg, mlp_cfg, max_followers
        hidden = tuple(mlp_cfg.hidden)
        self.leader = MLPLeaderActor(cfg.profile, hidden, self.deterministic_actors)
        self.follower = MLPFollowerActor(cfg.profile, hidden, self.deterministic_actors)
        self.critic = JointCritic(cfg.profile, max_followers, hidden, self.n_critics)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)

    def _actor_params(self) -> list[nn.Parameter]:
        return list(self.leader.parameters()) + list(self.follower.parameters())

    def _make_optimizers(self) -> None:
        self.opt_actor = torch.optim.Adam(self._actor_params(), lr=self.cfg.lr_actor, foreach=True)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=self.cfg.lr_critic, foreach=True)

    def arch(self) -> dict:
        """What rebuilds these networks from a checkpoint."""
        return {"algorithm": self.algorithm, "hidden": list(self.mlp_cfg.hidden), "max_followers": self.max_followers,
                "exploration_noise": self.mlp_cfg.exploration_noise}

    def _sample(self, actor: nn.Module, out: tuple[torch.Tensor, torch.Tensor], deterministic: bool) -> torch.Tensor:
        raise NotImplementedError

    @torch.no_grad()
    def act(self, zl: np.ndarray, zf: np.ndarray, fm: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Normalised actions (E, 1 + F, 2) for a batch of observations."""
        tzl = torch.as_tensor(zl, dtype=torch.float32)
        tzf = torch.as_tensor(zf, dtype=torch.float32)
        tfm = torch.as_tensor(fm, dtype=torch.bool)
        a_l = self._sample(self.leader(tzl, tzf, tfm), deterministic)
        a_f = self._sample(self.follower(tzl, tzf, tfm), deterministic) * tfm.unsqueeze(-1)
        return torch.cat([a_l.unsqueeze(1), a_f], dim=1).numpy().astype(np.float64)

    def _critic_step(self, b: dict[str, torch.Tensor], y_l: torch.Tensor, y_f: torch.Tensor):
        """Regress every critic member on the targets; padding masked out of the follower loss."""
        fm = b["fm"]
        fmf = fm.float()
        x = self.critic.joint(b["zl"], b["zf"], fm, b["al"], b["af"])
        q_l, q_f = self.critic.q_leader(x), self.critic.q_followers(x, fm.shape[1])
        loss_q_l = ((q_l - y_l) ** 2).mean(1).sum()
        loss_q_f = (((q_f - y_f) ** 2) * fmf).sum((1, 2)).sum() / fmf.sum().clamp(min=1.0)
        self.opt_critic.zero_grad(set_to_none=True)
        (loss_q_l + loss_q_f).backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), self.cfg.grad_clip, foreach=True)
        self.opt_critic.step()
        return loss_q_l, loss_q_f, q_l

    def _policy_values(self, b: dict[str, torch.Tensor], a_l: torch.Tensor, a_f: torch.Tensor):
        """Q_L(s, a_L new, a_F replayed) (n, B) and Q_F(s, a_L replayed, a_F new) (n, B, F), critic weights frozen."""
        fm = b["fm"]
        self.critic.requires_grad_(False)
        ql = self.critic.q_leader(self.critic.joint(b["zl"], b["zf"], fm, a_l, b["af"]))
        qf = self.critic.q_followers(self.critic.joint(b["zl"], b["zf"], fm, b["al"], a_f), fm.shape[1])
        self.critic.requires_grad_(True)
        return ql, qf

    def _actor_step(self, loss: torch.Tensor) -> None:
        self.opt_actor.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self._actor_params(), self.cfg.grad_clip, foreach=True)
        self.opt_actor.step()

    @torch.no_grad()
    def _soft_update(self, targets: list[nn.Module], sources: list[nn.Module]) -> None:
        for t, s in zip(targets, sources):
            torch._foreach_lerp_(list(t.parameters()), list(s.parameters()), self.cfg.tau)

    def transfer(self) -> None:
        raise RuntimeError(f"{self.algorithm} trains on a single world: there is no curriculum transfer")

    # -- persistence ---------------------------------------------------------------------------
    _MODULES: tuple[str, ...] = ("leader", "follower", "critic", "critic_target")
    _OPTIMIZERS: tuple[str, ...] = ("opt_actor", "opt_critic")

    def full_state(self) -> dict:
        out = {"cfg": self.cfg.to_dict(), "arch": self.arch()}
        out.update({k: getattr(self, k).state_dict() for k in self._MODULES + self._OPTIMIZERS})
        return out

    def load_full_state(self, s: dict) -> None:
        for k in self._MODULES + self._OPTIMIZERS:
            getattr(self, k).load_state_dict(s[k])
        lrs = {"opt_actor": self.cfg.lr_actor, "opt_critic": self.cfg.lr_critic, "opt_alpha": self.cfg.lr_alpha}
        for k in self._OPTIMIZERS:  # the configuration in force sets the learning rate (as ACMASAC does)
            for group in getattr(self, k).param_groups:
                group["lr"] = lrs[k]

    def policy_state(self) -> dict:
        """Actors and configuration: what acting and export need."""
        return {"cfg": self.cfg.to_dict(), "arch": self.arch(), "leader": self.leader.state_dict(),
                "follower": self.follower.state_dict()}


class MASAC(_MLPLearner):
    """Multi-agent SAC: tanh-Gaussian MLP actors, a centralised MLP twin critic, one temperature per role."""

    algorithm = "masac"

    def __init__(self, cfg: SACConfig, mlp_cfg: MLPConfig, max_followers: int) -> None:
        super().__init__(cfg, mlp_cfg, max_followers)
        self.log_alpha = nn.Parameter(torch.full((2,), float(np.log(cfg.init_alpha))))  # [leader, follower]
        self._make_optimizers()
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=cfg.lr_alpha)

    _OPTIMIZERS = ("opt_actor", "opt_critic", "opt_alpha")

    def _sample(self, out, deterministic: bool) -> torch.Tensor:
        return squashed_sample(*out, deterministic)[0]

    def update(self, b: dict[str, torch.Tensor], update_actor: bool = True) -> dict[str, float]:
        """One SAC step: critics on soft Bellman targets, actors on min-of-twins Q plus entropy, temperatures."""
        c = self.cfg
        fm = b["fm"]
        fmf = fm.float()
        n_valid = fmf.sum().clamp(min=1.0)
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            a_l2, lp_l2 = squashed_sample(*self.leader(b["nzl"], b["nzf"], b["nfm"]))
            a_f2, lp_f2 = squashed_sample(*self.follower(b["nzl"], b["nzf"], b["nfm"]))
            x2 = self.critic_target.joint(b["nzl"], b["nzf"], b["nfm"], a_l2, a_f2 * b["nfm"].unsqueeze(-1))
            not_done = 1.0 - b["term"]
            y_l = b["rl"] * c.reward_scale_leader + c.gamma * not_done * (
                self.critic_target.q_leader(x2).min(0).values - alpha[0] * lp_l2)
            y_f = b["rf"] * c.reward_scale_follower + c.gamma * not_done.unsqueeze(-1) * (
                self.critic_target.q_followers(x2, fm.shape[1]).min(0).values - alpha[1] * lp_f2)
        loss_q_l, loss_q_f, q_l = self._critic_step(b, y_l, y_f)
        if not update_actor:
            self._soft_update([self.critic_target], [self.critic])
            out = torch.stack([loss_q_l, loss_q_f, alpha[0], alpha[1], q_l.mean()]).detach().tolist()
            return dict(zip(("loss_q_leader", "loss_q_follower", "alpha_leader", "alpha_follower", "q_leader"), out))

        a_l, lp_l = squashed_sample(*self.leader(b["zl"], b["zf"], fm))
        a_f, lp_f = squashed_sample(*self.follower(b["zl"], b["zf"], fm))
        ql_new, qf_new = self._policy_values(b, a_l, a_f * fm.unsqueeze(-1))
        loss_pi_l = (alpha[0] * lp_l - ql_new.min(0).values).mean()
        loss_pi_f = ((alpha[1] * lp_f - qf_new.min(0).values) * fmf).sum() / n_valid
        self._actor_step(loss_pi_l + loss_pi_f)

        temperature_step(self.log_alpha, self.opt_alpha, lp_l, lp_f, fmf, n_valid, c.target_entropy)

        self._soft_update([self.critic_target], [self.critic])
        out = torch.stack([loss_q_l, loss_q_f, loss_pi_l, loss_pi_f, alpha[0], alpha[1], q_l.mean(), -lp_l.mean()]).detach()
        return dict(zip(UPDATE_METRICS, out.tolist()))

    def full_state(self) -> dict:
        return super().full_state() | {"log_alpha": self.log_alpha.detach().clone()}

    def load_full_state(self, s: dict) -> None:
        super().load_full_state(s)
        with torch.no_grad():
            self.log_alpha.copy_(s["log_alpha"])

    def policy_state(self) -> dict:
        return super().policy_state() | {"log_alpha": self.log_alpha.detach().clone()}


class MADDPG(_MLPLearner):
    """MADDPG: deterministic MLP actors (tanh), Gaussian exploration noise, a centralised critic per
    role (no twins, no entropy), target actors and target critics updated with tau."""

    algorithm = "maddpg"
    deterministic_actors = True
    n_critics = 1
    _MODULES = ("leader", "follower", "critic", "critic_target", "leader_target", "follower_target")

    def __init__(self, cfg: SACConfig, mlp_cfg: MLPConfig, max_followers: int) -> None:
        super().__init__(cfg, mlp_cfg, max_followers)
        self.leader_target = copy.deepcopy(self.leader).requires_grad_(False)
        self.follower_target = copy.deepcopy(self.follower).requires_grad_(False)
        self._make_optimizers()

    def _sample(self, out, deterministic: bool) -> torch.Tensor:
        a = torch.tanh(out[0])
        if deterministic or self.mlp_cfg.exploration_noise == 0:
            return a
        return (a + self.mlp_cfg.exploration_noise * torch.randn_like(a)).clamp(-1.0, 1.0)

    def update(self, b: dict[str, torch.Tensor], update_actor: bool = True) -> dict[str, float]:
        """One MADDPG step: critics on targets from the target actors and critics, then each role's
        actor ascends its own critic with the other role's replayed action held fixed."""
        c = self.cfg
        fm = b["fm"]
        fmf = fm.float()
        with torch.no_grad():
            a_l2 = torch.tanh(self.leader_target(b["nzl"], b["nzf"], b["nfm"])[0])
            a_f2 = torch.tanh(self.follower_target(b["nzl"], b["nzf"], b["nfm"])[0]) * b["nfm"].unsqueeze(-1)
            x2 = self.critic_target.joint(b["nzl"], b["nzf"], b["nfm"], a_l2, a_f2)
            not_done = 1.0 - b["term"]
            y_l = b["rl"] * c.reward_scale_leader + c.gamma * not_done * self.critic_target.q_leader(x2)[0]
            y_f = b["rf"] * c.reward_scale_follower + c.gamma * not_done.unsqueeze(-1) * self.critic_target.q_followers(
                x2, fm.shape[1])[0]
        loss_q_l, loss_q_f, q_l = self._critic_step(b, y_l, y_f)
        if not update_actor:
            self._soft_update([self.critic_target], [self.critic])
            out = torch.stack([loss_q_l, loss_q_f, q_l.mean()]).detach().tolist()
            return dict(zip(("loss_q_leader", "loss_q_follower", "q_leader"), out))

        a_l = torch.tanh(self.leader(b["zl"], b["zf"], fm)[0])
        a_f = torch.tanh(self.follower(b["zl"], b["zf"], fm)[0]) * fm.unsqueeze(-1)
        ql_new, qf_new = self._policy_values(b, a_l, a_f)
        loss_pi_l = -ql_new[0].mean()
        loss_pi_f = -(qf_new[0] * fmf).sum() / fmf.sum().clamp(min=1.0)
        self._actor_step(loss_pi_l + loss_pi_f)
        self._soft_update([self.critic_target, self.leader_target, self.follower_target], [self.critic, self.leader, self.follower])
        out = torch.stack([loss_q_l, loss_q_f, loss_pi_l, loss_pi_f, q_l.mean()]).detach().tolist()
        return dict(zip(("loss_q_leader", "loss_q_follower", "loss_pi_leader", "loss_pi_follower", "q_leader"), out))

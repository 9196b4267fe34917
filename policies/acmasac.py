"""AC-MASAC: multi-agent soft actor-critic with role-aware attention (docs/world.md, Learner).

One dataclass of hyperparameters, one learner class, one update function to read top to bottom.
The update is made fast without changing what it computes: it runs the networks through
policies/fused.py (pair geometry factorised out of the per-pair keys and values, inputs prepared
once per batch, encoders sharing an input batched, CPU-friendly layouts; the modules' own forward
stays the reference for acting and export), twin critics as one batched pass, critic weight
gradients skipped in the actor step, batches padded only to the stage's followers, bf16 autocast
where configured (sac.bf16, the recipe's choice: benchmarks/learner_throughput.py measures both)."""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from policies import fused
from policies.networks import AttentionBlock, FollowerActor, LeaderActor, TwinAttention, TwinCritic, squashed_sample


UPDATE_METRICS = ("loss_q_leader", "loss_q_follower", "loss_pi_leader", "loss_pi_follower", "alpha_leader",
                  "alpha_follower", "q_leader", "entropy_leader")


def temperature_step(log_alpha: nn.Parameter, opt: torch.optim.Optimizer, lp_l: torch.Tensor, lp_f: torch.Tensor,
                     fmf: torch.Tensor, n_valid: torch.Tensor, target_entropy: float) -> None:
    """One step of the SAC temperatures, [leader, follower], towards the target entropy: the leader's from its batch
    log-probabilities lp_l (B,), the followers' from lp_f (B, F) over the valid slots (mask fmf, count n_valid)."""
    ent_l = (lp_l.detach() + target_entropy).mean()
    ent_f = ((lp_f.detach() + target_entropy) * fmf).sum() / n_valid
    loss_alpha = -(log_alpha[0] * ent_l + log_alpha[1] * ent_f)
    opt.zero_grad(set_to_none=True)
    loss_alpha.backward()
    opt.step()


@dataclass
class SACConfig:
    """Every learner hyperparameter in one place, its defaults the recipe (configs/train/acmasac.toml): the AC-MASAC
    paper's appendix where it gives a value, ours (marked) where it does not or where we measured better."""

    profile: str = "paper"
    gamma: float = 0.99
    tau: float = 0.01
    lr_actor: float = 1e-4
    lr_critic: float = 3e-4
    lr_alpha: float = 3e-4
    batch_size: int = 256
    target_entropy: float = -0.1
    init_alpha: float = 0.05  # (decision) a small start: the scaled rewards below are small against 0.2's entropy bonus
    # (decision) raw rewards reach +-1000; scaled inside the learner only, so the goal bonus becomes +100
    reward_scale_leader: float = 0.1
    reward_scale_follower: float = 0.01
    grad_clip: float = 10.0
    # bf16 autocast for the forward passes. Off in the recipe: it is only faster on CPUs with bf16 units (AVX512-BF16,
    # AMX); on one without, benchmarks/learner_throughput.py measured 0.31 updates/s against fp32's 4.2 (13x slower)
    bf16: bool = False
    # (decision, beyond the paper) > 0: each actor's loss adds bc_coef times the squared distance of its mean
    # action to the replayed one, a behaviour-cloning anchor as in TD3+BC (Fujimoto and Gu, NeurIPS 2021) but in
    # units of the scaled Q (no division by the batch's |Q|: a fresh critic's Q is near 0 and would blow the SAC
    # term up). With a shielded stage and run.explore = false the replay holds the policy's own mean actions as the
    # separation filter let them fly, so the actors learn the filter's corrections (docs/safety.md). 0: the
    # plain SAC loss (the paper).
    bc_coef: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


class ACMASAC(nn.Module):
    """Leader actor, shared follower actor, twin critic (+ target) and one temperature per role.

    `actor_block` / `critic_block` make the mixing blocks (attention by default; C-MASAC passes the
    mean-pooling blocks of policies.pooling, see policies.methods)."""

    def __init__(self, cfg: SACConfig, actor_block: type[nn.Module] = AttentionBlock,
                 critic_block: type[nn.Module] = TwinAttention) -> None:
        super().__init__()
        self.cfg = cfg
        self._critic_block = critic_block
        self.leader = LeaderActor(cfg.profile, actor_block)
        self.follower = FollowerActor(cfg.profile, actor_block)
        self.critic = TwinCritic(cfg.profile, critic_block)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.full((2,), float(np.log(cfg.init_alpha))))  # [leader, follower]
        self._make_optimizers()

    def _make_optimizers(self) -> None:
        c = self.cfg
        actor_params = list(self.leader.parameters()) + list(self.follower.parameters())
        self.opt_actor = torch.optim.Adam(actor_params, lr=c.lr_actor, foreach=True)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=c.lr_critic, foreach=True)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=c.lr_alpha)

    # -- curriculum transfer -------------------------------------------------------------------
    def transfer(self) -> None:
        """Stage change: actors and temperatures kept, critics (and their optimiser) re-initialised."""
        self.critic = TwinCritic(self.cfg.profile, self._critic_block)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=self.cfg.lr_critic, foreach=True)

    # -- acting --------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, zl: np.ndarray, zf: np.ndarray, fm: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Normalised actions (E, 1 + F, 2) for a batch of observations; dropout off (eval mode)."""
        was = self.training
        self.eval()
        tzl = torch.as_tensor(zl, dtype=torch.float32)
        tzf = torch.as_tensor(zf, dtype=torch.float32)
        tfm = torch.as_tensor(fm, dtype=torch.bool)
        a_l, _ = squashed_sample(*self.leader(tzl, tzf, tfm), deterministic)
        a_f, _ = squashed_sample(*self.follower(tzl, tzf, tfm), deterministic)
        self.train(was)
        a_f = a_f * tfm.unsqueeze(-1)
        return torch.cat([a_l.unsqueeze(1), a_f], dim=1).numpy().astype(np.float64)

    # -- learning ------------------------------------------------------------------------------
    def update(self, b: dict[str, torch.Tensor], update_actor: bool = True) -> dict[str, float]:
        """One SAC gradient step on a batch from StageReplay.sample.

        `update_actor=False` steps the critic alone (the warm-up after a curriculum transfer, when
        the critic is new and its gradients would only pull the transferred actors off course)."""
        c = self.cfg
        fm = b["fm"]
        fmf = fm.float()
        n_valid = fmf.sum().clamp(min=1.0)
        alpha = self.log_alpha.detach().exp()
        scene, next_scene = fused.Scene.pair(b["zl"], b["zf"], fm, b["nzl"], b["nzf"], b["nfm"])

        y_l, y_f = self._targets(b, next_scene, alpha)
        loss_q_l, loss_q_f, q_l_mean = self._critic_loss(b, scene, y_l, y_f, fmf, n_valid)
        self.opt_critic.zero_grad(set_to_none=True)
        (loss_q_l + loss_q_f).backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), c.grad_clip, foreach=True)
        self.opt_critic.step()

        if not update_actor:
            self._soft_update_target()
            out = torch.stack([loss_q_l, loss_q_f, alpha[0], alpha[1], q_l_mean]).detach().tolist()
            return dict(zip(("loss_q_leader", "loss_q_follower", "alpha_leader", "alpha_follower", "q_leader"), out))

        # The critic's weights get no gradients in the actor step (requires_grad off), only the actions do.
        self.critic.requires_grad_(False)
        loss_pi_l, loss_pi_f, lp_l, lp_f = self._actor_loss(b, scene, alpha, fmf, n_valid)
        self.critic.requires_grad_(True)
        self.opt_actor.zero_grad(set_to_none=True)
        (loss_pi_l + loss_pi_f).backward()
        nn.utils.clip_grad_norm_(list(self.leader.parameters()) + list(self.follower.parameters()), c.grad_clip, foreach=True)
        self.opt_actor.step()

        temperature_step(self.log_alpha, self.opt_alpha, lp_l, lp_f, fmf, n_valid, c.target_entropy)

        self._soft_update_target()
        out = torch.stack([loss_q_l, loss_q_f, loss_pi_l, loss_pi_f, alpha[0], alpha[1], q_l_mean, -lp_l.mean()]).detach()
        return dict(zip(UPDATE_METRICS, out.tolist()))

    def _autocast(self):
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.cfg.bf16)

    def _targets(self, b, next_scene, alpha):
        """Soft Bellman targets (B,) and (B, F) from the target twins at the next state, next actions from pi."""
        c = self.cfg
        with torch.no_grad(), self._autocast():
            dist_l2, dist_f2 = fused.actors(self.leader, self.follower, next_scene)
            a_l2, lp_l2 = squashed_sample(*dist_l2)
            a_f2, lp_f2 = squashed_sample(*dist_f2)
            tq_l, tq_f = fused.critic_values(self.critic_target, next_scene, a_l2, a_f2 * b["nfm"].unsqueeze(-1))
            not_done = 1.0 - b["term"]
            y_l = b["rl"] * c.reward_scale_leader + c.gamma * not_done * (tq_l.min(0).values.float() - alpha[0] * lp_l2.float())
            y_f = b["rf"] * c.reward_scale_follower + c.gamma * not_done.unsqueeze(-1) * (
                tq_f.min(0).values.float() - alpha[1] * lp_f2.float())
        return y_l, y_f

    def _critic_loss(self, b, scene, y_l, y_f, fmf, n_valid):
        """Both twins' TD losses (leader, followers over the valid slots) and the mean Q_L."""
        with self._autocast():
            q_l, q_f = fused.critic_values(self.critic, scene, b["al"], b["af"])
        q_l, q_f = q_l.float(), q_f.float()
        loss_q_l = ((q_l - y_l) ** 2).mean(1).sum()
        loss_q_f = (((q_f - y_f) ** 2) * fmf).sum((1, 2)).sum() / n_valid
        return loss_q_l, loss_q_f, q_l.detach().mean()

    def _actor_loss(self, b, scene, alpha, fmf, n_valid):
        """Each role maximises its own Q with the other role's replayed action held fixed; the losses and
        the new actions' log-probabilities."""
        c = self.cfg
        fm = b["fm"]
        with self._autocast():
            dist_l, dist_f = fused.actors(self.leader, self.follower, scene)
            a_l, lp_l = squashed_sample(*dist_l)
            a_f, lp_f = squashed_sample(*dist_f)
            a_f = a_f * fm.unsqueeze(-1)
            ql_new, qf_new = fused.policy_values(self.critic, scene, a_l, a_f, b["al"], b["af"])
        lp_l, lp_f = lp_l.float(), lp_f.float()
        ql_min, qf_min = ql_new.float().min(0).values, qf_new.float().min(0).values
        loss_pi_l = (alpha[0] * lp_l - ql_min).mean()
        loss_pi_f = ((alpha[1] * lp_f - qf_min) * fmf).sum() / n_valid
        if c.bc_coef > 0:
            bc_l = ((torch.tanh(dist_l[0].float()) - b["al"]) ** 2).sum(-1).mean()
            bc_f = (((torch.tanh(dist_f[0].float()) - b["af"]) ** 2).sum(-1) * fmf).sum() / n_valid
            loss_pi_l = loss_pi_l + c.bc_coef * bc_l
            loss_pi_f = loss_pi_f + c.bc_coef * bc_f
        return loss_pi_l, loss_pi_f, lp_l, lp_f

    @torch.no_grad()
    def _soft_update_target(self) -> None:
        """theta_target <- theta_target + tau (theta - theta_target), all tensors in one fused call."""
        torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), self.cfg.tau)

    # -- persistence ---------------------------------------------------------------------------
    def full_state(self) -> dict:
        return {"cfg": self.cfg.to_dict(), "leader": self.leader.state_dict(), "follower": self.follower.state_dict(),
                "critic": self.critic.state_dict(), "critic_target": self.critic_target.state_dict(),
                "log_alpha": self.log_alpha.detach().clone(), "opt_actor": self.opt_actor.state_dict(),
                "opt_critic": self.opt_critic.state_dict(), "opt_alpha": self.opt_alpha.state_dict()}

    def load_full_state(self, s: dict) -> None:
        self.leader.load_state_dict(s["leader"])
        self.follower.load_state_dict(s["follower"])
        self.critic.load_state_dict(s["critic"])
        self.critic_target.load_state_dict(s["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(s["log_alpha"])
        self.opt_actor.load_state_dict(s["opt_actor"])
        self.opt_critic.load_state_dict(s["opt_critic"])
        self.opt_alpha.load_state_dict(s["opt_alpha"])
        # Adam keeps the learning rate in its state; the configuration in force (a resume may
        # change it with --set) is the one that counts.
        for opt, lr in ((self.opt_actor, self.cfg.lr_actor), (self.opt_critic, self.cfg.lr_critic), (self.opt_alpha, self.cfg.lr_alpha)):
            for group in opt.param_groups:
                group["lr"] = lr

    def policy_state(self) -> dict:
        """What acting and export need (actors, temperatures, config): a snapshot a fraction of full_state's size."""
        return {"cfg": self.cfg.to_dict(), "leader": self.leader.state_dict(), "follower": self.follower.state_dict(),
                "log_alpha": self.log_alpha.detach().clone()}

"""AC-MASAC learner: network shapes and masking, the twin critic, transfer, stage-proportional
replay and one update step. Small batches, one thread: these run next to training jobs."""

import copy
from collections import Counter

import numpy as np
import pytest
import torch

from policies.acmasac import UPDATE_METRICS, ACMASAC, SACConfig
from policies.networks import FollowerActor, LeaderActor, TwinCritic, squashed_sample
from policies.replay import FIELDS, StageReplay, rho_old
from script_util import load_script
from sim.contract import obs_dim

torch.set_num_threads(1)


def observations(b, f, d, seed=0, valid=0.7):
    """Plausible raw observations: positions in the airspace, speeds and headings in range."""
    g = torch.Generator().manual_seed(seed)
    u = lambda lo, hi, *s: lo + (hi - lo) * torch.rand(*s, generator=g)  # noqa: E731

    def z(*shape):
        out = torch.empty(*shape, d)
        out[..., 0], out[..., 1] = u(0, 1000, *shape), u(0, 1000, *shape)
        out[..., 2], out[..., 3] = u(10, 30, *shape), u(-3.1, 3.1, *shape)
        out[..., 4], out[..., 5] = u(0, 1000, *shape), u(0, 1000, *shape)
        out[..., 6:] = u(0, 30, *shape, d - 6)
        return out

    zl, zf = z(b), z(b, f)
    fm = torch.rand(b, f, generator=g) < valid
    al, af = u(-1, 1, b, 2), u(-1, 1, b, f, 2)
    return zl, zf, fm, al, af


def nets(profile="paper", seed=0):
    torch.manual_seed(seed)
    return LeaderActor(profile).eval(), FollowerActor(profile).eval(), TwinCritic(profile).eval()


# -- shapes ---------------------------------------------------------------------------------
@pytest.mark.parametrize("profile", ["paper", "extended"])
@pytest.mark.parametrize("f", [1, 5])
def test_output_shapes(profile, f):
    b = 6
    leader, follower, critic = nets(profile)
    zl, zf, fm, al, af = observations(b, f, obs_dim(profile))
    mu, log_std = leader(zl, zf, fm)
    assert mu.shape == log_std.shape == (b, 2)
    mu, log_std = follower(zl, zf, fm)
    assert mu.shape == log_std.shape == (b, f, 2)
    q_l, q_f = critic(zl, zf, fm, al, af)
    assert q_l.shape == (2, b) and q_f.shape == (2, b, f)
    q_l, q_f = critic.policy_values(zl, zf, fm, al, af, al.flip(0), af.flip(0))
    assert q_l.shape == (2, b) and q_f.shape == (2, b, f)
    a, logp = squashed_sample(mu, log_std)
    assert a.shape == (b, f, 2) and logp.shape == (b, f) and a.abs().max() < 1


# -- masking --------------------------------------------------------------------------------
def all_outputs(leader, follower, critic, zl, zf, fm, al, af):
    with torch.no_grad():
        return (*leader(zl, zf, fm), *follower(zl, zf, fm), *critic(zl, zf, fm, al, af))


def test_a_masked_follower_changes_nothing():
    b, f = 16, 5
    leader, follower, critic = nets()
    zl, zf, fm, al, af = observations(b, f, 7, seed=1)
    fm[:, 0] = True  # at least one valid follower per row
    fm[:, 3] = False  # and one that is surely masked
    before = all_outputs(leader, follower, critic, zl, zf, fm, al, af)
    zf2, af2 = zf.clone(), af.clone()
    zf2[~fm] = torch.randn(int((~fm).sum()), 7) * 500 + 200  # a wildly different masked observation
    af2[~fm] = -af2[~fm]
    after = all_outputs(leader, follower, critic, zl, zf2, fm, al, af2)
    mu_l, ls_l, mu_f, ls_f, q_l, q_f = zip(before, after)
    for x, y in (mu_l, ls_l, q_l):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-6)
    for x, y in (mu_f, ls_f):  # valid followers' actions; masked ones are not used
        torch.testing.assert_close(x[fm], y[fm], rtol=0, atol=1e-6)
    torch.testing.assert_close(q_f[0][:, fm], q_f[1][:, fm], rtol=0, atol=1e-6)
    # the test can fail: the same change to a *valid* follower moves the leader's action
    fm_all = torch.ones_like(fm)
    base = all_outputs(leader, follower, critic, zl, zf, fm_all, al, af)
    moved = all_outputs(leader, follower, critic, zl, zf2, fm_all, al, af2)
    assert (base[0] - moved[0]).abs().max() > 1e-3 and (base[4] - moved[4]).abs().max() > 1e-3


def test_leader_mask_for_followers():
    """With leader_valid False the leader's observation does not reach the follower actor."""
    _, follower, _ = nets()
    zl, zf, fm, _, _ = observations(8, 3, 7, seed=2)
    off = torch.zeros(8, dtype=torch.bool)
    with torch.no_grad():
        a = follower(zl, zf, fm, leader_valid=off)
        b = follower(zl * 0.5 + 3.0, zf, fm, leader_valid=off)
        c = follower(zl * 0.5 + 3.0, zf, fm)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    assert (a[0] - c[0]).abs().max() > 1e-4


@pytest.mark.parametrize("train_mode", [False, True])
def test_all_masked_is_finite(train_mode):
    b, f = 8, 5
    leader, follower, critic = nets()
    for m in (leader, follower, critic):
        m.train(train_mode)
    zl, zf, _, al, af = observations(b, f, 7, seed=3)
    fm = torch.zeros(b, f, dtype=torch.bool)
    with torch.no_grad():
        outs = [*leader(zl, zf, fm), *follower(zl, zf, fm, leader_valid=torch.zeros(b, dtype=torch.bool)),
                *critic(zl, zf, fm, al, af), *critic.policy_values(zl, zf, fm, al, af, al, af)]
    assert all(torch.isfinite(o).all() for o in outs)
    a, logp = squashed_sample(*follower(zl, zf, fm, leader_valid=torch.zeros(b, dtype=torch.bool)))
    assert torch.isfinite(a).all() and torch.isfinite(logp).all()


# -- the twin critic ------------------------------------------------------------------------
def test_policy_values_equals_two_forward_calls():
    _, _, critic = nets()
    zl, zf, fm, al_old, af_old = observations(12, 4, 7, seed=4)
    _, _, _, al_new, af_new = observations(12, 4, 7, seed=5)
    with torch.no_grad():
        ql, qf = critic.policy_values(zl, zf, fm, al_new, af_new, al_old, af_old)
        ref_l, _ = critic(zl, zf, fm, al_new, af_old)
        _, ref_f = critic(zl, zf, fm, al_old, af_new)
    torch.testing.assert_close(ql, ref_l, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(qf, ref_f, rtol=1e-5, atol=1e-5)
    assert (ql - critic(zl, zf, fm, al_old, af_old)[0]).abs().max() > 1e-4  # the new actions do matter


def test_policy_values_gradients_equal_two_forward_calls():
    """The actor step differentiates through policy_values: the action gradients must match too."""
    _, _, critic = nets()
    critic.requires_grad_(False)
    zl, zf, fm, al_old, af_old = observations(12, 4, 7, seed=6)
    _, _, _, al0, af0 = observations(12, 4, 7, seed=7)
    al1, af1 = al0.clone().requires_grad_(), af0.clone().requires_grad_()
    ql, qf = critic.policy_values(zl, zf, fm, al1, af1, al_old, af_old)
    (ql.sum() + (qf * fm).sum()).backward()
    al2, af2 = al0.clone().requires_grad_(), af0.clone().requires_grad_()
    (critic(zl, zf, fm, al2, af_old)[0].sum() + (critic(zl, zf, fm, al_old, af2)[1] * fm).sum()).backward()
    torch.testing.assert_close(al1.grad, al2.grad, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(af1.grad, af2.grad, rtol=1e-4, atol=1e-6)


def test_twin_critics_are_independent():
    _, _, critic = nets()
    zl, zf, fm, al, af = observations(10, 3, 7, seed=8)
    with torch.no_grad():
        ql0, qf0 = critic(zl, zf, fm, al, af)
        for p in critic.parameters():
            p[0] += 0.05 * torch.randn_like(p[0])  # twin 0 only
        ql1, qf1 = critic(zl, zf, fm, al, af)
    assert torch.equal(ql0[1], ql1[1]) and torch.equal(qf0[1], qf1[1])
    assert (ql0[0] - ql1[0]).abs().min() > 0 and (qf0[0] - qf1[0]).abs().min() > 0
    assert not torch.equal(ql0[0], ql0[1])  # and the two twins start different


def test_matches_a_plain_multihead_attention_implementation():
    """Our attention blocks against nn.MultiheadAttention with the same weights (the benchmark's baseline)."""
    bench = load_script("benchmarks/learner_throughput.py")
    torch.manual_seed(0)
    ours, plain = ACMASAC(SACConfig(profile="paper")), bench.PlainEagerSAC(SACConfig(profile="paper"))
    zl, zf, fm, al, af = observations(32, 5, 7, seed=9)
    b = {"zl": zl, "zf": zf, "fm": fm, "al": al, "af": af}
    assert bench.check_same_computation(ours, plain, b) < 1e-4


# -- transfer -------------------------------------------------------------------------------
def test_transfer_keeps_actors_and_alphas_and_resets_critics():
    torch.manual_seed(0)
    m = ACMASAC(SACConfig(profile="paper"))
    with torch.no_grad():
        m.log_alpha.copy_(torch.tensor([-1.3, 0.4]))
    actors = copy.deepcopy({"leader": m.leader.state_dict(), "follower": m.follower.state_dict()})
    alpha = m.log_alpha.detach().clone()
    critic_before = copy.deepcopy(m.critic.state_dict())
    m.transfer()
    for name, mod in (("leader", m.leader), ("follower", m.follower)):
        for k, v in mod.state_dict().items():
            assert torch.equal(v, actors[name][k]), k
    assert torch.equal(m.log_alpha.detach(), alpha)
    new = m.critic.state_dict()
    assert new.keys() == critic_before.keys()
    for k in new:
        assert new[k].shape == critic_before[k].shape and not torch.equal(new[k], critic_before[k]), k
        assert torch.equal(m.critic_target.state_dict()[k], new[k]), k
    assert m.critic_target.state_dict()[k].data_ptr() != new[k].data_ptr()  # a copy, not the same tensors
    opt_params = [p for g in m.opt_critic.param_groups for p in g["params"]]
    assert {id(p) for p in opt_params} == {id(p) for p in m.critic.parameters()}
    assert not any(p.requires_grad for p in m.critic_target.parameters())


# -- stage-proportional replay --------------------------------------------------------------
MAXF, D = 5, 7


def tagged_transitions(stage, n):
    """Transitions whose leader reward encodes (stage, index) and whose masks mark the stage's followers."""
    fm = np.zeros((n, MAXF), bool)
    fm[:, :stage] = True
    zf = np.full((n, MAXF, D), float(stage), np.float32)
    return {"zl": np.zeros((n, D)), "zf": zf, "fm": fm, "al": np.zeros((n, 2)), "af": np.zeros((n, MAXF, 2)),
            "rl": stage * 100000.0 + np.arange(n), "rf": np.zeros((n, MAXF)), "nzl": np.zeros((n, D)), "nzf": zf, "nfm": fm,
            "term": np.zeros(n, np.float32)}


@pytest.fixture(scope="module")
def replay():
    rep = StageReplay(5, 4000, MAXF, D)
    for stage, n in ((1, 3000), (2, 1000), (3, 2000), (4, 500), (5, 700)):
        rep.add(stage, tagged_transitions(stage, n))
    return rep


def test_rho_old_schedule():
    assert [rho_old(k) for k in range(1, 6)] == pytest.approx([0.0, 0.7, 0.6, 0.5, 0.4])
    assert rho_old(9) == pytest.approx(0.2) and rho_old(20) == pytest.approx(0.2)


@pytest.mark.parametrize("stage", [1, 2, 3, 4, 5])
def test_replay_draws_the_stage_proportions(replay, stage):
    batch, rounds = 256, 40
    g = torch.Generator().manual_seed(stage)
    sizes = np.array([3000, 1000, 2000, 500, 700])[: stage - 1]
    counts = Counter()
    for _ in range(rounds):
        b = replay.sample(stage, batch, stage, generator=g)
        src = b["source_stage"]
        assert len(src) == batch
        assert int((src < stage).sum()) == round(rho_old(stage) * batch)  # exact count every batch
        assert int((src > stage).sum()) == 0
        # the tags are true: each sample comes from the sub-buffer it says, at a filled index
        tag_stage = (b["rl"] // 100000).long()
        assert torch.equal(tag_stage, src)
        assert ((b["rl"] % 100000) < torch.tensor([3000, 1000, 2000, 500, 700])[src - 1]).all()
        counts.update(src.tolist())
    if stage > 1:  # earlier stages share the old fraction in proportion to their sizes
        n_old = sum(counts[s] for s in range(1, stage))
        expect = sizes / sizes.sum()
        got = np.array([counts[s] for s in range(1, stage)]) / n_old
        assert np.abs(got - expect).max() < 0.04, (got, expect)


def test_stage_one_draws_only_its_own(replay):
    b = replay.sample(1, 128, 1, generator=torch.Generator().manual_seed(0))
    assert (b["source_stage"] == 1).all() and ((b["rl"] // 100000) == 1).all()


def test_sample_is_padded_to_the_current_followers(replay):
    b = replay.sample(3, 64, 3, generator=torch.Generator().manual_seed(0))
    assert set(b) == set(FIELDS) | {"source_stage"}
    assert b["zf"].shape == (64, 3, D) and b["nzf"].shape == (64, 3, D)
    assert b["fm"].shape == b["nfm"].shape == b["rf"].shape == (64, 3) and b["af"].shape == (64, 3, 2)
    assert b["zl"].shape == (64, D) and b["rl"].shape == b["term"].shape == (64,)
    # samples from stage 1 keep their own masks: only follower 0 valid, padding masked
    old = b["source_stage"] == 1
    assert old.any() and b["fm"][old, 0].all() and not b["fm"][old, 1:].any()
    assert b["fm"][b["source_stage"] == 3].all()


def test_replay_ring_and_state_roundtrip():
    rep = StageReplay(2, 100, MAXF, D)
    rep.add(1, tagged_transitions(1, 70))
    rep.add(1, tagged_transitions(1, 70))  # wraps: 140 written into 100 slots
    buf = rep.buffers[0]
    assert buf.size == 100 and buf.pos == 40
    assert buf.data["rl"][:40].tolist() == [100000.0 + i for i in range(30, 70)]
    other = StageReplay(2, 100, MAXF, D)
    other.load_state_dict(rep.state_dict())
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a, b = rep.sample(1, 50, 1, generator=g1), other.sample(1, 50, 1, generator=g2)
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="stage 2 buffer is empty"):
        rep.sample(2, 10, 2)


# -- one update -----------------------------------------------------------------------------
@pytest.mark.parametrize("bf16", [False, True])
def test_one_update_changes_actor_and_critic_and_returns_finite_metrics(bf16):
    torch.manual_seed(0)
    rep = StageReplay(3, 512, MAXF, D)
    rng = np.random.default_rng(0)
    for stage in (1, 2, 3):
        zl, zf, fm, al, af = (t.numpy() for t in observations(300, MAXF, D, seed=stage))
        fm[:, stage:] = False
        rep.add(stage, {"zl": zl, "zf": zf, "fm": fm, "al": al, "af": af * fm[..., None], "rl": rng.normal(0, 50, 300),
                        "rf": rng.normal(0, 50, (300, MAXF)) * fm, "nzl": zl + 1, "nzf": zf + 1, "nfm": fm,
                        "term": (rng.random(300) < 0.1).astype(np.float32)})
    m = ACMASAC(SACConfig(profile="paper", batch_size=64, bf16=bf16))
    before = copy.deepcopy(m.state_dict())
    metrics = m.update(rep.sample(3, 64, 3))
    assert tuple(metrics) == UPDATE_METRICS and all(np.isfinite(v) for v in metrics.values())
    after = m.state_dict()
    changed = {k.split(".")[0] for k in after if not torch.equal(after[k], before[k])}
    assert {"leader", "follower", "critic", "critic_target", "log_alpha"} <= changed
    # the soft update moved the target by tau of the way to the (updated) critic
    k = "critic.head_leader.layers.0.weight"
    expect = before["critic_target" + k[6:]] + m.cfg.tau * (after[k] - before["critic_target" + k[6:]])
    torch.testing.assert_close(after["critic_target" + k[6:]], expect, rtol=0, atol=1e-6)
    assert all(p.requires_grad for p in m.critic.parameters())  # the actor step's freeze was undone
    metrics2 = m.update(rep.sample(3, 64, 3))
    assert all(np.isfinite(v) for v in metrics2.values())


def test_act_is_eval_mode_and_masks_absent_followers():
    torch.manual_seed(0)
    m = ACMASAC(SACConfig(profile="paper")).train()
    zl, zf, fm, _, _ = (t.numpy() for t in observations(6, 4, 7, seed=10))
    a1 = m.act(zl, zf, fm, deterministic=True)
    a2 = m.act(zl, zf, fm, deterministic=True)
    assert a1.shape == (6, 5, 2) and np.array_equal(a1, a2)  # no dropout noise
    assert m.training  # mode restored
    assert np.all(a1[:, 1:][~fm] == 0)
    assert np.all(np.abs(a1) < 1)


def test_critic_warmup_update_leaves_actors_and_alphas_alone():
    torch.manual_seed(0)
    rep = StageReplay(1, 256, MAXF, D)
    rng = np.random.default_rng(1)
    zl, zf, fm, al, af = (t.numpy() for t in observations(200, MAXF, D, seed=4))
    rep.add(1, {"zl": zl, "zf": zf, "fm": fm, "al": al, "af": af * fm[..., None], "rl": rng.normal(0, 50, 200),
                "rf": rng.normal(0, 50, (200, MAXF)) * fm, "nzl": zl + 1, "nzf": zf + 1, "nfm": fm,
                "term": np.zeros(200, np.float32)})
    m = ACMASAC(SACConfig(profile="paper", batch_size=64))
    before = copy.deepcopy(m.state_dict())
    metrics = m.update(rep.sample(1, 64, MAXF), update_actor=False)
    assert all(np.isfinite(v) for v in metrics.values())
    after = m.state_dict()
    changed = {k.split(".")[0] for k in after if not torch.equal(after[k], before[k])}
    assert changed == {"critic", "critic_target"}


@pytest.mark.parametrize("profile", ["paper", "extended"])
def test_follower_forward_and_forward_single_agree(profile):
    """The training path (all followers at once) and the flight path (one vehicle's view, what the
    ONNX graph runs) give the same action to float precision, teammates close enough that the
    pair-geometry term is live, some masked, the leader valid and not."""
    _, follower, _ = nets(profile, seed=3)
    b, f = 8, 5
    zl, zf, fm, _, _ = observations(b, f, obs_dim(profile), seed=4)
    zf[..., 0] = zl[:, None, 0] + torch.linspace(-12, 12, f)  # a tight line around the leader
    zf[..., 1] = zl[:, None, 1] + torch.linspace(5, -5, f)
    fm[:, 0] = True
    with torch.no_grad():
        mu_all, ls_all = follower(zl, zf, fm)
        for lead_ok in (True, False):
            lv = torch.full((b,), lead_ok)
            mu_all, ls_all = follower(zl, zf, fm, leader_valid=lv)
            for i in range(f):
                others = [j for j in range(f) if j != i]
                mu, ls = follower.forward_single(zf[:, i], zl, zf[:, others], fm[:, others], lv)
                ok = fm[:, i]
                assert torch.allclose(mu[ok], mu_all[ok, i], atol=1e-5), (i, lead_ok)
                assert torch.allclose(ls[ok], ls_all[ok, i], atol=1e-5), (i, lead_ok)


def test_bc_term_pulls_the_mean_actions_to_the_replayed_ones():
    """sac.bc_coef > 0: a few updates on one batch whose replayed actions are a fixed target bring both actors'
    mean actions closer to it (the TD3+BC anchor of shielded fine-tuning); with bc_coef = 0 the same updates
    do not get there."""
    rng = np.random.default_rng(2)
    zl, zf, fm, _, _ = (t.numpy() for t in observations(256, MAXF, D, seed=6))
    al, af = np.tile([0.8, -0.6], (256, 1)), np.tile([-0.7, 0.5], (256, MAXF, 1)) * fm[..., None]
    rep = StageReplay(1, 256, MAXF, D)
    rep.add(1, {"zl": zl, "zf": zf, "fm": fm, "al": al, "af": af, "rl": rng.normal(0, 50, 256),
                "rf": rng.normal(0, 50, (256, MAXF)) * fm, "nzl": zl + 1, "nzf": zf + 1, "nfm": fm,
                "term": np.zeros(256, np.float32)})
    batch = rep.sample(1, 256, MAXF, generator=torch.Generator().manual_seed(1))  # not the global RNG: test order

    def gap(m):
        a = m.act(zl, zf, fm, deterministic=True)
        return (np.abs(a[:, 0] - al).mean(), np.abs(a[:, 1:] - af)[fm].mean())

    gaps = {}
    for coef in (0.0, 5.0):
        torch.manual_seed(0)
        m = ACMASAC(SACConfig(profile="paper", batch_size=256, lr_actor=1e-3, bc_coef=coef))
        start = gap(m)
        for _ in range(60):
            m.update(batch)
        gaps[coef] = (start, gap(m))
    (start_l, start_f), (end_l, end_f) = gaps[5.0]
    assert end_l < 0.3 * start_l and end_f < 0.3 * start_f
    assert gaps[0.0][1][0] > 2 * end_l and gaps[0.0][1][1] > 2 * end_f


def test_bc_coef_must_not_be_negative():
    from policies.train_config import ConfigError, build_train_config

    with pytest.raises(ConfigError, match="sac.bc_coef.*>= 0"):
        build_train_config({"sac": {"bc_coef": -0.1}})


# -- the update's fused passes (policies.fused) against the modules ---------------------------
@pytest.mark.parametrize("method", ["attention", "mean_pool"])
@pytest.mark.parametrize("profile,f", [("paper", 1), ("paper", 4), ("extended", 3)])
def test_fused_passes_equal_the_modules(method, profile, f):
    """What ACMASAC.update runs (policies.fused) against the modules' own forward, outputs and gradients
    (actions and weights), eval mode, float32; teammates close, so the pair-geometry term is live."""
    from policies import fused
    from policies.networks import AttentionBlock, TwinAttention
    from policies.pooling import MeanPoolBlock, TwinMeanPool

    blocks = (AttentionBlock, TwinAttention) if method == "attention" else (MeanPoolBlock, TwinMeanPool)
    torch.manual_seed(11)
    leader, follower, critic = LeaderActor(profile, blocks[0]).eval(), FollowerActor(profile, blocks[0]).eval(), \
        TwinCritic(profile, blocks[1]).eval()
    zl, zf, fm, al, af = observations(10, f, obs_dim(profile), seed=12)
    zf[..., :2] = zl[:, None, :2] + torch.randn(10, f, 2) * 8.0
    fm[:, 0] = True
    _, _, _, al2, af2 = observations(10, f, obs_dim(profile), seed=13)
    sc = fused.Scene.of(zl, zf, fm)

    def grads(out, mods):
        loss = sum((o * torch.linspace(0.5, 1.5, o.numel()).view(o.shape)).sum() for o in out)
        params = [p for m in mods for p in m.parameters()]
        return torch.autograd.grad(loss, params)

    def same(a, b):
        for x, y in zip(a, b):
            torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)

    (ml, sl), (mf, sf) = fused.actors(leader, follower, sc)
    ref = (*leader(zl, zf, fm), *follower(zl, zf, fm))
    same((ml, sl, mf[fm], sf[fm]), (ref[0], ref[1], ref[2][fm], ref[3][fm]))
    same(grads((ml, sl, mf * fm[..., None], sf * fm[..., None]), [leader, follower]),
         grads((ref[0], ref[1], ref[2] * fm[..., None], ref[3] * fm[..., None]), [leader, follower]))
    q = fused.critic_values(critic, sc, al, af)
    q_ref = critic(zl, zf, fm, al, af)
    same((q[0], q[1] * fm), (q_ref[0], q_ref[1] * fm))
    same(grads((q[0], q[1] * fm), [critic]), grads((q_ref[0], q_ref[1] * fm), [critic]))
    critic.requires_grad_(False)
    a1, f1, a2, f2 = (t.clone().requires_grad_() for t in (al2, af2, al2, af2))
    pv = fused.policy_values(critic, sc, a1, f1, al, af)
    pv_ref = critic.policy_values(zl, zf, fm, a2, f2, al, af)
    same((pv[0], pv[1] * fm), (pv_ref[0], pv_ref[1] * fm))
    same(torch.autograd.grad(pv[0].sum() + (pv[1] * fm).sum(), [a1, f1]),
         torch.autograd.grad(pv_ref[0].sum() + (pv_ref[1] * fm).sum(), [a2, f2]))


def test_update_equals_the_lean_baseline():
    """One ACMASAC.update against the benchmark's lean eager baseline (plain modules, per-pair keys and
    values, two separate twins): same losses and gradients, in float64 (the algebra) and float32."""
    bench = load_script("benchmarks/learner_throughput.py")
    torch.manual_seed(0)
    rep = bench.filled_replay(64)
    b = rep.sample(4, 32, 4, generator=torch.Generator().manual_seed(2))
    ours = ACMASAC(SACConfig(profile="paper", batch_size=32))
    assert max(bench.check_lean_equivalence(ours, b, torch.float64).values()) < 1e-6
    assert max(bench.check_lean_equivalence(ours, b, torch.float32).values()) < 1e-4


def test_the_bf16_scores_pass_rounding_like_lean_bf16s_and_refuse_a_larger_error():
    """bf16_scores: ours' error over (BF16_FACTOR x lean-bf16's error + BF16_FLOOR), per tensor."""
    bench = load_script("benchmarks/learner_throughput.py")
    ref = ({"loss": 2.0}, {"w": torch.ones(8)})
    lean16 = ({"loss": 2.1}, {"w": torch.ones(8) * 1.05})  # bf16 costs the plain update 5%
    same = bench.bf16_scores(ref, lean16, lean16)
    assert max(same.values()) == pytest.approx(0.05 / (bench.BF16_FACTOR * 0.05 + bench.BF16_FLOOR))
    assert max(bench.bf16_scores(ref, lean16, ref).values()) == 0.0
    scaled = bench.bf16_scores(ref, lean16, ({"loss": 2.1}, {"w": torch.ones(8) * 0.7}))  # a 30% wrong gradient
    assert scaled["w"] > 1 and scaled["loss"] < 1


def test_the_bf16_check_refuses_an_update_that_is_not_leans():
    """check_bf16_rounding on the real networks (bf16 on any CPU: emulated where it has no bf16 units): an update
    with a behaviour-cloning term lean does not have is refused on its actor tensors."""
    bench = load_script("benchmarks/learner_throughput.py")
    torch.manual_seed(0)
    rep = bench.filled_replay(64)
    gen = torch.Generator().manual_seed(2)
    batches = [rep.sample(4, 32, 4, generator=gen)]
    out = bench.check_bf16_rounding(ACMASAC(SACConfig(profile="paper", batch_size=32, bc_coef=0.1)), batches)
    assert out["worst_score"] > 4 and out["batches"] == 1 and out["checked"] > 100
    assert out["worst"].startswith(("leader.", "follower.", "loss_pi"))  # the actor step is where BC enters

"""The closest-point-of-approach pair features (policies.features): they tell a collision course from a pass, early."""

from __future__ import annotations

import math

import pytest
import torch

from policies.features import CPA_HORIZON, RELATIVE_DIM, relative_features


def z(x: float, y: float, v: float, psi: float) -> torch.Tensor:
    return torch.tensor([x, y, v, psi, 0.0, 0.0, 0.0], dtype=torch.float32)


def pair(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return relative_features(a[None, None], b[None, None])[0, 0, 0]


def test_a_head_on_course_50_m_apart_is_urgent_and_a_pass_is_not():
    me = z(0.0, 0.0, 20.0, 0.0)
    head_on = pair(me, z(50.0, 0.0, 20.0, math.pi))  # closing at 40 m/s: contact in 1.25 s
    passing = pair(me, z(50.0, 30.0, 20.0, math.pi))  # the same speeds, 30 m abeam at the closest
    parting = pair(me, z(-50.0, 0.0, 20.0, math.pi))  # behind and flying away
    assert head_on.shape == (RELATIVE_DIM,)
    assert head_on[2] == 0.0  # 50 m: distance alone says nothing yet
    assert head_on[8] * CPA_HORIZON == pytest.approx(1.25, abs=1e-3)
    assert head_on[7] > 0.6  # urgency (1 - 0/20) * (1 - 1.25/4)
    assert passing[7] == 0.0 and parting[7] == 0.0 and parting[8] == 0.0


def test_the_closest_approach_direction_says_which_side_and_self_is_finite():
    me = z(0.0, 0.0, 20.0, 0.0)
    left = pair(me, z(40.0, 8.0, 20.0, math.pi))  # will pass 8 m to my left
    right = pair(me, z(40.0, -8.0, 20.0, math.pi))
    assert left[10] > 0.0 > right[10]
    self_pair = pair(me, me)
    assert torch.isfinite(self_pair).all()


def test_a_checkpoint_made_with_the_first_seven_pair_features_is_refused_by_name():
    from policies.acmasac import SACConfig
    from policies.methods import build_learner, learner_from_state
    from policies.train_config import MLPConfig

    learner = build_learner("acmasac", SACConfig(profile="extended"), MLPConfig(), 5)
    state = learner.policy_state()
    for actor in ("leader", "follower"):
        state[actor] = {k: (v[:, :7] if k.endswith("rel.weight") else v) for k, v in state[actor].items()}
    with pytest.raises(ValueError, match="7 pair features, this code computes 11"):
        learner_from_state({"learner": state, "config": {"run": {"algorithm": "acmasac"}}})

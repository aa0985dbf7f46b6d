"""The paper recipes (``nlc.trainers``): their pieces against closed forms, and short runs."""
import json

import pytest
import torch

import nlc.controllers as controllers
import nlc.vnets as vnets
import systems
from nlc.trainers import TRAINERS, _exp_stable_level


def test_exp_stable_level_is_the_last_safe_value_before_the_first_unsafe_one():
    X = torch.tensor([[0.0, 0.01], [0.1, 0.0], [0.2, 0.0], [0.3, 0.0], [0.4, 0.0], [1.0, 1.0]], dtype=torch.float64)
    v = torch.tensor([1e-5, 0.01, 0.04, 0.09, 0.16, 2.0], dtype=torch.float64)
    vdot = torch.tensor([+1.0, -1.0, -1.0, +1.0, -1.0, -1.0], dtype=torch.float64)  # unsafe at the origin and at v=0.09
    ball = X.norm(dim=-1) <= 0.05  # the initial safe set exempts the first point
    boundary = torch.tensor([False] * 5 + [True])
    assert _exp_stable_level(v, vdot, X, 0.1, ball, boundary) == pytest.approx(0.04)
    # all safe: V's largest value, capped at the boundary's minimum
    assert _exp_stable_level(v, -torch.ones(6, dtype=torch.float64), X, 0.1, ball, boundary) == pytest.approx(2.0)
    boundary = torch.tensor([False, False, False, True, False, False])
    assert _exp_stable_level(v, -torch.ones(6, dtype=torch.float64), X, 0.1, ball, boundary) == pytest.approx(0.09)
    # the floor of the released code
    assert _exp_stable_level(v, torch.ones(6, dtype=torch.float64), X, 0.1, torch.zeros(6, dtype=torch.bool), boundary) == 1e-4


def test_wei2023_runs_with_the_released_defaults_shortened():
    sys_ = systems.make("paper_eq12")
    v = vnets.make("sos_eth", 2).double()
    u = controllers.make("lqr_mlp", sys_).double()
    before = [p.detach().clone() for p in u.parameters() if p.requires_grad]
    hist = TRAINERS.get("wei2023")(sys_, v, u, torch.Generator().manual_seed(0), outer=3, inner=5, pretrain_steps=50,
                                   grid=20, lr=1e-5)
    assert len(hist) == 3 and all(h["roa_level"] >= 1e-4 for h in hist)
    assert all(h["train_points"] >= h["roa_points"] for h in hist)
    after = [p.detach() for p in u.parameters() if p.requires_grad]
    assert any((a - b).abs().max() > 0 for a, b in zip(after, before))  # the controller is trained too


def test_lqr_from_a_given_linearisation():
    sys_ = systems.make("paper_eq12")
    A, B = sys_.linearize()
    stated = [[[0.0, 1.0], [1.5707963267948966, 0.0]], [[0.0, 0.0], [10.0, -0.5]]]  # the paper's x2' = pi/2 x1 + 10 u1 - 0.5 u2
    own = controllers.make("lqr_mlp", sys_)
    given = controllers.make("lqr_mlp", sys_, linearization=stated)
    assert not torch.allclose(own.K, given.K)
    from nlc.lqr import lqr
    import numpy as np
    K, _ = lqr(np.array(stated[0]), np.array(stated[1]))
    assert torch.allclose(given.K.double(), torch.tensor(K), atol=1e-6)
    json.dumps({"linearization": stated})  # the form a config file carries

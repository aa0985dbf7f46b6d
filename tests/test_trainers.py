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


# --- zubov: the first stage of --trainer zubov (nlc.zubov) ------------------------------------

def _open_loop(system):
    return controllers.make("none", system).double()


@pytest.mark.parametrize("phi,cost", [("quadratic", lambda r: r * r), ("box", lambda r: r * r / (1 - r * r))])
def test_cost_to_go_is_the_integral_along_the_flow_of_the_scalar_field(phi, cost):
    """On ``x' = -x (x - P)(x - Q)`` (u = 0) the origin attracts exactly ``[-1.2, P)`` of the box,
    and the cost to go ``integral phi(x(t)) dt`` is ``integral_x0^0 phi(x) / f(x) dx`` (a change
    of variables), computed here by scipy's quad; ``phi = mu r^2`` with ``r = x / 1.2``, divided
    by ``1 - r^2`` for the box's barrier (the start at the face, where it is infinite, is left out)."""
    from scipy.integrate import quad
    from nlc.zubov import cost_to_go
    s = systems.make("scalar_fig1")
    x0 = torch.tensor([-1.1, -0.7, -0.2, 0.05, 0.3, 0.5, 0.62, 0.8, 1.0, 1.15], dtype=torch.float64)[:, None]
    J, conv = cost_to_go(s, _open_loop(s), x0, mu=2.0, t_final=20.0, dt=0.002, phi=phi)
    f = lambda x: -x * (x - s.P) * (x - s.Q)
    assert conv.tolist() == [float(x) < s.P for x in x0[:, 0]]
    for x, j, c in zip(x0[:, 0].tolist(), J.tolist(), conv.tolist()):
        if c:
            exact = 2.0 * quad(lambda z: cost(z / 1.2) / f(z), x, 0.0, limit=200)[0]
            assert j == pytest.approx(exact, rel=5e-4, abs=1e-9), x  # the trapezoidal rule at dt 0.002


def test_training_box_grows_while_the_border_converges_and_stops_at_the_system_box():
    from nlc.zubov import zubov
    s = systems.make("paper_eq12")  # its LQR closed loop converges from every border state of its box
    v = vnets.make("polarnet", 2, width=4).double()
    u = controllers.make("lqr_mlp", s).double()
    hist = zubov(s, v, u, torch.Generator().manual_seed(0), rounds=6, steps=2, samples=64, border_samples=64,
                 lr_u=0.0, sim_time=10.0, dt=0.05)
    fractions = [h["train_box_fraction"] for h in hist]
    assert fractions == pytest.approx([0.25, 0.375, 0.5625, 0.84375, 1.0, 1.0])
    assert all(h["border_converged_fraction"] > 0.05 for h in hist[:4])
    # the open loop of the scalar field: half of the border of [-0.3, 0.3] converges (-0.3), and
    # more than a `touch` of 0.6 never does: the box stays
    s1 = systems.make("scalar_fig1")
    hist = zubov(s1, vnets.make("polarnet", 1, width=4).double(), _open_loop(s1), torch.Generator().manual_seed(0),
                 rounds=3, steps=2, samples=16, border_samples=64, initial_fraction=0.75, touch=0.6, sim_time=40.0)
    assert [h["train_box_fraction"] for h in hist] == [0.75] * 3
    assert all(0.3 < h["border_converged_fraction"] < 0.7 for h in hist)


def test_zubov_fits_w_to_its_labels_and_keeps_the_controller_when_lr_u_is_0():
    """After training, ``W = 1 - exp(-V)`` is near 1 beyond P (no convergence) and near the
    cost-to-go label inside; a learning rate 0 leaves the controller as it was."""
    from nlc.zubov import cost_to_go, zubov
    s = systems.make("scalar_fig1")
    torch.manual_seed(0)
    v = vnets.make("polarnet", 1).double()
    u = controllers.make("mlp", s).double()
    before = [p.detach().clone() for p in u.parameters()]
    with torch.no_grad():
        for p in u.parameters():
            p.zero_()  # u = 0 by construction: the open loop, whose labels are known
    zubov(s, v, u, torch.Generator().manual_seed(1), rounds=2, steps=250, samples=256, border_samples=16,
          lr_u=0.0, initial_fraction=1.0, sim_time=40.0, dt=0.05, phi="quadratic")
    assert all((p == 0).all() for p in u.parameters()) and len(before) > 0
    x = torch.linspace(-1.2, 1.2, 97, dtype=torch.float64)[:, None]
    x = x[(x[:, 0] - s.P).abs() > 0.1]
    J, conv = cost_to_go(s, u, x, t_final=40.0, dt=0.05, phi="quadratic")
    with torch.no_grad():
        w = 1 - torch.exp(-v(x))
    label = torch.where(conv, -torch.expm1(-J), torch.ones_like(J))
    assert float((w - label).abs().mean()) < 0.05
    assert float(w[~conv].min()) > 0.8 and float(w[conv & (x[:, 0].abs() < 0.3)].max()) < 0.3


@pytest.mark.parametrize("key,bad,match", [("rounds", 0, "rounds must be an integer >= 1"),
                                           ("growth", 0.5, "growth must be >= 1"),
                                           ("initial_fraction", 1.5, r"initial_fraction must be in \(0, 1\]"),
                                           ("touch", "a", "must be numbers"),
                                           ("phi", "cubic", "phi must be one of quadratic, box"),
                                           ("round", 3, "has no parameter 'round'. Did you mean 'rounds'")])
def test_zubov_bad_settings_exit_2_before_a_run_directory(key, bad, match, tmp_path, capsys):
    import re
    from nlc.run import main
    rc = main(["--system", "scalar_fig1", "--trainer", "zubov", "--set", f"trainer.params.{key}={json.dumps(bad)}",
               "--out", str(tmp_path), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and re.search(match, err), err
    assert not any(tmp_path.iterdir())


def test_zubov_run_keeps_the_level_below_the_states_that_do_not_converge(tmp_path):
    """A ``--trainer zubov`` run: the first stage's history is written, and every cegis
    iteration's level is ``level_fraction`` x V's minimum over the boundary samples and the
    simulated states that do not converge (here ``x > P``, far below the boundary's minimum
    without them), floored at the ring's maximum."""
    from nlc.config import RunConfig
    from nlc.loop import synthesise
    from nlc.zubov import outside_points
    cfg = RunConfig.from_dict({
        "system": "scalar_fig1", "controller": "none", "trainer": {"name": "zubov", "params": {
            "rounds": 2, "steps": 50, "samples": 128, "border_samples": 16, "sim_time": 40.0}},
        "loop": {"iterations": 2, "steps_per_iteration": 10, "n_initial": 128, "batch_size": 64},
        "falsifier": {"name": "pgd", "params": {"n_starts": 64, "steps": 5}}, "figures": False, "analysis": False,
        "verifier": "none", "out": str(tmp_path)})
    res = synthesise(cfg, progress=False)
    assert (res.run_dir / "zubov_history.csv").read_text().count("\n") == 3
    outside = outside_points(res.system, res.controller, torch.Generator().manual_seed(11), dtype=torch.float32,
                             **cfg.trainer.params)
    assert len(outside) > 1000 and bool((outside[:, 0] > res.system.P - 0.05).all())
    g = torch.Generator().manual_seed(7)
    boundary = res.system.domain.boundary_sample(8192, g, dtype=torch.float32)
    ring = torch.tensor([[-0.06], [0.06]])  # 3x the excluded radius, the two points of the 1-D sphere
    with torch.no_grad():
        with_outside = 0.9 * float(res.vnet(torch.cat([boundary, outside])).min())
        assert res.history[-1]["level"] == pytest.approx(max(with_outside, float(res.vnet(ring).max())), rel=1e-6)
        assert with_outside < 0.5 * 0.9 * float(res.vnet(boundary).min())


def test_zubov_starts_from_lqr_where_the_box_holds_other_equilibria():
    """``controller: auto`` gives cegis a random MLP where the LQR closed loop has another
    equilibrium in the box (the heading wraps in (-10, 10)^2), and zubov LQR, which it keeps."""
    from nlc.components import resolve_controller
    from nlc.config import RunConfig
    system = {"name": "path_tracking_small_torque", "params": {"domain": [10, 10]}}
    names = {t: resolve_controller(RunConfig.from_dict({"system": system, "trainer": {"name": t}})).controller.name
             for t in ("cegis", "zubov")}
    assert names == {"cegis": "mlp", "zubov": "lqr_mlp"}

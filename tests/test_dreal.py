"""The dReal formula builder, tested without the solver; the solver itself where it imports."""
import numpy as np
import pytest
import sympy
import torch

import falsifiers
import nlc.controllers as controllers
import nlc.vnets as vnets
import systems
from falsifiers import Condition, Problem, Region, Status
from falsifiers.dreal import INSTALL_HINT, build_formula, import_dreal
from systems.expr import sympy_ops

CASES = [("paper_eq12", "polarnet", {"layers": 2, "width": 3}, "lqr_mlp"),
         ("paper_appendix", "quadratic_form", {"width": 3, "depth": 1, "out_features": 3}, "mlp"),
         ("path_following", "lyapunov_net", {"width": 3, "depth": 1}, "linear"),
         ("rigid_body", "sos_eth", {"widths": (3, 4)}, "linear"),
         ("scalar_fig1", "polarnet", {"width": 3}, "mlp")]


def _problem(system, vnet, params, ctrl, **cond):
    torch.manual_seed(0)
    sys_ = systems.make(system)
    v = vnets.make(vnet, sys_.n_states, **params).double()
    u = controllers.make(ctrl, sys_, **({"hidden": (3,)} if ctrl != "linear" else {})).double()
    return Problem(sys_, v, u, Region(sys_.domain, 0.1), Condition(**cond))


@pytest.mark.parametrize("system,vnet,params,ctrl", CASES)
def test_sympy_formula_agrees_with_torch(system, vnet, params, ctrl):
    prob = _problem(system, vnet, params, ctrl, margin=0.01, margin_rate=0.1)
    n = prob.system.n_states
    xs = sympy.symbols(f"x0:{n}", real=True)
    V, Vdot, viol = build_formula(prob, sympy_ops(), list(xs))
    fn = sympy.lambdify(xs, [V, Vdot, viol], modules="numpy")
    x = prob.system.domain.sample(20, torch.Generator().manual_seed(1))
    with torch.no_grad():
        v_ref = prob.vnet(x)
    _, g = prob.vnet.value_and_grad(x)
    vdot_ref = (g * prob.system.f(x, prob.controller(x))).sum(-1).detach()
    viol_ref = prob.violation(x).detach()
    for i in range(len(x)):
        got = np.array(fn(*x[i].tolist()), dtype=float)
        np.testing.assert_allclose(got, [v_ref[i], vdot_ref[i], viol_ref[i]], rtol=1e-8, atol=1e-10)


def test_missing_dreal_is_reported_with_what_to_install():
    try:
        import_dreal()
        pytest.skip("dReal imports here: the unavailable path cannot be exercised")
    except ImportError as e:
        assert "ibex 2.7.4" in str(e) and "pip install dreal" in str(e)
    res = falsifiers.make("dreal")(_problem(*CASES[0]))
    assert res.status == Status.UNAVAILABLE and "libibex" in res.message


def test_cli_dreal_without_solver_exits_3(tmp_path, capsys):
    try:
        import_dreal()
        pytest.skip("dReal imports here")
    except ImportError:
        pass
    from nlc.run import main
    rc = main(["--falsifier", "dreal", "--iterations", "1", "--steps", "2", "--out", str(tmp_path), "--quiet",
               "--no-figures", "--set", "loop.n_initial=64", "--set", "loop.pretrain_steps=1"])
    err = capsys.readouterr().err
    assert rc == 3 and "ibex 2.7.4" in err and "Traceback" not in err


def test_cli_verifier_dreal_without_solver_exits_3(tmp_path, capsys):
    try:
        import_dreal()
        pytest.skip("dReal imports here")
    except ImportError:
        pass
    from nlc.run import main
    rc = main(["--verifier", "dreal", "--iterations", "1", "--out", str(tmp_path), "--quiet", "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 3 and "verifier 'dreal' is unavailable" in err and "ibex 2.7.4" in err
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_certify_rejects_an_unsound_annulus_method():
    from nlc.certify import certify
    sys_ = systems.make("paper_eq12")
    u = controllers.make("linear", sys_).double()
    v = vnets.make("quadratic", 2).double()
    with pytest.raises(ValueError, match="needs a sound verifier"):
        certify(sys_, v, u, annulus_verifier=falsifiers.make("pgd"))


def test_dreal_solver_where_available():
    try:
        import_dreal()
    except ImportError as e:
        pytest.skip(f"dReal cannot be imported here ({str(e)[:80]}...)")
    prob = _problem(*CASES[0])
    res = falsifiers.make("dreal", timeout=60)(prob)
    assert res.status in (Status.COUNTEREXAMPLES, Status.VERIFIED, Status.BUDGET_EXHAUSTED)

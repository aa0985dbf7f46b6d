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
from falsifiers.dreal import build_formula, import_dreal
from systems.expr import sympy_ops

CASES = [("paper_eq12", "polarnet", {"layers": 2, "width": 2}, "lqr_mlp"),  # width 3: 26,000 sympy ops, 11 s to lambdify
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


def test_cli_dreal_without_solver_exits_2(tmp_path, capsys):
    try:
        import_dreal()
        pytest.skip("dReal imports here")
    except ImportError:
        pass
    from nlc.run import main
    rc = main(["--falsifier", "dreal", "--iterations", "1", "--steps", "2", "--out", str(tmp_path), "--quiet",
               "--no-figures", "--set", "loop.n_initial=64", "--set", "loop.pretrain_steps=1"])
    err = capsys.readouterr().err
    # a missing optional solver is a usage error (nlc.errors.SolverUnavailable): exit 2, what to install
    assert rc == 2 and "ibex 2.7.4" in err and "Traceback" not in err


def test_cli_verifier_dreal_without_solver_exits_2(tmp_path, capsys):
    try:
        import_dreal()
        pytest.skip("dReal imports here")
    except ImportError:
        pass
    from nlc.run import main
    rc = main(["--verifier", "dreal", "--iterations", "1", "--out", str(tmp_path), "--quiet", "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 2 and "verifier 'dreal' is unavailable" in err and "ibex 2.7.4" in err
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_certify_rejects_an_unsound_annulus_method():
    from nlc.certificate import certify
    sys_ = systems.make("paper_eq12")
    u = controllers.make("linear", sys_).double()
    v = vnets.make("quadratic", 2).double()
    with pytest.raises(ValueError, match="needs a sound verifier"):
        certify(sys_, v, u, annulus_verifier=falsifiers.make("pgd"))


SMALL_V = {"lyapunov_net": {"width": 4, "depth": 1}, "mlp": {"width": 4, "depth": 1},
           "polarnet": {"layers": 2, "width": 3, "depth": 1}, "quadratic": {},
           "quadratic_form": {"width": 4, "depth": 1, "out_features": 3}, "sos_eth": {"widths": (4,)}}
SMALL_U = {"linear": {}, "lqr_mlp": {"hidden": (3,)}, "mlp": {"hidden": (3,)}, "none": {}}


def _dreal():
    try:
        return import_dreal()
    except ImportError as e:
        pytest.skip(f"dReal cannot be imported here ({str(e)[:80]}...)")


def _walk(system, vnet, ctrl):
    """V and V' built as dReal expressions and evaluated by dReal at sampled points, against torch."""
    from falsifiers.dreal import dreal_ops
    dreal = _dreal()
    torch.manual_seed(0)
    sys_ = systems.make(system)
    v = vnets.make(vnet, sys_.n_states, **SMALL_V[vnet]).double()
    u = controllers.make(ctrl, sys_, **SMALL_U[ctrl]).double()
    with torch.no_grad():  # weights away from the initialisation (PolarNet's starts as the identity)
        for p in list(v.parameters()) + list(u.parameters()):
            p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1), dtype=p.dtype))
    prob = Problem(sys_, v, u, Region(sys_.domain, 0.1), Condition())
    xs = [dreal.Variable(f"x{i}") for i in range(sys_.n_states)]
    ops = dreal_ops()
    V, Vdot, _ = build_formula(prob, ops, xs)
    x = sys_.domain.sample(4, torch.Generator().manual_seed(2))
    x[0] = 0.0
    v_ref, g = v.value_and_grad(x)
    vdot_ref = (g * sys_.f(x, u(x))).sum(-1).detach()
    for i in range(len(x)):
        env = {xv: float(x[i, j]) for j, xv in enumerate(xs)}
        got = [V.Evaluate(env), Vdot.Evaluate(env)]
        np.testing.assert_allclose(got, [float(v_ref[i]), float(vdot_ref[i])], rtol=1e-8, atol=1e-10,
                                   err_msg=f"{system}/{vnet}/{ctrl} at {x[i].tolist()}")


@pytest.mark.parametrize("system", systems.names())
def test_every_system_reaches_dreal(system):
    sys_ = systems.make(system)
    _walk(system, "quadratic", "none" if sys_.n_inputs == 0 else "lqr_mlp")


@pytest.mark.parametrize("vnet", vnets.names())
def test_every_v_family_reaches_dreal(vnet):
    _walk("paper_eq12", vnet, "mlp")


@pytest.mark.parametrize("ctrl", [c for c in controllers.names() if c != "none"])
def test_every_controller_reaches_dreal(ctrl):
    _walk("pendulum_small_torque", "polarnet", ctrl)  # a saturated input: the clamp as Min/Max


def test_the_dreal_namespace_has_every_op():
    from falsifiers.dreal import dreal_ops
    dreal = _dreal()
    ops = dreal_ops()
    x = dreal.Variable("x")
    env = {x: -0.7}
    cases = {"abs": (ops.abs(x), 0.7), "sqrt": (ops.sqrt(x * x), 0.7), "tanh": (ops.tanh(x), np.tanh(-0.7)),
             "exp": (ops.exp(x), np.exp(-0.7)), "sin": (ops.sin(x), np.sin(-0.7)), "cos": (ops.cos(x), np.cos(-0.7)),
             "square": (ops.square(x), 0.49), "reciprocal": (ops.reciprocal(x), -1 / 0.7),
             "where": (ops.where(ops.lt(x, 0.0), -x, x), 0.7), "clamp": (ops.clamp(x, -0.5, 0.5), -0.5),
             "where of constants": (ops.where(ops.lt(0.0, 1.0), x, -x) + 0.0 * x, -0.7)}
    for name, (expr, want) in cases.items():
        assert float(expr.Evaluate(env)) == pytest.approx(want, rel=1e-12), name


def test_dreal_solver_proves_and_refutes():
    _dreal()
    nonpoly0 = systems.make("nonpoly0")  # V = |x|^2 decreases on (-1, 1)^2 outside the ball
    v = vnets.make("quadratic", 2, P=[[1.0, 0.0], [0.0, 1.0]]).double()
    none = controllers.make("none", nonpoly0).double()
    res = falsifiers.make("dreal", timeout=60)(Problem(nonpoly0, v, none, Region(nonpoly0.domain, 0.1), Condition()))
    assert res.status == Status.VERIFIED
    # with no control, paper_eq12's V = |x|^2 grows somewhere: the points returned break it
    prob = _problem("paper_eq12", "quadratic", {}, "linear")
    with torch.no_grad():
        prob.controller.K.zero_()
    res = falsifiers.make("dreal", timeout=60)(prob)
    assert res.status == Status.COUNTEREXAMPLES and len(res.points)
    assert (prob.violation(res.points).detach() >= 0).all() and prob.region.contains(res.points).all()

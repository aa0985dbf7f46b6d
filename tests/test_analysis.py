"""Analysis against references: known equilibria, scipy's ODE solver, a known critical point set."""
import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

import nlc.controllers as controllers
import systems
from nlc.analysis import closed_loop_equilibria, critical_points, estimate_roa_level, simulate
from systems.paper import fig1_roots


def test_scalar_fig1_spurious_equilibria_with_zero_controller():
    sys = systems.make("scalar_fig1")
    u = controllers.make("linear", sys, K=[[0.0]]).double()  # u = 0 at P and Q (everywhere)
    eqs = closed_loop_equilibria(sys, u)
    P, Q = fig1_roots()
    xs = sorted(p.x[0] for p in eqs)
    assert xs == pytest.approx([P, Q], abs=1e-8)
    kinds = {round(p.x[0], 4): p.kind for p in eqs}
    assert kinds[round(P, 4)] == "unstable" and kinds[round(Q, 4)] == "stable"  # f' = -P(P-Q) > 0 at P


def test_the_summarys_equilibria_carry_v_there():
    """``equilibrium_dicts``: each entry is the detector's with ``V(x)`` added (here ``V = 2 x^2``
    at the scalar system's two other equilibria P and Q)."""
    import nlc.vnets as vnets
    from nlc.report import equilibrium_dicts
    sys = systems.make("scalar_fig1")
    u = controllers.make("linear", sys, K=[[0.0]]).double()
    eqs = closed_loop_equilibria(sys, u)
    v = vnets.make("quadratic", 1, P=[[2.0]]).double()
    got = equilibrium_dicts(v, eqs)
    assert [{k: d[k] for k in d if k != "V"} for d in got] == [e.as_dict() for e in eqs]
    assert [d["V"] for d in got] == pytest.approx([2 * e.x[0] ** 2 for e in eqs], rel=1e-6)  # P in float32


def test_no_spurious_equilibria_under_strong_feedback():
    sys = systems.make("scalar_fig1")
    u = controllers.make("linear", sys, K=[[5.0]]).double()
    assert closed_loop_equilibria(sys, u) == []


def test_rk4_matches_solve_ivp():
    sys = systems.make("paper_eq12")
    u = controllers.make("linear", sys).double()
    x0 = torch.tensor([[0.3, -0.2], [-0.5, 0.4]], dtype=torch.float64)
    tr = simulate(sys, u, x0, t_final=2.0, dt=0.001)
    F = lambda t, z: sys.f(torch.tensor(z)[None], u(torch.tensor(z)[None]))[0].detach().numpy()
    for i in range(2):
        ref = solve_ivp(F, (0, 2.0), x0[i].numpy(), rtol=1e-10, atol=1e-12, t_eval=[0.5, 1.0, 2.0])
        got = tr.states[[500, 1000, 2000], i].numpy()
        np.testing.assert_allclose(got, ref.y.T, atol=1e-7)


def test_trajectories_stop_at_the_domain_boundary():
    sys = systems.make("van_der_pol")
    u = controllers.make("linear", sys, K=[[0.0, 0.0]]).double()  # unstable origin
    tr = simulate(sys, u, torch.tensor([[0.01, 0.0], [1.9, 1.9]], dtype=torch.float64), t_final=20.0)
    assert not tr.converged.any()
    assert sys.domain.contains(tr.states.reshape(-1, 2)).all()


def test_critical_points_of_the_fig1_candidate():
    from nlc.vnets import VNet

    class BadV(VNet):
        def __init__(self):
            super().__init__(1)
            self.dummy = torch.nn.Parameter(torch.zeros((), dtype=torch.float64))

        def _forward(self, x):
            return systems.make("scalar_fig1").bad_v(x) + 0 * self.dummy

    pts = critical_points(BadV(), systems.Box((0.05,), (1.2,)), exclude_radius=0.05)
    P, Q = fig1_roots()
    got = {round(p.x[0], 6): p.kind for p in pts}
    assert got == {round(P, 6): "max", round(Q, 6): "min"}


def test_roa_estimate_for_a_known_quadratic():
    # x' = -x with V = ||x||^2 on (-1, 1)^2: V' < 0 everywhere, largest sublevel set inside: c = 1
    sys = systems.make("rigid_body", inertia=(1.0, 1.0, 1.0))
    u = controllers.make("linear", sys, K=np.eye(3).tolist(), trainable=False).double()
    from nlc.vnets import make
    v = make("quadratic", 3).double()
    c, frac = estimate_roa_level(v, sys, u, n_samples=200_000)
    assert c == pytest.approx(1.0, abs=2e-2)
    assert frac == pytest.approx(4 / 3 * math.pi / 8, abs=1e-2)


def test_flat_valley_is_not_a_critical_point():
    # V = x^T diag(2.4e-6, 2.92) x: |grad V| < 1e-7 along the flat axis at |x1| < 0.02, but the
    # only critical point is 0 (found in a PolarNet run on inverted_pendulum, where V was this
    # flat near 0); a small residual alone must not make a root
    import nlc.vnets as vnets
    from nlc.analysis import critical_points
    from systems import Box
    v = vnets.make("quadratic", 2, P=[[1.4e-6 + 1e-6, 0.0], [0.0, 2.92]]).double()
    box = Box((-0.02, -0.02), (0.02, 0.02))
    assert critical_points(v, box, exclude_radius=1e-2, starts_per_axis=5) == []


def test_singular_scaled_hessian_does_not_stop_the_detector():
    # V = 1e12 (x1 + x2)^2: its Hessian 2e12 [[1, 1], [1, 1]] makes the damped Gauss-Newton
    # matrix H^T H + 1e-6 I singular in float64 (the damping is lost next to 8e24). A sos_eth
    # V of a wei2023 run on inverted_pendulum (tanh weights grown to 6e3) had a rank-one
    # Hessian of 1e27 next to the origin and lost its finished run to the LinAlgError; the
    # detector must instead report the valley x1 = -x2, which is all critical
    from nlc.vnets import VNet
    from systems import Box

    class Valley(VNet):
        def __init__(self):
            super().__init__(2)
            self.scale = torch.nn.Parameter(torch.tensor(1e12, dtype=torch.float64))

        def _forward(self, x):
            return self.scale * (x[..., 0] + x[..., 1]) ** 2

    found = critical_points(Valley(), Box((-1.0, -1.0), (1.0, 1.0)), exclude_radius=0.05, starts_per_axis=7)
    assert found, "the line x1 = -x2 is critical everywhere"
    for p in found:
        assert abs(p.x[0] + p.x[1]) < 1e-9 and math.hypot(*p.x) > 0.05


@pytest.mark.parametrize("name", systems.names())
def test_traced_rk4_step_is_the_eager_step_bit_for_bit(name):
    import nlc.controllers as controllers
    from nlc.analysis import _rk4_step
    torch.manual_seed(0)
    sys_ = systems.make(name)
    u = controllers.make("mlp" if sys_.n_inputs else "none", sys_)
    x = sys_.domain.sample(36, torch.Generator().manual_seed(1), dtype=torch.float32)
    step = _rk4_step(sys_, u, 0.01, x)
    assert isinstance(step, torch.jit.ScriptFunction)  # the built-in systems trace
    eager = _rk4_step(sys_, u, 0.01, x, trace=False)
    assert not isinstance(eager, torch.jit.ScriptFunction)
    with torch.no_grad():
        for _ in range(20):
            a, b = step(x), eager(x)
            assert torch.equal(torch.nan_to_num(a, nan=7.0), torch.nan_to_num(b, nan=7.0))
            x = a


class _Branchy(systems.System):
    """f reads a tensor's value in a Python branch: a trace would freeze the branch."""

    n_states, n_inputs = 1, 1
    domain = systems.Box((-1.0,), (1.0,))

    def f(self, x, u):
        return -x if float(x.abs().max()) < 0.5 else -2 * x

    def f_symbolic(self, x, u, ops):
        return [-x[0]]


def test_value_dependent_python_branch_runs_eagerly():
    from nlc.analysis import _rk4_step
    step = _rk4_step(_Branchy(), lambda z: torch.zeros_like(z), 0.1, torch.tensor([[0.1]]))
    assert not isinstance(step, torch.jit.ScriptFunction)
    assert torch.equal(step(torch.tensor([[0.9]])), torch.tensor([[0.9]]) * (1 - 0.2 + 0.02 - 0.2 ** 3 / 6 + 0.2 ** 4 / 24))


def test_lie_derivative_in_pieces_is_one_call(monkeypatch):
    # without a graph, nlc.analysis.lie_derivative evaluates a large batch in pieces: the same V,
    # V' and F as one call, to the rounding of the pieces' matrix products
    import nlc.vnets as vnets
    from nlc.analysis import lie_derivative
    s = systems.make("paper_eq12")
    torch.manual_seed(0)
    v, u = vnets.make("polarnet", 2).double(), controllers.make("mlp", s).double()
    x = s.domain.sample(50, torch.Generator().manual_seed(1), dtype=torch.float64)
    monkeypatch.setattr(vnets, "FORWARD_CHUNK", 10**9)
    whole = lie_derivative(v, s, u, x)
    monkeypatch.setattr(vnets, "FORWARD_CHUNK", 7)
    calls = []
    grad = v.value_and_grad
    monkeypatch.setattr(v, "value_and_grad", lambda z, **k: calls.append(len(z)) or grad(z, **k))
    pieces = lie_derivative(v, s, u, x)
    assert calls == [7] * 7 + [1]
    for a, b in zip(pieces, whole):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-15)
    calls.clear()
    lie_derivative(v, s, u, x, create_graph=True)
    assert calls == [50]  # a graph for training: one call

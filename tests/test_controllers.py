"""Every registered controller through the same checks; LQR and the LMI against closed forms."""
import copy
import math

import numpy as np
import pytest
import scipy.linalg
import torch

import nlc.controllers as controllers
import systems
from nlc.lqr import LMIError, lqr, lyapunov_lmi, lyapunov_matrix
from systems.expr import TORCH

NAMES = controllers.names()
SYSTEMS = ["paper_eq12", "paper_appendix", "scalar_fig1", "rigid_body"]


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("system", SYSTEMS)
def test_shapes_zero_and_symbolic(name, system):
    sys = systems.make(system)
    c = controllers.make(name, sys).double()
    x = sys.domain.sample(50, torch.Generator().manual_seed(0))
    u = c(x)
    assert u.shape == (50, sys.n_inputs)
    assert torch.equal(c(torch.zeros(sys.n_states, dtype=torch.float64)), torch.zeros(sys.n_inputs, dtype=torch.float64))
    torch.testing.assert_close(c.symbolic(x, TORCH), u)
    if sys.input_bounds is not None:
        lo, hi = sys.input_bounds.tensors()
        big = c(x * 100)
        assert ((big >= lo) & (big <= hi)).all()


@pytest.mark.parametrize("name,params", [(n, {}) for n in NAMES] + [("lqr_mlp", {"keep_linearization": True})])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_frozen_copy_gives_bitwise_the_same_inputs_and_needs_no_gradient(name, params, dtype):
    """``frozen()`` (what the summary's RK4 step runs) computes ``h(0)`` and the like once: the
    same inputs bit for bit as the controller, at trained (non-zero) weights, also after the
    original is trained further (the copy is frozen, the original is not)."""
    sys = systems.make("paper_eq12")
    c = controllers.make(name, sys, **params).to(dtype)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in c.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=gen, dtype=torch.float64).to(dtype))
    x = sys.domain.sample(300, gen, dtype=dtype)
    f = c.frozen()
    assert torch.equal(f(x), c(x)) and torch.equal(f(x[:1]), c(x[:1]))
    assert not any(p.requires_grad for p in f.parameters())
    f64, c64 = copy.deepcopy(f).double(), copy.deepcopy(c).double()
    assert torch.equal(f64(x.double()), c64(x.double()))  # a dtype it was not frozen at
    with torch.no_grad():
        for p in c.parameters():
            p.mul_(1.5)
    assert name == "none" or not torch.equal(f(x), c(x))


TRAINABLE = [n for n in NAMES if any(p.requires_grad for p in controllers.make(n, systems.make("paper_eq12")).parameters())]


def test_none_controller_is_zero_and_has_nothing_to_train():
    for name in systems.names():
        sys_ = systems.make(name)
        c = controllers.make("none", sys_).double()
        x = sys_.domain.sample(7, torch.Generator().manual_seed(0))
        assert tuple(c(x).shape) == (7, sys_.n_inputs) and (c(x) == 0).all()
        assert list(c.parameters()) == []


@pytest.mark.parametrize("name", TRAINABLE)
def test_gradients_reach_trainable_parameters(name):
    sys = systems.make("paper_eq12")
    c = controllers.make(name, sys).double()
    x = torch.randn(64, 2, dtype=torch.float64)
    c(x).pow(2).sum().backward()
    trainable = [(n, p) for n, p in c.named_parameters() if p.requires_grad]
    assert trainable
    for n, p in trainable:
        if name == "lqr_mlp" and n != "h.layers.3.weight":
            continue  # the MLP starts with a zero last layer: only that layer has a gradient at step 0
        assert p.grad is not None and p.grad.abs().sum() > 0, n


def test_lqr_mlp_starts_at_lqr():
    sys = systems.make("paper_eq12")
    A, B = sys.linearize()
    K, _ = lqr(A, B)
    c = controllers.make("lqr_mlp", sys).double()
    x = torch.randn(20, 2, dtype=torch.float64)
    torch.testing.assert_close(c(x), -x @ torch.tensor(K).T, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("system", ["inverted_pendulum", "cartpole", "quadrotor2d"])
def test_lqr_mlp_keep_linearization_holds_the_lqr_jacobian_whatever_the_weights(system):
    """A trained correction moved the cart-pole's slowest closed-loop eigenvalue from -0.81 to
    -0.08 (and in another run across the axis); with keep_linearization the Jacobian of u at 0
    stays -K (finite differences and autograd), the symbolic form agrees, and far from 0 the
    correction still acts."""
    from nlc.premises import check_premises
    import nlc.vnets as vnets
    sys_ = systems.make(system)
    n = sys_.n_states
    free = controllers.make("lqr_mlp", sys_, saturate=False).double()
    kept = controllers.make("lqr_mlp", sys_, keep_linearization=True, saturate=False).double()
    torch.manual_seed(0)
    for p in free.h.parameters():
        torch.nn.init.normal_(p, std=0.7)
    kept.h.load_state_dict(free.h.state_dict())
    zero = torch.zeros(n, dtype=torch.float64)
    K = kept.K.detach().double()
    J_free = torch.autograd.functional.jacobian(free, zero)
    J_kept = torch.autograd.functional.jacobian(kept, zero)
    assert (J_free + K).abs().max() > 0.1  # the weights do move an unconstrained correction
    torch.testing.assert_close(J_kept, -K, rtol=0, atol=1e-12)
    e = 1e-6 * torch.eye(n, dtype=torch.float64)
    fd = torch.stack([(kept(e[i]) - kept(-e[i])) / 2e-6 for i in range(n)], -1)
    torch.testing.assert_close(fd, -K, rtol=0, atol=1e-6)
    x = sys_.domain.sample(64, torch.Generator().manual_seed(1))
    torch.testing.assert_close(kept.symbolic(x, TORCH), kept(x))
    assert (kept(x) + x @ K.T).abs().max() > 1e-3
    assert check_premises(sys_, vnets.make("quadratic", n).double(), kept) is None
    with pytest.raises(Exception, match="keep_linearization must be true or false"):
        controllers.make("lqr_mlp", sys_, keep_linearization="yes")


@pytest.mark.parametrize("a,b,q,r", [(1.0, 2.0, 3.0, 0.5), (-2.0, 1.0, 1.0, 1.0), (0.0, 0.5, 2.0, 4.0)])
def test_scalar_lqr_closed_form(a, b, q, r):
    K, S = lqr([[a]], [[b]], [[q]], [[r]])
    s = (a + math.sqrt(a * a + b * b * q / r)) * r / (b * b)
    assert S[0, 0] == pytest.approx(s, rel=1e-10)
    assert K[0, 0] == pytest.approx(b * s / r, rel=1e-10)


def test_lqr_on_paper_eq12_is_hurwitz():
    sys = systems.make("paper_eq12")
    A, B = sys.linearize()
    K, _ = lqr(A, B)
    assert np.linalg.eigvals(A - B @ K).real.max() < 0
    A, B = sys.paper_linearization()
    K, _ = lqr(A, B)
    assert np.linalg.eigvals(A - B @ K).real.max() < 0


def _lqr_closed_loop(system: str) -> np.ndarray:
    """``A - B K``: the system's linearisation closed by LQR (Hurwitz)."""
    A, B = systems.make(system).linearize()
    return A - B @ lqr(A, B)[0]


@pytest.mark.parametrize("system", ["paper_eq12", "inverted_pendulum", "rigid_body"])
def test_lmi_matches_scipy_lyapunov(system):
    Acl = _lqr_closed_loop(system)
    P = lyapunov_lmi(Acl)
    P_ref = scipy.linalg.solve_continuous_lyapunov(Acl.T, -np.eye(len(Acl)))
    np.testing.assert_allclose(P, P_ref, rtol=1e-4, atol=1e-6)
    assert np.linalg.eigvalsh(P).min() > 0


@pytest.mark.parametrize("system", ["paper_eq12", "inverted_pendulum", "rigid_body", "cartpole", "pvtol"])
def test_the_closed_form_lyapunov_matrix_solves_the_equation_and_is_the_lmis_minimiser(system):
    Acl = _lqr_closed_loop(system)
    P = lyapunov_matrix(Acl)
    n = len(Acl)
    assert np.array_equal(P, P.T) and np.linalg.eigvalsh(P).min() > 0
    residual = Acl.T @ P + P @ Acl + np.eye(n)
    assert np.abs(residual).max() < 1e-9 * max(1.0, np.abs(P).max() * np.abs(Acl).max())
    # min trace(P) s.t. A^T P + P A + I <= 0: every feasible P is >= the equation's solution
    np.testing.assert_allclose(P, lyapunov_lmi(Acl), rtol=1e-4, atol=1e-6)
    Q = np.diag(np.arange(1.0, n + 1))
    assert np.abs(Acl.T @ lyapunov_matrix(Acl, Q) + lyapunov_matrix(Acl, Q) @ Acl + Q).max() < 1e-8 * np.abs(P).max() * n


@pytest.mark.parametrize("solve", [lyapunov_lmi, lyapunov_matrix])
@pytest.mark.parametrize("A", [[[1.0, 0.0], [0.0, -1.0]], [[0.0, 1.0], [-1.0, 0.0]], [[float("nan"), 0.0], [0.0, -1.0]]])
def test_lyapunov_solvers_reject_a_matrix_that_is_not_hurwitz(solve, A):
    with pytest.raises(LMIError, match="not Hurwitz"):
        solve(np.array(A))


def test_controller_for_wrong_state_size():
    c = controllers.make("mlp", systems.make("paper_eq12"))
    with pytest.raises(ValueError, match=r"expects shape \(\*, 2\), got \(3, 3\)"):
        c(torch.zeros(3, 3))


def test_unknown_controller_and_parameter():
    with pytest.raises(KeyError, match="Did you mean 'lqr_mlp'"):
        controllers.make("lqr_mpl", systems.make("paper_eq12"))
    with pytest.raises(TypeError, match="no parameter 'hiden'.*Did you mean 'hidden'"):
        controllers.make("mlp", systems.make("paper_eq12"), hiden=(4,))


class _Unstabilisable(systems.System):
    """x1' = x1 (no input reaches it), x2' = u: LQR does not exist."""
    name, n_states, n_inputs = "unstabilisable", 2, 1
    domain = systems.Box((-1.0, -1.0), (1.0, 1.0))

    def f(self, x, u):
        return torch.stack([x[..., 0], u[..., 0]], -1)

    def f_symbolic(self, x, u, ops):
        return [x[0], u[0]]


@pytest.mark.parametrize("system,expected", [("paper_eq12", "mlp"), ("paper_appendix", "mlp"),
                                             ("inverted_pendulum", "lqr_mlp"), ("van_der_pol", "lqr_mlp"),
                                             ("cartpole", "lqr_mlp"), ("nonpoly0", "none")])
def test_auto_controller_starts_at_lqr_unless_its_closed_loop_has_another_equilibrium(system, expected):
    from nlc.analysis import closed_loop_equilibria
    from nlc.components import controller_name
    from nlc.config import RunConfig
    sys_ = systems.make(system)
    assert controller_name(RunConfig(), sys_) == expected
    if expected == "mlp":  # why: LQR's closed loop has a root away from 0 in the domain
        assert closed_loop_equilibria(sys_, controllers.make("linear", sys_).double())
    assert controller_name(RunConfig(), _Unstabilisable()) == "mlp"

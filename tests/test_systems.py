"""Every registered system goes through check_system; plus numbers against the paper."""
import math

import numpy as np
import pytest
import torch

import systems
from systems.paper import fig1_roots


@pytest.mark.parametrize("name", systems.names())
def test_check_system(name):
    systems.check_system(systems.make(name))


@pytest.mark.parametrize("name", systems.names())
def test_docstring_is_a_spec(name):
    doc = type(systems.make(name)).__doc__
    assert doc and "References" in doc and "State" in doc


@pytest.mark.parametrize("name", systems.names())
def test_every_system_takes_a_domain_and_a_saved_one_rebuilds_it(name):
    base = systems.make(name)
    half = [0.5 * h for h in base.domain.upper]
    s = systems.make(name, domain=half)
    assert s.domain == systems.Box.symmetric(half) and base.domain != s.domain
    again = systems.make(name, **s.params())
    assert again.domain == s.domain and again.params() == s.params()
    x = s.domain.sample(50, torch.Generator().manual_seed(0))
    u = torch.zeros(50, s.n_inputs, dtype=torch.float64)
    torch.testing.assert_close(s.f(x, u), base.f(x, u))  # the same equations on another box
    with pytest.raises(systems.ParameterError, match="half-widths"):
        systems.make(name, domain=half[:-1])


def test_paper_eq12_linearisation_matches_equation():
    A, B = systems.make("paper_eq12").linearize()
    np.testing.assert_allclose(A, [[0, 1], [math.pi / 2, 0]], atol=1e-12)
    # eq. (12) itself gives dx2/du2 = 50 g(0) - 1/10 = -0.1
    np.testing.assert_allclose(B, [[0, 0], [10, -0.1]], atol=1e-12)


def test_paper_eq12_stated_linearisation():
    sys = systems.make("paper_eq12", u2_damping=0.5)
    A, B = sys.linearize()
    A_paper, B_paper = sys.paper_linearization()
    np.testing.assert_allclose(A, [[0, 1], [math.pi / 2, 0]], atol=1e-12)
    np.testing.assert_allclose(B, [[0, 0], [10, -0.5]], atol=1e-12)
    np.testing.assert_allclose(A, A_paper, atol=1e-12)
    np.testing.assert_allclose(B, B_paper, atol=1e-12)


def test_g_is_c1_at_k():
    sys = systems.make("paper_eq12", k=0.02)
    for k in (0.02, -0.02):
        h = 1e-7
        xs = torch.tensor([k - h, k, k + h], dtype=torch.float64, requires_grad=True)
        g = sys.g(xs)
        (dg,) = torch.autograd.grad(g.sum(), xs)
        assert abs(g[0].item() - g[2].item()) < 3e-7  # continuous
        assert abs(dg[0].item() - dg[2].item()) < 1e-4  # derivative continuous: both ~ sign(k)
        assert abs(abs(dg[1].item()) - 1.0) < 1e-4
    x = torch.tensor([0.01, 0.5], dtype=torch.float64)
    np.testing.assert_allclose(sys.g(x), [0.01 * 0.01 / 0.04, 0.5 - 0.01])


def test_fig1_roots_are_critical_points_of_bad_v():
    P, Q = fig1_roots()
    d = lambda x: 2 * x + np.pi * np.sin(2 * np.pi * x)
    assert 0 < P < Q and abs(d(P)) < 1e-12 and abs(d(Q)) < 1e-12
    xs = np.linspace(1e-4, P - 1e-6, 10000)
    assert np.all(d(xs) > 0)  # P is the first positive root
    sys = systems.make("scalar_fig1")
    f = sys.f(torch.tensor([[P], [Q]], dtype=torch.float64), torch.zeros(2, 1, dtype=torch.float64))
    assert torch.allclose(f, torch.zeros_like(f), atol=1e-12)


def test_unknown_name_suggests():
    with pytest.raises(systems.UnknownNameError, match="Did you mean 'paper_eq12'"):
        systems.make("paper_eq21")


def test_bad_parameter():
    with pytest.raises(systems.ParameterError, match="no parameter 'kk'.*Did you mean 'k'"):
        systems.make("paper_eq12", kk=0.1)
    with pytest.raises(systems.ParameterError, match="k must be a finite number > 0"):
        systems.make("paper_eq12", k=-1)


def test_box_validation():
    with pytest.raises(systems.ParameterError, match="lower < upper"):
        systems.Box((0.0,), (0.0,))
    with pytest.raises(systems.ParameterError, match="1 entries but upper has 2"):
        systems.Box((0.0,), (1.0, 2.0))


class _Broken(systems.System):
    n_states, n_inputs = 2, 1
    domain = systems.Box((-1.0, -1.0), (1.0, 1.0))

    def __init__(self, mode):
        self.mode = mode

    def f(self, x, u):
        if self.mode in ("jump", "fake_c1"):
            return torch.stack(self.f_symbolic([x[..., 0], x[..., 1]], [u[..., 0]], systems.expr.TORCH), -1)
        out = torch.stack([x[..., 1], -x[..., 0] + u[..., 0]], -1)
        if self.mode == "shape":
            return out[..., :1]
        if self.mode == "offset":
            return out + 0.1
        if self.mode == "nan":
            return torch.where(x[..., :1] > 0.5, torch.full_like(out, float("nan")), out)
        return out

    def f_symbolic(self, x, u, ops):
        if self.mode == "symbolic":
            return [x[1], x[0] + u[0]]
        if self.mode == "jump":  # a friction that jumps by 0.1 at x2 = 0.5 (and is 0 at the origin)
            return [x[1], -x[0] + u[0] - ops.where(ops.lt(x[1], 0.5), 0.0 * x[1], 0.1 + 0.0 * x[1])]
        if self.mode == "fake_c1":  # continuous, with a kink at x2 = 0.5, declared C^1
            return [x[1], -x[0] + u[0] - ops.where(ops.lt(x[1], 0.5), 0.0 * x[1], x[1] - 0.5, c1=True)]
        return [x[1], -x[0] + u[0]]


@pytest.mark.parametrize("mode,match", [
    ("shape", "must return shape"), ("offset", r"f\(0, 0\) must be 0"), ("nan", "not finite at x="),
    ("symbolic", "f_symbolic and f disagree at x="), ("jump", "discontinuous at z="), ("fake_c1", "c1=True"),
])
def test_check_system_rejects_broken_systems(mode, match):
    with pytest.raises(systems.SystemCheckError, match=match):
        systems.check_system(_Broken(mode))


def test_check_system_accepts_user_system():
    systems.check_system(_Broken("ok"))


@pytest.mark.parametrize("name", systems.names())
def test_linearisation_matches_central_finite_differences(name):
    sys_ = systems.make(name)
    A, B = sys_.linearize()
    n, m = sys_.n_states, sys_.n_inputs
    h = 1e-6
    for j in range(n):
        e = torch.zeros(n, dtype=torch.float64)
        e[j] = h
        col = (sys_.f(e, torch.zeros(m, dtype=torch.float64)) - sys_.f(-e, torch.zeros(m, dtype=torch.float64))) / (2 * h)
        np.testing.assert_allclose(A[:, j], col.numpy(), atol=1e-6)
    for j in range(m):
        e = torch.zeros(m, dtype=torch.float64)
        e[j] = h
        col = (sys_.f(torch.zeros(n, dtype=torch.float64), e) - sys_.f(torch.zeros(n, dtype=torch.float64), -e)) / (2 * h)
        np.testing.assert_allclose(B[:, j], col.numpy(), atol=1e-6)
    assert B.shape == (n, m)


@pytest.mark.parametrize("name", systems.names())
def test_closed_loop_linearisation_is_a_plus_b_k_under_a_linear_input(name):
    """``linearize_closed_loop`` (the local certificate's and the pre-training's A) against the
    chain rule: ``A + B K`` for ``u = K x + 0.1 (K x)^2`` (whose square has no slope at 0)."""
    sys_ = systems.make(name)
    A, B = sys_.linearize()
    n, m = sys_.n_states, sys_.n_inputs
    K = torch.randn(m, n, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    ctrl = lambda x: x @ K.T + 0.1 * (x @ K.T) ** 2
    np.testing.assert_allclose(sys_.linearize_closed_loop(ctrl), A + B @ K.numpy(), rtol=1e-12, atol=1e-12)


AUTONOMOUS = [n for n in systems.names() if systems.make(n).n_inputs == 0]


def test_there_are_autonomous_systems_and_they_are_hurwitz():
    assert len(AUTONOMOUS) >= 5
    for name in AUTONOMOUS:
        A, _ = systems.make(name).linearize()
        assert np.linalg.eigvals(A).real.max() < 0, name


def test_robotics_linearisations_match_their_closed_forms():
    cp = systems.make("cartpole")
    A, B = cp.linearize()
    mc, mp, l, g = cp.mc, cp.mp, cp.l, cp.g
    np.testing.assert_allclose(A[2:, 1], [-mp * g / mc, (mc + mp) * g / (l * mc)], rtol=1e-12)
    np.testing.assert_allclose(B[2:, 0], [1 / mc, -1 / (l * mc)], rtol=1e-12)
    q = systems.make("quadrotor2d")
    A, B = q.linearize()
    assert A[3, 2] == pytest.approx(-q.g) and np.allclose(A[:3, 3:], np.eye(3))
    np.testing.assert_allclose(B[4], [1 / q.mass] * 2, rtol=1e-12)
    np.testing.assert_allclose(B[5], [q.length / q.inertia, -q.length / q.inertia], rtol=1e-12)
    # hover: no thrust deviation, no acceleration, exactly
    assert (q.f(torch.zeros(6, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)) == 0).all()
    # PVTOL, against the released model's stated linearisation (A[0,3] = A[1,4] = A[2,5] = 1,
    # A[3,2] = -g; B[4,:] = 1/m, B[5] = +-d/I)
    p = systems.make("pvtol")
    A, B = p.linearize()
    A_ref = np.zeros((6, 6))
    A_ref[0, 3] = A_ref[1, 4] = A_ref[2, 5] = 1.0
    A_ref[3, 2] = -p.g
    B_ref = np.zeros((6, 2))
    B_ref[4, :] = 1.0 / p.mass
    B_ref[5] = [p.dist / p.inertia, -p.dist / p.inertia]
    np.testing.assert_allclose(A, A_ref, atol=1e-12)
    np.testing.assert_allclose(B, B_ref, rtol=1e-12, atol=1e-12)
    assert (p.f(torch.zeros(6, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)) == 0).all()


def test_pvtol_agrees_with_the_released_model_written_out():
    """The body-frame model at random states, against its equations with the hover thrust added."""
    p = systems.make("pvtol")
    g = torch.Generator().manual_seed(0)
    x = p.domain.sample(100, g)
    u = torch.randn(100, 2, generator=g, dtype=torch.float64)
    th, vx, vy, om = x[:, 2], x[:, 3], x[:, 4], x[:, 5]
    T = u + p.mass * p.g / 2  # the released model's inputs are the thrusts themselves
    ref = torch.stack([vx * torch.cos(th) - vy * torch.sin(th), vx * torch.sin(th) + vy * torch.cos(th), om,
                       vy * om - p.g * torch.sin(th), -vx * om - p.g * torch.cos(th) + (T[:, 0] + T[:, 1]) / p.mass,
                       (T[:, 0] - T[:, 1]) * p.dist / p.inertia], -1)
    torch.testing.assert_close(p.f(x, u), ref, rtol=1e-12, atol=1e-12)


def test_ducted_fan_agrees_with_the_released_model_written_out():
    """The deviation form at random states, against the papers' equations in the physical inputs
    (u1 = v1, u2 = m g + v2), and its linearisation against the closed form."""
    df = systems.make("ducted_fan")
    g = torch.Generator().manual_seed(0)
    x = df.domain.sample(100, g)
    v = torch.randn(100, 2, generator=g, dtype=torch.float64)
    th, xd, yd = x[:, 2], x[:, 3], x[:, 4]
    u1, u2 = v[:, 0], v[:, 1] + df.m * df.g
    ref = torch.stack([xd, yd, x[:, 5],
                       (-df.d * xd + u1 * torch.cos(th) - u2 * torch.sin(th)) / df.m,
                       (-df.d * yd + u1 * torch.sin(th) + u2 * torch.cos(th)) / df.m - df.g,
                       df.r * u1 / df.I], -1)
    torch.testing.assert_close(df.f(x, v), ref, rtol=1e-12, atol=1e-12)
    assert (df.f(torch.zeros(6, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)) == 0).all()
    A, B = df.linearize()
    A_ref = np.zeros((6, 6))
    A_ref[:3, 3:] = np.eye(3)
    A_ref[3, 2], A_ref[3, 3], A_ref[4, 4] = -df.g, -df.d / df.m, -df.d / df.m
    B_ref = np.array([[0, 0]] * 3 + [[1 / df.m, 0], [0, 1 / df.m], [df.r / df.I, 0]])
    np.testing.assert_allclose(A, A_ref, atol=1e-12)
    np.testing.assert_allclose(B, B_ref, rtol=1e-12, atol=1e-12)


def test_acrobot_agrees_with_the_manipulator_equations_solved_numerically():
    """Drake's form H(q) q'' + C(q, q') q' + G(q) = B u with the shoulder angle from hanging
    (q1 = theta1 + pi), solved by numpy at random states, against the closed-form inverse."""
    ac = systems.make("acrobot")
    rng = np.random.default_rng(0)
    m1, m2, l1, lc1, lc2, I1, I2, g = ac.m1, ac.m2, ac.l1, ac.lc1, ac.lc2, ac.I1, ac.I2, ac.g
    for _ in range(50):
        x, u = rng.uniform(-1, 1, 4), rng.normal()
        q1, q2, qd = x[0] + np.pi, x[1], x[2:]
        a, c2, s2, s12 = m2 * l1 * lc2, np.cos(q2), np.sin(q2), np.sin(q1 + q2)
        H = np.array([[I1 + I2 + m2 * l1 ** 2 + 2 * a * c2, I2 + a * c2], [I2 + a * c2, I2]])
        C = np.array([[-2 * a * s2 * qd[1], -a * s2 * qd[1]], [a * s2 * qd[0], 0.0]])
        G = g * np.array([m1 * lc1 * np.sin(q1) + m2 * (l1 * np.sin(q1) + lc2 * s12), m2 * lc2 * s12])
        ref = np.concatenate([qd, np.linalg.solve(H, np.array([0.0, u]) - C @ qd - G)])
        got = ac.f(torch.tensor(x, dtype=torch.float64), torch.tensor([u], dtype=torch.float64)).numpy()
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)
    A, B = ac.linearize()  # controllable: the LQR start exists
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(4)])
    assert np.linalg.matrix_rank(ctrb) == 4


def test_torque_limited_pendulums_are_the_papers_configurations():
    """Yang et al. 2024 / Li et al. 2025: m 0.15, l 0.5, b 0.1 on (-12, 12)^2, |u| <= 6 or 0.75;
    the linearisation against its closed form [[0, 1], [g/l, -b/(m l^2)]], [0, 1/(m l^2)]."""
    for name, limit in (("pendulum_large_torque", 6.0), ("pendulum_small_torque", 0.75)):
        p = systems.make(name)
        assert (p.m, p.l, p.b) == (0.15, 0.5, 0.1)
        assert p.domain == systems.Box((-12.0, -12.0), (12.0, 12.0))
        assert p.input_bounds == systems.Box((-limit,), (limit,))
        A, B = p.linearize()
        np.testing.assert_allclose(A, [[0, 1], [p.g / p.l, -p.b / (p.m * p.l ** 2)]], rtol=1e-12)
        np.testing.assert_allclose(B, [[0], [1 / (p.m * p.l ** 2)]], rtol=1e-12)
    # the default stays NLC's unbounded pendulum on (-3, 3)^2
    assert systems.make("inverted_pendulum").input_bounds is None


@pytest.mark.parametrize("name,u_max", [("path_tracking", 0.84), ("path_tracking_small_torque", 0.5)])
def test_path_tracking_agrees_with_the_released_model_written_out(name, u_max):
    """f(x, v) is the released model at the input v + L/R, at random states; the limits are
    -u_max <= v + L/R <= u_max; the linearisation is the released closed form."""
    p = systems.make(name)
    g = torch.Generator().manual_seed(0)
    x = p.domain.sample(200, g)
    v = p.input_bounds.sample(200, g)
    th, u = x[:, 1], v[:, 0] + p.length / p.radius
    ref = torch.stack([p.speed * torch.sin(th),
                       p.speed * u / p.length - torch.cos(th) / (p.radius / p.speed - torch.sin(th))], -1)
    torch.testing.assert_close(p.f(x, v), ref, rtol=1e-12, atol=1e-12)
    assert p.input_bounds.lower[0] + 0.1 == pytest.approx(-u_max) and p.input_bounds.upper[0] + 0.1 == pytest.approx(u_max)
    A, B = p.linearize()
    coef = p.radius / p.speed
    np.testing.assert_allclose(A, [[0, p.speed], [0, -1 / coef ** 2]], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(B, [[0], [p.speed / p.length]], rtol=1e-12)
    assert (p.f(torch.zeros(2, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)) == 0).all()


def test_an_unshifted_equilibrium_input_is_named_in_the_error():
    class Unshifted(systems.System):
        """State x."""
        n_states, n_inputs = 2, 1
        domain = systems.Box((-1, -1), (1, 1))

        def f(self, x, u):
            return self.f_symbolic_torch(x, u)

        def f_symbolic(self, x, u, ops):
            return [x[1], -x[0] + u[0] - 0.3]

    with pytest.raises(systems.SystemCheckError, match=r"u\* = \[0.3\].*deviation v = u - u\*"):
        systems.check_system(Unshifted())


@pytest.mark.parametrize("name,params,match", [
    ("cartpole", {"mp": -0.1}, "cartpole mp must be a finite number > 0"),
    ("pendulum_small_torque", {"u_limit": 0}, "u_limit must be a finite number > 0"),
    ("inverted_pendulum", {"m": -1}, "inverted_pendulum m must be a finite number > 0"),
    ("path_tracking", {"u_max": 0.05}, "must exceed the equilibrium input L / R = 0.1"),
    ("path_tracking", {"radius": 1.0}, "radius must exceed speed"),
    ("pendulum_large_torque", {"domain": (12.0,)}, "needs 2 half-widths"),
    ("acrobot", {"I2": 0.1}, "the mass matrix must be positive definite"),
    ("acrobot", {"b": -0.1}, "acrobot b \\(joint damping\\) must be >= 0"),
    ("cartpole", {"u_limit": 0}, "u_limit must be a finite number > 0"),
    ("van_der_pol", {"u_limit": -1.0}, "van_der_pol u_limit must be a finite number > 0"),
    ("quadrotor2d", {"domain": (1.0, 1.0)}, "needs 6 half-widths"),
    ("pvtol", {"inertia": 0.0}, "pvtol inertia must be a finite number > 0"),
    ("ducted_fan", {"m": -11.2}, "ducted_fan m must be a finite number > 0"),
    ("ducted_fan", {"domain": (1.0,) * 5}, "needs 6 half-widths"),
])
def test_robotics_parameters_out_of_range(name, params, match):
    with pytest.raises(systems.ParameterError, match=match):
        systems.make(name, **params)


@pytest.mark.parametrize("name", ["cartpole", "van_der_pol"])
def test_input_limit_is_the_systems_input_bounds_and_saturates_the_controller(name):
    import nlc.controllers as controllers
    cp = systems.make(name, u_limit=5.0)
    u = controllers.make("linear", cp).double()
    x = torch.full((1, cp.n_states), 0.9, dtype=torch.float64)
    assert float(u(x * 100).abs().max()) == 5.0
    from systems.expr import TORCH
    assert float(u.symbolic(x * 100, TORCH).abs().max()) == 5.0

"""False certificates: the constructions that were certified although false, and enclosure fuzz.

Each construction below was certified by an earlier version (the saturation, the offset and the
kink of the soundness issue); each test fails on that version and must never pass a false
claim again. The fuzz checks the interval, jet and verifier bounds against dense float64
samples for every registered V network and controller, saturating ones included.
"""
import math
from fractions import Fraction

import numpy as np
import pytest
import torch

import nlc.controllers as controllers
import nlc.vnets as vnets
import falsifiers
import systems
from falsifiers import Condition, Problem, Region, Status
from falsifiers.crown import tanh_chain
from falsifiers.exact import EXACT, ExactInterval, is_exact_zero
from falsifiers.interval import Interval, Jet, JetOps
from falsifiers.verify import bound_value, bound_violation
from nlc.certificate import certify, local_certificate
from nlc.lqr import lyapunov_lmi
from nlc.controllers import Controller
from nlc.premises import check_premises
from nlc.vnets import PolarNet, VNet
from systems.expr import check_where_continuity
from tests.networks import perturbed_networks

GEN = lambda s=0: torch.Generator().manual_seed(s)
UNIT = systems.Box((-1.0, -1.0), (1.0, 1.0))


# -- the systems of the constructions ------------------------------------------------------------
class Saturated(systems.System):
    """x1' = -x1 - 2 u1 + 2 u2, x2' = -x2 with |u1| <= a, |u2| <= b."""

    n_states, n_inputs = 2, 2
    domain = UNIT

    def __init__(self, a=0.05, b=0.2):
        self.input_bounds = systems.Box((-a, -b), (a, b))

    def f(self, x, u):
        return torch.stack([-x[..., 0] - 2 * u[..., 0] + 2 * u[..., 1], -x[..., 1]], -1)

    def f_symbolic(self, x, u, ops):
        return [-x[0] - 2 * u[0] + 2 * u[1], -x[1]]


class Stable(systems.System):
    """x1' = -x1 + u + q x1^2 e2-term, x2' = -x2 + q x1^2: linearisation -I (plus B = e1)."""

    n_states, n_inputs = 2, 1
    domain = UNIT

    def __init__(self, q=0.0, offset=0.0, kink=0.0):
        self.q, self.offset, self.kink = q, offset, kink

    def f(self, x, u):
        x1, x2 = x[..., 0], x[..., 1]
        dx1 = -x1 + u[..., 0]
        if self.kink:  # kinks at |x1| = 0.5 only: smooth (zero) around the origin
            dx1 = dx1 + self.kink * ((x1 - 0.5).clamp(min=0) + (-x1 - 0.5).clamp(min=0))
        return torch.stack([dx1, -x2 + self.q * x1 * x1 + self.offset], -1)

    def f_symbolic(self, x, u, ops):
        x1, x2 = x
        dx1 = -x1 + u[0]
        if self.kink:
            dx1 = dx1 + self.kink * (ops.clamp(x1, 0.5, 10.0) - 0.5 + (-0.5 - ops.clamp(x1, -10.0, -0.5)))
        return [dx1, -x2 + self.q * x1 * x1 + self.offset]


class Offset(Controller):
    """u = -K x + b: u(0) = b."""

    def __init__(self, system, b):
        super().__init__(system)
        self.K = torch.nn.Parameter(torch.tensor([[1.0, 0.0]]))
        self.b = b

    def _raw(self, x):
        return -x @ self.K.T.to(x.dtype) + self.b

    def _raw_symbolic(self, x, ops):
        return ops.linear(x, -self.K.detach().double().numpy(), np.array([self.b]))


class Hinge(VNet):
    """V = |x|^2 + w max(x1 - 0.3, 0)(1 - x2^40): continuous, with a kink along x1 = 0.3."""

    def __init__(self, n_states=2, w=3000.0, gap=0.0, c1=False):
        super().__init__(n_states)
        self.w, self.gap, self.c1 = w, gap, c1

    def _forward(self, x):
        x1, x2 = x[..., 0], x[..., 1]
        hinge = torch.where(x1 < 0.3, torch.zeros_like(x1), x1 - 0.3 + self.gap)
        return (x * x).sum(-1) + self.w * hinge * (1 - x2 ** 40)

    def symbolic(self, x, ops):
        x1, x2 = ops.unstack(x)
        x8 = ops.square(ops.square(ops.square(x2)))
        hinge = ops.where(ops.lt(x1, 0.3), 0.0 * x1, x1 - 0.3 + self.gap, c1=self.c1)
        return ops.sum(x * x) + self.w * hinge * (1.0 - x8 * x8 * x8 * x8 * x8)


def _holds_on_samples(system, vnet, ctrl, cert, n=40_000):
    """Every sampled point of the certified set outside the inner ball has V' < 0."""
    x = system.domain.sample(n, GEN(3))
    prob = Problem(system, vnet, ctrl, Region(system.domain, 0.0), Condition())
    with torch.no_grad():
        v = vnet(x)
    inside = (v <= cert.level) & (x.norm(dim=-1) > cert.local.inner_radius)
    return bool((prob.violation(x[inside]) < 0).all())


def _quadratic_decreases_on_ball(system, ctrl, loc, n=40_000):
    P = torch.tensor(loc.P, dtype=torch.float64)
    d = torch.randn(n, system.n_states, generator=GEN(4), dtype=torch.float64)
    x = d / d.norm(dim=-1, keepdim=True) * loc.rho * torch.rand(n, 1, generator=GEN(5), dtype=torch.float64)
    with torch.no_grad():
        dV = 2 * ((x @ P) * system.f(x, ctrl(x))).sum(-1)
    return bool((dV < 0).all())


# -- 1. input saturation ------------------------------------------------------------------------
@pytest.mark.parametrize("a,b,K,status", [(0.05, 0.2, [[-1.0, 0.0], [-1.0, 0.0]], "held"),
                                          (0.1, 0.3, [[-1.0, 0.0], [-1.0, 0.0]], "certified"),
                                          (0.02, 0.5, [[-2.0, 0.0], [-1.5, 0.0]], "held")])
def test_saturation_is_a_kink_not_a_smooth_hessian(a, b, K, status):
    """``held``: the top level's set reaches the saturated loop's spurious equilibrium and is
    refuted by points proved to have ``V' >= 0``, below the ladder's first rung; the ladder goes
    below them, and the set it certifies holds on samples and leaves the equilibrium out."""
    sys_ = Saturated(a, b)
    u = controllers.make("linear", sys_, K=K).double()
    loc = local_certificate(sys_, u)
    assert loc.ok and _quadratic_decreases_on_ball(sys_, u, loc)
    assert loc.rho <= a / abs(K[0][0]) * 1.0001  # the first switch bounds the smooth ball
    v = vnets.make("quadratic", 2).double()
    cert = certify(sys_, v, u, max_boxes=200_000)  # a box budget: the same verdict on any machine
    assert cert.status == "certified", cert.reason
    x_eq = (2 * b - 2 * a)  # the stable spurious equilibrium of the saturated loop, at x1 = x_eq
    assert _holds_on_samples(sys_, v, u, cert) and cert.level < x_eq ** 2  # it lies outside {V <= c}
    if status == "held":  # the full sublevel set reaches it: refuted by points proved to have V' >= 0
        assert "held below" in cert.reason
        pts = cert.counterexamples
        assert len(pts) and (Problem(sys_, v, u, Region(sys_.domain, 0.0), Condition()).violation(pts) >= 0).all()
        with torch.no_grad():
            assert float(v(pts).min()) > cert.level


def test_paper_appendix_high_gain_local_certificate_holds_on_its_ball():
    sys_ = systems.make("paper_appendix")
    u = controllers.make("linear", sys_, K=[[0.0, 0.0], [100.0, 25.0]]).double()
    loc = local_certificate(sys_, u)
    assert loc.ok
    assert _quadratic_decreases_on_ball(sys_, u, loc)
    assert loc.rho < math.hypot(0.129, 0.108)  # where d/dt x'Px = +0.031 was proved


def test_clamp_in_the_jet_algebra_has_an_unbounded_hessian_across_the_switch():
    X = Jet.variables(Interval(torch.tensor([[-0.1]], dtype=torch.float64), torch.tensor([[0.1]], dtype=torch.float64)))
    J = JetOps()
    out = J.clamp(X[..., 0], -0.05, 0.05)
    assert math.isinf(float(out.h.hi.max()))
    inside = J.clamp(Jet.variables(Interval(torch.tensor([[-0.01]], dtype=torch.float64),
                                            torch.tensor([[0.01]], dtype=torch.float64)))[..., 0], -0.05, 0.05)
    assert float(inside.h.mag().max()) == 0.0


# -- 2. the origin is not an equilibrium --------------------------------------------------------
@pytest.mark.parametrize("b", [0.2, 1e-3, 1e-12])
def test_controller_offset_is_refused(b):
    sys_ = Stable()
    cert = certify(sys_, vnets.make("quadratic", 2).double(), Offset(sys_, b).double(), max_boxes=50_000)
    assert not cert.certified and cert.status == "refused"
    assert "F(0)" in cert.reason


@pytest.mark.parametrize("offset", [0.1, 1e-13])
def test_system_offset_is_refused(offset):
    sys_ = Stable(offset=offset)
    u = controllers.make("linear", sys_, K=[[1.0, 0.0]]).double()
    cert = certify(sys_, vnets.make("quadratic", 2).double(), u, max_boxes=50_000)
    assert not cert.certified and cert.status == "refused" and "F(0)" in cert.reason


PAIRS = [(s, c) for s in systems.names() for c in controllers.names()
         if c == "none" or systems.make(s).n_inputs > 0]  # an autonomous system takes only "none"


@pytest.mark.parametrize("system,name", PAIRS)
def test_every_controller_is_exactly_zero_at_the_origin(system, name):
    sys_ = systems.make(system)
    ctrl = controllers.make(name, sys_).double()
    with torch.no_grad():
        for p in ctrl.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=GEN(1), dtype=p.dtype))
    z = ExactInterval.point(torch.zeros(1, sys_.n_states, dtype=torch.float64))
    assert is_exact_zero(sys_.f_vector(z, ctrl.symbolic(z, EXACT), EXACT))


@pytest.mark.parametrize("name", vnets.names())
@pytest.mark.parametrize("n", [1, 2, 3])
def test_every_vnet_is_exactly_zero_at_the_origin(name, n):
    torch.manual_seed(0)
    v = vnets.make(name, n).double()
    z = ExactInterval.point(torch.zeros(1, n, dtype=torch.float64))
    assert is_exact_zero(v.symbolic(z, EXACT))


def test_exact_evaluation_is_an_enclosure_and_exact_only_when_it_may_be():
    a = ExactInterval.point(torch.tensor([0.1], dtype=torch.float64))
    s = a + 0.2  # 0.1 + 0.2 is not a float: no point
    assert float(s.lo) < float(s.hi)
    assert Fraction(float(s.lo)) <= Fraction(0.1) + Fraction(0.2) <= Fraction(float(s.hi))
    p = a * 3.0
    assert float(p.lo) < float(p.hi)
    half = ExactInterval.point(torch.tensor([0.5], dtype=torch.float64))
    assert float((half * 4.0).lo) == float((half * 4.0).hi) == 2.0
    tiny = ExactInterval.point(torch.tensor([1e-200], dtype=torch.float64))
    under = tiny * tiny  # underflows to 0 in float64, but is not 0
    assert not is_exact_zero(under)
    assert is_exact_zero(EXACT.sin(ExactInterval.point(torch.zeros(1, dtype=torch.float64))) * a)


# -- 3. a kink in V -----------------------------------------------------------------------------
def test_mean_value_form_is_not_used_across_a_kink():
    sys_ = Stable(q=15.0)
    u = controllers.make("linear", sys_, K=[[0.0, 0.0]]).double()
    prob = Problem(sys_, Hinge().double(), u, Region(UNIT, 0.0), Condition())
    lo = torch.tensor([[0.25, 0.25]], dtype=torch.float64)
    hi = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    upper, _ = bound_violation(prob, lo, hi)
    x = lo + (hi - lo) * torch.rand(100_000, 2, generator=GEN(), dtype=torch.float64)
    assert float(prob.violation(x).max()) > 0.4  # V' = 0.41 > 0 at (0.275, 0.375)
    assert float(upper) >= float(prob.violation(x).max())


@pytest.mark.parametrize("q,held", [(0.0, False), (15.0, True)])
def test_hinge_certificates_hold_on_samples(q, held):
    """A V with a kink (declared by its where) is certified, and it holds on samples. With
    ``x2' += 15 x1^2`` the top level is refuted by points where ``V' >= 0`` is true, and the
    level certified is below them."""
    sys_ = Stable(q=q)
    u = controllers.make("linear", sys_, K=[[0.0, 0.0]]).double()
    v = Hinge().double()
    cert = certify(sys_, v, u, max_boxes=200_000)  # a box budget: the same verdict on any machine
    assert cert.status == "certified", cert.reason
    assert _holds_on_samples(sys_, v, u, cert)
    assert ("held below" in cert.reason) == held
    if held:
        prob = Problem(sys_, v, u, Region(sys_.domain, 0.0), Condition())
        assert len(cert.counterexamples) and (prob.violation(cert.counterexamples).detach() >= 0).all()
        with torch.no_grad():
            assert float(v(cert.counterexamples).min()) > cert.level


def test_discontinuous_where_in_v_is_refused():
    sys_ = Stable()
    u = controllers.make("linear", sys_, K=[[1.0, 0.0]]).double()
    cert = certify(sys_, Hinge(gap=0.01).double(), u, max_boxes=50_000)
    assert cert.status == "refused" and "discontinuous" in cert.reason


def test_false_c1_declaration_is_refused():
    sys_ = Stable()
    u = controllers.make("linear", sys_, K=[[1.0, 0.0]]).double()
    cert = certify(sys_, Hinge(c1=True).double(), u, max_boxes=50_000)
    assert cert.status == "refused" and "c1=True" in cert.reason


def test_kink_in_the_system_and_in_the_controller_keeps_certificates_true():
    sys_ = Stable(kink=3.0)  # x1' gains 3 (|x1| - 0.5) for |x1| > 0.5: an unstable region there
    u = controllers.make("linear", sys_, K=[[1.0, 0.0]]).double()
    v = vnets.make("quadratic", 2).double()
    cert = certify(sys_, v, u, max_boxes=200_000)
    assert cert.certified, cert.reason
    assert _holds_on_samples(sys_, v, u, cert)
    sat = Saturated(0.3, 0.3)  # u1 = 2 x1 saturates at |x1| = 0.15: a kink in the controller
    u = controllers.make("linear", sat, K=[[-2.0, 0.0], [0.5, 0.0]]).double()
    cert = certify(sat, v, u, max_boxes=200_000)
    assert cert.certified, cert.reason
    assert _holds_on_samples(sat, v, u, cert)


def test_paper_eq12_g_is_c1_and_a_fake_c1_is_caught():
    sys_ = systems.make("paper_eq12")
    fn = lambda z, ops: sys_.f_vector(z[..., :2], z[..., 2:], ops)
    box = (-1.0, -1.0, -3.0, -3.0), (1.0, 1.0, 3.0, 3.0)
    assert check_where_continuity(fn, *box) is None
    bad = lambda z, ops: ops.stack([ops.where(ops.lt(ops.abs(z[..., 0]), 0.5), z[..., 0] * z[..., 0],
                                              2.0 * ops.abs(z[..., 0]) - 0.75, c1=True)])
    assert "c1=True" in check_where_continuity(bad, (-1.0,), (1.0,))


# -- outward rounding -------------------------------------------------------------------------
def test_jet_division_by_a_constant_encloses_the_exact_quotient():
    x = torch.tensor([-0.5945477577794818, 0.1, 1.0 / 3.0, 7.0], dtype=torch.float64)
    J = Jet(Interval.point(x), Interval.point(torch.zeros(4, 1, dtype=torch.float64)))
    for c in (6.3, 3.0, 0.7, 10.0):
        q = J / c
        for xi, lo, hi in zip(x.tolist(), q.v.lo.tolist(), q.v.hi.tolist()):
            exact = Fraction(xi) / Fraction(c)
            assert Fraction(lo) <= exact <= Fraction(hi)


def test_centred_form_offsets_are_rounded_outwards():
    # X - c for a box whose centre is not representable on the box's grid: each endpoint
    # difference is rounded, and the enclosure must contain the exact differences
    lo = torch.tensor([[0.1, -0.7]], dtype=torch.float64)
    hi = torch.tensor([[0.30000000000000004, 0.2]], dtype=torch.float64)
    c = 0.5 * (lo + hi)
    from falsifiers.verify import _offsets
    for j in range(2):
        off = _offsets(lo, hi, c, j)
        assert Fraction(float(off.lo)) <= Fraction(float(lo[0, j])) - Fraction(float(c[0, j]))
        assert Fraction(float(off.hi)) >= Fraction(float(hi[0, j])) - Fraction(float(c[0, j]))


def test_nan_in_the_closed_loop_is_a_refusal():
    sys_ = Stable()
    u = controllers.make("linear", sys_, K=[[1.0, 0.0]]).double()
    with torch.no_grad():
        u.K[0, 1] = float("nan")
    cert = certify(sys_, vnets.make("quadratic", 2).double(), u, max_boxes=50_000)
    assert not cert.certified and cert.status == "refused"


# -- symbolic == torch ------------------------------------------------------------------------
class WrongPolar(PolarNet):
    """Overrides the function only: the inherited fast paths and symbolic form are PolarNet's."""

    def _forward(self, x):
        return super()._forward(x) + 0.5 * torch.sin(3 * x[..., 0]) ** 2


def test_subclass_overriding_forward_gets_correct_fast_paths():
    torch.manual_seed(0)
    v = WrongPolar(2).double()
    x = torch.rand(64, 2, generator=GEN(), dtype=torch.float64) * 2 - 1
    d = torch.randn(64, 2, generator=GEN(1), dtype=torch.float64)
    val, lie = v.value_and_lie(x, d)
    xg = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(v(xg).sum(), xg)
    torch.testing.assert_close(lie, (g * d).sum(-1))
    V, G, H = v.value_grad_hessian(x)
    torch.testing.assert_close(G, g)


def test_symbolic_form_that_differs_from_forward_is_refused():
    sys_ = systems.make("paper_appendix")
    u = controllers.make("linear", sys_).double()
    why = check_premises(sys_, WrongPolar(2).double(), u)
    assert why and "symbolic form disagrees" in why


# -- enclosure fuzz ---------------------------------------------------------------------------
def _networks():
    for name in vnets.names():
        for cname in controllers.names():
            yield name, cname


@pytest.mark.parametrize("vname,cname", list(_networks()))
def test_bounds_enclose_dense_samples(vname, cname):
    """bound_value and bound_violation enclose V and V' on random boxes, for random networks of
    every V back end and controller on the saturating paper_appendix (inputs in (-5, 5))."""
    torch.manual_seed(7)
    sys_, v, u = perturbed_networks(vname, cname, scale=0.5, seed=2, gain=20.0)  # gain: saturate
    prob = Problem(sys_, v, u, Region(UNIT, 0.0), Condition())
    gen = GEN(8)
    c = torch.rand(24, 2, generator=gen, dtype=torch.float64) * 1.6 - 0.8
    w = torch.rand(24, 2, generator=gen, dtype=torch.float64) * 0.2
    lo, hi = c - w, c + w
    x = lo[:, None] + (hi - lo)[:, None] * torch.rand(24, 2000, 2, generator=gen, dtype=torch.float64)
    flat = x.reshape(-1, 2)
    with torch.no_grad():
        vv = v(flat).reshape(24, -1)
    viol = prob.violation(flat).detach().reshape(24, -1)
    # the backward bounds too where V is a tanh MLP (elsewhere "crown" is "affine")
    for relaxation in ("affine", "crown") if tanh_chain(v) is not None else ("affine",):
        upper, value = bound_violation(prob, lo, hi, relaxation)
        vb = bound_value(prob, lo, hi, relaxation)
        assert (viol <= upper[:, None]).all(), relaxation
        for enc in (value, vb):
            assert ((vv >= enc.lo[:, None]) & (vv <= enc.hi[:, None])).all(), relaxation


def test_python_flint_agrees_where_installed():
    flint = pytest.importorskip("flint", reason="python-flint is optional: pip install -e '.[flint]'")
    from falsifiers.interval import INTERVAL
    xs = torch.linspace(-3, 3, 301, dtype=torch.float64)
    X = Interval(xs, xs + 1e-3)
    t = torch.linspace(0, 1, 7, dtype=torch.float64)
    for name in ("exp", "tanh", "sin", "cos"):
        Y = getattr(INTERVAL, name)(X)
        for a, b, lo, hi in zip(X.lo.tolist(), X.hi.tolist(), Y.lo.tolist(), Y.hi.tolist()):
            for p in (a + (b - a) * t).clamp(a, b).tolist():  # points of the box, endpoints included
                ball = getattr(flint.arb(p), name)()  # a rigorous enclosure of fn(p), ~1e-16 wide
                # arb compares "certainly": a value outside [lo, hi] by more than the ball's
                # radius would make one of these true
                assert not (ball < flint.arb(lo)) and not (ball > flint.arb(hi))


class Bumped(VNet):
    """A certified quadratic V plus a Gaussian bump at ``p``: V' > 0 on the bump's near side."""

    def __init__(self, P, p=(0.35, 0.2), height=0.05, width2=0.004):
        super().__init__(2)
        self.P = torch.as_tensor(P, dtype=torch.float64)
        self.p, self.height, self.width2 = p, height, width2

    def _bump(self, x):
        d2 = ((x - torch.tensor(self.p, dtype=x.dtype)) ** 2).sum(-1)
        return self.height * torch.exp(-d2 / self.width2)

    def _forward(self, x):  # re-centred: V(0) = 0, so the certificate's premises hold
        return ((x @ self.P.to(x.dtype)) * x).sum(-1) + self._bump(x) - self._bump(torch.zeros_like(x))

    def symbolic(self, x, ops):
        def bump(z, o):
            z1, z2 = o.unstack(z)
            d2 = o.square(z1 - self.p[0]) + o.square(z2 - self.p[1])
            return o.exp(d2 * (-1.0 / self.width2)) * self.height
        Px = ops.linear(x, self.P.numpy())
        return ops.sum(x * Px) + ops.centred(bump, x)


@pytest.mark.parametrize("relaxation", ["affine", "centred"])
def test_a_bump_added_to_a_certified_v_is_refuted_near_the_bump(relaxation):
    sys_ = systems.make("paper_eq12")
    u = controllers.make("linear", sys_).double()
    A, B = sys_.linearize()
    P = lyapunov_lmi(A - B @ u.K.detach().double().numpy())
    plain = certify(sys_, vnets.make("quadratic", 2, P=P.tolist()).double(), u, relaxation=relaxation)
    assert plain.certified
    d = np.array([1.0, 0.5])
    p = d * math.sqrt(0.4 * plain.level / float(d @ P @ d))  # V(p) = 0.4 c: inside the certified set
    r = 0.3 * float(np.linalg.norm(p))
    v = Bumped(P, p=tuple(p), height=0.5 * plain.level, width2=r * r).double()
    prob = Problem(sys_, v, u, Region(sys_.domain, 0.02, level=plain.level), Condition())
    x = sys_.domain.sample(200_000, GEN(9))
    assert float(prob.violation(x).max()) > 0  # the bump breaks the decrease condition
    res = falsifiers.make("interval", relaxation=relaxation)(prob)
    assert res.status == Status.COUNTEREXAMPLES
    near = (res.points - torch.tensor(p, dtype=torch.float64)).norm(dim=-1)
    assert float(near.min()) < 3 * r and (prob.violation(res.points).detach() >= 0).all()
    cert = certify(sys_, v, u, relaxation=relaxation)
    # the top level is refuted near the bump and a lower level below it holds
    assert cert.certified and len(cert.counterexamples) and cert.level < plain.level, cert.reason
    assert _holds_on_samples(sys_, v, u, cert)
    assert float(v(cert.counterexamples).min()) > cert.level  # every refuting point lies outside the set


# -- 5. centred on a sub-vector (a jet built fn(0) on the state's length) -----------------------
class SecondEquilibrium(systems.System):
    """x0' = -x0 + 2 x0^2, x1' = -x1 on (-1, 1)^2: a second equilibrium at (0.5, 0)."""

    n_states, n_inputs = 2, 0
    domain = UNIT

    def f(self, x, u):
        return torch.stack([-x[..., 0] + 2 * x[..., 0] ** 2, -x[..., 1]], -1)

    def f_symbolic(self, x, u, ops):
        return [-x[0] + 2 * x[0] * x[0], -x[1]]


class CentredOnOne(VNet):
    """V = |x|^2 + (1 - cos x_i), the cosine through ``centred`` on ``take(x, [i])``."""

    def __init__(self, n_states=2, i=0):
        super().__init__(n_states)
        self.i = i

    def _forward(self, x):
        return (x * x).sum(-1) + 1 - torch.cos(x[..., self.i])

    def symbolic(self, x, ops):
        return ops.sum(x * x) + ops.centred(lambda v, o: -o.sum(o.cos(v)), ops.take(x, [self.i]))


@pytest.mark.parametrize("relaxation", ["affine", "centred"])
@pytest.mark.parametrize("coordinates", ["state", "whitened"])
def test_centred_on_a_sub_vector_certifies_no_set_holding_the_second_equilibrium(relaxation, coordinates):
    sys_ = SecondEquilibrium()
    v = CentredOnOne().double()
    u = controllers.make("none", sys_).double()
    eq = torch.tensor([[0.5, 0.0]], dtype=torch.float64)
    assert float(sys_.f(eq, u(eq)).abs().max()) == 0.0
    cert = certify(sys_, v, u, relaxation=relaxation, coordinates=coordinates, max_boxes=200_000)
    v_eq = float(v(eq))  # 0.3724: the unfixed jets certified level 0.999999 (affine), 0.5657 (centred)
    # a box budget, no clock: the same verdict on any machine (measured: level 0.25 in all four)
    assert cert.certified and cert.level < v_eq
    assert _holds_on_samples(sys_, v, u, cert)


# -- 6. the premises: torch against symbolic densely, every namespace against torch ------------
class OffInJets(VNet):
    """|x|^2 everywhere except in the jet namespaces, where it is shifted by 0.1."""

    def _forward(self, x):
        return (x * x).sum(-1)

    def symbolic(self, x, ops):
        shift = 0.1 if isinstance(ops, JetOps) else 0.0
        return ops.sum(x * x) + shift


def test_a_namespace_that_computes_another_function_is_refused():
    sys_ = SecondEquilibrium()
    u = controllers.make("none", sys_).double()
    why = check_premises(sys_, OffInJets(2).double(), u)
    assert why is not None and "jet namespace's enclosure of V" in why
    cert = certify(sys_, OffInJets(2).double(), u, max_boxes=10_000)
    assert cert.status == "refused" and "namespace" in cert.reason


class Dimpled(systems.System):
    """x' = -x, except that the torch form adds a bump of radius 0.005 at (0.3, -0.2)."""

    n_states, n_inputs = 2, 0
    domain = UNIT

    def f(self, x, u):
        d2 = ((x - torch.tensor([0.3, -0.2], dtype=x.dtype)) ** 2).sum(-1, keepdim=True)
        return -x + torch.where(d2 < 0.005 ** 2, 0.5 * torch.ones_like(x), torch.zeros_like(x))

    def f_symbolic(self, x, u, ops):
        return [-x[0], -x[1]]


def test_a_torch_form_that_differs_on_a_small_disc_is_refused():
    # 512 random points (the premise before) and check_system's 256 both missed the disc
    sys_ = Dimpled()
    u = controllers.make("none", sys_).double()
    why = check_premises(sys_, vnets.make("quadratic", 2).double(), u)
    assert why is not None and "the system's symbolic form disagrees" in why


def test_the_premise_report_gives_the_largest_difference_seen():
    sys_ = systems.make("paper_eq12")
    v = vnets.make("polarnet", 2).double()
    u = controllers.make("lqr_mlp", sys_).double()
    report = {}
    assert check_premises(sys_, v, u, report=report) is None
    assert report["points"] >= 100_000
    assert set(report["max_abs_difference"]) == {"V", "controller", "system"}
    assert all(0.0 <= d < 1e-9 for d in report["max_abs_difference"].values())


class OnlySymbolic(systems.System):
    """A system that writes its equations once: its torch f is derived."""

    n_states, n_inputs = 2, 1
    domain = UNIT

    def f_symbolic(self, x, u, ops):
        return [x[1], -ops.sin(x[0]) - 0.5 * x[1] + u[0]]


def test_a_system_with_only_f_symbolic_gets_its_torch_f_from_it():
    sys_ = OnlySymbolic()
    systems.check_system(sys_)
    x = UNIT.sample(100, GEN(1))
    u = torch.rand(100, 1, generator=GEN(2), dtype=torch.float64)
    want = torch.stack([x[:, 1], -torch.sin(x[:, 0]) - 0.5 * x[:, 1] + u[:, 0]], -1)
    torch.testing.assert_close(sys_.f(x, u), want, rtol=0, atol=0)

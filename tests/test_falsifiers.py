"""Every registered falsifier through the same checks, plus PGD's strength on a thin violation."""
import math

import pytest
import torch

import falsifiers
import nlc.controllers as controllers
import nlc.vnets as vnets
import systems
from falsifiers import Condition, Problem, Region, Status

NAMES = falsifiers.names()


def _dreal_missing():
    try:
        from falsifiers.dreal import import_dreal
        import_dreal()
        return None
    except ImportError as e:
        return str(e)


def needs_solver(name):
    if name == "dreal" and _dreal_missing():
        pytest.skip("dReal cannot be imported here (it needs dReal's ibex 2.7.4 libibex.so); "
                    "its formulas are tested in test_dreal.py without the solver")
SMALL = {"pgd": {"n_starts": 256, "steps": 30}, "sampling": {"n_samples": 4000}, "scipy": {"n_starts": 32, "max_iter": 50},
         "interval": {"max_boxes": 200_000}, "dreal": {"timeout": 60}}


class Spiral(systems.System):
    """Test system x' = (a(x) I + S) x with V = ||x||^2: V' = 2 a(x) ||x||^2 (S skew)."""

    n_states, n_inputs = 2, 1
    domain = systems.Box((-1.0, -1.0), (1.0, 1.0))

    def __init__(self, bump_centre=(0.5, 0.3), bump_width2=0.5, threshold=1e-7):
        self.c, self.w2, self.thr = bump_centre, bump_width2, threshold

    def a(self, x):
        d2 = (x[..., 0] - self.c[0]) ** 2 + (x[..., 1] - self.c[1]) ** 2
        # a < 0 everywhere except a tiny disc (radius ~ sqrt(2 w2 thr / 0.1)) around the centre
        return 0.1 * (torch.exp(-d2 / self.w2) - 1.0) + 0.1 * self.thr

    def f(self, x, u):
        a = self.a(x)
        return torch.stack([a * x[..., 0] - x[..., 1], a * x[..., 1] + x[..., 0]], -1) + 0 * u

    def f_symbolic(self, x, u, ops):
        d2 = (x[0] - self.c[0]) * (x[0] - self.c[0]) + (x[1] - self.c[1]) * (x[1] - self.c[1])
        a = 0.1 * (ops.exp(d2 * (-1.0 / self.w2)) - 1.0) + 0.1 * self.thr
        return [a * x[0] - x[1], a * x[1] + x[0]]


def _problem(seed=0, **kw):
    sys = Spiral(**kw)
    v = vnets.make("quadratic", 2).double()
    u = controllers.make("linear", sys, K=[[0.0, 0.0]]).double()
    return Problem(sys, v, u, Region(sys.domain, 0.1), Condition(), seed=seed)


def _stable_problem():
    sys = systems.make("paper_eq12")
    A, B = sys.linearize()
    u = controllers.make("linear", sys).double()
    from nlc.lqr import lyapunov_lmi
    P = lyapunov_lmi(A - B @ u.K.detach().double().numpy())
    v = vnets.make("quadratic", 2, P=P).double()
    # small region where the linearisation dominates: no violation of V' < 0
    return Problem(sys, v, u, Region(systems.Box((-0.05, -0.05), (0.05, 0.05)), 0.01), Condition())


@pytest.mark.parametrize("vnet", vnets.names())
@pytest.mark.parametrize("condition", [Condition(margin=0.01), Condition(margin_rate=0.1, check_positivity=True)])
@pytest.mark.parametrize("level", [None, 0.5])
def test_violation_and_grad_matches_autograd(vnet, condition, level):
    # the falsifiers' inner step (forward-mode jets where the V network has them) against a
    # plain reverse pass through Problem.violation
    torch.manual_seed(0)
    sys = systems.make("paper_eq12")
    v = vnets.make(vnet, 2).double()
    for p in v.parameters():
        p.data += 0.2 * torch.randn_like(p)
    u = controllers.make("mlp", sys).double()
    prob = Problem(sys, v, u, Region(sys.domain, 0.1, level=level), condition)
    x = prob.region.sample(300, torch.Generator().manual_seed(1)).requires_grad_(True)
    ref = prob.violation(x)
    (ref_g,) = torch.autograd.grad(ref.sum(), x)
    val, g = prob.violation_and_grad(x.detach())
    torch.testing.assert_close(val, ref.detach())
    torch.testing.assert_close(g, ref_g)


def test_dedupe_keeps_the_worst_point_per_cell():
    from falsifiers.base import dedupe
    torch.manual_seed(0)
    x = torch.randint(-30, 30, (3000, 2)).double() * 0.01 + 0.004  # many points share a cell
    val = torch.randn(3000, dtype=torch.float64)
    pts, vals = dedupe(x, val, 0.01, max_points=50)
    order = torch.argsort(val, descending=True).tolist()
    seen, ref = set(), []
    for i in order:  # brute force: first (worst) point of each cell, worst first
        cell = tuple(math.floor(c / 0.01) for c in x[i].tolist())
        if cell not in seen:
            seen.add(cell)
            ref.append(i)
    assert torch.equal(pts, x[ref[:50]]) and torch.equal(vals, val[ref[:50]])


def test_test_system_is_valid():
    systems.check_system(Spiral())


@pytest.mark.parametrize("name", NAMES)
def test_finds_a_broad_violation(name):
    needs_solver(name)
    prob = _problem(bump_width2=0.5, threshold=0.2)  # violation on a disc of radius ~0.3
    res = falsifiers.make(name, **SMALL[name])(prob)
    assert res.status == Status.COUNTEREXAMPLES
    assert res.points.shape[1] == 2 and len(res.points) == len(res.violations) > 0
    assert name == "dreal" or (res.violations >= 0).all()
    # every reported point really violates (dReal: points sampled in a delta-sat box), in the region
    viol = prob.violation(res.points).detach()
    assert (viol >= 0).any() if name == "dreal" else (viol >= 0).all()
    assert prob.region.contains(res.points).all()
    assert res.stats["evaluations"] > 0 and res.stats["wall_time_s"] >= 0


@pytest.mark.parametrize("name", NAMES)
def test_nothing_found_is_verified_only_by_a_sound_method(name):
    needs_solver(name)
    f = falsifiers.make(name, **SMALL[name])
    res = f(_stable_problem())
    assert res.status == (Status.VERIFIED if f.sound else Status.NONE_FOUND)
    assert len(res.points) == 0


@pytest.mark.parametrize("name", NAMES)
def test_deterministic_per_seed(name):
    needs_solver(name)
    a = falsifiers.make(name, **SMALL[name])(_problem(seed=3, threshold=0.2))
    b = falsifiers.make(name, **SMALL[name])(_problem(seed=3, threshold=0.2))
    assert torch.equal(a.points, b.points)


@pytest.mark.parametrize("name", NAMES)
def test_unknown_parameter(name):
    with pytest.raises(TypeError, match="has no parameter 'nonsense'"):
        falsifiers.make(name, nonsense=1)


def test_pgd_finds_a_sliver_uniform_sampling_misses():
    prob = _problem(threshold=1e-7)  # violating disc of radius ~1e-3 (area fraction ~1e-6)
    pgd = falsifiers.make("pgd", n_starts=200, steps=50)
    res = pgd(prob)
    budget = res.stats["evaluations"]
    assert res.status == Status.COUNTEREXAMPLES
    assert torch.allclose(res.points[0], torch.tensor([0.5, 0.3], dtype=torch.float64), atol=2e-3)
    uniform = falsifiers.make("sampling", n_samples=10 * budget)(prob)
    assert uniform.status == Status.NONE_FOUND


class Shell6(systems.System):
    """x' = s(|x|) x in 6 states, ``s = +1`` on the shell ``0.03 < |x| < 0.04`` and -1 elsewhere:
    with V = |x|^2, V' = 2 s |x|^2 >= 0 only on the shell, deep inside {V <= 0.01} (a ball of
    about 1e-7 of the box)."""

    n_states, n_inputs = 6, 0
    domain = systems.Box((-1.0,) * 6, (1.0,) * 6)

    def f_symbolic(self, x, u, ops):
        # torch's f is this form too (System.f); it is discontinuous on the shell's spheres, so
        # the premises would refuse to verify it
        r2 = sum(xi * xi for xi in x[1:]) + x[0] * x[0]
        s = ops.where(ops.lt(r2, 0.03 ** 2), -1.0, ops.where(ops.lt(r2, 0.04 ** 2), 1.0, -1.0))
        return [s * xi for xi in x]


def test_pgd_near_origin_starts_find_a_shell_around_0_that_uniform_starts_miss():
    sys_ = Shell6()
    v = vnets.make("quadratic", 6).double()
    u = controllers.make("none", sys_).double()
    prob = Problem(sys_, v, u, Region(sys_.domain, 0.01, level=0.01), Condition())
    assert falsifiers.make("pgd", n_starts=4096, steps=10)(prob).status == Status.NONE_FOUND
    res = falsifiers.make("pgd", n_starts=4096, steps=10, near_origin=0.5)(prob)
    assert res.status == Status.COUNTEREXAMPLES
    r = res.points.norm(dim=-1)
    assert bool(((r > 0.03) & (r < 0.04)).all()) and (prob.violation(res.points) >= 0).all()
    x = sys_.domain.radial_sample(20_000, 0.01, 1.0, torch.Generator().manual_seed(0))
    q = torch.log(x.norm(dim=-1) / 0.01) / torch.log(torch.tensor(100.0, dtype=torch.float64))
    assert float(x.norm(dim=-1).min()) >= 0.01 * (1 - 1e-12) and abs(float((q < 0.5).double().mean()) - 0.5) < 0.02
    for bad in (-0.1, 1.5, True):
        with pytest.raises(ValueError, match="near_origin must be a fraction"):
            falsifiers.make("pgd", near_origin=bad)


def test_warm_starts_are_used():
    prob = _problem(threshold=1e-7)
    warm = torch.tensor([[0.5, 0.3]], dtype=torch.float64)
    res = falsifiers.make("pgd", n_starts=1, steps=5)(prob, warm)
    assert res.status == Status.COUNTEREXAMPLES


def test_region_validation():
    box = systems.Box((-1.0, -1.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="exclude_radius must be a number >= 0, got -0.1"):
        Region(box, -0.1)
    with pytest.raises(ValueError, match="leaves no room"):
        Region(box, 2.0)


def test_problem_rejects_wrong_sizes():
    sys = systems.make("paper_eq12")
    with pytest.raises(ValueError, match="built for 3 states but the system has 2"):
        Problem(sys, vnets.make("polarnet", 3), controllers.make("mlp", sys), Region(sys.domain))
    other = controllers.make("mlp", systems.make("inverted_pendulum"))
    with pytest.raises(ValueError, match="controller has 1 inputs but the system has 2"):
        Problem(sys, vnets.make("polarnet", 2), other, Region(sys.domain))


def test_positivity_condition_for_non_pd_networks():
    prob = _problem(threshold=-1.0)  # V' < 0 everywhere
    v = vnets.make("mlp", 2).double()
    with torch.no_grad():
        for p in v.parameters():
            p.copy_(torch.randn_like(p))
    prob.vnet = v
    prob.condition = Condition(check_positivity=True)
    x = prob.region.sample(2000, torch.Generator().manual_seed(0))
    viol = prob.violation(x).detach()
    vx, g = v.value_and_grad(x)
    vdot = (g * prob.system.f(x, torch.zeros(len(x), 1, dtype=x.dtype))).sum(-1)
    expected = (vx <= 0) | (vdot >= 0)
    assert (vx <= 0).any() and (vdot < 0).any()
    assert torch.equal(viol >= 0, expected)

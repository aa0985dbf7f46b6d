"""Soundness of interval arithmetic, jets and the branch-and-bound verifier."""

import pytest
import torch

import falsifiers
import nlc.controllers as controllers
import nlc.vnets as vnets
import systems
from falsifiers import Condition, Problem, Region, Status
from falsifiers.interval import INTERVAL, Interval, Jet, JetOps
from falsifiers.verify import RELAXATIONS, bound_value, bound_violation
from nlc.lqr import lyapunov_lmi

GEN = lambda s=0: torch.Generator().manual_seed(s)


def _random_boxes(n_boxes, scale, gen, centre_scale=2.0):
    c = (torch.rand(n_boxes, generator=gen, dtype=torch.float64) - 0.5) * 2 * centre_scale
    w = torch.rand(n_boxes, generator=gen, dtype=torch.float64) * scale
    return Interval(c - w, c + w)


def _inside(x: Interval, samples):
    return x.lo[:, None] + (x.hi - x.lo)[:, None] * samples


UNARY = {
    "exp": (INTERVAL.exp, torch.exp, 2.0), "tanh": (INTERVAL.tanh, torch.tanh, 3.0),
    "sin": (INTERVAL.sin, torch.sin, 10.0), "cos": (INTERVAL.cos, torch.cos, 10.0),
    "abs": (INTERVAL.abs, torch.abs, 2.0), "square": (INTERVAL.square, lambda x: x * x, 2.0),
}


@pytest.mark.parametrize("name", sorted(UNARY))
def test_unary_operations_enclose_1e6_samples(name):
    op, ref, centre = UNARY[name]
    gen = GEN(1)
    X = _random_boxes(10_000, 1.5, gen, centre)
    x = _inside(X, torch.rand(10_000, 100, generator=gen, dtype=torch.float64))
    Y = op(X)
    y = ref(x)
    assert ((y >= Y.lo[:, None]) & (y <= Y.hi[:, None])).all()


def test_binary_operations_and_linear_enclose_samples():
    gen = GEN(2)
    A, B = _random_boxes(10_000, 1.0, gen), _random_boxes(10_000, 1.0, gen)
    s = torch.rand(10_000, 100, generator=gen, dtype=torch.float64)
    t = torch.rand(10_000, 100, generator=gen, dtype=torch.float64)
    a, b = _inside(A, s), _inside(B, t)
    for Y, y in [(A + B, a + b), (A - B, a - b), (A * B, a * b), (A * 3.7, a * 3.7), (2.0 - A, 2.0 - a)]:
        assert ((y >= Y.lo[:, None]) & (y <= Y.hi[:, None])).all()
    W = torch.randn(5, 3, generator=gen, dtype=torch.float64).numpy()
    V = Interval(torch.stack([A.lo[:3000], B.lo[:3000], A.lo[3000:6000]], -1),
                 torch.stack([A.hi[:3000], B.hi[:3000], A.hi[3000:6000]], -1))
    v = V.lo[:, None] + (V.hi - V.lo)[:, None] * torch.rand(3000, 50, 3, generator=gen, dtype=torch.float64)
    Y = INTERVAL.linear(V, W, bias=[0.1, -0.2, 0.3, 0.0, 1.0])
    y = v @ torch.tensor(W).T + torch.tensor([0.1, -0.2, 0.3, 0.0, 1.0])
    assert ((y >= Y.lo[:, None]) & (y <= Y.hi[:, None])).all()


def test_where_encloses_both_branches_when_undecided():
    X = Interval(torch.tensor([-1.0, 0.5, 2.0], dtype=torch.float64), torch.tensor([1.0, 0.6, 3.0], dtype=torch.float64))
    Y = INTERVAL.where(INTERVAL.lt(X, torch.tensor([0.0, 1.5, 1.5], dtype=torch.float64)), X * 0.0 + 10.0, X)
    assert Y.lo.tolist()[0] <= -1.0 and Y.hi.tolist()[0] >= 10.0  # undecided: hull
    assert 9.99 < Y.lo[1] <= 10.0 <= Y.hi[1] < 10.01  # surely true
    assert Y.lo[2] <= 2.0 and Y.hi[2] >= 3.0 and Y.hi[2] < 3.01  # surely false


@pytest.mark.parametrize("name", vnets.names())
def test_jet_gradient_and_hessian_contain_autograd_at_points(name):
    torch.manual_seed(0)
    v = vnets.make(name, 2).double()
    x = torch.randn(64, 2, dtype=torch.float64) * 0.7
    J = v.symbolic(Jet.variables(Interval(x, x), order=2), JetOps())
    g = v.grad(x)
    H = torch.func.vmap(torch.func.hessian(lambda z: v(z[None])[0]))(x)
    assert ((g >= J.g.lo - 1e-12) & (g <= J.g.hi + 1e-12)).all()
    if name != "lyapunov_net":  # |.| has no Hessian at its kink; elsewhere autograd agrees
        assert ((H >= J.h.lo - 1e-9) & (H <= J.h.hi + 1e-9)).all()


CASES = [("paper_eq12", "polarnet", "lqr_mlp"), ("paper_eq12", "quadratic_form", "mlp"),
         ("paper_appendix", "sos_eth", "mlp"), ("path_following", "lyapunov_net", "linear"),
         ("rigid_body", "polarnet", "lqr_mlp"), ("scalar_fig1", "mlp", "mlp"), ("inverted_pendulum", "quadratic", "lqr_mlp")]


@pytest.mark.parametrize("system,vnet,ctrl", CASES)
def test_violation_bounds_enclose_sampled_values(system, vnet, ctrl):
    torch.manual_seed(0)
    sys_ = systems.make(system)
    v = vnets.make(vnet, sys_.n_states).double()
    u = controllers.make(ctrl, sys_).double()
    prob = Problem(sys_, v, u, Region(sys_.domain, 0.1), Condition(margin=0.01, margin_rate=0.1))
    gen = GEN(3)
    n = sys_.n_states
    # 500 boxes of 150 samples each: with every remainder scaled by 0.7 (a wrong bound) the same
    # three cases fail as with 1,000 boxes, in two thirds of the time
    c = sys_.domain.sample(500, gen)
    w = torch.rand(500, n, generator=gen, dtype=torch.float64) * 0.05
    lo, hi = sys_.domain.project(c - w), sys_.domain.project(c + w)
    x = lo[:, None] + (hi - lo)[:, None] * torch.rand(500, 150, n, generator=gen, dtype=torch.float64)
    xf = x.reshape(-1, n)
    vio = prob.violation(xf).detach().reshape(500, 150)
    val = v(xf).detach().reshape(500, 150)
    # the band {inner <= V <= level}: a bound there need only hold at the samples inside it
    # (of V's positive values: an untrained mlp V is negative in places)
    inner, level = (float(q) for q in torch.quantile(val[val > 0], torch.tensor([0.3, 0.6], dtype=torch.float64)))
    band = Problem(sys_, v, u, Region(sys_.domain, 0.1, level=level, inner_level=inner), prob.condition)
    within = (val >= inner + 1e-9) & (val <= level - 1e-9)
    for relaxation in RELAXATIONS:
        upper, V = bound_violation(prob, lo, hi, relaxation)
        assert (vio <= upper[:, None]).all(), relaxation
        assert ((val >= V.lo[:, None]) & (val <= V.hi[:, None])).all(), relaxation
        Vb = bound_value(prob, lo, hi, relaxation)
        assert ((val >= Vb.lo[:, None]) & (val <= Vb.hi[:, None])).all(), relaxation
        up_band, _ = bound_violation(band, lo, hi, relaxation)
        if relaxation != "crown":
            # no looser on the band than on the box. "crown" bounds V' backwards on the boxes
            # the linear relaxation leaves, a different batch for the band; its planes and lines
            # are chosen by comparisons that ties break by the batch's rounding, so the two
            # (sound) bounds can differ either way (by 2e-6 on one box here)
            assert (up_band <= upper).all(), relaxation
        assert ((vio <= up_band[:, None]) | ~within).all(), relaxation
        if relaxation == "affine" and vnet != "quadratic":
            assert (up_band < upper).any()  # the band's own bound (band_upper) was used


def _linear_quadratic(box=0.1, radius=0.01):
    sys_ = systems.make("paper_eq12")
    A, B = sys_.linearize()
    u = controllers.make("linear", sys_).double()
    P = lyapunov_lmi(A - B @ u.K.detach().double().numpy())
    v = vnets.make("quadratic", 2, P=P).double()
    return Problem(sys_, v, u, Region(systems.Box((-box, -box), (box, box)), radius), Condition())


@pytest.mark.parametrize("relaxation", sorted(RELAXATIONS))
def test_a_batch_larger_than_the_cpu_piece_is_bounded_as_its_pieces_would_be(relaxation, monkeypatch):
    """``bound_violation`` and ``bound_value`` cut a CPU batch into pieces of ``CPU_CHUNK``
    boxes: each box's bound is its own, so the joined bounds, V's enclosures and the split
    estimates are the whole batch's, box for box, in order (here 1,100 boxes in pieces of 256,
    the last one short)."""
    import falsifiers.verify as fv
    torch.manual_seed(3)
    sys_ = systems.make("paper_eq12")
    prob = Problem(sys_, vnets.make("polarnet", 2).double(), controllers.make("lqr_mlp", sys_).double(),
                   Region(sys_.domain, 0.0), Condition(margin_rate=0.01))
    c = sys_.domain.sample(1100, GEN(6))
    lo, hi = c - 0.02, c + 0.02
    monkeypatch.setattr(fv, "CPU_CHUNK", 10 ** 9)
    whole = bound_violation(prob, lo, hi, relaxation, sensitivity=True)
    value = bound_value(prob, lo, hi, relaxation)
    monkeypatch.setattr(fv, "CPU_CHUNK", 256)
    assert fv._pieces(lo, hi)[-1][0].shape == (1100 - 4 * 256, 2)
    pieces = bound_violation(prob, lo, hi, relaxation, sensitivity=True)
    piece_value = bound_value(prob, lo, hi, relaxation)
    assert torch.equal(whole[0], pieces[0])
    assert torch.equal(whole[1].lo, pieces[1].lo) and torch.equal(whole[1].hi, pieces[1].hi)
    assert torch.equal(torch.nan_to_num(whole[2], nan=-7.0), torch.nan_to_num(pieces[2], nan=-7.0))
    assert torch.equal(value.lo, piece_value.lo) and torch.equal(value.hi, piece_value.hi)
    assert torch.isfinite(whole[0]).all()


def test_known_stable_case_is_verified():
    res = falsifiers.make("interval")(_linear_quadratic())
    assert res.status == Status.VERIFIED, res.message
    assert res.stats["boxes"] > 0


def test_tiny_violation_is_never_verified_and_is_found():
    from tests.test_falsifiers import _problem
    prob = _problem(threshold=1e-7)  # violating disc of radius ~1e-3 around (0.5, 0.3)
    res = falsifiers.make("interval", max_boxes=500_000)(prob)
    assert res.status == Status.COUNTEREXAMPLES, res.message
    assert (res.points - torch.tensor([0.5, 0.3], dtype=torch.float64)).norm(dim=-1).max() < 2e-3
    assert (prob.violation(res.points).detach() >= 0).all()


def test_budget_gives_unknown_not_verified():
    assert falsifiers.make("interval")(_linear_quadratic(box=0.3)).status == Status.VERIFIED
    res = falsifiers.make("interval", max_boxes=10, initial_splits=2)(_linear_quadratic(box=0.3))
    assert res.status == Status.UNKNOWN
    assert res.unproved.shape[1:] == (2, 2) and len(res.unproved) > 0


@pytest.mark.parametrize("branching", ["sensitivity", "widest"])
def test_both_branching_rules_verify_and_refute_alike(branching):
    assert falsifiers.make("interval", branching=branching)(_linear_quadratic()).status == Status.VERIFIED
    from tests.test_falsifiers import _problem
    res = falsifiers.make("interval", branching=branching)(_problem(threshold=1e-7))
    assert res.status == Status.COUNTEREXAMPLES
    with pytest.raises(ValueError, match="branching"):
        falsifiers.make("interval", branching="random")


def test_sensitivity_branching_needs_fewer_boxes_on_an_anisotropic_problem():
    # with the centred form, V' depends on x2 much more than on x1 near the corner: splitting
    # the widest side wastes boxes
    prob = _linear_quadratic(box=0.3)
    boxes = {b: falsifiers.make("interval", branching=b, relaxation="centred")(prob).stats["boxes"]
             for b in ("sensitivity", "widest")}
    assert boxes["sensitivity"] <= boxes["widest"]


@pytest.mark.parametrize("system,vnet,ctrl", CASES[:4])
def test_linear_relaxation_is_tighter_than_the_interval_forms_on_small_boxes(system, vnet, ctrl):
    """On boxes 1% of the domain wide, the affine bound of V' is at most the centred form's
    (which is at most the natural one's) on nearly every box, and the median gap is large."""
    torch.manual_seed(1)
    sys_ = systems.make(system)
    v = vnets.make(vnet, sys_.n_states).double()
    u = controllers.make(ctrl, sys_).double()
    prob = Problem(sys_, v, u, Region(sys_.domain, 0.0), Condition())
    c = sys_.domain.sample(500, GEN(4))
    dlo, dhi = sys_.domain.tensors(torch.float64)
    w = 0.005 * (dhi - dlo)
    lo, hi = c - w, c + w
    up = {r: bound_violation(prob, lo, hi, r)[0] for r in RELAXATIONS}
    x = lo[:, None] + (hi - lo)[:, None] * torch.rand(500, 64, sys_.n_states, generator=GEN(5), dtype=torch.float64)
    sampled = prob.violation(x.reshape(-1, sys_.n_states)).detach().reshape(500, 64).max(1).values
    excess = {r: up[r] - sampled for r in RELAXATIONS}
    assert (excess["affine"] >= 0).all()
    assert float((up["affine"] <= up["centred"] + 1e-12).double().mean()) >= 0.95
    assert float(excess["affine"].median()) <= 0.8 * float(excess["centred"].median())


def test_linear_relaxation_certifies_with_fewer_boxes():
    prob = _linear_quadratic(box=0.3)
    boxes = {r: falsifiers.make("interval", relaxation=r)(prob).stats["boxes"] for r in ("affine", "centred")}
    assert boxes["affine"] < boxes["centred"]
    with pytest.raises(ValueError, match="relaxation"):
        falsifiers.make("interval", relaxation="zonotope")


def test_a_registered_relaxation_is_used_by_name_and_checked_like_the_others():
    from falsifiers.verify import RELAXATIONS, register_relaxation, relaxation_named
    calls = []

    def value(problem, lo, hi):
        return bound_value(problem, lo, hi, "natural")

    @register_relaxation("test-natural-counted", value, "the natural form, counting its calls")
    def counted(problem, lo, hi):
        calls.append(len(lo))
        return RELAXATIONS["natural"].violation(problem, lo, hi)

    try:
        prob = _linear_quadratic(box=0.3)
        res = falsifiers.make("interval", relaxation="test-natural-counted")(prob)
        ref = falsifiers.make("interval", relaxation="natural")(prob)
        assert res.status == ref.status and res.stats["boxes"] == ref.stats["boxes"]
        assert 0 < sum(calls) <= res.stats["boxes"]  # boxes inside the excluded ball are not bounded
        with pytest.raises(ValueError, match="already registered"):
            register_relaxation("natural", value, "")(counted)
        with pytest.raises(ValueError, match="relaxation must be one of .*test-natural-counted"):
            relaxation_named("zonotope")
    finally:
        RELAXATIONS.pop("test-natural-counted", None)


def test_inner_level_excludes_the_proved_inner_set():
    prob = _linear_quadratic(box=0.3, radius=1e-6)
    full = falsifiers.make("interval")(prob)
    inner = Problem(prob.system, prob.vnet, prob.controller,
                    Region(prob.region.domain, 1e-6, level=None, inner_level=1e-4), prob.condition)
    res = falsifiers.make("interval")(inner)
    assert full.status == res.status == Status.VERIFIED
    assert res.stats["boxes"] < full.stats["boxes"]
    with pytest.raises(ValueError, match="inner_level"):
        Region(prob.region.domain, 1e-6, level=0.1, inner_level=0.2)


def test_exclude_ellipsoid_skips_the_proved_inner_set_and_reports_no_point_inside_it():
    """A margin makes V' + m >= 0 near 0 (|x| < 0.01 here): with the ellipsoid |x| <= 0.02
    excluded the rest is proved; without it the violations found lie inside that ball."""
    prob = _linear_quadratic(box=0.3, radius=1e-6)
    cond = Condition(margin=1e-4)
    plain = Problem(prob.system, prob.vnet, prob.controller, prob.region, cond)
    found = falsifiers.make("interval", max_boxes=200_000)(plain)
    assert found.status == Status.COUNTEREXAMPLES and float(found.points.norm(dim=-1).max()) < 0.02
    E = (((1.0, 0.0), (0.0, 1.0)), 0.02 ** 2)
    region = Region(prob.region.domain, 1e-6, exclude_ellipsoid=E)
    res = falsifiers.make("interval", max_boxes=200_000)(Problem(prob.system, prob.vnet, prob.controller, region, cond))
    assert res.status == Status.VERIFIED, res.message
    pts = torch.tensor([[0.01, 0.0], [0.0, 0.03]], dtype=torch.float64)
    assert region.contains(pts).tolist() == [False, True]
    with pytest.raises(ValueError, match="symmetric"):
        Region(prob.region.domain, 1e-6, exclude_ellipsoid=(((1.0, 2.0), (0.0, 1.0)), 1.0))


def _edge_points(k: int = 4001):
    t = torch.linspace(-1, 1, k, dtype=torch.float64)
    one = torch.ones_like(t)
    return torch.cat([torch.stack([t, one], -1), torch.stack([t, -one], -1),
                      torch.stack([one, t], -1), torch.stack([-one, t], -1)])


def _random_v(vnet, system="paper_eq12"):
    """A randomly initialised V of the family ``vnet`` (seed 1) and its problem on the system's box."""
    torch.manual_seed(1)
    sys_ = systems.make(system)
    v = vnets.make(vnet, sys_.n_states).double()
    return v, Problem(sys_, v, controllers.make("linear", sys_).double(), Region(sys_.domain, 0.0), Condition())


@pytest.mark.parametrize("vnet", ["quadratic", "polarnet", "sos_eth"])
def test_boundary_lower_bound_is_below_and_close_to_the_sampled_minimum(vnet):
    from nlc.certificate import _boundary_lower_bound
    v, prob = _random_v(vnet)
    bound, used = _boundary_lower_bound(prob, rtol=0.02)
    with torch.no_grad():
        sampled = float(v(_edge_points()).min())
    assert bound <= sampled
    assert bound >= 0.97 * sampled - 1e-9  # refined until within rtol of the best centre value
    assert 0 < used <= 50_000


def test_boundary_lower_bound_on_a_4_state_box_is_useful_when_the_budget_ends_early():
    """One stage at the final tolerance split every face cell below 98% of the best centre
    value, and at 20,000 boxes returned the bound of the worst unrefined cell: 7e-5 for this
    PolarNet, whose boundary minimum is 0.6 (and 0 for a trained cart-pole V at 50,000). The
    staged search refines the cells far below first and keeps the best finished round's bound."""
    from nlc.certificate import _boundary_lower_bound
    v, prob = _random_v("polarnet", "cartpole")
    sys_ = prob.system
    bound, used = _boundary_lower_bound(prob, max_boxes=20_000)
    with torch.no_grad():
        sampled = float(v(sys_.domain.boundary_sample(100_000, torch.Generator().manual_seed(0),
                                                     dtype=torch.float64)).min())
    assert used <= 20_000
    assert 0.1 * sampled <= bound <= sampled


@pytest.mark.parametrize("vnet", ["quadratic", "polarnet", "sos_eth"])
def test_the_boundary_proof_holds_below_the_boundary_minimum_and_is_refuted_above(vnet):
    from nlc.certificate import BoundaryProof
    v, prob = _random_v(vnet)
    with torch.no_grad():
        sampled = float(v(_edge_points()).min())  # the boundary's minimum to a few 1e-7
    below = BoundaryProof(prob, "affine")
    ok, used, why, stop = below.above(0.99 * sampled, 50_000)
    assert ok is True and 0 < used <= 50_000 and stop is None, why
    assert below.above(0.5 * sampled, 1) == (True, 0, "", None)  # a proof holds below its level
    above = BoundaryProof(prob, "affine")
    ok, used, why, stop = above.above(1.001 * sampled, 50_000)  # a boundary point has V below this level
    assert ok is False and "a point of the domain boundary has V <=" in why and stop is None
    assert above.above(2 * sampled, 10)[0] is False  # and a refutation above it
    ok, used, why, stop = BoundaryProof(prob, "affine").above(0.99 * sampled, 4)
    assert ok is None and stop == "max_boxes" and used <= 4


class _Bowl(vnets.VNet):
    """``V = sum_i (x_i - s_i)^2``: on the box (-1, 1)^n its boundary minimum is
    ``(1 - |s_j|)^2`` on the face ``x_j = sign(s_j)`` nearest to ``s``."""

    def __init__(self, s):
        super().__init__(len(s))
        self.register_buffer("s", torch.tensor(s, dtype=torch.float64))

    def _forward(self, x):
        return ((x - self.s) ** 2).sum(-1)

    def symbolic(self, x, ops):
        d = x - self.s
        return ops.sum(d * d)


@pytest.mark.parametrize("face", range(6))
def test_the_boundary_proof_covers_every_face(face):
    """The minimum on each face in turn (3 states): a proof that skipped that face would prove
    a level above the boundary's minimum."""
    from nlc.certificate import BoundaryProof
    sys_ = systems.make("rigid_body")
    s = [0.0, 0.0, 0.0]
    s[face // 2] = 0.6 if face % 2 else -0.6
    v = _Bowl(s)
    prob = Problem(sys_, v, controllers.make("linear", sys_).double(), Region(sys_.domain, 0.0), Condition())
    lo_d, hi_d = sys_.domain.tensors(torch.float64)
    side = float(hi_d[face // 2]) if face % 2 else float(lo_d[face // 2])
    true_min = (abs(side) - 0.6) ** 2
    assert BoundaryProof(prob, "affine").above(0.98 * true_min, 200_000)[0] is True
    assert BoundaryProof(prob, "affine").above(1.02 * true_min, 200_000)[0] is False


def test_the_boundary_proof_on_a_4_state_box_at_a_tenth_of_the_sampled_minimum():
    """A random 4-state PolarNet on the cart-pole box: V > 0.1 min V is proved on the 8
    three-dimensional faces within 20,000 boxes (the staged sound minimum this replaced
    reached the same bound with that budget)."""
    from nlc.certificate import BoundaryProof, sampled_boundary_minimum
    v, prob = _random_v("polarnet", "cartpole")
    sampled = sampled_boundary_minimum(prob.system, v)
    ok, used, why, _ = BoundaryProof(prob, "affine").above(0.1 * sampled, 20_000)
    assert ok is True and used <= 20_000, why


def test_parallel_search_on_a_local_cluster_gives_the_serial_verdict_and_boxes(threaded_executor):
    prob = _linear_quadratic(box=0.3)
    from tests.test_falsifiers import _problem
    bad = _problem(threshold=1e-7)
    serial = falsifiers.make("interval", fill=0)(prob)
    serial_bad = falsifiers.make("interval")(bad)
    ex = threaded_executor
    par = falsifiers.make("interval", executor=ex, fill=0)(prob)
    par_filled = falsifiers.make("interval", executor=ex)(prob)
    par_bad = falsifiers.make("interval", executor=ex)(bad)
    small = falsifiers.make("interval", executor=ex, max_boxes=10, initial_splits=2)(prob)
    assert serial.status == par.status == par_filled.status == Status.VERIFIED
    # bisected once, every box's fate is its own: the same boxes; with fill the pieces split
    # differently (their batches are narrower), the verdict is the same
    assert par.stats["boxes"] == serial.stats["boxes"] and par.stats["workers"] == 2
    assert serial_bad.status == par_bad.status == Status.COUNTEREXAMPLES
    assert (bad.violation(par_bad.points).detach() >= 0).all()
    assert small.status == Status.UNKNOWN and small.stats["stop_reason"] == "max_boxes"
    with pytest.raises(ValueError, match="executor"):
        falsifiers.make("interval", executor=object())


# -- fuller batches (IntervalVerifier's fill) --------------------------------------------------
@pytest.mark.parametrize("times,score", [(1, False), (3, False), (5, True), (8, True)])
def test_split_tiles_each_box_exactly(times, score):
    from falsifiers.verify import _split
    gen = GEN(times)
    lo = torch.rand(7, 3, generator=gen, dtype=torch.float64) - 1
    hi = lo + torch.rand(7, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 0.1, 3.0], dtype=torch.float64)
    key = torch.rand(7, 3, generator=gen, dtype=torch.float64) if score else (hi - lo)
    clo, chi = _split(lo, hi, key, torch.full((3,), 1e-9, dtype=torch.float64), times)
    assert len(clo) == 7 * 2 ** times
    parent = torch.arange(7).repeat(2 ** times)  # bisect keeps the children of box i at i mod B
    assert (clo >= lo[parent]).all() and (chi <= hi[parent]).all() and (chi > clo).all()
    vol = (chi - clo).prod(-1)
    assert torch.allclose(torch.zeros(7, dtype=torch.float64).index_add(0, parent, vol), (hi - lo).prod(-1))
    # every sampled point of a box lies in one of its children (the split covers it)
    x = lo[parent[:7]] + (hi - lo)[parent[:7]] * torch.rand(7, 3, generator=gen, dtype=torch.float64)
    inside = ((clo[None] <= x[:, None]) & (x[:, None] <= chi[None])).all(-1) & (parent[None] == torch.arange(7)[:, None])
    assert inside.any(-1).all()


def test_split_without_score_halves_the_widest_side_in_turn():
    from falsifiers.verify import _split
    lo, hi = torch.zeros(1, 2, dtype=torch.float64), torch.tensor([[4.0, 1.0]], dtype=torch.float64)
    clo, chi = _split(lo, hi, hi - lo, torch.full((2,), 1e-9, dtype=torch.float64), 3)
    # 4 x 1 -> 2 x 1 -> 1 x 1 -> 0.5 x 1 (a tie goes to the first axis, as argmax's does)
    assert torch.equal(chi - clo, torch.tensor([[0.5, 1.0]] * 8, dtype=torch.float64))
    assert sorted(clo[:, 0].tolist()) == [0.5 * i for i in range(8)]


def test_times_fills_a_narrow_batch_and_bisects_a_wide_one_once():
    from falsifiers.verify import _times
    assert _times(1000, 256) == 1 and _times(100, 0) == 1
    assert _times(64, 256) == 2 and _times(1, 256) == 8 and _times(3, 256) == 6


def test_fill_gives_the_same_verdicts_in_fewer_batches(monkeypatch):
    import falsifiers.verify as fv
    from tests.test_falsifiers import _problem
    sizes = []
    orig = fv.bound_violation
    monkeypatch.setattr(fv, "bound_violation", lambda p, lo, hi, *a, **k: (sizes.append(len(lo)), orig(p, lo, hi, *a, **k))[1])
    runs = {}
    for fill in (0, 256):
        sizes.clear()
        ok = falsifiers.make("interval", fill=fill)(_linear_quadratic())
        bad = falsifiers.make("interval", fill=fill)(_problem(threshold=1e-7))
        runs[fill] = (ok, bad, len(sizes))
    for fill, (ok, bad, _) in runs.items():
        assert ok.status == Status.VERIFIED, fill
        assert bad.status == Status.COUNTEREXAMPLES, fill
        assert (_problem(threshold=1e-7).violation(bad.points).detach() >= 0).all()
    assert runs[256][2] < runs[0][2]
    with pytest.raises(ValueError, match="fill"):
        falsifiers.make("interval", fill=-1)


# -- whitened coordinates (falsifiers.coords) ---------------------------------------------------
def test_coordinates_cover_the_domain_and_enclose_the_state():
    from falsifiers.coords import Coordinates
    dom = systems.Box((-1.0, -0.5, -2.0), (1.0, 0.5, 2.0))
    g = GEN(11)
    A = torch.randn(3, 3, generator=g, dtype=torch.float64)
    P = (A @ A.T + 1e-3 * torch.eye(3, dtype=torch.float64)).numpy()  # ill-conditioned
    co = Coordinates.whitening(P, dom)
    zlo, zhi = co.z_box()
    x = dom.sample(20_000, g)
    z = x @ torch.as_tensor(co.M).T
    assert ((z >= zlo) & (z <= zhi)).all()
    # vertices of the domain, where the covering box is tight
    import itertools
    corners = torch.tensor(list(itertools.product(*zip(dom.lower, dom.upper))), dtype=torch.float64)
    zc = corners @ torch.as_tensor(co.M).T
    assert ((zc >= zlo) & (zc <= zhi)).all()
    lo = zlo + (zhi - zlo) * torch.rand(50, 3, generator=g, dtype=torch.float64)
    hi = lo + 0.05 * torch.rand(50, 3, generator=g, dtype=torch.float64)
    pts = lo[:, None] + (hi - lo)[:, None] * torch.rand(50, 400, 3, generator=g, dtype=torch.float64)
    xs = co.points(pts.reshape(-1, 3)).reshape(50, 400, 3)
    hull, aff = co.x_hull(lo, hi), co.x_affine(lo, hi)
    assert ((xs >= hull.lo[:, None]) & (xs <= hull.hi[:, None])).all()
    assert ((xs >= aff.lo[:, None]) & (xs <= aff.hi[:, None])).all()
    with pytest.raises(ValueError, match="non-singular"):
        Coordinates([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]], dom)
    with pytest.raises(ValueError, match="matrix"):
        Coordinates([[1.0, 0.0], [0.0, 1.0]], dom)


def test_whitened_search_verifies_and_refutes_like_the_state_search():
    from falsifiers.coords import Coordinates
    prob = _linear_quadratic(box=0.3)
    co = Coordinates.whitening(prob.vnet.matrix().detach().double().numpy(), prob.region.domain)
    wprob = Problem(prob.system, prob.vnet, prob.controller,
                    Region(prob.region.domain, prob.region.exclude_radius, transform=co), prob.condition)
    assert falsifiers.make("interval")(wprob).status == Status.VERIFIED
    from tests.test_falsifiers import _problem
    bad = _problem(threshold=1e-7)
    wbad = Problem(bad.system, bad.vnet, bad.controller,
                   Region(bad.region.domain, bad.region.exclude_radius,
                          transform=Coordinates([[1.0, 0.3], [-0.2, 0.5]], bad.region.domain)), bad.condition)
    res = falsifiers.make("interval")(wbad)
    assert res.status == Status.COUNTEREXAMPLES
    assert (res.points - torch.tensor([0.5, 0.3], dtype=torch.float64)).norm(dim=-1).max() < 2e-3  # in x
    assert (bad.violation(res.points).detach() >= 0).all()
    small = falsifiers.make("interval", max_boxes=10, initial_splits=2)(wprob)
    assert small.status == Status.UNKNOWN
    inside = small.unproved  # boxes of the state that enclose the undecided z-boxes
    assert inside.shape[1:] == (2, 2) and (inside[:, 0] <= inside[:, 1]).all()


@pytest.mark.parametrize("threshold,dtype", [(1e-12, torch.float64), (1e-7, torch.float64), (1e-7, torch.float32)])
def test_confirm_bounds_only_points_not_clearly_satisfied_and_loses_none(threshold, dtype, monkeypatch):
    """The verifier bounds a box centre only where the condition, evaluated in floating point,
    is not clearly met; on a grid and at the centre of a violating disc (where V' is 1e-12 of
    the threshold's size, so a filter that asked for a margin above 0 would drop it) it proves
    exactly the points that bounding every point proves."""
    import falsifiers.verify as fv
    from tests.test_falsifiers import _problem
    prob = _problem(threshold=threshold)
    prob = Problem(prob.system, prob.vnet.to(dtype), prob.controller.to(dtype), prob.region, prob.condition)
    g = torch.linspace(-1, 1, 81, dtype=torch.float64)
    pts = torch.cat([torch.cartesian_prod(g, g), torch.tensor([[0.5, 0.3]], dtype=torch.float64),
                     0.5 + 3e-4 * torch.randn(200, 2, generator=GEN(3), dtype=torch.float64) * torch.tensor([1.0, 0.0])
                     + torch.tensor([0.0, 0.3])])
    kept = fv._candidates(prob, pts)
    assert 0 < int(kept.sum()) < len(pts) // 10  # most points are clearly met, and are skipped
    found, values = fv.IntervalVerifier._confirm(prob, pts)
    monkeypatch.setattr(fv, "_candidates", lambda problem, p: torch.ones(len(p), dtype=torch.bool))
    every, every_values = fv.IntervalVerifier._confirm(prob, pts)
    assert len(every) > 0 and (every == torch.tensor([0.5, 0.3], dtype=torch.float64)).all(-1).any()
    assert torch.equal(found, every) and torch.equal(values, every_values)

"""The backward bound of tanh MLP chains (``falsifiers.crown``): what a chain is, the tanh lines,
the rounding, and enclosure and tightness against dense samples and exact arithmetic."""
from fractions import Fraction

import numpy as np
import pytest
import torch

import nlc.vnets as vnets
from falsifiers.affine import AFFINE, Affine
from falsifiers.crown import TanhChain, _tanh_lines, chain_bounds, chain_value, tanh_chain
from falsifiers.interval import Interval

GEN = lambda s=0: torch.Generator().manual_seed(s)


def _chain(sizes, seed, scale=1.0, bias=True, last_bias=True):
    rng = np.random.default_rng(seed)
    ws = tuple(rng.normal(0.0, scale / np.sqrt(a), (b, a)) for a, b in zip(sizes[:-1], sizes[1:]))
    bs = tuple((rng.normal(0.0, 0.5, b) if (bias if i < len(ws) - 1 else last_bias) else None)
               for i, b in enumerate(sizes[1:]))
    return TanhChain(ws, bs, False)


def _evaluate(chain, x):
    """The chain in float64 torch at the points ``x`` ``(..., n)`` (its tail applied)."""
    for i, (w, b) in enumerate(zip(chain.weights, chain.biases)):
        x = x @ torch.as_tensor(w).T
        if b is not None:
            x = x + torch.as_tensor(b)
        if i < len(chain.weights) - 1:
            x = torch.tanh(x)
    for op in chain.tail:
        x = x * op[1] if op[0] == "mul" else x + op[1] if op[0] == "add" else torch.tanh(x)
    return x


def _boxes(B, n, half_width, gen, spread=1.0):
    c = (torch.rand(B, n, generator=gen, dtype=torch.float64) * 2 - 1) * spread
    h = torch.rand(B, n, generator=gen, dtype=torch.float64) * half_width
    return c - h, c + h


# -- what a chain is ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", vnets.names())
def test_a_chain_is_read_off_the_symbolic_form_of_the_mlp_family_only(name):
    v = vnets.make(name, 3).double()
    chain = tanh_chain(v)
    if name != "mlp":
        assert chain is None  # abs, squares, flows, quadratic forms: not a tanh chain
        return
    assert chain.centred
    x = torch.rand(500, 3, generator=GEN(1), dtype=torch.float64) * 4 - 2
    out = _evaluate(chain, x) - _evaluate(chain, torch.zeros(1, 3, dtype=torch.float64))
    with torch.no_grad():
        assert torch.allclose(out.sum(-1), v(x), rtol=0, atol=1e-13)


def test_an_expression_that_leaves_the_chain_form_is_not_a_chain():
    class Scaled(vnets.VNet):  # a chain times 2: a product the chain form does not have
        def __init__(self):
            super().__init__(2)
            self.h = vnets.MLPV(2, width=4, depth=1).double()

        def _forward(self, x):
            return 2 * self.h(x)

        def symbolic(self, x, ops):
            return self.h.symbolic(x, ops) * 2

    assert tanh_chain(Scaled()) is None


@pytest.mark.parametrize("centre", [False, True])
@pytest.mark.parametrize("last,tail", [(None, ()), (torch.nn.Sigmoid, (("mul", 0.5), ("tanh",), ("mul", 0.5), ("add", 0.5))),
                                       (torch.nn.Tanh, (("tanh",),)), (torch.nn.ReLU, None)])
def test_a_network_trained_elsewhere_is_a_chain_with_its_output_layer_as_the_tail(last, tail, centre):
    """``nlc.external``'s V of an ``nn.Sequential``: tanh layers and a sigmoid or tanh output
    (the form of the published cart-pole V) are a chain, a ReLU is not; the chain is the network,
    and its bounds enclose the network's values."""
    from nlc.external import vnet_from_torch
    torch.manual_seed(3)
    layers = [torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1)]
    v = vnet_from_torch(torch.nn.Sequential(*layers, *([last()] if last else [])).double(), centre=centre)
    chain = tanh_chain(v)
    if tail is None:
        assert chain is None
        return
    assert chain.tail == tail and chain.centred == centre
    x = torch.rand(400, 3, generator=GEN(2), dtype=torch.float64) * 4 - 2
    at0 = _evaluate(chain, torch.zeros(1, 3, dtype=torch.float64)) if centre else 0.0
    with torch.no_grad():
        assert torch.allclose((_evaluate(chain, x) - at0).sum(-1), v(x), rtol=0, atol=1e-13)
    lo, hi = _boxes(32, 3, 0.4, GEN(3))
    out = chain_value(chain, Affine.variables(lo, hi))
    pts = lo[:, None] + (hi - lo)[:, None] * torch.rand(32, 2000, 3, generator=GEN(4), dtype=torch.float64)
    with torch.no_grad():
        y = v(pts.reshape(-1, 3)).reshape(32, -1)
    assert (y >= out.lo[:, None]).all() and (y <= out.hi[:, None]).all()


# -- the tanh lines -----------------------------------------------------------------------------
RANGES = [(-3.0, -0.5), (0.2, 2.5), (-0.7, 1.9), (-2.0, 0.3), (-1e-3, 2e-3), (0.5, 0.5 + 1e-9),
          (1.0, 1.0), (-30.0, 25.0), (18.0, 40.0), (-0.0, 0.0)]


def _lines_hold(l, u, lines, points=401, fn="tanh"):
    import mpmath
    mpmath.mp.dps = 40
    s_lo, t_lo, s_up, t_up = lines
    if fn == "tanh":
        assert ((s_lo >= 0) & (s_lo <= 1) & (s_up >= 0) & (s_up <= 1)).all()
    for i in range(len(l)):
        a, b = mpmath.mpf(float(l[i])), mpmath.mpf(float(u[i]))
        for t in range(points):
            z = a + (b - a) * t / (points - 1)
            f = mpmath.tanh(z) if fn == "tanh" else 1 - mpmath.tanh(z) ** 2
            assert mpmath.mpf(float(s_lo[i])) * z + mpmath.mpf(float(t_lo[i])) <= f, (float(l[i]), float(u[i]), float(z))
            assert mpmath.mpf(float(s_up[i])) * z + mpmath.mpf(float(t_up[i])) >= f, (float(l[i]), float(u[i]), float(z))


def test_tanh_lines_of_any_slope_hold_in_40_digits():
    """The intercepts are proved for every slope in [0, 1], not only for the chord and tangent
    the bound picks: random slopes on every kind of range (a wrong end taken on a concave or
    convex range shows here, where the chord's two ends agree)."""
    pytest.importorskip("mpmath")
    l = torch.tensor([r[0] for r in RANGES] * 4, dtype=torch.float64)
    u = torch.tensor([r[1] for r in RANGES] * 4, dtype=torch.float64)
    s = torch.rand(2, len(l), generator=GEN(9), dtype=torch.float64)
    s[:, :3] = torch.tensor([[0.0, 1.0, 1e-9], [1.0, 0.0, 1 - 1e-12]], dtype=torch.float64)
    _lines_hold(l, u, _tanh_lines(l, u, slopes=(s[0], s[1])), points=101)


D_RANGES = [(-0.5, 0.6), (0.1, 0.3), (-0.65, -0.2), (0.7, 2.0), (-3.0, -0.9), (0.3, 1.5), (-2.0, 0.1),
            (-1.0, 1.0), (0.6584, 0.6585), (5.0, 30.0), (0.2, 0.2), (-1e-3, 1e-3)]


@pytest.mark.parametrize("random_slopes", [False, True])
def test_dtanh_lines_hold_in_40_digits_on_every_kind_of_range(random_slopes):
    """``1 - tanh^2``'s lines: concave within the inflection points, convex outside, across
    them, at one, saturated, and (random slopes in [-0.8, 0.8]) for slopes the bound does not pick."""
    pytest.importorskip("mpmath")
    from falsifiers.crown import _dtanh_lines
    l = torch.tensor([r[0] for r in D_RANGES] * 3, dtype=torch.float64)
    u = torch.tensor([r[1] for r in D_RANGES] * 3, dtype=torch.float64)
    slopes = None
    if random_slopes:
        s = (torch.rand(2, len(l), generator=GEN(10), dtype=torch.float64) * 2 - 1) * 0.8
        slopes = (s[0], s[1])
    _lines_hold(l, u, _dtanh_lines(l, u, slopes=slopes), points=101, fn="dtanh")


def test_tanh_lines_hold_in_40_digits_on_every_kind_of_range():
    pytest.importorskip("mpmath")
    l = torch.tensor([r[0] for r in RANGES], dtype=torch.float64)
    u = torch.tensor([r[1] for r in RANGES], dtype=torch.float64)
    s_lo, t_lo, s_up, t_up = _tanh_lines(l, u)
    _lines_hold(l, u, (s_lo, t_lo, s_up, t_up))
    # where tanh is convex or concave the lines differ in slope (chord and tangent), and on a
    # narrow range they are tight: a gap of order f'' w^2 / 8
    conc, conv = 1, 0  # (0.2, 2.5): the chord below, the tangent above; (-3, -0.5) the other way
    assert s_lo[conc] > s_up[conc] and s_lo[conv] < s_up[conv]
    narrow = 5  # width 1e-9
    z = 0.5 * (l[narrow] + u[narrow])
    gap = (s_up[narrow] - s_lo[narrow]) * z + t_up[narrow] - t_lo[narrow]  # rounding alone: ulps
    assert 0 <= float(gap) < 1e-13


# -- rounding: a linear chain's bound is attained, so an unrounded one fails half the time -----
def test_a_linear_chain_is_bounded_outward_against_exact_rationals():
    """One linear layer: the least value on a box is at a corner and is exact in rationals. The
    bound must be at or below it (at or above for the largest), and within 1e-12 of it; rounded
    to nearest, about half of these cases come out on the wrong side."""
    rng = np.random.default_rng(3)
    B, n = 400, 5
    w = rng.normal(0.0, 1.0, (1, n)) * 10.0 ** rng.integers(-3, 3, (1, n))
    b = rng.normal(0.0, 1.0, 1)
    lo = torch.tensor(rng.uniform(-2, 1, (B, n)))
    hi = lo + torch.tensor(rng.uniform(0, 2, (B, n)))
    out = chain_bounds(TanhChain((w,), (b,), False), Affine.variables(lo, hi))
    for i in range(B):
        least = Fraction(float(b[0])) + sum(min(Fraction(float(w[0, j])) * Fraction(float(lo[i, j])),
                                                Fraction(float(w[0, j])) * Fraction(float(hi[i, j]))) for j in range(n))
        most = Fraction(float(b[0])) + sum(max(Fraction(float(w[0, j])) * Fraction(float(lo[i, j])),
                                               Fraction(float(w[0, j])) * Fraction(float(hi[i, j]))) for j in range(n))
        assert Fraction(float(out.lo[i, 0])) <= least and Fraction(float(out.hi[i, 0])) >= most, i
        scale = abs(float(least)) + abs(float(most)) + 1.0
        assert float(least) - float(out.lo[i, 0]) < 1e-12 * scale and float(out.hi[i, 0]) - float(most) < 1e-12 * scale


# -- enclosure and tightness ---------------------------------------------------------------------
CHAINS = [((1, 8, 1), 0.3), ((2, 16, 16, 1), 0.05), ((2, 16, 16, 1), 1.5), ((4, 64, 64, 1), 0.2),
          ((3, 32, 32, 32, 2), 0.5), ((4, 128, 128, 1), 2.0)]


@pytest.mark.parametrize("sizes,half_width", CHAINS)
def test_chain_bounds_enclose_dense_samples(sizes, half_width):
    chain = _chain(sizes, seed=len(sizes) * 7 + sizes[1], scale=2.0)
    lo, hi = _boxes(64, sizes[0], half_width, GEN(4), spread=1.5)
    out = chain_bounds(chain, Affine.variables(lo, hi))
    n = sizes[0]
    corners = torch.cartesian_prod(*[torch.tensor([0.0, 1.0], dtype=torch.float64)] * n).reshape(-1, n)
    t = torch.cat([corners.expand(64, -1, -1), torch.rand(64, 2000, n, generator=GEN(5), dtype=torch.float64)], 1)
    y = _evaluate(chain, lo[:, None] + (hi - lo)[:, None] * t)  # (64, 2000, outputs)
    assert (y >= out.lo[:, None]).all() and (y <= out.hi[:, None]).all()


def test_the_state_through_coordinates_is_bounded_as_its_model():
    """A state given as an affine model of other coordinates (a whitened box: ``x = c + A d``),
    with a remainder, is bounded over the model's whole set."""
    chain = _chain((3, 24, 24, 1), seed=9, scale=2.0)
    gen = GEN(6)
    B = 32
    d_lo, d_hi = _boxes(B, 3, 0.3, gen)
    A = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    d = Affine.variables(d_lo, d_hi)
    x = AFFINE.linear(d, A.numpy())
    x.e = x.e + 1e-3  # a remainder the bound must cover too
    out = chain_bounds(chain, x)
    t = torch.rand(B, 3000, 3, generator=gen, dtype=torch.float64)
    pts = (d_lo[:, None] + (d_hi - d_lo)[:, None] * t) @ A.T
    pts = pts + (torch.rand(B, 3000, 3, generator=gen, dtype=torch.float64) * 2 - 1) * 1e-3
    y = _evaluate(chain, pts)
    assert (y >= out.lo[:, None]).all() and (y <= out.hi[:, None]).all()


def test_on_wide_boxes_the_backward_bound_of_a_wide_v_is_tighter_than_the_forward_one():
    torch.manual_seed(0)
    v = vnets.make("mlp", 4, width=64, depth=2).double()
    chain = tanh_chain(v)
    for half_width, factor in [(0.2, 1.5), (0.5, 2.0)]:
        lo, hi = _boxes(128, 4, half_width, GEN(7))
        lo, hi = torch.minimum(lo, hi - half_width), torch.maximum(hi, lo + half_width)
        crown = chain_value(chain, Affine.variables(lo, hi))
        affine = v.symbolic(Affine.variables(lo, hi), AFFINE).interval()
        assert torch.median((affine.hi - affine.lo) / (crown.hi - crown.lo)) > factor, half_width


def test_the_value_of_a_centred_chain_is_zero_at_the_origin_box():
    v = vnets.make("mlp", 2, width=16, depth=2).double()
    z = torch.zeros(1, 2, dtype=torch.float64)
    out = chain_value(tanh_chain(v), Affine.variables(z, z))
    assert out.lo[0] <= 0 <= out.hi[0] and out.hi[0] - out.lo[0] < 1e-13


def test_a_chain_bound_is_an_interval_of_the_boxes():
    chain = _chain((2, 8, 8, 3), seed=1)
    lo, hi = _boxes(10, 2, 0.1, GEN(8))
    out = chain_bounds(chain, Affine.variables(lo, hi))
    assert isinstance(out, Interval) and out.lo.shape == (10, 3) and (out.lo <= out.hi).all()


# -- V' = grad V . F -------------------------------------------------------------------------------
def _field(x, ops, M):
    """A smooth field of the state in the namespace ``ops``: ``M x + 0.3 sin(x)``."""
    lin = ops.linear(x, M) if ops is not None else x @ torch.as_tensor(M).T
    return lin + (AFFINE.sin(x) if ops is not None else torch.sin(x)) * 0.3


def _sampled_lie(chain, lo, hi, field, samples, seed):
    """``grad V . F`` of the chain at ``samples`` uniform points of each box, ``(B, samples)``;
    ``field(points)`` is ``F`` in torch."""
    B, n = lo.shape
    pts = lo[:, None] + (hi - lo)[:, None] * torch.rand(B, samples, n, generator=GEN(seed), dtype=torch.float64)
    pts = pts.reshape(-1, n).requires_grad_(True)
    (g,) = torch.autograd.grad(_evaluate(chain, pts).sum(), pts)
    return (g * field(pts.detach())).sum(-1).reshape(B, -1)


@pytest.mark.parametrize("sizes,half_width", [((2, 8, 1), 0.3), ((2, 16, 16, 1), 0.05), ((3, 32, 32, 1), 0.2),
                                              ((4, 64, 64, 1), 0.5), ((3, 16, 16, 16, 1), 0.1)])
def test_the_lie_derivative_bound_lies_above_dense_samples(sizes, half_width):
    from falsifiers.crown import chain_lie_upper
    n = sizes[0]
    chain = _chain(sizes, seed=sum(sizes), scale=2.0, last_bias=False)
    M = np.random.default_rng(n).normal(0, 1.0, (n, n)) - 2 * np.eye(n)
    lo, hi = _boxes(48, n, half_width, GEN(11), spread=1.5)
    X = Affine.variables(lo, hi)
    upper = chain_lie_upper(chain, X, _field(X, AFFINE, M))
    lie = _sampled_lie(chain, lo, hi, lambda p: _field(p, None, M), 1500, 12)
    assert (lie <= upper[:, None]).all()
    assert torch.isfinite(upper).all()
    # and not vacuous: within some sampled ranges of the sampled maximum on most boxes
    excess = (upper - lie.max(1).values) / (lie.max(1).values - lie.min(1).values)
    assert float(excess.median()) < 30.0


def test_the_lie_derivative_bound_of_steep_networks_lies_above_dense_samples():
    """Steep layers (weights 4 / sqrt(width)) on boxes of half-widths 0.01-0.1: wide tanh ranges
    in both hidden layers, where a line taken on the wrong side moves the bound by its gap."""
    from falsifiers.crown import chain_lie_upper
    for seed in range(8):
        chain = _chain((2, 8, 8, 1), seed=seed, scale=4.0, last_bias=False)
        M = np.random.default_rng(seed).normal(0, 1.0, (2, 2))
        for half_width in (0.01, 0.03, 0.1):
            lo, hi = _boxes(32, 2, half_width, GEN(seed))
            X = Affine.variables(lo, hi)
            upper = chain_lie_upper(chain, X, _field(X, AFFINE, M))
            lie = _sampled_lie(chain, lo, hi, lambda p: _field(p, None, M), 3000, seed + 1)
            assert (lie <= upper[:, None]).all(), (seed, half_width)


def test_on_boxes_away_from_the_origin_the_backward_lie_bound_of_a_wide_v_is_the_tighter():
    """Against the linear relaxation's ``grad V . F`` (jets of V, products bounded as one
    quadratic form): on boxes of half-width 0.1 at distance 1-2, the backward bound is the lower
    on most boxes (the measured case of ``benchmarks/README.md``)."""
    from falsifiers.affine import AFFINE_JET, dot
    from falsifiers.crown import chain_lie_upper
    from falsifiers.interval import Jet
    torch.manual_seed(1)
    v = vnets.make("mlp", 4, width=64, depth=2).double()
    chain = tanh_chain(v)
    M = np.random.default_rng(4).normal(0, 1.0, (4, 4)) - 2 * np.eye(4)
    d = torch.randn(128, 4, generator=GEN(13), dtype=torch.float64)
    c = d / d.norm(dim=1, keepdim=True) * (1 + torch.rand(128, 1, generator=GEN(14), dtype=torch.float64))
    lo, hi = c - 0.1, c + 0.1
    X = Affine.variables(lo, hi)
    F = _field(X, AFFINE, M)
    crown = chain_lie_upper(chain, X, F)
    J = v.symbolic(Jet.variables(X, order=1), AFFINE_JET)
    affine = dot([J.g[..., i] for i in range(4)], [F[..., i] for i in range(4)], box_qp=True).hi
    assert float((crown < affine).double().mean()) > 0.8


@pytest.mark.parametrize("hidden,field", [(0, "Mx"), (0, "x"), (1, "Mx")])
def test_a_linear_lie_derivative_is_bounded_outward_against_exact_rationals(hidden, field):
    """``V = w . x`` and ``F = M x`` or ``F = x`` (a model without remainder, so the bound's
    own rounding is all there is): with no hidden layer ``V'`` is linear, its largest value on a
    box is at a corner and exact in rationals, and the bound must be at or above it and within
    1e-12 of it. With one tanh layer, sampled values only."""
    from falsifiers.crown import chain_lie_upper
    rng = np.random.default_rng(5)
    n, B = 3, 300
    w = rng.normal(0, 1, (1, n)) * 10.0 ** rng.integers(-2, 3, (1, n))
    M = rng.normal(0, 1, (n, n)) if field == "Mx" else np.eye(n)
    chain = TanhChain((w,), (None,), False) if hidden == 0 else \
        TanhChain((rng.normal(0, 1, (4, n)), w[:, :1].repeat(4, 1)), (rng.normal(0, 1, 4), None), False)
    lo = torch.tensor(rng.uniform(-2, 1, (B, n)))
    hi = lo + torch.tensor(rng.uniform(0, 2, (B, n)))
    X = Affine.variables(lo, hi)
    upper = chain_lie_upper(chain, X, AFFINE.linear(X, M) if field == "Mx" else X)
    if hidden:  # a sampled check only: the exact extreme is not at a corner
        lie = _sampled_lie(chain, lo, hi, lambda p: p @ torch.as_tensor(M).T, 500, 15)
        assert (lie <= upper[:, None]).all()
        return
    q = [sum(Fraction(float(w[0, i])) * Fraction(float(M[i, j])) for i in range(n)) for j in range(n)]
    for b in range(B):
        most = sum(max(q[j] * Fraction(float(lo[b, j])), q[j] * Fraction(float(hi[b, j]))) for j in range(n))
        assert Fraction(float(upper[b])) >= most, b
        assert float(upper[b]) - float(most) < 1e-12 * (1.0 + sum(abs(float(v)) for v in q) * 3)


def test_the_output_tails_whose_derivative_is_bounded_are_read_exactly():
    from falsifiers.crown import tail_form
    one = (np.ones((1, 2)),)
    chain = lambda tail, w=one: TanhChain(w, (None,) * len(w), False, tail)
    assert tail_form(chain(())) == (1.0, 0.0, 1.0, False)
    assert tail_form(chain((("mul", 0.5), ("tanh",), ("mul", 0.5), ("add", 0.5)))) == (0.5, 0.0, 0.5, True)  # sigmoid
    assert tail_form(chain((("tanh",),))) == (1.0, 0.0, 1.0, True)
    assert tail_form(chain((("mul", 0.1), ("mul", 3.0), ("tanh",)))) is None  # 0.1 * 3 is no float
    assert tail_form(chain((), (np.ones((2, 2)),))) is None  # two outputs


@pytest.mark.parametrize("hidden", [0, 1, 2])
@pytest.mark.parametrize("last", [torch.nn.Sigmoid, torch.nn.Tanh])
def test_the_lie_derivative_bound_of_a_sigmoid_or_tanh_output_lies_above_dense_samples(last, hidden):
    """The published cart-pole V's form, tanh layers and a sigmoid output (and a tanh one): its
    ``V' = g'(y) y'`` bounded with the tail's derivative as one more product."""
    from falsifiers.crown import chain_lie_upper
    from nlc.external import vnet_from_torch
    torch.manual_seed(hidden)
    sizes = [3] + [12] * hidden + [1]
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers += [torch.nn.Linear(a, b)] + ([torch.nn.Tanh()] if i < len(sizes) - 2 else [])
    with torch.no_grad():
        layers[-1].weight.mul_(4.0)  # a steep output: the tail's slope varies over a box
    v = vnet_from_torch(torch.nn.Sequential(*layers, last()).double())
    chain = tanh_chain(v)
    M = np.random.default_rng(hidden).normal(0, 1.0, (3, 3))
    lo, hi = _boxes(40, 3, 0.15, GEN(16))
    X = Affine.variables(lo, hi)
    upper = chain_lie_upper(chain, X, _field(X, AFFINE, M))
    lie = _sampled_lie(chain, lo, hi, lambda p: _field(p, None, M), 2000, 17)
    assert torch.isfinite(upper).all() and (lie <= upper[:, None]).all()

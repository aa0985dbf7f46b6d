"""The linear relaxation (``falsifiers.affine``): every model is a pointwise enclosure.

For each operation and for every V back end and controller, at 10^4 sampled points per box:
``|f(x) - (c + a . (x - x0))| <= e`` (the affine bounds hold as functions, not only as a range)
and ``f(x)`` lies in the model's range (the intersection with the interval it carries).
"""
import math

import pytest
import torch

import nlc.vnets as vnets
import systems
from falsifiers.affine import AFFINE, AFFINE_JET, Affine, _frame, dot
from falsifiers.interval import Interval, Jet
from systems.expr import TORCH
from tests.networks import perturbed_networks


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _boxes(n, B=6, width=0.3, centre=0.0, seed=0):
    g = _gen(seed)
    c = centre + (torch.rand(B, n, generator=g, dtype=torch.float64) * 2 - 1)
    w = torch.rand(B, n, generator=g, dtype=torch.float64) * width + 1e-3
    return c - w, c + w


def _points(lo, hi, k=10_000, seed=1):
    g = _gen(seed)
    t = torch.rand(lo.shape[0], k, lo.shape[1], generator=g, dtype=torch.float64)
    if lo.shape[1] == 2:  # the corners too
        t[:, :4] = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
    return lo[:, None] + (hi - lo)[:, None] * t  # (B, k, n)


def _holds(model: Affine, values: torch.Tensor, lo, hi):
    """``values``: ``(B, k, *S)`` exact-ish function values at the points; the model ``(B, *S)``."""
    pts = _points(lo, hi)
    x0 = 0.5 * (lo + hi)
    d = pts - x0[:, None]  # (B, k, n)
    c = model.c.unsqueeze(1)
    n = lo.shape[-1]
    symbols = torch.zeros_like(model.e)
    if model.a is None:
        lin = c
    else:
        # the symbols' axes (after the state's) are unknown values in [-1, 1]: their slopes
        # count as remainder here, and the range check below holds them to the function
        symbols = model.a[..., n:].abs().sum(-1)
        a = model.a[..., :n].unsqueeze(1)  # (B, 1, *S, n)
        dd = d.reshape(d.shape[0], d.shape[1], *([1] * (a.dim() - 3)), d.shape[-1])
        lin = c + (a * dd).sum(-1)
    tol = 1e-12 * (1 + values.abs())
    assert ((values - lin).abs() <= (model.e + symbols).unsqueeze(1) + tol).all()
    assert ((values >= model.lo.unsqueeze(1) - tol) & (values <= model.hi.unsqueeze(1) + tol)).all()


UNARY = {
    "tanh": (lambda x: AFFINE.tanh(x), torch.tanh, 0.0),
    "exp": (lambda x: AFFINE.exp(x), torch.exp, 0.0),
    "sin": (lambda x: AFFINE.sin(x * 3.0), lambda x: torch.sin(x * 3.0), 0.0),
    "cos": (lambda x: AFFINE.cos(x * 3.0), lambda x: torch.cos(x * 3.0), 0.0),
    "softplus": (lambda x: AFFINE.softplus(x * 2.0), lambda x: torch.nn.functional.softplus(x * 2.0), 0.0),
    "sqrt": (lambda x: AFFINE.sqrt(x), torch.sqrt, 2.5),
    "reciprocal": (lambda x: AFFINE.reciprocal(x), torch.reciprocal, 2.5),
    "abs": (lambda x: AFFINE.abs(x), torch.abs, 0.0),
    "square": (lambda x: AFFINE.square(x), lambda x: x * x, 0.0),
}


@pytest.mark.parametrize("name", list(UNARY))
def test_unary_operations_enclose_their_function(name):
    op, ref, centre = UNARY[name]
    lo, hi = _boxes(2, centre=centre)
    X = Affine.variables(lo, hi)
    # a correlated argument: x1 - 0.5 x2 + 0.2 x1 x2
    z = X[..., 0] - X[..., 1] * 0.5 + X[..., 0] * X[..., 1] * 0.2
    pts = _points(lo, hi)
    zt = pts[..., 0] - pts[..., 1] * 0.5 + pts[..., 0] * pts[..., 1] * 0.2
    _holds(op(z), ref(zt), lo, hi)


#: the smooth unary functions whose remainder has Taylor's second-order form, with ``f''``
SMOOTH = {
    "tanh": (AFFINE.tanh, torch.tanh, lambda z: -2 * torch.tanh(z) * (1 - torch.tanh(z) ** 2)),
    "exp": (AFFINE.exp, torch.exp, torch.exp),
    "sin": (AFFINE.sin, torch.sin, lambda z: -torch.sin(z)),
    "cos": (AFFINE.cos, torch.cos, lambda z: -torch.cos(z)),
    "softplus": (AFFINE.softplus, torch.nn.functional.softplus,
                 lambda z: torch.sigmoid(z) * (1 - torch.sigmoid(z))),
    # tanh's derivative, which the jets of every tanh layer multiply by
    "dtanh": (AFFINE.dtanh, lambda z: 1 - torch.tanh(z) ** 2,
              lambda z: (1 - torch.tanh(z) ** 2) * (6 * torch.tanh(z) ** 2 - 2)),
}


@pytest.mark.parametrize("name", list(SMOOTH))
def test_unary_models_hold_as_functions_for_any_admissible_argument(name):
    """Random one-axis models ``z = c + a d + E`` (``|d| <= 1``, ``|E| <= e``) whose interval
    cuts off part of ``c +- (|a| + e)``, the centre ``c`` often outside it (the Taylor and
    mean-value forms then need derivatives on the segment from ``c``): at every admissible
    ``(d, E)`` of a grid, ``f(z)`` lies within the output's remainder of its line and in its
    range."""
    op, ref, _ = SMOOTH[name]
    g = _gen(3)
    N = 4000
    c = torch.randn(N, generator=g, dtype=torch.float64) * 2
    a = torch.randn(N, generator=g, dtype=torch.float64) * torch.rand(N, generator=g, dtype=torch.float64)
    e = torch.rand(N, generator=g, dtype=torch.float64) ** 2
    r = a.abs() + e
    u = torch.rand(2, N, generator=g, dtype=torch.float64).sort(0).values
    lo, hi = c - r + 2 * r * u[0], c - r + 2 * r * u[1]
    z = Affine(c, a[:, None], e, torch.ones(N, 1, dtype=torch.float64), Interval(lo, hi))
    y = op(z)
    d = torch.linspace(-1, 1, 41, dtype=torch.float64)[None, :, None]
    E = torch.linspace(-1, 1, 41, dtype=torch.float64)[None, None, :] * e[:, None, None]
    zt = c[:, None, None] + a[:, None, None] * d + E
    ok = (zt >= lo[:, None, None]) & (zt <= hi[:, None, None])
    v = ref(zt)
    slope = torch.zeros(N, dtype=torch.float64) if y.a is None else y.a[:, 0]
    line = y.c[:, None, None] + slope[:, None, None] * d
    tol = 1e-12 * (1 + v.abs())
    assert int(ok.sum()) > N * 100  # the grid meets the models
    assert (((v - line).abs() <= y.e[:, None, None] + tol) | ~ok).all()
    assert (((v >= y.lo[:, None, None] - tol) & (v <= y.hi[:, None, None] + tol)) | ~ok).all()


@pytest.mark.parametrize("name", list(SMOOTH))
def test_taylor_remainder_is_about_a_quarter_of_the_mean_value_one(name):
    """On a narrow argument where ``f''`` keeps its sign, the second-order remainder is
    ``|f''| rho^2 / 4`` against the mean-value form's ``|f''| rho^2``: the output's remainder
    beyond the centre's rounding is at most a third of what the mean-value form alone gives."""
    op, _, f2 = SMOOTH[name]
    centre = {"tanh": 1.0, "exp": 0.3, "sin": 1.2, "cos": 0.4, "softplus": 0.5, "dtanh": 1.0}[name]
    lo = torch.full((1, 1), centre - 1e-3, dtype=torch.float64)
    hi = torch.full((1, 1), centre + 1e-3, dtype=torch.float64)
    x = Affine.variables(lo, hi)[..., 0]
    assert float(f2(torch.tensor(centre, dtype=torch.float64)).abs()) > 0.1  # away from f'' = 0
    y = op(x)
    rho = 1e-3
    taylor = float(f2(torch.tensor(centre, dtype=torch.float64)).abs()) * rho ** 2 / 4
    assert float(y.e) <= 1.3 * taylor  # the mean-value form would give 4x that
    assert float(y.e) >= 0.9 * taylor  # and not less than the true half-band, roughly


def _random_ranges(g, N: int):
    """``(z, c)``: ``N`` random ranges (half-widths up to 4) and a centre value in each, for the
    remainders' high-precision tests."""
    mid = torch.randn(N, generator=g, dtype=torch.float64) * 2
    rad = torch.rand(N, generator=g, dtype=torch.float64) ** 2 * 4
    c = mid + rad * (2 * torch.rand(N, generator=g, dtype=torch.float64) - 1)
    return Interval(mid - rad, mid + rad), c


@pytest.mark.parametrize("centre,radius", [(0.0, 3.0), (0.7, 2.0), (-1.5, 4.0), (2.0, 0.5), (0.3, 8.0),
                                            (-0.2, 1.2), (5.0, 3.0), (1e-3, 0.02)])
def test_tanh_on_a_wide_range_keeps_exactly_its_distance_to_its_line(centre, radius):
    """The remainder of tanh's line is enclosed from its values at the range's ends and at its
    stationary points (``falsifiers.affine._tanh_remainder``): at 200,001 points of the range
    the largest distance of tanh from the model's line is within the model's remainder (sound)
    and the remainder is no more than 1% above it (tight: the mean-value and Taylor forms alone
    gave 1.0-3.0x it on these ranges, where the interval ``[-1, 1]`` did not win). Leaving out
    a stationary point, its mirror image or an end breaks the first assertion on some range."""
    lo = torch.tensor([[centre - radius]], dtype=torch.float64)
    hi = torch.tensor([[centre + radius]], dtype=torch.float64)
    y = AFFINE.tanh(Affine.variables(lo, hi)[..., 0])
    v = torch.linspace(centre - radius, centre + radius, 200_001, dtype=torch.float64)
    slope = 0.0 if y.a is None else float(y.a[0, 0])
    dist = float((torch.tanh(v) - (float(y.c[0]) + slope * (v - centre))).abs().max())
    assert dist <= float(y.e[0]) + 1e-15
    assert float(y.e[0]) <= 1.01 * dist + 1e-12


def test_tanh_remainder_encloses_its_exact_extremes_in_high_precision():
    """``_tanh_remainder`` against the remainder's extremes computed in 40 digits (mpmath) at the
    ends of the range and at its stationary points ``+-atanh(sqrt(1 - alpha))``, for random
    ranges, centres and slopes (tangents, chords, 0 and 1 among them): every trusted enclosure
    holds the exact least and greatest value and is within 1e-12 of them. Subtracting the
    wrong end of ``tanh(c)``'s enclosure fails it; dropping one of the other outward roundings
    alone (of a product, of tanh's widening) does not, since the roundings after it cover an
    ulp or two here, so those rest on the construction, not on this test."""
    import mpmath  # sympy's own dependency, and sympy is one of the project's

    from falsifiers.affine import _tanh_remainder
    from falsifiers.interval import INTERVAL
    mpmath.mp.dps = 40
    g = _gen(11)
    N = 1500
    z, c = _random_ranges(g, N)
    t_c = INTERVAL.tanh(Interval(c, c))
    alpha = torch.rand(N, generator=g, dtype=torch.float64)
    alpha[::5] = 1.0 - torch.tanh(c[::5]) ** 2
    alpha[1::7], alpha[2::11] = 0.0, 1.0
    R, ok = _tanh_remainder(z, c, t_c, alpha)
    assert int(ok.sum()) > 0.95 * N
    for i in ok.nonzero().flatten().tolist():
        a, ci = mpmath.mpf(float(alpha[i])), mpmath.mpf(float(c[i]))
        pts = [mpmath.mpf(float(z.lo[i])), mpmath.mpf(float(z.hi[i]))]
        if 0 < a <= 1:
            q = mpmath.atanh(mpmath.sqrt(1 - a))
            pts += [p for p in (q, -q) if pts[0] <= p <= pts[1]]
        vals = [mpmath.tanh(p) - mpmath.tanh(ci) - a * (p - ci) for p in pts]
        low, high = min(vals), max(vals)
        assert mpmath.mpf(float(R.lo[i])) <= low and high <= mpmath.mpf(float(R.hi[i])), i
        assert float(low) - float(R.lo[i]) <= 1e-12 and float(R.hi[i]) - float(high) <= 1e-12, i


@pytest.mark.parametrize("centre,radius", [(0.66, 0.15), (-0.7, 0.12), (0.5, 0.4), (-0.2, 1.2), (2.0, 0.5),
                                            (0.0, 3.0), (5.0, 3.0), (1e-3, 0.02), (-0.9, 0.3)])
def test_dtanh_on_a_wide_range_keeps_exactly_its_distance_to_its_line(centre, radius):
    """``1 - tanh^2``'s remainder is enclosed from its values at the range's ends and at its
    stationary points, the roots of a cubic (``falsifiers.affine._dtanh_remainder``): at 200,001
    points of the range the largest distance of the function from the model's line is within the
    model's remainder (sound) and the remainder is no more than 1% above it (tight). The
    mean-value and Taylor forms alone gave 3.2x, 2.9x and 2.3x it on the first three ranges,
    which lie across the sign change of ``f''`` at ``tanh = -+1/sqrt(3)``; leaving out a
    stationary point or an end breaks the first assertion on some range. (The exact remainder
    is taken where a range is wider than ``_DTANH_EXACT_WIDTH``; the narrow range here, of
    width 0.04, has Taylor's form, which is tight there too.)"""
    lo = torch.tensor([[centre - radius]], dtype=torch.float64)
    hi = torch.tensor([[centre + radius]], dtype=torch.float64)
    y = AFFINE.dtanh(Affine.variables(lo, hi)[..., 0])
    v = torch.linspace(centre - radius, centre + radius, 200_001, dtype=torch.float64)
    slope = 0.0 if y.a is None else float(y.a[0, 0])
    f = 1.0 - torch.tanh(v) ** 2
    dist = float((f - (float(y.c[0]) + slope * (v - centre))).abs().max())
    assert dist <= float(y.e[0]) + 1e-15
    assert float(y.e[0]) <= 1.01 * dist + 1e-12


def test_dtanh_remainder_encloses_its_exact_extremes_in_high_precision():
    """``_dtanh_remainder`` against the remainder's extremes computed in 40 digits (mpmath) at
    the ends of the range and at its stationary points ``atanh(t)`` for the roots ``t`` of ``2 t^3
    - 2 t - beta`` in ``(-1, 1)`` (mpmath's polynomial roots), for random ranges, centres and
    slopes (tangents, 0 and random ones up to 0.8, some beyond ``4 / sqrt(27)``, where no real
    stationary point is left): every trusted enclosure holds the exact least and greatest
    value and is within 1e-11 of them, and nearly every entry is trusted. Where two roots merge
    (``|beta|`` near ``4 / sqrt(27)``) the brackets widen, which is the slack allowed."""
    import mpmath

    from falsifiers.affine import _dtanh_remainder
    from falsifiers.interval import INTERVAL
    mpmath.mp.dps = 40
    g = _gen(12)
    N = 1500
    z, c = _random_ranges(g, N)
    t_c = INTERVAL.tanh(Interval(c, c))
    f_c = 1.0 - INTERVAL.square(t_c)
    beta = -2.0 * t_c.mid() * f_c.mid()
    beta[1::3] = (2 * torch.rand(N, generator=g, dtype=torch.float64)[1::3] - 1) * 0.8
    beta[2::13] = 0.0
    R, ok = _dtanh_remainder(z, c, f_c, beta)
    assert int(ok.sum()) > 0.95 * N
    f = lambda v: 1 - mpmath.tanh(v) ** 2
    for i in ok.nonzero().flatten().tolist():
        b, ci = mpmath.mpf(float(beta[i])), mpmath.mpf(float(c[i]))
        pts = [mpmath.mpf(float(z.lo[i])), mpmath.mpf(float(z.hi[i]))]
        for r in mpmath.polyroots([2, 0, -2, -b], maxsteps=200, extraprec=200):
            if abs(mpmath.im(r)) < mpmath.mpf(10) ** -30 and -1 < mpmath.re(r) < 1:
                p = mpmath.atanh(mpmath.re(r))
                pts += [p] if pts[0] <= p <= pts[1] else []
        vals = [f(p) - f(ci) - b * (p - ci) for p in pts]
        low, high = min(vals), max(vals)
        assert mpmath.mpf(float(R.lo[i])) <= low and high <= mpmath.mpf(float(R.hi[i])), i
        assert float(low) - float(R.lo[i]) <= 1e-11 and float(R.hi[i]) - float(high) <= 1e-11, i


def test_products_sums_linear_where_and_clamp_enclose():
    lo, hi = _boxes(2, width=0.5)
    X = Affine.variables(lo, hi)
    pts = _points(lo, hi)
    x1, x2 = pts[..., 0], pts[..., 1]
    _holds(X[..., 0] * X[..., 1] - X[..., 1] / 3.0, x1 * x2 - x2 / 3.0, lo, hi)
    # correlated factors: the slopes' product has a diagonal of both signs
    _holds((X[..., 0] + X[..., 1] * 0.5) * (X[..., 0] * 2.0 - X[..., 1] + 0.3),
           (x1 + 0.5 * x2) * (2 * x1 - x2 + 0.3), lo, hi)
    W, b = [[1.5, -2.0], [0.25, 0.75], [-1.0, 0.1]], [0.3, -0.2, 0.0]
    _holds(AFFINE.linear(X, W, b), TORCH.linear(pts, torch.tensor(W, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)), lo, hi)
    _holds(AFFINE.sum(AFFINE.square(X)), (pts * pts).sum(-1), lo, hi)
    # a continuous switch (the branches agree at x1 = 0.2)
    w = AFFINE.where(AFFINE.lt(X[..., 0], 0.2), X[..., 0] * 2.0 - 0.2, X[..., 0] * X[..., 0] + 0.16)
    _holds(w, torch.where(x1 < 0.2, 2 * x1 - 0.2, x1 * x1 + 0.16), lo, hi)
    _holds(AFFINE.clamp(X[..., 1] * 3.0, -0.5, 0.4), torch.clamp(3 * x2, -0.5, 0.4), lo, hi)
    _holds(AFFINE.take(AFFINE.cat([X, AFFINE.stack([X[..., 0] * X[..., 1], 1.0])]), [3, 2, 0]),
           torch.stack([torch.ones_like(x1), x1 * x2, x1], -1), lo, hi)


def test_the_argument_that_is_not_correlated_is_not_made_so():
    """A product of the two state axes: the relaxation's range is the exact hull at most."""
    lo = torch.tensor([[-1.0, -1.0]], dtype=torch.float64)
    hi = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    X = Affine.variables(lo, hi)
    p = X[..., 0] * X[..., 1]
    assert float(p.lo) >= -1.0 - 1e-12 and float(p.hi) <= 1.0 + 1e-12
    sq = AFFINE.square(X[..., 0])
    assert float(sq.lo) >= -1e-300 and float(sq.hi) <= 1.0 + 1e-12  # [0, 1], the interval's lower end


def test_rounding_is_outward_for_an_exact_rational_case():
    # (x + 0.1)^2 on [0.2, 0.2]: the float result is not exact; the model must contain 0.09
    lo = hi = torch.tensor([[0.2]], dtype=torch.float64)
    X = Affine.variables(lo, hi)
    y = AFFINE.square(X[..., 0] + 0.1)
    from fractions import Fraction
    exact = (Fraction(0.2) + Fraction(0.1)) ** 2
    assert Fraction(float(y.lo)) <= exact <= Fraction(float(y.hi))
    assert float(y.lo) < float(y.hi)


def test_rounding_is_outward_for_an_exact_rational_product():
    # (x + 0.1)(3x - 0.7) on a box of half-width 2^-30 about 0.2: the corners' exact values
    # lie in the model's range although every float operation rounds
    from fractions import Fraction
    w = 2.0 ** -30
    lo = torch.tensor([[0.2 - w]], dtype=torch.float64)
    hi = torch.tensor([[0.2 + w]], dtype=torch.float64)
    X = Affine.variables(lo, hi)[..., 0]
    y = (X + 0.1) * (X * 3.0 - 0.7)
    for x in (float(lo), float(hi), 0.2):
        exact = (Fraction(x) + Fraction(0.1)) * (3 * Fraction(x) - Fraction(0.7))
        assert Fraction(float(y.lo)) <= exact <= Fraction(float(y.hi))


@pytest.mark.parametrize("symbols", [0, 5, 31, 32, 80])
@pytest.mark.parametrize("shape", [(), (7,), (3, 4)])
def test_lin_is_the_exact_weighted_1_norm_rounded_up(symbols, shape):
    """``_lin(a, h) = sum_j |a_j| w_j`` (the state's half-widths, then 1 for each symbol) is
    at or above its exact rational value and within a few ulps of it, on both of its paths
    (one matrix-vector product; the state's part and the symbols' 1-norm from 32 symbols on),
    with magnitudes spread over 40 orders so that float sums round."""
    from fractions import Fraction
    from falsifiers.affine import _lin
    n, B = 3, 4
    g = _gen(symbols)
    a = torch.randn(B, *shape, n + symbols, generator=g, dtype=torch.float64)
    a = a * 10.0 ** torch.randint(-20, 20, a.shape, generator=g).double()
    h = torch.rand(B, n, generator=g, dtype=torch.float64) + 0.1
    out = _lin(a, h)
    assert out.shape == (B, *shape)
    flat_a, flat = a.reshape(B, -1, n + symbols), out.reshape(B, -1)
    for b in range(B):
        w = [Fraction(float(x)) for x in h[b]] + [Fraction(1)] * symbols
        for k in range(flat_a.shape[1]):
            exact = sum(abs(Fraction(float(x))) * wj for x, wj in zip(flat_a[b, k], w))
            assert Fraction(float(flat[b, k])) >= exact
            assert float(flat[b, k]) <= float(exact) * (1 + 1e-13) + 1e-290


@pytest.mark.parametrize("order", ["tracked_first", "tracked_second"])
def test_a_product_of_models_with_different_symbols_is_the_padded_formula(order):
    """``(c1 + a1 . d)(c2 + a2 . d)`` keeps ``c1 a2 + c2 a1`` with the model of fewer axes
    taken as 0 on the others, whichever side has more, also where one side broadcasts (one
    entry a box against a vector); and the product encloses the function at samples."""
    lo, hi = _boxes(2, B=5, width=0.4, seed=7)
    X = Affine.variables(lo, hi)
    (t,) = Affine.track([AFFINE.tanh(X * 2.0)])  # (5, 2), more axes
    u = AFFINE.sin(X[..., 0]) + 0.3  # (5,), the state's axes only
    uu = u.unsqueeze(-1)
    x, y = (t, uu) if order == "tracked_first" else (uu, t)
    p = x * y
    m = t.a.shape[-1]
    pad = lambda z: torch.cat([z.a, torch.zeros(*z.a.shape[:-1], m - z.a.shape[-1], dtype=torch.float64)], -1)
    ref = x.c.unsqueeze(-1) * pad(y) + y.c.unsqueeze(-1) * pad(x)
    assert p.a.shape == (5, 2, m)
    assert torch.allclose(p.a, ref, rtol=1e-15, atol=1e-300)
    pts = _points(lo, hi)
    f = torch.tanh(2 * pts) * (torch.sin(pts[..., :1]) + 0.3)
    _holds(p, f, lo, hi)


@pytest.mark.parametrize("axis", [-1, -2, 0 + 1])
def test_a_linear_map_along_any_value_axis_maps_the_slopes(axis):
    """``linear_along`` on a jet-shaped model ``(B, 4, 3)`` along either value axis: the
    slopes are ``W`` applied along that axis (against an explicit einsum), contiguous, and the
    result encloses the function at samples."""
    lo, hi = _boxes(3, B=4, width=0.3, seed=8)
    X = Affine.variables(lo, hi)
    (t,) = Affine.track([AFFINE.tanh(X.unsqueeze(1) * torch.tensor([[1.0], [2.0], [-1.5], [0.5]],
                                                                    dtype=torch.float64))])  # (4, 4, 3)
    g = _gen(9)
    k = t.shape[axis]
    W = torch.randn(5, k, generator=g, dtype=torch.float64)
    b = torch.randn(5, generator=g, dtype=torch.float64)
    y = t.linear_along(W, b, axis)
    ad = axis % 3
    ref = torch.movedim(torch.movedim(t.a, ad, -1) @ W.T, -1, ad)
    assert torch.allclose(y.a, ref, rtol=1e-14, atol=1e-300) and y.a.is_contiguous()
    pts = _points(lo, hi)
    scale = torch.tensor([1.0, 2.0, -1.5, 0.5], dtype=torch.float64)
    f = torch.tanh(pts[:, :, None, :] * scale[:, None])  # (B, k, 4, 3)
    f = torch.movedim(torch.movedim(f, ad + 1, -1) @ W.T + b, -1, ad + 1)
    _holds(y, f, lo, hi)


def _networks():
    for name in vnets.names():
        for cname in ("mlp", "lqr_mlp", "linear"):
            yield name, cname


@pytest.mark.parametrize("vname,cname", list(_networks()))
def test_networks_and_closed_loop_models_enclose_dense_samples(vname, cname):
    """V, grad V (first-order jets over models), u and F = f(x, u(x)) for every V back end, at
    10^4 points per box, on the saturating paper_appendix with perturbed weights."""
    torch.manual_seed(3)
    sys_, v, u = perturbed_networks(vname, cname, scale=0.3, seed=2)
    lo, hi = _boxes(2, B=4, width=0.2, seed=5)
    X = Affine.variables(lo, hi)
    pts = _points(lo, hi).reshape(-1, 2).requires_grad_(True)
    Vt = v(pts)
    (gt,) = torch.autograd.grad(Vt.sum(), pts)
    with torch.no_grad():
        ut = u(pts)
        Ft = sys_.f(pts, ut)
    B = lo.shape[0]
    J = v.symbolic(Jet.variables(X, order=1), AFFINE_JET)
    _holds(v.symbolic(X, AFFINE), Vt.detach().reshape(B, -1), lo, hi)
    _holds(J.v, Vt.detach().reshape(B, -1), lo, hi)
    _holds(J.g, gt.reshape(B, -1, 2), lo, hi)
    U = u.symbolic(X, AFFINE)
    _holds(U, ut.reshape(B, -1, ut.shape[-1]), lo, hi)
    F = sys_.f_vector(X, U, AFFINE)
    _holds(F, Ft.reshape(B, -1, 2), lo, hi)
    vdot = dot([J.g[..., i] for i in range(2)], [F[..., i] for i in range(2)])  # the verifier's V'
    _holds(vdot, (gt * Ft).sum(-1).reshape(B, -1), lo, hi)


def _products_summed(xs, ys):
    total = xs[0] * ys[0]
    for x, y in zip(xs[1:], ys[1:]):
        total = total + x * y
    return total


@pytest.mark.parametrize("seed", range(4))
def test_dot_encloses_and_is_never_looser_than_the_products_summed(seed):
    """Random correlated 4-D factors: the joint quadratic bound is an enclosure pointwise and
    its remainder is at most the summed products' (up to rounding)."""
    g = _gen(seed)
    W = torch.randn(4, 4, generator=g, dtype=torch.float64)
    lo, hi = _boxes(4, B=8, width=0.4, seed=seed)
    X = Affine.variables(lo, hi)
    xs = [X[..., i] for i in range(4)]
    left = [sum(W[i, j] * xs[j] for j in range(4)) + 0.3 * AFFINE.sin(xs[i]) for i in range(4)]
    right = [AFFINE.tanh(sum(-W[j, i] * xs[j] for j in range(4))) for i in range(4)]
    d = dot(left, right)
    pts = _points(lo, hi)
    ref = ((pts @ W.T + 0.3 * torch.sin(pts)) * torch.tanh(-(pts @ W))).sum(-1)
    _holds(d, ref, lo, hi)
    assert (d.e <= _products_summed(left, right).e * (1 + 1e-9) + 1e-15).all()


def test_dot_keeps_the_cancellation_of_a_quadratic_lyapunov_derivative():
    """grad V . F for the cart-pole under LQR with V = x^T P x (P A + A^T P = -I): on a box
    away from 0 the joint bound proves V' < 0 where the products summed cannot."""
    import numpy as np
    import scipy.linalg as sl
    import nlc.controllers as controllers
    cp = systems.make("cartpole")
    A, B = cp.linearize()
    K = B.T @ sl.solve_continuous_are(A, B, np.eye(4), np.eye(1))
    P = sl.solve_continuous_lyapunov((A - B @ K).T, -np.eye(4))
    u = controllers.make("linear", cp, K=K.tolist()).double()
    v = vnets.make("quadratic", 4, P=P.tolist()).double()
    c = torch.tensor([[0.05, 0.02, -0.03, 0.04]], dtype=torch.float64)
    lo, hi = c - 0.002, c + 0.002
    X = Affine.variables(lo, hi)
    J = v.symbolic(Jet.variables(X, order=1), AFFINE_JET)
    F = cp.f_vector(X, u.symbolic(X, AFFINE), AFFINE)
    gs, fs = [J.g[..., i] for i in range(4)], [F[..., i] for i in range(4)]
    joint, summed = dot(gs, fs), _products_summed(gs, fs)
    pts = _points(lo, hi).reshape(-1, 4).requires_grad_(True)
    (gv,) = torch.autograd.grad(v(pts).sum(), pts)
    with torch.no_grad():
        ref = (gv * cp.f(pts, u(pts))).sum(-1).reshape(1, -1)
    _holds(joint, ref, lo, hi)
    assert float(ref.max()) < 0 and float(joint.hi) < 0 < float(summed.hi)


@pytest.mark.parametrize("box,top,bottom", [
    # the parabola's vertex outside the box on the first axis, inside on neither
    (((0.5, -0.5), (1.5, 0.5)), -0.25, -2.5),
    # inside on the first axis (x crosses 0), outside on the second
    (((-0.5, 0.5), (1.5, 1.5)), -0.25, -4.5),
])
def test_dot_bounds_each_axis_slope_and_diagonal_together(box, top, bottom):
    """``-(x^2 + y^2)`` as ``dot([x, y], [-x, -y])``: its maximum over a box is minus the squared
    distance of the box to 0, which the joint bound of each axis's slope and diagonal term gets
    exactly (the slopes' and the form's bounds summed give 0 and 0.75); the lower end is the
    concave side's, ``c - radius``."""
    lo = torch.tensor([box[0]], dtype=torch.float64)
    hi = torch.tensor([box[1]], dtype=torch.float64)
    X = Affine.variables(lo, hi)
    q = dot([X[..., 0], X[..., 1]], [-X[..., 0], -X[..., 1]])
    assert abs(float(q.hi) - top) < 1e-12
    assert abs(float(q.lo) - bottom) < 1e-12
    pts = _points(lo, hi)
    _holds(q, -(pts * pts).sum(-1), lo, hi)
    # the convex side the same: x^2 + y^2 from below
    p = dot([X[..., 0], X[..., 1]], [X[..., 0], X[..., 1]])
    assert abs(float(p.lo) + top) < 1e-12 and abs(float(p.hi) + bottom) < 1e-12


def test_unbounded_arguments_give_unbounded_not_wrong_models():
    lo = torch.tensor([[-40.0, -1.0]], dtype=torch.float64)
    hi = torch.tensor([[800.0, 1.0]], dtype=torch.float64)
    X = Affine.variables(lo, hi)
    y = AFFINE.exp(AFFINE.exp(X[..., 0]))  # overflows
    assert float(y.hi) == math.inf and float(y.lo) <= math.exp(math.exp(-40.0))
    z = AFFINE.abs(y - y)
    assert float(z.lo) <= 0.0


def test_a_model_that_knows_nothing_says_so_and_its_interval_fills_in():
    """``inf - inf`` in a model's centre is NaN: its bounds are then the carried interval's, or
    the infinities where it carries none, never NaN and never a finite number in place of an
    infinity (nan_to keeps them)."""
    from falsifiers.interval import Interval, nan_to
    x = torch.tensor([math.nan, math.inf, -math.inf, 2.0], dtype=torch.float64)
    assert nan_to(x, -math.inf).tolist() == [-math.inf, math.inf, -math.inf, 2.0]
    assert nan_to(x, 0.0).tolist() == [0.0, math.inf, -math.inf, 2.0]
    c = torch.tensor([math.inf, 1.0], dtype=torch.float64) - torch.tensor([math.inf, 0.0], dtype=torch.float64)
    e = torch.tensor([0.0, 0.5], dtype=torch.float64)
    bare = Affine(c, None, e, None)
    assert bare.lo.tolist()[0] == -math.inf and bare.hi.tolist()[0] == math.inf
    assert 0.5 > bare.lo.tolist()[1] > 0.49 and 1.5 < bare.hi.tolist()[1] < 1.51
    iv = Interval(torch.tensor([-3.0, 0.9], dtype=torch.float64), torch.tensor([4.0, math.nan], dtype=torch.float64))
    known = Affine(c, None, e, None, iv)
    assert known.lo.tolist() == [-3.0, 0.9] and known.hi.tolist()[0] == 4.0
    assert known.hi.tolist()[1] == bare.hi.tolist()[1]  # a NaN in the interval bounds nothing


def test_sensitivity_counts_the_quadratic_form_of_a_product():
    """``40 x0^2 + 0.001 x1`` on a box centred at 0 with half-widths (0.1, 1): the slopes at the
    centre see only x1 (0.001 of a slope), the form sees x0 (40 h0^2 = 0.4 of the bound). The
    estimate splits x0, and each share is the closed form of Affine.sensitivity's docstring."""
    X = Affine.variables(torch.tensor([[-0.1, -1.0]], dtype=torch.float64),
                         torch.tensor([[0.1, 1.0]], dtype=torch.float64))
    x0, x1 = X[..., 0], X[..., 1]
    y = dot([x0 * 40.0, x1], [x0, x1 * 0.0 + 0.001])
    sens = y.sensitivity()[0]
    assert float(sens[0]) == pytest.approx(0.75 * 40 * 0.01, rel=1e-9)
    assert float(sens[1]) == pytest.approx(0.5 * 0.001 * 1.0, rel=1e-9)
    assert int(sens.argmax()) == 0
    assert float(y.hi) >= 0.4 + 0.001 and float(y.lo) <= -0.001  # the bound itself is unchanged
    # the off-diagonal term 2 x0 x1 is shared: half of |M01 + M10| h0 h1 to each axis
    z = dot([x0], [x1 * 2.0]).sensitivity()[0]
    assert z.tolist() == pytest.approx([0.5 * 2 * 0.1 * 1.0] * 2, rel=1e-9)


def test_a_tracked_remainder_cancels_with_itself_and_not_with_another():
    """``track`` makes each entry's remainder a symbol: the model minus itself is exactly 0,
    while two separately tracked copies are independent (their difference keeps both
    remainders: treating them as one symbol would be unsound)."""
    lo, hi = _boxes(2, B=5, width=0.4, seed=3)
    X = Affine.variables(lo, hi)
    t = AFFINE.tanh(X * 2.0)  # a remainder from the linearisation
    assert float(t.e.min()) > 0
    (one,) = Affine.track([t])
    zero = one - one
    assert float((zero.hi - zero.lo).max()) < 1e-12
    (other,) = Affine.track([t])
    diff = one - other
    assert (diff.radius() >= 2 * t.e * (1 - 1e-12)).all()
    # untracked, the model minus itself keeps twice its remainder
    assert ((t - t).radius() >= 2 * t.e * (1 - 1e-12)).all()
    pts = _points(lo, hi)
    _holds(AFFINE.sin(one) * one + 0.5 * other, torch.sin(torch.tanh(2 * pts)) * torch.tanh(2 * pts)
           + 0.5 * torch.tanh(2 * pts), lo, hi)


def test_tracking_gives_an_axis_only_to_entries_with_a_remainder():
    """An entry exact on every box (a coupling layer's kept half) gets no symbol: the frame
    grows by the entries with a remainder somewhere in the batch, their coefficients are
    their remainders, the exact entry keeps its slopes, and the enclosure is the same (it
    still cancels with itself, and is still sound at samples). A remainder on one box only
    still gets its axis (0 on the other boxes)."""
    lo, hi = _boxes(2, B=6, width=0.4, seed=5)
    X = Affine.variables(lo, hi)
    exact = X[..., :1] * 3.0 + 1.0
    assert float(exact.e.max()) < 1e-14 and float(exact.e.max()) > 0  # rounding only...
    exact = Affine(exact.c, exact.a, torch.zeros_like(exact.e), exact.h, exact.iv)  # ...made exact
    curved = AFFINE.tanh(X[..., 1:] * 2.0)
    e = curved.e.clone()
    e[1:] = 0.0  # a remainder on the first box only
    curved = Affine(curved.c, curved.a, e, curved.h, curved.iv)
    both = Affine.cat_along([exact, curved], -1)
    n0 = _frame(both.h).size
    (t,) = Affine.track([both])
    assert _frame(both.h).size == n0 + 1  # one axis, for the entry with a remainder
    assert t.a.shape[-1] == n0 + 1
    assert torch.equal(t.a[:, 0, n0], torch.zeros(6, dtype=torch.float64))  # the exact entry
    assert torch.equal(t.a[:, 1, n0], e[:, 0])
    assert torch.equal(t.a[:, :, :n0], both.a)
    assert float(t.e.abs().max()) == 0.0
    assert float(((t - t).hi - (t - t).lo).max()) < 1e-12
    assert torch.allclose(t.radius(), both.radius(), rtol=1e-12, atol=0)
    (none,) = Affine.track([exact])  # nothing to track: the model as it was, no new axis
    assert none is exact and _frame(both.h).size == n0 + 1
    # (the remainder zeroed above is not sound for tanh; the true one on every box is)
    (sound,) = Affine.track([Affine.cat_along([exact, AFFINE.tanh(X[..., 1:] * 2.0)], -1)])
    assert _frame(both.h).size == n0 + 2
    pts = _points(lo, hi)
    _holds(AFFINE.sin(sound) * sound, torch.sin(torch.cat([3 * pts[..., :1] + 1, torch.tanh(2 * pts[..., 1:])], -1))
           * torch.cat([3 * pts[..., :1] + 1, torch.tanh(2 * pts[..., 1:])], -1), lo, hi)


def test_symbols_of_two_batches_cannot_be_combined():
    lo, hi = _boxes(2, B=3, seed=4)
    a = AFFINE.track(AFFINE.tanh(Affine.variables(lo, hi)))
    b = AFFINE.track(AFFINE.tanh(Affine.variables(lo, hi)))
    with pytest.raises(ValueError, match="two batches"):
        a + b
    with pytest.raises(ValueError, match="two batches"):
        dot([a[..., 0]], [b[..., 1]])


def test_tracking_polarnet_layers_tightens_a_4_state_lyapunov_derivative():
    """The committed 4-state cart-pole certificate's networks, on whitened boxes of half-width
    0.01 at |z| = 0.3: with each coupling layer's remainder tracked, the bound of V' is 2.7x
    the sampled range of V' (median; 7.0x untracked) and proves V' < 0 on 30 of 32 boxes (15
    untracked); the enclosure holds at the samples. (Before the Taylor remainders and tanh's
    derivative as one function: 4.8x and 23 tracked, 20.9x and 2 untracked.)"""
    import copy

    from falsifiers.base import Condition, Problem, Region
    from falsifiers.verify import _affine_violation
    from falsifiers.coords import Coordinates
    from nlc.certificate import whitening_form, local_certificate
    from nlc.rundir import load_run

    _, sys_, v, u = load_run("benchmarks/results/examples/cartpole__cegis__polarnet__s0")
    v, u = copy.deepcopy(v).double(), copy.deepcopy(u).double()
    T = Coordinates.whitening(whitening_form(v, local_certificate(sys_, u), sys_.n_states), sys_.domain)
    prob = Problem(sys_, v, u, Region(sys_.domain, 0.0, transform=T), Condition())
    g = _gen(0)
    d = torch.randn(32, 4, generator=g, dtype=torch.float64)
    d = 0.3 * d / d.norm(dim=1, keepdim=True)
    lo, hi = d - 0.01, d + 0.01
    z = _points(lo, hi, k=2000)
    x = (z @ torch.as_tensor(T.T).T).reshape(-1, 4).requires_grad_(True)
    (gv,) = torch.autograd.grad(v(x).sum(), x)
    with torch.no_grad():
        true = (gv * sys_.f(x, u(x))).sum(-1).reshape(32, -1)
    tracked, _ = _affine_violation(prob, lo, hi)
    assert ((true <= tracked.hi[:, None] + 1e-12) & (true >= tracked.lo[:, None] - 1e-12)).all()
    ratio = (tracked.hi - tracked.lo) / (true.max(1).values - true.min(1).values)
    assert float(ratio.median()) < 3.5  # 2.72 measured
    assert int((tracked.hi < 0).sum()) >= 27  # 30 of 32

    class Untracked:
        """The same PolarNet with ``track`` skipped: the bound before it existed."""

        def __init__(self, net):
            self.net = net

        def symbolic(self, x, ops):
            for layer in self.net.flow:
                x = layer.symbolic(x, ops)
            return ops.sum(x * x)

    plain, _ = _affine_violation(Problem(sys_, Untracked(v), u, prob.region, Condition()), lo, hi)
    assert int((plain.hi < 0).sum()) <= 19  # 15 of 32
    assert float(((plain.hi - plain.lo) / (true.max(1).values - true.min(1).values)).median()) > 5.5  # 6.99


def test_tracking_a_jets_derivatives_keeps_the_enclosure_and_tightens_a_polarnet_gradient():
    """``JetOps.track`` makes the first derivatives' remainders symbols too: a 3-state PolarNet's
    gradient on 64 boxes of half-width 0.1 encloses grad V at 4,000 samples each, and its width
    is 1.7x the sampled range (median), against 4.0x with the values alone tracked."""
    import nlc.vnets as vnets
    from falsifiers.interval import JetOps

    torch.manual_seed(0)
    v = vnets.make("polarnet", 3).double()
    with torch.no_grad():
        for p in v.parameters():
            p.add_(0.05 * torch.randn_like(p))
    g = _gen(0)
    c = (torch.rand(64, 3, generator=g, dtype=torch.float64) * 2 - 1) * 1.5
    lo, hi = c - 0.1, c + 0.1

    class ValuesOnly(JetOps):
        def track(self, x):
            return Jet(self.I.track(x.v), x.g, x.h)

    both = v.symbolic(Jet.variables(Affine.variables(lo, hi), order=1), AFFINE_JET)
    values = v.symbolic(Jet.variables(Affine.variables(lo, hi), order=1), ValuesOnly(AFFINE))
    t = torch.rand(64, 4000, 3, generator=g, dtype=torch.float64)
    pts = (lo[:, None] + (hi - lo)[:, None] * t).reshape(-1, 3).requires_grad_(True)
    (gv,) = torch.autograd.grad(v(pts).sum(), pts)
    gv = gv.reshape(64, 4000, 3)
    for J in (both, values):
        assert ((gv <= J.g.hi[:, None] + 1e-12) & (gv >= J.g.lo[:, None] - 1e-12)).all()
    true = gv.max(1).values - gv.min(1).values
    assert float(((both.g.hi - both.g.lo) / true).median()) < 2.2  # 1.75 measured
    assert float(((values.g.hi - values.g.lo) / true).median()) > 3.0  # 3.98


# -- the bound on a level band (falsifiers.verify.band_upper) ------------------------------------
@pytest.mark.parametrize("seed", range(6))
def test_band_bound_is_the_linear_program_optimum_rounded_up(seed):
    """``max a . d + c + e`` over ``|d_j| <= w_j`` (the state's half-widths, then symbols of
    half-width 1) with ``inner <= c_V + b . d +- e_V <= level``, against scipy's LP solver: the
    dual's least kink is the optimum, so the bound is at or just above it, and at most the
    bound on the whole box."""
    from scipy.optimize import linprog
    from falsifiers.verify import band_upper
    gen = torch.Generator().manual_seed(seed)
    B, n, k = 5, 3, 2  # two symbols beyond the state's three axes
    h = torch.rand(B, n, generator=gen, dtype=torch.float64) + 0.1
    rnd = lambda *s: torch.randn(*s, generator=gen, dtype=torch.float64)
    V = Affine(rnd(B), rnd(B, n + k), torch.rand(B, generator=gen, dtype=torch.float64) * 0.1, h)
    vdot = Affine(rnd(B), rnd(B, n + k), torch.rand(B, generator=gen, dtype=torch.float64) * 0.1, h)
    level = float(V.c.mean()) + 0.3
    inner = level - 1.0 if seed % 2 else None
    up = band_upper(vdot, V, level, inner)
    w = torch.cat([h, torch.ones(B, k, dtype=torch.float64)], -1)
    for i in range(B):
        a, b = vdot.a[i].numpy(), V.a[i].numpy()
        A_ub, b_ub = [b], [level - float(V.c[i]) + float(V.e[i])]
        if inner is not None:
            A_ub.append(-b)
            b_ub.append(float(V.c[i]) + float(V.e[i]) - inner)
        lp = linprog(-a, A_ub=A_ub, b_ub=b_ub, bounds=[(-x, x) for x in w[i].tolist()], method="highs")
        whole = float(vdot.c[i] + vdot.e[i] + (vdot.a[i].abs() * w[i]).sum())
        if lp.status == 2:  # the band misses the box: nothing to bound
            continue
        exact = -lp.fun + float(vdot.c[i] + vdot.e[i])
        assert exact - 1e-12 <= float(up[i]) <= exact + 1e-9 * (1 + abs(exact)), (i, float(up[i]), exact)
        assert float(up[i]) <= whole + 1e-9 * (1 + abs(whole))


def test_band_bound_in_exact_closed_form():
    """``max d1 + d2`` on the unit square with ``d1 <= t``: ``1 + t`` for ``t`` in ``[-1, 1]``,
    2 (the whole square) above; rounded up by no more than a few ulps."""
    from falsifiers.verify import band_upper
    h = torch.ones(3, 2, dtype=torch.float64)
    zero = torch.zeros(3, dtype=torch.float64)
    V = Affine(zero, torch.tensor([[1.0, 0.0]] * 3, dtype=torch.float64), zero, h)  # V = d1
    vdot = Affine(zero, torch.ones(3, 2, dtype=torch.float64), zero, h)  # V' = d1 + d2
    for level, want in ((-0.5, 0.5), (0.25, 1.25), (3.0, 2.0)):
        up = band_upper(vdot, V, level, None)
        assert (up >= want).all() and (up <= want + 1e-12).all(), (level, up)
    up = band_upper(vdot, V, 0.5, -0.25)  # -0.25 <= d1 <= 0.5
    assert (up >= 1.5).all() and (up <= 1.5 + 1e-12).all()
    # a negative bound (what proves V' < 0) is rounded up too, not scaled away from 0
    low = Affine(torch.full((3,), -3.0, dtype=torch.float64), vdot.a, zero, h)
    for level, want in ((-0.5, -2.5), (0.25, -1.75), (3.0, -1.0)):
        up = band_upper(low, V, level, None)
        assert (up >= want).all() and (up <= want + 1e-12).all(), (level, up)
    # far from 0 with small slopes: -2^20 + 1.25 * 2^-10, exact in float64
    far = Affine(torch.full((3,), -2.0 ** 20, dtype=torch.float64), vdot.a * 2.0 ** -10, zero, h)
    want = -2.0 ** 20 + 1.25 * 2.0 ** -10
    up = band_upper(far, V, 0.25, None)
    assert (up >= want).all() and (up <= want + 1e-9).all(), up


def test_broadcast_shapes_is_torchs():
    # falsifiers.affine._broadcast_shapes against torch.broadcast_shapes on every pair and triple of
    # a set of shapes with 0-, 1- and n-sized axes of up to 3 dimensions, errors included
    import itertools
    from falsifiers.affine import _broadcast_shapes
    shapes = [(), (1,), (0,), (3,), (1, 3), (4, 1), (4, 3), (2, 1, 1), (2, 4, 3), (0, 3), (1, 0), (5, 1, 3)]
    for combo in itertools.chain(itertools.product(shapes, repeat=2), itertools.product(shapes, repeat=3)):
        try:
            want = torch.broadcast_shapes(*combo)
        except RuntimeError:
            with pytest.raises(RuntimeError, match="do not broadcast"):
                _broadcast_shapes(*combo)
            continue
        assert _broadcast_shapes(*combo) == want, combo


def test_a_2_state_search_and_its_bounds_do_not_import_sympy():
    # torch imports sympy (0.5-0.8 s) on the first autograd.grad with grad_outputs and the first
    # torch.broadcast_shapes; PGD's step and the affine bounds use neither (a fresh interpreter)
    import subprocess
    import sys
    code = (
        "import sys, torch, nlc.vnets, nlc.controllers, systems, falsifiers\n"
        "from falsifiers.base import Problem, Region\n"
        "from falsifiers.affine import AFFINE, Affine\n"
        "from falsifiers.interval import Interval\n"
        "s = systems.make('paper_eq12'); v = nlc.vnets.make('polarnet', 2).double()\n"
        "u = nlc.controllers.make('mlp', s).double()\n"
        "p = Problem(s, v, u, Region(s.domain, exclude_radius=0.1))\n"
        "out, g = p.violation_and_grad(torch.rand(64, 2, dtype=torch.float64))\n"
        "lo = torch.rand(8, 2, dtype=torch.float64) - 1; x = Affine.variables(lo, lo + 0.1)\n"
        "y = v.symbolic(x, AFFINE)\n"
        "assert g.shape == (64, 2)\n"
        "print('sympy' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"

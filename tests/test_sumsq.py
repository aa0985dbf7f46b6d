"""The sum-of-squares lower bound (``falsifiers.sumsq``): never above ``min |c + B u|^2`` over
``|u_j| <= 1`` (every face's least-squares point, in float64; the bound's own expression in
exact rationals), close to it after the projected-gradient steps, and, inside the linear
relaxation, a lower end of ``V = sum z_i^2`` that encloses sampled values of ``V`` and is never
below the linearisation's."""
import itertools
import math
from fractions import Fraction

import pytest
import torch

from falsifiers.affine import AFFINE, Affine
from falsifiers.sumsq import dual_bound, sum_squares_lower

from tests.boxfaces import faces


def _instances(k, p, kind, B=48, seed=0):
    """``(c, b, e)``: ``b`` ``(B, k, p)``; ``kind`` places the minimum above 0 (``"apart"``), at
    0 (``"through zero"``: ``c`` inside the image of the box) or at extreme scales."""
    g = torch.Generator().manual_seed(seed + 31 * k + p)
    c = torch.randn(B, k, generator=g, dtype=torch.float64)
    b = torch.randn(B, k, p, generator=g, dtype=torch.float64) * 0.4 / math.sqrt(p)
    e = torch.rand(B, k, generator=g, dtype=torch.float64) * 0.05
    if kind == "through zero":
        u = torch.rand(B, p, generator=g, dtype=torch.float64) * 1.8 - 0.9
        c = -(b @ u.unsqueeze(-1)).squeeze(-1)
    elif kind == "tiny":
        c, b, e = c * 1e-8, b * 1e-8, e * 1e-8
    elif kind == "huge":
        c, b, e = c * 1e7, b * 1e7, e * 1e7
    return c, b, e


def _exact_min(c, b, e):
    """``min |c + [B, diag e] u|^2`` over ``[-1, 1]^(p + k)`` for each instance: over every face
    (coordinates fixed at -1 or 1, the others free) whose free columns have full rank, the
    least-squares point where it lies in the box. Some extreme point of the set of minimisers
    in the box is the unique least-squares point of the face it lies inside, so this is exact."""
    Bm = torch.cat([b, torch.diag_embed(e)], -1)
    B, k, q = Bm.shape
    best = torch.full((B,), math.inf, dtype=torch.float64)
    for f, _, u in faces(B, q, max_free=k):
        ok = torch.ones(B, dtype=torch.bool)
        if f:
            A = Bm[:, :, f]
            rhs = -(c + (Bm @ u.unsqueeze(-1)).squeeze(-1))
            sol, info = torch.linalg.solve_ex(A.transpose(-1, -2) @ A, (A.transpose(-1, -2) @ rhs.unsqueeze(-1)))
            sol = sol.squeeze(-1)
            ok = (info == 0) & torch.isfinite(sol).all(-1) & (sol.abs() <= 1).all(-1)
            u[:, f] = torch.where(ok[:, None], sol, torch.zeros_like(sol))
        val = ((c + (Bm @ u.unsqueeze(-1)).squeeze(-1)) ** 2).sum(-1)
        best = torch.where(ok, torch.minimum(best, val), best)
    return best


def _linearised(c, b, e):
    """The square's line summed: ``|c|^2 - 2 (|B^T c|_1 + |c| . e)``, at least 0."""
    return ((c * c).sum(-1) - 2 * ((c.unsqueeze(-1) * b).sum(-2).abs().sum(-1) + (c.abs() * e).sum(-1))).clamp(min=0)


@pytest.mark.parametrize("k,p", [(1, 1), (1, 3), (2, 2), (2, 4), (3, 3), (4, 2)])
@pytest.mark.parametrize("kind", ["apart", "through zero", "tiny", "huge"])
def test_the_bound_is_never_above_the_exact_minimum(k, p, kind):
    c, b, e = _instances(k, p, kind)
    low = sum_squares_lower(c, b, e)
    exact = _exact_min(c, b, e)
    assert torch.isfinite(low).all() and (low >= 0).all()
    slack = 1e-13 * ((c.abs().sum(-1) + b.abs().sum((-2, -1)) + e.sum(-1)) ** 2)
    assert (low <= exact + slack).all(), float((low - exact).max())
    if kind == "apart":
        # and worth having: near the minimum, the linearisation is far below it
        ok = exact > 1e-3
        assert float((low[ok] / exact[ok]).median()) > 0.9
        assert float((low[ok] / exact[ok]).median()) > float((_linearised(c, b, e)[ok] / exact[ok]).median()) + 0.05


@pytest.mark.parametrize("k", [1, 2, 3])
def test_the_bound_holds_for_any_vector_y(k):
    """Weak duality needs nothing of ``y``: random ones, far from the minimiser's residual,
    negative and zero ones included, still bound the minimum."""
    c, b, e = _instances(k, 3, "apart", B=256, seed=3)
    g = torch.Generator().manual_seed(k)
    y = torch.randn(256, k, generator=g, dtype=torch.float64) * 3
    y[:8] = 0.0
    low = dual_bound(c, b, e, y)
    assert (low <= _exact_min(c, b, e)).all()
    assert (low[:8] == 0).all()


def test_one_dimension_is_exact():
    """``k = 1``: the minimum of ``(c + b . u + e w)^2`` is ``max(0, |c| - |b|_1 - e)^2``, which
    ``y = c`` attains."""
    c, b, e = _instances(1, 3, "apart", B=256, seed=7)
    closed = (c.abs().squeeze(-1) - b.abs().sum((-2, -1)) - e.squeeze(-1)).clamp(min=0) ** 2
    low = sum_squares_lower(c, b, e)
    assert (low <= closed).all()
    scale = (c.abs().squeeze(-1) + b.abs().sum((-2, -1)) + e.squeeze(-1)) ** 2
    assert ((closed - low) <= 1e-13 * scale).all()


def _rational_bound(c, b, e, y):
    """The bound's expression at ``y`` in exact rationals."""
    F = lambda v: Fraction(float(v))
    k, p = len(c), len(b[0])
    s = sum(F(y[i]) * F(c[i]) for i in range(k))
    s -= sum(abs(sum(F(y[i]) * F(b[i][j]) for i in range(k))) for j in range(p))
    s -= sum(abs(F(y[i])) * F(e[i]) for i in range(k))
    yy = sum(F(y[i]) ** 2 for i in range(k))
    return Fraction(0) if s <= 0 or yy == 0 else s * s / yy


def test_the_expression_is_rounded_down_in_exact_rationals():
    """At the ``y`` the bound uses, its float64 value is below the same expression in exact
    rationals; float64 evaluated naively rounds above it in many of these draws."""
    c, b, e = _instances(2, 3, "apart", B=200, seed=11)
    y = c + 1e-3 * torch.randn(200, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    low = dual_bound(c, b, e, y)
    naive = (((y * c).sum(-1) - (y.unsqueeze(-1) * b).sum(-2).abs().sum(-1) - (y.abs() * e).sum(-1)).clamp(min=0) ** 2
             / (y * y).sum(-1))
    above = 0
    for i in range(200):
        exact = _rational_bound(c[i].tolist(), b[i].tolist(), e[i].tolist(), y[i].tolist())
        assert Fraction(float(low[i])) <= exact
        above += Fraction(float(naive[i])) > exact
    assert above > 20  # rounding decides


def test_what_cannot_be_bounded_is_minus_infinity_not_wrong():
    c = torch.tensor([[1.0, math.nan], [1.0, 2.0], [1e300, 1e300]], dtype=torch.float64)
    b = torch.zeros(3, 2, 2, dtype=torch.float64)
    b[1, 0, 0] = math.inf
    e = torch.zeros(3, 2, dtype=torch.float64)
    assert torch.isneginf(sum_squares_lower(c, b, e)).all()


def _model(lo, hi, W, track):
    """``z = tanh(W x) + 0.3 sin(x)`` on the boxes, a coupling-layer-like vector of models
    (its remainders made symbols with ``track``)."""
    X = Affine.variables(lo, hi)
    z = AFFINE.tanh(AFFINE.linear(X, W)) + 0.3 * AFFINE.sin(X)
    return AFFINE.track(z) if track else z


@pytest.mark.parametrize("track", [False, True])
def test_a_sum_of_squares_of_models_encloses_and_is_never_below_the_line(track):
    """``V = sum z_i^2`` over affine models, as PolarNet's ``|Psi|^2``: the lower end encloses
    20,000 samples and every corner of each box, is never below the linearisation's (the same
    square with the tightening off) and is above it on boxes near V's minimum."""
    g = torch.Generator().manual_seed(4)
    W = torch.randn(4, 4, generator=g, dtype=torch.float64)
    c = (torch.rand(24, 4, generator=g, dtype=torch.float64) * 2 - 1) * 0.3
    w = torch.rand(24, 4, generator=g, dtype=torch.float64) * 0.1 + 1e-3
    lo, hi = c - w, c + w
    z = _model(lo, hi, W, track)
    sq = z * z
    new = AFFINE.sum(sq)
    sq.square_of = None
    old = AFFINE.sum(sq)
    t = torch.rand(24, 20_000, 4, generator=g, dtype=torch.float64)
    corners = torch.tensor(list(itertools.product([0.0, 1.0], repeat=4)), dtype=torch.float64)
    pts = lo[:, None] + (hi - lo)[:, None] * torch.cat([corners.expand(24, -1, -1), t], 1)
    ref = ((torch.tanh(pts @ W.T) + 0.3 * torch.sin(pts)) ** 2).sum(-1)
    assert (ref.min(-1).values >= new.lo).all()
    assert (new.lo >= old.lo).all() and (new.hi == old.hi).all()
    assert int((new.lo > 1.05 * old.lo + 1e-12).sum()) >= 6


def test_a_sum_over_the_boxes_is_not_taken_for_one_box():
    """Summing a square over the batch axis adds up boxes with slopes of their own: the
    tightening, which assumes one shared ``u``, must not apply. Two boxes where a shared
    ``u`` cannot reach the minimum (``z = u`` on one, ``z = -u + 0.5`` on the other: 0 with
    their own ``u``, 0.125 with a shared one) keep the plain lower end."""
    lo = torch.tensor([[-1.0], [-1.0]], dtype=torch.float64)
    hi = torch.tensor([[1.0], [1.0]], dtype=torch.float64)
    X = Affine.variables(lo, hi)
    z = X[..., 0] * torch.tensor([1.0, -1.0], dtype=torch.float64) + torch.tensor([0.0, 0.5], dtype=torch.float64)
    total = (z * z).sum(0)
    assert (total.lo <= 0.0).all()

"""The box-QP bound (``falsifiers.boxqp.box_qp_max``): never below the maximum of
``a . t + t^T M t`` over ``|t_j| <= 1``, against the exact maximum (every face's stationary
point, in float64 and, for ``n <= 2``, in exact rationals), and tight where the Lagrangian
bound is exact (``n = 1``); and ``dot(..., box_qp=True)`` as the verifier uses it."""
import itertools
import math
from fractions import Fraction

import pytest
import torch

from falsifiers.affine import AFFINE, Affine, dot
from falsifiers.boxqp import box_qp_max, lagrangian_bound

from tests.boxfaces import faces


def _instances(n, kind, B=64, seed=0):
    g = torch.Generator().manual_seed(seed + 17 * n)
    a = torch.randn(B, n, generator=g, dtype=torch.float64) * torch.rand(B, 1, generator=g, dtype=torch.float64)
    M = torch.randn(B, n, n, generator=g, dtype=torch.float64)
    if kind == "concave":
        M = -(M @ M.transpose(-1, -2))
    elif kind == "convex":
        M = M @ M.transpose(-1, -2)
    elif kind == "no linear part":
        a = torch.zeros_like(a)
    elif kind == "tiny":
        a, M = a * 1e-9, M * 1e-12
    elif kind == "huge":
        a, M = a * 1e6, M * 1e9
    return a, M


def _exact_max(a, M):
    """The maximum of ``a . t + t^T M t`` on ``[-1, 1]^n`` for each instance: over every face (a
    set of coordinates at -1 or 1, the others free), the stationary point of the free ones
    where it lies in the box, and every vertex. float64, ``(B,)``."""
    B, n = a.shape
    Ms = 0.5 * (M + M.transpose(-1, -2))
    best = torch.full((B,), -math.inf, dtype=torch.float64)
    for f, fixed, t in faces(B, n):
        ok = torch.ones(B, dtype=torch.bool)
        if f:
            rhs = -(a[:, f] + 2 * (Ms[:, f][:, :, fixed] @ t[:, fixed].unsqueeze(-1)).squeeze(-1))
            sol, info = torch.linalg.solve_ex(2 * Ms[:, f][:, :, f], rhs.unsqueeze(-1))
            sol = sol.squeeze(-1)
            ok = (info == 0) & torch.isfinite(sol).all(-1) & (sol.abs() <= 1).all(-1)
            t[:, f] = torch.where(ok[:, None], sol, torch.zeros_like(sol))
        val = (a * t).sum(-1) + (t.unsqueeze(-2) @ Ms @ t.unsqueeze(-1)).squeeze(-1).squeeze(-1)
        best = torch.where(ok, torch.maximum(best, val), best)
    return best


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
@pytest.mark.parametrize("kind", ["indefinite", "concave", "convex", "no linear part", "tiny", "huge"])
def test_the_bound_is_never_below_the_exact_maximum(n, kind):
    a, M = _instances(n, kind)
    U = box_qp_max(a, M)
    exact = _exact_max(a, M)
    assert torch.isfinite(U).all()
    slack = 1e-13 * (a.abs().sum(-1) + M.abs().sum((-1, -2)))
    assert (U >= exact - slack).all(), float((exact - U).max())
    # and a bound worth having: where the form is indefinite or concave, far closer to the
    # maximum than the separable one (linear part, diagonal and off-diagonal terms each at their
    # own worst corner; dot keeps the lower of the two)
    Ms = 0.5 * (M + M.transpose(-1, -2))
    d = torch.diagonal(Ms, dim1=-2, dim2=-1)
    separable = a.abs().sum(-1) + d.clamp(min=0).sum(-1) + Ms.abs().sum((-1, -2)) - d.abs().sum(-1)
    if kind in ("indefinite", "concave") and n > 1:  # n = 1: test_one_dimension_is_exact
        assert float((U - exact).median()) < 0.25 * float((separable - exact).median())


@pytest.mark.parametrize("m", [-2.0, -0.25, 0.0, 0.75, 3.0])
def test_one_dimension_is_exact(m):
    """``n = 1``: the Lagrangian bound is the maximum of ``a t + m t^2`` on ``[-1, 1]``."""
    a = torch.linspace(-3, 3, 41, dtype=torch.float64).unsqueeze(-1)
    M = torch.full((41, 1, 1), m, dtype=torch.float64)
    U = box_qp_max(a, M)
    exact = _exact_max(a, M)
    assert (U >= exact).all()
    assert torch.allclose(U, exact, rtol=1e-6, atol=1e-9), float((U - exact).abs().max())


def _rational_max(a, M):
    """The exact maximum for ``n <= 2`` in rationals (the floats as exact values)."""
    n = len(a)
    a = [Fraction(x) for x in a]
    S = [[(Fraction(M[i][j]) + Fraction(M[j][i])) / 2 for j in range(n)] for i in range(n)]
    g = lambda t: sum(a[i] * t[i] for i in range(n)) + sum(S[i][j] * t[i] * t[j] for i in range(n) for j in range(n))
    cands = [list(t) for t in itertools.product([Fraction(-1), Fraction(1)], repeat=n)]
    for i in range(n):  # coordinate i free, the others at a vertex
        others = [j for j in range(n) if j != i]
        for signs in itertools.product([Fraction(-1), Fraction(1)], repeat=n - 1):
            if S[i][i] != 0:
                t = [Fraction(0)] * n
                for j, s in zip(others, signs):
                    t[j] = s
                t[i] = -(a[i] + 2 * sum(S[i][j] * t[j] for j in others)) / (2 * S[i][i])
                if abs(t[i]) <= 1:
                    cands.append(t)
    if n == 2:  # the interior stationary point
        det = S[0][0] * S[1][1] - S[0][1] * S[1][0]
        if det != 0:
            t0 = (-a[0] * S[1][1] + a[1] * S[0][1]) / (2 * det)
            t1 = (-a[1] * S[0][0] + a[0] * S[1][0]) / (2 * det)
            if abs(t0) <= 1 and abs(t1) <= 1:
                cands.append([t0, t1])
    return max(g(t) for t in cands)


@pytest.mark.parametrize("seed", range(3))
def test_the_bound_holds_in_exact_rationals(seed):
    """Inputs whose maximum sits where rounding decides (a stationary point just inside the box,
    nearly singular forms, a maximum of 0 at t = 0): ``Fraction(U) >= `` the exact maximum."""
    g = torch.Generator().manual_seed(seed)
    cases = []
    for _ in range(40):
        n = 1 + int(torch.randint(2, (1,), generator=g))
        M = torch.randn(n, n, generator=g, dtype=torch.float64)
        M = -(M @ M.T) * float(torch.rand(1, generator=g)) + 1e-3 * torch.randn(n, n, generator=g, dtype=torch.float64)
        t = (torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * (1 - 2.0 ** -40)
        a = -2 * (0.5 * (M + M.T)) @ t  # the stationary point at t, inside the box
        cases.append((a, M))
    cases.append((torch.zeros(2, dtype=torch.float64), -torch.eye(2, dtype=torch.float64)))  # max 0 at 0
    cases.append((torch.tensor([1.0, 1.0 + 2.0 ** -40], dtype=torch.float64),
                  torch.tensor([[-1.0, 1.0 - 2.0 ** -30], [1.0 - 2.0 ** -30, -1.0]], dtype=torch.float64)))
    for a, M in cases:
        U = box_qp_max(a.unsqueeze(0), M.unsqueeze(0))
        exact = _rational_max(a.tolist(), M.tolist())
        assert Fraction(float(U)) >= exact, (a, M, float(U), float(exact))


def test_what_cannot_be_bounded_is_infinite_not_wrong():
    a = torch.tensor([[1.0, math.nan], [1.0, 2.0]], dtype=torch.float64)
    M = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[math.inf, 0.0], [0.0, 1.0]]], dtype=torch.float64)
    assert torch.isinf(box_qp_max(a, M)).all()


@pytest.mark.parametrize("seed,track", [(0, False), (1, False), (2, True), (3, True)])
def test_dot_with_the_box_qp_encloses_and_is_never_looser(seed, track):
    """grad-V-like and F-like 4-D factors: the upper end of ``dot(..., box_qp=True)`` is above
    every sampled value and at most ``dot``'s without it; with ``track`` the factors' remainders
    are symbols of their own (slopes beyond the state's, as PolarNet's layers make them)."""
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(4, 4, generator=g, dtype=torch.float64)
    c = torch.rand(16, 4, generator=g, dtype=torch.float64) * 2 - 1
    w = torch.rand(16, 4, generator=g, dtype=torch.float64) * 0.3 + 1e-3
    lo, hi = c - w, c + w
    X = Affine.variables(lo, hi)
    xs = [X[..., i] for i in range(4)]
    left = [sum(W[i, j] * xs[j] for j in range(4)) + 0.3 * AFFINE.sin(xs[i]) for i in range(4)]
    right = [AFFINE.tanh(sum(-W[j, i] * xs[j] for j in range(4))) for i in range(4)]
    if track:
        left = Affine.track(left)
        right = [AFFINE.tanh(r) * 1.0 for r in Affine.track([AFFINE.track(r) for r in right])]
    plain, joint = dot(left, right), dot(left, right, box_qp=True)
    t = torch.rand(16, 20_000, 4, generator=g, dtype=torch.float64)
    corners = torch.tensor(list(itertools.product([0.0, 1.0], repeat=4)), dtype=torch.float64)
    t = torch.cat([corners.expand(16, -1, -1), t], 1)
    pts = lo[:, None] + (hi - lo)[:, None] * t
    F = torch.tanh(-(pts @ W))
    ref = ((pts @ W.T + 0.3 * torch.sin(pts)) * (torch.tanh(F) if track else F)).sum(-1)
    assert (ref.max(-1).values <= joint.hi).all()
    assert (ref.min(-1).values >= joint.lo).all()
    assert (joint.hi <= plain.hi).all() and (joint.lo == plain.lo).all()
    assert bool((joint.hi < plain.hi).any())


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_the_bound_holds_for_any_multipliers_factor_and_vector(n):
    """The evaluation's inequality needs nothing of ``lambda``, ``L`` and ``w``: random ones,
    far from the optimiser's (so ``E`` and ``r`` are large), still bound the maximum; negative
    multipliers included."""
    a, M = _instances(n, "indefinite", B=256, seed=5)
    g = torch.Generator().manual_seed(n)
    lam = torch.randn(256, n, generator=g, dtype=torch.float64) * 3
    L = torch.randn(256, n, n, generator=g, dtype=torch.float64)
    w = torch.randn(256, n, generator=g, dtype=torch.float64)
    U = lagrangian_bound(a, M, lam, L, w)
    assert (U >= _exact_max(a, M)).all()


def test_the_last_sum_is_rounded_up_in_exact_rationals():
    """``n = 1``, ``M = -1``, ``lambda = 0``, ``L = 1``, ``w = a / 2`` (exact in binary): ``r`` and
    ``E`` are exactly 0 and the maximum of ``a t - t^2`` is ``w^2`` (at ``t = w``, ``|w| <= 1``),
    which float64 rounds below the rational value for about half of these ``w``."""
    g = torch.Generator().manual_seed(0)
    w = torch.rand(200, 1, generator=g, dtype=torch.float64)
    a = 2 * w
    M = -torch.ones(200, 1, 1, dtype=torch.float64)
    U = lagrangian_bound(a, M, torch.zeros(200, 1, dtype=torch.float64), torch.ones(200, 1, 1, dtype=torch.float64), w)
    for u, wi in zip(U.tolist(), w.squeeze(-1).tolist()):
        assert Fraction(u) >= Fraction(wi) ** 2
    assert sum(Fraction(x * x) < Fraction(x) ** 2 for x in w.squeeze(-1).tolist()) > 20  # rounding decides

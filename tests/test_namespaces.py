"""Every namespace of ``systems.expr`` computes the same function: a differential fuzz.

A certificate reads one symbolic form in several namespaces (torch for training and the
premises, intervals and affine models for the boundary bound and the sublevel test, their jets
for ``V'``, exact intervals for ``F(0) = 0`` and ``V(0) = 0``, sympy and dReal for SMT); where two
of them disagree, the certificate mixes two functions and can be false (a jet's ``centred``
once evaluated ``fn(0)`` on a zero vector of the state's length instead of the sub-vector's,
which shifted V by a constant in the jets alone). Random trees over every op (``exprtrees``),
on sub-vectors and whole vectors, are evaluated in each namespace on boxes and on single
points, and checked against torch: each enclosure (value, gradient, Hessian) contains the torch
value at points sampled in its box, and sympy's value and dual derivative equal torch's.
"""
import numpy as np
import pytest
import sympy
import torch

from falsifiers.affine import AFFINE, AFFINE_JET, Affine
from falsifiers.dreal import Dual, DualOps
from falsifiers.exact import EXACT, ExactInterval
from falsifiers.interval import INTERVAL, Interval, Jet, JetOps
from systems.expr import TORCH, sympy_ops
from tests.exprtrees import Trees, evaluate, uses

RTOL = 1e-9  # the torch reference is accurate to ~1e-13 on these trees
N_BOXES, N_POINTS = 24, 6


def _boxes(n, seed):
    """Boxes in [-2, 2]^n of widths 1e-3 to 1, a third of them single points."""
    gen = torch.Generator().manual_seed(seed)
    c = 3.0 * torch.rand(N_BOXES, n, generator=gen, dtype=torch.float64) - 1.5
    c[0] = 0.0  # the origin, where centred must give 0 exactly
    w = 10.0 ** (-3 * torch.rand(N_BOXES, 1, generator=gen, dtype=torch.float64))
    w[: N_BOXES // 3] = 0.0
    w[0] = 0.0
    lo, hi = c - 0.5 * w, c + 0.5 * w
    t = torch.rand(N_BOXES, N_POINTS, n, generator=gen, dtype=torch.float64)
    t[:, 0] = 0.0  # a corner
    pts = lo[:, None] + (hi - lo)[:, None] * t
    return lo, hi, pts.reshape(-1, n)


def _torch_reference(tree, pts):
    """Value, gradient and Hessian at the points by autograd, ``(P,)``, ``(P, n)``, ``(P, n, n)``."""
    x = pts.clone().requires_grad_(True)
    v = evaluate(tree, x, TORCH)
    grad = lambda y: (torch.autograd.grad(y.sum(), x, create_graph=True, allow_unused=True)[0]
                      if y.requires_grad else None)
    g = grad(v)
    g = torch.zeros_like(x) if g is None else g
    rows = [grad(g[:, j]) for j in range(x.shape[-1])]
    rows = [torch.zeros_like(x) if r is None else r for r in rows]
    return v.detach(), g.detach(), torch.stack(rows, -2).detach()


def _contains(name, part, enc, ref, nan_is_unbounded=False):
    """Assert the enclosure ``enc`` (per box, ``(B, ...)``) holds every sampled ``ref``."""
    lo = enc.lo.repeat_interleave(N_POINTS, 0).reshape(ref.shape)
    hi = enc.hi.repeat_interleave(N_POINTS, 0).reshape(ref.shape)
    if nan_is_unbounded:  # the verifier reads a NaN Hessian bound as no bound (nan_to)
        lo, hi = torch.nan_to_num(lo, nan=-np.inf), torch.nan_to_num(hi, nan=np.inf)
    tol = RTOL * (1 + ref.abs())
    bad = ~((lo - tol <= ref) & (ref <= hi + tol))
    assert not bad.any(), (f"{name}: the {part} enclosure misses the torch value: "
                           f"[{lo[bad][0].item()}, {hi[bad][0].item()}] vs {ref[bad][0].item()}")


def _interval(lo, hi, tree):
    return {"v": evaluate(tree, Interval(lo, hi), INTERVAL)}


def _affine(lo, hi, tree):
    return {"v": evaluate(tree, Affine.variables(lo, hi), AFFINE).interval()}


def _exact(lo, hi, tree):
    return {"v": evaluate(tree, ExactInterval(lo, hi), EXACT)}


def _interval_jet(lo, hi, tree):
    J = evaluate(tree, Jet.variables(Interval(lo, hi), order=2), JetOps())
    return {"v": J.v, "g": J.g, "h": J.h}


def _affine_jet(lo, hi, tree):
    J = evaluate(tree, Jet.variables(Affine.variables(lo, hi), order=1), AFFINE_JET)
    return {"v": J.v.interval(), "g": J.g.interval()}


ENCLOSURES = {"interval": _interval, "affine": _affine, "exact": _exact, "interval-jet": _interval_jet,
              "affine-jet": _affine_jet}


def _trees(n, seed, count, depth=4):
    gen = Trees(seed)
    return [gen.scalar(n, depth) for _ in range(count)]


def check_enclosures(namespace, n, seed, count):
    lo, hi, pts = _boxes(n, seed)
    for k, tree in enumerate(_trees(n, seed, count)):
        v, g, h = _torch_reference(tree, pts)
        if not (torch.isfinite(v).all() and torch.isfinite(g).all()):
            continue
        out = ENCLOSURES[namespace](lo, hi, tree)
        name = f"{namespace} tree {k} (seed {seed}, n {n}): {tree}"
        _contains(name, "value", out["v"], v)
        if "g" in out:
            _contains(name, "gradient", out["g"], g)
        if "h" in out:
            _contains(name, "Hessian", out["h"], h, nan_is_unbounded=True)


def check_sympy(n, seed, count):
    xs = sympy.symbols(f"x0:{n}", real=True)
    ops = sympy_ops()
    _, _, pts = _boxes(n, seed)
    # off the kinks at 0 (|x| there: torch's derivative is 0, the dual numbers' sign is +1, and
    # neither is the derivative, which does not exist); a kink elsewhere has measure zero
    pts = pts[::N_POINTS][:8] + 1.2345e-3
    direction = torch.linspace(-1.0, 1.0, n, dtype=torch.float64) + 0.3
    for k, tree in enumerate(_trees(n, seed, count, depth=3)):
        v, g, _ = _torch_reference(tree, pts)
        X = np.array(xs, dtype=object)
        expr = evaluate(tree, X, ops)
        dual = evaluate(tree, Dual(X, np.array([float(d) for d in direction], dtype=object)), DualOps(ops))
        # the math printer: one point at a time, and a Piecewise inside a condition prints as nested
        # conditional expressions (numpy.select rejects a condition list that holds a select)
        fn = sympy.lambdify(xs, [expr, dual.v, dual.d], modules="math")
        for i, p in enumerate(pts.tolist()):
            got = np.array(fn(*p), dtype=float)
            want = [float(v[i]), float(v[i]), float(g[i] @ direction)]
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9,
                                       err_msg=f"sympy tree {k} (seed {seed}, n {n}) at {p}: {tree}")


@pytest.mark.parametrize("namespace", sorted(ENCLOSURES))
@pytest.mark.parametrize("n", [1, 2, 3])
def test_every_enclosure_holds_the_torch_value(namespace, n):
    check_enclosures(namespace, n, seed=n, count=25)


@pytest.mark.parametrize("base", ["interval", "affine"])
@pytest.mark.parametrize("n", [1, 2, 3])
def test_a_jets_value_is_its_base_namespaces_value_bit_for_bit(base, n):
    # the sublevel test reads V from the jets of V', the boundary bound from the plain
    # namespace: they are one quantity only if the jets compute their value by the base's rules
    lo, hi, _ = _boxes(n, 20 + n)
    plain, jet = ENCLOSURES[base], ENCLOSURES[f"{base}-jet"]
    for k, tree in enumerate(_trees(n, 20 + n, 25)):
        a, b = plain(lo, hi, tree)["v"], jet(lo, hi, tree)["v"]
        assert torch.equal(a.lo, b.lo) and torch.equal(a.hi, b.hi), f"{base} tree {k}: {tree}"


@pytest.mark.parametrize("n", [1, 2, 3])
def test_sympy_and_its_dual_numbers_equal_torch(n):
    check_sympy(n, seed=10 + n, count=8)


def test_the_trees_use_every_op():
    trees = [t for n in (1, 2, 3) for t in _trees(n, n, 25)]
    from tests.exprtrees import OPS, UNARY
    for op in OPS:
        assert any(uses(t, op) for t in trees), op
    flat = repr(trees)
    for name in UNARY:
        assert f"'{name}'" in flat, name
    # centred on a strict sub-vector of a longer state: the construction of the soundness issue
    assert any(uses(t, "centred") for t in _trees(3, 3, 25))


@pytest.mark.parametrize("namespace", sorted(ENCLOSURES))
@pytest.mark.parametrize("i", [0, 1, 2])
def test_centred_on_one_entry_is_fn_minus_its_value_at_zero(namespace, i):
    # V = |x|^2 - sum(cos(x_i)) + cos(0): centred on take(x, [i]) of a 3-state vector
    tree = ("add", ("sum", ("vmul", ("x",), ("x",))),
            ("centred", ("neg", ("sum", ("vunary", "cos", ("x",)))), ("take", ("x",), [i])))
    lo, hi, pts = _boxes(3, 7)
    v, g, _ = _torch_reference(tree, pts)
    want = (pts * pts).sum(-1) + 1 - torch.cos(pts[:, i])
    torch.testing.assert_close(v, want, rtol=1e-12, atol=1e-12)
    out = ENCLOSURES[namespace](lo, hi, tree)
    _contains(namespace, "value", out["v"], v)
    if "g" in out:
        _contains(namespace, "gradient", out["g"], g)


@pytest.mark.slow
@pytest.mark.parametrize("namespace", sorted(ENCLOSURES))
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_every_enclosure_holds_the_torch_value_long(namespace, n):
    for seed in range(100, 110):
        check_enclosures(namespace, n, seed=seed, count=40)


@pytest.mark.slow
@pytest.mark.parametrize("n", [1, 2, 3])
def test_sympy_and_its_dual_numbers_equal_torch_long(n):
    for seed in range(100, 105):
        check_sympy(n, seed=seed, count=15)

"""Every registered V network through the same checks; PolarNet's single-minimum property."""
import io
import math

import pytest
import torch

import nlc.vnets as vnets
from nlc.analysis import critical_points, local_minima
from systems import Box
from systems.expr import TORCH, sympy_ops

NAMES = vnets.names()
DIMS = [1, 2, 3]


def build(name, n):
    torch.manual_seed(1)
    return vnets.make(name, n).double()


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("n", DIMS)
def test_shapes_and_zero(name, n):
    v = build(name, n)
    for shape in [(), (7,), (2, 3)]:
        x = torch.randn(*shape, n, dtype=torch.float64)
        assert v(x).shape == shape
        assert v.grad(x).shape == (*shape, n)
    assert v(torch.zeros(n, dtype=torch.float64)).item() == 0.0


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("n", DIMS)
def test_a_large_forward_in_pieces_is_the_same_function(name, n, monkeypatch):
    # VNet.forward splits a large no-grad CPU batch into FORWARD_CHUNK rows: every family's V is
    # a function of each row alone, so the pieces give the one-call numbers up to the rounding of
    # matrix products, whose blocking (and so their order of summation) depends on the rows
    v = build(name, n)
    for chunk, rows in ((vnets.FORWARD_CHUNK, 2 * vnets.FORWARD_CHUNK + 5), (7, 50)):
        monkeypatch.setattr(vnets, "FORWARD_CHUNK", chunk)
        x = torch.randn(rows, n, dtype=torch.float64)
        calls = []
        monkeypatch.setattr(v, "_forward", lambda z: calls.append(len(z)) or type(v)._forward(v, z))
        with torch.no_grad():
            got = v(x)
            assert calls == [chunk] * (rows // chunk) + [rows % chunk]
            torch.testing.assert_close(got, type(v)._forward(v, x), rtol=1e-13, atol=1e-15)
        with torch.enable_grad():
            calls.clear()
            v(x)
            assert calls == [rows]  # with autograd on, one call as before


@pytest.mark.parametrize("name", NAMES)
def test_gradient_matches_finite_differences(name):
    v = build(name, 2)
    x = torch.randn(16, 2, dtype=torch.float64)
    g = v.grad(x)
    h = 1e-6
    for i in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[i] = h
        fd = (v(x + e) - v(x - e)) / (2 * h)
        torch.testing.assert_close(g[:, i], fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("n", [2, 3])
def test_value_grad_hessian_matches_autograd_per_point(name, n):
    # reference: torch.autograd.functional.hessian one point at a time (PolarNet overrides the
    # batched default with forward-mode jets; this checks both against the same reference)
    v = build(name, n)
    for p in v.parameters():  # away from the initialisation, where some terms vanish
        p.data += 0.3 * torch.randn_like(p)
    x = torch.randn(6, n, dtype=torch.float64)
    val, g, H = v.value_grad_hessian(x)
    assert val.shape == (6,) and g.shape == (6, n) and H.shape == (6, n, n)
    for i in range(6):
        torch.testing.assert_close(val[i], v(x[i]))
        torch.testing.assert_close(g[i], torch.autograd.functional.jacobian(v, x[i]))
        torch.testing.assert_close(H[i], torch.autograd.functional.hessian(v, x[i]))


def test_training_tanh_is_tanh_to_a_few_ulps():
    # nlc.nets.tanh (2 sigmoid(2x) - 1 on the CPU) against 40-digit tanh at log-spread points of
    # both signs, and its two exact values: tanh(0) = 0 (bias-free layers map 0 to 0) and +-1 far out
    mpmath = pytest.importorskip("mpmath")
    from nlc.nets import tanh
    gen = torch.Generator().manual_seed(0)
    mag = 10.0 ** (torch.rand(4000, generator=gen, dtype=torch.float64) * 8 - 6)  # 1e-6 .. 1e2
    x = torch.cat([mag, -mag, torch.linspace(-25, 25, 2001, dtype=torch.float64)])
    with mpmath.workdps(40):
        ref = torch.tensor([float(mpmath.tanh(mpmath.mpf(float(v)))) for v in x], dtype=torch.float64)
    err = (tanh(x) - ref).abs()
    assert float(err.max()) <= 2 * 2.0 ** -52  # 4.4e-16: sigmoid's rounding doubled, then one add
    assert float((torch.tanh(x) - ref).abs().max()) <= 2.0 ** -53  # the reference is right
    assert tanh(torch.zeros(3, dtype=torch.float64)).eq(0).all()
    assert tanh(torch.tensor([-40.0, 40.0], dtype=torch.float64)).tolist() == [-1.0, 1.0]
    assert float((tanh(x.float()).double() - ref).abs().max()) <= 4 * 2.0 ** -23  # float32 too


@pytest.mark.parametrize("k", [1, 2])
def test_mlp_jet2_matches_autograd(k):
    from nlc.nets import MLP
    torch.manual_seed(0)
    m = MLP([k, 7, 5, 3]).double()
    x = torch.randn(4, k, dtype=torch.float64)
    h, d1, d2 = m.jet2(x)
    for i in range(4):
        torch.testing.assert_close(h[i], m(x[i]))
        torch.testing.assert_close(d1[:, i].T, torch.autograd.functional.jacobian(m, x[i]))
        for o in range(3):
            torch.testing.assert_close(d2[:, :, i, o], torch.autograd.functional.hessian(lambda z: m(z)[o], x[i]))


@pytest.mark.parametrize("name", NAMES)
def test_gradients_reach_every_parameter(name):
    v = build(name, 2)
    x = torch.randn(64, 2, dtype=torch.float64)
    # the Lie-derivative path: grad V feeds the loss, so second-order gradients must flow too
    g = v.grad(x, create_graph=True)
    loss = v(x).sum() + (g * torch.randn_like(g)).sum()
    loss.backward()
    for pname, p in v.named_parameters():
        if not p.requires_grad:
            continue
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {pname}"


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("n", DIMS)
def test_symbolic_matches_torch(name, n):
    v = build(name, n)
    x = torch.randn(32, n, dtype=torch.float64)
    torch.testing.assert_close(v.symbolic(x, TORCH), v(x), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_symbolic_builds_with_sympy(name):
    import sympy
    # small sizes: sympy expands the nested expression tree, which grows fast with width and depth
    small = {"widths": (4, 4)} if name == "sos_eth" else {k: 3 for k in ("width", "out_features")
                                                           if k in vnets.parameters(name)}
    if name == "polarnet":
        small["layers"] = 2
    v = vnets.make(name, 2, **small).double()
    xs = sympy.symbols("x0:2", real=True)
    import numpy as np
    expr = v.symbolic(np.array(xs, dtype=object), sympy_ops())
    pt = torch.tensor([[0.3, -0.7]], dtype=torch.float64)
    val = float(expr.subs({xs[0]: 0.3, xs[1]: -0.7}))
    assert abs(val - v(pt).item()) < 1e-9 * (1 + abs(val))


@pytest.mark.parametrize("name", NAMES)
def test_float32_and_float64(name):
    v32 = vnets.make(name, 2)
    x = torch.randn(5, 2)
    assert v32(x).dtype == torch.float32
    assert v32.double()(x.double()).dtype == torch.float64


@pytest.mark.parametrize("name", NAMES)
def test_save_load_round_trip(name):
    v = build(name, 2)
    buf = io.BytesIO()
    torch.save(v.state_dict(), buf)
    buf.seek(0)
    w = vnets.make(name, 2).double()
    w.load_state_dict(torch.load(buf))
    x = torch.randn(10, 2, dtype=torch.float64)
    torch.testing.assert_close(v(x), w(x))


@pytest.mark.parametrize("name", [n for n in NAMES if vnets.make(n, 2).positive_definite])
@pytest.mark.parametrize("n", DIMS)
def test_structural_positive_definiteness(name, n):
    v = build(name, n)
    x = torch.randn(20000, n, dtype=torch.float64) * 3
    assert (v(x) > 0).all()


def test_wrong_dimension_is_a_clear_error():
    v = vnets.make("polarnet", 2)
    with pytest.raises(ValueError, match=r"built for 2 state\(s\) and expects shape \(\*, 2\), got \(4, 3\)"):
        v(torch.zeros(4, 3))


def test_unknown_vnet_suggests():
    with pytest.raises(KeyError, match="Did you mean 'polarnet'"):
        vnets.make("polarnett", 2)


# -- PolarNet ---------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_polarnet_inverse_round_trip(n):
    v = build("polarnet", n)
    x = torch.randn(200, n, dtype=torch.float64)
    torch.testing.assert_close(v.psi_inverse(v.psi(x)), x, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_polarnet_inverse_logdet_is_the_jacobians(n):
    # psi_inverse_logdet against log |det| of autograd's Jacobian of psi_inverse, point by point
    v = build("polarnet", n)
    for p in v.parameters():
        p.data += 0.3 * torch.randn_like(p)
    z = torch.randn(6, n, dtype=torch.float64)
    x, logdet = v.psi_inverse_logdet(z)
    torch.testing.assert_close(x, v.psi_inverse(z), rtol=0, atol=0)
    for i in range(6):
        J = torch.autograd.functional.jacobian(lambda w: v.psi_inverse(w[None])[0], z[i])
        torch.testing.assert_close(logdet[i], torch.linalg.slogdet(J)[1], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("ns", ["affine", "interval"])
@pytest.mark.parametrize("n", [2, 3, 6])
def test_polarnet_preimage_encloses_the_inverse_flow(n, ns):
    # nlc.certificate encloses {V <= c} as Psi^{-1} of a ball through preimage_symbolic: every
    # sampled point of a cell of z must map into its enclosure, and V there must be ||z||^2
    from falsifiers.affine import AFFINE, Affine
    from falsifiers.interval import INTERVAL, Interval
    v = build("polarnet", n)
    assert v.norm_of_flow and not build("polarnet", 1).norm_of_flow and not build("mlp", n).norm_of_flow
    g = torch.Generator().manual_seed(n)
    lo = 3 * torch.rand(40, n, generator=g, dtype=torch.float64) - 1.5
    hi = lo + 0.2 * torch.rand(40, n, generator=g, dtype=torch.float64)
    X = v.preimage_symbolic(Affine.variables(lo, hi), AFFINE) if ns == "affine" else \
        v.preimage_symbolic(Interval(lo, hi), INTERVAL)
    z = lo[:, None] + (hi - lo)[:, None] * torch.rand(40, 3000, n, generator=g, dtype=torch.float64)
    with torch.no_grad():
        x = v.psi_inverse(z)
        torch.testing.assert_close(v(x), (z * z).sum(-1), rtol=1e-12, atol=1e-12)
    assert ((x >= X.lo[:, None]) & (x <= X.hi[:, None])).all()
    if ns == "affine":  # and useful: near the sampled spread, and far narrower than the interval form
        spread = x.max(1).values - x.min(1).values
        assert float(((X.hi - X.lo) / spread).mean()) < 3
        XI = v.preimage_symbolic(Interval(lo, hi), INTERVAL)
        assert float((X.hi - X.lo).mean()) < 0.5 * float((XI.hi - XI.lo).mean())
    with pytest.raises(NotImplementedError, match="not the norm of a flow"):
        build("mlp", n).preimage_symbolic(Interval(lo, hi), INTERVAL)


def test_polarnet_paper_architecture():
    v = vnets.make("polarnet", 2)
    assert len(v.flow) == 4
    moved = [layer.keep_low for layer in v.flow]
    assert moved == [False, True, False, True]  # eq. (14): the first layer transforms the lower half
    for layer in v.flow:
        assert [l.out_features for l in layer.f_s.layers] == [12, 12, 1]
        assert all(l.bias is None for l in layer.f_t.layers)
        assert all(l.bias is not None for l in layer.f_s.layers)


@pytest.mark.parametrize("n", [2, 3])
def test_polarnet_jacobian_nonsingular(n):
    v = build("polarnet", n)
    x = torch.randn(300, n, dtype=torch.float64) * 2
    J = torch.func.vmap(torch.func.jacrev(lambda z: v.psi(z[None])[0]))(x)
    det = torch.linalg.det(J)
    assert (det.abs() > 1e-8).all()


def _multi_minimum_target(x):
    # minima at the origin and near (+-0.6, +-0.6): not a single pole function
    r2 = (x * x).sum(-1)
    return r2 + torch.sin(math.pi * 1.3 * x[..., 0]) ** 2 + torch.sin(math.pi * 1.3 * x[..., 1]) ** 2


# one fit for every family: 250 Adam steps leave quadratic_form with 6 spurious minima (8 at
# 150 and 200 steps, none at 100), so the PolarNet case below sees a fit that provably bends
# a baseline's V into several minima
FIT_STEPS = 250


def _fit(v, steps=FIT_STEPS):
    opt = torch.optim.Adam(v.parameters(), lr=5e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        x = torch.rand(2048, 2, generator=gen, dtype=torch.float64) * 2 - 1
        loss = ((v(x) - _multi_minimum_target(x)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return v


def _large(v):
    # every weight doubled: scales exp(f_s) by up to e^{+-6} and translations by 2^3. Much
    # larger translations (x5) fold V into valleys narrower than float64 descent can follow,
    # so no numerical test can then tell a minimum from a valley floor.
    with torch.no_grad():
        for p in v.parameters():
            p.mul_(2.0)
    return v


@pytest.mark.parametrize("weights", ["random", "large", "fitted"])
def test_polarnet_has_one_minimum_and_no_other_critical_point(weights):
    v = build("polarnet", 2)
    if weights == "large":
        _large(v)
    if weights == "fitted":
        _fit(v)
    box = Box((-1.0, -1.0), (1.0, 1.0))
    assert local_minima(v, box, points_per_axis=201, exclude_radius=1e-2) == []
    grid = box.grid(201)
    assert (v(grid)[grid.norm(dim=-1) > 0] > 0).all()  # the one minimum: V(0) = 0 < V elsewhere
    assert critical_points(v, box, exclude_radius=1e-2) == []
    grid = box.grid(101)
    g = v.grad(grid).norm(dim=-1)
    assert (g[grid.norm(dim=-1) > 1e-3] > 0).all()


def test_baseline_fitted_to_multi_minimum_target_has_spurious_minima():
    # the same detectors find what PolarNet cannot have: they are not vacuous
    v = _fit(build("quadratic_form", 2))
    box = Box((-1.0, -1.0), (1.0, 1.0))
    assert len(local_minima(v, box, points_per_axis=201, exclude_radius=0.1)) >= 1
    assert any(p.kind == "min" for p in critical_points(v, box, exclude_radius=0.1))

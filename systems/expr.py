"""A small namespace of elementary operations that symbolic dynamics are written against.

A system writes its dynamics once, as ``f_symbolic(x, u, ops)``, where ``x`` and ``u`` are lists
of scalars and ``ops`` is one of the namespaces here (or the interval / jet namespaces in
``falsifiers.interval``). Scalars support ``+ - *``, unary ``-`` and division by a number; every
other operation goes through ``ops``:

    ``sin cos exp tanh softplus abs sqrt square reciprocal`` (``softplus(z) = log(1 + e^z)``),
    ``where(lt(a, b), p, q, c1=False)``,
    ``clamp(a, lo, hi)``, ``stack(list) -> vector``, ``unstack(vector) -> list``,
    ``linear(vector, W, b) -> vector``, ``cat(list of vectors)``, ``take(vector, indices)``,
    ``sum(vector) -> scalar``, ``centred(fn, vector) = fn(vector, ops) - fn(0, ops)``,
    ``track(vector) -> vector``.

``track(v)`` is the identity. A namespace that encloses values with a remainder
(``falsifiers.affine``) makes each entry's remainder a variable of its own there, which later
operations carry with its sign; networks call it between their layers, so that a layer's
relaxation error can cancel in the next layer instead of being added up in absolute value.

Piecewise functions. ``where`` must define a continuous function: its branches agree where
the condition switches (``check_where_continuity`` tests this on sampled segments, and
``systems.check_system`` and the certificate run it). The verifiers then treat the switch as a
kink: values and gradients are the hull of the branches', the second derivative is unbounded on
boxes where the switch can happen. ``c1=True`` declares that the first derivatives agree at the
switch as well (``paper_eq12``'s ``g``), which keeps the hull of the branches' second
derivatives; the same check then tests the derivatives. ``clamp`` is always a kink.

``centred(fn, x)`` is ``fn(x, ops) - fn(0, ops)`` with ``fn(vector, ops)`` written against any
namespace (each namespace picks the one it evaluates the constant ``fn(0)`` in). It states
that a network is re-centred at the origin, so that its value at 0 is exactly 0 in real
arithmetic (a subtracted, rounded constant would leave ~1e-16 there), and the certificate can
prove ``u(0) = 0`` and ``V(0) = 0``.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch

__all__ = ["TorchOps", "ObjectOps", "sympy_ops", "TORCH", "check_where_continuity"]


class TorchOps:
    """The namespace over torch tensors: scalars are tensors of shape ``(*,)``, vectors ``(*, k)``."""

    name = "torch"

    sin = staticmethod(torch.sin)
    cos = staticmethod(torch.cos)
    exp = staticmethod(torch.exp)
    tanh = staticmethod(torch.tanh)
    abs = staticmethod(torch.abs)
    sqrt = staticmethod(torch.sqrt)
    reciprocal = staticmethod(torch.reciprocal)

    @staticmethod
    def softplus(a):
        return torch.logaddexp(a, torch.zeros_like(a))  # log(1 + e^a), accurate for every a

    @staticmethod
    def square(a):
        return a * a

    @staticmethod
    def lt(a, b):
        # a Python number meets a tensor at the tensor's precision (torch.as_tensor(0.3) would be
        # float32, and a float64 state would switch at float32(0.3) instead of at 0.3)
        if not isinstance(a, torch.Tensor) and not isinstance(b, torch.Tensor):
            return torch.tensor(a < b)
        return a < b

    @staticmethod
    def where(cond, a, b, c1=False):
        ref = a if isinstance(a, torch.Tensor) else b
        if isinstance(ref, torch.Tensor):
            a = torch.as_tensor(a, dtype=ref.dtype, device=ref.device)
            b = torch.as_tensor(b, dtype=ref.dtype, device=ref.device)
        return torch.where(cond, torch.as_tensor(a), torch.as_tensor(b))

    @staticmethod
    def clamp(a, lo, hi):
        return torch.clamp(a, lo, hi)

    def centred(self, fn, v):
        return fn(v, self) - fn(v.new_zeros(v.shape[-1:]), self)

    @staticmethod
    def track(v):
        return v

    @staticmethod
    def stack(items: Sequence[Any]):
        ref = next((t for t in items if isinstance(t, torch.Tensor)), None)
        if ref is None:
            return torch.tensor(list(items), dtype=torch.float64)
        items = [t if isinstance(t, torch.Tensor) else torch.full_like(ref, float(t)) for t in items]
        items = torch.broadcast_tensors(*items)
        return torch.stack(items, dim=-1)

    @staticmethod
    def unstack(v):
        return list(torch.unbind(v, dim=-1))

    @staticmethod
    def linear(v, weight, bias=None):
        w = torch.as_tensor(weight, dtype=v.dtype, device=v.device)
        out = v @ w.T
        if bias is not None:
            out = out + torch.as_tensor(bias, dtype=v.dtype, device=v.device)
        return out

    @staticmethod
    def cat(vectors):
        return torch.cat(list(vectors), dim=-1)

    @staticmethod
    def take(v, indices):
        return v[..., list(indices)]

    @staticmethod
    def sum(v):
        return v.sum(dim=-1)


TORCH = TorchOps()


class ObjectOps:
    """A namespace over scalar expression objects (sympy, dReal): vectors are numpy object arrays.

    Arguments:
        name: a label (``"sympy"``, ``"dreal"``).
        fns: a mapping with ``sin cos exp tanh softplus abs sqrt`` and ``ite(cond, a, b)``.
    """

    def __init__(self, name: str, fns: dict):
        self.name = name
        self._f = fns
        for key in ("sin", "cos", "exp", "tanh", "softplus", "abs", "sqrt"):
            setattr(self, key, self._lift(fns[key]))

    def _lift(self, fn):
        def apply(a):
            if isinstance(a, np.ndarray):
                return np.array([fn(e) for e in a], dtype=object)
            return fn(a)

        return apply

    @staticmethod
    def square(a):
        return a * a

    @staticmethod
    def reciprocal(a):
        return 1 / a

    @staticmethod
    def lt(a, b):
        return a < b

    def where(self, cond, a, b, c1=False):
        return self._f["ite"](cond, a, b)

    def centred(self, fn, v):
        return fn(v, self) - fn(np.array([0 * e for e in v], dtype=object), self)

    @staticmethod
    def track(v):
        return v

    def clamp(self, a, lo, hi):
        if isinstance(a, np.ndarray):
            return np.array([self.clamp(e, lo, hi) for e in a], dtype=object)
        return self.where(self.lt(a, lo), lo, self.where(self.lt(hi, a), hi, a))

    @staticmethod
    def stack(items):
        return np.array(list(items), dtype=object)

    @staticmethod
    def unstack(v):
        return list(v)

    @staticmethod
    def linear(v, weight, bias=None):
        w = np.asarray(weight, dtype=float)
        out = np.array([sum(float(w[j, k]) * v[k] for k in range(w.shape[1]) if w[j, k] != 0.0)
                        for j in range(w.shape[0])], dtype=object)
        if bias is not None:
            out = out + np.asarray(bias, dtype=float)
        return out

    @staticmethod
    def cat(vectors):
        return np.concatenate([np.asarray(v, dtype=object) for v in vectors])

    @staticmethod
    def take(v, indices):
        return np.array([v[i] for i in indices], dtype=object)

    @staticmethod
    def sum(v):
        total = 0
        for e in v:
            total = total + e
        return total


class _RecordingOps(TorchOps):
    """The torch namespace that keeps the condition and branches of every ``where`` call."""

    def __init__(self):
        self.calls = []

    def where(self, cond, a, b, c1=False):
        out = TorchOps.where(cond, a, b)
        a = torch.as_tensor(a, dtype=out.dtype) if not isinstance(a, torch.Tensor) else a
        b = torch.as_tensor(b, dtype=out.dtype) if not isinstance(b, torch.Tensor) else b
        self.calls.append((torch.as_tensor(cond), a, b, bool(c1)))
        return out


def _calls(fn, z):
    rec = _RecordingOps()
    fn(z, rec)
    out = []
    for cond, a, b, c1 in rec.calls:
        if cond.dim() == 0 or cond.shape[0] != z.shape[0]:  # a constant condition never switches
            out.append(None)
            continue
        cond, a, b = torch.broadcast_tensors(cond, a, b)
        out.append((cond.reshape(len(z), -1), a.reshape(len(z), -1), b.reshape(len(z), -1), c1))
    return out


def check_where_continuity(fn, lower, upper, n_segments: int = 512, seed: int = 0, rtol: float = 1e-8,
                           grad_rtol: float = 1e-6, what: str = "the function") -> str | None:
    """Test that every ``where`` in ``fn`` is continuous (and C^1 where it says ``c1=True``).

    Random segments of the box ``[lower, upper]`` (and segments through the origin) are
    bisected to the points where a ``where``'s condition switches; there its two branches must
    agree (and, with ``c1=True``, so must their gradients). This is a sampled test, not a proof:
    the verifiers assume what it checks.

    Arguments:
        fn: ``fn(z, ops) -> tensor`` with ``z`` of shape ``(N, d)`` and a result of shape ``(N, *)``.
        lower, upper: the box, ``d`` numbers each.

    Returns:
        ``None`` when every switch found passes, else a message naming the point.
    """
    lo = torch.as_tensor(lower, dtype=torch.float64)
    hi = torch.as_tensor(upper, dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    d = len(lo)
    a = lo + (hi - lo) * torch.rand(n_segments, d, generator=gen, dtype=torch.float64)
    b = lo + (hi - lo) * torch.rand(n_segments, d, generator=gen, dtype=torch.float64)
    b[: n_segments // 4] = -a[: n_segments // 4].clamp(-hi.abs().min(), hi.abs().min())  # through 0
    with torch.no_grad():
        ca, cb = _calls(fn, a), _calls(fn, b)
    if len(ca) != len(cb):
        return f"{what} calls where a different number of times at different points"
    for k, (ra, rb) in enumerate(zip(ca, cb)):
        if ra is None or rb is None:
            continue
        rows, comps = (ra[0] != rb[0]).nonzero(as_tuple=True)
        if not len(rows):
            continue
        za, zb, side = a[rows], b[rows], ra[0][rows, comps]
        tl = torch.zeros(len(rows), 1, dtype=torch.float64)
        th = torch.ones(len(rows), 1, dtype=torch.float64)
        with torch.no_grad():
            for _ in range(60):
                tm = 0.5 * (tl + th)
                cm = _calls(fn, za + tm * (zb - za))[k][0][torch.arange(len(rows)), comps]
                same = (cm == side)[:, None]
                tl, th = torch.where(same, tm, tl), torch.where(same, th, tm)
        z = (za + tl * (zb - za)).requires_grad_(True)
        with torch.enable_grad():
            cond, va, vb, c1 = _calls(fn, z)[k]
            pick = torch.arange(len(rows))
            va, vb = va[pick, comps], vb[pick, comps]
            gap = (va - vb).abs().detach()
            bad = gap > rtol * (1 + va.detach().abs() + vb.detach().abs())
            if bad.any():
                i = int(bad.nonzero()[0])
                return (f"{what} is discontinuous at z={z[i].detach().tolist()}: the branches of its where "
                        f"(call {k + 1}) differ by {float(gap[i]):.3g} where the condition switches; a where "
                        "must define a continuous function (make the branches agree at the switch)")
            if c1:
                grads = []
                for v in (va, vb):
                    g = torch.autograd.grad(v.sum(), z, retain_graph=True, allow_unused=True)[0] \
                        if v.requires_grad else None
                    grads.append(torch.zeros_like(z) if g is None else g)
                gap = (grads[0] - grads[1]).abs().max(-1).values
                scale = 1 + grads[0].abs().max(-1).values + grads[1].abs().max(-1).values
                bad = gap > grad_rtol * scale
                if bad.any():
                    i = int(bad.nonzero()[0])
                    return (f"{what} declares where(..., c1=True) (call {k + 1}) but the branches' gradients "
                            f"differ by {float(gap[i]):.3g} at z={z[i].detach().tolist()}, where the condition "
                            "switches: drop c1=True (the verifier then treats the switch as a kink) or make "
                            "the derivatives agree")
    return None


def sympy_ops() -> ObjectOps:
    """The namespace that builds sympy expressions (always available)."""
    import sympy

    return ObjectOps("sympy", {
        "sin": sympy.sin, "cos": sympy.cos, "exp": sympy.exp, "tanh": sympy.tanh,
        "softplus": lambda z: sympy.log(1 + sympy.exp(z)), "abs": sympy.Abs, "sqrt": sympy.sqrt,
        "ite": lambda c, a, b: sympy.Piecewise((a, c), (b, True)),
    })


PI = math.pi

"""Interval arithmetic in float64 with outward rounding, and Taylor jets over intervals.

``Interval(lo, hi)`` holds two float64 tensors of any (broadcastable) shape; every operation
widens its result outward by one ulp per rounding step (``torch.nextafter``), and the
transcendental functions by a further few ulp, so every result encloses the exact value of the
operation on every point of its arguments. ``INTERVAL`` is the ``systems.expr`` namespace over
intervals, so any system, V network or controller written against that namespace is bounded
without code of its own.

``Jet`` carries a value with its gradient (and optionally Hessian) with respect to the ``n``
state coordinates, over intervals: evaluated on a box, it encloses the derivatives of the
function over the box — what the mean-value form and the local certificate need.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from nlc_registry import RunFailure

__all__ = ["Interval", "INTERVAL", "Jet", "JetOps", "UndefinedOnBox", "nan_to"]


class UndefinedOnBox(RunFailure, ValueError):
    """An operation met an argument where it is not defined (``sqrt`` below 0, ``1/x`` across 0)."""

_INF = math.inf
_TRANSCENDENTAL_ULPS = 4  # libm tanh/exp/sin are faithful to a few ulp; widen by more than that
_EPS = float(np.finfo(np.float64).eps)
_TINY = float(np.finfo(np.float64).tiny)


def nan_to(x: torch.Tensor, value: float) -> torch.Tensor:
    """``x`` with its NaNs (``inf - inf``, ``0 * inf``) replaced by ``value`` and its infinities
    kept (``torch.nan_to_num``'s defaults would turn ``inf`` into the largest float: a finite
    upper bound of an unbounded quantity; here they are given as the infinities themselves)."""
    return torch.nan_to_num(x, nan=value, posinf=_INF, neginf=-_INF)


# the targets of nextafter as 0-dim tensors: they broadcast against a tensor on any device, and
# save the full tensor of infinities that every rounding step would otherwise allocate
_NEG_INF_T = torch.tensor(-math.inf, dtype=torch.float64)
_POS_INF_T = torch.tensor(math.inf, dtype=torch.float64)


def _down(x):
    return torch.nextafter(x, _NEG_INF_T)


def _up(x):
    return torch.nextafter(x, _POS_INF_T)


def _widen(lo, hi, ulps: int):
    pad_lo = lo.abs() * (ulps * _EPS) + _TINY
    pad_hi = hi.abs() * (ulps * _EPS) + _TINY
    return lo - pad_lo, hi + pad_hi


def _t(x, like=None):
    """``x`` as a float64 tensor; a number or an array is made on the device of ``like`` (a
    tensor) where one is given, so that constants meet the boxes on the boxes' device."""
    if isinstance(x, torch.Tensor):
        if like is not None and x.device != like.device:
            x = x.to(like.device)
        return x if x.dtype == torch.float64 else x.to(torch.float64)
    return torch.as_tensor(x, dtype=torch.float64, device=None if like is None else like.device)


class Interval:
    """A tensor of closed intervals ``[lo, hi]`` (float64)."""

    __array_priority__ = 1000  # numpy scalars defer to our __radd__ etc.

    def __init__(self, lo, hi=None):
        lo = _t(lo)
        hi = lo if hi is None else _t(hi)
        if lo.shape != hi.shape:
            lo, hi = torch.broadcast_tensors(lo, hi)
        self.lo, self.hi = lo, hi

    @classmethod
    def point(cls, x):
        x = _t(x)
        return cls(x, x)

    # -- shape ---------------------------------------------------------------------------------
    @property
    def shape(self):
        return self.lo.shape

    @property
    def device(self):
        return self.lo.device

    def __getitem__(self, idx):
        return Interval(self.lo[idx], self.hi[idx])

    def unsqueeze(self, dim):
        return Interval(self.lo.unsqueeze(dim), self.hi.unsqueeze(dim))

    def sum(self, dim):
        # a sum of k terms rounds k times: widen by k ulp of the magnitude
        k = self.lo.shape[dim]
        lo, hi = self.lo.sum(dim), self.hi.sum(dim)
        mag = torch.maximum(self.lo.abs(), self.hi.abs()).sum(dim)
        pad = mag * (k * _EPS) + _TINY
        return Interval(lo - pad, hi + pad)

    def width(self):
        return self.hi - self.lo

    def mid(self):
        return 0.5 * (self.lo + self.hi)

    def mag(self):
        return torch.maximum(self.lo.abs(), self.hi.abs())

    def contains(self, x) -> torch.Tensor:
        x = _t(x)
        return (self.lo <= x) & (x <= self.hi)

    def hull(self, other: "Interval") -> "Interval":
        return Interval(torch.minimum(self.lo, other.lo), torch.maximum(self.hi, other.hi))

    def __repr__(self):
        return f"Interval(lo={self.lo}, hi={self.hi})"

    # -- arithmetic ------------------------------------------------------------------------------
    @staticmethod
    def _lift(other, like=None):
        """``other`` as an interval (a number: a point, on the device of the tensor ``like``)."""
        return other if isinstance(other, Interval) else Interval.point(_t(other, like))

    def const(self, value):
        """The exact constant ``value`` (a float64 tensor) as an enclosure of this kind."""
        return Interval.point(value)

    def zeros_like(self):
        return Interval.point(torch.zeros_like(self.lo))

    def full_like(self, value):
        return Interval.point(torch.full_like(self.lo, float(value)))

    @staticmethod
    def cat_along(items, axis):
        return Interval(torch.cat([i.lo for i in items], axis), torch.cat([i.hi for i in items], axis))

    @staticmethod
    def stack_along(items, axis):
        return _stack_axis(items, axis)

    def take_along(self, indices, axis):
        idx = torch.as_tensor(list(indices), dtype=torch.long, device=self.lo.device)
        return Interval(self.lo.index_select(axis % self.lo.dim(), idx), self.hi.index_select(axis % self.hi.dim(), idx))

    def linear_along(self, weight, bias=None, axis=-1):
        return linear_along(self, weight, bias, axis)

    def __add__(self, other):
        if getattr(other, "_outranks_interval", False):
            return NotImplemented  # an affine model: its own operator encloses the result
        o = self._lift(other, self.lo)
        return Interval(_down(self.lo + o.lo), _up(self.hi + o.hi))

    __radd__ = __add__

    def __neg__(self):
        return Interval(-self.hi, -self.lo)

    def __sub__(self, other):
        if getattr(other, "_outranks_interval", False):
            return NotImplemented
        o = self._lift(other, self.lo)
        return Interval(_down(self.lo - o.hi), _up(self.hi - o.lo))

    def __rsub__(self, other):
        return self._lift(other, self.lo) - self

    def __mul__(self, other):
        if getattr(other, "_outranks_interval", False):
            return NotImplemented
        if not isinstance(other, Interval):
            c = _t(other, self.lo)
            a, b = self.lo * c, self.hi * c
            return Interval(_down(torch.minimum(a, b)), _up(torch.maximum(a, b)))
        p = torch.stack(torch.broadcast_tensors(self.lo * other.lo, self.lo * other.hi,
                                                self.hi * other.lo, self.hi * other.hi))
        return Interval(_down(p.min(0).values), _up(p.max(0).values))

    __rmul__ = __mul__

    def __truediv__(self, other):
        if getattr(other, "_outranks_interval", False):
            return NotImplemented
        if isinstance(other, Interval):
            return self * INTERVAL.reciprocal(other)
        c = float(other)
        if c == 0:
            raise ZeroDivisionError("interval division by zero")
        a, b = self.lo / c, self.hi / c
        return Interval(_down(torch.minimum(a, b)), _up(torch.maximum(a, b)))


def _monotone(fn, x: Interval, increasing=True, ulps=_TRANSCENDENTAL_ULPS):
    a, b = fn(x.lo), fn(x.hi)
    lo, hi = (a, b) if increasing else (b, a)
    lo, hi = _widen(lo, hi, ulps)
    return Interval(lo, hi)


def _periodic_extrema(x: Interval, phase: float):
    """Whether ``x`` contains ``phase + 2 pi k`` for some integer ``k`` (with a safety margin)."""
    two_pi = 2 * math.pi
    k = torch.ceil((x.lo - phase) / two_pi - 1e-12)
    return phase + two_pi * k <= x.hi + 1e-12


class IntervalOps:
    """The ``systems.expr`` namespace over :class:`Interval` (scalars ``(B,)``, vectors ``(B, k)``)."""

    name = "interval"

    @staticmethod
    def exp(x):
        out = _monotone(torch.exp, x)
        return Interval(torch.clamp(out.lo, min=0.0), out.hi)

    @staticmethod
    def tanh(x):
        out = _monotone(torch.tanh, x)
        return Interval(torch.clamp(out.lo, min=-1.0), torch.clamp(out.hi, max=1.0))

    def tanh_pair(self, x):
        """``(tanh(x), 1 - tanh(x)^2)``: what :class:`JetOps` asks of its base for tanh and its
        derivative (a relaxation may enclose the derivative as one function, sharing the work)."""
        t = self.tanh(x)
        return t, 1.0 - self.square(t)

    @staticmethod
    def softplus(x):
        # log(1 + e^z) is increasing; torch.logaddexp is faithful to a few ulp
        out = _monotone(lambda t: torch.logaddexp(t, torch.zeros_like(t)), x)
        return Interval(torch.clamp(out.lo, min=0.0), out.hi)

    @staticmethod
    def sqrt(x):
        if (x.lo < 0).any():
            raise UndefinedOnBox("interval sqrt of an interval reaching below 0: the symbolic form takes sqrt of a "
                                 "quantity that can be negative on the verified box (bound its argument away from 0)")
        out = _monotone(torch.sqrt, x)
        return Interval(torch.clamp(out.lo, min=0.0), out.hi)

    @staticmethod
    def sin(x):
        a, b = torch.sin(x.lo), torch.sin(x.hi)
        lo, hi = _widen(torch.minimum(a, b), torch.maximum(a, b), _TRANSCENDENTAL_ULPS)
        full = x.width() >= 2 * math.pi
        hi = torch.where(full | _periodic_extrema(x, math.pi / 2), torch.ones_like(hi), hi)
        lo = torch.where(full | _periodic_extrema(x, -math.pi / 2), -torch.ones_like(lo), lo)
        return Interval(torch.clamp(lo, min=-1.0), torch.clamp(hi, max=1.0))

    @staticmethod
    def cos(x):
        a, b = torch.cos(x.lo), torch.cos(x.hi)
        lo, hi = _widen(torch.minimum(a, b), torch.maximum(a, b), _TRANSCENDENTAL_ULPS)
        full = x.width() >= 2 * math.pi
        hi = torch.where(full | _periodic_extrema(x, 0.0), torch.ones_like(hi), hi)
        lo = torch.where(full | _periodic_extrema(x, math.pi), -torch.ones_like(lo), lo)
        return Interval(torch.clamp(lo, min=-1.0), torch.clamp(hi, max=1.0))

    @staticmethod
    def abs(x):
        lo = torch.where(x.lo > 0, x.lo, torch.where(x.hi < 0, -x.hi, torch.zeros_like(x.lo)))
        return Interval(lo, x.mag())

    @staticmethod
    def square(x):
        sq = Interval(*torch.broadcast_tensors(x.lo * x.lo, x.hi * x.hi))
        lo = torch.where((x.lo <= 0) & (x.hi >= 0), torch.zeros_like(sq.lo), torch.minimum(sq.lo, sq.hi))
        return Interval(torch.clamp(_down(lo), min=0.0), _up(torch.maximum(sq.lo, sq.hi)))

    @staticmethod
    def reciprocal(x):
        if ((x.lo <= 0) & (x.hi >= 0)).any():
            raise UndefinedOnBox("interval reciprocal of an interval containing 0: the symbolic form divides by a "
                                 "quantity that can be 0 on the verified box (bound it away from 0)")
        return Interval(_down(1.0 / x.hi), _up(1.0 / x.lo))

    @staticmethod
    def lt(a, b):
        """Three-valued ``a < b``: a pair of masks ``(surely, possibly)``."""
        like = _like(a, b)
        a = Interval._lift(a, like)
        b = Interval._lift(b, like)
        return (a.hi < b.lo, a.lo < b.hi)

    @staticmethod
    def where(cond, a, b, c1=False):
        surely, possibly = cond
        like = _like(a, b)
        a, b = Interval._lift(a, like), Interval._lift(b, like)
        h = a.hull(b)
        lo = torch.where(surely, a.lo, torch.where(possibly, h.lo, b.lo))
        hi = torch.where(surely, a.hi, torch.where(possibly, h.hi, b.hi))
        return Interval(lo, hi)

    @staticmethod
    def clamp(a, lo, hi):
        return Interval(torch.clamp(a.lo, lo, hi), torch.clamp(a.hi, lo, hi))

    @staticmethod
    def track(v):
        return v  # no remainder to keep

    def centred(self, fn, v):
        n = v.shape[-1]
        return fn(v, self) - fn(Interval.point(torch.zeros(1, n, dtype=torch.float64, device=v.lo.device)), self)

    @staticmethod
    def stack(items):
        ref = next(i for i in items if isinstance(i, Interval))
        items = [i if isinstance(i, Interval) else Interval.point(torch.full_like(ref.lo, float(i))) for i in items]
        los = torch.broadcast_tensors(*[i.lo for i in items])
        his = torch.broadcast_tensors(*[i.hi for i in items])
        return Interval(torch.stack(los, -1), torch.stack(his, -1))

    @staticmethod
    def unstack(v):
        return [v[..., i] for i in range(v.shape[-1])]

    @staticmethod
    def linear(v, weight, bias=None):
        return linear_along(v, weight, bias, axis=-1)

    @staticmethod
    def cat(vectors):
        return Interval(torch.cat([v.lo for v in vectors], -1), torch.cat([v.hi for v in vectors], -1))

    @staticmethod
    def take(v, indices):
        idx = list(indices)
        return Interval(v.lo[..., idx], v.hi[..., idx])

    @staticmethod
    def sum(v):
        return v.sum(-1)


def _like(*items):
    """The ``lo`` tensor of the first interval among ``items`` (the device constants are made on)."""
    return next((i.lo for i in items if isinstance(i, Interval)), None)


def _weights(w, like: torch.Tensor) -> torch.Tensor:
    """A layer's weights (a tensor, an array or nested lists) as float64 on the device of ``like``."""
    if isinstance(w, torch.Tensor):
        return w.detach().to(dtype=torch.float64, device=like.device)
    return torch.as_tensor(np.asarray(w, dtype=np.float64), device=like.device)


def linear_along(v: Interval, weight, bias=None, axis: int = -1) -> Interval:
    """``W v + b`` applied along ``axis`` of an interval tensor (centre-radius form).

    Rounding: the centre product and the radius product each carry at most ``(k + 2) eps``
    relative error of ``|W| (|c| + r)``; that bound is added to the radius."""
    lo, hi = v.lo.movedim(axis, -1), v.hi.movedim(axis, -1)
    W = _weights(weight, lo)
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
    r = _up(torch.maximum(hi - c, c - lo))  # covers both ends although c itself is rounded
    absW = W.abs()
    center = c @ W.T
    radius = r @ absW.T
    k = W.shape[1]
    err = ((c.abs() + r) @ absW.T) * ((k + 2) * _EPS) + _TINY
    rad = radius + err
    if bias is not None:
        b = _weights(bias, lo)
        center = center + b
        rad = rad + (center.abs() + b.abs()) * _EPS
    rad = rad * (1 + 4 * _EPS)
    out = Interval(center - rad, center + rad)
    return Interval(out.lo.movedim(-1, axis), out.hi.movedim(-1, axis))


INTERVAL = IntervalOps()


# -- jets --------------------------------------------------------------------------------------
class Jet:
    """Value with gradient (and Hessian when ``order == 2``) over the ``n`` state coordinates.

    ``v``: Interval of shape ``S``; ``g``: ``S + (n,)``; ``h``: ``S + (n, n)`` or ``None``.
    For vectors, ``S = (B, k)`` and the component axis is the last axis of ``S``.
    """

    __array_priority__ = 1000

    def __init__(self, v: Interval, g: Interval, h: Interval | None = None):
        self.v, self.g, self.h = v, g, h

    @classmethod
    def variables(cls, box, order: int = 2) -> "Jet":
        """The identity jet on a box ``(B, n)``: value the box (an ``Interval``, or any enclosure
        with the same methods, such as ``falsifiers.affine.Affine``), gradient ``I``, Hessian 0."""
        B, n = box.shape
        dev = box.device
        g = box.const(torch.eye(n, dtype=torch.float64, device=dev).expand(B, n, n))
        h = box.const(torch.zeros(B, n, n, n, dtype=torch.float64, device=dev)) if order == 2 else None
        return cls(box, g, h)

    @property
    def order(self):
        return 1 if self.h is None else 2

    def _const(self, c):
        zero_g = self.g.zeros_like()
        zero_h = None if self.h is None else self.h.zeros_like()
        val = c if hasattr(c, "zeros_like") else self.v.full_like(c)  # an enclosure, or a number
        return Jet(val, zero_g, zero_h)

    def _lift(self, other):
        return other if isinstance(other, Jet) else self._const(other)

    def __getitem__(self, idx):
        # idx selects along the value axes; applies to g and h with their trailing axes kept
        if not (isinstance(idx, tuple) and idx[0] is Ellipsis):
            raise IndexError("Jet supports x[..., i] indexing only")
        tail = idx[1:]
        g = self.g[(Ellipsis, *tail, slice(None))]
        h = None if self.h is None else self.h[(Ellipsis, *tail, slice(None), slice(None))]
        return Jet(self.v[idx], g, h)

    def __add__(self, other):
        o = self._lift(other)
        return Jet(self.v + o.v, self.g + o.g, None if self.h is None else self.h + o.h)

    __radd__ = __add__

    def __neg__(self):
        return Jet(-self.v, -self.g, None if self.h is None else -self.h)

    def __sub__(self, other):
        return self + (-self._lift(other))

    def __rsub__(self, other):
        return self._lift(other) - self

    def __mul__(self, other):
        if not isinstance(other, Jet):
            c = other
            return Jet(self.v * c, self.g * c, None if self.h is None else self.h * c)
        a, b = self, other
        v = a.v * b.v
        g = a.g * b.v.unsqueeze(-1) + b.g * a.v.unsqueeze(-1)
        h = None
        if a.h is not None:
            outer = a.g.unsqueeze(-1) * b.g.unsqueeze(-2)
            outer_t = b.g.unsqueeze(-1) * a.g.unsqueeze(-2)
            h = a.h * b.v.unsqueeze(-1).unsqueeze(-1) + b.h * a.v.unsqueeze(-1).unsqueeze(-1) + outer + outer_t
        return Jet(v, g, h)

    __rmul__ = __mul__

    def __truediv__(self, c):
        # interval division by the constant itself: x * fl(1/c) is not an enclosure of x / c
        c = float(c)
        return Jet(self.v / c, self.g / c, None if self.h is None else self.h / c)

    def unary(self, f0: Interval, f1: Interval, f2: Interval | None) -> "Jet":
        g = self.g * f1.unsqueeze(-1)
        h = None
        if self.h is not None:
            h = self.g.unsqueeze(-1) * self.g.unsqueeze(-2) * f2.unsqueeze(-1).unsqueeze(-1) \
                + self.h * f1.unsqueeze(-1).unsqueeze(-1)
        return Jet(f0, g, h)


def sigmoid_in(ops, x):
    """``sigmoid(x) = (1 + tanh(x / 2)) / 2`` in the namespace ``ops`` (softplus' derivative)."""
    return ops.tanh(x * 0.5) * 0.5 + 0.5


class JetOps:
    """The ``systems.expr`` namespace over :class:`Jet`, with values and derivatives in the
    namespace ``base`` (intervals by default; ``falsifiers.affine.AFFINE`` for linear relaxations).
    Besides the ``systems.expr`` operations a base provides ``tanh_pair`` (tanh and its derivative)."""

    def __init__(self, base=INTERVAL):
        self.I = base
        self.name = f"{base.name}-jet"

    def tanh(self, x):
        t, d1 = self.I.tanh_pair(x.v)
        return x.unary(t, d1, -2.0 * t * d1 if x.h is not None else None)

    def exp(self, x):
        e = self.I.exp(x.v)
        return x.unary(e, e, e)

    def softplus(self, x):
        # softplus' = sigmoid(z) = (1 + tanh(z / 2)) / 2, softplus'' = sigmoid (1 - sigmoid)
        s = sigmoid_in(self.I, x.v)
        return x.unary(self.I.softplus(x.v), s, s * (1.0 - s) if x.h is not None else None)

    def sin(self, x):
        s, c = self.I.sin(x.v), self.I.cos(x.v)
        return x.unary(s, c, -s)

    def cos(self, x):
        s, c = self.I.sin(x.v), self.I.cos(x.v)
        return x.unary(c, -s, -c)

    def abs(self, x):
        a = self.I.abs(x.v)
        one = torch.ones_like(x.v.lo)
        sign = Interval(torch.where(x.v.lo > 0, one, -one), torch.where(x.v.hi < 0, -one, one))
        out = x.unary(a, sign, Interval.point(torch.zeros_like(x.v.lo)))
        if out.h is not None:
            # the gradient jumps at the kink: no finite Hessian encloses it there, and the
            # centred form that integrates the Hessian must not be used on such boxes
            out.h = _unbounded_where(out.h, (x.v.lo <= 0) & (x.v.hi >= 0))
        return out

    def square(self, x):
        # the value as a square (>= 0 across 0, where x.v * x.v would reach below 0), the
        # derivatives as the product rule's
        if not isinstance(x, Jet):
            return self.I.square(x)
        sq = x * x
        return Jet(self.I.square(x.v), sq.g, sq.h)

    def sqrt(self, x):
        s = self.I.sqrt(x.v)
        d1 = 0.5 * self.I.reciprocal(s)
        return x.unary(s, d1, -0.5 * d1 * self.I.reciprocal(x.v) if x.h is not None else None)

    def reciprocal(self, x):
        r = self.I.reciprocal(x.v)
        r2 = self.I.square(r)
        return x.unary(r, -r2, 2.0 * r2 * r if x.h is not None else None)

    def lt(self, a, b):
        av = a.v if isinstance(a, Jet) else a
        bv = b.v if isinstance(b, Jet) else b
        return self.I.lt(av, bv)

    def where(self, cond, a, b, c1=False):
        """The hull of the branches where the switch can happen. Values and gradients are
        enclosed by the hull for a continuous function (the premise ``check_where_continuity``
        tests); the second derivative is not, unless the branches also agree to first order
        (``c1=True``): a kink's gradient jumps, so no finite Hessian holds across it."""
        ref = a if isinstance(a, Jet) else b
        a, b = ref._lift(a), ref._lift(b)
        surely, possibly = cond
        w = lambda p, q, extra: self.I.where((_bcast(surely, extra), _bcast(possibly, extra)), p, q)
        h = None if a.h is None else w(a.h, b.h, 2)
        if h is not None and not c1:
            h = _unbounded_where(h, possibly & ~surely)
        return Jet(w(a.v, b.v, 0), w(a.g, b.g, 1), h)

    def clamp(self, a, lo, hi):
        # derivatives as the kinked where; the value by the base's clamp, so that it is the
        # value every other phase of a certificate reads (and [clamp(lo), clamp(hi)], tighter)
        out = self.where(self.lt(a, lo), lo, self.where(self.lt(hi, a), hi, a))
        return Jet(self.I.clamp(a.v, lo, hi), out.g, out.h)

    def track(self, x):
        """The base namespace's ``track`` on the values and on the first derivatives (each
        entry's remainder a symbol of its own); a Hessian keeps its remainders. Tracking the
        derivatives too took the 3-state ``nonpoly2`` PolarNet certificate from 28,636 boxes to
        6,716 (14.0 s to 7.6 s) and the committed 4-state example from 46,640 to 37,712 (20.3 s
        to 22.3 s): the flow's Jacobian entries otherwise add up their remainders through
        ``|W|`` at every layer (``benchmarks/README.md``, "Derivatives' remainders made
        symbols"; an earlier measurement, before the fuller batches and the box QP, had 8%
        fewer boxes for 2.8x the time on the 4-state example)."""
        return Jet(self.I.track(x.v), self.I.track(x.g), x.h)

    def centred(self, fn, x):
        # the zero of the vector fn is given (its length, x.v's last axis), not of the state
        # (x.g's last axis): on a sub-vector they differ, and fn(0) would be another constant
        k = x.v.shape[-1]
        return fn(x, self) - fn(Interval.point(torch.zeros(1, k, dtype=torch.float64, device=x.v.device)), INTERVAL)

    def stack(self, items):
        ref = next(i for i in items if isinstance(i, Jet))
        items = [ref._lift(i) for i in items]
        v = self.I.stack([i.v for i in items])
        g = type(ref.g).stack_along([i.g for i in items], -2)
        h = None if ref.h is None else type(ref.h).stack_along([i.h for i in items], -3)
        return Jet(v, g, h)

    def unstack(self, x):
        return [x[..., i] for i in range(x.v.shape[-1])]

    def linear(self, x, weight, bias=None):
        v = x.v.linear_along(weight, bias, -1)
        g = x.g.linear_along(weight, None, -2)
        h = None if x.h is None else x.h.linear_along(weight, None, -3)
        return Jet(v, g, h)

    def cat(self, xs):
        kind = type(xs[0].v)
        v = kind.cat_along([x.v for x in xs], -1)
        g = type(xs[0].g).cat_along([x.g for x in xs], -2)
        h = None if xs[0].h is None else type(xs[0].h).cat_along([x.h for x in xs], -3)
        return Jet(v, g, h)

    def take(self, x, indices):
        idx = list(indices)
        g = x.g.take_along(idx, -2)
        h = None if x.h is None else x.h.take_along(idx, -3)
        return Jet(x.v.take_along(idx, -1), g, h)

    def sum(self, x):
        h = None if x.h is None else x.h.sum(-3)
        return Jet(x.v.sum(-1), x.g.sum(-2), h)


def _unbounded_where(h: Interval, mask: torch.Tensor) -> Interval:
    """``h`` with ``(-inf, inf)`` in the entries whose value axes are flagged by ``mask``."""
    mask = torch.broadcast_to(mask[..., None, None], h.lo.shape)
    inf = torch.full_like(h.lo, math.inf)
    return Interval(torch.where(mask, -inf, h.lo), torch.where(mask, inf, h.hi))


def _bcast(mask, extra):
    for _ in range(extra):
        mask = mask.unsqueeze(-1)
    return mask


def _stack_axis(items, axis):
    los = torch.broadcast_tensors(*[i.lo for i in items])
    his = torch.broadcast_tensors(*[i.hi for i in items])
    return Interval(torch.stack(los, axis), torch.stack(his, axis))

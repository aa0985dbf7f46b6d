"""Point evaluation that keeps exact results exact: proves ``F(0) = 0`` and ``V(0) = 0``.

Interval arithmetic widens every result by an ulp, so it can enclose ``F(0)`` in
``[-1e-300, 1e-300]`` but never prove ``F(0) = 0``. ``EXACT`` is the ``systems.expr``
namespace over :class:`ExactInterval`: the same sound enclosures, except that a result is kept
as the point ``[r, r]`` when its inputs are points and the float operation is provably exact
(error-free transformations: Knuth's TwoSum, Dekker's TwoProduct), or when a special value
makes it so (``0 * finite``, ``sin 0``, ``exp 0``, ``centred(fn, 0)``). Any sound enclosure that
is a single point is the exact value, so ``[0, 0]`` at the end is a proof.

Example:
    >>> z = ExactInterval.point(torch.zeros(1, 2, dtype=torch.float64))
    >>> F0 = system.f_vector(z, controller.symbolic(z, EXACT), EXACT)
    >>> bool(((F0.lo == 0) & (F0.hi == 0)).all())
"""
from __future__ import annotations

import torch

from .interval import Interval, IntervalOps

__all__ = ["ExactInterval", "EXACT", "is_exact_zero"]

_SPLIT = 134217729.0  # 2^27 + 1 (Veltkamp splitting of a float64)
_SMALL = 2.0 ** -900  # below this, products may underflow and TwoProduct is not exact
_LARGE = 2.0 ** 500   # above this, the splitting may overflow


def _two_sum(a, b):
    s = a + b
    bb = s - a
    return s, (a - (s - bb)) + (b - bb)


def _split(a):
    c = _SPLIT * a
    hi = c - (c - a)
    return hi, a - hi


def _two_prod(a, b):
    """``(p, e)`` with ``p = fl(a b)`` and ``a b = p + e`` exactly, in the safe range."""
    p = a * b
    ah, al = _split(a)
    bh, bl = _split(b)
    e = al * bl - (((p - ah * bh) - al * bh) - ah * bl)
    # a product that underflows (to 0 or a subnormal) is not exact, whatever e says
    safe = (a.abs() < _LARGE) & (b.abs() < _LARGE) & ((p.abs() > _SMALL) | (a == 0) | (b == 0))
    return p, e, safe


def _point(x: Interval):
    return x.lo == x.hi


def _finite(x: Interval):
    return torch.isfinite(x.lo) & torch.isfinite(x.hi)


def _keep(sound: Interval, exact, value) -> "ExactInterval":
    """``sound``, with the entries flagged ``exact`` replaced by the point ``value``."""
    lo = torch.where(exact, value, sound.lo)
    hi = torch.where(exact, value, sound.hi)
    return ExactInterval(lo, hi)


def _lift(x) -> "ExactInterval":
    if isinstance(x, ExactInterval):
        return x
    if isinstance(x, Interval):
        return ExactInterval(x.lo, x.hi)
    return ExactInterval.point(x)


def _wrap(x):
    return [_wrap(e) for e in x] if isinstance(x, list) else _lift(x)


class ExactInterval(Interval):
    """An :class:`Interval` whose point entries ``lo == hi`` are exact values."""

    def __getitem__(self, idx):
        return ExactInterval(self.lo[idx], self.hi[idx])

    def unsqueeze(self, dim):
        return ExactInterval(self.lo.unsqueeze(dim), self.hi.unsqueeze(dim))

    def __neg__(self):
        return ExactInterval(-self.hi, -self.lo)

    def __add__(self, other):
        o = _lift(other)
        s, e = _two_sum(self.lo, o.lo)
        exact = _point(self) & _point(o) & (e == 0) & torch.isfinite(s)
        return _keep(Interval.__add__(self, o), exact, s)

    __radd__ = __add__

    def __sub__(self, other):
        return self + (-_lift(other))

    def __rsub__(self, other):
        return _lift(other) - self

    def __mul__(self, other):
        o = _lift(other)
        p, e, safe = _two_prod(self.lo, o.lo)
        exact = _point(self) & _point(o) & (e == 0) & safe & torch.isfinite(p)
        zero = (_point(self) & (self.lo == 0) & _finite(o)) | (_point(o) & (o.lo == 0) & _finite(self))
        return _keep(Interval.__mul__(self, o), exact | zero, torch.where(zero, torch.zeros_like(p), p))

    __rmul__ = __mul__

    def __truediv__(self, other):
        if isinstance(other, Interval):
            return self * EXACT.reciprocal(_lift(other))
        c = float(other)
        sound = Interval.__truediv__(self, c)
        q = self.lo / c
        p, e, safe = _two_prod(q, torch.full_like(q, c))
        exact = _point(self) & (p == self.lo) & (e == 0) & safe
        return _keep(sound, exact, q)

    def sum(self, dim):
        parts = [self.select(dim, i) for i in range(self.lo.shape[dim])]
        total = parts[0]
        for p in parts[1:]:
            total = total + p
        return total

    def select(self, dim, i):
        return ExactInterval(self.lo.select(dim, i), self.hi.select(dim, i))


def _special(x: ExactInterval, sound: Interval, at_zero: float) -> ExactInterval:
    """``sound``, exact where ``x`` is the point 0 and the function's value there is ``at_zero``."""
    zero = _point(x) & (x.lo == 0)
    return _keep(sound, zero, torch.full_like(sound.lo, at_zero))


class ExactOps(IntervalOps):
    """The ``systems.expr`` namespace over :class:`ExactInterval` (scalars ``(B,)``, vectors ``(B, k)``)."""

    name = "exact-interval"

    def exp(self, x):
        return _special(x, IntervalOps.exp(x), 1.0)

    def tanh(self, x):
        return _special(x, IntervalOps.tanh(x), 0.0)

    def sin(self, x):
        return _special(x, IntervalOps.sin(x), 0.0)

    def cos(self, x):
        return _special(x, IntervalOps.cos(x), 1.0)

    def sqrt(self, x):
        sound = IntervalOps.sqrt(x)
        r = torch.sqrt(x.lo)
        p, e, safe = _two_prod(r, r)
        return _keep(sound, _point(x) & (p == x.lo) & (e == 0) & safe, r)

    def abs(self, x):
        return _lift(IntervalOps.abs(x))

    def softplus(self, x):
        return _lift(IntervalOps.softplus(x))  # log 2 at 0 is no float: never exact

    def square(self, x):
        # x * x is exact where it can be; as a product of two intervals it would not know that
        # both factors are one value and reach below 0 across 0
        p = _lift(x) * _lift(x)
        return _keep(IntervalOps.square(x), _point(p), p.lo)

    def reciprocal(self, x):
        sound = IntervalOps.reciprocal(x)
        r = 1.0 / x.lo
        p, e, safe = _two_prod(r, x.lo)
        return _keep(sound, _point(x) & (p == 1) & (e == 0) & safe, r)

    def where(self, cond, a, b, c1=False):
        return _lift(IntervalOps.where(cond, a, b))

    def clamp(self, a, lo, hi):
        return _lift(IntervalOps.clamp(_lift(a), lo, hi))

    def stack(self, items):
        return _lift(IntervalOps.stack(items))

    def unstack(self, v):
        return [v[..., i] for i in range(v.shape[-1])]

    def linear(self, v, weight, bias=None):
        W = torch.as_tensor(weight, dtype=torch.float64)
        out = (v.unsqueeze(-2) * ExactInterval.point(W)).sum(-1)  # (B, m): sum_k W[j, k] v[k]
        if bias is not None:
            out = out + ExactInterval.point(torch.as_tensor(bias, dtype=torch.float64))
        return out

    def cat(self, vectors):
        return _lift(IntervalOps.cat(vectors))

    def take(self, v, indices):
        return _lift(IntervalOps.take(v, indices))

    def sum(self, v):
        return v.sum(-1)

    def centred(self, fn, v):
        # fn(x) - fn(0) is exactly 0 at x = 0 whatever fn computes (it is the same real function)
        zero = ExactInterval.point(torch.zeros(1, v.shape[-1], dtype=torch.float64))
        out = fn(v, self) - fn(zero, self)
        at_zero = (_point(v) & (v.lo == 0)).all(-1)
        mask = at_zero.reshape(at_zero.shape + (1,) * (out.lo.dim() - at_zero.dim()))
        return _keep(out, mask, torch.zeros_like(out.lo))


EXACT = ExactOps()


def is_exact_zero(x: Interval) -> bool:
    """Whether an enclosure proves that every entry is exactly 0."""
    return bool(((x.lo == 0) & (x.hi == 0)).all())


"""First-order Taylor models in float64: the verifier's linear relaxation.

On a box with centre ``x0`` and half-widths ``h``, an :class:`Affine` holds for every entry a
value ``c``, slopes ``a`` (one per state coordinate, the trailing axis) and a remainder radius
``e >= 0``, such that the exact function lies in ``c + a . (x - x0) + [-e, e]`` at every point
``x`` of the box. Each operation propagates that relaxation (the idea of CROWN / LiRPA bound
propagation, forward and with one shared slope per bound):

- sums and linear layers carry the slopes exactly (their rounding goes into ``e``);
- a product ``(c1 + L1 + E1)(c2 + L2 + E2)`` keeps ``c1 L2 + c2 L1`` and bounds the rest;
  a square keeps ``2 c L`` and encloses ``(L + E)^2`` in ``[0, rho^2]`` (re-centring the
  diagonal ``sum_j a_j b_j d_j^2`` of a product's slopes was tried: 0.4% fewer boxes on the
  cart-pole example for 15-20% more time per bound);
- a smooth unary ``f`` is linearised at the centre value, ``f(z) = f(c) + alpha (z - c) + R``,
  with the remainder enclosed by both the mean-value form ``(f'(xi) - alpha)(z - c)`` and
  Taylor's ``(f'(c) - alpha)(z - c) + f''(xi) (z - c)^2 / 2`` (tanh, exp, sin, cos, softplus),
  ``[f']`` and ``[f'']`` by interval arithmetic on the segment from ``c`` to the range of ``z``:
  where ``f''`` keeps its sign, Taylor's form is a quarter of the other on small boxes; for
  tanh the remainder is also enclosed exactly, from its values at the range's ends and at its
  two stationary points ``+-atanh(sqrt(1 - alpha))`` (``_tanh_remainder``), which is what
  decides on wide ranges and on ranges across 0, where ``f''`` changes sign; for tanh's
  derivative ``1 - tanh^2`` likewise from the ends and the stationary points ``atanh(t)`` at the
  roots ``t`` of a cubic (``_dtanh_remainder``), on batches with a range wider than 0.2;
- ``abs`` across 0 uses the chord slope ``s`` and ``|z| - s z`` in ``[0, t]``; ``where`` across a
  switch uses the mean of the branches with half their (affine) difference as remainder, which
  is small because the branches agree at the switch (``nlc.premises`` checks that).

Every model also carries the plain interval enclosure of its entry, computed by the interval
operation on its arguments' enclosures (so the models run the natural interval evaluation
alongside), and its range is the intersection of the two: near a minimum of ``V = ||Psi||^2``
the square's interval ``[0, ...]`` is what a line cannot give, away from it the line is far
tighter, and an intersection of two enclosures is an enclosure.

The bound of an entry on the box is ``c -+ (|a| . h + e)`` (in closed form) intersected with that interval. Its excess over the
true range shrinks with the square of the box width, and unlike a centred interval form it keeps
the correlation of every intermediate value with the state, so deep compositions (coupling
layers, a controller, the dynamics, ``grad V . F``) do not multiply their overestimates.

Remainders made symbols (``track``, affine arithmetic's noise symbols). A remainder ``e`` is
added up in absolute value by every later operation: a linear layer multiplies it by ``|W|``,
not ``W``, so through a deep network it grows far faster than the function does. ``track``
turns each entry's remainder into a slope on a new axis of half-width 1, numbered in the
batch's frame, so that later layers carry it with its sign. PolarNet calls it after each
coupling layer, on values (on the committed 4-state certificate the bound of ``V'`` on a
whitened box of half-width 0.01 went from 21x the sampled range of ``V'`` to 4.8x, and the
certificate from 462,020 boxes to 200,194; ``benchmarks/README.md``, "Remainders made symbols")
and, over jets, on first derivatives (``JetOps.track``; "Derivatives' remainders made symbols").

Every float operation rounds to nearest; its error is bounded by ``(k + 2) eps`` of the
magnitudes it was computed from (``k`` terms) and added to ``e``, which is itself rounded up,
so the relaxation holds for the exact real functions. ``AFFINE`` is the ``systems.expr``
namespace over these models, and ``JetOps(AFFINE)`` gives gradients over them.
"""
from __future__ import annotations

import math

import torch

from .boxqp import box_qp_max
from .sumsq import sum_squares_lower
# the float64 rounding helpers are the interval module's: one definition of "outward"
from .interval import _EPS, _TINY, _TRANSCENDENTAL_ULPS, INTERVAL, Interval, Jet, JetOps, _down, _t, _up, _weights, _widen, nan_to, sigmoid_in

__all__ = ["Affine", "AffineOps", "AFFINE", "AFFINE_JET", "dot"]

_INF = math.inf


class _Frame:
    """What the models of one batch of boxes share: how many slope axes are taken. The first
    ``n`` are the state's (half-widths ``h``), the later ones remainders made symbols of their
    own by :meth:`Affine.track` (half-width 1). A new symbol takes the next free axis, so an axis
    means one and the same quantity in every model of the batch, and a model with fewer axes
    does not depend on the later ones (its slopes there are 0)."""

    def __init__(self, n: int):
        self.size = n
        self._ones = {}

    def widths(self, h, m: int):
        """``h`` with ``m - n`` half-widths 1 appended: the half-widths of ``m`` slope axes."""
        n = h.shape[-1]
        if m <= n:
            return h
        if m not in self._ones:
            self._ones[m] = torch.ones(h.shape[0], m - n, dtype=h.dtype, device=h.device)
        return torch.cat([h, self._ones[m]], -1)


def _broadcast_shapes(*shapes) -> torch.Size:
    """``torch.broadcast_shapes`` on the shapes' tuples, in Python: torch 2.13's imports
    ``torch.fx.experimental.symbolic_shapes`` and with it sympy on its first call, 0.5-0.8 s of
    a process that no other part of a certificate needs (tests/test_affine.py compares the two)."""
    out = [1] * max((len(s) for s in shapes), default=0)
    for s in shapes:
        for i, d in enumerate(s, len(out) - len(s)):
            if d != 1:
                if out[i] != 1 and out[i] != d:
                    raise RuntimeError(f"shapes {[tuple(t) for t in shapes]} do not broadcast (axis {i - len(out)})")
                out[i] = d
    return torch.Size(out)


def _frame(h) -> _Frame:
    """The frame of the boxes with half-widths ``h`` (made on first use)."""
    f = getattr(h, "_affine_frame", None)
    if f is None:
        f = _Frame(h.shape[-1])
        h._affine_frame = f
    return f


def _hb(a, h):
    """The half-widths ``(B, m)`` of the slope axes of ``a`` (``S + (m,)``), shaped to broadcast
    against it: ``h`` for the state's axes, 1 for the symbols after them."""
    m = a.shape[-1]
    w = _frame(h).widths(h, m)
    return w.reshape(w.shape[0], *([1] * (a.dim() - 2)), m)


def _lin(a, h):
    """``|a| . h`` over the slope axis (rounded up), 0 for no slopes."""
    if a is None:
        return 0.0
    m = a.shape[-1]
    n, B = h.shape[-1], h.shape[0]
    if a.dim() >= 2 and a.shape[0] == B and m - n >= 32:
        # many symbols: the state's axes by one matrix-vector product a box, the symbols'
        # (half-width 1) by a 1-norm that reads them once (2.5x less time than a product and a
        # sum on a 6-state PolarNet's jets); any order of the m terms is within (m + 2) eps
        s = torch.bmm(a[..., :n].abs().reshape(B, -1, n), h.unsqueeze(-1)).reshape(a.shape[:-1])
        s = s + torch.linalg.vector_norm(a[..., n:], 1, -1)
    elif a.dim() >= 2 and a.shape[0] == B:
        # few: one matrix-vector product a box over all of them (the 1-norm of short rows is slow)
        w = _frame(h).widths(h, m)
        s = torch.bmm(a.abs().reshape(B, -1, m), w.unsqueeze(-1)).reshape(a.shape[:-1])
    else:
        s = (a.abs() * _hb(a, h)).sum(-1)
    return s * (1 + (m + 2) * _EPS) + _TINY


def _symbols_part(a, n: int):
    """``sum |a_j|`` over the symbols' axes (``j >= n``, half-width 1), rounded up."""
    k = a.shape[-1] - n
    return a[..., n:].abs().sum(-1) * (1 + (k + 2) * _EPS) + _TINY


def _pad(a, m: int):
    """The slopes ``a`` with zeros appended up to ``m`` axes (the symbols ``a`` does not depend on)."""
    if a is None or a.shape[-1] >= m:
        return a
    return torch.cat([a, torch.zeros(*a.shape[:-1], m - a.shape[-1], dtype=a.dtype, device=a.device)], -1)


def _axes(*models) -> int:
    """The number of slope axes that covers the slopes of every one of ``models``.

    A symbol's axis means one quantity within the batch whose frame numbered it: models with
    symbols from two batches (two calls of :meth:`Affine.variables`) cannot be combined."""
    m, frame = 0, None
    for z in models:
        if z is None or z.a is None:
            continue
        m = max(m, z.a.shape[-1])
        if z.a.shape[-1] > z.h.shape[-1]:
            f = _frame(z.h)
            if frame is not None and f is not frame:
                raise ValueError("affine models with symbols from two batches of boxes cannot be combined: "
                                 "their symbols' axes mean different quantities")
            frame = f
    return m


def _slopes(a, shape):
    """``a`` broadcast to ``shape + (m,)``; ``None`` for no slopes."""
    if a is None:
        return None
    return torch.broadcast_to(a, (*shape, a.shape[-1]))


def _make(c, a, e, h, err, k: int = 2, iv=None, lin=None):
    """The model with ``e`` enlarged by the rounding of ``c`` and ``a`` (at most ``(k + 2) eps``
    of ``err``, the magnitudes they were computed from) and rounded up. ``lin``: ``_lin(a, h)``
    where the caller computed it already (kept, so that the model does not compute it again)."""
    e = (e + err * ((k + 2) * _EPS)) * (1 + (k + 4) * _EPS) + _TINY
    out = Affine(c, a, e, h, iv)
    out._lin = lin
    return out


def _value_dim(dim: int) -> int:
    """A value axis as an axis of the slopes (which carry one trailing axis more)."""
    return dim - 1 if dim < 0 else dim


class Affine:
    """``c + a . (x - x0) + [-e, e]`` on a batch of boxes with half-widths ``h`` (``(B, n)``).

    ``c`` and ``e`` have the value shape ``S``; ``a`` has ``S + (n,)`` or is ``None`` (a constant);
    ``iv`` is an interval enclosure of the same entries (or ``None``).
    """

    __array_priority__ = 1000
    _outranks_interval = True  # Interval's operators hand a mixed operation over to this class

    def __init__(self, c, a, e, h, iv=None):
        self.c, self.a, self.e, self.h, self.iv = c, a, e, h, iv
        self._range = self._lin = None
        #: on a model made by :func:`dot`, its quadratic form's terms ``(diag, M, hh)``, which
        #: :meth:`sensitivity` reads (only a split estimate: no bound depends on it)
        self.form = None
        #: on a model made by :meth:`_square`, the model squared: :meth:`sum` over its last
        #: axis then also bounds ``sum z_i^2`` below by :func:`falsifiers.sumsq.sum_squares_lower`
        self.square_of = None

    @classmethod
    def variables(cls, lo: torch.Tensor, hi: torch.Tensor) -> "Affine":
        """The state on the boxes ``[lo, hi]`` (``(B, n)``): ``x_i = x0_i + d_i`` exactly."""
        lo, hi = _t(lo), _t(hi)
        x0 = 0.5 * (lo + hi)
        h = _up(torch.maximum(hi - x0, x0 - lo))  # covers the box although x0 is rounded
        B, n = lo.shape
        a = torch.eye(n, dtype=torch.float64, device=lo.device).expand(B, n, n)
        return cls(x0, a, torch.zeros_like(x0), h, Interval(lo, hi))

    @property
    def n(self):
        return None if self.h is None else self.h.shape[-1]

    @property
    def shape(self):
        return self.c.shape

    @property
    def device(self):
        return self.c.device

    # -- the enclosure ---------------------------------------------------------------------------
    def lin(self):
        """``|a| . h`` rounded up (:func:`_lin`), computed once per model: every operation on
        a model needs it, most of them more than once."""
        if self._lin is None:
            self._lin = _lin(self.a, self.h)
        return self._lin

    def radius(self):
        return (self.lin() + self.e) * (1 + 2 * _EPS) + _TINY

    def _bounds(self):
        if self._range is None:
            r = self.radius()
            lo, hi = _down(self.c - r), _up(self.c + r)
            if self.iv is not None:
                # fmax/fmin take the other bound where one is NaN (inf - inf: nothing known)
                lo, hi = torch.fmax(lo, self.iv.lo), torch.fmin(hi, self.iv.hi)
            self._range = (nan_to(lo, -_INF), nan_to(hi, _INF))
        return self._range

    @property
    def lo(self):
        return self._bounds()[0]

    @property
    def hi(self):
        return self._bounds()[1]

    def interval(self) -> Interval:
        return Interval(self.lo, self.hi)

    def mag(self):
        return torch.maximum(self.lo.abs(), self.hi.abs())

    def sensitivity(self):
        """Per state axis ``j``, a heuristic of what halving the box along ``j`` takes off the
        upper bound: what its terms would lose were the box halved about the same centre,
        ``|a_j| h_j / 2`` of the linear part plus, on a model made by :func:`dot`, the quadratic
        form's share (``form``: ``3/4 max(M_jj, 0) h_j^2`` of the diagonal and half of
        every ``|M_jk + M_kj| h_j h_k``; an estimate, since the halves have centres of their
        own). The symbols' share is not the state's: splitting a box does not remove it. What
        ``branching="sensitivity"`` splits by (measured in ``benchmarks/README.md``)."""
        if self.a is None:
            lin = torch.zeros(*self.c.shape, self.n, dtype=torch.float64, device=self.c.device)
        else:
            a = self.a[..., : self.n]
            lin = 0.5 * a.abs() * _hb(a, self.h)
        if self.form is None:
            return lin
        diag, m, hh = self.form
        pairs = (m + m.transpose(-1, -2)).abs() * hh
        pairs = pairs - torch.diag_embed(torch.diagonal(pairs, dim1=-2, dim2=-1))
        return lin + 0.75 * diag.clamp(min=0.0) + 0.5 * pairs.sum(-1)

    @staticmethod
    def track(models):
        """``models`` (of one batch of boxes) with every entry's remainder ``e`` made a symbol
        of its own: a new slope axis of half-width 1 and coefficient ``e`` (affine arithmetic's
        noise symbol). The enclosure is the same; what changes is that later operations carry
        the remainder with its sign, as they carry the state's slopes, instead of adding it up
        in absolute value, so that a remainder made in one layer of a network can cancel in
        the next. Each call takes the next free axes of the batch's frame."""
        models = list(models)
        h = next((m.h for m in models if m.h is not None), None)
        if h is None:
            return models
        frame = _frame(h)
        out = []
        for mdl in models:
            shape = mdl.c.shape
            if mdl.c.dim() == 0 or shape[0] != h.shape[0]:
                out.append(mdl)  # not one entry per box (a constant): nothing to track
                continue
            k = math.prod(shape[1:])
            B = shape[0]
            e = torch.broadcast_to(mdl.e, shape).reshape(B, k)
            # a symbol only for the entries with a remainder in some box: an entry that is exact
            # everywhere (a coupling layer's kept half and its Jacobian rows) would add an axis
            # of zeros that every later operation carries (NaN counts as a remainder)
            rows = torch.nonzero((e != 0).any(0)).flatten()
            if len(rows) == 0:
                out.append(mdl)
                continue
            start = frame.size
            frame.size += len(rows)
            block = torch.zeros(B, k, frame.size, dtype=torch.float64, device=h.device)
            if mdl.a is not None:
                a = torch.broadcast_to(mdl.a, (*shape, mdl.a.shape[-1])).reshape(B, k, -1)
                block[..., : a.shape[-1]] = a
            block[:, rows, start + torch.arange(len(rows), device=h.device)] = e[:, rows]
            out.append(Affine(mdl.c, block.reshape(*shape, frame.size), torch.zeros_like(mdl.c), mdl.h, mdl.iv))
        return out

    def __repr__(self):
        return f"Affine(c={self.c}, e={self.e})"

    # -- lifting ---------------------------------------------------------------------------------
    def _lift(self, other) -> "Affine":
        return lift(other, self.h, self.c)

    # -- shape -----------------------------------------------------------------------------------
    def __getitem__(self, idx):
        if isinstance(idx, tuple) and any(i is Ellipsis for i in idx):
            ia = (*idx, slice(None))
        else:
            ia = idx
        iv = None if self.iv is None else self.iv[idx]
        return Affine(self.c[idx], None if self.a is None else self.a[ia], self.e[idx], self.h, iv)

    def unsqueeze(self, dim):
        a = None if self.a is None else self.a.unsqueeze(_value_dim(dim))
        iv = None if self.iv is None else self.iv.unsqueeze(dim)
        return Affine(self.c.unsqueeze(dim), a, self.e.unsqueeze(dim), self.h, iv)

    def sum(self, dim):
        k = self.c.shape[dim]
        lin = self.lin()
        err = (self.c.abs() + lin).sum(dim)
        a = None if self.a is None else self.a.sum(_value_dim(dim))
        iv = self.interval().sum(dim)
        z = self.square_of
        last = self.c.dim() - 1
        if z is not None and z.a is not None and last > 0 and dim % self.c.dim() == last:
            # a sum of squares over each box's entries (never over the boxes, whose slopes are
            # their own): its minimum keeps |B u|^2, which the line drops
            b = torch.broadcast_to(z.a, (*z.c.shape, z.a.shape[-1])) * _hb(z.a, z.h)
            low = sum_squares_lower(z.c, b, torch.broadcast_to(z.e, z.c.shape))
            iv = Interval(torch.fmax(iv.lo, low), iv.hi)
        return _make(self.c.sum(dim), a, self.e.sum(dim), self.h, err, k, iv)

    def const(self, value):
        value = _t(value, self.c)
        return Affine(value, None, torch.zeros_like(value), self.h)

    def zeros_like(self):
        z = torch.zeros_like(self.c)
        return Affine(z, None, z, self.h)

    def full_like(self, value):
        return Affine(torch.full_like(self.c, float(value)), None, torch.zeros_like(self.c), self.h)

    @staticmethod
    def cat_along(items, axis):
        return _join(items, axis, torch.cat)

    @staticmethod
    def stack_along(items, axis):
        return _join(items, axis, torch.stack)

    def take_along(self, indices, axis):
        idx = torch.as_tensor(list(indices), dtype=torch.long, device=self.c.device)
        a = None if self.a is None else self.a.index_select(_value_dim(axis) % self.a.dim(), idx)
        d = axis % self.c.dim()
        iv = None if self.iv is None else self.iv.take_along(indices, axis)
        return Affine(self.c.index_select(d, idx), a, self.e.index_select(d, idx), self.h, iv)

    def linear_along(self, weight, bias=None, axis=-1):
        """``W v + b`` along the value axis ``axis``."""
        W = _weights(weight, self.c)
        absW = W.abs()
        c = self.c.movedim(axis, -1)
        e = self.e.movedim(axis, -1)
        lin = self.lin()
        lin = lin.movedim(axis, -1) if isinstance(lin, torch.Tensor) else torch.zeros_like(c)
        out_c = c @ W.T
        err = (c.abs() + lin) @ absW.T
        if bias is not None:
            b = _weights(bias, self.c)
            err = err + out_c.abs() + b.abs()
            out_c = out_c + b
        out_e = e @ absW.T
        a = None
        if self.a is not None:
            ad = _value_dim(axis) % self.a.dim()
            # W times the slopes viewed as (before the axis, the axis, after it): products of
            # contiguous matrices with a contiguous result (moving the axis last, as the values
            # do, made the matmul and every later operation on the slopes copy them)
            sh = self.a.shape
            blocks = self.a.reshape(math.prod(sh[:ad]), sh[ad], math.prod(sh[ad + 1:]))
            a = torch.matmul(W, blocks).reshape(*sh[:ad], W.shape[0], *sh[ad + 1:])
        k = W.shape[1] + 1
        iv = self.interval().linear_along(weight, bias, axis)
        return _make(out_c.movedim(-1, axis), a, out_e.movedim(-1, axis), self.h, err.movedim(-1, axis), k, iv)

    # -- arithmetic ------------------------------------------------------------------------------
    def __add__(self, other):
        if isinstance(other, Jet):
            return NotImplemented
        o = self._lift(other)
        h = self.h if self.h is not None else o.h
        c = self.c + o.c
        if self.a is not None and o.a is not None:
            m = _axes(self, o)
            a = _pad(self.a, m) + _pad(o.a, m)
        else:
            a = _slopes(self.a if self.a is not None else o.a, c.shape)
        err = self.c.abs() + o.c.abs() + self.lin() + o.lin()
        return _make(c, a, self.e + o.e, h, err, 2, self.interval() + o.interval())

    __radd__ = __add__

    def __neg__(self):
        return Affine(-self.c, None if self.a is None else -self.a, self.e, self.h, None if self.iv is None else -self.iv)

    def __sub__(self, other):
        if isinstance(other, Jet):
            return NotImplemented
        return self + (-self._lift(other))

    def __rsub__(self, other):
        return self._lift(other) - self

    def _scale(self, k):
        k = _t(k, self.c)
        c = self.c * k
        a = None if self.a is None else self.a * (k.unsqueeze(-1) if k.dim() else k)
        e = self.e * k.abs()
        la = _lin(a, self.h)
        return _make(c, a, e, self.h, c.abs() + la, 1, self.interval() * k, la)

    def __mul__(self, other):
        if isinstance(other, Jet):
            return NotImplemented
        if other is self:
            return self._square()
        if not isinstance(other, (Affine, Interval)):
            return self._scale(other)
        o = self._lift(other)
        h = self.h if self.h is not None else o.h
        c1, c2 = self.c, o.c
        l1, l2 = self.lin(), o.lin()
        c = c1 * c2
        m = _axes(self, o)
        a = None
        if o.a is not None and self.a is not None:
            # c1 a2 + c2 a1: the product with more axes made whole, the other added on its axes
            # (a model with fewer axes has slopes 0 on the rest), with no padded copies
            (ca, x), (cb, y) = ((c1, o.a), (c2, self.a)) if o.a.shape[-1] >= self.a.shape[-1] else \
                ((c2, self.a), (c1, o.a))
            a = ca.unsqueeze(-1) * x
            full = (*_broadcast_shapes(a.shape[:-1], cb.shape, y.shape[:-1]), m)
            if a.shape != full:
                a = torch.broadcast_to(a, full).clone()
            a[..., : y.shape[-1]].addcmul_(cb.unsqueeze(-1), y)
        elif o.a is not None:
            a = c1.unsqueeze(-1) * o.a
        elif self.a is not None:
            a = c2.unsqueeze(-1) * self.a
        a = _slopes(a, c.shape)
        e = c1.abs() * o.e + c2.abs() * self.e + (l1 + self.e) * (l2 + o.e)
        err = c.abs() + c1.abs() * l2 + c2.abs() * l1
        return _make(c, a, e, h, err, 3, self.interval() * o.interval())

    __rmul__ = __mul__

    def _square(self):
        rho = self.lin() + self.e
        q = 0.5 * rho * rho
        c = self.c * self.c + q
        a = None if self.a is None else (2.0 * self.c).unsqueeze(-1) * self.a
        e = 2.0 * self.c.abs() * self.e + q
        la = _lin(a, self.h)
        out = _make(c, a, e, self.h, c + la, 3, INTERVAL.square(self.interval()), la)
        out.square_of = self
        return out

    def __truediv__(self, other):
        if isinstance(other, (Affine, Interval)):
            return self * AFFINE.reciprocal(other)
        k = float(other)
        if k == 0:
            raise ZeroDivisionError("affine division by zero")
        c = self.c / k
        a = None if self.a is None else self.a / k
        la = _lin(a, self.h)
        return _make(c, a, self.e / abs(k), self.h, c.abs() + la, 1, self.interval() / k, la)

    # -- the linearisation of a unary function -----------------------------------------------------
    def unary(self, f_c: Interval, alpha: torch.Tensor, deriv: Interval | None, fallback: Interval,
              second: Interval | None = None, deriv_c: Interval | None = None,
              exact: tuple[Interval, torch.Tensor] | None = None, forms=None) -> "Affine":
        """``f(self)`` from an enclosure of ``f`` at the centre value ``c``, a slope ``alpha``
        (any finite value is sound; ``f'(c)`` is best), an enclosure ``deriv`` of ``f'`` on the
        segment from ``c`` to the range (:func:`_segment`) and ``fallback``, an enclosure of
        ``f`` on the range, kept where the derivative is unbounded.

        The remainder ``R = f(z) - f(c) - alpha (z - c)`` is enclosed by the mean-value form
        ``|R| <= max |deriv - alpha| rho`` (``rho >= |z - c|``) and, where ``second`` (an
        enclosure of ``f''`` on the same segment) and ``deriv_c`` (of ``f'(c)``) are given,
        also by Taylor's form ``R = (f'(c) - alpha)(z - c) + f''(xi) (z - c)^2 / 2``: the
        intersection of the two, re-centred. Where ``f''`` keeps its sign that is a quarter of
        the mean-value radius for small boxes (``|f''| rho^2 / 4`` against ``|f''| rho^2``).
        ``exact``, where given, is ``(R, ok)``: an enclosure ``R`` of the remainder over the
        whole range of the argument (from its values at the ends and at its stationary points,
        e.g. :func:`_tanh_remainder`), trusted where ``ok``; it is intersected with the others.
        ``forms``, where given instead of ``deriv``, ``second`` and ``deriv_c``, is a callable
        that returns the three: it is called only where ``exact`` is not trusted everywhere, so
        that their enclosures are not computed for nothing."""
        rho = (self.lin() + self.e) * (1 + 2 * _EPS)
        if exact is not None and bool(exact[1].all()):
            # the exact enclosure on every entry: the two forms are not computed (they can be
            # tighter only by its rounding slack, a few ulps of f, on boxes so small that the
            # remainder itself is of that order)
            r_lo, r_hi = exact[0].lo, exact[0].hi
            exact = second = None
        else:
            if forms is not None:
                deriv, second, deriv_c = forms()
            dev = torch.maximum((deriv.hi - alpha).abs(), (alpha - deriv.lo).abs())
            r_hi = _up(dev * rho)
            r_lo = -r_hi
        if second is not None:
            t1 = torch.maximum((deriv_c.hi - alpha).abs(), (alpha - deriv_c.lo).abs())
            t1 = _up(t1 * rho)
            half_sq = _up(0.5 * _up(rho * rho))
            q_lo = _down(_down(torch.clamp(second.lo, max=0.0) * half_sq) - t1)
            q_hi = _up(_up(torch.clamp(second.hi, min=0.0) * half_sq) + t1)
            # fmax/fmin: an undefined Taylor bound (inf * 0) leaves the mean-value one
            r_lo, r_hi = torch.fmax(r_lo, q_lo), torch.fmin(r_hi, q_hi)
        if exact is not None:
            R, ok = exact
            r_lo = torch.where(ok, torch.fmax(r_lo, R.lo), r_lo)
            r_hi = torch.where(ok, torch.fmin(r_hi, R.hi), r_hi)
        shift = 0.5 * (r_lo + r_hi)
        r_rad = _up(torch.maximum(r_hi - shift, shift - r_lo))
        mid = 0.5 * (f_c.lo + f_c.hi)
        rad = _up(torch.maximum(f_c.hi - mid, mid - f_c.lo))
        c = mid + shift
        a = None if self.a is None else alpha.unsqueeze(-1) * self.a
        e = rad + alpha.abs() * self.e + r_rad
        la = _lin(a, self.h)
        out = _make(c, a, e, self.h, la + c.abs() + mid.abs(), 3, fallback, la)
        fb = lift(fallback, self.h)
        # where the line is far wider than the interval enclosure (a wide range of a steep
        # function) or unbounded, the interval enclosure is kept; elsewhere the line, whose
        # slopes carry the correlation with the state that an interval loses
        worse = ~(out.radius() <= 4.0 * fb.e) | ~torch.isfinite(alpha) | torch.isnan(out.c)
        return _select(worse, fb, out) if bool(worse.any()) else out


def _tanh_remainder(z: Interval, c: torch.Tensor, t_c: Interval, alpha: torch.Tensor):
    """``(R, ok)``: an enclosure ``R`` of ``tanh(v) - tanh(c) - alpha (v - c)`` over every
    ``v`` in ``z``, trusted where ``ok`` (any slope ``0 <= alpha <= 1``). The remainder is
    smooth, so its extremes on ``z`` lie at the ends or where ``tanh'(v) = alpha``, i.e. ``v =
    +-atanh(s)``, ``s = sqrt(1 - alpha)`` (none where ``alpha = 0``). The stationary point is
    bracketed by two floats ``q1 < q2`` with ``tanh(q1) <= s <= tanh(q2)`` proved by
    enclosures of tanh and of ``s``, and the remainder is enclosed on the whole bracket and on
    its mirror image wherever they meet ``z``; an entry whose bracket is not proved (``alpha``
    near 0, where ``atanh`` is ill-conditioned) is not ``ok``. Unlike the mean-value and
    Taylor forms this is tight on wide ranges and on ranges across 0, where ``tanh''``
    changes sign (a third of their band on a range of half-width 0.02 about 0, the test's)."""
    gap = 1.0 - alpha  # exact for alpha in [1/2, 1] (Sterbenz), within eps / 2 below 1/2
    s = torch.sqrt(torch.clamp(gap, min=0.0))
    s_lo = torch.clamp(s - s * (4 * _EPS), min=0.0)
    s_hi = s + s * (4 * _EPS) + _TINY
    q = torch.atanh(s)
    # atanh' = 1 / (1 - s^2) = 1 / alpha: the bracket's half-width covers the rounding of s and
    # of atanh, and (tanh' = alpha there) moves tanh by 32 eps or more, which the check can see
    pad = (32 * _EPS) * (1.0 + q + 1.0 / torch.clamp(alpha, min=1e-300))
    q1, q2 = q - pad, q + pad
    # the candidates' intervals [L, H] on one stacked axis: the two ends, the bracket, its mirror
    L = torch.stack([z.lo, z.hi, q1, -q2])
    H = torch.stack([z.lo, z.hi, q2, -q1])
    tl, th = torch.tanh(L), torch.tanh(H)
    # tanh's enclosures on the candidates (the interval module's widening), each end rounded
    # outward once more: the differences with tanh(c) below cancel, so a rounding to nearest
    # in the widening could exceed one ulp of the result
    T_lo, T_hi = _widen(tl, th, _TRANSCENDENTAL_ULPS)
    T_lo, T_hi = _down(T_lo), _up(T_hi)
    # the bracket's ends the other way: tanh(q2) at least, tanh(q1) at most
    q2_lo, q1_hi = _widen(th[2], tl[2], _TRANSCENDENTAL_ULPS)
    bracketed = (alpha > 0) & (_up(q1_hi) <= s_lo) & (_down(q2_lo) >= s_hi) & (q1 < q2)
    # alpha >= 0: (v - c) alpha on [L, H] is [(L - c) alpha, (H - c) alpha], each rounded outward
    r_lo = _down(_down(T_lo - t_c.hi) - _up(_up(H - c) * alpha))
    r_hi = _up(_up(T_hi - t_c.lo) - _down(_down(L - c) * alpha))
    meets = bracketed & (L[2:] <= z.hi) & (H[2:] >= z.lo)
    lo = torch.minimum(r_lo[:2].min(0).values, torch.where(meets, r_lo[2:], _INF).min(0).values)
    hi = torch.maximum(r_hi[:2].max(0).values, torch.where(meets, r_hi[2:], -_INF).max(0).values)
    ok = ((alpha == 0) | bracketed) & (alpha >= 0) & (alpha <= 1) & torch.isfinite(lo) & torch.isfinite(hi)
    return Interval(lo, hi), ok


#: ``3 sqrt(3) / 4``: ``1 / max |f'|`` for ``f = 1 - tanh^2`` (``f' = 2 t^3 - 2 t``, ``t = tanh``)
_CUBIC_SCALE = 3.0 * math.sqrt(3.0) / 4.0
_CUBIC_CONSTANTS = {}

#: the width of an argument's range above which ``1 - tanh^2``'s model takes the exact remainder
#: (:func:`_dtanh_remainder`) for the batch: it costs some 360 aten operations a call, and on
#: narrower ranges Taylor's form is as tight where ``f''`` keeps its sign (across its sign change
#: it is up to 3x the exact remainder, which is small there: a range of width 0.1 at
#: ``tanh = 1/sqrt(3)``, 3.1x). Measured (``benchmarks/README.md``, "The
#: derivative's remainder enclosed exactly"): taken on every batch, it made a bound of narrow
#: boxes 20-30% slower; with this threshold ``nonpoly2``'s five seeds take the same boxes as then
_DTANH_EXACT_WIDTH = 0.2


def _cubic_constants(device, dim: int):
    """``(phases, sign)`` on a leading axis before ``dim`` value axes: the trigonometric formula's
    phases ``4 pi / 3, 2 pi / 3, 0`` (its roots in increasing order) and the outward direction of
    two brackets' four ends (two lower ends, then two upper ends), made once per device."""
    key = (str(device), dim)
    if key not in _CUBIC_CONSTANTS:
        lead = lambda *v: torch.tensor(v, dtype=torch.float64, device=device).reshape(len(v), *([1] * dim))
        _CUBIC_CONSTANTS[key] = lead(4 * math.pi / 3, 2 * math.pi / 3, 0.0), lead(-1.0, -1.0, 1.0, 1.0)
    return _CUBIC_CONSTANTS[key]


def _dtanh_remainder(z: Interval, c: torch.Tensor, f_c: Interval, beta: torch.Tensor, t_end: Interval | None = None):
    """``(R, ok)``: an enclosure ``R`` of ``f(v) - f(c) - beta (v - c)``, ``f = 1 - tanh^2``,
    over every ``v`` in ``z``, trusted where ``ok`` (``f_c`` encloses ``f(c)``; any finite slope
    ``beta``; ``t_end``, where given, encloses tanh at ``z``'s two ends, stacked). The remainder's derivative is ``f'(v) - beta = p(tanh v)`` with the cubic ``p(t) =
    2 t^3 - 2 t - beta``, so its stationary points are ``v = atanh(t)`` for the real roots ``t``
    of ``p`` in ``(-1, 1)``, and its extremes on ``z`` lie there or at the ends.

    Where ``|beta| < 4 / sqrt(27)`` the cubic has three real roots, computed by the
    trigonometric formula; each is bracketed by two floats ``t1 < t2`` at which ``p`` has
    opposite signs, proved by ``p``'s value against its rounding error bound. Three disjoint
    proved brackets hold all of a cubic's roots, so no stationary point is missed. A bracket's
    image ``[q1, q2]`` in ``v`` is proved by tanh's enclosures (``tanh(q1) <= t1`` and
    ``tanh(q2) >= t2``), and the remainder is enclosed by interval arithmetic at the ends of
    ``z`` and on each image that meets ``z``. An entry whose brackets are not all proved
    (``|beta|`` near ``4 / sqrt(27)``, where two roots merge) is not ``ok``. The mean-value and
    Taylor forms lose on wide ranges and where ``f''`` changes sign (at ``tanh v = +-1/sqrt(3)``);
    this does not."""
    beta = _t(beta, z.lo)
    phases, sign = _cubic_constants(beta.device, beta.dim())
    theta = torch.acos(torch.clamp(beta * _CUBIC_SCALE, -1.0, 1.0))
    # the roots in increasing order: in [-2/sqrt3, -1/sqrt3], in [-1/sqrt3, 1/sqrt3], and above
    t = (2.0 / math.sqrt(3.0)) * torch.cos(theta / 3.0 - phases)
    # p' = 6 t^2 - 2: p moves by at least 64 eps across a bracket, several times its rounding
    pad = (64 * _EPS) * (1.0 + 1.0 / torch.clamp((6.0 * t * t - 2.0).abs(), min=1e-300))
    ends = torch.cat([t - pad, t + pad])  # (6, ...): the brackets' lower ends, then their upper ends
    # p at the ends in floats: five roundings, each within eps / 2 of the magnitudes, well inside err
    p = 2.0 * ends * (ends * ends - 1.0) - beta
    err = (6 * _EPS) * (2.0 * ends.abs() * (ends * ends + 1.0) + beta.abs()) + _TINY
    pos, neg = p > err, p < -err
    proved = (neg[:3] & pos[3:]) | (pos[:3] & neg[3:])
    disjoint = (ends[3] < ends[1]) & (ends[4] < ends[2])
    all_roots = proved.all(0) & disjoint & torch.isfinite(beta)
    # at most two roots lie in (-1, 1): p(+-1) = -beta, so for beta >= 0 the top root is at 1 or
    # above and for beta < 0 the bottom one below -1. That one is proved outside (its bracket
    # beyond +-1; for beta = 0 it is 1 exactly), and the two inner brackets are kept
    right = (beta >= 0)[None]
    inner = torch.where(right, ends[[0, 1, 3, 4]], ends[[1, 2, 4, 5]])  # lower ends, then upper ends
    outer = torch.where(right[0], (ends[2] >= 1.0) | (beta == 0), ends[3] <= -1.0)
    all_roots = all_roots & outer
    # each inner bracket's image in v where it meets (-1, 1): atanh of its ends, padded outward
    # by atanh's conditioning 1 / (1 - t^2) and proved by tanh's enclosures; an end at or beyond
    # +-1 is -+inf
    inside = ((inner[2:] > -1.0) & (inner[:2] < 1.0)).repeat(2, *([1] * beta.dim()))
    up = sign > 0
    beyond = torch.where(up, inner >= 1.0, inner <= -1.0)
    a = torch.where(beyond | ~inside, 0.0, inner)
    q = torch.atanh(a)
    q = q + sign * ((32 * _EPS) * (1.0 + q.abs() + 1.0 / (1.0 - a * a)))
    enclosed = INTERVAL.tanh(Interval(q))
    # an image not proved leaves the entry not ok: its root could lie outside it
    all_roots = all_roots & (beyond | ~inside | torch.where(up, enclosed.lo >= inner, enclosed.hi <= inner)).all(0)
    q = torch.where(beyond, torch.where(up, _INF, -_INF), q)
    v_lo, v_hi = torch.maximum(q[:2], z.lo), torch.minimum(q[2:], z.hi)
    meets = inside[:2] & (v_lo <= v_hi)
    # tanh on an image that meets z, [max(q1, z.lo), min(q2, z.hi)], from the enclosures at
    # q1, q2 and the ends (tanh increases; at an infinite end it is -+1)
    t_end = INTERVAL.tanh(Interval(torch.stack([z.lo, z.hi]))) if t_end is None else t_end
    t_lo = torch.maximum(torch.where(beyond[:2], -1.0, enclosed.lo[:2]), t_end.lo[0])
    t_hi = torch.minimum(torch.where(beyond[2:], 1.0, enclosed.hi[2:]), t_end.hi[1])
    # the candidates on one stacked axis: the two ends, then the two images (where they meet z)
    T = Interval(torch.cat([t_end.lo, torch.where(meets, t_lo, 0.0)]), torch.cat([t_end.hi, torch.where(meets, t_hi, 0.0)]))
    V = Interval(torch.cat([z.lo[None], z.hi[None], torch.where(meets, v_lo, 0.0)]),
                 torch.cat([z.lo[None], z.hi[None], torch.where(meets, v_hi, 0.0)]))
    R = (1.0 - INTERVAL.square(T)) - f_c - (V - c) * beta
    use = torch.cat([torch.ones_like(meets[:2]), meets])
    lo = torch.where(use, R.lo, _INF).min(0).values
    hi = torch.where(use, R.hi, -_INF).max(0).values
    ok = all_roots & torch.isfinite(lo) & torch.isfinite(hi)
    return Interval(lo, hi), ok


def _segment(x: "Affine") -> tuple[Interval, Interval, Interval]:
    """``(z, centre, segment)``: the range of ``x``, its centre value ``c`` as a point and the
    hull of the two. Taylor's and the mean-value forms about ``c`` evaluate derivatives at a
    point between ``c`` and the value, and ``c`` need not lie in the range (the range is
    intersected with the interval the model carries), so their enclosures are taken on the
    segment."""
    z = x.interval()
    centre = Interval(x.c, x.c)
    return z, centre, z.hull(centre)


def lift(x, h, like=None) -> Affine:
    """An interval or a constant as a model without slopes (centre and radius); a constant is
    made on the device of ``h`` (or of the tensor ``like`` where ``h`` is ``None``)."""
    if isinstance(x, Affine):
        return x
    if isinstance(x, Jet):
        raise TypeError("a jet cannot be lifted to an affine model")
    if isinstance(x, Interval):
        mid = 0.5 * (x.lo + x.hi)
        rad = _up(torch.maximum(x.hi - mid, mid - x.lo))
        rad = torch.where(torch.isnan(rad), torch.full_like(rad, _INF), rad)
        return Affine(nan_to(mid, 0.0), None, rad, h, x)  # an unbounded enclosure: e = inf
    c = _t(x, h if h is not None else like)
    return Affine(c, None, torch.zeros_like(c), h)


def dot(xs, ys, box_qp: bool = False) -> Affine:
    """``sum_i xs[i] * ys[i]`` with the products' quadratic parts bounded together.

    Each product ``(c + a.d + E)(k + b.d + F)`` is ``c k + (c b + k a).d + (a.d)(b.d)`` plus
    remainder terms; summed, the quadratic parts are one form ``d^T M d`` with
    ``M = sum_i a_i b_i^T``, bounded over the box as a whole (the diagonal by its sign, the
    off-diagonal by ``|M_jk + M_kj| h_j h_k``). Where the products' quadratic parts cancel
    (``grad V . F`` near a quadratic V: ``M`` is the symmetric part of ``P A``, that is
    ``-Q / 2``) that bound is far below the products' bounds summed, which it never exceeds.

    ``box_qp``: also bound the upper end of the state's linear part and the form together,
    ``max a . d + d^T M d`` over the box (:func:`falsifiers.boxqp.box_qp_max`), and keep the
    lower of that and the other bounds: bounded apart, the form's extreme counts at a corner
    where the linear part is at its other end (what the decrease condition's search needs;
    measured in ``benchmarks/README.md``).
    """
    h = next((z.h for z in (*xs, *ys) if isinstance(z, Affine) and z.h is not None), None)
    if h is None or len(xs) != len(ys) or not xs:
        raise ValueError("dot needs two equally long, non-empty lists with at least one affine model")
    xs, ys = [lift(x, h) for x in xs], [lift(y, h) for y in ys]
    shape = _broadcast_shapes(*[z.c.shape for z in (*xs, *ys)])
    n = h.shape[-1]
    mm = max(n, _axes(*xs, *ys))

    def slopes(z):
        if z.a is None:
            return torch.zeros(*shape, mm, dtype=torch.float64, device=dev)
        return torch.broadcast_to(_pad(z.a, mm), (*shape, mm))

    dev = h.device
    c = torch.zeros(shape, dtype=torch.float64, device=dev)
    a = torch.zeros(*shape, mm, dtype=torch.float64, device=dev)
    m = torch.zeros(*shape, n, n, dtype=torch.float64, device=dev)
    e = torch.zeros(shape, dtype=torch.float64, device=dev)
    err = torch.zeros(shape, dtype=torch.float64, device=dev)
    quad = torch.zeros(shape, dtype=torch.float64, device=dev)
    iv = None
    for x, y in zip(xs, ys):
        ax, ay = slopes(x), slopes(y)
        lx, ly = x.lin(), y.lin()
        c = c + x.c * y.c
        a = a + x.c.unsqueeze(-1) * ay + y.c.unsqueeze(-1) * ax
        # the state's part of the product's quadratic term is the form M; the terms with a
        # symbol in them are bounded by the products of the parts' magnitudes
        sx, sy = ax[..., :n], ay[..., :n]
        m = m + sx.unsqueeze(-1) * sy.unsqueeze(-2)
        if mm > n:
            nx, ny = _symbols_part(ax, n), _symbols_part(ay, n)
            e = e + nx * ly + ny * _lin(sx, h)
        e = e + x.e * (y.c.abs() + ly + y.e) + y.e * (x.c.abs() + lx)
        err = err + (x.c * y.c).abs() + x.c.abs() * ly + y.c.abs() * lx
        quad = quad + lx * ly  # bounds every |M_jk| h_j h_k sum below (its rounding's scale)
        p = x.interval() * y.interval()
        iv = p if iv is None else iv + p
    hb = _hb(a[..., :n], h)
    hh = hb.unsqueeze(-1) * hb.unsqueeze(-2)
    diag = torch.diagonal(m, dim1=-2, dim2=-1) * hb * hb
    upper = torch.triu(torch.ones(n, n, dtype=torch.float64, device=dev), diagonal=1)
    off = ((m + m.transpose(-1, -2)).abs() * hh * upper).sum((-1, -2))  # sum over j < k of |M_jk + M_kj| h_j h_k
    q_lo = diag.clamp(max=0.0).sum(-1) - off
    q_hi = diag.clamp(min=0.0).sum(-1) + off
    mid = 0.5 * (q_lo + q_hi)
    # rounding: every sum above has at most n^2 + 2n terms, each at most quad or err in size;
    # _make adds (k + 2) eps of err and scales e by 1 + (k + 4) eps
    k = n * n + 4 * n + 8
    err = err + quad * (n * n + 4)
    out = _make(c + mid, a, e + 0.5 * (q_hi - q_lo), h, err + mid.abs(), k, iv)
    out.form = (diag, m, hh)  # the quadratic form's terms, for sensitivity() (only a split estimate)
    out._range = _joint_range(out, diag, torch.abs(a[..., :n]) * hb)
    if box_qp:
        # the same model without the form's range: c + a . d + d^T M d within +-e0, the form's
        # rounding (M's sums) still covered by quad's share
        rest = _make(c, a, e, h, err, k)
        lo_r, hi_r = out._range
        out._range = (lo_r, torch.fmin(hi_r, _qp_upper(rest, m, hb)))
    return out


def _qp_upper(rest: Affine, m, hb):
    """Upper bounds of ``rest``'s ``c + a . d + d^T m d + [-e, e]`` on the box, the state's part
    ``a . d + d^T m d`` bounded as one (scaled to ``|t_j| <= 1``: ``a_j h_j`` and
    ``m_jk h_j h_k``, whose roundings, one and two products, are added as ``eps`` and ``3 eps`` of
    their magnitudes); the symbols' slopes and ``e`` by their magnitudes."""
    n = hb.shape[-1]
    shape = rest.c.shape
    at = (rest.a[..., :n] * hb).reshape(-1, n)
    mt = (m * (hb.unsqueeze(-1) * hb.unsqueeze(-2))).reshape(-1, n, n)
    u = box_qp_max(at, mt).reshape(shape)
    scaled = _EPS * at.abs().sum(-1) + 3 * _EPS * mt.abs().sum((-1, -2))
    u = _up(u + scaled.reshape(shape) * (1 + (n * n + n + 4) * _EPS))
    sym = _symbols_part(rest.a, n) if rest.a.shape[-1] > n else 0.0
    tail = _up((rest.e + sym) * (1 + 2 * _EPS))
    return nan_to(_up(_up(rest.c + u) + tail), _INF)


def _joint_range(model: Affine, diag, lin):
    """The range of a model made by :func:`dot`, with each state axis's slope and diagonal term
    bounded together: ``max a_j d_j + D_j (d_j / h_j)^2`` over ``|d_j| <= h_j`` is a concave
    parabola's where ``D_j < 0``, ``|D_j| (1 - (1 - t)^2)`` (``t = min(1, |a_j| h_j / 2|D_j|)``)
    below the ``|a_j| h_j`` that the model's radius counts for it; the lower end the same
    where ``D_j > 0``. ``diag``: ``D_j = M_jj h_j^2``; ``lin``: ``|a_j| h_j`` (``S + (n,)``).
    Near a minimum of ``V`` with ``grad V . F`` close to ``-x^T Q x``, this proves every box
    that keeps off the origin by a fraction of its width, where the sum of the slopes' and
    the form's bounds needs boxes ``n`` times narrower than their distance to it."""
    lo, hi = model._bounds()

    def saving(d):  # d >= 0: the diagonal terms of the side that saves
        t = torch.clamp(lin / torch.where(d > 0, 2.0 * d, torch.ones_like(d)), max=1.0)
        s = d * (1.0 - (1.0 - t) ** 2)
        s = s * (1 - 16 * _EPS) - 16 * _EPS * d - _TINY  # t's and s's rounding, rounded down
        return torch.where(d > 0, s, torch.zeros_like(s)).clamp(min=0.0).sum(-1) * (1 - (d.shape[-1] + 2) * _EPS)

    r = model.radius()
    hi2 = _up(_up(model.c + r) - saving(torch.clamp(-diag, min=0.0)))
    lo2 = _down(_down(model.c - r) + saving(torch.clamp(diag, min=0.0)))
    lo, hi = torch.fmax(lo, lo2), torch.fmin(hi, hi2)
    return nan_to(lo, -_INF), nan_to(hi, _INF)


def _select(mask, a: Affine, b: Affine) -> Affine:
    """Entry-wise ``a`` where ``mask`` else ``b``."""
    c = torch.where(mask, a.c, b.c)
    e = torch.where(mask, a.e, b.e)
    h = a.h if a.h is not None else b.h
    ia, ib = a.interval(), b.interval()
    iv = Interval(torch.where(mask, ia.lo, ib.lo), torch.where(mask, ia.hi, ib.hi))
    if a.a is None and b.a is None:
        s = None
    else:
        m = _axes(a, b)
        za = _pad(a.a, m) if a.a is not None else torch.zeros(1, dtype=torch.float64, device=c.device)
        zb = _pad(b.a, m) if b.a is not None else torch.zeros(1, dtype=torch.float64, device=c.device)
        s = torch.where(mask.unsqueeze(-1), za, zb)
        s = torch.broadcast_to(s, (*c.shape, m))
    return Affine(c, s, e, h, iv)


def _join(items, axis, fn):
    ref = next(i for i in items if isinstance(i, Affine))
    h = next((i.h for i in items if isinstance(i, Affine) and i.h is not None), None)
    items = [lift(i, h) for i in items]
    shape = _broadcast_shapes(*[i.c.shape for i in items]) if fn is torch.stack else None
    if fn is torch.stack:
        cs = [torch.broadcast_to(i.c, shape) for i in items]
        es = [torch.broadcast_to(i.e, shape) for i in items]
    else:
        cs, es = [i.c for i in items], [i.e for i in items]
    c, e = fn(cs, axis), fn(es, axis)
    ivs = [i.interval() for i in items]
    if fn is torch.stack:
        ivs = [Interval(torch.broadcast_to(v.lo, shape), torch.broadcast_to(v.hi, shape)) for v in ivs]
        iv = Interval.stack_along(ivs, axis)
    else:
        iv = Interval.cat_along(ivs, axis)
    if all(i.a is None for i in items):
        return Affine(c, None, e, ref.h, iv)
    m = _axes(*items)
    slopes = [torch.broadcast_to(_pad(i.a, m), (*ci.shape, m)) if i.a is not None
              else torch.zeros(*ci.shape, m, dtype=torch.float64, device=ci.device) for i, ci in zip(items, cs)]
    ad = _value_dim(axis) if axis < 0 else axis
    return Affine(c, fn(slopes, ad), e, h, iv)


class AffineOps:
    """The ``systems.expr`` namespace over :class:`Affine` (scalars ``(B,)``, vectors ``(B, k)``)."""

    name = "affine"

    @staticmethod
    def _h(*xs):
        return next((x.h for x in xs if isinstance(x, Affine) and x.h is not None), None)

    def _in(self, x) -> Affine:
        return lift(x, self._h(x))

    def _tanh_parts(self, x):
        """What tanh's and its derivative's models share: the argument, its range ``z``, ``tanh``
        at the range's two ends (stacked) and at the centre value ``c``, ``1 - tanh^2`` at ``c``, and (a callable,
        evaluated once and only where a model needs its mean-value and Taylor forms) ``tanh``,
        ``1 - tanh^2`` and ``-2 tanh (1 - tanh^2)`` on the segment from ``c`` to the range
        (:func:`_segment`)."""
        x = self._in(x)
        z, centre, seg = _segment(x)
        t_c = INTERVAL.tanh(centre)
        # tanh at the range's two ends: the range's enclosure is their outer ends (the same
        # floats as INTERVAL.tanh(z)), and the derivative's exact remainder reads both
        t_end = INTERVAL.tanh(Interval(torch.stack([z.lo, z.hi])))
        memo = []

        def on_segment():
            if not memo:
                t = INTERVAL.tanh(seg)
                d = 1.0 - INTERVAL.square(t)
                memo.append((t, d, t * d * -2.0))
            return memo[0]
        return x, z, t_end, t_c, 1.0 - INTERVAL.square(t_c), on_segment

    @staticmethod
    def _tanh_model(x, z, t_end, t_c, d_c, on_segment):
        tz = Interval(t_end.lo[0], t_end.hi[1])
        alpha = 1.0 - t_c.mid() ** 2

        def forms():
            _, d, dd = on_segment()
            return d, dd, d_c
        return x.unary(t_c, alpha, None, tz, exact=_tanh_remainder(z, x.c, t_c, alpha), forms=forms)

    @staticmethod
    def _dtanh_model(x, z, t_end, t_c, d_c, on_segment):
        tz = Interval(t_end.lo[0], t_end.hi[1])
        # f = 1 - t^2: f' = -2 t (1 - t^2), f'' = (1 - t^2)(6 t^2 - 2)
        beta = -2.0 * t_c.mid() * d_c.mid()

        def forms():
            t, d, dd = on_segment()
            return dd, d * (INTERVAL.square(t) * 6.0 - 2.0), t_c * d_c * -2.0
        wide = bool(((z.hi - z.lo) > _DTANH_EXACT_WIDTH).any())
        return x.unary(d_c, beta, None, 1.0 - INTERVAL.square(tz),
                       exact=_dtanh_remainder(z, x.c, d_c, beta, t_end) if wide else None, forms=forms)

    def tanh(self, x):
        return self._tanh_model(*self._tanh_parts(x))

    def dtanh(self, x):
        """``tanh'(x) = 1 - tanh(x)^2`` linearised as one function (``f' = -2 t (1 - t^2)``,
        ``f'' = (1 - t^2)(6 t^2 - 2)``, ``t = tanh``), not as the square of tanh's model. Its
        remainder is enclosed exactly from the ends and the stationary points
        (:func:`_dtanh_remainder`) on a batch with a range wider than :data:`_DTANH_EXACT_WIDTH`,
        and elsewhere (or where those are not proved) by the mean-value and Taylor forms (on a
        small box at ``t = 0.5`` a fifth of the composition's remainder)."""
        return self._dtanh_model(*self._tanh_parts(x))

    def tanh_pair(self, x):
        """``(tanh(x), dtanh(x))`` from one set of enclosures (what :class:`JetOps` asks for)."""
        parts = self._tanh_parts(x)
        return self._tanh_model(*parts), self._dtanh_model(*parts)

    def exp(self, x):
        x = self._in(x)
        z, centre, seg = _segment(x)
        e_c = INTERVAL.exp(centre)
        es = INTERVAL.exp(seg)
        return x.unary(e_c, e_c.mid(), es, INTERVAL.exp(z), second=es, deriv_c=e_c)

    def softplus(self, x):
        x = self._in(x)
        z, centre, seg = _segment(x)
        s_c = sigmoid_in(INTERVAL, centre)  # softplus' = sigmoid, softplus'' = sigmoid (1 - sigmoid)
        s = sigmoid_in(INTERVAL, seg)
        return x.unary(INTERVAL.softplus(centre), s_c.mid(), s, INTERVAL.softplus(z),
                       second=s * (1.0 - s), deriv_c=s_c)

    def sin(self, x):
        x = self._in(x)
        z, centre, seg = _segment(x)
        return x.unary(INTERVAL.sin(centre), torch.cos(x.c), INTERVAL.cos(seg), INTERVAL.sin(z),
                       second=-INTERVAL.sin(seg), deriv_c=INTERVAL.cos(centre))

    def cos(self, x):
        x = self._in(x)
        z, centre, seg = _segment(x)
        return x.unary(INTERVAL.cos(centre), -torch.sin(x.c), -INTERVAL.sin(seg), INTERVAL.cos(z),
                       second=-INTERVAL.cos(seg), deriv_c=-INTERVAL.sin(centre))

    def sqrt(self, x):
        x = self._in(x)
        z, centre, seg = _segment(x)
        s = INTERVAL.sqrt(z)  # raises below 0, as the interval namespace does
        s_c = INTERVAL.sqrt(Interval(torch.clamp(x.c, min=0.0), torch.clamp(x.c, min=0.0)))
        pos = seg.lo > 0  # the derivative is bounded on the segment from the centre
        safe_lo = torch.where(pos, seg.lo, torch.ones_like(seg.lo))
        d = 0.5 * INTERVAL.reciprocal(INTERVAL.sqrt(Interval(safe_lo, torch.where(pos, seg.hi, safe_lo))))
        d = Interval(d.lo, torch.where(pos, d.hi, torch.full_like(d.hi, _INF)))
        alpha = torch.where(pos, 0.5 / s_c.mid(), torch.full_like(x.c, _INF))
        return x.unary(s_c, alpha, d, s)

    def reciprocal(self, x):
        x = self._in(x)
        z, centre, seg = _segment(x)
        r = INTERVAL.reciprocal(z)  # raises across 0
        # the segment from the centre may cross 0 where the range does not: no line there
        ok = (seg.lo > 0) | (seg.hi < 0)
        one = torch.ones_like(x.c)
        safe = Interval(torch.where(ok, seg.lo, one), torch.where(ok, seg.hi, one))
        c_safe = torch.where(ok, x.c, one)
        r_c = INTERVAL.reciprocal(Interval(c_safe, c_safe))
        alpha = torch.where(ok, -r_c.mid() ** 2, torch.full_like(x.c, _INF))
        return x.unary(r_c, alpha, -INTERVAL.square(INTERVAL.reciprocal(safe)), r)

    def abs(self, x):
        x = self._in(x)
        lo, hi = x.lo, x.hi
        if not bool((torch.isfinite(lo) & torch.isfinite(hi)).all()):
            return lift(INTERVAL.abs(x.interval()), x.h)  # unbounded somewhere: no line to draw
        # the chord slope s of |z| on [lo, hi] (clamped to [-1, 1]: then |z| >= s z everywhere)
        width = hi - lo
        s = torch.where(width > 0, (hi + lo) / torch.where(width > 0, width, torch.ones_like(width)),
                        torch.sign(x.c))
        s = torch.clamp(s, -1.0, 1.0)
        s = torch.where(lo >= 0, torch.ones_like(s), torch.where(hi <= 0, -torch.ones_like(s), s))
        # |z| - s z is convex: its maximum on [lo, hi] is at an end, its minimum >= 0
        t = torch.maximum(_up(torch.clamp(-lo, min=0) * (1 + s)), _up(torch.clamp(hi, min=0) * (1 - s)))
        t = _up(t * (1 + 4 * _EPS))
        t = torch.where((lo >= 0) | (hi <= 0), torch.zeros_like(t), t)
        half = 0.5 * t
        c = s * x.c + half
        a = None if x.a is None else s.unsqueeze(-1) * x.a
        la = _lin(a, x.h)
        return _make(c, a, x.e + half, x.h, (s * x.c).abs() + half + la, 2, INTERVAL.abs(x.interval()), la)

    def square(self, x):
        return self._in(x)._square()

    def lt(self, a, b):
        """Three-valued ``a < b`` from the model of ``a - b``: ``(surely, possibly)``."""
        h = self._h(a, b)
        d = lift(a, h) - lift(b, h)
        return (d.hi < 0, d.lo < 0)

    def where(self, cond, a, b, c1=False):
        """Across a switch: the mean of the branches, with half their difference's enclosure
        as remainder (the value is one of the two branches)."""
        surely, possibly = cond
        h = self._h(a, b)
        A, B = lift(a, h), lift(b, h)
        diff = (A - B).mag()
        mix = (A + B) * 0.5
        mix = Affine(mix.c, mix.a, _up((mix.e + 0.5 * diff) * (1 + 4 * _EPS)), mix.h, A.interval().hull(B.interval()))
        shape = _broadcast_shapes(A.c.shape, B.c.shape, surely.shape)
        s = torch.broadcast_to(surely, shape)
        p = torch.broadcast_to(possibly, shape)
        return _select(s, _bcast_model(A, shape), _select(p, _bcast_model(mix, shape), _bcast_model(B, shape)))

    def clamp(self, a, lo, hi):
        return self.where(self.lt(a, lo), lo, self.where(self.lt(hi, a), hi, a))

    def track(self, v):
        """Each entry's remainder made a symbol of its own (:meth:`Affine.track`)."""
        return Affine.track([self._in(v)])[0]

    def centred(self, fn, v):
        # the constant fn(0) is evaluated on the point 0 by interval arithmetic
        return fn(v, self) - fn(Interval.point(torch.zeros(1, v.shape[-1], dtype=torch.float64, device=v.device)),
                                INTERVAL)

    def stack(self, items):
        return Affine.stack_along(items, -1)

    def unstack(self, v):
        return [v[..., i] for i in range(v.shape[-1])]

    def linear(self, v, weight, bias=None):
        return self._in(v).linear_along(weight, bias, -1)

    def cat(self, vectors):
        return Affine.cat_along(list(vectors), -1)

    def take(self, v, indices):
        return self._in(v).take_along(indices, -1)

    def sum(self, v):
        return self._in(v).sum(-1)


def _bcast_model(m: Affine, shape) -> Affine:
    c = torch.broadcast_to(m.c, shape)
    e = torch.broadcast_to(m.e, shape)
    a = None if m.a is None else torch.broadcast_to(m.a, (*shape, m.a.shape[-1]))
    iv = m.interval()
    iv = Interval(torch.broadcast_to(iv.lo, shape), torch.broadcast_to(iv.hi, shape))
    return Affine(c, a, e, m.h, iv)


AFFINE = AffineOps()
#: gradients over affine models: ``V`` and ``grad V`` on a box as linear relaxations
AFFINE_JET = JetOps(AFFINE)

"""Backward linear bound propagation (CROWN) for tanh MLP chains, sound in float64.

**V.** For ``y = W_L tanh(... tanh(W_1 x + b_1) ...) + b_L`` on a batch of boxes, a lower bound
of ``lam . y`` is found by substituting backwards from the output: each linear layer maps the
coefficients ``lam -> lam W`` (its bias goes into a constant), and each ``tanh`` is replaced by
one of two lines that hold on the range ``[l, u]`` of its argument, ``s_lo z + t_lo <= tanh(z)
<= s_up z + t_up``: the lower line where the coefficient is positive, the upper one where it is
negative (Zhang et al. 2018, CROWN). At the input the bound is linear in ``x``, minimised over
the box in closed form. The ranges ``[l, u]`` of every layer's arguments come from the same
substitution, started at that layer (with identity coefficients), intersected with the interval
evaluation. Unlike the forward linear relaxation (``falsifiers.affine``), which carries one
line per value with a symmetric remainder, the two lines of a neuron can have different slopes
(chord and tangent on a range where tanh is convex or concave), and every layer's relaxation
is chosen by the sign it is used with (:func:`chain_value`).

**V'.** ``grad V . F = W_L (d_{L-1} * W_{L-1} (... d_0 * (W_0 F)))``, ``d_k = 1 - tanh(z_k)^2``, is
bounded the same way as one expression (:func:`chain_lie_upper`): each product of ``d_k`` and
the tangent is replaced by a McCormick plane, ``d_k`` by lines in ``z_k``, and the coefficients
run back to ``F`` and, through the value chain, to ``x``; at the input ``xi . x + phi . F`` is
maximised over the two affine models' shared slope axes, so the dynamics' own correlations with
the state are kept. Measured in ``benchmarks/README.md``, "Backward bounds of a tanh MLP".

Soundness does not depend on how the slopes or planes are chosen: for any slope the intercepts
are proved enclosures of ``min`` / ``max`` of ``f(z) - s z`` on ``[l, u]`` (by convexity where
tanh keeps its curvature, elsewhere from the ends and the stationary points, bracketed by
enclosures: ``falsifiers.affine._tanh_remainder`` and ``_dtanh_remainder``); where such a
bracket is not proved the lines are the constant ends of the interval enclosure. Rounding: the
substitution is a sum of products of at most ``N`` float operations per path (``N`` counted
from the layers' widths), computed to nearest; its error is at most ``gamma_N`` times the same
sum taken over the absolute values of every factor, which is computed alongside and taken off
twice over (the second share covers the rounding of that sum itself), so each bound holds for
the exact real function.

The chain is not declared by a network: :func:`tanh_chain` reads it off the V network's
symbolic form (``systems.expr``), the same expression every relaxation bounds and the
certificate checks against the torch forward, and gives ``None`` for any other expression.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from .affine import AFFINE, Affine, _dtanh_remainder, _frame, _pad, _tanh_remainder, lift
from .interval import _EPS, _TINY, INTERVAL, Interval, _down, _up, linear_along

__all__ = ["TanhChain", "tanh_chain", "chain_bounds", "chain_value", "chain_lie_upper", "tail_form"]


class TanhChain(NamedTuple):
    """``x -> g(W_L tanh(... tanh(W_1 x + b_1) ...) + b_L)`` (``weights[i]`` ``(out, in)``
    float64 arrays, ``biases[i]`` arrays or ``None``), ``g`` the elementwise ``tail``: operations
    ``("mul", c)``, ``("add", c)``, ``("tanh",)`` in turn on each output (a sigmoid output is
    ``tanh(z / 2) / 2 + 1/2``); with ``centred`` the function minus its value at 0
    (``systems.expr`` ``centred``). The V network's value is the sum of the outputs."""

    weights: tuple
    biases: tuple
    centred: bool
    tail: tuple = ()


class _NotAChain(Exception):
    pass


def _number(c) -> float:
    if isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, float, np.integer, np.floating)):
        raise _NotAChain  # a state-dependent operand (or an array): not an elementwise tail
    return float(c)


class _Traced:
    """A value in :class:`_ChainOps`: the layers applied to the state so far, then the tail."""

    def __init__(self, layers=(), tanh_last=False, tail=(), summed=False, centred=False):
        self.layers, self.tanh_last, self.tail = tuple(layers), tanh_last, tuple(tail)
        self.summed, self.centred = summed, centred

    def _with(self, **changes):
        fields = dict(layers=self.layers, tanh_last=self.tanh_last, tail=self.tail,
                      summed=self.summed, centred=self.centred)
        return _Traced(**{**fields, **changes})

    def closed(self):
        """The value with a last tanh moved into the tail (the output's own, no hidden layer's)."""
        return self._with(tanh_last=False, tail=(("tanh",),)) if self.tanh_last else self

    def then(self, op):
        """The value with the elementwise ``op`` appended to the tail (a last tanh joins it)."""
        if not self.layers or self.summed:
            raise _NotAChain
        v = self.closed()
        return v._with(tail=v.tail + (op,))

    def __mul__(self, c):
        return self.then(("mul", _number(c)))

    def __add__(self, c):
        return self.then(("add", _number(c)))

    def __sub__(self, c):
        return self.then(("add", -_number(c)))

    def __rsub__(self, c):
        return self.then(("mul", -1.0)).then(("add", _number(c)))

    def __neg__(self):
        return self.then(("mul", -1.0))

    def __truediv__(self, c):
        raise _NotAChain  # 1 / c is rounded: the tail holds exact constants only

    __rmul__, __radd__ = __mul__, __add__

    def __getitem__(self, idx):
        raise _NotAChain


class _ChainOps:
    """A namespace that follows an expression only while it is a tanh MLP chain of the state."""

    name = "chain"

    def linear(self, v, weight, bias=None):
        if not isinstance(v, _Traced) or v.tail or v.summed or (v.layers and not v.tanh_last):
            raise _NotAChain  # two linear layers in a row are not the chain's form (merge them)
        w = np.asarray(weight, dtype=np.float64)
        b = None if bias is None else np.asarray(bias, dtype=np.float64)
        return v._with(layers=v.layers + ((w, b),), tanh_last=False)

    def tanh(self, v):
        if not isinstance(v, _Traced) or not v.layers or v.tanh_last or v.summed:
            raise _NotAChain
        return v.then(("tanh",)) if v.tail else v._with(tanh_last=True)

    def centred(self, fn, v):
        if not isinstance(v, _Traced) or v.layers:
            raise _NotAChain
        out = fn(v, self)
        if not isinstance(out, _Traced) or out.centred:
            raise _NotAChain
        return out._with(centred=True)

    def sum(self, v):
        if not isinstance(v, _Traced) or not v.layers or v.summed:
            raise _NotAChain
        return v.closed()._with(summed=True)

    def __getattr__(self, name):  # every other operation ends the chain
        raise _NotAChain


def tanh_chain(vnet) -> TanhChain | None:
    """The V network as a :class:`TanhChain` when its symbolic form is ``sum(g(h(x)))`` or
    ``sum(g(h(x)) - g(h(0)))`` with ``h`` linear layers and tanh in turn, starting and ending with a
    linear layer, and ``g`` elementwise products and sums with numbers and tanh (a sigmoid
    output layer of ``nlc.external``); ``None`` for any other form."""
    try:
        out = vnet.symbolic(_Traced(), _ChainOps())
    except _NotAChain:
        return None
    if not isinstance(out, _Traced) or not out.summed:
        return None
    ws, bs = zip(*out.layers)
    return TanhChain(tuple(ws), tuple(bs), out.centred, out.tail)


def _apply_tail(tail, z: Interval) -> Interval:
    """The elementwise tail on an enclosure of its argument: each operation is monotone in its
    one argument, so the interval evaluation is an enclosure (and the exact range, up to
    rounding)."""
    for op in tail:
        if op[0] == "mul":
            z = z * op[1]
        elif op[0] == "add":
            z = z + op[1]
        else:
            z = INTERVAL.tanh(z)
    return z


def _curvature_lines(l, u, p, s_lo, s_up, at, slope_of, concave, convex):
    """``(t_lo, t_up)``: intercepts of lines of slopes ``s_lo`` below and ``s_up`` above ``f`` on
    ``[l, u]``, valid where ``f`` is ``concave`` or ``convex`` there (elsewhere the caller
    replaces them). ``at(v)`` encloses ``f`` at the points ``v``, ``slope_of(F)`` encloses ``f'``
    from that enclosure. With ``g = f - s z``: on a concave range ``g``'s least value is at an
    end and ``g <= g(p) + |g'(p)| max(p - l, u - p)`` (it lies below its tangent at ``p``); on a
    convex range the mirror image."""
    F_l, F_u, F_p = at(l), at(u), at(p)

    def g(F, v, s):  # f(v) - s v, enclosed
        return F - Interval(v, v) * s

    r = _up(torch.maximum(p - l, u - p))
    slope_p = slope_of(F_p)
    ends_lo = torch.minimum(g(F_l, l, s_lo).lo, g(F_u, u, s_lo).lo)
    ends_hi = torch.maximum(g(F_l, l, s_up).hi, g(F_u, u, s_up).hi)
    tangent_hi = _up(g(F_p, p, s_up).hi + _up((slope_p - s_up).mag() * r))
    tangent_lo = _down(g(F_p, p, s_lo).lo - _up((slope_p - s_lo).mag() * r))
    return torch.where(concave, ends_lo, tangent_lo), torch.where(convex, ends_hi, tangent_hi)


def _tanh_lines(l, u, slopes=None):
    """``(s_lo, t_lo, s_up, t_up)`` with ``s_lo z + t_lo <= tanh(z) <= s_up z + t_up`` for every
    real ``z`` in ``[l, u]``: chord and mid-point tangent where tanh is concave (``l >= 0``) or
    convex (``u <= 0``), the chord's slope for both across 0, intercepts proved.

    With ``g = tanh - s z`` for a slope ``s``: where tanh is concave so is ``g``, whose least
    value on ``[l, u]`` is at an end and which lies below its tangent at any point ``p``, so
    ``g <= g(p) + |g'(p)| max(p - l, u - p)`` (convex: the mirror image); across 0 the extremes
    of ``g`` are enclosed from its ends and stationary points (``_tanh_remainder``). Any slope
    gives true lines; the slopes only decide how tight they are (``slopes``: a pair ``(s_lo,
    s_up)`` in ``[0, 1]`` to use instead, which the tests give)."""
    p = torch.minimum(torch.maximum(0.5 * (l + u), l), u)
    if slopes is None:
        tl, tu = torch.tanh(l), torch.tanh(u)
        w = u - l
        chord = torch.where(w > 0, (tu - tl) / torch.where(w > 0, w, torch.ones_like(w)), 1.0 - tl * tl)
        chord = chord.clamp(0.0, 1.0)
        tm = torch.tanh(p)
        tangent = (1.0 - tm * tm).clamp(0.0, 1.0)
        s_lo = torch.where(u <= 0, tangent, chord)
        s_up = torch.where(l >= 0, tangent, chord)
    else:
        s_lo, s_up = slopes
    concave, convex = l >= 0, u <= 0
    t_lo, t_up = _curvature_lines(l, u, p, s_lo, s_up, lambda v: INTERVAL.tanh(Interval(v, v)),
                                  lambda T: 1.0 - INTERVAL.square(T), concave, convex)
    def remainder(z, s):  # tanh(v) - s v on z
        zero = torch.zeros_like(z.lo)
        return _tanh_remainder(z, zero, Interval(zero, zero), s)

    return _lines_across(l, u, (s_lo, t_lo, s_up, t_up), ~(concave | convex), remainder, INTERVAL.tanh)


def _lines_across(l, u, lines, across, remainder, enclose):
    """``lines`` with the intercepts of the entries ``across`` (where ``f`` changes curvature)
    from ``remainder(z, s) -> (R, ok)``, ``R`` enclosing ``f(v) - s v`` over ``z`` where ``ok``
    (one stacked call for both lines); where not ``ok``, slope 0 and ``enclose(z)``, ``f``'s
    interval enclosure on the range."""
    if not bool(across.any()):
        return lines
    s_lo, t_lo, s_up, t_up = (v.clone() for v in lines)
    la, ua = l[across], u[across]
    k = la.shape[0]
    rem, ok = remainder(Interval(torch.cat([la, la]), torch.cat([ua, ua])), torch.cat([s_lo[across], s_up[across]]))
    f = enclose(Interval(la, ua))
    ok_lo, ok_up = ok[:k], ok[k:]
    s_lo[across] = torch.where(ok_lo, s_lo[across], 0.0)
    t_lo[across] = torch.where(ok_lo, rem.lo[:k], f.lo)
    s_up[across] = torch.where(ok_up, s_up[across], 0.0)
    t_up[across] = torch.where(ok_up, rem.hi[k:], f.hi)
    return s_lo, t_lo, s_up, t_up


def _maxabs(a, b):
    return torch.maximum(a.abs(), b.abs())


def _contract(lam, v):
    """``(B, o)``: ``lam . v`` per box, ``lam`` ``(o, w)`` (shared by the boxes) or ``(B, o, w)``."""
    return v @ lam.T if lam.dim() == 2 else (lam @ v.unsqueeze(-1)).squeeze(-1)


def _left(lam, v):
    """``lam @ v`` for a shared ``lam`` ``(o, w)`` and ``v`` ``(B, w, n)``: one matrix product
    (a broadcast one is a batch of small products, 3-5x slower on a CPU)."""
    B, w, n = v.shape
    return (lam @ v.transpose(0, 1).reshape(w, B * n)).reshape(-1, B, n).transpose(0, 1)


def _times(lam, v):
    """``lam @ v`` per box, ``lam`` ``(o, w)`` (shared) or ``(B, o, w)``, ``v`` ``(B, w, n)``."""
    return _left(lam, v) if lam.dim() == 2 else lam @ v


def _chain_lower(lam, k: int, W, b, lines, x: Affine):
    """``(B, o)`` lower bounds of ``lam . z_k`` on the boxes, ``z_k`` the argument of layer
    ``k``'s output (``z_k = W_k a_{k-1} + b_k``, ``a_{-1} = x``), ``lam`` ``(B, o, width_k)``;
    ``lam=None`` stands for ``[I; -I]`` (``o = 2 width_k``: lower bounds of ``z_k`` and of ``-z_k``).
    ``lines[j]``: layer ``j``'s tanh lines ``(s_lo, t_lo, s_up, t_up)``, each ``(B, width_j)``.

    Coefficients shared by every box (``[W_k; -W_k]`` from the identity) stay ``(o, w)``. Where
    ``o`` exceeds the next layer's input width, the lines' slopes are applied to the next
    layer's weights, ``pos (s_lo W) + neg (s_up W)``, instead of to the coefficients: for
    shared coefficients no ``(B, o, w)`` tensor is made for a layer's ranges (for a 4-128-128-1
    network, 256 x 128 entries a box against 128 x 4), and for a box's own ones two batched
    products replace the elementwise passes over it."""
    if lam is None:  # the identity: its first substitution is exact (no rounding)
        lam = torch.cat([W[k], -W[k]])
        const = torch.zeros(lam.shape[0], dtype=lam.dtype, device=lam.device) if b[k] is None else torch.cat([b[k], -b[k]])
        linear_done, ops = k, 4
    else:
        const = torch.zeros(lam.shape[:2], dtype=lam.dtype, device=lam.device)
        linear_done, ops = k + 1, 0
    mag = lam.abs()  # the substitution over absolute values: bounds |every partial product|
    const_mag = const.abs()
    pending = None  # a shared lam's lines, not applied yet: (pos, neg, s_lo, s_up, s_max)
    for j in range(k, -1, -1):
        if j < linear_done:
            ops += W[j].shape[1] + 4
            if pending is not None:
                pos, neg, s_lo, s_up, s_max = pending
                pending = None
                if b[j] is not None:
                    const = const + _contract(pos, s_lo * b[j]) + _contract(neg, s_up * b[j])
                    const_mag = const_mag + _contract(mag, s_max * b[j].abs())
                lam = _times(pos, s_lo.unsqueeze(-1) * W[j]) + _times(neg, s_up.unsqueeze(-1) * W[j])  # (B, o, in)
                mag = _times(mag, s_max.unsqueeze(-1) * W[j].abs())
            else:
                if b[j] is not None:
                    const = const + lam @ b[j]
                    const_mag = const_mag + mag @ b[j].abs()
                lam, mag = lam @ W[j], mag @ W[j].abs()
        if j > 0:
            s_lo, t_lo, s_up, t_up = lines[j - 1]
            t_max, s_max = _maxabs(t_lo, t_up), torch.maximum(s_lo, s_up)
            pos, neg = lam.clamp(min=0.0), lam.clamp(max=0.0)
            ops += lam.shape[-1] + 4
            const = const + _contract(pos, t_lo) + _contract(neg, t_up)
            const_mag = const_mag + _contract(mag, t_max)
            if lam.shape[-2] > W[j - 1].shape[1]:  # fewer entries in the scaled weights
                pending = (pos, neg, s_lo, s_up, s_max)
            else:
                lam = pos * s_lo[:, None] + neg * s_up[:, None]
                mag = mag * s_max[:, None]
    # x = c + a . d + [-e, e] with |d| <= w: lam . x >= lam . c - |lam a| . w - |lam| . e
    m = 0 if x.a is None else x.a.shape[-1]
    low = const + _contract(lam, x.c) - _contract(lam.abs(), x.e)
    mag_x = x.c.abs() + x.e
    if x.a is not None:
        w = _frame(x.h).widths(x.h, m)
        la = _times(lam, x.a)  # (B, o, m)
        low = low - (la.abs() @ w.unsqueeze(-1)).squeeze(-1)
        mag_x = mag_x + (x.a.abs() @ w.unsqueeze(-1)).squeeze(-1)
    ops += x.c.shape[-1] + m + 8
    total = const_mag + _contract(mag, mag_x)
    gamma = ops * _EPS / (1.0 - ops * _EPS)
    slack = 2.0 * gamma * total + ops * _TINY
    return _down(low - slack)


def _layers(chain: TanhChain, x: Affine):
    """``(W, b, ranges, lines, out)``: the chain's weights on the boxes' device, the enclosures
    of every hidden layer's arguments ``z_k`` (``(B, width_k)`` intervals), their tanh lines,
    and the enclosure of the last linear layer's outputs."""
    dev = x.c.device
    W = [torch.as_tensor(w, dtype=torch.float64, device=dev) for w in chain.weights]
    b = [None if v is None else torch.as_tensor(v, dtype=torch.float64, device=dev) for v in chain.biases]
    natural = x.interval()
    lines, ranges = [], []
    for k in range(len(W)):
        o = W[k].shape[0]
        natural = linear_along(natural, W[k], b[k])
        both = _chain_lower(None, k, W, b, lines, x)
        lo = torch.fmax(both[:, :o], natural.lo)
        hi = torch.fmin(-both[:, o:], natural.hi)
        natural = Interval(lo, hi)
        if k < len(W) - 1:
            ranges.append(natural)
            lines.append(_tanh_lines(lo, hi))
            natural = INTERVAL.tanh(natural)
    return W, b, ranges, lines, natural


def chain_bounds(chain: TanhChain, x: Affine) -> Interval:
    """An enclosure ``(B, outputs)`` of the last linear layer's outputs on the boxes
    where the state is the model ``x`` (``(B, n)``, e.g. ``Affine.variables(lo, hi)``)."""
    return _layers(chain, x)[-1]


def chain_value(chain: TanhChain, x: Affine) -> Interval:
    """An enclosure ``(B,)`` of the V network's value: the sum of the chain's outputs (the tail
    applied), minus their values at 0 where the chain is ``centred``."""
    return _value(chain, chain_bounds(chain, x), x)


def _value(chain: TanhChain, out: Interval, x: Affine) -> Interval:
    """:func:`chain_value` from the enclosure ``out`` of the last linear layer's outputs."""
    out = _apply_tail(chain.tail, out)
    if chain.centred:
        zero = torch.zeros(1, x.c.shape[-1], dtype=torch.float64, device=x.c.device)
        at0 = Interval(zero, zero)
        for i, (w, bias) in enumerate(zip(chain.weights, chain.biases)):
            at0 = linear_along(at0, w, bias)
            if i < len(chain.weights) - 1:
                at0 = INTERVAL.tanh(at0)
        out = out - _apply_tail(chain.tail, at0)
    lo, hi = out.lo, out.hi
    k = lo.shape[-1]
    if k == 1:
        return Interval(lo[:, 0], hi[:, 0])
    scale = 1 + (k + 2) * _EPS
    s_lo, s_hi = lo.sum(-1), hi.sum(-1)
    pad = (lo.abs().sum(-1) + hi.abs().sum(-1)) * ((k + 2) * _EPS) + _TINY
    return Interval(_down(s_lo - pad), _up(s_hi + pad * scale))



#: ``1 - tanh^2`` is concave on ``|z| <= atanh(1/sqrt(3)) = 0.65847...`` and convex outside:
#: bounds of that inflection point, below and above
_DTANH_INFLECTION = (0.6584, 0.6585)


def _dtanh_lines(l, u, slopes=None):
    """``(s_lo, t_lo, s_up, t_up)`` with ``s_lo z + t_lo <= 1 - tanh(z)^2 <= s_up z + t_up`` for
    every real ``z`` in ``[l, u]``: chord and mid-point tangent where ``f = 1 - tanh^2`` keeps its
    curvature (:func:`_curvature_lines`), the chord's slope for both where the range holds an
    inflection point, with intercepts from an enclosure of ``f(v) - 1 - s v`` (``f(0) = 1``) at
    the ends and stationary points (``falsifiers.affine._dtanh_remainder``); where that is not
    proved, slope 0 and the interval enclosure of ``f`` (``slopes``: as in :func:`_tanh_lines`)."""
    p = torch.minimum(torch.maximum(0.5 * (l + u), l), u)
    inner, outer = _DTANH_INFLECTION
    concave = (l >= -inner) & (u <= inner)
    convex = (l >= outer) | (u <= -outer)
    if slopes is None:
        tl, tu, tp = torch.tanh(l), torch.tanh(u), torch.tanh(p)
        w = u - l
        f_l, f_u = 1.0 - tl * tl, 1.0 - tu * tu
        chord = torch.where(w > 0, (f_u - f_l) / torch.where(w > 0, w, torch.ones_like(w)), -2.0 * tl * f_l)
        chord = torch.nan_to_num(chord, nan=0.0).clamp(-1.0, 1.0)
        tangent = torch.nan_to_num(-2.0 * tp * (1.0 - tp * tp), nan=0.0).clamp(-1.0, 1.0)
        s_lo = torch.where(convex, tangent, chord)
        s_up = torch.where(concave, tangent, chord)
    else:
        s_lo, s_up = slopes

    def at(v):
        return 1.0 - INTERVAL.square(INTERVAL.tanh(Interval(v, v)))

    def slope_of(F):  # f' = -2 t (1 - t^2) = -2 t f, from f's enclosure and tanh's
        return INTERVAL.tanh(Interval(p, p)) * F * -2.0

    t_lo, t_up = _curvature_lines(l, u, p, s_lo, s_up, at, slope_of, concave, convex)

    def remainder(z, s):  # f(v) - s v = 1 + (f(v) - f(0) - s v) on z
        zero, one = torch.zeros_like(z.lo), torch.ones_like(z.lo)
        rem, ok = _dtanh_remainder(z, zero, Interval(one, one), s)
        return Interval(_down(1.0 + rem.lo), _up(1.0 + rem.hi)), ok

    return _lines_across(l, u, (s_lo, t_lo, s_up, t_up), ~(concave | convex), remainder,
                         lambda z: 1.0 - INTERVAL.square(INTERVAL.tanh(z)))


def chain_lie_upper(chain: TanhChain, x: Affine, F: Affine, value: bool = False):
    """``(B,)`` upper bounds of ``V' = grad V . F`` on the boxes, for a chain of one output
    whose tail :func:`tail_form` reads (none, a sigmoid, a tanh: ``V = g(h(x))``, minus its value
    at 0 or not), the state ``x`` and the field ``F`` given as affine models of one batch
    (``(B, n)`` each); with ``value``, the pair of them and :func:`chain_value` (from the same
    ranges). A tail ``c tanh(a y + b) + d`` is one more product, ``c a (1 - tanh(u)^2) y'``,
    replaced by a McCormick plane at the top.

    ``V' = W_L (d_{L-1} * (W_{L-1} (... (d_0 * (W_0 F))))`` with ``d_k = 1 - tanh(z_k)^2``: a
    chain of products of two bounded vectors, the tangent ``tau_k`` and ``d_k``. Backwards from
    the output, each product ``d tau`` is replaced by one of its McCormick planes (the upper or
    lower pair by the sign of its coefficient, within a pair the one lower at the ranges'
    centre), which sends coefficients to ``tau_k`` (on through ``W_k`` to the previous product,
    and at the input to ``F``) and to ``d_k``; ``d_k`` is replaced by its lines in ``z_k``
    (:func:`_dtanh_lines`), and ``z_k``'s coefficients run down the value chain through the
    tanh lines of the value bound (:func:`_layers`) to ``x``. The ranges of ``z_k`` are the
    value bound's, those of ``d_k`` the interval of ``1 - tanh^2`` on them, those of ``tau_k``
    the forward linear relaxation's (``falsifiers.affine``). At the input, ``xi . x + phi . F`` over the two
    models' shared slope axes is maximised in closed form. Rounding as in :func:`_chain_lower`:
    the same substitution over absolute values bounds every partial product."""
    form = tail_form(chain)
    if form is None:
        raise ValueError("chain_lie_upper bounds chains of one output whose tail is c tanh(a y + b) + d or a y + b")
    W, b, ranges, lines, out = _layers(chain, x)
    L = len(W) - 1  # hidden layers
    d_rng, t_rng, d_lines, s_rng = _tangent_ranges(chain, ranges, F)
    B = x.c.shape[0]
    const, const_mag, mu, mu_mag, nu, nu_mag = _top(form, W[L][0], b[L], out, s_rng, B)
    ops = 32
    # without hidden layers the last layer's input is x itself: V' = xi . x + phi . F at once
    xi, xi_mag = (nu, nu_mag) if nu is not None else (torch.zeros_like(x.c), torch.zeros_like(x.c))
    phi, phi_mag = mu, mu_mag
    for k in range(L - 1, -1, -1):
        c, c_mag, alpha, alpha_mag, beta, beta_mag = _mccormick(mu, mu_mag, d_rng[k], t_rng[k])
        # d_k by its lines in z_k
        sd_lo, td_lo, sd_up, td_up = d_lines[k]
        over = beta >= 0
        const = const + c + torch.where(over, beta * td_up, beta * td_lo).sum(-1)
        const_mag = const_mag + c_mag + (beta_mag * _maxabs(td_lo, td_up)).sum(-1)
        zeta, zeta_mag = torch.where(over, beta * sd_up, beta * sd_lo), beta_mag * _maxabs(sd_lo, sd_up)
        if nu is not None:  # a_k = tanh(z_k) by its lines
            s_lo, t_lo, s_up, t_up = lines[k]
            up = nu >= 0
            const = const + torch.where(up, nu * t_up, nu * t_lo).sum(-1)
            const_mag = const_mag + (nu_mag * _maxabs(t_lo, t_up)).sum(-1)
            zeta = zeta + torch.where(up, nu * s_up, nu * s_lo)
            zeta_mag = zeta_mag + nu_mag * torch.maximum(s_lo, s_up)
        ops += 2 * W[k].shape[1] + 24
        if b[k] is not None:
            const = const + zeta @ b[k]
            const_mag = const_mag + zeta_mag @ b[k].abs()
        if k > 0:
            nu, nu_mag = zeta @ W[k], zeta_mag @ W[k].abs()
            mu, mu_mag = alpha @ W[k], alpha_mag @ W[k].abs()
        else:
            xi, xi_mag = zeta @ W[0], zeta_mag @ W[0].abs()
            phi, phi_mag = alpha @ W[0], alpha_mag @ W[0].abs()
    top, mag, m = _leaf_max(((xi, xi_mag, x), (phi, phi_mag, F)))
    ops += 2 * (x.c.shape[-1] + m) + 12
    gamma = ops * _EPS / (1.0 - ops * _EPS)
    upper = _up(const + top + (2.0 * gamma * (const_mag + mag) + ops * _TINY))
    return (upper, _value(chain, out, x)) if value else upper


def _top(form, w, bias, out: Interval, s_rng: Interval, B: int):
    """The substitution's start at the output: ``(const, const_mag, mu, mu_mag, nu, nu_mag)``,
    ``mu`` on the last product ``sigma_{L-1}`` and ``nu`` on the last hidden layer's value
    ``a_{L-1}`` (``None``: nothing), for the tail ``form`` (:func:`tail_form`), the last layer's
    weights ``w`` and bias, the range of its output ``y`` and of its tangent ``y'``."""
    A, Bc, C, with_tanh = form
    const = torch.zeros(B, dtype=torch.float64, device=w.device)
    if not with_tanh:  # V' = A y', y' = w . sigma_{L-1}
        mu = (A * w).expand(B, -1)
        return const, torch.zeros_like(const), mu, mu.abs(), None, None
    # V' = C A q y': q = 1 - tanh(u)^2 at u = A y + Bc, one more product (of q and y')
    u = out * A + Bc
    K = torch.full((B, 1), C * A, dtype=torch.float64, device=w.device)
    c0, c0_mag, alpha, alpha_mag, beta, beta_mag = _mccormick(K, K.abs(), 1.0 - INTERVAL.square(INTERVAL.tanh(u)), s_rng)
    sq_lo, tq_lo, sq_up, tq_up = _dtanh_lines(u.lo, u.hi)
    over = beta >= 0
    coef_u = torch.where(over, beta * sq_up, beta * sq_lo)
    const = const + c0 + torch.where(over, beta * tq_up, beta * tq_lo).sum(-1) + (coef_u * Bc).sum(-1)
    coef_mag = beta_mag * _maxabs(sq_lo, sq_up)
    const_mag = c0_mag + (beta_mag * _maxabs(tq_lo, tq_up)).sum(-1) + (coef_mag * abs(Bc)).sum(-1)
    coef_y, coef_y_mag = coef_u * A, coef_mag * abs(A)  # on the last layer's output y
    if bias is not None:
        const = const + (coef_y * bias).sum(-1)
        const_mag = const_mag + (coef_y_mag * bias.abs()).sum(-1)
    return const, const_mag, alpha * w, alpha_mag * w.abs(), coef_y * w, coef_y_mag * w.abs()


def _tangent_ranges(chain: TanhChain, ranges, F: Affine):
    """``(d_ranges, tau_ranges, d_lines, out_range)`` of every hidden layer: ``d_k = 1 -
    tanh(z_k)^2`` as its interval on ``z_k``'s range (with its lines), the tangent ``tau_k`` by
    its forward linear relaxation from ``F`` with ``d_k`` entering as that interval (a model of
    ``d_k`` in x, ``AFFINE.dtanh``, took 2% fewer boxes of the 4-128-128-1 certificate for 23%
    more time), and the range of the last layer's tangent (the outputs' ``y'``)."""
    T = AFFINE.linear(F, chain.weights[0])
    d_rng, t_rng, d_lines = [], [], []
    for k, z in enumerate(ranges):
        d_lines.append(_dtanh_lines(z.lo, z.hi))
        d_rng.append(1.0 - INTERVAL.square(INTERVAL.tanh(z)))
        t_rng.append(T.interval())
        T = AFFINE.linear(lift(d_rng[k], T.h) * T, chain.weights[k + 1])
    return d_rng, t_rng, d_lines, T.interval()


def tail_form(chain: TanhChain):
    """``(a, b, c, with_tanh)``: the chain's output tail as ``g(y) = c tanh(a y + b) + d`` (or ``g(y)
    = a y + b`` without tanh), for a chain of one output whose tail has at most one tanh and
    whose folded constants ``a``, ``b``, ``c`` are floats exactly (a sigmoid output, ``tanh(y /
    2) / 2 + 1/2``, is); ``None`` otherwise. What :func:`chain_lie_upper` bounds."""
    from fractions import Fraction

    if len(chain.weights[-1]) != 1:
        return None
    a, b, c, seen = Fraction(1), Fraction(0), Fraction(1), False
    for op in chain.tail:
        if op[0] == "tanh":
            if seen:
                return None
            seen = True
        elif op[0] == "mul":
            k = Fraction(op[1])
            a, b, c = (a, b, c * k) if seen else (a * k, b * k, c)
        elif not seen:
            b = b + Fraction(op[1])
    if any(Fraction(float(v)) != v for v in (a, b, c)):
        return None
    return float(a), float(b), float(c), seen


def _mccormick(mu, mu_mag, d: Interval, t: Interval):
    """A McCormick plane of each product ``d_i tau_i`` for an upper bound of ``sum mu_i d_i
    tau_i``: the upper pair where ``mu_i >= 0``, the lower pair elsewhere, within a pair the one
    lower (higher) at the ranges' centre. Returns the constant ``(B,)`` and the coefficients on
    ``tau`` and on ``d``, each with its substitution over absolute values."""
    dl, du, tl, tu = d.lo, d.hi, t.lo, t.hi
    dc, tc = 0.5 * (dl + du), 0.5 * (tl + tu)
    pos = mu >= 0
    # upper planes du tau + tl d - du tl (1) and dl tau + tu d - dl tu (2); lower planes
    # dl tau + tl d - dl tl (1) and du tau + tu d - du tu (2): each pair's value at the centre
    one_up = (du * tc + tl * dc - du * tl) <= (dl * tc + tu * dc - dl * tu)
    one_lo = (dl * tc + tl * dc - dl * tl) >= (du * tc + tu * dc - du * tu)
    d_sel = torch.where(pos, torch.where(one_up, du, dl), torch.where(one_lo, dl, du))
    t_sel = torch.where(pos, torch.where(one_up, tl, tu), torch.where(one_lo, tl, tu))
    d_max, t_max = _maxabs(dl, du), _maxabs(tl, tu)
    return (-(mu * d_sel * t_sel).sum(-1), (mu_mag * d_max * t_max).sum(-1),
            mu * d_sel, mu_mag * d_max, mu * t_sel, mu_mag * t_max)


def _leaf_max(terms):
    """``(top, mag, m)``: the largest value of ``sum coef . model`` over the boxes (``terms``:
    ``(coef, coef_mag, model)``, models ``c + a . d + [-e, e]`` of one batch), the substitution
    over absolute values at the input, and the number of slope axes."""
    models = [model for _, _, model in terms]
    m = max(0 if z.a is None else z.a.shape[-1] for z in models)
    top = sum((coef * z.c).sum(-1) + (coef.abs() * z.e).sum(-1) for coef, _, z in terms)
    mag = sum((cmag * (z.c.abs() + z.e)).sum(-1) for _, cmag, z in terms)
    if m:
        h = models[0].h
        w = _frame(h).widths(h, m)
        lin = 0.0
        for coef, cmag, z in terms:
            if z.a is not None:
                a = _pad(z.a, m)
                lin = lin + (coef.unsqueeze(-1) * a).sum(-2)
                mag = mag + (cmag.unsqueeze(-1) * (a.abs() * w.unsqueeze(-2))).sum((-1, -2))
        top = top + (lin.abs() * w).sum(-1)
    return top, mag, m

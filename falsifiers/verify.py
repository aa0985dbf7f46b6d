"""A sound verifier: branch and bound on the decrease condition (no SMT solver).

Proves ``V'(x) + margin + margin_rate ||x||^2 < 0`` (and ``V(x) > 0`` when the condition asks
for positivity) on every point of the region: the box minus the open ball of
``exclude_radius``, optionally within ``{V <= level}``. Each box is bounded in float64 with
outward rounding through the symbolic forms of the system, the controller and the V network.

The default bound (``relaxation="affine"``) is a linear relaxation: ``V`` and ``grad V`` are
propagated as first-order Taylor models over the box (``falsifiers.affine``: every value is
``c + a . (x - x0) + [-e, e]``), so is ``F = f(x, u(x))``, and ``V' = grad V . F`` is one more
product of such models; its maximum on the box is ``c + |a| . h + e`` in closed form,
intersected with the interval enclosure the models carry alongside. ``relaxation="crown"`` adds,
where V is a tanh MLP, backward bounds of V and of ``grad V . F`` as whole expressions
(``falsifiers.crown``) and keeps the tighter. The older interval forms stay available
(``relaxation="centred"``: the tighter of the two below; ``"natural"``: the first alone):

- natural: ``sum_i [dV/dx_i](X) [F_i](X)`` with ``[dV/dx]`` from first-order jets;
- mean-value (centred) form: ``V'(c) + sum_j [dV'/dx_j](X) (X_j - c_j)``, with ``dV'/dx`` from
  second-order jets of ``V`` and first-order jets of ``F``; its excess shrinks with the square
  of the box width, which is what makes small margins provable. It needs ``V'`` Lipschitz on
  the box: where ``V``'s or ``F``'s gradient can jump (``abs``, ``clamp`` and ``where`` at a
  switch, unless the ``where`` is declared ``c1=True``) the Hessian enclosure is unbounded and
  only the natural form counts. ``where`` must define a continuous function (its branches
  agree where they switch): ``nlc.premises`` tests that before a certificate is attempted.

A box that cannot be proved is split in two: by default along its widest side (relative to the
domain), or along the axis that carries the most of its bound's width (``branching="sensitivity"``,
which pays with the centred form and not with the linear relaxation, whose slopes are exact); its centre is evaluated as a
counterexample candidate and reported only when the interval bound at that point proves the
violation (it is bounded only where the condition computed in floating point there is not
clearly met: on the card's certificate none of its 384 centres is, which saves 8-10% of the
verifier's time). ``verified`` only when every box is proved; running out of boxes, time or width
gives ``unknown`` with the unproved boxes attached.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Callable, NamedTuple

import torch

from nlc_registry import ParameterError
from .base import Falsifier, Problem, Result, Status, register
from .affine import AFFINE, AFFINE_JET, Affine, _frame as _affine_frame, _pad, dot
from .crown import chain_lie_upper, chain_value, tail_form, tanh_chain
from .interval import _EPS, _TINY, INTERVAL, Interval, Jet, JetOps, _up, nan_to

__all__ = ["DEFAULT_MAX_BOXES", "RELAXATIONS", "Relaxation", "register_relaxation", "relaxation_named",
           "IntervalVerifier", "bound_violation", "bound_value", "bound_quadratic", "branch_and_bound", "BranchAndBound"]

_JET = JetOps()
#: the verifier's default budget of boxes (a run that needs more says so: ``unknown``, ``max_boxes``)
DEFAULT_MAX_BOXES = 1_000_000
#: :class:`IntervalVerifier`'s ``fill``: the batch its splits aim at where the tree is narrow
DEFAULT_FILL = 256


def default_splits(n: int) -> int:
    """Boxes per axis a search starts from in ``n`` states: 8 up to 3 states (at most 512 boxes),
    2 above (``2^n``: 8 per axis is 4,096 boxes at 4 states and 262,144 at 6, most of them
    provable whole). Measured in ``benchmarks/README.md``, "Coarse starts and the
    sum-of-squares bound": at 4-6 states 2 per axis took 1.2-13x fewer boxes (PVTOL's closed
    form a 13x higher level within the same budget), at 2-3 states 8 took up to 2.8x fewer."""
    return 8 if n <= 3 else 2


def _closed_loop(problem: Problem, x):
    """``F(x) = f(x, u(x))`` in the namespace of ``x`` (Interval, Affine or Jet vector)."""
    if isinstance(x, Jet):
        ops = AFFINE_JET if isinstance(x.v, Affine) else _JET
    else:
        ops = AFFINE if isinstance(x, Affine) else INTERVAL
    u = problem.controller.symbolic(x, ops)
    return problem.system.f_vector(x, u, ops)


def _sum(terms):
    """``terms[0] + terms[1] + ...`` for intervals or jets (no zero element needed)."""
    total = terms[0]
    for t in terms[1:]:
        total = total + t
    return total


def _offsets(lo, hi, c, j) -> Interval:
    """``X_j - c_j`` rounded outwards (the centred forms' factor)."""
    return Interval(lo[..., j], hi[..., j]) - Interval.point(c[..., j])


def _margin(cond, x, ops=INTERVAL):
    """``margin + margin_rate ||x||^2`` on the boxes ``x`` (an Interval or Affine vector) in the
    namespace ``ops``, an enclosure."""
    if cond.margin_rate:
        return ops.sum(ops.square(x)) * float(cond.margin_rate) + float(cond.margin)
    return float(cond.margin)


@dataclass(frozen=True)
class Relaxation:
    """One way to bound a box: an entry of :data:`RELAXATIONS`.

    ``violation(problem, lo, hi) -> (upper, value, sens)``: ``(B,)`` upper bounds of ``V' +
    margin + margin_rate ||x||^2`` on the boxes ``[lo, hi]`` (``(B, n)``, float64; ``inf``, never
    ``nan``, where nothing is known) or, where the region has a ``level`` or an ``inner_level``,
    on the part of each box in that band of V (what the search must prove there; a bound on the
    whole box is one too), an :class:`Interval` enclosing ``V`` there, and ``(B, n)``
    per-axis estimates of what a split along that axis takes off the bound (``nan`` where
    unknown), which ``branching="sensitivity"`` splits along. ``value(problem, lo, hi) ->
    Interval``: an enclosure of ``V`` alone. Both must be sound for every box: ``tests/test_verifier.py`` checks every registered
    relaxation against sampled values."""

    name: str
    violation: Callable
    value: Callable
    summary: str


#: the registered relaxations by name (the CLIs' ``--relaxation`` choices are its keys)
RELAXATIONS: dict[str, Relaxation] = {}


def register_relaxation(name: str, value: Callable, summary: str):
    """Register the decorated ``violation`` function (see :class:`Relaxation`) as ``name``."""
    def deco(fn):
        if name in RELAXATIONS:
            raise ParameterError(f"a relaxation named {name!r} is already registered")
        RELAXATIONS[name] = Relaxation(name, fn, value, summary)
        return fn
    return deco


def relaxation_named(name: str) -> Relaxation:
    """The registered relaxation ``name``; a ``ParameterError`` listing the choices otherwise."""
    try:
        return RELAXATIONS[name]
    except (KeyError, TypeError):
        raise ParameterError(f"relaxation must be one of {', '.join(RELAXATIONS)}, got {name!r}") from None


#: boxes bounded in one evaluation of a relaxation on a CPU (:func:`bound_value`,
#: :func:`bound_violation` cut a larger batch into pieces of this size and join the results):
#: each box's bound depends on that box alone, and the relaxations' tensors grow with the
#: boxes (a 6-state PolarNet's jets carry some 5,000 float64 entries a box), so a batch of
#: thousands no longer fits the processor's caches. One thread, whole against pieces of 1,024,
#: alternating in one process (before the slopes' arithmetic of the same round): a 6-state
#: PolarNet on 4,096 boxes 179-229 boxes/s against 632-651, the 4-state example on 8,192
#: 646-650 against 1,000-1,180, the card 2,961-3,119 against 2,659-2,741 (its searches bound at
#: most a few hundred boxes at once). ``benchmarks/README.md``, "Bounds in cache-sized pieces".
#: Other devices bound the batch whole.
CPU_CHUNK = 1024


def _pieces(lo: torch.Tensor, hi: torch.Tensor):
    """``[(lo, hi)]`` of at most :data:`CPU_CHUNK` boxes each on a CPU; the whole batch elsewhere."""
    if lo.device.type != "cpu" or len(lo) <= CPU_CHUNK:
        return [(lo, hi)]
    return list(zip(lo.split(CPU_CHUNK), hi.split(CPU_CHUNK)))


def _join_intervals(parts) -> Interval:
    return Interval(torch.cat([p.lo for p in parts]), torch.cat([p.hi for p in parts]))


def bound_value(problem: Problem, lo: torch.Tensor, hi: torch.Tensor, relaxation: str = "affine") -> Interval:
    """An enclosure of ``V`` on the boxes ``[lo, hi]``, shape ``(B,)``, by the relaxation named."""
    value = relaxation_named(relaxation).value
    parts = [value(problem, a, b) for a, b in _pieces(lo, hi)]
    return parts[0] if len(parts) == 1 else _join_intervals(parts)


def bound_violation(problem: Problem, lo: torch.Tensor, hi: torch.Tensor, relaxation: str = "affine",
                    sensitivity: bool = False):
    """Upper bound of the violation on each box, and an enclosure of ``V`` there.

    Arguments:
        lo, hi: ``(B, n)`` float64 box corners.
        relaxation: a name in :data:`RELAXATIONS` (module docstring).
        sensitivity: also return, per box and axis, an estimate of what splitting that axis
            takes off the bound (the linear relaxation's ``Affine.sensitivity``; for
            ``"centred"`` ``|[dV'/dx_j]| width_j``, ``nan`` where the centred form is not used).

    Returns:
        ``(upper, V)``: ``(B,)`` upper bounds of ``V' + margin + margin_rate ||x||^2`` and the
        ``Interval`` of ``V`` on each box; ``(upper, V, sens)`` with ``sensitivity``.
    """
    violation = relaxation_named(relaxation).violation
    parts = [violation(problem, a, b) for a, b in _pieces(lo, hi)]
    if len(parts) == 1:
        upper, value, sens = parts[0]
    else:
        upper = torch.cat([p[0] for p in parts])
        value = _join_intervals([p[1] for p in parts])
        sens = None if any(p[2] is None for p in parts) else torch.cat([p[2] for p in parts])
    return (upper, value, sens) if sensitivity else (upper, value)


def _tighter(a: Interval, b: Interval) -> Interval:
    return Interval(torch.maximum(a.lo, b.lo), torch.minimum(a.hi, b.hi))


def _affine_value(problem: Problem, lo, hi) -> Interval:
    return problem.vnet.symbolic(_state(problem, lo, hi), AFFINE).interval()


def _centred_value(problem: Problem, lo, hi) -> Interval:
    """The natural enclosure of V intersected with the centred form ``V(c) + [grad V](X) . (X - c)``."""
    lo, hi = _x_box(problem, lo, hi)
    X = Jet.variables(Interval(lo, hi), order=1)
    J = problem.vnet.symbolic(X, _JET)
    c = 0.5 * (lo + hi)
    Vc = problem.vnet.symbolic(Interval(c, c), INTERVAL)
    centred = Vc + _sum([J.g[..., j] * _offsets(lo, hi, c, j) for j in range(lo.shape[-1])])
    return Interval(torch.maximum(J.v.lo, nan_to(centred.lo, -math.inf)),
                    torch.minimum(J.v.hi, nan_to(centred.hi, math.inf)))


def _both_values(problem: Problem, lo, hi) -> Interval:
    return _tighter(_affine_value(problem, lo, hi), _centred_value(problem, lo, hi))


def bound_quadratic(problem: Problem, lo: torch.Tensor, hi: torch.Tensor, P) -> Interval:
    """An enclosure of ``x^T P x`` (``P`` symmetric, ``(n, n)``) on the boxes, shape ``(B,)``:
    the linear relaxation of the state (through the region's coordinates) with the quadratic
    form bounded as a whole (:func:`falsifiers.affine.dot`)."""
    X = _state(problem, lo, hi)
    PX = AFFINE.linear(X, torch.as_tensor(P, dtype=torch.float64, device=lo.device))
    n = lo.shape[-1]
    return dot([X[..., i] for i in range(n)], [PX[..., i] for i in range(n)]).interval()


def _state(problem: Problem, lo, hi) -> Affine:
    """The state on the boxes as first-order models (through the region's coordinates)."""
    t = problem.region.transform
    return Affine.variables(lo, hi) if t is None else t.x_affine(lo, hi)


def _x_box(problem: Problem, lo, hi):
    """Boxes of the state enclosing the branch and bound's boxes (themselves, without coordinates)."""
    t = problem.region.transform
    if t is None:
        return lo, hi
    box = t.x_hull(lo, hi)
    return box.lo, box.hi


def _affine_violation(problem: Problem, lo, hi):
    """The linear relaxation of ``V' + margin + margin_rate ||x||^2`` and of ``V`` on the boxes
    (two :class:`Affine` models)."""
    X = _state(problem, lo, hi)
    V = problem.vnet.symbolic(Jet.variables(X, order=1), AFFINE_JET)
    F = _closed_loop(problem, X)
    # grad V . F with the products' quadratic parts bounded together: they cancel near 0
    n = lo.shape[-1]
    vdot = dot([V.g[..., i] for i in range(n)], [F[..., i] for i in range(n)], box_qp=True)
    out = vdot + _margin(problem.condition, X, AFFINE)
    out.form = vdot.form  # the form's share of what a split takes off (sensitivity)
    return out, V.v


def band_upper(vdot: Affine, V: Affine, level: float | None, inner: float | None) -> torch.Tensor:
    """``(B,)`` upper bounds of the model ``vdot`` on the part of each box where ``inner <= V <=
    level`` (``None``: no such side), by the models' shared slope axes.

    Both models are ``c + a . d +- e`` over one extended box ``|d_j| <= w_j`` (the state's
    half-widths, then the symbols' 1s, :meth:`Affine.track`), and at a point ``x`` both hold with
    the same ``d(x)``. So ``V(x) <= level`` puts ``d(x)`` in the half-space ``a_V . d <= t1``,
    ``t1 = level - c_V + e_V`` (and ``V >= inner`` in ``-a_V . d <= t2``, ``t2 = c_V + e_V -
    inner``), and the largest ``a . d`` on the box within them is at most, for every ``mu``
    (weak duality of that linear program), ``g(mu) = mu t1 (mu >= 0) or -mu t2 (mu < 0) + sum_j
    w_j |a_j - mu a_V_j|``. ``g`` is convex and piecewise linear, its kinks at ``mu = a_j /
    a_V_j``: its least value over those and 0 (``mu = 0`` is the unconstrained bound), rounded
    up, plus ``c + e``. Where the box sits across a level set with ``V' >= 0`` just outside it,
    this proves the box's inside part, which the bound on the whole box cannot."""
    m = max(vdot.a.shape[-1] if vdot.a is not None else 0, V.a.shape[-1] if V.a is not None else 0)
    if vdot.a is None or V.a is None or m == 0:
        return torch.full_like(vdot.c, math.inf)
    a = _pad(vdot.a, m)
    b = torch.broadcast_to(_pad(V.a, m), a.shape)
    w = _frame_widths(vdot.h, m)
    inf = torch.full_like(V.c, math.inf)
    t1 = inf if level is None else _up(_up(float(level) - V.c) + V.e)
    t2 = inf if inner is None else _up(_up(V.c - float(inner)) + V.e)
    safe = torch.where(b != 0, b, torch.ones_like(b))
    mu = torch.cat([torch.zeros_like(a[..., :1]), torch.where(b != 0, a / safe, torch.zeros_like(a))], -1)  # (B, m + 1)
    mu = torch.where(torch.isfinite(mu), mu, torch.zeros_like(mu))
    side = torch.where(mu >= 0, mu * t1[..., None], -mu * t2[..., None])
    side = torch.where(mu == 0, torch.zeros_like(side), side)  # 0 * inf: no constraint is used
    terms = (a[..., None, :] - mu[..., None] * b[..., None, :]).abs() * w[..., None, :]
    scale = (a.abs()[..., None, :] + (mu[..., None] * b[..., None, :]).abs()) * w[..., None, :]
    # each term's rounding is within 3 eps of its scale, the sum's within (m + 2) eps of the total
    g = side + terms.sum(-1) + (m + 6) * _EPS * (scale.sum(-1) + side.abs()) + _TINY
    best = torch.nan_to_num(g, nan=math.inf).min(-1).values
    # each sum rounded up by one ulp (a scaling by 1 + eps would move a negative bound down)
    return nan_to(_up(_up(vdot.c + vdot.e) + best), math.inf)


def _frame_widths(h, m: int):
    """The half-widths of ``m`` slope axes of a batch of boxes with half-widths ``h``."""
    return _affine_frame(h).widths(h, m)


@register_relaxation("affine", _affine_value, "linear relaxation: V, grad V and F as first-order Taylor models")
def _affine_bounds(problem: Problem, lo, hi):
    vdot, V = _affine_violation(problem, lo, hi)
    upper = nan_to(vdot.hi, math.inf)
    region = problem.region
    if region.level is not None or region.inner_level is not None:
        upper = torch.minimum(upper, band_upper(vdot, V, region.level, region.inner_level))
    value = V.interval()
    sens = vdot.sensitivity()
    wide = ~torch.isfinite(upper)
    if bool(wide.any()):
        # a relaxation that overflowed (a steep function on a wide box): the interval forms
        up2, v2, _ = _centred_violation(problem, lo[wide], hi[wide])
        upper = upper.clone()
        upper[wide] = torch.minimum(upper[wide], up2)
        lo_v, hi_v = value.lo.clone(), value.hi.clone()
        lo_v[wide] = torch.maximum(lo_v[wide], v2.lo)
        hi_v[wide] = torch.minimum(hi_v[wide], v2.hi)
        value = Interval(lo_v, hi_v)
        sens = torch.where(wide[:, None], math.nan, sens)
    return upper, value, sens


def _crown_value(problem: Problem, lo, hi) -> Interval:
    """The linear relaxation's enclosure of V intersected, where V's symbolic form is a tanh
    MLP chain (``falsifiers.crown.tanh_chain``), with the chain's backward bound."""
    value = _affine_value(problem, lo, hi)
    chain = tanh_chain(problem.vnet)
    return value if chain is None else _tighter(value, chain_value(chain, _state(problem, lo, hi)))


@register_relaxation("crown", _crown_value,
                     "affine, and where V is a tanh MLP also backward propagation (CROWN) of V and of grad V . F")
def _crown_violation(problem: Problem, lo, hi):
    """The linear relaxation's bounds, and where V is a tanh MLP chain the tighter of them and
    ``falsifiers.crown``'s backward bounds: of ``V' = grad V . F`` (and V from the same ranges)
    on the boxes the linear relaxation does not prove, for a chain of one output with at most a
    sigmoid or tanh output (``falsifiers.crown.tail_form``); for other chains of V where its
    enclosure can decide a box."""
    upper, value, sens = _affine_bounds(problem, lo, hi)
    chain = tanh_chain(problem.vnet)
    if chain is None:
        return upper, value, sens
    todo = ~(upper < 0)
    if tail_form(chain) is not None:
        # V' by backward propagation through grad V . F, and V from the same ranges, on the
        # boxes the linear relaxation left (the others are proved)
        if bool(todo.any()):
            X = _state(problem, lo[todo], hi[todo])
            lie, part = chain_lie_upper(chain, X, _closed_loop(problem, X), value=True)
            margin = _margin(problem.condition, X, AFFINE)
            lie = nan_to(_up(lie + (margin.hi if isinstance(margin, Affine) else margin)), math.inf)
            upper = upper.clone()
            upper[todo] = torch.minimum(upper[todo], lie)
            value = _tighter_on(value, todo, part)
        return upper, value, sens
    # V's enclosure decides a box only where V' is not proved below 0 and the enclosure holds a
    # threshold the search compares it with (the level, the inner level, 0 where positivity is
    # asked): the backward bound is computed on those boxes alone, and the others keep the
    # linear relaxation's (an enclosure too)
    region = problem.region
    could = problem.condition.check_positivity & ~(value.lo > 0)
    if region.level is not None:
        could = could | ((value.lo <= region.level) & (value.hi > region.level))
    if region.inner_level is not None:
        could = could | ((value.hi >= region.inner_level) & (value.lo < region.inner_level))
    need = ~(upper < 0) & could
    if bool(need.all()):
        return upper, _tighter(value, chain_value(chain, _state(problem, lo, hi))), sens
    if bool(need.any()):
        value = _tighter_on(value, need, chain_value(chain, _state(problem, lo[need], hi[need])))
    return upper, value, sens


def _tighter_on(value: Interval, mask, part: Interval) -> Interval:
    """``value`` intersected with ``part`` on the boxes of ``mask`` (``part`` holds those only)."""
    lo, hi = value.lo.clone(), value.hi.clone()
    lo[mask] = torch.maximum(lo[mask], part.lo)
    hi[mask] = torch.minimum(hi[mask], part.hi)
    return Interval(lo, hi)


@register_relaxation("affine+centred", _both_values, "the tighter of affine and centred on each box")
def _both_violation(problem: Problem, lo, hi):
    # the linear relaxation bounds each product of grad V and F on its own, the centred form
    # integrates the Hessian of V' (small where V' is a quadratic form whose terms cancel, as
    # for an LQR closed loop with an ill-conditioned P)
    up_a, v_a, s_a = _affine_bounds(problem, lo, hi)
    up_c, v_c, _ = _centred_violation(problem, lo, hi)
    return torch.minimum(up_a, up_c), _tighter(v_a, v_c), s_a


def _with_margin(problem: Problem, upper, box: Interval):
    return nan_to((Interval(upper, upper) + _margin(problem.condition, box)).hi, math.inf)


@register_relaxation("centred", _centred_value, "interval forms: the tighter of mean-value (centred) and natural")
def _centred_violation(problem: Problem, lo, hi):
    lo, hi = _x_box(problem, lo, hi)
    box = Interval(lo, hi)
    n = lo.shape[-1]
    V = problem.vnet.symbolic(Jet.variables(box, order=2), _JET)
    F = _closed_loop(problem, Jet.variables(box, order=1))
    vdot = _sum([Jet(V.g[..., i], V.h[..., i, :]) * F[..., i] for i in range(n)])  # a jet: V' and grad V'
    natural = vdot.v.hi
    c = 0.5 * (lo + hi)
    cbox = Interval(c, c)
    Vc = problem.vnet.symbolic(Jet.variables(cbox, order=1), _JET)
    Fc = _closed_loop(problem, cbox)
    vdot_c = _sum([Vc.g[..., i] * Fc[..., i] for i in range(n)])
    spread = _sum([vdot.g[..., j] * _offsets(lo, hi, c, j) for j in range(n)])
    centred = nan_to((vdot_c + spread).hi, math.inf)  # inf * 0 from unbounded Hessians
    sens = vdot.g.mag() * (hi - lo)
    sens = torch.where(torch.isfinite(centred)[:, None] & (centred < natural)[:, None], sens, math.nan)
    return _with_margin(problem, torch.minimum(natural, centred), box), V.v, sens


@register_relaxation("natural", _centred_value, "natural interval form: sum_i [dV/dx_i](X) [F_i](X)")
def _natural_violation(problem: Problem, lo, hi):
    lo, hi = _x_box(problem, lo, hi)
    box = Interval(lo, hi)
    V = problem.vnet.symbolic(Jet.variables(box, order=1), _JET)
    F = _closed_loop(problem, box)
    upper = _sum([V.g[..., i] * F[..., i] for i in range(lo.shape[-1])]).hi
    return _with_margin(problem, upper, box), V.v, torch.full_like(lo, math.nan)


def _positive(name, value, kind=int):
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0
    if not ok:
        raise ParameterError(f"{name} must be a positive number, got {value!r}")
    return kind(value)


class Decision(NamedTuple):
    """What ``decide(lo, hi)`` of :func:`branch_and_bound` says of ``B`` boxes: ``ok`` ``(B,)``
    proved; ``score`` ``(B, n)`` where to split (``None``: the widest side); ``bound`` ``(B,)``
    the proved upper bound of the condition's left side on the boxes that needed it (``-inf`` on
    the others), whose largest value the search reports as ``stats["max_proved_bound"]``."""

    ok: torch.Tensor
    score: torch.Tensor | None = None
    bound: torch.Tensor | None = None


@dataclass
class BranchAndBound:
    """What :func:`branch_and_bound` found: ``complete`` when every box was decided.

    ``unproved``: every box left undecided, ``(K, 2, n)``; ``frontier``: those of them that can
    still be split (the rest reached the minimum width)."""

    complete: bool
    stop_reason: str | None
    unproved: torch.Tensor
    points: torch.Tensor | None
    values: torch.Tensor | None
    stats: dict
    frontier: torch.Tensor | None = None


@dataclass(frozen=True)
class _Budget:
    """The settings one branch and bound needs (picklable: no executor, no closures)."""

    max_boxes: int
    deadline_s: float | None  # seconds from the start of this piece of work
    batch: int
    min_width: float
    max_points: int
    fill: int = 0  # split undecided boxes into up to this many children a batch (0: bisect once)


def _frame(region, device=None):
    """The box the search splits: the domain, or a box of ``z`` covering it (``x = T z``), as
    float64 tensors on ``device``."""
    if region.transform is not None:
        return tuple(t.to(device) for t in region.transform.z_box())
    return region.domain.tensors(torch.float64, device)


def grid_cells(lower, upper, k: int, fixed: tuple | None = None, device=None):
    """The ``k^n`` cells of a regular grid of the box ``[lower, upper]`` as ``(lo, hi)``,
    ``(k^n, n)`` float64 each (the cells' corners are the grid's points, so they tile the box
    exactly). ``fixed=(i, value)``: the face ``x_i = value`` instead, as ``k^(n-1)`` degenerate
    cells with ``lo_i = hi_i = value``. The cells are made on ``device``."""
    n = len(lower)
    edges = [torch.linspace(float(a), float(b), k + 1, dtype=torch.float64, device=device)
             for a, b in zip(lower, upper)]
    ks = torch.arange(k, device=device)
    idx = torch.cartesian_prod(*[ks] * n).reshape(-1, n) if n > 1 else ks[:, None]
    if fixed is not None:
        idx = idx[idx[:, fixed[0]] == 0]
    lo = torch.stack([edges[i][idx[:, i]] for i in range(n)], -1)
    hi = torch.stack([edges[i][idx[:, i] + 1] for i in range(n)], -1)
    if fixed is not None:
        lo[:, fixed[0]] = hi[:, fixed[0]] = float(fixed[1])
    return lo, hi


def bisect(lo, hi, axis):
    """Each box ``[lo, hi]`` split in two at the midpoint of its side ``axis`` (``(B,)``): the
    ``2B`` children as ``(lo, hi)``, the first halves then the second halves."""
    mid = (0.5 * (lo + hi)).gather(1, axis[:, None])[:, 0]
    rows = torch.arange(len(lo), device=lo.device)
    hi_left, lo_right = hi.clone(), lo.clone()
    hi_left[rows, axis] = mid
    lo_right[rows, axis] = mid
    return torch.cat([lo, lo_right]), torch.cat([hi_left, hi])


def _times(k: int, fill: int) -> int:
    """How many bisections each of ``k`` undecided boxes gets: one, or more while their
    children stay within ``fill`` (at most 8)."""
    t = 1
    while t < 8 and k << (t + 1) <= fill:
        t += 1
    return t


def _split(lo, hi, key, min_w, times: int):
    """Each box ``[lo, hi]`` bisected ``times`` times, each time along the side of greatest
    ``key`` (``(B, n)``), which halves on a side that was split (a width, or an estimate of
    what the side's width adds to the bound). The children tile their box exactly."""
    for i in range(times):
        axis = torch.argmax(key, dim=-1)
        lo, hi = bisect(lo, hi, axis)
        if i + 1 == times:
            break
        rows = torch.arange(len(axis), device=key.device)
        key = key.clone()
        key[rows, axis] = key[rows, axis] * 0.5
        key = torch.cat([key, key])
        key = torch.where(hi - lo > min_w, key, -math.inf)
        if not bool(torch.isfinite(key.max(-1).values).all()):
            break  # a child at the minimum width on every side
    return lo, hi


def _initial_boxes(region, k: int, device=None):
    dlo, dhi = _frame(region, device)
    return grid_cells(dlo, dhi, k, device=device)


def _needs_proof(region, lo, hi) -> torch.Tensor:
    """``(B,)``: the boxes that meet the region. A box wholly inside the open excluded ball needs
    no proof, nor (in other coordinates) a box of ``z`` whose state lies wholly outside the domain."""
    t = region.transform
    if t is None:
        far = torch.maximum(lo.abs(), hi.abs()).norm(dim=-1)
        return ~(far < region.exclude_radius)
    xb = t.x_hull(lo, hi)
    d_lo, d_hi = region.domain.tensors(torch.float64, lo.device)
    far = torch.maximum(xb.lo.abs(), xb.hi.abs()).norm(dim=-1)
    missed = ((xb.hi < d_lo) | (xb.lo > d_hi)).any(-1)
    return ~(far < region.exclude_radius) & ~missed


def _serial(region, decide, confirm, b: _Budget, lo, hi) -> BranchAndBound:
    """Depth-first branch and bound from the boxes ``[lo, hi]`` within the budget ``b``."""
    t0 = time.perf_counter()
    deadline = None if b.deadline_s is None else t0 + b.deadline_s
    device = lo.device
    dlo, dhi = _frame(region, device)
    n = len(dlo)
    t = region.transform
    stack = [(lo, hi)] if len(lo) else []
    processed = proved = 0
    min_w = b.min_width * (dhi - dlo)
    found, found_val, unknown = [], [], []
    stop_reason = None
    worst = -math.inf
    with torch.no_grad():
        while stack:
            if processed >= b.max_boxes:
                stop_reason = "max_boxes"
                break
            if deadline is not None and time.perf_counter() > deadline:
                stop_reason = "time_limit"
                break
            lo, hi = stack.pop()
            if len(lo) > b.batch:
                stack.append((lo[b.batch:], hi[b.batch:]))
                lo, hi = lo[:b.batch], hi[:b.batch]
            processed += len(lo)
            outside = _needs_proof(region, lo, hi)
            proved += int((~outside).sum())
            lo, hi = lo[outside], hi[outside]
            if not len(lo):
                continue
            d = decide(lo, hi)
            d = d if isinstance(d, Decision) else Decision(d)  # a plain (B,) bool tensor
            ok, score = d.ok, d.score
            if d.bound is not None and len(d.bound):
                worst = max(worst, float(d.bound.max()))
            proved += int(ok.sum())
            lo, hi = lo[~ok], hi[~ok]
            score = None if score is None else score[~ok]
            if not len(lo):
                continue
            centre = 0.5 * (lo + hi)
            if confirm is not None:
                pts, vals = confirm(centre)
                if len(pts):
                    found.append(pts)
                    found_val.append(vals)
                    if sum(len(p) for p in found) >= b.max_points:
                        stop_reason = "counterexamples"
                        break
            width = hi - lo
            splittable = (width > min_w).any(-1)
            if (~splittable).any():
                unknown.append(torch.stack([lo[~splittable], hi[~splittable]], 1))
            lo, hi, width = lo[splittable], hi[splittable], width[splittable]
            if not len(lo):
                continue
            # widest relative to the domain; in whitened coordinates, where the sublevel sets are
            # nearly balls but the frame covering the domain is not, widest in absolute terms
            key = width / (dhi - dlo) if t is None else width
            if score is not None:
                # split where the bound's excess comes from; the widest side where no score is known
                score = score[splittable]
                known = torch.isfinite(score).all(-1, keepdim=True)
                key = torch.where(known, score + 1e-12 * key, key)
                key = torch.where(width > min_w, key, -math.inf)  # a side at the minimum width stays
            stack.append(_split(lo, hi, key, min_w, _times(len(lo), b.fill)))
    stats = {"boxes": processed, "evaluations": processed, "proved_boxes": proved, "max_proved_bound": worst,
             "wall_time_s": time.perf_counter() - t0}
    return _outcome(stop_reason, [torch.stack([a, c], 1) for a, c in stack], unknown, found, found_val, stats,
                    b.max_points, n, device)


def _outcome(stop_reason, frontier: list, unknown: list, points: list, values: list, stats: dict, max_points: int,
             n: int, device=None) -> BranchAndBound:
    """A search's :class:`BranchAndBound` from the boxes it left (``frontier``: still splittable,
    ``unknown``: at the minimum width; lists of ``(K, 2, n)``) and the points it proved."""
    empty = torch.zeros(0, 2, n, dtype=torch.float64, device=device)
    frontier = torch.cat(frontier) if frontier else empty
    unknown = torch.cat(unknown) if unknown else empty
    unproved = torch.cat([frontier, unknown])
    stats["unproved_boxes"] = int(len(unproved))
    if points:
        pts, vals = torch.cat(points), torch.cat(values)
        order = torch.argsort(vals, descending=True)[:max_points]
        return BranchAndBound(False, stop_reason or "counterexamples", unproved, pts[order], vals[order], stats, frontier)
    if stop_reason is None and len(unknown):
        stop_reason = "min_width"
    return BranchAndBound(stop_reason is None, stop_reason, unproved, None, None, stats, frontier)


def _on_cpu(out: BranchAndBound) -> BranchAndBound:
    """The search's boxes and points as CPU tensors (what the verifier's callers get, whatever
    device the search ran on)."""
    cpu = lambda t: None if t is None else t.cpu()
    return replace(out, unproved=cpu(out.unproved), points=cpu(out.points), values=cpu(out.values),
                   frontier=cpu(out.frontier))


def _piece(args):
    """One worker's share of a parallel branch and bound (a module-level function: picklable)."""
    region, decide, confirm, budget, boxes = args
    torch.set_num_threads(1)
    return _serial(region, decide, confirm, budget, boxes[:, 0], boxes[:, 1])


def branch_and_bound(region, decide, confirm=None, settings=None, device=None) -> BranchAndBound:
    """Split the region's box until ``decide(lo, hi) -> (B,) bool`` holds on every box that
    meets the region (boxes inside the excluded ball are skipped).

    ``confirm(points) -> (points, values)`` receives the centres of undecided boxes and returns
    those that provably break the property; the search stops once ``max_points`` are found.
    ``settings`` supplies ``max_boxes, time_limit, batch, min_width, initial_splits, max_points``
    and ``executor``. The stop rule is the number of boxes (deterministic for given networks);
    ``time_limit`` (seconds, ``None`` for none) is an explicit extra, reported as the stop reason
    when it fired.

    With an ``executor`` (anything with ``map(fn, items) -> list``, such as
    :class:`nlc.cluster.DaskExecutor`), the frontier is dealt out in rounds: each round splits
    the undecided boxes into ``4 x workers`` pieces, each worker runs this same search on its
    piece with an equal share of what is left of the budget, and the boxes its share did not
    decide go back into the next round's frontier. With ``fill=0`` every box is bounded and split
    exactly as in the serial search (its fate depends on it alone), so a search that completes
    processes the same boxes and gives the same verdict; with counterexamples the points found
    may differ. With ``fill > 0`` how many pieces a box is split into depends on how many boxes
    are undecided beside it, so the pieces' box counts differ from the serial search's (each
    verdict is sound either way).

    ``device``: where the boxes are made, bounded and split (``decide`` and ``confirm`` get
    tensors on it; the result's tensors are on it too).
    """
    s = settings or IntervalVerifier()
    t0 = time.perf_counter()
    k = s.initial_splits if s.initial_splits is not None else default_splits(region.domain.dim)
    lo, hi = _initial_boxes(region, k, device)
    executor = getattr(s, "executor", None)
    budget = lambda boxes, secs: _Budget(boxes, secs, s.batch, s.min_width, s.max_points, getattr(s, "fill", 0))
    if executor is None:
        return _serial(region, decide, confirm, budget(s.max_boxes, s.time_limit), lo, hi)
    workers = max(1, int(getattr(executor, "workers", 1)))
    frontier = torch.stack([lo, hi], 1)
    n = lo.shape[-1]
    used = proved = 0
    worst = -math.inf
    unknown, points, values = [], [], []
    stop_reason = None
    while len(frontier):
        left = s.max_boxes - used
        secs = None if s.time_limit is None else s.time_limit - (time.perf_counter() - t0)
        if left <= 0:
            stop_reason = "max_boxes"
            break
        if secs is not None and secs <= 0:
            stop_reason = "time_limit"
            break
        k = min(4 * workers, len(frontier))
        pieces = torch.tensor_split(frontier, k)
        share = max(1, left // k)
        outs = executor.map(_piece, [(region, decide, confirm, budget(share, secs), p) for p in pieces])
        frontier = torch.cat([o.frontier for o in outs])
        for o in outs:
            used += o.stats["boxes"]
            proved += o.stats["proved_boxes"]
            worst = max(worst, o.stats["max_proved_bound"])
            unknown.append(o.unproved[len(o.frontier):])
            if o.points is not None:
                points.append(o.points)
                values.append(o.values)
        if any(o.stop_reason == "time_limit" for o in outs):
            stop_reason = "time_limit"
            break
        if points:
            stop_reason = "counterexamples"
            break
    stats = {"boxes": used, "evaluations": used, "proved_boxes": proved, "max_proved_bound": worst,
             "wall_time_s": time.perf_counter() - t0, "workers": workers}
    return _outcome("counterexamples" if points else stop_reason, [frontier], unknown, points, values, stats,
                    s.max_points, n, device)


@register("interval")
class IntervalVerifier(Falsifier):
    """Interval branch and bound; the only built-in method that may answer ``verified``.

    Arguments:
        max_boxes: boxes to process before giving up (``unknown``, stopped by ``max_boxes``):
            the budget, counted in work so that the answer does not depend on the machine's load.
        time_limit: seconds before giving up, or ``None`` (default) for no clock; a run it
            stops is ``unknown`` with the reason ``time_limit``, which says nothing about V.
        batch: boxes bounded at once.
        min_width: boxes narrower than this (relative to the domain) are not split further.
        initial_splits: the domain starts as this many boxes per axis; ``None`` (default):
            :func:`default_splits` (8 up to 3 states, 2 above), the search then splitting the
            boxes that are undecided.
        relaxation: how a box is bounded, one of :data:`RELAXATIONS`: ``"affine"`` (default,
            the linear relaxation), ``"crown"`` (the linear relaxation and, where V is a tanh
            MLP, backward bounds of V and V': ``falsifiers.crown``), ``"centred"`` (the tighter
            of the centred and the natural interval forms), ``"natural"``. Measured in
            ``benchmarks/README.md``.
        branching: ``"widest"`` (default) splits a box along its widest side (relative to the
            domain); ``"sensitivity"`` along the axis whose split is estimated to take the
            most off its bound (the linear relaxation's ``Affine.sensitivity``: the slopes'
            ``|a_j| h_j / 2`` and the share of ``grad V . F``'s quadratic form; the centred
            form's ``|[dV'/dx_j]| width_j``). Measured in ``benchmarks/README.md``: with the
            linear relaxation the widest side still needs as many or 1.4-2.5x fewer boxes, with the
            centred form sensitivity needs up to 1.3x fewer.
        executor: run the search on several processes (see :func:`branch_and_bound`):
            ``nlc.cluster.DaskExecutor`` on a local or a remote Dask cluster; ``None``: serial.
        fill: where fewer boxes are undecided than this, each is split into up to ``fill / k``
            pieces at once (``k`` undecided, up to 8 bisections each) instead of two, so that
            the next batch is about ``fill`` boxes; 0 bisects once. A bound costs a fixed
            overhead per operation plus a share per box, and a narrow tree (the 2-state
            certificates are 20-30 levels deep and at most a few hundred boxes wide) pays the
            overhead at every level: more boxes in fewer, fuller batches. Measured in
            ``benchmarks/README.md`` ("Fuller batches"); the verdicts' soundness does not depend on it.
    """

    sound = True

    def __init__(self, max_boxes: int = DEFAULT_MAX_BOXES, time_limit: float | None = None, batch: int = 8192,
                 min_width: float = 1e-7, initial_splits: int | None = None, relaxation: str = "affine",
                 max_points: int = 512, branching: str = "widest", executor=None, fill: int = DEFAULT_FILL):
        self.max_boxes = _positive("interval max_boxes", max_boxes)
        self.time_limit = None if time_limit is None else _positive("interval time_limit", time_limit, float)
        self.batch = _positive("interval batch", batch)
        self.min_width = _positive("interval min_width", min_width, float)
        self.initial_splits = None if initial_splits is None else _positive("interval initial_splits", initial_splits)
        self.relaxation = relaxation_named(relaxation).name
        self.max_points = _positive("interval max_points", max_points)
        if branching not in ("sensitivity", "widest"):
            raise ParameterError(f"interval branching must be 'sensitivity' or 'widest', got {branching!r}")
        self.branching = branching
        if executor is not None and not callable(getattr(executor, "map", None)):
            raise ParameterError(f"interval executor must have a map(fn, items) method, got {type(executor).__name__}")
        self.executor = executor
        if int(fill) != fill or fill < 0:
            raise ParameterError(f"interval fill must be an integer >= 0, got {fill!r}")
        self.fill = int(fill)

    def _run(self, problem: Problem, warm_starts=None) -> Result:
        region = problem.region
        check_pos = problem.condition.check_positivity
        by_sensitivity, relaxation = self.branching == "sensitivity", self.relaxation  # no self in the closures:
        # they travel to the workers of a parallel search
        ellipsoid = region.ellipsoid(problem.device)

        def decide(lo, hi):
            upper, value, sens = bound_violation(problem, lo, hi, relaxation, sensitivity=True)
            ok = upper < 0
            if check_pos:
                xlo, xhi = _x_box(problem, lo, hi)
                near = torch.clamp(torch.maximum(xlo, -xhi), min=0).norm(dim=-1)  # distance to the origin
                ok = ok & (value.lo > 0) & (near > 0)
            excluded = torch.zeros_like(ok)
            if region.level is not None:
                excluded = excluded | (value.lo > region.level)
            if region.inner_level is not None:
                excluded = excluded | (value.hi < region.inner_level)
            if ellipsoid is not None:  # a box wholly in the excluded ellipsoid needs no proof
                excluded = excluded | (bound_quadratic(problem, lo, hi, ellipsoid[0]).hi <= ellipsoid[1])
            bound = torch.where(ok & ~excluded, upper, -math.inf)
            return Decision(ok | excluded, sens if by_sensitivity else None, bound)

        confirm = IntervalVerifier._confirm
        to_x = (lambda z: z) if region.transform is None else region.transform.points
        out = _on_cpu(branch_and_bound(region, decide, lambda pts: confirm(problem, to_x(pts)), self, problem.device))
        n = region.domain.dim
        if out.points is not None:
            return Result(Status.COUNTEREXAMPLES, out.points, out.values, out.stats,
                          "violations proved by interval evaluation at the points")
        none = torch.zeros(0, n, dtype=torch.float64, device="cpu")
        if out.complete:
            return Result(Status.VERIFIED, none, none[:, 0], out.stats, "every box proved")
        res = Result(Status.UNKNOWN, none, none[:, 0], out.stats,
                     f"stopped by {out.stop_reason} with {len(out.unproved)} unproved boxes")
        res.unproved = res.searched = out.unproved
        if region.transform is not None and len(out.unproved):  # as boxes of the state
            xb = region.transform.x_hull(out.unproved[:, 0], out.unproved[:, 1])
            res.unproved = torch.stack([xb.lo, xb.hi], 1)
        res.stats["stop_reason"] = out.stop_reason
        return res

    @staticmethod
    def _confirm(problem: Problem, pts: torch.Tensor):
        """Points in the region whose violation is proved ``>= 0`` by interval evaluation there.

        Only the points whose violation, evaluated in the networks' floating point, is not
        clearly negative are bounded (:func:`_candidates`): a proved lower bound ``>= 0`` at a
        point whose computed value is below ``-slack`` would need a rounding error larger than
        ``slack``. This only decides which points are worth the interval evaluation; nothing is
        proved by it."""
        pts = pts[problem.region.contains(pts)]
        pts = pts[_candidates(problem, pts)]
        if not len(pts):
            return pts, pts[:, 0]
        lower, value = _point_lower(problem, pts)
        if problem.condition.check_positivity:
            lower = torch.maximum(lower, -value.hi)
        if problem.region.level is not None:
            lower = torch.where(value.hi <= problem.region.level, lower, torch.full_like(lower, -math.inf))
        if problem.region.inner_level is not None:
            lower = torch.where(value.lo >= problem.region.inner_level, lower, torch.full_like(lower, -math.inf))
        ellipsoid = problem.region.ellipsoid(pts.device)
        if ellipsoid is not None:  # a counterexample is proved outside the excluded ellipsoid
            plain = replace(problem, region=replace(problem.region, transform=None))
            q = bound_quadratic(plain, pts, pts, ellipsoid[0])
            lower = torch.where(q.lo > ellipsoid[1], lower, torch.full_like(lower, -math.inf))
        keep = lower >= 0
        return pts[keep], lower[keep]


def _candidates(problem: Problem, pts: torch.Tensor) -> torch.Tensor:
    """``(N,)`` bool: the points where the problem's violation (:meth:`Problem.violation`),
    evaluated in the V network's dtype, is at least ``-slack``, ``slack = 1000 eps (1 +
    |value|)``, or is not finite. The level and the excluded sets are left to the interval
    evaluation."""
    if not len(pts):
        return torch.zeros(0, dtype=torch.bool, device=pts.device)
    param = next(problem.vnet.parameters(), None)  # a V without parameters computes in the points' dtype
    dtype = pts.dtype if param is None else param.dtype
    anywhere = replace(problem, region=replace(problem.region, level=None))
    with torch.enable_grad():
        est = anywhere.violation(pts.to(dtype)).detach()
    slack = 1000 * torch.finfo(dtype).eps * (1 + est.abs())
    return ((est >= -slack) | ~torch.isfinite(est)).to(pts.device)


def _point_lower(problem: Problem, pts: torch.Tensor):
    """A proved lower bound of the violation at each point, and the enclosure of V there."""
    box = Interval(pts, pts)
    V = problem.vnet.symbolic(Jet.variables(box, order=1), _JET)
    F = _closed_loop(problem, box)
    vdot = _sum([V.g[..., i] * F[..., i] for i in range(pts.shape[-1])])
    lower = (vdot + _margin(problem.condition, box)).lo
    return nan_to(lower, -math.inf), V.v

"""A sound verifier: interval branch and bound on the decrease condition (no SMT solver).

Proves ``V'(x) + margin + margin_rate ||x||^2 < 0`` (and ``V(x) > 0`` when the condition asks
for positivity) on every point of the region: the box minus the open ball of
``exclude_radius``, optionally within ``{V <= level}``. Each box is bounded with float64
interval arithmetic (``falsifiers.interval``) through the symbolic forms of the system, the
controller and the V network, by the tighter of two enclosures of ``V'``:

- natural: ``sum_i [dV/dx_i](X) [F_i](X)`` with ``[dV/dx]`` from first-order jets;
- mean-value (centred) form: ``V'(c) + sum_j [dV'/dx_j](X) (X_j - c_j)``, with ``dV'/dx`` from
  second-order jets of ``V`` and first-order jets of ``F``; its excess shrinks with the square
  of the box width, which is what makes small margins provable. It needs ``V'`` Lipschitz on
  the box: where ``V``'s gradient jumps (``abs`` at its kink) the Hessian enclosure is
  unbounded and only the natural form counts; ``where`` in a system must define a continuous
  function (its branches agree where they switch), as every built-in system does.

A box that cannot be proved is split in two along its widest side; its centre is evaluated as a
counterexample candidate and reported only when the interval bound at that point proves the
violation. ``verified`` only when every box is proved; running out of boxes, time or width
gives ``unknown`` with the unproved boxes attached.
"""
from __future__ import annotations

import math
import time

import torch

from systems.registry import ParameterError
from .base import Falsifier, Problem, Result, Status, register
from .interval import INTERVAL, Interval, Jet, JetOps

__all__ = ["IntervalVerifier", "bound_violation", "bound_value"]

_JET = JetOps()


def _closed_loop(problem: Problem, x):
    """``F(x) = f(x, u(x))`` in the namespace of ``x`` (Interval or Jet vector)."""
    ops = _JET if isinstance(x, Jet) else INTERVAL
    u = problem.controller.symbolic(x, ops)
    return problem.system.f_vector(x, u, ops)


def bound_value(problem: Problem, lo: torch.Tensor, hi: torch.Tensor) -> Interval:
    """An enclosure of ``V`` on the boxes ``[lo, hi]``: shape ``(B,)``."""
    X = Jet.variables(Interval(lo, hi), order=1)
    return problem.vnet.symbolic(X, _JET).v


def bound_violation(problem: Problem, lo: torch.Tensor, hi: torch.Tensor, mean_value: bool = True):
    """Upper bound of the violation on each box, and an enclosure of ``V`` there.

    Arguments:
        lo, hi: ``(B, n)`` float64 box corners.

    Returns:
        ``(upper, V)``: ``(B,)`` upper bounds of ``V' + margin + margin_rate ||x||^2`` and the
        ``Interval`` of ``V`` on each box.
    """
    box = Interval(lo, hi)
    n = lo.shape[-1]
    cond = problem.condition
    if mean_value:
        V = problem.vnet.symbolic(Jet.variables(box, order=2), _JET)
        F = _closed_loop(problem, Jet.variables(box, order=1))
        vdot = None
        for i in range(n):
            term = Jet(V.g[..., i], V.h[..., i, :]) * F[..., i]
            vdot = term if vdot is None else vdot + term
        natural = vdot.v.hi
        c = 0.5 * (lo + hi)
        cbox = Interval(c, c)
        Vc = problem.vnet.symbolic(Jet.variables(cbox, order=1), _JET)
        Fc = _closed_loop(problem, cbox)
        vdot_c = None
        for i in range(n):
            term = Vc.g[..., i] * Fc[..., i]
            vdot_c = term if vdot_c is None else vdot_c + term
        spread = None
        for j in range(n):
            d = vdot.g[..., j] * Interval(lo[..., j] - c[..., j], hi[..., j] - c[..., j])
            spread = d if spread is None else spread + d
        centred = torch.nan_to_num((vdot_c + spread).hi, nan=math.inf)  # inf * 0 from unbounded Hessians
        upper = torch.minimum(natural, centred)
        value = V.v
    else:
        V = problem.vnet.symbolic(Jet.variables(box, order=1), _JET)
        F = _closed_loop(problem, box)
        vdot = None
        for i in range(n):
            term = V.g[..., i] * F[..., i]
            vdot = term if vdot is None else vdot + term
        upper = vdot.hi
        value = V.v
    extra = cond.margin + cond.margin_rate * INTERVAL.sum(INTERVAL.square(box)).hi if cond.margin_rate else cond.margin
    upper = torch.nan_to_num(upper + extra, nan=math.inf)
    upper = torch.nextafter(upper, torch.full_like(upper, math.inf))
    return upper, value


def _positive(name, value, kind=int):
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0
    if not ok:
        raise ParameterError(f"{name} must be a positive number, got {value!r}")
    return kind(value)


@register("interval")
class IntervalVerifier(Falsifier):
    """Interval branch and bound; the only built-in method that may answer ``verified``.

    Arguments:
        max_boxes: boxes to process before giving up (``unknown``).
        time_limit: seconds before giving up.
        batch: boxes bounded at once.
        min_width: boxes narrower than this (relative to the domain) are not split further.
        initial_splits: the domain starts as this many boxes per axis.
        mean_value: use the centred form (default) as well as the natural enclosure.
    """

    sound = True

    def __init__(self, max_boxes: int = 2_000_000, time_limit: float = 120.0, batch: int = 8192,
                 min_width: float = 1e-7, initial_splits: int = 8, mean_value: bool = True,
                 max_points: int = 512):
        self.max_boxes = _positive("interval max_boxes", max_boxes)
        self.time_limit = _positive("interval time_limit", time_limit, float)
        self.batch = _positive("interval batch", batch)
        self.min_width = _positive("interval min_width", min_width, float)
        self.initial_splits = _positive("interval initial_splits", initial_splits)
        self.mean_value = bool(mean_value)
        self.max_points = _positive("interval max_points", max_points)

    def _run(self, problem: Problem, warm_starts=None) -> Result:
        t0 = time.perf_counter()
        region = problem.region
        dlo, dhi = region.domain.tensors(torch.float64)
        n = len(dlo)
        k = self.initial_splits
        edges = [torch.linspace(float(a), float(b), k + 1, dtype=torch.float64) for a, b in zip(dlo, dhi)]
        idx = torch.cartesian_prod(*[torch.arange(k)] * n).reshape(-1, n)
        lo = torch.stack([edges[i][idx[:, i]] for i in range(n)], -1)
        hi = torch.stack([edges[i][idx[:, i] + 1] for i in range(n)], -1)
        stack = [(lo, hi)]
        pending = len(lo)
        processed = proved = 0
        min_w = self.min_width * (dhi - dlo)
        cex, cex_val, unknown = [], [], []
        r = region.exclude_radius
        check_pos = problem.condition.check_positivity
        stop_reason = None
        with torch.no_grad():
            while stack:
                if processed >= self.max_boxes:
                    stop_reason = "max_boxes"
                    break
                if time.perf_counter() - t0 > self.time_limit:
                    stop_reason = "time_limit"
                    break
                lo, hi = stack.pop()
                if len(lo) > self.batch:
                    stack.append((lo[self.batch:], hi[self.batch:]))
                    lo, hi = lo[:self.batch], hi[:self.batch]
                pending -= len(lo)
                processed += len(lo)
                far = torch.maximum(lo.abs(), hi.abs()).norm(dim=-1)
                outside_ball = ~(far < r)  # boxes wholly inside the open ball need no proof
                lo, hi = lo[outside_ball], hi[outside_ball]
                proved += int((~outside_ball).sum())
                if not len(lo):
                    continue
                upper, value = bound_violation(problem, lo, hi, self.mean_value)
                ok = upper < 0
                if check_pos:
                    near = torch.clamp(torch.maximum(lo, -hi), min=0).norm(dim=-1)  # distance to origin
                    ok = ok & (value.lo > 0) & (near > 0)
                if region.level is not None:
                    ok = ok | (value.lo > region.level)
                proved += int(ok.sum())
                lo, hi = lo[~ok], hi[~ok]
                if not len(lo):
                    continue
                centre = 0.5 * (lo + hi)
                found, fval = self._confirm(problem, centre)
                if len(found):
                    cex.append(found)
                    cex_val.append(fval)
                    if sum(len(c) for c in cex) >= self.max_points:
                        stop_reason = "counterexamples"
                        break
                width = hi - lo
                splittable = (width > min_w).any(-1)
                if (~splittable).any():
                    unknown.append(torch.stack([lo[~splittable], hi[~splittable]], 1))
                lo, hi, width = lo[splittable], hi[splittable], width[splittable]
                if not len(lo):
                    continue
                axis = torch.argmax(width / (dhi - dlo), dim=-1)
                mid = centre[splittable].gather(1, axis[:, None])[:, 0]
                rows = torch.arange(len(lo))
                hi_left = hi.clone()
                hi_left[rows, axis] = mid
                lo_right = lo.clone()
                lo_right[rows, axis] = mid
                stack.append((torch.cat([lo, lo_right]), torch.cat([hi_left, hi])))
                pending += 2 * len(lo)
        stats = {"boxes": processed, "proved_boxes": proved, "pending_boxes": pending,
                 "wall_time_s": time.perf_counter() - t0}
        if cex:
            pts, vals = torch.cat(cex), torch.cat(cex_val)
            order = torch.argsort(vals, descending=True)[: self.max_points]
            return Result(Status.COUNTEREXAMPLES, pts[order], vals[order], stats,
                          "violations proved by interval evaluation at the points")
        remaining = [torch.stack([lo, hi], 1) for lo, hi in stack] + unknown
        if stop_reason is None and not unknown:
            return Result(Status.VERIFIED, torch.zeros(0, n, dtype=torch.float64), torch.zeros(0, dtype=torch.float64),
                          stats, "every box proved")
        boxes = torch.cat(remaining) if remaining else torch.zeros(0, 2, n, dtype=torch.float64)
        stats["unproved_boxes"] = int(len(boxes))
        res = Result(Status.UNKNOWN, torch.zeros(0, n, dtype=torch.float64), torch.zeros(0, dtype=torch.float64),
                     stats, f"stopped by {stop_reason or 'min_width'} with {len(boxes)} unproved boxes")
        res.unproved = boxes
        return res

    @staticmethod
    def _confirm(problem: Problem, pts: torch.Tensor):
        """Points in the region whose violation is proved ``>= 0`` by interval evaluation there."""
        pts = pts[problem.region.contains(pts)]
        if not len(pts):
            return pts, pts[:, 0]
        upper, value = bound_violation(problem, pts, pts, mean_value=False)
        # the lower bound at a point: evaluate -violation's upper bound via the same enclosure
        lower = _point_lower(problem, pts)
        if problem.condition.check_positivity:
            lower = torch.maximum(lower, -value.hi)
        if problem.region.level is not None:
            lower = torch.where(value.hi <= problem.region.level, lower, torch.full_like(lower, -math.inf))
        keep = lower >= 0
        return pts[keep], lower[keep]


def _point_lower(problem: Problem, pts: torch.Tensor) -> torch.Tensor:
    box = Interval(pts, pts)
    V = problem.vnet.symbolic(Jet.variables(box, order=1), _JET)
    F = _closed_loop(problem, box)
    vdot = None
    for i in range(pts.shape[-1]):
        term = V.g[..., i] * F[..., i]
        vdot = term if vdot is None else vdot + term
    c = problem.condition
    lower = vdot.lo + c.margin
    if c.margin_rate:
        lower = lower + c.margin_rate * INTERVAL.sum(INTERVAL.square(box)).lo
    return torch.nextafter(lower, torch.full_like(lower, -math.inf))

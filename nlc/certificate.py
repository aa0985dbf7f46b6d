"""Certification: a local quadratic certificate at the origin joined to the neural V.

1. Local: ``A`` = Jacobian of ``F(x) = f(x, u(x))`` at 0; ``P`` solves ``A^T P + P A = -I``
   (``nlc.lqr.lyapunov_matrix``; its bounds below are checked, not assumed);
   interval second-order jets bound the Hessians of ``F`` on ``[-R, R]^n`` by ``M``, so that
   ``|F(x) - A x| <= (delta + M |x| / 2) |x|`` and ``x^T P x`` decreases on the ball of radius
   ``rho = (lambda_min(Q) - 2 |P| delta) / (|P| M)`` (capped at ``R``), ``Q = -(A^T P + P A)``.
   The ellipsoid ``E = {x^T P x <= lambda_min(P) rho^2}`` is then forward invariant and in the
   region of attraction. From 4 states on, ``E`` is then grown (:func:`_grow_ellipsoid`): branch and bound on the
   quadratic itself proves ``(x^T P x)' < 0`` on shells ``{x^T P x <= 32^k gamma}`` minus the last
   ellipsoid proved, inside the domain; each proved ellipsoid is in the region of attraction by
   the argument of step 2. (On a trained cart-pole the radius grows from 0.0004 to 0.015.)
2. Neural: ``V > c2`` proved on the domain boundary (``c2`` below a sound minimum of V there,
   or, where the budget gives none that is positive, for that level alone: for a PolarNet as
   ``{V <= c2} = Psi^{-1}(ball)`` enclosed inside the domain's interior (:class:`SublevelHull`,
   whose hull then bounds the search below), else by branch and bound on the faces,
   :class:`BoundaryProof`), and ``V' < 0`` proved on every box of ``S = {x in D : V(x) <= c2}`` that does not lie wholly in ``E``
   (``x^T P x <= gamma`` bounded on the box, or the box inside ``E``'s inscribed ball; ``E``
   the grown ellipsoid).
   Then every trajectory from ``S`` converges to the origin: while it is outside ``E``, V
   decreases, so it stays in ``S`` (it cannot reach the boundary of ``D``, where ``V > c2``);
   the boxes proved cover ``S`` minus the interior of ``E`` and are compact, so ``V' <= -d < 0``
   there, and as V is bounded below on ``D`` the trajectory enters ``E`` in finite time, where
   step 1 takes over. Nothing about V inside ``E`` is needed, and V need not be positive.
   A level's search that stops on its budget has still proved ``V' < 0`` on every box but
   the ones it left, so every level below V's sound lower bound on those boxes is proved too
   (:func:`_below_unproved`; taken down to the ladder's grid of fixed fractions of the top
   level, :func:`_on_grid`), and the ladder does not search those levels again.

Before any of this, :func:`nlc.premises.check_premises` checks what the proof rests on
(symbolic forms equal to torch on 100,000 quasi-random points, every enclosing namespace
containing torch's V, grad V and F at sampled points, continuity of every ``where``,
``F(0) = 0`` and ``V(0) = 0`` proved exactly); a failed premise is the status ``refused`` with
the premise named. What is certified is a statement about the symbolic forms.

Floating-point note: the interval bounds are rigorous; ``Q`` is formed in interval arithmetic,
and the eigenvalues of ``P`` and ``Q`` that LAPACK returns are moved by their backward-error
bound (``16 n eps ||.||_F``) and then by a relative safety factor of 1e-6.
"""
from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

from falsifiers import Condition, Problem, Region, Result, Status, search_device
from falsifiers.affine import AFFINE, Affine
from falsifiers.interval import INTERVAL, Interval, Jet, JetOps, nan_to
from falsifiers.coords import Coordinates
from falsifiers.verify import DEFAULT_FILL, DEFAULT_MAX_BOXES, IntervalVerifier, bisect, bound_value, default_splits, grid_cells
from nlc_registry import ParameterError
from systems import Box
from .lqr import LMIError, lyapunov_matrix
from .premises import check_preimage, check_premises

__all__ = ["LocalCertificate", "Certificate", "CertifySettings", "COORDINATES", "BoundaryProof", "SublevelHull",
           "local_certificate", "certify", "resolve_coordinates", "whitening_form", "sublevel_fraction",
           "flow_fraction"]

#: what :func:`certify` splits boxes of: ``auto`` is ``state`` up to 3 states, ``whitened`` above
COORDINATES = ("auto", "state", "whitened")


def resolve_coordinates(coordinates: str, n_states: int) -> str:
    """``state`` or ``whitened``: what ``coordinates`` (one of :data:`COORDINATES`) means for a
    system of ``n_states`` states."""
    if coordinates not in COORDINATES:
        raise ParameterError(f"certify coordinates must be one of {', '.join(COORDINATES)}, got {coordinates!r}")
    if coordinates == "auto":
        return "state" if n_states <= 3 else "whitened"
    return coordinates

_JET = JetOps()
_SAFETY = 1 - 1e-6
#: the top level tried, as a fraction of V's least value sampled on the domain boundary
_TOP = 0.995
_UP = 1 + 1e-12  # rounds a norm computed in float64 (a few operations per entry) upwards
_EPS = float(np.finfo(np.float64).eps)


@dataclass
class LocalCertificate:
    ok: bool
    reason: str
    rho: float = 0.0
    inner_radius: float = 0.0
    P: list = field(default_factory=list)
    hessian_bound: float = math.nan
    #: ``E = {x^T P x <= gamma}``, ``gamma = lambda_min(P) rho^2`` with the sound lower bound
    #: of ``lambda_min(P)``, so that ``E`` lies in the ball of radius ``rho``
    gamma: float = 0.0
    #: the ellipsoid ``{x^T grown_P x <= grown_gamma}`` that :func:`certify` proved by branch
    #: and bound on the quadratic itself (``nlc.certificate._grow_ellipsoid``); ``E`` if none
    grown_gamma: float | None = None
    grown_P: list | None = None


@dataclass
class Certificate:
    """The outcome of :func:`certify`; ``certified`` only when every step was proved."""

    certified: bool
    status: str
    reason: str
    local: LocalCertificate
    level: float | None = None
    area_fraction: float | None = None
    #: the samples behind ``area_fraction`` (:func:`sublevel_fraction`): uniform states of the domain,
    #: or, for a flow's squared norm (PolarNet), uniform points of the ball that the flow maps onto the set
    area_samples: int | None = None
    boxes: int = 0
    wall_time_s: float = 0.0
    #: points with ``V' >= 0``: those that refuted the levels tried or, on a certificate, those
    #: found at the top level that held the certified level below it
    counterexamples: torch.Tensor | None = field(default=None, repr=False)
    #: what ended an ``unknown`` verdict: ``max_boxes`` or ``time_limit`` (a budget, not a
    #: property of V), ``min_width``, or ``None``
    stopped_by: str | None = None
    #: the boxes an ``unknown`` verdict left undecided, ``(K, 2, n)`` lower/upper corners
    unproved: torch.Tensor | None = field(default=None, repr=False)
    #: the coordinates the boxes were split in (``"state"`` or ``"whitened"``)
    coordinates: str = "state"
    #: the torch == symbolic premise on its points: ``points`` and ``max_abs_difference`` (the
    #: largest difference seen for V, the controller and the system); what is proved is a
    #: statement about the symbolic forms, and this says how closely torch computes them
    premises: dict | None = None

    def as_dict(self) -> dict:
        d = asdict(self)
        d.pop("counterexamples")
        unproved = d.pop("unproved")
        d["n_unproved_boxes"] = 0 if unproved is None else len(unproved)
        d["n_counterexamples"] = 0 if self.counterexamples is None else len(self.counterexamples)
        return d


def _closed_loop(system, ctrl, x):
    return system.f_vector(x, ctrl.symbolic(x, _JET), _JET)


def local_certificate(system, ctrl, splits: int | None = None, radii: int = 30) -> LocalCertificate:
    """The quadratic certificate at the origin (step 1 of the module docstring).

    ``splits`` cells per axis bound the Hessian of F on ``[-R, R]^n`` (default: about 256 cells
    in all, 16 per axis in 2-D, 3 in 6-D, so that second-order jets stay affordable). The
    radii ``R, 0.7 R, 0.7^2 R, ...`` (``radii`` of them, ``R`` the domain's inner radius) are
    searched for the first whose certificate radius ``rho`` reaches ``0.7 R``
    (:func:`_first_true`: 8 Hessian bounds instead of 16 on the card and 14-15 on two 6-state
    quadrotors, the same radius); where none does, every radius is tried and the largest
    ``rho`` kept."""
    c64 = copy.deepcopy(ctrl).cpu().double()
    n = system.n_states
    A = system.linearize_closed_loop(c64)
    eig = np.linalg.eigvals(A)
    if eig.real.max() >= 0:
        return LocalCertificate(False, f"the closed loop linearised at 0 is not Hurwitz (eigenvalues {np.round(eig, 4).tolist()}): "
                                       "the origin is not locally exponentially stable")
    try:
        P = lyapunov_matrix(A)
    except LMIError as e:
        return LocalCertificate(False, str(e))
    P = 0.5 * (P + P.T)  # the matrix of the quadratic form, exactly symmetric
    lam_q, p_min, p_norm = _spectral_bounds(A, P)
    if not (p_min > 0):
        return LocalCertificate(False, "the Lyapunov matrix P is not provably positive definite "
                                       f"(lambda_min(P) >= {p_min:.3g} after its rounding margin)", P=P.tolist())
    if not (lam_q > 0):
        return LocalCertificate(False, "the Lyapunov matrix P does not make -(A^T P + P A) provably positive definite "
                                       f"(lambda_min >= {lam_q:.3g} after its rounding margin)", P=P.tolist())
    zero = Interval(torch.zeros(1, n, dtype=torch.float64), torch.zeros(1, n, dtype=torch.float64))
    J0 = _closed_loop(system, c64, Jet.variables(zero, order=1)).g  # (1, n, n): rows F_i
    At = torch.tensor(A)
    delta = float(torch.maximum((J0.lo[0] - At).abs(), (J0.hi[0] - At).abs()).pow(2).sum().sqrt()) * _UP
    R = float(min(min(-a, b) for a, b in zip(system.domain.lower, system.domain.upper)))
    splits = splits or max(2, int(round(256 ** (1 / n))))
    Rs = [R]  # the radii to try, largest first, each 0.7 of the one before
    for _ in range(radii - 1):
        Rs.append(Rs[-1] * 0.7)
    margin = lam_q * _SAFETY - 2 * p_norm * delta * _UP
    M_at = {}

    def bound_at(k):  # M on [-R_k, R_k]^n, each radius evaluated once
        if k not in M_at:
            M_at[k] = _hessian_bound(system, c64, Rs[k], splits)
        return M_at[k]

    def holds(k):  # the certificate's radius reaches 0.7 R_k (the search's stopping rule)
        M = bound_at(k)
        return math.isfinite(M) and min(Rs[k], margin / (p_norm * M) if M > 0 else Rs[k]) * _SAFETY >= 0.7 * Rs[k]

    if margin > 0:
        k = _first_true(holds, len(Rs))
        if k is not None:
            R, M = Rs[k], bound_at(k)
            rho = min(R, margin / (p_norm * M) if M > 0 else R) * _SAFETY
            return LocalCertificate(True, "quadratic certificate on the ball of radius rho", rho,
                                    rho * math.sqrt(p_min / p_norm), P.tolist(), M, p_min * rho * rho * _SAFETY)
    # otherwise every radius in turn (evaluated once): the largest radius found, or why none
    best = LocalCertificate(False, "no radius found where the quadratic certificate holds", P=P.tolist())
    for k, R in enumerate(Rs):
        M = bound_at(k)
        if not math.isfinite(M):  # NaN too: a kink of F (saturation, abs) in the box, or an overflow
            continue
        if not margin > 0:  # NaN is a refusal
            return LocalCertificate(False, "the interval Jacobian at 0 is too wide to certify", P=P.tolist())
        rho = min(R, margin / (p_norm * M) if M > 0 else R) * _SAFETY
        if not rho > 0:
            return LocalCertificate(False, f"the local certificate's radius is not positive ({rho})", P=P.tolist())
        if rho >= 0.7 * R or rho > best.rho:
            inner = rho * math.sqrt(p_min / p_norm)
            best = LocalCertificate(True, "quadratic certificate on the ball of radius rho", rho, inner, P.tolist(), M,
                                    p_min * rho * rho * _SAFETY)
        if rho >= 0.7 * R:
            break
    return best


def _first_true(pred, n: int) -> int | None:
    """The least ``k < n`` with ``pred(k)`` for a predicate that is false up to some index and
    true from there on, in about ``2 log2(k)`` calls: ``pred`` at 0, 1, 3, 7, ... (and at
    ``n - 1``), then bisection between the last false and the first true. ``None`` where none
    of those is true. For another predicate it returns some ``k`` with ``pred(k)`` and, unless
    ``k = 0``, ``not pred(k - 1)``."""
    probes, k, step = [], 0, 1
    while k < n - 1:
        probes.append(k)
        k, step = k + step, 2 * step
    probes.append(n - 1)
    lo, hi = -1, None
    for k in probes:
        if pred(k):
            hi = k
            break
        lo = k
    if hi is None:
        return None
    while hi - lo > 1:  # pred fails at lo (or lo = -1) and holds at hi
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if pred(mid) else (mid, hi)
    return hi


def _hessian_bound(system, c64, R: float, splits: int) -> float:
    """A bound (rounded up) of the norm of the closed loop's second derivative on ``[-R, R]^n``,
    from its interval Hessian on a grid of ``splits`` cells per axis; ``inf`` or NaN where the
    jets overflow or meet a kink."""
    n = system.n_states
    lo, hi = grid_cells([-R] * n, [R] * n, splits)
    F = _closed_loop(system, c64, Jet.variables(Interval(lo, hi), order=2))
    H = F.h.mag()  # (B, n, n, n): |d^2 F_i / dx_j dx_k| bounds
    return float(H.pow(2).sum((-1, -2)).sqrt().max(0).values.pow(2).sum().sqrt()) * _UP


def _spectral_bounds(A: np.ndarray, P: np.ndarray) -> tuple[float, float, float]:
    """``(lower bound of lambda_min(Q), lower bound of lambda_min(P), upper bound of ||P||_2)``
    with ``Q = -(A^T P + P A)`` formed in interval arithmetic: the eigenvalues that LAPACK
    returns are moved by their backward-error bound ``n eps ||.||_F`` (Weyl), times 16, and Q's
    by the radius of its enclosure, so an ill-conditioned P or Q gets a margin to match."""
    n = len(A)
    At = Interval.point(torch.tensor(A.T))
    Pt = Interval.point(torch.tensor(P))
    prod = lambda X, Y: Interval(*torch.broadcast_tensors(X.lo, X.hi)).unsqueeze(-1) * Y.unsqueeze(0)
    AtP = prod(At, Pt).sum(1)  # (A^T P)_{ik} = sum_j A^T_{ij} P_{jk}
    Q = -(AtP + Interval(AtP.lo.T, AtP.hi.T))  # P A = (A^T P)^T for symmetric P
    Qm, Qr = Q.mid().numpy(), (0.5 * Q.width()).numpy()
    Qm = 0.5 * (Qm + Qm.T)
    slack = lambda M: 16 * n * _EPS * float(np.linalg.norm(M))
    lam_q = float(np.linalg.eigvalsh(Qm).min()) - float(np.linalg.norm(Qr)) * _UP - slack(Qm) - slack(Qr)
    eig_p = np.linalg.eigvalsh(P)
    return lam_q, float(eig_p.min()) - slack(P), float(eig_p.max()) + slack(P)


def _face_cells(domain, splits: int | None = None, device=None):
    """The faces of the domain box as degenerate cells (``lo_i = hi_i`` on the face's axis),
    ``splits`` per free axis (``None``: ``default_splits`` of the state's dimension; at most
    about 1024 a face), on ``device``: the searches refine them where they are undecided."""
    lo_d, hi_d = domain.tensors(torch.float64, device)
    n = len(lo_d)
    splits = default_splits(n) if splits is None else splits
    k = max(2, min(splits, int(round(1024 ** (1 / (n - 1)))))) if n > 1 else 1
    faces = [grid_cells(lo_d, hi_d, k, fixed=(i, side), device=device) for i in range(n) for side in (lo_d[i], hi_d[i])]
    return torch.cat([f[0] for f in faces]), torch.cat([f[1] for f in faces])


def _boundary_lower_bound(problem: Problem, max_boxes: int = 50_000, rtol: float = 0.02,
                          splits: int | None = None, relaxation: str = "affine",
                          stages: tuple = (0.9, 0.5, 0.2)) -> tuple[float, int]:
    """A sound lower bound of V on the boundary of the domain box, and the boxes it used.

    Branch and bound on the faces: every face starts as ``splits`` cells per free axis
    (:func:`_face_cells`). The cells are refined in stages, each splitting (along
    the widest free side) every cell whose lower bound is below ``(1 - tol)`` times the
    smallest V sampled at any cell's centre, for ``tol`` in ``stages`` and then ``rtol``: first
    the cells far below, then the nearer ones. The least lower bound over the current cells is
    a sound bound after every round, and the answer is the best of those bounds, so a budget
    that ends early still returns the bound of the last round it finished (one stage with the
    final tolerance spent a 4-state budget on cells that were nearly done and returned the
    bound of its worst, unrefined cell: 0 where V's boundary minimum is 0.125)."""
    device = problem.device
    lo_d, hi_d = problem.region.domain.tensors(torch.float64, device)
    lo, hi = _face_cells(problem.region.domain, splits, device)
    tolerances = [t for t in stages if t > rtol] + [rtol]
    with torch.no_grad():
        lb = bound_value(problem, lo, hi, relaxation).lo
        c = 0.5 * (lo + hi)
        best = float(problem.vnet.symbolic(Interval(c, c), INTERVAL).hi.min())
        least = lambda b: float(torch.nan_to_num(b, nan=-math.inf).min())  # NaN bounds nothing
        used, bound = len(lo), least(lb)
        for tol in tolerances:
            while True:
                target = (1 - tol) * best if best > 0 else best - tol * abs(best)
                split = ~(lb >= target)  # a NaN bound is never settled
                if not split.any():
                    break
                k = int(split.sum())
                if used + 2 * k > max_boxes:
                    return bound, used
                slo, shi = lo[split], hi[split]
                new_lo, new_hi = bisect(slo, shi, torch.argmax((shi - slo) / (hi_d - lo_d), dim=-1))
                new_lb = bound_value(problem, new_lo, new_hi, relaxation).lo
                cc = 0.5 * (new_lo + new_hi)
                best = min(best, float(problem.vnet.symbolic(Interval(cc, cc), INTERVAL).hi.min()))
                used += len(new_lo)
                keep = ~split
                lo, hi = torch.cat([lo[keep], new_lo]), torch.cat([hi[keep], new_hi])
                lb = torch.cat([lb[keep], new_lb])
                bound = max(bound, least(lb))  # every round's partition gives a sound bound
    return bound, used


def sampled_boundary_minimum(system, v64, samples: int = 200_000) -> float:
    """The least V among uniform samples of the domain box's faces (seed 0): not a bound, the
    top level that :func:`certify` tries to prove below."""
    x = system.domain.boundary_sample(samples, torch.Generator().manual_seed(0), dtype=torch.float64)
    with torch.no_grad():
        return float(v64(x).min())


class BoundaryProof:
    """``V > c`` on the boundary of the domain box, proved for the level ``c`` being certified
    (step 2 needs nothing more of the boundary). Branch and bound on the faces: a cell whose
    lower bound of V exceeds ``c`` is done, the others are split along their widest free side;
    a cell centre where V is proved ``<= c`` refutes the level (``{V <= c}`` reaches the
    boundary). A lower level needs coarser cells than a sound minimum of V over the boundary
    would: on 5-dimensional faces that is the difference between a proof and none. What was
    proved or refuted is kept: a proof at ``c`` holds below it, a refutation above."""

    def __init__(self, problem: Problem, relaxation: str, min_width: float = 1e-7):
        self.problem, self.relaxation, self.min_width = problem, relaxation, min_width
        self.proved, self.refuted = -math.inf, math.inf
        self.sublevel = None  # a SublevelHull, tried before the faces where it is set

    def hull(self, c: float):
        """A box holding every state of the domain with ``V <= c`` (``None``: the domain)."""
        return None if self.sublevel is None else self.sublevel.hull(c)

    def above(self, c: float, max_boxes: int) -> tuple[bool | None, int, str, str | None]:
        """``(True, boxes, "", None)`` proved, ``(False, boxes, why, None)`` refuted, ``(None,
        boxes, why, stop)`` undecided: ``stop`` is ``"max_boxes"`` (within ``max_boxes`` boxes)
        or ``"min_width"``."""
        used = 0
        if self.sublevel is not None and c not in self.sublevel.hulls and c < self.refuted:
            # the image of a ball: a proof here is also a hull for the search of V' < 0
            ok, used, why, stop = self.sublevel.inside(c, max_boxes)
            if ok:
                self.proved = max(self.proved, c)
                return True, used, "", None
            if ok is False:
                self.refuted = min(self.refuted, c)
                return False, used, why, None
        if c <= self.proved:
            return True, used, "", None
        if c >= self.refuted:
            return False, used, f"a point of the domain boundary has V <= {self.refuted:.4g}", None
        domain, device = self.problem.region.domain, self.problem.device
        lo_d, hi_d = domain.tensors(torch.float64, device)
        lo, hi = _face_cells(domain, device=device)
        with torch.no_grad():
            while len(lo):
                if used + len(lo) > max_boxes:
                    return None, used, f"V > {c:.4g} on the domain boundary not proved within {max_boxes} boxes", \
                        "max_boxes"
                used += len(lo)
                open_ = ~(bound_value(self.problem, lo, hi, self.relaxation).lo > c)  # a NaN bound is open
                lo, hi = lo[open_], hi[open_]
                if not len(lo):
                    break
                centre = 0.5 * (lo + hi)
                v_hi = self.problem.vnet.symbolic(Interval(centre, centre), INTERVAL).hi
                if bool((v_hi <= c).any()):
                    self.refuted = min(self.refuted, c)
                    return False, used, f"a point of the domain boundary has V <= {c:.4g}", None
                rel = (hi - lo) / (hi_d - lo_d)
                if not bool((rel > self.min_width).any(-1).all()):
                    return None, used, f"V > {c:.4g} on the domain boundary not proved at the minimum cell width", \
                        "min_width"
                lo, hi = bisect(lo, hi, torch.argmax(rel, dim=-1))
        self.proved = max(self.proved, c)
        return True, used, "", None


def _norm2(lo, hi) -> Interval:
    """An enclosure of ``||z||^2`` on the boxes ``[lo, hi]`` (``(B, n)``), rounded outwards."""
    return INTERVAL.sum(INTERVAL.square(Interval(lo, hi)))


class SublevelHull:
    """``{V <= c}`` proved inside the open domain box where ``V(x) = ||Psi(x)||^2`` for a
    bijection ``Psi`` of ``R^n`` (``VNet.norm_of_flow``: PolarNet). The set is ``Psi^{-1}`` of the
    ball ``||z||^2 <= c``, so it lies in the union of ``Psi^{-1}(cell)`` over the cells of a cover
    of the cube ``[-r, r]^n`` (``r >= sqrt(c)``) that meet the ball, each enclosed by the linear
    relaxation of the inverse flow (``VNet.preimage_symbolic``). A cell whose enclosure lies in
    the domain's interior is done, a cell wholly outside the ball is dropped, the others are
    split along their widest side. A cell centre in the ball whose preimage is proved outside
    the domain refutes the level: the set is connected and holds 0, so it meets the boundary.

    Proved at ``c``: ``V > c`` on the boundary, and the box hull of the cells' enclosures holds
    every state with ``V <= c``, so the proof of ``V' < 0`` needs no box outside it. Near 0 the
    inverse flow is nearly linear and the cube is small: on 6-state PolarNets, where a face
    cell's bound of V is positive only at 1-3% of each side (``benchmarks/README.md``), a low
    level needs a handful of cells here."""

    def __init__(self, vnet, domain, min_width: float = 1e-7, batch: int = 8192, sphere_points: int = 4096):
        self.vnet, self.domain, self.min_width, self.batch = vnet, domain, min_width, batch
        self.sphere_points = sphere_points
        self.hulls = {}  # level -> (lo, hi) of the proved hull

    def inside(self, c: float, max_boxes: int) -> tuple[bool | None, int, str, str | None]:
        """Like :meth:`BoundaryProof.above`; when proved, the hull is kept (:meth:`hull`)."""
        dev = next(self.vnet.parameters()).device
        lo_d, hi_d = self.domain.tensors(torch.float64, dev)
        n = len(lo_d)
        r = math.nextafter(math.sqrt(c), math.inf)  # sqrt is correctly rounded: r >= sqrt(c)
        full = lambda shape, value: torch.full(shape, value, dtype=torch.float64, device=dev)
        lo, hi = full((1, n), -r), full((1, n), r)
        h_lo, h_hi = full((n,), math.inf), full((n,), -math.inf)
        used = 0
        with torch.no_grad():
            # points just inside the sphere first: a level well above V's boundary minimum is
            # refuted at once instead of after the cells have shrunk to the sphere's scale
            z = torch.randn(self.sphere_points, n, generator=torch.Generator().manual_seed(0), dtype=torch.float64,
                            device="cpu")
            z = z.to(dev)  # drawn on the CPU: the same points on any device
            z = z / z.norm(dim=-1, keepdim=True) * (math.sqrt(c) * (1 - 1e-6))
            if self._refutes(z, c, lo_d, hi_d):
                return False, used, f"a state outside the domain has V <= {c:.4g}", None
            while len(lo):
                if used + len(lo) > max_boxes:
                    return None, used, f"{{V <= {c:.4g}}} not proved inside the domain within {max_boxes} boxes", \
                        "max_boxes"
                used += len(lo)
                meets = ~(_norm2(lo, hi).lo > c)  # NaN: kept
                lo, hi = lo[meets], hi[meets]
                if not len(lo):
                    break
                xl, xh = self._enclose(lo, hi)
                done = ((xl > lo_d) & (xh < hi_d)).all(-1)
                if done.any():
                    h_lo = torch.minimum(h_lo, xl[done].min(0).values)
                    h_hi = torch.maximum(h_hi, xh[done].max(0).values)
                lo, hi = lo[~done], hi[~done]
                if not len(lo):
                    break
                if self._refutes(0.5 * (lo + hi), c, lo_d, hi_d):
                    return False, used, f"a state outside the domain has V <= {c:.4g}", None
                width = hi - lo
                if not bool((width > self.min_width * 2 * r).any(-1).all()):
                    return None, used, f"{{V <= {c:.4g}}} not proved inside the domain at the minimum cell width", \
                        "min_width"
                lo, hi = bisect(lo, hi, torch.argmax(width, dim=-1))
        self.hulls[c] = (torch.maximum(h_lo, lo_d), torch.minimum(h_hi, hi_d))
        return True, used, "", None

    def _refutes(self, z, c, lo_d, hi_d) -> bool:
        """Whether a point of ``z`` (``(B, n)``) is proved in the ball ``||z||^2 <= c`` with its
        preimage proved outside the domain."""
        in_ball = _norm2(z, z).hi <= c
        x = self.vnet.preimage_symbolic(Interval(z, z), INTERVAL)  # at points as tight as the relaxation
        pl, ph = nan_to(x.lo, -math.inf), nan_to(x.hi, math.inf)
        return bool((in_ball & ((pl > hi_d) | (ph < lo_d)).any(-1)).any())

    def _enclose(self, lo, hi):
        """Enclosures ``(lo, hi)`` of ``Psi^{-1}`` on the cells of ``z``, ``(B, n)`` each (``inf``
        where nothing is known), a batch at a time."""
        out_lo, out_hi = [], []
        for a, b in zip(torch.split(lo, self.batch), torch.split(hi, self.batch)):
            x = self.vnet.preimage_symbolic(Affine.variables(a, b), AFFINE)
            out_lo.append(nan_to(x.lo, -math.inf))
            out_hi.append(nan_to(x.hi, math.inf))
        return torch.cat(out_lo), torch.cat(out_hi)

    def hull(self, c: float):
        """A box holding every state with ``V <= c``, inside the domain, or ``None`` where no
        level at or above ``c`` was proved here (the hull of a higher level holds the lower set)."""
        above = [k for k in self.hulls if k >= c]
        return self.hulls[min(above)] if above else None


def _grow_ellipsoid(system, c64, loc: LocalCertificate, max_boxes: int, relaxation: str, branching: str,
                    executor=None, factor: float = 32.0, device=None, fill: int = DEFAULT_FILL) -> tuple[np.ndarray, float, float, int]:
    """The local ellipsoid grown by branch and bound on the quadratic ``W = x^T P x`` itself.

    Shell by shell (``gamma`` times ``factor`` each: 32, about 5.7 in radius; measured against 4,
    8, 16, 64 and 256 in ``benchmarks/README.md``), ``W' < 0`` is proved on
    ``{W <= gamma_new}`` minus the last ellipsoid proved, in coordinates where ``W = |z|^2``,
    while the new ellipsoid provably lies inside the domain and the budget lasts. Each proved
    ellipsoid is then forward invariant and in the region of attraction, by the argument of
    step 2 with ``W`` for ``V``. The interval bound of step 1 uses one global bound of the
    Hessian of ``F``: on a trained cart-pole a ball of radius 0.01, an ellipsoid whose inscribed
    radius is 0.0004; the shells follow ``F`` itself.

    Returns ``(P, gamma, inner radius, boxes)``: ``P`` the float64 matrix of ``W`` (``L L^T +
    eps I`` of ``nlc.vnets.Quadratic``, whose symbolic form the proof used), the ellipsoid to
    exclude ``{x^T P x <= gamma}`` (shrunk by ``_SAFETY`` for the rounding of ``P``), a radius
    whose ball lies in it, and the boxes used. With nothing proved: ``loc``'s own ellipsoid.
    ``c64`` and the search are on ``device``."""
    from .vnets import Quadratic

    P0 = np.asarray(loc.P, dtype=np.float64)
    r0 = loc.inner_radius * math.sqrt(_SAFETY) * (1 - 1e-9)  # a ball inside step 1's E
    base = (P0, loc.gamma, r0, 0)
    n = system.n_states
    try:
        W = Quadratic(n, P=P0, eps=1e-9).double()
    except ParameterError:  # an ill-conditioned P without a float32 Cholesky factor: keep step 1's E
        return base
    with torch.no_grad():
        P = W.matrix().numpy()
    W = W.to(device)
    eig = np.linalg.eigvalsh(P)
    slack = 16 * n * _EPS * float(np.linalg.norm(P))
    p_min, p_norm = float(eig.min()) - slack, float(eig.max()) + slack
    if not (p_min > 0 and p_norm / p_min < 1e8):
        # the _SAFETY margins below cover P's rounding while cond(P) * n * eps << 1e-6
        return base
    # {x^T P x <= g} lies in the box when sqrt(g (P^-1)_ii) < h_i for every axis i
    h = np.minimum(-np.asarray(system.domain.lower, float), np.asarray(system.domain.upper, float))
    g_domain = float(np.min(h ** 2 / np.diag(np.linalg.inv(P)))) * _SAFETY ** 2
    transform = Coordinates.whitening(P, system.domain)
    excluded = (tuple(map(tuple, P0)), loc.gamma)
    proved, used = None, 0
    g = loc.gamma * factor  # W is P0's form up to float32 rounding: {W <= gamma} is about E
    while g < g_domain and used < max_boxes:
        r_excl = r0 if proved is None else math.sqrt(proved * _SAFETY / p_norm) * (1 - 1e-9)
        region = Region(system.domain, r_excl, level=g, transform=transform, exclude_ellipsoid=excluded)
        res = IntervalVerifier(max_boxes=max_boxes - used, relaxation=relaxation, branching=branching,
                               executor=executor, fill=fill)(Problem(system, W, c64, region, Condition()))
        used += res.stats.get("boxes", 0)
        if res.status != Status.VERIFIED:
            break
        proved = g
        excluded = (tuple(map(tuple, P)), g * _SAFETY)
        g *= factor
    if proved is None:
        return base[:3] + (used,)
    gamma = proved * _SAFETY
    return P, gamma, math.sqrt(gamma / p_norm) * (1 - 1e-9), used


def whitening_form(v64, loc: LocalCertificate, n: int) -> np.ndarray:
    """The form ``H = L L^T`` whose ``z = L^T x`` the whitened search splits: the Hessian of V at
    0 where it is positive definite, the local certificate's ``P`` otherwise (V's small sublevel
    sets are then nearly balls). Any non-singular choice is sound; this one only decides how many
    boxes the search takes. ``Coordinates.whitening(form, box)`` covers a box with them."""
    H = torch.autograd.functional.hessian(lambda x: v64(x[None])[0], torch.zeros(n, dtype=torch.float64)).numpy()
    H = 0.5 * (H + H.T)
    if np.isfinite(H).all() and np.linalg.eigvalsh(H).min() > 1e-9 * max(1.0, float(np.abs(H).max())):
        return H
    return np.asarray(loc.P)


def certify(system, vnet, ctrl, time_limit: float | None = None, max_boxes: int = DEFAULT_MAX_BOXES,
            level_steps: int = 6, annulus_verifier=None, relaxation: str = "affine",
            branching: str = "widest", executor=None, coordinates: str = "auto",
            grow: bool | None = None, device="cpu", fill: int = DEFAULT_FILL) -> Certificate:
    """Certify asymptotic stability of the origin with region of attraction ``{V <= c2}``.

    The certified level ``c2``: first just below a sound lower bound of ``V`` on the domain
    boundary (or, where none is positive, 0.995 of the least ``V`` sampled there), with half of
    the budget; if that is not proved, a ladder of ``level_steps - 1``
    levels that doubles up from ``2^-(level_steps - 1)`` of it, each rung with all that is
    left, then rungs between the highest proved and the next (``sqrt(2)`` above it, then
    ``2^(1/4)`` or ``2^(3/4)``), and the highest rung proved. The
    rungs are fractions of the top level, whatever counterexamples the top level's search found
    first, so a serial and a split search (``executor``) certify the same level. A level above
    the sound lower bound is first proved below ``V`` on the boundary (``V > c2`` on every face,
    with up to a fifth of the budget, and at least 50,000 boxes, for each level not yet decided
    there).
    ``annulus_verifier``: the sound method for that step (default: interval branch and bound;
    ``falsifiers.make("dreal")`` asks dReal instead). The other steps always use intervals.

    ``relaxation`` and ``branching``: how every branch-and-bound phase bounds and splits its
    boxes (``falsifiers.verify.IntervalVerifier``); ``executor``: run those phases on several
    processes (``nlc.cluster.DaskExecutor``; the verdict is the serial one). ``coordinates``:
    ``"state"`` splits boxes of the state; ``"whitened"`` boxes of ``z = L^T x`` with the local
    certificate's ``P = L L^T`` (``falsifiers.coords``), where sublevel sets of a V close to
    ``x^T P x`` are nearly balls however ill-conditioned ``P`` is; ``"auto"`` (the default) takes
    state coordinates up to 3 states and whitened ones above (measured in ``benchmarks/README.md``:
    a trained 4-state cart-pole is certified only whitened, the 3-state ``nonpoly2`` takes more
    boxes whitened).

    ``grow``: grow the local ellipsoid on its own quadratic first (step 1); ``None`` (the
    default) grows it from 4 states on, where proving V down to the first ellipsoid's scale
    took the whole budget; in 2-D the shells cost more boxes than they save (measured in
    ``benchmarks/README.md``, "The verifier at 4 and 6 states").

    ``fill``: where the tree is narrow, split each undecided box into enough pieces that a batch
    holds about ``fill`` boxes (``IntervalVerifier``'s ``fill``; 0 bisects once): fewer, fuller
    bounds, the same verdicts. On a device where a bound costs little per box, more pays.

    ``device``: the torch device every branch and bound runs on (``"cpu"``, ``"cuda"``,
    ``"cuda:1"``, ...): the boxes, the networks' float64 copies and every bound live there. The
    premises, the local certificate and the samples stay on the CPU, and the verdict is the
    same on any device whose float64 arithmetic is IEEE (docs/certificate.md, "Devices").

    Budgets: ``max_boxes`` boxes in all (every phase draws on the same count), so the verdict
    is a function of the networks alone; ``time_limit`` seconds, off by default, is an explicit
    extra whose firing is reported as ``stopped_by="time_limit"``.
    """
    if isinstance(max_boxes, bool) or not isinstance(max_boxes, int) or max_boxes < 1:
        raise ParameterError(f"certify max_boxes must be a positive int, got {max_boxes!r}")
    if time_limit is not None and not (isinstance(time_limit, (int, float)) and time_limit > 0):
        raise ParameterError(f"certify time_limit must be None or a positive number of seconds, got {time_limit!r}")
    coordinates = resolve_coordinates(coordinates, system.n_states)
    if grow is None:
        grow = system.n_states >= 4
    if annulus_verifier is not None and not getattr(annulus_verifier, "sound", False):
        raise ParameterError(f"certify needs a sound verifier for the annulus, got {type(annulus_verifier).__name__}")
    if isinstance(fill, bool) or not isinstance(fill, int) or fill < 0:
        raise ParameterError(f"certify fill must be an int >= 0, got {fill!r}")
    settings = CertifySettings(time_limit, max_boxes, level_steps, annulus_verifier, relaxation, branching, executor,
                               coordinates, grow, search_device(device), fill)
    report = {}
    cert = _certify(system, vnet, ctrl, settings, report)
    cert.coordinates = coordinates
    cert.premises = report or None
    return cert


@dataclass(frozen=True)
class CertifySettings:
    """How :func:`certify` searches: its arguments, checked and resolved (``coordinates`` is
    ``state`` or ``whitened``, ``grow`` a bool)."""

    time_limit: float | None
    max_boxes: int
    level_steps: int
    annulus_verifier: object
    relaxation: str
    branching: str
    executor: object
    coordinates: str
    grow: bool
    device: torch.device = torch.device("cpu")
    fill: int = DEFAULT_FILL


class _Spend:
    """The box and time budget that the phases of one certificate share, and the last verdict
    of a level attempt (``last``, and ``stopped_by``: the budget that ended it, if one did).
    ``boundary``: the :class:`BoundaryProof` that gates every level, with at most
    ``boundary_boxes`` boxes for each level it has not decided yet."""

    def __init__(self, s: CertifySettings, t0: float, boundary: "BoundaryProof | None" = None, boundary_boxes: int = 0):
        self.s, self.t0, self.boxes = s, t0, 0
        self.last, self.stopped_by = None, None
        self.boundary, self.boundary_boxes = boundary, boundary_boxes
        #: ``narrow(problem, box) -> problem``: the problem on a box that holds its sublevel set
        self.narrow = None
        #: the top level (the grid of :func:`_on_grid`), and the highest level proved below the
        #: undecided boxes of an attempt that stopped on its budget (:func:`_below_unproved`)
        self.top, self.free = None, 0.0

    def verifier(self, share: float = 1.0):
        """The verifier of the next phase, with ``share`` of the boxes left and all the time
        left; ``None`` (and ``stopped_by`` set) when a budget is spent."""
        s = self.s
        if self.boxes >= s.max_boxes:
            self.stopped_by = "max_boxes"
            return None
        t = None if s.time_limit is None else s.time_limit - (time.perf_counter() - self.t0)
        if t is not None and t <= 0:
            self.stopped_by = "time_limit"
            return None
        self.stopped_by = None
        return IntervalVerifier(max_boxes=max(1, int((s.max_boxes - self.boxes) * share)), time_limit=t,
                                relaxation=s.relaxation, branching=s.branching, executor=s.executor, fill=s.fill)

    def attempt(self, problem: Problem, share: float):
        """Step 2 at the problem's level: ``V > level`` on the domain boundary, then ``V' < 0``
        on the problem's region with ``share`` of the budget left; the verifier's result (an
        ``unknown`` one that says so when the boundary was not proved), or ``None`` when the
        budget is spent."""
        if self.verifier(share) is None:
            return None
        if self.boundary is not None:
            ok, used, why, stop = self.boundary.above(problem.region.level,
                                                      max(1, min(self.boundary_boxes, self.s.max_boxes - self.boxes)))
            self.boxes += used
            if not ok:
                n = problem.region.domain.dim
                empty = torch.zeros(0, n, dtype=torch.float64)
                self.last = Result(Status.UNKNOWN, empty, empty[:, 0], {"boxes": used, "stop_reason": stop}, why)
                self.stopped_by = stop if stop == "max_boxes" else None
                return self.last
        verifier = self.verifier(share)
        if verifier is None:
            return None
        hull = None if self.boundary is None else self.boundary.hull(problem.region.level)
        if hull is not None:  # set with the boundary's SublevelHull, and so is narrow
            problem = self.narrow(problem, hull)
        res = (self.s.annulus_verifier or verifier)(problem)
        self.boxes += res.stats.get("boxes", 0)
        self.last = res
        # the refinement of the boxes left may take a quarter of the budget left, the rest is the ladder's
        below, used = _below_unproved(problem, res, self.s.relaxation, max(0, self.s.max_boxes - self.boxes) // 4)
        self.boxes += used
        if below > 0 and self.top is not None:
            self.free = max(self.free, _on_grid(below, self.top))
        if res.status != Status.VERIFIED and res.status != Status.COUNTEREXAMPLES:
            self.stopped_by = res.stats.get("stop_reason")
        return res


#: the stops after which a search's undecided boxes are all the boxes it did not prove (its
#: frontier kept whole); a search that stops on counterexamples drops the batch it stopped in
_WHOLE_FRONTIER = ("max_boxes", "time_limit", "min_width")


def _below_unproved(problem: Problem, res, relaxation: str, allowance: float = math.inf) -> tuple[float, int]:
    """``(c, boxes bounded)``: a level ``c < problem.region.level`` whose sublevel set the
    search ``res`` of ``problem`` proved although it did not finish (0.0 where there is none).

    A search that stopped on its budget or at the minimum width proved ``V' < 0`` on every
    box of the region minus its excluded sets, within ``V <= level``, except on the boxes it
    left (``res.searched``, all of them: its frontier is kept whole). Where V's sound lower
    bound on each of those is above ``c``, ``{V <= c}`` meets none of them, so ``V' < 0`` holds
    on all of ``{V <= c}`` outside the excluded sets; with ``V > level > c`` on the boundary
    (the attempt proved it first), the argument of step 2 holds at ``c``. ``c`` is V's least
    lower bound on the boxes left, lowered by the safety factor, after bounding V alone on
    halves of the boxes that hold the least bound (at most ``allowance`` bounds in all, or the
    first bound of the boxes left where those are more)."""
    boxes = getattr(res, "searched", None)
    if (res is None or res.status != Status.UNKNOWN or boxes is None or not len(boxes)
            or res.stats.get("stop_reason") not in _WHOLE_FRONTIER):
        return 0.0, 0
    b = boxes.to(problem.device)
    lo, hi = b[:, 0], b[:, 1]
    lows = nan_to(bound_value(problem, lo, hi, relaxation).lo, -math.inf)
    used = len(lo)
    # a depth-first search leaves wide boxes at the bottom of its stack, where V's bound is far
    # below V: bound V alone (no V') on halves of the boxes that hold the least bound, in
    # rounds, within the budget of _REFINE and _REFINE_FLOOR (a half keeps its parent's bound
    # where that is higher: it lies in the parent)
    budget, best, stale = min(_REFINE * len(b) + _REFINE_FLOOR, allowance), float(lows.min()), 0
    for _ in range(_REFINE_ROUNDS):
        # a round splits k boxes into 2k bounds: no more than the budget has left
        k = min(len(lo), _REFINE_BATCH, int(max(budget - used, 0)) // 2)
        if k == 0 or stale >= 3:
            break  # the budget is spent, or the least bound is a box's true least V (no rise thrice)
        worst = torch.topk(lows, k, largest=False).indices
        keep = torch.ones(len(lo), dtype=torch.bool, device=lo.device)
        keep[worst] = False
        wlo, whi = lo[worst], hi[worst]
        axis = torch.argmax(whi - wlo, dim=-1)
        clo, chi = bisect(wlo, whi, axis)
        parent = torch.cat([lows[worst], lows[worst]])
        clows = torch.fmax(nan_to(bound_value(problem, clo, chi, relaxation).lo, -math.inf), parent)
        used += len(clo)
        lo, hi, lows = torch.cat([lo[keep], clo]), torch.cat([hi[keep], chi]), torch.cat([lows[keep], clows])
        now = float(lows.min())
        stale = stale + 1 if not now > best else 0
        best = max(best, now)
    least = min(float(lows.min()), float(problem.region.level))
    return (least * _SAFETY if least > 0 else 0.0), used


#: :func:`_below_unproved`'s refinement of the boxes left: at most this many rounds, this many
#: boxes split a round, and V bounded on about this many times the boxes left (plus a floor) in
#: all; three rounds in a row that do not raise the least bound end it. With 8 times and no early end, the
#: ducted fan's seed 4 spent 176,758 of its 500,000 boxes there and gained nothing (a box left
#: near the origin holds V near 0), starving the ladder
_REFINE_ROUNDS, _REFINE_BATCH, _REFINE, _REFINE_FLOOR = 64, 4096, 2, 64


def _on_grid(c: float, top: float) -> float:
    """The largest ``top * 2^(-j/4)`` (``j = 0, 1, ...``) at most ``c``: a level below undecided
    boxes is taken on the ladder's grid of fixed fractions of the top level (the rungs and
    their refinements), so that a certified level stays one of those fractions."""
    j = max(0, math.ceil(-4 * math.log2(c / top)))
    while top * 2.0 ** (-j / 4) > c:
        j += 1
    return top * 2.0 ** (-j / 4)


#: halvings of the factor 2 between the highest rung proved and the one above it that failed: the
#: rungs ``sqrt(2)``, then ``2^(1/4)`` or ``2^(3/4)`` above it (on the LQR cart-pole on Li et al.'s
#: box the second one certified 1.19x the level, 1.41x the volume, for 12% more boxes)
_REFINEMENTS = 2
#: the lowest rung the ladder goes down to below the points with ``V' >= 0`` found, as a power
#: of 2 under the top level (the LQR cart-pole's Lyapunov V on Li et al.'s box, whose rungs
#: from 2^-5 of the top level up all hold such points, is certified at level 0.1012 that way)
_DEEPEST = 20


def _ladder(spend: _Spend, problem_at, level: float, steps: int, first, v64):
    """The level certified below a top ``level`` that failed (``first``: its result), and the
    points with ``V' >= 0`` found there (or ``None``): ``(level or None, points)``.

    A ladder up from far below it: its lowest rung is ``2^-(steps - 1)`` of the top level, or
    (where points with ``V' >= 0`` were found above that) the first rung ``2^-k`` below all of
    them, down to ``2^-_DEEPEST``; each rung doubles the level and may take all that is left,
    then the factor 2 between the highest rung proved and the next is halved geometrically
    ``_REFINEMENTS`` times (``sqrt(2)`` above it, then a quarter or three quarters of the way in
    ``log2``). A lower sublevel set is smaller and easier, so this certifies what the budget allows (a descent that gave each lower level half
    of what the level above had left gave the lowest levels of a 4-state cart-pole fewer boxes
    than their initial ones). The rungs are fixed fractions of the top level, not placed below
    the counterexamples found: which points a search finds first depends on its order (serial
    or split), and the level certified must be a function of the claim alone. A rung whose set
    holds a proved counterexample is false, so a sound search would refute it: it is not tried.
    A rung at or below ``spend.free`` (proved below the undecided boxes of an earlier search,
    :func:`_below_unproved`) counts as proved without a search; the level returned is at
    least ``spend.free``."""
    def least(pts):  # the least V at the points
        with torch.no_grad():
            return float(v64(pts).min())

    refuted = first.points if first.status == Status.COUNTEREXAMPLES and len(first.points) else None
    cap = math.inf if refuted is None else least(refuted)
    # the lowest rung: 2^-(steps - 1) of the top level, or the first rung below every point found
    # with V' >= 0 (down to 2^-_DEEPEST of it; a rung refuted there sends it lower)
    k = steps - 1
    while True:
        while not level / 2 ** k < cap:
            if k >= _DEEPEST:
                return None, refuted
            k += 1
        if level / 2 ** k <= spend.free:
            break  # proved already, below the undecided boxes of a search above it
        res = spend.attempt(problem_at(level / 2 ** k), 1.0)
        if res is not None and res.status == Status.VERIFIED:
            break
        if res is None or res.status != Status.COUNTEREXAMPLES or not len(res.points):
            return None, refuted
        refuted = res.points if refuted is None else torch.cat([refuted, res.points.to(refuted)])
        cap = min(cap, least(res.points))
    proved = level / 2 ** k
    for rung in [level / 2 ** j for j in range(k - 1, 0, -1)]:
        if not rung < cap:
            break
        if rung <= spend.free:
            proved = rung
            continue
        res = spend.attempt(problem_at(rung), 1.0)
        if res is None or res.status != Status.VERIFIED:
            break
        proved = rung
    base, low, high = proved, 0.0, 1.0  # log2 of the proved and the failed level over base
    for _ in range(_REFINEMENTS):
        mid = 0.5 * (low + high)
        rung = base * 2.0 ** mid
        if not rung < cap:  # its set holds a point with V' >= 0
            high = mid
            continue
        if rung <= spend.free:
            low, proved = mid, rung
            continue
        res = spend.attempt(problem_at(rung), 1.0)
        if res is None:
            break  # the budget is spent
        if res.status == Status.VERIFIED:
            low, proved = mid, rung
        else:
            high = mid
    return max(proved, spend.free), refuted


#: the certified set's share of the domain (:func:`sublevel_fraction`): uniform samples a round,
#: the samples in the set that end the estimate, and the most samples drawn. A 4-state set of
#: 5e-5 of the box holds 10 of 200,000 samples (a relative error of 30%); with 1,000 hits it is 3%
_AREA_CHUNK, _AREA_HITS, _AREA_MAX = 200_000, 1_000, 4_000_000
#: the ball's points of a flow's estimate (:func:`sublevel_fraction`): a relative standard error of
#: 7e-6 to 7e-5 on the card, the cart-pole example and a 6-state quadrotor, in less time than
#: one round of the uniform count (0.10-0.16 s against 0.18-0.24 s: an inverse and a forward pass)
_FLOW_SAMPLES = 50_000


def sublevel_fraction(system, v64, c: float, inside: bool = False) -> tuple[float, int]:
    """``(fraction, samples)``: an estimate of the share of the domain that ``{V <= c}`` covers,
    not a bound.

    By default, the share of uniform samples of the domain (seed 0) with ``V <= c``, drawn
    ``_AREA_CHUNK`` at a time until ``_AREA_HITS`` of them lie in the set or ``_AREA_MAX`` were
    drawn (relative standard error about ``1 / sqrt(hits)``; the first round alone is the
    estimate of a set of 0.5% of the box or more).

    With ``inside`` (the set is proved to lie in the domain, as a certificate's is) and a V that
    is the squared norm of a flow with a log-determinant (``psi_inverse_logdet``), the set is
    ``Psi^{-1}`` of the ball of radius ``sqrt(c)``, and its volume is the ball's times the mean
    of ``|det D Psi^{-1}|`` over ``_FLOW_SAMPLES`` uniform points of the ball (seed 0): precise for
    a set of any size (a 6-state set of 1.2e-16 of its box gets a number instead of 0 hits in
    4,000,000 samples). Used only where ``V(Psi^{-1}(z)) = ||z||^2`` holds on those points."""
    got = flow_fraction(system, v64, c) if inside else None
    if got is not None:
        return got
    gen = torch.Generator().manual_seed(0)
    hits = total = 0
    while True:
        x = system.domain.sample(_AREA_CHUNK, gen)
        with torch.no_grad():
            hits += int((v64(x) <= c).sum())
        total += _AREA_CHUNK
        if hits >= _AREA_HITS or total >= _AREA_MAX:
            return hits / total, total


def _ball_sample(k: int, n: int, r: float, gen: torch.Generator) -> torch.Tensor:
    """``k`` uniform points of the ball of radius ``r`` in ``R^n``: a Gaussian direction and the
    radius ``r U^(1/n)`` (the share within ``q r`` is ``q^n``)."""
    g = torch.randn(k, n, generator=gen, dtype=torch.float64)
    u = torch.rand(k, generator=gen, dtype=torch.float64)
    return g / g.norm(dim=-1, keepdim=True) * (r * u ** (1.0 / n))[:, None]


def flow_fraction(system, v64, c: float, n_samples: int = _FLOW_SAMPLES, rtol: float = 1e-6):
    """:func:`sublevel_fraction`'s flow estimate for a float64 V with ``psi_inverse_logdet``
    (PolarNet): ``(fraction, samples)``, or ``None`` for another V, for ``c <= 0``, and where the
    flow's inverse does not give back V on the samples (a subclass that changed V). The volume is
    the whole set's, so it is the set's share of the domain only where ``{V <= c}`` lies in the
    domain: a certified level's."""
    from .vnets import FORWARD_CHUNK

    if not (getattr(v64, "norm_of_flow", False) and hasattr(v64, "psi_inverse_logdet") and c > 0):
        return None

    n, r = system.n_states, math.sqrt(c)
    z = _ball_sample(n_samples, n, r, torch.Generator().manual_seed(0))
    with torch.no_grad():
        parts = [v64.psi_inverse_logdet(p) for p in z.split(FORWARD_CHUNK)]
        x, logdet = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        zz = (z * z).sum(-1)
        if not (torch.isfinite(logdet).all() and ((v64(x) - zz).abs() <= rtol * (1 + zz)).all()):
            return None
    log_mean = float(torch.logsumexp(logdet, 0)) - math.log(n_samples)
    log_ball = 0.5 * n * math.log(math.pi) - math.lgamma(0.5 * n + 1) + n * math.log(r)
    log_box = sum(math.log(hi - lo) for lo, hi in zip(system.domain.lower, system.domain.upper))
    return min(1.0, math.exp(log_ball + log_mean - log_box)), n_samples


def _certified(system, v64, loc, c, top, refuted, spend) -> Certificate:
    """The certificate of ``{V <= c}``; ``refuted``: the points where ``V' >= 0`` was found at
    the ``top`` level or the ladder's rungs, above ``c`` (the set is true but held below them)."""
    frac, samples = sublevel_fraction(system, v64, c, inside=True)
    held = "" if refuted is None else (f"; held below {len(refuted)} points with V' >= 0 found at or below "
                                        f"the top level {top:.4g}")
    return Certificate(certified=True, status="certified",
                       reason="local quadratic certificate + V' < 0 proved on the sublevel set outside the local "
                              "ellipsoid" + held,
                       local=loc, level=c, area_fraction=frac, area_samples=samples, boxes=spend.boxes,
                       wall_time_s=time.perf_counter() - spend.t0, counterexamples=refuted)


def _not_certified(loc, spend: _Spend) -> Certificate:
    last = spend.last
    status = "counterexamples" if last is not None and last.status == Status.COUNTEREXAMPLES else "unknown"
    stopped_by = None if status == "counterexamples" else spend.stopped_by
    return Certificate(certified=False, status=status,
                       reason="V' < 0 could not be proved on any sublevel annulus tried"
                              + (f" ({last.message})" if last else "")
                              + (f"; budget spent: {stopped_by}" if stopped_by else ""),
                       local=loc, boxes=spend.boxes, wall_time_s=time.perf_counter() - spend.t0,
                       counterexamples=None if last is None else last.points, stopped_by=stopped_by,
                       unproved=None if last is None or status != "unknown" else last.unproved)


def _narrowed(problem: Problem, box, form) -> Problem:
    """The problem on the box ``(lo, hi)`` that holds its sublevel set (``SublevelHull``), in
    whitened coordinates of that box (``form``, :func:`whitening_form`) where the problem had
    them. A region's box must hold its
    excluded ball: where the hull is narrower, the ball shrinks (less is excluded; the local
    ellipsoid, which holds the ball, still spares the boxes inside it)."""
    region = problem.region
    lo, hi = box
    room = float(torch.minimum(-lo, hi).min())  # > 0: {V <= c} holds a neighbourhood of 0
    dom = Box(tuple(lo.tolist()), tuple(hi.tolist()))
    transform = None if region.transform is None else Coordinates.whitening(form, dom)
    return replace(problem, region=replace(region, domain=dom, transform=transform,
                                           exclude_radius=min(region.exclude_radius, 0.5 * room)))


def _certify(system, vnet, ctrl, s: CertifySettings, report) -> Certificate:
    t0 = time.perf_counter()
    v64, c64 = copy.deepcopy(vnet).cpu().double(), copy.deepcopy(ctrl).cpu().double()
    # the searches' copies on their device (the same modules on the CPU)
    vd, cd = (v64, c64) if s.device.type == "cpu" else (copy.deepcopy(v64).to(s.device), copy.deepcopy(c64).to(s.device))
    failed = check_premises(system, v64, c64, report=report)
    if failed:
        return Certificate(certified=False, status="refused", reason=f"a premise of the certificate does not hold: "
                           f"{failed}", local=LocalCertificate(False, failed), wall_time_s=time.perf_counter() - t0)
    loc = local_certificate(system, c64)
    if not loc.ok:
        return Certificate(certified=False, status="unknown", reason=loc.reason, local=loc,
                           wall_time_s=time.perf_counter() - t0)
    form = whitening_form(v64, loc, system.n_states) if s.coordinates == "whitened" else None
    transform = None if form is None else Coordinates.whitening(form, system.domain)
    base = Problem(system, vd, cd, Region(system.domain, 0.0), Condition())
    # each level's boundary proof may take a fifth of the budget, and at least 50,000 boxes (a
    # 4-state box has 8 three-dimensional faces)
    spend = _Spend(s, t0, BoundaryProof(base, s.relaxation), max(50_000, s.max_boxes // 5))
    # E grown shell by shell on x^T P x itself (a fifth of the budget); the ball skipped around
    # 0 lies in it (p_norm r^2 < gamma)
    P_e, gamma_e, r_ball, spend.boxes = _grow_ellipsoid(system, cd, loc, max(1, s.max_boxes // 5) if s.grow else 0,
                                                        s.relaxation, s.branching, s.executor, device=s.device,
                                                        fill=s.fill)
    loc.grown_gamma, loc.grown_P = gamma_e, np.asarray(P_e).tolist()
    ellipsoid = (tuple(map(tuple, np.asarray(P_e))), gamma_e)
    # the top level: below a sound minimum of V on the boundary, which proves the boundary for
    # every level under it; where none is positive within a fifth of the budget (wide cells of
    # 5-dimensional faces), 0.995 of the least V sampled there, each level then proved on the
    # faces on its own (BoundaryProof), the lower rungs with coarser cells
    c_boundary, used = _boundary_lower_bound(base, max_boxes=max(1, min(spend.boundary_boxes, s.max_boxes - spend.boxes)),
                                             relaxation=s.relaxation)
    spend.boxes += used
    if c_boundary > 0:
        level = spend.boundary.proved = c_boundary * _SAFETY
    else:
        # each level's sublevel set proved inside the domain as the image of a ball, where the
        # inverse flow is seen to invert V's on samples (else the faces alone, as for any V)
        if v64.norm_of_flow and check_preimage(v64, system.domain) is None:
            spend.boundary.sublevel = SublevelHull(vd, system.domain)
            spend.narrow = lambda problem, box: _narrowed(problem, box, form)
        sampled = sampled_boundary_minimum(system, v64)
        if not sampled > 0:
            return Certificate(certified=False, status="unknown",
                               reason=f"V is not positive on the domain boundary (V = {sampled:.3g} at a sampled "
                                      "point): no sublevel set of V stays in the domain",
                               local=loc, boxes=spend.boxes, wall_time_s=time.perf_counter() - t0)
        level = sampled * _TOP

    def problem_at(c):
        return Problem(system, vd, cd, Region(system.domain, r_ball, level=c, transform=transform,
                                                exclude_ellipsoid=ellipsoid), Condition())

    # the highest level first, with half of the budget: where it is proved (most 2-D runs) that is all
    spend.top = level
    res = spend.attempt(problem_at(level), 0.5 if s.level_steps > 1 else 1.0)
    if res is not None and res.status == Status.VERIFIED:
        return _certified(system, v64, loc, level, level, None, spend)
    refuted = None
    if res is not None and spend.stopped_by != "time_limit" and s.level_steps > 1:
        proved, refuted = _ladder(spend, problem_at, level, s.level_steps, res, v64)
        if proved is not None:
            return _certified(system, v64, loc, proved, level, refuted, spend)
    if spend.free > 0:  # the ladder did not run or proved nothing of its own
        return _certified(system, v64, loc, spend.free, level, refuted, spend)
    return _not_certified(loc, spend)

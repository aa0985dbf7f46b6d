"""Claims of the field's form: ``V'(x) < 0`` for every ``x`` in a box with ``c1 <= V(x) <= c2``.

Tools that train a Lyapunov function elsewhere publish this claim (with V not necessarily 0 at
the origin, often a sigmoid output in (0, 1)). :func:`certify_band` proves it with the same
branch and bound as :func:`nlc.certify`, on the band alone, and says exactly what was
proved and what was not. It proves the claim with no tolerance: ``V'`` strictly below 0 on
every point of the band (a GPU verifier of the field accepts ``V' <= 1e-6``), and a certified
band reports its proved margin: ``-V' >= margin`` on the whole band.

What a certified band does not say by itself: nothing about ``{V < c1}`` (whether the
trajectories that enter it converge: a local argument the claim leaves out), and nothing about
where ``{V <= c2}`` meets the box's edge (a trajectory may leave the box there). When V has
its minimum at the origin, :func:`nlc.certify` on ``V - V(0)`` proves the full
statement of this project (a region of attraction); ``nlc.external.vnet_from_torch(net,
centre=True)`` gives that V.
"""
from __future__ import annotations

import copy
import math
import time
from decimal import Decimal
from fractions import Fraction
from dataclasses import asdict, dataclass, field

import torch

from falsifiers import Condition, Problem, Region, Status, search_device
from falsifiers.verify import DEFAULT_MAX_BOXES, IntervalVerifier
from nlc_registry import ParameterError
from systems import Box
from .premises import check_premises

__all__ = ["BandCertificate", "certify_band"]


@dataclass
class BandCertificate:
    """The outcome of :func:`certify_band`; ``certified`` only when every box was proved."""

    certified: bool
    status: str  # certified, counterexamples, unknown or refused
    reason: str
    c1: float
    c2: float
    box: tuple
    #: what was proved, in words (empty unless certified)
    proved: str = ""
    #: what the claim leaves out, in words
    not_proved: str = ""
    boxes: int = 0
    #: when certified: ``m`` with ``-V'(x) >= m > 0`` proved on the band (the largest upper bound
    #: of ``V'`` over the boxes the proof needed, negated); ``None`` otherwise or when no box needed it
    margin: float | None = None
    wall_time_s: float = 0.0
    stopped_by: str | None = None
    #: points of the band where ``V' >= 0`` was proved, ``(K, n)``
    counterexamples: torch.Tensor | None = field(default=None, repr=False)

    def as_dict(self) -> dict:
        d = asdict(self)
        cex = d.pop("counterexamples")
        d["n_counterexamples"] = 0 if cex is None else len(cex)
        d["counterexample_points"] = [] if cex is None else cex[:10].tolist()
        return d


def _down(m: float, digits: int = 3) -> str:
    """``m > 0`` written with ``digits`` significant digits, rounded towards 0 exactly (a claim
    never states more than was proved)."""
    e = math.floor(math.log10(m)) - (digits - 1)
    k = math.floor(Fraction(m) / Fraction(10) ** e)
    return str(Decimal(k).scaleb(e))


def certify_band(system, vnet, ctrl, c1: float, c2: float, box: Box | None = None,
                 max_boxes: int = DEFAULT_MAX_BOXES, relaxation: str = "affine",
                 time_limit: float | None = None, device="cpu") -> BandCertificate:
    """Prove ``V'(x) = grad V(x) . f(x, u(x)) < 0`` on ``{x in box : c1 <= V(x) <= c2}``.

    Arguments:
        system, vnet, ctrl: what the claim is about (copied to float64 on the CPU).
        c1, c2: the band, ``c1 < c2``.
        box: the box (default the system's domain).
        max_boxes, relaxation, time_limit: the branch and bound's budget and bound
            (:class:`falsifiers.verify.IntervalVerifier`).
        device: where the branch and bound runs (``"cpu"``, ``"cuda"``, ``"cuda:N"``); the
            premises are checked on the CPU.

    Returns:
        a :class:`BandCertificate`: ``certified``, ``counterexamples`` (proved points of the band
        with ``V' >= 0``), ``unknown`` (the budget ran out) or ``refused`` (a premise failed:
        the symbolic forms differ from torch, or a ``where`` is discontinuous).
    """
    c1, c2 = float(c1), float(c2)
    if not c1 < c2:
        raise ParameterError(f"a band needs c1 < c2, got c1={c1}, c2={c2}")
    box = system.domain if box is None else box
    if box.dim != system.n_states:
        raise ParameterError(f"the box has {box.dim} coordinates; {system.name} has {system.n_states} states")
    device = search_device(device)
    t0 = time.perf_counter()
    v64, c64 = copy.deepcopy(vnet).cpu().double(), copy.deepcopy(ctrl).cpu().double()
    where = (tuple(box.lower), tuple(box.upper))
    claim = f"V' < 0 on {{x in [{list(box.lower)}, {list(box.upper)}] : {c1:.6g} <= V(x) <= {c2:.6g}}}"
    failed = check_premises(system, v64, c64, origin=False, domain=box)
    if failed:
        return BandCertificate(False, "refused", f"a premise of the claim does not hold: {failed}", c1, c2, where,
                               wall_time_s=time.perf_counter() - t0)
    prob = Problem(system, v64.to(device), c64.to(device), Region(box, 0.0, level=c2, inner_level=c1), Condition())
    res = IntervalVerifier(max_boxes=max_boxes, time_limit=time_limit, relaxation=relaxation)(prob)
    common = dict(c1=c1, c2=c2, box=where, boxes=res.stats.get("boxes", 0), wall_time_s=time.perf_counter() - t0,
                  not_proved=("nothing about {V < c1} (whether trajectories entering it converge) or about "
                              "where {V <= c2} meets the box's edge (trajectories may leave the box there)"))
    if res.status == Status.VERIFIED:
        worst = res.stats.get("max_proved_bound", -math.inf)
        margin = None if worst == -math.inf else -worst
        said = "" if margin is None else f", with -V' >= {_down(margin)} there"
        return BandCertificate(True, "certified", f"proved: {claim}{said}", proved=claim + said, margin=margin,
                               **common)
    if res.status == Status.COUNTEREXAMPLES:
        return BandCertificate(False, "counterexamples", f"refuted: {len(res.points)} points of the band with "
                               f"V' >= 0 proved, the first at {res.points[0].tolist()}", counterexamples=res.points,
                               **common)
    return BandCertificate(False, "unknown", f"not decided: {res.message}", stopped_by=res.stats.get("stop_reason"),
                           **common)

"""The premises a certificate rests on, checked before anything is proved.

``nlc.certify`` proves statements about the *symbolic* closed loop ``F(x) = f(x, u(x))`` and
the symbolic ``V``; the statements mean what they say only when

1. the symbolic forms are the functions that were trained and simulated (``symbolic`` in the
   torch namespace equals ``forward`` for V, the controller and the system, on 100,000
   quasi-random points of the domain, Sobol, batched; the largest difference seen is reported);
2. every value there is finite;
2b. every namespace the verifier reads the symbolic forms in (intervals, affine models, their
   jets, exact intervals) encloses the torch value of V, of its gradient and of ``F`` at sampled
   points: a certificate reads V from several of them (the sublevel test from the jets of
   ``V'``, the boundary bound from the plain models, ``V(0)`` from the exact ones), and one that
   computed another function would make it a statement about two functions;
3. every ``where`` defines a continuous function (C^1 where it is declared so), which the
   interval enclosures of gradients and Hessians assume (``systems.expr.check_where_continuity``);
4. the origin is an equilibrium, ``F(0) = 0``, proved exactly (``falsifiers.exact``): the local
   quadratic certificate is a statement about ``F(x) = A x + O(|x|^2)``, and an offset
   ``F(0) = b`` moves the equilibrium to about ``-A^{-1} b``;
5. ``V(0) = 0``, proved the same way.

1-3 are sampled tests, 4-5 proofs. :func:`check_premises` returns the first that fails.
:func:`check_preimage` is the sampled test of one more premise, which only the boundary proof of
a flow's norm (``nlc.certificate.SublevelHull``) rests on, checked where that proof is used.

What is proved is a statement about the symbolic forms (``f_symbolic``, ``symbolic``); 1 is
what ties it to the torch functions, and a torch form that differs from the symbolic one only
between the sample points (a disc of radius 0.005, say) would pass it. A system that writes
only ``f_symbolic`` gets its torch ``f`` derived from it (``systems.System.f``), so the two
cannot differ.
"""
from __future__ import annotations

import torch

from falsifiers.affine import AFFINE, AFFINE_JET, Affine
from falsifiers.exact import EXACT, ExactInterval, is_exact_zero
from falsifiers.interval import INTERVAL, Interval, Jet, JetOps
from systems.expr import TORCH, check_where_continuity

__all__ = ["check_premises", "check_preimage", "sample_points"]

#: points of the torch == symbolic premise, and how many are evaluated at once
N_POINTS, CHUNK = 100_000, 16_384
#: points where every enclosing namespace is compared with torch
N_NAMESPACE_POINTS = 64


def _mismatch(name: str, torch_value, symbolic_value, x, rtol: float) -> str | None:
    t, s = torch_value.reshape(len(x), -1), symbolic_value.reshape(len(x), -1)
    if not (torch.isfinite(t).all() and torch.isfinite(s).all()):
        i = int((~(torch.isfinite(t).all(-1) & torch.isfinite(s).all(-1))).nonzero()[0])
        return f"{name} is not finite at x={x[i].tolist()} (torch {t[i].tolist()}, symbolic {s[i].tolist()})"
    bad = ((t - s).abs() > rtol * (1 + t.abs())).any(-1)
    if bad.any():
        i = int(bad.nonzero()[0])
        return (f"{name}'s symbolic form disagrees with its torch forward at x={x[i].tolist()}: "
                f"{s[i].tolist()} vs {t[i].tolist()}; the verifier proves things about the symbolic form, "
                "so symbolic(x, ops) must compute the same function as forward(x)")
    return None


def sample_points(domain, n: int, seed: int = 0) -> torch.Tensor:
    """The origin, the box's corners (up to 6 states) and ``n`` scrambled Sobol points of the
    box, in that order, ``(1 + 2^dim + n, dim)``."""
    lo, hi = domain.tensors(torch.float64)
    d = domain.dim
    sobol = torch.quasirandom.SobolEngine(d, scramble=True, seed=seed).draw(n, dtype=torch.float64)
    unit = sobol
    if d <= 6:
        corners = torch.cartesian_prod(*[torch.tensor([0.0, 1.0], dtype=torch.float64)] * d).reshape(-1, d)
        unit = torch.cat([corners, sobol])
    return torch.cat([torch.zeros(1, d, dtype=torch.float64), lo + (hi - lo) * unit])


def _torch_agrees(system, vnet, ctrl, x, rtol, report):
    worst = {"V": 0.0, "controller": 0.0, "system": 0.0}
    with torch.no_grad():
        for part in torch.split(x, CHUNK):
            u = ctrl(part)
            pairs = (("V", "V", vnet(part), vnet.symbolic(part, TORCH)),
                     ("controller", "the controller", u, ctrl.symbolic(part, TORCH)),
                     ("system", "the system", system.f(part, u), system.f_vector(part, u, TORCH)))
            for key, name, t, s in pairs:
                why = _mismatch(name, t, s, part, rtol)
                if why:
                    return why
                if t.numel():
                    worst[key] = max(worst[key], float((t - s).abs().max()))
    if report is not None:
        report.update({"points": len(x), "max_abs_difference": worst})
    return None


def _enclosures(system, vnet, ctrl, x):
    """``(name, what, enclosure, torch value)`` of V, grad V and F on the point boxes ``x`` in
    every namespace the verifier reads."""
    closed = lambda z, ops: system.f_vector(z, ctrl.symbolic(z, ops), ops)
    ivl = Interval(x, x)
    aff = lambda: Affine.variables(x, x)
    jet = vnet.symbolic(Jet.variables(ivl, order=1), JetOps())
    ajet = vnet.symbolic(Jet.variables(aff(), order=1), AFFINE_JET)
    fjet = closed(Jet.variables(ivl, order=1), JetOps())
    v, g = vnet.value_and_grad(x)
    with torch.no_grad():
        F = system.f(x, ctrl(x))
    return [("interval", "V", vnet.symbolic(ivl, INTERVAL), v),
            ("affine", "V", vnet.symbolic(aff(), AFFINE).interval(), v),
            ("exact", "V", vnet.symbolic(ExactInterval(x, x), EXACT), v),
            ("interval-jet", "V", jet.v, v), ("interval-jet", "grad V", jet.g, g),
            ("affine-jet", "V", ajet.v.interval(), v), ("affine-jet", "grad V", ajet.g.interval(), g),
            ("interval", "F", closed(ivl, INTERVAL), F), ("affine", "F", closed(aff(), AFFINE).interval(), F),
            ("exact", "F", closed(ExactInterval(x, x), EXACT), F), ("interval-jet", "F", fjet.v, F)]


def _namespaces_agree(system, vnet, ctrl, x, rtol):
    for ns, what, enc, t in _enclosures(system, vnet, ctrl, x):
        t = t.detach().reshape(enc.lo.shape)
        tol = rtol * (1 + t.abs())
        bad = ~((enc.lo - tol <= t) & (t <= enc.hi + tol))
        if bad.any():
            idx = bad.nonzero()[0]
            i = int(idx[0])
            return (f"the {ns} namespace's enclosure of {what} at x={x[i].tolist()} is "
                    f"[{float(enc.lo[tuple(idx)])}, {float(enc.hi[tuple(idx)])}], which misses the torch value "
                    f"{float(t[tuple(idx)])}: the namespaces compute different functions, and a certificate "
                    "that reads V or F from several of them would prove nothing (check every op of the "
                    "symbolic form in that namespace; tests/test_namespaces.py fuzzes them)")
    return None


def check_preimage(vnet, domain, n_points: int = 16_384, seed: int = 0, rtol: float = 1e-6) -> str | None:
    """``None`` when ``vnet.preimage_symbolic`` inverts V's flow on sampled points, else why not:
    for quasi-random ``z`` in the ball of radius ``sqrt(max V)`` over the domain's sample points,
    ``x = preimage_symbolic(z)`` (torch namespace) is finite and V(x), by ``forward``, is
    ``||z||^2`` to ``rtol`` (relative, plus ``rtol``). ``nlc.certificate.SublevelHull`` rests on
    that identity (``VNet.norm_of_flow``); the tolerance is looser than the symbolic premise's,
    since a nearly singular flow loses digits in the round trip, and a wrong inverse is off by
    far more."""
    with torch.no_grad():
        R = float(vnet(sample_points(domain, 4096, seed)).max()) ** 0.5
        n = domain.dim
        u = 2 * torch.quasirandom.SobolEngine(n, scramble=True, seed=seed + 1).draw(n_points, dtype=torch.float64) - 1
        z = u * (R / n ** 0.5)  # in the cube of half-width R / sqrt(n), hence in the ball of radius R
        x = vnet.preimage_symbolic(z, TORCH)
        if not torch.isfinite(x).all():
            i = int((~torch.isfinite(x).all(-1)).nonzero()[0])
            return f"the inverse flow is not finite at z={z[i].tolist()}"
        v, zz = vnet(x), (z * z).sum(-1)
        bad = (v - zz).abs() > rtol * (1 + zz)
        if bad.any():
            i = int(bad.nonzero()[0])
            return (f"V(preimage_symbolic(z)) = {float(v[i])} but ||z||^2 = {float(zz[i])} at z={z[i].tolist()}: "
                    "preimage_symbolic must invert the flow whose squared norm is V")
    return None


def check_premises(system, vnet, ctrl, n_points: int = N_POINTS, seed: int = 0, rtol: float = 1e-9,
                   report: dict | None = None, origin: bool = True, domain=None) -> str | None:
    """``None`` when every premise of the module docstring holds, else the failed one, said.

    Arguments:
        system, vnet, ctrl: float64 CPU copies of what is certified.
        n_points: quasi-random points of the torch == symbolic premise.
        report: a dict that receives ``points`` and ``max_abs_difference`` (the largest
            ``|torch - symbolic|`` of V, the controller and the system seen on them).
        origin: check 4-5 (``F(0) = 0``, ``V(0) = 0``); a band claim
            (:func:`nlc.band.certify_band`) does not rest on them.
        domain: the box the claim is about (default the system's domain).
    """
    domain = system.domain if domain is None else domain
    x = sample_points(domain, n_points, seed)
    why = _torch_agrees(system, vnet, ctrl, x, rtol, report)
    if why:
        return why
    why = _namespaces_agree(system, vnet, ctrl, x[: N_NAMESPACE_POINTS + 1], rtol)
    if why:
        return why
    lo, hi = domain.lower, domain.upper
    closed_loop = lambda z, ops: system.f_vector(z, ctrl.symbolic(z, ops), ops)
    for fn, what in ((closed_loop, "the closed loop f(x, u(x))"), (vnet.symbolic, "V")):
        why = check_where_continuity(fn, lo, hi, seed=seed, what=what)
        if why:
            return why
    if not origin:
        return None
    zero = ExactInterval.point(torch.zeros(1, system.n_states, dtype=torch.float64))
    F0 = closed_loop(zero, EXACT)
    if not is_exact_zero(F0):
        return (f"F(0) = f(0, u(0)) = 0 could not be proved (enclosure [{F0.lo[0].tolist()}, {F0.hi[0].tolist()}]): "
                "the origin must be an equilibrium of the closed loop. Make u(0) = 0 exactly (a network "
                "re-centred with ops.centred(fn, x), not minus a rounded constant) and f(0, 0) = 0")
    V0 = vnet.symbolic(zero, EXACT)
    if not is_exact_zero(V0):
        return (f"V(0) = 0 could not be proved (enclosure [{float(V0.lo[0])}, {float(V0.hi[0])}]); "
                "re-centre V with ops.centred(fn, x)")
    return None

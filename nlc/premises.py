"""The premises a certificate rests on, checked before anything is proved.

``nlc.certify`` proves statements about the *symbolic* closed loop ``F(x) = f(x, u(x))`` and
the symbolic ``V``; the statements mean what they say only when

1. the symbolic forms are the functions that were trained and simulated (``symbolic`` in the
   torch namespace equals ``forward`` for V, the controller and the system, on sampled points);
2. every value there is finite;
3. every ``where`` defines a continuous function (C^1 where it is declared so), which the
   interval enclosures of gradients and Hessians assume (``systems.expr.check_where_continuity``);
4. the origin is an equilibrium, ``F(0) = 0``, proved exactly (``falsifiers.exact``): the local
   quadratic certificate is a statement about ``F(x) = A x + O(|x|^2)``, and an offset
   ``F(0) = b`` moves the equilibrium to about ``-A^{-1} b``;
5. ``V(0) = 0``, proved the same way.

1-3 are sampled tests, 4-5 proofs. :func:`check_premises` returns the first that fails.
"""
from __future__ import annotations

import torch

from falsifiers.exact import EXACT, ExactInterval, is_exact_zero
from systems.expr import TORCH, check_where_continuity

__all__ = ["check_premises"]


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


def check_premises(system, vnet, ctrl, n_points: int = 512, seed: int = 0, rtol: float = 1e-9) -> str | None:
    """``None`` when every premise of the module docstring holds, else the failed one, said.

    Arguments:
        system, vnet, ctrl: float64 CPU copies of what is certified.
    """
    gen = torch.Generator().manual_seed(seed)
    x = torch.cat([system.domain.sample(n_points, gen), torch.zeros(1, system.n_states, dtype=torch.float64)])
    with torch.no_grad():
        u = ctrl(x)
        for why in (_mismatch("V", vnet(x), vnet.symbolic(x, TORCH), x, rtol),
                    _mismatch("the controller", u, ctrl.symbolic(x, TORCH), x, rtol),
                    _mismatch("the system", system.f(x, u), system.f_vector(x, u, TORCH), x, rtol)):
            if why:
                return why
    lo, hi = system.domain.lower, system.domain.upper
    closed_loop = lambda z, ops: system.f_vector(z, ctrl.symbolic(z, ops), ops)
    for fn, what in ((closed_loop, "the closed loop f(x, u(x))"), (vnet.symbolic, "V")):
        why = check_where_continuity(fn, lo, hi, seed=seed, what=what)
        if why:
            return why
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

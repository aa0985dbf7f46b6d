"""Lyapunov-synthesis benchmarks from the SMT literature: autonomous polynomial systems.

Ahmed, Peruffo and Abate (2020) and FOSSIL (Abate et al. 2021) certify these with CEGIS and an
SMT solver. Those papers pose the non-polynomial ones on the positive orthant of a ball of
radius 10 (their V templates need ``x, y > 0``); a certificate here is about a box around the
origin, so each system below states its box, smaller than the papers' sets.
"""
from __future__ import annotations

import torch

from .base import Box, System, register

__all__ = ["NonPoly0", "NonPoly1", "NonPoly2", "NonPoly3", "PolyCubic", "VanDerPolReversed"]


class _Autonomous(System):
    n_inputs = 0
    input_names = ()

    def __init__(self):
        self._params = {}

    def f(self, x, u):
        # polynomial fields need only + - * on the coordinates: the same text serves torch
        return torch.stack(torch.broadcast_tensors(*self.f_symbolic(list(x.unbind(-1)), [], None)), dim=-1)


@register("nonpoly0")
class NonPoly0(_Autonomous):
    r"""State ``(x, y)`` in ``(-1, 1)^2``, no input: ``x' = -x + x y``, ``y' = -y``.

    The origin is globally asymptotically stable (``y(t) = y0 e^{-t}``, then ``x`` decays); the
    linearisation is ``-I``.

    References:
        D. Ahmed, A. Peruffo, A. Abate. Automated and Sound Synthesis of Lyapunov Functions with
        SMT Solvers. TACAS 2020 (benchmark NonPoly0, after Parrillo, CDC 2011, and the 2014
        Darboux-polynomial paper of the same series); Abate et al., FOSSIL, HSCC 2021.

    Version history: v1.
    """

    n_states = 2
    domain = Box((-1.0, -1.0), (1.0, 1.0))
    state_names = ("x", "y")

    def f_symbolic(self, x, u, ops):
        a, b = x
        return [-a + a * b, -b]


@register("nonpoly1")
class NonPoly1(_Autonomous):
    r"""State ``(x, y)`` in ``(-1, 1)^2``, no input: ``x' = -x + 2 x^2 y``, ``y' = -y`` (linearisation ``-I``).

    References:
        Ahmed, Peruffo, Abate, TACAS 2020 (benchmark NonPoly1); Abate et al., FOSSIL, HSCC 2021.

    Version history: v1.
    """

    n_states = 2
    domain = Box((-1.0, -1.0), (1.0, 1.0))
    state_names = ("x", "y")

    def f_symbolic(self, x, u, ops):
        a, b = x
        return [-a + 2.0 * a * a * b, -b]


@register("nonpoly2")
class NonPoly2(_Autonomous):
    r"""State ``(x, y, z)`` in ``(-1, 1)^3``, no input: ``x' = -x``, ``y' = -2 y + 0.1 x y^2 + z``,
    ``z' = -z - 1.5 y``.

    Linearisation ``[[-1, 0, 0], [0, -2, 1], [0, -1.5, -1]]`` (eigenvalues ``-1``,
    ``-1.5 +- 1.12 i``).

    References:
        Ahmed, Peruffo, Abate, TACAS 2020 (benchmark NonPoly2); Abate et al., FOSSIL, HSCC 2021.

    Version history: v1.
    """

    n_states = 3
    domain = Box((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    state_names = ("x", "y", "z")

    def f_symbolic(self, x, u, ops):
        a, b, c = x
        return [-a, -2.0 * b + 0.1 * a * b * b + c, -c - 1.5 * b]


@register("nonpoly3")
class NonPoly3(_Autonomous):
    r"""State ``(x, y, z)`` in ``(-1, 1)^3``, no input: ``x' = -3 x - 0.1 x y^3``, ``y' = -y + z``, ``z' = -z``.

    References:
        Ahmed, Peruffo, Abate, TACAS 2020 (benchmark NonPoly3); Abate et al., FOSSIL, HSCC 2021.

    Version history: v1.
    """

    n_states = 3
    domain = Box((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    state_names = ("x", "y", "z")

    def f_symbolic(self, x, u, ops):
        a, b, c = x
        return [-3.0 * a - 0.1 * a * b * b * b, -b + c, -c]


@register("poly_cubic")
class PolyCubic(_Autonomous):
    r"""State ``(x, y)`` in ``(-2, 2)^2``, no input: ``x' = -x^3 + y``, ``y' = -x - y``.

    Linearisation ``[[0, 1], [-1, -1]]`` (eigenvalues ``-0.5 +- 0.87 i``).

    References:
        S. Sankaranarayanan, X. Chen, E. Abraham. Lyapunov Function Synthesis using Handelman
        Representations. NOLCOS 2013; Ahmed, Peruffo, Abate, TACAS 2020 (its polynomial set).

    Version history: v1.
    """

    n_states = 2
    domain = Box((-2.0, -2.0), (2.0, 2.0))
    state_names = ("x", "y")

    def f_symbolic(self, x, u, ops):
        a, b = x
        return [-a * a * a + b, -a - b]


@register("van_der_pol_reversed")
class VanDerPolReversed(_Autonomous):
    r"""State ``(x1, x2)`` in ``(-1, 1)^2``, no input: the Van der Pol oscillator in reverse time,
    ``x1' = -x2``, ``x2' = x1 + (x1^2 - 1) x2``.

    Reversing time makes the origin asymptotically stable (linearisation ``[[0, -1], [1, -1]]``)
    and the limit cycle unstable: it bounds the region of attraction (it reaches about
    ``|x1| = 2``), the classic test of region-of-attraction estimates. The box is ``(-1, 1)^2``
    because the loop asks for ``V' < 0`` on the whole box: every start on the boundary of
    ``(-1, 1)^2`` converges (simulated), 89% of those on ``(-1.2, 1.2)^2`` and 76% on
    ``(-1.4, 1.4)^2``; on ``(-2, 2)^2`` the cycle crosses the box and no V can satisfy it.

    References:
        H. K. Khalil, Nonlinear Systems, 3rd ed., Section 8.2 (estimating the region of
        attraction; the Van der Pol equation in reverse time).

    Version history: v1.
    """

    n_states = 2
    domain = Box((-1.0, -1.0), (1.0, 1.0))
    state_names = ("x1", "x2")

    def f_symbolic(self, x, u, ops):
        a, b = x
        return [-b, a + (a * a - 1.0) * b]

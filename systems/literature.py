"""Lyapunov-synthesis benchmarks from the SMT literature: polynomial systems.

Ahmed, Peruffo and Abate (2020) and FOSSIL (Abate et al. 2021) certify these with CEGIS and an
SMT solver. Those papers pose the non-polynomial ones on the positive orthant of a ball of
radius 10 (their V templates need ``x, y > 0``); a certificate here is about a box around the
origin, so each system below states its box, smaller than the papers' sets.

FOSSIL 2.0's own benchmark scripts pose four of them on balls around the origin (minus a ball
of radius 0.01 or 0.1): ``nonpoly0`` (radius 1), ``poly_cubic`` (FOSSIL's ``poly_2``, radius
3), ``nonpoly2`` (radius 3) and the controlled ``ctrllyap0`` (radius 10). The smallest box that
contains each ball is ``domain=[r, ...]``: the default for ``nonpoly0`` and ``ctrllyap0``,
``systems.make("poly_cubic", domain=[3, 3])`` and ``systems.make("nonpoly2", domain=[3, 3, 3])``
for the other two (``--set system.params.domain=[3,3]`` on the command line).
"""
from __future__ import annotations

import torch

from .base import Box, System, register
from .params import half_width_box

__all__ = ["CtrlLyap0", "NonPoly0", "NonPoly1", "NonPoly2", "NonPoly3", "PolyCubic", "VanDerPolReversed"]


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
        Ahmed, Peruffo, Abate, TACAS 2020 (benchmark NonPoly2); Abate et al., FOSSIL, HSCC 2021;
        FOSSIL 2.0's benchmark ``non_poly_2`` is on the ball of radius 3 (``domain=[3, 3, 3]``).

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
        Representations. NOLCOS 2013; Ahmed, Peruffo, Abate, TACAS 2020 (its polynomial set);
        FOSSIL 2.0's benchmark ``poly_2``, on the ball of radius 3 (``domain=[3, 3]``).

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


@register("ctrllyap0")
class CtrlLyap0(System):
    r"""State ``(x, y)`` in ``(-10, 10)^2`` unless ``domain`` says otherwise, inputs ``(u1, u2)``,
    unbounded: ``x' = x + y + u1``, ``y' = -x - y + u2``.

    The open loop's linearisation ``[[1, 1], [-1, -1]]`` is nilpotent (both eigenvalues 0, and
    ``x + y`` grows linearly from most states): not asymptotically stable, so a controller is
    needed; with ``B = I`` every linear feedback ``u = -K x`` with ``A - K`` Hurwitz works.

    Arguments:
        domain: half-widths of the box (``(10, 10)``: the smallest box containing FOSSIL's ball
            of radius 10).

    References:
        A. Abate, D. Ahmed, A. Edwards, M. Giacobbe, A. Peruffo. FOSSIL: A Software Tool for the
        Formal Synthesis of Lyapunov Functions and Barrier Certificates using Neural Networks.
        HSCC 2021; FOSSIL 2.0 (Edwards, Peruffo, Abate, HSCC 2024): the control-Lyapunov
        benchmark ``ctrllyap0`` (its model ``Benchmark1``, on the ball of radius 10 minus the
        ball of radius 0.1, with a linear controller).

    Version history: v1.
    """

    n_states = 2
    n_inputs = 2
    state_names = ("x", "y")
    input_names = ("u1", "u2")

    def __init__(self, domain=(10.0, 10.0)):
        self.domain = half_width_box(self.name, domain, 2)
        self._params = {"domain": [float(h) for h in domain]}

    def f(self, x, u):
        a, b = x[..., 0], x[..., 1]
        return torch.stack(torch.broadcast_tensors(a + b + u[..., 0], -a - b + u[..., 1]), dim=-1)

    def f_symbolic(self, x, u, ops):
        a, b = x
        u1, u2 = u
        return [a + b + u1, -a - b + u2]

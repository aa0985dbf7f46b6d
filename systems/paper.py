"""The systems of the PolarNet paper (Zhong et al.): Section 4.3, the appendix, and Fig. 1."""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch

from .base import Box, System, register
from .params import positive as _positive

__all__ = ["PaperEq12", "PaperAppendix", "ScalarFig1", "fig1_roots"]


@register("paper_eq12")
class PaperEq12(System):
    r"""Controller-synthesis system of the PolarNet paper, Section 4.3 (eq. 12, ``eq:exp_sys``).

    State ``x = (x1, x2)`` in ``X = (-1, 1)^2``; input ``u = (u1, u2)`` in ``R^2`` (unbounded)::

        x1' = x2
        x2' = 0.5 sin(pi x1) + (20 exp(-2 x1^2 - 0.5 x2^2) - 10) u1 + 50 g(x1) u2 - c u2
        g(x1) = (k/2) (x1/k)^2   if |x1| < k,   |x1| - k/2   otherwise

    ``g`` is C^1 and globally Lipschitz. The paper prints ``c = 1/10`` in the equation but states
    the linearisation ``x2' = (pi/2) x1 + 10 u1 - 0.5 u2``, i.e. ``c = 1/2``: the two disagree.
    The default follows the equation (``u2_damping=0.1``); ``u2_damping=0.5`` reproduces the
    stated linearisation, and ``paper_linearization()`` returns the stated ``(A, B)``.

    Arguments:
        k: width of the quadratic part of ``g`` (paper: 0.02).
        u2_damping: the coefficient ``c`` above (equation: 0.1, stated linearisation: 0.5).

    References:
        Zhong, Cheng, Ye, Zhou. PolarNet: Single-Minima Neural Network for Modeling Lyapunov
        Functions. Section 4.3, eq. (12) and Appendix C.

    Version history: v1.
    """

    n_states = 2
    n_inputs = 2
    domain = Box((-1.0, -1.0), (1.0, 1.0))
    state_names = ("x1", "x2")
    input_names = ("u1", "u2")

    def __init__(self, k: float = 0.02, u2_damping: float = 0.1):
        self.k = _positive("paper_eq12 parameter k", k)
        self.u2_damping = float(u2_damping)
        self._params = {"k": self.k, "u2_damping": self.u2_damping}

    def g(self, x1, ops=None):
        k = self.k
        if ops is None:
            return torch.where(x1.abs() < k, 0.5 * x1 * x1 / k, x1.abs() - 0.5 * k)
        # C^1: both branches have value k/2 and slope sign(x1) at |x1| = k (check_system tests it)
        return ops.where(ops.lt(ops.abs(x1), k), x1 * x1 * (0.5 / k), ops.abs(x1) - 0.5 * k, c1=True)

    def f(self, x, u):
        x1, x2 = x[..., 0], x[..., 1]
        u1, u2 = u[..., 0], u[..., 1]
        gain = 20.0 * torch.exp(-2.0 * x1 * x1 - 0.5 * x2 * x2) - 10.0
        dx2 = 0.5 * torch.sin(math.pi * x1) + gain * u1 + 50.0 * self.g(x1) * u2 - self.u2_damping * u2
        return torch.stack(torch.broadcast_tensors(x2, dx2), dim=-1)

    def f_symbolic(self, x, u, ops):
        x1, x2 = x
        u1, u2 = u
        gain = 20.0 * ops.exp(-2.0 * x1 * x1 - 0.5 * x2 * x2) - 10.0
        return [x2, 0.5 * ops.sin(math.pi * x1) + gain * u1 + 50.0 * self.g(x1, ops) * u2 - self.u2_damping * u2]

    @staticmethod
    def paper_linearization() -> tuple[np.ndarray, np.ndarray]:
        """The linearisation as printed in the paper's Appendix C (``B[1, 1] = -0.5``)."""
        return (np.array([[0.0, 1.0], [math.pi / 2, 0.0]]), np.array([[0.0, 0.0], [10.0, -0.5]]))


@register("paper_appendix")
class PaperAppendix(System):
    r"""System of the PolarNet paper's Appendix D (``eq:exp_sys_2025``, Wei et al. 2025 recipe).

    State ``x = (x1, x2)`` in ``X = (-1, 1)^2``; input ``u = (u1, u2)`` in ``(-5, 5)^2``::

        x1' = x2
        x2' = 0.5 sin(pi x1) + (10 exp(-2 x1^2 - 2 x2^2) - 5) u1 + 2 u2

    References:
        Zhong et al., PolarNet, Appendix D, eq. (exp_sys_2025).

    Version history: v1.
    """

    n_states = 2
    n_inputs = 2
    domain = Box((-1.0, -1.0), (1.0, 1.0))
    input_bounds = Box((-5.0, -5.0), (5.0, 5.0))
    state_names = ("x1", "x2")
    input_names = ("u1", "u2")

    def __init__(self):
        self._params = {}

    def f(self, x, u):
        x1, x2 = x[..., 0], x[..., 1]
        u1, u2 = u[..., 0], u[..., 1]
        gain = 10.0 * torch.exp(-2.0 * x1 * x1 - 2.0 * x2 * x2) - 5.0
        dx2 = 0.5 * torch.sin(math.pi * x1) + gain * u1 + 2.0 * u2
        return torch.stack(torch.broadcast_tensors(x2, dx2), dim=-1)

    def f_symbolic(self, x, u, ops):
        x1, x2 = x
        u1, u2 = u
        gain = 10.0 * ops.exp(-2.0 * x1 * x1 - 2.0 * x2 * x2) - 5.0
        return [x2, 0.5 * ops.sin(math.pi * x1) + gain * u1 + 2.0 * u2]


@lru_cache(maxsize=1)
def fig1_roots() -> tuple[float, float]:
    """``(P, Q)``: the two smallest positive roots of ``d/dx [x^2 + sin^2(pi x)] = 2x + pi sin(2 pi x)``."""
    from scipy.optimize import brentq  # here: importing systems stays light
    d = lambda x: 2.0 * x + math.pi * math.sin(2.0 * math.pi * x)
    xs = np.linspace(1e-3, 1.5, 3001)
    vals = [d(x) for x in xs]
    roots = [brentq(d, xs[i], xs[i + 1], xtol=1e-15) for i in range(len(xs) - 1)
             if np.sign(vals[i]) != np.sign(vals[i + 1])]
    return float(roots[0]), float(roots[1])


@register("scalar_fig1")
class ScalarFig1(System):
    r"""The scalar illustration of the PolarNet paper's Fig. 1.

    State ``x`` in ``X = (-1.2, 1.2)``; input ``u`` in ``R``::

        x' = u - x (x - P) (x - Q)

    where ``P ~ 0.5578`` and ``Q ~ 0.9026`` are the two smallest positive critical points of the
    "bad" Lyapunov candidate ``V(x) = x^2 + sin^2(pi x)`` (computed with ``scipy.optimize.brentq``).
    With ``u = 0`` at ``P`` and ``Q`` the closed loop has spurious equilibria there.

    References:
        Zhong et al., PolarNet, Section 2.2 and Fig. 1.

    Version history: v1.
    """

    n_states = 1
    n_inputs = 1
    domain = Box((-1.2,), (1.2,))
    state_names = ("x",)
    input_names = ("u",)

    def __init__(self):
        self.P, self.Q = fig1_roots()
        self._params = {}

    def f(self, x, u):
        return u - x * (x - self.P) * (x - self.Q)

    def f_symbolic(self, x, u, ops):
        (x1,), (u1,) = x, u
        return [u1 - x1 * (x1 - self.P) * (x1 - self.Q)]

    @staticmethod
    def bad_v(x):
        """The Fig. 1 candidate ``V(x) = x^2 + sin^2(pi x)``, ``(*, 1) -> (*,)``."""
        x = x[..., 0]
        return x * x + torch.sin(math.pi * x) ** 2

"""Classic benchmarks of the neural Lyapunov control literature."""
from __future__ import annotations

import torch

from .base import Box, System, register
from .params import half_width_box, input_limit, positive as _positive
from nlc_registry import ParameterError

__all__ = ["InvertedPendulum", "PendulumLargeTorque", "PendulumSmallTorque", "VanDerPol", "PathFollowing",
           "PathTracking", "PathTrackingSmallTorque", "RigidBody"]


@register("inverted_pendulum")
class InvertedPendulum(System):
    r"""Inverted pendulum with torque input (Chang, Roohi, Gao 2019, "Neural Lyapunov Control").

    State ``x = (theta, theta_dot)``, angle from upright, in ``X = (-3, 3)^2`` unless
    ``domain`` says otherwise; input torque ``u``, in ``|u| <= u_limit`` when a limit is given::

        theta'     = theta_dot
        theta_dot' = (m g l sin(theta) - b theta_dot + u) / (m l^2)

    Arguments:
        m: mass (0.15), l: length (0.5), g: gravity (9.81), b: friction (0.1) — NLC's values,
            which are also those of Yang et al. 2024 and Li et al. 2025.
        u_limit: a torque limit ``|u| <= u_limit`` (``None``: unbounded, NLC's set-up).
        domain: half-widths of the box (``(3, 3)``).

    ``pendulum_large_torque`` and ``pendulum_small_torque`` are this model at the torque limits
    of those papers (6 and 0.75 N m) on their box ``(-12, 12)^2``. The gravity torque peaks at
    ``m g l = 0.736`` N m, so the small limit can barely hold the pendulum horizontal.

    References:
        Y.-C. Chang, N. Roohi, S. Gao. Neural Lyapunov Control. NeurIPS 2019 (pendulum example);
        L. Yang et al. Lyapunov-stable Neural Control for State and Output Feedback. ICML 2024;
        H. Li, X. Zhong, B. Hu, H. Zhang. Two-Stage Learning of Stabilizing Neural Controllers
        via Zubov Sampling and Iterative Domain Expansion. NeurIPS 2025.

    Version history: v1; v2 adds ``u_limit`` and ``domain`` (the defaults are v1's model).
    """

    n_states = 2
    n_inputs = 1
    state_names = ("theta", "theta_dot")
    input_names = ("torque",)

    def __init__(self, m: float = 0.15, l: float = 0.5, g: float = 9.81, b: float = 0.1, u_limit=None,
                 domain=(3.0, 3.0)):
        name = self.name
        self.m, self.l = _positive(f"{name} m", m), _positive(f"{name} l", l)
        self.g, self.b = _positive(f"{name} g", g), float(b)
        if not (self.b >= 0):
            raise ParameterError(f"{name} b (friction) must be >= 0, got {b!r}")
        self.input_bounds = input_limit(name, u_limit, 1)
        self.domain = half_width_box(name, domain, 2)
        self._params = {"m": self.m, "l": self.l, "g": self.g, "b": self.b, "u_limit": u_limit,
                        "domain": [float(h) for h in domain]}

    def f(self, x, u):
        th, om = x[..., 0], x[..., 1]
        acc = (self.m * self.g * self.l * torch.sin(th) - self.b * om + u[..., 0]) / (self.m * self.l ** 2)
        return torch.stack(torch.broadcast_tensors(om, acc), dim=-1)

    def f_symbolic(self, x, u, ops):
        th, om = x
        (tau,) = u
        inertia = self.m * self.l ** 2
        return [om, (self.m * self.g * self.l * ops.sin(th) - self.b * om + tau) * (1.0 / inertia)]


@register("pendulum_large_torque")
class PendulumLargeTorque(InvertedPendulum):
    r"""The inverted pendulum at the large torque limit of Yang et al. 2024 and Li et al. 2025.

    State ``x = (theta, theta_dot)`` in ``X = (-12, 12)^2``; torque ``|u| <= 6``; otherwise
    :class:`InvertedPendulum` (``m = 0.15, l = 0.5, b = 0.1, g = 9.81``).

    References:
        L. Yang et al., ICML 2024 (``u_max = 6``, box ``[-12, 12]^2``); H. Li et al., NeurIPS 2025
        (``pendulum_bigtorque``, controller range 6).

    Version history: v1.
    """

    def __init__(self, u_limit=6.0, domain=(12.0, 12.0), **physical):
        super().__init__(u_limit=u_limit, domain=domain, **physical)


@register("pendulum_small_torque")
class PendulumSmallTorque(InvertedPendulum):
    r"""The inverted pendulum at the small torque limit of Yang et al. 2024 and Li et al. 2025.

    State ``x = (theta, theta_dot)`` in ``X = (-12, 12)^2``; torque ``|u| <= 0.75``, barely above
    the peak gravity torque ``m g l = 0.736``; otherwise :class:`InvertedPendulum`.

    References:
        L. Yang et al., ICML 2024 (the small-torque configuration, ``u_max = 0.75``); H. Li et
        al., NeurIPS 2025 (``pendulum_smalltorque``, controller range 0.75).

    Version history: v1.
    """

    def __init__(self, u_limit=0.75, domain=(12.0, 12.0), **physical):
        super().__init__(u_limit=u_limit, domain=domain, **physical)


@register("van_der_pol")
class VanDerPol(System):
    r"""Van der Pol oscillator with a force input on the velocity.

    State ``x = (x1, x2)`` in ``X = (-2, 2)^2``; input ``u`` in ``R``, or in ``|u| <= u_limit``
    when a limit is given::

        x1' = x2
        x2' = -x1 + mu (1 - x1^2) x2 + u

    Uncontrolled (``u = 0``), the origin is unstable inside a stable limit cycle for ``mu > 0``.

    Arguments:
        mu: damping parameter (1.0).
        u_limit: a force limit ``|u| <= u_limit`` (``None``: unbounded, v1's model). Li et al.
            2025 use ``u_limit=1`` with ``domain=(4.8, 10.8)``.

    References:
        B. van der Pol. On relaxation-oscillations. Phil. Mag. 2(11), 1926; H. K. Khalil,
        Nonlinear Systems, 3rd ed., Example 2.6; H. Li, X. Zhong, B. Hu, H. Zhang. Two-Stage
        Learning of Stabilizing Neural Controllers via Zubov Sampling and Iterative Domain
        Expansion. NeurIPS 2025.

    Version history: v1; v2 adds ``u_limit`` (the default is v1's model).
    """

    n_states = 2
    n_inputs = 1
    domain = Box((-2.0, -2.0), (2.0, 2.0))
    state_names = ("x1", "x2")
    input_names = ("u",)

    def __init__(self, mu: float = 1.0, u_limit=None):
        self.mu = float(mu)
        self.input_bounds = input_limit(self.name, u_limit, 1)
        self._params = {"mu": self.mu, "u_limit": u_limit}

    def f(self, x, u):
        x1, x2 = x[..., 0], x[..., 1]
        return torch.stack(torch.broadcast_tensors(x2, -x1 + self.mu * (1 - x1 * x1) * x2 + u[..., 0]), dim=-1)

    def f_symbolic(self, x, u, ops):
        x1, x2 = x
        (u1,) = u
        return [x2, -x1 + self.mu * (1.0 - x1 * x1) * x2 + u1]


@register("path_following")
class PathFollowing(System):
    r"""Kinematic path following of a wheeled vehicle on a circle (Chang et al. 2019).

    State ``x = (d_e, theta_e)``: distance and heading error to a path of curvature ``kappa``,
    in ``X = (-0.8, 0.8)^2``; input ``u``: yaw-rate correction on top of the feed-forward
    ``v kappa``, in ``R``::

        d_e'     = v sin(theta_e)
        theta_e' = v kappa + u - v kappa cos(theta_e) / (1 - kappa d_e)

    The feed-forward term makes ``(0, 0)`` an equilibrium with ``u = 0`` (NLC's version keeps
    it inside the learned controller). ``1 - kappa d_e > 0`` on the domain for ``kappa <= 1``.

    Arguments:
        v: forward speed (1.0), kappa: path curvature (1.0).

    References:
        Chang, Roohi, Gao. Neural Lyapunov Control. NeurIPS 2019 (path following);
        C. Samson. Control of chained systems: application to path following and time-varying
        point-stabilization of mobile robots. IEEE TAC 40(1), 1995.

    Version history: v1.
    """

    n_states = 2
    n_inputs = 1
    domain = Box((-0.8, -0.8), (0.8, 0.8))
    state_names = ("d_e", "theta_e")
    input_names = ("yaw_rate",)

    def __init__(self, v: float = 1.0, kappa: float = 1.0):
        self.v = _positive("path_following v", v)
        self.kappa = float(kappa)
        if abs(self.kappa) * 0.8 >= 1.0:
            raise ParameterError(f"path_following kappa must satisfy |kappa| * 0.8 < 1 on the domain, got {kappa!r}")
        self._params = {"v": self.v, "kappa": self.kappa}

    def f(self, x, u):
        d, th = x[..., 0], x[..., 1]
        vk = self.v * self.kappa
        dd = self.v * torch.sin(th)
        dth = vk + u[..., 0] - vk * torch.cos(th) / (1 - self.kappa * d)
        return torch.stack(torch.broadcast_tensors(dd, dth), dim=-1)

    def f_symbolic(self, x, u, ops):
        d, th = x
        (w,) = u
        vk = self.v * self.kappa
        return [self.v * ops.sin(th), vk + w - vk * ops.cos(th) * ops.reciprocal(1.0 - self.kappa * d)]


@register("path_tracking")
class PathTracking(System):
    r"""Path tracking of a vehicle on a circle, the model of Yang et al. 2024 and Li et al. 2025.

    State ``x = (d_e, theta_e)``: distance and heading error, in ``X = (-3, 3)^2`` unless
    ``domain`` says otherwise; input ``u``: the steering command's deviation from its
    equilibrium value ``L / R`` (the papers' input is ``u + L / R``, with ``|u + L/R| <= u_max``)::

        d_e'     = v sin(theta_e)
        theta_e' = v (u + L/R) / L - cos(theta_e) / (R / v - sin(theta_e))

    written as ``(v / L) u + v (R (1 - cos theta_e) - v sin theta_e) / (R (R - v sin theta_e))``,
    the same function with ``f(0, 0) = 0`` exactly in floating point. ``R > v`` keeps the
    denominator positive.

    Arguments:
        speed: ``v`` (2.0), length: ``L`` (1.0), radius: ``R`` (10.0) — the papers' values.
        u_max: the limit on the papers' input, ``-u_max <= u + L/R <= u_max`` (0.84, the large
            limit; ``path_tracking_small_torque`` is 0.5; ``None``: unbounded). It must exceed
            ``L / R`` so that the equilibrium input is inside the limits.
        domain: half-widths of the box (``(3, 3)``, Yang et al.'s).

    References:
        L. Yang et al. Lyapunov-stable Neural Control for State and Output Feedback. ICML 2024
        (path tracking, ``u`` in ``[-0.84, 0.84]``, box ``[-3, 3]^2``); H. Li et al., NeurIPS 2025
        (``path_tracking_bigtorque`` 0.84, ``path_tracking_smalltorque`` 0.5).

    Version history: v1.
    """

    n_states = 2
    n_inputs = 1
    state_names = ("d_e", "theta_e")
    input_names = ("steering",)

    def __init__(self, speed: float = 2.0, length: float = 1.0, radius: float = 10.0, u_max=0.84,
                 domain=(3.0, 3.0)):
        name = self.name
        self.speed, self.length = _positive(f"{name} speed", speed), _positive(f"{name} length", length)
        self.radius = _positive(f"{name} radius", radius)
        if not self.radius > self.speed:
            raise ParameterError(f"{name} radius must exceed speed (R / v - sin(theta_e) > 0), got "
                                 f"radius={radius!r}, speed={speed!r}")
        self.u_equilibrium = self.length / self.radius
        if u_max is None:
            self.input_bounds = None
        else:
            um = _positive(f"{name} u_max", u_max)
            if not um > self.u_equilibrium:
                raise ParameterError(f"{name} u_max must exceed the equilibrium input L / R = "
                                     f"{self.u_equilibrium:g}, got {u_max!r}")
            self.input_bounds = Box((-um - self.u_equilibrium,), (um - self.u_equilibrium,))
        self.domain = half_width_box(name, domain, 2)
        self._params = {"speed": self.speed, "length": self.length, "radius": self.radius, "u_max": u_max,
                        "domain": [float(h) for h in domain]}

    def f_symbolic(self, x, u, ops):
        _, th = x
        (w,) = u
        v, R = self.speed, self.radius
        s = ops.sin(th)
        turn = v * (R * (1.0 - ops.cos(th)) - v * s) * ops.reciprocal(R * (R - v * s))
        return [v * s, (v / self.length) * w + turn]


@register("path_tracking_small_torque")
class PathTrackingSmallTorque(PathTracking):
    r"""Path tracking at the small input limit of Li et al. 2025 (``|u + L/R| <= 0.5``).

    State ``x = (d_e, theta_e)`` in ``X = (-3, 3)^2``; otherwise :class:`PathTracking`.

    References:
        H. Li et al., NeurIPS 2025 (``path_tracking_smalltorque``, controller range 0.5).

    Version history: v1.
    """

    def __init__(self, u_max=0.5, **params):
        super().__init__(u_max=u_max, **params)


@register("rigid_body")
class RigidBody(System):
    r"""Angular-velocity dynamics of a rigid spacecraft (Euler's equations), three torques.

    State ``x = (w1, w2, w3)``, body angular velocity, in ``X = (-1, 1)^3``; input torques
    ``u`` in ``R^3``::

        J1 w1' = (J2 - J3) w2 w3 + u1
        J2 w2' = (J3 - J1) w3 w1 + u2
        J3 w3' = (J1 - J2) w1 w2 + u3

    Arguments:
        inertia: principal moments ``(J1, J2, J3)`` (default ``(1.0, 0.8, 0.6)``).

    References:
        C. I. Byrnes, A. Isidori. On the attitude stabilization of rigid spacecraft.
        Automatica 27(1), 1991; Khalil, Nonlinear Systems, 3rd ed., Exercise 1.8.

    Version history: v1.
    """

    n_states = 3
    n_inputs = 3
    domain = Box((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    state_names = ("w1", "w2", "w3")
    input_names = ("u1", "u2", "u3")

    def __init__(self, inertia=(1.0, 0.8, 0.6)):
        if len(inertia) != 3:
            raise ParameterError(f"rigid_body inertia must have 3 entries, got {inertia!r}")
        self.inertia = tuple(_positive("rigid_body inertia", j) for j in inertia)
        self._params = {"inertia": list(self.inertia)}

    def f_symbolic(self, x, u, ops):
        w1, w2, w3 = x
        j1, j2, j3 = self.inertia
        return [((j2 - j3) * w2 * w3 + u[0]) * (1.0 / j1),
                ((j3 - j1) * w3 * w1 + u[1]) * (1.0 / j2),
                ((j1 - j2) * w1 * w2 + u[2]) * (1.0 / j3)]

    def f(self, x, u):
        w1, w2, w3 = x[..., 0], x[..., 1], x[..., 2]
        j1, j2, j3 = self.inertia
        return torch.stack([((j2 - j3) * w2 * w3 + u[..., 0]) / j1,
                            ((j3 - j1) * w3 * w1 + u[..., 1]) / j2,
                            ((j1 - j2) * w1 * w2 + u[..., 2]) / j3], dim=-1)

"""The field's robotics benchmarks (Yang et al. 2024; Li, Zhong, Hu and Zhang 2025; the ducted fan
of Chang, Roohi and Gao 2019).

Models as those papers state them (their released ``dynamics`` modules), written for this
framework: the upright or hovering equilibrium is the origin with ``u = 0`` (gravity is
compensated inside ``f``, exactly, so ``f(0, 0) = 0`` holds in real arithmetic and the
certificate can prove it), and an optional symmetric input limit ``u_limit`` becomes the
system's ``input_bounds``, which every controller saturates to in torch, in the symbolic form
and so in the verifier.
"""
from __future__ import annotations


from nlc_registry import ParameterError
from .base import System, register
from .params import half_width_box, input_limit, positive

__all__ = ["CartPole", "Acrobot", "Quadrotor2D", "PVTOL", "DuctedFan"]


class _Robot(System):
    """What the robotics models share: physical parameters validated as positive numbers, the
    input limit and the box, and torch dynamics that are the symbolic form on tensors."""

    def _configure(self, name: str, u_limit, domain, **physical):
        for key, value in physical.items():
            setattr(self, key, positive(f"{name} {key}", value))
        self.input_bounds = input_limit(name, u_limit, self.n_inputs)
        self.domain = half_width_box(name, domain, self.n_states)
        self._params = {**{k: getattr(self, k) for k in physical}, "u_limit": u_limit,
                        "domain": [float(h) for h in domain]}


@register("cartpole")
class CartPole(_Robot):
    r"""Cart-pole, pole upright at the origin (Tedrake, Underactuated Robotics, Sec. 3.2).

    State ``(p, theta, p_dot, theta_dot)``: cart position, pole angle from upright, and their
    rates; input ``u``: the force on the cart::

        p''     = (u + m_p sin(theta) (l theta_dot^2 - g cos(theta))) / (m_c + m_p sin^2(theta))
        theta'' = (-u cos(theta) - m_p l theta_dot^2 cos(theta) sin(theta) + (m_c + m_p) g sin(theta))
                  / (l (m_c + m_p sin^2(theta)))

    Arguments:
        mc, mp, l, g: cart mass 1, pole mass 0.1, length 1, gravity 9.81 (the papers' values).
        u_limit: a force limit ``|u| <= u_limit`` (``None``: unbounded).
        domain: half-widths of the box (default ``(1, 1, 1, 1)``).

    References:
        R. Tedrake, Underactuated Robotics, the cart-pole; L. Yang et al., Lyapunov-stable
        Neural Control for State and Output Feedback, ICML 2024; H. Li, X. Zhong, B. Hu,
        H. Zhang, Two-Stage Learning of Stabilizing Neural Controllers via Zubov Sampling and
        Iterative Domain Expansion, NeurIPS 2025.

    Version history: v1.
    """

    n_states = 4
    n_inputs = 1
    state_names = ("p", "theta", "p_dot", "theta_dot")
    input_names = ("force",)

    def __init__(self, mc: float = 1.0, mp: float = 0.1, l: float = 1.0, g: float = 9.81, u_limit=None,
                 domain=(1.0, 1.0, 1.0, 1.0)):
        self._configure("cartpole", u_limit, domain, mc=mc, mp=mp, l=l, g=g)

    def f_symbolic(self, x, u, ops):
        _, th, pd, thd = x
        (f,) = u
        s, c = ops.sin(th), ops.cos(th)
        den = self.mc + self.mp * s * s
        inv = ops.reciprocal(den)
        pdd = (f + self.mp * s * (self.l * thd * thd - self.g * c)) * inv
        thdd = (-f * c - self.mp * self.l * thd * thd * c * s + (self.mc + self.mp) * self.g * s) * inv * (1.0 / self.l)
        return [pd, thd, pdd, thdd]


@register("acrobot")
class Acrobot(_Robot):
    r"""Acrobot, both links upright at the origin, torque at the elbow only (Spong 1995; Tedrake,
    Underactuated Robotics, Ch. 3, Drake's ``AcrobotDynamics``).

    State ``(theta1, theta2, theta1_dot, theta2_dot)``: the shoulder angle from upright, the
    elbow angle relative to link 1, and their rates; input ``u``: the elbow torque. With
    ``q = (theta1, theta2)``, ``a = m2 l1 lc2``, ``c2 = cos(theta2)``::

        H(q) q'' = (0, u) - C(q, q') q' - G(q) - b q'
        H = [[I1 + I2 + m2 l1^2 + 2 a c2, I2 + a c2], [I2 + a c2, I2]]
        C q' = (-a sin(theta2) (2 theta1_dot theta2_dot + theta2_dot^2), a sin(theta2) theta1_dot^2)
        G = -g (m1 lc1 sin(theta1) + m2 (l1 sin(theta1) + lc2 sin(theta1 + theta2)), m2 lc2 sin(theta1 + theta2))

    (``G`` is Drake's gravity term with the shoulder angle measured from upright, ``q1 = theta1 + pi``).
    ``H`` is inverted in closed form; ``det H = I1 I2 + m2 l1^2 I2 - a^2 c2^2 > 0`` for the
    defaults, and the constructor checks it for any parameters.

    Arguments:
        m1, m2 1, l1 1, lc1 0.5, lc2 1, I1 1/3, I2 4/3 (inertias about the joints: solid rods of
        lengths 1 and 2), g 9.81: Drake's values. b: joint damping (0, Drake's current default).
        u_limit: a torque limit ``|u| <= u_limit`` (``None``: unbounded; Drake uses 3).
        domain: half-widths of the box (default ``(0.5, 0.5, 1, 1)``: ours, no paper states one).

    References:
        M. W. Spong. The swing up control problem for the Acrobot. IEEE Control Systems 15(1),
        1995; R. Tedrake, Underactuated Robotics, Ch. 3 (the Acrobot) and Drake's
        ``examples/Acrobot/AcrobotDynamics``.

    Version history: v1.
    """

    n_states = 4
    n_inputs = 1
    state_names = ("theta1", "theta2", "theta1_dot", "theta2_dot")
    input_names = ("elbow_torque",)

    def __init__(self, m1: float = 1.0, m2: float = 1.0, l1: float = 1.0, lc1: float = 0.5, lc2: float = 1.0,
                 I1: float = 1.0 / 3.0, I2: float = 4.0 / 3.0, g: float = 9.81, b: float = 0.0, u_limit=None,
                 domain=(0.5, 0.5, 1.0, 1.0)):
        self._configure("acrobot", u_limit, domain, m1=m1, m2=m2, l1=l1, lc1=lc1, lc2=lc2, I1=I1, I2=I2, g=g)
        self.b = float(b)
        if not (self.b >= 0):
            raise ParameterError(f"acrobot b (joint damping) must be >= 0, got {b!r}")
        a = self.m2 * self.l1 * self.lc2
        if not self.I1 * self.I2 + self.m2 * self.l1 ** 2 * self.I2 - a * a > 0:
            raise ParameterError("acrobot: the mass matrix must be positive definite (I1 I2 + m2 l1^2 I2 > "
                                 f"(m2 l1 lc2)^2), got I1={I1!r}, I2={I2!r}, m2={m2!r}, l1={l1!r}, lc2={lc2!r}")
        self._params["b"] = self.b

    def f_symbolic(self, x, u, ops):
        th1, th2, w1, w2 = x
        (tau,) = u
        a = self.m2 * self.l1 * self.lc2
        s1, s2, c2 = ops.sin(th1), ops.sin(th2), ops.cos(th2)
        s12 = ops.sin(th1 + th2)
        h11 = (self.I1 + self.I2 + self.m2 * self.l1 ** 2) + (2.0 * a) * c2
        h12 = self.I2 + a * c2
        h22 = self.I2
        # right-hand side: B u - C q' - G - b q'
        r1 = a * s2 * (2.0 * w1 * w2 + w2 * w2) + self.g * (
            (self.m1 * self.lc1 + self.m2 * self.l1) * s1 + (self.m2 * self.lc2) * s12) - self.b * w1
        r2 = tau - a * s2 * w1 * w1 + (self.g * self.m2 * self.lc2) * s12 - self.b * w2
        inv_det = ops.reciprocal(h11 * h22 - h12 * h12)
        return [w1, w2, (h22 * r1 - h12 * r2) * inv_det, (h11 * r2 - h12 * r1) * inv_det]


@register("quadrotor2d")
class Quadrotor2D(_Robot):
    r"""Planar quadrotor hovering at the origin, two rotor thrusts about the hover thrust.

    State ``(x, y, theta, x_dot, y_dot, theta_dot)``; input ``v = (v1, v2)``, each rotor's
    thrust minus the hover thrust ``m g / 2``::

        x''     = -sin(theta) (m g + v1 + v2) / m
        y''     = cos(theta) (m g + v1 + v2) / m - g  =  (cos(theta) - 1) g + cos(theta) (v1 + v2) / m
        theta'' = L (v1 - v2) / I

    (the second form is what is computed: it is 0 at the origin exactly).

    Arguments:
        mass 0.486, inertia 0.00383, arm length 0.25, g 9.81 (the papers' values).
        u_limit: a limit ``|v_i| <= u_limit`` on the thrust deviations (``None``: unbounded).
        domain: half-widths of the box (default ``(0.75, 0.75, pi/2, 4, 4, 3)``).

    References:
        L. Yang et al., ICML 2024 (2-D quadrotor); H. Li, X. Zhong, B. Hu, H. Zhang, NeurIPS 2025.

    Version history: v1.
    """

    n_states = 6
    n_inputs = 2
    state_names = ("x", "y", "theta", "x_dot", "y_dot", "theta_dot")
    input_names = ("v1", "v2")

    def __init__(self, mass: float = 0.486, inertia: float = 0.00383, length: float = 0.25, g: float = 9.81,
                 u_limit=None, domain=(0.75, 0.75, 1.5707963267948966, 4.0, 4.0, 3.0)):
        self._configure("quadrotor2d", u_limit, domain, mass=mass, inertia=inertia, length=length, g=g)

    def f_symbolic(self, x, u, ops):
        _, _, th, xd, yd, thd = x
        v1, v2 = u
        s, c = ops.sin(th), ops.cos(th)
        thrust = v1 + v2
        return [xd, yd, thd,
                -s * (self.mass * self.g + thrust) * (1.0 / self.mass),
                (c - 1.0) * self.g + c * thrust * (1.0 / self.mass),
                (v1 - v2) * (self.length / self.inertia)]


@register("pvtol")
class PVTOL(_Robot):
    r"""Planar vertical take-off and landing aircraft, hovering at the origin, with body-frame
    velocities (the model of Yang et al. 2024's released ``PvtolDynamics``, in continuous time).

    State ``(x, y, theta, vx, vy, omega)``: position, roll, the velocity in the body frame and
    the roll rate; inputs ``(v1, v2)``: the two rotor thrusts' deviations from hover
    (``u_i = m g / 2 + v_i``)::

        x'     = vx cos(theta) - vy sin(theta)
        y'     = vx sin(theta) + vy cos(theta)
        theta' = omega
        vx'    = vy omega - g sin(theta)
        vy'    = -vx omega - g cos(theta) + (m g + v1 + v2) / m  =  -vx omega + g (1 - cos(theta)) + (v1 + v2) / m
        omega' = d (v1 - v2) / I

    (the second form of ``vy'`` is computed: it is 0 at the origin exactly).

    Arguments:
        mass 4.0, inertia 0.0475, dist 0.25 (the rotors' distance from the centre), g 9.8: the
            released values.
        u_limit: a limit ``|v_i| <= u_limit`` on the thrust deviations (``None``: unbounded).
        domain: half-widths of the box; the default ``(0.75, 0.75, pi/2, 4, 4, 3)`` is the one this
            module uses for the 2-D quadrotor, not a value from the PVTOL paper.

    References:
        L. Yang, H. Dai, Z. Shi, C.-J. Hsieh, R. Tedrake, H. Zhang, "Lyapunov-stable neural
        control for state and output feedback: a novel formulation", ICML 2024.

    Version history: v1.
    """

    n_states = 6
    n_inputs = 2
    state_names = ("x", "y", "theta", "vx", "vy", "omega")
    input_names = ("v1", "v2")

    def __init__(self, mass: float = 4.0, inertia: float = 0.0475, dist: float = 0.25, g: float = 9.8,
                 u_limit=None, domain=(0.75, 0.75, 1.5707963267948966, 4.0, 4.0, 3.0)):
        self._configure("pvtol", u_limit, domain, mass=mass, inertia=inertia, dist=dist, g=g)

    def f_symbolic(self, x, u, ops):
        _, _, th, vx, vy, om = x
        v1, v2 = u
        s, c = ops.sin(th), ops.cos(th)
        return [vx * c - vy * s,
                vx * s + vy * c,
                om,
                vy * om - s * self.g,
                (1.0 - c) * self.g - vx * om + (v1 + v2) * (1.0 / self.mass),
                (v1 - v2) * (self.dist / self.inertia)]


@register("ducted_fan")
class DuctedFan(_Robot):
    r"""Planar ducted-fan aircraft hovering at the origin (the model of Murray's Caltech ducted
    fan as Chang et al. 2019 and Li et al. 2025 state it).

    State ``(x, y, theta, x_dot, y_dot, theta_dot)``; inputs ``v = (v1, v2)``: the force
    perpendicular to the fan's axis ``u1 = v1`` and the thrust along it about hover,
    ``u2 = m g + v2``::

        m x''     = -d x_dot + u1 cos(theta) - u2 sin(theta)
        m y''     = -d y_dot + u1 sin(theta) + u2 cos(theta) - m g
        I theta'' = r u1

    computed in the deviation ``v`` (0 at the origin exactly)::

        x''     = (-d x_dot + v1 cos(theta) - v2 sin(theta)) / m - g sin(theta)
        y''     = (-d y_dot + v1 sin(theta) + v2 cos(theta)) / m + g (cos(theta) - 1)
        theta'' = r v1 / I

    Arguments:
        m 11.2, I 0.0462, r 0.156, d 0.1, g 0.28: the papers' values (``g`` is the scaled
            gravity of the laboratory model).
        u_limit: a limit ``|v_i| <= u_limit`` on both deviations (``None``: unbounded).
        domain: half-widths of the box (default ``(1, 1, 1, 1, 1, 1)``: the per-state scale of Li et
            al.'s released configuration).

    References:
        Y.-C. Chang, N. Roohi, S. Gao, Neural Lyapunov Control, NeurIPS 2019; H. Li, X. Zhong,
        B. Hu, H. Zhang, NeurIPS 2025 (their released ``DuctedFanDynamics``); R. M. Murray et
        al., the Caltech ducted fan.

    Version history: v1.
    """

    n_states = 6
    n_inputs = 2
    state_names = ("x", "y", "theta", "x_dot", "y_dot", "theta_dot")
    input_names = ("v1", "v2")

    def __init__(self, m: float = 11.2, I: float = 0.0462, r: float = 0.156, d: float = 0.1, g: float = 0.28,
                 u_limit=None, domain=(1.0, 1.0, 1.0, 1.0, 1.0, 1.0)):
        self._configure("ducted_fan", u_limit, domain, m=m, I=I, r=r, d=d, g=g)

    def f_symbolic(self, x, u, ops):
        _, _, th, xd, yd, thd = x
        v1, v2 = u
        s, c = ops.sin(th), ops.cos(th)
        inv_m = 1.0 / self.m
        return [xd, yd, thd,
                (-self.d * xd + v1 * c - v2 * s) * inv_m - self.g * s,
                (-self.d * yd + v1 * s + v2 * c) * inv_m + (c - 1.0) * self.g,
                v1 * (self.r / self.I)]

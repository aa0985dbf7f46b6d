"""Zubov-guided training for large regions of attraction (the first stage of ``--trainer zubov``).

Zubov's theorem characterises the region of attraction R of the origin by one function: for a
positive ``phi``, the solution ``W`` of ``grad W . f = -phi (1 - W)`` with ``W(0) = 0`` is in
``[0, 1)`` on R and tends to 1 at R's boundary. With ``W = 1 - exp(-V)`` the equation reads
``V' = -phi``: along a trajectory ``x(t)`` from ``x0``, ``V(x0) = integral_0^inf phi(x(t)) dt``,
the trajectory's cost to go, finite on R and infinite off it. Here ``phi(x) = mu sum_i
(x_i / h_i)^2`` with ``h`` the half-widths of the system's box, so the recipe's numbers do not
depend on the box's units. ``phi="box"`` divides it by ``1 - max_i (x_i / h_i)^2``: the cost grows
without bound towards the box's faces, so that V's level sets, which a certificate needs inside
the box, keep away from them. Measured on the Van der Pol oscillator in Li et al.'s box, seeds
0-4, it is not the better default: certified areas 41.8, 54.7, 8.5, 24.0 and 106.4 units against
87.9, 51.3, 47.9, 64.0 and 40.9 with the quadratic cost (``benchmarks/README.md``, "Large
regions").

Each round of :func:`zubov` samples states in a training box, simulates the closed loop from
them (the batched RK4 of ``nlc.analysis.simulate``, trajectories that leave the system's box
count as not converging), labels each by its cost to go (``W* = 1 - exp(-mu J)`` if it converged,
``W* = 1`` if not), and fits ``W = 1 - exp(-V)``:

- the loss: ``mean (W - W*)^2 + decrease_weight * mean_converged exp(-V) relu(V' + rate phi)``:
  the labels, and the decrease Zubov's equation asks for (``W' + phi (1 - W) = exp(-V) (V' +
  phi)`` is 0 for the exact W), one-sided and at the fraction ``rate`` of it, on the states whose
  trajectories converged. The factor ``exp(-V)`` (that is ``1 - W``) keeps the term from being
  minimised by scaling V up: measured on the pendulum with small torque, an unweighted term, or
  the two-sided squared residual, drove V to ``W = 1`` everywhere (label error 0.42 against 0.01).
  The controller is trained by the same loss (only the decrease term depends on it).

The training box starts at ``initial_fraction`` of the system's box and grows by ``growth``
(never past the system's box) after every round in which more than ``touch`` of the samples on
its border converged: the region the labels estimate still reaches the border, so the training
box does not yet contain it.

Squashing: every V family is trained through the same squash ``W = 1 - exp(-V)``, strictly
increasing, so V and W have the same level sets and the same critical points (PolarNet keeps its
single one). The network itself is never changed: the second stage (the cegis loop on a
sublevel set, ``nlc.loop``) and the verifier work on V, whose level ``c`` is W's level
``1 - exp(-c)``.
"""
from __future__ import annotations

import math
import time

import torch

from nlc_registry import ParameterError
from systems import Box
from .analysis import simulate
from .errors import TrainingDiverged
from .optim import Adam

__all__ = ["OUTSIDE_SAMPLES", "cost_to_go", "training_box", "outside_points", "check_settings", "zubov"]

#: uniform samples of the box simulated after the first stage (:func:`outside_points`)
OUTSIDE_SAMPLES = 8192


PHIS = ("quadratic", "box")


def _phi(x, half_widths, mu, kind: str = "quadratic"):
    """``mu sum_i (x_i / h_i)^2``, divided for ``kind="box"`` by ``1 - max_i (x_i / h_i)^2``
    (floored at 1e-3): a cost that grows without bound towards the box's faces, so that the
    cost to go, and V's level sets, keep away from them."""
    z = (x / half_widths) ** 2
    q = mu * z.sum(-1)
    if kind == "box":
        q = q / (1 - z.max(-1).values).clamp_min(1e-3)
    return q


def cost_to_go(system, ctrl, x0, *, mu: float = 1.0, t_final: float = 20.0, dt: float = 0.01,
               converge_tol: float = 1e-2, phi: str = "quadratic"):
    """``(J, converged)`` for the states ``x0: (B, n)``: ``J = integral_0^T phi(x(t)) dt`` by the
    trapezoidal rule on the RK4 trajectory (``phi = mu sum (x_i / h_i)^2``), and whether the
    trajectory converged (stayed in the system's box and ended within ``converge_tol`` of 0).
    ``J`` of a trajectory that did not converge is meaningless (its label is ``W* = 1``)."""
    traj = simulate(system, ctrl, x0, t_final=t_final, dt=dt, converge_tol=converge_tol)
    _, hi = system.domain.tensors(x0.dtype)
    s = _phi(traj.states, hi, mu, phi)  # (steps + 1, B)
    J = dt * (0.5 * s[0] + s[1:-1].sum(0) + 0.5 * s[-1])
    return J, traj.converged


def training_box(system, fraction: float) -> Box:
    """``fraction`` (at most 1) of the system's box, about the origin."""
    f = min(float(fraction), 1.0)
    return Box(tuple(f * a for a in system.domain.lower), tuple(f * b for b in system.domain.upper))


def outside_points(system, ctrl, gen, n: int = OUTSIDE_SAMPLES, dtype=torch.float64, **settings) -> torch.Tensor:
    """States of ``n`` uniform samples of the system's box whose simulated trajectory does not
    converge (``(K, n_states)``): a set that no sublevel set of a Lyapunov function of this
    controller may reach. ``settings``: :func:`zubov`'s (its simulation's are used, the rest
    ignored), so the states are labelled as the first stage labelled its own."""
    own = {**_defaults(), **settings}
    x = system.domain.sample(n, gen, dtype=dtype)
    _, converged = cost_to_go(system, ctrl, x, mu=own["mu"], t_final=own["sim_time"], dt=own["dt"],
                              converge_tol=own["converge_tol"], phi=own["phi"])
    return x[~converged]


def _defaults() -> dict:
    import inspect
    return {k: p.default for k, p in inspect.signature(zubov).parameters.items() if p.default is not p.empty}


def check_settings(**settings):
    """Raise ``ParameterError`` naming the first of :func:`zubov`'s settings (the given ones over
    its defaults) that is out of range."""
    own = {**_defaults(), **settings}
    rounds, steps, samples, batch = own["rounds"], own["steps"], own["samples"], own["batch"]
    initial_fraction, growth, touch, sim_time, dt = (own[k] for k in ("initial_fraction", "growth", "touch",
                                                                       "sim_time", "dt"))
    phi = own["phi"]
    for k, v in (("rounds", rounds), ("steps", steps), ("samples", samples), ("batch", batch)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ParameterError(f"trainer zubov: {k} must be an integer >= 1, got {v!r}")
    try:
        initial_fraction, growth, touch, sim_time, dt = (float(v) for v in (initial_fraction, growth, touch, sim_time, dt))
    except (TypeError, ValueError):
        raise ParameterError("trainer zubov: initial_fraction, growth, touch, sim_time and dt must be numbers, got "
                             f"{initial_fraction!r}, {growth!r}, {touch!r}, {sim_time!r}, {dt!r}") from None
    ranges = (("initial_fraction", initial_fraction, 0 < initial_fraction <= 1, "in (0, 1]"),
              ("growth", growth, growth >= 1, ">= 1"), ("touch", touch, 0 <= touch < 1, "in [0, 1)"),
              ("sim_time", sim_time, sim_time > 0, "> 0"), ("dt", dt, 0 < dt <= sim_time, "in (0, sim_time]"))
    if phi not in PHIS:
        raise ParameterError(f"trainer zubov: phi must be one of {', '.join(PHIS)}, got {phi!r}")
    for k, v, ok, want in ranges:
        if not ok:
            raise ParameterError(f"trainer zubov: {k} must be {want}, got {v!r}")


def zubov(system, vnet, ctrl, gen, *, rounds: int = 6, steps: int = 300, samples: int = 2048,
          border_samples: int = 1024, batch: int = 512, lr_v: float = 3e-3, lr_u: float = 0.0, mu: float = 1.0,
          decrease_weight: float = 1.0, rate: float = 0.5, initial_fraction: float = 0.25, growth: float = 1.5, touch: float = 0.05,
          sim_time: float = 20.0, dt: float = 0.02, converge_tol: float = 1e-2, phi: str = "quadratic",
          progress=None) -> list[dict]:
    """Fit V (and train the controller) to Zubov's equation on simulated labels, growing the
    training box while the labelled region reaches its border (module docstring).

    Arguments:
        rounds: labelling rounds (each simulates the current controller afresh).
        steps: Adam steps per round on batches of ``batch`` labelled states.
        samples, border_samples: states per round, uniform in the training box and on its border.
        lr_v, lr_u: Adam's learning rates for V and the controller (``lr_u = 0``: keep it).
        mu: the scale of ``phi``; decrease_weight, rate: the decrease term's weight and fraction.
        initial_fraction, growth, touch: the training box's schedule.
        sim_time, dt, converge_tol: the simulation that labels the states.
        phi: ``"quadratic"`` or ``"box"`` (:func:`_phi`: the cost grows without bound towards
            the box's faces).

    Returns one history row per round: the training box's fraction, the converged fraction of its
    samples and of its border, the mean and last loss, and the round's wall time.
    """
    check_settings(rounds=rounds, steps=steps, samples=samples, batch=batch, initial_fraction=initial_fraction,
                   growth=growth, touch=touch, sim_time=sim_time, dt=dt, phi=phi)
    dtype = next(vnet.parameters()).dtype
    _, hi = system.domain.tensors(dtype)
    params = [{"params": [p for p in vnet.parameters() if p.requires_grad], "lr": lr_v}]
    if lr_u > 0:
        params.append({"params": [p for p in ctrl.parameters() if p.requires_grad], "lr": lr_u})
    opt = Adam(params)
    simulation = dict(mu=mu, t_final=sim_time, dt=dt, converge_tol=converge_tol, phi=phi)
    fraction, history = float(initial_fraction), []
    for r in range(rounds):
        t0 = time.perf_counter()
        box = training_box(system, fraction)
        x = torch.cat([box.sample(samples, gen, dtype=dtype), box.boundary_sample(border_samples, gen, dtype=dtype)])
        J, conv = cost_to_go(system, ctrl, x, **simulation)
        target = torch.where(conv, -torch.expm1(-J), torch.ones_like(J))
        losses = []
        for _ in range(steps):
            idx = torch.randint(0, len(x), (min(batch, len(x)),), generator=gen)
            xb, tb, cb = x[idx], target[idx], conv[idx]
            vb, vdot = vnet.value_and_lie(xb, system.f(xb, ctrl(xb)))
            keep = torch.exp(-vb)
            decrease = (cb * keep * torch.relu(vdot + rate * _phi(xb, hi, mu, phi))).mean()
            loss = ((1 - keep - tb) ** 2).mean() + decrease_weight * decrease
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        if not math.isfinite(losses[-1]):
            raise TrainingDiverged(f"the Zubov loss became {losses[-1]} in round {r}; lower trainer.params.lr_v")
        on_border = conv[samples:]
        border_converged = float(on_border.double().mean()) if len(on_border) else 0.0
        history.append({"iteration": r, "loss": sum(losses) / len(losses), "final_loss": losses[-1],
                        "train_box_fraction": fraction, "converged_fraction": float(conv[:samples].double().mean()),
                        "border_converged_fraction": border_converged, "wall_time_s": time.perf_counter() - t0})
        if progress:
            progress(r + 1, f"box {fraction:.2f} converged {history[-1]['converged_fraction']:.2f}")
        if border_converged > touch and fraction < 1:
            fraction = min(1.0, fraction * growth)
    return history

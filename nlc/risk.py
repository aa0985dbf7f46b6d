"""The Lyapunov risk the learner minimises, and the pre-training of V before the loop."""
from __future__ import annotations

import copy

import torch

from .config import ConfigError, RunConfig
from .optim import Adam

__all__ = ["lyapunov_risk", "origin_risk", "origin_states", "pretrain_v"]


def lyapunov_risk(system, vnet, ctrl, x, config: RunConfig, canonical: bool, level: float | None = None,
                  floor=None):
    """The empirical Lyapunov risk on ``x: (N, n)``.

    Reduced (eq. 5, with margin and decay rate): ``mean relu(V' + margin + rate ||x||^2 + decay V)``.
    Canonical (eq. 2): adds ``mean relu(-V) + V(0)^2`` for V not positive definite by construction.
    ``level``: the decrease term counts only the points with ``V <= level`` (``loop.region =
    "sublevel"``); the other terms count every point.
    ``floor``: the function the lower-bound term keeps V above, ``mean relu(lower_bound_rate
    floor(x) - V)`` (``None``: ``||x||^2``; ``--trainer zubov``: its first stage's V, frozen).
    """
    fx = system.f(x, ctrl(x))
    v, vdot = vnet.value_and_lie(x, fx)
    c = config.loss
    decrease = torch.relu(vdot + c.margin + c.margin_rate * (x * x).sum(-1) + c.decay_rate * v)
    if level is not None:
        decrease = decrease * (v.detach() <= level).to(decrease.dtype)
    risk = decrease.mean()
    if c.lower_bound_rate:
        below = (x * x).sum(-1) if floor is None else floor(x)
        risk = risk + torch.relu(c.lower_bound_rate * below - v).mean()
    if canonical:
        v0 = vnet(torch.zeros(1, system.n_states, dtype=x.dtype, device=x.device))
        risk = risk + torch.relu(-v).mean() + (v0 * v0).sum()
    return risk


def origin_states(system, exclude_radius: float, n: int, gen: torch.Generator, dtype=torch.float32):
    """``n`` states of the domain near the origin: uniform directions, radii log-uniform from
    ``exclude_radius / 4`` to a quarter of the domain's smallest half-width around 0 (every
    scale gets the same share, as the ball's volume would give the outermost almost all)."""
    lo = max(exclude_radius / 4, 1e-6)
    return system.domain.radial_sample(n, lo, max(system.domain.inner_radius() / 4, 2 * lo), gen, dtype)


def origin_risk(system, vnet, ctrl, x, config: RunConfig):
    """``mean relu(V' + margin_rate ||x||^2 + decay_rate V) / ||x||^2`` on states ``x`` near the
    origin (:func:`origin_states`): the decrease term of :func:`lyapunov_risk` without the constant
    margin, divided by ``||x||^2`` so that a violation at ``|x| = 0.01`` weighs what one at
    ``|x| = 1`` does. Near 0 it is the condition on V's and the closed loop's linearisations,
    ``x^T (H A + A^T H) x / 2 + ... <= 0``, which the local certificate needs V to meet down to
    its ellipsoid. The decay term takes ``V(x) - V(0)``: a V that is not positive definite by
    construction (its ``V(0)`` only pushed to 0 by the canonical risk) would otherwise have its
    offset divided by ``||x||^2``."""
    fx = system.f(x, ctrl(x))
    v, vdot = vnet.value_and_lie(x, fx)
    v0 = vnet(torch.zeros(1, x.shape[-1], dtype=x.dtype, device=x.device))
    c = config.loss
    r2 = (x * x).sum(-1)
    return (torch.relu(vdot + c.margin_rate * r2 + c.decay_rate * (v - v0)) / r2).mean()


def pretrain_v(system, vnet, ctrl, config: RunConfig, gen: torch.Generator) -> float:
    """Fit V by MSE to a quadratic before the loop (Wei et al. 2023 fit 0.1 ||x||^2).

    ``pretrain_target="lqr"``: ``x^T P x`` with ``P`` the Lyapunov matrix of the closed
    loop linearised at the origin (``A^T P + P A = -I``, ``nlc.lqr.lyapunov_matrix``);
    ``"cost_to_go"``: the linearised closed loop's quadratic cost to go with unit weights,
    ``A^T P + P A = -(I + K^T K)`` with ``K = -du/dx`` at 0 (for an LQR gain with ``Q = R = I``
    that is the Riccati solution); each scaled to ``max = 1`` on the box corners; ``"norm"``:
    ``0.1 ||x||^2``. Returns the final MSE.
    """
    dtype = next(vnet.parameters()).dtype
    P = pretrain_matrix(system, ctrl, config.loop.pretrain_target)
    P = torch.tensor(P, dtype=dtype)
    if config.loop.pretrain_target.startswith("field:"):
        from .fields import field
        if system.n_states != 2:
            raise ConfigError(f"pretrain_target {config.loop.pretrain_target} needs 2 states, the system has {system.n_states}")
        target = field(config.loop.pretrain_target.split(":", 1)[1])
    else:
        target = lambda x: ((x @ P) * x).sum(-1)
    opt = Adam(vnet.parameters(), lr=config.loop.lr_v if not config.loop.pretrain_target.startswith("field:") else 5e-3)
    err = float("nan")
    for _ in range(config.loop.pretrain_steps):
        x = system.domain.sample(config.loop.batch_size, gen, dtype=dtype)
        loss = ((vnet(x) - target(x)) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        err = float(loss.detach())
    return err


def pretrain_matrix(system, ctrl, target: str):
    """The ``P`` of the pre-training's quadratic ``x^T P x`` for ``target`` (``"lqr"``,
    ``"cost_to_go"``, anything else: ``0.1 I``), scaled so that ``max = 1`` on the box's corners;
    where the linearised closed loop is not Hurwitz (an untrained controller, as the card's), the
    identity scaled the same way (``I / |corner|^2``: 0.5 I on the card's square), as it has
    been since the pre-training's first version."""
    import numpy as np
    from .lqr import lyapunov_matrix

    n = system.n_states
    if target not in ("lqr", "cost_to_go"):
        return 0.1 * np.eye(n)
    c64 = copy.deepcopy(ctrl).double()
    A = system.linearize_closed_loop(c64)
    Q = np.eye(n)
    if target == "cost_to_go":
        x0 = torch.zeros(n, dtype=torch.float64)
        K = -torch.autograd.functional.jacobian(lambda z: c64(z[None])[0], x0).numpy().reshape(-1, n)
        Q = Q + K.T @ K
    try:
        P = lyapunov_matrix(A, Q)
    except Exception:  # the linearised closed loop is not Hurwitz: fall back to the norm
        P = 0.1 * np.eye(n)
    corner = np.array(system.domain.upper)
    return P / max(float(corner @ P @ corner), 1e-12)

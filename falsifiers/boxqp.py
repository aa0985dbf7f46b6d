"""A sound upper bound of a linear plus quadratic function on a box (the Lagrangian bound).

For ``g(t) = a . t + t^T M t`` on the box ``|t_j| <= 1`` (a batch of them: ``a`` is ``(B, n)``,
``M`` is ``(B, n, n)``), any multipliers ``lambda >= 0``, any lower-triangular ``L`` and any
vector ``w`` give, with ``Ms`` the symmetric part of ``M``,

    ``Ms = diag(lambda) - L L^T - E``  and  ``a = 2 L w + r``   (the definitions of ``E`` and ``r``)

    ``g(t) = sum_j lambda_j t_j^2 - |L^T t|^2 - t^T E t + 2 w . (L^T t) + r . t``
    ``     <= sum_j lambda_j + |w|^2 + sum_j |r_j| + sum_jk |E_jk|``

since ``t_j^2 <= 1``, ``2 w . u - |u|^2 <= |w|^2`` for every ``u``, and ``|t_j| <= 1``. The
inequality holds whatever ``lambda``, ``L`` and ``w`` are, so they are computed in plain
floating point: ``lambda`` by a few damped Newton steps on the Lagrangian dual
``sum lambda + a^T (diag(lambda) - Ms)^{-1} a / 4`` (convex; its minimum is the bound of the
semidefinite relaxation with diagonal multipliers, exact for ``n = 1``), ``L`` the Cholesky
factor of ``diag(lambda) - Ms`` and ``w = L^{-1} a / 2``, so that ``E`` and ``r`` are rounding
noise. Only the last line is evaluated with outward rounding: ``r`` and ``E`` are computed and
their rounding errors bounded by ``(2n + 10) eps`` of the magnitudes they are computed from, and
every term is non-negative, so the sum is rounded up by scaling. Where the Cholesky factor
fails (``diag(lambda) - Ms`` not positive definite in floating point) the bound is ``inf``.

``falsifiers.affine.dot`` uses it for ``grad V . F``: the state's slopes and the products'
quadratic form together, where bounding the two apart (``|a| . h`` plus the form's own range)
counts the quadratic form's extreme at a corner where the linear part is at its other end.
"""
from __future__ import annotations

import math

import torch

from .interval import _EPS, _TINY

__all__ = ["box_qp_max", "lagrangian_bound"]


def _factor(S):
    """``(L, ok)``: the Cholesky factor of each ``S``, the identity where ``S`` is not positive
    definite in floating point (``ok`` false there), so that later solves stay finite."""
    L, info = torch.linalg.cholesky_ex(S)
    ok = info == 0
    eye = torch.eye(S.shape[-1], dtype=S.dtype, device=S.device).expand_as(S)
    return torch.where(ok[:, None, None], L, eye), ok


def _dual(lam, a, Ms):
    """``(Phi, y, ok)`` of the dual at ``lam``: ``Phi = sum lam + a^T S^{-1} a / 4`` with
    ``S = diag(lam) - Ms``, ``y = S^{-1} a / 2``, ``ok`` where ``S`` is positive definite."""
    L, ok = _factor(torch.diag_embed(lam) - Ms)
    z = torch.linalg.solve_triangular(L, a.unsqueeze(-1), upper=False)
    y = 0.5 * torch.linalg.solve_triangular(L.transpose(-1, -2), z, upper=True).squeeze(-1)
    phi = lam.sum(-1) + 0.25 * (z * z).sum((-1, -2))
    phi = torch.where(ok & torch.isfinite(phi), phi, torch.full_like(phi, math.inf))
    return phi, y, ok


def _descend(lam, phi, y, cand, a, Ms, mask):
    """``(lam, phi, y, better)`` with ``cand`` taken where ``mask`` holds and it lowers ``Phi``."""
    c_phi, c_y, c_ok = _dual(cand, a, Ms)
    better = mask & c_ok & (c_phi < phi)
    return (torch.where(better.unsqueeze(-1), cand, lam), torch.where(better, c_phi, phi),
            torch.where(better.unsqueeze(-1), c_y, y), better)


def _multipliers(a, Ms, iters: int):
    """Multipliers ``lambda > 0`` near the dual's minimum (floating point; any are sound): damped
    Newton steps in ``u = log lambda``. ``Phi``'s gradient in ``lambda`` is ``1 - y_j^2`` and its
    Hessian ``H = 2 diag(y) S^{-1} diag(y)``; in ``u`` the gradient is ``g = lambda (1 - y^2)``
    and the step solves ``(diag(lambda) H diag(lambda) + diag(|g|)) p = -g`` (positive definite),
    halved where it leaves the domain or does not descend."""
    n = a.shape[-1]
    top = torch.linalg.eigvalsh(Ms)[..., -1].clamp(min=0.0)
    scale = a.abs().sum(-1) + Ms.abs().sum((-1, -2)) + _TINY
    delta = a.norm(dim=-1) / (2 * math.sqrt(n)) + 1e-9 * scale
    lam = (top + delta).unsqueeze(-1).expand(-1, n).clone()
    phi, y, ok = _dual(lam, a, Ms)
    eye = torch.eye(n, dtype=a.dtype, device=a.device)
    for _ in range(iters):
        S = torch.diag_embed(lam) - Ms
        Sinv = torch.linalg.inv_ex(S)[0]
        g = lam * (1.0 - y * y)
        H = 2.0 * (lam * y).unsqueeze(-1) * Sinv * (lam * y).unsqueeze(-2) + torch.diag_embed(g.abs())
        H = H + (1e-12 * H.diagonal(dim1=-2, dim2=-1).abs().amax(-1) + 1e-300)[:, None, None] * eye
        step = -torch.linalg.solve_ex(H, g.unsqueeze(-1))[0].squeeze(-1)
        step = torch.where(torch.isfinite(step), step.clamp(-4.0, 4.0), torch.zeros_like(step))
        # the step in lambda itself, projected on lambda >= 0 (its Hessian's inverse is
        # diag(1/y) S diag(1/y) / 2), reaches a multiplier of 0, which steps in u only approach
        ys = torch.where(y >= 0, y.clamp(min=1e-150), y.clamp(max=-1e-150))
        flat = (lam - 0.5 * (S @ ((1.0 - y * y) / ys).unsqueeze(-1)).squeeze(-1) / ys).clamp(min=0.0)
        flat = torch.where(torch.isfinite(flat), flat, lam)
        lam, phi, y, took = _descend(lam, phi, y, flat, a, Ms, torch.ones_like(phi, dtype=torch.bool))
        alpha = torch.where(took, torch.zeros_like(phi), torch.ones_like(phi))
        for _ in range(6):
            cand = lam * torch.exp(alpha.unsqueeze(-1) * step)
            lam, phi, y, better = _descend(lam, phi, y, cand, a, Ms, alpha > 0)
            alpha = torch.where(better, torch.zeros_like(alpha), 0.5 * alpha)
            if not bool((alpha > 0).any()):
                break
    return lam


def box_qp_max(a: torch.Tensor, M: torch.Tensor, iters: int = 6) -> torch.Tensor:
    """``(B,)`` upper bounds of ``max a . t + t^T M t`` over ``|t_j| <= 1``, for float64 ``a``
    ``(B, n)`` and ``M`` ``(B, n, n)`` taken as exact (see the module docstring); ``inf`` where
    no bound was found. Rounded up: never below the true maximum."""
    a, M = a.to(torch.float64), M.to(torch.float64)
    finite = torch.isfinite(a).all(-1) & torch.isfinite(M).all(-1).all(-1)
    a = torch.where(finite[:, None], a, torch.zeros_like(a))
    M = torch.where(finite[:, None, None], M, torch.zeros_like(M))
    Ms = 0.5 * (M + M.transpose(-1, -2))
    lam = _multipliers(a, Ms, iters)
    L, ok = _factor(torch.diag_embed(lam) - Ms)
    ok = ok & finite & torch.isfinite(L).all(-1).all(-1)
    w = torch.linalg.solve_triangular(L, 0.5 * a.unsqueeze(-1), upper=False).squeeze(-1)
    w = torch.where(torch.isfinite(w), w, torch.zeros_like(w))
    total = lagrangian_bound(a, M, lam, L, w)
    return torch.where(ok, total, torch.full_like(total, math.inf))


def lagrangian_bound(a, M, lam, L, w) -> torch.Tensor:
    """``(B,)`` the module docstring's bound ``sum lambda+ + |w|^2 + sum |r| + sum |E|`` of
    ``max a . t + t^T M t`` over ``|t_j| <= 1``, rounded up, for any ``lam`` ``(B, n)``, ``L``
    ``(B, n, n)`` and ``w`` ``(B, n)`` (a negative multiplier counts as 0 in the first sum, as
    ``lambda_j t_j^2 <= 0`` then; ``L`` need not be triangular): sound whatever they are, tight
    where ``L L^T = diag(lambda) - Ms`` and ``2 L w = a``. ``inf`` where anything is not finite."""
    n = a.shape[-1]
    Ms = 0.5 * (M + M.transpose(-1, -2))
    ms_err = 2 * _EPS * Ms.abs()  # the symmetrisation's rounding: one sum, halved exactly
    # r = a - 2 L w and E = diag(lambda) - Ms - L L^T, with their rounding bounded
    r = a - 2.0 * (L @ w.unsqueeze(-1)).squeeze(-1)
    r_mag = a.abs() + 2.0 * (L.abs() @ w.abs().unsqueeze(-1)).squeeze(-1)
    E = torch.diag_embed(lam) - Ms - L @ L.transpose(-1, -2)
    e_mag = torch.diag_embed(lam.abs()) + Ms.abs() + L.abs() @ L.abs().transpose(-1, -2)
    k = 2 * n + 10
    total = (lam.clamp(min=0.0).sum(-1) + (w * w).sum(-1) + r.abs().sum(-1) + E.abs().sum((-1, -2))
             + k * _EPS * (r_mag.sum(-1) + e_mag.sum((-1, -2))) + ms_err.sum((-1, -2)))
    # every term is >= 0: scaling up by the rounding of these sums (at most n^2 + 4n terms) rounds up
    total = total * (1 + (n * n + 4 * n + 16) * _EPS) + _TINY
    return torch.where(torch.isfinite(total), total, torch.full_like(total, math.inf))

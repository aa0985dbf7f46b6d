"""A lower bound of a sum of squares of linear models over a box, by weak duality.

``V = sum_i z_i^2`` with ``z = c + B u``, ``u`` in ``[-1, 1]^p`` (the state's slopes scaled by
their half-widths, the symbols of half-width 1 and one axis per remainder ``e_i``): for every
``u`` and every vector ``y``, ``|z|^2 >= 2 y . z - |y|^2`` (``|z - y|^2 >= 0``), and
``min_u 2 y . z = 2 (y . c - |B^T y|_1)``. Scaling ``y`` by the best ``t >= 0`` gives

    ``min_u |z|^2 >= max(0, y . c - |B^T y|_1)^2 / |y|^2``   for every ``y != 0``,

which is exact at ``y = z(u*)`` for the minimiser ``u*`` (a convex problem: no duality gap).
``y = c`` gives the linearisation's bound ``|c|^2 - 2 |B^T c|_1`` or better (``(C - S)^2 / C``
against ``C - 2 S``). Near the minimum of ``V = |Psi|^2`` the linearisation drops ``|B u|^2``,
which is what keeps ``V`` above its level on a box there; ``y`` from a few projected-gradient
steps on ``|z(u)|^2`` keeps it. Soundness does not depend on the steps (any ``y`` gives a
bound): only the final expression is evaluated with outward rounding.
"""
from __future__ import annotations

import torch

from .interval import _EPS, _TINY, _down, _up

__all__ = ["sum_squares_lower", "dual_bound"]


def sum_squares_lower(c: torch.Tensor, b: torch.Tensor, e: torch.Tensor, steps: int = 12) -> torch.Tensor:
    """A sound lower bound of ``min |c + B u + diag(e) w|^2`` over ``u, w`` in ``[-1, 1]``.

    Arguments:
        c: ``(*, k)`` centres. b: ``(*, k, p)`` slopes times their half-widths (``a_ij h_j``).
        e: ``(*, k)`` remainder radii (``>= 0``).
        steps: projected-gradient steps that choose ``y`` (0: ``y = c``).

    Returns ``(*,)``: a float64 lower bound, ``0`` where nothing better is proved, ``-inf``
    where an input is not finite.
    """
    c, b, e = c.double(), b.double(), e.double()
    with torch.no_grad():
        return dual_bound(c, b, e, _minimiser_residual(c, b, e, steps))


def dual_bound(c: torch.Tensor, b: torch.Tensor, e: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``max(0, y . c - |B^T y|_1 - |y| . e)^2 / |y|^2`` rounded down: a lower bound of
    ``min |c + B u + diag(e) w|^2`` for any ``y`` (``(*, k)``; module docstring), ``0`` for
    ``y = 0``, ``-inf`` where an input is not finite."""
    k, p = b.shape[-2], b.shape[-1]
    # s = y . c - |B^T y|_1 - |y| . e: each term's float error is below (k + p + 4) eps of the
    # magnitudes it is computed from (sums of k or p terms, a product, two subtractions), and
    # b's own rounding where a caller formed it as a product (a_ij h_j, one eps) is inside the
    # factor 2 of that budget
    yc = (y * c).sum(-1)
    lin = (y.unsqueeze(-1) * b).sum(-2).abs().sum(-1)
    rem = (y.abs() * e).sum(-1)
    mags = (y * c).abs().sum(-1) + (y.abs().unsqueeze(-1) * b.abs()).sum((-2, -1)) + rem
    s = _down(yc - lin - rem - (mags * (2 * (k + p + 4) * _EPS) + _TINY))
    yy = _up((y * y).sum(-1) * (1 + (k + 2) * _EPS) + _TINY)
    # (a sum of squares is >= 0: the clamp after rounding down is sound)
    out = torch.clamp(_down(_down(torch.square(torch.clamp(s, min=0.0))) / yy), min=0.0)
    finite = (torch.isfinite(c).all(-1) & torch.isfinite(b).all(-1).all(-1) & torch.isfinite(e).all(-1)
              & torch.isfinite(y).all(-1) & torch.isfinite(out))
    return torch.where(finite, out, torch.full_like(out, -torch.inf))


def _minimiser_residual(c, b, e, steps: int) -> torch.Tensor:
    """``z(u)`` at an approximate minimiser of ``|z(u)|^2`` over the box (projected gradient with
    the step ``1 / |[B, diag e]|_F^2``, a bound of the gradient's Lipschitz constant), started at
    the centre; float arithmetic, no soundness rests on it."""
    u = torch.zeros(b.shape[:-2] + b.shape[-1:], dtype=c.dtype, device=c.device)
    w = torch.zeros_like(c)
    step = 1.0 / ((b * b).sum((-2, -1)) + (e * e).sum(-1) + _TINY)
    z = c
    for _ in range(steps):
        gu = (z.unsqueeze(-1) * b).sum(-2)
        gw = z * e
        u = torch.clamp(u - step.unsqueeze(-1) * gu, -1.0, 1.0)
        w = torch.clamp(w - step.unsqueeze(-1) * gw, -1.0, 1.0)
        z = c + (b @ u.unsqueeze(-1)).squeeze(-1) + e * w
    return torch.where(torch.isfinite(z), z, c)

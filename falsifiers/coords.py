"""Linear coordinates for branch and bound: ``x = T z``, boxes in ``z``.

A sublevel set of an ill-conditioned quadratic-like V is a thin, tilted ellipsoid: covering it
with boxes aligned to the state axes takes boxes as narrow as its thinnest axis everywhere along
it (an LQR cart-pole's, 4-D: millions). In ``z = L^T x`` with ``x^T P x = |z|^2`` it is nearly a
ball, and a few thousand boxes cover it. :class:`Coordinates` gives what the verifier needs:

- ``z_box()``: a box of ``z`` that provably covers ``{z : T z in domain}`` (the float inverse of
  ``T`` is not exact: the box is widened by a rigorous bound of its error, from
  ``||I - M T||`` computed in interval arithmetic);
- ``x_affine(lo, hi)``: the state on z-boxes as first-order models (``falsifiers.affine``),
  exact slopes ``T`` with the rounding of ``T z0`` in the remainder;
- ``x_hull(lo, hi)``: an interval enclosure of the state on z-boxes (for the interval forms
  and for the region tests: a box wholly outside the domain or inside the excluded ball).
"""
from __future__ import annotations

import numpy as np
import torch

from nlc_registry import ParameterError
from .affine import Affine
from .interval import Interval, linear_along

__all__ = ["Coordinates"]


class Coordinates:
    """``x = T z`` for a non-singular ``T`` (``(n, n)``), over the box ``domain`` of ``x``."""

    def __init__(self, T, domain):
        T = np.asarray(T, dtype=np.float64)
        n = domain.dim
        if T.shape != (n, n) or not np.isfinite(T).all():
            raise ParameterError(f"coordinates T must be a finite ({n}, {n}) matrix, got shape {T.shape}")
        try:
            M = np.linalg.inv(T)
        except np.linalg.LinAlgError:
            raise ParameterError("coordinates T must be non-singular") from None
        self.T, self.M = T, M
        self.domain = domain
        # delta >= ||I - M T||_inf, in interval arithmetic
        Mi, Ti = Interval.point(torch.tensor(M)), Interval.point(torch.tensor(T))
        MT = (Mi.unsqueeze(-1) * Ti.unsqueeze(0)).sum(1)  # (M T)_ij = sum_k M_ik T_kj
        R = Interval.point(torch.eye(n, dtype=torch.float64)) - MT
        delta = float(R.mag().sum(-1).max()) * (1 + 4 * n * np.finfo(float).eps)
        if not delta < 0.5:
            raise ParameterError(f"coordinates T is too ill-conditioned to invert soundly (||I - M T|| = {delta:.3g})")
        lo_d, hi_d = domain.tensors(torch.float64)
        z = linear_along(Interval(lo_d, hi_d), M)  # M x over the domain
        x_max = float(torch.maximum(lo_d.abs(), hi_d.abs()).max())
        m_norm = float(np.abs(M).sum(-1).max())
        margin = delta * m_norm / (1 - delta) * x_max * (1 + 1e-9) + 1e-300
        self._z_lo, self._z_hi = z.lo - margin, z.hi + margin

    @classmethod
    def whitening(cls, P, domain) -> "Coordinates":
        """``z = L^T x`` with ``P = L L^T`` (so ``x^T P x = |z|^2``): ``T = L^{-T}``."""
        P = np.asarray(P, dtype=np.float64)
        L = np.linalg.cholesky(0.5 * (P + P.T))
        return cls(np.linalg.inv(L.T), domain)

    def z_box(self):
        return self._z_lo.clone(), self._z_hi.clone()

    def x_affine(self, lo, hi) -> Affine:
        return Affine.variables(lo, hi).linear_along(self.T)

    def x_hull(self, lo, hi) -> Interval:
        return linear_along(Interval(lo, hi), self.T)

    def points(self, z: torch.Tensor) -> torch.Tensor:
        """``T z`` in float64 (points, not enclosures: what a counterexample is evaluated at)."""
        return z @ torch.as_tensor(self.T, device=z.device).T

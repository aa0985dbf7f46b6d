"""Analytic scalar fields on (-1, 1)^2 for the function-fitting experiment (paper Sec. 4.2, Fig. 3).

The paper's fields were images that are not public; these are defined in closed form.

- ``a_single_pole``: ``(x1 + x2^2 / 2)^2 + x2^2 / 2`` — one critical point (the origin), proper.
- ``b_three_minima``: ``x1^2 + sin^2(pi x1) + x2^2`` — Fig. 1's candidate along x1: minima at
  ``(0, 0)`` and ``(+-Q, 0)``, saddles at ``(+-P, 0)``.
- ``c_nine_minima``: ``x1^2 + x2^2 + sin^2(pi x1) + sin^2(pi x2)`` — minima at ``{0, +-Q}^2``.
- ``d_ring``: ``r^2 (1 + 3 sin^2(2 pi r))`` — a ring of minima at ``r = 1/2`` around the origin.

Each is ``(*, 2) -> (*,)``, zero only at the origin.
"""
from __future__ import annotations

import math

import torch

__all__ = ["FIELDS", "field"]


def _a(x):
    x1, x2 = x[..., 0], x[..., 1]
    return (x1 + 0.5 * x2 * x2) ** 2 + 0.5 * x2 * x2


def _b(x):
    x1, x2 = x[..., 0], x[..., 1]
    return x1 * x1 + torch.sin(math.pi * x1) ** 2 + x2 * x2


def _c(x):
    x1, x2 = x[..., 0], x[..., 1]
    return x1 * x1 + x2 * x2 + torch.sin(math.pi * x1) ** 2 + torch.sin(math.pi * x2) ** 2


def _d(x):
    r2 = (x * x).sum(-1)
    r = torch.sqrt(r2 + 1e-300)
    return r2 * (1 + 3 * torch.sin(2 * math.pi * r) ** 2)


FIELDS = {"a_single_pole": _a, "b_three_minima": _b, "c_nine_minima": _c, "d_ring": _d}


def field(name: str):
    from nlc_registry import UnknownNameError
    import difflib
    if name not in FIELDS:
        close = difflib.get_close_matches(name, list(FIELDS), n=1)
        raise UnknownNameError(f"unknown field {name!r}." + (f" Did you mean {close[0]!r}?" if close else "")
                               + f" Fields: {', '.join(FIELDS)}")
    return FIELDS[name]

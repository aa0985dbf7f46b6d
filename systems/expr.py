"""A small namespace of elementary operations that symbolic dynamics are written against.

A system writes its dynamics once, as ``f_symbolic(x, u, ops)``, where ``x`` and ``u`` are lists
of scalars and ``ops`` is one of the namespaces here (or the interval / jet namespaces in
``falsifiers.interval``). Scalars support ``+ - *``, unary ``-`` and division by a number; every
other operation goes through ``ops``:

    ``sin cos exp tanh abs sqrt square reciprocal``, ``where(lt(a, b), p, q)``, ``clamp(a, lo, hi)``,
    ``stack(list) -> vector``, ``unstack(vector) -> list``, ``linear(vector, W, b) -> vector``,
    ``cat(list of vectors)``, ``take(vector, indices)``, ``sum(vector) -> scalar``.

V networks and controllers use the vector operations (``linear`` with constant weight matrices),
so one formula serves torch, sympy, dReal and interval arithmetic alike.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch

__all__ = ["TorchOps", "ObjectOps", "sympy_ops", "TORCH"]


class TorchOps:
    """The namespace over torch tensors: scalars are tensors of shape ``(*,)``, vectors ``(*, k)``."""

    name = "torch"

    sin = staticmethod(torch.sin)
    cos = staticmethod(torch.cos)
    exp = staticmethod(torch.exp)
    tanh = staticmethod(torch.tanh)
    abs = staticmethod(torch.abs)
    sqrt = staticmethod(torch.sqrt)
    reciprocal = staticmethod(torch.reciprocal)

    @staticmethod
    def square(a):
        return a * a

    @staticmethod
    def lt(a, b):
        return torch.as_tensor(a) < torch.as_tensor(b)

    @staticmethod
    def where(cond, a, b):
        return torch.where(cond, torch.as_tensor(a), torch.as_tensor(b))

    @staticmethod
    def clamp(a, lo, hi):
        return torch.clamp(a, lo, hi)

    @staticmethod
    def stack(items: Sequence[Any]):
        ref = next((t for t in items if isinstance(t, torch.Tensor)), None)
        if ref is None:
            return torch.tensor(list(items), dtype=torch.float64)
        items = [t if isinstance(t, torch.Tensor) else torch.full_like(ref, float(t)) for t in items]
        items = torch.broadcast_tensors(*items)
        return torch.stack(items, dim=-1)

    @staticmethod
    def unstack(v):
        return list(torch.unbind(v, dim=-1))

    @staticmethod
    def linear(v, weight, bias=None):
        w = torch.as_tensor(weight, dtype=v.dtype, device=v.device)
        out = v @ w.T
        if bias is not None:
            out = out + torch.as_tensor(bias, dtype=v.dtype, device=v.device)
        return out

    @staticmethod
    def cat(vectors):
        return torch.cat(list(vectors), dim=-1)

    @staticmethod
    def take(v, indices):
        return v[..., list(indices)]

    @staticmethod
    def sum(v):
        return v.sum(dim=-1)


TORCH = TorchOps()


class ObjectOps:
    """A namespace over scalar expression objects (sympy, dReal): vectors are numpy object arrays.

    Arguments:
        name: a label (``"sympy"``, ``"dreal"``).
        fns: a mapping with ``sin cos exp tanh abs sqrt`` and ``ite(cond, a, b)``.
    """

    def __init__(self, name: str, fns: dict):
        self.name = name
        self._f = fns
        for key in ("sin", "cos", "exp", "tanh", "abs", "sqrt"):
            setattr(self, key, self._lift(fns[key]))

    def _lift(self, fn):
        def apply(a):
            if isinstance(a, np.ndarray):
                return np.array([fn(e) for e in a], dtype=object)
            return fn(a)

        return apply

    @staticmethod
    def square(a):
        return a * a

    @staticmethod
    def reciprocal(a):
        return 1 / a

    @staticmethod
    def lt(a, b):
        return a < b

    def where(self, cond, a, b):
        return self._f["ite"](cond, a, b)

    def clamp(self, a, lo, hi):
        if isinstance(a, np.ndarray):
            return np.array([self.clamp(e, lo, hi) for e in a], dtype=object)
        return self.where(self.lt(a, lo), lo, self.where(self.lt(hi, a), hi, a))

    @staticmethod
    def stack(items):
        return np.array(list(items), dtype=object)

    @staticmethod
    def unstack(v):
        return list(v)

    @staticmethod
    def linear(v, weight, bias=None):
        w = np.asarray(weight, dtype=float)
        out = np.array([sum(float(w[j, k]) * v[k] for k in range(w.shape[1]) if w[j, k] != 0.0)
                        for j in range(w.shape[0])], dtype=object)
        if bias is not None:
            out = out + np.asarray(bias, dtype=float)
        return out

    @staticmethod
    def cat(vectors):
        return np.concatenate([np.asarray(v, dtype=object) for v in vectors])

    @staticmethod
    def take(v, indices):
        return np.array([v[i] for i in indices], dtype=object)

    @staticmethod
    def sum(v):
        total = 0
        for e in v:
            total = total + e
        return total


def sympy_ops() -> ObjectOps:
    """The namespace that builds sympy expressions (always available)."""
    import sympy

    return ObjectOps("sympy", {
        "sin": sympy.sin, "cos": sympy.cos, "exp": sympy.exp, "tanh": sympy.tanh,
        "abs": sympy.Abs, "sqrt": sympy.sqrt,
        "ite": lambda c, a, b: sympy.Piecewise((a, c), (b, True)),
    })


PI = math.pi

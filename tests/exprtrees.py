"""Random expression trees over every operation of ``systems.expr`` (a test helper, not a test module).

A tree is a nested tuple; :func:`evaluate` computes it in any namespace, so one tree gives the
torch value, the interval, affine, jet and exact enclosures, the sympy and the dReal
expression of the same function. Every tree is a continuous function of the state (a
``where`` is a minimum, a maximum or a declared C^1 switch), defined on all of R^n (``sqrt``
and ``reciprocal`` take arguments bounded away from 0) and of moderate size on boxes within
``[-2, 2]^n``, so its torch value is accurate to far better than the tests' tolerance.

Vector nodes: ``("x",)`` the argument itself, ``("take", v, idx)``, ``("stack", [s, ...])``,
``("cat", [v, v])``, ``("linear", v, W, b)``, ``("track", v)``, ``("vunary", name, v)``,
``("vmul", v, w)``. Scalar nodes: ``("sum", v)``, ``("pick", v, i)`` (through ``unstack``),
``("unary", name, s)``, ``("add"|"sub"|"mul", s, t)``, ``("neg", s)``, ``("scale", s, c)``,
``("shift", s, c)``, ``("div", s, c)``, ``("min"|"max", s, t)`` (``where(lt(...))``),
``("c1", s)`` (``where(lt(s, 0), 0 s, s^2, c1=True)``), ``("clamp", s, lo, hi)`` and
``("centred", tree, v)``: ``ops.centred(fn, v)`` with ``fn`` the scalar ``tree`` of the vector
``v`` (its own ``("x",)`` is ``v``, of ``len(v)`` entries).
"""
from __future__ import annotations

import numpy as np

UNARY = ("sin", "cos", "exp", "tanh", "softplus", "abs", "square", "sqrt", "reciprocal")
OPS = ("take", "stack", "cat", "linear", "track", "vunary", "vmul", "sum", "pick", "unary", "add", "sub",
       "mul", "neg", "scale", "shift", "div", "min", "max", "c1", "clamp", "centred")


def _unary(name, a, ops):
    # sqrt and reciprocal of arguments >= 0.5: defined and smooth wherever the tree is
    if name == "sqrt":
        return ops.sqrt(ops.square(a) + 0.5)
    if name == "reciprocal":
        return ops.reciprocal(ops.square(a) + 0.5)
    if name == "exp":
        return ops.exp(a * 0.5)
    return getattr(ops, name)(a)


def evaluate(tree, x, ops):
    """The value of ``tree`` at the vector ``x`` in the namespace ``ops``."""
    op = tree[0]
    ev = lambda t: evaluate(t, x, ops)
    if op == "x":
        return x
    if op == "take":
        return ops.take(ev(tree[1]), tree[2])
    if op == "stack":
        return ops.stack([ev(t) for t in tree[1]])
    if op == "cat":
        return ops.cat([ev(t) for t in tree[1]])
    if op == "linear":
        return ops.linear(ev(tree[1]), tree[2], tree[3])
    if op == "track":
        return ops.track(ev(tree[1]))
    if op == "vunary":
        return _unary(tree[1], ev(tree[2]), ops)
    if op == "vmul":
        return ev(tree[1]) * ev(tree[2])
    if op == "sum":
        return ops.sum(ev(tree[1]))
    if op == "pick":
        return ops.unstack(ev(tree[1]))[tree[2]]
    if op == "unary":
        return _unary(tree[1], ev(tree[2]), ops)
    if op == "add":
        return ev(tree[1]) + ev(tree[2])
    if op == "sub":
        return ev(tree[1]) - ev(tree[2])
    if op == "mul":
        return ev(tree[1]) * ev(tree[2])
    if op == "neg":
        return -ev(tree[1])
    if op == "scale":
        return tree[2] * ev(tree[1]) if tree[3] else ev(tree[1]) * tree[2]
    if op == "shift":
        return tree[2] + ev(tree[1]) if tree[3] else ev(tree[1]) - tree[2]
    if op == "div":
        return ev(tree[1]) / tree[2]
    if op in ("min", "max"):
        a, b = ev(tree[1]), ev(tree[2])
        return ops.where(ops.lt(a, b), a, b) if op == "min" else ops.where(ops.lt(a, b), b, a)
    if op == "c1":
        a = ev(tree[1])
        return ops.where(ops.lt(a, 0.0), 0.0 * a, ops.square(a), c1=True)
    if op == "clamp":
        return ops.clamp(ev(tree[1]), tree[2], tree[3])
    if op == "centred":
        sub = tree[1]
        return ops.centred(lambda v, o: evaluate(sub, v, o), ev(tree[2]))
    raise ValueError(f"unknown node {op!r}")


class Trees:
    """A seeded generator of trees: :meth:`scalar` over a state of ``n`` entries."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def _pick(self, items):
        return items[int(self.rng.integers(len(items)))]

    def vector(self, n: int, depth: int):
        """A vector node over the argument of ``n`` entries, and its length."""
        r = self.rng
        if depth <= 0:
            return ("x",), n
        kind = self._pick(("x", "take", "take", "stack", "cat", "linear", "linear", "track", "vunary", "vmul"))
        if kind == "x":
            return ("x",), n
        if kind == "take":
            v, k = self.vector(n, depth - 1)
            idx = [int(i) for i in r.integers(0, k, size=int(r.integers(1, k + 1)))]
            return ("take", v, idx), len(idx)
        if kind == "stack":
            m = int(r.integers(1, 4))
            return ("stack", [self.scalar(n, depth - 1) for _ in range(m)]), m
        if kind == "cat":
            (a, ka), (b, kb) = self.vector(n, depth - 1), self.vector(n, depth - 1)
            return ("cat", [a, b]), ka + kb
        if kind == "linear":
            v, k = self.vector(n, depth - 1)
            m = int(r.integers(1, 4))
            W = r.normal(size=(m, k)) * (r.random(size=(m, k)) < 0.8)  # some exact zeros
            b = r.normal(size=m) if r.random() < 0.7 else None
            return ("linear", v, W, b), m
        if kind == "track":
            v, k = self.vector(n, depth - 1)
            return ("track", v), k
        if kind == "vunary":
            v, k = self.vector(n, depth - 1)
            return ("vunary", self._pick(UNARY), v), k
        v, k = self.vector(n, depth - 1)
        return ("vmul", v, v), k

    def scalar(self, n: int, depth: int):
        r = self.rng
        if depth <= 0:
            v, k = self.vector(n, 0)
            return ("pick", v, int(r.integers(k))) if r.random() < 0.6 else ("sum", v)
        kind = self._pick(("sum", "pick", "unary", "unary", "add", "sub", "mul", "neg", "scale", "shift", "div",
                           "min", "max", "c1", "clamp", "centred", "centred"))
        s = lambda: self.scalar(n, depth - 1)
        if kind in ("sum", "pick"):
            v, k = self.vector(n, depth - 1)
            return ("sum", v) if kind == "sum" else ("pick", v, int(r.integers(k)))
        if kind == "unary":
            return ("unary", self._pick(UNARY), s())
        if kind in ("add", "sub", "mul", "min", "max"):
            return (kind, s(), s())
        if kind in ("neg", "c1"):
            return (kind, s())
        if kind in ("scale", "shift"):
            return (kind, s(), float(r.uniform(-1.5, 1.5)), bool(r.random() < 0.5))
        if kind == "div":
            return ("div", s(), float(self._pick((2.0, -3.0, 0.7, 10.0))))
        if kind == "clamp":
            lo = float(r.uniform(-1.0, 0.5))
            return ("clamp", s(), lo, lo + float(r.uniform(0.1, 1.5)))
        # centred on a sub-vector (or the whole vector): fn's argument has that vector's length
        v, k = self.vector(n, depth - 1)
        if r.random() < 0.6:
            idx = [int(i) for i in r.integers(0, k, size=int(r.integers(1, k + 1)))]
            v, k = ("take", v, idx), len(idx)
        return ("centred", self.scalar(k, depth - 1), v)


def uses(tree, op: str) -> bool:
    """Whether ``op`` occurs anywhere in ``tree``."""
    if isinstance(tree, tuple):
        return tree[0] == op or any(uses(t, op) for t in tree[1:])
    if isinstance(tree, list):
        return any(uses(t, op) for t in tree)
    return False

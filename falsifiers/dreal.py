"""dReal SMT check (optional): ``exists x in region: V'(x) + margin(x) >= 0``?

The formula is built once, against the expression namespace of ``systems.expr``, from the same
symbolic forms the interval verifier uses. ``V'`` is the derivative of ``V`` along ``F`` by
forward-mode dual numbers over expressions (no symbolic differentiation needed), so the same
builder makes sympy expressions (tested here) and dReal expressions (where dReal imports).

dReal answers ``unsat`` (no violation: sound, ``verified``) or a delta-sat box; as in Chang et
al. 2019, ``points_per_box`` points sampled in the box (and its centre) join the data, those of
them where the project's own evaluation sees the violation (a delta-sat box may hold none: it
solves the delta-weakened formula). The formula is built in this process; the solver runs in a
forked child process that is killed at ``timeout`` seconds, so a query cannot hang a run.
"""
from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np
import torch

from systems.expr import ObjectOps
from nlc_registry import ParameterError, UsageError
from .base import Falsifier, Problem, Result, Status, register

__all__ = ["SolverUnavailable", "import_dreal", "DRealOps", "dreal_ops", "Dual", "DualOps", "build_formula",
           "region_formula", "DRealFalsifier"]

INSTALL_HINT = (
    "dReal is not usable here: `import dreal` failed ({err}). The PyPI wheel needs dReal's own "
    "ibex 2.7.4 shared library (libibex.so), which pip does not provide. Install dReal with its "
    "ibex (see https://github.com/dreal/dreal4: its setup script on Ubuntu, Homebrew on macOS, or "
    "IBEX 2.7.4 built from dReal's fork), then `pip install dreal`; or use the default sound verifier "
    "(--verifier interval) or another falsifier (--falsifier pgd)."
)


class SolverUnavailable(UsageError, ImportError):
    """An optional solver is missing; the message says what to install."""


def import_dreal():
    try:
        import dreal  # noqa: F401
    except (ImportError, OSError) as e:
        raise SolverUnavailable(INSTALL_HINT.format(err=f"{type(e).__name__}: {e}")) from None
    return dreal


class DRealOps(ObjectOps):
    """The ``systems.expr`` namespace over dReal expressions.

    dReal has no ``abs`` function (Python's ``abs`` builds its ``abs`` term), its
    ``if_then_else`` takes a formula, not the Python bool that comparing two constants gives
    (inside ``centred``'s ``fn(0)``, for instance), and it has ``Min``/``Max``, which keep a clamp
    one term instead of two nested conditionals."""

    def __init__(self, dreal):
        self._dreal = dreal
        super().__init__("dreal", {"sin": dreal.sin, "cos": dreal.cos, "exp": dreal.exp, "tanh": dreal.tanh,
                                   "softplus": lambda z: dreal.log(1 + dreal.exp(z)), "abs": abs, "sqrt": dreal.sqrt, "ite": self._ite})

    def _ite(self, cond, a, b):
        if isinstance(cond, (bool, np.bool_)):
            return a if cond else b
        return self._dreal.if_then_else(cond, a, b)

    def clamp(self, a, lo, hi):
        if isinstance(a, np.ndarray):
            return np.array([self.clamp(e, lo, hi) for e in a], dtype=object)
        if isinstance(a, (int, float)):
            return min(max(float(a), lo), hi)
        return self._dreal.Min(self._dreal.Max(a, float(lo)), float(hi))


def dreal_ops() -> ObjectOps:
    """The dReal namespace (raises :class:`SolverUnavailable` when dReal does not import)."""
    return DRealOps(import_dreal())


class Dual:
    """``(value, tangent)`` over expression objects; vectors are numpy object arrays."""

    def __init__(self, v, d):
        self.v, self.d = v, d

    def _lift(self, o):
        return o if isinstance(o, Dual) else Dual(o, 0.0 * o if isinstance(o, np.ndarray) else 0.0)

    def __add__(self, o):
        o = self._lift(o)
        return Dual(self.v + o.v, self.d + o.d)

    __radd__ = __add__

    def __neg__(self):
        return Dual(-self.v, -self.d)

    def __sub__(self, o):
        return self + (-self._lift(o))

    def __rsub__(self, o):
        return self._lift(o) - self

    def __mul__(self, o):
        if not isinstance(o, Dual):
            return Dual(self.v * o, self.d * o)
        return Dual(self.v * o.v, self.v * o.d + self.d * o.v)

    __rmul__ = __mul__

    def __truediv__(self, c):
        return self * (1.0 / float(c))

    def __getitem__(self, i):
        return Dual(self.v[i], self.d[i])

    def __len__(self):
        return len(self.v)


class DualOps:
    """The ``systems.expr`` namespace over :class:`Dual` of a base expression namespace."""

    def __init__(self, base: ObjectOps):
        self.b = base
        self.name = f"dual-{base.name}"

    def _unary(self, x, f, df):
        if isinstance(x.v, np.ndarray):
            pairs = [(f(v), df(v) * d) for v, d in zip(x.v, x.d)]
            return Dual(np.array([p[0] for p in pairs], dtype=object), np.array([p[1] for p in pairs], dtype=object))
        return Dual(f(x.v), df(x.v) * x.d)

    def tanh(self, x):
        return self._unary(x, self.b.tanh, lambda v: 1 - self.b.tanh(v) * self.b.tanh(v))

    def exp(self, x):
        return self._unary(x, self.b.exp, self.b.exp)

    def softplus(self, x):
        return self._unary(x, self.b.softplus, lambda v: 0.5 + 0.5 * self.b.tanh(v * 0.5))

    def sin(self, x):
        return self._unary(x, self.b.sin, self.b.cos)

    def cos(self, x):
        return self._unary(x, self.b.cos, lambda v: -self.b.sin(v))

    def sqrt(self, x):
        return self._unary(x, self.b.sqrt, lambda v: 0.5 / self.b.sqrt(v))

    def reciprocal(self, x):
        return self._unary(x, lambda v: 1 / v, lambda v: -1 / (v * v))

    def abs(self, x):
        return self._unary(x, self.b.abs, lambda v: self.b.where(self.b.lt(v, 0), -1.0, 1.0))

    def square(self, x):
        return x * x

    def lt(self, a, b):
        return self.b.lt(a.v if isinstance(a, Dual) else a, b.v if isinstance(b, Dual) else b)

    def where(self, cond, a, b, c1=False):
        a = a if isinstance(a, Dual) else Dual(a, 0.0)
        b = b if isinstance(b, Dual) else Dual(b, 0.0)
        return Dual(self.b.where(cond, a.v, b.v), self.b.where(cond, a.d, b.d))

    def clamp(self, a, lo, hi):
        return self.where(self.lt(a, lo), lo, self.where(self.lt(hi, a), hi, a))

    @staticmethod
    def track(x):
        return x

    def centred(self, fn, x):
        out = fn(x, self)
        return Dual(out.v - fn(np.array([0 * e for e in x.v], dtype=object), self.b), out.d)

    def stack(self, items):
        items = [i if isinstance(i, Dual) else Dual(i, 0.0) for i in items]
        return Dual(np.array([i.v for i in items], dtype=object), np.array([i.d for i in items], dtype=object))

    def unstack(self, x):
        return [x[i] for i in range(len(x))]

    def linear(self, x, weight, bias=None):
        return Dual(self.b.linear(x.v, weight, bias), self.b.linear(x.d, weight, None))

    def cat(self, xs):
        return Dual(np.concatenate([x.v for x in xs]), np.concatenate([x.d for x in xs]))

    def take(self, x, indices):
        idx = list(indices)
        return Dual(self.b.take(x.v, idx), self.b.take(x.d, idx))

    def sum(self, x):
        return Dual(self.b.sum(x.v), self.b.sum(x.d))


def build_formula(problem: Problem, ops: ObjectOps, xs: list):
    """``(V, Vdot, violation)`` as expressions of the state symbols ``xs`` in namespace ``ops``."""
    X = np.array(xs, dtype=object)
    u = problem.controller.symbolic(X, ops)
    F = problem.system.f_vector(X, u, ops)
    dual = problem.vnet.symbolic(Dual(X, F), DualOps(ops))
    V, Vdot = dual.v, dual.d
    c = problem.condition
    r2 = ops.sum(X * X)
    violation = Vdot + c.margin + c.margin_rate * r2
    return V, Vdot, violation


def region_formula(problem: Problem, dreal):
    """``(formula, state variables)``: some ``x`` in the region breaks the condition. Built
    in the calling process, so that the forked solver process never touches torch: built in
    the child, a query that dReal answers in 0.05 s was not answered within 30 s (a fork of a
    process whose torch has started threads is not safe to use torch in)."""
    ops = dreal_ops()
    n = problem.system.n_states
    xs = [dreal.Variable(f"x{i}") for i in range(n)]
    V, _, viol = build_formula(problem, ops, xs)
    reg = problem.region
    parts = [x >= lo for x, lo in zip(xs, reg.domain.lower)] + [x <= hi for x, hi in zip(xs, reg.domain.upper)]
    parts.append(sum(x * x for x in xs) >= reg.exclude_radius ** 2)
    if reg.level is not None:
        parts.append(V <= reg.level)
    if reg.inner_level is not None:
        parts.append(V >= reg.inner_level)
    ellipsoid = reg.ellipsoid()
    if ellipsoid is not None:  # outside the excluded ellipsoid (its boundary kept: conservative)
        P, gamma = ellipsoid
        parts.append(sum(float(P[i, j]) * xs[i] * xs[j] for i in range(n) for j in range(n)) >= gamma)
    bad = viol >= 0
    if problem.condition.check_positivity:
        bad = dreal.Or(bad, V <= 0)
    return dreal.And(*parts, bad), xs


def _solve(formula, xs, delta, conn):  # runs in the child process: dReal only
    try:
        import dreal
        box = dreal.CheckSatisfiability(formula, delta)
        if box is None:
            conn.send(("unsat", None))
        else:
            conn.send(("sat", [(box[x].lb(), box[x].ub()) for x in xs]))
    except Exception as e:  # report, never hang the parent
        conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        conn.close()


@register("dreal")
class DRealFalsifier(Falsifier):
    """dReal delta-complete SMT check of the decrease condition on the region.

    Arguments:
        delta: dReal's precision. Chang et al. used 1e-2; at 1e-2 dReal answers delta-sat on
            claims that hold wherever ``V'`` is within 1e-2 of 0 (near the excluded ball, where
            ``V' ~ -|x|^2``), with boxes where nothing breaks the condition; 1e-3 proved them
            (``tests/test_falsifiers.py``).
        timeout: seconds before the solver process is killed (``budget_exhausted``).
        points_per_box: points sampled in a delta-sat box (Chang et al.: 10).
    """

    sound = True

    def __init__(self, delta: float = 1e-3, timeout: float = 30.0, points_per_box: int = 10):
        for name, v in (("delta", delta), ("timeout", timeout), ("points_per_box", points_per_box)):
            if not isinstance(v, (int, float)) or isinstance(v, bool) or v <= 0:
                raise ParameterError(f"dreal {name} must be a positive number, got {v!r}")
        self.delta, self.timeout, self.points_per_box = float(delta), float(timeout), int(points_per_box)

    def unavailable_reason(self):
        try:
            import_dreal()
        except SolverUnavailable as e:
            return str(e)
        return None

    def _run(self, problem: Problem, warm_starts=None) -> Result:
        n = problem.system.n_states
        empty = (torch.zeros(0, n, dtype=torch.float64), torch.zeros(0, dtype=torch.float64))
        try:
            dreal = import_dreal()
        except SolverUnavailable as e:
            return Result(Status.UNAVAILABLE, *empty, {}, str(e))
        t0 = time.perf_counter()
        formula, xs = region_formula(problem, dreal)
        ctx = mp.get_context("fork")
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_solve, args=(formula, xs, self.delta, child), daemon=True)
        proc.start()
        child.close()
        if not parent.poll(self.timeout):
            proc.kill()
            proc.join()
            return Result(Status.BUDGET_EXHAUSTED, *empty, {"wall_time_s": time.perf_counter() - t0},
                          f"dReal did not answer within {self.timeout} s; the solver process was killed")
        kind, payload = parent.recv()
        proc.join()
        stats = {"wall_time_s": time.perf_counter() - t0, "evaluations": 1}
        if kind == "unsat":
            return Result(Status.VERIFIED, *empty, stats, "dReal: unsat (no violation in the region)")
        if kind == "error":
            return Result(Status.UNAVAILABLE, *empty, stats, f"dReal failed: {payload}")
        lo = torch.tensor([b[0] for b in payload], dtype=torch.float64)
        hi = torch.tensor([b[1] for b in payload], dtype=torch.float64)
        gen = torch.Generator().manual_seed(problem.seed)
        pts = lo + (hi - lo) * torch.rand(self.points_per_box, n, generator=gen, dtype=torch.float64)
        pts = torch.cat([0.5 * (lo + hi)[None], pts])
        pts = problem.region.project(pts.to(problem.dtype))
        keep = problem.region.contains(pts)
        vals = problem.violation(pts).detach()
        # a delta-sat box holds a point of the delta-weakened formula, not necessarily of the
        # formula: only the points where the project's own evaluation sees the violation count
        keep = keep & (vals >= 0)
        if problem.region.level is not None or problem.region.inner_level is not None:
            with torch.no_grad():
                v = problem.vnet(pts)
            if problem.region.level is not None:
                keep = keep & (v <= problem.region.level)
            if problem.region.inner_level is not None:
                keep = keep & (v >= problem.region.inner_level)
        stats["delta_sat_box"] = [lo.tolist(), hi.tolist()]
        if not bool(keep.any()):
            return Result(Status.NONE_FOUND, *empty, stats,
                          f"dReal: a delta-sat box (delta {self.delta}), but none of its {len(pts)} points "
                          "breaks the condition here (an artefact of the delta-weakening); nothing is proved")
        return Result(Status.COUNTEREXAMPLES, pts[keep], vals[keep], stats,
                      "dReal: delta-sat box; the points sampled in it that break the condition")

"""``check_system``: the checks every system must pass (run by the tests on every registered one)."""
from __future__ import annotations

import numpy as np
import torch

from nlc_registry import UsageError

from .base import Box, System
from .expr import TORCH, check_where_continuity, sympy_ops

__all__ = ["SystemCheckError", "check_system"]


class SystemCheckError(UsageError):
    """A system that breaks the ``System`` contract; the message names the check and the point."""


def _fail(system, what: str):
    raise SystemCheckError(f"{type(system).__name__}: {what}")


def _random_inputs(system: System, n: int, gen: torch.Generator, dtype) -> torch.Tensor:
    if system.input_bounds is not None:
        return system.input_bounds.sample(n, gen, dtype=dtype)
    return torch.randn(n, system.n_inputs, generator=gen, dtype=dtype)


def _equilibrium_input_hint(system: System) -> str:
    """What to pass when f(0, 0) != 0: the input u* with f(0, u*) = 0 if a least-squares solve
    finds one, so that the user can write f in the deviation u - u*."""
    if system.n_inputs == 0:
        return "; move the equilibrium to the origin (write f in x - x*)"
    from scipy.optimize import least_squares

    x0 = torch.zeros(system.n_states, dtype=torch.float64)

    def residual(u):
        with torch.no_grad():
            return system.f(x0, torch.as_tensor(u, dtype=torch.float64)).numpy()

    try:
        sol = least_squares(residual, np.zeros(system.n_inputs), max_nfev=200)
    except Exception:  # the user's f may not take every input: no hint then
        sol = None
    if sol is not None and np.abs(sol.fun).max() < 1e-9:
        u_star = [float(f"{v:.6g}") for v in sol.x]
        return (f". f(0, u*) = 0 at u* = {u_star}: the equilibrium input is not zero. Write f in the "
                "deviation v = u - u* (f(x, v + u*)), as systems.PathTracking does with its input L / R, "
                "and give input limits in v")
    return "; no input u* with f(0, u*) = 0 was found either: move the equilibrium to the origin"


def check_system(system: System, n_points: int = 256, seed: int = 0, rtol: float = 1e-9,
                 sympy_points: int = 3) -> None:
    """Raise :class:`SystemCheckError` unless ``system`` satisfies the ``System`` contract.

    Checks: declared sizes and domain; output shape over batch shapes ``()``, ``(5,)``,
    ``(3, 4)``; dtype (float32, float64) and device preserved; ``f(0, 0) = 0``; finite values on
    random domain points and inputs; ``f_symbolic`` (torch namespace) equals ``f`` on random
    points; every ``where`` in ``f_symbolic`` is continuous (and C^1 where it says ``c1=True``)
    on sampled segments of the domain times the inputs; ``f_symbolic`` builds with sympy and its
    value agrees at a few points.
    """
    if not isinstance(system, System):
        raise SystemCheckError(f"expected a systems.System instance, got {type(system).__name__}")
    for attr, least in (("n_states", 1), ("n_inputs", 0)):  # n_inputs = 0: an autonomous x' = f(x)
        v = getattr(system, attr, None)
        if isinstance(v, bool) or not isinstance(v, int) or v < least:
            _fail(system, f"{attr} must be an int >= {least}, got {v!r}")
    n, m = system.n_states, system.n_inputs
    if not isinstance(system.domain, Box) or system.domain.dim != n:
        _fail(system, f"domain must be a Box of dimension n_states={n}, got {system.domain!r}")
    if not all(a < 0 < b for a, b in zip(system.domain.lower, system.domain.upper)):
        _fail(system, f"the origin must lie inside the domain, got {system.domain!r}")
    if system.input_bounds is not None and (not isinstance(system.input_bounds, Box) or system.input_bounds.dim != m):
        _fail(system, f"input_bounds must be None or a Box of dimension n_inputs={m}")

    gen = torch.Generator().manual_seed(seed)
    for shape in [(), (5,), (3, 4)]:
        x = torch.zeros(*shape, n, dtype=torch.float64)
        u = torch.zeros(*shape, m, dtype=torch.float64)
        try:
            out = system.f(x, u)
        except Exception as e:  # the user's code: report which call broke
            _fail(system, f"f raised {type(e).__name__}: {e} on inputs of shape {tuple(x.shape)}, {tuple(u.shape)}")
        if not isinstance(out, torch.Tensor) or tuple(out.shape) != (*shape, n):
            got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            _fail(system, f"f must return shape {(*shape, n)} for x of shape {tuple(x.shape)}, got {got}")
    for dtype in (torch.float32, torch.float64):
        out = system.f(torch.zeros(2, n, dtype=dtype), torch.zeros(2, m, dtype=dtype))
        if out.dtype != dtype:
            _fail(system, f"f must preserve dtype {dtype}, returned {out.dtype}")
    if torch.cuda.is_available():
        out = system.f(torch.zeros(2, n, device="cuda"), torch.zeros(2, m, device="cuda"))
        if out.device.type != "cuda":
            _fail(system, f"f must preserve the device (cuda), returned {out.device}")

    f00 = system.f(torch.zeros(n, dtype=torch.float64), torch.zeros(m, dtype=torch.float64))
    if not torch.allclose(f00, torch.zeros_like(f00), atol=1e-12):
        _fail(system, f"f(0, 0) must be 0 (the origin is the equilibrium, with u = 0), got {f00.tolist()}"
                      + _equilibrium_input_hint(system))

    x = system.domain.sample(n_points, gen)
    u = _random_inputs(system, n_points, gen, torch.float64)
    fx = system.f(x, u)
    bad = ~torch.isfinite(fx).all(dim=-1)
    if bad.any():
        i = int(bad.nonzero()[0])
        _fail(system, f"f is not finite at x={x[i].tolist()}, u={u[i].tolist()}: {fx[i].tolist()}")

    try:
        sym = system.f_vector(x, u, TORCH)
    except Exception as e:
        _fail(system, f"f_symbolic raised {type(e).__name__}: {e} in the torch namespace")
    if tuple(sym.shape) != tuple(fx.shape):
        _fail(system, f"f_symbolic must return {n} components, got shape {tuple(sym.shape)}")
    err = (sym - fx).abs() - rtol * (1 + fx.abs())
    if (err > 0).any():
        i = int((err > 0).any(dim=-1).nonzero()[0])
        _fail(system, f"f_symbolic and f disagree at x={x[i].tolist()}, u={u[i].tolist()}: "
                      f"{sym[i].tolist()} vs {fx[i].tolist()}")

    u_lo, u_hi = ((system.input_bounds.lower, system.input_bounds.upper) if system.input_bounds is not None
                  else ((-3.0,) * m, (3.0,) * m))
    why = check_where_continuity(lambda z, ops: system.f_vector(z[..., :n], z[..., n:], ops),
                                 system.domain.lower + u_lo, system.domain.upper + u_hi, seed=seed,
                                 what="f_symbolic")
    if why:
        _fail(system, why)

    if sympy_points:
        import sympy

        ops = sympy_ops()
        xs = sympy.symbols(f"x0:{n}", real=True)
        us = sympy.symbols(f"u0:{m}", real=True)
        try:
            exprs = system.f_symbolic(list(xs), list(us), ops)
        except Exception as e:
            _fail(system, f"f_symbolic does not build with sympy ({type(e).__name__}: {e}); "
                          "use only the operations of systems.expr")
        fn = sympy.lambdify([*xs, *us], exprs, modules="numpy")
        for i in range(min(sympy_points, n_points)):
            val = np.array(fn(*x[i].tolist(), *u[i].tolist()), dtype=float)
            if not np.allclose(val, fx[i].numpy(), rtol=1e-8, atol=1e-10):
                _fail(system, f"sympy form of f_symbolic disagrees with f at x={x[i].tolist()}, "
                              f"u={u[i].tolist()}: {val.tolist()} vs {fx[i].tolist()}")

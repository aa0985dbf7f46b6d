"""Search falsifiers: PGD (default), uniform/grid sampling, and multi-start L-BFGS-B (scipy).

None of them is sound: finding nothing is ``none_found``, never ``verified``.
"""
from __future__ import annotations

import torch

from nlc_registry import ParameterError
from .base import Falsifier, Problem, Result, Status, dedupe, register

__all__ = ["PGD", "Sampling", "ScipyLBFGS"]


def _positive(name, value, kind=int):
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0
    if kind is int:
        ok = ok and float(value).is_integer()
    if not ok:
        raise ParameterError(f"{name} must be a positive {'int' if kind is int else 'number'}, got {value!r}")
    return kind(value)


def _finish(problem: Problem, x: torch.Tensor, v: torch.Tensor, tol: float, max_points: int, stats: dict) -> Result:
    x, v = x.detach(), v.detach()
    keep = (v >= 0) & problem.region.contains(x)
    pts, vals = dedupe(x[keep], v[keep], tol, max_points)
    status = Status.COUNTEREXAMPLES if len(pts) else Status.NONE_FOUND
    stats = {**stats, "n_violating_starts": int(keep.sum())}
    return Result(status, pts, vals, stats)


@register("pgd")
class PGD(Falsifier):
    """Batched multi-start projected sign-gradient ascent on the violation (Wu et al. 2023 style).

    Starts: ``n_starts`` uniform points of the region plus the warm starts (the previous
    round's counterexamples); with ``near_origin`` a fraction of the ``n_starts`` is drawn
    instead at log-uniform radii from the excluded ball's to the largest ball inside the box
    (``Box.radial_sample``). In 4-6 states a sublevel set ``{V <= level}`` can be 1e-3 of the
    box or less, so uniform starts almost never land in it, and the violation is ``-inf``
    outside it; the radial starts put a share of the search at every scale around 0 (each start
    is evaluated where it is drawn before its first step).

    Each step moves every start by ``step * sign(grad)``, projects onto the box and out of the
    excluded ball; ``step`` decays geometrically from
    ``step_size * width`` to ``final_step_size * width``. The best point per start is kept.

    Arguments:
        n_starts: random starts (default 4096). steps: ascent steps (50).
        step_size, final_step_size: first and last step as a fraction of the box width.
        dedupe_tol: counterexamples closer than this (per coordinate cell) are merged.
        max_points: at most this many counterexamples are returned, worst first.
        batch: starts evaluated per call (bounds the memory of one step).
        near_origin: the fraction of ``n_starts`` drawn around the origin (0, the default: none).
    """

    def __init__(self, n_starts: int = 4096, steps: int = 50, step_size: float = 0.02,
                 final_step_size: float = 1e-5, dedupe_tol: float = 1e-3, max_points: int = 512,
                 batch: int = 65536, near_origin: float = 0.0):
        self.n_starts = _positive("pgd n_starts", n_starts)
        self.steps = _positive("pgd steps", steps)
        self.step_size = _positive("pgd step_size", step_size, float)
        self.final_step_size = _positive("pgd final_step_size", final_step_size, float)
        self.dedupe_tol = _positive("pgd dedupe_tol", dedupe_tol, float)
        self.max_points = _positive("pgd max_points", max_points)
        self.batch = _positive("pgd batch", batch)
        ok = isinstance(near_origin, (int, float)) and not isinstance(near_origin, bool) and 0 <= near_origin <= 1
        if not ok:
            raise ParameterError(f"pgd near_origin must be a fraction in [0, 1], got {near_origin!r}")
        self.near_origin = float(near_origin)

    def _run(self, problem: Problem, warm_starts=None) -> Result:
        gen = torch.Generator().manual_seed(problem.seed)
        dtype = problem.dtype
        device = next(problem.vnet.parameters()).device
        region = problem.region
        n_near = int(round(self.near_origin * self.n_starts))
        x = region.sample(self.n_starts - n_near, gen, dtype=dtype)
        if n_near:
            r_in = region.domain.inner_radius()
            r_min = min(max(region.exclude_radius, 1e-6 * r_in), r_in)
            x = torch.cat([x, region.project(region.domain.radial_sample(n_near, r_min, r_in, gen, dtype))])
        x = x.to(device)
        if warm_starts is not None and len(warm_starts):
            x = torch.cat([x, region.project(warm_starts.to(device=device, dtype=dtype))])
        lo, hi = region.domain.tensors(dtype, device)
        width = hi - lo
        ratio = (self.final_step_size / self.step_size) ** (1.0 / max(self.steps - 1, 1))
        best_x = x.clone()
        best_v = torch.full((len(x),), -torch.inf, dtype=dtype, device=device)
        for k in range(self.steps + 1):
            if k == self.steps:
                with torch.no_grad():
                    v = torch.cat([problem.violation(c) for c in x.split(self.batch)])
            else:
                v, g = map(torch.cat, zip(*[problem.violation_and_grad(c) for c in x.split(self.batch)]))
            better = v > best_v
            best_v = torch.where(better, v, best_v)
            best_x = torch.where(better[:, None], x, best_x)
            if k == self.steps:
                break
            step = self.step_size * ratio ** k * width
            x = region.project(x + step * torch.sign(g))
        stats = {"evaluations": len(x) * (self.steps + 1), "starts": len(x)}
        return _finish(problem, best_x, best_v, self.dedupe_tol, self.max_points, stats)


@register("sampling")
class Sampling(Falsifier):
    """Evaluate the violation at ``n_samples`` uniform points (``mode="uniform"``) or on a regular
    grid of about that many points (``mode="grid"``) of the region; the baseline falsifier."""

    def __init__(self, n_samples: int = 100_000, mode: str = "uniform", batch: int = 65536,
                 dedupe_tol: float = 1e-3, max_points: int = 512):
        self.n_samples = _positive("sampling n_samples", n_samples)
        if mode not in ("uniform", "grid"):
            raise ParameterError(f"sampling mode must be 'uniform' or 'grid', got {mode!r}")
        self.mode = mode
        self.batch = _positive("sampling batch", batch)
        self.dedupe_tol = _positive("sampling dedupe_tol", dedupe_tol, float)
        self.max_points = _positive("sampling max_points", max_points)

    def _run(self, problem: Problem, warm_starts=None) -> Result:
        dtype = problem.dtype
        device = next(problem.vnet.parameters()).device
        if self.mode == "uniform":
            x = problem.region.sample(self.n_samples, torch.Generator().manual_seed(problem.seed), dtype=dtype)
        else:
            per_axis = max(2, int(round(self.n_samples ** (1.0 / problem.region.domain.dim))))
            x = problem.region.domain.grid(per_axis, dtype=dtype)
            x = x[problem.region.contains(x)]
        x = x.to(device)
        vals = torch.cat([problem.violation(x[i:i + self.batch]).detach() for i in range(0, len(x), self.batch)])
        return _finish(problem, x, vals, self.dedupe_tol, self.max_points, {"evaluations": len(x)})


@register("scipy")
class ScipyLBFGS(Falsifier):
    """Multi-start L-BFGS-B (``scipy.optimize.minimize``) maximising the violation inside the
    box; all starts are one separable problem, so one scipy call serves them all. Points that
    end inside the excluded ball are dropped."""

    def __init__(self, n_starts: int = 256, max_iter: int = 100, dedupe_tol: float = 1e-3, max_points: int = 512):
        self.n_starts = _positive("scipy n_starts", n_starts)
        self.max_iter = _positive("scipy max_iter", max_iter)
        self.dedupe_tol = _positive("scipy dedupe_tol", dedupe_tol, float)
        self.max_points = _positive("scipy max_points", max_points)

    def _run(self, problem: Problem, warm_starts=None) -> Result:
        from scipy.optimize import minimize

        dtype = problem.dtype
        region = problem.region
        x0 = region.sample(self.n_starts, torch.Generator().manual_seed(problem.seed), dtype=torch.float64)
        if warm_starts is not None and len(warm_starts):
            x0 = torch.cat([x0, region.project(warm_starts.double().cpu())])
        shape = x0.shape
        calls = [0]

        def fun(z):
            calls[0] += 1
            v, g = problem.violation_and_grad(torch.tensor(z.reshape(shape), dtype=dtype))
            finite = torch.isfinite(v)
            v, g = torch.where(finite, v, -1e6), torch.where(finite[:, None], g, 0.0)
            return -float(v.sum()), -g.double().numpy().ravel()

        bounds = [(lo, hi) for _ in range(shape[0]) for lo, hi in zip(region.domain.lower, region.domain.upper)]
        res = minimize(fun, x0.numpy().ravel(), jac=True, method="L-BFGS-B", bounds=bounds,
                       options={"maxiter": self.max_iter})
        x = torch.tensor(res.x.reshape(shape), dtype=dtype)
        v = problem.violation(x).detach()
        stats = {"evaluations": calls[0] * shape[0], "starts": shape[0], "scipy_message": str(res.message)}
        return _finish(problem, x, v, self.dedupe_tol, self.max_points, stats)

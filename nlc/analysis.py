"""Diagnostics of a learned pair (V, u): spurious equilibria, critical points, trajectories, RoA.

These are the stall signatures of the paper's Section 2.2 (``docs/stall.md``):
roots of ``f(x, u(x))`` other than the origin, critical points of ``V`` away from it, and
trajectories that stop short of the origin.
"""
from __future__ import annotations

import copy
import math
import itertools
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from systems import Box, System

from . import vnets

__all__ = ["grid_local_minima", "local_minima", "critical_points", "closed_loop_equilibria", "simulate",
           "Trajectories", "estimate_roa_level", "lie_derivative", "Point"]


def lie_derivative(vnet, system: System, controller, x: torch.Tensor, create_graph: bool = False):
    """``(V(x), V'(x) = grad V(x) . f(x, u(x)), f(x, u(x)))``, shapes ``(*,), (*,), (*, n)``.
    Without a graph, a large CPU batch is evaluated in pieces of ``nlc.vnets.FORWARD_CHUNK``
    states (the same function, cache-sized; ``VNet.forward`` does the same)."""
    if not create_graph and vnets.in_pieces(x):
        parts = [lie_derivative(vnet, system, controller, p) for p in x.split(vnets.FORWARD_CHUNK)]
        return tuple(torch.cat(t) for t in zip(*parts))
    v, g = vnet.value_and_grad(x, create_graph=create_graph)
    fx = system.f(x, controller(x))
    return v, (g * fx).sum(-1), fx


@dataclass
class Point:
    """A point of interest with its classification (``min``, ``saddle``, ``max``, ``stable``, ...)."""

    x: list
    kind: str
    value: float
    eigenvalues: list

    def as_dict(self):
        return {"x": self.x, "kind": self.kind, "value": self.value, "eigenvalues": self.eigenvalues}


def _dedupe(points: torch.Tensor, tol: float) -> torch.Tensor:
    kept: list[torch.Tensor] = []
    for p in points:
        if all(torch.linalg.norm(p - q) > tol for q in kept):
            kept.append(p)
    return torch.stack(kept) if kept else points[:0]


def grid_local_minima(vnet, domain: Box, points_per_axis: int = 201, exclude_radius: float = 0.0,
                      batch: int = 1 << 16) -> torch.Tensor:
    """Strict discrete local minima of ``V`` on a regular grid (interior points beating all
    ``3^n - 1`` neighbours), away from the origin by ``exclude_radius``; shape ``(k, n)``."""
    grid = domain.grid(points_per_axis)
    with torch.no_grad():
        vals = torch.cat([vnet(grid[i:i + batch].to(next(vnet.parameters()).dtype)).double()
                          for i in range(0, len(grid), batch)])
    n = domain.dim
    shape = (points_per_axis,) * n
    V = vals.reshape(shape)
    inner = tuple(slice(1, -1) for _ in range(n))
    centre = V[inner]
    is_min = torch.ones_like(centre, dtype=torch.bool)
    for offs in itertools.product((-1, 0, 1), repeat=n):
        if all(o == 0 for o in offs):
            continue
        sl = tuple(slice(1 + o, points_per_axis - 1 + o) for o in offs)
        is_min &= centre < V[sl]
    idx = is_min.nonzero() + 1
    coords = grid.reshape(*shape, n)[tuple(idx.T)]
    if exclude_radius > 0:
        coords = coords[coords.norm(dim=-1) > exclude_radius]
    return coords


def local_minima(vnet, domain: Box, points_per_axis: int = 201, exclude_radius: float = 1e-2,
                 max_iter: int = 500) -> list[Point]:
    """Local minima of ``V`` away from the origin: grid candidates (:func:`grid_local_minima`)
    refined by a damped Newton descent inside the domain (:func:`_descend`, all candidates at
    once). A narrow curved valley gives discrete grid minima that are not minima of ``V``;
    refinement slides those down to the origin, so only points that stay away from it (and off
    the domain boundary) count."""
    net = copy.deepcopy(vnet).double()
    cands = grid_local_minima(net, domain, points_per_axis, exclude_radius)
    if not len(cands):
        return []
    lower = torch.tensor(domain.lower, dtype=torch.float64)
    upper = torch.tensor(domain.upper, dtype=torch.float64)
    x = _descend(net, cands, lower, upper, max_iter)
    edge = (torch.isclose(x, lower) | torch.isclose(x, upper)).any(-1)
    found = x[(x.norm(dim=-1) > exclude_radius) & ~edge]
    points = []
    for p in _dedupe(found, 1e-3):
        H = torch.autograd.functional.hessian(lambda z: net(z[None])[0], p)
        eig = np.linalg.eigvalsh(H.numpy())
        with torch.no_grad():
            points.append(Point(p.tolist(), "min", float(net(p[None])[0]), eig.tolist()))
    return points


def _descend(net, x: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, iters: int) -> torch.Tensor:
    """Levenberg-Marquardt descent of ``V`` from every row of ``x`` at once, projected onto the
    box ``[lower, upper]``: the step ``-(H + lam I)^{-1} g`` is taken where it lowers ``V`` (then
    ``lam`` shrinks) and refused otherwise (``lam`` grows, towards a short gradient step), so
    ``V`` never rises at any point. Newton's curvature follows narrow curved valleys that a
    first-order method crawls along. A point stops once ``lam`` is so large that no step moves it."""
    n = x.shape[-1]
    eye = torch.eye(n, dtype=torch.float64)
    lam = torch.full((len(x),), 1e-3, dtype=torch.float64)
    x = x.clone()  # updated in place below, row by row
    v, g, H = net.value_grad_hessian(x)
    for _ in range(iters):
        live = lam < 1e12
        if not bool(live.any()):
            break
        scale = 1.0 + torch.diagonal(H, dim1=-2, dim2=-1).abs().amax(-1)
        A = H + (lam * scale)[:, None, None] * eye
        step = torch.linalg.solve(A, -g[..., None])[..., 0]
        step = torch.nan_to_num(step, nan=0.0, posinf=0.0, neginf=0.0)
        trial = torch.minimum(torch.maximum(x + step, lower), upper)
        with torch.no_grad():
            vt = net(trial)
        better = live & (vt < v) & torch.isfinite(vt)
        if bool(better.any()):
            _, g_b, H_b = net.value_grad_hessian(trial[better])
            x[better], v[better], g[better], H[better] = trial[better], vt[better], g_b, H_b
        lam = torch.where(better, lam / 3.0, torch.where(live, lam * 10.0, lam))
    return x


_NEWTON_STEP_TOL = 1e-6


def _rowwise_jacobian(fun):
    """``x -> (fun(x), dfun/dx)`` for a ``fun: (B, n) -> (B, m)`` that maps each row on its own
    (a system's ``f(x, u(x))``): ``m`` reverse passes through one batched graph, the row ``i``
    of every Jacobian from the gradient of ``sum_b fun(x)[b, i]``. The same roots as
    ``vmap(jacrev(fun))`` without its set-up (the first call on ``paper_eq12``'s 625 starts:
    1.9 s with it, 0.09 s without)."""
    def fun_and_jac(x):
        with torch.enable_grad():
            z = x.detach().requires_grad_(True)
            y = fun(z)
            m = y.shape[-1]
            rows = [torch.autograd.grad(y[:, i].sum(), z, retain_graph=i < m - 1)[0] for i in range(m)]
        return y.detach(), torch.stack(rows, dim=-2)
    return fun_and_jac


def _newton_roots(fun, x0: torch.Tensor, domain: Box, iters: int = 60, tol: float = 1e-9, fun_and_jac=None):
    """Damped Gauss-Newton on ``fun: (B, n) -> (B, n)`` from many starts at once. Returns the
    end points, their residual norms (``inf`` where the point is not a fixed point of the
    undamped Newton step, so no residual tolerance accepts it) and the Jacobians there.
    ``fun_and_jac(x) -> (fun(x), dfun/dx)``: a cheaper route to both (the Jacobian is otherwise
    taken by :func:`_rowwise_jacobian`)."""
    if fun_and_jac is None:
        fun_and_jac = _rowwise_jacobian(fun)
    x = x0.clone()
    lam = 1e-6
    for _ in range(iters):
        r, J = fun_and_jac(x)
        JT = J.transpose(-1, -2)
        eye = torch.eye(x.shape[-1], dtype=x.dtype)
        step, info = torch.linalg.solve_ex(JT @ J + lam * eye, JT @ r[..., None])
        bad = info != 0  # singular at float precision (a huge, rank-deficient J): least squares
        if bad.any():
            step[bad] = torch.linalg.pinv(J[bad], rtol=1e-10) @ r[bad][..., None]
        step = step[..., 0]
        x = domain.project(x - step)
        if r.norm(dim=-1).max() < tol:
            break
    r, J = fun_and_jac(x)
    # a root is a fixed point of the undamped (pseudo-inverse) Newton step; a point where the
    # residual is merely small, in a flat valley, is not: the step from it is large
    newton = (torch.linalg.pinv(J, rtol=1e-10) @ r[..., None])[..., 0].norm(dim=-1)
    return x, torch.where(newton < _NEWTON_STEP_TOL, r.norm(dim=-1), torch.full_like(newton, math.inf)), J


def closed_loop_equilibria(system: System, controller, exclude_radius: float = 1e-3,
                           starts_per_axis: int = 25, tol: float = 1e-7) -> list[Point]:
    """Roots of ``F(x) = f(x, u(x))`` in the domain other than the origin, deduplicated, with
    their stability from the eigenvalues of ``dF/dx`` (multi-start damped Gauss-Newton)."""
    ctrl = copy.deepcopy(controller).double()
    fun = lambda z: system.f(z, ctrl(z))
    starts = system.domain.grid(starts_per_axis if system.n_states <= 3 else 6)
    with torch.no_grad():
        x, r, J = _newton_roots(fun, starts, system.domain)
        inside = system.domain.contains(x) & (r < tol) & (x.norm(dim=-1) > exclude_radius)
        roots, Js = x[inside], J[inside]
    points = []
    for p in _dedupe(roots, 1e-4):
        k = int(((roots - p).norm(dim=-1) < 1e-4).nonzero()[0])
        eig = np.linalg.eigvals(Js[k].numpy())
        kind = "stable" if eig.real.max() < 0 else ("unstable" if eig.real.max() > 0 else "marginal")
        points.append(Point(p.tolist(), kind, 0.0, [complex(e).real for e in eig]))
    return points


def critical_points(vnet, domain: Box, exclude_radius: float = 1e-2, starts_per_axis: int = 25,
                    tol: float = 1e-7) -> list[Point]:
    """Critical points of ``V`` (roots of ``grad V``) in the domain away from the origin, each
    classified by its Hessian (``min``, ``max``, ``saddle``)."""
    net = copy.deepcopy(vnet).double()
    grad_hessian = lambda z: net.value_grad_hessian(z)[1:]  # forward mode where the network has it
    starts = domain.grid(starts_per_axis if domain.dim <= 3 else 6)
    x, r, H = _newton_roots(None, starts, domain, fun_and_jac=grad_hessian)
    x, r, H = x.detach(), r.detach(), H.detach()
    inside = domain.contains(x) & (r < tol) & (x.norm(dim=-1) > exclude_radius)
    roots, Hs = x[inside], H[inside]
    points = []
    for p in _dedupe(roots, 1e-4):
        k = int(((roots - p).norm(dim=-1) < 1e-4).nonzero()[0])
        eig = np.linalg.eigvalsh(0.5 * (Hs[k].numpy() + Hs[k].numpy().T))
        kind = "min" if eig.min() > 0 else ("max" if eig.max() < 0 else "saddle")
        with torch.no_grad():
            val = float(net(p[None])[0])
        points.append(Point(p.tolist(), kind, val, eig.tolist()))
    return points


@dataclass
class Trajectories:
    """Simulated closed-loop trajectories.

    ``states``: ``(steps + 1, B, n)``; ``t``: ``(steps + 1,)``; ``left``: ``(B,)`` whether the
    trajectory left the domain (it is frozen at its last inside state from then on);
    ``exit_step``: ``(B,)`` the step it left at (``steps + 1`` if never); ``converged``: ``(B,)``.
    """

    t: torch.Tensor
    states: torch.Tensor
    left: torch.Tensor
    exit_step: torch.Tensor
    converged: torch.Tensor

    @property
    def converged_fraction(self) -> float:
        return float(self.converged.double().mean())

    def take(self, rows) -> "Trajectories":
        """The trajectories ``rows`` (a slice or indices of the batch)."""
        return Trajectories(self.t, self.states[:, rows], self.left[rows], self.exit_step[rows], self.converged[rows])


def _rk4_step(system: System, controller, dt: float, x: torch.Tensor, trace: bool = True):
    """One classical RK4 step of ``x' = f(x, u(x))``, traced into a TorchScript graph when that
    reproduces the eager step bit for bit on ``x`` (it runs the same kernels without Python's
    per-operation overhead); the eager step otherwise
    (``trace=False``, a step the tracer cannot follow, or an ``f`` whose Python branches read
    tensor values)."""
    if hasattr(controller, "frozen"):
        controller = controller.frozen()  # h(0) and the like computed once, not in every stage
    elif isinstance(controller, torch.nn.Module):
        controller = copy.deepcopy(controller).requires_grad_(False)
    F = lambda z: system.f(z, controller(z))

    def step(z):
        k1 = F(z)
        k2 = F(z + 0.5 * dt * k1)
        k3 = F(z + 0.5 * dt * k2)
        k4 = F(z + dt * k3)
        return z + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    if not trace:
        return step
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # the tracer warns where Python reads a tensor's value (a branch it would freeze)
            warnings.filterwarnings("error", message="Converting a tensor to a Python", category=torch.jit.TracerWarning)
            traced = torch.jit.trace(step, (x,), check_trace=False)
            probe = torch.cat([x, 0.5 * x])  # another batch size and other values than the trace's
            same = lambda a, b: bool(((a == b) | (torch.isnan(a) & torch.isnan(b))).all())
            if all(same(traced(z), step(z)) for z in (x, probe, traced(x))):
                return traced
    except Exception:  # noqa: BLE001  (anything the tracer cannot follow runs eagerly)
        pass
    return step


def simulate(system: System, controller, x0: torch.Tensor, t_final: float = 10.0, dt: float = 0.01,
             converge_tol: float = 1e-2) -> Trajectories:
    """Batched RK4 of ``x' = f(x, u(x))`` from ``x0: (B, n)``; trajectories stop when they leave
    the domain. A trajectory converged if it stayed inside and ``||x(T)|| <= converge_tol``."""
    steps = int(round(t_final / dt))
    x = x0.clone()
    out = [x.clone()]
    alive = system.domain.contains(x)
    exit_step = torch.full((x.shape[0],), steps + 1, dtype=torch.long)
    exit_step[~alive] = 0
    with torch.no_grad():
        rk4 = _rk4_step(system, controller, dt, x)
        for i in range(steps):
            nxt = rk4(x)
            ok = system.domain.contains(nxt) & torch.isfinite(nxt).all(-1)
            newly_left = alive & ~ok
            exit_step[newly_left] = i + 1
            alive = alive & ok
            x = torch.where(alive[:, None], nxt, x)
            out.append(x.clone())
    states = torch.stack(out)
    left = exit_step <= steps
    converged = ~left & (states[-1].norm(dim=-1) <= converge_tol)
    return Trajectories(torch.linspace(0, steps * dt, steps + 1), states, left, exit_step, converged)


def estimate_roa_level(vnet, system: System, controller, n_samples: int = 200_000, exclude_radius: float = 0.0,
                       seed: int = 0) -> tuple[float, float]:
    """Largest ``c`` such that ``{V <= c}`` lies in the domain and ``V' < 0`` on dense samples of
    it (outside the ball of ``exclude_radius``). An estimate, not a certificate.

    Returns:
        ``(c, area_fraction)``: the level and the fraction of domain samples with ``V <= c``.
    """
    gen = torch.Generator().manual_seed(seed)
    dtype = next(vnet.parameters()).dtype
    x = system.domain.sample(n_samples, gen, dtype=dtype)
    b = system.domain.boundary_sample(n_samples // 4, gen, dtype=dtype)
    with torch.no_grad():
        c_boundary = float(vnet(b).min())
    v, vdot, _ = lie_derivative(vnet, system, controller, x)
    v, vdot = v.detach(), vdot.detach()
    bad = (vdot >= 0) & (x.norm(dim=-1) > exclude_radius)
    c_bad = float(v[bad].min()) if bad.any() else float("inf")
    c = min(c_boundary, c_bad)
    frac = float((v < c).double().mean())
    return c, frac

"""The falsifier interface: a problem in, a result (counterexamples, status, statistics) out.

Falsifiers know systems and networks only through small interfaces: a system has ``f(x, u)``
and ``domain``; a V network has ``value_and_grad(x, create_graph)`` and the flag
``positive_definite``; a controller is a callable ``(*, n) -> (*, m)``.
"""
from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from systems import Box
from nlc_registry import ParameterError, Registry

__all__ = ["Status", "Region", "Condition", "Problem", "Result", "Falsifier", "register", "make", "names",
           "dedupe", "search_device"]


class Status(str, enum.Enum):
    """What a falsifier or verifier concluded; the value is a readable message."""

    VERIFIED = "verified"                    # a sound method proved that no violation exists
    COUNTEREXAMPLES = "counterexamples"      # violations were found (points attached)
    NONE_FOUND = "none_found"                # searched within budget, found nothing: proves nothing
    BUDGET_EXHAUSTED = "budget_exhausted"    # stopped by the budget before the search was complete
    UNKNOWN = "unknown"                      # a sound method could neither prove nor refute
    UNAVAILABLE = "unavailable"              # the solver is not installed or failed to run

    def __str__(self):
        return self.value


@dataclass(frozen=True)
class Region:
    """The box ``domain`` minus the open ball of ``exclude_radius`` around the origin,
    optionally intersected with the sublevel set ``{V <= level}`` and with ``{V >= inner_level}``
    (the annulus of a certificate whose inner set ``{V < inner_level}`` is proved otherwise),
    and minus the ellipsoid ``{x^T P x <= gamma}`` of ``exclude_ellipsoid = (P, gamma)`` (a set
    proved otherwise: a certificate's local ellipsoid)."""

    domain: Box
    exclude_radius: float = 0.1
    level: float | None = None
    inner_level: float | None = None
    #: ``falsifiers.coords.Coordinates``: the branch and bound splits boxes of ``z`` with
    #: ``x = T z`` instead of boxes of ``x`` (``None``: the state's own coordinates)
    transform: Any = None
    #: ``(P, gamma)``: ``P`` symmetric positive definite ``(n, n)`` as nested tuples, ``gamma > 0``
    exclude_ellipsoid: Any = None

    def __post_init__(self):
        if not isinstance(self.domain, Box):
            raise ParameterError(f"Region domain must be a systems.Box, got {type(self.domain).__name__}")
        r = self.exclude_radius
        if not isinstance(r, (int, float)) or not math.isfinite(r) or r < 0:
            raise ParameterError(f"exclude_radius must be a number >= 0, got {r!r}")
        if r >= min(min(-a, b) for a, b in zip(self.domain.lower, self.domain.upper)):
            raise ParameterError(f"exclude_radius={r} leaves no room inside the domain {self.domain}; use a smaller radius")
        if self.level is not None and not self.level > 0:
            raise ParameterError(f"level must be > 0 or None, got {self.level!r}")
        if self.inner_level is not None and not (self.inner_level > 0 and (self.level is None or self.inner_level < self.level)):
            raise ParameterError(f"inner_level must be > 0 and below level, got {self.inner_level!r}")
        if self.exclude_ellipsoid is not None:
            try:
                P, gamma = self.exclude_ellipsoid
                P = np.asarray(P, dtype=float)
            except (TypeError, ValueError):
                raise ParameterError("exclude_ellipsoid must be (P, gamma) with P an (n, n) matrix, "
                                     f"got {self.exclude_ellipsoid!r}") from None
            n = self.domain.dim
            if P.shape != (n, n) or not np.array_equal(P, P.T) or not (float(gamma) > 0):
                raise ParameterError(f"exclude_ellipsoid needs a symmetric ({n}, {n}) P and gamma > 0, "
                                     f"got P of shape {P.shape} and gamma {gamma!r}")

    def ellipsoid(self, device=None):
        """``(P as a float64 tensor on device, gamma)`` of ``exclude_ellipsoid``, or ``None``."""
        if self.exclude_ellipsoid is None:
            return None
        P, gamma = self.exclude_ellipsoid
        return torch.as_tensor(np.asarray(P, dtype=float), dtype=torch.float64, device=device), float(gamma)

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """Onto the box, then radially out of the ball."""
        x = self.domain.project(x)
        if self.exclude_radius > 0:
            norm = x.norm(dim=-1, keepdim=True)
            inside = norm < self.exclude_radius
            safe = torch.where(norm > 0, norm, torch.ones_like(norm))
            ray = torch.where(norm > 0, x / safe, torch.ones_like(x) / math.sqrt(x.shape[-1]))
            x = torch.where(inside, ray * self.exclude_radius, x)
            x = self.domain.project(x)
        return x

    def sample(self, n: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
        """Uniform samples of the box outside the ball (rejection), shape ``(n, dim)``."""
        out, have = [], 0
        while have < n:
            x = self.domain.sample(max(2 * (n - have), 64), generator, dtype=dtype)
            x = x[x.norm(dim=-1) >= self.exclude_radius]
            out.append(x)
            have += len(x)
        return torch.cat(out)[:n]

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        inside = self.domain.contains(x) & (x.norm(dim=-1) >= self.exclude_radius)
        e = self.ellipsoid(x.device)
        if e is not None:
            P, gamma = e
            inside = inside & ~(((x.double() @ P) * x.double()).sum(-1) < gamma)
        return inside


def search_device(value) -> torch.device:
    """``value`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, a ``torch.device``) as the device a search
    runs on; a ``ParameterError`` that says what to do where it is not one or is not available."""
    try:
        device = torch.device(value)
    except (RuntimeError, TypeError):
        raise ParameterError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {value!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ParameterError(f"device {value!r}: this torch has no CUDA device (torch.cuda.is_available() is "
                                 "False); install a CUDA build of torch on a machine with a GPU, or use device 'cpu'")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ParameterError(f"device {value!r}: only {torch.cuda.device_count()} CUDA device(s) here")
    elif device.type != "cpu":
        raise ParameterError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {value!r}")
    return device


@dataclass(frozen=True)
class Condition:
    """A violation is ``V'(x) + margin + margin_rate ||x||^2 >= 0``, or, when
    ``check_positivity``, ``V(x) <= 0`` (the canonical Lyapunov risk of eq. 2 needs both)."""

    margin: float = 0.0
    margin_rate: float = 0.0
    check_positivity: bool = False


@dataclass
class Problem:
    """What to falsify: ``system``, ``vnet``, ``controller`` on ``region`` under ``condition``."""

    system: Any
    vnet: Any
    controller: Any
    region: Region
    condition: Condition = field(default_factory=Condition)
    seed: int = 0

    def __post_init__(self):
        n = self.system.n_states
        if getattr(self.vnet, "n_states", n) != n:
            raise ParameterError(f"the V network is built for {self.vnet.n_states} states but the system has {n}; "
                                 f"build it with n_states={n}")
        if getattr(self.controller, "n_inputs", self.system.n_inputs) != self.system.n_inputs:
            raise ParameterError(f"the controller has {self.controller.n_inputs} inputs but the system has "
                                 f"{self.system.n_inputs}")
        if self.region.domain.dim != n:
            raise ParameterError(f"the region has dimension {self.region.domain.dim} but the system has {n} states")

    @property
    def dtype(self):
        return next(self.vnet.parameters()).dtype

    @property
    def device(self) -> torch.device:
        """The device of the networks' tensors (the CPU for networks without any), where a
        search makes and bounds its boxes. A ``ParameterError`` when V and the controller are
        on different devices."""
        nets = [net for net in (self.vnet, self.controller) if hasattr(net, "parameters")]
        found = {t.device for net in nets for t in (*net.parameters(), *net.buffers())}
        if len(found) > 1:
            raise ParameterError(f"the V network and the controller must be on one device, found "
                                 f"{', '.join(sorted(map(str, found)))}: move both with .to(device)")
        return found.pop() if found else torch.device("cpu")

    def violation(self, x: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
        """``(*, n) -> (*,)``: ``>= 0`` exactly where the condition is violated. Differentiable
        in ``x`` (and in the parameters with ``create_graph``)."""
        fx = self.system.f(x, self.controller(x))
        v, vdot = self.vnet.value_and_lie(x, fx)
        return self._condition(x, v, vdot)

    def violation_and_grad(self, x: torch.Tensor):
        """``(violation, d violation / dx)`` at ``x`` ``(N, n)``, both without a graph: the inner
        step of the search falsifiers. Where the V network's Hessian is cheap
        (``vnet.cheap_hessian``) it uses ``grad V' = H_V f + J_f^T grad V`` with ``H_V`` from
        forward-mode jets, and reverse mode through the controller and dynamics only;
        otherwise one reverse pass through the Lie derivative."""
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            if getattr(self.vnet, "cheap_hessian", False):
                v0, g, H = self.vnet.value_grad_hessian(x)
                fx = self.system.f(x, self.controller(x))
                # J_f^T grad V as the gradient of a scalar: the same numbers as grad_outputs=g
                # (the product's backward multiplies g by 1), without the import of sympy that
                # torch's first grad_outputs check costs a process (0.5-0.8 s, benchmarks/README.md)
                (jf_g,) = torch.autograd.grad((fx * g).sum(), x)
                fx = fx.detach()
                dvdot = (H @ fx.unsqueeze(-1)).squeeze(-1) + jf_g
                # values exact, x-gradients exact (not parameter gradients): the condition below
                # is then differentiated by autograd through a few elementwise operations only
                dx = x - x.detach()
                v = v0 + (dx * g).sum(-1)
                vdot = (g * fx).sum(-1) + (dx * dvdot).sum(-1)
            else:
                fx = self.system.f(x, self.controller(x))
                v, vdot = self.vnet.value_and_lie(x, fx)
            out = self._condition(x, v, vdot)
            (grad,) = torch.autograd.grad(out.sum(), x)
        return out.detach(), grad

    def _condition(self, x, v, vdot):
        c = self.condition
        out = vdot + c.margin + c.margin_rate * (x * x).sum(-1)
        if c.check_positivity:
            out = torch.maximum(out, -v)
        if self.region.level is not None:
            out = torch.where(v <= self.region.level, out, torch.full_like(out, -math.inf))
        return out


@dataclass
class Result:
    """What a falsifier found. ``points``: ``(k, n)``; ``violations``: ``(k,)``, each >= 0 except for
    dReal, whose points are samples of a delta-sat box (the box is the evidence, not each point)."""

    status: Status
    points: torch.Tensor
    violations: torch.Tensor
    stats: dict = field(default_factory=dict)
    message: str = ""
    #: a sound verifier's ``unknown``: the boxes it left undecided, ``(K, 2, n)`` lower/upper
    #: corners of the state (``None`` for other outcomes and other methods)
    unproved: torch.Tensor | None = None
    #: the same boxes in the search's own coordinates (``z`` where the region has a transform,
    #: else the state's), which the problem's bounds take; set with ``unproved``. Every box of
    #: the region that the search did not prove is among them (a search that stops on its
    #: budget keeps its whole frontier), so V's least lower bound on them is a level below
    #: which the search proved the region's sublevel set (``nlc.certificate``)
    searched: torch.Tensor | None = None

    @property
    def found(self) -> bool:
        return len(self.points) > 0

    def summary(self) -> dict:
        return {"status": str(self.status), "n_counterexamples": len(self.points),
                "worst_violation": float(self.violations.max()) if self.found else None,
                "message": self.message, **self.stats}


class Falsifier:
    """Base class: ``__call__(problem, warm_starts=None) -> Result``."""

    sound = False  # whether "verified" may be returned

    def unavailable_reason(self) -> str | None:
        """``None`` when the method can run here, else what to install (checked before a run)."""
        return None

    def __call__(self, problem: Problem, warm_starts: torch.Tensor | None = None) -> Result:
        t0 = time.perf_counter()
        result = self._run(problem, warm_starts)
        result.stats.setdefault("wall_time_s", time.perf_counter() - t0)
        if result.status == Status.VERIFIED and not self.sound:
            raise AssertionError(f"{type(self).__name__} is not sound and may not return 'verified'")
        return result

    def _run(self, problem: Problem, warm_starts):
        raise NotImplementedError(f"{type(self).__name__} must implement _run(problem, warm_starts) -> Result")


def dedupe(points: torch.Tensor, values: torch.Tensor, tol: float, max_points: int | None = None):
    """Keep the worst point per cell of side ``tol`` (voxel hashing), worst first."""
    if len(points) == 0:
        return points, values
    order = torch.argsort(values, descending=True)
    points, values = points[order], values[order]
    cells = torch.floor(points / tol).long()
    cells = cells - cells.min(0).values
    span = cells.max(0).values + 1
    if float(torch.prod(span.double())) < 2.0 ** 62:
        # one integer key per cell (mixed radix): 1-D unique is much faster than unique(dim=0)
        radix = torch.cumprod(torch.cat([span.new_ones(1), span[:-1]]), 0)
        _, inverse = torch.unique((cells * radix).sum(-1), return_inverse=True)
    else:
        _, inverse = torch.unique(cells, dim=0, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), len(points), dtype=torch.long)
    first.scatter_reduce_(0, inverse, torch.arange(len(points)), reduce="amin")
    keep = torch.sort(first).values
    points, values = points[keep], values[keep]
    if max_points is not None:
        points, values = points[:max_points], values[:max_points]
    return points, values


_REGISTRY: Registry[Falsifier] = Registry("falsifier")
register = _REGISTRY.register


def names() -> list[str]:
    return _REGISTRY.names()


def make(name: str, **params) -> Falsifier:
    f = _REGISTRY.make(name, **params)
    f.spec = {"name": name, "params": params}
    return f


def parameters(name: str) -> dict:
    return _REGISTRY.parameters(name)

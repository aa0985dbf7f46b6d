"""The ``System`` interface and the box domain."""
from __future__ import annotations

import abc
import copy
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from .expr import TORCH
from nlc_registry import ParameterError, Registry

__all__ = ["Box", "System", "SYSTEMS", "register"]


def _as_bounds(values, what: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in np.atleast_1d(np.asarray(values, dtype=float)))
    except (TypeError, ValueError):
        raise ParameterError(f"{what} must be a sequence of numbers, got {values!r}") from None
    return out


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``{x : lower <= x <= upper}``.

    Arguments:
        lower: lower bounds, one per coordinate.
        upper: upper bounds, one per coordinate; each must exceed its lower bound.
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def __post_init__(self):
        lo = _as_bounds(self.lower, "Box lower")
        hi = _as_bounds(self.upper, "Box upper")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        if len(lo) != len(hi):
            raise ParameterError(f"Box lower has {len(lo)} entries but upper has {len(hi)}; give one pair per coordinate")
        for i, (a, b) in enumerate(zip(lo, hi)):
            if not (math.isfinite(a) and math.isfinite(b)) or not a < b:
                raise ParameterError(
                    f"Box coordinate {i}: expected finite lower < upper, got lower={a}, upper={b}; "
                    "swap or widen the bounds")

    @classmethod
    def symmetric(cls, half_widths: Sequence[float] | float, n: int | None = None) -> "Box":
        hw = [float(half_widths)] * n if n is not None else [float(h) for h in half_widths]
        return cls(tuple(-h for h in hw), tuple(hw))

    @property
    def dim(self) -> int:
        return len(self.lower)

    def tensors(self, dtype=torch.float64, device=None):
        lo = torch.tensor(self.lower, dtype=dtype, device=device)
        hi = torch.tensor(self.upper, dtype=dtype, device=device)
        return lo, hi

    def volume(self) -> float:
        return float(np.prod(np.subtract(self.upper, self.lower)))

    def sample(self, n: int, generator: torch.Generator | None = None, dtype=torch.float64, device=None):
        """Uniform samples, shape ``(n, dim)``."""
        lo, hi = self.tensors(dtype, device)
        r = torch.rand(n, self.dim, generator=generator, dtype=dtype)  # CPU generator: same draws on any device
        return lo + (hi - lo) * r.to(device=lo.device)

    def inner_radius(self) -> float:
        """The radius of the largest ball around the origin inside the box (0 if the box does not
        hold the origin inside)."""
        return max(0.0, min(min(-a, b) for a, b in zip(self.lower, self.upper)))

    def radial_sample(self, n: int, r_min: float, r_max: float, generator: torch.Generator | None = None,
                      dtype=torch.float64) -> torch.Tensor:
        """``n`` states ``r u`` around the origin, ``u`` uniform on the sphere and ``r``
        log-uniform in ``[r_min, r_max]`` (every scale its share, where uniform samples of a box
        in 4-6 states almost never come near 0), projected onto the box; shape ``(n, dim)``."""
        if not (0 < r_min <= r_max and math.isfinite(r_max)):
            raise ParameterError(f"radial_sample needs 0 < r_min <= r_max, got {r_min!r} and {r_max!r}")
        d = torch.randn(n, self.dim, generator=generator, dtype=dtype)
        r = r_min * (r_max / r_min) ** torch.rand(n, 1, generator=generator, dtype=dtype)
        return self.project(r * d / d.norm(dim=-1, keepdim=True))

    def boundary_sample(self, n: int, generator: torch.Generator | None = None, dtype=torch.float64) -> torch.Tensor:
        """Uniform samples of the box with one coordinate pinned to a face, shape ``(n, dim)``."""
        lo, hi = self.tensors(dtype)
        b = self.sample(n, generator, dtype=dtype)
        face = torch.randint(0, self.dim, (n,), generator=generator)
        side = torch.randint(0, 2, (n,), generator=generator).bool()
        b[torch.arange(n), face] = torch.where(side, hi[face], lo[face])
        return b

    def grid(self, points_per_axis: int, dtype=torch.float64, device=None):
        """A regular grid including the bounds, shape ``(points_per_axis ** dim, dim)``."""
        axes = [torch.linspace(a, b, points_per_axis, dtype=dtype, device=device)
                for a, b in zip(self.lower, self.upper)]
        mesh = torch.meshgrid(*axes, indexing="ij")
        return torch.stack([m.reshape(-1) for m in mesh], dim=-1)

    def contains(self, x: torch.Tensor, strict: bool = False) -> torch.Tensor:
        lo, hi = self.tensors(x.dtype, x.device)
        if strict:
            return ((x > lo) & (x < hi)).all(dim=-1)
        return ((x >= lo) & (x <= hi)).all(dim=-1)

    def project(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = self.tensors(x.dtype, x.device)
        return torch.maximum(torch.minimum(x, hi), lo)


class System(abc.ABC):
    """A controlled system ``x' = f(x, u)`` with an equilibrium at ``x = 0, u = 0``.

    ``n_inputs = 0`` is an autonomous system ``x' = f(x)``: ``u`` then has shape ``(*, 0)``
    (and is the empty list in ``f_symbolic``), and runs use the ``none`` controller.

    Subclasses set ``n_states``, ``n_inputs`` and ``domain`` (a :class:`Box`), optionally
    ``input_bounds`` (a :class:`Box` or ``None`` for unbounded inputs), and implement

    - ``f_symbolic(x, u, ops)``: the equations written once against the namespace of
      ``systems.expr`` (``x`` and ``u`` are lists of scalars; return a list of ``n`` scalars);
    - optionally ``f(x, u)``: torch, batched over leading dimensions, ``(*, n), (*, m) -> (*, n)``,
      any float dtype and device. Without it, ``f`` is ``f_symbolic`` in the torch namespace,
      so the function simulated and trained on is the one the verifier proves things about.

    A certificate is a statement about ``f_symbolic``; ``systems.check_system`` and the
    certificate's premises test that a hand-written ``f`` agrees with it on sampled points. Register a subclass with
    ``@systems.register("name")`` to make it available by name and to the shared tests.
    """

    n_states: int
    n_inputs: int
    domain: Box
    input_bounds: Box | None = None
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()

    def f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Dynamics, ``(*, n), (*, m) -> (*, n)``: ``f_symbolic`` in the torch namespace unless
        a subclass writes its own (faster) torch form."""
        return self.f_vector(x, u, TORCH)

    @abc.abstractmethod
    def f_symbolic(self, x: list, u: list, ops) -> list:
        """The same dynamics against an operation namespace; lists of scalars in and out."""

    # -- derived -----------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return getattr(type(self), "registry_name", type(self).__name__)

    def params(self) -> dict:
        """The constructor parameters of this instance (saved with every run)."""
        return dict(getattr(self, "_params", {}))

    def f_vector(self, x, u, ops):
        """``f_symbolic`` on vectors of the namespace ``ops``: ``(*, n), (*, m) -> (*, n)``."""
        return ops.stack(self.f_symbolic(ops.unstack(x), ops.unstack(u), ops))

    def saturate(self, u: torch.Tensor) -> torch.Tensor:
        if self.input_bounds is None:
            return u
        return self.input_bounds.project(u)

    def linearize(self, dtype=torch.float64) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)`` with ``A = df/dx(0, 0)``, ``B = df/du(0, 0)``, by autograd."""
        x0 = torch.zeros(self.n_states, dtype=dtype)
        u0 = torch.zeros(self.n_inputs, dtype=dtype)
        a, b = torch.autograd.functional.jacobian(self.f, (x0, u0))
        return a.detach().numpy().copy(), b.detach().numpy().copy()

    def linearize_closed_loop(self, controller, dtype=torch.float64) -> np.ndarray:
        """``d/dx f(x, u(x))`` at ``x = 0`` by autograd, for a callable ``controller`` that maps
        ``(*, n)`` states to ``(*, m)`` inputs in ``dtype`` (a float64 copy of a network, say)."""
        x0 = torch.zeros(self.n_states, dtype=dtype)
        a = torch.autograd.functional.jacobian(lambda z: self.f(z, controller(z)), x0)
        return a.detach().numpy().copy()

    def closed_loop(self, x: torch.Tensor, controller) -> torch.Tensor:
        """``f(x, u(x))``, ``(*, n) -> (*, n)``."""
        return self.f(x, controller(x))

    def with_domain(self, box: Box) -> "System":
        """A copy of this system on the box ``box`` (symmetric about the origin), recorded in
        its :meth:`params` as half-widths, so that a saved run rebuilds it:
        ``systems.make(name, domain=[h1, ...])`` takes ``domain`` for every system."""
        if not isinstance(box, Box) or box.dim != self.n_states or box.lower != tuple(-h for h in box.upper):
            raise ParameterError(f"{self.name}: the domain must be a Box of {self.n_states} coordinates "
                                 f"symmetric about the origin, got {box!r}")
        out = copy.copy(self)
        out.domain = box
        out._params = {**self.params(), "domain": list(box.upper)}
        return out

    def f_symbolic_torch(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.f_vector(x, u, TORCH)

    def __repr__(self):
        p = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        return f"{type(self).__name__}({p})"


#: the system registry (``systems.make``, ``systems.names``); here rather than in the package's
#: ``__init__`` so that the modules that register systems do not import the package they belong to
SYSTEMS: Registry[System] = Registry("system")
register = SYSTEMS.register

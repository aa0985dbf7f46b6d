"""Lyapunov-function networks ``V: (*, n) -> (*,)``, found by name.

Every V network is a ``torch.nn.Module`` with

- ``forward(x) -> V`` of shape ``(*,)``, ``V(0) = 0`` exactly;
- ``grad(x, create_graph=False) -> dV/dx`` of shape ``(*, n)`` (one reverse pass);
- ``symbolic(x, ops)``: the same function against a namespace of ``systems.expr`` (``x`` a
  vector), which interval, sympy and dReal back ends evaluate;
- class flags ``positive_definite`` and ``single_critical_point``: whether the property holds
  for every value of the parameters (structurally), not whether it holds now.

Example:
    >>> import nlc.vnets
    >>> v = nlc.vnets.make("polarnet", 2)
    >>> v(torch.zeros(3, 2)).shape
    torch.Size([3])
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from nlc_registry import ParameterError, Registry
from .nets import MLP, check_dim, positive_int, tanh

__all__ = ["VNet", "PolarNet", "MonotoneMap", "MLPV", "LyapunovNet", "QuadraticForm", "SumOfTwoETH",
           "Quadratic", "names", "make", "register", "FORWARD_CHUNK", "in_pieces"]

_REGISTRY: Registry["VNet"] = Registry("V network")
register = _REGISTRY.register


def names() -> list[str]:
    return _REGISTRY.names()


def make(name: str, n_states: int, **params) -> "VNet":
    """Build the V network ``name`` for ``n_states`` states; ``params`` are its keyword options."""
    positive_int("n_states", n_states)
    net = _REGISTRY.make(name, n_states, **params)
    net.spec = {"name": name, "n_states": n_states, "params": params}
    return net


def parameters(name: str) -> dict:
    return {k: v for k, v in _REGISTRY.parameters(name).items() if k != "n_states"}


#: rows of a CPU forward without autograd evaluated at a time (more than twice as many are split):
#: a hidden layer of 200,000 states and width 12 is 19 MB, out of the caches, and the card's V on
#: 200,000 states took 552-748 ms at once against 136-148 ms in pieces of 8,192 (benchmarks/README.md,
#: "V in cache-sized pieces"). The numbers are the same up to the rounding of matrix products,
#: whose blocking depends on the number of rows anyway (tests/test_vnets.py: 1e-13)
FORWARD_CHUNK = 8192


def in_pieces(x: torch.Tensor) -> bool:
    """Whether a batch ``(N, n)`` is evaluated in pieces of :data:`FORWARD_CHUNK` rows where no
    graph is built: on the CPU, with more than twice that many rows."""
    return x.dim() == 2 and len(x) > 2 * FORWARD_CHUNK and x.device.type == "cpu"


class VNet(nn.Module):
    """Base class: subclasses implement ``_forward`` (torch) and ``symbolic`` (namespace)."""

    positive_definite: bool = False
    single_critical_point: bool = False
    #: whether ``V(x) = ||Psi(x)||^2`` for a bijection ``Psi`` of ``R^n`` whose inverse has a
    #: symbolic form (:meth:`preimage_symbolic`): then ``{V <= c}`` is the image of a ball
    norm_of_flow: bool = False
    #: whether :meth:`value_grad_hessian` is cheaper than a reverse pass over the Lie derivative
    #: (then PGD's inner step uses it, see ``falsifiers.Problem.violation_and_grad``)
    cheap_hessian: bool = False

    def __init__(self, n_states: int):
        super().__init__()
        self.n_states = positive_int("n_states", n_states)

    #: the methods that compute V or its derivatives by a route of their own, not through forward
    FAST_PATHS = ("value_and_lie", "value_grad_hessian")

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # a subclass that changes the function (_forward) but not a parent's fast path would
        # train and falsify one V and verify another: it gets the generic autograd paths back
        if "_forward" in cls.__dict__:
            for name in VNet.FAST_PATHS:
                if name not in cls.__dict__:
                    setattr(cls, name, getattr(VNet, name))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_dim(x, self.n_states, type(self).__name__)
        if not torch.is_grad_enabled() and in_pieces(x):
            # V is a function of each row alone: the same function, in cache-sized pieces
            return torch.cat([self._forward(part) for part in x.split(FORWARD_CHUNK)])
        return self._forward(x)

    def _forward(self, x):
        raise NotImplementedError(f"{type(self).__name__} must implement _forward(x) -> V of shape (*,)")

    def symbolic(self, x, ops):
        raise NotImplementedError(f"{type(self).__name__} has no symbolic form: the interval verifier and dReal "
                                  "need symbolic(x, ops) written against systems.expr")

    def preimage_symbolic(self, z, ops):
        """``x = Psi^{-1}(z)`` in the namespace ``ops`` where :attr:`norm_of_flow` (so ``V(x) =
        ||z||^2`` and ``{V <= c}`` is the image of the ball ``||z||^2 <= c``, which
        ``nlc.certificate`` encloses to prove a sublevel set inside the domain)."""
        raise NotImplementedError(f"{type(self).__name__} is not the norm of a flow (norm_of_flow is False)")

    def grad(self, x: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
        """``dV/dx``, ``(*, n) -> (*, n)``."""
        return self.value_and_grad(x, create_graph)[1]

    def value_and_lie(self, x: torch.Tensor, direction: torch.Tensor):
        """``(V(x), dV/dx . direction)``, shapes ``(*,)``, ``(*,)``; differentiable in ``x``,
        ``direction`` and the parameters (the Lie derivative ``V'`` when ``direction = f``)."""
        v, g = self.value_and_grad(x, create_graph=True)
        return v, (g * direction).sum(-1)

    def value_grad_hessian(self, x: torch.Tensor):
        """``(V, dV/dx, d2V/dx2)``, shapes ``(N,)``, ``(N, n)``, ``(N, n, n)``, without a graph.
        This default takes ``n + 1`` reverse passes; a network with a cheaper forward-mode rule
        overrides it."""
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            v = self(x)
            (g,) = torch.autograd.grad(v.sum(), x, create_graph=True)
            rows = [torch.autograd.grad(g[:, j].sum(), x, retain_graph=j < self.n_states - 1)[0]
                    for j in range(self.n_states)]
        return v.detach(), g.detach(), torch.stack(rows, dim=-2)

    def value_and_grad(self, x: torch.Tensor, create_graph: bool = False):
        """``(V, dV/dx)``, shapes ``(*,)`` and ``(*, n)``, from one forward and one reverse pass."""
        with torch.enable_grad():
            if not x.requires_grad:
                x = x.detach().requires_grad_(True)
            v = self(x)
            (g,) = torch.autograd.grad(v.sum(), x, create_graph=create_graph)
        if not create_graph:
            v = v.detach()
        return v, g


# -- PolarNet ---------------------------------------------------------------------------------
class _Coupling(nn.Module):
    """One affine coupling layer ``(a, b) -> (a, exp(f_s(a)) * b + f_t(a))`` (paper eq. 6)."""

    def __init__(self, n: int, k: int, keep_low: bool, width: int, depth: int):
        super().__init__()
        self.n, self.k, self.keep_low = n, k, keep_low
        n_keep, n_move = (k, n - k) if keep_low else (n - k, k)
        hidden = [width] * depth
        self.f_s = MLP([n_keep, *hidden, n_move], bias=True)
        self.f_t = MLP([n_keep, *hidden, n_move], bias=False)  # zero at zero: Psi(0) = 0

    def _split(self, y, ops=None):
        if ops is None:
            low, high = y[..., : self.k], y[..., self.k:]
        else:
            low, high = ops.take(y, range(self.k)), ops.take(y, range(self.k, self.n))
        return (low, high) if self.keep_low else (high, low)

    def _join(self, keep, moved, ops=None):
        parts = [keep, moved] if self.keep_low else [moved, keep]
        return torch.cat(parts, dim=-1) if ops is None else ops.cat(parts)

    def forward(self, y):
        a, b = self._split(y)
        return self._join(a, torch.exp(self.f_s(a)) * b + self.f_t(a))

    def jvp(self, y, dy):
        a, b = self._split(y)
        da, db = self._split(dy)
        s, ds = self.f_s.jvp(a, da)
        t, dt = self.f_t.jvp(a, da)
        e = torch.exp(s)
        return self._join(a, e * b + t), self._join(da, e * (ds * b + db) + dt)

    def jet2(self, y, y1, y2):
        """Second-order jets in the original state ``x``: ``y`` ``(N, n)``, ``y1[j] = dy/dx_j``
        ``(n, N, n)``, ``y2[j, l]`` ``(n, n, N, n)``; returns the output's jets."""
        (a, b), (a1, b1), (a2, b2) = self._split(y), self._split(y1), self._split(y2)
        s, s1, s2 = _compose(self.f_s.jet2(a), a1, a2)
        t, t1, t2 = _compose(self.f_t.jet2(a), a1, a2)
        e = torch.exp(s)
        e1 = e * s1
        e2 = e * (s2 + s1[:, None] * s1[None, :])
        m = e * b + t
        m1 = e1 * b + e * b1 + t1
        m2 = e2 * b + e1[:, None] * b1[None, :] + b1[:, None] * e1[None, :] + e * b2 + t2
        return self._join(a, m), self._join(a1, m1), self._join(a2, m2)

    def inverse(self, z):
        return self.inverse_logdet(z)[0]

    def inverse_logdet(self, z):
        """``(inverse(z), log |det D inverse(z)|)``: the inverse is triangular, with the diagonal
        ``exp(-f_s(a))`` on the moved half and 1 on the kept one."""
        a, b = self._split(z)
        s = self.f_s(a)
        return self._join(a, (b - self.f_t(a)) * torch.exp(-s)), -s.sum(-1)

    def symbolic(self, y, ops):
        a, b = self._split(y, ops)
        return self._join(a, ops.exp(self.f_s.symbolic(a, ops)) * b + self.f_t.symbolic(a, ops), ops)

    def inverse_symbolic(self, z, ops):
        """:meth:`inverse` in the namespace ``ops``: in real arithmetic the exact inverse of
        :meth:`symbolic` (the kept half is unchanged, so ``f_s`` and ``f_t`` see the same input)."""
        a, b = self._split(z, ops)
        return self._join(a, (b - self.f_t.symbolic(a, ops)) * ops.exp(-self.f_s.symbolic(a, ops)), ops)


def _compose(outer, x1, x2):
    """Chain rule for second-order jets. ``outer = (f, Df, D2f)`` is ``f(a)`` with derivatives in
    ``a`` (``(k, N, m)``, ``(k, k, N, m)``, from :meth:`MLP.jet2`); ``x1`` ``(n, N, k)`` and
    ``x2`` ``(n, n, N, k)`` are ``a``'s derivatives in ``x``. Returns ``f``'s jets in ``x``."""
    f, df, d2f = outer
    d1 = torch.einsum("pNm,jNp->jNm", df, x1)
    d2 = torch.einsum("pqNm,jNp,lNq->jlNm", d2f, x1, x1) + torch.einsum("pNm,jlNp->jlNm", df, x2)
    return f, d1, d2


class MonotoneMap(nn.Module):
    r"""Strictly increasing, zero-crossing smooth ``psi: R -> R`` (PolarNet's map for ``n = 1``).

    ``psi(x) = e^a x + sum_j e^{c_j} (tanh(e^{w_j} x + b_j) - tanh(b_j))``: every term has the
    sign of ``x`` and ``psi' >= e^a > 0``, so ``psi`` is a diffeomorphism of ``R`` with
    ``|psi(x)| >= e^a |x|`` and ``V = psi^2`` is proper with one critical point. Coupling
    layers need ``n >= 2``; this is their one-dimensional stand-in.
    """

    def __init__(self, width: int):
        super().__init__()
        self.log_slope = nn.Parameter(torch.zeros(()))
        self.log_amp = nn.Parameter(torch.randn(width) * 0.5 - 1.0)
        self.log_w = nn.Parameter(torch.randn(width) * 0.5 + 0.5)
        self.shift = nn.Parameter(torch.randn(width))

    def forward(self, x):  # (*, 1) -> (*, 1)
        w, amp = self.log_w.exp(), self.log_amp.exp()
        t = tanh(x * w + self.shift) - tanh(self.shift)
        return x * self.log_slope.exp() + (t * amp).sum(-1, keepdim=True)

    def inverse(self, z, iters: int = 80):
        lo = -z.abs() / self.log_slope.exp()
        hi = z.abs() / self.log_slope.exp()
        for _ in range(iters):  # bisection: |psi(x)| >= e^a |x| brackets the root
            mid = 0.5 * (lo + hi)
            above = self.forward(mid) > z
            hi, lo = torch.where(above, mid, hi), torch.where(above, lo, mid)
        return 0.5 * (lo + hi)

    def symbolic(self, x, ops):
        d = lambda p: p.detach().double().cpu().numpy()
        w, amp, shift = np.exp(d(self.log_w)), np.exp(d(self.log_amp)), d(self.shift)
        bumps = lambda z, o: o.linear(o.tanh(o.linear(z, w[:, None], shift)), amp[None, :])
        return ops.centred(bumps, x) + ops.linear(x, np.array([[math.exp(float(d(self.log_slope)))]]))


@register("polarnet")
class PolarNet(VNet):
    r"""PolarNet: ``V(x) = ||Psi(x)||^2`` with ``Psi`` an affine-coupling flow (paper eq. 6, 14).

    ``Psi`` is ``layers`` coupling layers; the state is split evenly (``k = n // 2``; the larger
    half is the upper one for odd ``n``) and the kept half alternates, the first layer moving
    the lower half (eq. 14). ``f_s`` and ``f_t`` are tanh MLPs with ``depth`` hidden layers of
    ``width`` and an identity last layer; ``f_t`` has no bias, so ``Psi(0) = 0``. ``Psi`` is a
    diffeomorphism for any finite parameters, hence ``V`` is positive definite, proper and has
    exactly one critical point (Theorem 2). For ``n = 1`` ``Psi`` is a :class:`MonotoneMap`.

    Arguments:
        n_states: state dimension ``n``.
        layers: number of coupling layers ``L`` (paper: 4).
        width: hidden width of ``f_s``, ``f_t`` (paper: 12).
        depth: hidden layers of ``f_s``, ``f_t`` (paper: 2).

    References:
        Zhong et al., PolarNet, Section 3.1 and 4.1.
    """

    positive_definite = True
    single_critical_point = True

    def __init__(self, n_states: int, layers: int = 4, width: int = 12, depth: int = 2):
        super().__init__(n_states)
        positive_int("polarnet layers", layers), positive_int("polarnet width", width)
        positive_int("polarnet depth", depth)
        # for n = 2 every coupling keeps one coordinate, so each f_s/f_t jet is 3 channels
        # (MLP.jet2) against 4 for reverse-over-forward plus autograd's graph
        self.cheap_hessian = n_states == 2
        self.norm_of_flow = n_states >= 2  # coupling layers invert in closed form (MonotoneMap does not)
        if n_states == 1:
            self.flow = nn.ModuleList([MonotoneMap(width)])
        else:
            k = n_states // 2
            self.flow = nn.ModuleList(_Coupling(n_states, k, keep_low=(l % 2 == 1), width=width, depth=depth)
                                      for l in range(layers))

    def psi(self, x: torch.Tensor) -> torch.Tensor:
        """``Psi(x)``, ``(*, n) -> (*, n)``."""
        check_dim(x, self.n_states, "PolarNet.psi")
        for layer in self.flow:
            x = layer(x)
        return x

    def psi_inverse(self, z: torch.Tensor) -> torch.Tensor:
        """``Psi^{-1}(z)`` (paper eq. 7), ``(*, n) -> (*, n)``."""
        check_dim(z, self.n_states, "PolarNet.psi_inverse")
        for layer in reversed(self.flow):
            z = layer.inverse(z)
        return z

    def psi_inverse_logdet(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Psi^{-1}(z), log |det D Psi^{-1}(z)|)``, ``(*, n) -> (*, n), (*,)``, for ``n >= 2``.
        A coupling's inverse ``b = (b' - f_t(a)) exp(-f_s(a))`` is triangular with the diagonal
        ``exp(-f_s(a))`` on the moved half, so each layer adds ``-sum f_s(a)``."""
        check_dim(z, self.n_states, "PolarNet.psi_inverse_logdet")
        if not self.norm_of_flow:
            raise ParameterError("psi_inverse_logdet needs coupling layers (n_states >= 2)")
        logdet = torch.zeros(z.shape[:-1], dtype=z.dtype, device=z.device)
        for layer in reversed(self.flow):
            z, step = layer.inverse_logdet(z)
            logdet = logdet + step
        return z, logdet

    def _forward(self, x):
        z = self.psi(x)
        return (z * z).sum(-1)

    def value_and_lie(self, x, direction):
        # forward mode through the flow: V' = 2 Psi . (DPsi f), one pass instead of a double backward
        check_dim(x, self.n_states, "PolarNet")
        if self.n_states == 1:
            return super().value_and_lie(x, direction)
        z, dz = x, direction
        for layer in self.flow:
            z, dz = layer.jvp(z, dz)
        return (z * z).sum(-1), 2 * (z * dz).sum(-1)

    def value_grad_hessian(self, x):
        """Forward-mode second-order jets through the flow (no autograd graph): with
        ``z = Psi(x)``, ``dV = 2 J^T z`` and ``d2V = 2 (J^T J + sum_i z_i d2z_i)``."""
        if self.n_states == 1:
            return super().value_grad_hessian(x)
        check_dim(x, self.n_states, "PolarNet")
        n, N = self.n_states, x.shape[0]
        with torch.no_grad():
            z = x
            z1 = torch.eye(n, dtype=x.dtype, device=x.device)[:, None, :].expand(n, N, n)
            z2 = torch.zeros(n, n, N, n, dtype=x.dtype, device=x.device)
            for layer in self.flow:
                z, z1, z2 = layer.jet2(z, z1, z2)
            g = 2.0 * (z * z1).sum(-1)
            H = 2.0 * ((z1[:, None] * z1[None, :]).sum(-1) + (z * z2).sum(-1))
        return (z * z).sum(-1), g.T, H.permute(2, 0, 1)

    def symbolic(self, x, ops):
        # each coupling layer's relaxation error becomes a symbol of its own (systems.expr
        # track): it then cancels through the next layers' linear maps instead of being
        # multiplied by their absolute weights. On the committed 4-state certificate: 200,194
        # boxes against 462,020 (benchmarks/README.md, "Remainders made symbols")
        for layer in self.flow:
            x = ops.track(layer.symbolic(x, ops))
        return ops.sum(x * x)

    def preimage_symbolic(self, z, ops):
        if not self.norm_of_flow:
            return super().preimage_symbolic(z, ops)
        for layer in reversed(self.flow):
            z = ops.track(layer.inverse_symbolic(z, ops))
        return z


# -- baselines --------------------------------------------------------------------------------
@register("mlp")
class MLPV(VNet):
    r"""Plain MLP candidate ``V(x) = h(x) - h(0)`` (Chang et al. 2019 style; paper Sec. 4.2 (i)).

    ``h`` is a tanh MLP with ``depth`` hidden layers of ``width`` (paper: 3 x 64). Subtracting
    ``h(0)`` makes ``V(0) = 0`` exactly; positivity is left to the loss (eq. 2).
    """

    def __init__(self, n_states: int, width: int = 64, depth: int = 3):
        super().__init__(n_states)
        self.h = MLP([n_states, *[positive_int("mlp width", width)] * positive_int("mlp depth", depth), 1],
                     last_bias=False)

    def _forward(self, x):
        h0 = self.h(torch.zeros(self.n_states, dtype=x.dtype, device=x.device))
        return (self.h(x) - h0).squeeze(-1)

    def symbolic(self, x, ops):
        return ops.sum(ops.centred(self.h.symbolic, x))


@register("lyapunov_net")
class LyapunovNet(VNet):
    r"""Lyapunov-Net: ``V(x) = |h(x) - h(0)| + gamma ||x||^2`` (Gaby et al. 2022; paper Sec. 4.2 (ii)).

    Arguments:
        width, depth: hidden layers of ``h`` (paper: 3 x 64, tanh).
        gamma: weight of the quadratic term (paper: 1e-2).
    """

    positive_definite = True

    def __init__(self, n_states: int, width: int = 64, depth: int = 3, gamma: float = 1e-2):
        super().__init__(n_states)
        if not (isinstance(gamma, (int, float)) and gamma > 0):
            raise ParameterError(f"lyapunov_net gamma must be a number > 0, got {gamma!r}")
        self.gamma = float(gamma)
        self.h = MLP([n_states, *[positive_int("width", width)] * positive_int("depth", depth), 1], last_bias=False)

    def _forward(self, x):
        h0 = self.h(torch.zeros(self.n_states, dtype=x.dtype, device=x.device))
        return (self.h(x) - h0).abs().squeeze(-1) + self.gamma * (x * x).sum(-1)

    def symbolic(self, x, ops):
        return ops.abs(ops.sum(ops.centred(self.h.symbolic, x))) + self.gamma * ops.sum(x * x)


@register("quadratic_form")
class QuadraticForm(VNet):
    r"""Wei et al. 2025: ``V(x) = beta/2 x^T x + 1/2 ||phi(x)||^2``, ``phi`` a bias-free tanh MLP.

    Arguments:
        width, depth: hidden layers of ``phi`` (paper: 3 x 64), whose last layer is linear
            with ``out_features`` outputs.
        beta: weight of the quadratic term (paper: 1e-6; Wei et al.'s code: 0.1).
    """

    positive_definite = True

    def __init__(self, n_states: int, width: int = 64, depth: int = 3, out_features: int = 64, beta: float = 1e-6):
        super().__init__(n_states)
        if not (isinstance(beta, (int, float)) and beta > 0):
            raise ParameterError(f"quadratic_form beta must be a number > 0, got {beta!r}")
        self.beta = float(beta)
        self.phi = MLP([n_states, *[positive_int("width", width)] * positive_int("depth", depth),
                        positive_int("out_features", out_features)], bias=False)

    def _forward(self, x):
        p = self.phi(x)
        return 0.5 * self.beta * (x * x).sum(-1) + 0.5 * (p * p).sum(-1)

    def symbolic(self, x, ops):
        p = self.phi.symbolic(x, ops)
        return 0.5 * self.beta * ops.sum(x * x) + 0.5 * ops.sum(p * p)


class _ETHLayer(nn.Module):
    """Richards et al. 2018 layer: ``W = [G1^T G1 + eps I; G2]`` has full column rank."""

    def __init__(self, d_in: int, d_out: int, eps: float):
        super().__init__()
        if d_out < d_in:
            raise ParameterError(f"sos_eth widths must not decrease, got a layer {d_in} -> {d_out}")
        self.eps = eps
        self.g1 = nn.Parameter(torch.randn(d_in, d_in) / math.sqrt(d_in))
        self.g2 = nn.Parameter(torch.randn(d_out - d_in, d_in) / math.sqrt(d_in)) if d_out > d_in else None

    def weight(self):
        eye = torch.eye(self.g1.shape[1], dtype=self.g1.dtype, device=self.g1.device)
        square = self.g1.T @ self.g1 + self.eps * eye
        return square if self.g2 is None else torch.cat([square, self.g2], dim=0)


@register("sos_eth")
class SumOfTwoETH(VNet):
    r"""Wei et al. 2023 "sum of two ETH": ``V = ||L x||^2 + eps ||x||^2 + ||phi(x)||^2``.

    ``L`` is lower triangular; ``phi`` is a bias-free tanh network whose layers are Richards et
    al.'s positive-definite construction, so ``phi(x) = 0`` only at ``x = 0``.

    Arguments:
        widths: layer widths of ``phi`` (non-decreasing, first >= n; default [64, 64, 64]).
        eps: the ``1e-6`` of both terms.
    """

    positive_definite = True

    def __init__(self, n_states: int, widths=(64, 64, 64), eps: float = 1e-6):
        super().__init__(n_states)
        self.eps = float(eps)
        sizes = [n_states, *[positive_int("sos_eth width", int(w)) for w in widths]]
        self.layers = nn.ModuleList(_ETHLayer(a, b, self.eps) for a, b in zip(sizes[:-1], sizes[1:]))
        self.L = nn.Parameter(torch.eye(n_states) * 0.1)

    def _lower(self):
        return torch.tril(self.L)

    def _forward(self, x):
        lx = x @ self._lower().T
        h = x
        for layer in self.layers:
            h = tanh(h @ layer.weight().T)
        return (lx * lx).sum(-1) + self.eps * (x * x).sum(-1) + (h * h).sum(-1)

    def symbolic(self, x, ops):
        d = lambda t: t.detach().double().cpu().numpy()
        lx = ops.linear(x, d(self._lower()))
        h = x
        for layer in self.layers:
            h = ops.tanh(ops.linear(h, d(layer.weight())))
        return ops.sum(lx * lx) + self.eps * ops.sum(x * x) + ops.sum(h * h)


@register("quadratic")
class Quadratic(VNet):
    r"""``V(x) = x^T P x`` with ``P = L L^T + eps I`` positive definite (``L`` lower triangular).

    Arguments:
        P: an initial positive-definite matrix (e.g. ``nlc.lqr.lyapunov_lmi``); identity if omitted.
        eps: the floor on the eigenvalues of ``P``.
    """

    positive_definite = True
    single_critical_point = True

    def __init__(self, n_states: int, P=None, eps: float = 1e-6):
        super().__init__(n_states)
        self.eps = float(eps)
        if P is None:
            L = torch.eye(n_states)
        else:
            P = torch.as_tensor(np.asarray(P, dtype=float))
            if tuple(P.shape) != (n_states, n_states):
                raise ParameterError(f"quadratic P must have shape ({n_states}, {n_states}), got {tuple(P.shape)}")
            try:
                L = torch.linalg.cholesky(0.5 * (P + P.T) - self.eps * torch.eye(n_states, dtype=P.dtype))
            except RuntimeError:
                raise ParameterError("quadratic P must be symmetric positive definite (Cholesky failed)") from None
        self.L = nn.Parameter(L.float())

    def matrix(self) -> torch.Tensor:
        L = torch.tril(self.L)
        return L @ L.T + self.eps * torch.eye(self.n_states, dtype=L.dtype, device=L.device)

    def _forward(self, x):
        return ((x @ self.matrix()) * x).sum(-1)

    def symbolic(self, x, ops):
        # ||L^T x||^2 + eps ||x||^2, the same real function as x^T P x: as a sum of squares its
        # enclosures stay >= 0 and follow an ill-conditioned P (cross terms x_i (P x)_i do not)
        Lt = torch.tril(self.L).detach().double().cpu().numpy().T
        return ops.sum(ops.square(ops.linear(x, Lt))) + self.eps * ops.sum(ops.square(x))

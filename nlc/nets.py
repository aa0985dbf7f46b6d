"""Building blocks shared by V networks and controllers: an MLP that also has a symbolic form."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from nlc_registry import ParameterError, positive_int

__all__ = ["MLP", "check_dim", "positive_int", "tanh"]


def tanh(x: torch.Tensor) -> torch.Tensor:
    """``tanh`` for the networks' training-time passes: ``2 sigmoid(2 x) - 1`` on the CPU.

    torch's CPU ``tanh`` is 3-6x slower than its ``sigmoid`` (float64, 12k-340k entries, one
    thread; benchmarks/README.md, "tanh through sigmoid"), and every pass of training, PGD and
    the simulations runs through a few tanh layers. The price is accuracy: an absolute error of at most
    ~4.4e-16 against torch's ~1.1e-16, and the relative error grows as ``x -> 0`` where
    ``tanh(x) ~ x`` (tests/test_vnets.py). ``tanh(0) = 0`` exactly, so bias-free layers still map
    0 to 0. Nothing sound reads it: the verifier bounds the symbolic form (``systems.expr``),
    whose tanh is torch's, and checks it against this forward to ``1e-9`` (``nlc.premises``).
    Elsewhere (a GPU, where tanh is one fast kernel) it is ``torch.tanh``.
    """
    if x.device.type != "cpu":
        return torch.tanh(x)
    return torch.add(-1.0, torch.sigmoid(2.0 * x), alpha=2.0)


def check_dim(x: torch.Tensor, n: int, who: str) -> None:
    if torch.jit.is_tracing():  # a traced shape test reads a tensor: the trace's inputs were checked
        return
    if not isinstance(x, torch.Tensor):
        raise ParameterError(f"{who} expects a torch.Tensor of shape (*, {n}), got {type(x).__name__}")
    if x.dim() == 0 or x.shape[-1] != n:
        raise ParameterError(f"{who} was built for {n} state(s) and expects shape (*, {n}), got {tuple(x.shape)}; "
                         f"build it with n_states={x.shape[-1] if x.dim() else '?'} or pass states of size {n}")


class MLP(nn.Module):
    """``tanh`` MLP ``(*, sizes[0]) -> (*, sizes[-1])`` with an identity last layer.

    Arguments:
        sizes: layer widths, input first.
        bias: whether the linear layers have biases (``False`` makes the MLP zero at zero).
        zero_last: initialise the last layer to zero (the MLP starts as the zero function).
        last_bias: whether the last layer has a bias (default: ``bias``); off where a caller
            subtracts ``h(0)``, which cancels it.
    """

    def __init__(self, sizes: Sequence[int], bias: bool = True, zero_last: bool = False, last_bias: bool | None = None):
        super().__init__()
        sizes = [positive_int("MLP width", int(s)) for s in sizes]
        last_bias = bias if last_bias is None else last_bias
        self.layers = nn.ModuleList(nn.Linear(a, b, bias=bias if i < len(sizes) - 2 else last_bias)
                                    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])))
        if zero_last:
            nn.init.zeros_(self.layers[-1].weight)
            if self.layers[-1].bias is not None:
                nn.init.zeros_(self.layers[-1].bias)

    @staticmethod
    def _affine(layer, x):
        # matmul then an in-place bias add: on CPU this is ~2x faster than F.linear's addmm for
        # narrow layers (measured in benchmarks/README.md), and autograd does not need the sum
        y = x @ layer.weight.T
        return y if layer.bias is None else y.add_(layer.bias)

    def forward(self, x):
        for i, layer in enumerate(self.layers):
            x = self._affine(layer, x)
            if i < len(self.layers) - 1:
                x = tanh(x)
        return x

    def jvp(self, x, dx):
        """Forward mode: ``(h(x), Dh(x) dx)``; ``dx`` has the shape of ``x``."""
        for i, layer in enumerate(self.layers):
            x = self._affine(layer, x)
            dx = dx @ layer.weight.T
            if i < len(self.layers) - 1:
                x = tanh(x)
                dx = torch.ops.aten.tanh_backward(dx, x)  # dx * (1 - x^2), one fused kernel
        return x, dx

    def jet2(self, x):
        """Second-order forward mode, no autograd graph: ``(h, Dh, D2h)`` with ``h`` of shape
        ``(N, o)``, ``Dh[p] = dh/dx_p`` of shape ``(k, N, o)`` and ``D2h[p, q]`` of shape
        ``(k, k, N, o)`` for an input ``x`` of shape ``(N, k)``. The derivative channels ride in
        leading axes, so each layer is one matmul per channel block. It costs ``1 + k + k^2``
        channels: for ``k = 1`` that is 3 against reverse-over-forward's 4 plus its graph."""
        k = x.shape[-1]
        with torch.no_grad():
            d1 = torch.eye(k, dtype=x.dtype, device=x.device)[:, None, :].expand(k, x.shape[0], k)
            d2 = None  # zero until the first nonlinearity
            for i, layer in enumerate(self.layers):
                x = self._affine(layer, x)
                d1 = d1 @ layer.weight.T
                d2 = None if d2 is None else d2 @ layer.weight.T
                if i < len(self.layers) - 1:
                    y = tanh(x)
                    s = torch.addcmul(torch.ones((), dtype=y.dtype, device=y.device), y, y, value=-1.0)  # tanh'
                    y1 = d1 * s
                    # tanh'' = -2 y tanh': D2 y = tanh' D2 z - 2 (y Dy_p) Dz_q
                    u = (y * y1)[:, None]
                    d2 = (u * d1[None, :]).mul_(-2.0) if d2 is None else (d2 * s).addcmul_(u, d1[None, :], value=-2.0)
                    x, d1 = y, y1
            if d2 is None:
                d2 = torch.zeros(k, *d1.shape, dtype=x.dtype, device=x.device)
        return x, d1, d2

    def symbolic(self, x, ops):
        for i, layer in enumerate(self.layers):
            b = None if layer.bias is None else layer.bias.detach().double().cpu().numpy()
            x = ops.linear(x, layer.weight.detach().double().cpu().numpy(), b)
            if i < len(self.layers) - 1:
                x = ops.tanh(x)
        return x

"""Models trained elsewhere: torch ``nn.Sequential`` networks as V networks and controllers.

The field's training codes save plain MLPs; :func:`vnet_from_torch` and
:func:`controller_from_torch` wrap one so that the verifier can read it: its ``symbolic`` form
is derived layer by layer, written against ``systems.expr`` like every network here, so every
namespace (intervals, affine models, jets, exact, sympy, dReal) evaluates it. Supported layers:

- ``nn.Linear``: ``ops.linear``;
- ``nn.Tanh``: ``ops.tanh``;
- ``nn.Sigmoid``: ``0.5 + 0.5 tanh(z / 2)`` (the same function);
- ``nn.ReLU``: ``(z + |z|) / 2``, ``nn.LeakyReLU(a)``: ``(1 + a) z / 2 + (1 - a) |z| / 2``: kinks,
  which the verifier treats as such (no second derivative across them);
- ``nn.Identity``; a nested ``nn.Sequential``.

Anything else is one error naming the layer. The translation is checked where a certificate
is attempted: its premises compare ``symbolic`` with ``forward`` on 100,000 points.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from nlc_registry import ParameterError
from .controllers import Controller
from .vnets import VNet

__all__ = ["SUPPORTED_LAYERS", "sequential_symbolic", "TorchVNet", "TorchController", "vnet_from_torch",
           "controller_from_torch"]

SUPPORTED_LAYERS = ("Linear", "Tanh", "Sigmoid", "ReLU", "LeakyReLU", "Identity", "Sequential")


def _layers(module: nn.Module) -> list[nn.Module]:
    if isinstance(module, nn.Sequential):
        return [leaf for child in module for leaf in _layers(child)]
    name = type(module).__name__
    if not isinstance(module, (nn.Linear, nn.Tanh, nn.Sigmoid, nn.ReLU, nn.LeakyReLU, nn.Identity)):
        raise ParameterError(f"layer {name} ({module}) has no symbolic form here; supported: "
                             f"{', '.join(SUPPORTED_LAYERS)} (write a VNet or Controller subclass for others)")
    return [module]


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().cpu().numpy()


def sequential_symbolic(module: nn.Module):
    """``fn(x, ops)``: the network ``module`` against the namespace ``ops`` (vectors in and out).

    Raises ``ParameterError`` naming the first layer that is not supported."""
    layers = _layers(module)

    def fn(x, ops):
        for layer in layers:
            if isinstance(layer, nn.Linear):
                x = ops.linear(x, _array(layer.weight), None if layer.bias is None else _array(layer.bias))
            elif isinstance(layer, nn.Tanh):
                x = ops.tanh(x)
            elif isinstance(layer, nn.Sigmoid):
                x = ops.tanh(x * 0.5) * 0.5 + 0.5
            elif isinstance(layer, nn.ReLU):
                x = (x + ops.abs(x)) * 0.5
            elif isinstance(layer, nn.LeakyReLU):
                a = float(layer.negative_slope)
                x = x * (0.5 * (1 + a)) + ops.abs(x) * (0.5 * (1 - a))
        return x

    return fn


def _in_out(module: nn.Module) -> tuple[int, int]:
    linears = [m for m in _layers(module) if isinstance(m, nn.Linear)]
    if not linears:
        raise ParameterError("the network has no nn.Linear layer: its input and output sizes are unknown")
    return linears[0].in_features, linears[-1].out_features


class TorchVNet(VNet):
    """``V(x) = net(x)`` (or ``net(x) - net(0)`` with ``centre=True``) for an ``nn.Sequential``
    ``net`` with one output; shapes ``(*, n) -> (*,)``."""

    def __init__(self, net: nn.Module, centre: bool = False):
        n, out = _in_out(net)
        if out != 1:
            raise ParameterError(f"a V network has one output; this one has {out}")
        super().__init__(n)
        self.net, self.centre = net, bool(centre)
        self._fn = sequential_symbolic(net)

    def _forward(self, x):
        v = self.net(x)[..., 0]
        return v - self.net(x.new_zeros(self.n_states))[0] if self.centre else v

    def symbolic(self, x, ops):
        fn = lambda z, o: o.sum(self._fn(z, o))  # the one output as a scalar
        return ops.centred(fn, x) if self.centre else fn(x, ops)


class TorchController(Controller):
    """``u = scale tanh(h(x) - h(0) + bias)`` (``scale`` given) or ``u = h(x) - h(0) + bias``
    (``scale=None``), ``- h(0)`` only with ``centre=True``; then the system's input bounds
    (``saturate``). ``h`` an ``nn.Sequential`` with ``system.n_inputs`` outputs."""

    def __init__(self, system, net: nn.Module, centre: bool = True, scale: float | None = None,
                 bias=None, saturate: bool = True):
        super().__init__(system, saturate=saturate)
        n, m = _in_out(net)
        if (n, m) != (system.n_states, system.n_inputs):
            raise ParameterError(f"the controller network maps {n} -> {m}; {system.name} needs "
                                 f"{system.n_states} -> {system.n_inputs}")
        self.net, self.centre = net, bool(centre)
        self.scale = None if scale is None else float(scale)
        self.bias = np.zeros(m) if bias is None else np.broadcast_to(np.asarray(bias, dtype=float), (m,)).copy()
        self._fn = sequential_symbolic(net)

    def _raw(self, x):
        z = self.net(x)
        if self.centre:
            z = z - self.net(x.new_zeros(self.n_states))
        z = z + torch.as_tensor(self.bias, dtype=z.dtype, device=z.device)
        return z if self.scale is None else self.scale * torch.tanh(z)

    def _raw_symbolic(self, x, ops):
        z = ops.centred(self._fn, x) if self.centre else self._fn(x, ops)
        if np.any(self.bias != 0):
            z = ops.linear(z, np.eye(len(self.bias)), self.bias)
        return z if self.scale is None else ops.tanh(z) * self.scale


def _module(obj) -> nn.Module:
    if not isinstance(obj, nn.Module):
        raise ParameterError(f"expected a torch nn.Module (an nn.Sequential of {', '.join(SUPPORTED_LAYERS)}), "
                             f"got {type(obj).__name__}")
    return obj


def vnet_from_torch(net: nn.Module, centre: bool = False) -> TorchVNet:
    """A :class:`nlc.vnets.VNet` of the network ``net`` (one output), float64.

    Arguments:
        net: an ``nn.Sequential`` of the layers in :data:`SUPPORTED_LAYERS`.
        centre: ``V(x) = net(x) - net(0)``, exactly 0 at the origin (this project's own
            certificate needs ``V(0) = 0``; a band claim does not).

    Example:
        >>> V = vnet_from_torch(torch.load("V.pt", weights_only=False))
    """
    return TorchVNet(_module(net), centre=centre).double()


def controller_from_torch(net: nn.Module, system, centre: bool = True, scale: float | None = None, bias=None,
                          saturate: bool = True) -> TorchController:
    """A :class:`nlc.controllers.Controller` of the network ``net``, float64: ``u = scale
    tanh(net(x) - net(0) + bias)`` (see :class:`TorchController`)."""
    return TorchController(system, _module(net), centre=centre, scale=scale, bias=bias, saturate=saturate).double()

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
- ``nn.Softplus(beta, threshold)``: ``ops.softplus(beta z) / beta``, the exact function. Torch
  returns ``z`` itself where ``beta z > threshold``, which differs from it by less than
  ``log(1 + e^-threshold) / beta`` (2.1e-9 for the defaults); what is proved is about the exact
  function;
- ``nn.Hardtanh(a, b)`` (``nn.ReLU6`` too): ``ops.clamp(z, a, b)``, kinks at ``a`` and ``b``; an
  output clamp of a controller is such a layer;
- ``nn.Identity``; a nested ``nn.Sequential``.

Anything else is one error naming the layer. The translation is checked where a certificate
is attempted: its premises compare ``symbolic`` with ``forward`` on 100,000 points.

ONNX (``pip install onnx``, the ``onnx`` extra): :func:`sequential_from_onnx` reads a graph that
is one chain of ``Gemm``, ``MatMul`` (+ ``Add`` of a constant), ``Mul``/``Div`` by a constant
(read as a diagonal ``nn.Linear``), ``Tanh``, ``Sigmoid``, ``Relu``, ``LeakyRelu``, ``Softplus``,
``Clip`` (with both bounds) and ``Identity`` nodes (what ``torch.onnx.export`` writes for such an ``nn.Sequential``) into
that ``nn.Sequential``, float64; any other node is one error naming it.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from nlc_registry import ParameterError
from .controllers import Controller
from .vnets import VNet

__all__ = ["SUPPORTED_LAYERS", "ONNX_OPS", "sequential_symbolic", "sequential_from_onnx", "TorchVNet",
           "TorchController", "vnet_from_torch", "controller_from_torch"]

SUPPORTED_LAYERS = ("Linear", "Tanh", "Sigmoid", "ReLU", "LeakyReLU", "Softplus", "Hardtanh", "Identity", "Sequential")
_LAYER_TYPES = (nn.Linear, nn.Tanh, nn.Sigmoid, nn.ReLU, nn.LeakyReLU, nn.Softplus, nn.Hardtanh, nn.Identity)
#: the ONNX node types :func:`sequential_from_onnx` reads
ONNX_OPS = ("Gemm", "MatMul", "Add", "Mul", "Div", "Tanh", "Sigmoid", "Relu", "LeakyRelu", "Softplus", "Clip",
            "Identity")


def _layers(module: nn.Module) -> list[nn.Module]:
    if isinstance(module, nn.Sequential):
        return [leaf for child in module for leaf in _layers(child)]
    name = type(module).__name__
    if not isinstance(module, _LAYER_TYPES):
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
            elif isinstance(layer, nn.Hardtanh):  # a clamp (ReLU6 too): a kink at each bound
                x = ops.clamp(x, float(layer.min_val), float(layer.max_val))
            elif isinstance(layer, nn.Softplus):
                beta = float(layer.beta)
                x = ops.softplus(x * beta) * (1.0 / beta) if beta != 1.0 else ops.softplus(x)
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


def _import_onnx():
    try:
        import onnx
    except ImportError:
        raise ParameterError("reading ONNX files needs the onnx package: pip install onnx "
                             "(or the extra: pip install -e \".[onnx]\")") from None
    return onnx


def _attributes(node, onnx) -> dict:
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def _onnx_layer(node, consts: dict, onnx, layers: list):
    """The torch layer of one ONNX node of the chain after ``layers`` (``None`` where the node
    completes the last layer: the ``Add`` of a ``MatMul``)."""
    pending = layers[-1] if layers else None
    op, attrs = node.op_type, _attributes(node, onnx)
    data = [i for i in node.input if i and i not in consts]
    params = [consts[i] for i in node.input if i in consts]
    if len(data) != 1:
        raise ParameterError(f"ONNX node {node.name or op} ({op}) has {len(data)} inputs that are not constants; "
                             "only a chain of layers is read")
    if op == "Gemm":
        if attrs.get("transA", 0):
            raise ParameterError(f"ONNX Gemm {node.name} with transA=1 is not read")
        W = params[0] if attrs.get("transB", 0) else params[0].T
        W = W * float(attrs.get("alpha", 1.0))
        b = params[1] * float(attrs.get("beta", 1.0)) if len(params) > 1 else None
        return _linear(W, b)
    if op == "MatMul":
        return _linear(params[0].T, None)  # x @ M: the weight is M^T
    if op == "Add":
        if not isinstance(pending, nn.Linear) or pending.bias is not None:
            raise ParameterError(f"ONNX Add {node.name} is read only as the bias of the MatMul before it")
        b = np.broadcast_to(params[0], (pending.out_features,))
        pending.bias = nn.Parameter(torch.as_tensor(np.array(b, dtype=np.float64)))
        return None
    if op in ("Mul", "Div"):  # by a constant (Softplus(beta) exports as Mul, Softplus, Div)
        width = next((m.out_features for m in reversed(layers) if isinstance(m, nn.Linear)), None)
        if width is None or not params:
            raise ParameterError(f"ONNX {op} {node.name} is read only as a constant scaling after a layer")
        c = np.broadcast_to(params[0].reshape(-1), (width,)).astype(np.float64)
        return _linear(np.diag(c if op == "Mul" else 1.0 / c), None)
    if op == "Clip":  # min and max as inputs (opset >= 11) or as attributes
        bounds = [consts[i] for i in node.input[1:] if i in consts] if len(node.input) > 1 else []
        lo = float(bounds[0]) if len(node.input) > 1 and node.input[1] else float(attrs.get("min", -np.inf))
        hi = float(bounds[-1]) if len(node.input) > 2 and node.input[2] else float(attrs.get("max", np.inf))
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise ParameterError(f"ONNX Clip {node.name} needs both bounds to be read as a clamp")
        return nn.Hardtanh(lo, hi)
    if op == "LeakyRelu":
        return nn.LeakyReLU(float(attrs.get("alpha", 0.01)))
    simple = {"Tanh": nn.Tanh, "Sigmoid": nn.Sigmoid, "Relu": nn.ReLU, "Softplus": nn.Softplus,
              "Identity": nn.Identity}
    if op in simple:
        return simple[op]()
    raise ParameterError(f"ONNX node {node.name or op} of type {op} is not supported; supported: "
                         f"{', '.join(ONNX_OPS)}")


def _linear(W, b) -> nn.Linear:
    W = np.asarray(W, dtype=np.float64)
    layer = nn.Linear(W.shape[1], W.shape[0], bias=False).double()
    layer.weight = nn.Parameter(torch.as_tensor(W.copy()))
    if b is not None:
        layer.bias = nn.Parameter(torch.as_tensor(np.array(b, dtype=np.float64).reshape(-1)))
    return layer


def sequential_from_onnx(path_or_model) -> nn.Sequential:
    """The ``nn.Sequential`` (float64) of an ONNX graph that is one chain of :data:`ONNX_OPS`.

    Arguments:
        path_or_model: a ``.onnx`` file or an ``onnx.ModelProto``.

    Raises ``ParameterError`` naming the first node that is not read, and when ``onnx`` is not
    installed (with what to install)."""
    onnx = _import_onnx()
    from google.protobuf.message import DecodeError  # protobuf comes with onnx
    try:
        model = path_or_model if isinstance(path_or_model, onnx.ModelProto) else onnx.load(str(path_or_model))
    except (OSError, DecodeError) as e:
        raise ParameterError(f"cannot read the ONNX file {path_or_model}: {e}") from None
    g = model.graph
    consts = {t.name: onnx.numpy_helper.to_array(t).astype(np.float64) for t in g.initializer}
    for node in g.node:
        if node.op_type == "Constant":
            consts[node.output[0]] = onnx.numpy_helper.to_array(_attributes(node, onnx)["value"]).astype(np.float64)
    layers, current = [], None
    inputs = [i.name for i in g.input if i.name not in consts]
    if len(inputs) != 1:
        raise ParameterError(f"the ONNX graph has {len(inputs)} inputs; a network of one state vector has 1")
    current = inputs[0]
    for node in (n for n in g.node if n.op_type != "Constant"):
        if current not in node.input:
            raise ParameterError(f"ONNX node {node.name or node.op_type} does not take the previous node's output; "
                                 "only a chain of layers is read")
        layer = _onnx_layer(node, consts, onnx, layers)
        if layer is not None:
            layers.append(layer)
        current = node.output[0]
    if current != g.output[0].name:
        raise ParameterError("the ONNX graph's output is not the end of its chain of layers")
    return nn.Sequential(*layers).double()

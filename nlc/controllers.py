"""Controllers ``u: (*, n) -> (*, m)`` with ``u(0) = 0``, found by name.

``make(name, system, **params)`` builds one for a ``systems.System``; every controller has
``forward`` (torch) and ``symbolic(x, ops)`` (namespace of ``systems.expr``), and saturates to
the system's input bounds when it has them (``saturate=False`` turns that off).
"""
from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from systems import Box, System
from nlc_registry import ParameterError, Registry
from .lqr import lqr
from .nets import MLP, check_dim, positive_int

__all__ = ["Controller", "NoController", "LinearController", "MLPController", "LQRMLPController", "names", "make", "register"]

_REGISTRY: Registry["Controller"] = Registry("controller")
register = _REGISTRY.register


def names() -> list[str]:
    return _REGISTRY.names()


def make(name: str, system: System, **params) -> "Controller":
    if not isinstance(system, System):
        raise ParameterError(f"controllers.make needs a systems.System, got {type(system).__name__}")
    if system.n_inputs == 0 and name != "none":
        raise ParameterError(f"{system.name} has no input (an autonomous system): controller {name!r} has nothing "
                             "to act on; use --controller none (the default for such a system)")
    ctrl = _REGISTRY.make(name, system, **params)
    ctrl.spec = {"name": name, "params": params}
    return ctrl


def parameters(name: str) -> dict:
    return {k: v for k, v in _REGISTRY.parameters(name).items() if k != "system"}


def _hidden(hidden) -> list[int]:
    try:
        return [positive_int("controller hidden width", int(h)) for h in hidden]
    except (TypeError, ValueError):
        raise ParameterError(f"controller hidden must be a list of positive ints, got {hidden!r}") from None


class Controller(nn.Module):
    """Base class: subclasses implement ``_raw`` and ``_raw_symbolic`` (before saturation)."""

    def __init__(self, system: System, saturate: bool = True):
        super().__init__()
        self.n_states, self.n_inputs = system.n_states, system.n_inputs
        bounds = system.input_bounds if saturate else None
        self.bounds: Box | None = bounds

    def forward(self, x):
        check_dim(x, self.n_states, type(self).__name__)
        u = self._raw(x)
        if self.bounds is not None:
            lo, hi = self.bounds.tensors(u.dtype, u.device)
            u = torch.maximum(torch.minimum(u, hi), lo)
        return u

    def frozen(self) -> "Controller":
        """A copy for evaluation only (its parameters need no gradient), with what does not
        depend on the state computed once (:meth:`_freeze`): the same values bit for bit, fewer
        operations per call. The summary's RK4 step runs on it (``nlc.analysis``)."""
        c = copy.deepcopy(self).requires_grad_(False)
        with torch.no_grad():
            c._freeze()
        return c

    def _freeze(self):
        """Precompute the state-independent parts of ``_raw`` (none here)."""

    def symbolic(self, x, ops):
        u = self._raw_symbolic(x, ops)
        if self.bounds is None:
            return u
        parts = ops.unstack(u)
        return ops.stack([ops.clamp(p, lo, hi) for p, lo, hi in zip(parts, self.bounds.lower, self.bounds.upper)])


def _lqr_gain(system: System, Q=None, R=None, linearization=None) -> np.ndarray:
    A, B = linearization if linearization is not None else system.linearize()
    return lqr(A, B, Q, R)[0]


@register("none")
class NoController(Controller):
    """``u = 0``: no control. The controller of an autonomous system (``n_inputs = 0``, where
    ``u`` is empty), and the open loop of a controlled one. No parameters: the loop trains V only.
    """

    def __init__(self, system: System):
        super().__init__(system, saturate=False)

    def _raw(self, x):
        return x[..., :1].new_zeros(*x.shape[:-1], self.n_inputs)

    def _raw_symbolic(self, x, ops):
        # a zero linear map: exactly 0 in every namespace, and empty when there is no input
        return ops.linear(x, np.zeros((self.n_inputs, self.n_states)))


@register("linear")
class LinearController(Controller):
    """``u = -K x``; ``K`` from LQR on the linearisation (Q = R = I) unless given.

    Arguments:
        K: ``(m, n)`` gain; ``None`` for LQR.
        trainable: whether ``K`` is a parameter.
    """

    def __init__(self, system: System, K=None, trainable: bool = True, saturate: bool = True):
        super().__init__(system, saturate)
        K = _lqr_gain(system) if K is None else np.asarray(K, float)
        if K.shape != (self.n_inputs, self.n_states):
            raise ParameterError(f"linear controller K must have shape ({self.n_inputs}, {self.n_states}), got {K.shape}")
        self.K = nn.Parameter(torch.tensor(K, dtype=torch.float32), requires_grad=trainable)

    def _raw(self, x):
        return -x @ self.K.T.to(x.dtype)

    def _raw_symbolic(self, x, ops):
        return ops.linear(x, -self.K.detach().double().cpu().numpy())


@register("mlp")
class MLPController(Controller):
    """``u = h(x) - h(0)``, ``h`` a tanh MLP (``bias=False`` gives Wei et al. 2025's bias-free net).

    Arguments:
        hidden: hidden widths (default ``(16, 16, 16)``).
        bias: linear layers with biases.
    """

    def __init__(self, system: System, hidden=(16, 16, 16), bias: bool = True, saturate: bool = True):
        super().__init__(system, saturate)
        self.h = MLP([self.n_states, *_hidden(hidden), self.n_inputs], bias=bias, last_bias=False)
        self._centre = bias

    def _h0(self, x):
        u0 = getattr(self, "_u0", None)
        if u0 is not None and u0.dtype == x.dtype and u0.device == x.device:
            return u0
        return self.h(torch.zeros(self.n_states, dtype=x.dtype, device=x.device))

    def _freeze(self):
        w = self.h.layers[0].weight
        self._u0 = self.h(torch.zeros(self.n_states, dtype=w.dtype, device=w.device)) if self._centre else None

    def _raw(self, x):
        u = self.h(x)
        if self._centre:
            u = u - self._h0(x)
        return u

    def _raw_symbolic(self, x, ops):
        # h(x) - h(0) stated as such (not minus a rounded constant), so u(0) = 0 exactly
        return ops.centred(self.h.symbolic, x) if self._centre else self.h.symbolic(x, ops)


@register("lqr_mlp")
class LQRMLPController(Controller):
    """``u = -K x + h(x)`` (Wei et al. 2023): ``K`` from LQR, ``h`` a bias-free tanh MLP whose
    last layer starts at zero, so training starts exactly at LQR.

    Arguments:
        hidden: hidden widths of ``h`` (Wei et al.: ``(16, 16, 16)``).
        K: LQR gain override; ``linearization``: ``(A, B)`` to compute it from instead of autograd
            (the paper's stated linearisation, for instance).
        train_gain: whether ``K`` is trained too (Wei et al.: no).
        keep_linearization: use ``h(x) - Dh(0) x`` instead of ``h``, which vanishes to second
            order at 0, so the closed loop's linearisation stays LQR's whatever training does
            (a trained ``h`` can otherwise move an eigenvalue across the axis inside the ball
            the falsifier does not search). ``Dh(0)`` is the product of ``h``'s weight matrices
            (``tanh'(0) = 1``, no biases), the same matrix in torch and in the symbolic form.
    """

    def __init__(self, system: System, hidden=(16, 16, 16), K=None, linearization=None,
                 train_gain: bool = False, keep_linearization: bool = False, saturate: bool = True):
        super().__init__(system, saturate)
        K = _lqr_gain(system, linearization=linearization) if K is None else np.asarray(K, float)
        if K.shape != (self.n_inputs, self.n_states):
            raise ParameterError(f"lqr_mlp K must have shape ({self.n_inputs}, {self.n_states}), got {K.shape}")
        if not isinstance(keep_linearization, bool):
            raise ParameterError(f"lqr_mlp keep_linearization must be true or false, got {keep_linearization!r}")
        self.K = nn.Parameter(torch.tensor(K, dtype=torch.float32), requires_grad=train_gain)
        self.h = MLP([self.n_states, *_hidden(hidden), self.n_inputs], bias=False, zero_last=True)
        self.keep_linearization = keep_linearization

    def _h_gain(self, like: torch.Tensor) -> torch.Tensor:
        """``Dh(0)``, ``(m, n)``: the product of the weight matrices, last first."""
        J = self.h.layers[0].weight.to(like.dtype)
        for layer in self.h.layers[1:]:
            J = layer.weight.to(like.dtype) @ J
        return J

    def _freeze(self):
        like = self.h.layers[0].weight
        self._gain = self._h_gain(like) if self.keep_linearization else None

    def _raw(self, x):
        u = -x @ self.K.T.to(x.dtype) + self.h(x)
        if not self.keep_linearization:
            return u
        gain = getattr(self, "_gain", None)
        if gain is None or gain.dtype != x.dtype or gain.device != x.device:
            gain = self._h_gain(x)
        return u - x @ gain.T

    def _raw_symbolic(self, x, ops):
        gain = -self.K.detach().double().cpu().numpy()
        if self.keep_linearization:
            with torch.no_grad():
                gain = gain - self._h_gain(torch.zeros((), dtype=torch.float64)).cpu().numpy()
        return ops.linear(x, gain) + self.h.symbolic(x, ops)

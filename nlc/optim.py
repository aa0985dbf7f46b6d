"""Adam and plain SGD for the library's training loops, without ``torch.optim``.

``torch.optim`` imports ``torch._dynamo`` the first time an optimizer is built or stepped (its
methods are wrapped to disable the compiler): 2.6 s of every process that trains, on this
project's 2-core machine, against a card run whose target is 20 s. These two classes do the
same arithmetic as ``torch.optim.Adam(..., foreach=True)`` and ``torch.optim.SGD(...,
foreach=True)`` for the options the library uses (Adam with ``lr``, ``betas``, ``eps``,
``weight_decay``; SGD with ``lr`` only), so a run's numbers are bitwise those of ``torch.optim``
(``tests/test_optim.py`` compares them step by step), and their ``state_dict`` has
``torch.optim``'s layout, so a checkpoint written by either loads into the other. Anything
else (momentum, AMSGrad, ``maximize``, fused kernels) is ``torch.optim``'s: use it there.

:func:`clip_grad_norm` is ``torch.nn.utils.clip_grad_norm_``'s arithmetic (bitwise the same
gradients) that also returns each parameter group's norm, which the loops log: one foreach norm
for all of it. A norm per group by hand (about 170 small operations on PolarNet's and the
controller's 41 tensors) and then torch's clip took 1.2 ms a step against 0.5 ms, on an idle
2-core machine, one thread; the card's step is about 15 ms.
"""
from __future__ import annotations

import copy

import torch
from torch._utils import _flatten_dense_tensors, _unflatten_dense_tensors

__all__ = ["Adam", "SGD", "clip_grad_norm", "grad_norms"]


class _Optimizer:
    """Parameter groups, ``zero_grad`` and ``torch.optim``'s ``state_dict`` layout."""

    defaults: dict = {}

    def __init__(self, params, **options):
        unknown = set(options) - set(self.defaults)
        if unknown:
            raise TypeError(f"{type(self).__name__} takes {sorted(self.defaults)}, not {sorted(unknown)}")
        self.defaults = {**self.defaults, **options}
        params = list(params)
        if not params:
            raise ValueError(f"{type(self).__name__} got an empty parameter list")
        groups = params if isinstance(params[0], dict) else [{"params": params}]
        self.param_groups, self.state, self._flats = [], {}, {}
        for g in groups:
            group = {**self.defaults, **{k: v for k, v in g.items() if k != "params"}}
            unknown = set(group) - set(self.defaults)
            if unknown:
                raise TypeError(f"{type(self).__name__}'s parameter groups take {sorted(self.defaults)}, "
                                f"not {sorted(unknown)}")
            self._check(group)
            group["params"] = list(g["params"])
            self.param_groups.append(group)

    def _check(self, group):
        if not group["lr"] >= 0:
            raise ValueError(f"invalid learning rate: {group['lr']}")

    def zero_grad(self, set_to_none: bool = True):
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.detach_().zero_()

    def _params(self):
        return [p for g in self.param_groups for p in g["params"]]

    def state_dict(self) -> dict:
        """``{"state": {index: {...}}, "param_groups": [{..., "params": [indices]}]}``, the
        parameters numbered in order across the groups, as ``torch.optim`` numbers them."""
        index = {id(p): i for i, p in enumerate(self._params())}
        groups = [{**{k: v for k, v in g.items() if k != "params"}, "params": [index[id(p)] for p in g["params"]]}
                  for g in self.param_groups]
        state = {index[id(p)]: s for p, s in self.state.items()}
        return {"state": state, "param_groups": groups}

    def load_state_dict(self, state_dict: dict):
        groups = state_dict["param_groups"]
        if len(groups) != len(self.param_groups) or any(
                len(g["params"]) != len(mine["params"]) for g, mine in zip(groups, self.param_groups)):
            raise ValueError("the saved optimizer state has other parameter groups than this optimizer")
        by_index = dict(zip((i for g in groups for i in g["params"]), self._params()))
        self.state, self._flats = {}, {}
        for i, s in state_dict["state"].items():
            p = by_index[int(i)]
            # as torch.optim: the step count keeps its float32 CPU tensor, the rest the parameter's dtype and device
            self.state[p] = {key: (v.clone() if key == "step" else v.to(dtype=p.dtype, device=p.device).clone())
                             if isinstance(v, torch.Tensor) else copy.deepcopy(v) for key, v in s.items()}
        for g, mine in zip(groups, self.param_groups):
            for key, v in g.items():
                if key != "params" and key in self.defaults:
                    mine[key] = v


class Adam(_Optimizer):
    """``torch.optim.Adam(params, lr, betas, eps, weight_decay, foreach=True)``'s update: the
    moments by ``lerp`` and ``addcmul``, the step ``-lr / (1 - beta1^t)`` times the first moment
    over ``sqrt(v) / sqrt(1 - beta2^t) + eps``, in the same order of operations. Where a
    group's parameters allow it (:meth:`_flat_moments`) the moments live in two flat tensors
    and the update is one operation each on them, not a loop of per-tensor kernels."""

    defaults = {"lr": 1e-3, "betas": (0.9, 0.999), "eps": 1e-8, "weight_decay": 0.0}

    def _check(self, group):
        super()._check(group)
        b1, b2 = group["betas"]
        if not (0 <= b1 < 1 and 0 <= b2 < 1):
            raise ValueError(f"invalid betas: {group['betas']}")
        if not (group["eps"] >= 0 and group["weight_decay"] >= 0):
            raise ValueError(f"invalid eps or weight_decay: {group['eps']}, {group['weight_decay']}")

    @torch.no_grad()
    def step(self):
        for gi, group in enumerate(self.param_groups):
            params, grads, m1, m2, steps = [], [], [], [], []
            for p in group["params"]:
                if p.grad is None:
                    continue
                s = self.state.get(p)
                if s is None:
                    s = self.state[p] = {"step": torch.tensor(0.0, dtype=torch.float32),
                                         "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                                         "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
                params.append(p)
                grads.append(p.grad)
                m1.append(s["exp_avg"])
                m2.append(s["exp_avg_sq"])
                steps.append(s["step"])
            if not params:
                continue
            beta1, beta2 = group["betas"]
            lr, eps, weight_decay = group["lr"], group["eps"], group["weight_decay"]
            flat = self._flat_moments(gi, params, steps)
            torch._foreach_add_(steps, torch.tensor(1.0), alpha=1.0)
            if flat is not None:
                self._flat_step(flat, params, grads, steps[0].item(), lr, beta1, beta2, eps, weight_decay)
                continue
            if weight_decay != 0:
                grads = torch._foreach_add(grads, params, alpha=weight_decay)
            torch._foreach_lerp_(m1, grads, 1 - beta1)
            torch._foreach_mul_(m2, beta2)
            torch._foreach_addcmul_(m2, grads, grads, 1 - beta2)
            t = [s.item() for s in steps]
            step_size = [(lr / (1 - beta1 ** k)) * -1 for k in t]
            denom = torch._foreach_sqrt(m2)
            torch._foreach_div_(denom, [(1 - beta2 ** k) ** 0.5 for k in t])
            torch._foreach_add_(denom, eps)
            torch._foreach_addcdiv_(params, m1, denom, step_size)

    def _flat_moments(self, gi: int, params, steps):
        """The group's moments as two flat tensors, whose slices are the parameters' ``exp_avg``
        and ``exp_avg_sq`` (so ``state_dict`` is unchanged), when the same parameters as last
        step have gradients, all of one dtype and device, contiguous, at the same step count;
        ``None`` otherwise (the per-tensor update then runs). On the CPU a foreach operation is a
        loop of per-tensor kernels: Adam's step over the card's 43 tensors (two groups) took
        1.39 ms, 0.78 ms with the flat moments (idle, one thread)."""
        key = tuple(id(p) for p in params)
        cached = self._flats.get(gi)
        if cached is not None and cached[0] == key:
            return cached
        self._flats.pop(gi, None)
        if len(params) < 2 or not _uniform(params) or \
                not all(p.is_contiguous() and p.grad.is_contiguous() for p in params) or \
                len({float(s) for s in steps}) > 1:
            return None
        flats = []
        for name in ("exp_avg", "exp_avg_sq"):
            whole = _flatten_dense_tensors([self.state[p][name] for p in params])
            for p, part in zip(params, _unflatten_dense_tensors(whole, params)):
                self.state[p][name] = part
            flats.append(whole)
        self._flats[gi] = cached = (key, flats[0], flats[1])
        return cached

    @staticmethod
    def _flat_step(flat, params, grads, k, lr, beta1, beta2, eps, weight_decay):
        """The update of :meth:`step` on the flat moments: the same operations per element
        (``tests/test_optim.py`` compares every step with ``torch.optim``'s)."""
        _, m1, m2 = flat
        g = _flatten_dense_tensors(grads)  # one C++ call each (torch.cat of the flattened tensors)
        x = _flatten_dense_tensors(params)
        if weight_decay != 0:
            g = torch.add(g, x, alpha=weight_decay)
        m1.lerp_(g, 1 - beta1)
        m2.mul_(beta2)
        m2.addcmul_(g, g, value=1 - beta2)
        denom = m2.sqrt()
        denom.div_((1 - beta2 ** k) ** 0.5)
        denom.add_(eps)
        x.addcdiv_(m1, denom, value=(lr / (1 - beta1 ** k)) * -1)
        torch._foreach_copy_(params, _unflatten_dense_tensors(x, params))


class SGD(_Optimizer):
    """``torch.optim.SGD(params, lr, foreach=True)``'s update without momentum:
    ``p <- p - lr grad``."""

    defaults = {"lr": 1e-3}

    @torch.no_grad()
    def step(self):
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if params:
                torch._foreach_add_(params, [p.grad for p in params], alpha=-group["lr"])


def _grads(groups) -> list[list[torch.Tensor]]:
    return [[p.grad for p in g if p.grad is not None] for g in groups]


def _uniform(tensors) -> bool:
    """All of one device and dtype: what a single foreach operation takes."""
    return len({(t.device, t.dtype) for t in tensors}) == 1


def _tensor_norms(flat):
    if _uniform(flat):
        return list(torch._foreach_norm(flat, 2.0))
    return [torch.linalg.vector_norm(t, 2.0) for t in flat]


def _group_norms(grads, norms) -> list[float]:
    out, i = [], 0
    for g in grads:
        part = norms[i:i + len(g)]
        i += len(g)
        out.append(float(torch.linalg.vector_norm(torch.stack([n.to(part[0].device) for n in part]), 2.0))
                   if part else 0.0)
    return out


def grad_norms(groups) -> list[float]:
    """The 2-norm of the gradients of each group (a list of parameters; ``0.0`` for a group
    without gradients), from one foreach norm of all of them."""
    grads = _grads(groups)
    flat = [t for g in grads for t in g]
    return _group_norms(grads, _tensor_norms(flat)) if flat else [0.0] * len(grads)


@torch.no_grad()
def clip_grad_norm(groups, max_norm: float) -> list[float]:
    """Scale every gradient in ``groups`` (lists of parameters) by ``min(1, max_norm / (total +
    1e-6))``, ``total`` the 2-norm of all of them together, as ``torch.nn.utils.clip_grad_norm_``
    does (the same operations: bitwise the same gradients, ``tests/test_optim.py``). Returns each
    group's norm before the scaling (:func:`grad_norms`)."""
    grads = _grads(groups)
    flat = [t for g in grads for t in g]
    if not flat:
        return [0.0] * len(grads)
    norms = _tensor_norms(flat)
    if _uniform(flat):
        total = torch.linalg.vector_norm(torch.stack(norms), 2.0)
        coef = float(max_norm) / (total + 1e-6)
        torch._foreach_mul_(flat, torch.clamp(coef, max=1.0))
    else:  # torch groups them by device and dtype itself
        torch.nn.utils.clip_grad_norm_([p for g in groups for p in g if p.grad is not None], max_norm)
    return _group_norms(grads, norms)

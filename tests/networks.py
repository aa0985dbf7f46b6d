"""Shared set-up of the tests that sample every V back end and controller (not a test module)."""
import torch

import nlc.controllers as controllers
import nlc.vnets as vnets
import systems


def perturbed_networks(vname: str, cname: str, system: str = "paper_appendix", scale: float = 0.5,
                       seed: int = 2, gain: float | None = None):
    """``(system, V, controller)`` in float64, every weight moved by ``scale * N(0, 1)`` (draws
    from ``seed``) so that no test leans on an initialisation; ``gain`` multiplies a linear part
    ``K`` as well, which drives a saturating system's inputs into their limits."""
    sys_ = systems.make(system)
    v = vnets.make(vname, sys_.n_states).double()
    u = controllers.make(cname, sys_).double()
    with torch.no_grad():
        for p in list(v.parameters()) + list(u.parameters()):
            # a fresh generator per parameter, as the tests always drew them
            p.add_(scale * torch.randn(p.shape, generator=torch.Generator().manual_seed(seed), dtype=p.dtype))
        if gain is not None and hasattr(u, "K"):
            u.K.mul_(gain)
    return sys_, v, u


def scaling_polarnet(n: int, log_scales, v=None):
    """A PolarNet (``v``, or a new float64 one) whose flow is a diagonal scaling: every weight 0,
    each coupling's ``f_s`` the constant ``log_scales[l]`` (its last bias) and ``f_t`` 0, so ``V =
    ||D x||^2`` with ``D = Psi(I)`` diagonal."""
    v = vnets.make("polarnet", n).double() if v is None else v
    for p in v.parameters():
        p.data.zero_()
    for layer, k in zip(v.flow, log_scales):
        layer.f_s.layers[-1].bias.data.fill_(k)
    return v
